#include "bench/bench_schedules.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <memory>

#include "core/error.h"
#include "scheduler/factory.h"
#include "sim/runner.h"
#include "eval/policy_agent.h"

namespace evla::bench {
using namespace evla::eval;



double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  const size_t k = std::min(v.size() - 1, static_cast<size_t>(std::ceil(q * v.size())) - (q > 0 ? 1 : 0));
  std::nth_element(v.begin(), v.begin() + k, v.end());
  return v[k];
}

namespace {

// One scheduler under test: its own policy, scheduling policy and agent (remade per task).
struct Contender {
  std::unique_ptr<Policy> policy;
  std::unique_ptr<sched::SchedulingPolicy> scheduler;  // null: full compute without the ladder
  std::unique_ptr<PolicyAgent> agent;
  ScheduleTiming timing;
};

}  // namespace

std::vector<ScheduleTiming> bench_schedules(const ScheduleBenchOptions& opt,
                                            const std::function<void(const std::string&)>& progress) {
  if (opt.schedulers.empty()) throw Error("bench eval: give at least one scheduler (the first is the baseline)");
  if (opt.tasks.empty()) throw Error("bench eval: no tasks");
  if (opt.episodes < 1) throw Error("bench eval: --episodes must be >= 1");
  if (opt.warmup_episodes < 0) throw Error("bench eval: --warmup-episodes must be >= 0");
  if (opt.call_every < 1) throw Error("bench eval: --call-every must be >= 1");
  const sched::LadderOptions lopt = opt.ladder.options(opt.call_every);
  sim::RunnerOptions ro;
  ro.execute_actions = opt.call_every;
  ro.ensemble = sim::parse_ensemble(opt.ensemble);
  ro.latency = sim::parse_latency_mode(opt.latency);

  std::vector<Contender> cs(opt.schedulers.size());
  for (size_t i = 0; i < cs.size(); ++i) {
    const std::string& spec = opt.schedulers[i];
    cs[i].timing.scheduler = spec;
    if (spec != "full") cs[i].scheduler = sched::make_scheduling_policy(spec);
    cs[i].policy = Policy::load(opt.model, opt.policy);
  }
  const ModelConfig& c = cs[0].policy->model().config();
  for (sim::TaskId task : opt.tasks) {
    sim::Env env(env_config_for(c, task, opt.variant));
    std::vector<int> ids;
    cs[0].policy->tokenizer().encode(sim::task_instruction(task), c.llm.max_text_tokens, ids);
    double full = 0;
    for (auto& x : cs) {
      x.policy->model().set_text(ids);
      full = x.policy->model().full_step_flops();
    }
    ro.profile = sim::device_profile(opt.profile, full);
    const int max_calls = env.step_limit() / opt.call_every + 2;
    for (auto& x : cs) {
      x.agent = std::make_unique<PolicyAgent>(*x.policy, x.scheduler.get(), lopt, max_calls);
      x.timing.call_ms.reserve(x.timing.call_ms.size() + static_cast<size_t>(opt.episodes + opt.warmup_episodes) * max_calls);
      x.agent->on_record = [&x](const sched::StepRecord&) {
        x.timing.call_ms.push_back(1e3 * x.agent->last_wall_s());
      };
    }
    for (int e = -opt.warmup_episodes; e < opt.episodes; ++e) {
      const bool timed = e >= 0;
      const uint64_t seed = static_cast<uint64_t>(opt.seed + std::max(e, 0));
      for (auto& x : cs) {
        const size_t before = x.timing.call_ms.size();
        const sim::EpisodeResult er = sim::run_episode(env, *x.agent, seed, ro);
        if (!timed) {
          x.timing.call_ms.resize(before);
          continue;
        }
        ScheduleTiming::Episode ep;
        ep.task = sim::task_name(task);
        ep.seed = seed;
        ep.success = er.success;
        for (const auto& rec : x.agent->episode_records()) ep.flops += rec.flops;
        ep.calls = static_cast<int64_t>(x.agent->episode_records().size());
        x.timing.episodes++;
        x.timing.successes += er.success;
        x.timing.calls += ep.calls;
        x.timing.flops += ep.flops;
        x.timing.full_flops += full * static_cast<double>(ep.calls);
        x.timing.per_episode.push_back(ep);
      }
      if (progress && timed) {
        char line[200];
        std::snprintf(line, sizeof(line), "%s episode %d/%d", sim::task_name(task).c_str(), e + 1, opt.episodes);
        progress(line);
      }
    }
    for (auto& x : cs) x.agent.reset();
  }
  std::vector<ScheduleTiming> out;
  for (auto& x : cs) {
    ScheduleTiming& t = x.timing;
    double sum = 0;
    for (double v : t.call_ms) sum += v;
    t.mean_ms = t.call_ms.empty() ? 0 : sum / static_cast<double>(t.call_ms.size());
    t.median_ms = percentile(t.call_ms, 0.5);
    t.p90_ms = percentile(t.call_ms, 0.9);
    t.flops_speedup = t.flops > 0 ? t.full_flops / t.flops : 0;
    out.push_back(std::move(t));
  }
  for (auto& t : out) {
    t.wall_speedup_mean = t.mean_ms > 0 ? out[0].mean_ms / t.mean_ms : 0;
    t.wall_speedup_median = t.median_ms > 0 ? out[0].median_ms / t.median_ms : 0;
  }
  return out;
}

}  // namespace evla::bench
