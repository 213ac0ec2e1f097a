#include "core/arena.h"

#include <cstdlib>
#include <cstring>
#include <new>

#include "core/error.h"

namespace evla {

Arena::~Arena() { std::free(base_); }

void Arena::reserve(size_t bytes) {
  std::free(base_);
  bytes = (bytes + kAlign - 1) / kAlign * kAlign;
  base_ = static_cast<uint8_t*>(std::aligned_alloc(kAlign, bytes ? bytes : kAlign));
  if (!base_) throw Error("arena: cannot reserve " + std::to_string(bytes) + " bytes");
  std::memset(base_, 0, bytes);
  capacity_ = bytes;
  used_ = 0;
}

float* Arena::alloc_floats(size_t count, const char* what) {
  size_t bytes = (count * sizeof(float) + kAlign - 1) / kAlign * kAlign;
  if (used_ + bytes > capacity_)
    throw Error(std::string("arena: out of space allocating ") + what + " (" +
                std::to_string(bytes) + " bytes, " + std::to_string(capacity_ - used_) +
                " left of " + std::to_string(capacity_) + ")");
  float* p = reinterpret_cast<float*>(base_ + used_);
  used_ += bytes;
  return p;
}

Tensor Arena::alloc(std::initializer_list<int64_t> dims, const char* what) {
  size_t n = 1;
  for (int64_t d : dims) n *= static_cast<size_t>(d);
  Tensor t(alloc_floats(n, what), dims);
  return t;
}

}  // namespace evla
