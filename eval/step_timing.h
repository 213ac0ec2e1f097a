// Times N policy steps (after warm-up) and aggregates the per-segment wall time and FLOPs.
#pragma once
#include <string>
#include <vector>

#include "runtime/policy.h"
#include "eval/model_source.h"

namespace evla::eval {

struct SegmentTiming {
  std::string name;  // e.g. "llm_layer(3)"
  double mean_ms = 0, flops = 0;
};
struct StepTiming {
  std::vector<SegmentTiming> segments;
  double mean_ms = 0, median_ms = 0, min_ms = 0, hz = 0, flops = 0;
  int steps = 0;
};

// mean, median, min and Hz of per-step times in milliseconds (unchanged when there are none).
void summarise_step_times(std::vector<double> ms, StepTiming& t);
StepTiming time_steps(Policy& p, const OwnedObservation& obs, int steps, int warmup);
void print_step_timing(const StepTiming& t, bool per_segment);
std::string segment_label(const SegmentId& s);

}  // namespace evla::eval
