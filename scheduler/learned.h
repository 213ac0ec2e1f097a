// The learned scheduler: the actor-critic's policy MLP on xi_t with two masked categorical heads.
// Deployed greedily (argmax over valid levels); while training it samples and records PPO
// transitions.
#pragma once
#include <memory>
#include <string>

#include "scheduler/policies.h"
#include "scheduler/ppo/actor_critic.h"
#include "scheduler/ppo/maskable_ppo.h"

namespace evla::sched {

class LearnedPolicy : public SchedulingPolicy {
 public:
  explicit LearnedPolicy(ActorCritic net) : net_(std::move(net)) {}
  static std::unique_ptr<LearnedPolicy> load(const std::string& path);
  Decision decide(const Signals& xi, const ActionMask& m) override;
  std::string name() const override { return "learned"; }
  double flops() const override { return net_.pi.flops(); }
  ActorCritic& net() { return net_; }

 private:
  ActorCritic net_;
};

// Sampling twin used by the trainer: every decision becomes a transition in ppo.buffer().
class PpoSamplingPolicy : public SchedulingPolicy {
 public:
  PpoSamplingPolicy(ActorCritic& net, MaskablePpo& ppo, uint64_t seed) : net_(net), ppo_(ppo), rng_(seed) {}
  Decision decide(const Signals& xi, const ActionMask& m) override;
  std::string name() const override { return "learned (sampling)"; }
  double flops() const override { return net_.pi.flops(); }
  int64_t decisions() const { return decisions_; }
  // A fresh sampling stream (the trainer seeds one per episode, so a rollout does not depend on
  // which process ran the episodes before it).
  void reseed(uint64_t seed) { rng_ = Rng64(seed); }

 private:
  ActorCritic& net_;
  MaskablePpo& ppo_;
  Rng64 rng_;
  int64_t decisions_ = 0;
};

}  // namespace evla::sched
