#include "scheduler/aligned_noise.h"

#include <algorithm>
#include <cstring>
#include <string>

#include "core/error.h"
#include "core/noise.h"

namespace evla::sched {

AlignedNoise::AlignedNoise(int horizon, int action_dim, float scale)
    : K_(horizon), A_(action_dim), scale_(scale), x0_(size_t(horizon) * action_dim, 0.f), next_row_(horizon) {}

void AlignedNoise::begin(uint64_t seed, std::span<const float> x0) {
  if (x0.size() != x0_.size())
    throw Error("aligned noise: x^0 has " + std::to_string(x0.size()) + " values, expected horizon x action_dim = " +
                std::to_string(x0_.size()));
  std::copy(x0.begin(), x0.end(), x0_.begin());
  seed_ = seed;
  next_row_ = K_;
}

void AlignedNoise::advance(int rows) {
  if (rows < 0) throw Error("aligned noise: rows must be >= 0, not " + std::to_string(rows));
  const int keep = std::max(0, K_ - rows);
  float* x = x0_.data();
  if (keep > 0) std::memmove(x, x + size_t(rows) * A_, size_t(keep) * A_ * sizeof(float));
  // Rows the stream skipped over (rows > K) are never used; the tail continues the stream.
  next_row_ += std::max(0, rows - K_);
  for (int r = keep; r < K_; ++r) {
    float* row = x + size_t(r) * A_;
    fill_normal_row(seed_, next_row_++, row, A_);
    if (scale_ != 1.f)
      for (int j = 0; j < A_; ++j) row[j] *= scale_;
  }
}

}  // namespace evla::sched
