// Segment `llm_layer(i)`: one Llama/Qwen-style decoder layer (RMSNorm, RoPE, causal GQA, SwiGLU);
// the last layer also applies the final RMSNorm, so its output is z (docs/MODEL.md, "LLM").
#include <cstring>

#include "kernels/kernels.h"
#include "runtime/vla_model.h"

namespace evla {

void VlaModel::run_llm_layer(int i, const Tensor& in, Tensor& out) {
  const auto& l = w_.llm.layers[i];
  const LlmConfig& c = cfg_.llm;
  const int64_t T = in.rows();
  // With first-camera reuse the rows [0, R) (camera 0's tokens, a causal prefix) come from the
  // cache: only the rows [R, T) are computed, their queries attending the cached keys too.
  const int64_t R = prefix_now_;
  const int64_t n_rows = T - R;
  Tensor x = in.row_slice(R, n_rows), h = out.row_slice(R, n_rows);
  Tensor n = ntmp_.row_slice(R, n_rows), q = q_.row_slice(R, n_rows), k = k_.row_slice(R, n_rows),
         v = v_.row_slice(R, n_rows), a = attn_.row_slice(R, n_rows);
  cpu::rmsnorm(pool_, x, l.attn_norm, c.eps, n);
  apply_linear(n, l.q, q);
  apply_linear(n, l.k, k);
  apply_linear(n, l.v, v);
  cpu::rope(pool_, q, c.heads, c.head_dim, c.rope_theta, static_cast<int>(R));
  cpu::rope(pool_, k, c.kv_heads, c.head_dim, c.rope_theta, static_cast<int>(R));
  if (R > 0) {
    copy_prefix_rows(prefix_.k[i], k_, R);
    copy_prefix_rows(prefix_.v[i], v_, R);
  }
  cpu::AttentionShape as;
  as.heads = c.heads;
  as.kv_heads = c.kv_heads;
  as.head_dim = c.head_dim;
  as.causal = true;  // query row r of `q` is token R + r: it attends keys 0..R + r
  cpu::attention(pool_, q, k_.row_slice(0, T), v_.row_slice(0, T), a, as);
  // h = x + o(attn): copy the residual, then accumulate the projection into it.
  for (int64_t r = 0; r < n_rows; ++r) std::memcpy(h.row(r), x.row(r), x.cols() * sizeof(float));
  apply_linear(a, l.o, h, cpu::Epilogue::None, /*accumulate=*/true);
  cpu::rmsnorm(pool_, h, l.mlp_norm, c.eps, n);
  cpu::swiglu_mlp(pool_, n, l.gate, l.up, l.down, h, llm_mlp_scratch_, /*accumulate=*/true,
                  {l.gate_panels, l.up_panels, l.down_panels});
  if (i == c.layers - 1) cpu::rmsnorm(pool_, h, w_.llm.final_norm, c.eps, h);
  if (R > 0) {
    copy_prefix_rows(prefix_.out[i], out, R);
  } else if (prefix_.enabled) {
    const int64_t P = prefix_rows();
    copy_prefix_rows(k_, prefix_.k[i], P);
    copy_prefix_rows(v_, prefix_.v[i], P);
    copy_prefix_rows(out, prefix_.out[i], P);
  }
}

}  // namespace evla
