// The AVX-512 helpers of kernels/cpu/avx512_inl.h against their scalar definitions: exp512 vs
// exp_approx (same reduction and polynomial; FMA contraction may differ by an ulp), and the
// 8-row reductions vs hsum512 / the scalar pairwise fold (sums bit for bit, in lane_tree_sum's
// order) and vs the exact maximum. Skipped on builds without AVX-512.
#include <doctest/doctest.h>

#include <cmath>
#include <cstring>
#include <random>

#include "kernels/cpu/activations_inl.h"
#include "kernels/cpu/avx512_inl.h"

using namespace evla::cpu;

#ifdef __AVX512F__
TEST_CASE("kernels: avx512 helpers: exp512 follows exp_approx; 8-row reductions keep lane_tree_sum's order; transpose16") {
  std::mt19937 gen(3);
  std::uniform_real_distribution<float> wide(-100.f, 100.f), unit(-1.f, 1.f);
  double worst_rel = 0;
  for (int it = 0; it < 2000; ++it) {
    alignas(64) float x[16], y[16];
    for (float& v : x) v = (it % 2) ? wide(gen) : unit(gen) * 10.f;
    if (it == 0) x[0] = 0.f, x[1] = -INFINITY, x[2] = 88.3f, x[3] = -87.3f;
    _mm512_store_ps(y, exp512(_mm512_load_ps(x)));
    for (int j = 0; j < 16; ++j) {
      const float ref = exp_approx(x[j]);
      const double rel = std::fabs(static_cast<double>(y[j]) - ref) / ref;
      worst_rel = std::max(worst_rel, rel);
    }
    if (it == 0) CHECK(y[0] == 1.f);
  }
  MESSAGE("exp512 vs exp_approx: worst relative difference " << worst_rel);
  CHECK(worst_rel < 1e-6);  // a few ulp: the same polynomial with or without contraction
  alignas(64) float nan_in[16], nan_out[16];
  for (float& v : nan_in) v = NAN;
  _mm512_store_ps(nan_out, exp512(_mm512_load_ps(nan_in)));
  CHECK(std::isnan(nan_out[5]));
  _mm512_store_ps(nan_out, exp512_nonpositive(_mm512_load_ps(nan_in)));
  CHECK(std::isnan(nan_out[5]));
  // The softmax's variant: the same bits as exp512 wherever x <= 0, -inf included.
  int differ = 0;
  for (int it = 0; it < 2000; ++it) {
    alignas(64) float x[16], a[16], b[16];
    for (float& v : x) v = -std::fabs(wide(gen)) * ((it % 3) ? 1.f : 0.01f);
    if (it == 0) x[0] = 0.f, x[1] = -INFINITY, x[2] = -87.3f, x[3] = -1e30f;
    _mm512_store_ps(a, exp512(_mm512_load_ps(x)));
    _mm512_store_ps(b, exp512_nonpositive(_mm512_load_ps(x)));
    for (int j = 0; j < 16; ++j) differ += std::memcmp(&a[j], &b[j], sizeof(float)) != 0;
  }
  CHECK(differ == 0);

  for (int it = 0; it < 200; ++it) {
    alignas(64) float rows[8][16];
    V16f v[8];
    for (int r = 0; r < 8; ++r) {
      for (float& e : rows[r]) e = wide(gen) * (1.f + static_cast<float>(r));
      std::memcpy(&v[r], rows[r], sizeof rows[r]);
    }
    const V16f s = reduce_rows8(v, [](V16f a, V16f b) { return a + b; });
    const V16f m = reduce_rows8(v, [](V16f a, V16f b) { return a < b ? b : a; });
    for (int r = 0; r < 8; ++r) {
      float acc[kLanes];
      std::memcpy(acc, rows[r], sizeof acc);
      const float fold = lane_tree_sum(acc);
      CHECK(s[r] == fold);
      CHECK(s[r] == hsum512(reinterpret_cast<__m512>(v[r])));
      float mx = rows[r][0];
      for (float e : rows[r]) mx = std::max(mx, e);
      CHECK(m[r] == mx);
      CHECK(hmax512(reinterpret_cast<__m512>(v[r])) == mx);
    }
  }

  // transpose16: element (i, j) to (j, i) for every pair.
  V16f m[16];
  for (int i = 0; i < 16; ++i)
    for (int j = 0; j < 16; ++j) m[i][j] = static_cast<float>(16 * i + j);
  transpose16(m);
  int misplaced = 0;
  for (int i = 0; i < 16; ++i)
    for (int j = 0; j < 16; ++j) misplaced += m[i][j] != static_cast<float>(16 * j + i);
  CHECK(misplaced == 0);
}
#endif
