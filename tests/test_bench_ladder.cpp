// evla bench step --levels (bench/bench_ladder.h): every ladder level combination runs as
// asked, and the executed FLOPs follow the ladder's definition. Wall time is never checked.
#include <doctest/doctest.h>

#include "runtime/policy.h"
#include "test_helpers.h"
#include "bench/bench_ladder.h"

using namespace evla;

TEST_CASE("bench ladder: scripted policy respects the mask") {
  bench::ScriptedPolicy s;
  s.target = {3, 2};
  sched::Signals xi;
  auto d = s.decide(xi, sched::ActionMask{});
  CHECK(d.backbone == 3);
  CHECK(d.head == 2);
  d = s.decide(xi, sched::ActionMask::only(0, 0));
  CHECK(d.backbone == 0);
  CHECK(d.head == 0);
  sched::ActionMask window;
  window.backbone.fill(false);
  window.backbone[4] = true;
  s.target = {0, 1};
  d = s.decide(xi, window);
  CHECK(d.backbone == 4);
  CHECK(d.head == 1);
}

TEST_CASE("bench ladder: 15 level combinations, FLOPs ordered by reuse") {
  PolicyOptions opt;
  opt.threads = 1;
  auto p = Policy::load(test::data_path("golden_flow"), opt);
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  auto b = bench::bench_ladder_levels(*p, obs, 1);
  REQUIRE(b.levels.size() == 15);
  CHECK(b.cache_bytes > 0);
  CHECK(b.arena_bytes > 0);
  auto at = [&](int lb, int lh) -> const bench::LevelTiming& { return b.levels[lb * 3 + lh]; };
  for (const auto& t : b.levels) {
    INFO("lB " << t.backbone << " lH " << t.head);
    CHECK(t.mean_ms > 0);
    CHECK(t.flops > 0);
    // The scheduler's own work is timed every step (motion signals, CKA, decision): nonzero,
    // and a part of the step.
    CHECK(t.scheduler_ms > 0);
    CHECK(t.scheduler_ms < t.mean_ms);
    CHECK(t.segments.size() == p->model().plan().size());
  }
  CHECK(at(0, 0).flops >= b.full_flops);
  CHECK(at(1, 0).flops < at(0, 0).flops);
  CHECK(at(2, 0).flops < at(1, 0).flops);
  CHECK(at(0, 1).flops < at(0, 0).flops);
  CHECK(at(0, 2).flops < at(0, 1).flops);
  // Probe-first: levels 2..4 all run vision and LLM layer 0, then reuse z_bar.
  CHECK(at(3, 0).flops == doctest::Approx(at(2, 0).flops));
  CHECK(at(4, 2).flops == doctest::Approx(at(2, 2).flops));
  CHECK(at(4, 2).vision_ms > 0);
  CHECK(bench::peak_rss_bytes() > 0);
  CHECK(bench::current_rss_bytes() > 0);
}
