// Internal to kernels/cpu and its tests: the shape thresholds at which the CPU kernels switch
// from one kernel or path to another. They were chosen from one-thread measurements
// (docs/PERFORMANCE.md, "Why the kernels choose what they choose"); another CPU may have other
// crossovers.
#pragma once
#include <cstdint>

namespace evla::cpu {

// Work split over the pool only from these sizes: below, a parallel_for round trip costs more
// than it saves (parallel_inl.h).
inline constexpr double kMinParallelFlops = 2e6;     // GEMM-like kernels
inline constexpr int64_t kMinParallelElems = 32768;  // memory-bound row kernels

// Tiled attention (attention.cpp): P V reads V unpacked, in place, up to this many keys; past
// it the packed copy costs less than the strided rows' few cache sets.
inline constexpr int64_t kVInPlaceMaxKeys = 128;

// Few-query attention (attention_few_queries.h) up to this many keys; past it the tiled
// kernel's online softmax (the few-query kernel keeps every score).
inline constexpr int64_t kFewQueriesMaxKeys = 1024;

// Lanes attention (attention_lanes.h) from this many query rows, bidirectional / causal; below
// them the tiled kernel is faster.
inline constexpr int64_t kLanesMinRows = 128;
inline constexpr int64_t kLanesMinRowsCausal = 256;

// One-row linear (linear.cpp): sgemm rather than sgemv with OpenBLAS's AVX-512 kernels for
// fewer than this many output features and at most this many weight floats (1 MiB).
inline constexpr int64_t kOneRowSgemmMaxN = 1536;
inline constexpr int64_t kOneRowSgemmMaxFloats = 256 * 1024;

// Panel GEMM (panel_gemm.h): past kPanelMaxRows rows x is copied into row groups per call (the
// many-rows path); one-row calls are packed only up to kPanelOneRowMaxFloats of weight (past
// it sgemv reads faster); up to kPanelMaxRows rows, weights of at least kPanelStreamFloats
// (1 MiB: past L2) take the streaming path.
inline constexpr int64_t kPanelMaxRows = 96;
inline constexpr int64_t kPanelOneRowMaxFloats = 256 * 1024;
inline constexpr int64_t kPanelStreamFloats = int64_t{1} << 18;

// Skinny GEMM (skinny_gemm.h), for unpacked weights: from 2 rows, K >= kSkinnyMinK and at
// least kSkinnyMinFloats of weight (2 MiB: it does not stay in cache between steps).
inline constexpr int64_t kSkinnyMinK = 64;
inline constexpr int64_t kSkinnyMinFloats = int64_t{1} << 19;

}  // namespace evla::cpu
