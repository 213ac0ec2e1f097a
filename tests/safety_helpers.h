// Hooks and policies shared by the scheduler-safety tests on the CPU and on Vulkan.
#pragma once
#include <cmath>
#include <string>

#include <doctest/doctest.h>

#include "runtime/policy.h"
#include "scheduler/compute_ladder.h"
#include "scheduler/policies.h"
#include "tests/test_helpers.h"
#include "eval/model_source.h"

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

// Eight steps of a level-1 policy on golden_flow with a NaN shown to the ladder on steps 3 and 5:
// exactly those two are forced to full compute and counted, the others reuse, every chunk is
// finite. On whichever backend `p` runs (the Vulkan test checks the device ladder with it).
inline void check_nan_forces_full(Policy& p) {
  eval::OwnedObservation obs = eval::load_observation(data_path("golden_flow") + "/io.safetensors");
  ActionChunk chunk = p.make_chunk();
  Level1Policy reuse;  // reuses at every step it may
  sched::ComputeLadder ladder(p.model(), reuse);
  NanInjector hooks(ladder);
  p.set_hooks(&hooks);
  ladder.begin_episode(3, 50);
  int forced = 0, full = 0;
  for (int t = 0; t < 8; ++t) {
    hooks.inject = (t == 3 || t == 5);
    ladder.begin_step(obs.state);
    p.step(obs.view(), chunk);
    const sched::StepRecord& r = ladder.record();
    forced += r.forced_full;
    if (hooks.inject) {
      CHECK(r.forced_full);
      CHECK(r.decision.backbone == 0);
      CHECK(r.decision.head == 0);
      CHECK(std::isnan(r.xi.rho));
    } else if (t > 0) {
      CHECK_FALSE(r.forced_full);
      CHECK(r.decision.backbone != 0);  // the control: without the NaN the policy does reuse
    }
    full += r.decision.backbone == 0;
    for (float v : chunk.data) REQUIRE(std::isfinite(v));
  }
  CHECK(forced == 2);
  CHECK(ladder.non_finite_count() == 2);
  CHECK(full == 3);  // step 0 (no cache yet) and the two injected steps
  p.set_hooks(nullptr);
}

}  // namespace evla::test
