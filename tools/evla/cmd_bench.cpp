// evla bench: benchmarks that print ratios against a baseline run in the same process.
//   bench step: full-step latency of a model at several thread counts (baseline: 1 thread);
//   --levels adds every ladder level combination (bench/bench_ladder.h).
// Other benchmark kinds register below as they land (bench sim, bench kernels).
#include <cstdio>
#include <fstream>
#include <nlohmann/json.hpp>

#include "core/error.h"
#include "core/output_file.h"
#include "scheduler/factory.h"
#include "bench/bench_kernels.h"
#include "bench/bench_ladder.h"
#include "bench/bench_registry.h"
#include "tools/evla/checked_options.h"
#include "tools/evla/command.h"
#include "eval/model_source.h"
#include "eval/step_timing.h"

namespace evla::tool {
using namespace evla::eval;
using namespace evla::bench;

namespace {

struct BenchStepArgs {
  std::vector<std::string> models, configs;
  std::vector<int> threads{1, 2};
  int steps = 30, warmup = 5;
  std::string json;
  bool per_segment = false;
  bool levels = false;  // every ladder level combination (lB 0..4 x lH 0..2)
  int level_steps = 3;
  std::string probe = "probe-first";
} step_args;

int run_bench_step() {
  std::vector<ModelSource> sources;
  for (const auto& m : step_args.models) sources.push_back(ModelSource{m, "", 1});
  for (const auto& c : step_args.configs) sources.push_back(ModelSource{"", c, 1});
  const sched::ProbeMode probe = sched::parse_probe_mode(step_args.probe);
  check_output_path("--json", step_args.json);
  if (sources.empty())
    throw Error("bench step: give --model DIR and/or --config FILE (e.g. tools/python/configs/tiny-flow.json)");
  nlohmann::json out = nlohmann::json::array();
  for (const auto& src : sources) {
    bool reused = false;
    const std::string dir = resolve_cached(src, &reused);
    if (!src.config_path.empty())
      std::printf("bench step: random weights for %s in %s (%s)\n", src.config_path.c_str(), dir.c_str(),
                  reused ? "reused" : "written");
    double base_ms = 0;
    for (int th : step_args.threads) {
      PolicyOptions opt;
      opt.threads = th;
      auto p = Policy::load(dir, opt);
      OwnedObservation obs = synthetic_observation(*p, 0);
      StepTiming t = time_steps(*p, obs, step_args.steps, step_args.warmup);
      std::printf("bench step: %s, %d thread(s), %d tokens\n", p->model().config().name.c_str(), th,
                  p->model().tokens());
      print_step_timing(t, step_args.per_segment);
      std::printf("  load average %s\n", load_average().c_str());
      if (base_ms == 0) base_ms = t.median_ms;
      std::printf("  speedup vs %d thread(s): %.2fx (median)\n", step_args.threads.front(), base_ms / t.median_ms);
      nlohmann::json row = {{"model", p->model().config().name}, {"threads", th},
                            {"mean_ms", t.mean_ms}, {"median_ms", t.median_ms}, {"min_ms", t.min_ms},
                            {"hz", t.hz}, {"mflop", t.flops / 1e6},
                            {"arena_bytes", p->model().arena_bytes()},
                            {"packed_weight_bytes", p->model().packed_weight_bytes()},
                            {"released_weight_bytes", p->model().released_weight_bytes()},
                            {"tokens", p->model().tokens()}, {"full_mflop", p->model().full_step_flops() / 1e6}};
      nlohmann::json segs = nlohmann::json::object();
      for (const auto& s : t.segments) segs[s.name] = {{"ms", s.mean_ms}, {"mflop", s.flops / 1e6}};
      row["segments"] = segs;
      if (step_args.levels) {
        LadderBench lb = bench_ladder_levels(*p, obs, step_args.level_steps,
                                             probe);
        print_ladder_bench(lb);
        row["probe"] = lb.probe;
        row["cache_bytes"] = lb.cache_bytes;
        nlohmann::json lv = nlohmann::json::array();
        for (const auto& x : lb.levels) {
          nlohmann::json sg = nlohmann::json::object();
          for (const auto& s : x.segments) sg[s.name] = {{"ms", s.mean_ms}, {"mflop", s.flops / 1e6}};
          lv.push_back({{"lB", x.backbone}, {"lH", x.head}, {"mean_ms", x.mean_ms}, {"median_ms", x.median_ms},
                        {"min_ms", x.min_ms}, {"hz", x.hz}, {"mflop", x.flops / 1e6},
                        {"scheduler_mflop", x.scheduler_flops / 1e6}, {"hooks_ms", x.hooks_ms},
                        {"scheduler_ms", x.scheduler_ms},
                        {"vision_ms", x.vision_ms}, {"llm_ms", x.llm_ms}, {"prepare_ms", x.prepare_ms},
                        {"head_steps_ms", x.head_steps_ms}, {"steps", x.steps}, {"segments", sg}});
        }
        row["levels"] = lv;
      }
      row["rss_bytes"] = current_rss_bytes();
      row["peak_rss_bytes"] = peak_rss_bytes();
      row["load_average"] = load_average();
      std::printf("  RSS %.1f MiB, peak RSS %.1f MiB (process); weights packed at load %.1f MiB "
                  "(their %.1f MiB of file pages released)\n",
                  current_rss_bytes() / 1048576.0, peak_rss_bytes() / 1048576.0,
                  p->model().packed_weight_bytes() / 1048576.0,
                  p->model().released_weight_bytes() / 1048576.0);
      out.push_back(row);
    }
  }
  if (!step_args.json.empty()) {
    const std::string why = write_whole_file(step_args.json, out.dump(2) + "\n");
    if (!why.empty()) throw Error(step_args.json + ": " + why);
  }
  return 0;
}

BenchRegistrar step_reg{"step", [](CLI::App& bench) {
  auto* c = bench.add_subcommand("step", "full-step latency per thread count (baseline: the first)");
  c->add_option("--model", step_args.models, "model directory (repeatable)");
  c->add_option("--config", step_args.configs, "config.json run with random weights (repeatable)");
  c->add_option("--threads", step_args.threads, "thread counts, e.g. --threads 1 2")->delimiter(',');
  c->add_option("--steps", step_args.steps, "timed steps")->check(CLI::PositiveNumber);
  c->add_option("--warmup", step_args.warmup, "warm-up steps")->check(CLI::NonNegativeNumber);
  c->add_option("--json", step_args.json, "write the results as JSON");
  c->add_flag("--segments", step_args.per_segment, "print every segment");
  c->add_flag("--levels", step_args.levels,
              "also time every ladder level combination lB 0..4 x lH 0..2 (each after a full step)");
  c->add_option("--level-steps", step_args.level_steps, "timed steps per level combination")
      ->check(CLI::PositiveNumber);
  c->add_option("--probe", step_args.probe, "ladder probe mode for --levels: probe-first | last-probe");
  return c;
}, run_bench_step};

Registrar reg{"bench",
              [](CLI::App& app) {
                auto* b = app.add_subcommand("bench", "benchmarks (ratios against a baseline in the same run)");
                b->require_subcommand(1);
                for (auto& k : bench_kinds()) k.selected = k.add_fn(*b);
                return b;
              },
              [] {
                for (auto& k : bench_kinds())
                  if (k.selected && k.selected->parsed()) return k.run();
                return 0;
              }};

}  // namespace
}  // namespace evla::tool
