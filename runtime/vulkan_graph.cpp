#include "runtime/vulkan_graph.h"

#if EVLA_HAVE_VULKAN
#include <cmath>
#include <cstdlib>
#include <cstring>

#include "kernels/vulkan/context.h"
#include "kernels/vulkan/ops.h"
#include "runtime/vulkan_ops.h"
#include "core/error.h"
#include "core/f16.h"

namespace evla {

namespace {

using vk::Buffer;
using vk::Mat;

using Planner = vk::PoolPlanner;

// Which group a segment belongs to (the fallback unit: the head's segments share the cross
// K/V and condition buffers, so they run on one side together).
enum Group { kVision = 0, kLlm = 1, kHead = 2 };
Group group_of(SegmentKind k) {
  switch (k) {
    case SegmentKind::Vision: return kVision;
    case SegmentKind::LlmLayer: return kLlm;
    default: return kHead;
  }
}
const char* group_name(int g) { return g == kVision ? "vision" : g == kLlm ? "llm" : "head"; }

}  // namespace

struct VulkanGraph::Impl {
  vk::Context& ctx;
  VlaModel& model;
  const ModelConfig& c;
  VulkanGraphOptions opt;
  std::unique_ptr<vk::Pool> wpool, apool, iopool, prefix_pool;
  bool on_device[3] = {true, true, true};
  std::string log;

  DeviceWeights dw;
  Mat fmod;  // flow_dit: [steps, flow_modulation_cols] adaLN modulations (VlaModel::flow_modulation)
  Activations<Mat> act;
  // Shared with the host (ModelIo and the camera images).
  ModelIoT<Mat> io;
  std::vector<Buffer> images;
  uint64_t image_bytes = 0;
  // First-camera reuse: camera 0's rows on the device (enable_prefix_reuse).
  PrefixRows<Mat> prefix;
  bool prefix_on = false;
  // Command buffers: cmds[plan index][variant], variant = n_text (T-dependent segments) or 0, plus
  // max_text + 1 for the variant that reuses camera 0's rows (vision and LLM, with prefix_on).
  std::vector<std::vector<std::unique_ptr<vk::Cmd>>> cmds;

  Impl(vk::Context& cx, VlaModel& m, const VulkanGraphOptions& o)
      : ctx(cx), model(m), c(m.config()), opt(o) {}

  bool flow() const { return c.head.type == HeadType::FlowDit; }

  // ---- weights ----
  Buffer vec(Planner& p, const float* data, int64_t n) {
    Buffer b = p.alloc(uint64_t(n) * 4);
    if (p.real()) ctx.upload(b, data, uint64_t(n) * 4);
    return b;
  }
  Mat mat(Planner& p, const Tensor& t, bool f16 = false) {
    const uint32_t rows = uint32_t(t.rows()), cols = uint32_t(t.cols());
    if (f16) {
      Buffer b = p.alloc(uint64_t(rows) * cols * 2);
      Mat m(b, rows, cols, cols, DType::F16);
      if (p.real()) {
        std::vector<uint16_t> h(size_t(rows) * cols);  // load time only
        for (uint32_t r = 0; r < rows; ++r)
          for (uint32_t j = 0; j < cols; ++j) h[size_t(r) * cols + j] = f32_to_f16(t.row(r)[j]);
        ctx.upload(b, h.data(), h.size() * 2);
      }
      return m;
    }
    Buffer b = p.alloc(uint64_t(rows) * cols * 4);
    if (p.real()) {
      if (t.row_stride() == t.cols()) {
        ctx.upload(b, t.data, uint64_t(rows) * cols * 4);
      } else {
        std::vector<float> tmp(size_t(rows) * cols);
        for (uint32_t r = 0; r < rows; ++r) std::memcpy(&tmp[size_t(r) * cols], t.row(r), cols * 4);
        ctx.upload(b, tmp.data(), tmp.size() * 4);
      }
    }
    return Mat(b, rows, cols);
  }
  DeviceLinear lin(Planner& p, const Linear& l) {
    DeviceLinear d;
    d.w = mat(p, l.w, opt.f16_weights);
    if (l.b) d.b = vec(p, l.b, l.out());
    return d;
  }
  Buffer opt_vec(Planner& p, const float* data, int64_t n) { return data ? vec(p, data, n) : Buffer{}; }

  // The CPU's bound weights, copied into the same layout (runtime/weights.h). Not uploaded: the
  // vocabulary embedding (the instruction rows are written on the host) and flow_dit's adaLN and
  // time weights, replaced by the modulation table the CPU model computed at load.
  void upload_weights(Planner& p) {
    const ModelWeights& w = model.weights();
    const int64_t Dv = c.vision.width, Dl = c.llm.width, Dh = c.head.width;
    DeviceWeights d;
    d.vision.patch_embed = lin(p, w.vision.patch_embed);
    d.vision.pos_embed = mat(p, w.vision.pos_embed);
    for (const auto& b : w.vision.blocks)
      d.vision.blocks.push_back({vec(p, b.ln1_w, Dv), vec(p, b.ln1_b, Dv), vec(p, b.ln2_w, Dv), vec(p, b.ln2_b, Dv),
                                 lin(p, b.qkv), lin(p, b.out), lin(p, b.fc1), lin(p, b.fc2)});
    d.vision.ln_post_w = vec(p, w.vision.ln_post_w, Dv);
    d.vision.ln_post_b = vec(p, w.vision.ln_post_b, Dv);
    d.vision.proj = lin(p, w.vision.proj);
    for (const auto& l : w.llm.layers)
      d.llm.layers.push_back({vec(p, l.attn_norm, Dl), vec(p, l.mlp_norm, Dl), lin(p, l.q), lin(p, l.k), lin(p, l.v),
                              lin(p, l.o), lin(p, l.gate), lin(p, l.up), lin(p, l.down)});
    d.llm.final_norm = vec(p, w.llm.final_norm, Dl);
    const HeadWeights& h = w.head;
    auto& dh = d.head;
    dh.state_fc1 = lin(p, h.state_fc1);
    dh.state_fc2 = lin(p, h.state_fc2);
    if (!flow()) {
      dh.time_fc1 = lin(p, h.time_fc1);
      dh.time_fc2 = lin(p, h.time_fc2);
    }
    dh.pos_embed = mat(p, h.pos_embed);
    if (flow()) fmod = mat(p, model.flow_modulation());
    for (const auto& b : h.blocks) {
      DitBlockW<DeviceWeightTypes> db;
      db.cross = b.cross;
      db.ln1_w = opt_vec(p, b.ln1_w, Dh);
      db.ln1_b = opt_vec(p, b.ln1_b, Dh);
      db.ln2_w = opt_vec(p, b.ln2_w, Dh);
      db.ln2_b = opt_vec(p, b.ln2_b, Dh);
      db.q = lin(p, b.q);
      db.k = lin(p, b.k);
      db.v = lin(p, b.v);
      db.o = lin(p, b.o);
      db.fc1 = lin(p, b.fc1);
      db.fc2 = lin(p, b.fc2);
      dh.blocks.push_back(db);
    }
    if (flow()) {
      dh.act_w1 = lin(p, h.act_w1);
      dh.act_w2 = lin(p, h.act_w2);
      dh.act_w3 = lin(p, h.act_w3);
      dh.dec_fc1 = lin(p, h.dec_fc1);
      dh.dec_fc2 = lin(p, h.dec_fc2);
    } else {
      dh.cond_proj = lin(p, h.cond_proj);
      dh.action_enc = lin(p, h.action_enc);
      dh.out = lin(p, h.out);
      dh.ln_out_w = vec(p, h.ln_out_w, Dh);
      dh.ln_out_b = vec(p, h.ln_out_b, Dh);
      if (h.null_cond) dh.null_cond = vec(p, h.null_cond, Dh);
    }
    dw = std::move(d);
  }

  // ---- activations: the one list (runtime/activations.h) ----
  void alloc_activations(Planner& p) {
    std::vector<bool> cross;
    for (const auto& b : model.weights().head.blocks) cross.push_back(b.cross);
    plan_activations(c, cross, p, act);
  }

  void alloc_io(Planner& p) {
    plan_io(c, p, io);
    image_bytes = uint64_t(c.image.height) * c.image.width * 3;
    images.clear();
    for (int cam = 0; cam < c.image.cameras; ++cam) images.push_back(p.alloc(image_bytes));
  }

  Tensor host(const Mat& m) {
    auto* base = static_cast<char*>(iopool->mapped());
    return Tensor(reinterpret_cast<float*>(base + m.buf.offset), {int64_t(m.rows), int64_t(m.cols)});
  }

  void share_io() {
    ModelIo h;
    h.hid[0] = host(io.hid[0]);
    h.hid[1] = host(io.hid[1]);
    h.z = host(io.z);
    h.state = host(io.state);
    for (const Mat& x : io.xs) h.xs.push_back(host(x));
    model.set_io(h);
  }

  // ---- recording: the one forward (runtime/segment_forward.h) on the Vulkan ops ----
  // Variants of a segment: the n_text values whose token count changes its shapes.
  bool depends_on_tokens(const SegmentId& s) const {
    if (s.kind == SegmentKind::Vision) return false;
    if (s.kind == SegmentKind::HeadStep) return flow();  // cross-attention over z
    return true;
  }

  bool reuses_prefix(const SegmentId& s) const {
    return prefix_on && (s.kind == SegmentKind::Vision || s.kind == SegmentKind::LlmLayer);
  }

  // R > 0: the variant that takes camera 0's R rows from the prefix cache.
  std::unique_ptr<vk::Cmd> record(const SegmentId& s, uint32_t T, uint32_t R = 0) {
    auto cmd = ctx.new_cmd();
    cmd->begin();
    VulkanOps ops(*cmd, images, c.image.height, c.image.width);
    const SegmentForward<VulkanOps> forward(c, dw, act, io, fmod, model.ddim_schedule(), prefix_on ? &prefix : nullptr);
    const int L = c.llm.layers;
    switch (s.kind) {
      case SegmentKind::Vision: forward.vision(ops, io.hid[0], R); break;
      case SegmentKind::LlmLayer: {
        const Mat& out = s.index == L - 1 ? io.z : io.hid[(s.index + 1) % 2];
        forward.llm_layer(ops, s.index, io.hid[s.index % 2], out, T, R);
        break;
      }
      case SegmentKind::HeadKv: forward.head_kv(ops, T); break;
      case SegmentKind::HeadPrepare: forward.head_prepare(ops, T); break;
      case SegmentKind::HeadStep: forward.head_step(ops, s.index, T); break;
    }
    cmd->end();
    return cmd;
  }

  // Records every segment of the groups in `groups` that the device runs.
  void record_groups(std::initializer_list<int> groups) {
    const auto& plan = model.plan();
    const int max_text = c.llm.max_text_tokens, vis = c.vision_tokens();
    const uint32_t R = uint32_t(c.patches_per_camera());
    cmds.resize(plan.size());
    for (int g : groups) {
      if (!on_device[g]) continue;
      try {
        for (size_t i = 0; i < plan.size(); ++i) {
          const SegmentId& s = plan[i];
          if (group_of(s.kind) != g) continue;
          auto& slots = cmds[i];
          slots.clear();
          slots.resize(2 * (max_text + 1));
          const bool reuse = reuses_prefix(s);
          if (!depends_on_tokens(s)) {
            slots[0] = record(s, uint32_t(vis + 1));
            if (reuse) slots[max_text + 1] = record(s, uint32_t(vis + 1), R);
            continue;
          }
          for (int n = 1; n <= max_text; ++n) {
            slots[n] = record(s, uint32_t(vis + n));
            if (reuse) slots[max_text + 1 + n] = record(s, uint32_t(vis + n), R);
          }
        }
      } catch (const vk::VulkanError& e) {
        if (e.kind() != vk::ErrorKind::MissingFeature) throw;
        on_device[g] = false;
        for (size_t i = 0; i < plan.size(); ++i)
          if (group_of(plan[i].kind) == g) cmds[i].clear();
        log += std::string(log.empty() ? "" : "\n") + "vulkan: the " + group_name(g) +
               " segments run on the CPU: " + e.what();
      }
    }
  }

  void parse_cpu_segments() {
    std::string spec = opt.cpu_segments;
    if (spec.empty()) {
      const char* env = std::getenv("EVLA_VULKAN_CPU_SEGMENTS");
      if (env) spec = env;
    }
    size_t pos = 0;
    while (pos < spec.size()) {
      size_t end = spec.find(',', pos);
      if (end == std::string::npos) end = spec.size();
      const std::string item = spec.substr(pos, end - pos);
      bool known = false;
      for (int g = 0; g < 3; ++g)
        if (item == group_name(g) && on_device[g]) {
          on_device[g] = false;
          known = true;
          log += std::string(log.empty() ? "" : "\n") + "vulkan: the " + group_name(g) +
                 " segments run on the CPU (requested: cpu segments '" + spec + "')";
        } else if (item == group_name(g)) {
          known = true;
        }
      if (!known && !item.empty())
        throw Error("vulkan: cpu segments: '" + item + "' is not one of vision, llm, head");
      pos = end + 1;
    }
  }

  const vk::Cmd& cmd_for(const SegmentId& s, int tokens, int reused_rows) const {
    const size_t i = model.plan_index(s);
    if (cmds[i].empty()) throw Error("vulkan: no command buffer for a segment");
    const int n_text = tokens - c.vision_tokens();
    if (n_text < 1 || n_text > c.llm.max_text_tokens)
      throw Error("vulkan: " + std::to_string(tokens) + " tokens is outside the recorded range");
    size_t slot = depends_on_tokens(s) ? size_t(n_text) : 0;
    if (reused_rows > 0 && (s.kind == SegmentKind::Vision || s.kind == SegmentKind::LlmLayer)) {
      if (!prefix_on || reused_rows != c.patches_per_camera())
        throw Error("vulkan: first-camera reuse of " + std::to_string(reused_rows) + " rows was not recorded");
      slot += size_t(c.llm.max_text_tokens) + 1;
    }
    const auto& cmd = cmds[i][slot];
    if (!cmd) throw Error("vulkan: command buffer missing for a segment variant");
    return *cmd;
  }
};

VulkanGraph::VulkanGraph(vk::Context& ctx, VlaModel& model, const VulkanGraphOptions& options)
    : impl_(std::make_unique<Impl>(ctx, model, options)) {
  Impl& m = *impl_;
  m.parse_cpu_segments();
  if (options.f16_weights && !ctx.device().storage_16bit)
    throw vk::VulkanError(vk::ErrorKind::MissingFeature,
                          "F16 weights need storageBuffer16BitAccess, which '" + ctx.device().name +
                              "' lacks");
  Planner wm, am, im;
  m.upload_weights(wm);
  m.alloc_activations(am);
  m.alloc_io(im);
  m.wpool = ctx.create_pool(wm.total(), vk::MemoryKind::DeviceLocal, "weights");
  m.apool = ctx.create_pool(am.total(), vk::MemoryKind::DeviceLocal, "activations");
  m.iopool = ctx.create_pool(im.total(), vk::MemoryKind::Shared, "segment io");
  Planner wr(m.wpool.get()), ar(m.apool.get()), ir(m.iopool.get());
  m.upload_weights(wr);
  m.alloc_activations(ar);
  m.alloc_io(ir);
  m.share_io();
  m.record_groups({kVision, kLlm, kHead});
}

VulkanGraph::~VulkanGraph() {
  if (!impl_) return;
  impl_->ctx.wait();
  impl_->cmds.clear();
  // The pools' destructors free the cached descriptor sets that name their buffers.
}

std::string VulkanGraph::name() const { return "vulkan (" + impl_->ctx.device().name + ")"; }

bool VulkanGraph::runs(const SegmentId& s) const { return impl_->on_device[group_of(s.kind)]; }

vk::Context& VulkanGraph::context() { return impl_->ctx; }
const ModelIoT<vk::Mat>& VulkanGraph::device_io() const { return impl_->io; }

void VulkanGraph::enable_prefix_reuse() {
  Impl& m = *impl_;
  if (m.prefix_on) return;
  m.ctx.wait();
  Planner measure;
  plan_prefix_rows(m.c, measure, m.prefix);
  m.prefix_pool = m.ctx.create_pool(measure.total(), vk::MemoryKind::DeviceLocal, "first-camera prefix");
  Planner alloc(m.prefix_pool.get());
  plan_prefix_rows(m.c, alloc, m.prefix);
  m.prefix_on = true;
  m.record_groups({kVision, kLlm});
}

void VulkanGraph::run(const SegmentId& s, int tokens, int reused_rows) {
  Impl& m = *impl_;
  const vk::Cmd& cmd = m.cmd_for(s, tokens, reused_rows);
  if (s.kind == SegmentKind::Vision) {
    auto images = m.model.images();
    auto* base = static_cast<char*>(m.iopool->mapped());
    for (size_t cam = 0; cam < m.images.size(); ++cam)
      std::memcpy(base + m.images[cam].offset, images[cam].data, m.image_bytes);
  }
  m.ctx.run(cmd);
}

VulkanGraph::Memory VulkanGraph::memory() const {
  return {impl_->wpool->size(), impl_->apool->size(), impl_->iopool->size(),
          impl_->prefix_pool ? impl_->prefix_pool->size() : 0};
}
size_t VulkanGraph::command_buffers() const {
  size_t n = 0;
  for (const auto& slots : impl_->cmds)
    for (const auto& cmd : slots) n += cmd != nullptr;
  return n;
}
const std::string& VulkanGraph::fallback_log() const { return impl_->log; }

}  // namespace evla

#endif  // EVLA_HAVE_VULKAN
