// The weights that run against few rows, repacked once at load into the panel layout of
// kernels/cpu/panel_gemm.h (the tiny models everywhere; any model's small head weights). The
// copies live here; each packed Linear's `panels` points into them. Which weights: those
// panel_packing_pays says so for, at the rows the model runs them with. Weights of >= 2 MiB at
// <= 32 rows (the skinny GEMM's case, e.g. GR00T's DiT) are left alone: they stream from DRAM at
// the same rate either way, and a copy would double their memory.
#pragma once
#include <cstddef>
#include <memory>

#include "runtime/config.h"
#include "runtime/weights.h"

namespace evla {

class PackedWeights {
 public:
  // Packs what pays off (see above) and sets the Linears' `panels`; packs nothing on builds
  // without the panel kernel (no AVX-512), so those keep the sgemm path.
  void pack(ModelWeights& w, const ModelConfig& c);
  size_t bytes() const { return floats_ * sizeof(float); }

 private:
  struct Free { void operator()(float* p) const; };
  std::unique_ptr<float, Free> buf_;
  size_t floats_ = 0;
};

}  // namespace evla
