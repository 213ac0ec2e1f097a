// Internal to kernels/cpu and its tests: y[rows, n] (+)= x[rows, K] w[n, K]^T for a few rows
// against a weight too large for the caches (the DiT head at batch 1: 17 rows against 9-38 MB
// matrices). OpenBLAS packs such a weight panel by panel and runs its 16-row micro-kernel plus a
// 1-row edge, i.e. it streams the weight slowly (docs/PERFORMANCE.md); this kernel reads each
// weight row once, as dot products against every row of x, at the FMA rate. The model loader
// packs such weights for the panel kernel's streaming path, which reads them faster
// (panel_gemm.h); this kernel serves the calls without panels (`linear` on an unpacked weight).
#pragma once
#include <cstdint>

namespace evla::cpu {

// Whether skinny_gemm runs on this build (AVX-512) and is the better choice for this shape.
bool skinny_gemm_applies(int64_t rows, int64_t n, int64_t K);

// The kernel itself; callable whenever the build has AVX-512 (the tests use it on any shape).
// Returns false (and does nothing) on builds without AVX-512.
bool skinny_gemm(const float* x, int64_t ldx, const float* w, int64_t K, float* y, int64_t ldy,
                 int64_t rows, int64_t n, bool accumulate);

}  // namespace evla::cpu
