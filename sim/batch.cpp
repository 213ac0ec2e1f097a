// Deterministic float math on every x86/ARM machine: no fused multiply-add contraction in this file.
#pragma GCC optimize("fp-contract=off")
#include "sim/batch.h"

#include <cmath>
#include <filesystem>
#include <nlohmann/json.hpp>

#include "core/output_file.h"
#include "sim/expert.h"
#include "sim/record.h"

namespace evla::sim {

namespace fs = std::filesystem;

void wilson_interval(int k, int n, double& lo, double& hi) {
  if (n <= 0) {
    lo = 0;
    hi = 1;
    return;
  }
  const double z = 1.959963984540054;
  double p = double(k) / n, z2 = z * z;
  double den = 1 + z2 / n;
  double c = (p + z2 / (2.0 * n)) / den;
  double h = z * std::sqrt(p * (1 - p) / n + z2 / (4.0 * n * n)) / den;
  lo = std::max(0.0, c - h);
  hi = std::min(1.0, c + h);
}

void validate(const BatchOptions& o) {
  if (o.task != "all") parse_task(o.task);
  parse_variant(o.variant);
  if (o.episodes < 1) throw SimError("--episodes must be at least 1 (got " + std::to_string(o.episodes) + ")");
  if (o.seed < 0) throw SimError("--seed must be non-negative (got " + std::to_string(o.seed) + ")");
  if (o.image_size < 16 || o.image_size > kMaxImageSize)
    throw SimError("--image-size must be in 16..224 (got " + std::to_string(o.image_size) + ")");
  if (o.execute_actions < 1) throw SimError("--execute-actions must be at least 1");
  if (o.frame_episodes < 0) throw SimError("--frame-episodes must be non-negative");
  if (o.max_ticks < 0) throw SimError("--max-steps must be non-negative");
  parse_latency_mode(o.latency);
  if (!(o.latency_ms >= 0) || o.latency_ms > 10000) throw SimError("--latency-ms must be in [0, 10000]");
  device_profile(o.profile, o.full_step_flops > 0 ? o.full_step_flops : 1.0);
  if (o.policy != "expert" && !o.make_agent)
    throw SimError("policy '" + o.policy + "' is not available here (valid: expert)");
  ensure_writable_dir(o.out);
  if (!o.json.empty()) {
    fs::path jp(o.json);
    std::string parent = jp.has_parent_path() ? jp.parent_path().string() : std::string(".");
    ensure_writable_dir(parent);
    const std::string why = evla::output_path_problem(o.json);
    if (!why.empty()) throw SimError("--json '" + o.json + "': " + why);
  }
}

static nlohmann::json task_json(const TaskSummary& t) {
  nlohmann::json j;
  j["episodes"] = t.episodes;
  j["successes"] = t.successes;
  j["success_rate"] = t.success_rate;
  j["wilson_low"] = t.wilson_low;
  j["wilson_high"] = t.wilson_high;
  j["mean_steps"] = t.mean_steps;
  j["mean_sim_time_s"] = t.mean_sim_time_s;
  j["mean_calls"] = t.mean_calls;
  j["total_flops"] = t.total_flops;
  j["latency_mean_s"] = t.latency_mean_s;
  j["failed_seeds"] = t.failed_seeds;
  j["perturbed_episodes"] = t.perturbed;
  return j;
}

std::string BatchSummary::json() const {
  nlohmann::json j;
  for (auto& t : tasks) j["tasks"][t.task] = task_json(t);
  j["overall"] = task_json(overall);
  return j.dump(2);
}

static void finish(TaskSummary& t) {
  t.success_rate = t.episodes ? double(t.successes) / t.episodes : 0;
  wilson_interval(t.successes, t.episodes, t.wilson_low, t.wilson_high);
}

BatchSummary run_batch(const BatchOptions& o, std::FILE* progress, std::FILE* report) {
  validate(o);
  std::vector<TaskId> tasks = o.task == "all" ? all_tasks() : std::vector<TaskId>{parse_task(o.task)};
  BatchSummary sum;
  sum.overall.task = "overall";
  for (TaskId t : tasks) {
    EnvConfig cfg;
    cfg.task = t;
    cfg.variant = parse_variant(o.variant);
    cfg.image_size = o.image_size;
    cfg.wrist_camera = o.wrist_camera;
    Env env(cfg);
    std::unique_ptr<Agent> agent = o.make_agent ? o.make_agent(env) : make_expert(env);
    RunnerOptions ro;
    ro.execute_actions = o.execute_actions;
    ro.action_noise_m = o.action_noise_m;
    ro.latency = parse_latency_mode(o.latency);
    ro.profile = device_profile(o.profile, o.full_step_flops > 0 ? o.full_step_flops : 1.0);
    ro.max_ticks = o.max_ticks;
    ro.fixed_latency_s = o.latency_ms * 1e-3;
    RecordInfo info;
    info.instruction = task_instruction(t);
    info.image_size = o.image_size;
    info.horizon = agent->horizon();
    info.execute_actions = o.execute_actions;
    info.action_noise_m = o.action_noise_m;
    info.latency = o.latency;
    info.profile = o.profile;
    const std::string tdir = (fs::path(o.out) / task_name(t)).string();
    ensure_writable_dir(tdir);
    TaskSummary ts;
    ts.task = task_name(t);
    std::vector<std::vector<uint8_t>> sheet_frames;  // task contact sheet: 8 frames per framed episode
    for (int e = 0; e < o.episodes; ++e) {
      const uint64_t seed = uint64_t(o.seed) + uint64_t(e);
      const bool frames = e < o.frame_episodes;
      ro.record_steps = o.record || frames;
      ro.record_images = o.record || frames;
      EpisodeResult r = run_episode(env, *agent, seed, ro);
      if (cfg.variant == Variant::Perturbed) info.perturbation = env.perturbation();
      ts.perturbed += env.perturbation().applied ? 1 : 0;
      char name[32];
      std::snprintf(name, sizeof(name), "ep_%06llu", static_cast<unsigned long long>(seed));
      const std::string edir = (fs::path(tdir) / name).string();
      write_episode(edir, r, info, o.record);
      if (frames && !r.steps.empty()) {
        std::vector<const uint8_t*> fr;
        for (size_t k = 0; k < r.steps.size(); ++k) {
          char fn[32];
          std::snprintf(fn, sizeof(fn), "frame_%04zu.png", k);
          write_png((fs::path(edir) / fn).string(), o.image_size, o.image_size, r.steps[k].image.data());
          if (!r.steps[k].wrist.empty()) {
            std::snprintf(fn, sizeof(fn), "wrist_%04zu.png", k);
            write_png((fs::path(edir) / fn).string(), o.image_size, o.image_size, r.steps[k].wrist.data());
          }
          fr.push_back(r.steps[k].image.data());
        }
        write_contact_sheet((fs::path(edir) / "contact_sheet.png").string(), fr, o.image_size, o.image_size, 8);
        for (int k = 0; k < 8; ++k) {
          size_t idx = r.steps.size() == 1 ? 0 : size_t(k) * (r.steps.size() - 1) / 7;
          sheet_frames.push_back(r.steps[idx].image);
        }
      }
      ++ts.episodes;
      ts.successes += r.success ? 1 : 0;
      if (!r.success) ts.failed_seeds.push_back(seed);
      ts.mean_steps += r.ticks;
      ts.mean_sim_time_s += r.sim_time_s;
      ts.mean_calls += r.calls;
      ts.total_flops += r.total_flops;
      ts.latency_mean_s += r.latency_mean_s;
      if (progress && !o.quiet)
        std::fprintf(progress, "\r[%s] episode %d/%d  successes %d (%.1f%%)   ", ts.task.c_str(), e + 1, o.episodes,
                     ts.successes, 100.0 * ts.successes / (e + 1));
      if (progress && !o.quiet) std::fflush(progress);
    }
    if (progress && !o.quiet) std::fprintf(progress, "\n");
    if (!sheet_frames.empty()) {
      std::vector<const uint8_t*> fr;
      for (auto& f : sheet_frames) fr.push_back(f.data());
      write_contact_sheet((fs::path(tdir) / "contact_sheet.png").string(), fr, o.image_size, o.image_size, 8);
    }
    double n = ts.episodes;
    sum.overall.episodes += ts.episodes;
    sum.overall.successes += ts.successes;
    sum.overall.perturbed += ts.perturbed;
    sum.overall.mean_steps += ts.mean_steps;
    sum.overall.mean_sim_time_s += ts.mean_sim_time_s;
    sum.overall.mean_calls += ts.mean_calls;
    sum.overall.total_flops += ts.total_flops;
    sum.overall.latency_mean_s += ts.latency_mean_s;
    ts.mean_steps /= n;
    ts.mean_sim_time_s /= n;
    ts.mean_calls /= n;
    ts.latency_mean_s /= n;
    finish(ts);
    sum.tasks.push_back(ts);
  }
  double n = std::max(1, sum.overall.episodes);
  sum.overall.mean_steps /= n;
  sum.overall.mean_sim_time_s /= n;
  sum.overall.mean_calls /= n;
  sum.overall.latency_mean_s /= n;
  finish(sum.overall);
  if (report) {
    std::fprintf(report, "%-14s %9s %9s %8s  %s\n", "task", "episodes", "successes", "rate", "95% Wilson interval");
    auto line = [&](const TaskSummary& t) {
      std::fprintf(report, "%-14s %9d %9d %7.1f%%  [%.1f%%, %.1f%%]\n", t.task.c_str(), t.episodes, t.successes,
                   100 * t.success_rate, 100 * t.wilson_low, 100 * t.wilson_high);
    };
    for (auto& t : sum.tasks) line(t);
    if (sum.tasks.size() > 1) line(sum.overall);
  }
  if (!o.json.empty()) {
    nlohmann::json j = nlohmann::json::parse(sum.json());
    j["policy"] = o.policy;
    j["variant"] = o.variant;
    j["seed"] = o.seed;
    j["episodes_per_task"] = o.episodes;
    j["execute_actions"] = o.execute_actions;
    if (o.action_noise_m > 0) j["action_noise_m"] = o.action_noise_m;
    j["latency_mode"] = o.latency;
    if (o.latency == "fixed") j["latency_ms"] = o.latency_ms;
    j["device_profile"] = o.profile;
    j["image_size"] = o.image_size;
    j["out"] = o.out;
    const std::string why = evla::write_whole_file(o.json, j.dump(2) + "\n");
    if (!why.empty()) throw SimError("cannot write summary '" + o.json + "': " + why);
  }
  return sum;
}

}  // namespace evla::sim
