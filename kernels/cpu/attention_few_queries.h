// Internal to kernels/cpu and its tests: attention for a few query rows (the action head's 17:
// 16 action tokens and the state token, at every denoising step) against many keys,
// without packing K or V. `attention` takes it where it applies (few_queries_applies).
#pragma once
#include <cstdint>

#include "kernels/cpu/attention_heads.h"
#include "kernels/cpu/crossovers.h"
#include "kernels/kernels.h"

namespace evla::cpu {

inline constexpr int64_t kFewQueriesMax = 17;

// AVX-512 builds, no causal mask, Tq <= 17, Tk <= kFewQueriesMaxKeys (crossovers.h: the kernel
// keeps every score, Tk x 17 floats per head; past the bound the general kernel's online
// softmax is faster), head_dim a multiple of 16 up to 128.
bool few_queries_applies(int64_t Tq, int64_t Tk, const AttentionShape& s);

// Heads h0 .. h1 (not causal). Tq <= kFewQueriesMax; the caller checked few_queries_applies.
// Scratch is per thread and only grows (no allocation once a shape has run).
void attend_few_queries(const AttentionHeads& a, int64_t h0, int64_t h1);

}  // namespace evla::cpu
