#!/usr/bin/env bash
# One prepared device check for a machine with a real GPU (docs/VULKAN.md, "Benchmarks"): builds the
# Vulkan backend, lists the devices, runs the Vulkan parity tests and the kernel benchmark on the
# chosen device and, when PyTorch with CUDA is importable, times matmul and attention there on the
# same shapes. Everything goes to $OUT (default ./gpu_check_out). Usage, from the repository root:
#   OUT=/tmp/out bash kernels/vulkan/gpu_check.sh
set -u
OUT=${OUT:-gpu_check_out}
BUILD=${BUILD:-build-gpu}
mkdir -p "$OUT"
log() { echo "== $*" | tee -a "$OUT/summary.txt"; }

log "machine: $(uname -a)"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/nvidia-smi.txt"
ls /usr/share/vulkan/icd.d /etc/vulkan/icd.d 2>/dev/null | tee "$OUT/icds.txt"

log "configure + build ($BUILD)"
if ! { cmake -S . -B "$BUILD" -G Ninja -DEVLA_VULKAN=ON -DCMAKE_BUILD_TYPE=Release &&
       ninja -C "$BUILD" -j"$(nproc)" evla_tests evla; } >"$OUT/build.log" 2>&1; then
  log "BUILD FAILED (tail of build.log follows)"; tail -40 "$OUT/build.log" | tee -a "$OUT/summary.txt"; exit 1
fi

log "devices"
"$BUILD/evla" devices | tee "$OUT/devices.txt"

# The validation layer may be missing on the GPU machine: run with it when present.
if ls /usr/share/vulkan/explicit_layer.d/*khronos_validation* >/dev/null 2>&1; then VAL=""; else
  VAL="EVLA_VULKAN_NO_VALIDATION=1"; log "no validation layer here: parity tests run without it"; fi
log "parity tests"
env $VAL "$BUILD/evla_tests" -tc='vulkan*' >"$OUT/parity.txt" 2>&1; rc=$?
grep -E "parity|test cases|SKIPPED|ERROR" "$OUT/parity.txt" | tee -a "$OUT/summary.txt"
log "parity rc=$rc"

log "kernel benchmark (Vulkan)"
"$BUILD/evla" devices --bench --reps 50 | tee "$OUT/bench_vulkan.txt"

log "whole model: evla step on Vulkan and on the CPU (tiny-gr00t, tiny-cogact)"
for m in models/tiny-gr00t models/tiny-cogact; do
  for b in vulkan cpu; do
    "$BUILD/evla" step --model "$m" --steps 200 --warmup 20 --backend "$b" --threads 1 2>&1 | grep -E "evla step|step:" | tee -a "$OUT/step.txt"
  done
done
log "kernel trace on Vulkan (per-dispatch GPU timestamps): tiny-gr00t, 20 steps"
"$BUILD/evla" step --model models/tiny-gr00t --steps 20 --warmup 5 --backend vulkan --trace "$OUT/trace_vulkan.json" 2>&1 | grep -E "trace|step:" | tee -a "$OUT/step.txt"
command -v jq >/dev/null && jq -c '[.traceEvents[] | select(.cat == "kernel" and .args.step == 0)] | group_by(.name) | map({k: .[0].name, n: length, us: (map(.dur) | add)}) | sort_by(-.us)' "$OUT/trace_vulkan.json" | tee -a "$OUT/summary.txt"
log "closed loop on Vulkan: evla eval, learned scheduler, 5 episodes per task"
"$BUILD/evla" eval --model models/tiny-gr00t --tasks all --episodes 5 --latency flops --backend vulkan \
  --scheduler learned:models/tiny-gr00t/scheduler.safetensors 2>&1 | tail -9 | tee "$OUT/eval_vulkan.txt"

log "PyTorch CUDA on the same shapes (if available)"
python3 - <<'PY' 2>&1 | tee "$OUT/bench_torch.txt"
try:
    import torch, torch.nn.functional as F
except Exception as e:
    print("no torch:", e); raise SystemExit(0)
if not torch.cuda.is_available():
    print("torch without CUDA"); raise SystemExit(0)
dev = torch.device("cuda"); print("torch", torch.__version__, torch.cuda.get_device_name(0))
def timeit(fn, reps=50):
    fn(); torch.cuda.synchronize()
    s, e = torch.cuda.Event(True), torch.cuda.Event(True); best = 1e30
    for _ in range(3):
        s.record()
        for _ in range(reps): fn()
        e.record(); torch.cuda.synchronize(); best = min(best, s.elapsed_time(e) / reps)
    return best
torch.backends.cuda.matmul.allow_tf32 = False
for M, N, K in [(1,512,192),(17,512,128),(17,128,512),(80,576,192),(80,192,512),(256,384,128),(1024,1024,1024)]:
    x = torch.randn(M, K, device=dev); w = torch.randn(N, K, device=dev); b = torch.randn(N, device=dev)
    ms = timeit(lambda: F.linear(x, w, b)); print(f"linear     {M}x{N}x{K:<14} {ms:10.4f} ms {2*M*N*K/ms/1e6:10.2f} GFLOP/s")
for Tq, Tk, H, KV, hd, causal in [(17,17,4,4,32,False),(17,80,4,4,32,False),(64,64,4,4,32,False),
                                  (80,80,6,2,32,True),(256,256,8,2,64,True),(1024,1024,8,8,64,True)]:
    q = torch.randn(1, H, Tq, hd, device=dev); k = torch.randn(1, H, Tk, hd, device=dev); v = torch.randn_like(k)
    ms = timeit(lambda: F.scaled_dot_product_attention(q, k, v, is_causal=causal))
    pairs = (Tq*(Tq+1)/2 + Tq*(Tk-Tq)) if causal else Tq*Tk
    print(f"attention  {Tq}x{Tk} h{H}/{KV} d{hd}{' causal' if causal else '':8} {ms:10.4f} ms {4*pairs*hd*H/ms/1e6:10.2f} GFLOP/s")
PY
log "done: $OUT"
