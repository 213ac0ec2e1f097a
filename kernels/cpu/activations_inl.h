// Inline math shared by the CPU kernels: a vectorisable expf, the activations built on it, and
// lane-split reductions. Everything here is plain C++ written so that GCC/Clang auto-vectorise it
// at -O2/-O3 without -ffast-math, on x86 (SSE/AVX2/AVX-512) and on aarch64 (NEON) alike:
//  - no libm calls in hot loops (std::exp/std::tanh are scalar calls that block vectorisation);
//  - float reductions are split over kLanes independent partial sums (a fixed-size inner loop the
//    SLP vectoriser turns into vector adds), because strict IEEE order forbids the compiler from
//    reassociating a single running sum.
#pragma once
#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>

#include "kernels/cpu/avx512_inl.h"

namespace evla::cpu {

inline constexpr int kLanes = 16;

// expf with Cody-Waite range reduction and the Cephes degree-6 polynomial: max relative error
// about 2 ulp on the clamped range [-87.3, 88.3] (exp(-87.3) ~ 1.2e-38 is the smallest result;
// callers that need an exact 0 for masked entries select it explicitly).
inline float exp_approx(float x) {
  x = std::min(std::max(x, -87.3f), 88.3f);
  const float kf = x * 1.44269504088896341f + 12582912.f;  // 1.5*2^23: round to nearest
  const float n = kf - 12582912.f;
  const int32_t ki = std::bit_cast<int32_t>(kf) - 0x4B400000;
  float r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  const float e = p * r * r + r + 1.f;
  const float scale = std::bit_cast<float>(static_cast<int32_t>((ki + 127) << 23));
  return e * scale;
}

// GELU-tanh: 0.5 x (1 + tanh(u)) == x * sigmoid(2u), u = sqrt(2/pi) (x + 0.044715 x^3).
// The sigmoid form has no cancellation near 0 and needs one exp.
inline float gelu_tanh_scalar(float x) {
  constexpr float k = 0.7978845608028654f;  // sqrt(2/pi)
  const float u = k * (x + 0.044715f * x * x * x);
  return x / (1.f + exp_approx(-2.f * u));
}

inline float silu_scalar(float x) { return x / (1.f + exp_approx(-x)); }

#ifdef __AVX512F__
// The activations on 16 lanes with exp512 (GCC vectorises the scalar loops at 256 bits with
// per-lane selects on Intel targets): the same formulas, so the results match the scalar ones
// to an ulp or so (FMA contraction may differ). `n` floats; a masked last register.
template <class F>
inline void map512(float* x, int64_t n, F f) {
  int64_t i = 0;
  for (; i + 16 <= n; i += 16) _mm512_storeu_ps(x + i, f(_mm512_loadu_ps(x + i)));
  if (i < n) {
    const __mmask16 t = static_cast<__mmask16>((1u << (n - i)) - 1u);
    _mm512_mask_storeu_ps(x + i, t, f(_mm512_maskz_loadu_ps(t, x + i)));
  }
}
inline __m512 gelu_tanh512(__m512 x) {
  const __m512 x3 = _mm512_mul_ps(_mm512_mul_ps(x, x), x);
  const __m512 u = _mm512_mul_ps(_mm512_set1_ps(0.7978845608028654f),
                                 _mm512_fmadd_ps(_mm512_set1_ps(0.044715f), x3, x));
  const __m512 e = exp512(_mm512_mul_ps(_mm512_set1_ps(-2.f), u));
  return _mm512_div_ps(x, _mm512_add_ps(_mm512_set1_ps(1.f), e));
}
inline __m512 silu512(__m512 x) {
  const __m512 e = exp512(_mm512_sub_ps(_mm512_setzero_ps(), x));
  return _mm512_div_ps(x, _mm512_add_ps(_mm512_set1_ps(1.f), e));
}
#endif

inline void gelu_tanh_inplace(float* x, int64_t n) {
#ifdef __AVX512F__
  map512(x, n, gelu_tanh512);
#else
  for (int64_t i = 0; i < n; ++i) x[i] = gelu_tanh_scalar(x[i]);
#endif
}

inline void silu_inplace(float* x, int64_t n) {
#ifdef __AVX512F__
  map512(x, n, silu512);
#else
  for (int64_t i = 0; i < n; ++i) x[i] = silu_scalar(x[i]);
#endif
}

// g[i] = silu(g[i]) * u[i] (SwiGLU's gate).
inline void silu_mul_inplace(float* g, const float* u, int64_t n) {
#ifdef __AVX512F__
  int64_t i = 0;
  for (; i + 16 <= n; i += 16)
    _mm512_storeu_ps(g + i, _mm512_mul_ps(silu512(_mm512_loadu_ps(g + i)), _mm512_loadu_ps(u + i)));
  for (; i < n; ++i) g[i] = silu_scalar(g[i]) * u[i];
#else
  for (int64_t i = 0; i < n; ++i) g[i] = silu_scalar(g[i]) * u[i];
#endif
}

// The kLanes partial sums added pairwise (depth 4 instead of a 16-long dependency chain).
inline float lane_tree_sum(float* acc) {
  for (int w = kLanes / 2; w > 0; w /= 2)
    for (int j = 0; j < w; ++j) acc[j] += acc[j + w];
  return acc[0];
}

// The kLanes partial maxima, pairwise (max is exact in any order).
inline float lane_tree_max(float* acc) {
  for (int w = kLanes / 2; w > 0; w /= 2)
    for (int j = 0; j < w; ++j) acc[j] = acc[j] < acc[j + w] ? acc[j + w] : acc[j];
  return acc[0];
}

// sum x[i]
inline float lane_sum(const float* x, int64_t n) {
  float acc[kLanes] = {};
  int64_t i = 0;
  for (; i + kLanes <= n; i += kLanes)
    for (int j = 0; j < kLanes; ++j) acc[j] += x[i + j];
  float s = 0.f;
  for (; i < n; ++i) s += x[i];
  return s + lane_tree_sum(acc);
}

// sum (x[i] - c)^2
inline float lane_sum_sq_centred(const float* x, int64_t n, float c) {
  float acc[kLanes] = {};
  int64_t i = 0;
  for (; i + kLanes <= n; i += kLanes)
    for (int j = 0; j < kLanes; ++j) {
      const float d = x[i + j] - c;
      acc[j] += d * d;
    }
  float s = 0.f;
  for (; i < n; ++i) s += (x[i] - c) * (x[i] - c);
  return s + lane_tree_sum(acc);
}

// max x[i] (n >= 1)
inline float lane_max(const float* x, int64_t n) {
  float acc[kLanes];
  for (int j = 0; j < kLanes; ++j) acc[j] = -INFINITY;
  int64_t i = 0;
  for (; i + kLanes <= n; i += kLanes)
    for (int j = 0; j < kLanes; ++j) acc[j] = acc[j] < x[i + j] ? x[i + j] : acc[j];
  float m = -INFINITY;
  for (; i < n; ++i) m = m < x[i] ? x[i] : m;
  // Pairwise, not a 16-long dependency chain: the softmax of attention reduces every 64-key
  // tile of every row, where the chain's latency shows.
  const float t = lane_tree_max(acc);
  return m < t ? t : m;
}

// sum of a[i]*b[i] in double over float inputs (used where the result feeds a ratio, e.g. CKA).
inline double dot_double(const float* a, const float* b, int64_t n) {
  double acc[8] = {};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int j = 0; j < 8; ++j) acc[j] += static_cast<double>(a[i + j]) * b[i + j];
  double s = 0;
  for (; i < n; ++i) s += static_cast<double>(a[i]) * b[i];
  for (int j = 0; j < 8; ++j) s += acc[j];
  return s;
}

}  // namespace evla::cpu
