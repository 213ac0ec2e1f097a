// Deterministic float math on every x86/ARM machine: no fused multiply-add contraction in this file.
#pragma GCC optimize("fp-contract=off")
#include "sim/tasks.h"

#include <cmath>
#include <tuple>

namespace evla::sim {

namespace {
const float kRed[3] = {0.85f, 0.15f, 0.12f};
const float kGreen[3] = {0.15f, 0.70f, 0.22f};
const float kBlue[3] = {0.15f, 0.30f, 0.85f};
const float kYellow[3] = {0.92f, 0.80f, 0.12f};
const float kPlate[3] = {0.92f, 0.92f, 0.95f};
const float kCabinet[3] = {0.45f, 0.32f, 0.22f};
const float kDrawer[3] = {0.70f, 0.55f, 0.38f};
const float kHandle[3] = {0.75f, 0.75f, 0.80f};
const float kBelt[3] = {0.18f, 0.18f, 0.20f};
constexpr double kCube = 0.04;
constexpr double kPlateRadius = 0.07;
constexpr double kPlateThick = 0.01;

struct TaskInfo {
  TaskId id;
  const char* name;
  const char* instruction;
  int step_limit;
};
const TaskInfo kTasks[] = {
    {TaskId::PickPlace, "pick_place", "put the red cube on the plate", 120},
    {TaskId::Stack, "stack", "stack the red cube on the green cube", 120},
    {TaskId::OpenDrawer, "open_drawer", "open the drawer", 100},
    {TaskId::CloseDrawer, "close_drawer", "close the drawer", 80},
    {TaskId::MoveNear, "move_near", "move the yellow cube near the blue cube", 120},
    {TaskId::ConveyorPick, "conveyor_pick", "pick the red cube from the belt and put it on the plate", 150},
};

// Returns the marks around the plate's geoms and visuals (the perturbed variant moves them).
std::pair<StaticMark, StaticMark> add_plate(World& w, V3 c) {
  const StaticMark m0 = w.static_mark();
  // Collision is a thin square slab; drawn as a disc.
  w.add_static_box({2 * kPlateRadius * 0.9, 2 * kPlateRadius * 0.9, kPlateThick}, Pose{c, M3{}}, kPlate, true);
  w.add_static_visual(Shape::Cylinder, {kPlateRadius, kPlateRadius, kPlateThick + 0.001}, Pose{c, M3{}}, kPlate);
  return {m0, w.static_mark()};
}

double dist_xy(V3 a, V3 b) { return std::hypot(a.x - b.x, a.y - b.y); }

// A box stays "upright" in the sense that matters (resting on a face) when one of its axes is vertical.
bool on_a_face(const Pose& p) {
  return std::fabs(p.r.m[2][0]) > 0.94 || std::fabs(p.r.m[2][1]) > 0.94 || std::fabs(p.r.m[2][2]) > 0.94;
}
}  // namespace

const std::vector<TaskId>& all_tasks() {
  static const std::vector<TaskId> v = {TaskId::PickPlace,   TaskId::Stack,    TaskId::OpenDrawer,
                                        TaskId::CloseDrawer, TaskId::MoveNear, TaskId::ConveyorPick};
  return v;
}
std::string task_name(TaskId t) {
  for (auto& k : kTasks)
    if (k.id == t) return k.name;
  return "?";
}
TaskId parse_task(const std::string& name) {
  std::string list;
  for (auto& k : kTasks) {
    if (name == k.name) return k.id;
    list += std::string(list.empty() ? "" : ", ") + k.name;
  }
  throw SimError("unknown task '" + name + "' (valid: " + list + ", all)");
}

std::vector<TaskId> parse_task_list(const std::string& spec) {
  if (spec == "all") return all_tasks();
  std::vector<TaskId> tasks;
  size_t p = 0;
  while (p <= spec.size()) {
    const size_t q = spec.find(',', p);
    tasks.push_back(parse_task(spec.substr(p, q == std::string::npos ? std::string::npos : q - p)));
    if (q == std::string::npos) break;
    p = q + 1;
  }
  return tasks;
}
std::string variant_name(Variant v) {
  switch (v) {
    case Variant::VisualMatching: return "visual_matching";
    case Variant::VariantAggregation: return "variant_aggregation";
    case Variant::Perturbed: return "perturbed";
  }
  return "?";
}
Variant parse_variant(const std::string& n) {
  if (n == "visual_matching") return Variant::VisualMatching;
  if (n == "variant_aggregation") return Variant::VariantAggregation;
  if (n == "perturbed") return Variant::Perturbed;
  throw SimError("unknown variant '" + n + "' (valid: visual_matching, variant_aggregation, perturbed)");
}
std::string perturbation_kind_name(PerturbationKind k) {
  switch (k) {
    case PerturbationKind::None: return "none";
    case PerturbationKind::TargetNudge: return "target_nudge";
    case PerturbationKind::GoalNudge: return "goal_nudge";
    case PerturbationKind::DrawerShift: return "drawer_shift";
    case PerturbationKind::BeltSpeed: return "belt_speed";
  }
  return "?";
}
std::string perturbation_phase_name(PerturbationPhase p) { return p == PerturbationPhase::Approach ? "approach" : "carry"; }
std::string task_instruction(TaskId t) {
  for (auto& k : kTasks)
    if (k.id == t) return k.instruction;
  return "";
}
int task_step_limit(TaskId t) {
  for (auto& k : kTasks)
    if (k.id == t) return k.step_limit;
  return 100;
}

bool check_success(const World& w, const TaskScene& sc) {
  switch (sc.task) {
    case TaskId::PickPlace:
    case TaskId::ConveyorPick: {
      Pose o = w.object_pose(sc.target);
      double bottom = o.p.z - kCube / 2;
      return !w.holding(sc.target) && dist_xy(o.p, sc.place) < sc.plate_radius - 0.02 &&
             bottom > sc.plate_top - 0.006 && bottom < sc.plate_top + 0.012 && norm(w.object_velocity(sc.target)) < 0.05 &&
             on_a_face(o);
    }
    case TaskId::Stack: {
      Pose a = w.object_pose(sc.target), b = w.object_pose(sc.reference);
      return !w.holding(sc.target) && dist_xy(a.p, b.p) < 0.02 && std::fabs((a.p.z - b.p.z) - kCube) < 0.008 &&
             b.p.z < kCube / 2 + 0.005 && norm(w.object_velocity(sc.target)) < 0.05;
    }
    case TaskId::OpenDrawer:
      return w.drawer_position() >= 0.15;
    case TaskId::CloseDrawer:
      return w.drawer_position() <= 0.02;
    case TaskId::MoveNear: {
      Pose a = w.object_pose(sc.target), b = w.object_pose(sc.reference);
      if (w.holding(sc.target) || dist_xy(a.p, b.p) >= 0.10 || a.p.z > kCube / 2 + 0.01 || !on_a_face(a)) return false;
      if (dist_xy(b.p, w.objects()[sc.reference].start) > 0.03) return false;
      for (int k : sc.keep)
        if (dist_xy(w.object_pose(k).p, w.objects()[k].start) > 0.03) return false;
      return norm(w.object_velocity(sc.target)) < 0.05;
    }
  }
  return false;
}

Env::Env(const EnvConfig& cfg) : cfg_(cfg) {
  if (cfg_.image_size < 16 || cfg_.image_size > kMaxImageSize)
    throw SimError("image size " + std::to_string(cfg_.image_size) + " out of range (16..224)");
  instruction_ = task_instruction(cfg_.task);
}

SimObservation Env::make_observation() const {
  SimObservation o;
  int n = cfg_.wrist_camera ? 2 : 1;
  o.height = o.width = cfg_.image_size;
  o.images.assign(n, std::vector<uint8_t>(size_t(cfg_.image_size) * cfg_.image_size * 3, 0));
  o.state.assign(kStateDim, 0.f);
  o.instruction = instruction_;
  return o;
}

void Env::observe(SimObservation& obs) {
  obs.time_s = world_.time();
  world_.robot_state(obs.state.data());
  if (obs.instruction != instruction_) obs.instruction = instruction_;
  if (!cfg_.render) return;
  const int s = cfg_.image_size;
  renderer_.render(world_, cam_, look_, s, s, obs.images[0].data());
  if (cfg_.wrist_camera && obs.images.size() > 1) renderer_.render(world_, wrist_camera(world_), look_, s, s, obs.images[1].data());
}

void Env::reset(uint64_t seed) {
  seed_ = seed;
  Rng rng(seed * 31 + uint64_t(cfg_.task) * 1000003ull + (cfg_.variant == Variant::VariantAggregation ? 77 : 0));
  world_.begin(Pose{V3{0.40, 0.0, 0.25}, tcp_down_rotation()}, cfg_.world);
  scene_ = TaskScene{};
  scene_.task = cfg_.task;
  plate0_ = plate1_ = StaticMark{};
  std::vector<std::pair<V3, double>> occupied;  // (xy centre, clearance radius)
  auto free_at = [&](V3 p, double r) {
    for (auto& [q, rq] : occupied)
      if (dist_xy(p, q) < r + rq) return false;
    return true;
  };
  auto sample = [&](double x0, double x1, double y0, double y1, double r) {
    for (int k = 0; k < 200; ++k) {
      V3 p{rng.uniform(x0, x1), rng.uniform(y0, y1), 0};
      if (free_at(p, r)) return p;
    }
    return V3{rng.uniform(x0, x1), rng.uniform(y0, y1), 0};
  };
  const double zc = kCube / 2;
  switch (cfg_.task) {
    case TaskId::PickPlace: {
      V3 c = sample(0.40, 0.60, -0.20, 0.20, 0.0);
      occupied.push_back({c, 0.06});
      V3 p = sample(0.38, 0.62, -0.22, 0.22, 0.10);
      occupied.push_back({p, 0.09});
      scene_.target = world_.add_box_object("red cube", {kCube, kCube, kCube}, {c.x, c.y, zc}, rng.uniform(-0.6, 0.6),
                                            kRed, 0.1);
      scene_.place = {p.x, p.y, kPlateThick / 2};
      scene_.plate_radius = kPlateRadius;
      scene_.plate_top = kPlateThick;
      std::tie(plate0_, plate1_) = add_plate(world_, scene_.place);
      break;
    }
    case TaskId::Stack: {
      V3 b = sample(0.40, 0.60, -0.20, 0.20, 0.0);
      occupied.push_back({b, 0.05});
      V3 a = sample(0.40, 0.60, -0.20, 0.20, 0.08);
      occupied.push_back({a, 0.05});
      scene_.target = world_.add_box_object("red cube", {kCube, kCube, kCube}, {a.x, a.y, zc}, rng.uniform(-0.6, 0.6),
                                            kRed, 0.1);
      scene_.reference = world_.add_box_object("green cube", {kCube, kCube, kCube}, {b.x, b.y, zc},
                                               rng.uniform(-0.6, 0.6), kGreen, 0.1);
      break;
    }
    case TaskId::OpenDrawer:
    case TaskId::CloseDrawer: {
      double fx = rng.uniform(0.60, 0.64), cy = rng.uniform(-0.12, 0.12);
      double q0 = cfg_.task == TaskId::CloseDrawer ? rng.uniform(0.14, 0.20) : 0.0;
      world_.add_drawer(fx, cy, q0, kCabinet, kDrawer, kHandle);
      scene_.drawer_start = q0;
      occupied.push_back({V3{fx + 0.1, cy, 0}, 0.30});
      occupied.push_back({V3{fx - 0.15, cy, 0}, 0.20});
      break;
    }
    case TaskId::MoveNear: {
      V3 b = sample(0.42, 0.60, -0.18, 0.18, 0.0);
      occupied.push_back({b, 0.05});
      V3 a = sample(0.40, 0.62, -0.22, 0.22, 0.12);
      while (dist_xy(a, b) < 0.17) a = sample(0.38, 0.62, -0.24, 0.24, 0.12);
      occupied.push_back({a, 0.05});
      V3 c = sample(0.38, 0.62, -0.24, 0.24, 0.10);
      occupied.push_back({c, 0.05});
      scene_.target = world_.add_box_object("yellow cube", {kCube, kCube, kCube}, {a.x, a.y, zc},
                                            rng.uniform(-0.6, 0.6), kYellow, 0.1);
      scene_.reference = world_.add_box_object("blue cube", {kCube, kCube, kCube}, {b.x, b.y, zc},
                                               rng.uniform(-0.6, 0.6), kBlue, 0.1);
      int k = world_.add_box_object("green cube", {kCube, kCube, kCube}, {c.x, c.y, zc}, rng.uniform(-0.6, 0.6),
                                    kGreen, 0.1);
      scene_.keep.push_back(k);
      break;
    }
    case TaskId::ConveyorPick: {
      double bx = rng.uniform(0.48, 0.53), speed = rng.uniform(0.03, 0.05);
      V3 bc{bx, 0.0, 0.01};
      world_.add_belt(bc, {0.16, 0.90, 0.02}, {0, 1, 0}, speed, kBelt);
      double y0 = rng.uniform(-0.34, -0.28);
      scene_.target = world_.add_box_object("red cube", {kCube, kCube, kCube}, {bx, y0, 0.02 + zc + 0.001},
                                            rng.uniform(-0.4, 0.4), kRed, 0.1);
      world_.add_box_object("blue cube", {kCube, kCube, kCube}, {bx, y0 - rng.uniform(0.14, 0.18), 0.02 + zc + 0.001},
                            rng.uniform(-0.4, 0.4), kBlue, 0.1);
      V3 p{rng.uniform(0.30, 0.34), rng.uniform(-0.05, 0.15), kPlateThick / 2};
      scene_.place = p;
      scene_.plate_radius = kPlateRadius;
      scene_.plate_top = kPlateThick;
      std::tie(plate0_, plate1_) = add_plate(world_, p);
      occupied.push_back({V3{bx, 0, 0}, 0.15});
      occupied.push_back({p, 0.12});
      break;
    }
  }

  // Look and camera.
  look_ = Look{};
  cam_ = Camera{};
  if (cfg_.variant == Variant::VariantAggregation) {
    for (int k = 0; k < 3; ++k) {
      look_.bg_top[k] = float(rng.uniform(0.3, 0.95));
      look_.bg_bottom[k] = float(rng.uniform(0.2, 0.8));
      look_.tint[k] = float(rng.uniform(0.85, 1.15));
    }
    look_.light_dir = normalized(V3{rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), 1.0});
    look_.ambient = float(rng.uniform(0.3, 0.5));
    look_.diffuse = float(rng.uniform(0.5, 0.75));
    cam_.eye = cam_.eye + V3{rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03)};
    cam_.target = cam_.target + V3{rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0};
    cam_.fov_y_deg += rng.uniform(-3, 3);
    // Distractors: small boxes of neutral colours away from the task's objects and paths.
    int n = rng.integer(1, 3);
    const float pal[4][3] = {{0.6f, 0.2f, 0.7f}, {0.95f, 0.55f, 0.1f}, {0.3f, 0.8f, 0.8f}, {0.5f, 0.5f, 0.5f}};
    for (auto& o : world_.objects()) occupied.push_back({o.start, 0.08});
    for (int i = 0; i < n; ++i) {
      V3 p{};
      bool ok = false;
      for (int k = 0; k < 100 && !ok; ++k) {
        p = V3{rng.uniform(0.30, 0.70), rng.uniform(-0.35, 0.35), 0};
        ok = free_at(p, 0.06);
      }
      if (!ok) continue;
      occupied.push_back({p, 0.04});
      double s = rng.uniform(0.025, 0.035);
      world_.add_box_object("distractor", {s, s, s}, {p.x, p.y, s / 2}, rng.uniform(-0.7, 0.7),
                            pal[rng.integer(0, 3)], 0.08);
    }
  }
  renderer_.build(world_);
  plan_perturbation(seed);
}

// ---- perturbed variant (docs/SIM.md "Perturbed variant") ----

namespace {
// Nudge candidates: the drawn direction first, then turned by these (deterministic order).
const double kTurns[16] = {0,           M_PI / 4,      -M_PI / 4,     M_PI / 2,     -M_PI / 2,     3 * M_PI / 4,
                           -3 * M_PI / 4, M_PI,        M_PI / 8,      -M_PI / 8,    3 * M_PI / 8,  -3 * M_PI / 8,
                           5 * M_PI / 8,  -5 * M_PI / 8, 7 * M_PI / 8, -7 * M_PI / 8};
// Trigger and magnitude bands (m; m/s for the belt).
constexpr double kApproachLo = 0.12, kApproachHi = 0.17;  // TCP to target / handle, 3-D
constexpr double kLiftedZ = 0.07;                         // carried: target centre above this
}  // namespace

void Env::plan_perturbation(uint64_t seed) {
  pert_ = Perturbation{};
  if (cfg_.variant != Variant::Perturbed) return;
  // A stream of its own: the scene above is visual_matching's for the same seed.
  Rng pr(seed * 31 + uint64_t(cfg_.task) * 1000003ull + 0x5EED0000ull);
  const bool carry = pr.integer(0, 1) == 1;
  const double u_trig = pr.uniform(0, 1), u_mag = pr.uniform(0, 1);
  pert_.direction = pr.uniform(-M_PI, M_PI);
  const bool belt_stop = pr.integer(0, 1) == 1;
  auto band = [](double u, double lo, double hi) { return lo + (hi - lo) * u; };
  Perturbation& p = pert_;
  p.phase = carry ? PerturbationPhase::Carry : PerturbationPhase::Approach;
  p.trigger_distance = band(u_trig, kApproachLo, kApproachHi);
  switch (cfg_.task) {
    case TaskId::PickPlace:
    case TaskId::Stack:
    case TaskId::MoveNear:
      if (!carry) {
        p.kind = PerturbationKind::TargetNudge;
        p.magnitude = band(u_mag, 0.04, 0.06);
      } else {
        p.kind = PerturbationKind::GoalNudge;
        if (cfg_.task == TaskId::PickPlace) p.trigger_distance = band(u_trig, 0.09, 0.14);
        if (cfg_.task == TaskId::Stack) p.trigger_distance = band(u_trig, 0.09, 0.12);
        if (cfg_.task == TaskId::MoveNear) p.trigger_distance = band(u_trig, 0.13, 0.16);
        p.magnitude = cfg_.task == TaskId::Stack ? band(u_mag, 0.04, 0.06) : band(u_mag, 0.05, 0.07);
        // move_near: the reference is pushed away from the carried cube (within +-30 deg).
        if (cfg_.task == TaskId::MoveNear) p.direction = band(u_trig, -M_PI / 6, M_PI / 6);
      }
      break;
    case TaskId::OpenDrawer:
    case TaskId::CloseDrawer:
      // Approach only: while the handle is held the drawer moves with the hand.
      p.phase = PerturbationPhase::Approach;
      p.kind = PerturbationKind::DrawerShift;
      p.magnitude = band(u_mag, 0.04, 0.07);
      break;
    case TaskId::ConveyorPick:
      if (!carry) {
        p.kind = PerturbationKind::BeltSpeed;
        p.magnitude = belt_stop ? -world_.belt().speed : band(u_mag, 0.035, 0.05);
      } else {
        p.kind = PerturbationKind::GoalNudge;
        p.trigger_distance = band(u_trig, 0.09, 0.13);
        p.magnitude = band(u_mag, 0.05, 0.07);
      }
      break;
  }
}

// Is `to` a valid place for object `object` (-1: the plate) after a nudge: on the table inside the
// workspace, clear of the other resting objects and of a low gripper, and not completing the task.
bool Env::nudge_ok(int object, V3 to) const {
  const World& w = world_;
  const bool plate = object < 0;
  double x0 = 0.33, x1 = 0.67;
  if (plate && w.belt().geom) {
    x0 = 0.30;  // nearer the base the arm tracks the carry poorly
    x1 = w.belt().centre.x - w.belt().size.x / 2 - kPlateRadius - 0.01;
  }
  if (to.x < x0 || to.x > x1 || std::fabs(to.y) > 0.30) return false;
  for (int k = 0; k < int(w.objects().size()); ++k) {
    if (k == object || w.holding(k)) continue;
    if (dist_xy(w.object_pose(k).p, to) < (plate ? kPlateRadius + 0.04 : 0.07)) return false;
  }
  const Pose tcp = w.tcp_pose();
  if (!plate && tcp.p.z < 0.10 && dist_xy(tcp.p, to) < 0.08) return false;
  if (!plate && scene_.plate_radius > 0 && dist_xy(to, scene_.place) < kPlateRadius + 0.05) return false;
  if (cfg_.task == TaskId::MoveNear) {
    // The yellow cube stays > 12 cm from the blue one (not a success by the nudge, nor under the carried cube).
    const int other = object == scene_.target ? scene_.reference : scene_.target;
    if (dist_xy(w.object_pose(other).p, to) < 0.12) return false;
  }
  return true;
}

void Env::step_physics() {
  world_.step();
  if (pert_.kind != PerturbationKind::None && !pert_.applied && world_.physics_steps() % kStepsPerTick == 0)
    maybe_perturb();
}

void Env::maybe_perturb() {
  Perturbation& p = pert_;
  const World& w = world_;
  if (check_success(w, scene_)) return;  // never once the task is complete
  const Pose tcp = w.tcp_pose();
  // Trigger.
  if (p.phase == PerturbationPhase::Approach) {
    if (w.held_body()) return;
    const V3 at = w.has_drawer() ? w.drawer_handle() : w.object_pose(scene_.target).p;
    if (norm(tcp.p - at) > p.trigger_distance) return;
  } else {
    if (!w.holding(scene_.target)) return;
    const V3 o = w.object_pose(scene_.target).p;
    if (o.z < kLiftedZ) return;
    const V3 goal = scene_.reference >= 0 ? w.object_pose(scene_.reference).p : scene_.place;
    if (dist_xy(o, goal) > p.trigger_distance) return;
  }
  // Apply.
  V3 d{};
  switch (p.kind) {
    case PerturbationKind::None:
      return;
    case PerturbationKind::TargetNudge:
    case PerturbationKind::GoalNudge: {
      const bool goal = p.kind == PerturbationKind::GoalNudge;
      const int obj = goal ? scene_.reference : scene_.target;  // -1: the plate
      const V3 from = obj >= 0 ? w.object_pose(obj).p : scene_.place;
      double base = p.direction;
      if (goal && cfg_.task == TaskId::MoveNear) {
        const V3 o = w.object_pose(scene_.target).p;
        base += std::atan2(from.y - o.y, from.x - o.x);  // away from the carried cube
      }
      bool found = false;
      for (double m : {p.magnitude, 0.04}) {
        for (double turn : kTurns) {
          if (goal && cfg_.task == TaskId::MoveNear && std::fabs(turn) > M_PI / 4) continue;
          const V3 c{m * std::cos(base + turn), m * std::sin(base + turn), 0};
          if (nudge_ok(obj, from + c)) {
            d = c;
            found = true;
            break;
          }
        }
        if (found) break;
      }
      if (!found) return;  // no valid place in this state: try again at the next tick
      if (obj >= 0) {
        world_.displace_object(obj, d);
        p.subject = w.objects()[size_t(obj)].name;
        p.object = obj;
      } else {
        world_.translate_statics(plate0_, plate1_, d);
        scene_.place = scene_.place + d;
        p.subject = "plate";
      }
      break;
    }
    case PerturbationKind::DrawerShift: {
      const double q = w.drawer_position();
      const double dq = cfg_.task == TaskId::OpenDrawer ? p.magnitude : -p.magnitude;  // pulled open / pushed back
      const V3 h0 = w.drawer_handle();
      world_.set_drawer_position(q + dq);
      d = w.drawer_handle() - h0;
      p.subject = "drawer";
      break;
    }
    case PerturbationKind::BeltSpeed:
      p.belt_speed_before = w.belt().speed;
      p.belt_speed_after = std::max(0.0, w.belt().speed + p.magnitude);
      world_.set_belt_speed(p.belt_speed_after);
      p.subject = "belt";
      break;
  }
  p.displacement = d;
  p.applied = true;
  p.tick = int(w.physics_steps() / kStepsPerTick);
  p.time_s = w.time();
}

}  // namespace evla::sim
