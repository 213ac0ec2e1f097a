// The skinny GEMM (few rows against a large weight, kernels/cpu/skinny_gemm.*) against a double
// reference: row groups and weight-row tails of every size, K tails (masked loads) and several
// K blocks, more rows than its partial-sum buffer, strided x and y, accumulate; and `linear` on a
// GR00T-head shape, where it dispatches to this kernel on AVX-512 builds. Tolerance: normwise
// relative error 1e-5, as the linear tests (sgemm reaches ~1e-6 at these K).
#include "kernels/cpu/skinny_gemm.h"
#include "tests/test_kernels_common.h"

using namespace evla;
using namespace evla::ktest;

namespace {
constexpr double kTol = 1e-5;
}  // namespace

TEST_CASE("kernels: skinny_gemm matches a double reference (row and column tails, K blocks, strides, accumulate)") {
  Mat probe_x(2, 64), probe_w(8, 64), probe_y(2, 8);
  if (!cpu::skinny_gemm(probe_x.buf.data(), 64, probe_w.buf.data(), 64, probe_y.buf.data(), 8, 2, 8,
                        false)) {
    MESSAGE("skinny_gemm: not built for this target (no AVX-512); linear uses sgemm here");
    CHECK_FALSE(cpu::skinny_gemm_applies(17, 6144, 1536));
    return;
  }
  Rng rng(7);
  int cases = 0;
  double worst = 0;
  for (int64_t M : {1, 2, 3, 4, 5, 17, 32, 33, 70})
    for (int64_t N : {1, 7, 8, 9, 23})
      for (int64_t K : {5, 16, 100, 256, 257, 600}) {
        const int64_t padx = rng.pick(0, 1) * 11, pady = rng.pick(0, 1) * 3;
        INFO("M " << M << " N " << N << " K " << K);
        const double err = gemm_case(rng, M, N, K, padx, pady, [&](Mat& x, Mat& w, Mat& y, bool acc) {
          return cpu::skinny_gemm(x.buf.data(), x.ld, w.buf.data(), K, y.buf.data(), y.ld, M, N, acc);
        });
        worst = std::max(worst, err);
        CHECK(err < kTol);
        ++cases;
      }
  MESSAGE("skinny_gemm: " << cases << " cases, worst normwise relative error " << worst);
}

TEST_CASE("kernels: linear on a GR00T-head shape (17 rows, 2.25 M-float weight) matches a double reference") {
  // 17 x 1536 x 1536 is the DiT block's q/k/v/o at batch 1; skinny_gemm_applies picks the skinny
  // kernel for it on AVX-512 builds (sgemm elsewhere): both must give the reference.
  const int64_t M = 17, N = 1536, K = 1536;
  CHECK_FALSE(cpu::skinny_gemm_applies(64, N, K));    // many rows: sgemm
  CHECK_FALSE(cpu::skinny_gemm_applies(17, 128, 512));  // the tiny models' head: sgemm
  Rng rng(11);
  Mat x(M, K, 4), w(N, K), y(M, N);
  x.randn(rng);
  w.randn(rng, 1.f / std::sqrt(static_cast<float>(K)));
  std::vector<float> b = rng.normals(static_cast<size_t>(N));
  const auto ref = matmul_ref(x.dense(), w.dense(), b.data(), M, K, N);
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    Tensor xt = x.t(), wt = w.t(), yt = y.t();
    cpu::linear(pool, xt, wt, b.data(), yt);
    INFO("threads " << threads << " skinny " << cpu::skinny_gemm_applies(M, N, K));
    CHECK(rel_err(y.dense(), ref) < kTol);
  }
}

TEST_CASE("kernels: skinny_gemm on weights at every 4-byte offset from a cache line (alignment peel)") {
  // safetensors files put tensors at any 4-byte offset; when K is a multiple of 16 the kernel
  // peels the first (16 - misalignment) columns so that its main loop's loads are aligned. The
  // weight starts at each of the 16 float offsets of a 64-byte line (and K % 16 != 0: no peel).
  Mat probe_x(2, 64), probe_w(8, 64), probe_y(2, 8);
  if (!cpu::skinny_gemm(probe_x.buf.data(), 64, probe_w.buf.data(), 64, probe_y.buf.data(), 8, 2, 8,
                        false)) {
    MESSAGE("skinny_gemm: not built for this target (no AVX-512)");
    return;
  }
  Rng rng(13);
  int cases = 0;
  for (int64_t K : {16, 48, 528, 1040, 100})
    for (int64_t M : {2, 17})
      for (int64_t offset = 0; offset < 16; ++offset) {
        const int64_t N = 9;
        Mat x(M, K, 5), y(M, N);
        x.randn(rng);
        // 64-byte aligned storage with `offset` floats in front of the weight.
        std::vector<float> store(static_cast<size_t>(N * K + 32));
        const uintptr_t base = (reinterpret_cast<uintptr_t>(store.data()) + 63) & ~uintptr_t{63};
        float* w = reinterpret_cast<float*>(base) + offset;
        std::vector<float> wd = rng.normals(static_cast<size_t>(N * K));
        std::copy(wd.begin(), wd.end(), w);
        const auto ref = matmul_ref(x.dense(), std::vector<double>(wd.begin(), wd.end()), nullptr, M, K, N);
        REQUIRE(cpu::skinny_gemm(x.buf.data(), x.ld, w, K, y.buf.data(), y.ld, M, N, false));
        INFO("M " << M << " K " << K << " weight offset " << offset << " floats");
        CHECK(rel_err(y.dense(), ref) < kTol);
        ++cases;
      }
  CHECK(cases == 160);
}
