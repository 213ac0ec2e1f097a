// evla eval: closed-loop evaluation of a model (optionally with a scheduler) on the simulator's
// tasks: success with a 95% Wilson interval, FLOPs per step and speedup, latency and Hz, level
// histograms and the action deviation from full compute; --json / --markdown write the table.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>

#include "core/error.h"
#include "core/output_file.h"
#include "scheduler/factory.h"
#include "sim/batch.h"
#include "sim/record.h"
#include "sim/runner.h"
#include "sim/tasks.h"
#include "tools/evla/backend_args.h"
#include "tools/evla/checked_options.h"
#include "tools/evla/command.h"
#include "tools/evla/ladder_args.h"
#include "eval/eval_trace.h"
#include "eval/trace.h"
#include "eval/labeling_agent.h"
#include "eval/policy_agent.h"
#include "eval/ranks.h"
#include "eval/remote_agent.h"
#include "eval/schedule_plot.h"
#include "serve/latency.h"

namespace evla::tool {
using namespace evla::eval;

namespace {

struct EvalArgs {
  std::string model, tasks = "all", variant = "visual_matching", scheduler = "full";
  std::string latency = "none", profile = "robot-72ms";
  sched::LadderSpec ladder;
  std::string json, markdown, trace, calls, plot, record_expert, ensemble = "none";
  std::string remote, api_key;
  double remote_timeout = 30;
  BackendArgs backend;
  int episodes = 10, threads = 0, execute_actions = 8, plot_episodes = 1;
  int64_t seed = 0;
  float noise_scale = -1.f;  // < 0: the model's head.noise_scale
  bool deviation = false, wrist = false, replan_on_grip = false, label_every_tick = false;
} args;

struct TaskResult {
  std::string task;
  int episodes = 0, successes = 0;
  double lo = 0, hi = 0;
  AgentStats stats;
  double full_flops = 0;  // analytic full-step FLOPs for this task's instruction
  double sim_seconds = 0;  // simulated time of all episodes
  // Over the successful episodes only (failures run to the step cap and weigh a pooled figure).
  int64_t success_calls = 0;
  double success_flops = 0, success_full_flops = 0;
  // One entry per episode (seed, success, calls, executed FLOPs): paired comparisons of methods
  // on the same seeds. Empty for the "average" row.
  nlohmann::json per_episode = nlohmann::json::array();
};

nlohmann::json to_json(const TaskResult& r) {
  const double calls = std::max<int64_t>(1, r.stats.calls);
  return {{"task", r.task},
          {"episodes", r.episodes},
          {"successes", r.successes},
          {"success_rate", r.episodes ? double(r.successes) / r.episodes : 0.0},
          {"wilson_low", r.lo},
          {"wilson_high", r.hi},
          {"calls", r.stats.calls},
          {"flops_per_step", r.stats.flops / calls},
          {"full_flops_per_step", r.full_flops},
          {"flops_speedup", r.stats.flops > 0 ? r.full_flops * calls / r.stats.flops : 0.0},
          {"latency_ms", 1e3 * r.stats.wall_s / calls},
          {"hz", r.stats.wall_s > 0 ? calls / r.stats.wall_s : 0.0},
          {"backbone_levels", r.stats.backbone_hist},
          {"head_levels", r.stats.head_hist},
          {"forced_full", r.stats.forced_full},
          {"action_deviation", r.stats.deviation_calls ? r.stats.deviation_sum / r.stats.deviation_calls : -1.0},
          {"sim_seconds", r.sim_seconds},
          {"flops_per_sim_second", r.sim_seconds > 0 ? r.stats.flops / r.sim_seconds : 0.0},
          {"success_calls", r.success_calls},
          {"success_flops_speedup", r.success_flops > 0 ? r.success_full_flops / r.success_flops : 0.0},
          {"per_episode", r.per_episode}};
}

// AgentStats through JSON (doubles round-trip exactly): one episode's figures gathered from a rank.
nlohmann::json stats_json(const AgentStats& s) {
  return {{"backbone_hist", s.backbone_hist}, {"head_hist", s.head_hist}, {"calls", s.calls},
          {"forced_full", s.forced_full}, {"flops", s.flops}, {"wall_s", s.wall_s},
          {"scheduler_flops", s.scheduler_flops}, {"deviation_sum", s.deviation_sum},
          {"deviation_calls", s.deviation_calls}};
}
AgentStats stats_from_json(const nlohmann::json& j) {
  AgentStats s;
  s.backbone_hist = j.at("backbone_hist").get<decltype(s.backbone_hist)>();
  s.head_hist = j.at("head_hist").get<decltype(s.head_hist)>();
  s.calls = j.at("calls");
  s.forced_full = j.at("forced_full");
  s.flops = j.at("flops");
  s.wall_s = j.at("wall_s");
  s.scheduler_flops = j.at("scheduler_flops");
  s.deviation_sum = j.at("deviation_sum");
  s.deviation_calls = j.at("deviation_calls");
  return s;
}

// One episode's outcome: what the task's row sums. Folded in episode order, on one rank or on rank
// 0 after a gather, so that every rank count gives the same sums.
struct EpisodeOutcome {
  int index = 0;
  bool success = false, plotted = false;
  double sim_seconds = 0;
  AgentStats stats;
  nlohmann::json per_episode;
  double success_flops = 0, success_full_flops = 0;
  int64_t success_calls = 0;
  std::vector<std::string> call_lines;  // --calls lines of this episode, dumped
};

nlohmann::json outcome_json(const EpisodeOutcome& o) {
  return {{"index", o.index}, {"success", o.success}, {"plotted", o.plotted}, {"sim_seconds", o.sim_seconds},
          {"stats", stats_json(o.stats)}, {"per_episode", o.per_episode}, {"success_flops", o.success_flops},
          {"success_full_flops", o.success_full_flops}, {"success_calls", o.success_calls},
          {"call_lines", o.call_lines}};
}
EpisodeOutcome outcome_from_json(const nlohmann::json& j) {
  EpisodeOutcome o;
  o.index = j.at("index");
  o.success = j.at("success");
  o.plotted = j.at("plotted");
  o.sim_seconds = j.at("sim_seconds");
  o.stats = stats_from_json(j.at("stats"));
  o.per_episode = j.at("per_episode");
  o.success_flops = j.at("success_flops");
  o.success_full_flops = j.at("success_full_flops");
  o.success_calls = j.at("success_calls");
  o.call_lines = j.at("call_lines").get<std::vector<std::string>>();
  return o;
}

// Every rank's outcomes of one task on rank 0, in episode order (this rank's alone without MPI).
std::vector<EpisodeOutcome> gather_outcomes(const Ranks& ranks, std::vector<EpisodeOutcome> mine) {
  if (!ranks.distributed()) return mine;
  nlohmann::json j = nlohmann::json::array();
  for (const auto& o : mine) j.push_back(outcome_json(o));
  std::vector<EpisodeOutcome> all;
  for (const std::string& part : ranks.gather(j.dump()))
    for (const auto& o : nlohmann::json::parse(part)) all.push_back(outcome_from_json(o));
  std::sort(all.begin(), all.end(), [](const EpisodeOutcome& a, const EpisodeOutcome& b) { return a.index < b.index; });
  return all;
}

// --plot: the schedule timeline and the rollout's front-camera contact sheet of one episode.
void write_episode_plots(const std::string& task, const sim::EpisodeResult& er, const EvalAgent& agent,
                         double full_flops, int image_size, int& written) {
  namespace fs = std::filesystem;
  const auto& recs = agent.episode_records();
  double flops = 0;
  for (const auto& rec : recs) flops += rec.flops;
  char title[300];
  std::snprintf(title, sizeof(title), "%s ep %llu | %s | %s | %zu calls | flops speedup %.2fx", task.c_str(),
                static_cast<unsigned long long>(er.seed), args.scheduler.c_str(), er.success ? "success" : "failure",
                recs.size(), flops > 0 ? full_flops * recs.size() / flops : 0.0);
  const std::string stem = (fs::path(args.plot) / (task + "_ep" + std::to_string(er.seed))).string();
  render_schedule(recs, title).write_png(stem + "_schedule.png");
  std::vector<const uint8_t*> frames;
  for (const auto& s : er.steps)
    if (!s.image.empty()) frames.push_back(s.image.data());
  sim::write_contact_sheet(stem + "_rollout.png", frames, image_size, image_size, 8);  // as `evla sim`
  written++;
}

// The server must serve the local --model (its FLOPs and image size are read here).
void check_remote_model(const nlohmann::json& meta, const ModelConfig& c, const std::string& url) {
  auto mismatch = [&](const std::string& what, const std::string& server, const std::string& local) {
    throw Error(url + ": the server's " + what + " is " + server + ", --model's is " + local +
                " (--remote needs the model the server serves)");
  };
  const std::string name = meta.value("model", std::string("?"));
  if (name != c.name) mismatch("model", "'" + name + "'", "'" + c.name + "'");
  for (const auto& [key, local] : {std::pair{"horizon", c.head.horizon}, std::pair{"action_dim", c.head.action_dim},
                                   std::pair{"state_dim", c.head.state_dim}}) {
    const int v = meta.value(key, -1);
    if (v != local) mismatch(key, std::to_string(v), std::to_string(local));
  }
  const nlohmann::json img = meta.value("image", nlohmann::json::object());
  if (img.value("height", -1) != c.image.height || img.value("width", -1) != c.image.width ||
      img.value("cameras", -1) != c.image.cameras)
    mismatch("image", img.dump(), nlohmann::json{{"height", c.image.height}, {"width", c.image.width}, {"cameras", c.image.cameras}}.dump());
}

// p50 / p99 / max of the per-call times, and of what the wire adds to the server's infer_ms.
nlohmann::json wire_summary(WireTimes t) {
  std::vector<double> added(t.round_trip.size());
  for (size_t i = 0; i < added.size(); ++i) added[i] = t.round_trip[i] - t.server[i];
  auto summary = [](std::vector<double>& v) {
    return nlohmann::json{{"p50", serve::percentile(v, 50)}, {"p99", serve::percentile(v, 99)},
                          {"max", serve::percentile(v, 100)}};
  };
  return {{"round_trip", summary(t.round_trip)}, {"server", summary(t.server)}, {"policy", summary(t.policy)},
          {"added", summary(added)}};
}

// Where this rank is, for the message that ends an MPI job when one rank fails.
std::string rank_position;

int run_eval_here(const Ranks& ranks) {
  if (args.episodes < 1) throw Error("--episodes must be >= 1");
  if (ranks.distributed()) {
    for (const auto& [given, why] : {std::pair{!args.trace.empty(), "--trace"}, std::pair{!args.remote.empty(), "--remote"}})
      if (given)
        throw Error(std::string(why) + " under mpirun: one process only (run it without mpirun; docs/SCALING.md)");
  }
  const bool root = ranks.root();
  if (args.plot_episodes < 0) throw Error("--plot-episodes must be >= 0");
  // Output files are checked before the evaluation runs (they are written at its end).
  if (root) {
    check_output_path("--json", args.json);
    check_output_path("--markdown", args.markdown);
  }
  if (!args.plot.empty()) sim::ensure_writable_dir(args.plot);
  if (args.label_every_tick && args.record_expert.empty())
    throw Error("--label-every-tick labels recordings: it needs --record-expert DIR");
  if (!args.record_expert.empty()) {
    // The recordings are training data: keep them off the evaluation seeds (dataset.py refuses
    // seeds below 100000 for the same reason).
    if (args.seed < 1000000)
      throw Error("--record-expert writes training data: use training seeds (--seed >= 1000000), not " +
                  std::to_string(args.seed));
    sim::ensure_writable_dir(args.record_expert);
  }
  std::unique_ptr<CallTraceFile> calls;
  if (!args.calls.empty() && root) calls = std::make_unique<CallTraceFile>(args.calls);
  int64_t call_lines = 0;
  std::unique_ptr<TraceWriter> trace;
  if (!args.trace.empty()) {
    trace = std::make_unique<TraceWriter>(args.trace, "evla eval");
    trace->thread_name(TraceWriter::kEpisodeTid, "episodes");
  }
  // Kernels of this thread record into the trace's profile; each call takes those inside it.
  ScopedKernelProfile kernel_profile(trace ? &trace->kernels() : KernelProfile::installed());
  int trace_calls = 0;
  int plots = 0;
  const std::vector<sim::TaskId> tasks = sim::parse_task_list(args.tasks);
  PolicyOptions popt;
  popt.threads = args.threads;
  popt.noise_scale = args.noise_scale;
  args.backend.apply(popt);
  popt.vulkan_timestamps = trace != nullptr;  // the device's dispatches as kernel events
  auto policy = Policy::load(args.model, popt);
  // --remote: the policy (and its scheduler) run in `evla serve`; the local model gives the
  // simulator's image size and the full-step FLOPs, and must be the one the server serves.
  std::unique_ptr<serve::RemotePolicy> remote;
  if (!args.remote.empty()) {
    for (const auto& [given, why] : {std::pair{args.scheduler != "full", "--scheduler"},
                                     std::pair{args.deviation, "--deviation"}, std::pair{!args.trace.empty(), "--trace"},
                                     std::pair{args.noise_scale >= 0, "--noise-scale"}})
      if (given)
        throw Error(std::string(why) + " with --remote: the policy runs in the server (give it to evla serve)");
    if (!(args.ladder.probe == sched::LadderSpec{}.probe && args.ladder.level1 == sched::LadderSpec{}.level1 &&
          args.ladder.head_reuse == sched::LadderSpec{}.head_reuse && args.ladder.max_reuse == 0))
      throw Error("--probe, --level1, --head-reuse, --max-reuse with --remote: the scheduler runs in the server "
                  "(give them to evla serve)");
    if (args.api_key.empty())
      if (const char* k = std::getenv("EVLA_SERVE_API_KEY")) args.api_key = k;
    remote = serve::connect_remote(args.remote, serve::RemoteOptions{args.api_key, args.remote_timeout});
    check_remote_model(remote->metadata(), policy->model().config(), args.remote);
    // The report names what the server runs.
    const nlohmann::json& meta = remote->metadata();
    args.scheduler = meta.value("scheduler", std::string("?"));
    const nlohmann::json lad = meta.value("ladder", nlohmann::json::object());
    args.ladder.probe = lad.value("probe", args.ladder.probe);
    args.ladder.level1 = lad.value("level1", args.ladder.level1);
    args.ladder.head_reuse = lad.value("head_reuse", args.ladder.head_reuse);
    args.ladder.max_reuse = lad.value("max_reuse", 0);
    if (args.ladder.head_reuse == "aligned" && lad.value("head_shift", 0) != args.execute_actions)
      throw Error(args.remote + ": the server's aligned head reuse shifts by " + std::to_string(lad.value("head_shift", 0)) +
                  " actions per call, this evaluation executes " + std::to_string(args.execute_actions) +
                  " (give evla serve --execute-actions " + std::to_string(args.execute_actions) + ")");
  }
  std::unique_ptr<Policy> shadow;
  if (args.deviation && args.scheduler != "full") shadow = Policy::load(args.model, popt);
  std::unique_ptr<sched::SchedulingPolicy> scheduler;
  if (args.scheduler != "full" && !remote) scheduler = sched::make_scheduling_policy(args.scheduler);
  const sched::LadderOptions lopt = args.ladder.options(args.execute_actions);
  const sim::EnsembleOptions ensemble = sim::parse_ensemble(args.ensemble);
  if (ensemble.enabled() && args.replan_on_grip) throw Error("--ensemble and --replan-on-grip exclude each other");
  if (args.execute_actions < 1) throw Error("--execute-actions must be >= 1");

  const ModelConfig& c = policy->model().config();
  if (root)
    std::printf("evla eval: model %s, scheduler %s (%s, level 1 %s, head reuse %s), %d episodes/task from seed %lld, variant %s, latency %s, noise scale %g, %d actions per call, ensemble %s%s\n",
              c.name.c_str(), args.scheduler.c_str(), args.ladder.probe.c_str(), args.ladder.level1.c_str(), args.ladder.head_reuse.c_str(), args.episodes,
              static_cast<long long>(args.seed), args.variant.c_str(), args.latency.c_str(), policy->noise_scale(),
              args.execute_actions, sim::ensemble_name(ensemble).c_str(), args.replan_on_grip ? " (replan on gripper change)" : "");
  if (ranks.distributed() && root)
    std::printf("evla eval: %d ranks, episodes split by index (rank r runs episodes e with e %% %d == r)\n", ranks.size(),
                ranks.size());
  std::vector<TaskResult> results;
  WireTimes wire;
  double gather_s = 0;  // rank 0 in the gathers, waiting for the slowest rank included
  for (sim::TaskId task : tasks) {
    const sim::EnvConfig ec = env_config_for(c, task, args.variant, args.wrist);
    sim::Env env(ec);
    sim::RunnerOptions ro;
    ro.execute_actions = args.execute_actions;
    ro.replan_on_grip = args.replan_on_grip;
    ro.ensemble = ensemble;
    ro.label_every_tick = args.label_every_tick;
    ro.latency = sim::parse_latency_mode(args.latency);
    // Full-step FLOPs for this task's instruction length, for the flops latency model and the speedup.
    std::vector<int> ids;
    policy->tokenizer().encode(sim::task_instruction(task), c.llm.max_text_tokens, ids);
    policy->model().set_text(ids);
    const double full = policy->model().full_step_flops();
    ro.profile = sim::device_profile(args.profile, full);
    // Replanning at gripper changes can add calls of fewer actions.
    const int max_calls = env.step_limit() / std::max(1, args.replan_on_grip ? 1 : args.execute_actions) + 2;
    std::unique_ptr<EvalAgent> agent_ptr;
    if (remote)
      agent_ptr = std::make_unique<RemoteAgent>(*remote, c.head.horizon, c.head.action_dim, c.image.cameras, max_calls);
    else
      agent_ptr = std::make_unique<PolicyAgent>(*policy, scheduler.get(), lopt, max_calls, shadow.get());
    EvalAgent& agent = *agent_ptr;
    TaskResult r;
    r.task = sim::task_name(task);
    r.full_flops = full;
    uint64_t episode_seed = 0;
    std::vector<std::string> episode_lines;  // --calls lines of the running episode
    if (!args.calls.empty() || trace)
      agent.on_record = [&](const sched::StepRecord& rec) {
        const nlohmann::ordered_json line = call_trace_json(
            r.task, episode_seed, static_cast<int>(agent.episode_records().size()) - 1, rec, agent.last_wall_s(),
            agent.last_deviation());
        if (!args.calls.empty()) episode_lines.push_back(line.dump());
        if (trace)
          add_policy_call(*trace, trace_calls++, static_cast<PolicyAgent&>(agent), policy->model(), line,
                          scheduler != nullptr);
      };
    std::unique_ptr<LabelingAgent> labeler;
    sim::RecordInfo rinfo;
    if (!args.record_expert.empty()) {
      labeler = std::make_unique<LabelingAgent>(agent, env);
      rinfo.instruction = sim::task_instruction(task);
      rinfo.image_size = ec.image_size;
      rinfo.horizon = agent.horizon();
      rinfo.execute_actions = args.execute_actions;
      rinfo.latency = args.latency;
      rinfo.profile = args.profile;
      rinfo.labels = "expert";
      rinfo.label_every_tick = args.label_every_tick;
    }
    std::vector<EpisodeOutcome> mine;
    int successes_here = 0;
    // Fault injection for the tests of a failing rank (docs/SCALING.md): the episode of this seed throws.
    const char* fault = std::getenv("EVLA_EVAL_FAULT_EPISODE");
    const long long fault_seed = fault && *fault ? std::atoll(fault) : -1;
    for (int e = ranks.rank(); e < args.episodes; e += ranks.size()) {
      episode_seed = static_cast<uint64_t>(args.seed + e);
      rank_position = "task " + r.task + ", episode seed " + std::to_string(episode_seed) + ": ";
      const bool plot = !args.plot.empty() && e < args.plot_episodes;
      ro.record_steps = ro.record_images = plot || labeler;  // frames: plotted or recorded episodes
      agent.stats() = AgentStats{};  // this episode's figures alone
      episode_lines.clear();
      if (fault_seed >= 0 && episode_seed == static_cast<uint64_t>(fault_seed))
        throw Error("EVLA_EVAL_FAULT_EPISODE: the injected failure of episode seed " + std::to_string(fault_seed));
      const double episode_ts = trace ? trace->now_us() : 0.0;
      sim::EpisodeResult er = labeler ? sim::run_episode(env, *labeler, episode_seed, ro)
                                      : sim::run_episode(env, agent, episode_seed, ro);
      if (trace)
        trace->complete(r.task + " ep " + std::to_string(episode_seed), "episode", episode_ts,
                        trace->now_us() - episode_ts, TraceWriter::kEpisodeTid,
                        {{"task", r.task}, {"episode", episode_seed}, {"success", er.success},
                         {"calls", agent.episode_records().size()}});
      int plotted = 0;
      if (plot) write_episode_plots(r.task, er, agent, full, ec.image_size, plotted);
      if (labeler)
        sim::write_episode((std::filesystem::path(args.record_expert) / r.task / ("ep_" + std::to_string(episode_seed))).string(), er,
                           rinfo, true);
      EpisodeOutcome o;
      o.index = e;
      o.success = er.success;
      o.plotted = plotted > 0;
      o.sim_seconds = er.sim_time_s;
      o.stats = agent.stats();
      double episode_flops = 0;
      for (const auto& rec : agent.episode_records()) episode_flops += rec.flops;
      const auto n_calls = static_cast<int64_t>(agent.episode_records().size());
      o.per_episode = {{"seed", episode_seed}, {"success", er.success}, {"calls", n_calls}, {"flops", episode_flops}};
      if (er.success) {
        o.success_flops = episode_flops;
        o.success_calls = n_calls;
        o.success_full_flops = full * double(n_calls);
      }
      o.call_lines = std::move(episode_lines);
      mine.push_back(std::move(o));
      successes_here += er.success;
      if (root)
        std::fprintf(stderr, "\r  %-14s episode %d/%d, %d successes%s", r.task.c_str(), e + 1, args.episodes,
                     successes_here, ranks.distributed() ? " (rank 0's share)" : "");
    }
    if (root) std::fprintf(stderr, "\n");
    // The task's row: every episode's outcome folded in episode order (gathered on rank 0).
    const auto gather_start = std::chrono::steady_clock::now();
    std::vector<EpisodeOutcome> outcomes = gather_outcomes(ranks, std::move(mine));
    gather_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - gather_start).count();
    for (EpisodeOutcome& o : outcomes) {
      r.episodes++;
      r.successes += o.success;
      r.sim_seconds += o.sim_seconds;
      r.stats.merge(o.stats);
      r.per_episode.push_back(o.per_episode);
      r.success_flops += o.success_flops;
      r.success_calls += o.success_calls;
      r.success_full_flops += o.success_full_flops;
      plots += o.plotted;
      if (calls)
        for (const std::string& line : o.call_lines) {
          calls->write_line(line);
          call_lines++;
        }
    }
    sim::wilson_interval(r.successes, r.episodes, r.lo, r.hi);
    results.push_back(r);
    if (remote) {
      const WireTimes& t = static_cast<RemoteAgent&>(agent).times();
      wire.round_trip.insert(wire.round_trip.end(), t.round_trip.begin(), t.round_trip.end());
      wire.server.insert(wire.server.end(), t.server.begin(), t.server.end());
      wire.policy.insert(wire.policy.end(), t.policy.begin(), t.policy.end());
    }
  }
  rank_position.clear();
  if (!root) return 0;  // rank 0 reports
  TaskResult all;
  all.task = "average";
  double speed_num = 0;
  for (const auto& r : results) {
    all.episodes += r.episodes;
    all.successes += r.successes;
    all.stats.merge(r.stats);
    speed_num += r.full_flops * r.stats.calls;
    all.sim_seconds += r.sim_seconds;
    all.success_calls += r.success_calls;
    all.success_flops += r.success_flops;
    all.success_full_flops += r.success_full_flops;
  }
  sim::wilson_interval(all.successes, all.episodes, all.lo, all.hi);
  all.full_flops = all.stats.calls ? speed_num / all.stats.calls : 0;
  results.push_back(all);

  std::printf("%-14s %8s %16s %10s %8s %8s %10s %10s %8s %9s  %s\n", "task", "success", "95% Wilson", "MFLOP/step",
              "speedup", "succ-spd", "MFLOP/sim-s", "latency", "Hz", "deviation", "lB 0-4 / lH 0-2 (% of steps)");
  std::string md = "| task | success | 95% Wilson | MFLOP/step | FLOPs speedup | speedup (successes) | MFLOP per sim s | latency ms | Hz | deviation |\n"
                   "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
  nlohmann::json jr = nlohmann::json::array();
  for (const auto& r : results) {
    nlohmann::json j = to_json(r);
    jr.push_back(j);
    const double calls = std::max<int64_t>(1, r.stats.calls);
    char hist[160];
    int n = 0;
    for (int i = 0; i < sched::kBackboneLevels; ++i)
      n += std::snprintf(hist + n, sizeof(hist) - n, "%s%.0f", i ? " " : "", 100 * r.stats.backbone_hist[i] / calls);
    n += std::snprintf(hist + n, sizeof(hist) - n, " /");
    for (int i = 0; i < sched::kHeadLevels; ++i)
      n += std::snprintf(hist + n, sizeof(hist) - n, " %.0f", 100 * r.stats.head_hist[i] / calls);
    const double dev = j["action_deviation"];
    char line[400];
    std::snprintf(line, sizeof(line), "%-14s %7.1f%% %7.1f-%5.1f%% %10.2f %7.2fx %7.2fx %11.1f %8.2fms %8.1f %9s  %s\n",
                  r.task.c_str(), 100.0 * (double)j["success_rate"], 100 * r.lo, 100 * r.hi,
                  (double)j["flops_per_step"] / 1e6, (double)j["flops_speedup"], (double)j["success_flops_speedup"],
                  (double)j["flops_per_sim_second"] / 1e6, (double)j["latency_ms"],
                  (double)j["hz"], dev < 0 ? "-" : std::to_string(dev).substr(0, 7).c_str(), hist);
    std::fputs(line, stdout);
    char mrow[300];
    std::snprintf(mrow, sizeof(mrow), "| %s | %d/%d (%.1f%%) | %.1f-%.1f%% | %.2f | %.2fx | %.2fx | %.1f | %.2f | %.1f | %s |\n",
                  r.task.c_str(), r.successes, r.episodes, 100.0 * (double)j["success_rate"], 100 * r.lo, 100 * r.hi,
                  (double)j["flops_per_step"] / 1e6, (double)j["flops_speedup"], (double)j["success_flops_speedup"],
                  (double)j["flops_per_sim_second"] / 1e6, (double)j["latency_ms"],
                  (double)j["hz"], dev < 0 ? "-" : std::to_string(dev).substr(0, 7).c_str());
    md += mrow;
  }
  nlohmann::json doc = {{"model", c.name}, {"scheduler", args.scheduler}, {"probe", args.ladder.probe},
                        {"level1", args.ladder.level1}, {"head_reuse", args.ladder.head_reuse}, {"max_reuse", args.ladder.max_reuse}, {"variant", args.variant}, {"latency", args.latency},
                        {"profile", args.profile}, {"episodes_per_task", args.episodes}, {"seed", args.seed},
                        {"execute_actions", args.execute_actions}, {"ensemble", sim::ensemble_name(ensemble)}, {"replan_on_grip", args.replan_on_grip}, {"noise_scale", policy->noise_scale()}, {"tasks", jr}};
  if (remote) {
    const nlohmann::json w = wire_summary(wire);
    doc["remote"] = {{"url", args.remote}, {"server", remote->metadata()}, {"wire_ms", w}};
    std::printf("evla eval: remote %s (scheduler %s): round trip p50 %.3f / p99 %.3f / max %.3f ms; server infer "
                "p50 %.3f ms, policy step p50 %.3f ms; the wire adds p50 %.3f ms per call\n",
                args.remote.c_str(), args.scheduler.c_str(), (double)w["round_trip"]["p50"], (double)w["round_trip"]["p99"],
                (double)w["round_trip"]["max"], (double)w["server"]["p50"], (double)w["policy"]["p50"],
                (double)w["added"]["p50"]);
  }
  if (!args.json.empty()) {
    const std::string why = write_whole_file(args.json, doc.dump(2) + "\n");
    if (!why.empty()) throw Error(args.json + ": " + why);
  }
  if (calls) {
    calls->close();
    std::printf("evla eval: %lld call lines in %s\n", static_cast<long long>(call_lines), args.calls.c_str());
  }
  if (trace) {
    trace->close();
    std::printf("evla eval: %d policy calls, %zu events in %s (Chrome trace JSON: chrome://tracing or ui.perfetto.dev)\n",
                trace_calls, trace->size(), args.trace.c_str());
  }
  if (ranks.distributed())
    std::printf("evla eval: %d ranks; rank 0 spent %.3f s in the gathers (%.3f ms per episode), waiting for the "
                "other ranks' last episodes included\n",
                ranks.size(), gather_s, 1e3 * gather_s / std::max(1, results.back().episodes));
  if (plots) std::printf("evla eval: %d schedule timelines and rollout contact sheets in %s\n", plots, args.plot.c_str());
  if (!args.markdown.empty()) {
    std::ostringstream f;
    f << "Model `" << c.name << "`, scheduler `" << args.scheduler << "`, " << args.episodes
      << " episodes per task from seed " << args.seed << ", variant " << args.variant << ", latency "
      << args.latency << ", noise scale " << policy->noise_scale() << ".\n\n" << md;
    const std::string why = write_whole_file(args.markdown, f.str());
    if (!why.empty()) throw Error(args.markdown + ": " + why);
  }
  return 0;
}

int run_eval() {
  const Ranks& ranks = Ranks::world();
  if (!ranks.distributed()) return run_eval_here(ranks);
  // One failing rank ends the job (the others would wait in the gather) with where it was.
  try {
    return run_eval_here(ranks);
  } catch (const std::exception& e) {
    ranks.abort("evla eval: " + rank_position + e.what());
  }
}

Registrar reg{"eval",
              [](CLI::App& app) {
                auto* c = app.add_subcommand("eval", "closed-loop evaluation of a model and scheduler in the simulator");
                c->add_option("--model", args.model, "model directory")->required();
                c->add_option("--tasks", args.tasks, "all, or a comma-separated list of tasks");
                c->add_option("--episodes", args.episodes, "episodes per task");
                c->add_option("--seed", args.seed, "first episode seed (evaluation seeds: 0..99999)");
                c->add_option("--variant", args.variant, "visual_matching | variant_aggregation");
                c->add_option("--scheduler", args.scheduler, "full | random[:p] | stride-K | threshold[:rho1=..,grip=..,trans_fresh=..] | learned:FILE | force-llm-full[:INNER] | force-ah-full[:INNER]");
                add_ladder_options(c, args.ladder);
                c->add_option("--latency", args.latency, "none | measured | flops");
                c->add_option("--profile", args.profile, "device profile for --latency flops (robot-72ms, <N>ms)");
                c->add_option("--execute-actions,--call-every", args.execute_actions,
                              "cadence: the policy is called every N control ticks (N actions of each chunk run per call)");
                c->add_option("--ensemble", args.ensemble,
                              "temporal ensembling of overlapping chunks: none | act[:m] | adaptive[:alpha], optionally ,grip=newest (docs/SIM.md)");
                c->add_flag("--replan-on-grip", args.replan_on_grip,
                            "stop a chunk before its first gripper change after index 0 and decide it from a fresh observation");
                c->add_option("--threads", args.threads, "threads (0: all cores)");
                c->add_option("--noise-scale", args.noise_scale, "x^0 = S * N(0, I), replacing the model's head.noise_scale (1: the trained noise, 0: deterministic)")
                    ->check(CLI::NonNegativeNumber);
                args.backend.add_options(c);
                c->add_flag("--deviation", args.deviation, "also run full compute on the same observations and report the chunk deviation");
                c->add_flag("--wrist-camera", args.wrist, "render the wrist camera too");
                c->add_option("--json", args.json, "write the results as JSON");
                c->add_option("--markdown", args.markdown, "write the results as a markdown table");
                c->add_option("--trace", args.trace,
                              "write a Chrome trace JSON: episodes, policy calls, segments, kernels, scheduler decisions");
                c->add_option("--calls", args.calls, "write one JSON line per policy call (levels, signals, FLOPs, wall ms)");
                c->add_option("--plot", args.plot, "write <task>_ep<seed>_schedule.png and _rollout.png into this folder");
                c->add_option("--plot-episodes", args.plot_episodes, "episodes per task plotted with --plot (the first N)");
                c->add_option("--record-expert", args.record_expert,
                              "DAgger: record every episode into this folder (evla sim --record layout) with the "
                              "scripted expert's chunk as the label of each state the policy visits (training seeds only)");
                c->add_option("--remote", args.remote,
                              "drive the simulator through a running evla serve: ws://HOST:PORT (openpi) or tcp://HOST:PORT "
                              "(gr00t); --model names the model it serves (docs/SERVE.md, \"Remote evaluation\")");
                c->add_option("--api-key", args.api_key, "with --remote: the server's API key (also EVLA_SERVE_API_KEY)");
                c->add_option("--remote-timeout", args.remote_timeout, "with --remote: seconds to wait for each answer")
                    ->check(CLI::PositiveNumber);
                c->add_flag("--label-every-tick", args.label_every_tick,
                            "with --record-expert: record and label the state at every tick, not only at the policy's calls");
                return c;
              },
              run_eval};

}  // namespace
}  // namespace evla::tool
