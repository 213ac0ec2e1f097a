// The aligned head-reuse check shared by the CPU and the Vulkan ladder tests: after a full step,
// two steps at head level 2 must equal x^1 (fresh) plus the cached deltas moved up by the
// executed actions (twice as far on the second), and x^0 must move with them (its tail rows
// holding the noise of the deltas' last row).
#pragma once
#include <algorithm>
#include <string>
#include <vector>

#include <doctest/doctest.h>

#include "runtime/policy.h"
#include "scheduler/scheduled_policy.h"
#include "tests/test_helpers.h"
#include "eval/model_source.h"

namespace evla::test {

struct HeadReuseScript : sched::SchedulingPolicy {
  std::vector<sched::Decision> script;
  size_t next = 0;
  HeadReuseScript() { script = {sched::Decision{0, 0}, sched::Decision{0, 2}, sched::Decision{0, 2}}; }
  sched::Decision decide(const sched::Signals&, const sched::ActionMask&) override { return script.at(next++); }
  std::string name() const override { return "head-reuse script"; }
};

// Every x^m of the last step, copied out of the model's segment buffers.
inline std::vector<std::vector<float>> head_states(const Policy& p) {
  const int M = p.model().config().head.steps;
  std::vector<std::vector<float>> xs;
  for (int m = 0; m <= M; ++m) {
    const Tensor& x = p.model().step_state(m);
    xs.emplace_back(x.data, x.data + x.numel());
  }
  return xs;
}

// shift 0: the fixed form (deltas row for row, one x^0); shift > 0: aligned.
inline void check_head_reuse_form(Policy& p, const eval::OwnedObservation& obs, int shift) {
  const auto& h = p.model().config().head;
  const int K = h.horizon, A = h.action_dim, M = h.steps;
  REQUIRE(K > shift);
  HeadReuseScript script;
  sched::LadderOptions opt;
  opt.head_shift = shift;
  sched::ScheduledPolicy sp(p, script, opt);
  ActionChunk chunk = p.make_chunk();
  sp.reset(11, 100);
  sp.step(obs.view(), chunk);
  const auto full = head_states(p);
  for (int call = 1; call <= 2; ++call) {
    sp.step(obs.view(), chunk);
    CHECK(sp.record().decision.head == 2);
    const auto now = head_states(p);
    const int moved = shift * call;
    // x^0: row r holds the old row r + moved (the rest is new noise from the stream).
    for (int r = 0; r + moved < K; ++r)
      for (int j = 0; j < A; ++j) REQUIRE(now[0][r * A + j] == full[0][(r + moved) * A + j]);
    // The tail (rows the cache never covered) repeats the deltas' last row, and x^0 there the
    // noise that row was computed from.
    // (K - 1 - moved: the deltas were computed `call` calls ago, at the full step.)
    if (shift > 0 && moved < K)
      for (int r = K - moved; r < K; ++r)
        for (int j = 0; j < A; ++j) REQUIRE(now[0][r * A + j] == now[0][(K - 1 - moved) * A + j]);
    // x^M = x^1 (fresh) + sum over m >= 1 of the full step's Delta^m, row r + moved (clamped).
    std::vector<float> want(size_t(K) * A);
    for (int r = 0; r < K; ++r) {
      const int src = std::min(r + moved, K - 1);
      for (int j = 0; j < A; ++j) {
        double v = now[1][r * A + j];
        for (int m = 1; m < M; ++m) v += double(full[m + 1][src * A + j]) - full[m][src * A + j];
        want[r * A + j] = float(v);
      }
    }
    INFO("shift " << shift << ", call " << call);
    CHECK(rel_error(now[M].data(), want.data(), want.size()) < 1e-5);
    if (shift == 0) CHECK(now[0] == full[0]);
  }
}

// Within-call head reuse: from an episode's first call (no cross-call cache), a reused step m adds
// this call's own Delta^0 = x^1 - x^0. Against a full step on the same seed (same x^0, same z):
// at lH = 2, x^M = x^0 + M (x^1 - x^0); at lH = 1, x^{M-1} = x^0 + (M-1) (x^1 - x^0) and the last
// step runs fresh from there.
inline void check_within_call_head_reuse(Policy& p, const eval::OwnedObservation& obs) {
  const int M = p.model().config().head.steps;
  REQUIRE(M >= 3);
  ActionChunk chunk = p.make_chunk();
  sched::FullPolicy full_policy;
  sched::LadderOptions opt;
  opt.head_within = true;
  std::vector<std::vector<float>> full;
  {
    sched::ScheduledPolicy sp(p, full_policy, opt);
    sp.reset(11, 100);
    sp.step(obs.view(), chunk);
    full = head_states(p);
  }
  HeadReuseScript script;
  script.script = {sched::Decision{0, 2}, sched::Decision{0, 1}};
  sched::ScheduledPolicy sp(p, script, opt);
  for (int level : {2, 1}) {
    sp.reset(11, 100);  // the same x^0 as the full step
    script.next = level == 2 ? 0 : 1;
    sp.step(obs.view(), chunk);
    REQUIRE(sp.record().decision.head == level);
    const auto now = head_states(p);
    CHECK(now[0] == full[0]);
    CHECK(rel_error(now[1].data(), full[1].data(), full[1].size()) < 1e-6);
    const int last_reused = level == 2 ? M : M - 1;  // x^{last_reused} ends the reused run
    std::vector<float> want(full[0].size());
    for (size_t i = 0; i < want.size(); ++i)
      want[i] = float(double(full[0][i]) + last_reused * (double(full[1][i]) - full[0][i]));
    INFO("head level " << level);
    CHECK(rel_error(now[last_reused].data(), want.data(), want.size()) < 1e-5);
    if (level == 1) CHECK(rel_error(now[M].data(), now[M - 1].data(), want.size()) > 1e-4);  // fresh last step
  }
}

}  // namespace evla::test
