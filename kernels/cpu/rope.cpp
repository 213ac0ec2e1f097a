// RoPE, rotate-half form, in place. The angles p * theta_j are the same for every head of a row,
// so each row computes its cos/sin once (into stack arrays) and rotates all heads with them.
// No table and no allocation: a thread's first row gets exact double-precision sin/cos; the
// following rows advance the angle by theta_j with the double-precision rotation recurrence
// (error ~1e-16 per step), re-anchored with exact sin/cos every kReanchor rows.
#include <cmath>
#include <string>

#include "kernels/cpu/parallel_inl.h"
#include "kernels/kernel_profile.h"
#include "kernels/kernels.h"
#include "core/error.h"

namespace evla::cpu {
namespace {
constexpr int kMaxHalf = 512;    // head_dim <= 1024
constexpr int kReanchor = 32;
}  // namespace

void rope(ThreadPool& pool, Tensor& x, int heads, int head_dim, float theta, int pos0) {
  KernelScope scope("rope", 0, x.rows(), heads, head_dim);
  if (head_dim <= 0 || head_dim % 2 != 0 || head_dim / 2 > kMaxHalf)
    throw Error("rope: head_dim " + std::to_string(head_dim) + " must be even and <= " +
                std::to_string(2 * kMaxHalf));
  if (x.cols() != int64_t{heads} * head_dim)
    throw Error("rope: x has " + std::to_string(x.cols()) + " columns, expected heads*head_dim = " +
                std::to_string(int64_t{heads} * head_dim));
  const int half = head_dim / 2;
  const double log_theta = std::log(static_cast<double>(theta));
  pool.parallel_for(x.rows(), [&](int64_t r0, int64_t r1) {
    double inv_freq[kMaxHalf], step_c[kMaxHalf], step_s[kMaxHalf], c[kMaxHalf], s[kMaxHalf];
    alignas(64) float cf[kMaxHalf], sf[kMaxHalf];
    for (int j = 0; j < half; ++j) {
      inv_freq[j] = std::exp(-(2.0 * j / head_dim) * log_theta);
      step_c[j] = std::cos(inv_freq[j]);
      step_s[j] = std::sin(inv_freq[j]);
    }
    for (int64_t r = r0; r < r1; ++r) {
      const double p = static_cast<double>(pos0 + r);
      if ((r - r0) % kReanchor == 0) {
        for (int j = 0; j < half; ++j) {
          c[j] = std::cos(p * inv_freq[j]);
          s[j] = std::sin(p * inv_freq[j]);
        }
      } else {
        for (int j = 0; j < half; ++j) {
          const double cn = c[j] * step_c[j] - s[j] * step_s[j];
          s[j] = s[j] * step_c[j] + c[j] * step_s[j];
          c[j] = cn;
        }
      }
      for (int j = 0; j < half; ++j) {
        cf[j] = static_cast<float>(c[j]);
        sf[j] = static_cast<float>(s[j]);
      }
      float* row = x.row(r);
      for (int h = 0; h < heads; ++h) {
        float* a = row + int64_t{h} * head_dim;
        float* b = a + half;
        for (int j = 0; j < half; ++j) {
          const float x1 = a[j], x2 = b[j];
          a[j] = x1 * cf[j] - x2 * sf[j];
          b[j] = x2 * cf[j] + x1 * sf[j];
        }
      }
    }
  }, min_rows_for(x.cols()));
}

}  // namespace evla::cpu
