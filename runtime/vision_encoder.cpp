// Segment `vision`: the ViT over each camera, the projector, and the instruction embeddings, which
// together form the LLM input [T, Dl] (docs/MODEL.md, "Vision encoder").
#include <cstring>

#include "kernels/kernels.h"
#include "runtime/vla_model.h"

namespace evla {

void VlaModel::run_vision(Tensor& out) {
  const auto& vw = w_.vision;
  const ModelConfig& c = cfg_;
  const int Np = c.patches_per_camera(), Dv = c.vision.width;
  cpu::AttentionShape as;
  as.heads = as.kv_heads = c.vision.heads;
  as.head_dim = Dv / c.vision.heads;
  as.causal = false;
  Tensor q = vqkv_.col_slice(0, Dv), k = vqkv_.col_slice(Dv, Dv), v = vqkv_.col_slice(2 * Dv, Dv);
  // First-camera reuse: camera 0's rows come from the cache (they are what its ViT gave then).
  if (prefix_now_ > 0) copy_prefix_rows(prefix_.vision, out, prefix_now_);
  for (int cam = prefix_now_ > 0 ? 1 : 0; cam < c.image.cameras; ++cam) {
    cpu::patch_embed(pool_, images_[cam].data, c.image.height, c.image.width, c.vision.patch,
                     vw.patch_embed.w, vw.patch_embed.b, vw.pos_embed, vx_, patches_.data,
                     vw.patch_embed.panels);
    for (const auto& b : vw.blocks) {
      cpu::layernorm(pool_, vx_, b.ln1_w, b.ln1_b, c.vision.eps, vtmp_);
      apply_linear(vtmp_, b.qkv, vqkv_);
      cpu::attention(pool_, q, k, v, vattn_, as);
      apply_linear(vattn_, b.out, vx_, cpu::Epilogue::None, /*accumulate=*/true);
      cpu::layernorm(pool_, vx_, b.ln2_w, b.ln2_b, c.vision.eps, vtmp_);
      cpu::gelu_mlp(pool_, vtmp_, b.fc1.w, b.fc1.b, b.fc2.w, b.fc2.b, vx_, vmlp_.data,
                    /*accumulate=*/true, {b.fc1.panels, nullptr, b.fc2.panels});
    }
    cpu::layernorm(pool_, vx_, vw.ln_post_w, vw.ln_post_b, c.vision.eps, vtmp_);
    Tensor rows = out.row_slice(int64_t(cam) * Np, Np);
    apply_linear(vtmp_, vw.proj, rows);
    if (cam == 0 && prefix_.enabled) copy_prefix_rows(rows, prefix_.vision, Np);
  }
  write_text_rows(out);
}

void VlaModel::write_text_rows(Tensor& out) {
  const int64_t Dl = cfg_.llm.width;
  for (int t = 0; t < n_text_; ++t)
    std::memcpy(out.row(vis_tokens_ + t), w_.llm.embed.row(text_ids_[t]), Dl * sizeof(float));
}

}  // namespace evla
