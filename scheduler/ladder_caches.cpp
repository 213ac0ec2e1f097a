#include "scheduler/ladder_caches.h"

#include "core/arena.h"
#include "core/error.h"
#include "runtime/cpu_ops.h"
#include "runtime/vla_model.h"
#if EVLA_HAVE_VULKAN
#include "runtime/vulkan_graph.h"
#include "runtime/vulkan_ops.h"
#endif

namespace evla::sched {

namespace {

// The segment buffers the caches read and write, by token count: llm_layer(0)'s output (h1),
// the last layer's input, z, and x^m.
template <class M>
struct LadderOperands {
  const ModelIoT<M>& io;
  int layers;
  M h1(int T) const { return (layers == 1 ? io.z : io.hid[1]).row_slice(0, T); }
  M last_in(int T) const { return io.hid[(layers - 1) % 2].row_slice(0, T); }
  M output(const SegmentId& s, int T) const {
    if (s.kind == SegmentKind::LlmLayer && s.index == 0) return h1(T);
    if (s.kind == SegmentKind::LlmLayer && s.index == layers - 1) return io.z.row_slice(0, T);
    if (s.kind == SegmentKind::HeadStep && s.index + 1 == int(io.xs.size()) - 1) return io.xs.back();
    throw Error("ladder: no finiteness check for this segment");
  }
};

// Host memory: each operation runs at once on the CPU ops.
class HostLadderCaches final : public LadderCaches {
 public:
  HostLadderCaches(VlaModel& model, int head_shift)
      : model_(model), ops_(model.pool(), {}, 0, 0), head_shift_(head_shift) {
    ArenaPlanner measure;
    caches_.plan(model.config(), measure);
    arena_.reserve(measure.bytes() + 2 * Arena::kAlign);
    ArenaPlanner alloc(&arena_);
    caches_.plan(model.config(), alloc);
    count_ = alloc.mat(1, 1, "ladder non-finite count");
  }
  void save_h1(int T, bool anchor) override { caches_.save_h1(ops_, operands().h1(T), anchor); }
  void save_u(int T) override { caches_.save_u(ops_, operands().last_in(T)); }
  void level1_input(int T, bool residual) override { caches_.level1_input(ops_, operands().last_in(T), residual); }
  void save_delta(int m) override { caches_.save_delta(ops_, model_.io().xs[m], model_.io().xs[m + 1], m); }
  void apply_delta(int m, int src) override { caches_.apply_delta(ops_, model_.io().xs[m], model_.io().xs[m + 1], src); }
  void shift_deltas() override { caches_.shift_deltas(ops_, head_shift_); }
  bool output_finite(const SegmentId& s, int T) override {
    ops_.count_nonfinite(operands().output(s, T), count_);
    return count_.data[0] == 0.f;
  }
  bool on_device() const override { return false; }
  size_t bytes() const override { return arena_.capacity(); }

 private:
  LadderOperands<Tensor> operands() const { return {model_.io(), model_.config().llm.layers}; }

  VlaModel& model_;
  CpuOps ops_;
  int head_shift_;
  Arena arena_;
  LadderCacheOps<CpuOps> caches_;
  Tensor count_;
};

#if EVLA_HAVE_VULKAN
// The model's Vulkan device: the caches in a device-local pool, each operation a command buffer
// recorded here (per token count where its shape depends on it), so a step records nothing.
class DeviceLadderCaches final : public LadderCaches {
 public:
  DeviceLadderCaches(VulkanGraph& graph, const ModelConfig& c, int head_shift) : ctx_(graph.context()) {
    vk::PoolPlanner measure, measure_shared;
    caches_.plan(c, measure);
    measure_shared.alloc(16);
    pool_ = ctx_.create_pool(measure.total(), vk::MemoryKind::DeviceLocal, "ladder caches");
    shared_ = ctx_.create_pool(measure_shared.total(), vk::MemoryKind::Shared, "ladder readback");
    vk::PoolPlanner alloc(pool_.get()), alloc_shared(shared_.get());
    caches_.plan(c, alloc);
    count_ = alloc_shared.mat(1, 4);
    const LadderOperands<vk::Mat> x{graph.device_io(), c.llm.layers};
    const int max_text = c.llm.max_text_tokens, vis = c.vision_tokens(), M = c.head.steps;
    for (auto* v : {&h1_now_, &h1_both_, &u_, &level1_res_, &level1_plain_, &finite_h1_, &finite_z_}) v->resize(max_text + 1);
    for (int n = 1; n <= max_text; ++n) {
      const int T = vis + n;
      h1_now_[n] = record([&](VulkanOps& o) { caches_.save_h1(o, x.h1(T), false); });
      h1_both_[n] = record([&](VulkanOps& o) { caches_.save_h1(o, x.h1(T), true); });
      u_[n] = record([&](VulkanOps& o) { caches_.save_u(o, x.last_in(T)); });
      level1_res_[n] = record([&](VulkanOps& o) { caches_.level1_input(o, x.last_in(T), true); });
      level1_plain_[n] = record([&](VulkanOps& o) { caches_.level1_input(o, x.last_in(T), false); });
      finite_h1_[n] = record([&](VulkanOps& o) { o.count_nonfinite(x.h1(T), count_); });
      finite_z_[n] = record([&](VulkanOps& o) { o.count_nonfinite(x.io.z.row_slice(0, T), count_); });
    }
    const auto& xs = x.io.xs;
    for (int m = 0; m < M; ++m) {
      save_delta_.push_back(record([&](VulkanOps& o) { caches_.save_delta(o, xs[m], xs[m + 1], m); }));
      apply_delta_.push_back(record([&](VulkanOps& o) { caches_.apply_delta(o, xs[m], xs[m + 1], m); }));
      apply_first_.push_back(record([&](VulkanOps& o) { caches_.apply_delta(o, xs[m], xs[m + 1], 0); }));
    }
    finite_chunk_ = record([&](VulkanOps& o) { o.count_nonfinite(xs[M], count_); });
    if (head_shift > 0) shift_ = record([&](VulkanOps& o) { caches_.shift_deltas(o, head_shift); });
    vis_ = vis;
    layers_ = c.llm.layers;
    steps_ = M;
  }
  ~DeviceLadderCaches() override { ctx_.wait(); }

  void save_h1(int T, bool anchor) override { ctx_.run(by_tokens(anchor ? h1_both_ : h1_now_, T)); }
  void save_u(int T) override { ctx_.run(by_tokens(u_, T)); }
  void level1_input(int T, bool residual) override { ctx_.run(by_tokens(residual ? level1_res_ : level1_plain_, T)); }
  void save_delta(int m) override { ctx_.run(*save_delta_.at(m)); }
  void apply_delta(int m, int src) override { ctx_.run(src == m ? *apply_delta_.at(m) : *apply_first_.at(m)); }
  void shift_deltas() override {
    if (!shift_) throw Error("ladder: shift_deltas without aligned head reuse");
    ctx_.run(*shift_);
  }
  bool output_finite(const SegmentId& s, int T) override {
    if (s.kind == SegmentKind::LlmLayer && s.index == 0) ctx_.run(by_tokens(finite_h1_, T));
    else if (s.kind == SegmentKind::LlmLayer && s.index == layers_ - 1) ctx_.run(by_tokens(finite_z_, T));
    else if (s.kind == SegmentKind::HeadStep && s.index == steps_ - 1) ctx_.run(*finite_chunk_);
    else throw Error("ladder: no finiteness check for this segment");
    return static_cast<const float*>(ctx_.host_ptr(count_.buf))[0] == 0.f;
  }
  bool on_device() const override { return true; }
  size_t bytes() const override { return pool_->size(); }

 private:
  using Cmds = ProgramsByText;
  template <class F>
  std::unique_ptr<vk::Cmd> record(F&& body) { return record_program(ctx_, body); }
  const vk::Cmd& by_tokens(const Cmds& v, int tokens) const { return program_for_tokens(v, tokens, vis_, "ladder"); }

  vk::Context& ctx_;
  // The pools outlive the command buffers below (members are destroyed in reverse order).
  std::unique_ptr<vk::Pool> pool_, shared_;
  LadderCacheOps<VulkanOps> caches_;
  vk::Mat count_;
  Cmds h1_now_, h1_both_, u_, level1_res_, level1_plain_, finite_h1_, finite_z_;  // [n_text]
  Cmds save_delta_, apply_delta_, apply_first_;                                  // [m]
  std::unique_ptr<vk::Cmd> finite_chunk_, shift_;
  int vis_ = 0, layers_ = 0, steps_ = 0;
};
#endif

}  // namespace

std::unique_ptr<LadderCaches> make_ladder_caches(VlaModel& model, int head_shift) {
#if EVLA_HAVE_VULKAN
  if (auto* graph = dynamic_cast<VulkanGraph*>(model.device())) {
    const bool llm = graph->runs(SegmentId{SegmentKind::LlmLayer, 0});
    const bool head = graph->runs(SegmentId{SegmentKind::HeadStep, 0});
    if (llm && head) return std::make_unique<DeviceLadderCaches>(*graph, model.config(), head_shift);
  }
#endif
  return std::make_unique<HostLadderCaches>(model, head_shift);
}

}  // namespace evla::sched
