// Skinny GEMM (few rows, large weight): y[rows, n] (+)= x[rows, K] w[n, K]^T as dot products.
//
// Micro-tile = MR rows of x against NB rows of w: MR x NB zmm accumulators hold 16-lane partial
// dot products while K is walked, so each weight load feeds MR FMAs and each x load NB FMAs
// (3 x 8: 24 accumulators, 11 loads per 24 FMAs; 8 weight rows per tile stream the weight
// faster than 4 rows x 6). K is cut into blocks of kKC so that the weight block (NB x kKC)
// stays in L1 while every row group of x passes over it; the partial sums wait in a small stack
// buffer between K blocks and are reduced across lanes once at the end. Every weight element is
// read from memory once.
#include "kernels/cpu/skinny_gemm.h"

#include <algorithm>
#include <vector>

#include "kernels/cpu/avx512_inl.h"
#include "kernels/cpu/crossovers.h"

namespace evla::cpu {

#ifdef __AVX512F__
namespace {

constexpr int kNB = 8;           // weight rows per micro-tile
constexpr int kMR = 3;           // x rows per micro-tile
constexpr int kMaxRows = 32;     // rows the partial-sum buffer holds
constexpr int64_t kKC = 512;     // K block: 16 KiB of w in L1 while the row groups pass over it

// acc[M][N] over k0 .. k0 + kc (the last < 16 columns masked), starting from part or zero.
template <int M, int N>
void micro(const float* x, int64_t ldx, const float* w, int64_t K, int64_t k0, int64_t kc,
           __m512* part, bool first) {
  __m512 acc[M][N];
  for (int i = 0; i < M; ++i)
    for (int j = 0; j < N; ++j) acc[i][j] = first ? _mm512_setzero_ps() : part[i * kNB + j];
  const int64_t end = k0 + kc;
  int64_t k = k0;
  for (; k + 16 <= end; k += 16) {
    __m512 wv[N];
    for (int j = 0; j < N; ++j) wv[j] = _mm512_loadu_ps(w + j * K + k);
    for (int i = 0; i < M; ++i) {
      const __m512 xv = _mm512_loadu_ps(x + i * ldx + k);
      for (int j = 0; j < N; ++j) acc[i][j] = _mm512_fmadd_ps(xv, wv[j], acc[i][j]);
    }
  }
  if (k < end) {
    const __mmask16 m = static_cast<__mmask16>((1u << (end - k)) - 1u);
    __m512 wv[N];
    for (int j = 0; j < N; ++j) wv[j] = _mm512_maskz_loadu_ps(m, w + j * K + k);
    for (int i = 0; i < M; ++i) {
      const __m512 xv = _mm512_maskz_loadu_ps(m, x + i * ldx + k);
      for (int j = 0; j < N; ++j) acc[i][j] = _mm512_fmadd_ps(xv, wv[j], acc[i][j]);
    }
  }
  for (int i = 0; i < M; ++i)
    for (int j = 0; j < N; ++j) part[i * kNB + j] = acc[i][j];
}

using MicroFn = void (*)(const float*, int64_t, const float*, int64_t, int64_t, int64_t, __m512*,
                         bool);

template <int M, int N = 1>
MicroFn micro_for_n(int n) {
  if constexpr (N < kNB) {
    if (n == N) return micro<M, N>;
    return micro_for_n<M, N + 1>(n);
  } else {
    (void)n;
    return micro<M, kNB>;
  }
}

// The micro-tile for m <= kMR rows of x and n <= kNB rows of w.
template <int M = 1>
MicroFn micro_for(int m, int n) {
  if constexpr (M < kMR) {
    if (m == M) return micro_for_n<M>(n);
    return micro_for<M + 1>(m, n);
  } else {
    (void)m;
    return micro_for_n<kMR>(n);
  }
}

}  // namespace
#endif

bool skinny_gemm_applies(int64_t rows, int64_t n, int64_t K) {
#ifdef __AVX512F__
  // Weights of >= kSkinnyMinFloats (crossovers.h) do not stay in cache between steps (they are
  // what the sgemm path streams slowly); below that sgemm's packed panels are reused and win.
  return rows >= 2 && rows <= kMaxRows && K >= kSkinnyMinK && n * K >= kSkinnyMinFloats;
#else
  (void)rows, (void)n, (void)K;
  return false;
#endif
}

bool skinny_gemm(const float* x, int64_t ldx, const float* w, int64_t K, float* y, int64_t ldy,
                 int64_t rows, int64_t n, bool accumulate) {
#ifdef __AVX512F__
  alignas(64) __m512 part[kMaxRows * kNB];
  // x is copied once per call to rows kx = K + 16 floats apart: rows K = 1536 floats apart sit
  // 6 KiB apart, i.e. on the same two of L1's 64 sets, and the x rows and weight rows of a
  // micro-tile then evict each other. Grow-only per thread: no allocation after the first call.
  const int64_t kx = K + 16;
  // A 64-byte load that straddles two cache lines costs two L1 accesses, and safetensors files
  // put tensors at arbitrary 4-byte offsets. When K is a multiple of 16 every weight row has the
  // same misalignment `mis` (in floats), so the K blocks start after a peel of (16 - mis) % 16
  // columns and the x rows are packed at the same offset from a 64-byte boundary: every
  // full-width load of the main loop is then aligned.
  const uintptr_t waddr = reinterpret_cast<uintptr_t>(w);
  const int64_t mis = (K % 16 == 0 && waddr % 4 == 0) ? static_cast<int64_t>((waddr / 4) % 16) : 0;
  const int64_t kpeel = (16 - mis) % 16;
  thread_local std::vector<float> xpack;
  const size_t need = static_cast<size_t>(std::min<int64_t>(rows, kMaxRows) * kx + 32);
  if (xpack.size() < need) xpack.resize(need);
  const uintptr_t xbase = (reinterpret_cast<uintptr_t>(xpack.data()) + 63) & ~uintptr_t{63};
  float* xs = reinterpret_cast<float*>(xbase) + mis;
  for (int64_t r0 = 0; r0 < rows; r0 += kMaxRows) {  // more rows than the buffer: slabs
    const int64_t nr = std::min<int64_t>(kMaxRows, rows - r0);
    for (int64_t i = 0; i < nr; ++i) std::copy_n(x + (r0 + i) * ldx, K, xs + i * kx);
    for (int64_t n0 = 0; n0 < n; n0 += kNB) {
      const int nb = static_cast<int>(std::min<int64_t>(kNB, n - n0));
      const float* wb = w + n0 * K;
      for (int64_t k0 = 0; k0 < K;) {
        // The first block is the peel (masked loads only), the others kKC columns from there.
        const int64_t kc = std::min(k0 == 0 && kpeel > 0 ? kpeel : kKC, K - k0);
        for (int64_t m0 = 0; m0 < nr; m0 += kMR) {
          const int mr = static_cast<int>(std::min<int64_t>(kMR, nr - m0));
          micro_for(mr, nb)(xs + m0 * kx, kx, wb, K, k0, kc, part + m0 * kNB, k0 == 0);
        }
        k0 += kc;
      }
      for (int64_t i = 0; i < nr; ++i) {
        float* yr = y + (r0 + i) * ldy + n0;
        for (int j = 0; j < nb; ++j) {
          const float s = hsum512(part[i * kNB + j]);
          yr[j] = accumulate ? yr[j] + s : s;
        }
      }
    }
  }
  return true;
#else
  (void)x, (void)ldx, (void)w, (void)K, (void)y, (void)ldy, (void)rows, (void)n, (void)accumulate;
  return false;
#endif
}

}  // namespace evla::cpu
