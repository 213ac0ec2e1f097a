// `evla sim`: run many episodes of one or all tasks with an agent, write metrics, frames, contact
// sheets and (optionally) recordings, print a progress line and a success summary.
#pragma once
#include <cstdint>
#include <cstdio>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "sim/agent.h"
#include "sim/runner.h"
#include "sim/tasks.h"

namespace evla::sim {

struct BatchOptions {
  std::string task = "all";          // a task name or "all"
  std::string policy = "expert";
  std::string variant = "visual_matching";
  int episodes = 10;                 // per task
  int64_t seed = 0;                  // episode i uses seed + i
  std::string out = "sim_out";
  std::string json;                  // summary file ("" = none)
  bool record = false;               // NPY recordings of every episode
  bool wrist_camera = false;
  int image_size = 64;
  int execute_actions = 8;
  double action_noise_m = 0;         // RunnerOptions::action_noise_m (DART demonstrations)
  std::string latency = "none";       // none | measured | flops | fixed
  double latency_ms = 72;             // for --latency fixed
  std::string profile = "robot-72ms";
  double full_step_flops = 0;        // for --latency flops (0: 1, the expert has no FLOPs)
  int frame_episodes = 2;            // episodes per task whose PNG frames are written
  int max_ticks = 0;                 // 0: the task's step limit
  bool quiet = false;
  // Non-expert policies come from here (tools/ wires the runtime's policy); null -> "expert" only.
  std::function<std::unique_ptr<Agent>(const Env&)> make_agent;
};

struct TaskSummary {
  std::string task;
  int episodes = 0, successes = 0;
  double success_rate = 0, wilson_low = 0, wilson_high = 0;
  double mean_steps = 0, mean_sim_time_s = 0, mean_calls = 0, total_flops = 0, latency_mean_s = 0;
  int perturbed = 0;  // episodes whose perturbation happened (variant perturbed)
  std::vector<uint64_t> failed_seeds;
};

struct BatchSummary {
  std::vector<TaskSummary> tasks;
  TaskSummary overall;
  std::string json() const;
};

// 95% Wilson score interval for k successes in n trials.
void wilson_interval(int k, int n, double& lo, double& hi);
// Validates every option (throws SimError with a clear message) before anything runs.
void validate(const BatchOptions& o);
BatchSummary run_batch(const BatchOptions& o, std::FILE* progress = stderr, std::FILE* report = stdout);

}  // namespace evla::sim
