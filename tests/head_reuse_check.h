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
#include "tools/evla/model_source.h"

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
inline void check_head_reuse_form(Policy& p, const tool::OwnedObservation& obs, int shift) {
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

}  // namespace evla::test
