// RunnerOptions::replan_on_grip: a chunk stops before its first gripper change after index 0, so
// the next call decides that change from a fresh observation.
#include <doctest/doctest.h>

#include <vector>

#include "sim/runner.h"
#include "sim/tasks.h"

using namespace evla::sim;

namespace {

void set_grip(std::vector<float>& chunk, std::initializer_list<float> grips) {
  int i = 0;
  for (float g : grips) chunk[size_t(i++) * kActionDim + 6] = g;
}

// Holds the arm still and plans "open for 3 actions, then close": every chunk has its change at index 3.
class CloseAtThree : public Agent {
 public:
  std::vector<double> call_times;
  std::vector<float> grip_state_at_call;  // state[7]: the gripper opening seen by each call
  void reset(uint64_t) override {
    call_times.clear();
    grip_state_at_call.clear();
  }
  StepResult act(const SimObservation& obs, float* chunk) override {
    call_times.push_back(obs.time_s);
    grip_state_at_call.push_back(obs.state[7]);
    for (int i = 0; i < horizon() * kActionDim; ++i) chunk[i] = 0.f;
    for (int i = 0; i < horizon(); ++i) chunk[i * kActionDim + 6] = i < 3 ? 1.f : 0.f;
    return {};
  }
  int horizon() const override { return 16; }
};

}  // namespace

TEST_CASE("sim: actions_before_grip_change counts the actions before the first change after index 0") {
  std::vector<float> c(size_t(16) * kActionDim, 1.f);
  CHECK(actions_before_grip_change(c.data(), 8) == 8);  // no change
  set_grip(c, {1, 1, 1, 0, 0});
  CHECK(actions_before_grip_change(c.data(), 8) == 3);
  CHECK(actions_before_grip_change(c.data(), 3) == 3);  // the change lies beyond the executed part
  set_grip(c, {0, 1, 1, 1, 1, 1, 1, 1});                 // a change at index 0 runs; the next one stops
  CHECK(actions_before_grip_change(c.data(), 8) == 1);
  set_grip(c, {0.6f, 0.4f});                             // 0.5 is the threshold
  CHECK(actions_before_grip_change(c.data(), 8) == 1);
}

TEST_CASE("sim: replan_on_grip calls again before the gripper changes and holds still meanwhile") {
  EnvConfig cfg;
  cfg.task = TaskId::PickPlace;
  Env env(cfg);
  CloseAtThree agent;
  RunnerOptions ro;
  ro.max_ticks = 24;
  ro.latency = LatencyMode::Fixed;
  ro.fixed_latency_s = 0.2;  // two ticks of thinking per call

  run_episode(env, agent, 5, ro);
  // Off: calls every 8 actions plus the latency, and the close at index 3 executes open-loop.
  REQUIRE(agent.call_times.size() >= 2);
  CHECK(agent.call_times[1] == doctest::Approx(1.0));  // 0.2 s thinking + 8 ticks
  CHECK(agent.grip_state_at_call[1] < agent.grip_state_at_call[0]);  // closed in between

  ro.replan_on_grip = true;
  run_episode(env, agent, 5, ro);
  REQUIRE(agent.call_times.size() >= 4);
  // On: every call stops after 3 actions and the arm holds (gripper open) while the next one thinks.
  for (size_t k = 1; k < 4; ++k) {
    CHECK(agent.call_times[k] - agent.call_times[k - 1] == doctest::Approx(0.5));
    CHECK(agent.grip_state_at_call[k] == doctest::Approx(agent.grip_state_at_call[0]).epsilon(0.02));
  }
}
