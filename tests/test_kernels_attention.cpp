// Reference tests for the fused attention kernel: multi-head, GQA (ratios 1, 2, 4), causal (with
// the Tk - Tq offset rule) and bidirectional, self- and cross-attention (Tq != Tk), q/k/v as
// row-strided views into a fused qkv buffer, head dims 32/64/80 (specialised) and odd ones
// (generic path), thread counts 1, 2, 3, both the dispatching `attention` (AVX2 micro-kernels on
// x86) and the portable plain-loop path, against a naive double-precision softmax(QK^T)V.
// Tolerance: normwise relative error 1e-5 (F32 dot products over head_dim and an F32 online
// softmax over up to 257 keys with a ~2-ulp expf land around 1e-6).
#include "kernels/cpu/attention_few_queries.h"
#include "kernels/cpu/attention_lanes.h"
#include "kernels/cpu/attention_internal.h"
#include "tests/test_kernels_common.h"

using namespace evla;
using namespace evla::ktest;

namespace {
constexpr double kTol = 1e-5;
double g_max_err = 0;  // worst error seen, reported once per test case

// out[Tq, H*hd] in double.
std::vector<double> attention_ref(const Tensor& q, const Tensor& k, const Tensor& v,
                                  const cpu::AttentionShape& s) {
  const int64_t Tq = q.rows(), Tk = k.rows(), hd = s.head_dim;
  const double scale = s.scale != 0 ? s.scale : 1.0 / std::sqrt(static_cast<double>(hd));
  std::vector<double> out(static_cast<size_t>(Tq * s.heads * hd), 0.0);
  std::vector<double> p(static_cast<size_t>(std::max<int64_t>(Tk, 1)));
  const int group = s.heads / s.kv_heads;
  for (int h = 0; h < s.heads; ++h) {
    const int g = h / group;
    for (int64_t i = 0; i < Tq; ++i) {
      const int64_t last = s.causal ? std::min(Tk - 1, i + (Tk - Tq)) : Tk - 1;
      if (last < 0) continue;  // no visible key: zeros
      double mx = -INFINITY;
      for (int64_t j = 0; j <= last; ++j) {
        double d = 0;
        for (int64_t c = 0; c < hd; ++c)
          d += static_cast<double>(q.row(i)[h * hd + c]) * k.row(j)[g * hd + c];
        p[j] = d * scale;
        mx = std::max(mx, p[j]);
      }
      double sum = 0;
      for (int64_t j = 0; j <= last; ++j) sum += (p[j] = std::exp(p[j] - mx));
      for (int64_t j = 0; j <= last; ++j)
        for (int64_t c = 0; c < hd; ++c)
          out[static_cast<size_t>(i * s.heads * hd + h * hd + c)] +=
              p[j] / sum * v.row(j)[g * hd + c];
    }
  }
  return out;
}

struct Case {
  int64_t Tq, Tk;
  int heads, kv_heads, hd;
  bool causal, fused;
  int threads;
};

void run_case(const Case& c, Rng& rng, float qk_sd = 1.f) {
  ThreadPool pool(c.threads);
  cpu::AttentionShape s;
  s.heads = c.heads;
  s.kv_heads = c.kv_heads;
  s.head_dim = c.hd;
  s.causal = c.causal;
  const int64_t qw = int64_t{c.heads} * c.hd, kw = int64_t{c.kv_heads} * c.hd;
  Tensor q, k, v;
  Mat fused(c.Tq, qw + 2 * kw, 3), mq(c.Tq, qw, 1), mk(c.Tk, kw, 2), mv(c.Tk, kw, 5);
  if (c.fused) {  // self-attention: q, k, v are column views of one [T, qw + 2kw] buffer
    fused.randn(rng, qk_sd);
    Tensor f = fused.t();
    q = f.col_slice(0, qw);
    k = f.col_slice(qw, kw);
    v = f.col_slice(qw + kw, kw);
  } else {
    mq.randn(rng, qk_sd);
    mk.randn(rng, qk_sd);
    mv.randn(rng);
    q = mq.t();
    k = mk.t();
    v = mv.t();
  }
  Mat out(c.Tq, qw, 7);
  Tensor ot = out.t();
  cpu::attention(pool, q, k, v, ot, s);
  const auto ref = attention_ref(q, k, v, s);
  INFO("Tq " << c.Tq << " Tk " << c.Tk << " heads " << c.heads << " kv " << c.kv_heads << " hd "
             << c.hd << " causal " << c.causal << " fused " << c.fused << " threads " << c.threads);
  const double err = rel_err(out.dense(), ref);
  g_max_err = std::max(g_max_err, err);
  CHECK(err < kTol);
  CHECK(out.padding_intact());
  // The portable plain-loop path (used off x86 and for head dims not a multiple of 8).
  Mat out2(c.Tq, qw, 2);
  Tensor o2 = out2.t();
  cpu::attention_portable(pool, q, k, v, o2, s);
  const double err2 = rel_err(out2.dense(), ref);
  g_max_err = std::max(g_max_err, err2);
  CHECK(err2 < kTol);
  CHECK(out2.padding_intact());
}
}  // namespace

TEST_CASE("kernels: attention matches a double reference over awkward shapes") {
  Rng rng(11);
  const int64_t Ts[] = {1, 7, 33, 257};
  const int hds[] = {32, 64, 80};
  const int ratios[] = {1, 2, 4};
  int n = 0;
  for (int64_t T : Ts)
    for (int hd : hds)
      for (int r : ratios)
        for (int causal = 0; causal < 2; ++causal) {
          const int kv = (T == 257) ? 1 : rng.pick(1, 2);
          const int threads = 1 + (n++ % 3);
          run_case(Case{T, T, kv * r, kv, hd, causal == 1, rng.pick(0, 1) == 1, threads}, rng);
        }
  MESSAGE("attention self: worst normwise relative error " << g_max_err);
}

TEST_CASE("kernels: attention with head_dim % 16 == 8 (SigLIP-2's 72: the AVX-512 masked PV tail)") {
  Rng rng(14);
  int n = 0;
  // Each way the masked last PV chunk is cut: 1 vector (8), 2 (24, 56), 3 (40, 72, 104).
  for (int64_t T : {1, 7, 33, 257})
    for (int hd : {8, 24, 40, 56, 72, 104})
      for (int causal = 0; causal < 2; ++causal) {
        const int r = 1 << (n % 3);
        run_case(Case{T, T, 2 * r, 2, hd, causal == 1, rng.pick(0, 1) == 1, 1 + (n % 3)}, rng);
        ++n;
      }
  run_case(Case{17, 256, 4, 4, 72, false, false, 2}, rng);  // cross-attention shape
  MESSAGE("attention head_dim 8..104 (% 16 == 8): worst normwise relative error " << g_max_err);
}

TEST_CASE("kernels: attention cross-attention (Tq != Tk), causal offset rule, generic head dims") {
  Rng rng(12);
  struct TT { int64_t q, k; };
  int n = 0;
  for (TT t : {TT{17, 80}, TT{1, 257}, TT{33, 7}, TT{7, 33}, TT{65, 64}, TT{64, 130}, TT{5, 1},
               TT{200, 3}})
    for (int causal = 0; causal < 2; ++causal) {
      // 16/24/72: the x86 micro-kernels' AVX2 (8-wide) and AVX-512 paths; 20 and 6: the plain
      // scalar fallback (no vector path takes them on x86).
      const int hds[] = {16, 24, 32, 72, 20, 6};
      const int hd = hds[n % 6];
      const int r = 1 << (n % 3);
      run_case(Case{t.q, t.k, 2 * r, 2, hd, causal == 1, false, 1 + (n % 3)}, rng);
      ++n;
    }
  MESSAGE("attention cross/generic: worst normwise relative error " << g_max_err);
}

TEST_CASE("kernels: attention over every row count of a query block (row groups and tails)") {
  // A block of n rows runs in groups of R (8 for AVX-512, 4 for AVX2 and the portable path),
  // the rest in groups of R/2, ..., 1: n = 1..17 and 64 + 1..9 reach every tail combination.
  Rng rng(15);
  int n = 0;
  for (int64_t Tq = 1; Tq <= 17; ++Tq)
    for (int causal = 0; causal < 2; ++causal) {
      const int hd = (n % 2 == 0) ? 16 : 48;
      run_case(Case{Tq, 40, 2, 2, hd, causal == 1, false, 1 + (n % 2)}, rng);
      ++n;
    }
  for (int64_t Tq = 65; Tq <= 73; ++Tq) run_case(Case{Tq, Tq, 2, 1, 64, true, false, 2}, rng);
  MESSAGE("attention row groups: worst normwise relative error " << g_max_err);
}

TEST_CASE("kernels: attention for a few query rows (the head's 17: lanes, the 17th row, key tails, GQA)") {
  // kernels/cpu/attention_few_queries.cpp takes Tq <= 17, Tk <= 1024, non-causal, head_dim % 16
  // == 0 on AVX-512 builds; elsewhere (and past those bounds) the general kernel runs the same
  // cases, so they are checked on every build.
  cpu::AttentionShape probe;
  probe.head_dim = 48;
  CHECK_FALSE(cpu::few_queries_applies(18, 256, probe));
  CHECK(cpu::few_queries_applies(17, 1024, probe) == cpu::few_queries_applies(17, 256, probe));
  CHECK_FALSE(cpu::few_queries_applies(17, 1025, probe));
  probe.causal = true;
  CHECK_FALSE(cpu::few_queries_applies(17, 256, probe));
  probe.causal = false;
  probe.head_dim = 72;
  CHECK_FALSE(cpu::few_queries_applies(17, 256, probe));
  Rng rng(16);
  int n = 0;
  for (int64_t Tq : {1, 5, 8, 9, 16, 17})
    for (int64_t Tk : {1, 7, 8, 9, 16, 23, 264, 513, 1024, 1025}) {
      const int hds[] = {16, 32, 48, 64, 80, 128};
      const int hd = hds[n % 6];
      const int kv = 1 + n % 2, r = 1 + (n / 2) % 2;
      run_case(Case{Tq, Tk, kv * r, kv, hd, false, false, 1 + (n % 2)}, rng, n % 3 == 0 ? 3.f : 1.f);
      ++n;
    }
  // More heads than one group's 4 MiB of score blocks (~60 heads at 1000-1024 keys): the heads
  // run in groups (2 x 33 with GQA, 2 x 31), each group's passes over the keys on their own.
  run_case(Case{17, 1024, 66, 33, 16, false, false, 1}, rng);
  run_case(Case{9, 1000, 62, 62, 16, false, false, 1}, rng);
  MESSAGE("attention few queries: worst normwise relative error " << g_max_err);
}

TEST_CASE("kernels: attention with the query rows in lanes (32-row items, diagonals, key bound)") {
  // kernels/cpu/attention_lanes.cpp takes bidirectional attention from 128 query rows, causal
  // from 256, head_dim % 8 == 4 from 18 rows, up to 2048 keys, on AVX-512 builds; elsewhere the
  // tiled kernel runs the same cases, so they are checked on every build.
  cpu::AttentionShape probe;
  probe.head_dim = 64;
  CHECK(cpu::lanes_applies(128, 128, probe) == cpu::lanes_applies(256, 2048, probe));
  CHECK_FALSE(cpu::lanes_applies(256, 2049, probe));
  CHECK_FALSE(cpu::lanes_applies(64, 64, probe));
  CHECK_FALSE(cpu::lanes_applies(17, 256, probe));
  const bool avx512 = cpu::lanes_applies(128, 128, probe);
  probe.causal = true;
  CHECK_FALSE(cpu::lanes_applies(255, 255, probe));
  CHECK(cpu::lanes_applies(256, 256, probe) == avx512);
  probe.causal = false;
  probe.head_dim = 66;
  CHECK_FALSE(cpu::lanes_applies(256, 256, probe));
  Rng rng(18);
  run_case(Case{128, 128, 2, 1, 64, false, true, 2}, rng);
  run_case(Case{150, 150, 2, 2, 72, false, false, 1}, rng, 3.f);  // a 22-row last item
  run_case(Case{1030, 1030, 2, 1, 16, true, false, 2}, rng, 3.f);  // causal diagonals
  run_case(Case{1024, 1040, 1, 1, 32, true, false, 1}, rng);      // causal offset 16
  run_case(Case{200, 2048, 2, 2, 16, false, false, 2}, rng);      // the key bound
  run_case(Case{200, 2049, 2, 2, 16, false, false, 1}, rng);      // past it: the tiled kernel
  for (int64_t Tq = 18; Tq <= 34; ++Tq)  // head_dim 20 / 36: every row count of one item
    run_case(Case{Tq, Tq + 5, 2, 1, Tq % 2 ? 20 : 36, Tq % 3 == 0, false, 1}, rng);
  run_case(Case{40, 30, 2, 2, 36, true, false, 1}, rng);  // causal, Tk < Tq: rows without keys
  {  // Keys past the diagonal with logits far above the seen ones: kept out of each row's max
    // (rows 992-999 share an item with keys 1000-1023, which they must not see)
    ThreadPool pool(1);
    cpu::AttentionShape s;
    s.head_dim = 16;
    s.causal = true;
    Mat q(1030, 16, 1), k(1030, 16, 2), v(1030, 16, 3), out(1030, 16, 4);
    q.randn(rng);
    k.randn(rng);
    v.randn(rng);
    Tensor qt = q.t(), kt = k.t(), vt = v.t(), ot = out.t();
    for (int64_t j = 0; j < 1030; ++j)
      for (int c = 0; c < 16; ++c) kt.row(j)[c] *= j >= 1000 ? 60.f : 1.f;  // rows 992-999 too
    cpu::attention(pool, qt, kt, vt, ot, s);
    CHECK(rel_err(out.dense(), attention_ref(qt, kt, vt, s)) < kTol);
  }
  MESSAGE("attention lanes: worst normwise relative error " << g_max_err);
}

TEST_CASE("kernels: a NaN key reaches every output row of its head, never silent zeros") {
  Rng rng(17);
  for (int64_t Tq : {17, 64, 130})  // the few-query path, the tiled one, the lanes one
    for (bool portable : {false, true}) {
      ThreadPool pool(1);
      cpu::AttentionShape s;
      s.heads = s.kv_heads = 2;
      s.head_dim = 48;
      Mat q(Tq, 96, 1), k(40, 96, 2), v(40, 96, 3), o(Tq, 96, 4);
      q.randn(rng);
      k.randn(rng);
      v.randn(rng);
      Tensor qt = q.t(), kt = k.t(), vt = v.t(), ot = o.t();
      kt.row(5)[48 + 7] = NAN;  // head 1, key 5
      if (portable) cpu::attention_portable(pool, qt, kt, vt, ot, s);
      else cpu::attention(pool, qt, kt, vt, ot, s);
      INFO("Tq " << Tq << " portable " << portable);
      bool head0_finite = true, head1_nan = true;
      for (int64_t r = 0; r < Tq; ++r)
        for (int c = 0; c < 48; ++c) {
          head0_finite = head0_finite && std::isfinite(ot.row(r)[c]);
          head1_nan = head1_nan && std::isnan(ot.row(r)[48 + c]);
        }
      CHECK(head0_finite);
      CHECK(head1_nan);
    }
}

TEST_CASE("kernels: attention keeps an exact softmax with large logits and rows without keys") {
  Rng rng(13);
  // Logits of order +-100: the online max must keep exp() in range.
  run_case(Case{33, 100, 4, 2, 32, false, false, 2}, rng, 3.f);
  run_case(Case{70, 70, 2, 1, 64, true, true, 2}, rng, 3.f);
  // Causal with Tk < Tq: the first Tq - Tk rows see no key and must be zero.
  ThreadPool pool(2);
  Mat q(5, 32), k(2, 32), v(2, 32), out(5, 32);
  q.randn(rng);
  k.randn(rng);
  v.randn(rng);
  cpu::AttentionShape s;
  s.head_dim = 32;
  s.causal = true;
  Tensor ot = out.t();
  cpu::attention(pool, q.t(), k.t(), v.t(), ot, s);
  for (int64_t r = 0; r < 3; ++r)
    for (int64_t c = 0; c < 32; ++c) CHECK(out.at(r, c) == 0.f);
  // Row 3 sees key 0 only: output == v[0].
  for (int64_t c = 0; c < 32; ++c) CHECK(out.at(3, c) == doctest::Approx(v.at(0, c)).epsilon(1e-6));
  // No keys at all (Tk = 0): zeros, not NaN.
  {
    Mat q0(3, 32), o0(3, 32);
    q0.randn(rng);
    std::vector<float> none(32);
    Tensor k0(none.data(), {0, 32}), v0(none.data(), {0, 32}), o0t = o0.t();
    cpu::AttentionShape s0;
    s0.head_dim = 32;
    cpu::attention(pool, q0.t(), k0, v0, o0t, s0);
    for (int64_t r = 0; r < 3; ++r)
      for (int64_t c = 0; c < 32; ++c) CHECK(o0.at(r, c) == 0.f);
  }
  // Bad GQA ratio is an error.
  s.heads = 3;
  s.kv_heads = 2;
  Mat q3(5, 96), k3(2, 64), v3(2, 64), o3(5, 96);
  Tensor o3t = o3.t();
  CHECK_THROWS(cpu::attention(pool, q3.t(), k3.t(), v3.t(), o3t, s));
}

TEST_CASE("kernels: attention explicit scale") {
  Rng rng(14);
  ThreadPool pool(1);
  Mat q(9, 64), k(9, 64), v(9, 64), out(9, 64);
  q.randn(rng);
  k.randn(rng);
  v.randn(rng);
  cpu::AttentionShape s;
  s.heads = 2;
  s.kv_heads = 1;
  s.head_dim = 32;
  s.scale = 0.37f;
  Tensor qt = q.t(), ot = out.t();
  Tensor kt = k.t().col_slice(0, 32), vt = v.t().col_slice(32, 32);
  cpu::attention(pool, qt, kt, vt, ot, s);
  CHECK(rel_err(out.dense(), attention_ref(qt, kt, vt, s)) < kTol);
}

TEST_CASE("kernels: attention repacks K and V on every call (same buffers, new contents)") {
  // Long sequences and GQA pack each kv head once per thread and call (HeadCache); a second call
  // on the same buffers with new keys and values (the next layer, the next step) must see them.
  Rng rng(15);
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    Mat q(200, 128), k(200, 64), v(200, 64), out(200, 128);
    cpu::AttentionShape s;
    s.heads = 4;
    s.kv_heads = 2;
    s.head_dim = 32;
    for (int call = 0; call < 2; ++call) {
      q.randn(rng);
      k.randn(rng);
      v.randn(rng);
      Tensor qt = q.t(), kt = k.t(), vt = v.t(), ot = out.t();
      cpu::attention(pool, qt, kt, vt, ot, s);
      INFO("threads " << threads << " call " << call);
      CHECK(rel_err(out.dense(), attention_ref(qt, kt, vt, s)) < kTol);
    }
  }
}
