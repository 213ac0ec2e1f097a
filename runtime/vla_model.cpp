#include "runtime/vla_model.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>

#include "core/error.h"
#include "runtime/cpu_ops.h"

namespace evla {

const char* segment_kind_name(SegmentKind k) {
  switch (k) {
    case SegmentKind::Vision: return "vision";
    case SegmentKind::LlmLayer: return "llm_layer";
    case SegmentKind::HeadKv: return "head_kv";
    case SegmentKind::HeadPrepare: return "head_prepare";
    case SegmentKind::HeadStep: return "head_step";
  }
  return "?";
}

VlaModel::VlaModel(ModelConfig config, SafeTensors weights, ThreadPool& pool)
    : cfg_(std::move(config)), st_(std::move(weights)), pool_(pool) {
  w_ = bind_weights(st_, cfg_);
  packed_.pack(w_, cfg_, &st_);
  vis_tokens_ = cfg_.vision_tokens();
  plan_.push_back({SegmentKind::Vision, 0});
  for (int i = 0; i < cfg_.llm.layers; ++i) plan_.push_back({SegmentKind::LlmLayer, i});
  if (cfg_.head.type == HeadType::FlowDit) plan_.push_back({SegmentKind::HeadKv, 0});
  plan_.push_back({SegmentKind::HeadPrepare, 0});
  for (int m = 0; m < cfg_.head.steps; ++m) plan_.push_back({SegmentKind::HeadStep, m});
  stats_.resize(plan_.size());
  for (size_t i = 0; i < plan_.size(); ++i) stats_[i].id = plan_[i];
  images_.reserve(cfg_.image.cameras);
  text_ids_.reserve(cfg_.llm.max_text_tokens);
  n_text_ = 1;
  text_ids_.assign(1, 0);

  if (cfg_.head.type == HeadType::DdimDit) {
    const int N = cfg_.head.train_timesteps, M = cfg_.head.steps;
    alpha_bar_.resize(N);
    double ab = 1.0;
    for (int i = 0; i < N; ++i) {
      double beta = cfg_.head.beta_start +
                    (cfg_.head.beta_end - cfg_.head.beta_start) * (N > 1 ? double(i) / (N - 1) : 0.0);
      ab *= 1.0 - beta;
      alpha_bar_[i] = static_cast<float>(ab);
    }
    for (int m = 0; m < M; ++m) ddim_timesteps_.push_back((M - 1 - m) * (N / M));
  }
  alloc_buffers();
  if (cfg_.head.type == HeadType::FlowDit) precompute_flow_modulation();
}

void VlaModel::alloc_buffers() {
  const ModelConfig& c = cfg_;
  std::vector<bool> cross;
  for (const auto& b : w_.head.blocks) cross.push_back(b.cross);
  const bool flow = c.head.type == HeadType::FlowDit;
  // Two passes over one list: the first sizes the arena exactly, the second allocates from it.
  auto plan = [&](ArenaPlanner& p) {
    plan_io(c, p, io_);
    plan_activations(c, cross, p, act_);
    if (flow) flow_mod_ = p.mat(c.head.steps, flow_modulation_cols(c.head), "head adaLN modulation per step");
  };
  ArenaPlanner measure;
  plan(measure);
  arena_.reserve(measure.bytes() + Arena::kAlign);
  ArenaPlanner alloc(&arena_);
  plan(alloc);
  vision_state_.assign(c.head.state_since_vision ? c.head.state_dim : 0, 0.f);
}

size_t VlaModel::plan_index(const SegmentId& s) const {
  for (size_t i = 0; i < plan_.size(); ++i)
    if (plan_[i].kind == s.kind && plan_[i].index == s.index) return i;
  throw Error(std::string("model: segment ") + segment_kind_name(s.kind) + "(" + std::to_string(s.index) +
              ") is not in the plan");
}

void VlaModel::set_images(std::span<const ImageView> images) {
  images_.assign(images.begin(), images.end());
}

void VlaModel::set_text(std::span<const int> ids) {
  if (ids.empty() || static_cast<int>(ids.size()) > cfg_.llm.max_text_tokens)
    throw Error("text: " + std::to_string(ids.size()) + " tokens, the model accepts 1.." +
                std::to_string(cfg_.llm.max_text_tokens));
  for (int id : ids)
    if (id < 0 || id >= w_.vocab_size)
      throw Error("text: token id " + std::to_string(id) + " outside the vocabulary of " +
                  std::to_string(w_.vocab_size));
  text_ids_.assign(ids.begin(), ids.end());
  n_text_ = static_cast<int>(ids.size());
}

SegmentIO VlaModel::segment_io(const SegmentId& s) {
  const int64_t T = tokens();
  const int L = cfg_.llm.layers;
  SegmentIO io;
  switch (s.kind) {
    case SegmentKind::Vision:
      io.output = io_.hid[0].row_slice(0, T);
      break;
    case SegmentKind::LlmLayer:
      // Layer i reads io_.hid[i % 2] and writes io_.hid[(i + 1) % 2]; the last layer writes z.
      io.input = io_.hid[s.index % 2].row_slice(0, T);
      io.output = s.index == L - 1 ? io_.z.row_slice(0, T) : io_.hid[(s.index + 1) % 2].row_slice(0, T);
      break;
    case SegmentKind::HeadKv:
      io.input = io_.z.row_slice(0, T);
      break;
    case SegmentKind::HeadPrepare:
      io.input = io_.z.row_slice(0, T);
      io.output = cfg_.head.type == HeadType::FlowDit ? act_.s_tok : act_.cbase;
      break;
    case SegmentKind::HeadStep:
      io.input = io_.xs[s.index];
      io.output = io_.xs[s.index + 1];
      break;
  }
  return io;
}

void VlaModel::set_io(const ModelIo& io) {
  auto same = [](const Tensor& a, const Tensor& b, const char* what) {
    if (a.ndim != b.ndim || !std::equal(a.shape, a.shape + a.ndim, b.shape)) throw Error(std::string("model: set_io: ") + what + " has the wrong shape");
  };
  same(io.hid[0], io_.hid[0], "hid[0]");
  same(io.hid[1], io_.hid[1], "hid[1]");
  same(io.z, io_.z, "z");
  same(io.state, io_.state, "state");
  if (io.xs.size() != io_.xs.size()) throw Error("model: set_io: xs has the wrong count");
  for (size_t m = 0; m < io.xs.size(); ++m) same(io.xs[m], io_.xs[m], "xs[m]");
  io_ = io;
}

void VlaModel::attach_device(std::unique_ptr<SegmentDevice> device) { device_ = std::move(device); }

void VlaModel::run_segment(const SegmentId& s, SegmentIO& io) {
  if (device_ && device_->runs(s)) {
    if (s.kind == SegmentKind::Vision) write_text_rows(io.output);  // host side; the device writes the vision rows
    device_->run(s, tokens(), prefix_now_);
    return;
  }
  CpuOps ops(pool_, images_, cfg_.image.height, cfg_.image.width);
  const SegmentForward<CpuOps> forward(cfg_, w_, act_, io_, flow_mod_, ddim_schedule(),
                                       prefix_.enabled ? &prefix_.rows : nullptr);
  switch (s.kind) {
    case SegmentKind::Vision:
      forward.vision(ops, io.output, prefix_now_);
      write_text_rows(io.output);
      break;
    case SegmentKind::LlmLayer: forward.llm_layer(ops, s.index, io.input, io.output, tokens(), prefix_now_); break;
    case SegmentKind::HeadKv: forward.head_kv(ops, tokens()); break;
    case SegmentKind::HeadPrepare: forward.head_prepare(ops, tokens()); break;
    case SegmentKind::HeadStep: forward.head_step(ops, s.index, tokens()); break;
  }
}

void VlaModel::write_text_rows(const Tensor& out) {
  const int64_t Dl = cfg_.llm.width;
  for (int t = 0; t < n_text_; ++t)
    std::memcpy(out.row(vis_tokens_ + t), w_.llm.embed.row(text_ids_[t]), Dl * sizeof(float));
}

// flow_dit: every head step's adaLN modulations and the action encoder's temb, on the CPU at load.
void VlaModel::precompute_flow_modulation() {
  const auto& h = w_.head;
  const HeadConfig& c = cfg_.head;
  const int64_t Dh = c.width, L = c.layers;
  CpuOps ops(pool_, images_, cfg_.image.height, cfg_.image.width);
  const SegmentForward<CpuOps> forward(cfg_, w_, act_, io_, flow_mod_, ddim_schedule());
  for (int m = 0; m < c.steps; ++m) {
    // Timestep conditioning c and silu(c), shared by every block's adaLN.
    forward.time_condition(ops, flow_tau(m, c.steps));
    std::memcpy(act_.csilu.data, act_.time_cond.data, Dh * sizeof(float));
    cpu::silu(act_.csilu.data, Dh);
    float* row = flow_mod_.row(m);
    for (int64_t bi = 0; bi < L; ++bi) ops.linear(act_.csilu, h.blocks[bi].ada, Tensor(row + bi * 6 * Dh, {1, 6 * Dh}));
    ops.linear(act_.csilu, h.final_ada, Tensor(row + L * 6 * Dh, {1, 2 * Dh}));
    std::memcpy(row + flow_modulation_temb_col(c), act_.temb.data, Dh * sizeof(float));  // action encoder's
  }
}

void VlaModel::run(ExecutionHooks* hooks) {
  using clock = std::chrono::steady_clock;
  if (static_cast<int>(images_.size()) != cfg_.image.cameras)
    throw Error("model: " + std::to_string(images_.size()) + " images set, config image.cameras is " +
                std::to_string(cfg_.image.cameras));
  prefix_now_ = 0;
  for (size_t i = 0; i < plan_.size(); ++i) {
    const SegmentId& s = plan_[i];
    SegmentIO io = segment_io(s);
    SegmentStats& st = stats_[i];
    if (s.kind == SegmentKind::HeadPrepare && !vision_state_.empty()) write_state_since_vision();
    st.skipped = hooks && hooks->before(s, io);
    if (s.kind == SegmentKind::Vision && !st.skipped && !vision_state_.empty())
      std::copy_n(io_.state.data, vision_state_.size(), vision_state_.data());
    st.flops = 0;
    st.seconds = 0;
    st.start = clock::now();
    if (s.kind == SegmentKind::Vision) {
      // A hook's reuse_prefix_next() (before vision) applies to this step's vision and LLM.
      prefix_now_ = prefix_next_ && !st.skipped ? prefix_rows() : 0;
      prefix_next_ = false;
    }
    if (!st.skipped) {
      run_segment(s, io);
      st.seconds = std::chrono::duration<double>(clock::now() - st.start).count();
      st.flops = segment_flops(s, prefix_now_);
      if (prefix_.enabled && prefix_now_ == 0 && s.kind == SegmentKind::LlmLayer && s.index == cfg_.llm.layers - 1)
        prefix_.valid = true;  // every layer's camera-0 rows were cached in this run
    }
    if (hooks) hooks->after(s, io, st.skipped);
  }
  prefix_now_ = 0;
}

void VlaModel::write_state_since_vision() {
  const size_t S = vision_state_.size();
  float* s = io_.state.data;
  for (size_t i = 0; i < S; ++i) s[S + i] = s[i] - vision_state_[i];
}

// ---- FLOPs (docs/MODEL.md, "FLOPs") ----
double VlaModel::segment_flops(const SegmentId& s, int reused_rows) const {
  const ModelConfig& c = cfg_;
  const double Dv = c.vision.width, Dl = c.llm.width, Dh = c.head.width, P = c.vision.patch;
  const double T = tokens(), K = c.head.horizon, A = c.head.action_dim, Nh = 1 + K;
  auto lin = [](double m, double k, double n) { return 2 * m * k * n; };
  switch (s.kind) {
    case SegmentKind::Vision: {
      const double Np = c.patches_per_camera();
      double f = lin(Np, P * P * 3, Dv);
      f += c.vision.layers * (lin(Np, Dv, 3 * Dv) + 4 * Np * Np * Dv + lin(Np, Dv, Dv) +
                              lin(Np, Dv, c.vision.mlp) + lin(Np, c.vision.mlp, Dv));
      f += lin(Np, Dv, Dl);
      return f * (c.image.cameras - (reused_rows > 0 ? 1 : 0));
    }
    case SegmentKind::LlmLayer: {
      const double hd = c.llm.head_dim, H = c.llm.heads, Hkv = c.llm.kv_heads;
      // Rows [R, T) computed (R > 0: first-camera reuse); row r attends r + 1 keys.
      const double R = reused_rows, rows = T - R;
      const double pairs = T * (T + 1) / 2 - R * (R + 1) / 2;
      return lin(rows, Dl, H * hd) + 2 * lin(rows, Dl, Hkv * hd) + 4 * pairs * hd * H +
             lin(rows, H * hd, Dl) + 3 * lin(rows, Dl, c.llm.mlp);
    }
    case SegmentKind::HeadKv: {
      double f = 0;
      for (const auto& b : w_.head.blocks)
        if (b.cross) f += 2 * lin(T, Dl, Dh);
      return f;
    }
    case SegmentKind::HeadPrepare: {
      const double f = lin(1, c.head.state_input_dim(), Dh) + lin(1, Dh, Dh);
      return c.head.type == HeadType::FlowDit ? f : f + lin(1, Dl, Dh);
    }
    case SegmentKind::HeadStep: {
      if (c.head.type == HeadType::FlowDit) {
        // The time MLP and every adaLN modulation depend on the step only: computed at load
        // (precompute_flow_modulation), not counted here.
        double f = lin(K, A, Dh) + lin(K, 2 * Dh, Dh) + lin(K, Dh, Dh);
        for (const auto& b : w_.head.blocks) {
          f += 2 * lin(Nh, Dh, Dh) + lin(Nh, Dh, c.head.mlp) * 2;
          f += b.cross ? 4 * Nh * T * Dh : 2 * lin(Nh, Dh, Dh) + 4 * Nh * Nh * Dh;
        }
        f += lin(K, Dh, Dh) + lin(K, Dh, A);
        return f;
      }
      const double f = 2 * lin(1, Dh, Dh);  // time mlp
      double g = lin(K, A, Dh);
      for (size_t i = 0; i < w_.head.blocks.size(); ++i)
        g += 4 * lin(Nh, Dh, Dh) + 4 * Nh * Nh * Dh + 2 * lin(Nh, Dh, c.head.mlp);
      g += lin(K, Dh, A);
      return f + (c.head.cfg_scale != 1.f ? 2 * g : g);
    }
  }
  return 0;
}

VlaModel::ModuleFlops VlaModel::module_flops() const {
  ModuleFlops mf;
  for (const auto& s : plan_) {
    double f = segment_flops(s);
    switch (s.kind) {
      case SegmentKind::Vision: mf.vision += f; break;
      case SegmentKind::LlmLayer: mf.llm += f; break;
      case SegmentKind::HeadKv: mf.head_kv += f; break;
      case SegmentKind::HeadPrepare: mf.head_prepare += f; break;
      case SegmentKind::HeadStep: mf.head_steps += f; break;
    }
  }
  return mf;
}

double VlaModel::full_step_flops() const {
  double f = 0;
  for (const auto& s : plan_) f += segment_flops(s);
  return f;
}

std::unique_ptr<VlaModel> load_model(const std::string& dir, ThreadPool& pool) {
  namespace fs = std::filesystem;
  if (!fs::is_directory(dir)) throw Error(dir + ": model directory not found");
  ModelConfig cfg = load_config((fs::path(dir) / "config.json").string());
  SafeTensors st = SafeTensors::open((fs::path(dir) / "model.safetensors").string());
  return std::make_unique<VlaModel>(std::move(cfg), std::move(st), pool);
}

}  // namespace evla
