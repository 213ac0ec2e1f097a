// A scheduler signal from the policy's own output, at no model FLOPs: how much the last freshly
// computed plan corrected the plan the robot was executing. At a call whose head ran at least one
// refinement step fresh (lH < 2), its action chunk C is compared with the previous call's chunk P
// moved by the actions executed in between (s): C[k] against P[k + s] over the K - s rows both
// plans cover. Where the arm creeps towards a precise goal (grasp, stack, release) the speeds are
// small, so a motion signal calls the scene stable, while each fresh plan still corrects the last:
// this is the signal that sees it.
//
//   plan_trans = max over j of || sum_{k<=j} (C[k, xyz] - P[k+s, xyz]) || / trans_ref
//                (how far the planned path's points moved; trans_ref 0.01 m)
//   plan_grip  = max over k of | C[k, grip] - P[k+s, grip] |    (gripper target, opening 0..1)
//
// A reused plan (lH = 2) carries the last value. Both are 0 without a previous chunk (an episode's
// first call), for an unknown shift (s = 0) or without overlap (s >= K); a non-finite chunk gives
// NaN (the next step is then forced full) and is not kept as the previous chunk.
#pragma once
#include "runtime/observation.h"

#include <vector>

namespace evla::sched {

// Where the translation and the gripper target are in an action row (sim/ layout: docs/SIM.md).
struct PlanLayout {
  int trans = 0;              // dx, dy, dz
  int grip = 6;               // absolute gripper target
  float trans_ref = 0.01f;    // metres: a plan point moved by 1 cm reads 1
};

class PlanChange {
 public:
  // horizon x action_dim: the model's chunk; executed_shift: actions executed per call (0: unknown).
  PlanChange(int horizon, int action_dim, int executed_shift, PlanLayout layout = {});
  void reset();
  // After a call: `fresh` when its head computed at least one step (lH < 2).
  void update(const ActionChunk& chunk, bool fresh);
  float trans() const { return trans_; }
  float grip() const { return grip_; }
  // Floating-point operations of one measurement.
  double flops() const;

 private:
  int K_, A_, shift_;
  PlanLayout layout_;
  std::vector<float> prev_;  // K x A, the last call's chunk
  bool have_prev_ = false;
  float trans_ = 0.f, grip_ = 0.f;
};

}  // namespace evla::sched
