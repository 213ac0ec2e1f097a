// Internal to kernels/cpu: one attention call's operands as the AVX-512 attention paths
// (attention_few_queries.cpp, attention_lanes.cpp) take them, and the per-thread scratch that
// every attention path grows.
#pragma once
#include <cstddef>
#include <cstdint>
#include <vector>

namespace evla::cpu {

// q [Tq, ldq], k / v [Tk, ldk / ldv], o [Tq, ldo], rows contiguous, heads side by side (head h:
// columns h * head_dim ..; its kv head h / group). scale multiplies q. Causal: query i sees keys
// 0 .. i + (Tk - Tq); a row that sees no key gets zeros.
struct AttentionHeads {
  const float* q;
  int64_t ldq;
  const float* k;
  int64_t ldk;
  const float* v;
  int64_t ldv;
  float* o;
  int64_t ldo;
  int64_t Tq, Tk;
  int head_dim;
  int group;
  bool causal;
  float scale;
};

// A per-thread scratch buffer of at least `floats` floats from a 64-byte boundary: buf only
// grows (no allocation once a shape has run); returns the aligned start.
inline float* grow_aligned64(std::vector<float>& buf, std::size_t floats) {
  if (buf.size() < floats + 16) buf.resize(floats + 16);
  const auto addr = reinterpret_cast<uintptr_t>(buf.data());
  return buf.data() + ((64 - addr % 64) % 64) / sizeof(float);
}

}  // namespace evla::cpu
