#include "core/f16.h"

#include <bit>

namespace evla {

float f16_to_f32(uint16_t h) {
  const uint32_t sign = static_cast<uint32_t>(h & 0x8000u) << 16;
  const uint32_t exp = (h >> 10) & 0x1fu;
  const uint32_t mant = h & 0x3ffu;
  uint32_t bits;
  if (exp == 0) {
    if (mant == 0) {
      bits = sign;  // +-0
    } else {
      // Subnormal: value = mant * 2^-24, exactly representable as a normal F32.
      const float v = static_cast<float>(mant) * 0x1p-24f;
      bits = sign | std::bit_cast<uint32_t>(v);
    }
  } else if (exp == 31) {
    // Inf (mant == 0) or NaN: keep the payload bits (the top of the F32 mantissa).
    bits = sign | 0x7f800000u | (mant << 13);
  } else {
    bits = sign | ((exp + 112u) << 23) | (mant << 13);
  }
  return std::bit_cast<float>(bits);
}

float bf16_to_f32(uint16_t h) { return std::bit_cast<float>(static_cast<uint32_t>(h) << 16); }

uint16_t f32_to_f16(float f) {
  const uint32_t x = std::bit_cast<uint32_t>(f);
  const uint16_t sign = static_cast<uint16_t>((x >> 16) & 0x8000u);
  const uint32_t ax = x & 0x7fffffffu;
  if (ax >= 0x7f800000u) {
    if (ax == 0x7f800000u) return sign | 0x7c00u;  // inf
    // NaN: keep the top payload bits and set the quiet bit so it never becomes inf.
    return static_cast<uint16_t>(sign | 0x7c00u | 0x200u | ((ax & 0x7fffffu) >> 13));
  }
  if (ax >= 0x477ff000u) return sign | 0x7c00u;  // >= 65520 rounds (to even) to inf
  const uint32_t exp = ax >> 23;
  const uint32_t mant = (ax & 0x7fffffu) | 0x800000u;  // implicit bit (exp > 0 here or tiny)
  if (exp < 113) {
    // Result is an F16 subnormal (or zero, or rounds up to the smallest normal 0x0400).
    if (exp < 102) return sign;  // < 2^-25: rounds to zero
    const uint32_t s = 126 - exp;  // 14..24
    uint32_t r = mant >> s;
    const uint32_t rem = mant & ((1u << s) - 1u);
    const uint32_t half = 1u << (s - 1);
    if (rem > half || (rem == half && (r & 1u))) ++r;
    return static_cast<uint16_t>(sign | r);
  }
  // Normal: rebias the exponent, round the low 13 mantissa bits; a carry moves into the exponent.
  uint32_t r = ((exp - 112u) << 10) | ((ax >> 13) & 0x3ffu);
  const uint32_t rem = ax & 0x1fffu;
  if (rem > 0x1000u || (rem == 0x1000u && (r & 1u))) ++r;
  return static_cast<uint16_t>(sign | r);
}

uint16_t f32_to_bf16(float f) {
  const uint32_t x = std::bit_cast<uint32_t>(f);
  if ((x & 0x7fffffffu) > 0x7f800000u)  // NaN: truncate the payload and force the quiet bit
    return static_cast<uint16_t>((x >> 16) | 0x40u);
  const uint32_t rounding = 0x7fffu + ((x >> 16) & 1u);
  return static_cast<uint16_t>((x + rounding) >> 16);  // overflow past max rounds to inf (RNE)
}

}  // namespace evla
