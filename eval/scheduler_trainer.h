// Two-stage Maskable PPO training of the learned scheduler on closed-loop simulator rollouts with
// the frozen VLA (docs/SCHEDULER.md, "Learned scheduler and Maskable PPO"). Rewards per decision:
//   stage 1: r = -lambda_C FLOPs_t/FLOPs_full - lambda_B |lB - teacher_B|/4 - lambda_H |lH - teacher_H|/2
//              - lambda_R k(lB)/3, plus r_succ at the episode's last decision if the task succeeded;
//   stage 2: the same without the two teacher terms.
// With reward_per_tick every term except r_succ is multiplied by execute_actions / 8: the penalties
// then sum per simulated 0.8 s, not per call, so their total against r_succ does not grow with
// the call rate (at the default cadence of 8 nothing changes).
// The teacher is the threshold rule (scheduler/policies.h).
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "scheduler/compute_ladder.h"
#include "scheduler/ladder_spec.h"
#include "scheduler/ppo/maskable_ppo.h"
#include "sim/tasks.h"

namespace evla::eval {

struct TrainerOptions {
  std::string model, out = "scheduler.safetensors", init, resume, log;
  std::string tasks = "all", variant = "visual_matching", latency = "flops", profile = "robot-72ms";
  std::string obs = "cka,speed,progress";
  std::string init_add_obs;  // with init: inputs added to the init network, their weights zero
  std::string r_succ_task;   // "stack=3,move_near=2": r_succ of those tasks (others r_succ)
  std::string ensemble = "none";     // sim::parse_ensemble
  sched::LadderSpec ladder;          // the ladder the scheduler is trained under
  bool reward_per_tick = false;
  std::string teacher;  // stage-1 teacher's threshold parameters ("rho1=...,trans_fresh=..."; "" = defaults)
  int stage = 1, iterations = 20, eval_every = 5, eval_episodes = 2, threads = 0, execute_actions = 8, hidden = 64;
  int64_t seed = 1000000;  // training seeds (disjoint from evaluation seeds 0..99999)
  float r_succ = 1.f, lambda_c = 0.02f, lambda_b = 0.01f, lambda_h = 0.01f, lambda_r = 0.002f;
  sched::PpoConfig ppo;
  bool quiet = false;
};

struct TrainerReport {
  int iterations = 0;
  double last_success = 0, last_speedup = 0, last_return = 0;
};

TrainerReport train_scheduler(const TrainerOptions& o);

// The reward of one sampled decision (the formulas above, without r_succ): r.decision and r.flops
// from the step's record, `teacher` the threshold rule's levels on r.xi, `full_flops` the task's
// full-step FLOPs. Stage 2 (o.stage) leaves out the teacher terms.
float decision_reward(const TrainerOptions& o, const sched::StepRecord& r, const sched::Decision& teacher,
                      double full_flops);
// Closes an episode whose decisions are buffer[first..]: adds r_succ to its last decision's reward
// if it succeeded and marks that decision done (GAE neither bootstraps nor carries past it).
// Nothing when the episode sampled no decision.
void end_episode(std::vector<sched::Transition>& buffer, size_t first, bool success, float r_succ);
// r_succ of `task` under spec ("stack=3,move_near=2", as --r-succ-task): the task's value if the
// spec names it, else base. Throws naming the entry for an unknown task, a value that is not a
// finite number >= 0, or a task given twice.
float task_success_reward(const std::string& spec, sim::TaskId task, float base);

}  // namespace evla::eval
