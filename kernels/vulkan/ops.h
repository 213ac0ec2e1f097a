// The Vulkan kernels: the list of kernels/kernels.h on device buffers. Each function records
// dispatches into a Cmd (nothing runs until the Cmd is submitted), so a whole model step can be
// one command buffer, recorded once at load and resubmitted. Scalars (eps, dt, t, ...) are baked
// into the recording as push constants. Barriers are inserted by the Cmd only where a dispatch
// touches bytes an earlier one wrote. Formulas: docs/MODEL.md; semantics: kernels/kernels.h.
#pragma once
#include <cstdint>

#include "kernels/kernels.h"
#include "kernels/vulkan/context.h"

namespace evla::vk {

using cpu::AttentionShape;
using cpu::Epilogue;

// A 2-D view [rows, cols] with a row stride (elements) into a Buffer, like evla::Tensor.
// F32, except weights given to linear, which may be F16 (16-bit storage, F32 arithmetic).
struct Mat {
  Buffer buf;  // begins at element (0, 0)
  uint32_t rows = 0, cols = 0, stride = 0;
  DType dtype = DType::F32;
  Mat() = default;
  Mat(const Buffer& b, uint32_t rows, uint32_t cols, uint32_t stride = 0,
      DType dtype = DType::F32);
  uint32_t esize() const { return dtype == DType::F32 ? 4 : 2; }
  uint32_t off() const { return static_cast<uint32_t>(buf.offset / esize()); }  // in elements
  uint64_t span_floats() const { return rows ? uint64_t(rows - 1) * stride + cols : 0; }  // elements
  Range range() const { return Range{buf.handle(), buf.offset, buf.offset + span_floats() * esize()}; }
  // Views of part of this one. They start on a 4-byte boundary: for F16, an even element offset
  // (c0, or r0 * stride); any other start is a VulkanError.
  Mat col_slice(uint32_t c0, uint32_t n) const;
  Mat row_slice(uint32_t r0, uint32_t n) const;
};
// A contiguous [rows, cols] matrix from the context's default pool.
Mat alloc_mat(Context& ctx, uint32_t rows, uint32_t cols);

// Uploads host F32 [rows, cols] as a contiguous F16 matrix (from the default pool, or `pool`).
Mat upload_f16(Context& ctx, const float* data, uint32_t rows, uint32_t cols, Pool* pool = nullptr);

// Matmul tiling (specialization constants): a workgroup of tx*ty threads computes a
// (ty*rm) x (tx*rn) tile of y with k-tiles of depth bk through shared memory.
struct MatmulTiles {
  uint32_t tx = 16, ty = 16, rm = 4, rn = 4, bk = 16;
};
MatmulTiles default_tiles(const DeviceInfo& d, uint32_t M, uint32_t N, uint32_t K);

// y = epilogue(x W^T + b) (+ y if accumulate: the residual add). As in kernels.h, accumulate
// composes with a bias but not with an activation epilogue (a VulkanError).
// x [M, K], w [N, K], bias [N] or an empty Buffer, y [M, N]; all with row strides.
// w may be F16 (w.dtype == DType::F16; needs DeviceInfo::storage_16bit, else MissingFeature).
void linear(Cmd& cmd, const Mat& x, const Mat& w, const Buffer& bias, const Mat& y,
            Epilogue ep = Epilogue::None, bool accumulate = false,
            const MatmulTiles* tiles = nullptr);

// Attention tiling: bq queries x bkv keys per step, hd_cap >= head_dim (shared-memory rows).
struct AttentionTiles {
  uint32_t threads = 128, bq = 16, bkv = 32, hd_cap = 64;
};
AttentionTiles attention_tiles(const DeviceInfo& d, int head_dim);
// q [Tq, heads*hd], k/v [Tk, kv_heads*hd] (row strides: views of fused qkv buffers work),
// out [Tq, heads*hd].
void attention(Cmd& cmd, const Mat& q, const Mat& k, const Mat& v, const Mat& out,
               const AttentionShape& s, const AttentionTiles* tiles = nullptr);

// y = x / sqrt(mean(x^2) + eps) * w per row. y may alias x.
void rmsnorm(Cmd& cmd, const Mat& x, const Buffer& w, float eps, const Mat& y);
// y = (x - mean) / sqrt(var + eps) * w + b; w, b may be empty Buffers. y may alias x.
void layernorm(Cmd& cmd, const Mat& x, const Buffer& w, const Buffer& b, float eps, const Mat& y);
// y = LN0(x) * (1 + scale) + shift; shift/scale [cols]. y may alias x.
void adaln_modulate(Cmd& cmd, const Mat& x, const Buffer& shift, const Buffer& scale, float eps,
                    const Mat& y);
// In place RoPE (rotate-half) on x [T, heads*hd]; row r has position pos0 + r.
void rope(Cmd& cmd, const Mat& x, int heads, int head_dim, float theta, int pos0 = 0);

// In place activations.
void gelu_tanh(Cmd& cmd, const Mat& x);
void silu(Cmd& cmd, const Mat& x);
// y = a + b, y = a * b, y = silu(a) * b (elementwise over 2-D views; y may alias a).
void add(Cmd& cmd, const Mat& a, const Mat& b, const Mat& y);
void mul(Cmd& cmd, const Mat& a, const Mat& b, const Mat& y);
void silu_mul(Cmd& cmd, const Mat& a, const Mat& b, const Mat& y);
// y = silu(a); y = a + s * b; dst = src (src with one row broadcasts it to every row of dst).
void silu(Cmd& cmd, const Mat& a, const Mat& y);
void axpy(Cmd& cmd, const Mat& a, const Mat& b, float s, const Mat& y);
void copy(Cmd& cmd, const Mat& src, const Mat& dst);
// out[0] = the number of NaN / Inf floats in x (as a float; one workgroup).
void count_nonfinite(Cmd& cmd, const Mat& x, const Buffer& out);
// out[0..cols) = mean over the rows of x (the ddim head's pooled z).
void mean_rows(Cmd& cmd, const Mat& x, const Buffer& out);
// 1-D forms over n floats (kernels.h signatures).
void add(Cmd& cmd, const Buffer& a, const Buffer& b, const Buffer& y, uint32_t n);
void euler_step(Cmd& cmd, const Buffer& x, const Buffer& v, float dt, uint32_t n);
void ddim_step(Cmd& cmd, const Buffer& x, const Buffer& eps, float alpha_bar,
               float alpha_bar_prev, float clip, uint32_t n);
// x[r, :] += gate[:] * y[r, :].
void gated_residual(Cmd& cmd, const Mat& x, const Mat& y, const Buffer& gate);

// y = down(silu(gate(x)) * up(x)) (+ y). scratch: 2 * M * mlp floats.
void swiglu_mlp(Cmd& cmd, const Mat& x, const Mat& w_gate, const Mat& w_up, const Mat& w_down,
                const Mat& y, const Buffer& scratch, bool accumulate = false);
// y = fc2(gelu(fc1(x) + b1)) + b2 (+ y). scratch: M * mlp floats.
void gelu_mlp(Cmd& cmd, const Mat& x, const Mat& w1, const Buffer& b1, const Mat& w2,
              const Buffer& b2, const Mat& y, const Buffer& scratch, bool accumulate = false);

// Image (H x W x 3 uint8 bytes at `image`, offset a multiple of 4) -> normalised patches
// [Np, P*P*3] in scratch, then out = patches W^T + b + pos (docs/MODEL.md order).
// w [D, P*P*3], pos/out [Np, D]. scratch: Np * P*P*3 floats.
void patch_embed(Cmd& cmd, const Buffer& image, uint32_t height, uint32_t width, uint32_t patch,
                 const Mat& w, const Buffer& b, const Mat& pos, const Mat& out,
                 const Buffer& scratch);

// out[0..dim) = [cos(t f_j), sin(t f_j)].
void timestep_embedding(Cmd& cmd, float t, uint32_t dim, const Buffer& out);

// CKA on the device (Gram form, always). Results are floats in device buffers so that only the
// scalar is read back. scratch: linear_cka_scratch floats.
uint64_t cka_scratch_floats(uint32_t tokens, uint32_t width);
// gram_out [T, T] = Xc Xc^T (Xc: x with columns centred over the T rows); norm_out[0] = ||K||_F
// (norm_out needs 4 floats: [norm, -, ||K||^2, -]).
void centred_gram(Cmd& cmd, const Mat& x, const Buffer& gram_out, const Buffer& norm_out,
                  const Buffer& scratch);
// out[0] = CKA(x, anchor) from the anchor's cached Gram and norm (out needs 4 floats).
void cka_with_anchor(Cmd& cmd, const Mat& x, const Buffer& anchor_gram, const Buffer& anchor_norm,
                     const Buffer& scratch, const Buffer& out);
// out[0] = linear CKA between x and y (both [T, D]); out needs 4 floats.
void linear_cka(Cmd& cmd, const Mat& x, const Mat& y, const Buffer& scratch, const Buffer& out);

}  // namespace evla::vk
