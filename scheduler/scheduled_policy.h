// A Policy driven by a ComputeLadder: the scheduler's hooks attached, its per-step bookkeeping
// done around Policy::step.
#pragma once
#include "runtime/policy.h"
#include "scheduler/aligned_noise.h"
#include "scheduler/compute_ladder.h"

namespace evla::sched {

class ScheduledPolicy {
 public:
  ScheduledPolicy(Policy& policy, SchedulingPolicy& scheduler, LadderOptions opt = {})
      : policy_(policy),
        ladder_(policy.model(), scheduler, opt),
        noise_(policy.model().config().head.horizon, policy.model().config().head.action_dim, policy.noise_scale()) {
    noise_.begin(0, policy.noise());
  }
  ~ScheduledPolicy() { policy_.set_hooks(nullptr); }

  void reset(uint64_t seed, int max_steps) {
    policy_.reset(seed);
    noise_.begin(seed, policy_.noise());
    ladder_.begin_episode(seed, max_steps);
  }
  void step(const Observation& obs, ActionChunk& out) {
    // Aligned head reuse: x^0 follows the executed actions, as the cached deltas do.
    if (const int s = ladder_.options().head_shift; s > 0 && ladder_.calls() > 0) {
      noise_.advance(s);
      policy_.set_noise(noise_.x0());
    }
    ladder_.begin_step(obs.state, obs.images);
    policy_.set_hooks(&ladder_);
    policy_.step(obs, out);
    ladder_.end_step(out);
  }
  const StepRecord& record() const { return ladder_.record(); }
  ComputeLadder& ladder() { return ladder_; }
  Policy& policy() { return policy_; }

 private:
  Policy& policy_;
  ComputeLadder ladder_;
  AlignedNoise noise_;
};

}  // namespace evla::sched
