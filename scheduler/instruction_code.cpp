#include "scheduler/instruction_code.h"

#include <cmath>
#include <cstdint>

namespace evla::sched {

namespace {
// splitmix64: a fixed, well-mixed hash of the id and the dimension.
uint64_t mix(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}
}  // namespace

void instruction_code(std::span<const int> ids, float* out) {
  double acc[kInstructionCodeDims] = {};
  for (int id : ids)
    for (int d = 0; d < kInstructionCodeDims; ++d) {
      const uint64_t h = mix(uint64_t(uint32_t(id)) * kInstructionCodeDims + d);
      acc[d] += double(h >> 11) / double(1ull << 53) * 2.0 - 1.0;  // uniform in [-1, 1)
    }
  double norm = 0;
  for (double v : acc) norm += v * v;
  norm = std::sqrt(norm);
  for (int d = 0; d < kInstructionCodeDims; ++d) out[d] = norm > 0 ? float(acc[d] / norm) : 0.f;
}

}  // namespace evla::sched
