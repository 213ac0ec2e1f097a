#include "scheduler/signals.h"

#include <algorithm>
#include <cmath>
#include <utility>

#include "kernels/kernels.h"

namespace evla::sched {

bool MotionSignals::update(std::span<const float> state, Signals& out) {
  const int need = std::max({layout_.pos + 3, layout_.rot + 3, layout_.grip + 1});
  if (static_cast<int>(state.size()) < need || need > 8) return false;
  float cur[8] = {};
  for (int i = 0; i < need; ++i) cur[i] = state[i];
  for (int i = 0; i < need; ++i)
    if (!std::isfinite(cur[i])) {
      // A non-finite state gives non-finite speeds (the ladder forces full compute) and is not
      // kept as the previous state, so the next valid step measures against the last valid one.
      out.v_trans = out.v_rot = out.v_grip = NAN;
      return true;
    }
  if (!have_prev_) {
    out.v_trans = out.v_rot = out.v_grip = 0.f;
  } else {
    double t2 = 0, r2 = 0;
    for (int k = 0; k < 3; ++k) {
      double d = cur[layout_.pos + k] - prev_[layout_.pos + k];
      t2 += d * d;
      double a = cur[layout_.rot + k] - prev_[layout_.rot + k];
      a = std::remainder(a, 2 * M_PI);
      r2 += a * a;
    }
    out.v_trans = static_cast<float>(std::sqrt(t2) / layout_.trans_ref);
    out.v_rot = static_cast<float>(std::sqrt(r2) / layout_.rot_ref);
    out.v_grip = std::fabs(cur[layout_.grip] - prev_[layout_.grip]) / layout_.grip_ref;
  }
  std::copy(cur, cur + 8, prev_);
  have_prev_ = true;
  return true;
}

}  // namespace evla::sched
