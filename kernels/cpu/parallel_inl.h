// When the CPU kernels split work over the pool: work below kMinParallelFlops /
// kMinParallelElems (crossovers.h) stays on the calling thread, where a parallel_for round
// trip (wake the workers, wait for the last one) would cost about as much as the work.
#pragma once
#include <algorithm>
#include <cstdint>

#include "kernels/cpu/crossovers.h"

namespace evla::cpu {

// min_chunk (in rows) for a row kernel over `cols` floats per row.
inline int64_t min_rows_for(int64_t cols) {
  cols = std::max<int64_t>(cols, 1);
  return std::max<int64_t>(1, (kMinParallelElems + cols - 1) / cols);
}

}  // namespace evla::cpu
