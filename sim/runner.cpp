// Deterministic float math on every x86/ARM machine: no fused multiply-add contraction in this file.
#pragma GCC optimize("fp-contract=off")
#include "sim/runner.h"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <memory>
#include <string_view>

#include "core/number_parse.h"

namespace evla::sim {

LatencyMode parse_latency_mode(const std::string& s) {
  if (s == "none") return LatencyMode::None;
  if (s == "measured") return LatencyMode::Measured;
  if (s == "flops") return LatencyMode::Flops;
  if (s == "fixed") return LatencyMode::Fixed;
  throw SimError("unknown latency mode '" + s + "' (valid: none, measured, flops, fixed)");
}
std::string latency_mode_name(LatencyMode m) {
  switch (m) {
    case LatencyMode::None: return "none";
    case LatencyMode::Measured: return "measured";
    case LatencyMode::Flops: return "flops";
    case LatencyMode::Fixed: return "fixed";
  }
  return "?";
}

std::vector<std::string> device_profile_names() { return {"robot-72ms", "robot-36ms", "robot-144ms", "<N>ms"}; }

DeviceProfile device_profile(const std::string& name, double full_step_flops) {
  if (!(full_step_flops > 0)) throw SimError("device profile: full-step FLOPs must be positive");
  DeviceProfile p;
  p.name = name;
  p.full_step_flops = full_step_flops;
  if (name == "robot-72ms") p.seconds_per_full_step = 0.072;
  else if (name == "robot-36ms") p.seconds_per_full_step = 0.036;
  else if (name == "robot-144ms") p.seconds_per_full_step = 0.144;
  else {
    double ms = 0;
    if (name.size() > 2 && name.compare(name.size() - 2, 2, "ms") == 0 &&
        evla::try_parse_float(std::string_view(name).substr(0, name.size() - 2), ms) && ms > 0 && ms <= 1e6)
      p.seconds_per_full_step = ms * 1e-3;
    else throw SimError("unknown device profile '" + name + "' (valid: robot-72ms, robot-36ms, robot-144ms, <N>ms)");
  }
  return p;
}

namespace {
double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  double pos = q * double(v.size() - 1);
  size_t i = size_t(pos);
  double f = pos - double(i);
  return i + 1 < v.size() ? v[i] * (1 - f) + v[i + 1] * f : v[i];
}
// A record of an observation: its chunk (n floats: the label or the executed chunk) and the
// action executed from it.
StepRecord make_record(const SimObservation& obs, const float* chunk, size_t n, const float* action, bool images) {
  StepRecord s;
  s.time_s = obs.time_s;
  s.state = obs.state;
  s.chunk.assign(chunk, chunk + n);
  s.action.assign(action, action + kActionDim);
  if (images) {
    s.image = obs.images[0];
    if (obs.images.size() > 1) s.wrist = obs.images[1];
  }
  return s;
}
}  // namespace

int actions_before_grip_change(const float* chunk, int exec) {
  for (int i = 1; i < exec; ++i)
    if ((chunk[size_t(i) * kActionDim + 6] >= 0.5f) != (chunk[size_t(i - 1) * kActionDim + 6] >= 0.5f)) return i;
  return exec;
}

EpisodeResult run_episode(Env& env, Agent& agent, uint64_t seed, const RunnerOptions& opt) {
  if (opt.execute_actions < 1) throw SimError("execute_actions must be >= 1");
  if (!(opt.fixed_latency_s >= 0) || opt.fixed_latency_s > 10) throw SimError("fixed latency must be in [0, 10] s");
  const int H = agent.horizon();
  if (H < 1) throw SimError("agent horizon must be >= 1");
  env.reset(seed);
  agent.reset(seed);
  const int exec = std::min(opt.execute_actions, H);
  if (opt.ensemble.enabled() && opt.replan_on_grip)
    throw SimError("replan on gripper change and temporal ensembling exclude each other");
  std::unique_ptr<ActionEnsemble> ens;
  if (opt.ensemble.enabled()) ens = std::make_unique<ActionEnsemble>(H, kActionDim, opt.ensemble);
  float ens_action[kActionDim];
  int64_t tick = 0;         // control ticks started (ensemble: the tick each chunk row predicts)
  bool call_tick = false;   // the tick that starts right after a call (its state is the call's record)
  const int max_ticks = opt.max_ticks > 0 ? opt.max_ticks : env.step_limit();
  const int64_t max_steps = int64_t(max_ticks) * kStepsPerTick;

  EpisodeResult r;
  r.task = task_name(env.config().task);
  r.variant = variant_name(env.config().variant);
  r.seed = seed;
  SimObservation obs = env.make_observation();
  std::vector<float> cur(size_t(H) * kActionDim, 0.f), next(size_t(H) * kActionDim, 0.f);
  int cursor = H;  // no chunk yet: hold
  float hold[kActionDim] = {0, 0, 0, 0, 0, 0, 1};
  if (!(opt.action_noise_m >= 0) || opt.action_noise_m > 0.05)
    throw SimError("action noise must be in [0, 0.05] m per tick");
  Rng noise_rng(seed ^ 0xA5A5D1CEull);
  float noisy[kActionDim];
  // One Gaussian draw (Box-Muller) per translation component.
  auto gauss = [&noise_rng]() {
    const double u1 = noise_rng.uniform(1e-12, 1.0), u2 = noise_rng.uniform(0.0, 1.0);
    return std::sqrt(-2.0 * std::log(u1)) * std::cos(6.283185307179586 * u2);
  };
  int sub = kStepsPerTick;  // physics steps done in the current action
  std::vector<double> lat, wall;
  World& w = env.world();
  bool done = false;

  const bool dense = opt.record_steps && opt.label_every_tick;
  SimObservation tick_obs = dense ? env.make_observation() : SimObservation{};
  std::vector<float> tick_label(dense ? size_t(H) * kActionDim : 0);
  // A record of the state at the start of a tick inside a chunk, labelled by the agent's labeller.
  auto record_tick = [&](const float* executed) {
    env.observe(tick_obs);
    if (!agent.label(tick_obs, tick_label.data())) return;
    r.steps.push_back(make_record(tick_obs, tick_label.data(), tick_label.size(), executed, opt.record_images));
  };

  // Advances one physics step, feeding actions tick by tick from `cur`.
  auto physics = [&]() {
    if (sub >= kStepsPerTick) {
      const float* a = nullptr;
      if (ens) {
        if (ens->action(tick, ens_action)) a = ens_action;
        if (a && dense && !call_tick) record_tick(a);
      } else if (cursor < H) {
        a = &cur[size_t(cursor) * kActionDim];
        if (dense && cursor > 0) record_tick(a);  // index 0's state is the call's own record
        ++cursor;
      }
      call_tick = false;
      ++tick;
      if (a) {
        if (opt.action_noise_m > 0) {
          std::copy(a, a + kActionDim, noisy);
          for (int d = 0; d < 3; ++d) noisy[d] += float(opt.action_noise_m * gauss());
          a = noisy;
        }
        hold[6] = a[6];
        env.set_action(a);
      } else {
        env.set_action(hold);
      }
      sub = 0;
    }
    env.step_physics();
    ++sub;
    if (w.physics_steps() % kStepsPerTick == 0 && env.success()) done = true;
    if (w.physics_steps() >= max_steps) done = true;
  };

  while (!done) {
    env.observe(obs);
    StepResult sr = agent.act(obs, next.data());
    double latency = 0;
    if (opt.latency == LatencyMode::Measured) latency = sr.wall_seconds;
    if (opt.latency == LatencyMode::Flops) latency = sr.flops / opt.profile.throughput();
    if (opt.latency == LatencyMode::Fixed) latency = opt.fixed_latency_s;
    lat.push_back(latency);
    wall.push_back(sr.wall_seconds);
    r.total_flops += sr.flops;
    ++r.calls;
    if (opt.record_steps) {
      StepRecord s = make_record(obs, sr.label ? sr.label : next.data(), next.size(), next.data(), opt.record_images);
      s.latency_s = latency;
      s.wall_s = sr.wall_seconds;
      s.flops = sr.flops;
      r.steps.push_back(std::move(s));
    }
    // The old chunk keeps executing while the policy thinks.
    int64_t lat_steps = int64_t(std::llround(latency / kPhysicsDt));
    for (int64_t k = 0; k < lat_steps && !done; ++k) physics();
    if (done) break;
    // Switch to the new chunk at the next physics step.
    std::swap(cur, next);
    cursor = 0;
    sub = kStepsPerTick;
    call_tick = true;
    if (ens) ens->add(cur.data(), tick);
    const int n = opt.replan_on_grip ? actions_before_grip_change(cur.data(), exec) : exec;
    for (int64_t k = 0; k < int64_t(n) * kStepsPerTick && !done; ++k) physics();
    if (n < exec) cursor = H;  // hold still (gripper as is) until the next chunk takes over
  }
  r.success = env.success();
  r.sim_time_s = w.time();
  r.ticks = int(w.physics_steps() / kStepsPerTick);
  double sum = 0, wsum = 0;
  for (double v : lat) sum += v;
  for (double v : wall) wsum += v;
  if (!lat.empty()) {
    r.latency_mean_s = sum / double(lat.size());
    r.wall_mean_s = wsum / double(wall.size());
    r.latency_p50_s = percentile(lat, 0.5);
    r.latency_p95_s = percentile(lat, 0.95);
    r.latency_max_s = *std::max_element(lat.begin(), lat.end());
  }
  r.control_hz = r.sim_time_s > 0 ? double(r.calls) / r.sim_time_s : 0;
  return r;
}

}  // namespace evla::sim
