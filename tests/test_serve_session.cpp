// serve/session.h: one client's policy state. A session's step equals an in-process
// Policy::step bit for bit; the reset key and a state jump start a new episode whose first step
// equals a fresh session's (the scheduler's caches never carry over); policy steps allocate
// nothing after warm-up.
#include <doctest/doctest.h>

#include <cstring>

#include "runtime/policy.h"
#include "serve/session.h"
#include "serve/step_thread.h"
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
