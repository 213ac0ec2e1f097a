// Vulkan kernels against CPU references at awkward shapes, judged by NMSE, with guard regions
// around every output (out-of-bounds writes fail the test) and the validation layer on.
// linear is compared with evla::cpu::linear; the other kernels with naive double-precision
// references of docs/MODEL.md (tests/test_vulkan_vs_cpu.cpp compares them with kernels/cpu).
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "kernels/kernels.h"
#include "core/f16.h"
#include "kernels/vulkan/ops.h"
#include "tests/vulkan_testing.h"
#include "core/thread_pool.h"

using namespace evla::vk;
using namespace evla::vk::testing;
using evla::f16_to_f32;
using evla::f32_to_f16;
using evla::cpu::AttentionShape;
using evla::cpu::Epilogue;

namespace {

constexpr double kTol = 1e-9;  // F32 kernels vs references: NMSE far below this when correct

double gelu_ref(double v) { return 0.5 * v * (1 + std::tanh(0.7978845608028654 * (v + 0.044715 * v * v * v))); }
double silu_ref(double v) { return v / (1 + std::exp(-v)); }

std::vector<float> linear_ref(const std::vector<float>& x, const std::vector<float>& w,
                              const std::vector<float>* b, int M, int N, int K, Epilogue ep,
                              const std::vector<float>* acc) {
  std::vector<float> y(size_t(M) * N);
  for (int m = 0; m < M; ++m)
    for (int n = 0; n < N; ++n) {
      double s = b ? (*b)[n] : 0.0;
      for (int k = 0; k < K; ++k) s += double(x[size_t(m) * K + k]) * w[size_t(n) * K + k];
      if (ep == Epilogue::Gelu) s = gelu_ref(s);
      if (ep == Epilogue::Silu) s = silu_ref(s);
      if (acc) s += (*acc)[size_t(m) * N + n];
      y[size_t(m) * N + n] = float(s);
    }
  return y;
}

std::vector<float> attention_ref(const std::vector<float>& q, const std::vector<float>& k,
                                 const std::vector<float>& v, int Tq, int Tk,
                                 const AttentionShape& s) {
  const int hd = s.head_dim, H = s.heads, KV = s.kv_heads, group = H / KV;
  const double scale = s.scale ? s.scale : 1.0 / std::sqrt(double(hd));
  std::vector<float> out(size_t(Tq) * H * hd, 0.f);
  std::vector<double> sc(Tk);
  for (int h = 0; h < H; ++h) {
    const int kh = h / group;
    for (int i = 0; i < Tq; ++i) {
      const int last = s.causal ? std::min(Tk - 1, i + (Tk - Tq)) : Tk - 1;
      if (last < 0) continue;
      double mx = -1e300;
      for (int j = 0; j <= last; ++j) {
        double d = 0;
        for (int e = 0; e < hd; ++e)
          d += double(q[size_t(i) * H * hd + h * hd + e]) * k[size_t(j) * KV * hd + kh * hd + e];
        sc[j] = d * scale;
        mx = std::max(mx, sc[j]);
      }
      double sum = 0;
      for (int j = 0; j <= last; ++j) sum += (sc[j] = std::exp(sc[j] - mx));
      for (int e = 0; e < hd; ++e) {
        double o = 0;
        for (int j = 0; j <= last; ++j) o += sc[j] * v[size_t(j) * KV * hd + kh * hd + e];
        out[size_t(i) * H * hd + h * hd + e] = float(o / sum);
      }
    }
  }
  return out;
}

// mode 0 rms (p1 = w), 1 layernorm (p1 = w, p2 = b, optional), 2 adaln (p1 = shift, p2 = scale).
std::vector<float> norm_ref(const std::vector<float>& x, int rows, int cols, int mode,
                            const std::vector<float>* p1, const std::vector<float>* p2, float eps) {
  std::vector<float> y(x.size());
  for (int r = 0; r < rows; ++r) {
    const float* xr = &x[size_t(r) * cols];
    double mean = 0, var = 0, ss = 0;
    for (int c = 0; c < cols; ++c) { mean += xr[c]; ss += double(xr[c]) * xr[c]; }
    mean /= cols;
    for (int c = 0; c < cols; ++c) var += (xr[c] - mean) * (xr[c] - mean);
    var /= cols;
    for (int c = 0; c < cols; ++c) {
      double t;
      if (mode == 0) t = xr[c] / std::sqrt(ss / cols + eps) * (p1 ? (*p1)[c] : 1.0);
      else {
        t = (xr[c] - mean) / std::sqrt(var + eps);
        if (mode == 1) { if (p1) t *= (*p1)[c]; if (p2) t += (*p2)[c]; }
        else t = t * (1 + (*p2)[c]) + (*p1)[c];
      }
      y[size_t(r) * cols + c] = float(t);
    }
  }
  return y;
}

const char* g_kernel = "";  // the kernel under test, for the NMSE log

void check_nmse(const std::vector<float>& got, const std::vector<float>& ref, double tol = kTol) {
  double e = nmse(got, ref);
  CHECK_MESSAGE(e < tol, "NMSE " << e);
  auto& entry = nmse_log()[g_kernel];
  entry.first = std::max(entry.first, e);
  entry.second += 1;
}
// Sets the kernel name for the NMSE log and prints the figures when the test ends.
struct Kernel {
  const char* name;
  explicit Kernel(const char* n) : name(n) { g_kernel = n; }
  ~Kernel() { print_nmse_log(name); }
};

}  // namespace

EVLA_VK_TEST("vulkan: linear matches cpu::linear (epilogues, bias, accumulate, strides, tiles)") {
  Scope s;
  Kernel kernel_log("linear");
  evla::ThreadPool pool(1);
  struct Case { int M, N, K; };
  const Case cases[] = {{1, 7, 16}, {7, 33, 80}, {33, 64, 65}, {257, 96, 192}, {17, 384, 128},
                        {64, 1, 1}, {3, 130, 257}};
  const MatmulTiles big{16, 16, 4, 4, 16}, small{32, 8, 1, 2, 32}, odd{8, 4, 3, 5, 8};
  int seed = 10;
  for (const Case& c : cases)
    for (int variant = 0; variant < 4; ++variant) {
      CAPTURE(c.M); CAPTURE(c.N); CAPTURE(c.K); CAPTURE(variant);
      const Epilogue ep = variant == 1 ? Epilogue::Gelu : variant == 2 ? Epilogue::Silu : Epilogue::None;
      const bool has_bias = variant != 3, accumulate = variant == 3 || variant == 0;
      const MatmulTiles* tiles = variant == 0 ? &big : variant == 1 ? &small : variant == 2 ? &odd : nullptr;
      auto x = random_vec(size_t(c.M) * c.K, seed++), w = random_vec(size_t(c.N) * c.K, seed++);
      auto b = random_vec(c.N, seed++), y0 = random_vec(size_t(c.M) * c.N, seed++);
      const bool act_acc = accumulate && ep != Epilogue::None;  // CPU lacks act + accumulate
      auto ref = linear_ref(x, w, has_bias ? &b : nullptr, c.M, c.N, c.K, ep, accumulate ? &y0 : nullptr);
      if (!act_acc) {  // the real CPU kernel agrees with the naive reference
        std::vector<float> ycpu = accumulate ? y0 : std::vector<float>(y0.size());
        evla::Tensor tx(x.data(), {c.M, c.K}), tw(w.data(), {c.N, c.K}), ty(ycpu.data(), {c.M, c.N});
        evla::cpu::linear(pool, tx, tw, has_bias ? b.data() : nullptr, ty, ep, accumulate);
        check_nmse(ycpu, ref, 1e-10);
      }
      // x with a row stride (a view into a wider buffer), y with a row stride on odd variants.
      const uint32_t xs = c.K + (variant & 1) * 5, ys = c.N + (variant & 2) * 3;
      Mat xd = upload_mat(s.ctx, x, c.M, c.K, xs), wd = upload_mat(s.ctx, w, c.N, c.K);
      Buffer bd = upload_vec(s.ctx, b);
      Guarded yg = guarded(s.ctx, c.M, c.N, ys, accumulate ? &y0 : nullptr);
      auto cmd = s.ctx.new_cmd();
      cmd->begin();
      linear(*cmd, xd, wd, has_bias ? bd : Buffer{}, yg.view, ep, accumulate, tiles);
      cmd->end();
      s.ctx.run(*cmd);
      check_nmse(read_checked(s.ctx, yg), ref);
    }
}

EVLA_VK_TEST("vulkan: attention (self, cross, GQA, causal, strided views)") {
  Scope s;
  Kernel kernel_log("attention");
  struct Case { int Tq, Tk, heads, kv, hd; bool causal; };
  const Case cases[] = {
      {1, 1, 2, 1, 32, false},   {7, 7, 4, 2, 32, true},   {33, 33, 4, 4, 64, true},
      {33, 33, 4, 1, 80, false}, {257, 257, 2, 1, 32, true}, {17, 257, 4, 4, 32, false},
      {17, 257, 4, 2, 64, false}, {7, 33, 8, 2, 80, true},  {33, 7, 2, 2, 64, true},
      {1, 33, 4, 4, 64, true},   {257, 257, 4, 2, 80, false}};
  int seed = 100;
  for (const Case& c : cases)
    for (int fused = 0; fused < 2; ++fused) {
      if (fused && c.Tq != c.Tk) continue;
      CAPTURE(c.Tq); CAPTURE(c.Tk); CAPTURE(c.heads); CAPTURE(c.kv); CAPTURE(c.hd);
      CAPTURE(c.causal); CAPTURE(fused);
      AttentionShape sh;
      sh.heads = c.heads; sh.kv_heads = c.kv; sh.head_dim = c.hd; sh.causal = c.causal;
      const int qc = c.heads * c.hd, kc = c.kv * c.hd;
      auto q = random_vec(size_t(c.Tq) * qc, seed++, -2, 2), k = random_vec(size_t(c.Tk) * kc, seed++, -2, 2);
      auto v = random_vec(size_t(c.Tk) * kc, seed++);
      auto ref = attention_ref(q, k, v, c.Tq, c.Tk, sh);
      Mat qd, kd, vd;
      if (fused) {  // q, k, v as column views of one fused [T, qc + 2 kc] buffer
        const int W = qc + 2 * kc;
        std::vector<float> qkv(size_t(c.Tq) * W);
        for (int t = 0; t < c.Tq; ++t) {
          std::copy_n(&q[size_t(t) * qc], qc, &qkv[size_t(t) * W]);
          std::copy_n(&k[size_t(t) * kc], kc, &qkv[size_t(t) * W + qc]);
          std::copy_n(&v[size_t(t) * kc], kc, &qkv[size_t(t) * W + qc + kc]);
        }
        Mat all = upload_mat(s.ctx, qkv, c.Tq, W);
        qd = all.col_slice(0, qc); kd = all.col_slice(qc, kc); vd = all.col_slice(qc + kc, kc);
      } else {
        qd = upload_mat(s.ctx, q, c.Tq, qc); kd = upload_mat(s.ctx, k, c.Tk, kc);
        vd = upload_mat(s.ctx, v, c.Tk, kc);
      }
      Guarded og = guarded(s.ctx, c.Tq, qc, qc + 4 * fused);
      auto cmd = s.ctx.new_cmd();
      cmd->begin();
      attention(*cmd, qd, kd, vd, og.view, sh);
      cmd->end();
      s.ctx.run(*cmd);
      check_nmse(read_checked(s.ctx, og), ref);
    }
  // Small tiles (as on a device with 16 KiB of shared memory) give the same result.
  AttentionShape sh;
  sh.heads = 4; sh.kv_heads = 2; sh.head_dim = 80; sh.causal = true;
  auto q = random_vec(33 * 320, 1), k = random_vec(33 * 160, 2), v = random_vec(33 * 160, 3);
  auto ref = attention_ref(q, k, v, 33, 33, sh);
  Mat qd = upload_mat(s.ctx, q, 33, 320), kd = upload_mat(s.ctx, k, 33, 160), vd = upload_mat(s.ctx, v, 33, 160);
  Guarded og = guarded(s.ctx, 33, 320);
  AttentionTiles t{64, 4, 8, 80};
  auto cmd = s.ctx.new_cmd();
  cmd->begin();
  attention(*cmd, qd, kd, vd, og.view, sh, &t);
  cmd->end();
  s.ctx.run(*cmd);
  check_nmse(read_checked(s.ctx, og), ref);
}

EVLA_VK_TEST("vulkan: rmsnorm, layernorm, adaln modulate (strided, in place, both reductions)") {
  Scope s;
  Kernel kernel_log("norms");
  const int shapes[][2] = {{1, 32}, {7, 80}, {33, 192}, {257, 128}, {5, 1000}, {3, 1}};
  int seed = 300;
  struct Restore { Context& c; ~Restore() { c.set_use_subgroups(true); } } restore{s.ctx};
  for (int sg = 0; sg < 2; ++sg) {
  s.ctx.set_use_subgroups(sg == 1);  // shared-memory tree, then subgroups (where present)
  MESSAGE("norm reductions: " << std::string(s.ctx.subgroups() ? "subgroup" : "shared memory"));
  for (auto& sh : shapes)
    for (int mode = 0; mode < 4; ++mode)  // 3: layernorm without affine
      for (int inplace = 0; inplace < 2; ++inplace) {
        const int rows = sh[0], cols = sh[1];
        CAPTURE(rows); CAPTURE(cols); CAPTURE(mode); CAPTURE(inplace);
        auto x = random_vec(size_t(rows) * cols, seed++, -3, 3);
        for (size_t i = 0; i < x.size(); i += 3) x[i] += 2.f;  // a non-zero mean
        auto p1 = random_vec(cols, seed++), p2 = random_vec(cols, seed++);
        const float eps = 1e-6f;
        const int m = mode == 3 ? 1 : mode;
        auto ref = norm_ref(x, rows, cols, m, mode == 3 ? nullptr : &p1,
                            (mode == 0 || mode == 3) ? nullptr : &p2, eps);
        Buffer b1 = upload_vec(s.ctx, p1), b2 = upload_vec(s.ctx, p2);
        const uint32_t stride = cols + 3;
        Guarded yg = guarded(s.ctx, rows, cols, stride, inplace ? &x : nullptr);
        Mat xd = inplace ? yg.view : upload_mat(s.ctx, x, rows, cols, stride + 2);
        auto cmd = s.ctx.new_cmd();
        cmd->begin();
        if (mode == 0) rmsnorm(*cmd, xd, b1, eps, yg.view);
        else if (mode == 1) layernorm(*cmd, xd, b1, b2, eps, yg.view);
        else if (mode == 2) adaln_modulate(*cmd, xd, b1, b2, eps, yg.view);
        else layernorm(*cmd, xd, Buffer{}, Buffer{}, eps, yg.view);
        cmd->end();
        s.ctx.run(*cmd);
        check_nmse(read_checked(s.ctx, yg), ref, cols == 1 && mode != 0 ? 1e-6 : kTol);
      }
  }
}

EVLA_VK_TEST("vulkan: rope (rotate-half), positions and strides") {
  Scope s;
  Kernel kernel_log("rope");
  struct Case { int T, heads, hd, pos0; };
  const Case cases[] = {{1, 2, 32, 0}, {7, 4, 64, 3}, {33, 6, 32, 0}, {257, 2, 80, 0}, {17, 1, 64, 200}};
  int seed = 400;
  for (const Case& c : cases) {
    CAPTURE(c.T); CAPTURE(c.heads); CAPTURE(c.hd); CAPTURE(c.pos0);
    const int cols = c.heads * c.hd;
    const double theta = 10000.0;
    auto x = random_vec(size_t(c.T) * cols, seed++);
    std::vector<float> ref = x;
    for (int r = 0; r < c.T; ++r)
      for (int h = 0; h < c.heads; ++h)
        for (int j = 0; j < c.hd / 2; ++j) {
          double ang = (c.pos0 + r) * std::pow(theta, -2.0 * j / c.hd);
          size_t i0 = size_t(r) * cols + h * c.hd + j, i1 = i0 + c.hd / 2;
          ref[i0] = float(x[i0] * std::cos(ang) - x[i1] * std::sin(ang));
          ref[i1] = float(x[i1] * std::cos(ang) + x[i0] * std::sin(ang));
        }
    Guarded g = guarded(s.ctx, c.T, cols, cols + 8, &x);
    auto cmd = s.ctx.new_cmd();
    cmd->begin();
    rope(*cmd, g.view, c.heads, c.hd, float(theta), c.pos0);
    cmd->end();
    s.ctx.run(*cmd);
    check_nmse(read_checked(s.ctx, g), ref, 1e-8);
  }
}

EVLA_VK_TEST("vulkan: activations, add, mul, euler, ddim, gated residual") {
  Scope s;
  Kernel kernel_log("elementwise");
  const int shapes[][2] = {{1, 1}, {7, 33}, {257, 65}, {1, 70000}};
  int seed = 500;
  for (auto& sh : shapes) {
    const int rows = sh[0], cols = sh[1];
    const size_t n = size_t(rows) * cols;
    CAPTURE(rows); CAPTURE(cols);
    auto a = random_vec(n, seed++, -4, 4), b = random_vec(n, seed++), g = random_vec(cols, seed++);
    Mat ad = upload_mat(s.ctx, a, rows, cols, cols + 1), bd = upload_mat(s.ctx, b, rows, cols);
    Buffer gd = upload_vec(s.ctx, g);
    Buffer bflat = upload_vec(s.ctx, b);
    const float dt = 0.25f, ab = 0.3f, abp = 0.8f;
    for (int op = 0; op < 9; ++op) {
      CAPTURE(op);
      const float clip = op == 7 ? 0.f : 1.f;
      std::vector<float> ref(n);
      for (size_t i = 0; i < n; ++i) {
        double av = a[i], bv = b[i];
        switch (op) {
          case 0: ref[i] = float(gelu_ref(av)); break;
          case 1: ref[i] = float(silu_ref(av)); break;
          case 2: ref[i] = float(av + bv); break;
          case 3: ref[i] = float(av * bv); break;
          case 4: ref[i] = float(silu_ref(av) * bv); break;
          case 5: ref[i] = float(av + bv * g[i % cols]); break;
          case 6: ref[i] = float(av + dt * bv); break;
          default: {  // 7, 8: ddim without / with clipping
            double x0 = (av - std::sqrt(1.0 - ab) * bv) / std::sqrt(double(ab));
            if (clip > 0) x0 = std::clamp(x0, -double(clip), double(clip));
            ref[i] = float(std::sqrt(double(abp)) * x0 + std::sqrt(1.0 - abp) * bv);
          }
        }
      }
      // In-place ops start from a; 2-D ops write a strided view, 1-D ops a contiguous one.
      const bool one_d = op >= 6, in_place = op <= 1 || op >= 5;
      Guarded yg = one_d ? guarded(s.ctx, 1, uint32_t(n), 0, &a)
                         : guarded(s.ctx, rows, cols, cols + 2, in_place ? &a : nullptr);
      Mat y = yg.view;
      auto cmd = s.ctx.new_cmd();
      cmd->begin();
      switch (op) {
        case 0: gelu_tanh(*cmd, y); break;
        case 1: silu(*cmd, y); break;
        case 2: add(*cmd, ad, bd, y); break;
        case 3: mul(*cmd, ad, bd, y); break;
        case 4: silu_mul(*cmd, ad, bd, y); break;
        case 5: gated_residual(*cmd, y, bd, gd); break;
        case 6: euler_step(*cmd, y.buf, bflat, dt, uint32_t(n)); break;
        default: ddim_step(*cmd, y.buf, bflat, ab, abp, clip, uint32_t(n)); break;
      }
      cmd->end();
      s.ctx.run(*cmd);
      check_nmse(read_checked(s.ctx, yg), ref, 1e-10);
    }
  }
}

EVLA_VK_TEST("vulkan: timestep embedding") {
  Scope s;
  Kernel kernel_log("timestep_embedding");
  for (int dim : {2, 128, 256})
    for (float t : {0.f, 1.f, 250.f, 750.f, 999.f}) {
      CAPTURE(dim); CAPTURE(t);
      std::vector<float> ref(dim);
      const int half = dim / 2;
      for (int j = 0; j < half; ++j) {
        double f = std::exp(-std::log(10000.0) * j / half);
        ref[j] = float(std::cos(double(t) * f));
        ref[half + j] = float(std::sin(double(t) * f));
      }
      Guarded g = guarded(s.ctx, 1, dim);
      auto cmd = s.ctx.new_cmd();
      cmd->begin();
      timestep_embedding(*cmd, t, dim, g.view.buf);
      cmd->end();
      s.ctx.run(*cmd);
      check_nmse(read_checked(s.ctx, g), ref, 1e-8);
    }
}

EVLA_VK_TEST("vulkan: SwiGLU and GELU MLPs") {
  Scope s;
  Kernel kernel_log("mlp");
  struct Case { int M, D, H; };
  const Case cases[] = {{1, 32, 64}, {17, 128, 512}, {33, 80, 96}};
  int seed = 600;
  for (const Case& c : cases)
    for (int acc = 0; acc < 2; ++acc) {
      CAPTURE(c.M); CAPTURE(c.D); CAPTURE(c.H); CAPTURE(acc);
      auto x = random_vec(size_t(c.M) * c.D, seed++);
      auto wg = random_vec(size_t(c.H) * c.D, seed++, -0.3f, 0.3f), wu = random_vec(size_t(c.H) * c.D, seed++, -0.3f, 0.3f);
      auto wd = random_vec(size_t(c.D) * c.H, seed++, -0.3f, 0.3f);
      auto b1 = random_vec(c.H, seed++), b2 = random_vec(c.D, seed++), y0 = random_vec(size_t(c.M) * c.D, seed++);
      // SwiGLU reference
      auto g = linear_ref(x, wg, nullptr, c.M, c.H, c.D, Epilogue::Silu, nullptr);
      auto u = linear_ref(x, wu, nullptr, c.M, c.H, c.D, Epilogue::None, nullptr);
      for (size_t i = 0; i < g.size(); ++i) g[i] *= u[i];
      auto ref_sw = linear_ref(g, wd, nullptr, c.M, c.D, c.H, Epilogue::None, acc ? &y0 : nullptr);
      auto h = linear_ref(x, wg, &b1, c.M, c.H, c.D, Epilogue::Gelu, nullptr);
      auto ref_ge = linear_ref(h, wd, &b2, c.M, c.D, c.H, Epilogue::None, acc ? &y0 : nullptr);
      Mat xd = upload_mat(s.ctx, x, c.M, c.D), wgd = upload_mat(s.ctx, wg, c.H, c.D),
          wud = upload_mat(s.ctx, wu, c.H, c.D), wdd = upload_mat(s.ctx, wd, c.D, c.H);
      Buffer b1d = upload_vec(s.ctx, b1), b2d = upload_vec(s.ctx, b2);
      Buffer scratch = s.ctx.alloc_floats(2ull * c.M * c.H);
      Guarded y1 = guarded(s.ctx, c.M, c.D, 0, acc ? &y0 : nullptr);
      Guarded y2 = guarded(s.ctx, c.M, c.D, 0, acc ? &y0 : nullptr);
      Buffer scratch2 = s.ctx.alloc_floats(uint64_t(c.M) * c.H);
      auto cmd = s.ctx.new_cmd();
      cmd->begin();
      swiglu_mlp(*cmd, xd, wgd, wud, wdd, y1.view, scratch, acc);
      gelu_mlp(*cmd, xd, wgd, b1d, wdd, b2d, y2.view, scratch2, acc);
      cmd->end();
      s.ctx.run(*cmd);
      check_nmse(read_checked(s.ctx, y1), ref_sw);
      check_nmse(read_checked(s.ctx, y2), ref_ge);
    }
}

namespace {
// Centred Gram K = Xc Xc^T in double.
std::vector<double> gram_ref(const std::vector<float>& x, int T, int D) {
  std::vector<double> xc(size_t(T) * D), K(size_t(T) * T, 0.0);
  for (int c = 0; c < D; ++c) {
    double m = 0;
    for (int r = 0; r < T; ++r) m += x[size_t(r) * D + c];
    m /= T;
    for (int r = 0; r < T; ++r) xc[size_t(r) * D + c] = x[size_t(r) * D + c] - m;
  }
  for (int i = 0; i < T; ++i)
    for (int j = 0; j < T; ++j) {
      double s = 0;
      for (int c = 0; c < D; ++c) s += xc[size_t(i) * D + c] * xc[size_t(j) * D + c];
      K[size_t(i) * T + j] = s;
    }
  return K;
}
double frob_dot(const std::vector<double>& a, const std::vector<double>& b) {
  double s = 0;
  for (size_t i = 0; i < a.size(); ++i) s += a[i] * b[i];
  return s;
}
}  // namespace

EVLA_VK_TEST("vulkan: CKA (centred Gram, anchor form, two-sided)") {
  Scope s;
  Kernel kernel_log("cka");
  const int shapes[][2] = {{7, 64}, {33, 192}, {80, 32}, {2, 5}};
  int seed = 700;
  for (auto& sh : shapes) {
    const int T = sh[0], D = sh[1];
    CAPTURE(T); CAPTURE(D);
    auto x = random_vec(size_t(T) * D, seed++);
    auto y = x;  // y: x plus noise, so CKA is high but not 1
    auto noise = random_vec(y.size(), seed++);
    for (size_t i = 0; i < y.size(); ++i) y[i] += 0.7f * noise[i] + 0.3f * float(i % 7);
    auto Kx = gram_ref(x, T, D), Ky = gram_ref(y, T, D);
    const double nx = std::sqrt(frob_dot(Kx, Kx)), ny = std::sqrt(frob_dot(Ky, Ky));
    const double cka = frob_dot(Kx, Ky) / (nx * ny);
    CAPTURE(cka);
    Mat xd = upload_mat(s.ctx, x, T, D, D + 3), yd = upload_mat(s.ctx, y, T, D);
    Guarded gram = guarded(s.ctx, T, T);
    Guarded norm = guarded(s.ctx, 1, 4);
    Guarded r1 = guarded(s.ctx, 1, 4), r2 = guarded(s.ctx, 1, 4);
    Buffer scratch = s.ctx.alloc_floats(cka_scratch_floats(T, D));
    Buffer scratch2 = s.ctx.alloc_floats(cka_scratch_floats(T, D));
    auto cmd = s.ctx.new_cmd();
    cmd->begin();
    centred_gram(*cmd, xd, gram.view.buf, norm.view.buf, scratch);  // the anchor, cached
    cka_with_anchor(*cmd, yd, gram.view.buf, norm.view.buf, scratch2, r1.view.buf);
    linear_cka(*cmd, xd, yd, scratch, r2.view.buf);
    cmd->end();
    s.ctx.run(*cmd);
    std::vector<float> kxf(Kx.begin(), Kx.end());
    check_nmse(read_checked(s.ctx, gram), kxf, 1e-9);
    auto nv = read_checked(s.ctx, norm);
    CHECK(std::abs(nv[0] - nx) <= 1e-5 * nx);
    auto c1 = read_checked(s.ctx, r1), c2 = read_checked(s.ctx, r2);
    CHECK(std::abs(c1[0] - cka) < 1e-5);
    CHECK(std::abs(c2[0] - cka) < 1e-5);
    auto& e = nmse_log()["cka_scalar(abs err)"];
    e.first = std::max({e.first, std::abs(c1[0] - cka), std::abs(c2[0] - cka)});
    e.second += 2;
  }
  // A constant side gives 0.
  std::vector<float> zeros(7 * 16, 0.f), x = random_vec(7 * 16, 1);
  Mat zd = upload_mat(s.ctx, zeros, 7, 16), xd = upload_mat(s.ctx, x, 7, 16);
  Buffer scratch = s.ctx.alloc_floats(cka_scratch_floats(7, 16));
  Guarded r = guarded(s.ctx, 1, 4);
  auto cmd = s.ctx.new_cmd();
  cmd->begin();
  linear_cka(*cmd, xd, zd, scratch, r.view.buf);
  cmd->end();
  s.ctx.run(*cmd);
  CHECK(read_checked(s.ctx, r)[0] == 0.f);
}

// The shape of a whole model step: a flow_dit DiT block (adaLN, fused qkv, self-attention, gated
// residuals, GELU MLP) recorded ONCE into one command buffer and submitted twice (X is updated
// in place, so the second submit applies the block again). docs/MODEL.md, action head flow_dit.
EVLA_VK_TEST("vulkan: a DiT block recorded once as one command buffer, submitted twice") {
  Scope s;
  Kernel kernel_log("dit_block");
  const int S = 17, D = 128, H = 4, hd = 32, MLP = 256;
  const float eps = 1e-6f;
  int seed = 900;
  auto X0 = random_vec(size_t(S) * D, seed++);
  auto c = random_vec(D, seed++);
  auto Wada = random_vec(size_t(6) * D * D, seed++, -0.1f, 0.1f), bada = random_vec(6 * D, seed++, -0.1f, 0.1f);
  auto Wqkv = random_vec(size_t(3) * D * D, seed++, -0.15f, 0.15f), bqkv = random_vec(3 * D, seed++, -0.1f, 0.1f);
  auto Wo = random_vec(size_t(D) * D, seed++, -0.1f, 0.1f), bo = random_vec(D, seed++, -0.1f, 0.1f);
  auto W1 = random_vec(size_t(MLP) * D, seed++, -0.1f, 0.1f), b1 = random_vec(MLP, seed++, -0.1f, 0.1f);
  auto W2 = random_vec(size_t(D) * MLP, seed++, -0.1f, 0.1f), b2 = random_vec(D, seed++, -0.1f, 0.1f);

  // CPU reference (naive, docs/MODEL.md).
  AttentionShape sh;
  sh.heads = H; sh.kv_heads = H; sh.head_dim = hd;
  auto ref_block = [&](std::vector<float> X) {
    std::vector<float> sc(D);
    for (int i = 0; i < D; ++i) sc[i] = float(silu_ref(c[i]));
    auto ada = linear_ref(sc, Wada, &bada, 1, 6 * D, D, Epilogue::None, nullptr);
    auto part = [&](int k) { return std::vector<float>(ada.begin() + k * D, ada.begin() + (k + 1) * D); };
    auto sh1 = part(0), sc1 = part(1), g1 = part(2), sh2 = part(3), sc2 = part(4), g2 = part(5);
    auto n1 = norm_ref(X, S, D, 2, &sh1, &sc1, eps);
    auto qkv = linear_ref(n1, Wqkv, &bqkv, S, 3 * D, D, Epilogue::None, nullptr);
    std::vector<float> q(size_t(S) * D), k(q.size()), v(q.size());
    for (int t = 0; t < S; ++t)
      for (int i = 0; i < D; ++i) {
        q[size_t(t) * D + i] = qkv[size_t(t) * 3 * D + i];
        k[size_t(t) * D + i] = qkv[size_t(t) * 3 * D + D + i];
        v[size_t(t) * D + i] = qkv[size_t(t) * 3 * D + 2 * D + i];
      }
    auto a = attention_ref(q, k, v, S, S, sh);
    auto o = linear_ref(a, Wo, &bo, S, D, D, Epilogue::None, nullptr);
    for (size_t i = 0; i < X.size(); ++i) X[i] += g1[i % D] * o[i];
    auto n2 = norm_ref(X, S, D, 2, &sh2, &sc2, eps);
    auto h = linear_ref(n2, W1, &b1, S, MLP, D, Epilogue::Gelu, nullptr);
    auto m = linear_ref(h, W2, &b2, S, D, MLP, Epilogue::None, nullptr);
    for (size_t i = 0; i < X.size(); ++i) X[i] += g2[i % D] * m[i];
    return X;
  };
  auto ref1 = ref_block(X0);
  auto ref2 = ref_block(ref1);

  // Load: weights and every activation buffer allocated up front.
  Context& ctx = s.ctx;
  Mat wada = upload_mat(ctx, Wada, 6 * D, D), wqkv = upload_mat(ctx, Wqkv, 3 * D, D),
      wo = upload_mat(ctx, Wo, D, D), w1 = upload_mat(ctx, W1, MLP, D), w2 = upload_mat(ctx, W2, D, MLP);
  Buffer dbada = upload_vec(ctx, bada), dbqkv = upload_vec(ctx, bqkv), dbo = upload_vec(ctx, bo),
         db1 = upload_vec(ctx, b1), db2 = upload_vec(ctx, b2), dc = upload_vec(ctx, c);
  Guarded X = guarded(ctx, S, D, 0, &X0);
  Mat csilu = alloc_mat(ctx, 1, D), ada = alloc_mat(ctx, 1, 6 * D), n = alloc_mat(ctx, S, D),
      qkv = alloc_mat(ctx, S, 3 * D), att = alloc_mat(ctx, S, D), tmp = alloc_mat(ctx, S, D);
  Buffer scratch = ctx.alloc_floats(uint64_t(S) * MLP);
  Buffer zero = upload_vec(ctx, std::vector<float>(D, 0.f));
  auto part = [&](int k) { return ada.buf.sub_floats(uint64_t(k) * D, D); };

  auto cmd = ctx.new_cmd();
  cmd->begin();
  add(*cmd, Mat(dc, 1, D), Mat(zero, 1, D), csilu);  // copy c, then silu in place
  silu(*cmd, csilu);
  linear(*cmd, csilu, wada, dbada, ada);
  adaln_modulate(*cmd, X.view, part(0), part(1), eps, n);
  linear(*cmd, n, wqkv, dbqkv, qkv);
  attention(*cmd, qkv.col_slice(0, D), qkv.col_slice(D, D), qkv.col_slice(2 * D, D), att, sh);
  linear(*cmd, att, wo, dbo, tmp);
  gated_residual(*cmd, X.view, tmp, part(2));
  adaln_modulate(*cmd, X.view, part(3), part(4), eps, n);
  gelu_mlp(*cmd, n, w1, db1, w2, db2, tmp, scratch);
  gated_residual(*cmd, X.view, tmp, part(5));
  cmd->end();
  MESSAGE("DiT block: " << cmd->dispatches() << " dispatches, " << cmd->barriers() << " barriers");
  CHECK(cmd->dispatches() == 12);
  CHECK(cmd->barriers() <= cmd->dispatches() - 1);

  const size_t pipelines = ctx.pipeline_count(), sets = ctx.descriptor_set_count();
  ctx.run(*cmd);
  check_nmse(read_checked(ctx, X), ref1, 1e-9);
  ctx.run(*cmd);
  check_nmse(read_checked(ctx, X), ref2, 1e-9);

  // Per-step readback in the same recording: the last row of X copied to a staging buffer
  // allocated at load, read through its mapped pointer after the submit.
  Buffer rb = ctx.staging().alloc(D * 4);
  auto step = ctx.new_cmd();
  step->begin();
  adaln_modulate(*step, X.view, part(0), part(1), eps, n);  // any kernel, then the copy
  step->copy(n.row_slice(S - 1, 1).buf, rb, D * 4);
  step->end();
  ctx.run(*step);
  std::vector<float> ada_h = read_buffer(ctx, ada.buf, 6 * D);
  std::vector<float> sh1(ada_h.begin(), ada_h.begin() + D), sc1(ada_h.begin() + D, ada_h.begin() + 2 * D);
  auto nref = norm_ref(ref2, S, D, 2, &sh1, &sc1, eps);
  const float* host = static_cast<const float*>(ctx.host_ptr(rb));
  REQUIRE(host != nullptr);
  std::vector<float> last(host, host + D), last_ref(nref.end() - D, nref.end());
  check_nmse(last, last_ref, 1e-9);
  ctx.staging().reset();
  CHECK(ctx.pipeline_count() == pipelines);
  CHECK(ctx.descriptor_set_count() == sets);
}

EVLA_VK_TEST("vulkan: patch embedding (uint8 image -> patches -> linear + pos)") {
  Scope s;
  Kernel kernel_log("patch_embed");
  struct Case { int H, W, P, D; };
  const Case cases[] = {{8, 8, 8, 16}, {64, 64, 8, 128}, {24, 40, 8, 33}, {28, 14, 7, 7}};
  int seed = 1000;
  for (const Case& c : cases) {
    CAPTURE(c.H); CAPTURE(c.W); CAPTURE(c.P);
    const int np = (c.H / c.P) * (c.W / c.P), L = c.P * c.P * 3;
    std::mt19937 rng(seed++);
    std::vector<uint8_t> img(size_t(c.H) * c.W * 3);
    for (auto& v : img) v = uint8_t(rng() & 0xFF);
    auto w = random_vec(size_t(c.D) * L, seed++, -0.1f, 0.1f), b = random_vec(c.D, seed++);
    auto pos = random_vec(size_t(np) * c.D, seed++);
    std::vector<float> patches(size_t(np) * L);
    for (int py = 0; py < c.H / c.P; ++py)
      for (int px = 0; px < c.W / c.P; ++px)
        for (int dy = 0; dy < c.P; ++dy)
          for (int dx = 0; dx < c.P; ++dx)
            for (int ch = 0; ch < 3; ++ch)
              patches[size_t(py * (c.W / c.P) + px) * L + (dy * c.P + dx) * 3 + ch] =
                  img[(size_t(py * c.P + dy) * c.W + px * c.P + dx) * 3 + ch] / 127.5f - 1.f;
    auto ref = linear_ref(patches, w, &b, np, c.D, L, Epilogue::None, &pos);
    Buffer imgd = s.ctx.alloc((img.size() + 3) / 4 * 4);
    std::vector<uint8_t> padded(imgd.size, 0);
    std::copy(img.begin(), img.end(), padded.begin());
    s.ctx.upload(imgd, padded.data(), padded.size());
    Mat wd = upload_mat(s.ctx, w, c.D, L), posd = upload_mat(s.ctx, pos, np, c.D);
    Buffer bd = upload_vec(s.ctx, b), scratch = s.ctx.alloc_floats(uint64_t(np) * L);
    Guarded out = guarded(s.ctx, np, c.D);
    auto cmd = s.ctx.new_cmd();
    cmd->begin();
    patch_embed(*cmd, imgd, c.H, c.W, c.P, wd, bd, posd, out.view, scratch);
    cmd->end();
    s.ctx.run(*cmd);
    check_nmse(read_checked(s.ctx, out), ref);
  }
}

TEST_CASE("vulkan: F32 <-> F16 conversion") {
  // Pure host code: runs with or without a device.
  CHECK(f32_to_f16(0.f) == 0);
  CHECK(f32_to_f16(-0.f) == 0x8000);
  CHECK(f32_to_f16(1.f) == 0x3C00);
  CHECK(f32_to_f16(-2.f) == 0xC000);
  CHECK(f32_to_f16(65504.f) == 0x7BFF);
  CHECK(f32_to_f16(1e6f) == 0x7C00);             // overflow -> inf
  CHECK(f32_to_f16(5.9604645e-8f) == 0x0001);    // smallest subnormal
  CHECK(f32_to_f16(1.f + 1.f / 2048) == 0x3C00);  // halfway: ties to even
  CHECK(f32_to_f16(1.f + 3.f / 2048) == 0x3C02);
  CHECK(std::isnan(f16_to_f32(f32_to_f16(NAN))));
  int mismatches = 0;  // every finite half survives the round trip
  for (uint32_t h = 0; h < 0x7C00; ++h) mismatches += f32_to_f16(f16_to_f32(uint16_t(h))) != h;
  CHECK(mismatches == 0);
  auto v = random_vec(1000, 5, -100, 100);
  double worst = 0;
  for (float x : v) worst = std::max(worst, double(std::abs(f16_to_f32(f32_to_f16(x)) - x) / std::abs(x)));
  CHECK(worst <= 1.0 / 2048);
}

EVLA_VK_TEST("vulkan: linear with F16 weights (16-bit storage, F32 accumulation)") {
  Scope s;
  Kernel kernel_log("linear_f16w");
  const auto& dev = s.ctx.device();
  if (!dev.storage_16bit) {  // the per-op rule: a clear MissingFeature, the caller keeps F32
    auto w = random_vec(64, 1);
    Mat wd = upload_f16(s.ctx, w.data(), 8, 8);
    Mat x = alloc_mat(s.ctx, 2, 8), y = alloc_mat(s.ctx, 2, 8);
    auto cmd = s.ctx.new_cmd();
    cmd->begin();
    CHECK_THROWS_AS(linear(*cmd, x, wd, Buffer{}, y), VulkanError);
    cmd->end();
    return;
  }
  struct Case { int M, N, K; };
  const Case cases[] = {{1, 7, 16}, {7, 33, 81}, {33, 64, 65}, {257, 96, 192}, {17, 384, 128}};
  int seed = 1200;
  for (const Case& c : cases)
    for (int variant = 0; variant < 3; ++variant) {
      CAPTURE(c.M); CAPTURE(c.N); CAPTURE(c.K); CAPTURE(variant);
      const Epilogue ep = variant == 1 ? Epilogue::Gelu : Epilogue::None;
      const bool accumulate = variant == 2;
      auto x = random_vec(size_t(c.M) * c.K, seed++), w = random_vec(size_t(c.N) * c.K, seed++);
      auto b = random_vec(c.N, seed++), y0 = random_vec(size_t(c.M) * c.N, seed++);
      std::vector<float> wr(w.size());  // the weights as stored
      for (size_t i = 0; i < w.size(); ++i) wr[i] = f16_to_f32(f32_to_f16(w[i]));
      auto ref = linear_ref(x, wr, &b, c.M, c.N, c.K, ep, accumulate ? &y0 : nullptr);
      auto ref32 = linear_ref(x, w, &b, c.M, c.N, c.K, ep, accumulate ? &y0 : nullptr);
      Mat xd = upload_mat(s.ctx, x, c.M, c.K);
      Mat wd = upload_f16(s.ctx, w.data(), c.N, c.K);
      if (variant == 1) wd = wd.row_slice(0, c.N);  // views of F16 matrices work too
      Buffer bd = upload_vec(s.ctx, b);
      Guarded yg = guarded(s.ctx, c.M, c.N, c.N + 1, accumulate ? &y0 : nullptr);
      auto cmd = s.ctx.new_cmd();
      cmd->begin();
      linear(*cmd, xd, wd, bd, yg.view, ep, accumulate);
      cmd->end();
      s.ctx.run(*cmd);
      auto got = read_checked(s.ctx, yg);
      check_nmse(got, ref);                          // exact up to F32 rounding
      CHECK(nmse(got, ref32) < 1e-5);                // and close to the F32 weights
    }
  // F16 column views of a fused weight matrix (offsets in F16 elements).
  auto w = random_vec(size_t(12) * 40, 3), x = random_vec(size_t(5) * 40, 4);
  Mat wall = upload_f16(s.ctx, w.data(), 12, 40);
  Mat wpart = wall.row_slice(3, 6);
  std::vector<float> wr(6 * 40);
  for (size_t i = 0; i < wr.size(); ++i) wr[i] = f16_to_f32(f32_to_f16(w[3 * 40 + i]));
  auto ref = linear_ref(x, wr, nullptr, 5, 6, 40, Epilogue::None, nullptr);
  Mat xd = upload_mat(s.ctx, x, 5, 40);
  Guarded yg = guarded(s.ctx, 5, 6);
  auto cmd = s.ctx.new_cmd();
  cmd->begin();
  linear(*cmd, xd, wpart, Buffer{}, yg.view);
  cmd->end();
  s.ctx.run(*cmd);
  check_nmse(read_checked(s.ctx, yg), ref);
}
