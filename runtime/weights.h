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

// The weight structs are templates over a backend's storage types `B` (B::Vec a vector, B::Mat a
// matrix, B::Lin a linear layer), so the CPU views below and the Vulkan graph's device copies
// (runtime/device_weights.h) have one layout that the one forward (runtime/segment_forward.h) reads.
template <class B>
struct VitBlockW {
  typename B::Vec ln1_w{}, ln1_b{}, ln2_w{}, ln2_b{};
  typename B::Lin qkv, out, fc1, fc2;
};
template <class B>
struct VisionW {
  typename B::Lin patch_embed;
  typename B::Mat pos_embed;  // [Np, Dv]
  std::vector<VitBlockW<B>> blocks;
  typename B::Vec ln_post_w{}, ln_post_b{};
  typename B::Lin proj;
};
template <class B>
struct LlmLayerW {
  typename B::Vec attn_norm{}, mlp_norm{};
  typename B::Lin q, k, v, o;
  typename B::Lin gate, up, down;  // no bias
};
template <class B>
struct LlmW {
  Tensor embed;  // [vocab, Dl], host only: the instruction rows are written on the host
  std::vector<LlmLayerW<B>> layers;
  typename B::Vec final_norm{};
};
template <class B>
struct DitBlockW {
  // flow_dit: adaLN modulation and either self- or cross-attention; ddim_dit: ln1/ln2 + self.
  typename B::Lin ada;  // flow only, [6Dh, Dh]; host only (the modulations are computed at load)
  typename B::Vec ln1_w{}, ln1_b{}, ln2_w{}, ln2_b{};  // ddim
  bool cross = false;
  typename B::Lin q, k, v, o;  // attn.* or cross_attn.* (k, v: [Dh, Dl] when cross)
  typename B::Lin fc1, fc2;
};
template <class B>
struct HeadW {
  typename B::Lin state_fc1, state_fc2;
  typename B::Lin time_fc1, time_fc2;
  typename B::Mat pos_embed;  // [1+K, Dh]
  std::vector<DitBlockW<B>> blocks;
  // flow_dit (final_ada: host only, like the blocks' ada)
  typename B::Lin act_w1, act_w2, act_w3, final_ada, dec_fc1, dec_fc2;
  // ddim_dit
  typename B::Lin cond_proj, action_enc, out;
  typename B::Vec ln_out_w{}, ln_out_b{};
  typename B::Vec null_cond{};
};
template <class B>
struct ModelW {
  VisionW<B> vision;
  LlmW<B> llm;
  HeadW<B> head;
  int vocab_size = 0;
};

// The CPU's storage: views into the weights file (and the packed panels).
struct CpuWeightTypes {
  using Vec = const float*;
  using Mat = Tensor;
  using Lin = Linear;
};
using VitBlockWeights = VitBlockW<CpuWeightTypes>;
using VisionWeights = VisionW<CpuWeightTypes>;
using LlmLayerWeights = LlmLayerW<CpuWeightTypes>;
using LlmWeights = LlmW<CpuWeightTypes>;
using DitBlockWeights = DitBlockW<CpuWeightTypes>;
using HeadWeights = HeadW<CpuWeightTypes>;
using ModelWeights = ModelW<CpuWeightTypes>;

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
