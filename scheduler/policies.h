// Scheduling policies: given the signals and the action mask, choose (lB, lH).
// full, random (the paper's Random Dropping), stride-k, threshold (the rule teacher), and the
// module ablations force-llm-full / force-ah-full as wrappers. The learned MLP is in learned.h.
#pragma once
#include <cmath>
#include <cstdint>
#include <memory>
#include <string>

#include "scheduler/levels.h"
#include "scheduler/signals.h"

namespace evla::sched {

class SchedulingPolicy {
 public:
  virtual ~SchedulingPolicy() = default;
  virtual void reset(uint64_t seed) {}
  // Must return a decision valid under the mask (ComputeLadder checks and throws otherwise).
  virtual Decision decide(const Signals& xi, const ActionMask& mask) = 0;
  virtual std::string name() const = 0;
  // FLOPs of one decision (the learned MLP; 0 for rules).
  virtual double flops() const { return 0; }
};

// The most reuse-aggressive valid level not above `wanted` (levels are ordered by reuse).
int clamp_backbone(int wanted, const ActionMask& m);
int clamp_head(int wanted, const ActionMask& m);

class FullPolicy : public SchedulingPolicy {
 public:
  Decision decide(const Signals&, const ActionMask& m) override;
  std::string name() const override { return "full"; }
};

// Uniform over the valid levels of each ladder, with probability p_reuse of leaving level 0.
class RandomPolicy : public SchedulingPolicy {
 public:
  explicit RandomPolicy(float p_reuse = 0.5f) : p_reuse_(p_reuse) {}
  void reset(uint64_t seed) override { state_ = seed * 0x9E3779B97F4A7C15ull + 1; }
  Decision decide(const Signals&, const ActionMask& m) override;
  std::string name() const override { return "random"; }

 private:
  double uniform();
  float p_reuse_;
  uint64_t state_ = 1;
};

// A refresh every k control steps; in between the backbone reuses z_bar (level min(k, 4) opens
// a window of k-1 steps) and the head reuses at `head_level` (default 1: its middle steps).
// level1_period n > 1 (ours): of every n refreshes the first is full and the others level 1
// (the middle LLM layers skipped); 1: every refresh full (the paper's static baseline).
// head_period n > 1 (ours): of every n refreshes the first runs the head fresh (lH = 0) and the
// others reuse its middle steps (lH = 1) on the fresh z_bar.
class StridePolicy : public SchedulingPolicy {
 public:
  explicit StridePolicy(int k, int level1_period = 1, int head_level = 1, int head_period = 1)
      : k_(k), l1_(level1_period), lh_(head_level), rh_(head_period) {}
  void reset(uint64_t) override { t_ = 0; }
  Decision decide(const Signals&, const ActionMask& m) override;
  std::string name() const override;

 private:
  int k_, l1_, lh_, rh_, t_ = 0;
};

// The rule teacher. Backbone: the more similar the layer-0 states are to the anchor, the more
// reuse: rho >= rho[j-1] allows level j. Head: fast or gripper motion needs fresh
// refinement (0), slow smooth transport reuses most (2), otherwise the middle (1).
struct ThresholdParams {
  float rho[4] = {0.90f, 0.95f, 0.97f, 0.985f};  // for levels 1, 2, 3, 4
  float grip_fresh = 0.5f;    // v_grip above: head level 0
  float rot_fresh = 1.0f;     // v_rot above: head level 0
  float trans_fresh = 2.0f;   // v_trans above: head level 0 (fast, goal-sensitive)
  float trans_smooth = 1.0f;  // v_trans below (and no gripper/rotation): head level 2
  // Image change (max of img_front, img_wrist) at most img[j-1] allows backbone level j (with the
  // rho rule: the lower of the two levels); infinite by default: the paper's rule alone.
  float img[4] = {INFINITY, INFINITY, INFINITY, INFINITY};
  // Image change above: head level 0 (the scene moved where the policy looks).
  float img_fresh = INFINITY;
  // Plan change above (ours, off by default): head level 0, as the motion keys. plan_fresh is
  // for plan_trans (the last fresh plan's path correction / 0.01 m), plan_grip_fresh for
  // plan_grip (its gripper-target correction, 0..1); scheduler/plan_change.h.
  float plan_fresh = INFINITY;
  float plan_grip_fresh = INFINITY;
  // Motion gates of backbone reuse (ours, off by default): level j also needs v_trans >=
  // trans_reuse[j-1] (reuse while the arm travels, compute when it slows near an object) and
  // v_grip <= grip_reuse (no backbone reuse while the gripper moves).
  float trans_reuse[4] = {0.f, 0.f, 0.f, 0.f};
  float grip_reuse = INFINITY;
  // Periodic refresh (ours, off by default): the backbone level is at most max_backbone, and a
  // cached backbone of age >= age_full (Signals::age) gives a full step (lB = 0, lH = 0).
  int max_backbone = 4;
  float age_full = INFINITY;
  // Early refresh (ours, off by default): at age >= age_fresh a step whose head would run fresh
  // (the gripper, rotation, fast travel or image-change rule above) is a full step, so the cached
  // backbone is renewed sooner in the goal-sensitive phases than age_full allows when calm.
  float age_fresh = INFINITY;
  // Partial refresh (ours, off by default): the refresh that age_full asks for is lB = 1, which
  // the ladder turns into a full step when level 1 is masked (with `--level1 camera`: every
  // other refresh, docs/SCHEDULER.md).
  bool refresh_l1 = false;
};
class ThresholdPolicy : public SchedulingPolicy {
 public:
  explicit ThresholdPolicy(ThresholdParams p = {}) : p_(p) {}
  Decision decide(const Signals& xi, const ActionMask& m) override;
  // The teacher's levels ignoring the mask (for the stage-1 reward).
  Decision teacher(const Signals& xi) const;
  std::string name() const override { return "threshold"; }
  const ThresholdParams& params() const { return p_; }

 private:
  ThresholdParams p_;
};

// Module ablations: run an inner policy but force one branch to full compute.
class ForceFullPolicy : public SchedulingPolicy {
 public:
  enum Branch { Backbone, Head };
  ForceFullPolicy(std::unique_ptr<SchedulingPolicy> inner, Branch b) : inner_(std::move(inner)), b_(b) {}
  void reset(uint64_t s) override { inner_->reset(s); }
  Decision decide(const Signals& xi, const ActionMask& m) override;
  std::string name() const override { return b_ == Backbone ? "force-llm-full" : "force-ah-full"; }
  double flops() const override { return inner_->flops(); }

 private:
  std::unique_ptr<SchedulingPolicy> inner_;
  Branch b_;
};

}  // namespace evla::sched
