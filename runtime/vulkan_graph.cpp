#include "runtime/vulkan_graph.h"

#if EVLA_HAVE_VULKAN
#include <cmath>
#include <cstdlib>
#include <cstring>

#include "kernels/vulkan/context.h"
#include "kernels/vulkan/ops.h"
#include "core/error.h"
#include "core/f16.h"

namespace evla {

namespace {

using vk::Buffer;
using vk::Mat;

// Two passes over one allocation list: the first (no pool) measures, the second allocates from a
// pool of exactly that size, so pools are sized at load and never grow.
class Planner {
 public:
  explicit Planner(vk::Pool* pool = nullptr) : pool_(pool) {}
  Buffer alloc(uint64_t bytes) {
    if (pool_) return pool_->alloc(bytes);
    Buffer b;
    b.offset = total_;
    b.size = (bytes + 3) & ~uint64_t{3};
    total_ += (bytes + 255) / 256 * 256;
    return b;
  }
  Mat mat(int64_t rows, int64_t cols) {
    return Mat(alloc(uint64_t(rows) * cols * 4), uint32_t(rows), uint32_t(cols));
  }
  bool real() const { return pool_ != nullptr; }
  uint64_t total() const { return total_ + 256; }

 private:
  vk::Pool* pool_;
  uint64_t total_ = 0;
};

struct DLinear {
  Mat w;
  Buffer b;  // empty when the layer has no bias
};
struct DVit { Buffer ln1_w, ln1_b, ln2_w, ln2_b; DLinear qkv, out, fc1, fc2; };
struct DLlm { Buffer attn_norm, mlp_norm; DLinear q, k, v, o; Mat gate, up, down; };
struct DDit {
  Buffer ln1_w, ln1_b, ln2_w, ln2_b;
  bool cross = false;
  DLinear q, k, v, o, fc1, fc2;
};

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

struct VulkanGraph::Impl : DeviceCka, DeviceLadder {
  vk::Context& ctx;
  VlaModel& model;
  const ModelConfig& c;
  VulkanGraphOptions opt;
  std::unique_ptr<vk::Pool> wpool, apool, iopool;
  bool on_device[3] = {true, true, true};
  std::string log;

  // Weights.
  DLinear patch, proj;
  Mat vpos;
  std::vector<DVit> vit;
  Buffer ln_post_w, ln_post_b;
  std::vector<DLlm> llm;
  Buffer final_norm;
  DLinear state_fc1, state_fc2, time_fc1, time_fc2, act_w1, act_w2, act_w3, dec_fc1,
      dec_fc2, cond_proj, action_enc, out;
  Mat hpos;
  std::vector<DDit> dit;
  Buffer ln_out_w, ln_out_b, null_cond;

  // Activations (device-local).
  Mat patches, vx, vtmp, vqkv, vattn, vmlp;
  Mat ntmp, q, k, v, attn;
  Buffer llm_mlp;
  std::vector<Mat> cross_k, cross_v;
  Mat fmod;  // flow_dit: [steps, layers x 6 Dh + 2 Dh] adaLN modulations (VlaModel::flow_modulation)
  Mat s_tok, temb, cvec, csilu, cbase, mod, X, Xn, hq, hk, hv, hattn, hbranch, hmlp, ain, atmp,
      vel, eps_c, eps_n, diff, pooled;
  // Shared with the host (ModelIo and the camera images).
  Mat hid[2], z, state;
  std::vector<Mat> xs;
  std::vector<Buffer> images;
  uint64_t image_bytes = 0;
  // The CKA probe: Grams and norms device-local, the result host-visible.
  Buffer gram_now, gram_anchor, norm_now, norm_anchor, cka_scratch, cka_out;
  std::vector<std::unique_ptr<vk::Cmd>> cka_measure;  // [n_text]
  std::unique_ptr<vk::Cmd> cka_promote;
  // The ladder's caches and their ops: [n_text] for the backbone ones, [m] for the head ones.
  Mat h1_now, h1_tau, u_cache, l1_tmp;
  std::vector<Mat> delta;
  std::vector<std::unique_ptr<vk::Cmd>> save_h1_now, save_h1_both, save_u_cmd, level1_res, level1_plain;
  std::vector<std::unique_ptr<vk::Cmd>> save_delta_cmd, apply_delta_cmd, apply_first_delta_cmd;
  std::unique_ptr<vk::Cmd> shift_cmd;
  std::vector<std::unique_ptr<vk::Cmd>> finite_h1, finite_z;  // [n_text]
  std::unique_ptr<vk::Cmd> finite_chunk;
  Buffer finite_out;  // host-visible: the count

  // Command buffers: cmds[plan index][variant], variant = n_text (T-dependent segments) or 0;
  // flow head_prepare without K/V at [index][max_text + n_text].
  std::vector<std::vector<std::unique_ptr<vk::Cmd>>> cmds;
  size_t n_cmds = 0;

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
  DLinear lin(Planner& p, const Linear& l) {
    DLinear d;
    d.w = mat(p, l.w, opt.f16_weights);
    if (l.b) d.b = vec(p, l.b, l.out());
    return d;
  }
  Buffer opt_vec(Planner& p, const float* data, int64_t n) { return data ? vec(p, data, n) : Buffer{}; }

  void upload_weights(Planner& p) {
    const ModelWeights& w = model.weights();
    const int64_t Dv = c.vision.width, Dl = c.llm.width, Dh = c.head.width;
    patch = lin(p, w.vision.patch_embed);
    vpos = mat(p, w.vision.pos_embed);
    vit.clear();
    for (const auto& b : w.vision.blocks)
      vit.push_back({vec(p, b.ln1_w, Dv), vec(p, b.ln1_b, Dv), vec(p, b.ln2_w, Dv), vec(p, b.ln2_b, Dv),
                     lin(p, b.qkv), lin(p, b.out), lin(p, b.fc1), lin(p, b.fc2)});
    ln_post_w = vec(p, w.vision.ln_post_w, Dv);
    ln_post_b = vec(p, w.vision.ln_post_b, Dv);
    proj = lin(p, w.vision.proj);
    llm.clear();
    for (const auto& l : w.llm.layers)
      llm.push_back({vec(p, l.attn_norm, Dl), vec(p, l.mlp_norm, Dl), lin(p, l.q), lin(p, l.k),
                     lin(p, l.v), lin(p, l.o), mat(p, l.gate, opt.f16_weights),
                     mat(p, l.up, opt.f16_weights), mat(p, l.down, opt.f16_weights)});
    final_norm = vec(p, w.llm.final_norm, Dl);
    const HeadWeights& h = w.head;
    state_fc1 = lin(p, h.state_fc1);
    state_fc2 = lin(p, h.state_fc2);
    time_fc1 = lin(p, h.time_fc1);
    time_fc2 = lin(p, h.time_fc2);
    hpos = mat(p, h.pos_embed);
    // flow_dit: the per-step adaLN modulations the CPU model computed at load replace the ada
    // weights (they depend on the step's timestep only).
    if (flow()) fmod = mat(p, model.flow_modulation());
    dit.clear();
    for (const auto& b : h.blocks) {
      DDit d;
      d.cross = b.cross;
      d.ln1_w = opt_vec(p, b.ln1_w, Dh);
      d.ln1_b = opt_vec(p, b.ln1_b, Dh);
      d.ln2_w = opt_vec(p, b.ln2_w, Dh);
      d.ln2_b = opt_vec(p, b.ln2_b, Dh);
      d.q = lin(p, b.q);
      d.k = lin(p, b.k);
      d.v = lin(p, b.v);
      d.o = lin(p, b.o);
      d.fc1 = lin(p, b.fc1);
      d.fc2 = lin(p, b.fc2);
      dit.push_back(d);
    }
    if (flow()) {
      act_w1 = lin(p, h.act_w1);
      act_w2 = lin(p, h.act_w2);
      act_w3 = lin(p, h.act_w3);
      dec_fc1 = lin(p, h.dec_fc1);
      dec_fc2 = lin(p, h.dec_fc2);
    } else {
      cond_proj = lin(p, h.cond_proj);
      action_enc = lin(p, h.action_enc);
      out = lin(p, h.out);
      ln_out_w = vec(p, h.ln_out_w, Dh);
      ln_out_b = vec(p, h.ln_out_b, Dh);
      if (h.null_cond) null_cond = vec(p, h.null_cond, Dh);
    }
  }

  // ---- activations (the CPU graph's list, runtime/vla_model.cpp) ----
  void alloc_activations(Planner& p) {
    const int64_t P = c.vision.patch, Dv = c.vision.width, Dl = c.llm.width, Dh = c.head.width;
    const int64_t Np = c.patches_per_camera(), Tm = c.max_tokens();
    const int64_t Hhd = int64_t(c.llm.heads) * c.llm.head_dim, KVhd = int64_t(c.llm.kv_heads) * c.llm.head_dim;
    const int64_t K = c.head.horizon, A = c.head.action_dim, Nh = 1 + K;
    patches = p.mat(Np, P * P * 3);
    vx = p.mat(Np, Dv);
    vtmp = p.mat(Np, Dv);
    vqkv = p.mat(Np, 3 * Dv);
    vattn = p.mat(Np, Dv);
    vmlp = p.mat(Np, c.vision.mlp);
    ntmp = p.mat(Tm, Dl);
    q = p.mat(Tm, Hhd);
    attn = p.mat(Tm, Hhd);
    k = p.mat(Tm, KVhd);
    v = p.mat(Tm, KVhd);
    llm_mlp = p.alloc(uint64_t(2 * Tm * c.llm.mlp) * 4);
    cross_k.assign(c.head.layers, Mat());
    cross_v.assign(c.head.layers, Mat());
    for (int b = 0; b < c.head.layers; ++b)
      if (model.weights().head.blocks[b].cross) {
        cross_k[b] = p.mat(Tm, Dh);
        cross_v[b] = p.mat(Tm, Dh);
      }
    s_tok = p.mat(1, Dh);
    temb = p.mat(1, Dh);
    cvec = p.mat(1, Dh);
    csilu = p.mat(1, Dh);
    cbase = p.mat(1, Dh);
    mod = p.mat(1, 6 * Dh);
    X = p.mat(Nh, Dh);
    Xn = p.mat(Nh, Dh);
    hq = p.mat(Nh, Dh);
    hk = p.mat(Nh, Dh);
    hv = p.mat(Nh, Dh);
    hattn = p.mat(Nh, Dh);
    hbranch = p.mat(Nh, Dh);
    hmlp = p.mat(Nh, c.head.mlp);
    ain = p.mat(K, 2 * Dh);
    atmp = p.mat(K, Dh);
    vel = p.mat(K, A);
    eps_c = p.mat(K, A);
    eps_n = p.mat(K, A);
    diff = p.mat(K, A);
    pooled = p.mat(1, Dl);
    gram_now = p.alloc(uint64_t(Tm) * Tm * 4);
    gram_anchor = p.alloc(uint64_t(Tm) * Tm * 4);
    norm_now = p.alloc(16);
    norm_anchor = p.alloc(16);
    cka_scratch = p.alloc(vk::cka_scratch_floats(uint32_t(Tm), uint32_t(Dl)) * 4);
    h1_now = p.mat(Tm, Dl);
    h1_tau = p.mat(Tm, Dl);
    u_cache = p.mat(Tm, Dl);
    l1_tmp = p.mat(Tm, Dl);
    delta.clear();
    for (int m = 0; m < c.head.steps; ++m) delta.push_back(p.mat(K, A));
  }

  void alloc_io(Planner& p) {
    const int64_t Tm = c.max_tokens(), Dl = c.llm.width, K = c.head.horizon, A = c.head.action_dim;
    hid[0] = p.mat(Tm, Dl);
    hid[1] = p.mat(Tm, Dl);
    z = p.mat(Tm, Dl);
    state = p.mat(1, c.head.state_input_dim());
    xs.clear();
    for (int m = 0; m <= c.head.steps; ++m) xs.push_back(p.mat(K, A));
    image_bytes = uint64_t(c.image.height) * c.image.width * 3;
    images.clear();
    for (int cam = 0; cam < c.image.cameras; ++cam) images.push_back(p.alloc(image_bytes));
    cka_out = p.alloc(16);
    finite_out = p.alloc(16);
  }

  Tensor host(const Mat& m, std::initializer_list<int64_t> shape) {
    auto* base = static_cast<char*>(iopool->mapped());
    return Tensor(reinterpret_cast<float*>(base + m.buf.offset), shape);
  }

  void share_io() {
    const int64_t Tm = c.max_tokens(), Dl = c.llm.width, K = c.head.horizon, A = c.head.action_dim;
    ModelIo io;
    io.hid[0] = host(hid[0], {Tm, Dl});
    io.hid[1] = host(hid[1], {Tm, Dl});
    io.z = host(z, {Tm, Dl});
    io.state = host(state, {c.head.state_input_dim()});
    for (const Mat& x : xs) io.xs.push_back(host(x, {K, A}));
    model.set_io(io);
  }

  // ---- recording: one function per segment, mirroring the CPU code ----
  cpu::AttentionShape self_shape(int heads, int width) const {
    cpu::AttentionShape as;
    as.heads = as.kv_heads = heads;
    as.head_dim = width / heads;
    return as;
  }

  void rec_vision(vk::Cmd& cmd) {
    const int Np = c.patches_per_camera(), Dv = c.vision.width;
    const float eps = c.vision.eps;
    const cpu::AttentionShape as = self_shape(c.vision.heads, Dv);
    Mat qm = vqkv.col_slice(0, Dv), km = vqkv.col_slice(Dv, Dv), vm = vqkv.col_slice(2 * Dv, Dv);
    for (int cam = 0; cam < c.image.cameras; ++cam) {
      vk::patch_embed(cmd, images[cam], c.image.height, c.image.width, c.vision.patch, patch.w,
                      patch.b, vpos, vx, patches.buf);
      for (const DVit& b : vit) {
        vk::layernorm(cmd, vx, b.ln1_w, b.ln1_b, eps, vtmp);
        vk::linear(cmd, vtmp, b.qkv.w, b.qkv.b, vqkv);
        vk::attention(cmd, qm, km, vm, vattn, as);
        vk::linear(cmd, vattn, b.out.w, b.out.b, vx, cpu::Epilogue::None, true);
        vk::layernorm(cmd, vx, b.ln2_w, b.ln2_b, eps, vtmp);
        vk::gelu_mlp(cmd, vtmp, b.fc1.w, b.fc1.b, b.fc2.w, b.fc2.b, vx, vmlp.buf, true);
      }
      vk::layernorm(cmd, vx, ln_post_w, ln_post_b, eps, vtmp);
      vk::linear(cmd, vtmp, proj.w, proj.b, hid[0].row_slice(uint32_t(cam) * Np, Np));
    }
  }

  void rec_llm(vk::Cmd& cmd, int i, uint32_t T) {
    const DLlm& l = llm[i];
    const LlmConfig& lc = c.llm;
    const int L = lc.layers;
    Mat in = hid[i % 2].row_slice(0, T);
    Mat o = (i == L - 1 ? z : hid[(i + 1) % 2]).row_slice(0, T);
    Mat n = ntmp.row_slice(0, T), qm = q.row_slice(0, T), km = k.row_slice(0, T),
        vm = v.row_slice(0, T), a = attn.row_slice(0, T);
    vk::rmsnorm(cmd, in, l.attn_norm, lc.eps, n);
    vk::linear(cmd, n, l.q.w, Buffer{}, qm);
    vk::linear(cmd, n, l.k.w, Buffer{}, km);
    vk::linear(cmd, n, l.v.w, Buffer{}, vm);
    vk::rope(cmd, qm, lc.heads, lc.head_dim, lc.rope_theta);
    vk::rope(cmd, km, lc.kv_heads, lc.head_dim, lc.rope_theta);
    cpu::AttentionShape as;
    as.heads = lc.heads;
    as.kv_heads = lc.kv_heads;
    as.head_dim = lc.head_dim;
    as.causal = true;
    vk::attention(cmd, qm, km, vm, a, as);
    cmd.copy(in.buf, o.buf, uint64_t(T) * lc.width * 4);
    vk::linear(cmd, a, l.o.w, Buffer{}, o, cpu::Epilogue::None, true);
    vk::rmsnorm(cmd, o, l.mlp_norm, lc.eps, n);
    vk::swiglu_mlp(cmd, n, l.gate, l.up, l.down, o, llm_mlp, true);
    if (i == L - 1) vk::rmsnorm(cmd, o, final_norm, lc.eps, o);
  }

  void rec_state_token(vk::Cmd& cmd, const Mat& out, bool accumulate) {
    vk::linear(cmd, state, state_fc1.w, state_fc1.b, temb, cpu::Epilogue::Silu);
    vk::linear(cmd, temb, state_fc2.w, state_fc2.b, out, cpu::Epilogue::None, accumulate);
  }

  void rec_flow_prepare(vk::Cmd& cmd, uint32_t T, bool with_kv) {
    rec_state_token(cmd, s_tok, false);
    if (!with_kv) return;
    Mat zm = z.row_slice(0, T);
    for (size_t b = 0; b < dit.size(); ++b) {
      if (!dit[b].cross) continue;
      vk::linear(cmd, zm, dit[b].k.w, dit[b].k.b, cross_k[b].row_slice(0, T));
      vk::linear(cmd, zm, dit[b].v.w, dit[b].v.b, cross_v[b].row_slice(0, T));
    }
  }

  void rec_self_attention(vk::Cmd& cmd, const DDit& b) {
    vk::linear(cmd, Xn, b.q.w, b.q.b, hq);
    vk::linear(cmd, Xn, b.k.w, b.k.b, hk);
    vk::linear(cmd, Xn, b.v.w, b.v.b, hv);
    vk::attention(cmd, hq, hk, hv, hattn, self_shape(c.head.heads, c.head.width));
    vk::linear(cmd, hattn, b.o.w, b.o.b, hbranch);
  }

  void rec_time_condition(vk::Cmd& cmd, float tau) {
    const uint32_t Dh = c.head.width;
    vk::timestep_embedding(cmd, tau, Dh, temb.buf);
    vk::linear(cmd, temb, time_fc1.w, time_fc1.b, csilu, cpu::Epilogue::Silu);
    vk::linear(cmd, csilu, time_fc2.w, time_fc2.b, cvec);
  }

  void rec_flow_step(vk::Cmd& cmd, int m, uint32_t T) {
    const HeadConfig& hc = c.head;
    const uint32_t Dh = hc.width, K = hc.horizon;
    const uint64_t row = uint64_t(m) * fmod.cols;
    vk::linear(cmd, xs[m], act_w1.w, act_w1.b, ain.col_slice(0, Dh));
    // temb(tau_m) from the load-time table, broadcast to all K rows.
    vk::copy(cmd, fmod.row_slice(m, 1).col_slice(static_cast<uint32_t>(flow_modulation_temb_col(hc)), Dh),
             ain.col_slice(Dh, Dh));
    vk::linear(cmd, ain, act_w2.w, act_w2.b, atmp, cpu::Epilogue::Silu);
    vk::linear(cmd, atmp, act_w3.w, act_w3.b, X.row_slice(1, K));
    vk::copy(cmd, s_tok, X.row_slice(0, 1));
    vk::add(cmd, X, hpos, X);
    const cpu::AttentionShape as = self_shape(hc.heads, Dh);
    for (size_t bi = 0; bi < dit.size(); ++bi) {
      const DDit& b = dit[bi];
      const uint64_t o = row + bi * 6 * Dh;
      const Buffer sh1 = fmod.buf.sub_floats(o, Dh), sc1 = fmod.buf.sub_floats(o + Dh, Dh),
                   g1 = fmod.buf.sub_floats(o + 2 * Dh, Dh), sh2 = fmod.buf.sub_floats(o + 3 * Dh, Dh),
                   sc2 = fmod.buf.sub_floats(o + 4 * Dh, Dh), g2 = fmod.buf.sub_floats(o + 5 * Dh, Dh);
      vk::adaln_modulate(cmd, X, sh1, sc1, hc.eps, Xn);
      if (b.cross) {
        vk::linear(cmd, Xn, b.q.w, b.q.b, hq);
        vk::attention(cmd, hq, cross_k[bi].row_slice(0, T), cross_v[bi].row_slice(0, T), hattn, as);
        vk::linear(cmd, hattn, b.o.w, b.o.b, hbranch);
      } else {
        rec_self_attention(cmd, b);
      }
      vk::gated_residual(cmd, X, hbranch, g1);
      vk::adaln_modulate(cmd, X, sh2, sc2, hc.eps, Xn);
      vk::gelu_mlp(cmd, Xn, b.fc1.w, b.fc1.b, b.fc2.w, b.fc2.b, hbranch, hmlp.buf);
      vk::gated_residual(cmd, X, hbranch, g2);
    }
    const uint64_t fo = row + uint64_t(dit.size()) * 6 * Dh;
    vk::adaln_modulate(cmd, X.row_slice(1, K), fmod.buf.sub_floats(fo, Dh), fmod.buf.sub_floats(fo + Dh, Dh),
                       hc.eps, Xn.row_slice(1, K));
    vk::linear(cmd, Xn.row_slice(1, K), dec_fc1.w, dec_fc1.b, atmp, cpu::Epilogue::Silu);
    vk::linear(cmd, atmp, dec_fc2.w, dec_fc2.b, vel);
    vk::copy(cmd, xs[m], xs[m + 1]);
    vk::euler_step(cmd, xs[m + 1].buf, vel.buf, 1.f / static_cast<float>(hc.steps), K * hc.action_dim);
  }

  void rec_ddim_prepare(vk::Cmd& cmd, uint32_t T) {
    if (c.head.pool == HeadPool::Last)
      vk::copy(cmd, z.row_slice(T - 1, 1), pooled);
    else
      vk::mean_rows(cmd, z.row_slice(0, T), pooled.buf);
    vk::linear(cmd, pooled, cond_proj.w, cond_proj.b, cbase);
    rec_state_token(cmd, cbase, true);
  }

  void rec_ddim_eps(vk::Cmd& cmd, const Buffer& cond, const Mat& x, const Mat& eps) {
    const HeadConfig& hc = c.head;
    const uint32_t Dh = hc.width, K = hc.horizon;
    vk::add(cmd, cond, cvec.buf, X.buf, Dh);
    vk::linear(cmd, x, action_enc.w, action_enc.b, X.row_slice(1, K));
    vk::add(cmd, X, hpos, X);
    for (const DDit& b : dit) {
      vk::layernorm(cmd, X, b.ln1_w, b.ln1_b, hc.eps, Xn);
      rec_self_attention(cmd, b);
      vk::add(cmd, X, hbranch, X);
      vk::layernorm(cmd, X, b.ln2_w, b.ln2_b, hc.eps, Xn);
      vk::gelu_mlp(cmd, Xn, b.fc1.w, b.fc1.b, b.fc2.w, b.fc2.b, X, hmlp.buf, true);
    }
    vk::layernorm(cmd, X.row_slice(1, K), ln_out_w, ln_out_b, hc.eps, Xn.row_slice(1, K));
    vk::linear(cmd, Xn.row_slice(1, K), out.w, out.b, eps);
  }

  void rec_ddim_step(vk::Cmd& cmd, int m) {
    const HeadConfig& hc = c.head;
    const int tau = model.ddim_timestep(m);
    rec_time_condition(cmd, static_cast<float>(tau));
    rec_ddim_eps(cmd, cbase.buf, xs[m], eps_c);
    if (hc.cfg_scale != 1.f) {
      rec_ddim_eps(cmd, null_cond, xs[m], eps_n);
      vk::axpy(cmd, eps_c, eps_n, -1.f, diff);               // eps_c - eps_n
      vk::axpy(cmd, eps_n, diff, hc.cfg_scale, eps_c);       // eps_n + s (eps_c - eps_n)
    }
    const float a = model.alpha_bar(tau);
    const float a_prev = m + 1 < hc.steps ? model.alpha_bar(model.ddim_timestep(m + 1)) : 1.f;
    vk::copy(cmd, xs[m], xs[m + 1]);
    vk::ddim_step(cmd, xs[m + 1].buf, eps_c.buf, a, a_prev, hc.clip_sample,
                  uint32_t(hc.horizon) * hc.action_dim);
  }

  // Variants of a segment: the n_text values whose token count changes its shapes.
  bool depends_on_tokens(const SegmentId& s) const {
    if (s.kind == SegmentKind::Vision) return false;
    if (s.kind == SegmentKind::HeadStep) return flow();  // cross-attention over z
    return true;
  }

  std::unique_ptr<vk::Cmd> record(const SegmentId& s, uint32_t T, bool with_kv) {
    auto cmd = ctx.new_cmd();
    cmd->begin();
    switch (s.kind) {
      case SegmentKind::Vision: rec_vision(*cmd); break;
      case SegmentKind::LlmLayer: rec_llm(*cmd, s.index, T); break;
      case SegmentKind::HeadPrepare:
        flow() ? rec_flow_prepare(*cmd, T, with_kv) : rec_ddim_prepare(*cmd, T);
        break;
      case SegmentKind::HeadStep: flow() ? rec_flow_step(*cmd, s.index, T) : rec_ddim_step(*cmd, s.index); break;
    }
    cmd->end();
    ++n_cmds;
    return cmd;
  }

  void record_all() {
    const auto& plan = model.plan();
    const int max_text = c.llm.max_text_tokens, vis = c.vision_tokens();
    cmds.clear();
    cmds.resize(plan.size());
    for (int g = 0; g < 3; ++g) {
      if (!on_device[g]) continue;
      try {
        for (size_t i = 0; i < plan.size(); ++i) {
          const SegmentId& s = plan[i];
          if (group_of(s.kind) != g) continue;
          auto& slots = cmds[i];
          slots.resize(2 * max_text + 1);
          if (!depends_on_tokens(s)) {
            slots[0] = record(s, uint32_t(vis + 1), true);
            continue;
          }
          for (int n = 1; n <= max_text; ++n) {
            slots[n] = record(s, uint32_t(vis + n), true);
            if (s.kind == SegmentKind::HeadPrepare && flow())
              slots[max_text + n] = record(s, uint32_t(vis + n), false);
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

  // The probe's command buffers (only when the LLM runs here: the probe reads layer 0's output).
  void record_cka() {
    if (!on_device[kLlm]) return;
    const int max_text = c.llm.max_text_tokens, vis = c.vision_tokens();
    const Mat& h1 = c.llm.layers == 1 ? z : hid[1];  // llm_layer(0)'s output buffer
    cka_measure.clear();
    cka_measure.resize(max_text + 1);
    for (int n = 1; n <= max_text; ++n) {
      const uint32_t T = uint32_t(vis + n);
      auto cmd = ctx.new_cmd();
      cmd->begin();
      vk::centred_gram(*cmd, h1.row_slice(0, T), gram_now, norm_now, cka_scratch);
      vk::cka_with_anchor(*cmd, h1.row_slice(0, T), gram_anchor, norm_anchor, cka_scratch, cka_out);
      cmd->end();
      cka_measure[n] = std::move(cmd);
      ++n_cmds;
    }
    cka_promote = ctx.new_cmd();
    cka_promote->begin();
    cka_promote->copy(gram_now, gram_anchor, gram_now.size);
    cka_promote->copy(norm_now, norm_anchor, 16);
    cka_promote->end();
    ++n_cmds;
  }

  template <class F>
  std::unique_ptr<vk::Cmd> record_op(F&& body) {
    auto cmd = ctx.new_cmd();
    cmd->begin();
    body(*cmd);
    cmd->end();
    ++n_cmds;
    return cmd;
  }

  // The ladder's ops (only when both the LLM and the head run here).
  void record_ladder() {
    if (!on_device[kLlm] || !on_device[kHead]) return;
    const int max_text = c.llm.max_text_tokens, vis = c.vision_tokens(), L = c.llm.layers;
    const Mat& h1 = L == 1 ? z : hid[1];  // llm_layer(0)'s output
    const Mat& last_in = hid[(L - 1) % 2];  // the last layer's input
    for (auto* v : {&save_h1_now, &save_h1_both, &save_u_cmd, &level1_res, &level1_plain, &finite_h1, &finite_z}) {
      v->clear();
      v->resize(max_text + 1);
    }
    for (int n = 1; n <= max_text; ++n) {
      const uint32_t T = uint32_t(vis + n);
      const uint64_t bytes = uint64_t(T) * c.llm.width * 4;
      save_h1_now[n] = record_op([&](vk::Cmd& cmd) { cmd.copy(h1.buf, h1_now.buf, bytes); });
      save_h1_both[n] = record_op([&](vk::Cmd& cmd) {
        cmd.copy(h1.buf, h1_now.buf, bytes);
        cmd.copy(h1.buf, h1_tau.buf, bytes);
      });
      save_u_cmd[n] = record_op([&](vk::Cmd& cmd) { cmd.copy(last_in.buf, u_cache.buf, bytes); });
      level1_plain[n] = record_op([&](vk::Cmd& cmd) { cmd.copy(u_cache.buf, last_in.buf, bytes); });
      finite_h1[n] = record_op([&](vk::Cmd& cmd) { vk::count_nonfinite(cmd, h1.row_slice(0, T), finite_out); });
      finite_z[n] = record_op([&](vk::Cmd& cmd) { vk::count_nonfinite(cmd, z.row_slice(0, T), finite_out); });
      level1_res[n] = record_op([&](vk::Cmd& cmd) {  // h1 + (u - h1_tau), the CPU's order
        vk::axpy(cmd, u_cache.row_slice(0, T), h1_tau.row_slice(0, T), -1.f, l1_tmp.row_slice(0, T));
        vk::add(cmd, h1_now.row_slice(0, T), l1_tmp.row_slice(0, T), last_in.row_slice(0, T));
      });
    }
    save_delta_cmd.clear();
    apply_delta_cmd.clear();
    apply_first_delta_cmd.clear();
    for (int m = 0; m < c.head.steps; ++m) {
      save_delta_cmd.push_back(record_op([&](vk::Cmd& cmd) { vk::axpy(cmd, xs[m + 1], xs[m], -1.f, delta[m]); }));
      apply_delta_cmd.push_back(record_op([&](vk::Cmd& cmd) { vk::add(cmd, xs[m], delta[m], xs[m + 1]); }));
      apply_first_delta_cmd.push_back(record_op([&](vk::Cmd& cmd) { vk::add(cmd, xs[m], delta[0], xs[m + 1]); }));
    }
    finite_chunk = record_op([&](vk::Cmd& cmd) { vk::count_nonfinite(cmd, xs[c.head.steps], finite_out); });
  }

  const vk::Cmd& by_tokens(const std::vector<std::unique_ptr<vk::Cmd>>& v, int tokens) const {
    const int n_text = tokens - c.vision_tokens();
    if (n_text < 1 || n_text >= int(v.size()) || !v[n_text])
      throw Error("vulkan: no ladder command buffer for " + std::to_string(tokens) + " tokens");
    return *v[n_text];
  }
  void save_h1(int tokens, bool anchor) override { ctx.run(by_tokens(anchor ? save_h1_both : save_h1_now, tokens)); }
  void save_u(int tokens) override { ctx.run(by_tokens(save_u_cmd, tokens)); }
  void level1_input(int tokens, bool residual) override {
    ctx.run(by_tokens(residual ? level1_res : level1_plain, tokens));
  }
  void save_delta(int m) override { ctx.run(*save_delta_cmd.at(m)); }
  // x^M is the scratch: shift_deltas runs before a step, after the last chunk was read out.
  void prepare_shift(int rows) override {
    const uint32_t K = uint32_t(c.head.horizon), keep = rows < int(K) ? K - uint32_t(rows) : 0;
    const Mat& tmp = xs[c.head.steps];
    shift_cmd = record_op([&](vk::Cmd& cmd) {
      for (const Mat& d : delta) {
        if (keep > 0) vk::copy(cmd, d.row_slice(K - keep, keep), tmp.row_slice(0, keep));
        vk::copy(cmd, d.row_slice(K - 1, 1), tmp.row_slice(keep, K - keep));
        vk::copy(cmd, tmp, d);
      }
    });
  }
  void shift_deltas() override {
    if (!shift_cmd) throw Error("vulkan: shift_deltas before prepare_shift");
    ctx.run(*shift_cmd);
  }
  void apply_delta(int m) override { ctx.run(*apply_delta_cmd.at(m)); }
  void apply_first_delta(int m) override { ctx.run(*apply_first_delta_cmd.at(m)); }
  bool output_finite(const SegmentId& s, int tokens) override {
    if (s.kind == SegmentKind::LlmLayer && s.index == 0) ctx.run(by_tokens(finite_h1, tokens));
    else if (s.kind == SegmentKind::LlmLayer && s.index == c.llm.layers - 1) ctx.run(by_tokens(finite_z, tokens));
    else if (s.kind == SegmentKind::HeadStep && s.index == c.head.steps - 1) ctx.run(*finite_chunk);
    else throw Error("vulkan: no finiteness check for this segment");
    return static_cast<const float*>(ctx.host_ptr(finite_out))[0] == 0.f;
  }

  double measure(int tokens) override {
    const int n_text = tokens - c.vision_tokens();
    if (n_text < 1 || n_text > c.llm.max_text_tokens || !cka_measure[n_text])
      throw Error("vulkan: no CKA command buffer for " + std::to_string(tokens) + " tokens");
    ctx.run(*cka_measure[n_text]);
    return static_cast<const float*>(ctx.host_ptr(cka_out))[0];
  }
  void promote() override { ctx.run(*cka_promote); }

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

  const vk::Cmd& cmd_for(const SegmentId& s, int tokens, bool with_kv) const {
    const auto& plan = model.plan();
    size_t i = 0;
    // The plan is vision, llm 0..L-1, prepare, steps 0..M-1: its index follows from the id.
    switch (s.kind) {
      case SegmentKind::Vision: i = 0; break;
      case SegmentKind::LlmLayer: i = 1 + s.index; break;
      case SegmentKind::HeadPrepare: i = 1 + c.llm.layers; break;
      case SegmentKind::HeadStep: i = 2 + c.llm.layers + s.index; break;
    }
    if (i >= plan.size() || cmds[i].empty()) throw Error("vulkan: no command buffer for a segment");
    const int n_text = tokens - c.vision_tokens();
    if (n_text < 1 || n_text > c.llm.max_text_tokens)
      throw Error("vulkan: " + std::to_string(tokens) + " tokens is outside the recorded range");
    size_t slot = 0;
    if (depends_on_tokens(s))
      slot = size_t(n_text) + (s.kind == SegmentKind::HeadPrepare && flow() && !with_kv ? c.llm.max_text_tokens : 0);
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
  m.record_all();
  m.record_cka();
  m.record_ladder();
}

VulkanGraph::~VulkanGraph() {
  if (!impl_) return;
  impl_->ctx.wait();
  impl_->cmds.clear();
  impl_->cka_measure.clear();
  impl_->cka_promote.reset();
  for (auto* v : {&impl_->save_h1_now, &impl_->save_h1_both, &impl_->save_u_cmd, &impl_->level1_res,
                  &impl_->level1_plain, &impl_->save_delta_cmd, &impl_->apply_delta_cmd, &impl_->apply_first_delta_cmd, &impl_->finite_h1,
                  &impl_->finite_z})
    v->clear();
  impl_->finite_chunk.reset();
  // The pools' destructors free the cached descriptor sets that name their buffers.
}

std::string VulkanGraph::name() const { return "vulkan (" + impl_->ctx.device().name + ")"; }

bool VulkanGraph::runs(const SegmentId& s) const { return impl_->on_device[group_of(s.kind)]; }

DeviceCka* VulkanGraph::cka() { return impl_->cka_promote ? impl_.get() : nullptr; }
DeviceLadder* VulkanGraph::ladder() { return impl_->save_delta_cmd.empty() ? nullptr : impl_.get(); }

void VulkanGraph::run(const SegmentId& s, int tokens, bool with_kv) {
  Impl& m = *impl_;
  const vk::Cmd& cmd = m.cmd_for(s, tokens, with_kv);
  if (s.kind == SegmentKind::Vision) {
    auto images = m.model.images();
    auto* base = static_cast<char*>(m.iopool->mapped());
    for (size_t cam = 0; cam < m.images.size(); ++cam)
      std::memcpy(base + m.images[cam].offset, images[cam].data, m.image_bytes);
  }
  m.ctx.run(cmd);
}

VulkanGraph::Memory VulkanGraph::memory() const {
  return {impl_->wpool->size(), impl_->apool->size(), impl_->iopool->size()};
}
size_t VulkanGraph::command_buffers() const { return impl_->n_cmds; }
const std::string& VulkanGraph::fallback_log() const { return impl_->log; }

}  // namespace evla

#endif  // EVLA_HAVE_VULKAN
