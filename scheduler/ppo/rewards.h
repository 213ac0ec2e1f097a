// The learned scheduler's rewards (docs/SCHEDULER.md, "Learned scheduler and Maskable PPO"), per
// sampled decision:
//   stage 1: r = -lambda_C FLOPs_t/FLOPs_full - lambda_B |lB - teacher_B|/4 - lambda_H |lH - teacher_H|/2
//              - lambda_R k(lB)/3, plus r_succ at the episode's last decision if the task succeeded;
//   stage 2: the same without the two teacher terms.
// With per_tick every term except r_succ is multiplied by execute_actions / 8: the penalties
// then sum per simulated 0.8 s, not per call, so their total against r_succ does not grow with
// the call rate (at the default cadence of 8 nothing changes). The teacher is the threshold rule
// (scheduler/policies.h).
#pragma once
#include <cstddef>
#include <vector>

#include "scheduler/compute_ladder.h"
#include "scheduler/ppo/maskable_ppo.h"

namespace evla::sched {

struct RewardWeights {
  int stage = 1;
  float lambda_c = 0.02f, lambda_b = 0.01f, lambda_h = 0.01f, lambda_r = 0.002f;
  bool per_tick = false;
  int execute_actions = 8;
};

// The reward of one sampled decision (the formulas above, without r_succ): r.decision and r.flops
// from the step's record, `teacher` the threshold rule's levels on r.xi, `full_flops` the task's
// full-step FLOPs. Stage 2 leaves out the teacher terms.
float decision_reward(const RewardWeights& w, const StepRecord& r, const Decision& teacher, double full_flops);
// Closes an episode whose decisions are buffer[first..]: adds r_succ to its last decision's reward
// if it succeeded and marks that decision done (GAE neither bootstraps nor carries past it).
// Nothing when the episode sampled no decision.
void end_episode(std::vector<Transition>& buffer, size_t first, bool success, float r_succ);

}  // namespace evla::sched
