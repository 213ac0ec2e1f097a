// Hooks and policies shared by the scheduler-safety tests on the CPU and on Vulkan.
#pragma once
#include <cmath>
#include <string>

#include "scheduler/compute_ladder.h"
#include "scheduler/policies.h"

namespace evla::test {

// Passes every call to the ladder, but shows it a NaN in the layer-0 hidden state on chosen
// steps (and restores the value, so the model itself computes on clean numbers).
struct NanInjector : ExecutionHooks {
  using ComputeLadder = sched::ComputeLadder;
  ComputeLadder& ladder;
  bool inject = false;
  explicit NanInjector(ComputeLadder& l) : ladder(l) {}
  bool before(const SegmentId& seg, SegmentIO& io) override { return ladder.before(seg, io); }
  void after(const SegmentId& seg, SegmentIO& io, bool skipped) override {
    if (inject && !skipped && seg.kind == SegmentKind::LlmLayer && seg.index == 0) {
      const float keep = io.output.data[3];
      io.output.data[3] = NAN;
      ladder.after(seg, io, skipped);
      io.output.data[3] = keep;
      return;
    }
    ladder.after(seg, io, skipped);
  }
};

// Always the residual level 1 with fresh head (runs layer 0 every step, so rho is measured).
struct Level1Policy : sched::SchedulingPolicy {
  sched::Decision decide(const sched::Signals&, const sched::ActionMask& m) override { return {clamp_backbone(1, m), clamp_head(0, m)}; }
  std::string name() const override { return "level1"; }
};

}  // namespace evla::test
