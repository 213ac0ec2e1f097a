// Linear CKA. Columns are centred over the tokens (column means accumulated in double, so a
// constant column centres to exactly 0), the Gram matrices come from sgemm split over row blocks
// on the pool, and the Frobenius products are accumulated in double.
//   Gram form    (T < D):  CKA = <Kx, Ky> / (||Kx|| ||Ky||),      K = Xc Xc^T   [T, T]
//   feature form (T >= D): CKA = ||Yc^T Xc||^2 / (||Xc^T Xc|| ||Yc^T Yc||)       [D, D]
// Both are the same number (<Kx, Ky>_F = ||Y^T X||_F^2, ||Kx||_F = ||X^T X||_F).
// Scratch layout (floats; the caller's buffer must be 8-byte aligned):
//   [column means: 2D (D doubles)] [Xc: T D] [Yc: T D] [G1: max(T^2, D^2)] [G2: T^2 (Gram form)]
#include <cblas.h>

#include <algorithm>
#include <cmath>
#include <string>

#include "kernels/cpu/activations_inl.h"
#include "kernels/cpu/parallel_inl.h"
#include "kernels/kernel_profile.h"
#include "kernels/kernels.h"
#include "core/error.h"

namespace evla::cpu {
namespace {

// dst [T, D] contiguous = x - column means; means (D doubles) is workspace.
void centre(ThreadPool& pool, const Tensor& x, double* means, float* dst) {
  const int64_t T = x.rows(), D = x.cols();
  // Column sums, split over columns.
  pool.parallel_for(D, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) means[c] = 0.0;
    for (int64_t r = 0; r < T; ++r) {
      const float* xr = x.row(r);
      for (int64_t c = c0; c < c1; ++c) means[c] += xr[c];
    }
    for (int64_t c = c0; c < c1; ++c) means[c] /= static_cast<double>(T);
  }, std::max<int64_t>(16, kMinParallelElems / std::max<int64_t>(T, 1)));
  pool.parallel_for(T, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* xr = x.row(r);
      float* d = dst + r * D;
      for (int64_t c = 0; c < D; ++c)
        d[c] = static_cast<float>(static_cast<double>(xr[c]) - means[c]);
    }
  }, min_rows_for(D));
}

// C [M, N] = op(A) op(B), split over rows of C. transA: A is stored [K, M] (C = A^T B with B
// [K, N]); otherwise A [M, K], B [N, K] (C = A B^T).
void gemm_rows(ThreadPool& pool, bool transA, int64_t M, int64_t N, int64_t K, const float* A,
               const float* B, float* C) {
  const double flops = 2.0 * M * N * K;
  const int64_t min_chunk = flops < kMinParallelFlops ? M : 16;
  pool.parallel_for(M, [&](int64_t r0, int64_t r1) {
    if (transA)
      cblas_sgemm(CblasRowMajor, CblasTrans, CblasNoTrans, static_cast<int>(r1 - r0),
                  static_cast<int>(N), static_cast<int>(K), 1.f, A + r0, static_cast<int>(M), B,
                  static_cast<int>(N), 0.f, C + r0 * N, static_cast<int>(N));
    else
      cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, static_cast<int>(r1 - r0),
                  static_cast<int>(N), static_cast<int>(K), 1.f, A + r0 * K, static_cast<int>(K),
                  B, static_cast<int>(K), 0.f, C + r0 * N, static_cast<int>(N));
  }, min_chunk);
}

double frob(const float* a, int64_t n) { return std::sqrt(dot_double(a, a, n)); }

double ratio(double num, double den) { return den > 0.0 ? num / den : 0.0; }

void check_2d(const Tensor& x, const char* op) {
  if (x.ndim != 2 || x.stride[1] != 1)
    throw Error(std::string(op) + ": expected a 2-D [tokens, width] tensor with contiguous rows");
}

}  // namespace

int64_t linear_cka_scratch(int64_t tokens, int64_t width) {
  const int64_t T = tokens, D = width;
  const int64_t base = 2 * D + 2 * T * D;
  return T < D ? base + 2 * T * T : base + D * D;
}

int64_t centred_gram_scratch(int64_t tokens, int64_t width) { return 2 * width + tokens * width; }

int64_t cka_with_anchor_scratch(int64_t tokens, int64_t width) {
  return 2 * width + tokens * width + tokens * tokens;
}

double linear_cka(ThreadPool& pool, const Tensor& x, const Tensor& y, float* scratch) {
  check_2d(x, "linear_cka");
  check_2d(y, "linear_cka");
  if (x.rows() != y.rows() || x.cols() != y.cols())
    throw Error("linear_cka: X [" + std::to_string(x.rows()) + ", " + std::to_string(x.cols()) +
                "] and Y [" + std::to_string(y.rows()) + ", " + std::to_string(y.cols()) +
                "] differ");
  const int64_t T = x.rows(), D = x.cols();
  KernelScope scope("linear_cka", 4.0 * T * D * std::min(T, D) + (T < D ? 0 : 2.0 * T * D * D), T, D);
  if (T == 0 || D == 0) return 0.0;
  double* means = reinterpret_cast<double*>(scratch);
  float* xc = scratch + 2 * D;
  float* yc = xc + T * D;
  float* g1 = yc + T * D;
  centre(pool, x, means, xc);
  centre(pool, y, means, yc);
  if (T < D) {
    float* g2 = g1 + T * T;
    gemm_rows(pool, false, T, T, D, xc, xc, g1);
    gemm_rows(pool, false, T, T, D, yc, yc, g2);
    const double kxy = dot_double(g1, g2, T * T);
    return ratio(kxy, frob(g1, T * T) * frob(g2, T * T));
  }
  gemm_rows(pool, true, D, D, T, yc, xc, g1);  // Yc^T Xc
  const double sxy = dot_double(g1, g1, D * D);
  gemm_rows(pool, true, D, D, T, xc, xc, g1);
  const double nxx = frob(g1, D * D);
  gemm_rows(pool, true, D, D, T, yc, yc, g1);
  const double nyy = frob(g1, D * D);
  return ratio(sxy, nxx * nyy);
}

void centred_gram(ThreadPool& pool, const Tensor& x, float* gram_out, double* norm_out,
                  float* scratch) {
  check_2d(x, "centred_gram");
  const int64_t T = x.rows(), D = x.cols();
  KernelScope scope("centred_gram", 2.0 * T * T * D, T, D);
  double* means = reinterpret_cast<double*>(scratch);
  float* xc = scratch + 2 * D;
  centre(pool, x, means, xc);
  gemm_rows(pool, false, T, T, D, xc, xc, gram_out);
  *norm_out = frob(gram_out, T * T);
}

double cka_with_anchor(ThreadPool& pool, const Tensor& x, const float* anchor_gram,
                       double anchor_norm, float* scratch) {
  check_2d(x, "cka_with_anchor");
  const int64_t T = x.rows(), D = x.cols();
  KernelScope scope("cka_with_anchor", 2.0 * T * T * D, T, D);
  double* means = reinterpret_cast<double*>(scratch);
  float* xc = scratch + 2 * D;
  float* g = xc + T * D;
  centre(pool, x, means, xc);
  gemm_rows(pool, false, T, T, D, xc, xc, g);
  const double kxy = dot_double(anchor_gram, g, T * T);
  return ratio(kxy, anchor_norm * frob(g, T * T));
}

}  // namespace evla::cpu
