// Policy::step performs no heap allocation after warm-up (docs/ARCHITECTURE.md, "Folders").
#include <doctest/doctest.h>

#include <cstdlib>
#include <new>

#include "kernels/kernel_profile.h"
#include "eval/alloc_counter.h"
#include "runtime/policy.h"
#include "scheduler/scheduled_policy.h"
#include "test_helpers.h"
#include "eval/model_source.h"

using namespace evla;

TEST_CASE("policy: zero heap allocations in 100 steps after warm-up, both head types") {
  if (!diag::alloc_counting_available()) {
    MESSAGE("SKIPPED policy: zero heap allocations: malloc counting is unavailable under sanitizers");
    return;
  }
  for (const char* name : {"golden_flow", "golden_ddim", "golden_ddim_last"}) {
    PolicyOptions opt;
    opt.threads = 2;
    auto p = Policy::load(test::data_path(name), opt);
    eval::OwnedObservation obs = eval::load_observation(test::data_path(name) + "/io.safetensors");
    ActionChunk chunk = p->make_chunk();
    const Observation o = obs.view();
    p->step(o, chunk);  // warm-up: tokenises the instruction once
    p->step(o, chunk);
    const uint64_t before = diag::alloc_count();
    for (int i = 0; i < 100; ++i) {
      // Vary the state so the steps are real work, not a replay.
      obs.state[0] += 0.01f;
      p->step(o, chunk);
    }
    const uint64_t allocs = diag::alloc_count() - before;
    INFO(name << ": " << allocs << " allocations in 100 steps");
    CHECK(allocs == 0);
  }
}

TEST_CASE("policy: the allocation counter itself counts (the test above could fail)") {
  if (!diag::alloc_counting_available()) return;
  const uint64_t before = diag::alloc_count();
  // Through volatile pointers so the compiler cannot elide the allocations.
  void* (*volatile m)(size_t) = std::malloc;
  void* (*volatile n)(size_t) = ::operator new;
  void* a = m(64);
  void* b = n(64);
  std::free(a);
  ::operator delete(b);
  CHECK(diag::alloc_count() - before == 2);
}

TEST_CASE("policy: changing the instruction does not allocate either (episodes cycling over tasks)") {
  if (!diag::alloc_counting_available()) return;
  auto p = Policy::load(test::data_path("golden_flow"), PolicyOptions{});
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  ActionChunk chunk = p->make_chunk();
  Observation o = obs.view();
  // Longer than any small-string buffer, so a copy of either would allocate.
  const std::string a = "pick up the reddish cube onto platewards", b = "open the drawer of the cabinet now";
  o.instruction = a;
  p->step(o, chunk);
  o.instruction = b;
  p->step(o, chunk);
  const uint64_t before = diag::alloc_count();
  for (int i = 0; i < 20; ++i) {
    o.instruction = (i % 2) ? a : b;
    p->step(o, chunk);
  }
  CHECK(diag::alloc_count() - before == 0);
}

TEST_CASE("scheduler: aligned head reuse allocates nothing per step either (deltas and x^0 move in place)") {
  if (!diag::alloc_counting_available()) return;
  for (const char* name : {"golden_flow", "golden_ddim", "golden_ddim_last"}) {
    auto p = Policy::load(test::data_path(name), PolicyOptions{});
    eval::OwnedObservation obs = eval::load_observation(test::data_path(name) + "/io.safetensors");
    sched::StridePolicy stride(2);  // reuse levels every other step
    sched::LadderOptions opt;
    opt.head_shift = 3;
    opt.executed_actions = 3;  // the plan-change signal measured too
    sched::ScheduledPolicy sp(*p, stride, opt);
    ActionChunk chunk = p->make_chunk();
    sp.reset(1, 200);
    for (int i = 0; i < 4; ++i) sp.step(obs.view(), chunk);
    const uint64_t before = diag::alloc_count();
    int reused = 0, measured = 0;
    for (int i = 0; i < 50; ++i) {
      obs.state[0] += 0.01f;
      sp.step(obs.view(), chunk);
      reused += sp.record().decision.head > 0;
      measured += sp.record().xi.plan_trans > 0.f;
    }
    // Counted before doctest's INFO and CHECK, which allocate on their first use in a process.
    const uint64_t allocs = diag::alloc_count() - before;
    INFO(name);
    CHECK(reused >= 20);
    CHECK(measured >= 20);
    CHECK(allocs == 0);
  }
}

TEST_CASE("policy: a step recorded by an installed kernel profile (--trace) allocates nothing either") {
  if (!diag::alloc_counting_available()) return;
  auto p = Policy::load(test::data_path("golden_flow"), PolicyOptions{});
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  ActionChunk chunk = p->make_chunk();
  KernelProfile profile(4096);
  ScopedKernelProfile installed(&profile);
  p->step(obs.view(), chunk);
  p->step(obs.view(), chunk);
  const uint64_t before = diag::alloc_count();
  size_t recorded = 0;
  for (int i = 0; i < 20; ++i) {
    profile.clear();
    obs.state[0] += 0.01f;
    p->step(obs.view(), chunk);
    recorded += profile.events().size();
  }
  CHECK(diag::alloc_count() - before == 0);
  CHECK(recorded >= 20 * 10);  // the kernels were recorded, not skipped
  CHECK(profile.dropped() == 0);
}
