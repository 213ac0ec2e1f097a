// evla bench kernels: kernel micro-benchmarks on Google Benchmark (CPU), or the Vulkan kernel
// benchmarks (--backend vulkan), printed as one table; --json FILE writes the same rows.
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>

#include "core/error.h"
#include "core/output_file.h"
#include "bench/bench_kernels.h"
#include "bench/bench_registry.h"
#include "tools/evla/checked_options.h"
#ifdef EVLA_HAVE_VULKAN
#include "kernels/vulkan/bench.h"
#include "kernels/vulkan/context.h"
#endif

namespace evla::tool {
using namespace evla::bench;

namespace {

struct {
  std::string backend = "cpu", json, filter;
  bool quick = false, no_baselines = false;
  int threads = 1, reps = 20;
  double min_time = 0.3;
  std::vector<std::string> configs;
} args;

const std::vector<std::string> kDefaultConfigs = {"tools/python/configs/tiny-flow.json",
                                                  "tools/python/configs/tiny-ddim.json",
                                                  "models/shapes/smolvla.json", "models/shapes/gr00t-n1.5.json"};

// A relative config path is tried from the working directory, then from $EVLA_SOURCE_DIR.
std::string find_config(const std::string& p) {
  namespace fs = std::filesystem;
  if (fs::exists(p) || fs::path(p).is_absolute()) return p;
  if (const char* src = std::getenv("EVLA_SOURCE_DIR")) {
    fs::path q = fs::path(src) / p;
    if (fs::exists(q)) return q.string();
  }
  return p;
}

KernelBenchReport run_vulkan() {
#ifdef EVLA_HAVE_VULKAN
  std::string why;
  if (!evla::vk::vulkan_available(&why)) throw Error("bench kernels --backend vulkan: no usable Vulkan device: " + why);
  evla::vk::ContextOptions o;
  o.device_pool_bytes = 96ull << 20;
  evla::vk::Context ctx(o);
  evla::vk::BenchOptions bo;
  bo.reps = args.reps;
  bo.quick = args.quick;
  KernelBenchReport rep;
  rep.backend = "vulkan";
  rep.device = ctx.device().name + " (" + evla::vk::device_type_name(ctx.device().type) + ")";
  rep.load_before = load_average();
  for (const auto& r : evla::vk::bench_kernels(ctx, bo)) {
    KernelBenchRow row;
    row.kernel = r.kernel;
    row.variant = "vulkan";
    row.shape = r.shape;
    row.bound = r.gflops > 0 ? "compute" : "memory";
    row.seconds = r.ms * 1e-3;
    row.gflops = r.gflops;
    row.flops = r.gflops * 1e9 * row.seconds;
    rep.rows.push_back(row);
  }
  rep.load_after = load_average();
  rep.notes.push_back("Vulkan: ms per dispatch (best of the timed submits); no device peak is measured, "
                      "so %peak is left empty; no in-process baselines on the device");
  return rep;
#else
  throw Error("bench kernels --backend vulkan: this evla was built without the Vulkan backend (EVLA_VULKAN=OFF)");
#endif
}

int run() {
  check_output_path("--json", args.json);
  KernelBenchReport rep;
  if (args.backend == "vulkan") {
    rep = run_vulkan();
  } else if (args.backend == "cpu") {
    KernelBenchOptions o;
    for (const auto& c : args.configs.empty() ? kDefaultConfigs : args.configs) o.configs.push_back(find_config(c));
    if (args.quick && args.configs.empty()) o.configs = {find_config(kDefaultConfigs[0])};
    o.filter = args.filter;
    o.quick = args.quick;
    o.threads = args.threads;
    o.min_time = args.quick && args.min_time == 0.3 ? 0.02 : args.min_time;
    o.baselines = !args.no_baselines;
    rep = run_kernel_bench(o);
  } else {
    throw Error("bench kernels: --backend must be cpu or vulkan, not '" + args.backend + "'");
  }
  print_kernel_bench(stdout, rep);
  if (!args.json.empty()) {
    const std::string why = write_whole_file(args.json, kernel_bench_json(rep).dump(2) + "\n");
    if (!why.empty()) throw Error(args.json + ": " + why);
  }
  return 0;
}

BenchRegistrar reg{"kernels", [](CLI::App& bench) {
  auto* c = bench.add_subcommand("kernels",
                                 "kernel micro-benchmarks (Google Benchmark): GFLOP/s or GB/s, % of the measured "
                                 "FMA / STREAM-triad peak, ratios vs OpenBLAS sgemm and a naive attention");
  c->add_option("--backend", args.backend, "cpu | vulkan");
  c->add_option("--json", args.json, "write the results as JSON");
  c->add_option("--filter", args.filter, "regex on kernel/variant/shape (baselines of matches always run)");
  c->add_flag("--quick", args.quick, "small shapes, short runs (smoke test)");
  c->add_option("--threads", args.threads, "threads of our pool (and of the baselines)")->check(CLI::PositiveNumber);
  c->add_option("--min-time", args.min_time, "minimum seconds per case (Google Benchmark)")->check(CLI::PositiveNumber);
  c->add_option("--config", args.configs,
                "model configs whose shapes are used (repeatable; default: tiny-flow, tiny-ddim, smolvla, gr00t-n1.5)");
  c->add_flag("--no-baselines", args.no_baselines, "skip the sgemm / naive-attention baselines");
  c->add_option("--reps", args.reps, "Vulkan: dispatches per timed command buffer")->check(CLI::PositiveNumber);
  return c;
}, run};

}  // namespace
}  // namespace evla::tool
