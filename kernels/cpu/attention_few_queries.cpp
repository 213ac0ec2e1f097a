// Attention for a few query rows against many keys (attention_few_queries.h).
//
// The general kernel (attention.cpp) transposes each K tile and copies each V tile so that its
// micro-tiles of 8 query rows x 32 keys stream contiguous memory; with 17 rows nothing amortises
// that packing, a large share of the DiT cross-attention's time. Here the query rows sit in
// the 16 lanes of a register instead: Q is transposed once per head (hd x 16 floats), so the
// scores of 8 keys x 16 queries accumulate from broadcasts of K's own row-major elements, the
// softmax runs down the keys lane-wise (no horizontal reductions), and P V reads V's rows in
// place, 8 or 9 query rows x up to 48 features per pass. A 17th row (the state token) gets its
// scores as dot products (8 keys reduced across lanes at once) and rides along in the P V pass.
// The whole score block is kept (Tk x 16 floats: 16 KiB at 256 keys), so the softmax is exact in
// one pass, without online rescaling; its maxima come out of the scores pass. Heads run in
// groups, each pass over the keys outermost (see group()), so K and V stream row by row.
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
constexpr int64_t kPvKeys = 32;  // keys per P V block: its V rows, for the whole group, in L2
// Score blocks of one head group (Tk x 17 floats per head): up to 4 MiB, all of GR00T's 32 DiT
// heads up to 1024 keys. Larger groups are faster even past L2, where the score blocks come
// back from L3 in sequence.
constexpr int64_t kGroupScoreBytes = 4 << 20;

// Per head i of a group: its slices of one buffer, each 64-byte aligned.
struct Scratch {
  std::vector<float> buf;
  int hd = 0;
  int64_t tk16 = 0;       // Tk rounded up to 16
  float* qt = nullptr;    // [G][hd][16] scaled queries, transposed (rows >= nq are zero)
  float* q1 = nullptr;    // [G][hd] the 17th query row, scaled
  float* st = nullptr;    // [G][tk16][16] scores, then probabilities, one key per row
  float* s1 = nullptr;    // [G][tk16] the 17th row's scores, then probabilities
  float* mx = nullptr;    // [G][16] the lanes' running maxima
  float* inv = nullptr;   // [G][32] 1 / the rows' sums (lane 16: the 17th row)
  float* zero = nullptr;  // [hd] stands in for the keys past Tk of a last micro-tile
  void reserve(int G, int64_t Tk, int head_dim) {
    hd = head_dim;
    tk16 = (Tk + 15) / 16 * 16;
    const int64_t per_head = hd * kLanesQ + hd + tk16 * kLanesQ + tk16 + 16 + 32;
    qt = grow_aligned64(buf, static_cast<size_t>(G * per_head + hd));
    q1 = qt + G * hd * kLanesQ;  // every size here is a multiple of 16 floats
    st = q1 + G * hd;
    s1 = st + G * tk16 * kLanesQ;
    mx = s1 + G * tk16;
    inv = mx + G * 16;
    zero = inv + G * 32;
    std::fill(zero, zero + hd, 0.f);
  }
  float* qt_of(int i) const { return qt + i * hd * kLanesQ; }
  float* q1_of(int i) const { return q1 + i * hd; }
  float* st_of(int i) const { return st + i * tk16 * kLanesQ; }
  float* s1_of(int i) const { return s1 + i * tk16; }
};

// Head i, keys j0 .. j0 + 8: st[j][lane] = sum_d qt[d][lane] k[j][d] (keys past Tk read the
// zero row; those rows of st are never read), the lanes' maxima updated, and when ONE the 17th
// row's s1[j] = q1 . k[j] while the 8 rows are in L1 (8 dot products reduced across lanes at
// once). The head_dim loop unrolled: every broadcast then addresses its key row by a constant
// offset (a multiply-add with a base + index operand costs an extra micro-op on Intel cores).
template <int HD, bool ONE>
void scores_block(const Scratch& sc, int i, const float* k, int64_t ldk, int64_t j0, int64_t Tk) {
  const int hd = HD ? HD : sc.hd;
  const float* qt = sc.qt_of(i);
  const float* kr[kKeys];
  for (int u = 0; u < kKeys; ++u) kr[u] = j0 + u < Tk ? k + (j0 + u) * ldk : sc.zero;
  __m512 acc[kKeys];
  for (int u = 0; u < kKeys; ++u) acc[u] = _mm512_setzero_ps();
#pragma GCC unroll 128
  for (int d = 0; d < hd; ++d) {
    const __m512 qv = _mm512_load_ps(qt + d * kLanesQ);
    for (int u = 0; u < kKeys; ++u) acc[u] = _mm512_fmadd_ps(_mm512_set1_ps(kr[u][d]), qv, acc[u]);
  }
  float* st = sc.st_of(i) + j0 * kLanesQ;
  for (int u = 0; u < kKeys; ++u) _mm512_store_ps(st + u * kLanesQ, acc[u]);
  const int64_t valid = std::min<int64_t>(kKeys, Tk - j0);
  __m512 m = _mm512_load_ps(sc.mx + i * 16);
  for (int u = 0; u < kKeys; ++u)
    if (u < valid) m = max16(m, acc[u]);
  _mm512_store_ps(sc.mx + i * 16, m);
  if (ONE) {
    const float* q1 = sc.q1_of(i);
    V16f part[kKeys];
    for (int u = 0; u < kKeys; ++u) {
      __m512 a = _mm512_setzero_ps();
#pragma GCC unroll 8
      for (int d = 0; d < hd; d += 16)
        a = _mm512_fmadd_ps(_mm512_load_ps(q1 + d), _mm512_loadu_ps(kr[u] + d), a);
      part[u] = reinterpret_cast<V16f>(a);
    }
    const V16f r = reduce_rows8(part, [](V16f x, V16f y) { return x + y; });
    _mm512_mask_storeu_ps(sc.s1_of(i) + j0, 0xff, reinterpret_cast<__m512>(r));
  }
}

// Softmax down the keys, per lane, given the lanes' maxima: st becomes exp(s - max); returns
// the sums. Two named accumulators: an array indexed by j % 4 would live on the stack, every
// add a store-forwarding round trip.
__m512 softmax_lanes(float* st, int64_t Tk, __m512 mx) {
  __m512 l0 = _mm512_setzero_ps(), l1 = _mm512_setzero_ps();
  int64_t j = 0;
  for (; j + 2 <= Tk; j += 2) {
    float* row = st + j * kLanesQ;
    const __m512 p0 = exp512_nonpositive(_mm512_sub_ps(_mm512_load_ps(row), mx));
    const __m512 p1 = exp512_nonpositive(_mm512_sub_ps(_mm512_load_ps(row + kLanesQ), mx));
    _mm512_store_ps(row, p0);
    _mm512_store_ps(row + kLanesQ, p1);
    l0 = _mm512_add_ps(l0, p0);
    l1 = _mm512_add_ps(l1, p1);
  }
  if (j < Tk) {
    float* row = st + j * kLanesQ;
    const __m512 p0 = exp512_nonpositive(_mm512_sub_ps(_mm512_load_ps(row), mx));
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
    const __m512 p = exp512_nonpositive(_mm512_sub_ps(_mm512_loadu_ps(s1 + j), mx));
    _mm512_storeu_ps(s1 + j, p);
    l = _mm512_add_ps(l, p);
  }
  if (j < Tk) {
    const __m512 p = _mm512_maskz_mov_ps(
        tail, exp512_nonpositive(_mm512_sub_ps(_mm512_maskz_loadu_ps(tail, s1 + j), mx)));
    _mm512_mask_storeu_ps(s1 + j, tail, p);
    l = _mm512_add_ps(l, p);
  }
  return hsum512(l);
}

// Head i, output rows r0 .. r0 + 8 (lanes of st) and, when ONE, the 17th row (s1), columns
// dc .. dc + 16 NV, keys j0 .. j1: o += sum_j p[j] v[j], o written fresh on the first block and
// scaled by the rows' 1 / sum on the last. Rows >= nrows are computed but not loaded or stored.
template <int NV, bool ONE>
void pv_pass(const Scratch& sc, int i, const float* v, int64_t ldv, int64_t j0, int64_t j1,
             bool first, bool last, int r0, int nrows, int dc, float* o, int64_t ldo) {
  constexpr int R = ONE ? 9 : 8;
  const float* inv = sc.inv + i * 32;
  __m512 acc[R][NV];
  for (int r = 0; r < R; ++r) {
    const int row = ONE && r == 8 ? 16 : r0 + r;
    for (int u = 0; u < NV; ++u)
      acc[r][u] = first || row >= nrows ? _mm512_setzero_ps()
                                        : _mm512_loadu_ps(o + row * ldo + dc + 16 * u);
  }
  const float* st = sc.st_of(i);
  const float* s1 = sc.s1_of(i);
  for (int64_t j = j0; j < j1; ++j) {
    const float* vr = v + j * ldv + dc;
    __m512 vv[NV];
    for (int u = 0; u < NV; ++u) vv[u] = _mm512_loadu_ps(vr + 16 * u);
    const float* p = st + j * kLanesQ + r0;
    for (int r = 0; r < R; ++r) {
      const __m512 b = _mm512_set1_ps(ONE && r == 8 ? s1[j] : p[r]);
      for (int u = 0; u < NV; ++u) acc[r][u] = _mm512_fmadd_ps(b, vv[u], acc[r][u]);
    }
  }
  for (int r = 0; r < R; ++r) {
    const int row = ONE && r == 8 ? 16 : r0 + r;
    if (row >= nrows) continue;
    const __m512 s = _mm512_set1_ps(last ? inv[ONE && r == 8 ? 16 : r0 + r] : 1.f);
    for (int u = 0; u < NV; ++u)
      _mm512_storeu_ps(o + row * ldo + dc + 16 * u, _mm512_mul_ps(acc[r][u], s));
  }
}

template <bool ONE>
void pv_rows(const Scratch& sc, int i, const float* v, int64_t ldv, int64_t j0, int64_t j1,
             bool first, bool last, int r0, int nrows, float* o, int64_t ldo) {
  for (int dc = 0; dc < sc.hd; dc += 48) {
    switch (std::min(3, (sc.hd - dc) / 16)) {
      case 3: pv_pass<3, ONE>(sc, i, v, ldv, j0, j1, first, last, r0, nrows, dc, o, ldo); break;
      case 2: pv_pass<2, ONE>(sc, i, v, ldv, j0, j1, first, last, r0, nrows, dc, o, ldo); break;
      default: pv_pass<1, ONE>(sc, i, v, ldv, j0, j1, first, last, r0, nrows, dc, o, ldo); break;
    }
  }
}

// qt[d][r] = q[r][d] * scale for r < lanes, 0 above, by 16 x 16 blocks transposed in
// registers (cheaper than a gather per column or a scalar copy).
void transpose_queries(float* qt, const float* q, int64_t ldq, int lanes, int hd, float scale) {
  for (int d0 = 0; d0 < hd; d0 += 16) {  // hd % 16 == 0
    V16f r[16];
    for (int i = 0; i < kLanesQ; ++i)
      r[i] = reinterpret_cast<V16f>(i < lanes ? _mm512_loadu_ps(q + i * ldq + d0)
                                              : _mm512_setzero_ps());
    transpose16(r);
    for (int c = 0; c < 16; ++c)
      _mm512_store_ps(qt + (d0 + c) * kLanesQ, reinterpret_cast<__m512>(r[c] * scale));
  }
}

// Heads h0 .. h0 + G, every pass over the keys outermost and the heads inside it: each block
// of key rows is then read across the group's columns in ascending order, a stream the
// hardware prefetchers follow. One head at a time would read its K and V columns alone, rows a
// fused row (6 KiB for GR00T's DiT) apart, each in its own page: no prefetcher follows that,
// and K and V would come from L3 line by line.
template <int HD>
void group(const AttentionHeads& a, int64_t h0, int G, Scratch& sc) {
  const int hd = a.head_dim, nq = static_cast<int>(a.Tq);
  const int64_t Tk = a.Tk;
  const int lanes = std::min(nq, kLanesQ);
  const bool one = nq > kLanesQ;  // the 17th row
  auto kv_col = [&](int i) { return (h0 + i) / a.group * hd; };
  for (int i = 0; i < G; ++i) {
    const float* q = a.q + (h0 + i) * hd;
    transpose_queries(sc.qt_of(i), q, a.ldq, lanes, hd, a.scale);
    if (one)
      for (int d = 0; d < hd; ++d) sc.q1_of(i)[d] = q[kLanesQ * a.ldq + d] * a.scale;
    _mm512_store_ps(sc.mx + i * 16, _mm512_set1_ps(-INFINITY));
  }
  for (int64_t j0 = 0; j0 < Tk; j0 += kKeys)
    for (int i = 0; i < G; ++i) {
      if (one) scores_block<HD, true>(sc, i, a.k + kv_col(i), a.ldk, j0, Tk);
      else scores_block<HD, false>(sc, i, a.k + kv_col(i), a.ldk, j0, Tk);
    }
  for (int i = 0; i < G; ++i) {
    float* inv = sc.inv + i * 32;
    const __m512 sums = softmax_lanes(sc.st_of(i), Tk, _mm512_load_ps(sc.mx + i * 16));
    _mm512_store_ps(inv, _mm512_div_ps(_mm512_set1_ps(1.f), sums));
    inv[16] = one ? 1.f / softmax_one(sc.s1_of(i), Tk) : 0.f;
  }
  for (int64_t j0 = 0; j0 < Tk; j0 += kPvKeys) {
    const int64_t j1 = std::min(Tk, j0 + kPvKeys);
    const bool first = j0 == 0, last = j1 == Tk;
    for (int i = 0; i < G; ++i) {
      const float* v = a.v + kv_col(i);
      float* o = a.o + (h0 + i) * hd;
      pv_rows<false>(sc, i, v, a.ldv, j0, j1, first, last, 0, lanes, o, a.ldo);
      if (lanes > 8) {
        if (one) pv_rows<true>(sc, i, v, a.ldv, j0, j1, first, last, 8, nq, o, a.ldo);
        else pv_rows<false>(sc, i, v, a.ldv, j0, j1, first, last, 8, lanes, o, a.ldo);
      }
    }
  }
}

}  // namespace

void attend_few_queries(const AttentionHeads& a, int64_t h0, int64_t h1) {
  if (h1 <= h0) return;
  if (a.Tk == 0) {  // no key: zeros, as the general kernel gives a row that sees none
    for (int r = 0; r < a.Tq; ++r)
      std::fill(a.o + r * a.ldo + h0 * a.head_dim, a.o + r * a.ldo + h1 * a.head_dim, 0.f);
    return;
  }
  const int64_t per_head = ((a.Tk + 15) / 16 * 16) * (kLanesQ + 1) * int64_t{sizeof(float)};
  const int64_t most = std::max<int64_t>(1, kGroupScoreBytes / per_head);
  const int64_t groups = (h1 - h0 + most - 1) / most;
  const int G = static_cast<int>((h1 - h0 + groups - 1) / groups);
  thread_local Scratch sc;
  sc.reserve(G, a.Tk, a.head_dim);
  for (int64_t h = h0; h < h1; h += G) {
    const int g = static_cast<int>(std::min<int64_t>(G, h1 - h));
    switch (a.head_dim) {
      case 32: group<32>(a, h, g, sc); break;
      case 48: group<48>(a, h, g, sc); break;
      case 64: group<64>(a, h, g, sc); break;
      case 128: group<128>(a, h, g, sc); break;
      default: group<0>(a, h, g, sc); break;
    }
  }
}

#else

bool few_queries_applies(int64_t, int64_t, const AttentionShape&) { return false; }
void attend_few_queries(const AttentionHeads&, int64_t, int64_t) {}

#endif

}  // namespace evla::cpu
