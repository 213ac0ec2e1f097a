#include "kernels/vulkan/ops.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include "core/f16.h"

namespace evla::vk {

namespace {

[[noreturn]] void bad(const std::string& what) { throw VulkanError(ErrorKind::Runtime, what); }

void need_f32(const char* what, std::initializer_list<const Mat*> mats) {
  for (const Mat* m : mats)
    if (m && m->dtype != DType::F32) bad(std::string(what) + ": F32 views only");
}

uint32_t ceil_div(uint64_t a, uint64_t b) { return static_cast<uint32_t>((a + b - 1) / b); }
uint32_t groups_1d(uint64_t items, uint32_t local) {
  return std::max<uint32_t>(1, std::min<uint32_t>(ceil_div(items, local), 65535));
}
constexpr uint32_t kLocal = 256;  // 1-D kernels; a power of two (tree reductions)

uint32_t local_1d(const DeviceInfo& d) {
  uint32_t l = kLocal;
  while (l > d.max_invocations && l > 32) l /= 2;
  return l;
}

struct EltPC {
  uint32_t rows, cols, a_off, a_stride, b_off, b_stride, c_off, y_off, y_stride, op;
  float s0, s1, s2;
};

void eltwise(Cmd& cmd, uint32_t op, const Mat& a, const Mat* b, const Buffer* c, const Mat& y,
             float s0 = 0, float s1 = 0, float s2 = 0) {
  need_f32("eltwise", {&a, b, &y});
  if (a.rows != y.rows || a.cols != y.cols) bad("eltwise: a and y shapes differ");
  if (b && (b->rows != a.rows || b->cols != a.cols)) bad("eltwise: a and b shapes differ");
  const Buffer& bb = b ? b->buf : a.buf;
  const Buffer& cc = c ? *c : a.buf;
  EltPC pc{a.rows, a.cols, a.off(), a.stride, b ? b->off() : 0, b ? b->stride : 0,
           c ? c->word_offset() : 0, y.off(), y.stride, op, s0, s1, s2};
  const uint32_t l = local_1d(cmd.context().device());
  Range rb = b ? b->range() : Range{};
  Range rc = c ? range_of(*c) : Range{};
  cmd.dispatch("eltwise", {l}, {a.buf, bb, cc, y.buf}, &pc, sizeof pc,
               groups_1d(uint64_t(a.rows) * a.cols, l), 1, 1, {a.range(), rb, rc}, {y.range()});
}

Mat vec(const Buffer& b, uint32_t n) { return Mat(b, 1, n, n); }

}  // namespace

Mat::Mat(const Buffer& b, uint32_t r, uint32_t c, uint32_t s, DType dt)
    : buf(b), rows(r), cols(c), stride(s ? s : c), dtype(dt) {
  if (dt == DType::BF16) bad("Mat: BF16 is a file format only; convert at load");
  if (stride < cols) bad("Mat: row stride smaller than cols");
  if (b.offset % esize()) bad("Mat: misaligned offset");
  if (span_floats() * esize() > b.size)
    bad("Mat: [" + std::to_string(r) + ", " + std::to_string(c) + "] stride " +
        std::to_string(stride) + " does not fit a buffer of " + std::to_string(b.size) + " B");
}

namespace {
// A slice's Buffer starts on a whole 4-byte word (Buffer::sub), so a slice of an F16 view must
// start at an even element offset; say so in the view's terms rather than as a bare offset.
void check_slice_start(const Mat& m, const char* what, const std::string& first, uint64_t elem) {
  const uint64_t bytes = elem * m.esize();
  if (bytes % 4 == 0) return;
  bad(std::string(what) + ": " + first + " of an " + (m.dtype == DType::F16 ? "F16" : "F32") + " view [" +
      std::to_string(m.rows) + ", " + std::to_string(m.cols) + "] with row stride " + std::to_string(m.stride) +
      " is at element " + std::to_string(elem) + " = byte offset " + std::to_string(bytes) +
      "; a slice must start at a byte offset that is a multiple of 4 (for F16: an even element offset)");
}
}  // namespace

Mat Mat::col_slice(uint32_t c0, uint32_t n) const {
  if (c0 + n > cols) bad("Mat::col_slice out of range");
  check_slice_start(*this, "Mat::col_slice", "column " + std::to_string(c0), c0);
  Mat m = *this;
  m.buf = buf.sub(uint64_t(c0) * esize());
  m.cols = n;
  return m;
}

Mat Mat::row_slice(uint32_t r0, uint32_t n) const {
  if (r0 + n > rows) bad("Mat::row_slice out of range");
  check_slice_start(*this, "Mat::row_slice", "row " + std::to_string(r0), uint64_t(r0) * stride);
  Mat m = *this;
  m.buf = buf.sub(uint64_t(r0) * stride * esize());
  m.rows = n;
  return m;
}

Mat alloc_mat(Context& ctx, uint32_t rows, uint32_t cols) {
  return Mat(ctx.alloc_floats(uint64_t(rows) * cols), rows, cols, cols);
}

Mat upload_f16(Context& ctx, const float* data, uint32_t rows, uint32_t cols, Pool* pool) {
  const uint64_t n = uint64_t(rows) * cols;
  std::vector<uint16_t> h(n + (n & 1), 0);
  for (uint64_t i = 0; i < n; ++i) h[i] = f32_to_f16(data[i]);
  Buffer b = (pool ? *pool : ctx.pool()).alloc(h.size() * 2);
  ctx.upload(b, h.data(), h.size() * 2);
  return Mat(b, rows, cols, cols, DType::F16);
}

// ---- linear -----------------------------------------------------------------------------------
MatmulTiles default_tiles(const DeviceInfo& d, uint32_t M, uint32_t N, uint32_t K) {
  MatmulTiles t;
  if (M <= 32) t = MatmulTiles{32, 8, 1, 2, 32};  // few rows (action tokens, text): wide in N
  while (t.tx * t.ty > d.max_invocations) t.ty /= 2;
  return t;
}

void linear(Cmd& cmd, const Mat& x, const Mat& w, const Buffer& bias, const Mat& y, Epilogue ep,
            bool accumulate, const MatmulTiles* tiles) {
  const uint32_t M = x.rows, K = x.cols, N = w.rows;
  if (w.cols != K) bad("linear: W cols " + std::to_string(w.cols) + " != x cols " + std::to_string(K));
  if (y.rows != M || y.cols != N) bad("linear: y shape mismatch");
  if (bias && bias.floats() < N) bad("linear: bias shorter than N");
  if (x.dtype != DType::F32 || y.dtype != DType::F32) bad("linear: x and y must be F32");
  const bool f16 = w.dtype == DType::F16;
  if (f16 && !cmd.context().device().storage_16bit)
    throw VulkanError(ErrorKind::MissingFeature,
                      "linear: F16 weights need storageBuffer16BitAccess, which '" +
                          cmd.context().device().name + "' lacks (use F32 weights)");
  // As cpu::linear: the residual add composes with a bias, not with an activation epilogue.
  if (accumulate && ep != Epilogue::None) bad("linear: accumulate with an activation epilogue is not supported");
  const MatmulTiles t = tiles ? *tiles : default_tiles(cmd.context().device(), M, N, K);
  struct {
    uint32_t M, N, K, x_off, x_stride, w_off, w_stride, b_off, y_off, y_stride, flags;
  } pc{M, N, K, x.off(), x.stride, w.off(), w.stride, bias ? bias.word_offset() : 0,
       y.off(), y.stride,
       (bias ? 1u : 0u) | (accumulate ? 2u : 0u) | (static_cast<uint32_t>(ep) << 2)};
  Range rb = bias ? Range{bias.handle(), bias.offset, bias.offset + uint64_t(N) * 4} : Range{};
  Range ry = y.range();
  cmd.dispatch(f16 ? "matmul_f16" : "matmul", {t.tx, t.ty, t.rm, t.rn, t.bk}, {x.buf, w.buf, bias ? bias : x.buf, y.buf},
               &pc, sizeof pc, ceil_div(N, t.tx * t.rn), ceil_div(M, t.ty * t.rm), 1,
               {x.range(), w.range(), rb, accumulate ? ry : Range{}}, {ry});
}

// ---- attention --------------------------------------------------------------------------------
AttentionTiles attention_tiles(const DeviceInfo& d, int head_dim) {
  AttentionTiles t;
  t.hd_cap = static_cast<uint32_t>((head_dim + 15) / 16 * 16);
  auto bytes = [&](const AttentionTiles& a) {
    return 4ull * (2ull * a.bq * a.hd_cap + 2ull * a.bkv * a.hd_cap + a.bq * a.bkv + 3ull * a.bq);
  };
  while (bytes(t) > d.shared_memory && t.bkv > 8) t.bkv /= 2;
  while (bytes(t) > d.shared_memory && t.bq > 4) t.bq /= 2;
  if (bytes(t) > d.shared_memory)
    throw VulkanError(ErrorKind::MissingFeature,
                      "attention: head_dim " + std::to_string(head_dim) + " needs " +
                          std::to_string(bytes(t)) + " B of shared memory, the device has " +
                          std::to_string(d.shared_memory));
  while (t.threads > d.max_invocations) t.threads /= 2;
  return t;
}

void attention(Cmd& cmd, const Mat& q, const Mat& k, const Mat& v, const Mat& out,
               const AttentionShape& s, const AttentionTiles* tiles) {
  const uint32_t hd = static_cast<uint32_t>(s.head_dim);
  need_f32("attention", {&q, &k, &v, &out});
  if (s.heads <= 0 || s.kv_heads <= 0 || s.heads % s.kv_heads) bad("attention: heads % kv_heads");
  if (q.cols != uint32_t(s.heads) * hd || out.cols != q.cols || out.rows != q.rows)
    bad("attention: q/out shape mismatch");
  if (k.cols != uint32_t(s.kv_heads) * hd || v.cols != k.cols || v.rows != k.rows)
    bad("attention: k/v shape mismatch");
  const AttentionTiles t = tiles ? *tiles : attention_tiles(cmd.context().device(), s.head_dim);
  if (t.hd_cap < hd) bad("attention: tiles.hd_cap < head_dim");
  struct {
    uint32_t Tq, Tk, heads, kv_heads, hd, q_off, q_stride, k_off, k_stride, v_off, v_stride,
        o_off, o_stride, causal;
    float scale;
  } pc{q.rows, k.rows, uint32_t(s.heads), uint32_t(s.kv_heads), hd, q.off(), q.stride, k.off(),
       k.stride, v.off(), v.stride, out.off(), out.stride, s.causal ? 1u : 0u,
       s.scale != 0 ? s.scale : 1.f / std::sqrt(float(hd))};
  cmd.dispatch("attention", {t.threads, t.bq, t.bkv, t.hd_cap}, {q.buf, k.buf, v.buf, out.buf},
               &pc, sizeof pc, ceil_div(q.rows, t.bq), uint32_t(s.heads), 1,
               {q.range(), k.range(), v.range()}, {out.range()});
}

// ---- norms ------------------------------------------------------------------------------------
namespace {
void norm(Cmd& cmd, uint32_t mode, const Mat& x, const Buffer& p1, const Buffer& p2, float eps,
          const Mat& y) {
  need_f32("norm", {&x, &y});
  if (x.rows != y.rows || x.cols != y.cols) bad("norm: x and y shapes differ");
  if ((p1 && p1.floats() < x.cols) || (p2 && p2.floats() < x.cols)) bad("norm: parameter too short");
  struct {
    uint32_t rows, cols, x_off, x_stride, y_off, y_stride, p1_off, p2_off, mode, flags;
    float eps;
  } pc{x.rows, x.cols, x.off(), x.stride, y.off(), y.stride, p1 ? p1.word_offset() : 0,
       p2 ? p2.word_offset() : 0, mode, (p1 ? 1u : 0u) | (p2 ? 2u : 0u), eps};
  const uint32_t l = local_1d(cmd.context().device());
  auto r = [&](const Buffer& b) {
    return b ? Range{b.handle(), b.offset, b.offset + uint64_t(x.cols) * 4} : Range{};
  };
  cmd.dispatch(cmd.context().subgroups() ? "norm_sg" : "norm", {l}, {x.buf, p1 ? p1 : x.buf, p2 ? p2 : x.buf, y.buf}, &pc, sizeof pc,
               std::min<uint32_t>(x.rows, 65535), 1, 1, {x.range(), r(p1), r(p2)}, {y.range()});
}
}  // namespace

void rmsnorm(Cmd& cmd, const Mat& x, const Buffer& w, float eps, const Mat& y) {
  norm(cmd, 0, x, w, Buffer{}, eps, y);
}
void layernorm(Cmd& cmd, const Mat& x, const Buffer& w, const Buffer& b, float eps, const Mat& y) {
  norm(cmd, 1, x, w, b, eps, y);
}
void adaln_modulate(Cmd& cmd, const Mat& x, const Buffer& shift, const Buffer& scale, float eps,
                    const Mat& y) {
  if (!shift || !scale) bad("adaln_modulate: shift and scale are required");
  norm(cmd, 2, x, shift, scale, eps, y);
}

void rope(Cmd& cmd, const Mat& x, int heads, int head_dim, float theta, int pos0) {
  need_f32("rope", {&x});
  if (x.cols != uint32_t(heads * head_dim) || head_dim % 2) bad("rope: shape mismatch");
  struct {
    uint32_t T, heads, hd, x_off, x_stride, pos0;
    float log_theta;
  } pc{x.rows, uint32_t(heads), uint32_t(head_dim), x.off(), x.stride, uint32_t(pos0),
       float(std::log(double(theta)))};
  const uint32_t l = local_1d(cmd.context().device());
  cmd.dispatch("rope", {l}, {x.buf}, &pc, sizeof pc,
               groups_1d(uint64_t(x.rows) * heads * (head_dim / 2), l), 1, 1, {x.range()},
               {x.range()});
}

// ---- elementwise ------------------------------------------------------------------------------
void gelu_tanh(Cmd& cmd, const Mat& x) { eltwise(cmd, 0, x, nullptr, nullptr, x); }
void silu(Cmd& cmd, const Mat& x) { eltwise(cmd, 1, x, nullptr, nullptr, x); }
void add(Cmd& cmd, const Mat& a, const Mat& b, const Mat& y) { eltwise(cmd, 2, a, &b, nullptr, y); }
void mul(Cmd& cmd, const Mat& a, const Mat& b, const Mat& y) { eltwise(cmd, 3, a, &b, nullptr, y); }
void silu_mul(Cmd& cmd, const Mat& a, const Mat& b, const Mat& y) {
  eltwise(cmd, 7, a, &b, nullptr, y);
}
void silu(Cmd& cmd, const Mat& a, const Mat& y) { eltwise(cmd, 1, a, nullptr, nullptr, y); }
void axpy(Cmd& cmd, const Mat& a, const Mat& b, float s, const Mat& y) {
  eltwise(cmd, 4, a, &b, nullptr, y, s);
}
void copy(Cmd& cmd, const Mat& src, const Mat& dst) {
  if (src.cols != dst.cols) bad("copy: src and dst widths differ");
  if (src.rows != dst.rows && src.rows != 1) bad("copy: src must have dst's rows or one row");
  Mat a = src;
  if (src.rows != dst.rows) {  // broadcast: every output row reads row 0
    a.rows = dst.rows;
    a.stride = 0;
  }
  eltwise(cmd, 8, a, nullptr, nullptr, dst);
}
void count_nonfinite(Cmd& cmd, const Mat& x, const Buffer& out) {
  need_f32("count_nonfinite", {&x});
  if (out.floats() < 1) bad("count_nonfinite: no room for the count");
  struct { uint32_t rows, cols, x_off, x_stride, o_off; } pc{x.rows, x.cols, x.off(), x.stride, out.word_offset()};
  const uint32_t l = local_1d(cmd.context().device());
  cmd.dispatch("nonfinite", {l}, {x.buf, out}, &pc, sizeof pc, 1, 1, 1, {x.range()},
               {Range{out.handle(), out.offset, out.offset + 4}});
}
void mean_rows(Cmd& cmd, const Mat& x, const Buffer& out) {
  need_f32("mean_rows", {&x});
  if (x.rows == 0) bad("mean_rows: no rows");
  if (out.floats() < x.cols) bad("mean_rows: output shorter than cols");
  struct { uint32_t T, D, x_off, x_stride, y_off, mode; } pc{x.rows, x.cols, x.off(), x.stride,
                                                             out.word_offset(), 1};
  const uint32_t l = 64;
  cmd.dispatch("center", {l}, {x.buf, out}, &pc, sizeof pc, groups_1d(x.cols, l), 1, 1,
               {x.range()}, {Range{out.handle(), out.offset, out.offset + uint64_t(x.cols) * 4}});
}
void add(Cmd& cmd, const Buffer& a, const Buffer& b, const Buffer& y, uint32_t n) {
  Mat bm = vec(b, n);
  eltwise(cmd, 2, vec(a, n), &bm, nullptr, vec(y, n));
}
void euler_step(Cmd& cmd, const Buffer& x, const Buffer& v, float dt, uint32_t n) {
  Mat vm = vec(v, n);
  eltwise(cmd, 4, vec(x, n), &vm, nullptr, vec(x, n), dt);
}
void ddim_step(Cmd& cmd, const Buffer& x, const Buffer& eps, float alpha_bar, float alpha_bar_prev,
               float clip, uint32_t n) {
  Mat em = vec(eps, n);
  eltwise(cmd, 5, vec(x, n), &em, nullptr, vec(x, n), alpha_bar, alpha_bar_prev, clip);
}
void gated_residual(Cmd& cmd, const Mat& x, const Mat& y, const Buffer& gate) {
  if (gate.floats() < x.cols) bad("gated_residual: gate shorter than cols");
  Buffer g = gate.sub_floats(0, x.cols);
  eltwise(cmd, 6, x, &y, &g, x);
}

// ---- MLPs -------------------------------------------------------------------------------------
void swiglu_mlp(Cmd& cmd, const Mat& x, const Mat& w_gate, const Mat& w_up, const Mat& w_down,
                const Mat& y, const Buffer& scratch, bool accumulate) {
  const uint32_t M = x.rows, H = w_gate.rows;
  if (scratch.floats() < 2ull * M * H) bad("swiglu_mlp: scratch needs 2*M*mlp floats");
  Mat g(scratch.sub_floats(0, uint64_t(M) * H), M, H), u(scratch.sub_floats(uint64_t(M) * H, uint64_t(M) * H), M, H);
  linear(cmd, x, w_gate, Buffer{}, g);
  linear(cmd, x, w_up, Buffer{}, u);
  silu_mul(cmd, g, u, g);
  linear(cmd, g, w_down, Buffer{}, y, Epilogue::None, accumulate);
}

void gelu_mlp(Cmd& cmd, const Mat& x, const Mat& w1, const Buffer& b1, const Mat& w2,
              const Buffer& b2, const Mat& y, const Buffer& scratch, bool accumulate) {
  const uint32_t M = x.rows, H = w1.rows;
  if (scratch.floats() < uint64_t(M) * H) bad("gelu_mlp: scratch needs M*mlp floats");
  Mat h(scratch.sub_floats(0, uint64_t(M) * H), M, H);
  linear(cmd, x, w1, b1, h, Epilogue::Gelu);
  linear(cmd, h, w2, b2, y, Epilogue::None, accumulate);
}

// ---- patch embedding -------------------------------------------------------------------------
void patch_embed(Cmd& cmd, const Buffer& image, uint32_t H, uint32_t W, uint32_t P, const Mat& w,
                 const Buffer& b, const Mat& pos, const Mat& out, const Buffer& scratch) {
  if (P == 0 || H % P || W % P) bad("patch_embed: image sides must be multiples of the patch");
  const uint32_t np = (H / P) * (W / P), L = P * P * 3;
  if (image.size < uint64_t(H) * W * 3) bad("patch_embed: image buffer too small");
  if (w.cols != L || out.rows != np || out.cols != w.rows || pos.rows != np || pos.cols != w.rows)
    bad("patch_embed: shape mismatch");
  if (scratch.floats() < uint64_t(np) * L) bad("patch_embed: scratch needs Np*P*P*3 floats");
  Mat patches(scratch.sub_floats(0, uint64_t(np) * L), np, L);
  struct { uint32_t H, W, P, img_byte_off, o_off; } pc{H, W, P, 0, patches.off()};
  // The shader indexes words of the image's buffer: bind it whole and pass the byte offset.
  pc.img_byte_off = static_cast<uint32_t>(image.offset);
  const uint32_t l = local_1d(cmd.context().device());
  cmd.dispatch("patchify", {l}, {image, patches.buf}, &pc, sizeof pc,
               groups_1d(uint64_t(np) * L, l), 1, 1, {range_of(image)}, {patches.range()});
  linear(cmd, patches, w, b, out);
  add(cmd, out, pos, out);
}

// ---- timestep embedding -----------------------------------------------------------------------
void timestep_embedding(Cmd& cmd, float t, uint32_t dim, const Buffer& out) {
  if (dim % 2 || out.floats() < dim) bad("timestep_embedding: odd dim or short output");
  struct { uint32_t dim, o_off; float t; } pc{dim, out.word_offset(), t};
  const uint32_t l = local_1d(cmd.context().device());
  cmd.dispatch("temb", {l}, {out}, &pc, sizeof pc, groups_1d(dim / 2, l), 1, 1, {},
               {Range{out.handle(), out.offset, out.offset + uint64_t(dim) * 4}});
}

// ---- CKA --------------------------------------------------------------------------------------
uint64_t cka_scratch_floats(uint32_t T, uint32_t D) {
  return 2ull * T * D + 2ull * T * T;
}

namespace {
void center(Cmd& cmd, const Mat& x, const Mat& xc) {
  need_f32("cka", {&x});
  struct { uint32_t T, D, x_off, x_stride, y_off, mode; } pc{x.rows, x.cols, x.off(), x.stride, xc.off(), 0};
  const uint32_t l = 64;
  cmd.dispatch("center", {l}, {x.buf, xc.buf}, &pc, sizeof pc, groups_1d(x.cols, l), 1, 1,
               {x.range()}, {xc.range()});
}
void frob(Cmd& cmd, uint32_t mode, const Buffer& a, const Buffer& b, const Buffer& c, uint32_t n,
          const Buffer& out) {
  if (out.floats() < 4) bad("cka: result buffer needs 4 floats");
  struct { uint32_t n, a_off, b_off, c_off, o_off, mode; } pc{
      n, a.word_offset(), b.word_offset(), c ? c.word_offset() : 0, out.word_offset(), mode};
  const uint32_t l = local_1d(cmd.context().device());
  Range rc = c ? Range{c.handle(), c.offset, c.offset + 4} : Range{};
  cmd.dispatch("frob", {l}, {a, b, c ? c : a, out}, &pc, sizeof pc, 1, 1, 1,
               {Range{a.handle(), a.offset, a.offset + uint64_t(n) * 4},
                Range{b.handle(), b.offset, b.offset + uint64_t(n) * 4}, rc},
               {Range{out.handle(), out.offset, out.offset + 16}});
}
// Xc and its Gram from scratch (floats [0, T*D) and [T*D, T*D + T*T) of `scratch`).
Mat gram_of(Cmd& cmd, const Mat& x, const Buffer& scratch, uint64_t at, const Buffer* gram_out) {
  const uint32_t T = x.rows, D = x.cols;
  Mat xc(scratch.sub_floats(at, uint64_t(T) * D), T, D);
  Mat g = gram_out ? Mat(*gram_out, T, T) : Mat(scratch.sub_floats(at + uint64_t(T) * D, uint64_t(T) * T), T, T);
  center(cmd, x, xc);
  linear(cmd, xc, xc, Buffer{}, g);
  return g;
}
}  // namespace

void centred_gram(Cmd& cmd, const Mat& x, const Buffer& gram_out, const Buffer& norm_out,
                  const Buffer& scratch) {
  const uint32_t T = x.rows;
  if (gram_out.floats() < uint64_t(T) * T) bad("centred_gram: gram_out needs T*T floats");
  if (scratch.floats() < uint64_t(T) * x.cols) bad("centred_gram: scratch too small");
  Mat g = gram_of(cmd, x, scratch, 0, &gram_out);
  frob(cmd, 0, g.buf, g.buf, Buffer{}, T * T, norm_out);
}

void cka_with_anchor(Cmd& cmd, const Mat& x, const Buffer& anchor_gram, const Buffer& anchor_norm,
                     const Buffer& scratch, const Buffer& out) {
  const uint32_t T = x.rows;
  if (scratch.floats() < cka_scratch_floats(T, x.cols) / 2) bad("cka_with_anchor: scratch too small");
  Mat g = gram_of(cmd, x, scratch, 0, nullptr);
  frob(cmd, 1, anchor_gram, g.buf, anchor_norm, T * T, out);
}

void linear_cka(Cmd& cmd, const Mat& x, const Mat& y, const Buffer& scratch, const Buffer& out) {
  const uint32_t T = x.rows, D = x.cols;
  if (y.rows != T || y.cols != D) bad("linear_cka: x and y shapes differ");
  if (scratch.floats() < cka_scratch_floats(T, D)) bad("linear_cka: scratch too small");
  const uint64_t half = uint64_t(T) * D + uint64_t(T) * T;
  Mat gx = gram_of(cmd, x, scratch, 0, nullptr);
  Mat gy = gram_of(cmd, y, scratch, half, nullptr);
  frob(cmd, 2, gx.buf, gy.buf, Buffer{}, T * T, out);
}

}  // namespace evla::vk
