// Vulkan kernels against the CPU kernels of kernels/cpu (evla::cpu, kernels/kernels.h) on the
// same inputs, judged by NMSE; guard regions around every Vulkan output; validation layer on.
// (test_vulkan_kernels.cpp checks both against naive double-precision references.)
#include <doctest/doctest.h>

#include <cmath>
#include <random>
#include <vector>

#include "kernels/kernels.h"
#include "kernels/vulkan/ops.h"
#include "tests/vulkan_testing.h"
#include "core/thread_pool.h"

using namespace evla::vk;
using namespace evla::vk::testing;
using evla::Tensor;
using evla::cpu::AttentionShape;

namespace {

evla::ThreadPool& cpu_pool() {
  static evla::ThreadPool pool(2);
  return pool;
}

void expect_close(const char* what, const std::vector<float>& vk, const std::vector<float>& cpu,
                  double tol = 1e-9) {
  const double e = nmse(vk, cpu);
  CHECK_MESSAGE(e < tol, what << ": NMSE vs CPU " << e);
  auto& entry = nmse_log()[std::string("cpu/") + what];
  entry.first = std::max(entry.first, e);
  entry.second += 1;
}

// Runs `record` in a fresh command buffer and waits.
template <class F>
void run(Context& ctx, F&& record) {
  auto cmd = ctx.new_cmd();
  cmd->begin();
  record(*cmd);
  cmd->end();
  ctx.run(*cmd);
}

}  // namespace

EVLA_VK_TEST("vulkan: attention matches cpu::attention") {
  Scope s;
  struct Case { int Tq, Tk, heads, kv, hd; bool causal; };
  const Case cases[] = {{1, 1, 2, 1, 32, false},  {7, 7, 4, 2, 64, true},   {33, 33, 4, 4, 80, true},
                        {257, 257, 2, 2, 32, true}, {17, 257, 4, 1, 64, false}, {33, 7, 4, 2, 32, true},
                        {7, 33, 2, 1, 128, true},    {17, 17, 2, 2, 256, false}};
  int seed = 2000;
  for (const Case& c : cases) {
    CAPTURE(c.Tq); CAPTURE(c.Tk); CAPTURE(c.heads); CAPTURE(c.kv); CAPTURE(c.hd); CAPTURE(c.causal);
    AttentionShape sh;
    sh.heads = c.heads; sh.kv_heads = c.kv; sh.head_dim = c.hd; sh.causal = c.causal;
    const int qc = c.heads * c.hd, kc = c.kv * c.hd;
    auto q = random_vec(size_t(c.Tq) * qc, seed++, -2, 2), k = random_vec(size_t(c.Tk) * kc, seed++, -2, 2);
    auto v = random_vec(size_t(c.Tk) * kc, seed++);
    std::vector<float> out(size_t(c.Tq) * qc);
    Tensor tq(q.data(), {c.Tq, qc}), tk(k.data(), {c.Tk, kc}), tv(v.data(), {c.Tk, kc}), to(out.data(), {c.Tq, qc});
    evla::cpu::attention(cpu_pool(), tq, tk, tv, to, sh);
    Mat qd = upload_mat(s.ctx, q, c.Tq, qc), kd = upload_mat(s.ctx, k, c.Tk, kc), vd = upload_mat(s.ctx, v, c.Tk, kc);
    Guarded og = guarded(s.ctx, c.Tq, qc);
    run(s.ctx, [&](Cmd& cmd) { attention(cmd, qd, kd, vd, og.view, sh); });
    expect_close("attention", read_checked(s.ctx, og), out);
  }

}

EVLA_VK_TEST("vulkan: norms, rope, activations, steps and temb match the CPU kernels") {
  Scope s;
  evla::ThreadPool& pool = cpu_pool();
  const int shapes[][2] = {{1, 32}, {7, 80}, {33, 192}, {257, 128}};
  int seed = 2100;
  for (auto& shp : shapes) {
    const int R = shp[0], C = shp[1];
    CAPTURE(R); CAPTURE(C);
    const size_t n = size_t(R) * C;
    auto x = random_vec(n, seed++, -3, 3), w = random_vec(C, seed++), b = random_vec(C, seed++);
    auto y2 = random_vec(n, seed++);
    Mat xd = upload_mat(s.ctx, x, R, C);
    Buffer wd = upload_vec(s.ctx, w), bd = upload_vec(s.ctx, b);
    const float eps = 1e-6f;
    std::vector<float> ref(n);
    Tensor tx(x.data(), {R, C}), tr(ref.data(), {R, C});
    {
      evla::cpu::rmsnorm(pool, tx, w.data(), eps, tr);
      Guarded g = guarded(s.ctx, R, C);
      run(s.ctx, [&](Cmd& cmd) { rmsnorm(cmd, xd, wd, eps, g.view); });
      expect_close("rmsnorm", read_checked(s.ctx, g), ref);
    }
    for (int affine = 0; affine < 2; ++affine) {
      evla::cpu::layernorm(pool, tx, affine ? w.data() : nullptr, affine ? b.data() : nullptr, eps, tr);
      Guarded g = guarded(s.ctx, R, C);
      run(s.ctx, [&](Cmd& cmd) {
        layernorm(cmd, xd, affine ? wd : Buffer{}, affine ? bd : Buffer{}, eps, g.view);
      });
      expect_close("layernorm", read_checked(s.ctx, g), ref);
    }
    {
      evla::cpu::adaln_modulate(pool, tx, w.data(), b.data(), eps, tr);
      Guarded g = guarded(s.ctx, R, C);
      run(s.ctx, [&](Cmd& cmd) { adaln_modulate(cmd, xd, wd, bd, eps, g.view); });
      expect_close("adaln_modulate", read_checked(s.ctx, g), ref);
    }
    if (C % 32 == 0) {  // rope with heads of 32 and 16 (hd 16 when C == 32)
      for (int hd : {16, 32}) {
        const int heads = C / hd;
        ref = x;
        evla::cpu::rope(pool, tr, heads, hd, 10000.f, 3);
        Guarded g = guarded(s.ctx, R, C, 0, &x);
        run(s.ctx, [&](Cmd& cmd) { rope(cmd, g.view, heads, hd, 10000.f, 3); });
        expect_close("rope", read_checked(s.ctx, g), ref, 1e-8);
      }
    }
    {  // activations (in place)
      ref = x;
      evla::cpu::gelu_tanh(ref.data(), int64_t(n));
      Guarded g = guarded(s.ctx, R, C, 0, &x);
      run(s.ctx, [&](Cmd& cmd) { gelu_tanh(cmd, g.view); });
      expect_close("gelu_tanh", read_checked(s.ctx, g), ref);
      ref = x;
      evla::cpu::silu(ref.data(), int64_t(n));
      Guarded g2 = guarded(s.ctx, R, C, 0, &x);
      run(s.ctx, [&](Cmd& cmd) { silu(cmd, g2.view); });
      expect_close("silu", read_checked(s.ctx, g2), ref);
    }
    Buffer y2d = upload_vec(s.ctx, y2);
    {  // add, euler, ddim (1-D)
      evla::cpu::add(x.data(), y2.data(), ref.data(), int64_t(n));
      Guarded g = guarded(s.ctx, 1, uint32_t(n));
      run(s.ctx, [&](Cmd& cmd) { add(cmd, xd.buf, y2d, g.view.buf, uint32_t(n)); });
      expect_close("add", read_checked(s.ctx, g), ref);
      ref = x;
      evla::cpu::euler_step(ref.data(), y2.data(), 0.25f, int64_t(n));
      Guarded g2 = guarded(s.ctx, 1, uint32_t(n), 0, &x);
      run(s.ctx, [&](Cmd& cmd) { euler_step(cmd, g2.view.buf, y2d, 0.25f, uint32_t(n)); });
      expect_close("euler_step", read_checked(s.ctx, g2), ref);
      for (float clip : {0.f, 1.f}) {
        ref = x;
        evla::cpu::ddim_step(ref.data(), y2.data(), 0.3f, 0.85f, clip, int64_t(n));
        Guarded g3 = guarded(s.ctx, 1, uint32_t(n), 0, &x);
        run(s.ctx, [&](Cmd& cmd) { ddim_step(cmd, g3.view.buf, y2d, 0.3f, 0.85f, clip, uint32_t(n)); });
        expect_close("ddim_step", read_checked(s.ctx, g3), ref);
      }
    }
    {  // gated residual
      ref = x;
      Tensor ty(y2.data(), {R, C});
      evla::cpu::gated_residual(tr, ty, w.data());
      Guarded g = guarded(s.ctx, R, C, 0, &x);
      run(s.ctx, [&](Cmd& cmd) { gated_residual(cmd, g.view, Mat(y2d, R, C), wd); });
      expect_close("gated_residual", read_checked(s.ctx, g), ref);
    }
  }
  for (int dim : {64, 128, 256})
    for (float t : {0.f, 250.f, 999.f}) {
      std::vector<float> ref(dim);
      evla::cpu::timestep_embedding(t, dim, ref.data());
      Guarded g = guarded(s.ctx, 1, dim);
      run(s.ctx, [&](Cmd& cmd) { timestep_embedding(cmd, t, dim, g.view.buf); });
      expect_close("timestep_embedding", read_checked(s.ctx, g), ref, 1e-8);
    }
}

EVLA_VK_TEST("vulkan: MLPs, patch embedding and CKA match the CPU kernels") {
  Scope s;
  evla::ThreadPool& pool = cpu_pool();
  int seed = 2200;
  for (int M : {1, 17, 33}) {
    const int D = 64, H = 160;
    CAPTURE(M);
    auto x = random_vec(size_t(M) * D, seed++);
    auto wg = random_vec(size_t(H) * D, seed++, -0.3f, 0.3f), wu = random_vec(size_t(H) * D, seed++, -0.3f, 0.3f);
    auto wdn = random_vec(size_t(D) * H, seed++, -0.3f, 0.3f), b1 = random_vec(H, seed++), b2 = random_vec(D, seed++);
    auto y0 = random_vec(size_t(M) * D, seed++);
    Tensor tx(x.data(), {M, D}), tg(wg.data(), {H, D}), tu(wu.data(), {H, D}), tdn(wdn.data(), {D, H});
    std::vector<float> scratch(2 * size_t(M) * H);
    Mat xd = upload_mat(s.ctx, x, M, D), wgd = upload_mat(s.ctx, wg, H, D), wud = upload_mat(s.ctx, wu, H, D),
        wdd = upload_mat(s.ctx, wdn, D, H);
    Buffer b1d = upload_vec(s.ctx, b1), b2d = upload_vec(s.ctx, b2);
    Buffer sd = s.ctx.alloc_floats(2ull * M * H);
    for (int acc = 0; acc < 2; ++acc) {
      const std::vector<float> start = acc ? y0 : std::vector<float>(y0.size(), 0.f);
      std::vector<float> ref = start;  // tr views this storage: refill it with assign only
      Tensor tr(ref.data(), {M, D});
      evla::cpu::swiglu_mlp(pool, tx, tg, tu, tdn, tr, scratch.data(), acc);
      Guarded g = guarded(s.ctx, M, D, 0, acc ? &y0 : nullptr);
      run(s.ctx, [&](Cmd& cmd) { swiglu_mlp(cmd, xd, wgd, wud, wdd, g.view, sd, acc); });
      expect_close("swiglu_mlp", read_checked(s.ctx, g), ref);
      ref.assign(start.begin(), start.end());
      evla::cpu::gelu_mlp(pool, tx, tg, b1.data(), tdn, b2.data(), tr, scratch.data(), acc);
      Guarded g2 = guarded(s.ctx, M, D, 0, acc ? &y0 : nullptr);
      run(s.ctx, [&](Cmd& cmd) { gelu_mlp(cmd, xd, wgd, b1d, wdd, b2d, g2.view, sd, acc); });
      expect_close("gelu_mlp", read_checked(s.ctx, g2), ref);
    }
  }
  {  // patch embedding
    const int Hh = 32, W = 48, P = 8, D = 40, np = (Hh / P) * (W / P), L = P * P * 3;
    std::mt19937 rng(7);
    std::vector<uint8_t> img(size_t(Hh) * W * 3);
    for (auto& v : img) v = uint8_t(rng() & 0xFF);
    auto w = random_vec(size_t(D) * L, seed++, -0.1f, 0.1f), b = random_vec(D, seed++), pos = random_vec(size_t(np) * D, seed++);
    std::vector<float> ref(size_t(np) * D), scratch(size_t(np) * L);
    Tensor tw(w.data(), {D, L}), tp(pos.data(), {np, D}), tr(ref.data(), {np, D});
    evla::cpu::patch_embed(pool, img.data(), Hh, W, P, tw, b.data(), tp, tr, scratch.data());
    Buffer imgd = s.ctx.alloc(img.size());
    s.ctx.upload(imgd, img.data(), img.size());
    Mat wd = upload_mat(s.ctx, w, D, L), posd = upload_mat(s.ctx, pos, np, D);
    Buffer bd = upload_vec(s.ctx, b), sd = s.ctx.alloc_floats(uint64_t(np) * L);
    Guarded g = guarded(s.ctx, np, D);
    run(s.ctx, [&](Cmd& cmd) { patch_embed(cmd, imgd, Hh, W, P, wd, bd, posd, g.view, sd); });
    expect_close("patch_embed", read_checked(s.ctx, g), ref);
  }
  const int cka_shapes[][2] = {{7, 64}, {33, 192}, {80, 32}};
  for (auto& shp : cka_shapes) {  // CKA: the anchor Gram, its norm, and both CKA forms
    const int T = shp[0], D = shp[1];
    CAPTURE(T); CAPTURE(D);
    auto x = random_vec(size_t(T) * D, seed++), y = x, noise = random_vec(size_t(T) * D, seed++);
    for (size_t i = 0; i < y.size(); ++i) y[i] += 0.8f * noise[i];
    Tensor tx(x.data(), {T, D}), ty(y.data(), {T, D});
    std::vector<float> gram(size_t(T) * T);
    std::vector<float> scratch(size_t(std::max({evla::cpu::linear_cka_scratch(T, D),
                                                 evla::cpu::centred_gram_scratch(T, D),
                                                 evla::cpu::cka_with_anchor_scratch(T, D)})) + 2);
    double norm = 0;
    evla::cpu::centred_gram(pool, tx, gram.data(), &norm, scratch.data());
    const double cka_anchor = evla::cpu::cka_with_anchor(pool, ty, gram.data(), norm, scratch.data());
    const double cka = evla::cpu::linear_cka(pool, tx, ty, scratch.data());
    Mat xd = upload_mat(s.ctx, x, T, D), yd = upload_mat(s.ctx, y, T, D);
    Guarded gg = guarded(s.ctx, T, T), ng = guarded(s.ctx, 1, 4), r1 = guarded(s.ctx, 1, 4), r2 = guarded(s.ctx, 1, 4);
    Buffer sd = s.ctx.alloc_floats(cka_scratch_floats(T, D)), sd2 = s.ctx.alloc_floats(cka_scratch_floats(T, D));
    run(s.ctx, [&](Cmd& cmd) {
      centred_gram(cmd, xd, gg.view.buf, ng.view.buf, sd);
      cka_with_anchor(cmd, yd, gg.view.buf, ng.view.buf, sd2, r1.view.buf);
      linear_cka(cmd, xd, yd, sd, r2.view.buf);
    });
    expect_close("centred_gram", read_checked(s.ctx, gg), gram);
    CHECK(std::abs(read_checked(s.ctx, ng)[0] - norm) <= 1e-5 * norm);
    CHECK(std::abs(read_checked(s.ctx, r1)[0] - cka_anchor) < 1e-5);
    CHECK(std::abs(read_checked(s.ctx, r2)[0] - cka) < 1e-5);
  }
  print_nmse_log("cpu/");  // every kernel compared with the CPU in this run
}

EVLA_VK_TEST("vulkan: copy (and row broadcast), silu to another buffer, axpy and mean_rows") {
  Scope s;
  for (auto [R, C] : {std::pair<uint32_t, uint32_t>{1, 1}, {3, 7}, {17, 64}, {65, 33}}) {
    INFO("shape " << R << " x " << C);
    const std::vector<float> a = random_vec(size_t(R) * C, 11 + R), b = random_vec(size_t(R) * C, 23 + C);
    Mat ad = upload_mat(s.ctx, a, R, C), bd = upload_mat(s.ctx, b, R, C);
    {  // copy into a strided view
      Guarded g = guarded(s.ctx, R, C, C + 5);
      run(s.ctx, [&](Cmd& cmd) { copy(cmd, ad, g.view); });
      expect_close("copy", read_checked(s.ctx, g), a, 1e-30);  // exact
    }
    {  // broadcast row 0 of a to every row
      std::vector<float> ref(size_t(R) * C);
      for (uint32_t r = 0; r < R; ++r)
        for (uint32_t c = 0; c < C; ++c) ref[size_t(r) * C + c] = a[c];
      Guarded g = guarded(s.ctx, R, C, C + 3);
      run(s.ctx, [&](Cmd& cmd) { copy(cmd, ad.row_slice(0, 1), g.view); });
      expect_close("copy broadcast", read_checked(s.ctx, g), ref, 1e-30);  // exact
    }
    {  // silu(a) -> y, a untouched
      std::vector<float> ref = a;
      evla::cpu::silu(ref.data(), int64_t(ref.size()));
      Guarded g = guarded(s.ctx, R, C);
      run(s.ctx, [&](Cmd& cmd) { silu(cmd, ad, g.view); });
      expect_close("silu (out of place)", read_checked(s.ctx, g), ref);
      expect_close("silu leaves its input", read_buffer(s.ctx, ad.buf, a.size()), a, 1e-30);  // exact
    }
    {  // y = a + s b
      std::vector<float> ref(a.size());
      for (size_t i = 0; i < a.size(); ++i) ref[i] = a[i] + 2.5f * b[i];
      Guarded g = guarded(s.ctx, R, C);
      run(s.ctx, [&](Cmd& cmd) { axpy(cmd, ad, bd, 2.5f, g.view); });
      expect_close("axpy", read_checked(s.ctx, g), ref);
    }
    {  // column means over the rows of a strided view (the first C - 1 columns)
      const uint32_t W = C > 1 ? C - 1 : 1;
      std::vector<float> ref(W, 0.f);
      for (uint32_t c = 0; c < W; ++c) {
        double acc = 0;
        for (uint32_t r = 0; r < R; ++r) acc += a[size_t(r) * C + c];
        ref[c] = float(acc / R);
      }
      Guarded g = guarded(s.ctx, 1, W);
      run(s.ctx, [&](Cmd& cmd) { mean_rows(cmd, ad.col_slice(0, W), g.view.buf); });
      expect_close("mean_rows", read_checked(s.ctx, g), ref, 1e-12);
    }
  }
  Mat a = alloc_mat(s.ctx, 4, 6), b = alloc_mat(s.ctx, 3, 6);
  auto cmd = s.ctx.new_cmd();
  CHECK_THROWS_WITH_AS(copy(*cmd, a.col_slice(0, 5), a), doctest::Contains("widths differ"), evla::Error);
  CHECK_THROWS_WITH_AS(copy(*cmd, a, b), doctest::Contains("one row"), evla::Error);
}

EVLA_VK_TEST("vulkan: count_nonfinite finds every NaN and Inf of a strided view, nothing else") {
  Scope s;
  for (auto [R, C] : {std::pair<uint32_t, uint32_t>{1, 1}, {7, 3}, {81, 128}, {300, 65}}) {
    INFO("shape " << R << " x " << C);
    std::vector<float> a = random_vec(size_t(R) * C, 5 + R, -1e30f, 1e30f);  // huge but finite
    Mat clean = upload_mat(s.ctx, a, R, C, C + 2);
    Guarded out = guarded(s.ctx, 1, 1);
    run(s.ctx, [&](Cmd& cmd) { count_nonfinite(cmd, clean, out.view.buf); });
    CHECK(read_checked(s.ctx, out)[0] == 0.f);
    size_t want = 0;
    for (size_t i = 0; i < a.size(); i += 37, ++want)
      a[i] = (want % 3 == 0) ? NAN : (want % 3 == 1 ? INFINITY : -INFINITY);
    a.back() = NAN;
    if (a.size() % 37 != 1) ++want;  // the last element was not already counted
    Mat bad = upload_mat(s.ctx, a, R, C, C + 2);
    Guarded out2 = guarded(s.ctx, 1, 1);
    run(s.ctx, [&](Cmd& cmd) { count_nonfinite(cmd, bad, out2.view.buf); });
    CHECK(read_checked(s.ctx, out2)[0] == float(want));
  }
}
