// The six tasks, their variant sets, seeded scene generation, success checks and the Env wrapper that
// a runner drives (world + task + renderer).
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "sim/render.h"
#include "sim/types.h"
#include "sim/world.h"

namespace evla::sim {

enum class TaskId { PickPlace, Stack, OpenDrawer, CloseDrawer, MoveNear, ConveyorPick };
// Perturbed: visual_matching's scenes (same seed, same scene) plus one perturbation per episode
// (Env::perturbation(), docs/SIM.md "Perturbed variant").
enum class Variant { VisualMatching, VariantAggregation, Perturbed };

const std::vector<TaskId>& all_tasks();
std::string task_name(TaskId t);
TaskId parse_task(const std::string& name);  // throws SimError listing the valid names
// "all" or a comma-separated list of task names.
std::vector<TaskId> parse_task_list(const std::string& spec);
std::string variant_name(Variant v);
Variant parse_variant(const std::string& name);
std::string task_instruction(TaskId t);
int task_step_limit(TaskId t);  // control ticks

// Deterministic generator (splitmix64): identical sequences on every platform and standard library.
struct Rng {
  uint64_t s;
  explicit Rng(uint64_t seed) : s(seed * 0x9E3779B97F4A7C15ull + 0x1234567ull) {}
  uint64_t next() {
    uint64_t z = (s += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  }
  double uniform(double a, double b) { return a + (b - a) * double(next() >> 11) * (1.0 / 9007199254740992.0); }
  int integer(int lo, int hi) { return lo + int(next() % uint64_t(hi - lo + 1)); }
};

// Privileged task facts used by the success check and the experts.
struct TaskScene {
  TaskId task = TaskId::PickPlace;
  int target = -1;          // object to move (index into World::objects())
  int reference = -1;       // stack base / move-near reference object
  std::vector<int> keep;    // objects that must stay put (move_near)
  V3 place;                 // plate centre (pick_place, conveyor_pick)
  double plate_radius = 0;
  double plate_top = 0;     // z of the plate surface
  double drawer_start = 0;
};

// The perturbed variant's one event per episode. What and when are drawn at Env::reset from the
// seed (a generator stream of its own); it is applied at the first control tick whose state meets
// the trigger (approach: the TCP within trigger_distance of the target / handle, 3-D, before any
// grasp; carry: the target held, lifted and within trigger_distance of its goal, xy), never once
// the task is complete. Other variants: kind None.
enum class PerturbationKind { None, TargetNudge, GoalNudge, DrawerShift, BeltSpeed };
enum class PerturbationPhase { Approach, Carry };
std::string perturbation_kind_name(PerturbationKind k);   // none, target_nudge, goal_nudge, drawer_shift, belt_speed
std::string perturbation_phase_name(PerturbationPhase p);  // approach, carry

struct Perturbation {
  PerturbationKind kind = PerturbationKind::None;  // planned at reset
  PerturbationPhase phase = PerturbationPhase::Approach;
  double trigger_distance = 0;  // m
  double magnitude = 0;         // m (nudge, drawer shift) or m/s (belt speed change, signed)
  double direction = 0;         // rad, first nudge direction tried (xy)
  // Filled when it happens.
  bool applied = false;
  int tick = -1;           // control tick at whose end it was applied (the state of tick `tick` on is perturbed)
  double time_s = -1;      // simulated time, s
  std::string subject;     // the object's name, "plate", "drawer" or "belt"
  int object = -1;         // World::objects() index of a displaced object, else -1
  V3 displacement;         // m: of the object, plate or drawer handle
  double belt_speed_before = 0, belt_speed_after = 0;  // m/s (belt_speed)
};

struct EnvConfig {
  TaskId task = TaskId::PickPlace;
  Variant variant = Variant::VisualMatching;
  int image_size = 64;
  bool wrist_camera = false;
  bool render = true;  // false: observe() fills state only (images stay as they are)
  WorldOptions world;
};

// Success predicates (modelled on SimplerEnv's): see docs/SIM.md.
bool check_success(const World& w, const TaskScene& sc);

class Env {
 public:
  explicit Env(const EnvConfig& cfg);
  void reset(uint64_t seed);
  SimObservation make_observation() const;  // buffers sized for this config
  void observe(SimObservation& obs);         // renders into obs's buffers, no allocation
  void set_action(const float* a) { world_.set_action(a); }
  // One physics step; in the perturbed variant, at the end of each control tick, the perturbation's
  // trigger is checked and it is applied.
  void step_physics();
  bool success() const { return check_success(world_, scene_); }
  int step_limit() const { return task_step_limit(cfg_.task); }
  double time() const { return world_.time(); }
  World& world() { return world_; }
  const World& world() const { return world_; }
  const TaskScene& scene() const { return scene_; }
  TaskScene& scene() { return scene_; }
  const EnvConfig& config() const { return cfg_; }
  const Camera& front_camera() const { return cam_; }
  const Look& look() const { return look_; }
  Renderer& renderer() { return renderer_; }
  uint64_t seed() const { return seed_; }
  const Perturbation& perturbation() const { return pert_; }

 private:
  void plan_perturbation(uint64_t seed);
  void maybe_perturb();
  bool nudge_ok(int object, V3 to) const;

  EnvConfig cfg_;
  World world_;
  TaskScene scene_;
  Renderer renderer_;
  Camera cam_;
  Look look_;
  std::string instruction_;
  uint64_t seed_ = 0;
  Perturbation pert_;
  StaticMark plate0_, plate1_;  // the plate's static geoms and visuals
};

}  // namespace evla::sim
