#include "runtime/cpu_ops.h"

#include <cmath>
#include <cstring>

namespace evla {

void CpuOps::copy(const Mat& src, const Mat& dst) {
  const size_t bytes = size_t(dst.cols()) * sizeof(float);
  const bool broadcast = src.rows() == 1;
  for (int64_t r = 0; r < dst.rows(); ++r) std::memcpy(dst.row(r), src.row(broadcast ? 0 : r), bytes);
}

void CpuOps::add(const Mat& a, const Mat& b, const Mat& y) {
  if (a.contiguous() && b.contiguous() && y.contiguous()) {
    cpu::add(a.data, b.data, y.data, y.numel());
    return;
  }
  for (int64_t r = 0; r < y.rows(); ++r) cpu::add(a.row(r), b.row(r), y.row(r), y.cols());
}

void CpuOps::axpy(const Mat& a, const Mat& b, float s, const Mat& y) {
  for (int64_t r = 0; r < y.rows(); ++r) {
    const float *pa = a.row(r), *pb = b.row(r);
    float* py = y.row(r);
    for (int64_t j = 0; j < y.cols(); ++j) py[j] = pa[j] + s * pb[j];
  }
}

void CpuOps::count_nonfinite(const Mat& x, const Mat& out) {
  int64_t n = 0;
  for (int64_t r = 0; r < x.rows(); ++r) {
    const float* p = x.row(r);
    for (int64_t j = 0; j < x.cols(); ++j) n += !std::isfinite(p[j]);
  }
  out.data[0] = static_cast<float>(n);
}

void CpuOps::centred_gram(const Mat& x, const Mat& gram, const Mat& norm, const Mat& scratch) {
  double n = 0;
  cpu::centred_gram(pool_, x, gram.data, &n, scratch.data);
  std::memcpy(norm.data, &n, sizeof n);
}

// The Gram of x is `gram` (just computed by centred_gram): rho = <K, K_anchor>_F / (||K|| ||K_anchor||).
void CpuOps::cka_with_anchor(const Mat& x, const Mat& gram, const Mat& norm, const Mat& anchor_gram,
                             const Mat& anchor_norm, const Mat&, const Mat& out) {
  const int64_t n = x.rows() * x.rows();
  double dot = 0, nx = 0, na = 0;
  for (int64_t i = 0; i < n; ++i) dot += double(gram.data[i]) * anchor_gram.data[i];
  std::memcpy(&nx, norm.data, sizeof nx);
  std::memcpy(&na, anchor_norm.data, sizeof na);
  const double den = nx * na;
  out.data[0] = static_cast<float>(den > 0 ? dot / den : 0.0);
}

void CpuOps::mean_rows(const Mat& x, const Mat& out) {
  const int64_t D = x.cols(), T = x.rows();
  std::memset(out.data, 0, size_t(D) * sizeof(float));
  for (int64_t r = 0; r < T; ++r) cpu::add(out.data, x.row(r), out.data, D);
  const float inv = 1.f / static_cast<float>(T);
  for (int64_t j = 0; j < D; ++j) out.data[j] *= inv;
}

void CpuOps::guidance(const Mat& eps_c, const Mat& eps_n, float scale, const Mat&) {
  const int64_t n = eps_c.numel();
  for (int64_t i = 0; i < n; ++i) eps_c.data[i] = eps_n.data[i] + scale * (eps_c.data[i] - eps_n.data[i]);
}

}  // namespace evla
