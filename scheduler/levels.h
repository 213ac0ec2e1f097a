// The two compute ladders of ElegantVLA (docs/ARCHITECTURE.md, "The two ladders"): backbone
// level lB in 0..4, head level lH in 0..2, their action masks, and what each level reuses.
#pragma once
#include <array>
#include <cstdint>

namespace evla::sched {

constexpr int kBackboneLevels = 5;
constexpr int kHeadLevels = 3;

struct Decision {
  int backbone = 0;  // lB
  int head = 0;      // lH
};

struct ActionMask {
  std::array<bool, kBackboneLevels> backbone{true, true, true, true, true};
  std::array<bool, kHeadLevels> head{true, true, true};
  bool backbone_valid(int l) const { return l >= 0 && l < kBackboneLevels && backbone[l]; }
  bool head_valid(int l) const { return l >= 0 && l < kHeadLevels && head[l]; }
  static ActionMask only(int lb, int lh) {
    ActionMask m;
    m.backbone.fill(false);
    m.head.fill(false);
    m.backbone[lb] = true;
    m.head[lh] = true;
    return m;
  }
};

// R(lH): is refinement step m (of M) reused from the cache at head level lH?
//   0: none; 1: 1..M-2 (first and last fresh); 2: 1..M-1 (only the first fresh).
inline bool head_step_reused(int head_level, int m, int M) {
  if (head_level == 1) return m >= 1 && m <= M - 2;
  if (head_level == 2) return m >= 1 && m <= M - 1;
  return false;
}

// Backbone level j >= 2 reuses z_bar for j - 1 consecutive control steps (this one included).
inline int reuse_window(int backbone_level) { return backbone_level >= 2 ? backbone_level - 1 : 0; }

// k(lB) of the stage-1 reward: the temporal reuse horizon the level introduces.
inline int reuse_horizon(int backbone_level) { return reuse_window(backbone_level); }

}  // namespace evla::sched
