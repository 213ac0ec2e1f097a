// The model's forward, written once: every segment of the plan (docs/MODEL.md) as a function over
// a backend's ops `Ops` (runtime/cpu_ops.h runs each op at once; runtime/vulkan_ops.h records it
// into the segment's command buffer). The CPU model (runtime/vla_model.cpp) and the Vulkan graph
// (runtime/vulkan_graph.cpp) both execute these functions on their own weights, activations and
// segment buffers, which have one layout (runtime/weights.h, runtime/activations.h).
#pragma once
#include <cstdint>
#include <span>

#include "runtime/activations.h"
#include "runtime/config.h"
#include "runtime/weights.h"

namespace evla {

// flow_dit timestep of head step m (docs/MODEL.md): tau_m = 1000 m / M.
inline float flow_tau(int m, int steps) { return 1000.f * static_cast<float>(m) / static_cast<float>(steps); }
// Layout of a flow modulation row (VlaModel::flow_modulation()): [layers x 6 Dh | final 2 Dh | temb Dh].
inline int64_t flow_modulation_temb_col(const HeadConfig& h) { return int64_t(h.layers) * 6 * h.width + 2 * h.width; }
inline int64_t flow_modulation_cols(const HeadConfig& h) { return flow_modulation_temb_col(h) + h.width; }

// The ddim_dit schedule: alpha_bar per train timestep and the M timesteps of the DDIM steps.
struct DdimSchedule {
  std::span<const float> alpha_bar;
  std::span<const int> timesteps;
};

template <class Ops>
class SegmentForward {
 public:
  using M = typename Ops::Mat;
  using V = typename Ops::Vec;
  using W = ModelW<typename Ops::Types>;

  // `flow_mod`: flow_dit's per-step modulation table ([steps, flow_modulation_cols]); `prefix`:
  // the first-camera cache, or null when first-camera reuse is off.
  SegmentForward(const ModelConfig& c, const W& w, const Activations<M>& a, const ModelIoT<M>& io,
                 const M& flow_mod, DdimSchedule ddim, const PrefixRows<M>* prefix = nullptr)
      : c_(c), w_(w), a_(a), io_(io), flow_mod_(flow_mod), ddim_(ddim), prefix_(prefix) {}

  // Segment `vision`: each camera's ViT and the projector into rows [cam Np, (cam+1) Np) of `out`
  // (the instruction rows after them are written on the host). reused_rows > 0: camera 0's rows
  // come from the prefix cache and its ViT is skipped.
  void vision(Ops& ops, const M& out, int64_t reused_rows) const {
    const auto& vw = w_.vision;
    const int Np = c_.patches_per_camera(), Dv = c_.vision.width;
    const float eps = c_.vision.eps;
    const auto as = self_attention_shape(c_.vision.heads, Dv);
    const M q = a_.vqkv.col_slice(0, Dv), k = a_.vqkv.col_slice(Dv, Dv), v = a_.vqkv.col_slice(2 * Dv, Dv);
    if (reused_rows > 0) ops.copy(prefix_->vision.row_slice(0, reused_rows), out.row_slice(0, reused_rows));
    for (int cam = reused_rows > 0 ? 1 : 0; cam < c_.image.cameras; ++cam) {
      ops.patch_embed(cam, vw.patch_embed, vw.pos_embed, a_.vx, a_.patches, c_.vision.patch);
      for (const auto& b : vw.blocks) {
        ops.layernorm(a_.vx, b.ln1_w, b.ln1_b, eps, a_.vtmp);
        ops.linear(a_.vtmp, b.qkv, a_.vqkv);
        ops.attention(q, k, v, a_.vattn, as);
        ops.linear(a_.vattn, b.out, a_.vx, cpu::Epilogue::None, /*accumulate=*/true);
        ops.layernorm(a_.vx, b.ln2_w, b.ln2_b, eps, a_.vtmp);
        ops.gelu_mlp(a_.vtmp, b.fc1, b.fc2, a_.vx, a_.vmlp, /*accumulate=*/true);
      }
      ops.layernorm(a_.vx, vw.ln_post_w, vw.ln_post_b, eps, a_.vtmp);
      const M rows = out.row_slice(cam * Np, Np);
      ops.linear(a_.vtmp, vw.proj, rows);
      if (cam == 0 && prefix_) ops.copy(rows, prefix_->vision.row_slice(0, Np));
    }
  }

  // Segment `llm_layer(i)`: one Llama/Qwen-style decoder layer (RMSNorm, RoPE, causal GQA,
  // SwiGLU) over the first T rows; the last layer also applies the final RMSNorm (its output is z).
  // reused_rows R > 0: rows [0, R) (camera 0's tokens, a causal prefix) come from the prefix
  // cache; only rows [R, T) are computed, their queries attending the cached keys too.
  void llm_layer(Ops& ops, int i, const M& in, const M& out, int64_t T, int64_t R) const {
    const auto& l = w_.llm.layers[i];
    const LlmConfig& lc = c_.llm;
    const int64_t n_rows = T - R;
    const M x = in.row_slice(R, n_rows), h = out.row_slice(R, n_rows), n = a_.ntmp.row_slice(R, n_rows),
            q = a_.q.row_slice(R, n_rows), k = a_.k.row_slice(R, n_rows), v = a_.v.row_slice(R, n_rows),
            att = a_.attn.row_slice(R, n_rows);
    ops.rmsnorm(x, l.attn_norm, lc.eps, n);
    ops.linear(n, l.q, q);
    ops.linear(n, l.k, k);
    ops.linear(n, l.v, v);
    ops.rope(q, lc.heads, lc.head_dim, lc.rope_theta, static_cast<int>(R));
    ops.rope(k, lc.kv_heads, lc.head_dim, lc.rope_theta, static_cast<int>(R));
    if (R > 0) {
      ops.copy(prefix_->k[i].row_slice(0, R), a_.k.row_slice(0, R));
      ops.copy(prefix_->v[i].row_slice(0, R), a_.v.row_slice(0, R));
    }
    cpu::AttentionShape as;
    as.heads = lc.heads;
    as.kv_heads = lc.kv_heads;
    as.head_dim = lc.head_dim;
    as.causal = true;  // query row r of `q` is token R + r: it attends keys 0..R + r
    ops.attention(q, a_.k.row_slice(0, T), a_.v.row_slice(0, T), att, as);
    // h = x + o(attn): copy the residual, then accumulate the projection into it.
    ops.copy(x, h);
    ops.linear(att, l.o, h, cpu::Epilogue::None, /*accumulate=*/true);
    ops.rmsnorm(h, l.mlp_norm, lc.eps, n);
    ops.swiglu_mlp(n, l.gate, l.up, l.down, h, a_.llm_mlp, /*accumulate=*/true);
    if (i == lc.layers - 1) ops.rmsnorm(h, w_.llm.final_norm, lc.eps, h);
    if (R > 0) {
      ops.copy(prefix_->out[i].row_slice(0, R), out.row_slice(0, R));
    } else if (prefix_) {
      const int64_t P = c_.patches_per_camera();
      ops.copy(a_.k.row_slice(0, P), prefix_->k[i].row_slice(0, P));
      ops.copy(a_.v.row_slice(0, P), prefix_->v[i].row_slice(0, P));
      ops.copy(out.row_slice(0, P), prefix_->out[i].row_slice(0, P));
    }
  }

  // Segment `head_kv` (flow_dit): the cross-attention K/V of every cross block from T tokens of z.
  // Its own segment so that a scheduler reusing z_bar skips it and keeps the K/V.
  void head_kv(Ops& ops, int64_t T) const {
    const auto& h = w_.head;
    const M z = io_.z.row_slice(0, T);
    for (size_t b = 0; b < h.blocks.size(); ++b) {
      if (!h.blocks[b].cross) continue;
      ops.linear(z, h.blocks[b].k, a_.cross_k[b].row_slice(0, T));
      ops.linear(z, h.blocks[b].v, a_.cross_v[b].row_slice(0, T));
    }
  }

  // Segment `head_prepare` over T tokens of z. flow_dit: the state token; ddim_dit: the
  // condition base (pooled z) with the state token added.
  void head_prepare(Ops& ops, int64_t T) const {
    const auto& h = w_.head;
    if (c_.head.type == HeadType::FlowDit) {
      state_token(ops, a_.s_tok, false);
      return;
    }
    if (c_.head.pool == HeadPool::Last)
      ops.copy(io_.z.row_slice(T - 1, 1), a_.pooled);
    else
      ops.mean_rows(io_.z.row_slice(0, T), a_.pooled);
    ops.linear(a_.pooled, h.cond_proj, a_.cbase);
    state_token(ops, a_.cbase, true);
  }

  // Segment `head_step(m)`: x^m -> x^{m+1} (T: the token count the cross-attention reads).
  void head_step(Ops& ops, int m, int64_t T) const {
    if (c_.head.type == HeadType::FlowDit)
      flow_step(ops, m, io_.xs[m], io_.xs[m + 1], T);
    else
      ddim_step(ops, m, io_.xs[m], io_.xs[m + 1]);
  }

  // The head's time condition at timestep tau: time_cond = time_fc2(silu(time_fc1(temb(tau)))),
  // with silu(time_fc1(.)) left in csilu.
  void time_condition(Ops& ops, float tau) const {
    const auto& h = w_.head;
    ops.timestep_embedding(tau, a_.temb);
    ops.linear(a_.temb, h.time_fc1, a_.csilu, cpu::Epilogue::Silu);
    ops.linear(a_.csilu, h.time_fc2, a_.time_cond);
  }

 private:
  static cpu::AttentionShape self_attention_shape(int heads, int width) {
    cpu::AttentionShape as;
    as.heads = as.kv_heads = heads;
    as.head_dim = width / heads;
    return as;
  }

  // out (=|+=) state_fc2(silu(state_fc1(state))).
  void state_token(Ops& ops, const M& out, bool accumulate) const {
    const auto& h = w_.head;
    ops.linear(io_.state, h.state_fc1, a_.temb, cpu::Epilogue::Silu);
    ops.linear(a_.temb, h.state_fc2, out, cpu::Epilogue::None, accumulate);
  }

  // hbranch = o(attention(q(Xn), k(Xn), v(Xn))) over the 1 + K head tokens.
  void dit_self_attention(Ops& ops, const DitBlockW<typename Ops::Types>& b) const {
    ops.linear(a_.Xn, b.q, a_.hq);
    ops.linear(a_.Xn, b.k, a_.hk);
    ops.linear(a_.Xn, b.v, a_.hv);
    ops.attention(a_.hq, a_.hk, a_.hv, a_.hattn, self_attention_shape(c_.head.heads, c_.head.width));
    ops.linear(a_.hattn, b.o, a_.hbranch);
  }

  // flow_dit (GR00T N1.5-like): adaLN DiT blocks, even blocks self-attention over
  // [state ; actions], odd blocks cross-attention to z; an Euler step of the velocity.
  void flow_step(Ops& ops, int m, const M& x, const M& out, int64_t T) const {
    const auto& h = w_.head;
    const HeadConfig& hc = c_.head;
    const int64_t Dh = hc.width, K = hc.horizon;
    // Action tokens: w3(silu(w2([w1(x) ; temb(tau_m)]))) into rows 1..K of X; the state token is row 0.
    ops.linear(x, h.act_w1, a_.ain.col_slice(0, Dh));
    ops.copy(flow_mod_.row_slice(m, 1).col_slice(flow_modulation_temb_col(hc), Dh), a_.ain.col_slice(Dh, Dh));
    ops.linear(a_.ain, h.act_w2, a_.atmp, cpu::Epilogue::Silu);
    ops.linear(a_.atmp, h.act_w3, a_.X.row_slice(1, K));
    ops.copy(a_.s_tok, a_.X.row_slice(0, 1));
    ops.add(a_.X, h.pos_embed, a_.X);
    const auto as = self_attention_shape(hc.heads, static_cast<int>(Dh));
    for (size_t bi = 0; bi < h.blocks.size(); ++bi) {
      const auto& b = h.blocks[bi];
      // This step's adaLN modulation of block bi (computed at load): shift, scale, gate twice.
      const int64_t o = int64_t(bi) * 6 * Dh;
      const V sh1 = ops.vec(flow_mod_, m, o, Dh), sc1 = ops.vec(flow_mod_, m, o + Dh, Dh),
              g1 = ops.vec(flow_mod_, m, o + 2 * Dh, Dh), sh2 = ops.vec(flow_mod_, m, o + 3 * Dh, Dh),
              sc2 = ops.vec(flow_mod_, m, o + 4 * Dh, Dh), g2 = ops.vec(flow_mod_, m, o + 5 * Dh, Dh);
      ops.adaln_modulate(a_.X, sh1, sc1, hc.eps, a_.Xn);
      if (b.cross) {
        ops.linear(a_.Xn, b.q, a_.hq);
        ops.attention(a_.hq, a_.cross_k[bi].row_slice(0, T), a_.cross_v[bi].row_slice(0, T), a_.hattn, as);
        ops.linear(a_.hattn, b.o, a_.hbranch);
      } else {
        dit_self_attention(ops, b);
      }
      ops.gated_residual(a_.X, a_.hbranch, g1);
      ops.adaln_modulate(a_.X, sh2, sc2, hc.eps, a_.Xn);
      ops.gelu_mlp(a_.Xn, b.fc1, b.fc2, a_.hbranch, a_.hmlp, false);
      ops.gated_residual(a_.X, a_.hbranch, g2);
    }
    // Final adaLN and the action decoder on the K action tokens.
    const int64_t fo = int64_t(h.blocks.size()) * 6 * Dh;
    const M xa = a_.X.row_slice(1, K), xna = a_.Xn.row_slice(1, K);
    ops.adaln_modulate(xa, ops.vec(flow_mod_, m, fo, Dh), ops.vec(flow_mod_, m, fo + Dh, Dh), hc.eps, xna);
    ops.linear(xna, h.dec_fc1, a_.atmp, cpu::Epilogue::Silu);
    ops.linear(a_.atmp, h.dec_fc2, a_.vel);
    ops.copy(x, out);
    ops.euler_step(out, a_.vel, 1.f / static_cast<float>(hc.steps));
  }

  // ddim_dit (CogACT-like): eps for one condition vector (cbase or null_cond); time_cond holds
  // the time part of the condition.
  void ddim_eps(Ops& ops, const V& cond, const M& x, const M& eps) const {
    const auto& h = w_.head;
    const HeadConfig& hc = c_.head;
    const int64_t K = hc.horizon;
    ops.add_vectors(cond, ops.vec(a_.time_cond, 0), a_.X.row_slice(0, 1));
    ops.linear(x, h.action_enc, a_.X.row_slice(1, K));
    ops.add(a_.X, h.pos_embed, a_.X);
    for (const auto& b : h.blocks) {
      ops.layernorm(a_.X, b.ln1_w, b.ln1_b, hc.eps, a_.Xn);
      dit_self_attention(ops, b);
      ops.add(a_.X, a_.hbranch, a_.X);
      ops.layernorm(a_.X, b.ln2_w, b.ln2_b, hc.eps, a_.Xn);
      ops.gelu_mlp(a_.Xn, b.fc1, b.fc2, a_.X, a_.hmlp, /*accumulate=*/true);
    }
    const M xa = a_.X.row_slice(1, K), xna = a_.Xn.row_slice(1, K);
    ops.layernorm(xa, h.ln_out_w, h.ln_out_b, hc.eps, xna);
    ops.linear(xna, h.out, eps);
  }

  // A condition token (timestep + pooled z + state) before the action tokens, epsilon prediction,
  // a DDIM (eta 0) update with optional classifier-free guidance.
  void ddim_step(Ops& ops, int m, const M& x, const M& out) const {
    const HeadConfig& hc = c_.head;
    const int tau = ddim_.timesteps[m];
    time_condition(ops, static_cast<float>(tau));
    ddim_eps(ops, ops.vec(a_.cbase, 0), x, a_.eps_c);
    if (hc.cfg_scale != 1.f) {
      ddim_eps(ops, w_.head.null_cond, x, a_.eps_n);
      ops.guidance(a_.eps_c, a_.eps_n, hc.cfg_scale, a_.diff);
    }
    const float a = ddim_.alpha_bar[tau];
    const float a_prev = m + 1 < hc.steps ? ddim_.alpha_bar[ddim_.timesteps[m + 1]] : 1.f;
    ops.copy(x, out);
    ops.ddim_step(out, a_.eps_c, a, a_prev, hc.clip_sample);
  }

  const ModelConfig& c_;
  const W& w_;
  const Activations<M>& a_;
  const ModelIoT<M>& io_;
  const M& flow_mod_;
  DdimSchedule ddim_;
  const PrefixRows<M>* prefix_;
};

}  // namespace evla
