// DART-style demonstrations (RunnerOptions::action_noise_m) and the long replanning episodes they
// produce: the expert's plan rotation stays a rotation (a plan that squared its own scale error
// every call would overflow after ~60 calls).
#include <doctest/doctest.h>

#include <cmath>

#include "sim/expert.h"
#include "sim/math.h"
#include "sim/runner.h"
#include "sim/tasks.h"

using namespace evla::sim;

namespace {

EpisodeResult run(TaskId task, uint64_t seed, double noise, int max_ticks = 0) {
  EnvConfig cfg;
  cfg.task = task;
  Env env(cfg);
  auto expert = make_expert(env);
  RunnerOptions ro;
  ro.execute_actions = 1;  // replan every tick, as the training recordings do
  ro.action_noise_m = noise;
  ro.record_steps = true;
  ro.max_ticks = max_ticks;
  return run_episode(env, *expert, seed, ro);
}

bool all_finite(const EpisodeResult& r) {
  for (const auto& s : r.steps)
    for (float v : s.chunk)
      if (!std::isfinite(v)) return false;
  return true;
}

}  // namespace

TEST_CASE("sim: action noise perturbs the executed path, keeps the recorded chunks clean and is deterministic") {
  const EpisodeResult clean = run(TaskId::PickPlace, 11, 0.0);
  const EpisodeResult a = run(TaskId::PickPlace, 11, 0.004);
  const EpisodeResult b = run(TaskId::PickPlace, 11, 0.004);
  REQUIRE(clean.steps.size() > 2);
  REQUIRE(a.steps.size() > 2);
  // The first observation comes before any executed action: same state, same expert chunk.
  CHECK(a.steps[0].chunk == clean.steps[0].chunk);
  // After a few noisy ticks the arm is somewhere else, and the expert's chunk differs.
  bool differs = false;
  for (size_t k = 1; k < std::min(a.steps.size(), clean.steps.size()); ++k)
    for (int d = 0; d < 3; ++d)
      if (std::fabs(a.steps[k].state[d] - clean.steps[k].state[d]) > 1e-4f) differs = true;
  CHECK(differs);
  // Same seed, same noise: the same episode.
  REQUIRE(a.steps.size() == b.steps.size());
  for (size_t k = 0; k < a.steps.size(); ++k) CHECK(a.steps[k].state == b.steps[k].state);
  CHECK(a.success == b.success);
  CHECK(all_finite(a));
}

TEST_CASE("sim: the expert replanning every tick stays finite over a long noisy episode") {
  // Stack, seed 7, noise 2 mm: 58 calls in, the expert's plan rotation overflowed to NaN before
  // the fix (and the NaN action then aborted ODE). That episode now ends sooner (the expert picks a
  // cube released off the goal again); seed 8 at 6 mm runs the whole step limit.
  const EpisodeResult r = run(TaskId::Stack, 8, 0.006);
  CHECK(r.steps.size() > 60);
  CHECK(all_finite(r));
  // A whole step limit of calls without success still plans finite chunks.
  const EpisodeResult longest = run(TaskId::ConveyorPick, 3, 0.01);
  CHECK(all_finite(longest));
}

TEST_CASE("sim: orthonormalized gives a rotation back from a drifted product") {
  M3 r = rot_exp(V3{0.3, -0.2, 0.9});
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r.m[i][j] *= 1.001;  // scale error of a drifted product
  const M3 o = orthonormalized(r);
  const M3 p = o * transpose(o);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) CHECK(p.m[i][j] == doctest::Approx(i == j ? 1.0 : 0.0).epsilon(1e-12));
  const V3 w = rot_log(o);
  CHECK(w.x == doctest::Approx(0.3).epsilon(1e-6));
  CHECK(w.z == doctest::Approx(0.9).epsilon(1e-6));
}

TEST_CASE("sim: a bad action-noise value is refused") {
  EnvConfig cfg;
  Env env(cfg);
  auto expert = make_expert(env);
  RunnerOptions ro;
  ro.action_noise_m = -0.001;
  CHECK_THROWS_WITH_AS(run_episode(env, *expert, 1, ro), doctest::Contains("action noise"), SimError);
  ro.action_noise_m = std::nan("");
  CHECK_THROWS_AS(run_episode(env, *expert, 1, ro), SimError);
}
