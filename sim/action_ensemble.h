// Temporal ensembling of overlapping action chunks: when the policy is called more often than a
// chunk lasts, every control tick has predictions from several calls; the executed action is their
// weighted mean (docs/SIM.md, "Cadence and temporal ensembling").
//   act[:m]          ACT (Zhao et al. 2023): w_i = exp(-m i), i = 0 the oldest prediction for the
//                    tick (m > 0 favours older calls, m < 0 newer ones, 0 the plain mean).
//   adaptive[:alpha] CogACT's adaptive ensemble (Li et al. 2024): w_k = exp(alpha cos(a_new, a_k)),
//                    a_new the newest call's prediction for the tick, so predictions that disagree
//                    with the newest one count less.
// Suffix ",grip=newest": the gripper channel (index 6) is the newest call's, not the mean (a
// grasp or release is then not delayed by older chunks that still hold the old command).
// Ring of `horizon` chunks preallocated at construction: add() and action() never allocate.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

namespace evla::sim {

enum class EnsembleMode { None, Exponential, Adaptive };

struct EnsembleOptions {
  EnsembleMode mode = EnsembleMode::None;
  double m = 0.0;       // act: temporal weight
  double alpha = 0.1;   // adaptive: similarity weight
  bool newest_gripper = false;
  bool enabled() const { return mode != EnsembleMode::None; }
};

// "none" | "act[:m]" | "adaptive[:alpha]", each optionally followed by ",grip=newest" or
// ",grip=mean" (the default). Throws SimError naming the valid forms.
EnsembleOptions parse_ensemble(const std::string& spec);
std::string ensemble_name(const EnsembleOptions& o);

class ActionEnsemble {
 public:
  ActionEnsemble(int horizon, int action_dim, EnsembleOptions opt);
  void reset();
  // The chunk (horizon x action_dim, row-major) predicts the actions of ticks start .. start + H - 1.
  // Starts must not decrease; a chunk older than horizon calls drops out of the ring.
  void add(const float* chunk, int64_t start);
  // The ensembled action of tick t; false when no stored chunk covers t.
  bool action(int64_t tick, float* out) const;
  // How many stored chunks cover tick t.
  int predictions(int64_t tick) const;
  int horizon() const { return H_; }

 private:
  static constexpr int kMaxAction = 16;
  int H_, A_;
  EnsembleOptions opt_;
  std::vector<float> chunks_;    // H_ slots x H_ x A_
  std::vector<int64_t> starts_;  // per slot
  int count_ = 0, next_ = 0;     // stored chunks, slot of the next add
};

}  // namespace evla::sim
