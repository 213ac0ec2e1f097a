// Level-1 form `camera` (docs/SCHEDULER.md, "First-camera reuse"): camera 0's vision tokens and
// their causal LLM rows come from the last full step, so a level-1 step equals a full run on that
// step's frame of camera 0 with this step's other cameras and state; its FLOPs, its mask (one such
// step between two full ones), the age signal, the teacher key, the errors and the zero-allocation
// rule.
#include <doctest/doctest.h>

#include <vector>

#include "core/error.h"
#include "eval/alloc_counter.h"
#include "eval/model_source.h"
#include "runtime/policy.h"
#include "runtime/random_model.h"
#include "scheduler/factory.h"
#include "scheduler/scheduled_policy.h"
#include "scripted_policy.h"
#include "test_helpers.h"

using namespace evla;
using namespace evla::sched;

namespace {

PolicyOptions cpu2() {
  PolicyOptions o;
  o.threads = 2;
  return o;
}

LadderOptions camera_ladder() {
  LadderOptions o;
  o.probe = ProbeMode::LastProbe;
  o.level1 = Level1Form::FirstCamera;
  return o;
}

// The observation with every pixel of `camera` moved by `shift` (mod 256) and the state nudged.
eval::OwnedObservation changed(const eval::OwnedObservation& o, int camera, int shift, float dstate) {
  eval::OwnedObservation c = o;
  for (uint8_t& p : c.pixels[camera]) p = static_cast<uint8_t>(p + shift);
  for (float& s : c.state) s += dstate;
  return c;
}

std::vector<float> chunk_values(const ActionChunk& c) { return c.data; }
std::vector<float> z_rows(const Policy& p) {
  const Tensor& z = p.model().z();
  const int64_t T = p.model().tokens();
  return {z.data, z.data + T * z.cols()};
}

}  // namespace

TEST_CASE("scheduler first camera: a level-1 step equals a full run on the cached camera-0 frame") {
  // Both head types, two cameras: golden_flow, and golden_ddim's config with a second camera.
  test::TempDir d("first-camera-ddim");
  ModelConfig ddim = load_config(test::data_path("golden_ddim") + "/config.json");
  ddim.image = load_config(test::data_path("golden_flow") + "/config.json").image;
  write_random_model(ddim, d.str("ddim2"), 11);
  const eval::OwnedObservation a = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  for (const std::string& dir : {test::data_path("golden_flow"), d.str("ddim2")}) {
    INFO(dir);
    auto p = Policy::load(dir, cpu2());
    REQUIRE(p->model().config().image.cameras == 2);
    // The next observation: both cameras and the state changed.
    const eval::OwnedObservation b = changed(changed(a, 0, 61, 0.f), 1, 23, 0.05f);
    eval::OwnedObservation mixed = b;  // camera 0 as in `a`, camera 1 and the state as in `b`
    mixed.pixels[0] = a.pixels[0];
    mixed = eval::OwnedObservation(mixed);  // re-point the views

    test::ScriptedPolicy s;
    s.script = {{0, 0}, {1, 0}};
    ScheduledPolicy sp(*p, s, camera_ladder());
    ActionChunk got = p->make_chunk();
    sp.reset(7, 100);
    sp.step(a.view(), got);
    const double full_vision = p->model().last_stats()[0].flops, full_layer = p->model().last_stats()[1].flops;
    sp.step(b.view(), got);
    CHECK(sp.record().decision.backbone == 1);
    const std::vector<float> got_chunk = chunk_values(got), got_z = z_rows(*p);
    // Every segment ran, camera 0's ViT and rows excepted: half the vision, fewer LLM FLOPs.
    for (const auto& st : p->model().last_stats()) CHECK_FALSE(st.skipped);
    CHECK(p->model().last_stats()[0].flops == doctest::Approx(full_vision / 2));
    CHECK(p->model().last_stats()[1].flops < full_layer);
    CHECK(p->model().last_stats()[1].flops ==
          doctest::Approx(p->model().segment_flops({SegmentKind::LlmLayer, 0}, p->model().prefix_rows())));

    auto ref = Policy::load(dir, cpu2());
    ActionChunk want = ref->make_chunk();
    ref->reset(7);
    ref->step(mixed.view(), want);
    const std::vector<float> want_z = z_rows(*ref);
    CHECK(test::rel_error(got_z.data(), want_z.data(), want_z.size()) < 1e-5);
    CHECK(test::rel_error(got_chunk.data(), want.data.data(), want.data.size()) < 1e-5);
    // ... and not what a full run on `b` gives (camera 0 did change).
    ref->reset(7);
    ref->step(b.view(), want);
    CHECK(test::rel_error(got_chunk.data(), want.data.data(), want.data.size()) > 1e-3);
  }
}

TEST_CASE("scheduler first camera: one level-1 step between full ones; it resets the age signal") {
  auto p = Policy::load(test::data_path("golden_flow"), cpu2());
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  // The refresh rule of stride-3 asking for level 1 at every refresh: the mask makes every other
  // refresh full.
  auto rule = make_scheduling_policy("threshold:rho1=0,rho2=0,rho3=0,rho4=0,b_max=3,age_full=0.5,refresh_l1=1");
  auto stride = make_scheduling_policy("stride-3:l1=2");
  std::vector<std::vector<int>> levels(2);
  std::vector<float> ages;
  int which = 0;
  for (SchedulingPolicy* pol : {rule.get(), stride.get()}) {
    ScheduledPolicy sp(*p, *pol, camera_ladder());
    ActionChunk chunk = p->make_chunk();
    sp.reset(3, 100);
    for (int t = 0; t < 10; ++t) {
      obs.state[0] += 0.01f;
      sp.step(obs.view(), chunk);
      levels[which].push_back(sp.record().decision.backbone);
      if (which == 0) ages.push_back(sp.record().xi.age);
    }
    ++which;
  }
  CHECK(levels[0] == std::vector<int>{0, 3, 3, 1, 3, 3, 0, 3, 3, 1});
  CHECK(levels[1] == levels[0]);
  CHECK(ages[3] == doctest::Approx(0.5));  // two steps since the full one
  CHECK(ages[4] == doctest::Approx(0.0));  // level 1 `camera` ran every layer
  CHECK(ages[6] == doctest::Approx(0.5));

  // The residual form keeps the paper's meaning: level 1 does not reset the age.
  LadderOptions last_probe;
  last_probe.probe = ProbeMode::LastProbe;
  ScheduledPolicy sp(*p, *rule, last_probe);
  ActionChunk chunk = p->make_chunk();
  sp.reset(3, 100);
  std::vector<int> residual;
  for (int t = 0; t < 5; ++t) {
    sp.step(obs.view(), chunk);
    residual.push_back(sp.record().decision.backbone);
  }
  CHECK(residual == std::vector<int>{0, 3, 3, 1, 1});
}

TEST_CASE("scheduler first camera: a scripted second level-1 step in a row is masked") {
  auto p = Policy::load(test::data_path("golden_flow"), cpu2());
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  test::ScriptedPolicy s;
  s.script = {{1, 0}};  // the first step: no cache yet
  {
    ScheduledPolicy sp(*p, s, camera_ladder());
    ActionChunk chunk = p->make_chunk();
    sp.reset(1, 100);
    test::check_error_mentions([&] { sp.step(obs.view(), chunk); }, {"masked", "lB 1"});
  }
  s.next = 0;
  s.script = {{0, 0}, {1, 0}, {1, 0}};
  ScheduledPolicy sp(*p, s, camera_ladder());
  ActionChunk chunk = p->make_chunk();
  sp.reset(1, 100);
  sp.step(obs.view(), chunk);
  sp.step(obs.view(), chunk);
  CHECK(sp.record().mask.backbone[1]);
  CHECK(sp.record().decision.backbone == 1);
  test::check_error_mentions([&] { sp.step(obs.view(), chunk); }, {"masked", "lB 1"});
}

TEST_CASE("scheduler first camera: errors name what is missing") {
  auto p = Policy::load(test::data_path("golden_flow"), cpu2());
  auto full = make_scheduling_policy("full");
  LadderOptions probe_first = camera_ladder();
  probe_first.probe = ProbeMode::ProbeFirst;
  test::check_error_mentions([&] { ComputeLadder(p->model(), *full, probe_first); }, {"--level1 camera", "last-probe"});

  test::TempDir d("first-camera-one");
  ModelConfig c = load_config(test::data_path("golden_flow") + "/config.json");
  c.image.cameras = 1;
  write_random_model(c, d.str("m"), 5);
  auto one = Policy::load(d.str("m"), cpu2());
  test::check_error_mentions([&] { ComputeLadder(one->model(), *full, camera_ladder()); },
                             {"two or more cameras", "image.cameras is 1"});
  test::check_error_mentions([&] { p->model().reuse_prefix_next(); }, {"enable_prefix_reuse"});
  test::check_error_mentions([&] { parse_level1_form("cam"); }, {"residual, plain or camera", "'cam'"});
  test::check_error_mentions([&] { make_scheduling_policy("threshold:refresh_l1=2"); }, {"refresh_l1", "0 or 1"});
}

TEST_CASE("scheduler first camera: level-1 steps allocate nothing either") {
  if (!diag::alloc_counting_available()) return;
  auto p = Policy::load(test::data_path("golden_flow"), PolicyOptions{});
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  auto stride = make_scheduling_policy("stride-2:l1=2");
  ScheduledPolicy sp(*p, *stride, camera_ladder());
  ActionChunk chunk = p->make_chunk();
  sp.reset(1, 200);
  for (int i = 0; i < 4; ++i) sp.step(obs.view(), chunk);
  const uint64_t before = diag::alloc_count();
  int level1 = 0;
  for (int i = 0; i < 40; ++i) {
    obs.state[0] += 0.01f;
    sp.step(obs.view(), chunk);
    level1 += sp.record().decision.backbone == 1;
  }
  const uint64_t allocs = diag::alloc_count() - before;  // before doctest's CHECK (it allocates on first use)
  CHECK(level1 >= 8);
  CHECK(allocs == 0);
}
