// Internal to kernels/cpu and its tests: attention with the query rows in the lanes of the
// registers (32 rows per work item), for self-attention blocks of any head_dim that is a multiple
// of 4. `attention` takes it where it applies (lanes_applies); see attention_lanes.cpp.
#pragma once
#include <cstdint>

#include "kernels/cpu/attention_heads.h"
#include "kernels/cpu/crossovers.h"
#include "kernels/kernels.h"

namespace evla::cpu {

inline constexpr int64_t kLanesRows = 32;  // query rows per work item
// The kernel keeps a work item's whole score block (Tk x 32 floats: 256 KiB at this bound) for
// an exact softmax in one pass.
inline constexpr int64_t kLanesMaxKeys = 2048;

// AVX-512 builds, more than kFewQueriesMax query rows, Tk <= kLanesMaxKeys, head_dim % 4 == 0
// up to 256, and where it is faster than the tiled kernel (from kLanesMinRows query rows,
// kLanesMinRowsCausal with a causal mask: crossovers.h).
bool lanes_applies(int64_t Tq, int64_t Tk, const AttentionShape& s);

// The kv head a thread last copied into contiguous rows ([Tk][head_dim] for K and for V): a
// thread that runs several items of one kv head (every query block of a sequence, GQA) reads
// the copy, whose rows the hardware prefetchers follow. One per parallel_for chunk: it lives
// for one attention call (a new call may reuse the same pointers for other data).
struct LanesHeadCache {
  int64_t kv_head = -1;  // the kv head now copied (-1: none)
};

// One work item: head h, query block qb of ceil(Tq / kLanesRows), counted from the last row
// (block 0: rows Tq - kLanesRows .. Tq; the last block may be partial and holds row 0); cache
// may be null (no copy). Scratch and the copies are per thread and only grow (no allocation
// once a shape has run).
void attend_lanes(const AttentionHeads& a, int h, int64_t qb, LanesHeadCache* cache);

}  // namespace evla::cpu
