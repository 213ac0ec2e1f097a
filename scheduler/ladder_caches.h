// The compute ladder's caches: h1_t and h1_tau (llm_layer(0)'s output now and at the last full
// step), u (the last layer's input at the last full step) and the head deltas Delta^m, with the
// operations the ladder applies to them (docs/SCHEDULER.md, "The two ladders"). The operations are
// written once (LadderCacheOps) over a backend's ops (runtime/cpu_ops.h, runtime/vulkan_ops.h); the
// caches live where the model's segments run: host memory, or the model's Vulkan device, where
// each operation is a command buffer recorded when the ladder is built.
#pragma once
#include <cstddef>
#include <memory>
#include <vector>

#include "runtime/activations.h"
#include "runtime/config.h"
#include "runtime/hooks.h"

namespace evla {
class VlaModel;
}

namespace evla::sched {

template <class Ops>
struct LadderCacheOps {
  using M = typename Ops::Mat;
  M h1_now, h1_tau, u, l1_tmp, shift_tmp;
  std::vector<M> delta;  // [steps] of [horizon, action_dim]

  template <class P>
  void plan(const ModelConfig& c, P& p) {
    const int64_t Tm = c.max_tokens(), Dl = c.llm.width, K = c.head.horizon, A = c.head.action_dim;
    h1_tau = p.mat(Tm, Dl, "ladder h1_tau");
    h1_now = p.mat(Tm, Dl, "ladder h1_t");
    u = p.mat(Tm, Dl, "ladder u");
    l1_tmp = p.mat(Tm, Dl, "ladder level-1 scratch");
    shift_tmp = p.mat(K, A, "ladder delta shift scratch");
    delta.clear();
    for (int m = 0; m < c.head.steps; ++m) delta.push_back(p.mat(K, A, "ladder delta"));
  }
  // h1_now <- h1 (llm_layer(0)'s output, its first T rows); h1_tau too at a full step (`anchor`).
  void save_h1(Ops& ops, const M& h1, bool anchor) const {
    ops.copy(h1, h1_now.row_slice(0, Ops::rows(h1)));
    if (anchor) ops.copy(h1, h1_tau.row_slice(0, Ops::rows(h1)));
  }
  // u <- the last layer's input (a full step).
  void save_u(Ops& ops, const M& last_in) const { ops.copy(last_in, u.row_slice(0, Ops::rows(last_in))); }
  // Backbone level 1: the last layer's input <- h1_now + (u - h1_tau) (residual) or u (plain).
  void level1_input(Ops& ops, const M& last_in, bool residual) const {
    const int64_t T = Ops::rows(last_in);
    if (!residual) {
      ops.copy(u.row_slice(0, T), last_in);
      return;
    }
    ops.axpy(u.row_slice(0, T), h1_tau.row_slice(0, T), -1.f, l1_tmp.row_slice(0, T));
    ops.add(h1_now.row_slice(0, T), l1_tmp.row_slice(0, T), last_in);
  }
  // Delta^m <- x^{m+1} - x^m (a computed head step).
  void save_delta(Ops& ops, const M& x, const M& x_next, int m) const { ops.axpy(x_next, x, -1.f, delta[m]); }
  // x^{m+1} <- x^m + Delta^src (a reused head step; src = m, or 0 for within-call reuse).
  void apply_delta(Ops& ops, const M& x, const M& x_next, int src) const { ops.add(x, delta[src], x_next); }
  // Aligned head reuse: every Delta^m moves up by `rows` rows, the tail repeating the last row.
  void shift_deltas(Ops& ops, int rows) const {
    const int64_t K = Ops::rows(shift_tmp);
    const int64_t keep = rows < K ? K - rows : 0;
    for (const M& d : delta) {
      if (keep > 0) ops.copy(d.row_slice(K - keep, keep), shift_tmp.row_slice(0, keep));
      ops.copy(d.row_slice(K - 1, 1), shift_tmp.row_slice(keep, K - keep));
      ops.copy(shift_tmp, d);
    }
  }
};

// The caches as the ladder uses them (operands are the model's segment buffers, by token count).
class LadderCaches {
 public:
  virtual ~LadderCaches() = default;
  virtual void save_h1(int tokens, bool anchor) = 0;
  virtual void save_u(int tokens) = 0;
  virtual void level1_input(int tokens, bool residual) = 0;
  virtual void save_delta(int m) = 0;
  virtual void apply_delta(int m, int src) = 0;
  virtual void shift_deltas() = 0;
  // No NaN / Inf in the output of llm_layer(0), llm_layer(L-1) (z) or head_step(M-1) (the chunk).
  virtual bool output_finite(const SegmentId& s, int tokens) = 0;
  virtual bool on_device() const = 0;
  virtual size_t bytes() const = 0;
};

// On the model's device when its LLM and head segments run there, else in host memory.
// head_shift: the rows shift_deltas moves (aligned head reuse; 0: never called).
std::unique_ptr<LadderCaches> make_ladder_caches(VlaModel& model, int head_shift);

}  // namespace evla::sched
