// Scheduler signals xi_t = [rho, v_grip, v_trans, v_rot, p] (docs/SCHEDULER.md, "Signals"), and
// ours: the image change of camera 0 and of the other cameras since the anchor frame
// (scheduler/image_change.h), the age of the cached backbone, and how much the last fresh plan
// corrected the executed one (scheduler/plan_change.h), and a code of the instruction.
#pragma once
#include <cmath>
#include <cstdint>
#include <span>


namespace evla::sched {

struct Signals {
  float rho = 1.f;      // CKA(H_t, H_tau) of the LLM layer-0 output
  float v_grip = 0.f;   // gripper opening speed / grip_ref
  float v_trans = 0.f;  // end-effector translation speed / trans_ref
  float v_rot = 0.f;    // end-effector rotation speed / rot_ref
  float progress = 0.f; // t / T_max
  float img_front = 0.f;  // largest per-patch change of camera 0 since the anchor frame, 0..1
  float img_wrist = 0.f;  // the same, largest over the other cameras (the wrist camera)
  // Steps since the last full backbone (lB = 0) before this one, / 4 (the longest reuse window):
  // 0 when the previous step computed it. What a periodic refresh (stride-K) keys on.
  float age = 0.f;
  float plan_trans = 0.f;  // the last fresh plan's path correction / 0.01 m
  float plan_grip = 0.f;   // its largest gripper-target correction, 0..1
  float task[4] = {0.f, 0.f, 0.f, 0.f};  // the instruction's code (scheduler/instruction_code.h)
  bool finite() const {
    return std::isfinite(rho) && std::isfinite(v_grip) && std::isfinite(v_trans) &&
           std::isfinite(v_rot) && std::isfinite(progress) && std::isfinite(img_front) &&
           std::isfinite(img_wrist) && std::isfinite(age) && std::isfinite(plan_trans) &&
           std::isfinite(plan_grip) && std::isfinite(task[0]) && std::isfinite(task[1]) && std::isfinite(task[2]) &&
           std::isfinite(task[3]);
  }
  static constexpr int kSize = 14;
  void to_array(float* out) const {
    out[0] = rho; out[1] = v_grip; out[2] = v_trans; out[3] = v_rot; out[4] = progress;
    out[5] = img_front; out[6] = img_wrist; out[7] = age; out[8] = plan_trans; out[9] = plan_grip;
    for (int d = 0; d < 4; ++d) out[10 + d] = task[d];
  }
};

// Where the speeds come from in the robot state (sim/ layout: docs/SIM.md) and the constants
// that normalise them: per control step, a value of 1 means "moving at the reference speed".
struct MotionLayout {
  int pos = 0;    // ee x, y, z
  int rot = 3;    // ee roll, pitch, yaw (radians)
  int grip = 6;   // gripper opening, 0..1
  float trans_ref = 0.02f;  // metres per control step
  float rot_ref = 0.05f;    // radians per control step
  float grip_ref = 0.1f;    // opening fraction per control step
};

// Speeds from consecutive robot states (finite differences, angles wrapped to (-pi, pi]).
class MotionSignals {
 public:
  explicit MotionSignals(MotionLayout layout = {}) : layout_(layout) {}
  void reset() { have_prev_ = false; }
  // Returns false if the state is too short for the layout.
  bool update(std::span<const float> state, Signals& out);

 private:
  MotionLayout layout_;
  float prev_[8] = {};
  bool have_prev_ = false;
};

}  // namespace evla::sched
