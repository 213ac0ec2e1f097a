// The plan-change signal (scheduler/plan_change.h): values computed by hand on synthetic chunks,
// its timing inside the ladder (measured after a call, seen by the next one), and the `plan`
// scheduler input.
#include <doctest/doctest.h>

#include <cmath>
#include <limits>
#include <vector>

#include "core/error.h"
#include "eval/model_source.h"
#include "runtime/policy.h"
#include "scheduler/factory.h"
#include "scheduler/instruction_code.h"
#include "scheduler/plan_change.h"
#include "scheduler/ppo/actor_critic.h"
#include "scheduler/scheduled_policy.h"
#include "test_helpers.h"

using namespace evla;
using namespace evla::sched;

namespace {
ActionChunk chunk_of(int K, int A, float base) {
  ActionChunk c;
  c.horizon = K;
  c.action_dim = A;
  c.data.resize(size_t(K) * A);
  for (size_t i = 0; i < c.data.size(); ++i) c.data[i] = base + 0.001f * float(i);
  return c;
}
std::unique_ptr<Policy> golden_flow_policy() {
  PolicyOptions o;
  o.threads = 1;
  return Policy::load(test::data_path("golden_flow"), o);
}
float& at(ActionChunk& c, int k, int d) { return c.data[size_t(k) * c.action_dim + d]; }

// The signal written out from its definition, for chunks of the sim layout.
double hand_trans(const ActionChunk& c, const ActionChunk& p, int s) {
  double cum[3] = {0, 0, 0}, worst = 0;
  for (int k = 0; k + s < c.horizon; ++k) {
    double sq = 0;
    for (int d = 0; d < 3; ++d) {
      cum[d] += double(c.at(k, d)) - p.at(k + s, d);
      sq += cum[d] * cum[d];
    }
    worst = std::max(worst, std::sqrt(sq));
  }
  return worst / 0.01;
}
}  // namespace

TEST_CASE("plan change: the aligned path correction and the gripper-target correction of a fresh plan") {
  const int K = 4, A = 7;
  PlanChange pc(K, A, 1);
  ActionChunk p = chunk_of(K, A, 0.f);
  pc.update(p, true);
  CHECK(pc.trans() == 0.f);  // no previous chunk yet
  CHECK(pc.grip() == 0.f);

  // The new plan continues the old one moved by one row, with corrections.
  ActionChunk c = chunk_of(K, A, 0.f);
  for (int k = 0; k + 1 < K; ++k)
    for (int d = 0; d < A; ++d) at(c, k, d) = p.at(k + 1, d);
  at(c, 1, 0) += 0.005f;  // x of the path from row 1 on: 5 mm
  at(c, 2, 1) += 0.004f;  // then y by 4 mm: the worst point is sqrt(5^2 + 4^2) mm away
  at(c, 0, 6) -= 0.3f;    // the gripper target of row 0
  for (int d = 0; d < A; ++d) at(c, K - 1, d) = 9.f;  // the row past the old plan: not compared
  pc.update(c, true);
  CHECK(pc.trans() == doctest::Approx(std::sqrt(25.0 + 16.0) / 10.0).epsilon(1e-4));
  CHECK(pc.grip() == doctest::Approx(0.3).epsilon(1e-4));
  CHECK(pc.flops() > 0);

  // A reused plan carries the value but becomes the chunk the next fresh plan is compared with.
  const float kept = pc.trans();
  ActionChunk same = c;
  pc.update(same, false);
  CHECK(pc.trans() == kept);
  ActionChunk next = chunk_of(K, A, 0.f);
  for (int k = 0; k + 1 < K; ++k)
    for (int d = 0; d < A; ++d) at(next, k, d) = same.at(k + 1, d);
  pc.update(next, true);
  CHECK(pc.trans() == doctest::Approx(0.0).epsilon(1e-6));  // an exact continuation: no correction
  CHECK(pc.grip() == 0.f);

  pc.reset();
  CHECK(pc.trans() == 0.f);
}

TEST_CASE("plan change: unknown shift, no overlap, non-finite and wrong-shape chunks") {
  const int K = 4, A = 7;
  ActionChunk a = chunk_of(K, A, 0.f), b = chunk_of(K, A, 1.f);
  for (int s : {0, 4, 6}) {
    INFO(s);
    PlanChange pc(K, A, s);
    pc.update(a, true);
    pc.update(b, true);
    CHECK(pc.trans() == 0.f);  // shift 0: unknown; shift >= K: the plans share no row
    CHECK(pc.grip() == 0.f);
  }
  PlanChange pc(K, A, 1);
  pc.update(a, true);
  ActionChunk bad = b;
  at(bad, 2, 3) = std::numeric_limits<float>::quiet_NaN();
  pc.update(bad, true);
  CHECK(std::isnan(pc.trans()));  // a non-finite signal forces the next step full
  CHECK(std::isnan(pc.grip()));
  pc.update(b, true);  // not compared with the bad chunk: no previous one
  CHECK(pc.trans() == 0.f);
  pc.update(a, true);
  CHECK(pc.trans() > 0.f);

  ActionChunk wrong = chunk_of(3, A, 0.f);
  CHECK_THROWS_WITH_AS(pc.update(wrong, true), doctest::Contains("not the model's 4 x 7"), Error);
  CHECK_THROWS_AS(PlanChange(0, A, 1), Error);
  CHECK_THROWS_AS(PlanChange(K, A, -1), Error);
}

TEST_CASE("scheduler: the plan change of a call is seen by the next call, and only with the executed shift") {
  std::unique_ptr<Policy> policy = golden_flow_policy();
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  const int K = policy->model().config().head.horizon, A = policy->model().config().head.action_dim;
  REQUIRE(A == 7);
  for (int shift : {0, 2}) {
    INFO(shift);
    auto full = make_scheduling_policy("full");
    LadderOptions opt;
    opt.executed_actions = shift;
    ScheduledPolicy s(*policy, *full, opt);
    s.reset(3, 100);
    std::vector<ActionChunk> chunks;
    for (int t = 0; t < 4; ++t) {
      ActionChunk c = policy->make_chunk();
      // The state moves, so consecutive full plans differ.
      eval::OwnedObservation o = obs;
      o.state[0] += 0.01f * float(t);
      s.step(o.view(), c);
      const Signals& xi = s.record().xi;
      if (t < 2 || shift == 0) {
        CHECK(xi.plan_trans == 0.f);
        CHECK(xi.plan_grip == 0.f);
      } else {
        CHECK(xi.plan_trans == doctest::Approx(hand_trans(chunks[t - 1], chunks[t - 2], shift)).epsilon(1e-4));
      }
      chunks.push_back(c);
    }
    if (shift > 0) CHECK(hand_trans(chunks[3], chunks[2], shift) > 0.0);  // the plans differ
    (void)K;
  }
}

TEST_CASE("ppo: the plan input widens the network to 10 inputs, the task input to 14; without them 8, as before") {
  FeatureSubset with = FeatureSubset::parse("speed,progress,age,plan");
  CHECK(with.use[8]);
  CHECK(with.use[9]);
  CHECK(with.inputs() == 10);
  CHECK(with.name() == "speed,progress,age,plan");
  CHECK(FeatureSubset::parse("speed,progress,age").inputs() == 8);
  CHECK(FeatureSubset::parse("speed,task").inputs() == 14);
  CHECK(FeatureSubset::parse("speed,progress,age,task").name() == "speed,progress,age,task");
  CHECK_THROWS_WITH_AS(FeatureSubset::parse("speed,plans"), doctest::Contains("unknown feature 'plans'"), Error);

  test::TempDir dir("sched-plan");
  ActorCritic net(8, 5, with.inputs());
  net.features = with;
  net.save(dir.str("plan.safetensors"));
  ActorCritic back = ActorCritic::load(dir.str("plan.safetensors"));
  CHECK(back.pi.sizes()[0] == 10);
  CHECK(back.features.name() == "speed,progress,age,plan");
  Signals xi;
  xi.plan_trans = 2.5f;
  xi.plan_grip = 0.5f;
  xi.rho = 0.3f;  // outside the subset
  float x[Signals::kSize];
  back.input(xi, x);
  CHECK(x[8] == 2.5f);
  CHECK(x[9] == 0.5f);
  CHECK(x[0] == 0.f);
  // The same input through the saved and the loaded network.
  float y[Signals::kSize];
  net.input(xi, y);
  const float* la = net.pi.forward(y);
  std::vector<float> a(la, la + kLogits);
  const float* lb = back.pi.forward(x);
  for (int i = 0; i < kLogits; ++i) CHECK(lb[i] == a[i]);
  CHECK_THROWS_AS(ActorCritic(8, 1, Signals::kSize + 1), Error);
}

TEST_CASE("threshold: plan_fresh and plan_grip_fresh force a fresh head above their bounds") {
  const ThresholdParams p = parse_threshold_params("rho1=0,rho2=0,rho3=0,rho4=0,plan_fresh=1.5,plan_grip_fresh=0.2", "t");
  CHECK(p.plan_fresh == 1.5f);
  CHECK(p.plan_grip_fresh == 0.2f);
  ThresholdPolicy t(p);
  Signals xi;
  CHECK(t.teacher(xi).head == 2);  // calm: v_trans 0 < trans_smooth
  xi.plan_trans = 1.5f;
  CHECK(t.teacher(xi).head == 2);  // at the bound
  xi.plan_trans = 1.6f;
  CHECK(t.teacher(xi).head == 0);
  CHECK(t.teacher(xi).backbone == 4);  // the backbone rule is the rho rule's
  xi.plan_trans = 0.f;
  xi.plan_grip = 0.25f;
  CHECK(t.teacher(xi).head == 0);
  // Off by default.
  xi.plan_trans = 100.f;
  xi.plan_grip = 1.f;
  CHECK(ThresholdPolicy(parse_threshold_params("rho1=0,rho2=0,rho3=0,rho4=0", "t")).teacher(xi).head == 2);
  CHECK_THROWS_AS(parse_threshold_params("plan_fresh=x", "t"), Error);
}

TEST_CASE("instruction code: unit length, the same for the same words in any order, zero for none") {
  float a[kInstructionCodeDims], b[kInstructionCodeDims], c[kInstructionCodeDims], z[kInstructionCodeDims];
  const std::vector<int> stack = {5, 17, 3, 17, 9}, shuffled = {17, 9, 5, 3, 17}, drawer = {5, 22, 40};
  instruction_code(stack, a);
  instruction_code(shuffled, b);
  instruction_code(drawer, c);
  instruction_code({}, z);
  double na = 0, dot = 0;
  for (int d = 0; d < kInstructionCodeDims; ++d) {
    na += double(a[d]) * a[d];
    dot += double(a[d]) * c[d];
    CHECK(a[d] == doctest::Approx(b[d]).epsilon(1e-6));  // a bag of words: order does not matter
    CHECK(z[d] == 0.f);
  }
  CHECK(na == doctest::Approx(1.0).epsilon(1e-5));
  CHECK(dot < 0.999);  // another instruction, another code
  // The hash is fixed: one id's code is the normalised vector of its hashed coordinates, the
  // same in every build (a scheduler file keeps its meaning).
  float one[kInstructionCodeDims];
  instruction_code(std::vector<int>{1}, one);
  float again[kInstructionCodeDims];
  instruction_code(std::vector<int>{1, 1, 1}, again);
  for (int d = 0; d < kInstructionCodeDims; ++d) CHECK(one[d] == doctest::Approx(again[d]).epsilon(1e-6));
}

TEST_CASE("scheduler: the ladder gives the decision the code of the instruction the step runs") {
  std::unique_ptr<Policy> policy = golden_flow_policy();
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  auto full = make_scheduling_policy("stride-2");
  ScheduledPolicy s(*policy, *full);
  s.reset(1, 100);
  ActionChunk c = policy->make_chunk();
  s.step(obs.view(), c);
  float want[kInstructionCodeDims];
  instruction_code(policy->model().text_ids(), want);
  for (int d = 0; d < kInstructionCodeDims; ++d) CHECK(s.record().xi.task[d] == want[d]);
  double n = 0;
  for (float v : s.record().xi.task) n += double(v) * v;
  CHECK(n == doctest::Approx(1.0).epsilon(1e-5));
}
