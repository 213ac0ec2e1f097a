// The per-episode initial noise x^0 (docs/MODEL.md, "Initial noise"): standard normal values from
// SplitMix64 (counter i -> 64 random bits) and the Box-Muller transform, so the same seed gives the
// same buffer on every machine and thread count, with no generator state beyond the seed.
#pragma once
#include <cmath>
#include <cstdint>

namespace evla {

inline uint64_t splitmix64(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

// Fills n standard-normal floats for `seed`.
inline void fill_normal(uint64_t seed, float* out, int64_t n) {
  for (int64_t i = 0; i < n; i += 2) {
    uint64_t a = splitmix64(seed * 0x100000001B3ull + static_cast<uint64_t>(i));
    uint64_t b = splitmix64(a ^ 0xD1B54A32D192ED03ull);
    double u1 = (static_cast<double>(a >> 11) + 1.0) * 0x1.0p-53;  // (0, 1]
    double u2 = static_cast<double>(b >> 11) * 0x1.0p-53;          // [0, 1)
    double r = std::sqrt(-2.0 * std::log(u1));
    out[i] = static_cast<float>(r * std::cos(2.0 * M_PI * u2));
    if (i + 1 < n) out[i + 1] = static_cast<float>(r * std::sin(2.0 * M_PI * u2));
  }
}

// Row `row` of an episode's noise stream (aligned head reuse, docs/MODEL.md "Initial noise"):
// n standard-normal floats that depend only on (seed, row).
inline void fill_normal_row(uint64_t seed, int64_t row, float* out, int n) {
  fill_normal(splitmix64(seed ^ 0xA11C4ED5EEDull) + static_cast<uint64_t>(row), out, n);
}

}  // namespace evla
