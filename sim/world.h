// The ODE world: table, Franka FR3 arm (7 hinge joints with velocity-motor position servos), a
// parallel-jaw gripper (two slider fingers), dynamic objects, an optional drawer and conveyor belt,
// and the visual primitives the renderer draws. One World is rebuilt from scratch for every episode.
#pragma once
#include <ode/ode.h>

#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include "sim/kinematics.h"
#include "sim/types.h"

namespace evla::sim {

enum class Shape : uint8_t { Box, Cylinder, Sphere };

// A drawable primitive. size: box = full extents (x,y,z); cylinder = (radius, radius, length along z);
// sphere = (radius, radius, radius). Posed relative to `body` (or to the world when body is null).
struct Visual {
  Shape shape = Shape::Box;
  V3 size;
  float rgb[3] = {1, 1, 1};
  dBodyID body = nullptr;
  Pose local;
  bool on_robot = false;
};

struct Object {
  std::string name;
  dBodyID body = nullptr;
  dGeomID geom = nullptr;
  V3 size;  // full box extents
  V3 start;  // where the scene put it (moved by displace_object: the rest pose tasks measure from)
};

// Counts of the static collision geoms and visuals at one moment of scene building: two marks
// bracket what was added between them (e.g. a plate), so it can be moved later.
struct StaticMark {
  size_t geoms = 0, visuals = 0;
};

struct DrawerInfo {
  dBodyID body = nullptr;
  dJointID slider = nullptr;
  double travel = 0.25;  // m
  V3 handle0;            // handle bar centre with the drawer closed
};

struct BeltInfo {
  dGeomID geom = nullptr;
  V3 dir{0, 1, 0};
  double speed = 0.0;
  V3 centre, size;
};

struct WorldOptions {
  bool grasp_assist = true;  // fixed joint while both fingers touch an object and the gripper closes
};

class World {
 public:
  World();
  ~World();
  World(const World&) = delete;
  World& operator=(const World&) = delete;

  // Destroys the previous scene and builds the table and the arm with the TCP at `tcp_start`.
  void begin(const Pose& tcp_start, const WorldOptions& opt = {});

  // Scene building (between begin() and the first step()).
  int add_box_object(const std::string& name, V3 size, V3 pos, double yaw, const float rgb[3], double mass);
  void add_static_box(V3 size, const Pose& pose, const float rgb[3], bool collide);
  void add_static_visual(Shape shape, V3 size, const Pose& pose, const float rgb[3]);
  // Cabinet with a drawer that opens toward -x. front_x: x of the closed drawer's front face.
  void add_drawer(double front_x, double centre_y, double open_q, const float body_rgb[3], const float drawer_rgb[3],
                  const float handle_rgb[3]);
  void add_belt(V3 centre, V3 size, V3 dir, double speed, const float rgb[3]);

  // Sets the action executed over the next control tick (kStepsPerTick physics steps): the deltas are
  // spread evenly over the tick; calling again before the tick ends abandons the rest of the old one.
  void set_action(const float* a);
  void step();  // one physics step (kPhysicsDt)

  // --- state ---
  double time() const { return steps_ * kPhysicsDt; }
  int64_t physics_steps() const { return steps_; }
  Pose tcp_pose() const;        // actual (from the link-7 body)
  const Pose& tcp_command() const { return cmd_; }  // integrated commanded pose
  Joints joint_positions() const;
  const Joints& joint_targets() const { return q_target_; }
  double gripper_opening() const;  // 0 closed .. 1 open
  double gripper_command() const { return grip_cmd_; }
  void robot_state(float* out8) const;

  const std::vector<Object>& objects() const { return objects_; }
  Pose object_pose(int i) const;
  V3 object_velocity(int i) const;
  void set_object_pose(int i, V3 pos, double yaw);
  // Translates object i by d keeping its orientation (a nudge; releases it if held), zeroes its
  // velocity and moves its `start` with it.
  void displace_object(int i, V3 d);
  StaticMark static_mark() const { return {static_geoms_.size(), visuals_.size()}; }
  // Translates the static geoms and world-fixed visuals added between two marks by d.
  void translate_statics(StaticMark from, StaticMark to, V3 d);
  // Which body the assist holds (nullptr when none).
  dBodyID held_body() const { return held_; }
  bool holding(int object) const { return held_ && held_ == objects_[object].body; }
  bool has_drawer() const { return drawer_.body != nullptr; }
  double drawer_position() const;  // 0 closed .. travel
  void set_drawer_position(double q);
  const DrawerInfo& drawer() const { return drawer_; }
  V3 drawer_handle() const;  // current handle centre
  const BeltInfo& belt() const { return belt_; }
  void set_belt_speed(double speed) { belt_.speed = speed; }
  bool finger_contact(int side) const { return finger_touch_[side] != nullptr; }

  const std::vector<Visual>& visuals() const { return visuals_; }
  // World pose of visual i (no allocation).
  Pose visual_pose(int i) const;
  Pose body_pose(dBodyID b) const;

  // Collision callback plumbing (public for the C callback).
  void near(dGeomID a, dGeomID b);

 private:
  void destroy();
  void build_arm(const Joints& q);
  void add_visual_on(dBodyID body, Shape s, V3 size, const Pose& world_pose, const float rgb[3], bool robot);

  dWorldID world_ = nullptr;
  dSpaceID space_ = nullptr;
  dJointGroupID contacts_ = nullptr;
  WorldOptions opt_;

  std::array<dBodyID, 7> links_{};
  std::array<dJointID, 7> hinges_{};
  Joints q0_{};  // joint angles at which the hinges were created (zero ODE angle)
  std::array<dBodyID, 2> fingers_{};
  std::array<dJointID, 2> finger_sliders_{};
  std::array<dGeomID, 2> finger_geoms_{};
  dGeomID palm_ = nullptr;
  Pose link7_to_tcp_;
  Joints q_target_{}, q_rest_{};
  Pose cmd_;
  double grip_cmd_ = 1.0;
  double dpos_[3] = {0, 0, 0}, drot_[3] = {0, 0, 0};
  int action_steps_left_ = 0;
  dBodyID held_ = nullptr;
  dJointID hold_joint_ = nullptr;
  double finger_hold_[2] = {0, 0};
  std::array<dBodyID, 2> finger_touch_{};
  std::vector<dGeomID> handle_geoms_;

  std::vector<Object> objects_;
  std::vector<Visual> visuals_;
  std::vector<dGeomID> static_geoms_;
  DrawerInfo drawer_;
  BeltInfo belt_;
  int64_t steps_ = 0;
};

}  // namespace evla::sim
