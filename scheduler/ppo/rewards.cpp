#include "scheduler/ppo/rewards.h"

#include <cstdlib>

namespace evla::sched {

float decision_reward(const RewardWeights& w, const StepRecord& r, const Decision& teacher, double full_flops) {
  float rew = -w.lambda_c * static_cast<float>(r.flops / full_flops) - w.lambda_r * reuse_horizon(r.decision.backbone) / 3.f;
  if (w.stage == 1)
    rew -= w.lambda_b * std::abs(r.decision.backbone - teacher.backbone) / 4.f +
           w.lambda_h * std::abs(r.decision.head - teacher.head) / 2.f;
  return w.per_tick ? rew * static_cast<float>(w.execute_actions) / 8.f : rew;
}

void end_episode(std::vector<Transition>& buffer, size_t first, bool success, float r_succ) {
  if (buffer.size() <= first) return;  // no decision was sampled in this episode
  buffer.back().reward += success ? r_succ : 0.f;
  buffer.back().done = true;
}

}  // namespace evla::sched
