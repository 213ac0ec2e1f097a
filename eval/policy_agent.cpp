#include "eval/policy_agent.h"

#include <chrono>
#include <cmath>
#include <cstring>
#include <limits>

#include "core/error.h"

namespace evla::eval {

void AgentStats::merge(const AgentStats& o) {
  for (int i = 0; i < sched::kBackboneLevels; ++i) backbone_hist[i] += o.backbone_hist[i];
  for (int i = 0; i < sched::kHeadLevels; ++i) head_hist[i] += o.head_hist[i];
  calls += o.calls;
  forced_full += o.forced_full;
  flops += o.flops;
  wall_s += o.wall_s;
  scheduler_flops += o.scheduler_flops;
  deviation_sum += o.deviation_sum;
  deviation_calls += o.deviation_calls;
}

sim::EnvConfig env_config_for(const ModelConfig& c, sim::TaskId task, const std::string& variant, bool wrist) {
  if (c.image.height != c.image.width)
    throw Error("the simulator renders square images; model '" + c.name + "' wants " + std::to_string(c.image.height) +
                "x" + std::to_string(c.image.width));
  sim::EnvConfig ec;
  ec.task = task;
  ec.variant = sim::parse_variant(variant);
  ec.image_size = c.image.height;
  ec.wrist_camera = wrist || c.image.cameras > 1;
  return ec;
}

PolicyAgent::PolicyAgent(Policy& policy, sched::SchedulingPolicy* scheduler,
                         const sched::LadderOptions& opt, int max_calls, Policy* shadow)
    : policy_(policy), shadow_(shadow), max_calls_(max_calls) {
  if (scheduler) scheduled_ = std::make_unique<sched::ScheduledPolicy>(policy, *scheduler, opt);
  chunk_ = policy.make_chunk();
  if (shadow_) shadow_chunk_ = shadow_->make_chunk();
  views_.resize(policy.model().config().image.cameras);
  records_.reserve(max_calls + 1);
}

void PolicyAgent::reset(uint64_t seed) {
  if (scheduled_) scheduled_->reset(seed, max_calls_);
  else policy_.reset(seed);
  if (shadow_) shadow_->reset(seed);
  records_.clear();
  motion_.reset();
  last_deviation_ = -1;
}

sim::StepResult PolicyAgent::act(const sim::SimObservation& obs, float* chunk) {
  const ModelConfig& c = policy_.model().config();
  if (static_cast<int>(obs.images.size()) < c.image.cameras)
    throw Error("policy agent: the simulator renders " + std::to_string(obs.images.size()) +
                " camera(s), the model needs " + std::to_string(c.image.cameras) + " (use --wrist-camera?)");
  for (int i = 0; i < c.image.cameras; ++i) views_[i] = ImageView{obs.images[i].data(), obs.height, obs.width};
  Observation o{views_, obs.state, obs.instruction};
  auto t0 = std::chrono::steady_clock::now();
  last_start_ = t0;
  double flops = 0;
  sched::StepRecord rec;
  if (scheduled_) {
    scheduled_->step(o, chunk_);
    const sched::StepRecord& r = scheduled_->record();
    flops = r.flops;
    stats_.backbone_hist[r.decision.backbone]++;
    stats_.head_hist[r.decision.head]++;
    stats_.forced_full += r.forced_full;
    stats_.scheduler_flops += r.scheduler_flops;
    rec = r;
  } else {
    policy_.step(o, chunk_);
    for (const auto& s : policy_.model().last_stats()) flops += s.flops;
    stats_.backbone_hist[0]++;
    stats_.head_hist[0]++;
  }
  const double wall = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  last_wall_s_ = wall;
  stats_.calls++;
  stats_.flops += flops;
  stats_.wall_s += wall;
  if (!scheduled_) {
    // Outside the timed region: the unscheduled path's signals are bookkeeping, not policy work.
    rec.flops = flops;
    rec.mask = sched::ActionMask::only(0, 0);
    motion_.update(obs.state, rec.xi);
    rec.xi.progress = static_cast<float>(records_.size()) / static_cast<float>(std::max(1, max_calls_));
    rec.xi.rho = std::numeric_limits<float>::quiet_NaN();
  }
  std::memcpy(chunk, chunk_.data.data(), chunk_.data.size() * sizeof(float));
  last_deviation_ = -1;
  if (shadow_) {
    // Full compute on the same x^0 as the scheduled call (aligned head reuse moves it).
    shadow_->set_noise(policy_.noise());
    shadow_->step(o, shadow_chunk_);
    double num = 0, den = 0;
    for (size_t i = 0; i < chunk_.data.size(); ++i) {
      const double d = double(chunk_.data[i]) - shadow_chunk_.data[i];
      num += d * d;
      den += double(shadow_chunk_.data[i]) * shadow_chunk_.data[i];
    }
    last_deviation_ = std::sqrt(num / std::max(den, 1e-30));
    stats_.deviation_sum += last_deviation_;
    stats_.deviation_calls++;
  }
  records_.push_back(rec);
  if (on_record) on_record(rec);
  return sim::StepResult{wall, flops};
}

}  // namespace evla::eval
