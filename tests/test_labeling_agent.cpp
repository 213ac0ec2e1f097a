// DAgger labelling (eval/labeling_agent.h): the learner's chunks are executed, the expert's
// chunks for the same states are recorded.
#include <doctest/doctest.h>

#include <cmath>

#include "sim/expert.h"
#include "sim/runner.h"
#include "sim/tasks.h"
#include "eval/labeling_agent.h"

using namespace evla;

namespace {

// A learner that moves dx metres in x per action (0: it never moves), gripper open.
class ConstantLearner : public sim::Agent {
 public:
  explicit ConstantLearner(float dx = 0.f) : dx_(dx) {}
  void reset(uint64_t) override { calls = 0; }
  sim::StepResult act(const sim::SimObservation&, float* chunk) override {
    for (int i = 0; i < 16; ++i)
      for (int d = 0; d < sim::kActionDim; ++d) chunk[i * sim::kActionDim + d] = d == 0 ? dx_ : (d == 6 ? 1.f : 0.f);
    ++calls;
    return {};
  }
  int horizon() const override { return 16; }
  int calls = 0;

 private:
  float dx_;
};

}  // namespace

TEST_CASE("labeling agent: executes the learner, records the expert's chunk for the visited state") {
  sim::EnvConfig cfg;
  cfg.task = sim::TaskId::PickPlace;
  sim::Env env(cfg);
  ConstantLearner learner;
  eval::LabelingAgent agent(learner, env);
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

TEST_CASE("labeling agent: label_every_tick records the expert's label at every tick, the episode unchanged") {
  sim::EnvConfig cfg;
  cfg.task = sim::TaskId::PickPlace;
  sim::RunnerOptions ro;
  ro.execute_actions = 8;
  ro.max_ticks = 24;
  ro.record_steps = true;

  sim::Env env(cfg);
  ConstantLearner learner(0.01f);
  eval::LabelingAgent agent(learner, env);
  const sim::EpisodeResult sparse = sim::run_episode(env, agent, 7, ro);
  REQUIRE(sparse.steps.size() == 3);
  ro.label_every_tick = true;
  const sim::EpisodeResult dense = sim::run_episode(env, agent, 7, ro);
  CHECK(learner.calls == 3);  // only the labeller was asked in between
  CHECK(dense.calls == sparse.calls);
  CHECK(dense.ticks == sparse.ticks);
  REQUIRE(dense.steps.size() == 24);  // 3 calls + 7 ticks inside each of their chunks
  for (size_t k = 0; k < dense.steps.size(); ++k) {
    const auto& s = dense.steps[k];
    CHECK(s.time_s == doctest::Approx(0.1 * double(k)));
    CHECK(s.action[0] == doctest::Approx(0.01f));  // the learner's action executed from this state
    if (k % 8 == 0) {
      // The calls' records: the same states as without the extra ones (the labels may differ: the
      // expert keeps its phase between calls, and now it is asked every tick, as in `evla sim`).
      CHECK(s.state == sparse.steps[k / 8].state);
    } else {
      CHECK(s.state[0] > dense.steps[k - 1].state[0] + 0.005f);  // the arm slid on between records
      double travel = 0;  // an expert's label heads for the cube, not along the learner's +x
      for (int i = 0; i < 16; ++i) travel += std::fabs(s.chunk[i * sim::kActionDim + 1]);
      CHECK(travel > 0.005);
    }
  }

  // An agent without a labeller gets no extra records.
  ConstantLearner plain(0.01f);
  const sim::EpisodeResult alone = sim::run_episode(env, plain, 7, ro);
  CHECK(alone.steps.size() == 3);
}
