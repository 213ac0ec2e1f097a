// Row norms: RMSNorm, LayerNorm (affine or not) and the fused adaLN modulation. One row per
// iteration, rows split over the pool; statistics in float with lane-split sums (two passes for
// LayerNorm: mean, then the variance of the centred row, which stays accurate for rows with a
// large mean). Outputs may alias inputs: each row is read completely before it is written.
#include <cmath>
#include <string>

#include "kernels/cpu/activations_inl.h"
#include "kernels/cpu/parallel_inl.h"
#include "kernels/kernel_profile.h"
#include "kernels/kernels.h"
#include "core/error.h"

namespace evla::cpu {
namespace {

void check_same(const Tensor& x, const Tensor& y, const char* op) {
  if (x.rows() != y.rows() || x.cols() != y.cols())
    throw Error(std::string(op) + ": x [" + std::to_string(x.rows()) + ", " +
                std::to_string(x.cols()) + "] and y [" + std::to_string(y.rows()) + ", " +
                std::to_string(y.cols()) + "] differ");
}


}  // namespace

void rmsnorm(ThreadPool& pool, const Tensor& x, const float* w, float eps, Tensor& y) {
  KernelScope scope("rmsnorm", 0, x.rows(), x.cols());
  check_same(x, y, "rmsnorm");
  const int64_t n = x.cols();
  pool.parallel_for(x.rows(), [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* xr = x.row(r);
      float* yr = y.row(r);
      const float ms = lane_sum_sq_centred(xr, n, 0.f) / static_cast<float>(n);
      const float inv = 1.f / std::sqrt(ms + eps);
      for (int64_t j = 0; j < n; ++j) yr[j] = xr[j] * inv * w[j];
    }
  }, min_rows_for(n));
}

void layernorm(ThreadPool& pool, const Tensor& x, const float* w, const float* b, float eps,
               Tensor& y) {
  KernelScope scope("layernorm", 0, x.rows(), x.cols());
  check_same(x, y, "layernorm");
  const int64_t n = x.cols();
  pool.parallel_for(x.rows(), [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* xr = x.row(r);
      float* yr = y.row(r);
      const float mean = lane_sum(xr, n) / static_cast<float>(n);
      const float var = lane_sum_sq_centred(xr, n, mean) / static_cast<float>(n);
      const float inv = 1.f / std::sqrt(var + eps);
      if (w && b) {
        for (int64_t j = 0; j < n; ++j) yr[j] = (xr[j] - mean) * inv * w[j] + b[j];
      } else if (w) {
        for (int64_t j = 0; j < n; ++j) yr[j] = (xr[j] - mean) * inv * w[j];
      } else if (b) {
        for (int64_t j = 0; j < n; ++j) yr[j] = (xr[j] - mean) * inv + b[j];
      } else {
        for (int64_t j = 0; j < n; ++j) yr[j] = (xr[j] - mean) * inv;
      }
    }
  }, min_rows_for(n));
}

void adaln_modulate(ThreadPool& pool, const Tensor& x, const float* shift, const float* scale,
                    float eps, Tensor& y) {
  KernelScope scope("adaln_modulate", 0, x.rows(), x.cols());
  check_same(x, y, "adaln_modulate");
  const int64_t n = x.cols();
  pool.parallel_for(x.rows(), [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* xr = x.row(r);
      float* yr = y.row(r);
      const float mean = lane_sum(xr, n) / static_cast<float>(n);
      const float var = lane_sum_sq_centred(xr, n, mean) / static_cast<float>(n);
      const float inv = 1.f / std::sqrt(var + eps);
      for (int64_t j = 0; j < n; ++j) yr[j] = (xr[j] - mean) * inv * (1.f + scale[j]) + shift[j];
    }
  }, min_rows_for(n));
}

}  // namespace evla::cpu
