env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE OPENBLAS_NUM_THREADS=1 /work/main/build/evla bench kernels --threads 1 --json /work/main/docs/perf/kernels.json --min-time 0.3
