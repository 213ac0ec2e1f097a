// Closed-loop episode runner with the policy's latency in the loop.
//
// Timeline of one agent call at simulated time t: the observation is rendered at t; the agent returns
// a chunk; its latency L (0, measured wall time, or FLOPs / device throughput) passes in simulated
// time while the previous chunk keeps executing from where it was (holding still once it runs out);
// at t + L the new chunk replaces it and its first `execute_actions` actions run (one control tick,
// 100 ms, each); then the next call happens. So `execute_actions` is the cadence: one call every k
// ticks. With an ensemble (RunnerOptions::ensemble) the new chunk does not replace the old ones:
// each tick executes the weighted mean of every stored chunk's prediction for it
// (sim/action_ensemble.h), the ticks counted from the episode's start.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "sim/action_ensemble.h"
#include "sim/agent.h"
#include "sim/tasks.h"

namespace evla::sim {

enum class LatencyMode { None, Measured, Flops, Fixed };
// "none" | "measured" | "flops" | "fixed" (RunnerOptions::fixed_latency_s per call, for any agent)
LatencyMode parse_latency_mode(const std::string& s);
std::string latency_mode_name(LatencyMode m);

// Deterministic latency model: a full control step of `full_step_flops` FLOPs takes
// `seconds_per_full_step` on this device, so latency = flops * seconds_per_full_step / full_step_flops.
struct DeviceProfile {
  std::string name;
  double seconds_per_full_step = 0.072;
  double full_step_flops = 1.0;  // set by the caller from the model's full-step FLOPs
  double throughput() const { return full_step_flops / seconds_per_full_step; }  // FLOP/s
};
// Named profiles: "robot-72ms" (default, the paper's real robot), "robot-36ms", "robot-144ms", and any
// "<N>ms" (e.g. "50ms"). Throws SimError for an unknown name.
DeviceProfile device_profile(const std::string& name, double full_step_flops);
std::vector<std::string> device_profile_names();

struct RunnerOptions {
  int execute_actions = 8;  // actions of each chunk executed before the next call (default 8 of 16)
  // Closed-loop gripper decisions: a chunk stops before its first gripper change after index 0
  // (open <-> closed across 0.5) and the next call decides that change from a fresh observation;
  // the arm holds still while that call runs. A change at index 0 was decided from the current
  // observation and executes. Off: every chunk runs its first `execute_actions` actions.
  bool replan_on_grip = false;
  // Temporal ensembling of overlapping chunks (none: each chunk replaces the last, as above).
  // Excludes replan_on_grip.
  EnsembleOptions ensemble;
  LatencyMode latency = LatencyMode::None;
  double fixed_latency_s = 0.072;  // for LatencyMode::Fixed
  DeviceProfile profile = device_profile("robot-72ms", 1.0);
  bool record_steps = false;   // keep per-call records (observation images, state, chunk)
  bool record_images = false;  // copy images into the records (for recording)
  // With record_steps: also record every tick inside an executing chunk, with Agent::label()'s
  // chunk (DAgger labels at the states between the learner's calls, 8x the samples at 8 actions per
  // call). Only the labeller is asked; the learner's calls, and so the episode, stay the same.
  bool label_every_tick = false;
  int max_ticks = 0;           // 0: the task's step limit
  // Demonstrations with noise injection (DART, Laskey et al. 2017): Gaussian noise of this
  // standard deviation (metres per tick) is added to the translation of every *executed* action;
  // the recorded chunks stay the agent's clean output, so the data holds corrections from states
  // off the agent's own path. Deterministic per episode seed. 0: off.
  double action_noise_m = 0;
};

struct StepRecord {
  double time_s = 0;      // simulated time of the observation
  double latency_s = 0;   // simulated latency applied
  double wall_s = 0;      // measured compute
  double flops = 0;
  std::vector<float> state;   // kStateDim
  std::vector<float> chunk;   // horizon x kActionDim
  std::vector<float> action;  // the first executed action of the chunk (kActionDim)
  std::vector<uint8_t> image; // front camera (when record_images)
  std::vector<uint8_t> wrist; // wrist camera (when record_images and enabled)
};

struct EpisodeResult {
  std::string task, variant;
  uint64_t seed = 0;
  bool success = false;
  int ticks = 0;            // control ticks of simulated time
  int calls = 0;            // agent calls
  double sim_time_s = 0;
  double total_flops = 0;
  double latency_mean_s = 0, latency_p50_s = 0, latency_p95_s = 0, latency_max_s = 0;
  double wall_mean_s = 0;
  double control_hz = 0;    // agent calls per simulated second
  std::vector<StepRecord> steps;
};

// With RunnerOptions::replan_on_grip: how many of a chunk's first `exec` actions run before its first
// gripper change after index 0 (exec when there is none).
int actions_before_grip_change(const float* chunk, int exec);

// Runs one episode: env.reset(seed), agent.reset(seed), loop until success or the step limit.
EpisodeResult run_episode(Env& env, Agent& agent, uint64_t seed, const RunnerOptions& opt);

}  // namespace evla::sim
