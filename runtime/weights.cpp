#include "runtime/weights.h"

#include <cmath>
#include <deque>
#include <set>

#include "core/error.h"
#include "core/noise.h"

namespace evla {
namespace {

// Every tensor request goes through one getter, so the same code binds a file's tensors and
// enumerates the architecture's tensors (random weights, tools).
class Binder {
 public:
  explicit Binder(const TensorGetter& get) : get_(get) {}
  Tensor t(const std::string& name, std::vector<int64_t> shape) { return get_(name, shape); }
  const float* v(const std::string& name, int64_t n) { return t(name, {n}).data; }
  Linear lin(const std::string& name, int64_t out, int64_t in, bool bias = true) {
    Linear l;
    l.w = t(name + ".weight", {out, in});
    if (bias) l.b = v(name + ".bias", out);
    return l;
  }

 private:
  const TensorGetter& get_;
};

}  // namespace

ModelWeights bind_weights_with(const TensorGetter& get, const ModelConfig& c, int vocab_size,
                               bool has_null_cond) {
  Binder b(get);
  ModelWeights w;
  const int64_t P = c.vision.patch, Dv = c.vision.width, Dl = c.llm.width, Dh = c.head.width;
  const int64_t Np = c.patches_per_camera();

  auto& vw = w.vision;
  vw.patch_embed = b.lin("vision.patch_embed", Dv, P * P * 3);
  vw.pos_embed = b.t("vision.pos_embed", {Np, Dv});
  for (int i = 0; i < c.vision.layers; ++i) {
    const std::string p = "vision.blocks." + std::to_string(i) + ".";
    VitBlockWeights blk;
    blk.ln1_w = b.v(p + "ln1.weight", Dv);
    blk.ln1_b = b.v(p + "ln1.bias", Dv);
    blk.ln2_w = b.v(p + "ln2.weight", Dv);
    blk.ln2_b = b.v(p + "ln2.bias", Dv);
    blk.qkv = b.lin(p + "attn.qkv", 3 * Dv, Dv);
    blk.out = b.lin(p + "attn.out", Dv, Dv);
    blk.fc1 = b.lin(p + "mlp.fc1", c.vision.mlp, Dv);
    blk.fc2 = b.lin(p + "mlp.fc2", Dv, c.vision.mlp);
    vw.blocks.push_back(blk);
  }
  vw.ln_post_w = b.v("vision.ln_post.weight", Dv);
  vw.ln_post_b = b.v("vision.ln_post.bias", Dv);
  vw.proj = b.lin("vision.proj", Dl, Dv);

  w.vocab_size = vocab_size;
  w.llm.embed = b.t("llm.embed.weight", {vocab_size, Dl});
  const int64_t H = c.llm.heads, Hkv = c.llm.kv_heads, hd = c.llm.head_dim;
  for (int i = 0; i < c.llm.layers; ++i) {
    const std::string p = "llm.layers." + std::to_string(i) + ".";
    LlmLayerWeights l;
    l.attn_norm = b.v(p + "attn_norm.weight", Dl);
    l.mlp_norm = b.v(p + "mlp_norm.weight", Dl);
    l.q = b.lin(p + "attn.q", H * hd, Dl, false);
    l.k = b.lin(p + "attn.k", Hkv * hd, Dl, false);
    l.v = b.lin(p + "attn.v", Hkv * hd, Dl, false);
    l.o = b.lin(p + "attn.o", Dl, H * hd, false);
    l.gate = b.lin(p + "mlp.gate", c.llm.mlp, Dl, false);
    l.up = b.lin(p + "mlp.up", c.llm.mlp, Dl, false);
    l.down = b.lin(p + "mlp.down", Dl, c.llm.mlp, false);
    w.llm.layers.push_back(l);
  }
  w.llm.final_norm = b.v("llm.norm.weight", Dl);

  auto& hw = w.head;
  const int64_t K = c.head.horizon, A = c.head.action_dim, S = c.head.state_input_dim();
  hw.state_fc1 = b.lin("head.state_enc.fc1", Dh, S);
  hw.state_fc2 = b.lin("head.state_enc.fc2", Dh, Dh);
  hw.time_fc1 = b.lin("head.time_mlp.fc1", Dh, Dh);
  hw.time_fc2 = b.lin("head.time_mlp.fc2", Dh, Dh);
  hw.pos_embed = b.t("head.pos_embed", {1 + K, Dh});
  const bool flow = c.head.type == HeadType::FlowDit;
  for (int i = 0; i < c.head.layers; ++i) {
    const std::string p = "head.blocks." + std::to_string(i) + ".";
    DitBlockWeights blk;
    if (flow) {
      blk.ada = b.lin(p + "ada", 6 * Dh, Dh);
      blk.cross = (i % 2) == 1;
    } else {
      blk.ln1_w = b.v(p + "ln1.weight", Dh);
      blk.ln1_b = b.v(p + "ln1.bias", Dh);
      blk.ln2_w = b.v(p + "ln2.weight", Dh);
      blk.ln2_b = b.v(p + "ln2.bias", Dh);
    }
    const std::string a = p + (blk.cross ? "cross_attn." : "attn.");
    blk.q = b.lin(a + "q", Dh, Dh);
    blk.k = b.lin(a + "k", Dh, blk.cross ? Dl : Dh);
    blk.v = b.lin(a + "v", Dh, blk.cross ? Dl : Dh);
    blk.o = b.lin(a + "o", Dh, Dh);
    blk.fc1 = b.lin(p + "mlp.fc1", c.head.mlp, Dh);
    blk.fc2 = b.lin(p + "mlp.fc2", Dh, c.head.mlp);
    hw.blocks.push_back(blk);
  }
  if (flow) {
    hw.act_w1 = b.lin("head.action_enc.w1", Dh, A);
    hw.act_w2 = b.lin("head.action_enc.w2", Dh, 2 * Dh);
    hw.act_w3 = b.lin("head.action_enc.w3", Dh, Dh);
    hw.final_ada = b.lin("head.final_ada", 2 * Dh, Dh);
    hw.dec_fc1 = b.lin("head.action_dec.fc1", Dh, Dh);
    hw.dec_fc2 = b.lin("head.action_dec.fc2", A, Dh);
  } else {
    hw.cond_proj = b.lin("head.cond_proj", Dh, Dl);
    hw.action_enc = b.lin("head.action_enc", Dh, A);
    hw.out = b.lin("head.out", A, Dh);
    hw.ln_out_w = b.v("head.ln_out.weight", Dh);
    hw.ln_out_b = b.v("head.ln_out.bias", Dh);
    if (has_null_cond || c.head.cfg_scale != 1.f) hw.null_cond = b.v("head.null_cond", Dh);
  }
  return w;
}

ModelWeights bind_weights(const SafeTensors& st, const ModelConfig& c) {
  // The vocabulary size is whatever the embedding has; the tokenizer is checked against it.
  if (!st.has("llm.embed.weight")) throw Error(st.path() + ": missing tensor 'llm.embed.weight'");
  const auto& ei = st.info("llm.embed.weight");
  if (ei.shape.size() != 2 || ei.shape[1] != c.llm.width)
    throw Error(st.path() + ": tensor 'llm.embed.weight' must be [vocab, " +
                std::to_string(c.llm.width) + "] (llm.width)");
  std::set<std::string> used;
  TensorGetter get = [&](const std::string& name, const std::vector<int64_t>& shape) {
    used.insert(name);
    return st.get(name, shape);
  };
  ModelWeights w = bind_weights_with(get, c, static_cast<int>(ei.shape[0]), st.has("head.null_cond"));
  for (const auto& n : st.names())
    if (!used.count(n))
      throw Error(st.path() + ": tensor '" + n +
                  "' is not part of this model's architecture (does config.json match the weights?)");
  return w;
}

std::vector<NamedTensor> random_weights(const ModelConfig& c, int vocab_size, uint64_t seed) {
  std::deque<NamedTensor> store;
  uint64_t counter = 0;
  TensorGetter get = [&](const std::string& name, const std::vector<int64_t>& shape) {
    NamedTensor nt{name, shape, {}};
    int64_t n = 1;
    for (int64_t d : shape) n *= d;
    nt.data.resize(n);
    const bool is_norm = name.find("norm") != std::string::npos || name.find(".ln") != std::string::npos;
    const bool is_bias = name.size() > 5 && name.compare(name.size() - 5, 5, ".bias") == 0;
    fill_normal(seed * 1000003ull + counter++, nt.data.data(), n);
    // Scale like a trained network: unit-gain norms, 1/sqrt(fan_in) weights, small biases.
    float scale = 0.02f;
    if (!is_bias && !is_norm && shape.size() == 2) scale = 1.f / std::sqrt(static_cast<float>(shape[1]));
    for (float& x : nt.data) x = is_norm && !is_bias ? 1.f + 0.05f * x : scale * x;
    store.push_back(std::move(nt));
    return Tensor(store.back().data.data(), {n});
  };
  bind_weights_with(get, c, vocab_size, c.head.type == HeadType::DdimDit);
  return {std::make_move_iterator(store.begin()), std::make_move_iterator(store.end())};
}

ParamCounts count_params(const SafeTensors& st) {
  ParamCounts pc;
  for (const auto& n : st.names()) {
    int64_t k = 1;
    for (int64_t d : st.info(n).shape) k *= d;
    if (n.rfind("vision.", 0) == 0) pc.vision += k;
    else if (n.rfind("llm.", 0) == 0) pc.llm += k;
    else pc.head += k;
  }
  return pc;
}

}  // namespace evla
