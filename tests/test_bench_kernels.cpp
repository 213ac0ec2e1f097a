// evla bench kernels (bench/bench_kernels.h): a quick run produces every selected kernel with
// its same-run baseline, the measured peaks and a well-formed JSON report. Wall time is never checked.
#include <doctest/doctest.h>

#include <set>

#include "test_helpers.h"
#include "kernels/cpu/panel_gemm.h"
#include "bench/bench_kernels.h"

using namespace evla;

namespace {
bench::KernelBenchOptions quick_options(const std::string& filter) {
  bench::KernelBenchOptions o;
  o.configs = {test::source_dir() + "/tools/python/configs/tiny-flow.json"};
  o.quick = true;
  o.min_time = 0.002;
  o.filter = filter;
  o.progress = false;
  return o;
}
}  // namespace

TEST_CASE("bench kernels: selected kernels, their baselines, peaks and ratios") {
  auto rep = bench::run_kernel_bench(quick_options("^linear/bias/17x|^attention/self/"));
  CHECK(rep.fma_gflops > 0);
  CHECK(rep.triad_gbps > 0);
  std::set<std::string> kernels;
  int linear = 0, sgemm = 0, fused = 0, naive = 0;
  for (const auto& r : rep.rows) {
    INFO(r.kernel << "/" << r.variant << "/" << r.shape);
    CHECK(r.seconds > 0);
    CHECK(r.flops > 0);
    CHECK(r.gflops > 0);
    CHECK(r.peak_fraction > 0);
    if (r.kernel == "linear") {
      ++linear;
      CHECK(r.baseline.rfind("sgemm/openblas/", 0) == 0);
      CHECK(r.speed_vs_baseline > 0);
      CHECK(r.source == "tiny-flow");
    }
    if (r.kernel == "sgemm") { ++sgemm; CHECK(r.is_baseline); }
    if (r.kernel == "attention" && !r.is_baseline) {
      ++fused;
      CHECK(r.baseline.rfind("attention/naive-self/", 0) == 0);
      CHECK(r.speed_vs_baseline > 0);
    }
    if (r.kernel == "attention" && r.is_baseline) ++naive;
  }
  CHECK(linear >= 2);  // 17 x (128, 512) x ... head shapes
  CHECK(sgemm == linear);
  CHECK(fused == 2);   // 64 and 128 tokens in quick mode
  CHECK(naive == 2);
  auto j = bench::kernel_bench_json(rep);
  CHECK(j["results"].size() == rep.rows.size());
  CHECK(j["peak_fma_gflops"].get<double>() > 0);
  CHECK(j["results"][0].contains("speed_vs_baseline"));
}

TEST_CASE("bench kernels: a bad filter is an error naming it") {
  test::check_error_mentions([] { bench::run_kernel_bench(quick_options("([")); }, {"--filter", "(["});
}

TEST_CASE("bench kernels: GR00T's DiT weights streaming from DRAM (panels, in place, sgemm baseline)") {
  auto o = quick_options("_dram/.*/17x1536x1536$");
  o.quick = false;  // the DRAM cases are left out of quick runs (>= 256 MiB each)
  o.configs = {test::source_dir() + "/models/shapes/gr00t-n1.5.json"};
  auto rep = bench::run_kernel_bench(o);
  int panels = 0, in_place = 0, sgemm = 0;
  for (const auto& r : rep.rows) {
    INFO(r.kernel << "/" << r.variant << "/" << r.shape);
    CHECK(r.shape == "17x1536x1536");
    CHECK(r.seconds > 0);
    CHECK(r.flops == doctest::Approx(2.0 * 17 * 1536 * 1536));
    CHECK(r.bytes >= 4.0 * 1536 * 1536);
    if (r.kernel == "linear_dram") {
      CHECK(r.baseline == "sgemm_dram/openblas/17x1536x1536");
      CHECK(r.speed_vs_baseline > 0);
      panels += r.variant == "panels";
      in_place += r.variant == "in_place";
    }
    if (r.kernel == "sgemm_dram") {
      CHECK(r.is_baseline);
      ++sgemm;
    }
  }
  CHECK(panels == (cpu::panel_gemm_available() ? 1 : 0));
  CHECK(in_place == 1);
  CHECK(sgemm == 1);
}
