// evla bench eval: closed-loop wall clock per policy call of several schedulers on the same
// episodes, interleaved (bench/bench_schedules.h); ratios against the first scheduler.
#include <cstdio>
#include <nlohmann/json.hpp>

#include "core/error.h"
#include "core/output_file.h"
#include "tools/evla/backend_args.h"
#include "bench/bench_kernels.h"
#include "bench/bench_registry.h"
#include "bench/bench_schedules.h"
#include "tools/evla/checked_options.h"
#include "tools/evla/ladder_args.h"

namespace evla::tool {
using namespace evla::bench;

namespace {

struct {
  ScheduleBenchOptions opt;
  std::string tasks = "all", json;
  int threads = 1;
  BackendArgs backend;
} args;

int run() {
  check_output_path("--json", args.json);
  ScheduleBenchOptions opt = args.opt;
  opt.tasks = sim::parse_task_list(args.tasks);
  opt.policy.threads = args.threads;
  args.backend.apply(opt.policy);
  const std::string load_before = load_average();
  std::printf("bench eval: %s, %zu scheduler(s), %d timed + %d warm-up episode(s) per task from seed %lld, "
              "variant %s, every %d tick(s), ensemble %s, head reuse %s, %s, latency %s, %d thread(s)\n",
              opt.model.c_str(), opt.schedulers.size(), opt.episodes, opt.warmup_episodes,
              static_cast<long long>(opt.seed), opt.variant.c_str(), opt.call_every, opt.ensemble.c_str(),
              opt.ladder.head_reuse.c_str(), opt.ladder.probe.c_str(), opt.latency.c_str(), args.threads);
  const auto rows = bench_schedules(opt, [](const std::string& s) { std::fprintf(stderr, "\r  %-40s", s.c_str()); });
  std::fprintf(stderr, "\n");
  std::printf("%-40s %8s %7s %10s %8s %9s %9s %9s %9s %9s\n", "scheduler", "success", "calls", "MFLOP/call",
              "FLOPs", "mean ms", "median ms", "p90 ms", "wall mean", "wall med");
  nlohmann::json out = {{"model", opt.model}, {"variant", opt.variant}, {"episodes_per_task", opt.episodes},
                        {"warmup_episodes", opt.warmup_episodes}, {"seed", opt.seed}, {"tasks", args.tasks},
                        {"call_every", opt.call_every}, {"ensemble", opt.ensemble}, {"head_reuse", opt.ladder.head_reuse},
                        {"probe", opt.ladder.probe}, {"level1", opt.ladder.level1}, {"max_reuse", opt.ladder.max_reuse}, {"latency", opt.latency},
                        {"profile", opt.profile}, {"threads", args.threads}, {"backend", args.backend.backend},
                        {"load_average_before", load_before}};
  nlohmann::json rs = nlohmann::json::array();
  for (const auto& r : rows) {
    const double calls = std::max<int64_t>(1, r.calls);
    std::printf("%-40s %7.1f%% %7lld %10.2f %7.2fx %9.3f %9.3f %9.3f %8.2fx %8.2fx\n", r.scheduler.c_str(),
                100.0 * r.successes / std::max(1, r.episodes), static_cast<long long>(r.calls), r.flops / calls / 1e6,
                r.flops_speedup, r.mean_ms, r.median_ms, r.p90_ms, r.wall_speedup_mean, r.wall_speedup_median);
    nlohmann::json eps = nlohmann::json::array();
    for (const auto& e : r.per_episode)
      eps.push_back({{"task", e.task}, {"seed", e.seed}, {"success", e.success}, {"calls", e.calls}, {"flops", e.flops}});
    rs.push_back({{"scheduler", r.scheduler}, {"episodes", r.episodes}, {"successes", r.successes},
                  {"calls", r.calls}, {"flops_per_call", r.flops / calls}, {"flops_speedup", r.flops_speedup},
                  {"mean_ms", r.mean_ms}, {"median_ms", r.median_ms}, {"p90_ms", r.p90_ms},
                  {"wall_speedup_mean", r.wall_speedup_mean}, {"wall_speedup_median", r.wall_speedup_median},
                  {"per_episode", eps}});
  }
  const std::string load_after = load_average();
  std::printf("(wall: the first scheduler's mean / median ms per call over this one's; load average %s before, %s after)\n",
              load_before.c_str(), load_after.c_str());
  out["load_average_after"] = load_after;
  out["schedulers"] = rs;
  if (!args.json.empty()) {
    const std::string why = write_whole_file(args.json, out.dump(2) + "\n");
    if (!why.empty()) throw Error(args.json + ": " + why);
  }
  return 0;
}

BenchRegistrar reg{"eval", [](CLI::App& bench) {
  auto* c = bench.add_subcommand(
      "eval", "closed-loop wall clock per policy call of several schedulers on the same episodes, interleaved; ratios vs the first");
  ScheduleBenchOptions& o = args.opt;
  c->add_option("--model", o.model, "model directory")->required();
  c->add_option("--scheduler", o.schedulers,
                "an evla eval --scheduler spec; repeat it for each scheduler (specs may hold commas); the first is the baseline")
      ->required();
  c->add_option("--tasks", args.tasks, "all, or a comma-separated list of tasks");
  c->add_option("--episodes", o.episodes, "timed episodes per task and scheduler");
  c->add_option("--warmup-episodes", o.warmup_episodes, "untimed episodes per task and scheduler before them");
  c->add_option("--seed", o.seed, "first episode seed");
  c->add_option("--variant", o.variant, "visual_matching | variant_aggregation | perturbed");
  c->add_option("--call-every,--execute-actions", o.call_every, "cadence: the policy is called every N control ticks");
  c->add_option("--ensemble", o.ensemble, "none | act[:m] | adaptive[:alpha] (as evla eval)");
  add_ladder_options(c, o.ladder);
  c->add_option("--latency", o.latency, "none | measured | flops (the simulated latency in the loop)");
  c->add_option("--profile", o.profile, "device profile for --latency flops");
  c->add_option("--threads", args.threads, "threads per policy (default 1)");
  args.backend.add_options(c);
  c->add_option("--json", args.json, "write the results as JSON");
  return c;
}, run};

}  // namespace
}  // namespace evla::tool
