// `evla bench eval`: the closed-loop wall clock per policy call of several schedulers on the same
// episodes, interleaved episode by episode (episode e of every scheduler, then e + 1), so drift in
// the machine's load falls on all of them alike. The first scheduler is the baseline of the
// ratios. Every scheduler drives its own Policy (no cache or K/V state is shared between them).
#pragma once
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "runtime/policy.h"
#include "scheduler/ladder_spec.h"
#include "sim/tasks.h"

namespace evla::bench {

struct ScheduleBenchOptions {
  std::string model;
  std::vector<std::string> schedulers;  // evla eval --scheduler specs; the first is the baseline
  std::vector<sim::TaskId> tasks;
  std::string variant = "visual_matching";
  int episodes = 5;         // timed episodes per task and scheduler
  int warmup_episodes = 1;  // untimed, per task and scheduler, before the timed ones
  int64_t seed = 0;
  int call_every = 8;
  std::string ensemble = "none";
  sched::LadderSpec ladder;
  std::string latency = "none", profile = "robot-72ms";
  PolicyOptions policy;  // threads, backend (each scheduler's Policy is loaded with these)
};

struct ScheduleTiming {
  std::string scheduler;
  int episodes = 0, successes = 0;
  int64_t calls = 0;
  double flops = 0, full_flops = 0;  // executed, and full compute for the same calls (sums)
  std::vector<double> call_ms;       // wall time of every timed call, in call order
  double mean_ms = 0, median_ms = 0, p90_ms = 0;
  double flops_speedup = 0;          // full_flops / flops
  double wall_speedup_mean = 0, wall_speedup_median = 0;  // baseline's mean (median) / this one's
  // One entry per timed episode: task, seed, success, calls, executed FLOPs.
  struct Episode {
    std::string task;
    uint64_t seed = 0;
    bool success = false;
    int64_t calls = 0;
    double flops = 0;
  };
  std::vector<Episode> per_episode;
};

// Runs the benchmark; progress(line) is called after every interleaved round (may be empty).
// Throws evla::Error for an unknown scheduler, model or task.
std::vector<ScheduleTiming> bench_schedules(const ScheduleBenchOptions& opt,
                                            const std::function<void(const std::string&)>& progress = {});

// The q-quantile (0..1, nearest rank) of a list; 0 when it is empty. The list is copied.
double percentile(std::vector<double> v, double q);

}  // namespace evla::bench
