// Every kernel of kernels/kernels.h runs without heap allocation once warmed up (they are called
// inside the allocation-free Policy::step): all temporaries are on the stack or in the caller's
// scratch. The first round warms up OpenBLAS's buffer pool and the thread pool.
#include "eval/alloc_counter.h"
#include "tests/test_kernels_common.h"

using namespace evla;
using namespace evla::ktest;

TEST_CASE("kernels: no heap allocation in any kernel after warm-up") {
  if (!diag::alloc_counting_available()) {
    MESSAGE("allocation counting unavailable in this build (sanitizer); skipped");
    return;
  }
  cpu::init_blas_single_thread();
  Rng rng(51);
  ThreadPool pool(2);
  const int64_t T = 80, D = 192, F = 512, H = 6, KV = 2, hd = 32;
  Mat x(T, D), y(T, D), wq(H * hd, D), wg(F, D), wu(F, D), wd(D, F), w1(F, D), w2(D, F);
  Mat qkv(T, (H + 2 * KV) * hd), att(T, H * hd), h(T, F), pos(64, 128), pe_w(128, 192), pe_out(64, 128);
  for (Mat* m : {&x, &y, &wq, &wg, &wu, &wd, &w1, &w2, &qkv, &pos, &pe_w}) m->randn(rng, 0.1f);
  auto vecD = rng.normals(D), vecF = rng.normals(F), b128 = rng.normals(128);
  std::vector<float> scratch(static_cast<size_t>(std::max<int64_t>(
      {2 * T * F, cpu::linear_cka_scratch(T, D), cpu::cka_with_anchor_scratch(T, D), 64 * 192})));
  std::vector<float> gram(static_cast<size_t>(T * T)), small(64);
  std::vector<uint8_t> img(64 * 64 * 3, 100);
  cpu::AttentionShape s;
  s.heads = H;
  s.kv_heads = KV;
  s.head_dim = hd;
  s.causal = true;
  double norm = 0, sink = 0;
  auto round = [&] {
    Tensor xt = x.t(), yt = y.t(), qt = qkv.t(), at = att.t(), ht = h.t(), pet = pe_out.t();
    cpu::linear(pool, xt, wq.t(), nullptr, at);
    cpu::linear(pool, xt, w1.t(), vecF.data(), ht, cpu::Epilogue::Gelu);
    cpu::attention(pool, qt.col_slice(0, H * hd), qt.col_slice(H * hd, KV * hd),
                   qt.col_slice((H + KV) * hd, KV * hd), at, s);
    cpu::rmsnorm(pool, xt, vecD.data(), 1e-6f, yt);
    cpu::layernorm(pool, xt, vecD.data(), vecD.data(), 1e-6f, yt);
    cpu::layernorm(pool, xt, nullptr, nullptr, 1e-6f, yt);
    cpu::adaln_modulate(pool, xt, vecD.data(), vecD.data(), 1e-6f, yt);
    Tensor qv = qt.col_slice(0, H * hd);
    cpu::rope(pool, qv, static_cast<int>(H), static_cast<int>(hd), 10000.f, 0);
    cpu::gelu_tanh(ht.data, T * F);
    cpu::silu(ht.data, T * F);
    cpu::swiglu_mlp(pool, xt, wg.t(), wu.t(), wd.t(), yt, scratch.data(), true);
    cpu::gelu_mlp(pool, xt, w1.t(), vecF.data(), w2.t(), vecD.data(), yt, scratch.data(), false);
    cpu::gated_residual(yt, xt, vecD.data());
    cpu::add(xt.data, yt.data, yt.data, T * D);
    cpu::patch_embed(pool, img.data(), 64, 64, 8, pe_w.t(), b128.data(), pos.t(), pet, scratch.data());
    cpu::timestep_embedding(500.f, 64, small.data());
    cpu::euler_step(yt.data, xt.data, 0.25f, T * D);
    cpu::ddim_step(yt.data, xt.data, 0.5f, 0.7f, 1.f, T * D);
    sink += cpu::linear_cka(pool, xt, yt, scratch.data());
    cpu::centred_gram(pool, xt, gram.data(), &norm, scratch.data());
    sink += cpu::cka_with_anchor(pool, yt, gram.data(), norm, scratch.data());
  };
  round();
  const uint64_t before = diag::alloc_count();
  for (int i = 0; i < 3; ++i) round();
  const uint64_t after = diag::alloc_count();
  CHECK(after - before == 0);
  CHECK(std::isfinite(sink));
}
