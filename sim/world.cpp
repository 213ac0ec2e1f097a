// Deterministic float math on every x86/ARM machine: no fused multiply-add contraction in this file.
#pragma GCC optimize("fp-contract=off")
#include "sim/world.h"

#include <mutex>
#include <string>

namespace evla::sim {

namespace {
enum : unsigned long { kCatRobot = 1, kCatStatic = 2, kCatObject = 4, kCatDrawer = 8, kCatBelt = 16 };
constexpr double kFingerTravel = 0.04;   // per finger, m
constexpr double kFingerThick = 0.012;   // along the closing axis
constexpr double kFingerWidth = 0.02;
constexpr double kFingerLen = 0.05;
constexpr double kJointKp = 50.0;        // 1/s position servo gain
constexpr double kJointFMax = 200.0;     // N m
constexpr double kFingerKp = 20.0;
constexpr double kFingerVMax = 0.15;     // m/s
constexpr double kFingerFMax = 40.0;     // N
constexpr double kWindup = 0.04;
constexpr int kIkEvery = 2;              // physics steps per IK iteration         // m: commanded pose kept within this of the actual TCP

void ode_init_once() {
  static std::once_flag once;
  std::call_once(once, [] { dInitODE2(0); });
  dAllocateODEDataForThread(dAllocateMaskAll);
}

void to_ode(const M3& r, dMatrix3 R) {
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) R[i * 4 + j] = r.m[i][j];
    R[i * 4 + 3] = 0;
  }
}
M3 from_ode(const dReal* R) {
  M3 r;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r.m[i][j] = R[i * 4 + j];
  return r;
}

void near_cb(void* data, dGeomID a, dGeomID b) { static_cast<World*>(data)->near(a, b); }

// Rotation whose z axis is `dir`.
M3 frame_z(V3 dir) {
  V3 z = normalized(dir);
  V3 t = std::fabs(z.x) < 0.9 ? V3{1, 0, 0} : V3{0, 1, 0};
  V3 x = normalized(cross(t, z));
  return from_columns(x, cross(z, x), z);
}
}  // namespace

World::World() { ode_init_once(); }
World::~World() { destroy(); }

void World::destroy() {
  if (contacts_) dJointGroupDestroy(contacts_);
  if (space_) dSpaceDestroy(space_);
  if (world_) dWorldDestroy(world_);
  contacts_ = nullptr;
  space_ = nullptr;
  world_ = nullptr;
  objects_.clear();
  visuals_.clear();
  static_geoms_.clear();
  handle_geoms_.clear();
  drawer_ = DrawerInfo{};
  belt_ = BeltInfo{};
  held_ = nullptr;
  hold_joint_ = nullptr;
  finger_touch_ = {};
}

void World::begin(const Pose& tcp_start, const WorldOptions& opt) {
  ode_init_once();
  destroy();
  opt_ = opt;
  dRandSetSeed(12345);  // ODE's constraint reordering uses this generator: fixed for determinism
  world_ = dWorldCreate();
  dWorldSetGravity(world_, 0, 0, -9.81);
  dWorldSetERP(world_, 0.2);
  dWorldSetCFM(world_, 1e-6);
  dWorldSetQuickStepNumIterations(world_, 10);
  dWorldSetContactSurfaceLayer(world_, 0.0005);
  dWorldSetContactMaxCorrectingVel(world_, 0.5);
  space_ = dSimpleSpaceCreate(nullptr);  // deterministic pair order
  contacts_ = dJointGroupCreate(0);
  steps_ = 0;

  // Table: top surface at z = 0.
  const float table_rgb[3] = {0.55f, 0.42f, 0.30f};
  add_static_box({1.6, 1.4, 0.1}, Pose{{0.5, 0, -0.05}, M3{}}, table_rgb, true);
  // Robot base pedestal (visual only).
  const float base_rgb[3] = {0.85f, 0.85f, 0.88f};
  add_static_visual(Shape::Cylinder, {0.07, 0.07, 0.333}, Pose{{0, 0, 0.1665}, M3{}}, base_rgb);

  // Arm start configuration from IK, from the Franka ready pose.
  Joints q = {0, -M_PI / 4, 0, -3 * M_PI / 4, 0, M_PI / 2, M_PI / 4};
  q_rest_ = q;
  IkOptions io;
  io.nullspace_gain = 0.02;
  ik_solve(q, tcp_start, q_rest_, 200, io);
  q_rest_ = q;
  build_arm(q);
  q_target_ = q;
  cmd_ = fk_tcp(q);
  grip_cmd_ = 1.0;
  action_steps_left_ = 0;
}

void World::add_visual_on(dBodyID body, Shape s, V3 size, const Pose& world_pose, const float rgb[3], bool robot) {
  Visual v;
  v.shape = s;
  v.size = size;
  v.rgb[0] = rgb[0];
  v.rgb[1] = rgb[1];
  v.rgb[2] = rgb[2];
  v.body = body;
  v.local = body ? inverse(body_pose(body)) * world_pose : world_pose;
  v.on_robot = robot;
  visuals_.push_back(v);
}

void World::build_arm(const Joints& q) {
  Pose f[9];
  fk_frames(q, f);
  q0_ = q;
  link7_to_tcp_ = inverse(f[6]) * f[8];
  const float arm_rgb[3] = {0.92f, 0.92f, 0.94f};
  const float joint_rgb[3] = {0.25f, 0.25f, 0.28f};
  for (int i = 0; i < 7; ++i) {
    dBodyID b = dBodyCreate(world_);
    dBodySetPosition(b, f[i].p.x, f[i].p.y, f[i].p.z);
    dMatrix3 R;
    to_ode(f[i].r, R);
    dBodySetRotation(b, R);
    dMass m;
    dMassSetBoxTotal(&m, i == 6 ? 1.0 : 2.0, 0.1, 0.1, 0.1);
    dBodySetMass(b, m.mass > 0 ? &m : &m);
    dBodySetGravityMode(b, 0);  // gravity-compensated arm (as the real FR3 controller does)
    links_[i] = b;
    dJointID h = dJointCreateHinge(world_, nullptr);
    dJointAttach(h, b, i == 0 ? nullptr : links_[i - 1]);
    dJointSetHingeAnchor(h, f[i].p.x, f[i].p.y, f[i].p.z);
    V3 ax = f[i].r.col(2);
    dJointSetHingeAxis(h, ax.x, ax.y, ax.z);
    dJointSetHingeParam(h, dParamFMax, kJointFMax);
    dJointSetHingeParam(h, dParamVel, 0);
    hinges_[i] = h;
    // Visuals: a joint sphere and a cylinder to the next joint origin (or the flange).
    add_visual_on(b, Shape::Sphere, {0.055, 0.055, 0.055}, Pose{f[i].p, M3{}}, joint_rgb, true);
    V3 a = f[i].p, c = f[i + 1].p;
    if (norm(c - a) > 1e-3)
      add_visual_on(b, Shape::Cylinder, {0.045, 0.045, norm(c - a)}, Pose{(a + c) * 0.5, frame_z(c - a)}, arm_rgb,
                    true);
  }
  // Hand on link 7: a short cylinder flange->palm and the palm box (which collides).
  const Pose& tcp = f[8];
  V3 zt = tcp.r.col(2), yt = tcp.r.col(1);
  dBodyID l7 = links_[6];
  V3 palm_c = tcp.p - zt * 0.065;
  add_visual_on(l7, Shape::Cylinder, {0.035, 0.035, norm(palm_c - f[7].p)}, Pose{(palm_c + f[7].p) * 0.5, tcp.r},
                arm_rgb, true);
  const float hand_rgb[3] = {0.30f, 0.30f, 0.33f};
  palm_ = dCreateBox(space_, 0.05, 0.08, 0.04);
  dGeomSetBody(palm_, l7);
  dGeomSetOffsetWorldPosition(palm_, palm_c.x, palm_c.y, palm_c.z);
  {
    dMatrix3 R;
    to_ode(tcp.r, R);
    dGeomSetOffsetWorldRotation(palm_, R);
  }
  dGeomSetCategoryBits(palm_, kCatRobot);
  dGeomSetCollideBits(palm_, kCatStatic | kCatObject | kCatDrawer | kCatBelt);
  add_visual_on(l7, Shape::Box, {0.05, 0.08, 0.04}, Pose{palm_c, tcp.r}, hand_rgb, true);
  // Fingers: side 0 at +y_tcp, side 1 at -y_tcp, sliding inward.
  const float finger_rgb[3] = {0.15f, 0.15f, 0.17f};
  for (int s = 0; s < 2; ++s) {
    double sign = s == 0 ? 1 : -1;
    V3 c = tcp.p + yt * (sign * (kFingerTravel + kFingerThick / 2)) - zt * 0.02;
    dBodyID fb = dBodyCreate(world_);
    dBodySetPosition(fb, c.x, c.y, c.z);
    dMatrix3 R;
    to_ode(tcp.r, R);
    dBodySetRotation(fb, R);
    dMass m;
    dMassSetBoxTotal(&m, 0.1, kFingerWidth, kFingerThick, kFingerLen);
    dBodySetMass(fb, &m);
    dBodySetGravityMode(fb, 0);
    dGeomID g = dCreateBox(space_, kFingerWidth, kFingerThick, kFingerLen);
    dGeomSetBody(g, fb);
    dGeomSetCategoryBits(g, kCatRobot);
    dGeomSetCollideBits(g, kCatStatic | kCatObject | kCatDrawer | kCatBelt);
    dJointID sl = dJointCreateSlider(world_, nullptr);
    dJointAttach(sl, fb, l7);
    V3 inward = yt * (-sign);
    dJointSetSliderAxis(sl, inward.x, inward.y, inward.z);
    dJointSetSliderParam(sl, dParamLoStop, 0.0);
    dJointSetSliderParam(sl, dParamHiStop, kFingerTravel);
    dJointSetSliderParam(sl, dParamFMax, kFingerFMax);
    fingers_[s] = fb;
    finger_sliders_[s] = sl;
    finger_geoms_[s] = g;
    add_visual_on(fb, Shape::Box, {kFingerWidth, kFingerThick, kFingerLen}, Pose{c, tcp.r}, finger_rgb, true);
  }
}

int World::add_box_object(const std::string& name, V3 size, V3 pos, double yaw, const float rgb[3], double mass) {
  Object o;
  o.name = name;
  o.size = size;
  o.start = pos;
  o.body = dBodyCreate(world_);
  dBodySetPosition(o.body, pos.x, pos.y, pos.z);
  dMatrix3 R;
  to_ode(rot_z(yaw), R);
  dBodySetRotation(o.body, R);
  dMass m;
  dMassSetBoxTotal(&m, mass, size.x, size.y, size.z);
  dBodySetMass(o.body, &m);
  dBodySetAutoDisableFlag(o.body, 0);
  o.geom = dCreateBox(space_, size.x, size.y, size.z);
  dGeomSetBody(o.geom, o.body);
  dGeomSetCategoryBits(o.geom, kCatObject);
  dGeomSetCollideBits(o.geom, ~0ul);
  objects_.push_back(o);
  add_visual_on(o.body, Shape::Box, size, Pose{pos, rot_z(yaw)}, rgb, false);
  return static_cast<int>(objects_.size()) - 1;
}

void World::add_static_box(V3 size, const Pose& pose, const float rgb[3], bool collide) {
  if (collide) {
    dGeomID g = dCreateBox(space_, size.x, size.y, size.z);
    dGeomSetPosition(g, pose.p.x, pose.p.y, pose.p.z);
    dMatrix3 R;
    to_ode(pose.r, R);
    dGeomSetRotation(g, R);
    dGeomSetCategoryBits(g, kCatStatic);
    dGeomSetCollideBits(g, kCatRobot | kCatObject);
    static_geoms_.push_back(g);
  }
  add_visual_on(nullptr, Shape::Box, size, pose, rgb, false);
}

void World::add_static_visual(Shape shape, V3 size, const Pose& pose, const float rgb[3]) {
  add_visual_on(nullptr, shape, size, pose, rgb, false);
}

void World::add_drawer(double front_x, double cy, double open_q, const float body_rgb[3], const float drawer_rgb[3],
                       const float handle_rgb[3]) {
  // Cabinet (static): floor slab, top, two sides, back. The drawer box lives inside, 0.30 deep.
  const double depth = 0.32, width = 0.34, h_drawer = 0.10, z0 = 0.01;
  const double xc = front_x + depth / 2;
  add_static_box({depth, width + 0.04, z0}, Pose{{xc, cy, z0 / 2}, M3{}}, body_rgb, true);
  add_static_box({depth, width + 0.04, 0.03}, Pose{{xc, cy, z0 + h_drawer + 0.015}, M3{}}, body_rgb, true);
  add_static_box({depth, 0.02, h_drawer}, Pose{{xc, cy + width / 2 + 0.01, z0 + h_drawer / 2}, M3{}}, body_rgb, true);
  add_static_box({depth, 0.02, h_drawer}, Pose{{xc, cy - width / 2 - 0.01, z0 + h_drawer / 2}, M3{}}, body_rgb, true);
  add_static_box({0.02, width, h_drawer}, Pose{{front_x + depth - 0.01, cy, z0 + h_drawer / 2}, M3{}}, body_rgb, true);

  // Drawer body: front panel + tray, handle bar on two posts, 0.07 m in front of the panel.
  DrawerInfo d;
  d.body = dBodyCreate(world_);
  V3 bc{front_x + 0.15, cy, z0 + h_drawer / 2};
  dBodySetPosition(d.body, bc.x, bc.y, bc.z);
  dMass m;
  dMassSetBoxTotal(&m, 1.0, 0.3, width - 0.01, h_drawer);
  dBodySetMass(d.body, &m);
  dBodySetAutoDisableFlag(d.body, 0);
  auto geom_on = [&](V3 size, V3 c, bool handle) {
    dGeomID g = dCreateBox(space_, size.x, size.y, size.z);
    dGeomSetBody(g, d.body);
    dGeomSetOffsetWorldPosition(g, c.x, c.y, c.z);
    dGeomSetCategoryBits(g, kCatDrawer);
    dGeomSetCollideBits(g, kCatRobot | kCatObject);
    if (handle) handle_geoms_.push_back(g);
  };
  const double zh = z0 + h_drawer / 2;
  V3 front_c{front_x + 0.01, cy, zh};
  geom_on({0.02, width - 0.01, h_drawer - 0.005}, front_c, false);
  add_visual_on(d.body, Shape::Box, {0.02, width - 0.01, h_drawer - 0.005}, Pose{front_c, M3{}}, drawer_rgb, false);
  // tray bottom and sides (visual only: the tray never meets the robot)
  add_visual_on(d.body, Shape::Box, {0.28, width - 0.02, 0.01}, Pose{{front_x + 0.16, cy, z0 + 0.01}, M3{}},
                drawer_rgb, false);
  add_visual_on(d.body, Shape::Box, {0.28, 0.01, 0.06}, Pose{{front_x + 0.16, cy + width / 2 - 0.015, z0 + 0.04}, M3{}},
                drawer_rgb, false);
  add_visual_on(d.body, Shape::Box, {0.28, 0.01, 0.06}, Pose{{front_x + 0.16, cy - width / 2 + 0.015, z0 + 0.04}, M3{}},
                drawer_rgb, false);
  V3 bar{front_x - 0.07, cy, zh};
  geom_on({0.015, 0.14, 0.015}, bar, true);
  add_visual_on(d.body, Shape::Box, {0.015, 0.14, 0.015}, Pose{bar, M3{}}, handle_rgb, false);
  for (double sy : {-0.0625, 0.0625}) {
    V3 pc{front_x - 0.035, cy + sy, zh};
    geom_on({0.07, 0.015, 0.015}, pc, true);
    add_visual_on(d.body, Shape::Box, {0.07, 0.015, 0.015}, Pose{pc, M3{}}, handle_rgb, false);
  }
  d.handle0 = bar;
  d.slider = dJointCreateSlider(world_, nullptr);
  dJointAttach(d.slider, d.body, nullptr);
  dJointSetSliderAxis(d.slider, -1, 0, 0);
  dJointSetSliderParam(d.slider, dParamLoStop, 0.0);
  dJointSetSliderParam(d.slider, dParamHiStop, d.travel);
  dJointSetSliderParam(d.slider, dParamVel, 0.0);
  dJointSetSliderParam(d.slider, dParamFMax, 2.0);  // sliding friction
  drawer_ = d;
  if (open_q > 0) set_drawer_position(open_q);
}

void World::add_belt(V3 centre, V3 size, V3 dir, double speed, const float rgb[3]) {
  belt_.geom = dCreateBox(space_, size.x, size.y, size.z);
  dGeomSetPosition(belt_.geom, centre.x, centre.y, centre.z);
  dGeomSetCategoryBits(belt_.geom, kCatBelt);
  dGeomSetCollideBits(belt_.geom, kCatRobot | kCatObject);
  belt_.dir = normalized(dir);
  belt_.speed = speed;
  belt_.centre = centre;
  belt_.size = size;
  add_visual_on(nullptr, Shape::Box, size, Pose{centre, M3{}}, rgb, false);
  // Rollers at both ends for looks.
  const float roller[3] = {0.2f, 0.2f, 0.2f};
  for (double s : {-0.5, 0.5}) {
    V3 c = centre + belt_.dir * (s * size.y);
    add_static_visual(Shape::Cylinder, {size.z * 0.6, size.z * 0.6, size.x}, Pose{c, rot_y(M_PI / 2)}, roller);
  }
}

Pose World::body_pose(dBodyID b) const {
  const dReal* p = dBodyGetPosition(b);
  return Pose{V3{p[0], p[1], p[2]}, from_ode(dBodyGetRotation(b))};
}

Pose World::visual_pose(int i) const {
  const Visual& v = visuals_[i];
  return v.body ? body_pose(v.body) * v.local : v.local;
}

Pose World::tcp_pose() const { return body_pose(links_[6]) * link7_to_tcp_; }

Joints World::joint_positions() const {
  Joints q;
  for (int i = 0; i < 7; ++i) q[i] = q0_[i] + dJointGetHingeAngle(hinges_[i]);
  return q;
}

double World::gripper_opening() const {
  double p = dJointGetSliderPosition(finger_sliders_[0]) + dJointGetSliderPosition(finger_sliders_[1]);
  return std::clamp(1.0 - p / (2 * kFingerTravel), 0.0, 1.0);
}

void World::robot_state(float* out) const {
  Pose t = tcp_pose();
  V3 rpy = rpy_of(t.r * transpose(tcp_down_rotation()));
  out[0] = float(t.p.x);
  out[1] = float(t.p.y);
  out[2] = float(t.p.z);
  out[3] = float(rpy.x);
  out[4] = float(rpy.y);
  out[5] = float(rpy.z);
  out[6] = float(gripper_opening());
  out[7] = float(grip_cmd_);
}

Pose World::object_pose(int i) const { return body_pose(objects_[i].body); }
V3 World::object_velocity(int i) const {
  const dReal* v = dBodyGetLinearVel(objects_[i].body);
  return {v[0], v[1], v[2]};
}
void World::set_object_pose(int i, V3 pos, double yaw) {
  dBodyID b = objects_[i].body;
  if (held_ == b) {
    dJointDestroy(hold_joint_);
    hold_joint_ = nullptr;
    held_ = nullptr;
  }
  dBodySetPosition(b, pos.x, pos.y, pos.z);
  dMatrix3 R;
  to_ode(rot_z(yaw), R);
  dBodySetRotation(b, R);
  dBodySetLinearVel(b, 0, 0, 0);
  dBodySetAngularVel(b, 0, 0, 0);
}

void World::displace_object(int i, V3 d) {
  dBodyID b = objects_[i].body;
  if (held_ == b) {
    dJointDestroy(hold_joint_);
    hold_joint_ = nullptr;
    held_ = nullptr;
  }
  const dReal* p = dBodyGetPosition(b);
  dBodySetPosition(b, p[0] + d.x, p[1] + d.y, p[2] + d.z);
  dBodySetLinearVel(b, 0, 0, 0);
  dBodySetAngularVel(b, 0, 0, 0);
  objects_[i].start = objects_[i].start + d;
}

void World::translate_statics(StaticMark from, StaticMark to, V3 d) {
  for (size_t g = from.geoms; g < to.geoms && g < static_geoms_.size(); ++g) {
    const dReal* p = dGeomGetPosition(static_geoms_[g]);
    dGeomSetPosition(static_geoms_[g], p[0] + d.x, p[1] + d.y, p[2] + d.z);
  }
  for (size_t v = from.visuals; v < to.visuals && v < visuals_.size(); ++v)
    if (!visuals_[v].body) visuals_[v].local.p = visuals_[v].local.p + d;
}

double World::drawer_position() const { return drawer_.body ? dJointGetSliderPosition(drawer_.slider) : 0.0; }
void World::set_drawer_position(double q) {
  // Moving the body shifts the slider reading by the same amount along its axis (-x).
  const dReal* p = dBodyGetPosition(drawer_.body);
  double cur = drawer_position();
  dBodySetPosition(drawer_.body, p[0] - (q - cur), p[1], p[2]);
  dBodySetLinearVel(drawer_.body, 0, 0, 0);
}
V3 World::drawer_handle() const {
  double q = drawer_position();
  return drawer_.handle0 + V3{-q, 0, 0};
}

void World::set_action(const float* a) {
  // A non-finite action would pass std::clamp and reach ODE as NaN joint targets, which aborts the
  // process inside dWorldQuickStep (found with a noisy expert); refuse it here instead.
  static const char* const kNames[kActionDim] = {"dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"};
  for (int i = 0; i < kActionDim; ++i)
    if (!std::isfinite(a[i]))
      throw SimError("action[" + std::to_string(i) + "] (" + kNames[i] + ") is " + std::to_string(a[i]) +
                     ": actions must be finite");
  for (int i = 0; i < 3; ++i) {
    dpos_[i] = std::clamp(double(a[i]), -kMaxTranslation, kMaxTranslation) / kStepsPerTick;
    drot_[i] = std::clamp(double(a[3 + i]), -kMaxRotation, kMaxRotation) / kStepsPerTick;
  }
  grip_cmd_ = std::clamp(double(a[6]), 0.0, 1.0);
  action_steps_left_ = kStepsPerTick;
}

void World::near(dGeomID a, dGeomID b) {
  dBodyID b1 = dGeomGetBody(a), b2 = dGeomGetBody(b);
  if (b1 == b2) return;
  if (b1 && b2 && dAreConnectedExcluding(b1, b2, dJointTypeContact)) return;
  dContactGeom cg[6];
  int n = dCollide(a, b, 6, cg, sizeof(dContactGeom));
  if (n == 0) return;
  bool finger = false;
  for (int s = 0; s < 2; ++s) {
    dGeomID other = nullptr;
    if (a == finger_geoms_[s]) other = b;
    if (b == finger_geoms_[s]) other = a;
    if (!other) continue;
    finger = true;
    dBodyID ob = dGeomGetBody(other);
    bool graspable = false;
    if (ob) {
      for (auto& o : objects_)
        if (o.geom == other) graspable = true;
      for (auto g : handle_geoms_)
        if (g == other) graspable = true;
    }
    if (graspable) finger_touch_[s] = ob;
  }
  bool belt = (a == belt_.geom || b == belt_.geom);
  for (int i = 0; i < n; ++i) {
    dContact c{};
    c.geom = cg[i];
    c.surface.mode = dContactApprox1 | dContactSoftERP | dContactSoftCFM;
    c.surface.mu = finger ? 2.0 : (belt ? 1.5 : 0.8);
    c.surface.soft_erp = 0.3;
    c.surface.soft_cfm = 1e-5;
    if (belt) {
      // Surface velocity of the belt: the friction direction is the belt direction; motion1 is the
      // velocity of geom 2's surface relative to geom 1's, hence the sign.
      c.surface.mode |= dContactMotion1 | dContactFDir1;
      c.fdir1[0] = belt_.dir.x;
      c.fdir1[1] = belt_.dir.y;
      c.fdir1[2] = belt_.dir.z;
      c.surface.motion1 = (a == belt_.geom) ? -belt_.speed : belt_.speed;
    }
    dJointID j = dJointCreateContact(world_, contacts_, &c);
    dJointAttach(j, b1, b2);
  }
}

void World::step() {
  // 1. Integrate the commanded pose by this step's share of the action.
  if (action_steps_left_ > 0) {
    cmd_.p = cmd_.p + V3{dpos_[0], dpos_[1], dpos_[2]};
    cmd_.r = rot_exp(V3{drot_[0], drot_[1], drot_[2]}) * cmd_.r;
    --action_steps_left_;
  }
  cmd_.p.x = std::clamp(cmd_.p.x, 0.15, 0.85);
  cmd_.p.y = std::clamp(cmd_.p.y, -0.5, 0.5);
  cmd_.p.z = std::clamp(cmd_.p.z, 0.008, 0.6);
  Pose actual = tcp_pose();
  V3 lag = cmd_.p - actual.p;
  double nl = norm(lag);
  if (nl > kWindup) cmd_.p = actual.p + lag * (kWindup / nl);
  // 2. IK (warm-started, one DLS iteration every kIkEvery physics steps) and the joint servos.
  if (steps_ % kIkEvery == 0) ik_solve(q_target_, cmd_, q_rest_, 1);
  Joints q = joint_positions();
  for (int i = 0; i < 7; ++i) {
    double v = std::clamp(kJointKp * (q_target_[i] - q[i]), -Fr3::v_max[i], Fr3::v_max[i]);
    dJointSetHingeParam(hinges_[i], dParamVel, v);
  }
  // 3. Gripper and grasp assist.
  double opening = gripper_opening();
  if (held_ && grip_cmd_ > opening + 0.02) {
    dJointDestroy(hold_joint_);
    hold_joint_ = nullptr;
    held_ = nullptr;
  }
  if (opt_.grasp_assist && !held_ && finger_touch_[0] && finger_touch_[0] == finger_touch_[1] &&
      grip_cmd_ < opening - 0.02) {
    held_ = finger_touch_[0];
    hold_joint_ = dJointCreateFixed(world_, nullptr);
    dJointAttach(hold_joint_, held_, links_[6]);
    dJointSetFixed(hold_joint_);
    for (int s = 0; s < 2; ++s) finger_hold_[s] = dJointGetSliderPosition(finger_sliders_[s]);
  }
  for (int s = 0; s < 2; ++s) {
    double target = held_ ? finger_hold_[s] : kFingerTravel * (1.0 - grip_cmd_);
    double pos = dJointGetSliderPosition(finger_sliders_[s]);
    double v = std::clamp(kFingerKp * (target - pos), -kFingerVMax, kFingerVMax);
    dJointSetSliderParam(finger_sliders_[s], dParamVel, v);
  }
  // 4. Collide and integrate.
  finger_touch_ = {};
  dSpaceCollide(space_, this, near_cb);
  dWorldQuickStep(world_, kPhysicsDt);
  dJointGroupEmpty(contacts_);
  ++steps_;
}

}  // namespace evla::sim
