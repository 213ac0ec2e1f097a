#include "tools/evla/backend_args.h"

namespace evla::tool {

void BackendArgs::add_options(CLI::App* c) {
  c->add_option("--backend", backend,
                "cpu | auto | vulkan (auto: Vulkan on a GPU, else the CPU with one log line)")
      ->check(CLI::IsMember({"cpu", "auto", "vulkan"}));
  c->add_option("--device", device, "Vulkan device index (evla devices); default EVLA_VULKAN_DEVICE or the ranking")
      ->check(CLI::NonNegativeNumber);
  c->add_flag("--vulkan-f16", f16, "Vulkan: linear weights stored as F16 (F32 arithmetic; needs 16-bit storage)");
  c->add_flag("--vulkan-validation", validation,
              "Vulkan: enable the Khronos validation layer (Debian vulkan-validationlayers)");
  c->add_flag("--no-checksum", no_checksum,
              "do not verify model.safetensors against the model's checksum.txt");
}

void BackendArgs::apply(PolicyOptions& o) const {
  o.backend = backend;
  o.vulkan_device = device;
  o.vulkan_f16 = f16;
  o.vulkan_validation = validation;
  o.verify_checksum = !no_checksum;
}

std::vector<std::string> BackendArgs::argv() const {
  std::vector<std::string> a = {"--backend", backend};
  if (device >= 0) a.insert(a.end(), {"--device", std::to_string(device)});
  if (f16) a.push_back("--vulkan-f16");
  if (validation) a.push_back("--vulkan-validation");
  if (no_checksum) a.push_back("--no-checksum");
  return a;
}

}  // namespace evla::tool
