#include "eval/remote_agent.h"

#include <cstring>
#include <limits>

#include "core/error.h"

namespace evla::eval {

RemoteAgent::RemoteAgent(serve::RemotePolicy& remote, int horizon, int action_dim, int cameras, int max_calls)
    : remote_(remote), horizon_(horizon), action_dim_(action_dim), cameras_(cameras), max_calls_(max_calls) {
  views_.resize(static_cast<size_t>(cameras));
  records_.reserve(static_cast<size_t>(max_calls) + 1);
}

void RemoteAgent::reset(uint64_t seed) {
  seed_ = seed;
  pending_reset_ = true;
  records_.clear();
}

sim::StepResult RemoteAgent::act(const sim::SimObservation& obs, float* chunk) {
  if (static_cast<int>(obs.images.size()) < cameras_)
    throw Error("remote agent: the simulator renders " + std::to_string(obs.images.size()) +
                " camera(s), the server's model needs " + std::to_string(cameras_));
  for (int i = 0; i < cameras_; ++i) views_[i] = ImageView{obs.images[i].data(), obs.height, obs.width};
  serve::RemoteRequest req;
  req.images = views_;
  req.state = obs.state;
  req.prompt = obs.instruction;
  req.reset = pending_reset_;
  req.episode = {true, true, seed_, max_calls_};
  const serve::RemoteReply& r = remote_.step(req);
  if (r.horizon != horizon_ || r.action_dim != action_dim_)
    throw Error(remote_.url() + ": a chunk of " + std::to_string(r.horizon) + " x " + std::to_string(r.action_dim) +
                ", the model has " + std::to_string(horizon_) + " x " + std::to_string(action_dim_));
  if (pending_reset_ && r.episode_step != 0)
    throw Error(remote_.url() + ": the server did not start a new episode at the reset (episode step " +
                std::to_string(r.episode_step) + ")");
  pending_reset_ = false;
  std::memcpy(chunk, r.actions.data(), r.actions.size() * sizeof(float));

  last_wall_s_ = r.round_trip_ms * 1e-3;
  times_.round_trip.push_back(r.round_trip_ms);
  times_.server.push_back(r.server_ms);
  times_.policy.push_back(r.policy_ms);
  const int lb = r.backbone_level, lh = r.head_level;
  if (lb == -1)
    throw Error(remote_.url() + ": the server continued its last chunk instead of a step (its --deadline-ms): "
                "evla eval --remote evaluates the policy; run the server without a deadline");
  if (lb < 0 || lb >= sched::kBackboneLevels || lh < 0 || lh >= sched::kHeadLevels)
    throw Error(remote_.url() + ": levels (" + std::to_string(lb) + ", " + std::to_string(lh) + ") outside the ladders");
  stats_.backbone_hist[lb]++;
  stats_.head_hist[lh]++;
  stats_.calls++;
  stats_.flops += r.flops;
  stats_.wall_s += last_wall_s_;

  sched::StepRecord rec;
  rec.decision = {lb, lh};
  rec.flops = r.flops;
  rec.xi.rho = std::numeric_limits<float>::quiet_NaN();  // the server's signals are not sent back
  records_.push_back(rec);
  if (on_record) on_record(rec);
  return sim::StepResult{last_wall_s_, r.flops};
}

}  // namespace evla::eval
