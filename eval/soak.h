// The soak run behind `evla soak`: the policy (with its scheduler) drives the simulated arm for
// many steps, episode after episode over the tasks, while resident memory and heap allocations per
// step are watched, and the actions of the first episode are checksummed so that a rerun (in this
// process after the soak, and in a fresh process) can be compared.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "runtime/policy.h"
#include "scheduler/ladder_spec.h"

namespace evla::eval {

struct SoakOptions {
  std::string model, scheduler = "auto";  // auto: learned:MODEL/scheduler.safetensors if present, else threshold
  PolicyOptions backend;  // backend, device and Vulkan fields (threads: below)
  std::string tasks = "all", variant = "visual_matching";
  int64_t steps = 20000;   // policy calls; whole episodes run until at least this many
  int64_t warmup = 500;    // calls before memory and allocations are judged (at least one episode per task)
  int threads = 1, execute_actions = 8;
  sched::LadderSpec ladder;  // --probe, --level1, --head-reuse, --max-reuse
  uint64_t seed = 0;
  bool progress = true;
};

struct SoakReport {
  std::string scheduler;            // the resolved spec
  int64_t steps = 0, episodes = 0, successes = 0;
  int64_t warmup_steps = 0;         // calls in the warm-up
  double rss_warm_mib = 0;          // resident memory when the warm-up ended
  double rss_max_mib = 0;           // highest resident memory seen after it
  double rss_end_mib = 0;
  bool alloc_counting = false;      // false under sanitizers (their allocator replaces malloc)
  int64_t allocs_after_warmup = 0;  // heap allocations inside the agent's calls after the warm-up
  int64_t allocs_warmup = 0;
  // Whose allocations: the whole process (CPU backend), or the stepping thread outside driver
  // calls (Vulkan: a software driver allocates inside vkQueueSubmit; eval/alloc_counter.h).
  std::string alloc_scope = "process";
  std::string backend_name;  // Policy::backend_name()
  int64_t forced_full = 0;          // steps forced to full compute (non-finite signals)
  std::vector<int64_t> backbone_hist, head_hist;
  uint64_t first_episode_checksum = 0;  // FNV-1a over every chunk of the first episode
  uint64_t rerun_checksum = 0;          // the first episode rerun by the same objects after the soak
  int64_t first_episode_steps = 0;
  double wall_s = 0, mean_step_ms = 0;
  double rss_growth_mib() const { return rss_max_mib - rss_warm_mib; }
};

// Resolves "auto" as documented above.
std::string resolve_soak_scheduler(const std::string& spec, const std::string& model);
SoakReport run_soak(const SoakOptions& opt);
// Resident set size of this process (MiB), from /proc/self/statm; allocates nothing.
double resident_mib();

}  // namespace evla::eval
