// PPO's returns and the trainer's rewards against hand-computed values: GAE over a 3-step
// episode (discounting, lambda, bootstrapping, episode boundaries) and the stage-1 / stage-2
// reward of a decision (eval/scheduler_trainer.h, docs/SCHEDULER.md "Rewards").
#include <doctest/doctest.h>

#include <vector>

#include "scheduler/ppo/maskable_ppo.h"
#include "eval/scheduler_trainer.h"
#include "test_helpers.h"

using namespace evla;
using namespace evla::sched;

namespace {

// A buffer of three transitions with rewards r, values v and done flags d.
void fill(MaskablePpo& ppo, const float (&r)[3], const float (&v)[3], const bool (&d)[3]) {
  ppo.buffer().clear();
  for (int t = 0; t < 3; ++t) {
    Transition tr;
    tr.reward = r[t];
    tr.value = v[t];
    tr.done = d[t];
    ppo.buffer().push_back(tr);
  }
}

}  // namespace

TEST_CASE("ppo: GAE of a hand-computed 3-step episode, bootstrapped, and across an episode end") {
  ActorCritic net(8, 1);
  PpoConfig cfg;  // gamma 0.99, lambda 0.95: gamma * lambda = 0.9405
  REQUIRE(cfg.gamma == 0.99f);
  REQUIRE(cfg.gae_lambda == 0.95f);
  MaskablePpo ppo(net, cfg);
  const float r[3] = {1.f, 0.f, 2.f}, v[3] = {0.5f, 0.4f, 0.3f};

  SUBCASE("the rollout ends mid-episode: the last step bootstraps from last_value 0.2") {
    fill(ppo, r, v, {false, false, false});
    ppo.compute_returns(0.2f);
    // delta_2 = 2 + 0.99 * 0.2 - 0.3 = 1.898                 A_2 = 1.898
    // delta_1 = 0 + 0.99 * 0.3 - 0.4 = -0.103                A_1 = -0.103 + 0.9405 * 1.898 = 1.682069
    // delta_0 = 1 + 0.99 * 0.4 - 0.5 = 0.896                 A_0 = 0.896 + 0.9405 * 1.682069 = 2.4779858945
    // returns R_t = A_t + V_t: 2.9779858945, 2.082069, 2.198
    const auto& b = ppo.buffer();
    CHECK(b[2].advantage == doctest::Approx(1.898).epsilon(1e-6));
    CHECK(b[1].advantage == doctest::Approx(1.682069).epsilon(1e-6));
    CHECK(b[0].advantage == doctest::Approx(2.4779858945).epsilon(1e-6));
    CHECK(b[2].ret == doctest::Approx(2.198).epsilon(1e-6));
    CHECK(b[1].ret == doctest::Approx(2.082069).epsilon(1e-6));
    CHECK(b[0].ret == doctest::Approx(2.9779858945).epsilon(1e-6));
  }
  SUBCASE("the episode ends at the last step: no bootstrap (last_value 5 is ignored)") {
    fill(ppo, r, v, {false, false, true});
    ppo.compute_returns(5.f);
    // delta_2 = 2 - 0.3 = 1.7                                A_2 = 1.7
    // delta_1 = -0.103                                       A_1 = -0.103 + 0.9405 * 1.7 = 1.49585
    // delta_0 = 0.896                                        A_0 = 0.896 + 0.9405 * 1.49585 = 2.302846925
    const auto& b = ppo.buffer();
    CHECK(b[2].advantage == doctest::Approx(1.7).epsilon(1e-6));
    CHECK(b[1].advantage == doctest::Approx(1.49585).epsilon(1e-6));
    CHECK(b[0].advantage == doctest::Approx(2.302846925).epsilon(1e-6));
    CHECK(b[0].ret == doctest::Approx(2.802846925).epsilon(1e-6));
  }
  SUBCASE("an episode ends at step 1: neither its value nor its advantage reaches step 1 from step 2") {
    fill(ppo, r, v, {false, true, false});
    ppo.compute_returns(0.2f);
    // A_2 = 1.898 (bootstrapped as above)
    // delta_1 = 0 + 0 - 0.4 = -0.4 (done: no next value)    A_1 = -0.4 (done: no carry)
    // delta_0 = 0.896                                        A_0 = 0.896 + 0.9405 * -0.4 = 0.5198
    const auto& b = ppo.buffer();
    CHECK(b[2].advantage == doctest::Approx(1.898).epsilon(1e-6));
    CHECK(b[1].advantage == doctest::Approx(-0.4).epsilon(1e-6));
    CHECK(b[1].ret == doctest::Approx(0.0).epsilon(1e-6));
    CHECK(b[0].advantage == doctest::Approx(0.5198).epsilon(1e-6));
    CHECK(b[0].ret == doctest::Approx(1.0198).epsilon(1e-6));
  }
  SUBCASE("other gamma and lambda: gamma 0.5, lambda 0.25") {
    PpoConfig c2;
    c2.gamma = 0.5f;
    c2.gae_lambda = 0.25f;
    MaskablePpo p2(net, c2);
    fill(p2, r, v, {false, false, false});
    p2.compute_returns(0.2f);
    // delta_2 = 2 + 0.5 * 0.2 - 0.3 = 1.8                    A_2 = 1.8
    // delta_1 = 0 + 0.5 * 0.3 - 0.4 = -0.25                  A_1 = -0.25 + 0.125 * 1.8 = -0.025
    // delta_0 = 1 + 0.5 * 0.4 - 0.5 = 0.7                    A_0 = 0.7 + 0.125 * -0.025 = 0.696875
    const auto& b = p2.buffer();
    CHECK(b[2].advantage == doctest::Approx(1.8).epsilon(1e-6));
    CHECK(b[1].advantage == doctest::Approx(-0.025).epsilon(1e-5));
    CHECK(b[0].advantage == doctest::Approx(0.696875).epsilon(1e-6));
  }
}

TEST_CASE("trainer: the reward of a decision, stage 1 and stage 2, and the success bonus at the episode end") {
  eval::TrainerOptions o;  // lambda_C 0.02, lambda_B 0.01, lambda_H 0.01, lambda_R 0.002, r_succ 1
  StepRecord r;
  r.flops = 50;  // half of the full step's 100
  r.decision = {3, 2};
  const Decision teacher{1, 0};
  // stage 1: -0.02 * 0.5 - 0.01 * |3 - 1| / 4 - 0.01 * |2 - 0| / 2 - 0.002 * k(3) / 3, k(3) = 2
  //        = -0.01 - 0.005 - 0.01 - 0.0013333 = -0.0263333
  o.stage = 1;
  CHECK(sched::decision_reward(o.reward_weights(), r, teacher, 100.0) == doctest::Approx(-0.0263333333).epsilon(1e-5));
  // stage 2: the teacher terms dropped: -0.01 - 0.0013333 = -0.0113333
  o.stage = 2;
  CHECK(sched::decision_reward(o.reward_weights(), r, teacher, 100.0) == doctest::Approx(-0.0113333333).epsilon(1e-5));
  // Full compute agreeing with the teacher: -0.02 * 1 = -0.02 in both stages (k(0) = 0).
  StepRecord full;
  full.flops = 100;
  full.decision = {0, 0};
  CHECK(sched::decision_reward(o.reward_weights(), full, Decision{0, 0}, 100.0) == doctest::Approx(-0.02).epsilon(1e-6));
  o.stage = 1;
  CHECK(sched::decision_reward(o.reward_weights(), full, Decision{0, 0}, 100.0) == doctest::Approx(-0.02).epsilon(1e-6));
  // Level 4 (k = 3) against a teacher at (0, 1), 25% of the FLOPs, other lambdas:
  // -0.1 * 0.25 - 0.2 * 4 / 4 - 0.3 * 1 / 2 - 0.4 * 3 / 3 = -0.025 - 0.2 - 0.15 - 0.4 = -0.775
  o.lambda_c = 0.1f;
  o.lambda_b = 0.2f;
  o.lambda_h = 0.3f;
  o.lambda_r = 0.4f;
  StepRecord deep;
  deep.flops = 25;
  deep.decision = {4, 0};
  CHECK(sched::decision_reward(o.reward_weights(), deep, Decision{0, 1}, 100.0) == doctest::Approx(-0.775).epsilon(1e-6));
  // Per tick: at one call every 2 ticks each decision's terms are 2/8 of that; at 8 ticks unchanged.
  o.reward_per_tick = true;
  o.execute_actions = 2;
  CHECK(sched::decision_reward(o.reward_weights(), deep, Decision{0, 1}, 100.0) == doctest::Approx(-0.775 * 0.25).epsilon(1e-6));
  o.execute_actions = 8;
  CHECK(sched::decision_reward(o.reward_weights(), deep, Decision{0, 1}, 100.0) == doctest::Approx(-0.775).epsilon(1e-6));
  o.reward_per_tick = false;

  // The episode's last decision gets r_succ if it succeeded, and is marked done.
  std::vector<Transition> buf(5);
  for (int i = 0; i < 5; ++i) buf[i].reward = -0.1f * i;
  sched::end_episode(buf, 2, true, 1.f);
  CHECK(buf[4].done);
  CHECK(buf[4].reward == doctest::Approx(-0.4 + 1.0).epsilon(1e-6));
  CHECK_FALSE(buf[3].done);
  CHECK(buf[3].reward == doctest::Approx(-0.3).epsilon(1e-6));
  // A failure: done too, no bonus.
  std::vector<Transition> failed(3);
  for (int i = 0; i < 3; ++i) failed[i].reward = -0.1f * i;
  sched::end_episode(failed, 1, false, 1.f);
  CHECK(failed[2].done);
  CHECK(failed[2].reward == doctest::Approx(-0.2).epsilon(1e-6));
  CHECK_FALSE(failed[1].done);
  // No decision in this episode (first == size): nothing changes.
  const std::vector<Transition> before = buf;
  sched::end_episode(buf, 5, true, 1.f);
  CHECK(buf[4].reward == before[4].reward);
  std::vector<Transition> none(2);
  sched::end_episode(none, 2, false, 1.f);
  CHECK_FALSE(none[1].done);
}

TEST_CASE("trainer: --r-succ-task gives the named tasks their own success reward, the others r_succ") {
  using evla::sim::TaskId;
  CHECK(eval::task_success_reward("", TaskId::Stack, 1.f) == 1.f);
  CHECK(eval::task_success_reward("stack=3", TaskId::Stack, 1.f) == 3.f);
  CHECK(eval::task_success_reward("stack=3", TaskId::PickPlace, 0.5f) == 0.5f);
  CHECK(eval::task_success_reward("stack=3,move_near=2.5", TaskId::MoveNear, 1.f) == 2.5f);
  CHECK(eval::task_success_reward("stack=0", TaskId::Stack, 1.f) == 0.f);
  // Each bad entry is named.
  evla::test::check_error_mentions([] { eval::task_success_reward("stack", TaskId::Stack, 1.f); },
                                   {"--r-succ-task", "'stack'", "TASK=VALUE"});
  evla::test::check_error_mentions([] { eval::task_success_reward("stak=2", TaskId::Stack, 1.f); },
                                   {"--r-succ-task", "stak"});
  evla::test::check_error_mentions([] { eval::task_success_reward("stack=-1", TaskId::Stack, 1.f); },
                                   {"stack=-1", ">= 0"});
  evla::test::check_error_mentions([] { eval::task_success_reward("stack=nan", TaskId::Stack, 1.f); },
                                   {"stack=nan"});
  evla::test::check_error_mentions([] { eval::task_success_reward("stack=2,stack=3", TaskId::Stack, 1.f); },
                                   {"given twice"});
}
