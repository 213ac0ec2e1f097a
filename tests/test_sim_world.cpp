// Gripper, grasp assist, conveyor belt, determinism.
#include <doctest/doctest.h>

#include <cmath>
#include <cstring>

#include "sim/expert.h"
#include "sim/runner.h"
#include "sim/world.h"

using namespace evla::sim;

namespace {
const float kRed[3] = {1, 0, 0};
void ticks(World& w, float dx, float dy, float dz, float g, int n) {
  const float a[7] = {dx, dy, dz, 0, 0, 0, g};
  for (int k = 0; k < n; ++k) {
    w.set_action(a);
    for (int s = 0; s < kStepsPerTick; ++s) w.step();
  }
}
}  // namespace

TEST_CASE("sim: a non-finite action is refused with its field named, and the world stays usable") {
  World w;
  w.begin(Pose{{0.5, 0.0, 0.12}, tcp_down_rotation()});
  const V3 p0 = w.tcp_pose().p;
  float a[7] = {0, 0, 0, 0, 0, 0, 1};
  a[4] = std::nanf("");
  CHECK_THROWS_WITH_AS(w.set_action(a), doctest::Contains("action[4] (dpitch)"), SimError);
  a[4] = 0;
  a[0] = INFINITY;
  CHECK_THROWS_WITH_AS(w.set_action(a), doctest::Contains("action[0] (dx)"), SimError);
  ticks(w, 0, 0, 0.01, 1, 3);  // still steps normally
  CHECK(std::isfinite(w.tcp_pose().p.z));
  CHECK(w.tcp_pose().p.z > p0.z);
}

TEST_CASE("sim: gripper holds a cube for 5 simulated seconds while the arm sweeps") {
  World w;
  w.begin(Pose{{0.5, 0.0, 0.12}, tcp_down_rotation()});
  int c = w.add_box_object("cube", {0.04, 0.04, 0.04}, {0.5, 0.0, 0.02}, 0.0, kRed, 0.1);
  ticks(w, 0, 0, -0.02, 1, 6);  // TCP to the cube centre, gripper open
  CHECK_FALSE(w.holding(c));   // open fingers around the cube: no assist
  ticks(w, 0, 0, 0, 0, 4);     // close
  REQUIRE(w.holding(c));
  CHECK(w.gripper_opening() > 0.35);  // stopped by the 4 cm cube (8 cm stroke)
  CHECK(w.gripper_opening() < 0.65);
  ticks(w, 0, 0, 0.03, 0, 4);  // lift
  V3 rel0 = w.object_pose(c).p - w.tcp_pose().p;
  const double t0 = w.time();
  double max_dev = 0;
  int k = 0;
  while (w.time() - t0 < 5.0) {
    // Sweep left/right and forward/back at up to 0.3 m/s.
    float dx = (k / 6) % 2 ? 0.02f : -0.02f, dy = (k / 4) % 2 ? 0.03f : -0.03f;
    ticks(w, dx, dy, 0, 0, 1);
    V3 rel = w.object_pose(c).p - w.tcp_pose().p;
    max_dev = std::max(max_dev, norm(rel - rel0));
    ++k;
  }
  CHECK(w.holding(c));
  CHECK(max_dev < 0.005);
  CHECK(w.object_pose(c).p.z > 0.08);  // still up in the air
  ticks(w, 0, 0, 0, 1, 5);              // open: released, falls to the table
  CHECK_FALSE(w.holding(c));
  ticks(w, 0, 0, 0.02, 1, 8);
  CHECK(w.object_pose(c).p.z < 0.03);
}

TEST_CASE("sim: grasp assist needs both fingers on the object and a closing gripper") {
  World w;
  w.begin(Pose{{0.5, 0.0, 0.12}, tcp_down_rotation()});
  int c = w.add_box_object("cube", {0.04, 0.04, 0.04}, {0.5, 0.10, 0.02}, 0.0, kRed, 0.1);
  ticks(w, 0, 0, -0.02, 1, 6);
  ticks(w, 0, 0, 0, 0, 4);  // close on nothing, next to the cube
  CHECK_FALSE(w.holding(c));
  CHECK(w.gripper_opening() < 0.1);
  ticks(w, 0, 0, 0.04, 0, 3);
  CHECK(w.object_pose(c).p.z < 0.03);
}

TEST_CASE("sim: the conveyor belt carries objects at its speed") {
  World w;
  w.begin(Pose{{0.4, 0.0, 0.25}, tcp_down_rotation()});
  const float grey[3] = {0.2f, 0.2f, 0.2f};
  w.add_belt({0.5, 0.0, 0.01}, {0.16, 0.9, 0.02}, {0, 1, 0}, 0.05, grey);
  int c = w.add_box_object("cube", {0.04, 0.04, 0.04}, {0.5, -0.3, 0.041}, 0.0, kRed, 0.1);
  ticks(w, 0, 0, 0, 1, 5);
  double y0 = w.object_pose(c).p.y;
  ticks(w, 0, 0, 0, 1, 40);  // 4 s
  double v = (w.object_pose(c).p.y - y0) / 4.0;
  CHECK(v == doctest::Approx(0.05).epsilon(0.1));
  CHECK(std::fabs(w.object_pose(c).p.x - 0.5) < 0.01);
}

TEST_CASE("sim: same seed gives bit-identical trajectories, another seed does not") {
  auto run = [](TaskId t, uint64_t seed) {
    EnvConfig cfg;
    cfg.task = t;
    Env env(cfg);
    auto ex = make_expert(env);
    RunnerOptions o;
    o.record_steps = true;
    o.record_images = true;
    EpisodeResult r = run_episode(env, *ex, seed, o);
    std::vector<float> traj;
    std::vector<uint8_t> imgs;
    for (auto& s : r.steps) {
      traj.insert(traj.end(), s.state.begin(), s.state.end());
      traj.insert(traj.end(), s.chunk.begin(), s.chunk.end());
      imgs.insert(imgs.end(), s.image.begin(), s.image.end());
    }
    Pose fin = env.world().tcp_pose();
    traj.push_back(float(fin.p.x));
    traj.push_back(float(fin.p.y));
    traj.push_back(float(fin.p.z));
    return std::make_pair(traj, imgs);
  };
  for (TaskId t : {TaskId::Stack, TaskId::ConveyorPick}) {
    auto a = run(t, 5), b = run(t, 5), c = run(t, 6);
    REQUIRE(a.first.size() == b.first.size());
    CHECK(std::memcmp(a.first.data(), b.first.data(), a.first.size() * sizeof(float)) == 0);
    CHECK(a.second == b.second);
    CHECK(a.first != c.first);
  }
}
