#include "scheduler/plan_change.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include "core/error.h"

namespace evla::sched {

PlanChange::PlanChange(int horizon, int action_dim, int executed_shift, PlanLayout layout)
    : K_(horizon), A_(action_dim), shift_(executed_shift), layout_(layout),
      prev_(static_cast<size_t>(std::max(0, horizon)) * std::max(0, action_dim)) {
  if (horizon < 1 || action_dim < 1)
    throw Error("plan change: the chunk must be at least 1 x 1, not " + std::to_string(horizon) + " x " +
                std::to_string(action_dim));
  if (executed_shift < 0) throw Error("plan change: the executed shift must be >= 0, not " + std::to_string(executed_shift));
}

void PlanChange::reset() {
  have_prev_ = false;
  trans_ = grip_ = 0.f;
}

double PlanChange::flops() const {
  const int n = std::max(0, K_ - shift_);
  return 12.0 * n;  // 3 differences, 3 accumulations, the norm; the gripper difference
}

void PlanChange::update(const ActionChunk& chunk, bool fresh) {
  if (chunk.horizon != K_ || chunk.action_dim != A_ || chunk.data.size() != prev_.size())
    throw Error("plan change: a " + std::to_string(chunk.horizon) + " x " + std::to_string(chunk.action_dim) +
                " chunk, not the model's " + std::to_string(K_) + " x " + std::to_string(A_));
  const bool finite = std::all_of(chunk.data.begin(), chunk.data.end(), [](float v) { return std::isfinite(v); });
  if (!finite) {
    trans_ = grip_ = std::numeric_limits<float>::quiet_NaN();
    have_prev_ = false;
    return;
  }
  const int n = K_ - shift_;
  if (fresh && have_prev_ && shift_ > 0 && n > 0) {
    const int dims = std::clamp(A_ - layout_.trans, 0, 3);
    double cum[3] = {0, 0, 0}, worst = 0, grip = 0;
    for (int k = 0; k < n; ++k) {
      const float* c = chunk.data.data() + static_cast<size_t>(k) * A_;
      const float* p = prev_.data() + static_cast<size_t>(k + shift_) * A_;
      double sq = 0;
      for (int d = 0; d < dims; ++d) {
        cum[d] += double(c[layout_.trans + d]) - p[layout_.trans + d];
        sq += cum[d] * cum[d];
      }
      worst = std::max(worst, sq);
      if (layout_.grip < A_) grip = std::max(grip, std::fabs(double(c[layout_.grip]) - p[layout_.grip]));
    }
    trans_ = static_cast<float>(std::sqrt(worst) / layout_.trans_ref);
    grip_ = static_cast<float>(grip);
  } else if (!have_prev_) {
    trans_ = grip_ = 0.f;
  }
  std::copy(chunk.data.begin(), chunk.data.end(), prev_.begin());
  have_prev_ = true;
}

}  // namespace evla::sched
