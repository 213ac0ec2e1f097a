// Action head `flow_dit` (GR00T N1.5-like): DiT blocks with adaLN timestep conditioning, even
// blocks self-attention over [state ; actions], odd blocks cross-attention to z; Euler steps of a
// flow-matching velocity (docs/MODEL.md, "Action head flow_dit").
#include <cstring>

#include "kernels/kernels.h"
#include "runtime/vla_model.h"

namespace evla {

void VlaModel::dit_self_attention(const DitBlockWeights& b, int rows, Tensor& xn, Tensor& branch) {
  const HeadConfig& c = cfg_.head;
  Tensor q = hq_.row_slice(0, rows), k = hk_.row_slice(0, rows), v = hv_.row_slice(0, rows),
         a = hattn_.row_slice(0, rows);
  apply_linear(xn, b.q, q);
  apply_linear(xn, b.k, k);
  apply_linear(xn, b.v, v);
  cpu::AttentionShape as;
  as.heads = as.kv_heads = c.heads;
  as.head_dim = c.width / c.heads;
  cpu::attention(pool_, q, k, v, a, as);
  apply_linear(a, b.o, branch);
}

void VlaModel::run_flow_prepare() {
  const auto& h = w_.head;
  const int64_t T = tokens();
  Tensor s(io_.state.data, {1, cfg_.head.state_input_dim()});
  apply_linear(s, h.state_fc1, temb_, cpu::Epilogue::Silu);
  apply_linear(temb_, h.state_fc2, s_tok_);
  if (!prepare_ran_kv_) return;  // decided in run_segment: z is unchanged since the last prepare
  Tensor z = io_.z.row_slice(0, T);
  for (size_t b = 0; b < h.blocks.size(); ++b) {
    if (!h.blocks[b].cross) continue;
    Tensor kb = cross_k_[b].row_slice(0, T), vb = cross_v_[b].row_slice(0, T);
    apply_linear(z, h.blocks[b].k, kb);
    apply_linear(z, h.blocks[b].v, vb);
  }
}

void VlaModel::precompute_flow_modulation() {
  const auto& h = w_.head;
  const HeadConfig& c = cfg_.head;
  const int64_t Dh = c.width, L = c.layers;
  for (int m = 0; m < c.steps; ++m) {
    // Timestep conditioning c and silu(c), shared by every block's adaLN.
    cpu::timestep_embedding(flow_tau(m, c.steps), static_cast<int>(Dh), temb_.data);
    apply_linear(temb_, h.time_fc1, csilu_, cpu::Epilogue::Silu);
    apply_linear(csilu_, h.time_fc2, c_);
    std::memcpy(csilu_.data, c_.data, Dh * sizeof(float));
    cpu::silu(csilu_.data, Dh);
    float* row = flow_mod_.row(m);
    for (int64_t bi = 0; bi < L; ++bi) {
      Tensor mod(row + bi * 6 * Dh, {1, 6 * Dh});
      apply_linear(csilu_, h.blocks[bi].ada, mod);
    }
    Tensor final_mod(row + L * 6 * Dh, {1, 2 * Dh});
    apply_linear(csilu_, h.final_ada, final_mod);
    std::memcpy(row + flow_modulation_temb_col(c), temb_.data, Dh * sizeof(float));  // action encoder's
  }
}

void VlaModel::run_flow_step(int m, const Tensor& x, Tensor& out) {
  const auto& h = w_.head;
  const HeadConfig& c = cfg_.head;
  const int64_t Dh = c.width, K = c.horizon, Nh = 1 + K, T = tokens();
  const float* mod_row = flow_mod_.row(m);  // this step's adaLN modulations and temb (computed at load)
  const float* temb = mod_row + flow_modulation_temb_col(c);

  // Action tokens: w3(silu(w2([w1(x) ; temb]))), written into rows 1..K of X.
  Tensor left = ain_.col_slice(0, Dh);
  apply_linear(x, h.act_w1, left);
  for (int64_t r = 0; r < K; ++r) std::memcpy(ain_.row(r) + Dh, temb, Dh * sizeof(float));
  apply_linear(ain_, h.act_w2, atmp_, cpu::Epilogue::Silu);
  Tensor act_rows = X_.row_slice(1, K);
  apply_linear(atmp_, h.act_w3, act_rows);
  std::memcpy(X_.row(0), s_tok_.data, Dh * sizeof(float));
  cpu::add(X_.data, h.pos_embed.data, X_.data, Nh * Dh);

  cpu::AttentionShape as;
  as.heads = as.kv_heads = c.heads;
  as.head_dim = static_cast<int>(Dh / c.heads);
  for (size_t bi = 0; bi < h.blocks.size(); ++bi) {
    const DitBlockWeights& b = h.blocks[bi];
    const float *sh1 = mod_row + bi * 6 * Dh, *sc1 = sh1 + Dh, *g1 = sc1 + Dh, *sh2 = g1 + Dh, *sc2 = sh2 + Dh,
                *g2 = sc2 + Dh;
    cpu::adaln_modulate(pool_, X_, sh1, sc1, c.eps, Xn_);
    if (b.cross) {
      apply_linear(Xn_, b.q, hq_);
      Tensor kb = cross_k_[bi].row_slice(0, T), vb = cross_v_[bi].row_slice(0, T);
      cpu::attention(pool_, hq_, kb, vb, hattn_, as);
      apply_linear(hattn_, b.o, hbranch_);
    } else {
      dit_self_attention(b, static_cast<int>(Nh), Xn_, hbranch_);
    }
    cpu::gated_residual(X_, hbranch_, g1);
    cpu::adaln_modulate(pool_, X_, sh2, sc2, c.eps, Xn_);
    cpu::gelu_mlp(pool_, Xn_, b.fc1.w, b.fc1.b, b.fc2.w, b.fc2.b, hbranch_, hmlp_.data, false,
                  {b.fc1.panels, nullptr, b.fc2.panels});
    cpu::gated_residual(X_, hbranch_, g2);
  }

  // Final adaLN and the action decoder on the K action tokens.
  const float* final_mod = mod_row + c.layers * 6 * Dh;
  Tensor xa = X_.row_slice(1, K), xna = Xn_.row_slice(1, K);
  cpu::adaln_modulate(pool_, xa, final_mod, final_mod + Dh, c.eps, xna);
  apply_linear(xna, h.dec_fc1, atmp_, cpu::Epilogue::Silu);
  apply_linear(atmp_, h.dec_fc2, vel_);
  std::memcpy(out.data, x.data, x.numel() * sizeof(float));
  cpu::euler_step(out.data, vel_.data, 1.f / static_cast<float>(c.steps), out.numel());
}

}  // namespace evla
