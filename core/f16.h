// The one set of half-precision conversions (safetensors F16/BF16 tensors, the Vulkan backend's
// f16 weights): widening is exact; narrowing rounds to nearest even, overflow goes to inf, and a
// NaN stays a quiet NaN.
#pragma once
#include <cstdint>

namespace evla {

float f16_to_f32(uint16_t h);
float bf16_to_f32(uint16_t h);
uint16_t f32_to_f16(float f);
uint16_t f32_to_bf16(float f);

}  // namespace evla
