// A non-owning tensor view: F32 data in memory owned by an Arena (or a weight file buffer).
// Compute is F32 everywhere; F16/BF16 exist only as storage types converted when weights load.
#pragma once
#include <cstddef>
#include <cstdint>
#include <initializer_list>

namespace evla {

enum class DType : uint8_t { F32, F16, BF16 };

inline size_t dtype_size(DType t) { return t == DType::F32 ? 4 : 2; }

struct Tensor {
  static constexpr int kMaxDims = 4;
  float* data = nullptr;
  int ndim = 0;
  int64_t shape[kMaxDims] = {0, 0, 0, 0};
  int64_t stride[kMaxDims] = {0, 0, 0, 0};  // in elements

  Tensor() = default;
  Tensor(float* d, std::initializer_list<int64_t> dims) : data(d) {
    for (int64_t s : dims) shape[ndim++] = s;
    int64_t st = 1;
    for (int i = ndim - 1; i >= 0; --i) { stride[i] = st; st *= shape[i]; }
  }
  int64_t numel() const {
    int64_t n = 1;
    for (int i = 0; i < ndim; ++i) n *= shape[i];
    return ndim ? n : 0;
  }
  // 2-D helpers: most activations are [rows, cols] with a row stride (views into fused buffers).
  int64_t rows() const { return ndim >= 2 ? shape[0] : 1; }
  int64_t cols() const { return shape[ndim - 1]; }
  int64_t row_stride() const { return ndim >= 2 ? stride[0] : shape[0]; }
  bool contiguous() const {
    int64_t st = 1;
    for (int i = ndim - 1; i >= 0; --i) { if (stride[i] != st) return false; st *= shape[i]; }
    return true;
  }
  float* row(int64_t r) const { return data + r * row_stride(); }
  // Columns [c0, c0+n) of a 2-D tensor, keeping the row stride.
  Tensor col_slice(int64_t c0, int64_t n) const {
    Tensor t = *this;
    t.data = data + c0 * stride[ndim - 1];
    t.shape[ndim - 1] = n;
    return t;
  }
  // Rows [r0, r0+n) of a 2-D tensor.
  Tensor row_slice(int64_t r0, int64_t n) const {
    Tensor t = *this;
    t.data = data + r0 * row_stride();
    t.shape[0] = n;
    return t;
  }
};

}  // namespace evla
