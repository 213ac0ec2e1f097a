#include "serve/deadline.h"

#include <algorithm>

namespace evla::serve {

const char* deadline_outcome_name(DeadlineOutcome o) {
  switch (o) {
    case DeadlineOutcome::Off: return "off";
    case DeadlineOutcome::OnTime: return "on_time";
    case DeadlineOutcome::Late: return "late";
    case DeadlineOutcome::Cheapest: return "cheapest";
    case DeadlineOutcome::Continued: return "continued";
  }
  return "?";
}

DeadlinePlanner::Plan DeadlinePlanner::plan(double remaining_ms, bool have_chunk, bool can_reuse) const {
  if (!enabled() || !have_chunk || !calibrated()) return Plan::Step;
  if (estimate_full_ms() <= remaining_ms) return Plan::Step;
  if (can_reuse && cheapest_flops_ > 0 && estimate_cheapest_ms() <= remaining_ms) return Plan::Cheapest;
  return Plan::Continue;
}

void DeadlinePlanner::observe(double step_ms, double flops, bool reused_backbone) {
  if (!(flops > 0) || !(step_ms >= 0)) return;
  const double rate = step_ms / flops;
  // A slow average: one preempted step does not swing the plan of the next calls.
  ms_per_flop_ = ms_per_flop_ > 0 ? 0.9 * ms_per_flop_ + 0.1 * rate : rate;
  if (reused_backbone) cheapest_flops_ = cheapest_flops_ > 0 ? std::min(cheapest_flops_, flops) : flops;
}

}  // namespace evla::serve
