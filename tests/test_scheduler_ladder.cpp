// The compute ladders on the model's hooks: which segments each level executes, reuse windows and
// masks, and the exactness properties of level 1 and head reuse (docs/ARCHITECTURE.md, "The two
// ladders").
#include <doctest/doctest.h>

#include <cmath>
#include <limits>
#include <vector>

#include "core/error.h"
#include "runtime/policy.h"
#include "scheduler/aligned_noise.h"
#include "scheduler/factory.h"
#include "scheduler/scheduled_policy.h"
#include "scripted_policy.h"
#include "test_helpers.h"
#include "tests/head_reuse_check.h"
#include "eval/model_source.h"

using namespace evla;
using namespace evla::sched;

namespace {

// Plays back a fixed list of decisions; the ladder throws if one is masked.
struct Fixture {
  std::unique_ptr<Policy> policy;
  eval::OwnedObservation obs;
  ActionChunk chunk;
  explicit Fixture(const char* model = "golden_flow") {
    PolicyOptions opt;
    opt.threads = 2;
    policy = Policy::load(test::data_path(model), opt);
    obs = eval::load_observation(test::data_path(model) + "/io.safetensors");
    chunk = policy->make_chunk();
  }
  // "R" ran, "s" skipped, per segment of the plan.
  std::string pattern() const {
    std::string p;
    for (const auto& s : policy->model().last_stats()) p += s.skipped ? 's' : 'R';
    return p;
  }
};

}  // namespace

TEST_CASE("scheduler: each level executes exactly its segments (probe-first)") {
  Fixture f;  // L = 4 layers, M = 4 steps: plan = vision, 4 layers, head_kv, prepare, 4 steps
  test::ScriptedPolicy sp;
  sp.script = {{0, 0}, {1, 0}, {0, 1}, {0, 2}, {3, 0}, {3, 1}, {0, 0}};
  ScheduledPolicy s(*f.policy, sp);
  s.reset(1, 100);
  std::vector<std::string> got;
  std::vector<double> kv_flops;
  const VlaModel& vm = f.policy->model();
  REQUIRE(vm.plan()[5].kind == SegmentKind::HeadKv);
  for (size_t i = 0; i < sp.script.size(); ++i) {
    s.step(f.obs.view(), f.chunk);
    got.push_back(f.pattern());
    kv_flops.push_back(vm.last_stats()[5].flops);
    CHECK(s.record().decision.backbone == sp.script[i].backbone);
  }
  CHECK(got[0] == "RRRRRRRRRRR");  // full
  CHECK(got[1] == "RRssRRRRRRR");  // level 1: vision, first and last layer, the K/V of the new z
  CHECK(got[2] == "RRRRRRRRssR");  // head level 1: steps 1..M-2 reused
  CHECK(got[3] == "RRRRRRRRsss");  // head level 2: steps 1..M-1 reused
  CHECK(got[4] == "RRssssRRRRR");  // level 3, probe-first: the probe ran, then z_bar and its K/V
  CHECK(got[5] == "ssssssRRssR");  // inside the window: no backbone at all
  CHECK(got[6] == "RRRRRRRRRRR");
  CHECK(s.record().in_window == false);
  // The K/V are computed exactly when z is: their FLOPs, or none while z_bar is reused.
  CHECK(kv_flops[0] == vm.segment_flops({SegmentKind::HeadKv, 0}));
  CHECK(kv_flops[0] > 0);
  CHECK(kv_flops[1] == kv_flops[0]);
  CHECK(kv_flops[4] == 0);
  CHECK(kv_flops[5] == 0);
  CHECK(kv_flops[6] == kv_flops[0]);
}

TEST_CASE("scheduler: last-probe skips the probe at reuse levels") {
  Fixture f;
  test::ScriptedPolicy sp;
  sp.script = {{0, 0}, {2, 0}, {4, 0}, {4, 0}, {4, 0}, {1, 0}};
  LadderOptions opt;
  opt.probe = ProbeMode::LastProbe;
  ScheduledPolicy s(*f.policy, sp, opt);
  s.reset(1, 100);
  std::vector<std::string> got;
  for (size_t i = 0; i < sp.script.size(); ++i) {
    s.step(f.obs.view(), f.chunk);
    got.push_back(f.pattern());
  }
  CHECK(got[1] == "ssssssRRRRR");
  CHECK(got[2] == "ssssssRRRRR");
  CHECK(got[3] == "ssssssRRRRR");  // window of level 4: 3 steps
  CHECK(got[4] == "ssssssRRRRR");
  CHECK(got[5] == "RRssRRRRRRR");
}

TEST_CASE("scheduler: before any cache exists only (0, 0) is valid; masked choices are refused") {
  Fixture f;
  test::ScriptedPolicy sp;
  sp.script = {{1, 0}};
  ScheduledPolicy s(*f.policy, sp);
  s.reset(1, 100);
  test::check_error_mentions([&] { s.step(f.obs.view(), f.chunk); }, {"masked", "lB 1"});
}

TEST_CASE("scheduler: level 1 with an unchanged observation reproduces the full output") {
  for (Level1Form form : {Level1Form::ResidualDelta, Level1Form::PlainReuse}) {
    Fixture f;
    test::ScriptedPolicy sp;
    sp.script = {{0, 0}, {1, 0}};
    LadderOptions opt;
    opt.level1 = form;
    ScheduledPolicy s(*f.policy, sp, opt);
    s.reset(3, 100);
    s.step(f.obs.view(), f.chunk);
    std::vector<float> full = f.chunk.data;
    s.step(f.obs.view(), f.chunk);
    CHECK(test::rel_error(f.chunk.data.data(), full.data(), full.size()) < 1e-6);
  }
}

TEST_CASE("scheduler: level 1 follows a changed observation, z_bar reuse does not") {
  Fixture f;
  test::ScriptedPolicy sp;
  sp.script = {{0, 0}, {1, 0}, {0, 0}, {2, 0}};
  ScheduledPolicy s(*f.policy, sp);
  s.reset(3, 100);
  eval::OwnedObservation changed = f.obs;
  for (auto& p : changed.pixels[0]) p = static_cast<uint8_t>(255 - p);
  s.step(f.obs.view(), f.chunk);
  s.step(changed.view(), f.chunk);
  std::vector<float> level1 = f.chunk.data;
  CHECK(s.record().xi.rho < 0.999f);  // the probe saw the change
  s.step(f.obs.view(), f.chunk);
  s.step(changed.view(), f.chunk);
  std::vector<float> level2 = f.chunk.data;
  CHECK(test::rel_error(level1.data(), level2.data(), level1.size()) > 1e-4);
}

TEST_CASE("scheduler: head reuse with deltas equal to the cached ones reproduces the full output") {
  for (const char* model : {"golden_flow", "golden_ddim"}) {
    Fixture f(model);
    test::ScriptedPolicy sp;
    sp.script = {{0, 0}, {0, 1}, {0, 2}};
    ScheduledPolicy s(*f.policy, sp);
    s.reset(5, 100);
    s.step(f.obs.view(), f.chunk);
    std::vector<float> full = f.chunk.data;
    for (int i = 0; i < 2; ++i) {
      s.step(f.obs.view(), f.chunk);
      INFO(model << " head level " << i + 1);
      CHECK(test::rel_error(f.chunk.data.data(), full.data(), full.size()) < 1e-6);
    }
  }
}

TEST_CASE("scheduler: aligned head reuse moves the cached deltas and x^0 with the executed actions") {
  for (const char* model : {"golden_flow", "golden_ddim"}) {
    INFO(model);
    Fixture f(model);
    const int K = f.policy->model().config().head.horizon;
    for (int shift : {0, 1, K / 2 - 1}) test::check_head_reuse_form(*f.policy, f.obs, shift);
  }
}

TEST_CASE("scheduler: within-call head reuse adds the call's own first delta, valid from the first call") {
  for (const char* model : {"golden_flow", "golden_ddim"}) {
    INFO(model);
    Fixture f(model);
    test::check_within_call_head_reuse(*f.policy, f.obs);
  }
  Fixture f;
  sched::FullPolicy full;
  sched::LadderOptions opt;
  opt.head_within = true;
  opt.head_shift = 2;
  CHECK_THROWS_WITH_AS(ScheduledPolicy(*f.policy, full, opt), doctest::Contains("exclude"), Error);
  sched::LadderOptions parsed;
  sched::apply_head_reuse("within", 8, parsed);
  CHECK(parsed.head_within);
  CHECK(parsed.head_shift == 0);
  sched::apply_head_reuse("aligned", 8, parsed);
  CHECK_FALSE(parsed.head_within);
  CHECK(parsed.head_shift == 8);
}

TEST_CASE("aligned noise: one noise stream per episode") {
  Fixture f;
  const auto& h = f.policy->model().config().head;
  const int K = h.horizon, A = h.action_dim;
  REQUIRE(K >= 4);
  AlignedNoise stream(K, A, f.policy->noise_scale());
  auto noise = [&] { return std::vector<float>(stream.x0().begin(), stream.x0().end()); };
  auto begin = [&](uint64_t seed) {
    f.policy->reset(seed);
    stream.begin(seed, f.policy->noise());
  };
  begin(3);
  const auto x0 = noise();
  REQUIRE(x0 == std::vector<float>(f.policy->noise().begin(), f.policy->noise().end()));
  stream.advance(1);
  stream.advance(2);
  const auto twice = noise();
  for (int i = 0; i < (K - 3) * A; ++i) REQUIRE(twice[i] == x0[3 * A + i]);
  begin(3);
  stream.advance(3);
  CHECK(noise() == twice);  // 1 + 2 rows = 3 rows: the same stream rows
  begin(4);
  stream.advance(3);
  CHECK(noise() != twice);  // another episode seed, another stream
  begin(3);
  stream.advance(0);
  CHECK(noise() == x0);
  stream.advance(K + 5);  // past the whole chunk: all rows new, all finite
  const auto far = noise();
  for (float v : far) REQUIRE(std::isfinite(v));
  CHECK(far != x0);
  CHECK_THROWS_AS(stream.advance(-1), Error);
  CHECK_THROWS_AS(stream.begin(3, std::span<const float>(x0.data(), x0.size() - 1)), Error);
  CHECK_THROWS_WITH_AS(sched::parse_head_reuse("shifted", 8), doctest::Contains("fixed, aligned or within"), Error);
  CHECK_THROWS_WITH_AS(sched::parse_head_reuse("aligned", 0), doctest::Contains("actions executed per call"), Error);
  CHECK(sched::parse_head_reuse("aligned", 8) == 8);
  CHECK(sched::parse_head_reuse("fixed", 8) == 0);
}

TEST_CASE("policy: noise_scale scales x^0 and its stream; 0 gives the same chunk for every seed") {
  Fixture unit;  // golden_flow: head.noise_scale is not set, i.e. 1
  REQUIRE(unit.policy->noise_scale() == 1.f);
  PolicyOptions half_opt, zero_opt;
  half_opt.threads = zero_opt.threads = 2;
  half_opt.noise_scale = 0.5f;
  zero_opt.noise_scale = 0.f;
  auto half = Policy::load(test::data_path("golden_flow"), half_opt);
  auto zero = Policy::load(test::data_path("golden_flow"), zero_opt);
  CHECK(half->noise_scale() == 0.5f);
  auto same_half = [&] {
    const auto a = unit.policy->noise(), b = half->noise();
    REQUIRE(a.size() == b.size());
    for (size_t i = 0; i < a.size(); ++i)
      if (b[i] != 0.5f * a[i]) return false;
    return true;
  };
  unit.policy->reset(9);
  half->reset(9);
  CHECK(same_half());
  // The stream's new rows are scaled too, the kept ones not twice.
  AlignedNoise unit_stream(unit.policy->model().config().head.horizon, unit.policy->model().config().head.action_dim, 1.f);
  AlignedNoise half_stream(half->model().config().head.horizon, half->model().config().head.action_dim, 0.5f);
  unit_stream.begin(9, unit.policy->noise());
  half_stream.begin(9, half->noise());
  unit_stream.advance(3);
  half_stream.advance(3);
  unit.policy->set_noise(unit_stream.x0());
  half->set_noise(half_stream.x0());
  CHECK(same_half());
  // Scale 0: x^0 is all zeros, and two episode seeds give bit-identical chunks.
  ActionChunk c1 = zero->make_chunk(), c2 = zero->make_chunk();
  zero->reset(1);
  for (float v : zero->noise()) REQUIRE(v == 0.f);
  zero->step(unit.obs.view(), c1);
  zero->reset(2);
  zero->step(unit.obs.view(), c2);
  CHECK(c1.data == c2.data);
  // ... while at scale 1 they differ.
  unit.policy->reset(1);
  unit.policy->step(unit.obs.view(), c1);
  unit.policy->reset(2);
  unit.policy->step(unit.obs.view(), c2);
  CHECK(c1.data != c2.data);
  PolicyOptions bad;
  bad.noise_scale = std::numeric_limits<float>::infinity();
  CHECK_THROWS_WITH_AS(Policy::load(test::data_path("golden_flow"), bad), doctest::Contains("noise scale"), Error);
  bad.noise_scale = std::numeric_limits<float>::quiet_NaN();  // not "use the config's"
  CHECK_THROWS_WITH_AS(Policy::load(test::data_path("golden_flow"), bad), doctest::Contains("noise scale"), Error);
}

TEST_CASE("scheduler: random policy never picks a masked action and every window completes") {
  Fixture f;
  for (ProbeMode mode : {ProbeMode::ProbeFirst, ProbeMode::LastProbe}) {
    RandomPolicy rp(0.7f);
    LadderOptions opt;
    opt.probe = mode;
    ScheduledPolicy s(*f.policy, rp, opt);
    s.reset(11, 200);
    int window_left = 0, window_level = 0, reuse_steps = 0;
    for (int t = 0; t < 150; ++t) {
      f.obs.state[0] += 0.001f;
      s.step(f.obs.view(), f.chunk);  // throws if the policy chose a masked action
      const StepRecord& r = s.record();
      if (t == 0) CHECK((r.decision.backbone == 0 && r.decision.head == 0));
      if (window_left > 0) {
        CHECK(r.in_window);
        CHECK(r.decision.backbone == window_level);
        --window_left;
      } else {
        CHECK_FALSE(r.in_window);
        if (r.decision.backbone >= 2) {
          window_level = r.decision.backbone;
          window_left = r.decision.backbone - 2;
        }
      }
      reuse_steps += r.decision.backbone > 0;
      CHECK(r.flops > 0);
    }
    CHECK(reuse_steps > 30);  // the random policy really reused
  }
}

TEST_CASE("scheduler: the reuse cap forces a full backbone") {
  Fixture f;
  StridePolicy sp(100);  // would reuse forever
  LadderOptions opt;
  opt.max_reuse_steps = 3;
  ScheduledPolicy s(*f.policy, sp, opt);
  s.reset(1, 100);
  int since_full = 0, max_since = 0;
  for (int t = 0; t < 20; ++t) {
    s.step(f.obs.view(), f.chunk);
    since_full = s.record().decision.backbone == 0 ? 0 : since_full + 1;
    max_since = std::max(max_since, since_full);
  }
  CHECK(max_since == 3);
}

TEST_CASE("scheduler: CKA probe is 1 for an identical observation and lower for a changed one") {
  Fixture f;
  FullPolicy full;
  ScheduledPolicy s(*f.policy, full);
  s.reset(1, 100);
  s.step(f.obs.view(), f.chunk);
  s.step(f.obs.view(), f.chunk);
  CHECK(s.record().xi.rho == doctest::Approx(1.0).epsilon(1e-5));
  eval::OwnedObservation changed = f.obs;
  for (size_t i = 0; i < changed.pixels[1].size(); i += 2) changed.pixels[1][i] = 0;
  s.step(changed.view(), f.chunk);
  CHECK(s.record().xi.rho < 0.999f);
  CHECK(s.record().xi.rho > 0.0f);
}
