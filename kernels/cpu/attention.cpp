// Fused multi-head attention (flash-attention style) on the CPU.
//
// Work item = (query head, block of kBQ query rows); items are spread over the pool. For one item
// the keys are walked in tiles of kBK: the tile of K is transposed into a small stack buffer
// (head_dim x kBK) so the scores of one query row against the tile are a plain axpy loop over
// contiguous keys (vectorises without reassociating a reduction), the tile's softmax is folded
// into a running max / running sum per row (online softmax), and P V is accumulated as axpys over
// contiguous head_dim. When a thread runs several query blocks of one kv head (long sequences,
// GQA) it packs that head's tiles once into a per-thread buffer (HeadCache, grow-only: no heap
// allocation once a shape has run) instead of once per block. GQA: query head h reads kv head
// h / (heads / kv_heads).
// Causal: query i sees keys 0 .. i + (Tk - Tq); a row that sees no key gets zeros.
// A few query rows (the action head's 17) against up to 1024 keys go to attention_few_queries.cpp
// instead, which packs nothing.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <type_traits>
#include <vector>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#endif

#include "kernels/cpu/activations_inl.h"
#include "kernels/cpu/avx512_inl.h"
#include "kernels/cpu/attention_few_queries.h"
#include "kernels/cpu/attention_heads.h"
#include "kernels/cpu/attention_internal.h"
#include "kernels/cpu/attention_lanes.h"
#include "kernels/cpu/crossovers.h"
#include "kernels/cpu/parallel_inl.h"
#include "kernels/kernel_profile.h"
#include "kernels/kernels.h"
#include "core/error.h"

namespace evla::cpu {
namespace {

constexpr int kBK = 64;            // keys per tile
constexpr int kBQ = 64;            // query rows per work item
constexpr int kMaxHeadDim = kMaxAttentionHeadDim;  // stack buffers are sized for this

struct Views {
  const float* q; int64_t ldq;
  const float* k; int64_t ldk;
  const float* v; int64_t ldv;
  float* o; int64_t ldo;
  int64_t Tq, Tk, off;  // off = Tk - Tq (causal offset)
  bool causal;
  float scale;
  int hd;
};

// One kv head's keys and values packed for the whole sequence, as the per-tile packing would lay
// them out (K transposed per tile of kBK keys: [tiles][hd][kBK], zero-padded; V [Tk][hd]). A
// thread that runs several query blocks of the same kv head (long sequences, GQA) packs once per
// head instead of once per block and tile (the per-block packing, strided reads of the qkv
// buffer, is costly at 1024 tokens). Lives for one attention call (a new call may
// reuse the same k pointer for other data).
struct HeadCache {
  float* kT = nullptr;       // [tiles * hd * kBK]
  float* vP = nullptr;       // [Tk * hd]
  const float* k = nullptr;  // the kv head now packed (nullptr: none)
};

// Software prefetch of the next key tile's K and V rows. Rows of a fused qkv buffer are far apart
// (a few KiB), which the hardware prefetchers do not follow; without this, sequences whose K/V
// outgrow L2 run at half speed. __builtin_prefetch is a no-op where the target has none.
inline void prefetch_tile(const Views& a, const float* k, const float* v, int64_t t0,
                          int64_t kend, int hd) {
  const int64_t t1 = std::min<int64_t>(kend, t0 + kBK);
  for (int64_t j = t0; j < t1; ++j)
    for (int d = 0; d < hd; d += 16) {
      __builtin_prefetch(k + j * a.ldk + d);
      __builtin_prefetch(v + j * a.ldv + d);
    }
}

// Fixed-size (kBK) lane reductions over one score tile.
inline float tile_max(const float* s) {
  float acc[kLanes];
  for (int j = 0; j < kLanes; ++j) acc[j] = s[j];
  for (int i = kLanes; i < kBK; i += kLanes)
    for (int j = 0; j < kLanes; ++j) acc[j] = acc[j] < s[i + j] ? s[i + j] : acc[j];
  return lane_tree_max(acc);
}
inline float tile_sum(const float* s) {
  float acc[kLanes] = {};
  for (int i = 0; i < kBK; i += kLanes)
    for (int j = 0; j < kLanes; ++j) acc[j] += s[i + j];
  return lane_tree_sum(acc);
}
static_assert(kBK % kLanes == 0);

// One (head, query block). q/k/v/o point at the head's first column.
template <int HD>
void attend_block(const Views& a, const float* q, const float* k, const float* v, float* o,
                  int64_t q0, int64_t nq, HeadCache*) {
  const int hd = HD ? HD : a.hd;
  alignas(64) float kT[kMaxHeadDim * kBK];
  alignas(64) float acc[kBQ * kMaxHeadDim];
  alignas(64) float s[kBK];
  alignas(64) float qs[kMaxHeadDim];
  float m[kBQ], l[kBQ];
  for (int64_t i = 0; i < nq; ++i) {
    m[i] = -INFINITY;
    l[i] = 0.f;
    std::fill(acc + i * hd, acc + (i + 1) * hd, 0.f);
  }
  // Keys visible to the last row of the block.
  int64_t kend = a.Tk;
  if (a.causal) kend = std::min<int64_t>(a.Tk, q0 + nq + a.off);
  for (int64_t kt0 = 0; kt0 < kend; kt0 += kBK) {
    const int bk = static_cast<int>(std::min<int64_t>(kBK, kend - kt0));
    for (int j = 0; j < bk; ++j) {
      const float* kr = k + (kt0 + j) * a.ldk;
      for (int d = 0; d < hd; ++d) kT[d * kBK + j] = kr[d];
    }
    if (bk < kBK)
      for (int d = 0; d < hd; ++d)
        for (int j = bk; j < kBK; ++j) kT[d * kBK + j] = 0.f;
    prefetch_tile(a, k, v, kt0 + kBK, kend, hd);
    for (int64_t i = 0; i < nq; ++i) {
      int limit = bk;  // valid keys of this tile for row i
      if (a.causal) {
        const int64_t lim = q0 + i + a.off + 1 - kt0;
        limit = static_cast<int>(std::clamp<int64_t>(lim, 0, bk));
      }
      if (limit <= 0) continue;
      const float* qi = q + (q0 + i) * a.ldq;
      for (int d = 0; d < hd; ++d) qs[d] = qi[d] * a.scale;
      for (int j = 0; j < kBK; ++j) s[j] = 0.f;
      for (int d = 0; d < hd; ++d) {
        const float qd = qs[d];
        const float* kr = kT + d * kBK;
        for (int j = 0; j < kBK; ++j) s[j] += qd * kr[j];
      }
      for (int j = limit; j < kBK; ++j) s[j] = -INFINITY;
      const float mt = tile_max(s);
      const float mnew = std::max(m[i], mt);
      const float corr = exp_approx(m[i] - mnew);  // m = -inf: ~1e-38 times acc = 0, harmless
      for (int j = 0; j < kBK; ++j) {
        const float p = exp_approx(s[j] - mnew);
        s[j] = j < limit ? p : 0.f;
      }
      const float sum = tile_sum(s);
      l[i] = l[i] * corr + sum;
      m[i] = mnew;
      float* ai = acc + i * hd;
      if (corr != 1.f)
        for (int d = 0; d < hd; ++d) ai[d] *= corr;
      for (int j = 0; j < limit; ++j) {
        const float p = s[j];
        const float* vr = v + (kt0 + j) * a.ldv;
        for (int d = 0; d < hd; ++d) ai[d] += p * vr[d];
      }
    }
  }
  for (int64_t i = 0; i < nq; ++i) {
    float* oi = o + (q0 + i) * a.ldo;
    const float* ai = acc + i * hd;
    if (l[i] != 0.f) {  // 0: a row that saw no key; a NaN passes through (never silent zeros)
      const float inv = 1.f / l[i];
      for (int d = 0; d < hd; ++d) oi[d] = ai[d] * inv;
    } else {
      for (int d = 0; d < hd; ++d) oi[d] = 0.f;
    }
  }
}


// Portable vector of W floats through the GCC/Clang vector extension (no ISA intrinsics): it
// lowers to SSE/AVX registers on x86 and NEON q registers on aarch64, and a * b + c contracts
// to FMA where the target has one. Used off x86, and on x86 by attention_portable (tests).
struct Plain {
#if defined(__aarch64__)
  static constexpr int W = 4;  // one NEON q register
  static constexpr int R = 8;  // 16 accumulators of the 32 registers
#else
  static constexpr int W = 8;
  static constexpr int R = 4;  // 8 accumulators: fits 16 AVX2 / SSE registers
#endif
  typedef float V __attribute__((vector_size(W * sizeof(float))));
  static V zero() { return V{}; }
  static V load(const float* p) { V v; __builtin_memcpy(&v, p, sizeof(V)); return v; }
  static V loadu(const float* p) { return load(p); }
  static void store(float* p, V v) { __builtin_memcpy(p, &v, sizeof(V)); }
  static void storeu(float* p, V v) { store(p, v); }
  static V bcast(const float* p) { return V{} + *p; }
  static V fma(V a, V b, V c) { return a * b + c; }
};

// Whether a path's row groups read the query rows where they are and scale q.k in the softmax
// (AVX-512) instead of a scaled copy per block.
template <class S>
inline constexpr bool kQueriesInPlace = false;

#if defined(__AVX2__) && defined(__FMA__)
// Hand-written x86 micro-kernels, generic over the vector width: W = 8 (AVX2/FMA, ymm) or
// W = 16 (AVX-512F, zmm); head_dim must be a multiple of 8 (AVX-512: the last 8 columns of P V
// masked). Query rows go in groups of R (4 for AVX2's 16 registers, 8 for AVX-512's 32): the
// scores of R rows x 2W keys live in 2R vector accumulators while head_dim is walked (each pair
// of K loads feeds 2R FMAs), and P V updates R rows x 2W features of the accumulator per pair of
// V loads. The rows left over go in groups of R/2, R/4, ..., 1 (row_tail).
struct Avx2 {
  static constexpr int W = 8;
  static constexpr int R = 4;  // query rows per micro-tile: 8 ymm accumulators of 16
  using V = __m256;
  static V zero() { return _mm256_setzero_ps(); }
  static V load(const float* p) { return _mm256_load_ps(p); }
  static V loadu(const float* p) { return _mm256_loadu_ps(p); }
  static void store(float* p, V v) { _mm256_store_ps(p, v); }
  static void storeu(float* p, V v) { _mm256_storeu_ps(p, v); }
  static V bcast(const float* p) { return _mm256_broadcast_ss(p); }
  static V fma(V a, V b, V c) { return _mm256_fmadd_ps(a, b, c); }
};
#ifdef __AVX512F__
struct Avx512 {
  static constexpr int W = 16;
  static constexpr int R = 8;  // query rows per micro-tile: 16 zmm accumulators of 32
  using V = __m512;
  static V zero() { return _mm512_setzero_ps(); }
  static V load(const float* p) { return _mm512_load_ps(p); }
  static V loadu(const float* p) { return _mm512_loadu_ps(p); }
  static void store(float* p, V v) { _mm512_store_ps(p, v); }
  static void storeu(float* p, V v) { _mm512_storeu_ps(p, v); }
  static V bcast(const float* p) { return _mm512_set1_ps(*p); }
  static V fma(V a, V b, V c) { return _mm512_fmadd_ps(a, b, c); }
  // The first n < W lanes (the PV tail when head_dim % 16 == 8, e.g. SigLIP's 72).
  static __mmask16 lanes(int n) { return static_cast<__mmask16>((1u << n) - 1u); }
  static V loadu_n(const float* p, int n) { return _mm512_maskz_loadu_ps(lanes(n), p); }
  static void storeu_n(float* p, V v, int n) { _mm512_mask_storeu_ps(p, lanes(n), v); }
};
template <>
inline constexpr bool kQueriesInPlace<Avx512> = true;
#endif
#define EVLA_ATTENTION_X86 1

// dst[i * ldd + r] = src[r * ld + i] for an 8 x 8 block (the K tile's transpose, 24 shuffles
// instead of 64 scalar strided stores).
inline void transpose8x8(const float* src, int64_t ld, float* dst, int64_t ldd) {
  __m256 r[8], t[8];
  for (int i = 0; i < 8; ++i) r[i] = _mm256_loadu_ps(src + i * ld);
  for (int i = 0; i < 8; i += 2) {
    t[i] = _mm256_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm256_unpackhi_ps(r[i], r[i + 1]);
  }
  for (int h = 0; h < 8; h += 4) {
    r[h + 0] = _mm256_shuffle_ps(t[h + 0], t[h + 2], _MM_SHUFFLE(1, 0, 1, 0));
    r[h + 1] = _mm256_shuffle_ps(t[h + 0], t[h + 2], _MM_SHUFFLE(3, 2, 3, 2));
    r[h + 2] = _mm256_shuffle_ps(t[h + 1], t[h + 3], _MM_SHUFFLE(1, 0, 1, 0));
    r[h + 3] = _mm256_shuffle_ps(t[h + 1], t[h + 3], _MM_SHUFFLE(3, 2, 3, 2));
  }
  for (int i = 0; i < 4; ++i) {
    _mm256_storeu_ps(dst + i * ldd, _mm256_permute2f128_ps(r[i], r[i + 4], 0x20));
    _mm256_storeu_ps(dst + (i + 4) * ldd, _mm256_permute2f128_ps(r[i], r[i + 4], 0x31));
  }
}
#endif

// acc rows a[0..R) (+)= sum_{j < nk} p[r][j] v[j][dc .. dc + NV*W), NV in {1, 2, 3}. Tail > 0
// (AVX-512 only, head_dim % 16 == 8): the last vector covers just the first Tail columns, with
// masked loads and stores, so SigLIP's 72 goes as 32 + 40 columns instead of 32 + 32 + 8 (a
// separate 8-column pass is load-bound: 9 loads per 8 FMAs).
template <class S, int R, int NV, int Tail = 0>
inline void pv_chunk(float* const* a, const float* p, const float* vt, int64_t ldv, int nk,
                     int dc, bool fresh) {
  using V = typename S::V;
  auto load = [](const float* x, int u) {
    if constexpr (Tail > 0) {
      if (u == NV - 1) return S::loadu_n(x, Tail);
    }
    return S::loadu(x);
  };
  V c[R][NV];
  for (int r = 0; r < R; ++r)  // rows: hd apart; fresh (the first key tile): not yet written
    for (int u = 0; u < NV; ++u) c[r][u] = fresh ? S::zero() : load(a[r] + dc + u * S::W, u);
  for (int j = 0; j < nk; ++j) {
    const float* vr = vt + j * ldv + dc;
    V vv[NV];
    for (int u = 0; u < NV; ++u) vv[u] = load(vr + u * S::W, u);
    for (int r = 0; r < R; ++r) {
      const V b = S::bcast(p + r * kBK + j);
      for (int u = 0; u < NV; ++u) c[r][u] = S::fma(b, vv[u], c[r][u]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < NV; ++u) {
      if constexpr (Tail > 0) {
        if (u == NV - 1) {
          S::storeu_n(a[r] + dc + u * S::W, c[r][u], Tail);
          continue;
        }
      }
      S::storeu(a[r] + dc + u * S::W, c[r][u]);
    }
}

#ifdef __AVX512F__
// The online-softmax update of one score row in zmm registers: n (a multiple of 16, <= kBK)
// scores of which the first L (1 <= L <= n) are keys this row sees; the rest become 0. The
// scores are unscaled q.k (the AVX-512 path reads the queries in place): p = exp(scale (s - m)),
// one FMA like the subtraction it replaces; m stays the unscaled running max.
inline void softmax_row512(float* sr, int n, int L, float& m, float& l, float* acc_row, int hd,
                           float scale) {
  constexpr int NV = kBK / 16;
  __m512 x[NV];
  __mmask16 valid[NV];
  const int nv = n / 16;
  V16f mx = reinterpret_cast<V16f>(_mm512_set1_ps(-INFINITY));
  for (int c = 0; c < NV; ++c) {
    if (c >= nv) break;
    const int left = std::clamp(L - 16 * c, 0, 16);
    valid[c] = static_cast<__mmask16>((1u << left) - 1u);
    x[c] = _mm512_mask_loadu_ps(_mm512_set1_ps(-INFINITY), valid[c], sr + 16 * c);
    const V16f xc = reinterpret_cast<V16f>(x[c]);
    mx = mx < xc ? xc : mx;
  }
  const float mnew = std::max(m, hmax512(reinterpret_cast<__m512>(mx)));
  const float corr = exp_approx((m - mnew) * scale);
  const __m512 vm = _mm512_set1_ps(mnew * scale), vs = _mm512_set1_ps(scale);
  __m512 sum = _mm512_setzero_ps();
  for (int c = 0; c < NV; ++c) {
    if (c >= nv) break;
    const __m512 p =
        _mm512_maskz_mov_ps(valid[c], exp512_nonpositive(_mm512_fmsub_ps(x[c], vs, vm)));
    _mm512_storeu_ps(sr + 16 * c, p);
    sum = _mm512_add_ps(sum, p);
  }
  l = l * corr + hsum512(sum);
  const bool first = m == -INFINITY;  // the row's first keys: P V writes its accumulator fresh
  m = mnew;
  if (corr != 1.f && !first) scale512(acc_row, hd, corr);
}

// softmax_row512 for the 8 rows of a full row group, with the per-row max and sum reduced
// across rows (reduce_rows8) and the running max / sum / correction of the 8 rows in one
// register (a per-row scalar tail costs a large share of self-attention). lim[r] may be <= 0
// (a causal row that sees no key of this tile): its scores become 0 and its m, l stay.
template <bool Full>
inline void softmax_rows8_512_impl(float* s, int n, const int* lim, float* m, float* l, float* acc,
                                   int hd, float scale) {
  constexpr int NV = kBK / 16;
  const int nv = n / 16;
  const V16f ninf = V16f{} - INFINITY;
  __mmask16 valid[8][NV];
  V16f mx[8];
  for (int r = 0; r < 8; ++r) {
    mx[r] = ninf;
    for (int c = 0; c < nv; ++c) {
      V16f x;
      if constexpr (Full) {
        x = reinterpret_cast<V16f>(_mm512_loadu_ps(s + r * kBK + 16 * c));
      } else {
        const int left = std::clamp(lim[r] - 16 * c, 0, 16);
        valid[r][c] = static_cast<__mmask16>((1u << left) - 1u);
        x = reinterpret_cast<V16f>(_mm512_mask_loadu_ps(reinterpret_cast<__m512>(ninf),
                                                        valid[r][c], s + r * kBK + 16 * c));
      }
      mx[r] = mx[r] < x ? x : mx[r];
    }
  }
  const V16f mt = reduce_rows8(mx, [](V16f a, V16f b) { return a < b ? b : a; });
  const __mmask16 rows8 = 0xff;
  const V16f mold = reinterpret_cast<V16f>(_mm512_maskz_loadu_ps(rows8, m));
  const V16f mnew = mold < mt ? mt : mold;
  // A row with no key here keeps its max: corr = exp(0) = 1 exactly (m - m would be NaN at -inf).
  const V16f diff = mt == ninf ? V16f{} : (mold - mnew) * scale;
  const V16f corr = reinterpret_cast<V16f>(exp512_nonpositive(reinterpret_cast<__m512>(diff)));
  alignas(64) float mrow[16];
  _mm512_store_ps(mrow, reinterpret_cast<__m512>(mnew * scale));
  const __m512 vs = _mm512_set1_ps(scale);
  V16f sum[8];
  for (int r = 0; r < 8; ++r) {
    sum[r] = V16f{};
    const __m512 vm = _mm512_set1_ps(mrow[r]);
    for (int c = 0; c < nv; ++c) {
      float* sc = s + r * kBK + 16 * c;
      __m512 p = exp512_nonpositive(_mm512_fmsub_ps(_mm512_loadu_ps(sc), vs, vm));
      if constexpr (!Full) p = _mm512_maskz_mov_ps(valid[r][c], p);
      _mm512_storeu_ps(sc, p);
      sum[r] += reinterpret_cast<V16f>(p);
    }
  }
  const V16f lnew = reinterpret_cast<V16f>(_mm512_maskz_loadu_ps(rows8, l)) * corr +
                    reduce_rows8(sum, [](V16f a, V16f b) { return a + b; });
  _mm512_mask_storeu_ps(m, rows8, reinterpret_cast<__m512>(mnew));
  _mm512_mask_storeu_ps(l, rows8, reinterpret_cast<__m512>(lnew));
  for (int r = 0; r < 8; ++r)  // a row's first keys (m was -inf): P V writes its accumulator fresh
    if (corr[r] != 1.f && mold[r] != -INFINITY) scale512(acc + r * hd, hd, corr[r]);
}

// Every row sees all n keys (no causal cut, a whole number of 32-key chunks): no masks.
inline void softmax_rows8_512(float* s, int n, const int* lim, float* m, float* l, float* acc,
                              int hd, float scale) {
  bool full = true;
  for (int r = 0; r < 8; ++r) full = full && lim[r] == n;
  if (full) softmax_rows8_512_impl<true>(s, n, lim, m, l, acc, hd, scale);
  else softmax_rows8_512_impl<false>(s, n, lim, m, l, acc, hd, scale);
}
#endif

// The tile state one work item carries through its key tiles.
struct BlockState {
  const float* kT;  // [hd, kBK] this tile's keys, transposed
  const float* vP;  // [kBK rows, ldv apart] this tile's values (packed: ldv = hd)
  int64_t ldv;
  const float* qs;  // [nq rows, ldqs apart] the queries
  int64_t ldqs;
  float qk_scale;   // applied to q.k in the softmax (1: qs is pre-scaled)
  float* acc;       // [nq, hd] unnormalised output rows
  float* m;         // running max per row
  float* l;         // running sum per row
  float* s;         // [S::R + 1, kBK] scores of one row group
};

// Rows r0 .. r0 + R of the block against one key tile: scores (R rows x 2W keys in registers
// while head_dim is walked), the online softmax update, and P V into the accumulator rows.
template <class S, int R>
void row_group(const Views& a, const BlockState& t, int hd, int64_t q0, int r0, int64_t kt0,
               int bk) {
  using V = typename S::V;
  constexpr int W = S::W, KC = 2 * W;  // KC keys per score micro-tile
  static_assert(kBK % KC == 0);
  int lim[R], maxlim = 0;
  for (int rr = 0; rr < R; ++rr) {
    lim[rr] = a.causal
                  ? static_cast<int>(std::clamp<int64_t>(q0 + r0 + rr + a.off + 1 - kt0, 0, bk))
                  : bk;
    maxlim = std::max(maxlim, lim[rr]);
  }
  if (maxlim <= 0) return;
  int nkc = (maxlim + KC - 1) / KC;
  // AVX-512: a last chunk of <= W keys (the causal diagonal, a short last tile) is scored one
  // register wide; the softmax512 routines take any multiple of 16 keys.
  constexpr bool kHalfChunks = W == 16;
  const bool half_last = kHalfChunks && maxlim - (nkc - 1) * KC <= W;
  float* s = t.s;
  const float* qr[R];
  for (int r = 0; r < R; ++r) qr[r] = t.qs + (r0 + r) * t.ldqs;
  if (half_last) {
    --nkc;
    V acc_s[R];
    for (int r = 0; r < R; ++r) acc_s[r] = S::zero();
    const float* kc = t.kT + nkc * KC;
    for (int d = 0; d < hd; ++d) {
      const V k0 = S::load(kc + d * kBK);
      for (int r = 0; r < R; ++r) acc_s[r] = S::fma(S::bcast(qr[r] + d), k0, acc_s[r]);
    }
    for (int r = 0; r < R; ++r) S::store(s + r * kBK + nkc * KC, acc_s[r]);
  }
  for (int c = 0; c < nkc; ++c) {
    V acc_s[R][2];
    for (int r = 0; r < R; ++r) acc_s[r][0] = acc_s[r][1] = S::zero();
    const float* kc = t.kT + c * KC;
    for (int d = 0; d < hd; ++d) {
      const V k0 = S::load(kc + d * kBK), k1 = S::load(kc + d * kBK + W);
      for (int r = 0; r < R; ++r) {
        const V b = S::bcast(qr[r] + d);
        acc_s[r][0] = S::fma(b, k0, acc_s[r][0]);
        acc_s[r][1] = S::fma(b, k1, acc_s[r][1]);
      }
    }
    for (int r = 0; r < R; ++r) {
      S::store(s + r * kBK + c * KC, acc_s[r][0]);
      S::store(s + r * kBK + c * KC + W, acc_s[r][1]);
    }
  }
  // Online softmax per row over the keys this group touches.
  const int n = nkc * KC + (half_last ? W : 0);
  int rr0 = 0;
#ifdef __AVX512F__
  if constexpr (std::is_same_v<S, Avx512> && R >= 8) {
    softmax_rows8_512(s, n, lim, t.m + r0, t.l + r0, t.acc + r0 * hd, hd, t.qk_scale);
    rr0 = 8;
  }
#endif
  for (int rr = rr0; rr < R; ++rr) {
    float* sr = s + rr * kBK;
    const int L = lim[rr];
    float& m = t.m[r0 + rr];
    float& l = t.l[r0 + rr];
    if (L <= 0) {
      for (int j = 0; j < n; ++j) sr[j] = 0.f;
      continue;
    }
#ifdef __AVX512F__
    if constexpr (std::is_same_v<S, Avx512>) {
      softmax_row512(sr, n, L, m, l, t.acc + (r0 + rr) * hd, hd, t.qk_scale);
      continue;
    }
#endif
    for (int j = L; j < n; ++j) sr[j] = -INFINITY;
    const float mt = lane_max(sr, n);
    const float mnew = std::max(m, mt);
    const float corr = exp_approx(m - mnew);
    for (int j = 0; j < n; ++j) {
      const float p = exp_approx(sr[j] - mnew);
      sr[j] = j < L ? p : 0.f;
    }
    l = l * corr + lane_sum(sr, n);
    const bool first = m == -INFINITY;  // the row's first keys: P V writes its accumulator fresh
    m = mnew;
    if (corr != 1.f && !first) {
      float* ai = t.acc + (r0 + rr) * hd;
      for (int d = 0; d < hd; ++d) ai[d] *= corr;
    }
  }
  float* ar[R];
  for (int r = 0; r < R; ++r) ar[r] = t.acc + (r0 + r) * hd;
  int dc = 0;
  const bool fresh = kt0 == 0;  // the first key tile writes the accumulator rows
#ifdef __AVX512F__
  if constexpr (W == 16) {
    if (hd % W == 8) {  // the last 8 columns ride in the last chunk's masked vector
      const int rest = hd % (2 * W) == 8 ? (hd >= 40 ? 40 : 8) : 24;
      for (; dc + rest < hd; dc += 2 * W) pv_chunk<S, R, 2>(ar, s, t.vP, t.ldv, maxlim, dc, fresh);
      if (rest == 40) pv_chunk<S, R, 3, 8>(ar, s, t.vP, t.ldv, maxlim, dc, fresh);
      else if (rest == 24) pv_chunk<S, R, 2, 8>(ar, s, t.vP, t.ldv, maxlim, dc, fresh);
      else pv_chunk<S, R, 1, 8>(ar, s, t.vP, t.ldv, maxlim, dc, fresh);
      return;
    }
  }
#endif
  for (; dc + 2 * W <= hd; dc += 2 * W) pv_chunk<S, R, 2>(ar, s, t.vP, t.ldv, maxlim, dc, fresh);
  if (dc + W <= hd) pv_chunk<S, R, 1>(ar, s, t.vP, t.ldv, maxlim, dc, fresh);
}

// Rows r0 .. r0 + n (n < 2R) in groups of R, R/2, ..., 1: a block of 17 query rows (the DiT's
// cross-attention) costs 16 + 1 rows, not the 24 of three padded groups of 8.
template <class S, int R>
void row_tail(const Views& a, const BlockState& t, int hd, int64_t q0, int r0, int n, int64_t kt0,
              int bk) {
  if constexpr (R >= 1) {
    if (n >= R) {
      row_group<S, R>(a, t, hd, q0, r0, kt0, bk);
      r0 += R;
      n -= R;
    }
    if constexpr (R > 1) row_tail<S, R / 2>(a, t, hd, q0, r0, n, kt0, bk);
  }
}

// Keys kt0 .. kt0 + bk into one tile: K transposed into kT [hd][kBK] (zero-padded past bk) and,
// when copy_v, V rows into vP [bk][hd]. The V tile is read once per group of R rows: packed, its
// rows no longer sit a whole qkv row apart (several KiB, a stride that maps them onto a few cache
// sets); up to kVInPlaceMaxKeys keys those few sets cost less than the copy.
template <class S>
void pack_tile(const Views& a, const float* k, const float* v, int64_t kt0, int bk, int hd,
               float* kT, float* vP, bool copy_v) {
  int j0 = 0;
#ifdef EVLA_ATTENTION_X86
  if constexpr (!std::is_same_v<S, Plain>)  // hd % 8 == 0 on these paths
    for (; j0 + 8 <= bk; j0 += 8)
      for (int d = 0; d < hd; d += 8)
        transpose8x8(k + (kt0 + j0) * a.ldk + d, a.ldk, kT + d * kBK + j0, kBK);
#endif
  for (int j = j0; j < bk; ++j) {
    const float* kr = k + (kt0 + j) * a.ldk;
    for (int d = 0; d < hd; ++d) kT[d * kBK + j] = kr[d];
  }
  if (bk < kBK)
    for (int d = 0; d < hd; ++d)
      for (int j = bk; j < kBK; ++j) kT[d * kBK + j] = 0.f;
  if (copy_v)
    for (int j = 0; j < bk; ++j) std::copy_n(v + (kt0 + j) * a.ldv, hd, vP + j * hd);
}

template <class S, int HD>
void attend_block_simd(const Views& a, const float* q, const float* k, const float* v, float* o,
                       int64_t q0, int64_t nq, HeadCache* cache) {
  constexpr int R = S::R;
  static_assert(kBQ % R == 0);
  const int hd = HD ? HD : a.hd;
  alignas(64) float kT[kMaxHeadDim * kBK];
  alignas(64) float vP[kBK * kMaxHeadDim];  // the V tile, rows hd apart
  alignas(64) float acc[kBQ * kMaxHeadDim];
  alignas(64) float qs[kBQ * kMaxHeadDim];
  alignas(64) float s[(R + 1) * kBK];  // a last group may take R + 1 rows
  float m[kBQ], l[kBQ];
  const int nqi = static_cast<int>(nq);
  int64_t kend = a.Tk;
  if (a.causal) kend = std::min<int64_t>(a.Tk, q0 + nq + a.off);
  // AVX-512 reads the query rows in place and scales q.k in the softmax, saving the scaled
  // copy per block (rows a qkv row apart, from L3 at 256 tokens).
  constexpr bool in_place = kQueriesInPlace<S>;
  for (int r = 0; r < nqi; ++r) {
    if constexpr (!in_place) {
      const float* src = q + (q0 + r) * a.ldq;
      float* dst = qs + r * hd;
      for (int d = 0; d < hd; ++d) dst[d] = src[d] * a.scale;
    }
    // acc needs no zero fill: the first key tile's P V writes every row of a group it visits,
    // and a row it skips sees no key at all (l stays 0: the output is zeros).
    m[r] = -INFINITY;
    l[r] = 0.f;
  }
  const BlockState t0 = in_place
                            ? BlockState{kT, vP, hd, q + q0 * a.ldq, a.ldq, a.scale, acc, m, l, s}
                            : BlockState{kT, vP, hd, qs, hd, 1.f, acc, m, l, s};
  // Up to kVInPlaceMaxKeys keys (crossovers.h) P V reads V where it is (its rows a qkv row
  // apart) instead of a packed copy; past it the rows' few cache sets cost more than the copy.
  const bool v_in_place = a.Tk <= kVInPlaceMaxKeys;
  if (cache && cache->k != k) {  // this thread's first block of this kv head: pack all of it
    for (int64_t p0 = 0; p0 < a.Tk; p0 += kBK)
      pack_tile<S>(a, k, v, p0, static_cast<int>(std::min<int64_t>(kBK, a.Tk - p0)), hd,
                   cache->kT + (p0 / kBK) * hd * kBK, cache->vP + p0 * hd, !v_in_place);
    cache->k = k;
  }
  for (int64_t kt0 = 0; kt0 < kend; kt0 += kBK) {
    const int bk = static_cast<int>(std::min<int64_t>(kBK, kend - kt0));
    BlockState t = t0;
    if (cache) {
      t.kT = cache->kT + (kt0 / kBK) * hd * kBK;
    } else {
      pack_tile<S>(a, k, v, kt0, bk, hd, kT, vP, !v_in_place);
      prefetch_tile(a, k, v, kt0 + kBK, kend, hd);
    }
    if (v_in_place) {  // V's rows where they are; else the packed tile (t0's vP, or the cache's)
      t.vP = v + kt0 * a.ldv;
      t.ldv = a.ldv;
    } else if (cache) {
      t.vP = cache->vP + kt0 * hd;
    }
    int r0 = 0;
    for (; r0 + R <= nqi; r0 += R) {
      // One row left after this group (17 = 8 + 9: the DiT's cross-attention): a group of R + 1
      // rows (AVX-512: 18 + 3 of 32 registers) instead of a 1-row group that is load-bound.
      if (nqi - r0 == R + 1) {
        row_group<S, R + 1>(a, t, hd, q0, r0, kt0, bk);
        r0 += R + 1;
        break;
      }
      row_group<S, R>(a, t, hd, q0, r0, kt0, bk);
    }
    if (r0 < nqi) row_tail<S, R / 2>(a, t, hd, q0, r0, nqi - r0, kt0, bk);
  }
  for (int i = 0; i < nqi; ++i) {
    float* oi = o + (q0 + i) * a.ldo;
    const float* ai = acc + i * hd;
    if (l[i] != 0.f) {  // 0: a row that saw no key; a NaN passes through (never silent zeros)
      const float inv = 1.f / l[i];
      for (int d = 0; d < hd; ++d) oi[d] = ai[d] * inv;
    } else {
      for (int d = 0; d < hd; ++d) oi[d] = 0.f;
    }
  }
}

using BlockFn = void (*)(const Views&, const float*, const float*, const float*, float*, int64_t,
                         int64_t, HeadCache*);

BlockFn pick(int hd, bool portable) {
#ifdef EVLA_ATTENTION_X86
#ifdef __AVX512F__
  // hd % 16 == 8 (SigLIP-2's 72, 24, 40, ...) too: P V's last 8 columns are masked (Tail).
  if (!portable && hd % 8 == 0) {
    switch (hd) {
      case 32: return attend_block_simd<Avx512, 32>;
      case 48: return attend_block_simd<Avx512, 48>;  // GR00T's DiT (1536 / 32 heads)
      case 64: return attend_block_simd<Avx512, 64>;
      case 80: return attend_block_simd<Avx512, 80>;
      case 72: return attend_block_simd<Avx512, 72>;
      case 128: return attend_block_simd<Avx512, 128>;
      default: return attend_block_simd<Avx512, 0>;
    }
  }
#endif
  if (!portable && hd % 8 == 0) {
    switch (hd) {
      case 32: return attend_block_simd<Avx2, 32>;
      case 64: return attend_block_simd<Avx2, 64>;
      case 80: return attend_block_simd<Avx2, 80>;
      case 128: return attend_block_simd<Avx2, 128>;
      default: return attend_block_simd<Avx2, 0>;
    }
  }
#endif
  if (hd % Plain::W == 0) {
    switch (hd) {
      case 32: return attend_block_simd<Plain, 32>;
      case 64: return attend_block_simd<Plain, 64>;
      case 80: return attend_block_simd<Plain, 80>;
      case 128: return attend_block_simd<Plain, 128>;
      default: return attend_block_simd<Plain, 0>;
    }
  }
  switch (hd) {
    case 32: return attend_block<32>;
    case 64: return attend_block<64>;
    case 80: return attend_block<80>;
    case 96: return attend_block<96>;
    case 128: return attend_block<128>;
    default: return attend_block<0>;
  }
}

void check_inner_contiguous(const Tensor& t, const char* what) {
  if (t.ndim < 1 || t.stride[t.ndim - 1] != 1)
    throw Error(std::string("attention: ") + what + " must have contiguous rows");
}

}  // namespace

namespace {
void attention_impl(ThreadPool& pool, const Tensor& q, const Tensor& k, const Tensor& v,
                    Tensor& out, const AttentionShape& s, bool portable) {
  if (s.heads <= 0 || s.kv_heads <= 0 || s.heads % s.kv_heads != 0)
    throw Error("attention: heads (" + std::to_string(s.heads) + ") must be a multiple of kv_heads (" +
                std::to_string(s.kv_heads) + ")");
  if (s.head_dim <= 0 || s.head_dim > kMaxHeadDim)
    throw Error("attention: head_dim " + std::to_string(s.head_dim) + " outside 1.." +
                std::to_string(kMaxHeadDim));
  const int64_t Tq = q.rows(), Tk = k.rows();
  const int64_t qw = int64_t{s.heads} * s.head_dim, kw = int64_t{s.kv_heads} * s.head_dim;
  if (q.cols() != qw || out.cols() != qw || out.rows() != Tq || k.cols() != kw ||
      v.cols() != kw || v.rows() != Tk)
    throw Error("attention: shape mismatch: q [" + std::to_string(Tq) + ", " +
                std::to_string(q.cols()) + "], k [" + std::to_string(Tk) + ", " +
                std::to_string(k.cols()) + "], v [" + std::to_string(v.rows()) + ", " +
                std::to_string(v.cols()) + "], out [" + std::to_string(out.rows()) + ", " +
                std::to_string(out.cols()) + "] for heads " + std::to_string(s.heads) +
                ", kv_heads " + std::to_string(s.kv_heads) + ", head_dim " +
                std::to_string(s.head_dim));
  check_inner_contiguous(q, "q");
  check_inner_contiguous(k, "k");
  check_inner_contiguous(v, "v");
  check_inner_contiguous(out, "out");
  if (Tq == 0) return;
  Views a{q.data, q.row_stride(), k.data, k.row_stride(), v.data, v.row_stride(),
          out.data, out.row_stride(), Tq, Tk, Tk - Tq, s.causal,
          s.scale != 0.f ? s.scale : 1.f / std::sqrt(static_cast<float>(s.head_dim)),
          s.head_dim};
  const int group = s.heads / s.kv_heads;
  const AttentionHeads heads{a.q, a.ldq, a.k, a.ldk, a.v, a.ldv, a.o, a.ldo, Tq, Tk,
                             s.head_dim, group, s.causal, a.scale};
  if (!portable && few_queries_applies(Tq, Tk, s)) {  // the action head's 17 rows: one item per head
    const double work = 4.0 * Tq * Tk * s.heads * s.head_dim;
    pool.parallel_for(s.heads, [&](int64_t h0, int64_t h1) {
      attend_few_queries(heads, h0, h1);
    }, work < kMinParallelFlops ? s.heads : 1);
    return;
  }
  if (!portable && lanes_applies(Tq, Tk, s)) {  // query rows in lanes: attention_lanes.cpp
    const int64_t nb = (Tq + kLanesRows - 1) / kLanesRows;
    const double work = 4.0 * Tq * Tk * s.heads * s.head_dim;
    // Blocks in the order 0, n-1, 1, n-2, ... (see below), heads outermost so that a thread's
    // consecutive items share a kv head in cache.
    const bool per_head = nb * group >= 2;  // several items per kv head: copy it once
    pool.parallel_for(int64_t{s.heads} * nb, [&](int64_t b, int64_t e) {
      LanesHeadCache cache;
      for (int64_t it = b; it < e; ++it) {
        const int64_t j = it % nb;
        const int64_t qb = (j % 2 == 0) ? j / 2 : nb - 1 - j / 2;
        attend_lanes(heads, static_cast<int>(it / nb), qb, per_head ? &cache : nullptr);
      }
    }, work < kMinParallelFlops ? int64_t{s.heads} * nb : 1);
    return;
  }
  const int64_t nqb = (Tq + kBQ - 1) / kBQ;
  const BlockFn fn = pick(s.head_dim, portable);
  // Item i -> (head, query block). With causal masking the cost of a block grows with its index,
  // so blocks are visited in the order 0, n-1, 1, n-2, ...: any contiguous range of items then
  // carries about the same work.
  const int64_t items = int64_t{s.heads} * nqb;
  const double work = 4.0 * Tq * Tk * s.heads * s.head_dim;
  const int64_t min_chunk = work < kMinParallelFlops ? items : 1;
  // Several query blocks per kv head (a long sequence, or GQA): pack each kv head once per thread
  // (HeadCache). The buffer is per thread and grow-only: no allocation once a shape has run.
  const bool per_head = nqb * group >= 2;
  const int64_t tiles = (Tk + kBK - 1) / kBK;
  const size_t cache_floats = static_cast<size_t>((tiles * kBK + Tk) * s.head_dim);
  pool.parallel_for(items, [&](int64_t b, int64_t e) {
    HeadCache cache;
    if (per_head) {
      thread_local std::vector<float> head_buf;
      cache.kT = grow_aligned64(head_buf, cache_floats);
      cache.vP = cache.kT + tiles * kBK * s.head_dim;
    }
    for (int64_t it = b; it < e; ++it) {
      const int h = static_cast<int>(it / nqb);
      const int64_t j = it % nqb;
      const int64_t qb = (j % 2 == 0) ? j / 2 : nqb - 1 - j / 2;
      const int g = h / group;
      const int64_t q0 = qb * kBQ, nq = std::min<int64_t>(kBQ, Tq - q0);
      fn(a, a.q + int64_t{h} * s.head_dim, a.k + int64_t{g} * s.head_dim,
         a.v + int64_t{g} * s.head_dim, a.o + int64_t{h} * s.head_dim, q0, nq,
         per_head ? &cache : nullptr);
    }
  }, min_chunk);
}

}  // namespace

void attention(ThreadPool& pool, const Tensor& q, const Tensor& k, const Tensor& v, Tensor& out,
               const AttentionShape& s) {
  // FLOPs of the (query, key) pairs computed: 4 head_dim per pair and head (QK^T and PV).
  const int64_t Tq = q.rows(), Tk = k.rows();
  double pairs = double(Tq) * double(Tk);
  if (s.causal) pairs = Tq <= Tk ? double(Tq) * double(Tk - Tq) + 0.5 * double(Tq) * double(Tq + 1)
                                 : 0.5 * double(Tk) * double(Tk + 1);
  KernelScope scope("attention", 4.0 * pairs * s.head_dim * s.heads, Tq, Tk, s.heads, s.head_dim);
  attention_impl(pool, q, k, v, out, s, false);
}

void attention_portable(ThreadPool& pool, const Tensor& q, const Tensor& k, const Tensor& v,
                        Tensor& out, const AttentionShape& s) {
  attention_impl(pool, q, k, v, out, s, true);
}

}  // namespace evla::cpu
