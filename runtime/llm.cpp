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
  Tensor n = ntmp_.row_slice(0, T), q = q_.row_slice(0, T), k = k_.row_slice(0, T),
         v = v_.row_slice(0, T), a = attn_.row_slice(0, T);
  cpu::rmsnorm(pool_, in, l.attn_norm, c.eps, n);
  apply_linear(n, l.q, q);
  apply_linear(n, l.k, k);
  apply_linear(n, l.v, v);
  cpu::rope(pool_, q, c.heads, c.head_dim, c.rope_theta);
  cpu::rope(pool_, k, c.kv_heads, c.head_dim, c.rope_theta);
  cpu::AttentionShape as;
  as.heads = c.heads;
  as.kv_heads = c.kv_heads;
  as.head_dim = c.head_dim;
  as.causal = true;
  cpu::attention(pool_, q, k, v, a, as);
  // h = x + o(attn): copy the residual, then accumulate the projection into it.
  for (int64_t r = 0; r < T; ++r) std::memcpy(out.row(r), in.row(r), in.cols() * sizeof(float));
  apply_linear(a, l.o, out, cpu::Epilogue::None, /*accumulate=*/true);
  cpu::rmsnorm(pool_, out, l.mlp_norm, c.eps, n);
  cpu::swiglu_mlp(pool_, n, l.gate, l.up, l.down, out, llm_mlp_scratch_, /*accumulate=*/true,
                  {l.gate_panels, l.up_panels, l.down_panels});
  if (i == c.layers - 1) cpu::rmsnorm(pool_, out, w_.llm.final_norm, c.eps, out);
}

}  // namespace evla
