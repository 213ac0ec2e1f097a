// evla bench eval (bench/bench_schedules.h): interleaving the schedulers episode by episode
// changes none of their episodes, each scheduler's state is its own, and the ratios are the
// ones defined. Wall time itself is never checked.
#include <doctest/doctest.h>

#include "core/error.h"
#include "scheduler/factory.h"
#include "sim/runner.h"
#include "test_helpers.h"
#include "bench/bench_schedules.h"
#include "eval/policy_agent.h"

using namespace evla;

TEST_CASE("bench eval: percentile is the nearest rank") {
  CHECK(bench::percentile({}, 0.5) == 0);
  CHECK(bench::percentile({7}, 0.9) == 7);
  CHECK(bench::percentile({4, 1, 3, 2}, 0.5) == 2);
  CHECK(bench::percentile({5, 1, 4, 2, 3}, 0.5) == 3);
  CHECK(bench::percentile({10, 1, 9, 2, 8, 3, 7, 4, 6, 5}, 0.9) == 9);
  CHECK(bench::percentile({3, 1, 2}, 0.0) == 1);
  CHECK(bench::percentile({3, 1, 2}, 1.0) == 3);
}

namespace {

bench::ScheduleBenchOptions main_job_options() {
  bench::ScheduleBenchOptions o;
  o.model = test::source_dir() + "/models/tiny-gr00t-wrist";
  o.tasks = {sim::TaskId::PickPlace};
  o.episodes = 2;
  o.warmup_episodes = 1;
  o.seed = 5000000;
  o.call_every = 1;
  o.ensemble = "act:-0.5";
  o.ladder.head_reuse = "aligned";
  o.ladder.probe = "last-probe";
  o.latency = "flops";
  o.policy.threads = 1;
  return o;
}

}  // namespace

TEST_CASE("bench eval: interleaved episodes equal separate runs, ratios as defined") {
  bench::ScheduleBenchOptions o = main_job_options();
  o.schedulers = {"full", "stride-3", "full"};
  const auto rows = bench::bench_schedules(o);
  REQUIRE(rows.size() == 3);
  for (const auto& r : rows) {
    INFO(r.scheduler);
    CHECK(r.episodes == o.episodes);
    REQUIRE(r.per_episode.size() == static_cast<size_t>(o.episodes));
    CHECK(r.call_ms.size() == static_cast<size_t>(r.calls));  // warm-up calls are not kept
    CHECK(r.flops_speedup == doctest::Approx(r.full_flops / r.flops));
    CHECK(r.wall_speedup_mean == doctest::Approx(rows[0].mean_ms / r.mean_ms));
    CHECK(r.wall_speedup_median == doctest::Approx(rows[0].median_ms / r.median_ms));
    int64_t calls = 0;
    for (const auto& e : r.per_episode) calls += e.calls;
    CHECK(calls == r.calls);
  }
  CHECK(rows[0].wall_speedup_mean == 1.0);
  CHECK(rows[0].flops_speedup == doctest::Approx(1.0).epsilon(1e-3));
  CHECK(rows[1].flops_speedup > 1.5);
  // The two full-compute contenders, one before and one after stride-3, see the same episodes:
  // no state leaks from one scheduler's policy into another's.
  for (int e = 0; e < o.episodes; ++e) {
    CHECK(rows[0].per_episode[e].seed == rows[2].per_episode[e].seed);
    CHECK(rows[0].per_episode[e].success == rows[2].per_episode[e].success);
    CHECK(rows[0].per_episode[e].calls == rows[2].per_episode[e].calls);
    CHECK(rows[0].per_episode[e].flops == rows[2].per_episode[e].flops);
  }
  // stride-3 run alone (no warm-up, no neighbours) gives the same episodes.
  PolicyOptions popt;
  popt.threads = 1;
  auto policy = Policy::load(o.model, popt);
  auto scheduler = sched::make_scheduling_policy("stride-3");
  const sched::LadderOptions lopt = o.ladder.options(o.call_every);
  const ModelConfig& c = policy->model().config();
  sim::Env env(eval::env_config_for(c, o.tasks[0], o.variant));
  std::vector<int> ids;
  policy->tokenizer().encode(sim::task_instruction(o.tasks[0]), c.llm.max_text_tokens, ids);
  policy->model().set_text(ids);
  sim::RunnerOptions ro;
  ro.execute_actions = o.call_every;
  ro.ensemble = sim::parse_ensemble(o.ensemble);
  ro.latency = sim::parse_latency_mode(o.latency);
  ro.profile = sim::device_profile(o.profile, policy->model().full_step_flops());
  eval::PolicyAgent agent(*policy, scheduler.get(), lopt, env.step_limit() + 2);
  for (int e = 0; e < o.episodes; ++e) {
    const sim::EpisodeResult er = sim::run_episode(env, agent, o.seed + e, ro);
    double flops = 0;
    for (const auto& rec : agent.episode_records()) flops += rec.flops;
    INFO("episode " << e);
    CHECK(rows[1].per_episode[e].success == er.success);
    CHECK(rows[1].per_episode[e].calls == static_cast<int64_t>(agent.episode_records().size()));
    CHECK(rows[1].per_episode[e].flops == flops);
  }
}

TEST_CASE("bench eval: bad options are named") {
  bench::ScheduleBenchOptions o = main_job_options();
  o.schedulers = {"full", "stride-x"};
  CHECK_THROWS_WITH_AS(bench::bench_schedules(o), doctest::Contains("stride-x"), Error);
  o.schedulers = {};
  CHECK_THROWS_WITH_AS(bench::bench_schedules(o), doctest::Contains("scheduler"), Error);
  o.schedulers = {"full"};
  o.episodes = 0;
  CHECK_THROWS_WITH_AS(bench::bench_schedules(o), doctest::Contains("--episodes"), Error);
}
