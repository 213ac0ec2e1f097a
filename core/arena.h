// The arena: one aligned block reserved when a model loads, holding every activation and cache.
// Allocation is a bump pointer; nothing is freed until the arena dies, so a step never mallocs.
#pragma once
#include <cstddef>
#include <cstdint>
#include <string>

#include "core/tensor.h"

namespace evla {

class Arena {
 public:
  static constexpr size_t kAlign = 64;
  Arena() = default;
  explicit Arena(size_t bytes) { reserve(bytes); }
  ~Arena();
  Arena(const Arena&) = delete;
  Arena& operator=(const Arena&) = delete;

  // Reserves the block (zero-filled, pages touched now so a step never faults them in).
  void reserve(size_t bytes);
  // Returns `count` floats, 64-byte aligned; throws evla::Error naming `what` when full.
  float* alloc_floats(size_t count, const char* what = "buffer");
  Tensor alloc(std::initializer_list<int64_t> dims, const char* what = "buffer");
  void reset() { used_ = 0; }

  size_t capacity() const { return capacity_; }
  size_t used() const { return used_; }
  const uint8_t* base() const { return base_; }

 private:
  uint8_t* base_ = nullptr;
  size_t capacity_ = 0;
  size_t used_ = 0;
};

// A planner over an arena for plan_io / plan_activations (runtime/activations.h): without an
// arena it only adds up the bytes (the first pass); with one it allocates (the second).
class ArenaPlanner {
 public:
  using Mat = Tensor;
  explicit ArenaPlanner(Arena* arena = nullptr) : arena_(arena) {}
  Tensor mat(int64_t rows, int64_t cols, const char* what) {
    if (arena_) return arena_->alloc({rows, cols}, what);
    bytes_ += (size_t(rows) * size_t(cols) * sizeof(float) + Arena::kAlign - 1) / Arena::kAlign * Arena::kAlign;
    return Tensor();
  }
  size_t bytes() const { return bytes_; }

 private:
  Arena* arena_;
  size_t bytes_ = 0;
};

}  // namespace evla
