// What the ladder's reuse levels compute, by value, on observations that change at every call (CPU):
// - level 1: the last layer's input is h1_t + (u - h1_tau) (plain: u), with h1_t this call's
//   layer-0 output and u, h1_tau those of the last full step, computed here in double from the
//   segment buffers; and the chunk is what the model gives for that input;
// - levels 2-4: z is z_bar (the z of the last level-0/1 step) for the whole window, the state
//   token follows the new state, and the chunk equals a fresh run of the head on z_bar (K/V
//   recomputed from z_bar, where the ladder reuses the cached ones);
// - head levels: a reused step m gives x^m + Delta^m, Delta^m = x^{m+1} - x^m of the last fresh
//   execution of step m, tracked here independently of the ladder's cache.
#include <doctest/doctest.h>

#include <cmath>
#include <string>
#include <vector>

#include "runtime/policy.h"
#include "scheduler/compute_ladder.h"
#include "scripted_policy.h"
#include "test_helpers.h"
#include "eval/model_source.h"

using namespace evla;
using namespace evla::sched;

namespace {

using Rows = std::vector<std::vector<float>>;

Rows copy_rows(const Tensor& t) {
  Rows out(t.rows());
  for (int64_t r = 0; r < t.rows(); ++r) out[r].assign(t.row(r), t.row(r) + t.cols());
  return out;
}

// Forwards to the ladder and copies what the segments saw: layer 0's output, the last layer's
// input as the segment read it (after the ladder rewrote it) and its output, head_prepare's z,
// every head step's x^m and x^{m+1}, and which segments ran.
struct Spy : ExecutionHooks {
  ComputeLadder& ladder;
  int L, M;
  Rows h1, last_in, z_out, prepare_z;
  std::vector<std::vector<float>> x_in, x_out;
  std::vector<bool> head_ran;
  bool last_ran = false, layer0_ran = false;
  Spy(ComputeLadder& l, const ModelConfig& c) : ladder(l), L(c.llm.layers), M(c.head.steps) {}
  void clear() {
    h1.clear(); last_in.clear(); z_out.clear(); prepare_z.clear();
    x_in.assign(M, {});
    x_out.assign(M, {});
    head_ran.assign(M, false);
    last_ran = layer0_ran = false;
  }
  bool before(const SegmentId& s, SegmentIO& io) override {
    const bool skip = ladder.before(s, io);
    if (s.kind == SegmentKind::LlmLayer && s.index == L - 1 && !skip) last_in = copy_rows(io.input);
    if (s.kind == SegmentKind::HeadPrepare) prepare_z = copy_rows(io.input);
    if (s.kind == SegmentKind::HeadStep) x_in[s.index].assign(io.input.data, io.input.data + io.input.numel());
    return skip;
  }
  void after(const SegmentId& s, SegmentIO& io, bool skipped) override {
    ladder.after(s, io, skipped);
    if (s.kind == SegmentKind::LlmLayer && s.index == 0 && !skipped) {
      h1 = copy_rows(io.output);
      layer0_ran = true;
    }
    if (s.kind == SegmentKind::LlmLayer && s.index == L - 1 && !skipped) {
      z_out = copy_rows(io.output);
      last_ran = true;
    }
    if (s.kind == SegmentKind::HeadStep) {
      x_out[s.index].assign(io.output.data, io.output.data + io.output.numel());
      head_ran[s.index] = !skipped;
    }
  }
};

// A plain (unscheduled) run in which the last LLM layer's input is replaced (`last_input`), or
// the last layer is skipped and z set (`z`): the reference the ladder's reuse is compared with.
// head_kv is never skipped here: it computes the cross-attention K/V from whatever z holds.
struct Override : ExecutionHooks {
  int L;
  const Rows* last_input = nullptr;
  const Rows* z = nullptr;
  explicit Override(const VlaModel& m) : L(m.config().llm.layers) {}
  bool before(const SegmentId& s, SegmentIO& io) override {
    if (s.kind != SegmentKind::LlmLayer || s.index != L - 1) return false;
    if (last_input) {
      REQUIRE(static_cast<size_t>(io.input.rows()) == last_input->size());
      for (int64_t r = 0; r < io.input.rows(); ++r) std::copy((*last_input)[r].begin(), (*last_input)[r].end(), io.input.row(r));
      return false;
    }
    REQUIRE(z != nullptr);
    REQUIRE(static_cast<size_t>(io.output.rows()) == z->size());
    for (int64_t r = 0; r < io.output.rows(); ++r) std::copy((*z)[r].begin(), (*z)[r].end(), io.output.row(r));
    return true;
  }
};

struct Rig {
  std::unique_ptr<Policy> policy, reference;
  eval::OwnedObservation base;
  ActionChunk chunk, ref_chunk;
  explicit Rig(const char* model) {
    PolicyOptions opt;
    opt.threads = 2;
    policy = Policy::load(test::data_path(model), opt);
    reference = Policy::load(test::data_path(model), opt);
    base = eval::load_observation(test::data_path(model) + "/io.safetensors");
    chunk = policy->make_chunk();
    ref_chunk = reference->make_chunk();
  }
  // Call t's observation: every image and the state differ from those of every other call.
  eval::OwnedObservation observation(int t) const {
    eval::OwnedObservation o = base;
    for (auto& px : o.pixels)
      for (size_t i = 0; i < px.size(); ++i) px[i] = static_cast<uint8_t>((px[i] * (1 + 2 * t) + 37 * t + i % 7 * t) & 0xff);
    for (size_t k = 0; k < o.state.size(); ++k) o.state[k] += 0.05f * t * (1 + int(k % 3));
    return o;
  }
  void step(ComputeLadder& ladder, Spy& spy, const eval::OwnedObservation& o) {
    spy.clear();
    ladder.begin_step(o.state);
    policy->set_hooks(&spy);
    policy->step(o.view(), chunk);
  }
  void reference_step(Override& ov, const eval::OwnedObservation& o) {
    reference->set_hooks(&ov);
    reference->step(o.view(), ref_chunk);
    reference->set_hooks(nullptr);
  }
};

// |got - want| within the rounding of a float evaluation of the formula (per element: 4 ulps of
// the largest operand's magnitude).
void check_close(const Rows& got, const std::vector<std::vector<double>>& want, const std::vector<std::vector<double>>& scale,
                 const char* what) {
  REQUIRE(got.size() == want.size());
  int bad = 0;
  for (size_t r = 0; r < got.size(); ++r) {
    REQUIRE(got[r].size() == want[r].size());
    for (size_t j = 0; j < got[r].size(); ++j)
      if (std::fabs(double(got[r][j]) - want[r][j]) > 4 * 0x1p-24 * scale[r][j]) {
        if (bad++ < 3) MESSAGE(what << "[" << r << "][" << j << "]: " << got[r][j] << ", formula " << want[r][j]);
      }
  }
  CHECK(bad == 0);
}

bool same_rows(const Rows& a, const Rows& b) { return a == b; }

double rows_rel_diff(const Rows& a, const Rows& b) {
  double num = 0, den = 0;
  for (size_t r = 0; r < a.size(); ++r)
    for (size_t j = 0; j < a[r].size(); ++j) {
      const double d = double(a[r][j]) - b[r][j];
      num += d * d;
      den += double(b[r][j]) * b[r][j];
    }
  return std::sqrt(num / (den > 0 ? den : 1e-300));
}

}  // namespace

TEST_CASE("scheduler values: level 1 on a changed observation is the last layer on h1_t + (u - h1_tau)") {
  for (const char* model : {"golden_flow", "golden_ddim"}) {
    for (Level1Form form : {Level1Form::ResidualDelta, Level1Form::PlainReuse}) {
      INFO(model << (form == Level1Form::ResidualDelta ? " residual" : " plain"));
      Rig rig(model);
      test::ScriptedPolicy sp;
      sp.script = {{0, 0}, {1, 0}, {1, 0}};
      LadderOptions opt;
      opt.level1 = form;
      ComputeLadder ladder(rig.policy->model(), sp, opt);
      Spy spy(ladder, rig.policy->model().config());
      rig.policy->reset(3);
      ladder.begin_episode(3, 100);
      rig.reference->reset(3);

      const auto o0 = rig.observation(0);
      rig.step(ladder, spy, o0);
      REQUIRE(spy.last_ran);
      const Rows u = spy.last_in, h1_tau = spy.h1;
      for (int t = 1; t <= 2; ++t) {
        INFO("call " << t);
        const auto o = rig.observation(t);
        rig.step(ladder, spy, o);
        REQUIRE(ladder.record().decision.backbone == 1);
        REQUIRE(spy.layer0_ran);
        REQUIRE(spy.last_ran);
        // The observation changed: the residual is not zero, and h1_t is not h1_tau.
        REQUIRE(rows_rel_diff(spy.h1, h1_tau) > 1e-3);
        std::vector<std::vector<double>> want(u.size()), scale(u.size());
        for (size_t r = 0; r < u.size(); ++r)
          for (size_t j = 0; j < u[r].size(); ++j) {
            const double h1 = spy.h1[r][j], uu = u[r][j], ht = h1_tau[r][j];
            want[r].push_back(form == Level1Form::ResidualDelta ? h1 + (uu - ht) : uu);
            scale[r].push_back(std::fabs(h1) + std::fabs(uu) + std::fabs(ht));
          }
        check_close(spy.last_in, want, scale, "last layer input");
        if (form == Level1Form::PlainReuse) CHECK(same_rows(spy.last_in, u));
        // The rest of the step is the model on that input: a plain run of the same observation
        // with the last layer's input replaced gives the same z and the same chunk (the head's
        // K/V recomputed from the new z).
        Override ov(rig.reference->model());
        ov.last_input = &spy.last_in;
        rig.reference_step(ov, o);
        CHECK(same_rows(copy_rows(rig.reference->model().z().row_slice(0, spy.z_out.size())), spy.z_out));
        CHECK(test::rel_error(rig.chunk.data.data(), rig.ref_chunk.data.data(), rig.chunk.data.size()) < 1e-6);
      }
    }
  }
}

TEST_CASE("scheduler values: levels 2-4 reuse z_bar and its cross-attention K/V while the state moves on") {
  for (const char* model : {"golden_flow", "golden_ddim"}) {
    INFO(model);
    Rig rig(model);
    test::ScriptedPolicy sp;
    // 0 full; 1 lB 2 (one call); 2 lB 1 (refreshes z_bar); 3-4 lB 3 (two calls);
    // 5-7 lB 4 (three calls); 8 full. (Inside a window the policy is asked too.)
    sp.script = {{0, 0}, {2, 0}, {1, 0}, {3, 0}, {3, 0}, {4, 0}, {4, 0}, {4, 0}, {0, 0}};
    ComputeLadder ladder(rig.policy->model(), sp, LadderOptions{});
    Spy spy(ladder, rig.policy->model().config());
    rig.policy->reset(5);
    ladder.begin_episode(5, 100);
    rig.reference->reset(5);
    const int expect_lb[] = {0, 2, 1, 3, 3, 4, 4, 4, 0};
    Rows z_bar;
    std::vector<float> previous_chunk;
    for (int t = 0; t < 9; ++t) {
      INFO("call " << t);
      const auto o = rig.observation(t);
      rig.step(ladder, spy, o);
      const int lb = ladder.record().decision.backbone;
      REQUIRE(lb == expect_lb[t]);
      // head_kv (flow_dit) recomputes the cross-attention K/V exactly when z is new; head_prepare
      // runs every step.
      const VlaModel& vm = rig.policy->model();
      for (const SegmentStats& st : vm.last_stats()) {
        if (st.id.kind == SegmentKind::HeadKv) CHECK(st.skipped == (lb >= 2));
        if (st.id.kind == SegmentKind::HeadPrepare) CHECK_FALSE(st.skipped);
      }
      if (lb <= 1) {
        REQUIRE(spy.last_ran);
        z_bar = spy.z_out;
        // A fresh z: the head sees it (and a plain run with that z gives the same chunk).
        CHECK(same_rows(spy.prepare_z, z_bar));
        Override ov(rig.reference->model());
        ov.z = &z_bar;
        rig.reference_step(ov, o);
        CHECK(test::rel_error(rig.chunk.data.data(), rig.ref_chunk.data.data(), rig.chunk.data.size()) < 1e-6);
        previous_chunk = rig.chunk.data;
        continue;
      }
      CHECK_FALSE(spy.last_ran);
      // The head's z is z_bar, bit for bit, though this call's images differ.
      CHECK(same_rows(copy_rows(rig.policy->model().z().row_slice(0, z_bar.size())), z_bar));
      CHECK(same_rows(spy.prepare_z, z_bar));
      // The chunk is the head on z_bar and this call's state: a plain run on this observation
      // with z set to z_bar (K/V recomputed) gives it.
      Override ov(rig.reference->model());
      ov.z = &z_bar;
      rig.reference_step(ov, o);
      CHECK(test::rel_error(rig.chunk.data.data(), rig.ref_chunk.data.data(), rig.chunk.data.size()) < 1e-6);
      // ... and it is not the chunk of the previous call: the state token moved with the state.
      CHECK(test::rel_error(rig.chunk.data.data(), previous_chunk.data(), previous_chunk.size()) > 1e-5);
      previous_chunk = rig.chunk.data;
    }
  }
}

TEST_CASE("scheduler values: a reused head step adds the delta of the last fresh execution of that step") {
  for (const char* model : {"golden_flow", "golden_ddim"}) {
    INFO(model);
    Rig rig(model);
    const int M = rig.policy->model().config().head.steps;
    REQUIRE(M >= 3);
    test::ScriptedPolicy sp;
    sp.script = {{0, 0}, {0, 1}, {0, 2}, {1, 1}, {0, 2}, {0, 0}, {2, 2}};
    ComputeLadder ladder(rig.policy->model(), sp, LadderOptions{});
    Spy spy(ladder, rig.policy->model().config());
    rig.policy->reset(7);
    ladder.begin_episode(7, 100);
    // Delta^m of the last fresh execution of step m, kept by this test.
    std::vector<std::vector<double>> delta(M);
    int reused_checked = 0;
    for (int t = 0; t < 7; ++t) {
      INFO("call " << t);
      rig.step(ladder, spy, rig.observation(t));
      const int lh = ladder.record().decision.head;
      REQUIRE(lh == sp.script[t].head);
      for (int m = 0; m < M; ++m) {
        INFO("head step " << m);
        const bool reused = (lh == 1 && m >= 1 && m <= M - 2) || (lh == 2 && m >= 1);
        CHECK(spy.head_ran[m] == !reused);
        const auto& in = spy.x_in[m];
        const auto& out = spy.x_out[m];
        if (m > 0) CHECK(in == spy.x_out[m - 1]);  // x^m is the previous step's x^m
        if (reused) {
          REQUIRE(delta[m].size() == in.size());
          int bad = 0;
          for (size_t i = 0; i < in.size(); ++i) {
            const double want = double(in[i]) + delta[m][i];
            if (std::fabs(out[i] - want) > 4 * 0x1p-24 * (std::fabs(in[i]) + std::fabs(delta[m][i]))) ++bad;
          }
          CHECK(bad == 0);
          ++reused_checked;
        } else {
          delta[m].assign(in.size(), 0.0);
          for (size_t i = 0; i < in.size(); ++i) delta[m][i] = double(out[i]) - in[i];
        }
      }
      // The chunk is x^M (normalised actions): the last step's output.
      const Tensor& xm = rig.policy->model().final_actions();
      CHECK(std::vector<float>(xm.data, xm.data + xm.numel()) == spy.x_out[M - 1]);
    }
    // Head levels 0, 1, 2, 1, 2, 0, 2: M - 2 reused steps at level 1, M - 1 at level 2.
    CHECK(reused_checked == 2 * (M - 2) + 3 * (M - 1));
  }
}
