// The panel GEMM (a few rows against a weight packed at load, kernels/cpu/panel_gemm.*) against a
// double reference: every row-group size (1-6) and their combinations, partial last panels, K
// blocks and K tails, strided x and y, accumulate; `linear` / `gelu_mlp` / `swiglu_mlp` with
// panels on 1 and 2 threads (a thread's panel range starts mid-weight) against the same calls
// without; the streaming path (few rows, weights past L2); and the model loader packing.
// Tolerance: normwise relative error 1e-5, as the linear tests.
#include <cstdlib>
#include <memory>

#include "kernels/cpu/panel_gemm.h"
#include "tests/test_kernels_common.h"

using namespace evla;
using namespace evla::ktest;

namespace {
constexpr double kTol = 1e-5;

struct Panels {
  std::unique_ptr<float, decltype(&std::free)> p{nullptr, &std::free};
  Panels(const Mat& w) {
    const int64_t n = w.rows, K = w.cols;
    p.reset(static_cast<float*>(std::aligned_alloc(64, cpu::panel_floats(n, K) * 4 + 64)));
    const auto dense = w.dense();
    std::vector<float> wf(dense.begin(), dense.end());
    cpu::pack_panels(wf.data(), n, K, p.get());
  }
};

// panel_gemm on one random M x N x K case (x and y strides padded at random) against the double
// reference: its normwise relative error.
double panel_case(Rng& rng, int64_t M, int64_t N, int64_t K) {
  const int64_t padx = rng.pick(0, 1) * 5, pady = rng.pick(0, 1) * 3;
  return gemm_case(rng, M, N, K, padx, pady, [&](Mat& x, Mat& w, Mat& y, bool acc) {
    Panels pw(w);
    return cpu::panel_gemm(x.buf.data(), x.ld, pw.p.get(), K, y.buf.data(), y.ld, M, N, acc);
  });
}
}  // namespace

TEST_CASE("kernels: panel_gemm matches a double reference (row groups, partial panels, K blocks, strides, accumulate)") {
  if (!cpu::panel_gemm_available()) {
    MESSAGE("panel_gemm: not built for this target (no AVX-512); linear uses sgemm here");
    return;
  }
  Rng rng(21);
  int cases = 0;
  double worst = 0;
  for (int64_t M : {1, 2, 3, 4, 5, 6, 7, 11, 17, 32, 96, 97, 102, 131})  // > 96: many-rows path
    for (int64_t N : {1, 15, 64, 65, 130})
      for (int64_t K : {1, 2, 7, 128, 129, 300}) {
        INFO("M " << M << " N " << N << " K " << K);
        const double err = panel_case(rng, M, N, K);
        worst = std::max(worst, err);
        CHECK(err < kTol);
        ++cases;
      }
  MESSAGE("panel_gemm: " << cases << " cases, worst normwise relative error " << worst);
}

TEST_CASE("kernels: panel_gemm's streaming path (few rows, weights past L2) matches a double reference") {
  if (!cpu::panel_gemm_available()) return;
  Rng rng(23);
  int cases = 0;
  double worst = 0;
  // n * K >= 2^18 floats: partial last panels (N % 64), K blocks with tails (K % 64), the 1-row
  // group's paired-k loop with an odd K, and 17 rows = 6 + 6 + 5 as GR00T's DiT runs them.
  const int64_t shapes[][2] = {{1030, 257}, {2048, 128}, {700, 401}, {4096, 64}};
  for (const auto& nk : shapes)
    for (int64_t M : {1, 5, 7, 13, 17, 32, 96}) {
      const int64_t N = nk[0], K = nk[1];
      INFO("M " << M << " N " << N << " K " << K);
      REQUIRE(cpu::panel_gemm_streams(M, N, K));
      const double err = panel_case(rng, M, N, K);
      worst = std::max(worst, err);
      CHECK(err < kTol);
      ++cases;
    }
  // The tiny models' weights (at most 512 x 192) and many rows stay on the in-cache paths.
  CHECK_FALSE(cpu::panel_gemm_streams(17, 512, 192));
  CHECK_FALSE(cpu::panel_gemm_streams(72, 512, 192));
  CHECK_FALSE(cpu::panel_gemm_streams(97, 2048, 128));
  MESSAGE("panel_gemm streaming: " << cases << " cases, worst normwise relative error " << worst);
}

TEST_CASE("kernels: linear and the MLPs with packed panels agree with the unpacked calls") {
  if (!cpu::panel_gemm_available()) return;
  Rng rng(22);
  // 10 panels: a thread's range starts mid-weight. The second shape streams (panel_gemm_streams)
  // at 2-96 rows, on one thread and on each of two.
  const int64_t shapes[][3] = {{192, 640, 384}, {512, 1280, 1024}};
  for (const auto& knf : shapes)
    for (int threads : {1, 2})
      for (int64_t M : {1, 17, 72, 97, 131}) {  // 97, 131: the many-rows path
        ThreadPool pool(threads);
        const int64_t K = knf[0], N = knf[1], F = knf[2];
        if (K == 512 && M > 1 && M <= cpu::kPanelMaxRows) {
          CHECK(cpu::panel_gemm_streams(M, N / threads, K));
          CHECK(cpu::panel_gemm_streams(M, F / threads, K));
        }
        Mat x(M, K), w(N, K), y(M, N), y0(M, N);
        x.randn(rng);
        w.randn(rng, 1.f / std::sqrt(static_cast<float>(K)));
        std::vector<float> b = rng.normals(static_cast<size_t>(N));
        Panels pw(w);
        Tensor xt = x.t(), wt = w.t(), yt = y.t(), y0t = y0.t();
        INFO("threads " << threads << " rows " << M << " K " << K);
        for (cpu::Epilogue ep : {cpu::Epilogue::None, cpu::Epilogue::Gelu, cpu::Epilogue::Silu}) {
          cpu::linear(pool, xt, wt, b.data(), y0t, ep);
          cpu::linear(pool, xt, wt, b.data(), yt, ep, false, pw.p.get());
          CHECK(rel_err(y.dense(), y0.dense()) < kTol);
        }
        // gelu_mlp: fc1 [F, K], fc2 [N, F]; swiglu_mlp: gate/up [F, K], down [N, F].
        Mat w1(F, K), w2(N, F), wu(F, K);
        w1.randn(rng, 1.f / std::sqrt(static_cast<float>(K)));
        wu.randn(rng, 1.f / std::sqrt(static_cast<float>(K)));
        w2.randn(rng, 1.f / std::sqrt(static_cast<float>(F)));
        std::vector<float> b1 = rng.normals(static_cast<size_t>(F));
        Panels p1(w1), p2(w2), pu(wu);
        std::vector<float> scratch(static_cast<size_t>(2 * M * F));
        Tensor w1t = w1.t(), w2t = w2.t(), wut = wu.t();
        cpu::gelu_mlp(pool, xt, w1t, b1.data(), w2t, b.data(), y0t, scratch.data());
        cpu::gelu_mlp(pool, xt, w1t, b1.data(), w2t, b.data(), yt, scratch.data(), false,
                      {p1.p.get(), nullptr, p2.p.get()});
        CHECK(rel_err(y.dense(), y0.dense()) < kTol);
        cpu::swiglu_mlp(pool, xt, w1t, wut, w2t, y0t, scratch.data());
        cpu::swiglu_mlp(pool, xt, w1t, wut, w2t, yt, scratch.data(), false,
                        {p1.p.get(), pu.p.get(), p2.p.get()});
        CHECK(rel_err(y.dense(), y0.dense()) < kTol);
      }
}

#include "runtime/packed_weights.h"

TEST_CASE("packed weights: few-row head weights (small and GR00T-sized) and many-row vision weights are packed") {
  ModelConfig c;
  c.head.horizon = 16;  // 17 head rows
  c.image.height = c.image.width = 224;
  c.vision.patch = 14;  // 256 vision rows: the many-rows path
  const int64_t big = 1536, small_n = 128, small_k = 512;
  std::vector<float> wb(static_cast<size_t>(big * big), 0.5f), ws(static_cast<size_t>(small_n * small_k), 0.25f);
  ModelWeights w;
  DitBlockWeights blk;
  blk.q.w = Tensor(wb.data(), {big, big});           // 9 MiB at 17 rows: the streaming path
  blk.fc1.w = Tensor(ws.data(), {small_n, small_k});  // 256 KiB: panels
  w.head.blocks.push_back(blk);
  VitBlockWeights vit;
  vit.fc1.w = Tensor(wb.data(), {big, big});  // 9 MiB at 256 rows: packed
  w.vision.blocks.push_back(vit);
  PackedWeights pw;
  pw.pack(w, c);
  const DitBlockWeights& b = w.head.blocks[0];
  if (!cpu::panel_gemm_available()) {
    CHECK(pw.bytes() == 0);
    CHECK(b.fc1.panels == nullptr);
    return;
  }
  REQUIRE(b.q.panels != nullptr);
  CHECK(b.q.panels[9 * cpu::kPanelWidth + 2] == 0.5f);
  REQUIRE(b.fc1.panels != nullptr);
  REQUIRE(w.vision.blocks[0].fc1.panels != nullptr);
  CHECK(w.vision.blocks[0].fc1.panels[7 * cpu::kPanelWidth + 1] == 0.5f);
  CHECK(pw.bytes() == static_cast<size_t>(cpu::panel_floats(small_n, small_k) +
                                          2 * cpu::panel_floats(big, big)) * sizeof(float));
  CHECK(pw.released_bytes() == 0);  // heap weights, no file given
  CHECK(reinterpret_cast<uintptr_t>(b.fc1.panels) % 64 == 0);
  // Feature 3, k 5 sits at panel 0, row 5, column 3.
  CHECK(b.fc1.panels[5 * cpu::kPanelWidth + 3] == 0.25f);
}
