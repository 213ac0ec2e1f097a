// serve/session.h: one client's policy state. A session's step equals an in-process
// Policy::step bit for bit; the reset key and a state jump start a new episode whose first step
// equals a fresh session's (the scheduler's caches never carry over); policy steps allocate
// nothing after warm-up.
#include <doctest/doctest.h>

#include <cstring>

#include "runtime/policy.h"
#include "serve/session.h"
#include "serve/deadline.h"
#include "serve/step_thread.h"
#include "sim/action_ensemble.h"
#include "tests/serve_helpers.h"
#include "eval/alloc_counter.h"

using namespace evla;

namespace {

std::unique_ptr<Policy> golden_policy() {
  PolicyOptions po;
  po.threads = 1;
  return Policy::load(test::data_path("golden_flow"), po);
}

std::unique_ptr<serve::Session> golden_session(const std::string& scheduler, uint64_t seed, serve::StepThread* steps = nullptr) {
  auto p = golden_policy();
  const serve::Mapping m = serve::default_mapping(p->model().config());
  serve::SessionOptions so;
  so.scheduler = scheduler;
  so.seed = seed;
  so.episode_steps = 24;
  return std::make_unique<serve::Session>(std::move(p), m, so, steps);
}

std::vector<float> step(serve::Session& s, const test::MsgMap& obs) {
  const std::string bytes = obs.bytes();
  serve::MsgDocument d;
  d.parse(test::as_bytes(bytes));
  s.step(d);
  return s.chunk().data;
}

// The golden observation moved: another image and state, so a reused step cannot equal a fresh one.
eval::OwnedObservation moved(eval::OwnedObservation o, float dx) {
  for (auto& px : o.pixels)
    for (size_t i = 0; i < px.size(); i += 3) px[i] = uint8_t(px[i] + 40);
  o.state[0] += dx;
  o.state[6] = 1.f - o.state[6];
  return o;
}

}  // namespace

TEST_CASE("serve session: a step equals an in-process Policy::step on the same observation and seed, bit for bit") {
  const eval::OwnedObservation o = test::golden_observation();
  for (uint64_t seed : {uint64_t{0}, uint64_t{17}}) {
    INFO("seed " << seed);
    auto ref = golden_policy();
    ref->reset(seed);
    ActionChunk expected = ref->make_chunk();
    ref->step(o.view(), expected);
    serve::StepThread steps;
    auto s = golden_session("", seed, &steps);
    const std::vector<float> got = step(*s, test::openpi_observation(o));
    REQUIRE(got.size() == expected.data.size());
    CHECK(std::memcmp(got.data(), expected.data.data(), got.size() * sizeof(float)) == 0);
    CHECK(s->info().episode_step == 0);
    CHECK(s->info().reset == serve::ResetReason::None);
    CHECK(s->info().flops == doctest::Approx(s->info().full_flops));
    CHECK(s->info().full_flops > 0);
    CHECK(s->info().step_ms > 0);
    // The state as float64 converts back to the same floats: the same chunk.
    const std::vector<double> st(o.state.begin(), o.state.end());
    const std::vector<float> again = step(*s, test::openpi_observation(o).remove("observation/state").f64("observation/state", st));
    CHECK(std::memcmp(again.data(), expected.data.data(), got.size() * sizeof(float)) == 0);
    CHECK(s->info().episode_step == 1);
  }
}

TEST_CASE("serve session: the reset key and a state jump start a new episode equal to a fresh session's") {
  const eval::OwnedObservation a = test::golden_observation();
  const eval::OwnedObservation b = moved(a, 0.02f);  // a small move: no state jump
  const eval::OwnedObservation far = moved(a, 0.8f);  // beyond the default bound of 0.5 in state[0..2]
  serve::StepThread steps;
  auto fresh = golden_session("stride-3", 3, &steps);
  const std::vector<float> fresh_b = step(*fresh, test::openpi_observation(b));
  auto fresh2 = golden_session("stride-3", 3, &steps);
  const std::vector<float> fresh_far = step(*fresh2, test::openpi_observation(far));

  auto s = golden_session("stride-3", 3, &steps);
  step(*s, test::openpi_observation(a));
  const std::vector<float> reused = step(*s, test::openpi_observation(b));  // stride-3's second call reuses
  CHECK(s->info().backbone_level == 3);
  CHECK(s->info().reset == serve::ResetReason::None);
  CHECK(reused != fresh_b);  // so the comparisons below can fail

  auto r = golden_session("stride-3", 3, &steps);
  step(*r, test::openpi_observation(a));
  const std::vector<float> after_reset = step(*r, test::openpi_observation(b).boolean("reset", true));
  CHECK(r->info().reset == serve::ResetReason::Key);
  CHECK(r->info().episode_step == 0);
  CHECK(r->info().backbone_level == 0);
  CHECK(after_reset == fresh_b);
  // reset: false is an ordinary call.
  step(*r, test::openpi_observation(b).boolean("reset", false));
  CHECK(r->info().reset == serve::ResetReason::None);
  CHECK(r->info().episode_step == 1);

  auto j = golden_session("stride-3", 3, &steps);
  step(*j, test::openpi_observation(a));
  const std::vector<float> after_jump = step(*j, test::openpi_observation(far));
  CHECK(j->info().reset == serve::ResetReason::StateJump);
  CHECK(j->info().episode_step == 0);
  CHECK(after_jump == fresh_far);
  // Session::reset (a client leaving) gives the same fresh start.
  auto k = golden_session("stride-3", 3, &steps);
  step(*k, test::openpi_observation(a));
  k->reset();
  CHECK(step(*k, test::openpi_observation(b)) == fresh_b);
}

TEST_CASE("serve session: policy steps on the step thread allocate nothing after warm-up") {
  if (!diag::alloc_counting_available()) {
    MESSAGE("SKIPPED serve session allocations: malloc counting is unavailable under sanitizers");
    return;
  }
  eval::OwnedObservation o = test::golden_observation();
  for (const char* scheduler : {"", "threshold"}) {
    INFO("scheduler '" << std::string(scheduler) << "'");
    serve::StepThread steps;
    auto s = golden_session(scheduler, 1, &steps);
    serve::MsgDocument d;
    std::vector<std::string> msgs;
    for (int t = 0; t < 12; ++t) {
      o.state[0] += 0.004f;
      msgs.push_back(test::openpi_observation(o).bytes());
    }
    uint64_t before = 0, after = 0;
    steps.run([&] { before = diag::thread_alloc_count(); });
    for (const std::string& m : msgs) {
      d.parse(test::as_bytes(m));
      s->step(d);
    }
    steps.run([&] { after = diag::thread_alloc_count(); });
    CHECK(after - before == 0);
    // The counter sees allocations on that thread (the check above could fail).
    steps.run([&] { before = diag::thread_alloc_count(); });
    steps.run([&] { std::vector<int>* volatile v = new std::vector<int>(100); delete v; });
    steps.run([&] { after = diag::thread_alloc_count(); });
    CHECK(after - before >= 2);
  }
}

TEST_CASE("serve session: a bad scheduler spec or a mapping for another camera count is refused") {
  test::check_error_mentions([] { golden_session("stride-0", 0); }, {"stride-0"});
  auto p = golden_policy();
  serve::Mapping m = serve::default_mapping(p->model().config());
  m.cameras.pop_back();
  test::check_error_mentions([&] { serve::Session(std::move(p), m, serve::SessionOptions{}); },
                             {"1 camera key(s), the model has 2"});
}

TEST_CASE("serve step thread: jobs run in order on one thread, and a job's exception reaches its caller") {
  serve::StepThread steps;
  std::thread::id first, second;
  std::vector<int> order;
  steps.run([&] { first = std::this_thread::get_id(); order.push_back(1); });
  steps.run([&] { second = std::this_thread::get_id(); order.push_back(2); });
  CHECK(first == second);
  CHECK(first != std::this_thread::get_id());
  CHECK(order == std::vector<int>{1, 2});
  test::check_error_mentions([&] { steps.run([] { throw Error("from the step thread"); }); }, {"from the step thread"});
  int after = 0;
  steps.run([&] { after = 3; });
  CHECK(after == 3);
}

TEST_CASE("serve deadline: the plan from the time left, the measured cost per FLOP and what the ladder can reuse") {
  serve::DeadlinePlanner off;
  CHECK(!off.enabled());
  CHECK(off.plan(-1, true, true) == serve::DeadlinePlanner::Plan::Step);
  serve::DeadlinePlanner d(10);
  d.set_full_flops(1e6);
  CHECK(d.plan(0, true, true) == serve::DeadlinePlanner::Plan::Step);  // not calibrated: step
  d.observe(8, 1e6, false);                                            // 8e-6 ms per FLOP
  CHECK(d.estimate_full_ms() == doctest::Approx(8));
  using P = serve::DeadlinePlanner::Plan;
  CHECK(d.plan(9, true, true) == P::Step);
  CHECK(d.plan(7, true, true) == P::Continue);  // no reuse step measured yet
  d.observe(2, 2.5e5, true);                    // a reuse step: 8e-6 ms per FLOP again
  CHECK(d.estimate_cheapest_ms() == doctest::Approx(2));
  CHECK(d.plan(7, true, true) == P::Cheapest);
  CHECK(d.plan(7, true, false) == P::Continue);  // the ladder cannot reuse now
  CHECK(d.plan(1, true, true) == P::Continue);
  CHECK(d.plan(1, false, true) == P::Step);      // nothing to continue: an episode's first call
  d.observe(80, 1e6, false);                     // one slow step moves the average a tenth of the way
  CHECK(d.estimate_full_ms() == doctest::Approx(0.9 * 8 + 0.1 * 80));
  CHECK(std::string(serve::deadline_outcome_name(serve::DeadlineOutcome::Continued)) == "continued");
}

TEST_CASE("serve session: a call past its deadline continues the last chunk; ensembling in the server equals ActionEnsemble") {
  const eval::OwnedObservation a = test::golden_observation();
  const eval::OwnedObservation b = moved(a, 0.02f);
  const eval::OwnedObservation c = moved(b, 0.02f);
  auto session = [&](double deadline_ms, const std::string& ensemble, int k) {
    auto p = golden_policy();
    const serve::Mapping m = serve::default_mapping(p->model().config());
    serve::SessionOptions so;
    so.seed = 3;
    so.episode_steps = 24;
    so.execute_actions = k;
    so.deadline_ms = deadline_ms;
    so.ensemble = sim::parse_ensemble(ensemble);
    return std::make_unique<serve::Session>(std::move(p), m, so);
  };
  auto plain = session(0, "none", 2);
  const std::vector<float> ca = step(*plain, test::openpi_observation(a));
  CHECK(plain->info().deadline == serve::DeadlineOutcome::Off);
  const std::vector<float> cb = step(*plain, test::openpi_observation(b));
  const std::vector<float> cc = step(*plain, test::openpi_observation(c));
  const int H = plain->chunk().horizon, A = plain->chunk().action_dim;

  SUBCASE("deadline") {
    auto s = session(1e-9, "none", 2);  // no step fits
    CHECK(step(*s, test::openpi_observation(a)) == ca);  // an episode's first call always steps
    CHECK(s->info().deadline == serve::DeadlineOutcome::Late);
    const std::vector<float> cont = step(*s, test::openpi_observation(b));
    CHECK(s->info().deadline == serve::DeadlineOutcome::Continued);
    CHECK(s->info().backbone_level == -1);
    CHECK(s->info().flops == 0);
    CHECK(s->info().episode_step == 1);
    std::vector<float> want(ca.begin() + 2 * A, ca.end());  // moved up by the 2 executed rows
    for (int i = 0; i < 2; ++i) want.insert(want.end(), ca.end() - A, ca.end());
    CHECK(cont == want);
    // A reset starts an episode: a step again, equal to a fresh session's.
    CHECK(step(*s, test::openpi_observation(b).boolean("reset", true)) == step(*session(0, "none", 2), test::openpi_observation(b)));
    CHECK(s->info().deadline == serve::DeadlineOutcome::Late);
    auto generous = session(1e9, "none", 2);
    step(*generous, test::openpi_observation(a));
    CHECK(step(*generous, test::openpi_observation(b)) == cb);
    CHECK(generous->info().deadline == serve::DeadlineOutcome::OnTime);
  }
  SUBCASE("ensemble") {
    const int k = 2;
    auto s = session(0, "act:-0.5", k);
    sim::ActionEnsemble ens(H, A, sim::parse_ensemble("act:-0.5"));
    const std::vector<float>* raw[] = {&ca, &cb, &cc};
    const eval::OwnedObservation* obs[] = {&a, &b, &c};
    for (int call = 0; call < 3; ++call) {
      ens.add(raw[call]->data(), int64_t(call) * k);
      std::vector<float> want(size_t(H) * A);
      for (int t = 0; t < H; ++t) REQUIRE(ens.action(int64_t(call) * k + t, &want[size_t(t) * A]));
      const std::vector<float> got = step(*s, test::openpi_observation(*obs[call]));
      CHECK(got == want);
      if (call > 0) CHECK(got != *raw[call]);  // the older chunks weigh in
    }
  }
}
