// Attention with the query rows in the lanes (attention_lanes.h).
//
// The tiled kernel (attention.cpp) keeps query rows in rows: each tile's softmax needs
// horizontal maxima and sums and an online rescale of the accumulators, and K / V are packed per
// tile. Here a work item's 32 query rows sit in the 16 lanes of two registers (Q transposed once,
// hd x 32 floats), as the few-query kernel does for 17 rows:
//  - scores of 8 keys x 32 rows accumulate from broadcasts of K's row-major elements (16
//    accumulators, 2 loads of Q^T and 8 broadcasts per 16 multiply-adds);
//  - the whole score block is kept (Tk x 32 floats), so the softmax is exact in one pass and
//    lane-wise: maxima and sums are plain vector max / add down the keys;
//  - P V accumulates O^T: 12 output columns x 32 rows from broadcasts of V's row-major elements
//    and the 2 registers of P's row (24 accumulators), V row-major as it is;
//  - Q^T is transposed by 16 x 16 blocks in registers, O^T into the output by gathers (one
//    per 16 columns of a row: transposes there are no faster);
//  - a thread copies a kv head's K and V rows once (LanesHeadCache), contiguous for the
//    prefetchers, for all its items of that head.
// Any head_dim that is a multiple of 4 fills the registers (no 16-wide column tail), so
// SigLIP's 72 runs at full width.
#include "kernels/cpu/attention_lanes.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "kernels/cpu/attention_few_queries.h"
#include "kernels/cpu/avx512_inl.h"

namespace evla::cpu {

#ifdef __AVX512F__

bool lanes_applies(int64_t Tq, int64_t Tk, const AttentionShape& s) {
  if (Tq <= kFewQueriesMax || Tk > kLanesMaxKeys || s.head_dim % 4 != 0 || s.head_dim > 256)
    return false;
  if (s.head_dim % 8 != 0) return true;  // the tiled kernel has no vector path for these
  // Where this kernel is faster than the tiled one (crossovers.h).
  return s.causal ? Tq >= kLanesMinRowsCausal : Tq >= kLanesMinRows;
}

namespace {

constexpr int kRows = static_cast<int>(kLanesRows);  // two registers of 16 lanes
constexpr int kKeys = 8;                             // keys per score micro-tile
constexpr int kCols = 12;                            // output columns per P V pass
constexpr int64_t kPvKeys = 64;                      // keys per P V block

// The lanes that see key j under the causal diagonal (row l sees keys <= diag + l): bit l set
// for l >= j - diag (j > diag).
inline uint32_t seen_lanes(int64_t j, int64_t diag) {
  const int64_t cut = std::min<int64_t>(kRows, j - diag);
  return cut >= 32 ? 0u : ~((1u << cut) - 1u);
}

struct Scratch {
  std::vector<float> buf;
  float* qt = nullptr;    // [hd][32] scaled queries, transposed (rows >= nq are zero)
  float* st = nullptr;    // [Tk8][32] scores, then probabilities, one key per row
  float* ot = nullptr;    // [hd][32] the output, transposed and normalised
  float* zero = nullptr;  // [hd] stands in for the keys past the last of a micro-tile
  void reserve(int64_t Tk, int hd) {
    const int64_t tk8 = (Tk + kKeys - 1) / kKeys * kKeys;
    const int64_t hd16 = (hd + 15) / 16 * 16;
    qt = grow_aligned64(buf, static_cast<size_t>(2 * hd16 * kRows + tk8 * kRows + hd16));
    ot = qt + hd16 * kRows;
    st = ot + hd16 * kRows;
    zero = st + tk8 * kRows;
    std::fill(zero, zero + hd, 0.f);
  }
};

// qt[d][l] = q[l][d] * scale for l < nq, 0 above, by 16 x 16 blocks transposed in registers.
void transpose_queries(float* qt, const float* q, int64_t ldq, int nq, int hd, float scale) {
  for (int half = 0; half < 2; ++half)
    for (int d0 = 0; d0 < hd; d0 += 16) {
      const int nc = std::min(16, hd - d0);
      const __mmask16 cols = static_cast<__mmask16>(nc >= 16 ? 0xffff : (1u << nc) - 1u);
      V16f r[16];
      for (int i = 0; i < 16; ++i) {
        const int l = 16 * half + i;
        r[i] = reinterpret_cast<V16f>(l < nq ? _mm512_maskz_loadu_ps(cols, q + l * ldq + d0)
                                             : _mm512_setzero_ps());
      }
      transpose16(r);
      for (int c = 0; c < nc; ++c)
        _mm512_store_ps(qt + (d0 + c) * kRows + 16 * half,
                        reinterpret_cast<__m512>(r[c] * scale));
    }
}

// Keys j0 .. j0 + 8 against the 32 rows: st[j] = scores, keys past nk read the zero row (their
// rows of st are never read). diag: key j is seen by lanes l >= j - diag only (causal), so the
// block's keys past diag are masked to -inf. The maxima m0 / m1 take the seen keys.
template <int HD>
inline void scores_block(const Scratch& sc, const float* k, int64_t ldk, int64_t j0, int64_t nk,
                         int hd_rt, int64_t diag, __m512& m0, __m512& m1) {
  const int hd = HD ? HD : hd_rt;
  const float* kr[kKeys];
  for (int u = 0; u < kKeys; ++u) kr[u] = j0 + u < nk ? k + (j0 + u) * ldk : sc.zero;
  __m512 a0[kKeys], a1[kKeys];
  for (int u = 0; u < kKeys; ++u) a0[u] = a1[u] = _mm512_setzero_ps();
  // Unrolled by 16, not fully: 64 x 26 instructions overflow the decoded-micro-op cache.
#pragma GCC unroll 16
  for (int d = 0; d < hd; ++d) {
    const __m512 q0 = _mm512_load_ps(sc.qt + d * kRows);
    const __m512 q1 = _mm512_load_ps(sc.qt + d * kRows + 16);
    for (int u = 0; u < kKeys; ++u) {
      const __m512 b = _mm512_set1_ps(kr[u][d]);
      a0[u] = _mm512_fmadd_ps(b, q0, a0[u]);
      a1[u] = _mm512_fmadd_ps(b, q1, a1[u]);
    }
  }
  const __m512 ninf = _mm512_set1_ps(-INFINITY);
  for (int u = 0; u < kKeys; ++u) {
    const int64_t j = j0 + u;
    if (j >= nk) break;
    if (j > diag) {  // lanes l < j - diag do not see key j
      const uint32_t seen = seen_lanes(j, diag);
      a0[u] = _mm512_mask_mov_ps(ninf, static_cast<__mmask16>(seen & 0xffff), a0[u]);
      a1[u] = _mm512_mask_mov_ps(ninf, static_cast<__mmask16>(seen >> 16), a1[u]);
    }
    _mm512_store_ps(sc.st + j * kRows, a0[u]);
    _mm512_store_ps(sc.st + j * kRows + 16, a1[u]);
    m0 = max16(m0, a0[u]);
    m1 = max16(m1, a1[u]);
  }
}

// P = exp(S - max) down the keys, lane-wise, in place; masked scores (-inf, keys past diag)
// give exact zeros. Returns 1 / the rows' sums (0 for a row that sees no key).
void softmax(float* st, int64_t nk, int64_t diag, __m512 m0, __m512 m1, __m512& inv0,
             __m512& inv1) {
  // A row that sees no key has max -inf: 0 instead keeps its (masked) entries from NaN.
  const __m512 ninf = _mm512_set1_ps(-INFINITY);
  m0 = _mm512_mask_mov_ps(m0, _mm512_cmp_ps_mask(m0, ninf, _CMP_EQ_OQ), _mm512_setzero_ps());
  m1 = _mm512_mask_mov_ps(m1, _mm512_cmp_ps_mask(m1, ninf, _CMP_EQ_OQ), _mm512_setzero_ps());
  __m512 l0 = _mm512_setzero_ps(), l1 = _mm512_setzero_ps();
  const int64_t open = std::min(nk, std::max<int64_t>(0, diag + 1));  // keys every row sees
  for (int64_t j = 0; j < open; ++j) {
    float* row = st + j * kRows;
    const __m512 p0 = exp512_nonpositive(_mm512_sub_ps(_mm512_load_ps(row), m0));
    const __m512 p1 = exp512_nonpositive(_mm512_sub_ps(_mm512_load_ps(row + 16), m1));
    _mm512_store_ps(row, p0);
    _mm512_store_ps(row + 16, p1);
    l0 = _mm512_add_ps(l0, p0);
    l1 = _mm512_add_ps(l1, p1);
  }
  for (int64_t j = open; j < nk; ++j) {
    float* row = st + j * kRows;
    const uint32_t seen = seen_lanes(j, diag);
    const __m512 p0 = _mm512_maskz_mov_ps(
        static_cast<__mmask16>(seen & 0xffff),
        exp512_nonpositive(_mm512_sub_ps(_mm512_load_ps(row), m0)));
    const __m512 p1 = _mm512_maskz_mov_ps(
        static_cast<__mmask16>(seen >> 16),
        exp512_nonpositive(_mm512_sub_ps(_mm512_load_ps(row + 16), m1)));
    _mm512_store_ps(row, p0);
    _mm512_store_ps(row + 16, p1);
    l0 = _mm512_add_ps(l0, p0);
    l1 = _mm512_add_ps(l1, p1);
  }
  // 1 / sum, and 0 where the sum is 0 (no key seen); a NaN sum stays NaN.
  const __m512 one = _mm512_set1_ps(1.f), zero = _mm512_setzero_ps();
  inv0 = _mm512_mask_mov_ps(_mm512_div_ps(one, l0), _mm512_cmp_ps_mask(l0, zero, _CMP_EQ_OQ), zero);
  inv1 = _mm512_mask_mov_ps(_mm512_div_ps(one, l1), _mm512_cmp_ps_mask(l1, zero, _CMP_EQ_OQ), zero);
}

// ot[d][l] (+)= sum_j p[j][l] v[j][d] for columns d0 .. d0 + C, keys j0 .. j1: written fresh on
// the first key block, scaled by inv[l] on the last.
template <int C>
void pv_columns(const Scratch& sc, const float* v, int64_t ldv, int64_t j0, int64_t j1, int d0,
                bool first, bool last, __m512 inv0, __m512 inv1) {
  float* ot = sc.ot + d0 * kRows;
  __m512 a0[C], a1[C];
  for (int c = 0; c < C; ++c) {
    a0[c] = first ? _mm512_setzero_ps() : _mm512_load_ps(ot + c * kRows);
    a1[c] = first ? _mm512_setzero_ps() : _mm512_load_ps(ot + c * kRows + 16);
  }
  const float* p = sc.st + j0 * kRows;
  const float* vr = v + j0 * ldv + d0;
  // Unrolled by 4: the loop's counters otherwise share the FMA ports once per 16 FMAs.
#pragma GCC unroll 4
  for (int64_t j = j0; j < j1; ++j, p += kRows, vr += ldv) {
    const __m512 p0 = _mm512_load_ps(p), p1 = _mm512_load_ps(p + 16);
    for (int c = 0; c < C; ++c) {
      const __m512 b = _mm512_set1_ps(vr[c]);
      a0[c] = _mm512_fmadd_ps(b, p0, a0[c]);
      a1[c] = _mm512_fmadd_ps(b, p1, a1[c]);
    }
  }
  if (last)
    for (int c = 0; c < C; ++c) {
      a0[c] = _mm512_mul_ps(a0[c], inv0);
      a1[c] = _mm512_mul_ps(a1[c], inv1);
    }
  for (int c = 0; c < C; ++c) {
    _mm512_store_ps(ot + c * kRows, a0[c]);
    _mm512_store_ps(ot + c * kRows + 16, a1[c]);
  }
}

// o[l][d] = ot[d][l] for rows l < nq: 16 columns per gather (ot's rows are 32 floats apart).
void store_rows(const Scratch& sc, float* o, int64_t ldo, int nq, int hd) {
  const __m512i down = _mm512_mullo_epi32(
      _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
      _mm512_set1_epi32(kRows));
  const __mmask16 all = static_cast<__mmask16>(0xffff);  // the masked form: GCC 12 warns on the plain one
  for (int l = 0; l < nq; ++l) {
    float* row = o + l * ldo;
    int d = 0;
    for (; d + 16 <= hd; d += 16)
      _mm512_storeu_ps(row + d, _mm512_mask_i32gather_ps(_mm512_setzero_ps(), all, down,
                                                          sc.ot + d * kRows + l, 4));
    if (d < hd) {
      const __mmask16 tail = static_cast<__mmask16>((1u << (hd - d)) - 1u);
      _mm512_mask_storeu_ps(
          row + d, tail,
          _mm512_mask_i32gather_ps(_mm512_setzero_ps(), tail, down, sc.ot + d * kRows + l, 4));
    }
  }
}

// dst[j][0..hd) = src[j * ld ..] for j < n: 16 floats per instruction (cheaper than a memmove
// call per row), the source rows, a fused row apart, prefetched 8 ahead (they come from L3).
void copy_rows(float* dst, const float* src, int64_t ld, int64_t n, int hd) {
  constexpr int64_t kAhead = 8;
  for (int64_t j = 0; j < n; ++j) {
    if (j + kAhead < n)
      for (int d = 0; d < hd; d += 16)
        _mm_prefetch(reinterpret_cast<const char*>(src + (j + kAhead) * ld + d), _MM_HINT_T0);
    const float* s = src + j * ld;
    float* t = dst + j * hd;
    int d = 0;
    for (; d + 16 <= hd; d += 16) _mm512_storeu_ps(t + d, _mm512_loadu_ps(s + d));
    if (d < hd) {
      const __mmask16 tail = static_cast<__mmask16>((1u << (hd - d)) - 1u);
      _mm512_mask_storeu_ps(t + d, tail, _mm512_maskz_loadu_ps(tail, s + d));
    }
  }
}

template <int HD>
void item(const AttentionHeads& a, int h, int64_t qb, LanesHeadCache* cache) {
  const int hd = HD ? HD : a.head_dim;
  // Blocks counted from the last row: a partial block holds the first rows, which (causal)
  // see the fewest keys; a partial last block would run 32 lanes over every key.
  const int64_t q1 = a.Tq - qb * kRows, q0 = std::max<int64_t>(0, q1 - kRows);
  const int nq = static_cast<int>(q1 - q0);
  // Causal: row l (query q0 + l) sees keys j <= q0 + l + (Tk - Tq) = diag + l.
  const int64_t diag = a.causal ? q0 + (a.Tk - a.Tq) : a.Tk;
  const int64_t nk = std::min<int64_t>(a.Tk, std::max<int64_t>(0, diag + nq));
  float* o = a.o + q0 * a.ldo + int64_t{h} * hd;
  thread_local Scratch sc;
  sc.reserve(a.Tk, hd);
  const int64_t g = h / a.group;
  const float* k = a.k + g * hd;
  const float* v = a.v + g * hd;
  int64_t ldk = a.ldk, ldv = a.ldv;
  if (cache) {
    thread_local std::vector<float> copy;
    const size_t floats = static_cast<size_t>(2 * a.Tk * hd);
    if (copy.size() < floats) copy.resize(floats);
    float* kc = copy.data();
    float* vc = kc + a.Tk * hd;
    if (cache->kv_head != g) {
      copy_rows(kc, k, ldk, a.Tk, hd);
      copy_rows(vc, v, ldv, a.Tk, hd);
      cache->kv_head = g;
    }
    k = kc;
    v = vc;
    ldk = ldv = hd;
  }
  transpose_queries(sc.qt, a.q + q0 * a.ldq + int64_t{h} * hd, a.ldq, nq, hd, a.scale);
  __m512 m0 = _mm512_set1_ps(-INFINITY), m1 = m0;
  for (int64_t j0 = 0; j0 < nk; j0 += kKeys)
    scores_block<HD>(sc, k, ldk, j0, nk, hd, diag, m0, m1);
  __m512 inv0, inv1;
  softmax(sc.st, nk, diag, m0, m1, inv0, inv1);
  // Key blocks outermost: a block's V rows and P rows stay in L1 across the column passes.
  for (int64_t j0 = 0; j0 < std::max<int64_t>(nk, 1); j0 += kPvKeys) {
    const int64_t j1 = std::min(nk, j0 + kPvKeys);
    const bool first = j0 == 0, last = j0 + kPvKeys >= nk;
    int d0 = 0;
    // 12s would leave a 4-wide tail pass (64 = 5 x 12 + 4): 8 passes of 8 are faster;
    // 128 = 10 x 12 + 8 keeps the 12s.
    if (hd % kCols == 4 && hd % 8 == 0)
      for (; d0 + 8 <= hd; d0 += 8)
        pv_columns<8>(sc, v, ldv, j0, j1, d0, first, last, inv0, inv1);
    for (; d0 + kCols <= hd; d0 += kCols)
      pv_columns<kCols>(sc, v, ldv, j0, j1, d0, first, last, inv0, inv1);
    switch (hd - d0) {  // hd % 4 == 0: a tail of 8 or 4 columns
      case 8: pv_columns<8>(sc, v, ldv, j0, j1, d0, first, last, inv0, inv1); break;
      case 4: pv_columns<4>(sc, v, ldv, j0, j1, d0, first, last, inv0, inv1); break;
      default: break;
    }
  }
  store_rows(sc, o, a.ldo, nq, hd);
}

}  // namespace

void attend_lanes(const AttentionHeads& a, int h, int64_t qb, LanesHeadCache* cache) {
  switch (a.head_dim) {
    case 64: return item<64>(a, h, qb, cache);
    case 72: return item<72>(a, h, qb, cache);
    case 128: return item<128>(a, h, qb, cache);
    default: return item<0>(a, h, qb, cache);
  }
}

#else

bool lanes_applies(int64_t, int64_t, const AttentionShape&) { return false; }
void attend_lanes(const AttentionHeads&, int, int64_t, LanesHeadCache*) {}

#endif

}  // namespace evla::cpu
