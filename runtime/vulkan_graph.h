// The model graph on the Vulkan kernels: the same plan of segments as the CPU (runtime/
// vla_model.h), each segment one command buffer recorded at load for every sequence length the
// model accepts, resubmitted per step. Weights are uploaded once into device-local memory;
// activations and caches are suballocated from pools sized at load; the segment inputs and
// outputs (ModelIo) are host-visible, so hooks and the scheduler work on them unchanged.
// docs/VULKAN.md, "The model on Vulkan".
#pragma once
#include <memory>
#include <string>
#include <vector>

#include "runtime/segment_device.h"
#include "runtime/vla_model.h"

namespace evla::vk {
class Context;
struct Mat;
}

namespace evla {

struct VulkanGraphOptions {
  // Linear weights stored as F16 (F32 arithmetic); needs 16-bit storage (else MissingFeature).
  bool f16_weights = false;
  // Segment groups kept on the CPU: a comma list of vision, llm, head (tests and debugging;
  // EVLA_VULKAN_CPU_SEGMENTS sets it from the environment when empty).
  std::string cpu_segments;
};

class VulkanGraph : public SegmentDevice {
 public:
  // Uploads the weights, allocates the pools, moves the model's ModelIo into host-visible memory
  // and records every command buffer. A group whose recording needs a feature the device lacks
  // (VulkanError MissingFeature) stays on the CPU and fallback_log() says why; any other
  // failure throws.
  VulkanGraph(vk::Context& ctx, VlaModel& model, const VulkanGraphOptions& options = {});
  ~VulkanGraph() override;
  VulkanGraph(const VulkanGraph&) = delete;
  VulkanGraph& operator=(const VulkanGraph&) = delete;

  std::string name() const override;
  bool runs(const SegmentId& s) const override;
  void run(const SegmentId& s, int tokens, int reused_rows) override;
  // Allocates the device's first-camera prefix cache and records the vision and LLM segments
  // again: their full runs fill it, and a variant of each reads camera 0's rows from it.
  void enable_prefix_reuse() override;
  // For code above the runtime that records its own programs on the model's buffers (the
  // scheduler's caches and CKA probe, scheduler/ladder_caches.h, scheduler/cka_probe.h): the
  // context and the segment buffers' views.
  vk::Context& context();
  const ModelIoT<vk::Mat>& device_io() const;

  struct Memory { uint64_t weights = 0, activations = 0, io = 0, prefix = 0; };  // bytes per pool
  Memory memory() const;
  size_t command_buffers() const;
  // One line per segment group kept on the CPU ("" when the device runs everything).
  const std::string& fallback_log() const;

  struct Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace evla
