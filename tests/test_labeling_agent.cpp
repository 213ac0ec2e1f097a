// DAgger labelling (tools/evla/labeling_agent.h): the learner's chunks are executed, the expert's
// chunks for the same states are recorded.
#include <doctest/doctest.h>

#include <cmath>

#include "sim/expert.h"
#include "sim/runner.h"
#include "sim/tasks.h"
#include "tools/evla/labeling_agent.h"

using namespace evla;

namespace {

// A learner that never moves: zero deltas, gripper open.
class StillLearner : public sim::Agent {
 public:
  void reset(uint64_t) override { calls = 0; }
  sim::StepResult act(const sim::SimObservation&, float* chunk) override {
    for (int i = 0; i < 16; ++i)
      for (int d = 0; d < sim::kActionDim; ++d) chunk[i * sim::kActionDim + d] = d == 6 ? 1.f : 0.f;
    ++calls;
    return {};
  }
  int horizon() const override { return 16; }
  int calls = 0;
};

}  // namespace

TEST_CASE("labeling agent: executes the learner, records the expert's chunk for the visited state") {
  sim::EnvConfig cfg;
  cfg.task = sim::TaskId::PickPlace;
  sim::Env env(cfg);
  StillLearner learner;
  tool::LabelingAgent agent(learner, env);
  sim::RunnerOptions ro;
  ro.execute_actions = 8;
  ro.max_ticks = 24;
  ro.record_steps = true;
  const sim::EpisodeResult r = sim::run_episode(env, agent, 5, ro);
  REQUIRE(r.steps.size() == 3);
  CHECK(learner.calls == 3);
  CHECK_FALSE(r.success);

  // The arm held still: the learner's zero chunks were executed, not the expert's.
  for (const auto& s : r.steps)
    for (int d = 0; d < 3; ++d) CHECK(std::fabs(s.state[d] - r.steps[0].state[d]) < 2e-3);

  // The recorded chunk of the first call is what a fresh expert says for the same first state.
  sim::Env env2(cfg);
  auto expert = sim::make_expert(env2);
  env2.reset(5);
  expert->reset(5);
  sim::SimObservation obs = env2.make_observation();
  env2.observe(obs);
  std::vector<float> want(16 * sim::kActionDim);
  expert->act(obs, want.data());
  CHECK(r.steps[0].chunk == want);
  // And it moves: the expert heads for the cube while the learner stays.
  double travel = 0;
  for (int i = 0; i < 16; ++i) travel += std::fabs(want[i * sim::kActionDim]) + std::fabs(want[i * sim::kActionDim + 1]);
  CHECK(travel > 0.01);
  // Later calls are labelled from the states the learner reached (the start pose again): the
  // expert keeps asking to move.
  double later = 0;
  for (int i = 0; i < 16; ++i) later += std::fabs(r.steps[2].chunk[i * sim::kActionDim]) + std::fabs(r.steps[2].chunk[i * sim::kActionDim + 1]);
  CHECK(later > 0.01);
}
