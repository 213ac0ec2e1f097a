// The model's weights as F32 views into the loaded safetensors file, with every shape checked
// against the config when the model loads (names and shapes: docs/MODEL.md).
#pragma once
#include <functional>
#include <string>
#include <vector>

#include "runtime/config.h"
#include "runtime/safetensors.h"
#include "core/tensor.h"

namespace evla {

struct Linear {
  Tensor w;                 // [out, in]
  const float* b = nullptr;  // [out] or nullptr
  const float* panels = nullptr;  // w packed for few-row calls (runtime/packed_weights.h) or nullptr
  int64_t out() const { return w.rows(); }
  int64_t in() const { return w.cols(); }
};

struct VitBlockWeights {
  const float *ln1_w, *ln1_b, *ln2_w, *ln2_b;
  Linear qkv, out, fc1, fc2;
};
struct VisionWeights {
  Linear patch_embed;
  Tensor pos_embed;  // [Np, Dv]
  std::vector<VitBlockWeights> blocks;
  const float *ln_post_w, *ln_post_b;
  Linear proj;
};
struct LlmLayerWeights {
  const float *attn_norm, *mlp_norm;
  Linear q, k, v, o;
  Tensor gate, up, down;
  const float *gate_panels = nullptr, *up_panels = nullptr, *down_panels = nullptr;  // see Linear
};
struct LlmWeights {
  Tensor embed;  // [vocab, Dl]
  std::vector<LlmLayerWeights> layers;
  const float* final_norm;
};
struct DitBlockWeights {
  // flow_dit: adaLN modulation and either self- or cross-attention; ddim_dit: ln1/ln2 + self.
  Linear ada;                            // flow only, [6Dh, Dh]
  const float *ln1_w = nullptr, *ln1_b = nullptr, *ln2_w = nullptr, *ln2_b = nullptr;  // ddim
  bool cross = false;
  Linear q, k, v, o;                     // attn.* or cross_attn.* (k, v: [Dh, Dl] when cross)
  Linear fc1, fc2;
};
struct HeadWeights {
  Linear state_fc1, state_fc2;
  Linear time_fc1, time_fc2;
  Tensor pos_embed;  // [1+K, Dh]
  std::vector<DitBlockWeights> blocks;
  // flow_dit
  Linear act_w1, act_w2, act_w3, final_ada, dec_fc1, dec_fc2;
  // ddim_dit
  Linear cond_proj, action_enc, out;
  const float *ln_out_w = nullptr, *ln_out_b = nullptr;
  const float* null_cond = nullptr;
};

struct ModelWeights {
  VisionWeights vision;
  LlmWeights llm;
  HeadWeights head;
  int vocab_size = 0;
};

// Returns the F32 view of a tensor of the given shape (or throws naming it).
using TensorGetter = std::function<Tensor(const std::string& name, const std::vector<int64_t>& shape)>;
ModelWeights bind_weights_with(const TensorGetter& get, const ModelConfig& c, int vocab_size,
                               bool has_null_cond);
// Random weights for a config (benchmarks, tests), scaled like a trained network; deterministic
// in the seed. Names and shapes are exactly those bind_weights expects.
std::vector<NamedTensor> random_weights(const ModelConfig& c, int vocab_size, uint64_t seed);

// Binds every tensor, checking its shape against the config; the error names the file, the tensor
// and both shapes. Tensors in the file that the model does not use are an error too (a config
// that disagrees with its weights is caught either way).
ModelWeights bind_weights(const SafeTensors& st, const ModelConfig& c);
// Total parameter count per module: {"vision", "llm", "head"}.
struct ParamCounts { int64_t vision = 0, llm = 0, head = 0; };
ParamCounts count_params(const SafeTensors& st);

}  // namespace evla
