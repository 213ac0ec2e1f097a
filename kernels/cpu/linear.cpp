// linear: OpenBLAS sgemm (single-threaded inside our pool), split over output features so
// batch-1 shapes (few rows, many features) still use every core; when there are fewer feature
// tiles than threads but many rows, split over rows instead. Bias and activation are fused per
// tile, right after its GEMM while the tile is hot in cache.
#include <cblas.h>

#include <algorithm>
#include <cmath>
#include <string>

#include "kernels/cpu/activations_inl.h"
#include "kernels/cpu/crossovers.h"
#include "kernels/cpu/panel_gemm.h"
#include "kernels/cpu/parallel_inl.h"
#include "kernels/cpu/skinny_gemm.h"
#include "kernels/kernel_profile.h"
#include "kernels/kernels.h"
#include "core/error.h"

extern "C" void openblas_set_num_threads(int);
extern "C" char* openblas_get_corename(void);

namespace evla::cpu {

void init_blas_single_thread() { openblas_set_num_threads(1); }

namespace {

void epilogue_rows(float* y, int64_t ldy, int64_t rows, int64_t n, const float* bias,
                   Epilogue ep) {
  if (ep == Epilogue::None && !bias) return;
  for (int64_t r = 0; r < rows; ++r) {
    float* row = y + r * ldy;
    if (bias)
      for (int64_t j = 0; j < n; ++j) row[j] += bias[j];
    if (ep == Epilogue::Gelu) gelu_tanh_inplace(row, n);
    else if (ep == Epilogue::Silu) silu_inplace(row, n);
  }
}

// Whether OpenBLAS dispatched its AVX-512 kernels (OPENBLAS_CORETYPE unset on an AVX-512 CPU).
bool blas_has_avx512_kernels() {
  static const bool yes = [] {
    const std::string core = openblas_get_corename() ? openblas_get_corename() : "";
    for (const char* k : {"SkylakeX", "Cooperlake", "SapphireRapids"})
      if (core.find(k) != std::string::npos) return true;
    return false;
  }();
  return yes;
}

// One row: sgemm or sgemv? With OpenBLAS's Haswell kernels sgemv always; with its AVX-512 ones
// sgemm for narrow, small weights (kOneRowSgemmMax*, crossovers.h) and sgemv past them, where a
// blocking change inside OpenBLAS makes its sgemm slow.
bool one_row_prefers_sgemm(int64_t n, int64_t K) {
  return blas_has_avx512_kernels() && n < kOneRowSgemmMaxN && n * K <= kOneRowSgemmMaxFloats;
}

// One GEMM block: y[rows, n] (+)= x[rows, K] w[n, K]^T. `skinny`: a few rows against a weight
// that streams from memory (decided on the whole weight, skinny_gemm.h).
void gemm_block(const float* x, int64_t ldx, const float* w, int64_t K, float* y, int64_t ldy,
                int64_t rows, int64_t n, bool accumulate, bool skinny, const float* panels) {
  if (panels && panel_gemm(x, ldx, panels, K, y, ldy, rows, n, accumulate)) return;
  if (K == 0) {
    if (!accumulate)
      for (int64_t r = 0; r < rows; ++r) std::fill(y + r * ldy, y + r * ldy + n, 0.f);
    return;
  }
  if (rows == 1 && !one_row_prefers_sgemm(n, K)) {
    cblas_sgemv(CblasRowMajor, CblasNoTrans, static_cast<int>(n), static_cast<int>(K), 1.f, w,
                static_cast<int>(K), x, 1, accumulate ? 1.f : 0.f, y, 1);
    return;
  }
  if (skinny && skinny_gemm(x, ldx, w, K, y, ldy, rows, n, accumulate)) return;
  cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, static_cast<int>(rows),
              static_cast<int>(n), static_cast<int>(K), 1.f, x, static_cast<int>(ldx), w,
              static_cast<int>(K), accumulate ? 1.f : 0.f, y, static_cast<int>(ldy));
}

}  // namespace

void linear(ThreadPool& pool, const Tensor& x, const Tensor& w, const float* bias, Tensor& y,
            Epilogue ep, bool accumulate, const float* panels) {
  const int64_t M = x.rows(), K = x.cols(), N = w.rows();
  KernelScope scope("linear", 2.0 * M * N * K, M, N, K);
  if (w.cols() != K || y.rows() != M || y.cols() != N)
    throw Error("linear: shape mismatch: x [" + std::to_string(M) + ", " + std::to_string(K) +
                "], w [" + std::to_string(N) + ", " + std::to_string(w.cols()) + "], y [" +
                std::to_string(y.rows()) + ", " + std::to_string(y.cols()) + "]");
  if (w.row_stride() != K) throw Error("linear: the weight must be contiguous");
  // Residual accumulate is GEMM beta = 1; it composes with a bias but not with an activation
  // (act(xW+b) + y would need the old y kept aside), which no layer of the model needs.
  if (accumulate && ep != Epilogue::None)
    throw Error("linear: accumulate with an activation epilogue is not supported");
  if (M == 0 || N == 0) return;
  const int64_t ldx = x.row_stride(), ldy = y.row_stride();
  const bool skinny = skinny_gemm_applies(M, N, K);
  // A packed weight (runtime/packed_weights.h) runs on the panel kernel at any row count: the
  // loader packs only where that beats sgemm (panel_packing_pays).
  const float* pw = panels;
  // Tiles of 64 output features keep each sgemm call big enough to be efficient; a thread's
  // contiguous range of tiles is one sgemm call.
  constexpr int64_t tile = 64;
  static_assert(tile == kPanelWidth, "a thread's tile range must start on a panel");
  const int64_t tiles = (N + tile - 1) / tile;
  const int threads = pool.size();
  // Small problems stay on one thread (see parallel_inl.h).
  const bool tiny = 2.0 * M * N * K < kMinParallelFlops;
  if (tiny || threads == 1) {
    gemm_block(x.data, ldx, w.data, K, y.data, ldy, M, N, accumulate, skinny, pw);
    epilogue_rows(y.data, ldy, M, N, bias, ep);
    return;
  }
  if (tiles >= threads || M < 16 * threads) {
    pool.parallel_for(tiles, [&](int64_t t0, int64_t t1) {
      const int64_t n0 = t0 * tile, n1 = std::min(N, t1 * tile), nn = n1 - n0;
      gemm_block(x.data, ldx, w.data + n0 * K, K, y.data + n0, ldy, M, nn, accumulate, skinny,
                 pw ? pw + n0 * K : nullptr);  // n0 is a multiple of the panel width
      epilogue_rows(y.data + n0, ldy, M, nn, bias ? bias + n0 : nullptr, ep);
    }, 1);
  } else {
    pool.parallel_for(M, [&](int64_t r0, int64_t r1) {
      gemm_block(x.data + r0 * ldx, ldx, w.data, K, y.data + r0 * ldy, ldy, r1 - r0, N,
                 accumulate, skinny, pw);
      epilogue_rows(y.data + r0 * ldy, ldy, r1 - r0, N, bias, ep);
    }, 16);
  }
}

}  // namespace evla::cpu
