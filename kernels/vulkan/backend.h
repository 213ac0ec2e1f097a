// Backend choice (docs/VULKAN.md, "Backend choice" and "Fallback"): --backend auto|cpu|vulkan.
//  - cpu: the CPU kernels.
//  - vulkan: the Vulkan device (the chosen one, or the override); any failure is a VulkanError.
//  - auto: Vulkan only when the chosen device is a GPU (not a CPU-type device such as lavapipe)
//    or an explicit device override names a usable device; otherwise, or when the Vulkan context
//    fails to initialise, the CPU with one log line saying why.
#pragma once
#include <memory>
#include <string>
#include <vector>

#include "kernels/vulkan/context.h"

namespace evla::vk {

enum class Backend { Cpu, Vulkan };

struct BackendDecision {
  Backend backend = Backend::Cpu;
  int device = -1;   // the Vulkan device index when backend == Vulkan
  std::string log;   // one line for the user when auto fell back to the CPU ("" otherwise)
};

// The decision from a device list (pure; `why_none` explains an empty list). Throws evla::Error
// for an unknown mode and VulkanError when mode is "vulkan" and no usable device exists.
BackendDecision decide_backend(const std::string& mode, const std::vector<DeviceInfo>& devices,
                               const std::string& why_none, int device_override = -1);
// The same on this machine's devices (device_override < 0: EVLA_VULKAN_DEVICE or the ranking).
BackendDecision decide_backend(const std::string& mode, int device_override = -1);

// Decides and, for Vulkan, creates the context. Returns null for the CPU; under auto a context
// that fails to initialise (out of memory, pipeline, ...) also gives null and *log says why;
// under "vulkan" the VulkanError propagates.
std::unique_ptr<Context> open_backend(const std::string& mode, ContextOptions opts,
                                      std::string* log = nullptr);

}  // namespace evla::vk
