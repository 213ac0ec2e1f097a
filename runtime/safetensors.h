// safetensors reader: the file is mmapped; every tensor is validated (header length against file
// size, JSON, dtype, shape x dtype == byte range, ranges inside the data area and not overlapping).
// F16 and BF16 tensors are converted to F32 into an owned buffer on load; F32 tensors are used
// in place (copied if misaligned). Every error names the file and, where relevant, the tensor.
#pragma once
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "core/tensor.h"

namespace evla {

struct TensorInfo {
  std::string name;
  DType dtype = DType::F32;
  std::vector<int64_t> shape;
  uint64_t begin = 0, end = 0;  // byte offsets in the data area
};

class SafeTensors {
 public:
  SafeTensors() = default;
  ~SafeTensors();
  SafeTensors(const SafeTensors&) = delete;
  SafeTensors& operator=(const SafeTensors&) = delete;
  SafeTensors(SafeTensors&&) noexcept;
  SafeTensors& operator=(SafeTensors&&) noexcept;

  static SafeTensors open(const std::string& path);
  // Parses an in-memory file (fuzzing, tests). `source` names it in errors. Data is copied.
  static SafeTensors from_bytes(const uint8_t* data, size_t size, const std::string& source);

  bool has(const std::string& name) const;
  const TensorInfo& info(const std::string& name) const;  // throws naming file and tensor
  // F32 view of a tensor; throws if missing or if `expected` (when non-empty) differs, naming
  // the tensor, the expected and the found shape.
  Tensor get(const std::string& name, const std::vector<int64_t>& expected = {}) const;
  std::vector<std::string> names() const;
  const std::string& path() const { return path_; }
  // Gives the memory of [p, p + bytes) back to the kernel when it lies in the file mapping: the
  // whole pages inside the range are dropped from this process (MADV_DONTNEED) and a later read
  // faults them in again from the file, unchanged. For a tensor whose packed copy replaces it
  // (runtime/packed_weights.h), so packing does not double the weights' memory. No-op for an
  // in-memory copy (from_bytes), for converted tensors and for ranges outside the mapping.
  // Returns the bytes released.
  size_t release_pages(const void* p, size_t bytes) const;
  const std::map<std::string, std::string>& metadata() const { return metadata_; }

 private:
  void parse(const std::string& source);
  std::string path_;
  void* map_ = nullptr;          // mmapped file (or owned copy)
  size_t map_size_ = 0;
  bool owned_copy_ = false;
  const uint8_t* data_area_ = nullptr;
  std::map<std::string, TensorInfo> infos_;
  std::map<std::string, std::string> metadata_;
  std::map<std::string, std::vector<float>> converted_;  // F16/BF16/misaligned -> F32
};

// Writes tensors (all F32) to a safetensors file; used by `evla run-op` and tests.
struct NamedTensor { std::string name; std::vector<int64_t> shape; std::vector<float> data; };
void write_safetensors(const std::string& path, const std::vector<NamedTensor>& tensors,
                       const std::map<std::string, std::string>& metadata = {});
// Same, with chosen storage dtype per tensor (F16/BF16 rounding to nearest even), for tests.
void write_safetensors_dtype(const std::string& path, const std::vector<NamedTensor>& tensors,
                             DType dtype);

}  // namespace evla
