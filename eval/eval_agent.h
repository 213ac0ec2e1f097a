// What `evla eval` reads from the agent it evaluates: the policy in this process (PolicyAgent)
// or behind a server (RemoteAgent). Per-call records and totals, the same for both.
#pragma once
#include <array>
#include <cstdint>
#include <functional>
#include <vector>

#include "scheduler/compute_ladder.h"
#include "sim/agent.h"

namespace evla::eval {

struct AgentStats {
  std::array<int64_t, sched::kBackboneLevels> backbone_hist{};
  std::array<int64_t, sched::kHeadLevels> head_hist{};
  int64_t calls = 0, forced_full = 0;
  double flops = 0, wall_s = 0, scheduler_flops = 0;
  double deviation_sum = 0;  // relative L2 deviation from full compute, summed over calls
  int64_t deviation_calls = 0;
  void merge(const AgentStats& o);
};

class EvalAgent : public sim::Agent {
 public:
  virtual AgentStats& stats() = 0;
  // Per-call records of the current episode (levels, FLOPs, signals where known).
  virtual const std::vector<sched::StepRecord>& episode_records() const = 0;
  // Wall time of the last call (seconds): the policy step, or the wire's round trip.
  virtual double last_wall_s() const = 0;
  // The last call's relative L2 deviation from full compute, -1 when not measured.
  virtual double last_deviation() const { return -1; }
  // Called after every call with its record, once the call's wall time is measured.
  std::function<void(const sched::StepRecord&)> on_record;
};

}  // namespace evla::eval
