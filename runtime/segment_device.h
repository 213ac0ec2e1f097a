// A device that runs segments of the model's plan instead of the CPU kernels (the Vulkan graph,
// runtime/vulkan_graph.h). The segment inputs and outputs (hidden states, z, the state, x^m) live
// in host-visible memory the device shares with the model (VlaModel::set_io), so hooks read and
// write them exactly as on the CPU and the scheduler runs unchanged on both backends.
#pragma once
#include <string>

#include "runtime/hooks.h"

namespace evla {

class SegmentDevice {
 public:
  virtual ~SegmentDevice() = default;
  virtual std::string name() const = 0;
  // False for a segment the device does not run; the model then runs it with the CPU kernels
  // (the per-segment fallback, docs/VULKAN.md "Fallback").
  virtual bool runs(const SegmentId& s) const = 0;
  // Runs one segment to completion (the outputs are readable on the host when it returns).
  // tokens: the current sequence length; reused_rows > 0 (vision and LLM layers under first-camera
  // reuse): that many of camera 0's rows come from the device's prefix cache.
  virtual void run(const SegmentId& s, int tokens, int reused_rows) = 0;
  // First-camera reuse (VlaModel::enable_prefix_reuse): allocates the device's prefix cache and
  // records the segments that fill and read it. At load; throws if the device cannot.
  virtual void enable_prefix_reuse() = 0;
};

}  // namespace evla
