#include "eval/soak.h"

#include <fcntl.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>

#include "core/error.h"
#include "scheduler/factory.h"
#include "sim/runner.h"
#include "sim/tasks.h"
#include "eval/alloc_counter.h"
#include "eval/policy_agent.h"

namespace evla::eval {

namespace {

// Wraps the policy agent: counts heap allocations inside each call and checksums the chunks.
class SoakAgent : public sim::Agent {
 public:
  SoakAgent(PolicyAgent& inner, bool thread_only) : inner_(inner), thread_only_(thread_only) {}
  void reset(uint64_t seed) override {
    hash_ = 0xcbf29ce484222325ull;
    inner_.reset(seed);
  }
  sim::StepResult act(const sim::SimObservation& obs, float* chunk) override {
    const uint64_t before = count();
    sim::StepResult r = inner_.act(obs, chunk);
    allocs_ += static_cast<int64_t>(count() - before);
    const auto* b = reinterpret_cast<const uint8_t*>(chunk);
    for (size_t i = 0; i < size_t(horizon()) * sim::kActionDim * sizeof(float); ++i) {
      hash_ ^= b[i];
      hash_ *= 0x100000001b3ull;
    }
    ++calls_;
    return r;
  }
  int horizon() const override { return inner_.horizon(); }
  uint64_t hash() const { return hash_; }
  int64_t allocs() const { return allocs_; }
  int64_t calls() const { return calls_; }

 private:
  uint64_t count() const { return thread_only_ ? diag::thread_alloc_count() : diag::alloc_count(); }
  PolicyAgent& inner_;
  bool thread_only_;
  uint64_t hash_ = 0;
  int64_t allocs_ = 0, calls_ = 0;
};

}  // namespace

double resident_mib() {
  // open/read into a stack buffer, not fopen: the load test samples it while counting allocations.
  const int fd = ::open("/proc/self/statm", O_RDONLY | O_CLOEXEC);
  if (fd < 0) return 0;
  char buf[128];
  const ssize_t got = ::read(fd, buf, sizeof(buf) - 1);
  ::close(fd);
  if (got <= 0) return 0;
  buf[got] = 0;
  long pages = 0, resident = 0;
  if (std::sscanf(buf, "%ld %ld", &pages, &resident) != 2) return 0;
  return double(resident) * double(sysconf(_SC_PAGESIZE)) / (1024.0 * 1024.0);
}

std::string resolve_soak_scheduler(const std::string& spec, const std::string& model) {
  if (spec != "auto") return spec;
  const std::string learned = (std::filesystem::path(model) / "scheduler.safetensors").string();
  return std::filesystem::exists(learned) ? "learned:" + learned : "threshold";
}

SoakReport run_soak(const SoakOptions& opt) {
  if (opt.steps < 1) throw Error("--steps must be >= 1");
  if (opt.warmup < 0) throw Error("--warmup must be >= 0");
  SoakReport rep;
  rep.scheduler = resolve_soak_scheduler(opt.scheduler, opt.model);
  PolicyOptions popt = opt.backend;
  popt.threads = opt.threads;
  auto policy = Policy::load(opt.model, popt);
  rep.backend_name = policy->backend_name();
  const bool on_vulkan = rep.backend_name.rfind("vulkan", 0) == 0;
  if (on_vulkan) rep.alloc_scope = "stepping thread, outside driver calls";
  std::unique_ptr<sched::SchedulingPolicy> scheduler;
  if (rep.scheduler != "full") scheduler = sched::make_scheduling_policy(rep.scheduler);
  const sched::LadderOptions lopt = opt.ladder.options(opt.execute_actions);
  const ModelConfig& c = policy->model().config();
  const std::vector<sim::TaskId> tasks = sim::parse_task_list(opt.tasks);

  // One environment and agent per task, built before anything is measured.
  struct Lane {
    std::unique_ptr<sim::Env> env;
    std::unique_ptr<PolicyAgent> agent;
    std::unique_ptr<SoakAgent> soak;
    sim::RunnerOptions ro;
  };
  std::vector<Lane> lanes;
  for (sim::TaskId t : tasks) {
    Lane l;
    l.env = std::make_unique<sim::Env>(env_config_for(c, t, opt.variant));
    l.ro.execute_actions = opt.execute_actions;
    const int max_calls = l.env->step_limit() / std::max(1, opt.execute_actions) + 2;
    l.agent = std::make_unique<PolicyAgent>(*policy, scheduler.get(), lopt, max_calls);
    l.soak = std::make_unique<SoakAgent>(*l.agent, on_vulkan);
    lanes.push_back(std::move(l));
  }

  const auto t0 = std::chrono::steady_clock::now();
  int64_t allocs_at_warm = 0;
  bool warm = false;
  auto total_calls = [&] {
    int64_t n = 0;
    for (auto& l : lanes) n += l.soak->calls();
    return n;
  };
  auto total_allocs = [&] {
    int64_t n = 0;
    for (auto& l : lanes) n += l.soak->allocs();
    return n;
  };
  int64_t next_report = 1000;
  while (rep.steps < opt.steps) {
    Lane& l = lanes[size_t(rep.episodes) % lanes.size()];
    const uint64_t seed = opt.seed + uint64_t(rep.episodes);
    sim::EpisodeResult er = sim::run_episode(*l.env, *l.soak, seed, l.ro);
    if (rep.episodes == 0) {
      rep.first_episode_checksum = l.soak->hash();
      rep.first_episode_steps = er.calls;
    }
    rep.episodes++;
    rep.successes += er.success;
    rep.steps = total_calls();
    // Warm-up ends after the requested calls and at least one episode of every task.
    if (!warm && rep.steps >= opt.warmup && rep.episodes >= int64_t(lanes.size())) {
      warm = true;
      rep.warmup_steps = rep.steps;
      allocs_at_warm = total_allocs();
      rep.allocs_warmup = allocs_at_warm;
      rep.rss_warm_mib = rep.rss_max_mib = resident_mib();
    } else if (warm) {
      rep.rss_max_mib = std::max(rep.rss_max_mib, resident_mib());
    }
    if (opt.progress && (rep.steps >= next_report || rep.steps >= opt.steps)) {
      next_report = (rep.steps / 1000 + 1) * 1000;
      const double el = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      const double eta = el / double(rep.steps) * double(std::max<int64_t>(0, opt.steps - rep.steps));
      std::fprintf(stderr, "\rsoak: step %lld/%lld, episode %lld, RSS %.1f MiB (%+.2f after warm-up), allocs after warm-up %lld, %.0f s, ETA %.0f s   ",
                   (long long)rep.steps, (long long)opt.steps, (long long)rep.episodes, resident_mib(),
                   warm ? resident_mib() - rep.rss_warm_mib : 0.0,
                   (long long)(warm ? total_allocs() - allocs_at_warm : 0), el, eta);
    }
  }
  if (opt.progress) std::fprintf(stderr, "\n");
  rep.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  rep.mean_step_ms = 1e3 * rep.wall_s / double(std::max<int64_t>(1, rep.steps));
  if (!warm) {  // a soak shorter than its warm-up: judge from the end
    rep.warmup_steps = rep.steps;
    rep.rss_warm_mib = rep.rss_max_mib = resident_mib();
    allocs_at_warm = total_allocs();
    rep.allocs_warmup = allocs_at_warm;
  }
  rep.allocs_after_warmup = total_allocs() - allocs_at_warm;
  rep.alloc_counting = diag::alloc_counting_available();
  rep.rss_end_mib = resident_mib();
  rep.backbone_hist.assign(sched::kBackboneLevels, 0);
  rep.head_hist.assign(sched::kHeadLevels, 0);
  for (auto& l : lanes) {
    const AgentStats& s = l.agent->stats();
    for (int i = 0; i < sched::kBackboneLevels; ++i) rep.backbone_hist[i] += s.backbone_hist[i];
    for (int i = 0; i < sched::kHeadLevels; ++i) rep.head_hist[i] += s.head_hist[i];
    rep.forced_full += s.forced_full;
  }
  // The first episode again, with the same long-lived objects: no state may leak across episodes.
  Lane& first = lanes[0];
  sim::run_episode(*first.env, *first.soak, opt.seed, first.ro);
  rep.rerun_checksum = first.soak->hash();
  return rep;
}

}  // namespace evla::eval
