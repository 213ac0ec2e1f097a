// Panel GEMM: y[rows, n] (+)= x[rows, K] W^T with W prepacked into [K][64] panels (panel_gemm.h).
//
// Loop order: panel (64 output features) -> K block of kKC -> group of up to 6 rows -> k. The
// K block of one panel (kKC x 64 floats = 32 KiB) stays in L1 while the row groups pass over it,
// and the panels are walked in memory order, so a weight that does not fit the caches streams
// from DRAM as one sequential read. Each K block's sum starts from zero in registers and is then
// added to y (rows x 64 floats, in L1): per output, chains of at most kKC terms, no lane
// reduction.
//
// Many rows (> kPanelMaxRows: the vision encoder's and the LLM's 256-264 tokens) take two more
// steps. x is first copied into groups of 6 rows laid out [K][6], so a micro-tile's broadcasts
// read one contiguous stream (row-major x puts the 6 rows K floats apart: at K = 2048 they share
// one L1 set) and the group stays in L2 across panels. And while the row groups pass over one
// weight block, the next block is prefetched a few lines per group: it comes from DRAM, and the
// hardware prefetchers do not run 32 KiB ahead.
//
// Few rows against a weight that streams (>= kPanelStreamFloats, crossovers.h: GR00T's DiT at
// batch 1, 17 rows against 9-38 MB matrices, 1.66 GB per denoising step): the row groups'
// passes over a block run from L1, and while they do the hardware prefetchers stop, so DRAM
// idles for two of the three passes. There the K block is kStreamKC and each group's pass
// prefetches its share of the next block into L1, kPrefetchPerK lines per k from its first k
// on (two blocks of 16 KiB fit L1). Bursts of prefetches before each group, 32 KiB blocks, L2
// hints and prefetching further ahead are slower (docs/PERFORMANCE.md, "Why the kernels choose
// what they choose").
#include "kernels/cpu/panel_gemm.h"

#include <algorithm>
#include <vector>

#ifdef __AVX512F__
#include <immintrin.h>
#endif

namespace evla::cpu {

bool panel_packing_pays(int64_t rows, int64_t n, int64_t K) {
  if (!panel_gemm_available() || rows < 1) return false;
  if (rows > kPanelMaxRows) return n * K > 0;  // the many-rows path beats sgemm
  return rows > 1 || n * K <= kPanelOneRowMaxFloats;
}

int64_t panel_floats(int64_t n, int64_t K) {
  return (n + kPanelWidth - 1) / kPanelWidth * K * kPanelWidth;
}

void pack_panels(const float* w, int64_t n, int64_t K, float* dst) {
  for (int64_t n0 = 0; n0 < n; n0 += kPanelWidth) {
    float* panel = dst + n0 * K;  // panel n0 / 64 starts at (n0 / 64) * K * 64 floats
    for (int64_t j = 0; j < kPanelWidth; ++j) {
      const int64_t row = n0 + j;
      if (row < n) {
        const float* src = w + row * K;
        for (int64_t k = 0; k < K; ++k) panel[k * kPanelWidth + j] = src[k];
      } else {
        for (int64_t k = 0; k < K; ++k) panel[k * kPanelWidth + j] = 0.f;
      }
    }
  }
}

#ifdef __AVX512F__
namespace {

constexpr int kMR = 6;          // rows per micro-tile: 6 x 4 zmm accumulators
constexpr int64_t kKC = 128;    // K block: 128 x 64 floats = 32 KiB of panel in L1
constexpr int64_t kStreamKC = 64;                 // K block of a streaming weight: 16 KiB
constexpr int64_t kPrefetchPerK = 3;              // lines of the next block per k of a pass

// This k's share of the prefetch of the next weight block: lines k * kPrefetchPerK onwards of
// the pf_lines starting at pf.
inline void prefetch_share(const float* pf, int64_t pf_lines, int64_t k) {
  const int64_t l0 = k * kPrefetchPerK;
  if (l0 >= pf_lines) return;
  const int64_t l1 = std::min(pf_lines, l0 + kPrefetchPerK);
  for (int64_t l = l0; l < l1; ++l)
    _mm_prefetch(reinterpret_cast<const char*>(pf + l * 16), _MM_HINT_T0);
}

// acc[R rows][64 features] over kc values of k; x points at column k0 of row 0, p at k0 of the
// panel, y at the tile's first output. The block's sum starts from zero and is then added to y
// (add: a later K block, or accumulate): one rounding chain of kKC terms per block instead of
// one of K (sgemm's accuracy at K = 512-6144, where a single chain has a larger error).
// SK: x's stride along k. 1: row-major x, rows ldx apart; kMR: a packed group ([k][kMR], ldx 1).
// PF: prefetch pf_lines lines from pf while k runs (the streaming case above).
template <int R, int SK = 1, bool PF = false>
void micro(const float* x, int64_t ldx, const float* p, int64_t kc, float* y, int64_t ldy,
           bool add, const __mmask16* m, const float* pf, int64_t pf_lines) {
  // The accumulators must live in registers: unrolled at -O2 as well (GCC keeps acc[][] on the
  // stack otherwise, at a quarter of the speed).
  __m512 acc[R][4];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int j = 0; j < 4; ++j)
      acc[r][j] = _mm512_setzero_ps();
  int64_t k = 0;
  if constexpr (R == 1 && SK == 1) {
    // One row has registers to spare: a second chain over the odd k halves the rounding chain
    // (and the FMA latency that one chain of 4 accumulators waits on).
    __m512 odd[4] = {_mm512_setzero_ps(), _mm512_setzero_ps(), _mm512_setzero_ps(),
                     _mm512_setzero_ps()};
    for (; k + 2 <= kc; k += 2) {
      const float* pk = p + k * kPanelWidth;
      if constexpr (PF) prefetch_share(pf, pf_lines, k / 2);
      const __m512 b0 = _mm512_set1_ps(x[k]), b1 = _mm512_set1_ps(x[k + 1]);
#pragma GCC unroll 4
      for (int j = 0; j < 4; ++j) {
        acc[0][j] = _mm512_fmadd_ps(b0, _mm512_load_ps(pk + 16 * j), acc[0][j]);
        odd[j] = _mm512_fmadd_ps(b1, _mm512_load_ps(pk + kPanelWidth + 16 * j), odd[j]);
      }
    }
#pragma GCC unroll 4
    for (int j = 0; j < 4; ++j) acc[0][j] = _mm512_add_ps(acc[0][j], odd[j]);
  }
  for (; k < kc; ++k) {
    const float* pk = p + k * kPanelWidth;
    if constexpr (PF) prefetch_share(pf, pf_lines, k);
    const __m512 w0 = _mm512_load_ps(pk), w1 = _mm512_load_ps(pk + 16),
                 w2 = _mm512_load_ps(pk + 32), w3 = _mm512_load_ps(pk + 48);
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      const __m512 b = _mm512_set1_ps(SK == 1 ? x[r * ldx + k] : x[k * SK + r]);
      acc[r][0] = _mm512_fmadd_ps(b, w0, acc[r][0]);
      acc[r][1] = _mm512_fmadd_ps(b, w1, acc[r][1]);
      acc[r][2] = _mm512_fmadd_ps(b, w2, acc[r][2]);
      acc[r][3] = _mm512_fmadd_ps(b, w3, acc[r][3]);
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int j = 0; j < 4; ++j) {
      float* yj = y + r * ldy + 16 * j;
      const __m512 v = add ? _mm512_add_ps(_mm512_maskz_loadu_ps(m[j], yj), acc[r][j]) : acc[r][j];
      _mm512_mask_storeu_ps(yj, m[j], v);
    }
}

using MicroFn = void (*)(const float*, int64_t, const float*, int64_t, float*, int64_t, bool,
                         const __mmask16*, const float*, int64_t);

MicroFn micro_packed_for(int rows) {
  switch (rows) {
    case 1: return micro<1, kMR>;
    case 2: return micro<2, kMR>;
    case 3: return micro<3, kMR>;
    case 4: return micro<4, kMR>;
    case 5: return micro<5, kMR>;
    default: return micro<6, kMR>;
  }
}

// The store masks of a panel's 4 column registers when only `cols` (<= 64) features exist.
void column_masks(int64_t cols, __mmask16* m) {
  for (int j = 0; j < 4; ++j) {
    const int64_t c = std::clamp<int64_t>(cols - 16 * j, 0, 16);
    m[j] = static_cast<__mmask16>((1u << c) - 1u);
  }
}

// x rows into groups of kMR, each [K][kMR] (group g at g * K * kMR); rows past `rows` are zero.
void pack_row_groups(const float* x, int64_t ldx, int64_t rows, int64_t K, float* dst) {
  for (int64_t r0 = 0; r0 < rows; r0 += kMR, dst += K * kMR) {
    const int nr = static_cast<int>(std::min<int64_t>(kMR, rows - r0));
    for (int64_t k = 0; k < K; ++k)
      for (int r = 0; r < kMR; ++r) dst[k * kMR + r] = r < nr ? x[(r0 + r) * ldx + k] : 0.f;
  }
}

template <bool PF>
MicroFn micro_for(int rows) {
  switch (rows) {
    case 1: return micro<1, 1, PF>;
    case 2: return micro<2, 1, PF>;
    case 3: return micro<3, 1, PF>;
    case 4: return micro<4, 1, PF>;
    case 5: return micro<5, 1, PF>;
    default: return micro<6, 1, PF>;
  }
}

}  // namespace

bool panel_gemm_available() { return true; }

bool panel_gemm_streams(int64_t rows, int64_t n, int64_t K) {
  return rows <= kPanelMaxRows && n * K >= kPanelStreamFloats;
}

bool panel_gemm(const float* x, int64_t ldx, const float* panels, int64_t K, float* y,
                int64_t ldy, int64_t rows, int64_t n, bool accumulate) {
  if (rows <= 0 || n <= 0) return true;
  if (K == 0) {
    if (!accumulate)
      for (int64_t r = 0; r < rows; ++r) std::fill(y + r * ldy, y + r * ldy + n, 0.f);
    return true;
  }
  // Many rows (see the top of the file): x copied into row groups, the next weight block
  // prefetched. The copy lives in a per-thread buffer that only grows (no allocation once a
  // shape has run).
  const bool many = rows > kPanelMaxRows;
  const int64_t groups = (rows + kMR - 1) / kMR;
  thread_local std::vector<float> packed;
  if (many) {
    const size_t need = static_cast<size_t>(groups * K * kMR);
    if (packed.size() < need) packed.resize(need);
    pack_row_groups(x, ldx, rows, K, packed.data());
  }
  const bool stream = panel_gemm_streams(rows, n, K);
  const int64_t block = stream ? kStreamKC : kKC;
  const int64_t np = (n + kPanelWidth - 1) / kPanelWidth;
  for (int64_t pi = 0; pi < np; ++pi) {
    const int64_t n0 = pi * kPanelWidth;
    __mmask16 m[4];
    column_masks(std::min(kPanelWidth, n - n0), m);
    const float* panel = panels + n0 * K;
    for (int64_t k0 = 0; k0 < K; k0 += block) {
      const int64_t kc = std::min(block, K - k0);
      const bool add = accumulate || k0 > 0;
      // The weight block after this one: the next K block of this panel, or the next panel's
      // first (panels are contiguous, so it is the next kc x 64 floats either way).
      const float* next = panel + (k0 + kc) * kPanelWidth;
      const int64_t next_lines =
          (many || stream) && (pi + 1 < np || k0 + kc < K)
              ? std::min(block, k0 + kc < K ? K - k0 - kc : K) * 4
              : 0;
      const int64_t per_group = (next_lines + groups - 1) / groups;
      for (int64_t g = 0; g < groups; ++g) {
        const int64_t l0 = std::min(next_lines, g * per_group),
                      l1 = std::min(next_lines, (g + 1) * per_group);
        if (many)
          for (int64_t l = l0; l < l1; ++l)
            _mm_prefetch(reinterpret_cast<const char*>(next + l * 16), _MM_HINT_T0);
        // 17 rows = 6 + 6 + 5: leftover rows go in one smaller group.
        const int64_t r0 = g * kMR;
        const int mr = static_cast<int>(std::min<int64_t>(kMR, rows - r0));
        if (many)
          micro_packed_for(mr)(packed.data() + g * K * kMR + k0 * kMR, 1,
                               panel + k0 * kPanelWidth, kc, y + r0 * ldy + n0, ldy, add, m,
                               nullptr, 0);
        else if (stream)
          micro_for<true>(mr)(x + r0 * ldx + k0, ldx, panel + k0 * kPanelWidth, kc,
                              y + r0 * ldy + n0, ldy, add, m, next + l0 * 16, l1 - l0);
        else
          micro_for<false>(mr)(x + r0 * ldx + k0, ldx, panel + k0 * kPanelWidth, kc,
                               y + r0 * ldy + n0, ldy, add, m, nullptr, 0);
      }
    }
  }
  return true;
}

#else

bool panel_gemm_available() { return false; }

bool panel_gemm_streams(int64_t, int64_t, int64_t) { return false; }

bool panel_gemm(const float*, int64_t, const float*, int64_t, float*, int64_t, int64_t, int64_t,
                bool) {
  return false;
}

#endif

}  // namespace evla::cpu
