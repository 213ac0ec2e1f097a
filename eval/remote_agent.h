// A policy behind `evla serve` as a simulator agent: each call sends the observation over the
// wire (serve::RemotePolicy) and runs the chunk that comes back. Levels and FLOPs are the
// server's (its scheduler runs there); the wall time of a call is the round trip. Episodes start
// with the reset key carrying the episode's seed and length, so the actions equal an in-process
// evaluation's on the same seeds (`evla eval --remote`, docs/SERVE.md "Remote evaluation").
#pragma once
#include <vector>

#include "eval/eval_agent.h"
#include "serve/remote_policy.h"

namespace evla::eval {

// Per-call times of a remote evaluation, milliseconds.
struct WireTimes {
  std::vector<double> round_trip, server, policy;
};

class RemoteAgent : public EvalAgent {
 public:
  // horizon and action_dim must be the server's (checked on every reply); max_calls is the
  // episode length sent at each reset (the progress signal's T, as PolicyAgent's).
  RemoteAgent(serve::RemotePolicy& remote, int horizon, int action_dim, int cameras, int max_calls);
  void reset(uint64_t seed) override;
  sim::StepResult act(const sim::SimObservation& obs, float* chunk) override;
  int horizon() const override { return horizon_; }
  AgentStats& stats() override { return stats_; }
  const std::vector<sched::StepRecord>& episode_records() const override { return records_; }
  double last_wall_s() const override { return last_wall_s_; }
  const WireTimes& times() const { return times_; }

 private:
  serve::RemotePolicy& remote_;
  int horizon_, action_dim_, cameras_, max_calls_;
  uint64_t seed_ = 0;
  bool pending_reset_ = true;
  std::vector<ImageView> views_;
  AgentStats stats_;
  std::vector<sched::StepRecord> records_;
  WireTimes times_;
  double last_wall_s_ = 0;
};

}  // namespace evla::eval
