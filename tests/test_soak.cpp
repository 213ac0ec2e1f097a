// evla soak's engine (eval/soak.h) on a short run: zero heap allocations after warm-up, the
// first episode reproduced by the same objects after the soak, and the report's bookkeeping.
#include <doctest/doctest.h>

#include <filesystem>

#include "tests/test_helpers.h"
#include "eval/soak.h"

using namespace evla;

namespace {

eval::SoakOptions short_soak(const char* scheduler, const char* tasks, int64_t steps, int64_t warmup) {
  eval::SoakOptions o;
  o.model = test::source_dir() + "/models/tiny-gr00t";
  o.scheduler = scheduler;
  o.tasks = tasks;
  o.steps = steps;
  o.warmup = warmup;
  o.progress = false;
  return o;
}

}  // namespace

TEST_CASE("soak: short closed-loop run, no allocations after warm-up, first episode reproduced") {
  const eval::SoakReport r = eval::run_soak(short_soak("threshold", "pick_place,close_drawer", 120, 30));
  CHECK(r.scheduler == "threshold");
  CHECK(r.steps >= 120);
  CHECK(r.episodes >= 2);
  CHECK(r.warmup_steps >= 30);
  CHECK(r.first_episode_steps > 0);
  CHECK(r.rerun_checksum == r.first_episode_checksum);
  int64_t levels = 0;
  for (int64_t n : r.backbone_hist) levels += n;
  CHECK(levels == r.steps);  // every call is counted once, at one level
  if (r.alloc_counting) CHECK(r.allocs_after_warmup == 0);
  CHECK(r.rss_warm_mib > 0);
  CHECK(r.rss_max_mib >= r.rss_warm_mib);
}

TEST_CASE("soak: the same seed gives the same first episode; another seed does not") {
  eval::SoakOptions o = short_soak("stride-3", "open_drawer", 1, 0);
  const uint64_t a = eval::run_soak(o).first_episode_checksum;
  const uint64_t b = eval::run_soak(o).first_episode_checksum;
  o.seed = 7;
  const uint64_t c = eval::run_soak(o).first_episode_checksum;
  CHECK(a == b);
  CHECK(a != c);
}

TEST_CASE("soak: auto picks the committed learned scheduler, or the threshold teacher without one") {
  // tiny-gr00t has a committed scheduler.safetensors (tests/test_schedulers_committed.cpp replays it).
  const std::string m = test::source_dir() + "/models/tiny-gr00t";
  REQUIRE(std::filesystem::exists(m + "/scheduler.safetensors"));
  CHECK(eval::resolve_soak_scheduler("auto", m) == "learned:" + m + "/scheduler.safetensors");
  // A model folder without one: the teacher.
  test::TempDir bare("soak-no-scheduler");
  CHECK(eval::resolve_soak_scheduler("auto", bare.str()) == "threshold");
  CHECK(eval::resolve_soak_scheduler("stride-2", m) == "stride-2");
}
