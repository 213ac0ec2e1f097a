// Renderer: deterministic bytes on a fixed scene, content sanity, no allocation per frame.
#include <doctest/doctest.h>

#include <chrono>
#include <cstdint>

#include "eval/alloc_counter.h"
#include "sim/tasks.h"

using namespace evla::sim;

namespace {
constexpr uint64_t kGoldenPickPlace3 = 12203412723914208912ull;
uint64_t fnv1a(const std::vector<uint8_t>& v) {
  uint64_t h = 1469598103934665603ull;
  for (uint8_t b : v) h = (h ^ b) * 1099511628211ull;
  return h;
}
uint64_t render_hash(TaskId t, uint64_t seed, int size, bool wrist, int cam) {
  EnvConfig cfg;
  cfg.task = t;
  cfg.image_size = size;
  cfg.wrist_camera = wrist;
  Env env(cfg);
  env.reset(seed);
  SimObservation obs = env.make_observation();
  env.observe(obs);
  return fnv1a(obs.images[cam]);
}
int count_red(const std::vector<uint8_t>& img) {
  int n = 0;
  for (size_t i = 0; i + 2 < img.size(); i += 3)
    if (img[i] > 120 && img[i + 1] < 70 && img[i + 2] < 70) ++n;
  return n;
}
}  // namespace

TEST_CASE("sim: renderer output hash on a fixed scene is the same on every run") {
  uint64_t a = render_hash(TaskId::PickPlace, 3, 64, true, 0);
  uint64_t b = render_hash(TaskId::Stack, 9, 64, true, 0);  // something else in between
  uint64_t c = render_hash(TaskId::PickPlace, 3, 64, true, 0);
  CHECK(a == c);
  CHECK(a != b);
  CHECK(render_hash(TaskId::PickPlace, 3, 64, true, 1) == render_hash(TaskId::PickPlace, 3, 64, true, 1));
  CHECK(render_hash(TaskId::PickPlace, 3, 64, true, 1) != a);
  // Golden value: the same bytes on every machine (x86-64 and aarch64, fp-contract off).
  MESSAGE("front 64x64 hash of pick_place seed 3: ", a);
  CHECK(a == kGoldenPickPlace3);
}

TEST_CASE("sim: rendered frames show the scene and the camera sees the red cube") {
  EnvConfig cfg;
  cfg.image_size = 96;
  cfg.wrist_camera = true;
  Env env(cfg);
  env.reset(0);
  SimObservation obs = env.make_observation();
  const uint8_t* p0 = obs.images[0].data();
  env.observe(obs);
  CHECK(obs.images[0].data() == p0);  // rendered in place
  if (evla::diag::alloc_counting_available()) {
    uint64_t before = evla::diag::alloc_count();
    for (int i = 0; i < 5; ++i) env.observe(obs);
    CHECK(evla::diag::alloc_count() == before);  // no heap allocation per frame
  }
  CHECK(obs.images[0].size() == size_t(96 * 96 * 3));
  CHECK(count_red(obs.images[0]) > 3);
  CHECK(obs.state.size() == size_t(kStateDim));
  CHECK(obs.state[2] == doctest::Approx(0.25).epsilon(0.01));
  CHECK(obs.state[6] == doctest::Approx(1.0).epsilon(0.02));
  CHECK(obs.instruction == "put the red cube on the plate");
  // Variant aggregation changes the look (background, lighting, camera) of the same task and seed.
  EnvConfig va = cfg;
  va.variant = Variant::VariantAggregation;
  Env env2(va);
  env2.reset(0);
  SimObservation o2 = env2.make_observation();
  env2.observe(o2);
  CHECK(o2.images[0] != obs.images[0]);
  // Speed: about a millisecond per 64x64 frame (generous bound for loaded CI machines).
  EnvConfig small;
  Env env3(small);
  env3.reset(0);
  SimObservation o3 = env3.make_observation();
  auto t0 = std::chrono::steady_clock::now();
  for (int i = 0; i < 50; ++i) env3.observe(o3);
  double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count() / 50;
  MESSAGE("64x64 front frame: ", ms, " ms");
  CHECK(ms < 10.0);
}
