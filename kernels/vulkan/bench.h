// Kernel micro-benchmarks on the Vulkan device (`evla bench kernels --backend vulkan` and
// `evla devices --bench` run them). Each case records `reps` dispatches of one kernel into
// one command buffer (the automatic barriers serialise them, as in a model step), submits it
// once to warm up, then times `rounds` submits by wall clock; ms is per dispatch.
#pragma once
#include <cstdio>
#include <string>
#include <vector>

#include "kernels/vulkan/context.h"

namespace evla::vk {

struct BenchResult {
  std::string kernel, shape;
  double ms = 0;      // per dispatch (best round)
  double gflops = 0;  // analytic FLOPs (docs/MODEL.md) / time; 0 for memory-bound kernels
};

struct BenchOptions {
  int reps = 20;    // dispatches per command buffer
  int rounds = 3;   // timed submits (the best is reported)
  bool quick = false;  // fewer, smaller shapes (tests)
};

std::vector<BenchResult> bench_kernels(Context& ctx, const BenchOptions& opts = {});
void print_bench(FILE* out, const Context& ctx, const std::vector<BenchResult>& results);

}  // namespace evla::vk
