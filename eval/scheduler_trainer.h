// Two-stage Maskable PPO training of the learned scheduler on closed-loop simulator rollouts with
// the frozen VLA (docs/SCHEDULER.md, "Learned scheduler and Maskable PPO"): the episodes, rollouts
// and updates; the rewards are scheduler/ppo/rewards.h.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "scheduler/compute_ladder.h"
#include "scheduler/ladder_spec.h"
#include "scheduler/ppo/maskable_ppo.h"
#include "scheduler/ppo/rewards.h"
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
  sched::RewardWeights reward_weights() const {
    return {stage, lambda_c, lambda_b, lambda_h, lambda_r, reward_per_tick, execute_actions};
  }
};

struct TrainerReport {
  int iterations = 0;
  double last_success = 0, last_speedup = 0, last_return = 0;
};

TrainerReport train_scheduler(const TrainerOptions& o);

// r_succ of `task` under spec ("stack=3,move_near=2", as --r-succ-task): the task's value if the
// spec names it, else base. Throws naming the entry for an unknown task, a value that is not a
// finite number >= 0, or a task given twice.
float task_success_reward(const std::string& spec, sim::TaskId task, float base);

}  // namespace evla::eval
