// The model's buffers, one list for both backends: the segment inputs and outputs (ModelIoT), the
// activations the segments work in (Activations), and the first-camera prefix cache. Each is a
// template over a backend's matrix view (CPU: Tensor in the model's arena; Vulkan: vk::Mat in a
// pool); plan_io / plan_activations / plan_prefix_rows allocate every buffer from a planner `P` with
// `P::Mat P::mat(rows, cols, name)`, so the CPU arena and the Vulkan pools are sized by the same
// calls (each planner measures in a first pass, then allocates exactly that).
#pragma once
#include <cstdint>
#include <vector>

#include "runtime/config.h"

namespace evla {

// The buffers segments read and write across the plan (SegmentIO views point into them).
template <class M>
struct ModelIoT {
  M hid[2];           // [max_tokens, Dl]: the LLM hidden ping-pong
  M z;                // [max_tokens, Dl]
  M state;            // [1, state_input_dim]: the normalised state
  std::vector<M> xs;  // M + 1 of [horizon, action_dim]
};

template <class M>
struct Activations {
  // vision
  M patches, vx, vtmp, vqkv, vattn, vmlp;
  // LLM (llm_mlp: [2 max_tokens, mlp], the SwiGLU's gate and up)
  M ntmp, q, k, v, attn, llm_mlp;
  // head: the state token (flow) or the condition base (ddim), the time condition, the DiT
  // sequence X [1+K, Dh] and its scratch
  M s_tok, temb, time_cond, csilu, cbase, X, Xn, hq, hk, hv, hattn, hbranch, hmlp;
  M ain, atmp, vel, eps_c, eps_n, diff, pooled;
  std::vector<M> cross_k, cross_v;  // per head block: [max_tokens, Dh] for cross blocks, else empty
};

// First-camera reuse (level-1 form `camera`): camera 0's rows of the vision output and of each
// LLM layer's output and K/V (post-RoPE), from the last run that computed them.
template <class M>
struct PrefixRows {
  M vision;
  std::vector<M> out, k, v;  // per LLM layer
};

template <class P>
void plan_io(const ModelConfig& c, P& p, ModelIoT<typename P::Mat>& io) {
  const int64_t Tm = c.max_tokens(), Dl = c.llm.width, K = c.head.horizon, A = c.head.action_dim;
  io.hid[0] = p.mat(Tm, Dl, "llm hidden a");
  io.hid[1] = p.mat(Tm, Dl, "llm hidden b");
  io.z = p.mat(Tm, Dl, "z");
  io.state = p.mat(1, c.head.state_input_dim(), "state");
  io.xs.clear();
  for (int m = 0; m <= c.head.steps; ++m) io.xs.push_back(p.mat(K, A, "head x"));
}

// `cross[b]`: head block b is a cross-attention block (it gets K/V buffers over z).
template <class P>
void plan_activations(const ModelConfig& c, const std::vector<bool>& cross, P& p,
                      Activations<typename P::Mat>& a) {
  const int64_t P2 = int64_t(c.vision.patch) * c.vision.patch, Dv = c.vision.width, Dl = c.llm.width;
  const int64_t Dh = c.head.width, Np = c.patches_per_camera(), Tm = c.max_tokens();
  const int64_t Hhd = int64_t(c.llm.heads) * c.llm.head_dim, KVhd = int64_t(c.llm.kv_heads) * c.llm.head_dim;
  const int64_t K = c.head.horizon, A = c.head.action_dim, Nh = 1 + K;
  a.patches = p.mat(Np, P2 * 3, "vision patches");
  a.vx = p.mat(Np, Dv, "vision hidden");
  a.vtmp = p.mat(Np, Dv, "vision norm");
  a.vqkv = p.mat(Np, 3 * Dv, "vision qkv");
  a.vattn = p.mat(Np, Dv, "vision attention");
  a.vmlp = p.mat(Np, c.vision.mlp, "vision mlp");
  a.ntmp = p.mat(Tm, Dl, "llm norm");
  a.q = p.mat(Tm, Hhd, "llm q");
  a.attn = p.mat(Tm, Hhd, "llm attention");
  a.k = p.mat(Tm, KVhd, "llm k");
  a.v = p.mat(Tm, KVhd, "llm v");
  a.llm_mlp = p.mat(2 * Tm, c.llm.mlp, "llm mlp");
  a.cross_k.assign(cross.size(), typename P::Mat());
  a.cross_v.assign(cross.size(), typename P::Mat());
  for (size_t b = 0; b < cross.size(); ++b)
    if (cross[b]) {
      a.cross_k[b] = p.mat(Tm, Dh, "head cross k");
      a.cross_v[b] = p.mat(Tm, Dh, "head cross v");
    }
  a.s_tok = p.mat(1, Dh, "head state token");
  a.temb = p.mat(1, Dh, "head temb");
  a.time_cond = p.mat(1, Dh, "head time condition");
  a.csilu = p.mat(1, Dh, "head silu cond");
  a.cbase = p.mat(1, Dh, "head cbase");
  a.X = p.mat(Nh, Dh, "head X");
  a.Xn = p.mat(Nh, Dh, "head Xn");
  a.hq = p.mat(Nh, Dh, "head q");
  a.hk = p.mat(Nh, Dh, "head k");
  a.hv = p.mat(Nh, Dh, "head v");
  a.hattn = p.mat(Nh, Dh, "head attention");
  a.hbranch = p.mat(Nh, Dh, "head branch");
  a.hmlp = p.mat(Nh, c.head.mlp, "head mlp");
  a.ain = p.mat(K, 2 * Dh, "head action in");
  a.atmp = p.mat(K, Dh, "head action tmp");
  a.vel = p.mat(K, A, "head velocity");
  a.eps_c = p.mat(K, A, "head eps");
  a.eps_n = p.mat(K, A, "head eps null");
  a.diff = p.mat(K, A, "head eps difference");
  a.pooled = p.mat(1, Dl, "head pooled z");
}

template <class P>
void plan_prefix_rows(const ModelConfig& c, P& p, PrefixRows<typename P::Mat>& r) {
  const int64_t R = c.patches_per_camera(), Dl = c.llm.width, KVhd = int64_t(c.llm.kv_heads) * c.llm.head_dim;
  r.vision = p.mat(R, Dl, "prefix vision rows");
  r.out.clear();
  r.k.clear();
  r.v.clear();
  for (int i = 0; i < c.llm.layers; ++i) {
    r.out.push_back(p.mat(R, Dl, "prefix layer rows"));
    r.k.push_back(p.mat(R, KVhd, "prefix layer k"));
    r.v.push_back(p.mat(R, KVhd, "prefix layer v"));
  }
}

}  // namespace evla
