// linear CKA's invariances (identical inputs give 1, isotropic scaling and orthogonal rotation of
// the features leave it unchanged, a constant side gives 0) and the anchor variant
// (centred_gram + cka_with_anchor) equal to the direct value and to a double-precision
// feature-form reference. Its values at many shapes are rows of the op table
// (tests/test_op_table.cpp). Tolerance: absolute 1e-5 on CKA (a ratio in [0, 1]).
#include "tests/test_kernels_common.h"

using namespace evla;
using namespace evla::ktest;

namespace {
constexpr double kTol = 1e-5;

double cka_ref(const Mat& X, const Mat& Y) {
  const int64_t T = X.rows, D = X.cols;
  auto x = X.dense(), y = Y.dense();
  for (auto* m : {&x, &y})
    for (int64_t c = 0; c < D; ++c) {
      double mean = 0;
      for (int64_t r = 0; r < T; ++r) mean += (*m)[r * D + c];
      mean /= T;
      for (int64_t r = 0; r < T; ++r) (*m)[r * D + c] -= mean;
    }
  auto frob2 = [&](const std::vector<double>& a, const std::vector<double>& b) {
    double s = 0;
    for (int64_t i = 0; i < D; ++i)
      for (int64_t j = 0; j < D; ++j) {
        double d = 0;
        for (int64_t r = 0; r < T; ++r) d += a[r * D + i] * b[r * D + j];
        s += d * d;
      }
    return s;
  };
  const double xy = frob2(y, x), xx = frob2(x, x), yy = frob2(y, y);
  return xx > 0 && yy > 0 ? xy / std::sqrt(xx * yy) : 0.0;
}

double cka(ThreadPool& pool, Mat& x, Mat& y) {
  std::vector<float> scratch(static_cast<size_t>(cpu::linear_cka_scratch(x.rows, x.cols)));
  return cpu::linear_cka(pool, x.t(), y.t(), scratch.data());
}

// Random orthogonal D x D by Gram-Schmidt in double.
std::vector<double> orthogonal(int64_t D, Rng& rng) {
  std::vector<double> q(static_cast<size_t>(D * D));
  for (auto& v : q) v = rng.normal();
  for (int64_t i = 0; i < D; ++i) {
    for (int64_t j = 0; j < i; ++j) {
      double d = 0;
      for (int64_t k = 0; k < D; ++k) d += q[i * D + k] * q[j * D + k];
      for (int64_t k = 0; k < D; ++k) q[i * D + k] -= d * q[j * D + k];
    }
    double n = 0;
    for (int64_t k = 0; k < D; ++k) n += q[i * D + k] * q[i * D + k];
    n = std::sqrt(n);
    for (int64_t k = 0; k < D; ++k) q[i * D + k] /= n;
  }
  return q;
}
}  // namespace

TEST_CASE("kernels: linear_cka invariances and the anchor variant") {
  Rng rng(32);
  struct S { int64_t T, D; };
  for (S s : {S{16, 48}, S{48, 16}, S{33, 33}}) {
    ThreadPool pool(2);
    Mat x(s.T, s.D), y(s.T, s.D);
    x.randn(rng);
    y.randn(rng);
    for (int64_t r = 0; r < s.T; ++r)
      for (int64_t c = 0; c < s.D; ++c) y.at(r, c) += 0.5f * x.at(r, c);
    INFO("T " << s.T << " D " << s.D);
    const double base = cka(pool, x, y);
    CHECK(std::fabs(cka(pool, x, x) - 1.0) < kTol);
    // Isotropic scaling of either side.
    Mat xs = x, ys = y;
    for (auto& v : xs.buf) v *= 7.5f;
    for (auto& v : ys.buf) v *= 0.01f;
    CHECK(std::fabs(cka(pool, xs, ys) - base) < kTol);
    // Orthogonal rotation of the features (and a shift, removed by the centring).
    const auto Q = orthogonal(s.D, rng);
    Mat xr(s.T, s.D);
    for (int64_t r = 0; r < s.T; ++r)
      for (int64_t c = 0; c < s.D; ++c) {
        double acc = 0;
        for (int64_t k = 0; k < s.D; ++k) acc += x.at(r, k) * Q[k * s.D + c];
        xr.at(r, c) = static_cast<float>(acc) + 2.f;
      }
    CHECK(std::fabs(cka(pool, xr, y) - base) < kTol);
    // Anchor variant == direct.
    std::vector<float> gram(static_cast<size_t>(s.T * s.T));
    std::vector<float> sg(static_cast<size_t>(cpu::centred_gram_scratch(s.T, s.D)));
    std::vector<float> sa(static_cast<size_t>(cpu::cka_with_anchor_scratch(s.T, s.D)));
    double norm = 0;
    cpu::centred_gram(pool, y.t(), gram.data(), &norm, sg.data());
    CHECK(norm > 0);
    const double anchored = cpu::cka_with_anchor(pool, x.t(), gram.data(), norm, sa.data());
    CHECK(std::fabs(anchored - base) < kTol);
    CHECK(std::fabs(anchored - cka_ref(x, y)) < kTol);
    // A constant side gives 0 (exactly: the double column means centre it to zeros).
    Mat c(s.T, s.D);
    for (auto& v : c.buf) v = 0.1f;
    CHECK(cka(pool, c, y) == 0.0);
    CHECK(cpu::cka_with_anchor(pool, c.t(), gram.data(), norm, sa.data()) == 0.0);
  }
  // One token: everything centres to zero.
  ThreadPool pool(1);
  Mat a(1, 8), b(1, 8);
  a.randn(rng);
  b.randn(rng);
  CHECK(cka(pool, a, b) == 0.0);
}
