// `evla bench step --levels`: the cost of one control step at every ladder level combination
// (lB 0..4 x lH 0..2), driven through sched::ScheduledPolicy by a scripted scheduling policy.
// Each timed step follows a full (0, 0) step, so the caches it reuses are warm and fresh.
#pragma once
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "runtime/policy.h"
#include "scheduler/compute_ladder.h"
#include "scheduler/policies.h"
#include "eval/model_source.h"
#include "eval/step_timing.h"

namespace evla::bench {

// Returns a fixed decision when the mask allows it, else the only valid backbone level (a reuse
// window) and head level 0.
class ScriptedPolicy : public sched::SchedulingPolicy {
 public:
  sched::Decision target;
  sched::Decision decide(const sched::Signals&, const sched::ActionMask& m) override;
  std::string name() const override { return "scripted"; }
};

struct LevelTiming {
  int backbone = 0, head = 0;
  std::vector<eval::SegmentTiming> segments;  // plan order; mean ms (0 when skipped), FLOPs executed
  double mean_ms = 0, median_ms = 0, min_ms = 0, hz = 0;
  double flops = 0;            // executed, the scheduler's own included (StepRecord::flops)
  double scheduler_flops = 0;  // CKA probe + policy
  double hooks_ms = 0;         // step wall time minus the segments' time (median over the steps): hooks, CKA, copies
  double scheduler_ms = 0;     // of which the scheduler's own work (StepRecord::scheduler_seconds), median
  // Sums over the segments of each module (ms); prepare_ms is head_kv and head_prepare.
  double vision_ms = 0, llm_ms = 0, prepare_ms = 0, head_steps_ms = 0;
  int steps = 0;
};

struct LadderBench {
  std::string probe;  // probe-first | last-probe
  std::vector<LevelTiming> levels;  // (0,0), (0,1), ..., (4,2)
  double full_flops = 0;  // VlaModel::full_step_flops()
  size_t arena_bytes = 0, cache_bytes = 0;
};

// reps timed steps per combination (each after an untimed full step).
LadderBench bench_ladder_levels(Policy& p, const eval::OwnedObservation& obs, int reps,
                                sched::ProbeMode probe = sched::ProbeMode::ProbeFirst);
void print_ladder_bench(const LadderBench& b);

// Process memory: the peak resident set (getrusage ru_maxrss) and the current one (/proc/self/statm).
size_t peak_rss_bytes();
size_t current_rss_bytes();

// Like eval::ModelSource::resolve for --config, but reuses a random model written earlier under the
// temp dir when its config.json is identical and the weights file is complete (writing the
// GR00T-N1.5 shape's 6.9 GB of F32 weights costs minutes and ~7 GB of memory each time).
std::string resolve_cached(const eval::ModelSource& src, bool* reused = nullptr);

}  // namespace evla::bench
