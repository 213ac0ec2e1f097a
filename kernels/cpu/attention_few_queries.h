// Internal to kernels/cpu and its tests: attention for a few query rows (the action head's 17:
// 16 action tokens and the state token, at every denoising step) against any number of keys,
// without packing K or V. `attention` takes it where it applies (few_queries_applies).
#pragma once
#include <cstdint>

#include "kernels/cpu/attention_heads.h"
#include "kernels/kernels.h"

namespace evla::cpu {

inline constexpr int64_t kFewQueriesMax = 17;
// Up to this many keys this kernel is measured against the general one's tiles: 17 x 1024
// keys, 32 heads x 48, 1063-1079 us here (session 17, heads in groups) against 1535-1594 us
// there (session 16); at 256 keys 249-255 here, 355-361 there. It keeps every score (Tk x 17
// floats per head), so past this bound the general kernel's online softmax takes over.
inline constexpr int64_t kFewQueriesMaxKeys = 1024;

// AVX-512 builds, no causal mask, Tq <= 17, Tk <= 1024, head_dim a multiple of 16 up to 128.
bool few_queries_applies(int64_t Tq, int64_t Tk, const AttentionShape& s);

// Heads h0 .. h1 (not causal). Tq <= kFewQueriesMax; the caller checked few_queries_applies.
// Scratch is per thread and only grows (no allocation once a shape has run).
void attend_few_queries(const AttentionHeads& a, int64_t h0, int64_t h1);

}  // namespace evla::cpu
