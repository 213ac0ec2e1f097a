// The backend options every policy-running command takes (evla step, eval, soak):
// --backend cpu|auto|vulkan, --device N, --vulkan-f16, --vulkan-validation. docs/VULKAN.md.
#pragma once
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "runtime/policy.h"

namespace evla::tool {

struct BackendArgs {
  std::string backend = "cpu";
  int device = -1;  // Vulkan device index (evla devices lists them); -1: EVLA_VULKAN_DEVICE or ranked
  bool f16 = false, validation = false;
  bool no_checksum = false;  // --no-checksum: skip checksum.txt (not soak's --no-verify)

  void add_options(CLI::App* c);
  void apply(PolicyOptions& o) const;
  // The same options as command-line arguments (for a child evla process).
  std::vector<std::string> argv() const;
};

}  // namespace evla::tool
