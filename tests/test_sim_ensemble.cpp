// Temporal ensembling of overlapping chunks (sim/action_ensemble.h) and the runner's cadence: the
// expected actions are computed here by hand from the weights' definitions.
#include <doctest/doctest.h>

#include <cmath>
#include <vector>

#include "sim/action_ensemble.h"
#include "sim/runner.h"
#include "sim/tasks.h"

using namespace evla::sim;

namespace {

// A chunk of H rows whose every row is `row`.
std::vector<float> constant_chunk(int H, std::vector<float> row) {
  std::vector<float> c;
  for (int r = 0; r < H; ++r) c.insert(c.end(), row.begin(), row.end());
  return c;
}

// Holds the arm still; the gripper channel of row r of call j is 0.01 j + 0.001 r, so the gripper
// command the next call sees (state[7]) identifies which calls and rows were mixed into it.
class GripCoder : public Agent {
 public:
  std::vector<float> seen;  // state[7] at each call
  void reset(uint64_t) override { seen.clear(); }
  StepResult act(const SimObservation& obs, float* chunk) override {
    const int j = static_cast<int>(seen.size());
    seen.push_back(obs.state[7]);
    for (int r = 0; r < horizon(); ++r)
      for (int d = 0; d < kActionDim; ++d) chunk[r * kActionDim + d] = d == 6 ? grip(j, r) : 0.f;
    return {};
  }
  int horizon() const override { return 16; }
  static float grip(int call, int row) { return 0.01f * float(call) + 0.001f * float(row); }
};

}  // namespace

TEST_CASE("ensemble: parse and name") {
  CHECK(ensemble_name(parse_ensemble("none")) == "none");
  CHECK_FALSE(parse_ensemble("none").enabled());
  const EnsembleOptions a = parse_ensemble("act");
  CHECK(a.mode == EnsembleMode::Exponential);
  CHECK(a.m == 0.0);
  CHECK(parse_ensemble("act:0.25").m == 0.25);
  CHECK(parse_ensemble("act:-1").m == -1.0);
  const EnsembleOptions b = parse_ensemble("adaptive");
  CHECK(b.mode == EnsembleMode::Adaptive);
  CHECK(b.alpha == doctest::Approx(0.1));
  CHECK(parse_ensemble("adaptive:2,grip=newest").newest_gripper);
  CHECK(ensemble_name(parse_ensemble("adaptive:2,grip=newest")) == "adaptive:2,grip=newest");
  CHECK(ensemble_name(parse_ensemble("act:0.5,grip=mean")) == "act:0.5");
  for (const char* bad : {"", "ACT", "act:", "act:x", "act:1e3", "adaptive:nan", "none:1", "none,grip=newest",
                          "act,grip=old", "mean"})
    CHECK_THROWS_AS(parse_ensemble(bad), SimError);
}

TEST_CASE("ensemble: weights, coverage and the ring against hand-computed means") {
  const int H = 4;
  const std::vector<float> A = constant_chunk(H, {1, 0, 0.2f}), B = constant_chunk(H, {0, 1, 0.8f});
  float out[3];
  SUBCASE("act:0 is the plain mean of the chunks covering the tick") {
    ActionEnsemble e(H, 3, parse_ensemble("act"));
    CHECK_FALSE(e.action(0, out));
    e.add(A.data(), 0);
    e.add(B.data(), 2);
    CHECK(e.predictions(1) == 1);
    CHECK(e.predictions(2) == 2);
    CHECK(e.predictions(4) == 1);  // A covers 0..3, B 2..5
    CHECK(e.predictions(6) == 0);
    REQUIRE(e.action(1, out));
    CHECK(out[0] == 1.f);
    CHECK(out[1] == 0.f);
    REQUIRE(e.action(3, out));
    CHECK(out[0] == doctest::Approx(0.5));
    CHECK(out[2] == doctest::Approx(0.5));
    REQUIRE(e.action(5, out));
    CHECK(out[1] == 1.f);
    CHECK_FALSE(e.action(6, out));
  }
  SUBCASE("act:ln 2 weighs the older prediction 1 and the newer 1/2") {
    ActionEnsemble e(H, 3, parse_ensemble("act:0.6931471805599453"));
    e.add(A.data(), 0);
    e.add(B.data(), 2);
    REQUIRE(e.action(2, out));
    CHECK(out[0] == doctest::Approx(1.0 / 1.5));  // (1 * 1 + 0.5 * 0) / 1.5
    CHECK(out[1] == doctest::Approx(0.5 / 1.5));
    CHECK(out[2] == doctest::Approx((0.2 + 0.5 * 0.8) / 1.5));
  }
  SUBCASE("adaptive:alpha weighs by exp(alpha cos) against the newest prediction") {
    ActionEnsemble e(H, 3, parse_ensemble("adaptive:1.5"));
    e.add(A.data(), 0);
    e.add(B.data(), 2);
    // cos(A, B) = 0.16 / (|A| |B|), |A| = sqrt(1.04), |B| = sqrt(1.64); cos(B, B) = 1.
    const double cos_ab = 0.16 / (std::sqrt(1.04) * std::sqrt(1.64));
    const double wa = std::exp(1.5 * cos_ab), wb = std::exp(1.5);
    REQUIRE(e.action(3, out));
    CHECK(out[0] == doctest::Approx(wa / (wa + wb)));
    CHECK(out[1] == doctest::Approx(wb / (wa + wb)));
    CHECK(out[2] == doctest::Approx((0.2 * wa + 0.8 * wb) / (wa + wb)));
  }
  SUBCASE("grip=newest takes channel 6 from the newest chunk") {
    ActionEnsemble e(H, 7, parse_ensemble("act,grip=newest"));
    std::vector<float> a(size_t(H) * 7, 0.f), b(size_t(H) * 7, 0.f);
    for (int r = 0; r < H; ++r) {
      a[r * 7 + 0] = 1.f;
      a[r * 7 + 6] = 1.f;
      b[r * 7 + 0] = 3.f;
      b[r * 7 + 6] = 0.f;
    }
    e.add(a.data(), 0);
    e.add(b.data(), 1);
    float o7[7];
    REQUIRE(e.action(2, o7));
    CHECK(o7[0] == doctest::Approx(2.0));
    CHECK(o7[6] == 0.f);
  }
  SUBCASE("the ring keeps the last H chunks; starts must not decrease") {
    ActionEnsemble e(H, 3, parse_ensemble("act"));
    for (int s = 0; s < H + 1; ++s) e.add((s == 0 ? B : A).data(), s);  // B (start 0) drops out
    REQUIRE(e.action(3, out));
    CHECK(out[0] == 1.f);  // only A copies (starts 1..3) cover tick 3
    CHECK(e.predictions(3) == 3);
    CHECK_THROWS_AS(e.add(A.data(), 2), SimError);
    e.reset();
    CHECK_FALSE(e.action(3, out));
  }
}

TEST_CASE("runner: cadence and ensembling execute the hand-computed gripper commands") {
  EnvConfig cfg;
  cfg.task = TaskId::OpenDrawer;
  cfg.render = false;
  Env env(cfg);
  GripCoder agent;
  RunnerOptions ro;
  ro.max_ticks = 30;
  const int H = agent.horizon();

  SUBCASE("no ensemble, every tick: each call sees the previous call's row 0") {
    ro.execute_actions = 1;
    run_episode(env, agent, 3, ro);
    REQUIRE(agent.seen.size() == 30);
    for (int n = 1; n < 30; ++n) CHECK(agent.seen[n] == doctest::Approx(GripCoder::grip(n - 1, 0)).epsilon(1e-6));
  }
  SUBCASE("act:0, every tick: the mean over the calls whose chunks cover the last tick") {
    ro.execute_actions = 1;
    ro.ensemble = parse_ensemble("act");
    run_episode(env, agent, 3, ro);
    REQUIRE(agent.seen.size() == 30);
    for (int n = 1; n < 30; ++n) {
      // Call j's chunk starts at tick j; the tick before call n is n - 1, row n - 1 - j of call j.
      double sum = 0;
      int k = 0;
      for (int j = std::max(0, n - H); j <= n - 1; ++j, ++k) sum += GripCoder::grip(j, n - 1 - j);
      CHECK(agent.seen[n] == doctest::Approx(sum / k).epsilon(1e-5));
    }
  }
  SUBCASE("act:m, every 4 ticks: exp(-m i) over the calls covering the last tick, oldest first") {
    ro.execute_actions = 4;
    ro.ensemble = parse_ensemble("act:0.5");
    run_episode(env, agent, 3, ro);
    REQUIRE(agent.seen.size() >= 7);
    for (int n = 1; n < static_cast<int>(agent.seen.size()); ++n) {
      const int t = 4 * n - 1;  // call j starts at tick 4 j
      double sum = 0, wsum = 0;
      int i = 0;
      for (int j = 0; j < n; ++j) {
        const int row = t - 4 * j;
        if (row >= H) continue;
        const double w = std::exp(-0.5 * i++);
        sum += w * GripCoder::grip(j, row);
        wsum += w;
      }
      CHECK(agent.seen[n] == doctest::Approx(sum / wsum).epsilon(1e-5));
    }
  }
  SUBCASE("ensembling and replan_on_grip exclude each other") {
    ro.ensemble = parse_ensemble("act");
    ro.replan_on_grip = true;
    CHECK_THROWS_AS(run_episode(env, agent, 3, ro), SimError);
  }
}
