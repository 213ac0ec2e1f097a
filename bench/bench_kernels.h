// `evla bench kernels` (CPU backend): Google Benchmark runs of every kernel of kernels/kernels.h at
// the shapes the model configs use, the machine's peaks measured in the same process (an FMA
// throughput loop for compute, a STREAM triad for bandwidth) and same-run baselines: bare OpenBLAS
// cblas_sgemm for linear, a straightforward GEMM + softmax + GEMM composition for the fused
// attention. The Vulkan side (--backend vulkan) is evla::vk::bench_kernels, printed in the same
// table shape by cmd_bench_kernels.cpp.
#pragma once
#include <cstdio>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace evla::bench {

struct KernelBenchOptions {
  // Model configs whose shapes are benchmarked (matmul, MLPs, norms, RoPE, CKA). Missing files
  // are skipped with a note.
  std::vector<std::string> configs;
  std::string filter;  // ECMAScript regex on "kernel/variant/shape"; empty: all
  bool quick = false;  // small shapes, short runs (tests, smoke checks)
  int threads = 1;     // our pool's threads (the baselines get the same count)
  double min_time = 0.3;  // Google Benchmark minimum time per case, seconds
  bool baselines = true;
  bool progress = true;  // one line per finished case on stderr
};

struct KernelBenchRow {
  std::string kernel, variant, shape, source;  // source: the configs this shape comes from
  std::string bound;                           // "compute" or "memory"
  double seconds = 0;       // per call: the best sample (a sample is >= ~20 us of back-to-back calls)
  double mean_seconds = 0;  // per call: Google Benchmark's mean over all its iterations
  double flops = 0, bytes = 0;  // analytic, per call (bytes: compulsory traffic, F32)
  double gflops = 0, gbps = 0;
  double peak_fraction = 0;  // of the FMA peak (compute) or the triad bandwidth (memory)
  std::string peak_ref;      // fma | triad-dram | triad-l2 (working set <= 1 MiB)
  bool is_baseline = false;
  std::string baseline;          // name of this row's baseline row ("" if none)
  double baseline_seconds = 0;   // that row's time
  double speed_vs_baseline = 0;  // baseline_seconds / seconds (> 1: ours is faster)
};

struct KernelBenchReport {
  std::string backend = "cpu", device, isa, load_before, load_after;
  int threads = 1;
  double fma_gflops = 0;       // measured peak, all `threads` threads, widest vectors
  double fma_gflops_avx2 = 0;  // the same with 256-bit vectors (what OpenBLAS's Haswell kernels use)
  double triad_gbps = 0;       // STREAM triad on 3 x 64 MiB arrays (DRAM), all `threads` threads
  double triad_l2_gbps = 0;    // the same on 3 x 128 KiB arrays (L2-resident)
  std::vector<KernelBenchRow> rows;
  std::vector<std::string> notes;
};

KernelBenchReport run_kernel_bench(const KernelBenchOptions& opt);
void print_kernel_bench(FILE* out, const KernelBenchReport& r);
nlohmann::json kernel_bench_json(const KernelBenchReport& r);

// The three load averages of /proc/loadavg ("" where unavailable).
std::string load_average();

}  // namespace evla::bench
