// The kinds of `evla bench` (step, sim, kernels...), each registered from its own file.
#pragma once
#include <CLI/CLI.hpp>
#include <functional>
#include <string>
#include <vector>

namespace evla::bench {

struct BenchKind {
  std::string name;
  std::function<CLI::App*(CLI::App&)> add_fn;
  std::function<int()> run;
  CLI::App* selected = nullptr;
};

inline std::vector<BenchKind>& bench_kinds() {
  static std::vector<BenchKind> list;
  return list;
}

struct BenchRegistrar {
  BenchRegistrar(std::string name, std::function<CLI::App*(CLI::App&)> add, std::function<int()> run) {
    bench_kinds().push_back(BenchKind{std::move(name), std::move(add), std::move(run)});
  }
};

}  // namespace evla::bench
