// Shared helpers for the kernel reference tests (tests/test_kernels_*.cpp): deterministic random
// data, row-strided buffers, and the normwise relative error used by every tolerance:
//   err(a, ref) = max_i |a_i - ref_i| / max(max_i |ref_i|, 1e-30)
// (max-norm relative error; robust for outputs that cross zero, unlike elementwise relative error).
#pragma once
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <random>
#include <vector>

#include "kernels/kernels.h"
#include "core/tensor.h"

namespace evla::ktest {

// OpenBLAS runs single-threaded inside our pool, as in the runtime (set once at start-up).
inline const bool kBlasSingleThreaded = (cpu::init_blas_single_thread(), true);

struct Rng {
  std::mt19937_64 g;
  explicit Rng(uint64_t seed) : g(seed) {}
  float normal(float sd = 1.f) { return std::normal_distribution<float>(0.f, sd)(g); }
  float uniform(float lo, float hi) { return std::uniform_real_distribution<float>(lo, hi)(g); }
  int pick(int lo, int hi) { return std::uniform_int_distribution<int>(lo, hi)(g); }
  std::vector<float> normals(size_t n, float sd = 1.f) {
    std::vector<float> v(n);
    for (auto& x : v) x = normal(sd);
    return v;
  }
};

// A [rows, cols] matrix stored with row stride ld >= cols (padding filled with a sentinel so
// writes outside the view are detectable).
struct Mat {
  int64_t rows = 0, cols = 0, ld = 0;
  std::vector<float> buf;
  static constexpr float kSentinel = 12345.f;
  Mat(int64_t r, int64_t c, int64_t pad = 0) : rows(r), cols(c), ld(c + pad),
      buf(static_cast<size_t>(std::max<int64_t>(1, r * (c + pad))), kSentinel) {}
  Tensor t() {
    Tensor x(buf.data(), {rows, cols});
    x.stride[0] = ld;
    return x;
  }
  float& at(int64_t r, int64_t c) { return buf[static_cast<size_t>(r * ld + c)]; }
  float at(int64_t r, int64_t c) const { return buf[static_cast<size_t>(r * ld + c)]; }
  void randn(Rng& rng, float sd = 1.f) {
    for (int64_t r = 0; r < rows; ++r)
      for (int64_t c = 0; c < cols; ++c) at(r, c) = rng.normal(sd);
  }
  std::vector<double> dense() const {
    std::vector<double> d(static_cast<size_t>(rows * cols));
    for (int64_t r = 0; r < rows; ++r)
      for (int64_t c = 0; c < cols; ++c) d[static_cast<size_t>(r * cols + c)] = at(r, c);
    return d;
  }
  bool padding_intact() const {
    for (int64_t r = 0; r < rows; ++r)
      for (int64_t c = cols; c < ld; ++c)
        if (at(r, c) != kSentinel) return false;
    return true;
  }
};

template <class A, class B>
double rel_err(const A& a, const B& ref) {
  double num = 0, den = 0;
  REQUIRE(a.size() == ref.size());
  for (size_t i = 0; i < ref.size(); ++i) {
    const double d = std::fabs(static_cast<double>(a[i]) - static_cast<double>(ref[i]));
    if (!(d <= num)) num = d;  // NaN propagates as a failure
    den = std::max(den, std::fabs(static_cast<double>(ref[i])));
  }
  return num / std::max(den, 1e-30);
}

inline std::vector<double> to_double(const std::vector<float>& v) {
  return std::vector<double>(v.begin(), v.end());
}

// y[M, N] = x[M, K] w[N, K]^T + b
inline std::vector<double> matmul_ref(const std::vector<double>& x, const std::vector<double>& w,
                                      const float* b, int64_t M, int64_t K, int64_t N) {
  std::vector<double> y(static_cast<size_t>(M * N));
  for (int64_t i = 0; i < M; ++i)
    for (int64_t j = 0; j < N; ++j) {
      double s = b ? b[j] : 0.0;
      for (int64_t k = 0; k < K; ++k) s += x[i * K + k] * w[j * K + k];
      y[i * N + j] = s;
    }
  return y;
}

// One y[M, N] (+)= x[M, K] w[N, K]^T case of a raw GEMM kernel against the double reference:
// random x (row padding padx), w scaled by 1/sqrt(K), y (padding pady) and accumulate flag;
// run(x, w, y, accumulate) calls the kernel and returns whether it ran. Returns the normwise
// relative error, after checking that the padding of y is intact.
template <class Run>
double gemm_case(Rng& rng, int64_t M, int64_t N, int64_t K, int64_t padx, int64_t pady, Run&& run) {
  const bool acc = rng.pick(0, 1);
  INFO("accumulate " << acc << " padx " << padx << " pady " << pady);
  Mat x(M, K, padx), w(N, K), y(M, N, pady);
  x.randn(rng);
  w.randn(rng, 1.f / std::sqrt(static_cast<float>(K)));
  y.randn(rng);
  auto ref = matmul_ref(x.dense(), w.dense(), nullptr, M, K, N);
  if (acc) {
    auto y0 = y.dense();
    for (size_t i = 0; i < ref.size(); ++i) ref[i] += y0[i];
  }
  REQUIRE(run(x, w, y, acc));
  CHECK(y.padding_intact());
  return rel_err(y.dense(), ref);
}

}  // namespace evla::ktest
