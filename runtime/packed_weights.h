// The weights repacked once at load into the panel layout of kernels/cpu/panel_gemm.h: those
// that run against few rows (the tiny models everywhere; any model's small head weights) and
// those that run against many (> 96: the 256-264-token vision encoder and LLM of GR00T-sized
// models). The copies live here; each packed Linear's `panels` points into them. Which weights:
// those panel_packing_pays says so for, at the rows the model runs them with (GR00T's DiT
// weights too: 17 rows against 9-38 MB, which the panel kernel's streaming path reads faster
// than skinny_gemm reads them in place). Given the weights file, the original pages of
// each packed weight go back to the kernel once copied, so packing does not double the memory.
#pragma once
#include <cstddef>
#include <memory>

#include "runtime/config.h"
#include "runtime/safetensors.h"
#include "runtime/weights.h"

namespace evla {

class PackedWeights {
 public:
  // Packs what pays off (see above) and sets the Linears' `panels`; packs nothing on builds
  // without the panel kernel (no AVX-512), so those keep the sgemm path.
  // When `source` (the file the weights map) is given, each packed weight's original pages go
  // back to the kernel once copied (SafeTensors::release_pages): the copy replaces them.
  void pack(ModelWeights& w, const ModelConfig& c, const SafeTensors* source = nullptr);
  size_t bytes() const { return floats_ * sizeof(float); }
  size_t released_bytes() const { return released_; }

 private:
  struct Free { void operator()(float* p) const; };
  std::unique_ptr<float, Free> buf_;
  size_t floats_ = 0;
  size_t released_ = 0;
};

}  // namespace evla
