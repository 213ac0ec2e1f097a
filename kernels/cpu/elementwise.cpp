// Elementwise kernels: activations, residual adds, the two denoising updates and the timestep
// embedding. Plain loops over contiguous floats (auto-vectorised); they are memory-bound and
// small in this model, so they run on the calling thread.
#include <cmath>
#include <string>

#include "kernels/cpu/activations_inl.h"
#include "kernels/kernel_profile.h"
#include "kernels/kernels.h"
#include "core/error.h"

namespace evla::cpu {

void gelu_tanh(float* x, int64_t n) {
  KernelScope scope("gelu_tanh", 0, n);
  gelu_tanh_inplace(x, n);
}
void silu(float* x, int64_t n) {
  KernelScope scope("silu", 0, n);
  silu_inplace(x, n);
}

void gated_residual(Tensor& x, const Tensor& y, const float* gate) {
  KernelScope scope("gated_residual", 0, x.rows(), x.cols());
  if (x.rows() != y.rows() || x.cols() != y.cols())
    throw Error("gated_residual: x [" + std::to_string(x.rows()) + ", " +
                std::to_string(x.cols()) + "] and y [" + std::to_string(y.rows()) + ", " +
                std::to_string(y.cols()) + "] differ");
  const int64_t n = x.cols();
  for (int64_t r = 0; r < x.rows(); ++r) {
    float* xr = x.row(r);
    const float* yr = y.row(r);
    for (int64_t j = 0; j < n; ++j) xr[j] += gate[j] * yr[j];
  }
}

void add(const float* a, const float* b, float* y, int64_t n) {
  KernelScope scope("add", 0, n);
  for (int64_t i = 0; i < n; ++i) y[i] = a[i] + b[i];
}

void euler_step(float* x, const float* v, float dt, int64_t n) {
  KernelScope scope("euler_step", 0, n);
  for (int64_t i = 0; i < n; ++i) x[i] += dt * v[i];
}

void ddim_step(float* x, const float* eps, float alpha_bar, float alpha_bar_prev, float clip,
               int64_t n) {
  KernelScope scope("ddim_step", 0, n);
  if (!(alpha_bar > 0.f) || alpha_bar > 1.f || !(alpha_bar_prev > 0.f) || alpha_bar_prev > 1.f)
    throw Error("ddim_step: alpha_bar " + std::to_string(alpha_bar) + " and alpha_bar_prev " +
                std::to_string(alpha_bar_prev) + " must be in (0, 1]");
  // Coefficients in double, applied in float.
  const double a = alpha_bar, ap = alpha_bar_prev;
  const float inv_sa = static_cast<float>(1.0 / std::sqrt(a));
  const float s1a = static_cast<float>(std::sqrt(1.0 - a));
  const float sap = static_cast<float>(std::sqrt(ap));
  const float s1ap = static_cast<float>(std::sqrt(1.0 - ap));
  if (clip > 0.f) {
    for (int64_t i = 0; i < n; ++i) {
      float x0 = (x[i] - s1a * eps[i]) * inv_sa;
      x0 = std::min(std::max(x0, -clip), clip);
      x[i] = sap * x0 + s1ap * eps[i];
    }
  } else {
    for (int64_t i = 0; i < n; ++i) {
      const float x0 = (x[i] - s1a * eps[i]) * inv_sa;
      x[i] = sap * x0 + s1ap * eps[i];
    }
  }
}

void timestep_embedding(float t, int dim, float* out) {
  KernelScope scope("timestep_embedding", 0, dim);
  if (dim <= 0 || dim % 2 != 0)
    throw Error("timestep_embedding: dim " + std::to_string(dim) + " must be even and positive");
  const int half = dim / 2;
  const double k = -std::log(10000.0) / half;
  for (int j = 0; j < half; ++j) {
    const double a = static_cast<double>(t) * std::exp(k * j);
    out[j] = static_cast<float>(std::cos(a));
    out[half + j] = static_cast<float>(std::sin(a));
  }
}

}  // namespace evla::cpu
