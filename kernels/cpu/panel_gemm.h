// Internal to kernels/cpu, the model loader, the kernel benchmark and the tests: a GEMM of x
// against a weight repacked once at load into column panels (the action head at batch 1: 17 rows
// per denoising step, over and over, against the same weights; and the 256-264-token vision
// encoder / LLM GEMMs, where the prepacked weight beats sgemm's repacking at every call).
//
// Layout: W [N, K] row-major becomes ceil(N / 64) panels; panel p holds output features
// 64p .. 64p + 63 as [K][64] floats (feature j of row k at k * 64 + j), zero past N. A micro-tile
// of up to 6 rows x 64 features keeps 24 zmm accumulators while K is walked: per k, 4 aligned
// panel loads and 6 broadcasts of x feed 24 FMAs, and each weight element is read from memory
// once per call (OpenBLAS repacks the weight at every call, and the dot-product skinny_gemm
// needs a lane reduction per output).
#pragma once
#include <cstdint>

#include "kernels/cpu/crossovers.h"

namespace evla::cpu {

inline constexpr int64_t kPanelWidth = 64;   // output features per panel
// Up to kPanelMaxRows rows (crossovers.h) x is read in place; past it, copied per call.

// Whether this build has the panel kernel (AVX-512). Without it nothing should be packed.
bool panel_gemm_available();

// Whether keeping a [n, K] weight packed pays for calls of `rows` rows: always past
// kPanelMaxRows rows (the many-rows path beats sgemm); up to it too, large weights at a few
// rows included (the streaming path reads them faster than skinny_gemm), except one-row calls
// against more than kPanelOneRowMaxFloats (1 MiB), where sgemv reads faster.
bool panel_packing_pays(int64_t rows, int64_t n, int64_t K);

// Whether a call of `rows` rows against n x K of panels takes the streaming path (few rows, a
// weight slice past L2: smaller K blocks, the next block prefetched; panel_gemm.cpp).
bool panel_gemm_streams(int64_t rows, int64_t n, int64_t K);

// Floats of the packed form of a [n, K] weight.
int64_t panel_floats(int64_t n, int64_t K);

// Packs w [n, K] (row-major, contiguous) into dst (panel_floats(n, K) floats, 64-byte aligned).
void pack_panels(const float* w, int64_t n, int64_t K, float* dst);

// y[rows, n] (+)= x[rows, K] W^T with W given as panels; the first output feature n0 must be a
// multiple of kPanelWidth (panels points at panel n0 / 64). Returns false (and does nothing) on
// builds without AVX-512. linear() and the MLPs call it whenever the weight was packed.
bool panel_gemm(const float* x, int64_t ldx, const float* panels, int64_t K, float* y,
                int64_t ldy, int64_t rows, int64_t n, bool accumulate);

}  // namespace evla::cpu
