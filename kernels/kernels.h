// The kernel interface. Every op of the model is one function here; kernels/cpu implements them
// (kernels/vulkan/ops.h has the same list on device buffers). Shapes and formulas are those of
// docs/MODEL.md. All tensors are F32, 2-D [rows, cols] with a row stride unless stated; outputs
// never alias inputs unless stated ("in place").
#pragma once
#include <cstdint>

#include "core/tensor.h"
#include "core/thread_pool.h"

namespace evla::cpu {

// The largest attention head_dim the CPU kernel takes (its tiles live on the stack); configs are
// checked against it at load (runtime/config.cpp).
inline constexpr int kMaxAttentionHeadDim = 256;

enum class Epilogue : uint8_t { None, Gelu, Silu };

// y = epilogue(x W^T + b) (+ y if accumulate: residual add fused after the epilogue).
// x [M, K], W [N, K] contiguous, b [N] or nullptr, y [M, N]. OpenBLAS sgemm (sgemv for M == 1),
// split over N (or over M when N has fewer 64-wide tiles than threads); accumulate composes with
// a bias but not with an activation epilogue (an Error). `panels`: W packed by pack_panels
// (kernels/cpu/panel_gemm.h) at load, or nullptr; with it, calls of up to kPanelMaxRows rows
// run the panel kernel instead of sgemm.
void linear(ThreadPool& pool, const Tensor& x, const Tensor& w, const float* bias, Tensor& y,
            Epilogue ep = Epilogue::None, bool accumulate = false, const float* panels = nullptr);

struct AttentionShape {
  int heads = 1;      // query heads
  int kv_heads = 1;   // key/value heads; heads % kv_heads == 0 (GQA)
  int head_dim = 32;
  bool causal = false;  // query i attends keys 0..i + (Tk - Tq); a row with no key gets zeros
  float scale = 0;      // 0 means 1/sqrt(head_dim)
};
// Fused multi-head attention with online softmax, tiled over keys (no Tq x Tk matrix).
// q [Tq, heads*hd], k/v [Tk, kv_heads*hd] (row strides allowed, e.g. views of a fused qkv buffer),
// out [Tq, heads*hd]. Self-attention: Tq == Tk; cross-attention: any Tk. head_dim <= 256.
// Temporaries live on the calling/worker thread's stack (about 200 KiB per call).
void attention(ThreadPool& pool, const Tensor& q, const Tensor& k, const Tensor& v, Tensor& out,
               const AttentionShape& s);

// y = x / sqrt(mean(x^2) + eps) * w, per row. y may alias x.
void rmsnorm(ThreadPool& pool, const Tensor& x, const float* w, float eps, Tensor& y);
// y = (x - mean)/sqrt(var + eps) * w + b per row; w, b may be nullptr (no affine). y may alias x.
void layernorm(ThreadPool& pool, const Tensor& x, const float* w, const float* b, float eps,
               Tensor& y);
// y = LN0(x) * (1 + scale) + shift with LN0 a LayerNorm without affine; shift/scale [cols].
// This is the fused adaLN modulation of the DiT blocks. y may alias x.
void adaln_modulate(ThreadPool& pool, const Tensor& x, const float* shift, const float* scale,
                    float eps, Tensor& y);

// In place RoPE (rotate-half) on x [T, heads*hd]: row r has position pos0 + r.
void rope(ThreadPool& pool, Tensor& x, int heads, int head_dim, float theta, int pos0 = 0);

// In place activations over n contiguous floats.
void gelu_tanh(float* x, int64_t n);
void silu(float* x, int64_t n);

// Panel-packed copies of an MLP's weights (see linear), each nullptr when not packed.
struct MlpPanels {
  const float* first = nullptr;   // gate (swiglu) or fc1 (gelu)
  const float* up = nullptr;      // swiglu only
  const float* second = nullptr;  // down (swiglu) or fc2 (gelu)
};
// y = down(silu(gate(x)) * up(x)) (+ y if accumulate). scratch needs 2 * M * mlp floats.
void swiglu_mlp(ThreadPool& pool, const Tensor& x, const Tensor& w_gate, const Tensor& w_up,
                const Tensor& w_down, Tensor& y, float* scratch, bool accumulate = false,
                const MlpPanels& panels = {});
// y = fc2(gelu(fc1(x) + b1)) + b2 (+ y if accumulate). scratch needs M * mlp floats.
void gelu_mlp(ThreadPool& pool, const Tensor& x, const Tensor& w1, const float* b1,
              const Tensor& w2, const float* b2, Tensor& y, float* scratch,
              bool accumulate = false, const MlpPanels& panels = {});

// x[r, :] += gate[:] * y[r, :] (the gated residual of adaLN blocks).
void gated_residual(Tensor& x, const Tensor& y, const float* gate);
// y = a + b elementwise over n floats (y may alias a): the delta-cache apply x^{m+1} = x^m + D.
void add(const float* a, const float* b, float* y, int64_t n);

// Image HxWx3 uint8 -> normalised patches [Np, P*P*3] (docs/MODEL.md order), then
// out = patches W^T + b + pos. scratch needs Np * P*P*3 floats. panels: w packed at load
// (kernels/cpu/panel_gemm.h), or nullptr.
void patch_embed(ThreadPool& pool, const uint8_t* image, int height, int width, int patch,
                 const Tensor& w, const float* b, const Tensor& pos, Tensor& out, float* scratch,
                 const float* panels = nullptr);

// out[0..dim) = [cos(t f_j), sin(t f_j)], f_j = exp(-ln(10000) j / (dim/2)).
void timestep_embedding(float t, int dim, float* out);

// x += dt * v over n floats (flow-matching Euler step).
void euler_step(float* x, const float* v, float dt, int64_t n);
// DDIM (eta 0): x = sqrt(a_prev) x0 + sqrt(1 - a_prev) eps with
// x0 = (x - sqrt(1 - a) eps) / sqrt(a), clamped to [-clip, clip] when clip > 0.
void ddim_step(float* x, const float* eps, float alpha_bar, float alpha_bar_prev, float clip,
               int64_t n);

// Linear CKA between X and Y (both [T, D], columns centred over the T rows inside):
// ||Y^T X||_F^2 / (||X^T X||_F ||Y^T Y||_F). Uses the Gram form (T x T) when T < D, else the
// feature form (D x D). Returns a double; 0 when either side is constant.
double linear_cka(ThreadPool& pool, const Tensor& x, const Tensor& y, float* scratch);
// Scratch floats linear_cka needs for this shape. All CKA scratch must be 8-byte aligned
// (column means are accumulated in double at its start; arena buffers are 64-byte aligned).
int64_t linear_cka_scratch(int64_t tokens, int64_t width);

// The anchor side of CKA, computed once and cached: the centred Gram K = Xc Xc^T [T, T] and
// ||K||_F. cka_with_anchor then costs one Gram of the new matrix plus a dot product:
// CKA = <Kx, Ky>_F / (||Kx||_F ||Ky||_F) (equal to the formula above).
void centred_gram(ThreadPool& pool, const Tensor& x, float* gram_out, double* norm_out,
                  float* scratch);
double cka_with_anchor(ThreadPool& pool, const Tensor& x, const float* anchor_gram,
                       double anchor_norm, float* scratch);
// Scratch floats centred_gram / cka_with_anchor need (gram_out itself is T*T, not included).
int64_t centred_gram_scratch(int64_t tokens, int64_t width);
int64_t cka_with_anchor_scratch(int64_t tokens, int64_t width);

// Sets OpenBLAS to one thread (our pool owns the cores). Called once at start-up.
void init_blas_single_thread();

}  // namespace evla::cpu
