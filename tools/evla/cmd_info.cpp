// evla info DIR: architecture, parameters per module and analytic FLOPs per module of a full step.
#include <cstdio>

#include "runtime/checksum.h"
#include "tools/evla/command.h"
#include "eval/model_source.h"

namespace evla::tool {
using namespace evla::eval;

namespace {

struct InfoArgs {
  ModelSource source;
  std::string positional;
  bool devices = false;
} args;

}  // namespace
int print_vulkan_devices(FILE* out, int device = -1);  // tools/evla/cmd_devices.cpp
namespace {

int run_info() {
  if (args.devices) {
    print_vulkan_devices(stdout);
    if (args.positional.empty() && args.source.model_dir.empty() && args.source.config_path.empty()) return 0;
    std::printf("\n");
  }
  if (!args.positional.empty()) args.source.model_dir = args.positional;
  const std::string dir = args.source.resolve();
  PolicyOptions opt;
  opt.threads = 1;
  auto policy = Policy::load(dir, opt);
  VlaModel& m = policy->model();
  const ModelConfig& c = m.config();
  // FLOPs are counted for the longest instruction the model accepts.
  std::vector<int> ids(c.llm.max_text_tokens, 0);
  m.set_text(ids);
  const ParamCounts pc = count_params(m.weights_file());
  const auto mf = m.module_flops();
  const double total = m.full_step_flops();
  std::printf("model      %s (%s)\n", c.name.c_str(), dir.c_str());
  std::printf("image      %d x %d x 3, %d camera(s)\n", c.image.height, c.image.width, c.image.cameras);
  std::printf("vision     ViT patch %d, width %d, %d layers, %d heads, mlp %d -> %d tokens/camera\n",
              c.vision.patch, c.vision.width, c.vision.layers, c.vision.heads, c.vision.mlp,
              c.patches_per_camera());
  std::printf("llm        width %d, %d layers, %d heads / %d kv heads x %d, mlp %d, vocab %d, <= %d text tokens\n",
              c.llm.width, c.llm.layers, c.llm.heads, c.llm.kv_heads, c.llm.head_dim, c.llm.mlp,
              m.vocab_size(), c.llm.max_text_tokens);
  std::printf("head       %s, width %d, %d blocks, %d heads, mlp %d, %d steps, horizon %d x %d, state %d%s\n",
              head_type_name(c.head.type), c.head.width, c.head.layers, c.head.heads, c.head.mlp,
              c.head.steps, c.head.horizon, c.head.action_dim, c.head.state_dim,
              c.head.state_since_vision ? " (+ its change since vision)" : "");
  std::printf("tokens     %d (vision %d + text %d)\n", m.tokens(), c.vision_tokens(), c.llm.max_text_tokens);
  std::printf("\n%-14s %12s %14s %8s\n", "module", "parameters", "MFLOP/step", "share");
  auto row = [&](const char* n, int64_t p, double f) {
    std::printf("%-14s %12lld %14.3f %7.1f%%\n", n, static_cast<long long>(p), f / 1e6, 100 * f / total);
  };
  row("vision", pc.vision, mf.vision);
  row("llm", pc.llm, mf.llm);
  if (c.head.type == HeadType::FlowDit) row("head_kv", 0, mf.head_kv);
  row("head_prepare", 0, mf.head_prepare);
  row("head_steps", pc.head, mf.head_steps);
  row("total", pc.vision + pc.llm + pc.head, total);
  std::printf("\nweights    %s, FNV-1a 64 checksum %s\n", (dir + "/model.safetensors").c_str(),
              checksum_hex(file_checksum(dir + "/model.safetensors")).c_str());
  std::printf("arena      %.2f MiB reserved, %.2f MiB used (activations and caches)\n",
              m.arena_bytes() / 1048576.0, m.arena_used() / 1048576.0);
  std::printf("packed     %.2f MiB (weights repacked at load for the panel GEMM; 0 without AVX-512); "
              "%.2f MiB of the file's pages released in exchange\n",
              m.packed_weight_bytes() / 1048576.0, m.released_weight_bytes() / 1048576.0);
  return 0;
}

Registrar reg{"info",
              [](CLI::App& app) {
                auto* c = app.add_subcommand("info", "print a model's architecture, parameters and FLOPs per module");
                c->add_option("dir", args.positional, "model directory");
                args.source.add_options(c);
                c->add_flag("--devices", args.devices,
                            "also list the Vulkan devices and their features (as evla devices); alone: only that");
                return c;
              },
              run_info};

}  // namespace
}  // namespace evla::tool
