// AVX-512 helpers shared by the CPU kernels (included by files that test __AVX512F__ first):
// exp_approx on 16 lanes and the lane reductions of one zmm register.
#pragma once
#ifdef __AVX512F__
#include <immintrin.h>

#include <cstdint>

namespace evla::cpu {

// exp_approx (activations_inl.h) on 16 lanes: the same range reduction and polynomial. The
// auto-vectorised scalar loop runs at 256 bits with per-lane selects (GCC's default vector
// width for Intel targets), a large share of self-attention's time.
// The clamp, shift and half extractions go through the vector extension: GCC 12's max/min/slli/
// extract intrinsics trip -Wuninitialized inside its own header. A NaN input stays NaN.
typedef float V16f __attribute__((vector_size(64)));
typedef int32_t V16i __attribute__((vector_size(64)));
typedef float V8f __attribute__((vector_size(32)));
typedef float V4f __attribute__((vector_size(16)));

// Lane-wise max through the vector extension (GCC 12's max intrinsics trip -Wuninitialized
// inside its own header): b where a < b, else a, so a NaN in b is skipped.
inline __m512 max16(__m512 a, __m512 b) {
  const V16f x = reinterpret_cast<V16f>(a), y = reinterpret_cast<V16f>(b);
  return reinterpret_cast<__m512>(x < y ? y : x);
}

// exp512 past its clamp: x in [-87.3, 88.3], or NaN (which stays NaN).
inline __m512 exp512_clamped(__m512 x) {
  const __m512 big = _mm512_set1_ps(12582912.f);  // 1.5*2^23: round to nearest
  const __m512 kf = _mm512_fmadd_ps(x, _mm512_set1_ps(1.44269504088896341f), big);
  const __m512 n = _mm512_sub_ps(kf, big);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 p = _mm512_set1_ps(1.9875691500e-4f);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.3981999507e-3f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(8.3334519073e-3f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(4.1665795894e-2f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.6666665459e-1f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(5.0000001201e-1f));
  // p r^2 + r + 1 as (p r + 1) r + 1: two multiply-adds instead of a multiply and two.
  const __m512 one = _mm512_set1_ps(1.f);
  const __m512 e = _mm512_fmadd_ps(_mm512_fmadd_ps(p, r, one), r, one);
  // e * 2^n in one instruction (n is integral, -126..127 after the clamp): the same product as
  // exp_approx's multiply by the exponent bits, 3 integer ops fewer. The all-lanes masked form:
  // GCC 12's plain _mm512_scalef_ps passes an undefined source and warns at every use.
  return _mm512_mask_scalef_ps(e, static_cast<__mmask16>(0xffff), e, n);
}

// The clamp as vmaxps / vminps with x second: they return their second operand for a NaN
// (2 instructions; the compare-and-blend of the vector extension's selects took 4). The
// all-lanes masked forms, as for scalef above.
inline __m512 exp512(__m512 x) {
  const __mmask16 all = static_cast<__mmask16>(0xffff);
  return exp512_clamped(_mm512_mask_min_ps(
      x, all, _mm512_set1_ps(88.3f), _mm512_mask_max_ps(x, all, _mm512_set1_ps(-87.3f), x)));
}

// exp512 for x <= 0 or NaN, a softmax's s - max: only the lower clamp (one instruction of ~14
// fewer); the same bits as exp512 there.
inline __m512 exp512_nonpositive(__m512 x) {
  return exp512_clamped(
      _mm512_mask_max_ps(x, static_cast<__mmask16>(0xffff), _mm512_set1_ps(-87.3f), x));
}

// x[0..n) *= c (full registers, then one masked one).
inline void scale512(float* x, int n, float c) {
  const __m512 vc = _mm512_set1_ps(c);
  int d = 0;
  for (; d + 16 <= n; d += 16) _mm512_storeu_ps(x + d, _mm512_mul_ps(_mm512_loadu_ps(x + d), vc));
  if (d < n) {
    const __mmask16 t = static_cast<__mmask16>((1u << (n - d)) - 1u);
    _mm512_mask_storeu_ps(x + d, t, _mm512_mul_ps(_mm512_maskz_loadu_ps(t, x + d), vc));
  }
}

// Lane reductions folded in halves (the order of lane_tree_sum).
inline float hsum512(__m512 v) {
  const V16f x = reinterpret_cast<V16f>(v);
  const V8f a = __builtin_shufflevector(x, x, 0, 1, 2, 3, 4, 5, 6, 7) +
                __builtin_shufflevector(x, x, 8, 9, 10, 11, 12, 13, 14, 15);
  const V4f b = __builtin_shufflevector(a, a, 0, 1, 2, 3) + __builtin_shufflevector(a, a, 4, 5, 6, 7);
  return (b[0] + b[2]) + (b[1] + b[3]);
}
inline float hmax512(__m512 v) {
  const V16f x = reinterpret_cast<V16f>(v);
  const V8f lo = __builtin_shufflevector(x, x, 0, 1, 2, 3, 4, 5, 6, 7);
  const V8f hi = __builtin_shufflevector(x, x, 8, 9, 10, 11, 12, 13, 14, 15);
  const V8f a = lo < hi ? hi : lo;
  const V4f a0 = __builtin_shufflevector(a, a, 0, 1, 2, 3), a1 = __builtin_shufflevector(a, a, 4, 5, 6, 7);
  const V4f b = a0 < a1 ? a1 : a0;
  const float c0 = b[0] < b[2] ? b[2] : b[0], c1 = b[1] < b[3] ? b[3] : b[1];
  return c0 < c1 ? c1 : c0;
}

// Reduces each of 8 registers over its 16 lanes at once: lane r of the result (r < 8) is
// op-folded v[r], with the pairing of lane_tree_sum (lanes j and j + 8, then j + 4, j + 2, j + 1),
// so a sum equals hsum512(v[r]) bit for bit. 15 two-source shuffles instead of 8 x 4 with a
// scalar tail.
template <class Op>
inline V16f reduce_rows8(const V16f* v, Op op) {
  V16f p[4], q[2];
  for (int i = 0; i < 4; ++i)  // [row 2i, row 2i+1] x 8 lanes
    p[i] = op(__builtin_shufflevector(v[2 * i], v[2 * i + 1], 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18,
                                      19, 20, 21, 22, 23),
              __builtin_shufflevector(v[2 * i], v[2 * i + 1], 8, 9, 10, 11, 12, 13, 14, 15, 24,
                                      25, 26, 27, 28, 29, 30, 31));
  for (int i = 0; i < 2; ++i)  // rows 4i .. 4i+3 x 4 lanes
    q[i] = op(__builtin_shufflevector(p[2 * i], p[2 * i + 1], 0, 1, 2, 3, 8, 9, 10, 11, 16, 17,
                                      18, 19, 24, 25, 26, 27),
              __builtin_shufflevector(p[2 * i], p[2 * i + 1], 4, 5, 6, 7, 12, 13, 14, 15, 20, 21,
                                      22, 23, 28, 29, 30, 31));
  // block k: row k lanes 0-1, row k+4 lanes 2-3
  const V16f r = op(__builtin_shufflevector(q[0], q[1], 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25,
                                            12, 13, 28, 29),
                    __builtin_shufflevector(q[0], q[1], 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26,
                                            27, 14, 15, 30, 31));
  return op(__builtin_shufflevector(r, r, 0, 4, 8, 12, 2, 6, 10, 14, 0, 4, 8, 12, 2, 6, 10, 14),
            __builtin_shufflevector(r, r, 1, 5, 9, 13, 3, 7, 11, 15, 1, 5, 9, 13, 3, 7, 11, 15));
}

// r[0..16) (16 rows of 16 floats) transposed in place: 64 two-source shuffles (pairs of floats,
// then of doubles, then two rounds of 128-bit lanes), cheaper than 16 gathers.
inline void transpose16(V16f r[16]) {
  V16f t[16];
  for (int i = 0; i < 16; i += 2) {
    t[i] = __builtin_shufflevector(r[i], r[i + 1], 0, 16, 1, 17, 4, 20, 5, 21, 8, 24, 9, 25, 12,
                                   28, 13, 29);
    t[i + 1] = __builtin_shufflevector(r[i], r[i + 1], 2, 18, 3, 19, 6, 22, 7, 23, 10, 26, 11,
                                       27, 14, 30, 15, 31);
  }
  V16f u[16];  // u[4g + c], 128-bit lane k: column 4k + c of rows 4g .. 4g + 3
  for (int g = 0; g < 4; ++g)
    for (int h = 0; h < 2; ++h) {
      const V16f x = t[4 * g + h], y = t[4 * g + 2 + h];
      u[4 * g + 2 * h] = __builtin_shufflevector(x, y, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25,
                                                 12, 13, 28, 29);
      u[4 * g + 2 * h + 1] = __builtin_shufflevector(x, y, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11,
                                                     26, 27, 14, 15, 30, 31);
    }
  for (int c = 0; c < 4; ++c) {
    // lanes (128-bit) of two registers: 0x88 takes lanes 0, 2 of each, 0xdd lanes 1, 3
    const V16f v0 = __builtin_shufflevector(u[c], u[4 + c], 0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18,
                                            19, 24, 25, 26, 27);
    const V16f w0 = __builtin_shufflevector(u[c], u[4 + c], 4, 5, 6, 7, 12, 13, 14, 15, 20, 21,
                                            22, 23, 28, 29, 30, 31);
    const V16f v1 = __builtin_shufflevector(u[8 + c], u[12 + c], 0, 1, 2, 3, 8, 9, 10, 11, 16, 17,
                                            18, 19, 24, 25, 26, 27);
    const V16f w1 = __builtin_shufflevector(u[8 + c], u[12 + c], 4, 5, 6, 7, 12, 13, 14, 15, 20,
                                            21, 22, 23, 28, 29, 30, 31);
    r[c] = __builtin_shufflevector(v0, v1, 0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18, 19, 24, 25, 26, 27);
    r[4 + c] = __builtin_shufflevector(w0, w1, 0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18, 19, 24, 25,
                                       26, 27);
    r[8 + c] = __builtin_shufflevector(v0, v1, 4, 5, 6, 7, 12, 13, 14, 15, 20, 21, 22, 23, 28, 29,
                                       30, 31);
    r[12 + c] = __builtin_shufflevector(w0, w1, 4, 5, 6, 7, 12, 13, 14, 15, 20, 21, 22, 23, 28,
                                        29, 30, 31);
  }
}

}  // namespace evla::cpu
#endif
