// Attention for a few query rows against many keys (attention_few_queries.h).
//
// The general kernel (attention.cpp) transposes each K tile and copies each V tile so that its
// micro-tiles of 8 query rows x 32 keys stream contiguous memory; with 17 rows nothing amortises
// that packing, and it was a third of the DiT cross-attention's time. Here the query rows sit in
// the 16 lanes of a register instead: Q is transposed once per head (hd x 16 floats), so the
// scores of 8 keys x 16 queries accumulate from broadcasts of K's own row-major elements, the
// softmax runs down the keys lane-wise (no horizontal reductions), and P V reads V's rows in
// place, 8 or 9 query rows x up to 48 features per pass. A 17th row (the state token) gets its
// scores as dot products (8 keys reduced across lanes at once) and rides along in the P V pass.
// The whole score block is kept (Tk x 16 floats: 16 KiB at 256 keys), so the softmax is exact in
// one pass, without online rescaling; its maxima come out of the scores pass.
#include "kernels/cpu/attention_few_queries.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "kernels/cpu/avx512_inl.h"

namespace evla::cpu {

#ifdef __AVX512F__

bool few_queries_applies(int64_t Tq, int64_t Tk, const AttentionShape& s) {
  return !s.causal && Tq >= 1 && Tq <= kFewQueriesMax && Tk <= kFewQueriesMaxKeys &&
         s.head_dim % 16 == 0 && s.head_dim <= 128;
}

namespace {

constexpr int kLanesQ = 16;  // query rows per register
constexpr int kKeys = 8;     // keys per score micro-tile

constexpr int64_t kAhead = 2 * kKeys;  // keys prefetched ahead (4 and 8 blocks measured slower)

// K and V rows are a whole fused row apart (several KiB, a page or more): the hardware
// prefetchers do not follow them, and a call's K and V (3 MiB for GR00T's DiT) come from L3.
// Fetching the rows kAhead keys ahead, into L2 only: 17 x 256 keys 338 -> 321-325 us into L1,
// 302-307 us into L2. Rows 6 KiB apart fall into 2 of L1's 64 sets per line, so 16 rows
// fetched ahead into L1 evicted the 8 rows in use.
inline void prefetch_rows(const float* base, int64_t ld, int64_t j0, int64_t Tk, int c0, int c1) {
  const int64_t j1 = std::min(Tk, j0 + kKeys);
  for (int64_t j = j0; j < j1; ++j)
    for (int c = c0; c < c1; c += 16)
      _mm_prefetch(reinterpret_cast<const char*>(base + j * ld + c), _MM_HINT_T1);
}

// Lane-wise max through the vector extension (GCC 12's max intrinsics trip -Wuninitialized
// inside its own header, avx512_inl.h).
inline __m512 max16(__m512 a, __m512 b) {
  const V16f x = reinterpret_cast<V16f>(a), y = reinterpret_cast<V16f>(b);
  return reinterpret_cast<__m512>(x < y ? y : x);
}

struct Scratch {
  std::vector<float> buf;
  float* qt = nullptr;    // [hd][16] scaled queries, transposed (rows >= nq are zero)
  float* q1 = nullptr;    // [hd] the 17th query row, scaled
  float* st = nullptr;    // [Tk8][16] scores, then probabilities, one key per row
  float* s1 = nullptr;    // [Tk8] the 17th row's scores, then probabilities
  float* zero = nullptr;  // [hd] stands in for the keys past Tk of a last micro-tile
  void reserve(int64_t Tk, int hd) {
    const int64_t tk8 = (Tk + kKeys - 1) / kKeys * kKeys;
    const size_t need = static_cast<size_t>(hd * kLanesQ + hd + tk8 * kLanesQ + tk8 + hd + 16);
    if (buf.size() < need) buf.resize(need);
    const auto addr = reinterpret_cast<uintptr_t>(buf.data());
    qt = buf.data() + ((64 - addr % 64) % 64) / sizeof(float);
    st = qt + hd * kLanesQ;  // 64-byte aligned: hd is a multiple of 16
    q1 = st + tk8 * kLanesQ;
    zero = q1 + hd;
    s1 = zero + hd;
    std::fill(zero, zero + hd, 0.f);
  }
};

// st[j][lane] = sum_d qt[d][lane] k[j][d] for j < Tk (8 keys per pass; the last pass reads the
// zero row for keys past Tk, and those rows of st are never read); returns the lanes' maxima.
// The head_dim loop unrolled: every broadcast then addresses its key row by a constant offset,
// and a multiply-add with a base + index operand costs an extra micro-op on Intel cores
// (17 x 256 keys, 32 heads: 302 -> 298 us; the loop alone 56% -> 76% of the FMA peak in L1).
template <int HD, bool ONE>
__m512 scores_lanes(const Scratch& sc, const float* k, int64_t ldk, int64_t Tk, int hd_rt) {
  const int hd = HD ? HD : hd_rt;
  __m512 mx = _mm512_set1_ps(-INFINITY);
  for (int64_t j0 = 0; j0 < Tk; j0 += kKeys) {
    const float* kr[kKeys];
    for (int u = 0; u < kKeys; ++u) kr[u] = j0 + u < Tk ? k + (j0 + u) * ldk : sc.zero;
    prefetch_rows(k, ldk, j0 + kAhead, Tk, 0, hd);
    __m512 acc[kKeys];
    for (int u = 0; u < kKeys; ++u) acc[u] = _mm512_setzero_ps();
#pragma GCC unroll 128
    for (int d = 0; d < hd; ++d) {
      const __m512 qv = _mm512_load_ps(sc.qt + d * kLanesQ);
      for (int u = 0; u < kKeys; ++u)
        acc[u] = _mm512_fmadd_ps(_mm512_set1_ps(kr[u][d]), qv, acc[u]);
    }
    for (int u = 0; u < kKeys; ++u) _mm512_store_ps(sc.st + (j0 + u) * kLanesQ, acc[u]);
    const int64_t valid = std::min<int64_t>(kKeys, Tk - j0);
    for (int u = 0; u < kKeys; ++u)
      if (u < valid) mx = max16(mx, acc[u]);
    if (ONE) {  // s1[j] = q1 . k[j] while the 8 rows are in L1, reduced across lanes together
      V16f part[kKeys];
      for (int u = 0; u < kKeys; ++u) {
        __m512 a = _mm512_setzero_ps();
#pragma GCC unroll 8
        for (int d = 0; d < hd; d += 16)
          a = _mm512_fmadd_ps(_mm512_load_ps(sc.q1 + d), _mm512_loadu_ps(kr[u] + d), a);
        part[u] = reinterpret_cast<V16f>(a);
      }
      const V16f r = reduce_rows8(part, [](V16f x, V16f y) { return x + y; });
      _mm512_mask_storeu_ps(sc.s1 + j0, 0xff, reinterpret_cast<__m512>(r));
    }
  }
  return mx;
}

// Softmax down the keys, per lane, given the lanes' maxima: st becomes exp(s - max); returns
// the sums. Two named accumulators: an array indexed by j % 4 lived on the stack, every add a
// store-forwarding round trip (the two passes took 16% of the kernel, this one pass 12%).
__m512 softmax_lanes(float* st, int64_t Tk, __m512 mx) {
  __m512 l0 = _mm512_setzero_ps(), l1 = _mm512_setzero_ps();
  int64_t j = 0;
  for (; j + 2 <= Tk; j += 2) {
    float* row = st + j * kLanesQ;
    const __m512 p0 = exp512(_mm512_sub_ps(_mm512_load_ps(row), mx));
    const __m512 p1 = exp512(_mm512_sub_ps(_mm512_load_ps(row + kLanesQ), mx));
    _mm512_store_ps(row, p0);
    _mm512_store_ps(row + kLanesQ, p1);
    l0 = _mm512_add_ps(l0, p0);
    l1 = _mm512_add_ps(l1, p1);
  }
  if (j < Tk) {
    float* row = st + j * kLanesQ;
    const __m512 p0 = exp512(_mm512_sub_ps(_mm512_load_ps(row), mx));
    _mm512_store_ps(row, p0);
    l0 = _mm512_add_ps(l0, p0);
  }
  return _mm512_add_ps(l0, l1);
}

// The same for the one row s1[0..Tk); returns its sum.
float softmax_one(float* s1, int64_t Tk) {
  __m512 mv = _mm512_set1_ps(-INFINITY);
  int64_t j = 0;
  for (; j + 16 <= Tk; j += 16) mv = max16(mv, _mm512_loadu_ps(s1 + j));
  const __mmask16 tail = static_cast<__mmask16>((1u << (Tk - j)) - 1u);
  if (j < Tk) mv = max16(mv, _mm512_mask_loadu_ps(_mm512_set1_ps(-INFINITY), tail, s1 + j));
  const __m512 mx = _mm512_set1_ps(hmax512(mv));
  __m512 l = _mm512_setzero_ps();
  for (j = 0; j + 16 <= Tk; j += 16) {
    const __m512 p = exp512(_mm512_sub_ps(_mm512_loadu_ps(s1 + j), mx));
    _mm512_storeu_ps(s1 + j, p);
    l = _mm512_add_ps(l, p);
  }
  if (j < Tk) {
    const __m512 p = _mm512_maskz_mov_ps(
        tail, exp512(_mm512_sub_ps(_mm512_maskz_loadu_ps(tail, s1 + j), mx)));
    _mm512_mask_storeu_ps(s1 + j, tail, p);
    l = _mm512_add_ps(l, p);
  }
  return hsum512(l);
}

// Output rows r0 .. r0 + 8 (lanes of st) and, when ONE, the 17th row (s1), columns dc .. dc + 16 NV:
// o = (sum_j p[j] v[j]) * inv. Rows >= nrows are computed but not stored.
template <int NV, bool ONE>
void pv_pass(const Scratch& sc, const float* v, int64_t ldv, int64_t Tk, int r0, int nrows,
             int dc, const float* inv, float inv1, float* o, int64_t ldo) {
  constexpr int R = ONE ? 9 : 8;
  __m512 acc[R][NV];
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < NV; ++u) acc[r][u] = _mm512_setzero_ps();
  for (int64_t j = 0; j < Tk; ++j) {
    if (j % kKeys == 0) prefetch_rows(v, ldv, j + kAhead, Tk, dc, dc + 16 * NV);
    const float* vr = v + j * ldv + dc;
    __m512 vv[NV];
    for (int u = 0; u < NV; ++u) vv[u] = _mm512_loadu_ps(vr + 16 * u);
    const float* p = sc.st + j * kLanesQ + r0;
    for (int r = 0; r < R; ++r) {
      const __m512 b = _mm512_set1_ps(ONE && r == 8 ? sc.s1[j] : p[r]);
      for (int u = 0; u < NV; ++u) acc[r][u] = _mm512_fmadd_ps(b, vv[u], acc[r][u]);
    }
  }
  for (int r = 0; r < R; ++r) {
    const int row = ONE && r == 8 ? 16 : r0 + r;
    if (row >= nrows) continue;
    const __m512 s = _mm512_set1_ps(ONE && r == 8 ? inv1 : inv[r0 + r]);
    for (int u = 0; u < NV; ++u)
      _mm512_storeu_ps(o + row * ldo + dc + 16 * u, _mm512_mul_ps(acc[r][u], s));
  }
}

template <bool ONE>
void pv_rows(const Scratch& sc, const float* v, int64_t ldv, int64_t Tk, int r0, int nrows,
             int hd, const float* inv, float inv1, float* o, int64_t ldo) {
  for (int dc = 0; dc < hd; dc += 48) {
    switch (std::min(3, (hd - dc) / 16)) {
      case 3: pv_pass<3, ONE>(sc, v, ldv, Tk, r0, nrows, dc, inv, inv1, o, ldo); break;
      case 2: pv_pass<2, ONE>(sc, v, ldv, Tk, r0, nrows, dc, inv, inv1, o, ldo); break;
      default: pv_pass<1, ONE>(sc, v, ldv, Tk, r0, nrows, dc, inv, inv1, o, ldo); break;
    }
  }
}

// qt[d][r] = q[r][d] * scale for r < lanes, 0 above: one gather per column (the scalar copy
// with its per-element select was ~6% of the kernel). Row offsets must fit the gather's 32-bit
// indices; a wider stride takes the scalar copy.
void transpose_queries(Scratch& sc, const float* q, int64_t ldq, int lanes, int hd, float scale) {
  if (ldq > INT32_MAX / kLanesQ) {
    for (int d = 0; d < hd; ++d)
      for (int r = 0; r < kLanesQ; ++r)
        sc.qt[d * kLanesQ + r] = r < lanes ? q[r * ldq + d] * scale : 0.f;
    return;
  }
  const __m512i rows = _mm512_mullo_epi32(
      _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
      _mm512_set1_epi32(static_cast<int32_t>(ldq)));
  const __mmask16 live = static_cast<__mmask16>((1u << lanes) - 1u);
  const __m512 vscale = _mm512_set1_ps(scale);
  for (int d = 0; d < hd; ++d) {
    const __m512 col = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), live, rows, q + d, 4);
    _mm512_store_ps(sc.qt + d * kLanesQ, _mm512_mul_ps(col, vscale));
  }
}

template <int HD>
void head(const float* q, int64_t ldq, const float* k, int64_t ldk, const float* v, int64_t ldv,
          float* o, int64_t ldo, int nq, int64_t Tk, int hd, float scale) {
  thread_local Scratch sc;
  sc.reserve(Tk, hd);
  const int lanes = std::min(nq, kLanesQ);
  for (int64_t j = 0; j < kAhead; j += kKeys) prefetch_rows(k, ldk, j, Tk, 0, hd);
  transpose_queries(sc, q, ldq, lanes, hd, scale);
  const bool one = nq > kLanesQ;  // the 17th row
  if (Tk == 0) {  // no key: zeros, as the general kernel gives a row that sees none
    for (int r = 0; r < nq; ++r) std::fill(o + r * ldo, o + r * ldo + hd, 0.f);
    return;
  }
  if (one)
    for (int d = 0; d < hd; ++d) sc.q1[d] = q[kLanesQ * ldq + d] * scale;
  const __m512 mx = one ? scores_lanes<HD, true>(sc, k, ldk, Tk, hd)
                        : scores_lanes<HD, false>(sc, k, ldk, Tk, hd);
  for (int64_t j = 0; j < kAhead; j += kKeys) prefetch_rows(v, ldv, j, Tk, 0, hd);
  alignas(64) float inv[kLanesQ];
  _mm512_store_ps(inv, _mm512_div_ps(_mm512_set1_ps(1.f), softmax_lanes(sc.st, Tk, mx)));
  const float inv1 = one ? 1.f / softmax_one(sc.s1, Tk) : 0.f;
  pv_rows<false>(sc, v, ldv, Tk, 0, lanes, hd, inv, inv1, o, ldo);
  if (lanes > 8) {
    if (one) pv_rows<true>(sc, v, ldv, Tk, 8, nq, hd, inv, inv1, o, ldo);
    else pv_rows<false>(sc, v, ldv, Tk, 8, lanes, hd, inv, inv1, o, ldo);
  }
}

}  // namespace

void attend_few_queries(const float* q, int64_t ldq, const float* k, int64_t ldk, const float* v,
                        int64_t ldv, float* o, int64_t ldo, int nq, int64_t Tk, int hd,
                        float scale) {
  switch (hd) {
    case 32: return head<32>(q, ldq, k, ldk, v, ldv, o, ldo, nq, Tk, hd, scale);
    case 48: return head<48>(q, ldq, k, ldk, v, ldv, o, ldo, nq, Tk, hd, scale);
    case 64: return head<64>(q, ldq, k, ldk, v, ldv, o, ldo, nq, Tk, hd, scale);
    case 128: return head<128>(q, ldq, k, ldk, v, ldv, o, ldo, nq, Tk, hd, scale);
    default: return head<0>(q, ldq, k, ldk, v, ldv, o, ldo, nq, Tk, hd, scale);
  }
}

#else

bool few_queries_applies(int64_t, int64_t, const AttentionShape&) { return false; }
void attend_few_queries(const float*, int64_t, const float*, int64_t, const float*, int64_t,
                        float*, int64_t, int, int64_t, int, float) {}

#endif

}  // namespace evla::cpu
