#include "scheduler/cka_probe.h"

#include "core/arena.h"
#include "core/error.h"
#include "runtime/cpu_ops.h"
#include "runtime/vla_model.h"
#if EVLA_HAVE_VULKAN
#include "runtime/vulkan_graph.h"
#include "runtime/vulkan_ops.h"
#endif

namespace evla::sched {

class CkaProbe::Store {
 public:
  virtual ~Store() = default;
  // The Gram of h (kept as the candidate), and with `against_anchor` rho against the anchor.
  virtual double measure(const Tensor& h, bool against_anchor) = 0;
  virtual void promote(int tokens) = 0;
  virtual bool on_device() const = 0;
  virtual size_t bytes() const = 0;
};

namespace {

class HostStore final : public CkaProbe::Store {
 public:
  HostStore(ThreadPool& pool, int64_t max_tokens, int64_t width) : ops_(pool, {}, 0, 0) {
    ArenaPlanner measure;
    probe_.plan(max_tokens, width, measure, measure);
    arena_.reserve(measure.bytes() + Arena::kAlign);
    ArenaPlanner alloc(&arena_);
    probe_.plan(max_tokens, width, alloc, alloc);
  }
  double measure(const Tensor& h, bool against_anchor) override {
    probe_.measure_gram(ops_, h);
    if (!against_anchor) return 1.0;
    probe_.against_anchor(ops_, h);
    return probe_.rho.data[0];
  }
  void promote(int tokens) override { probe_.promote(ops_, tokens); }
  bool on_device() const override { return false; }
  size_t bytes() const override { return arena_.capacity(); }

 private:
  CpuOps ops_;
  Arena arena_;
  CkaProbeOps<CpuOps> probe_;
};

#if EVLA_HAVE_VULKAN
class DeviceStore final : public CkaProbe::Store {
 public:
  DeviceStore(VulkanGraph& graph, const ModelConfig& c) : ctx_(graph.context()) {
    const int64_t Tm = c.max_tokens(), Dl = c.llm.width;
    vk::PoolPlanner measure, measure_shared;
    probe_.plan(Tm, Dl, measure, measure_shared);
    pool_ = ctx_.create_pool(measure.total(), vk::MemoryKind::DeviceLocal, "cka probe");
    shared_ = ctx_.create_pool(measure_shared.total(), vk::MemoryKind::Shared, "cka readback");
    vk::PoolPlanner alloc(pool_.get()), alloc_shared(shared_.get());
    probe_.plan(Tm, Dl, alloc, alloc_shared);
    const auto& io = graph.device_io();
    const vk::Mat& h1 = c.llm.layers == 1 ? io.z : io.hid[1];  // llm_layer(0)'s output
    vis_ = c.vision_tokens();
    measure_.resize(c.llm.max_text_tokens + 1);
    promote_.resize(c.llm.max_text_tokens + 1);
    for (int n = 1; n <= c.llm.max_text_tokens; ++n) {
      measure_[n] = record([&](VulkanOps& o) {
        const vk::Mat h = h1.row_slice(0, uint32_t(vis_ + n));
        probe_.measure_gram(o, h);
        probe_.against_anchor(o, h);
      });
      promote_[n] = record([&](VulkanOps& o) { probe_.promote(o, vis_ + n); });
    }
  }
  ~DeviceStore() override { ctx_.wait(); }
  double measure(const Tensor& h, bool) override {
    ctx_.run(by_tokens(measure_, static_cast<int>(h.rows())));
    return static_cast<const float*>(ctx_.host_ptr(probe_.rho.buf))[0];
  }
  void promote(int tokens) override { ctx_.run(by_tokens(promote_, tokens)); }
  bool on_device() const override { return true; }
  size_t bytes() const override { return pool_->size(); }

 private:
  template <class F>
  std::unique_ptr<vk::Cmd> record(F&& body) { return record_program(ctx_, body); }
  const vk::Cmd& by_tokens(const ProgramsByText& programs, int tokens) const {
    return program_for_tokens(programs, tokens, vis_, "cka probe");
  }

  vk::Context& ctx_;
  std::unique_ptr<vk::Pool> pool_, shared_;  // outlive the command buffers below
  CkaProbeOps<VulkanOps> probe_;
  ProgramsByText measure_, promote_;
  int vis_ = 0;
};
#endif

}  // namespace

CkaProbe::CkaProbe(VlaModel& model) : width_(model.config().llm.width) {
#if EVLA_HAVE_VULKAN
  if (auto* graph = dynamic_cast<VulkanGraph*>(model.device()))
    if (graph->runs(SegmentId{SegmentKind::LlmLayer, 0})) store_ = std::make_unique<DeviceStore>(*graph, model.config());
#endif
  if (!store_) store_ = std::make_unique<HostStore>(model.pool(), model.config().max_tokens(), width_);
}

CkaProbe::~CkaProbe() = default;

bool CkaProbe::on_device() const { return store_->on_device(); }
size_t CkaProbe::bytes() const { return store_->bytes(); }

double CkaProbe::measure(const Tensor& h) {
  now_tokens_ = static_cast<int>(h.rows());
  const bool anchored = anchor_tokens_ == now_tokens_;
  const double rho = store_->measure(h, anchored);
  return anchored ? rho : 1.0;
}

void CkaProbe::promote_last_to_anchor() {
  if (now_tokens_ < 1) throw Error("cka probe: promote before any measurement");
  store_->promote(now_tokens_);
  anchor_tokens_ = now_tokens_;
}

}  // namespace evla::sched
