// The runtime's policy as a simulator agent (sim::Agent), optionally driven by a scheduler, with
// the per-call statistics an evaluation reports: levels, FLOPs, wall time, and the deviation of
// the chunk from full compute on the same observation (a shadow full-compute policy).
#pragma once
#include <array>
#include <chrono>
#include <functional>
#include <memory>
#include <vector>

#include "runtime/policy.h"
#include "scheduler/scheduled_policy.h"
#include "eval/eval_agent.h"
#include "sim/tasks.h"

namespace evla::eval {

// The simulator environment a model needs for a task: its image size, and the wrist camera when it
// has two cameras (or when `wrist` asks for it). Throws evla::Error for a non-square image.
sim::EnvConfig env_config_for(const ModelConfig& c, sim::TaskId task, const std::string& variant, bool wrist = false);

class PolicyAgent : public EvalAgent {
 public:
  // scheduler may be null (full compute, no hooks). shadow: a second policy of the same model run
  // at full compute for the deviation metric (may be null).
  PolicyAgent(Policy& policy, sched::SchedulingPolicy* scheduler, const sched::LadderOptions& opt,
              int max_calls, Policy* shadow = nullptr);
  void reset(uint64_t seed) override;
  sim::StepResult act(const sim::SimObservation& obs, float* chunk) override;
  int horizon() const override { return policy_.model().config().head.horizon; }
  AgentStats& stats() override { return stats_; }
  // on_record runs once the call's wall time is measured (so the callback's own time, e.g.
  // writing a trace line, is not counted as policy latency). The PPO trainer assigns rewards
  // there. Without a scheduler the record is (0, 0) with the call's FLOPs, the motion signals and
  // progress, and rho = NaN: no CKA probe runs at plain full compute, so rho is "not measured".
  const sched::StepRecord* last_record() const { return scheduled_ ? &scheduled_->record() : nullptr; }
  // Per-call records of the current episode (for plots), with or without a scheduler.
  const std::vector<sched::StepRecord>& episode_records() const override { return records_; }
  // Wall time of the last call's policy step (seconds), and when it started.
  double last_wall_s() const override { return last_wall_s_; }
  // The last call's relative L2 deviation from full compute (with a shadow policy), else -1.
  double last_deviation() const override { return last_deviation_; }
  std::chrono::steady_clock::time_point last_start() const { return last_start_; }

 private:
  Policy& policy_;
  std::unique_ptr<sched::ScheduledPolicy> scheduled_;
  Policy* shadow_;
  int max_calls_;
  std::vector<ImageView> views_;
  ActionChunk chunk_, shadow_chunk_;
  AgentStats stats_;
  std::vector<sched::StepRecord> records_;
  sched::MotionSignals motion_;  // signals of the unscheduled path's records
  double last_wall_s_ = 0;
  double last_deviation_ = -1;
  std::chrono::steady_clock::time_point last_start_{};
};

}  // namespace evla::eval
