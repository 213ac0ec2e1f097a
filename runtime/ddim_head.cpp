// Action head `ddim_dit` (CogACT-like): a condition token (timestep + pooled z + state) prepended
// to the action tokens, plain pre-LN DiT blocks, epsilon prediction, DDIM (eta 0) updates with
// optional classifier-free guidance (docs/MODEL.md, "Action head ddim_dit").
#include <cmath>
#include <cstring>

#include "kernels/kernels.h"
#include "runtime/vla_model.h"

namespace evla {

void VlaModel::run_ddim_prepare() {
  const auto& h = w_.head;
  const int64_t T = tokens(), Dl = cfg_.llm.width;
  if (cfg_.head.pool == HeadPool::Last) {
    std::memcpy(pooled_.data, io_.z.row(T - 1), Dl * sizeof(float));
  } else {
    std::memset(pooled_.data, 0, Dl * sizeof(float));
    for (int64_t r = 0; r < T; ++r) cpu::add(pooled_.data, io_.z.row(r), pooled_.data, Dl);
    const float inv = 1.f / static_cast<float>(T);
    for (int64_t j = 0; j < Dl; ++j) pooled_.data[j] *= inv;
  }
  apply_linear(pooled_, h.cond_proj, cbase_);
  Tensor s(io_.state.data, {1, cfg_.head.state_input_dim()});
  apply_linear(s, h.state_fc1, temb_, cpu::Epilogue::Silu);
  apply_linear(temb_, h.state_fc2, cbase_, cpu::Epilogue::None,
              /*accumulate=*/true);
}

// eps for one condition vector (cbase or null_cond); c_ holds the time part of the condition.
void VlaModel::ddim_eps(const float* cond, const Tensor& x, Tensor& eps) {
  const auto& h = w_.head;
  const HeadConfig& c = cfg_.head;
  const int64_t Dh = c.width, K = c.horizon, Nh = 1 + K;
  cpu::add(cond, c_.data, X_.row(0), Dh);
  Tensor act_rows = X_.row_slice(1, K);
  apply_linear(x, h.action_enc, act_rows);
  cpu::add(X_.data, h.pos_embed.data, X_.data, Nh * Dh);
  for (const DitBlockWeights& b : h.blocks) {
    cpu::layernorm(pool_, X_, b.ln1_w, b.ln1_b, c.eps, Xn_);
    dit_self_attention(b, static_cast<int>(Nh), Xn_, hbranch_);
    cpu::add(X_.data, hbranch_.data, X_.data, Nh * Dh);
    cpu::layernorm(pool_, X_, b.ln2_w, b.ln2_b, c.eps, Xn_);
    cpu::gelu_mlp(pool_, Xn_, b.fc1.w, b.fc1.b, b.fc2.w, b.fc2.b, X_, hmlp_.data,
                  /*accumulate=*/true, {b.fc1.panels, nullptr, b.fc2.panels});
  }
  Tensor xa = X_.row_slice(1, K), xna = Xn_.row_slice(1, K);
  cpu::layernorm(pool_, xa, h.ln_out_w, h.ln_out_b, c.eps, xna);
  apply_linear(xna, h.out, eps);
}

void VlaModel::run_ddim_step(int m, const Tensor& x, Tensor& out) {
  const auto& h = w_.head;
  const HeadConfig& c = cfg_.head;
  const int64_t Dh = c.width;
  const int tau = ddim_timesteps_[m];
  cpu::timestep_embedding(static_cast<float>(tau), static_cast<int>(Dh), temb_.data);
  apply_linear(temb_, h.time_fc1, csilu_, cpu::Epilogue::Silu);
  apply_linear(csilu_, h.time_fc2, c_);
  ddim_eps(cbase_.data, x, eps_c_);
  if (c.cfg_scale != 1.f) {
    ddim_eps(h.null_cond, x, eps_n_);
    const int64_t n = eps_c_.numel();
    for (int64_t i = 0; i < n; ++i)
      eps_c_.data[i] = eps_n_.data[i] + c.cfg_scale * (eps_c_.data[i] - eps_n_.data[i]);
  }
  const float a = alpha_bar_[tau];
  const float a_prev = m + 1 < c.steps ? alpha_bar_[ddim_timesteps_[m + 1]] : 1.f;
  std::memcpy(out.data, x.data, x.numel() * sizeof(float));
  cpu::ddim_step(out.data, eps_c_.data, a, a_prev, c.clip_sample, out.numel());
}

}  // namespace evla
