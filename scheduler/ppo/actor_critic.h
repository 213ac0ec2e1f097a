// The learned scheduler's networks (sb3 MlpPolicy shape): a policy MLP xi -> 5 + 3 logits (two
// masked categorical heads, lB and lH) and a separate value MLP xi -> V. Features outside the
// observation subset are zeroed at the input (the observation ablations).
#pragma once
#include <algorithm>
#include <array>
#include <cstdint>
#include <string>

#include "scheduler/levels.h"
#include "scheduler/mlp.h"
#include "scheduler/signals.h"

namespace evla::sched {

constexpr int kLogits = kBackboneLevels + kHeadLevels;

// Which of xi = [rho, v_grip, v_trans, v_rot, progress, img_front, img_wrist, age, plan_trans,
// plan_grip, task[4]] the scheduler sees.
struct FeatureSubset {
  std::array<bool, Signals::kSize> use{true, true, true, true, true};
  // "cka,speed,progress,image,age,plan,task" style: cka -> rho; speed -> the three speeds;
  // progress -> p; image -> both image changes; age -> the cached backbone's age; plan -> both
  // plan changes; task -> the instruction's code.
  static FeatureSubset parse(const std::string& spec);
  std::string name() const;
  // Input width of a network over this subset: up to its last used input, at least the 8 of the
  // files written before the plan and task inputs (so those keep their width and FLOPs).
  int inputs() const {
    int n = kInputsBeforePlan;
    for (int i = 0; i < Signals::kSize; ++i)
      if (use[i]) n = std::max(n, i + 1);
    return n;
  }
  static constexpr int kInputsBeforePlan = 8;
};

struct MaskedCategorical {
  // probs/logp over n entries; masked entries get p = 0, logp = -inf (never sampled).
  static void evaluate(const float* logits, const bool* valid, int n, float* probs, float* logp);
  static float entropy(const float* probs, const float* logp, int n);
  static int argmax(const float* logits, const bool* valid, int n);
};

struct ActorCritic {
  Mlp pi, vf;
  FeatureSubset features;
  ActorCritic() = default;
  // inputs: the first `inputs` entries of xi (FeatureSubset::inputs()).
  explicit ActorCritic(int hidden, uint64_t seed, int inputs = FeatureSubset::kInputsBeforePlan);
  void input(const Signals& xi, float* x) const;  // applies the subset
  void save(const std::string& path, const std::string& metadata_json = "{}") const;
  static ActorCritic load(const std::string& path);
  // The same networks over this subset and `more`: the input layers gain zero columns for the
  // inputs that are new, so the outputs are unchanged until training moves those weights (a
  // stage 2 that learns to use an input its stage 1 did not see).
  ActorCritic with_features(const FeatureSubset& more) const;
};

}  // namespace evla::sched
