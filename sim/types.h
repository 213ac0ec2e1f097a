// Public value types of the simulation: observation, errors, action/state layout.
#pragma once
#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

namespace evla::sim {

// Thrown for bad options, unknown tasks, unwritable folders. main() prints "evla: error: <what>".
struct SimError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

constexpr int kStateDim = 8;   // [ee_x, ee_y, ee_z, ee_roll, ee_pitch, ee_yaw, gripper_opening, gripper_command]
constexpr int kActionDim = 7;  // [dx, dy, dz, droll, dpitch, dyaw, gripper]
constexpr double kPhysicsDt = 0.002;      // s, fixed ODE step
constexpr int kStepsPerTick = 50;         // physics steps per control tick
constexpr double kControlDt = kPhysicsDt * kStepsPerTick;  // 0.1 s: 10 Hz control
constexpr double kMaxTranslation = 0.05;  // m per action (clamped)
constexpr double kMaxRotation = 0.25;     // rad per action (clamped)

// What a policy sees. Buffers are sized once (Env::make_observation) and reused: Env::observe writes
// into them without allocating.
struct SimObservation {
  std::vector<std::vector<uint8_t>> images;  // per camera (0 = front, 1 = wrist), HxWx3 RGB row-major
  int height = 0, width = 0;
  std::vector<float> state;                  // kStateDim floats
  std::string instruction;                   // lowercase words only
  double time_s = 0;                         // simulated time
};

struct StepResult {
  double wall_seconds = 0;  // measured compute time of the call
  double flops = 0;         // executed FLOPs of the call (0 for the expert)
  // When set (horizon x kActionDim floats, valid until the next call), recordings store this
  // chunk as the call's label instead of the executed one: DAgger, the learner acts and an
  // expert labels the states it visits (eval/labeling_agent.h).
  const float* label = nullptr;
};

}  // namespace evla::sim
