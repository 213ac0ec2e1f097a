// The scheduler's motion signals and the threshold teacher against values worked out by hand:
// speeds on a scripted sequence of robot states (MotionSignals::update), and the teacher's levels
// on a table of signal values at, just below and just above each threshold (ThresholdPolicy).
#include <doctest/doctest.h>

#include <cmath>
#include <memory>
#include <vector>

#include "scheduler/factory.h"
#include "scheduler/policies.h"
#include "scheduler/signals.h"

using namespace evla::sched;

namespace {

// A robot state in the simulator's layout (docs/SIM.md): x y z, roll pitch yaw, opening, spare.
std::vector<float> state(float x, float y, float z, float roll, float pitch, float yaw, float grip) {
  return {x, y, z, roll, pitch, yaw, grip, 0.f};
}

float below(float v) { return std::nextafter(v, -1e9f); }
float above(float v) { return std::nextafter(v, 1e9f); }

}  // namespace

TEST_CASE("signals: motion speeds of a scripted state sequence match the hand-computed values") {
  MotionSignals m;  // default layout: trans_ref 0.02 m, rot_ref 0.05 rad, grip_ref 0.1 per step
  Signals s;
  // Call 0: no previous state, every speed 0.
  s.v_trans = s.v_rot = s.v_grip = 7.f;
  REQUIRE(m.update(state(0.1f, 0.2f, 0.3f, 0.f, 0.f, 0.f, 0.5f), s));
  CHECK(s.v_trans == 0.f);
  CHECK(s.v_rot == 0.f);
  CHECK(s.v_grip == 0.f);

  // Call 1: dx = 0.03, dy = 0.04, dz = 0 -> |d| = 0.05 m -> v_trans = 0.05 / 0.02 = 2.5;
  // droll = 0.03, dyaw = -0.04 -> 0.05 rad -> v_rot = 0.05 / 0.05 = 1;
  // opening 0.5 -> 0.45 -> v_grip = 0.05 / 0.1 = 0.5.
  REQUIRE(m.update(state(0.13f, 0.24f, 0.3f, 0.03f, 0.f, -0.04f, 0.45f), s));
  CHECK(s.v_trans == doctest::Approx(2.5).epsilon(1e-5));
  CHECK(s.v_rot == doctest::Approx(1.0).epsilon(1e-5));
  CHECK(s.v_grip == doctest::Approx(0.5).epsilon(1e-5));

  // Call 2: only the pitch moves, by 0.01 rad -> v_rot = 0.01 / 0.05 = 0.2; the others 0.
  REQUIRE(m.update(state(0.13f, 0.24f, 0.3f, 0.03f, 0.01f, -0.04f, 0.45f), s));
  CHECK(s.v_trans == 0.f);
  CHECK(s.v_rot == doctest::Approx(0.2).epsilon(1e-5));
  CHECK(s.v_grip == 0.f);

  // Call 3: z down by 0.002 m -> v_trans = 0.1; the gripper closes to 0 -> v_grip = 0.45 / 0.1 = 4.5.
  REQUIRE(m.update(state(0.13f, 0.24f, 0.298f, 0.03f, 0.01f, -0.04f, 0.f), s));
  CHECK(s.v_trans == doctest::Approx(0.1).epsilon(1e-4));
  CHECK(s.v_rot == 0.f);
  CHECK(s.v_grip == doctest::Approx(4.5).epsilon(1e-5));

  // Call 4: the yaw wraps from 3.1 to -3.1 rad: the turn is 2 pi - 6.2 = 0.0831853 rad, not 6.2,
  // -> v_rot = 0.0831853 / 0.05 = 1.663706.
  REQUIRE(m.update(state(0.13f, 0.24f, 0.298f, 0.03f, 0.01f, 3.1f, 0.f), s));
  REQUIRE(m.update(state(0.13f, 0.24f, 0.298f, 0.03f, 0.01f, -3.1f, 0.f), s));
  CHECK(s.v_rot == doctest::Approx((2 * M_PI - 6.2) / 0.05).epsilon(1e-4));
  CHECK(s.v_trans == 0.f);

  // A NaN state gives NaN speeds and is not kept: the next state is measured against the last
  // valid one (x 0.13 -> 0.15: 0.02 m -> v_trans = 1).
  REQUIRE(m.update(state(NAN, 0.24f, 0.298f, 0.03f, 0.01f, -3.1f, 0.f), s));
  CHECK(std::isnan(s.v_trans));
  CHECK(std::isnan(s.v_rot));
  CHECK(std::isnan(s.v_grip));
  REQUIRE(m.update(state(0.15f, 0.24f, 0.298f, 0.03f, 0.01f, -3.1f, 0.f), s));
  CHECK(s.v_trans == doctest::Approx(1.0).epsilon(1e-5));
  CHECK(s.v_rot == 0.f);

  // reset(): the next state has no predecessor again.
  m.reset();
  REQUIRE(m.update(state(0.5f, 0.5f, 0.5f, 1.f, 1.f, 1.f, 1.f), s));
  CHECK(s.v_trans == 0.f);
  CHECK(s.v_rot == 0.f);
  CHECK(s.v_grip == 0.f);

  // Too short for the layout: refused.
  const float short_state[5] = {0, 0, 0, 0, 0};
  CHECK_FALSE(m.update(short_state, s));
}

TEST_CASE("signals: the motion layout's offsets and reference speeds are the ones used") {
  MotionLayout l;
  l.pos = 4;  // x y z at 4..6
  l.rot = 0;  // roll pitch yaw at 0..2
  l.grip = 3;
  l.trans_ref = 0.5f;
  l.rot_ref = 2.f;
  l.grip_ref = 0.25f;
  MotionSignals m(l);
  Signals s;
  REQUIRE(m.update(std::vector<float>{0, 0, 0, 0, 0, 0, 0}, s));
  // pos (4..6) moves by (0.3, 0, 0.4) -> 0.5 / 0.5 = 1; rot (0..2) by (0, 1, 0) -> 1 / 2 = 0.5;
  // grip (3) by 0.1 -> 0.1 / 0.25 = 0.4.
  REQUIRE(m.update(std::vector<float>{0, 1, 0, 0.1f, 0.3f, 0, 0.4f}, s));
  CHECK(s.v_trans == doctest::Approx(1.0).epsilon(1e-5));
  CHECK(s.v_rot == doctest::Approx(0.5).epsilon(1e-5));
  CHECK(s.v_grip == doctest::Approx(0.4).epsilon(1e-5));
}

namespace {

struct TeacherRow {
  float rho, v_grip, v_trans, v_rot;
  int backbone, head;  // the rule's levels, by hand
};

}  // namespace

TEST_CASE("threshold teacher: levels at, below and above every threshold (defaults)") {
  // Defaults: rho (0.90, 0.95, 0.97, 0.985) for lB 1..4; lH 0 if v_grip > 0.5 or v_rot > 1 or
  // v_trans > 2, else 2 if v_trans < 1, else 1 (docs/SCHEDULER.md).
  const TeacherRow rows[] = {
      // Backbone: the largest j with rho >= rho_j (a threshold itself counts).
      {0.f, 0, 0, 0, 0, 2},
      {below(0.90f), 0, 0, 0, 0, 2},
      {0.90f, 0, 0, 0, 1, 2},
      {below(0.95f), 0, 0, 0, 1, 2},
      {0.95f, 0, 0, 0, 2, 2},
      {below(0.97f), 0, 0, 0, 2, 2},
      {0.97f, 0, 0, 0, 3, 2},
      {below(0.985f), 0, 0, 0, 3, 2},
      {0.985f, 0, 0, 0, 4, 2},
      {1.f, 0, 0, 0, 4, 2},
      // Head, gripper: strictly above 0.5 needs fresh refinement.
      {1.f, 0.5f, 0, 0, 4, 2},
      {1.f, above(0.5f), 0, 0, 4, 0},
      // Rotation: strictly above 1.
      {1.f, 0, 0, 1.f, 4, 2},
      {1.f, 0, 0, above(1.f), 4, 0},
      // Translation: above 2 -> 0; 1..2 -> 1; below 1 -> 2.
      {1.f, 0, above(2.f), 0, 4, 0},
      {1.f, 0, 2.f, 0, 4, 1},
      {1.f, 0, 1.5f, 0, 4, 1},
      {1.f, 0, 1.f, 0, 4, 1},
      {1.f, 0, below(1.f), 0, 4, 2},
      // Fresh wins over smooth: slow transport with the gripper or wrist moving.
      {0.96f, 0.6f, 0.2f, 0, 2, 0},
      {0.96f, 0, 0.2f, 1.5f, 2, 0},
      {0.91f, 0.4f, 1.2f, 0.9f, 1, 1},
  };
  ThresholdPolicy p;
  const ActionMask all;
  for (const TeacherRow& r : rows) {
    INFO("rho " << r.rho << " v_grip " << r.v_grip << " v_trans " << r.v_trans << " v_rot " << r.v_rot);
    const Signals xi{r.rho, r.v_grip, r.v_trans, r.v_rot, 0.5f};
    const Decision t = p.teacher(xi);
    CHECK(t.backbone == r.backbone);
    CHECK(t.head == r.head);
    const Decision d = p.decide(xi, all);  // nothing masked: the teacher's levels
    CHECK(d.backbone == r.backbone);
    CHECK(d.head == r.head);
  }
}

TEST_CASE("threshold teacher: parsed parameters move the thresholds, and decide clamps to the mask") {
  ThresholdPolicy p(parse_threshold_params("rho1=0.5,rho2=0.6,rho3=0.7,rho4=0.8,grip=2,rot=3,trans_fresh=6,trans_smooth=4",
                                           "threshold:test"));
  const TeacherRow rows[] = {
      {below(0.5f), 0, 0, 0, 0, 2}, {0.5f, 0, 0, 0, 1, 2}, {0.6f, 0, 0, 0, 2, 2},
      {0.7f, 0, 0, 0, 3, 2},        {0.8f, 0, 0, 0, 4, 2}, {0.95f, 2.f, 0, 0, 4, 2},
      {0.95f, above(2.f), 0, 0, 4, 0}, {0.95f, 0, 0, 3.f, 4, 2}, {0.95f, 0, 0, above(3.f), 4, 0},
      {0.95f, 0, 6.f, 0, 4, 1},     {0.95f, 0, above(6.f), 0, 4, 0}, {0.95f, 0, 4.f, 0, 4, 1},
      {0.95f, 0, below(4.f), 0, 4, 2},
  };
  for (const TeacherRow& r : rows) {
    INFO("rho " << r.rho << " v_grip " << r.v_grip << " v_trans " << r.v_trans << " v_rot " << r.v_rot);
    const Decision t = p.teacher(Signals{r.rho, r.v_grip, r.v_trans, r.v_rot, 0.f});
    CHECK(t.backbone == r.backbone);
    CHECK(t.head == r.head);
  }

  // decide(): the teacher's levels clamped to the mask; the teacher() itself ignores the mask.
  ThresholdPolicy d;
  const Signals reuse{0.99f, 0.f, 0.5f, 0.f, 0.f};  // teacher: (4, 2)
  REQUIRE(d.teacher(reuse).backbone == 4);
  REQUIRE(d.teacher(reuse).head == 2);
  ActionMask m;
  m.backbone = {true, true, true, false, false};  // 3 and 4 masked: the most reuse left is 2
  m.head = {true, true, false};
  Decision got = d.decide(reuse, m);
  CHECK(got.backbone == 2);
  CHECK(got.head == 1);
  // Before any cache: only (0, 0).
  got = d.decide(reuse, ActionMask::only(0, 0));
  CHECK(got.backbone == 0);
  CHECK(got.head == 0);
  // In a reuse window only the window's level is valid, even when the rule wants less reuse.
  const Signals changed{0.2f, 0.9f, 3.f, 0.f, 0.f};  // teacher: (0, 0)
  got = d.decide(changed, ActionMask::only(3, 0));
  CHECK(got.backbone == 3);
  ActionMask no_fresh;
  no_fresh.head = {false, true, true};
  got = d.decide(changed, no_fresh);
  CHECK(got.backbone == 0);
  CHECK(got.head == 1);  // the least reuse left
}

TEST_CASE("clamp: the most reuse not above the wanted level, else the least-reuse valid level") {
  ActionMask m;
  m.backbone = {true, false, true, false, true};
  CHECK(clamp_backbone(0, m) == 0);
  CHECK(clamp_backbone(1, m) == 0);
  CHECK(clamp_backbone(3, m) == 2);
  CHECK(clamp_backbone(4, m) == 4);
  CHECK(clamp_backbone(9, m) == 4);
  m.backbone = {false, false, false, true, true};
  CHECK(clamp_backbone(1, m) == 3);
  m.head = {false, false, true};
  CHECK(clamp_head(0, m) == 2);
  m.head = {true, true, false};
  CHECK(clamp_head(2, m) == 1);
}

TEST_CASE("policies: full, stride-K, force-*-full and random levels on a table of masks") {
  const Signals xi{0.99f, 0.f, 0.5f, 0.f, 0.f};  // the teacher wants (4, 2) here
  const ActionMask all;
  FullPolicy full;
  CHECK(full.decide(xi, all).backbone == 0);
  CHECK(full.decide(xi, all).head == 0);
  CHECK(full.decide(xi, ActionMask::only(3, 1)).backbone == 3);  // a window: the only valid level

  // stride-3: full on calls 0, 3, 6; in between lB = min(3, 4) = 3 and lH = 1.
  StridePolicy s3(3);
  s3.reset(0);
  const int want_b3[] = {0, 3, 3, 0, 3, 3, 0};
  const int want_h3[] = {0, 1, 1, 0, 1, 1, 0};
  for (int t = 0; t < 7; ++t) {
    INFO("stride-3 call " << t);
    const Decision d = s3.decide(xi, all);
    CHECK(d.backbone == want_b3[t]);
    CHECK(d.head == want_h3[t]);
  }
  // stride-6: lB = min(6, 4) = 4; reset() starts the cycle again.
  StridePolicy s6(6);
  s6.decide(xi, all);
  s6.reset(0);
  CHECK(s6.decide(xi, all).backbone == 0);
  CHECK(s6.decide(xi, all).backbone == 4);
  CHECK(s6.decide(xi, all).head == 1);

  // stride-3:l1=2,lh=2,rh=3: refreshes alternate full / level 1; of every 3 refreshes the first
  // runs the head fresh and the others at lH = 1; the reuse steps at lH = 2.
  auto variant = make_scheduling_policy("stride-3:l1=2,lh=2,rh=3");
  variant->reset(0);
  CHECK(variant->name() == "stride-3:l1=2,lh=2,rh=3");
  const int want_bv[] = {0, 3, 3, 1, 3, 3, 0, 3, 3, 1, 3, 3, 0};
  const int want_hv[] = {0, 2, 2, 1, 2, 2, 1, 2, 2, 0, 2, 2, 1};
  for (int t = 0; t < 13; ++t) {
    INFO("stride-3:l1=2,lh=2,rh=3 call " << t);
    const Decision d = variant->decide(xi, all);
    CHECK(d.backbone == want_bv[t]);
    CHECK(d.head == want_hv[t]);
  }
  CHECK(make_scheduling_policy("stride-3:l1=1,lh=1,rh=1")->name() == "stride-3");  // the defaults
  for (const char* bad : {"stride-3:,", "stride-3:l1=0", "stride-3:lh=3", "stride-3:rh=x", "stride-3:k=2"})
    CHECK_THROWS_WITH_AS(make_scheduling_policy(bad), doctest::Contains("stride-K takes l1=N"), evla::Error);

  // force-llm-full: the inner policy's head level, backbone 0; force-ah-full: the reverse.
  ForceFullPolicy llm(std::make_unique<ThresholdPolicy>(), ForceFullPolicy::Backbone);
  ForceFullPolicy ah(std::make_unique<ThresholdPolicy>(), ForceFullPolicy::Head);
  Decision d = llm.decide(xi, all);
  CHECK(d.backbone == 0);
  CHECK(d.head == 2);
  d = ah.decide(xi, all);
  CHECK(d.backbone == 4);
  CHECK(d.head == 0);
  CHECK(llm.name() == "force-llm-full");
  CHECK(ah.name() == "force-ah-full");

  // random:0 never leaves level 0 where it is valid; random:1 always does where it can.
  RandomPolicy never(0.f), always(1.f);
  never.reset(5);
  always.reset(5);
  for (int i = 0; i < 200; ++i) {
    d = never.decide(xi, all);
    REQUIRE(d.backbone == 0);
    REQUIRE(d.head == 0);
    d = always.decide(xi, all);
    REQUIRE(d.backbone >= 1);
    REQUIRE(d.head >= 1);
  }
  // Same seed, same sequence; the levels drawn cover every non-zero level.
  RandomPolicy a(0.5f), b(0.5f);
  a.reset(9);
  b.reset(9);
  int seen[kBackboneLevels] = {};
  for (int i = 0; i < 400; ++i) {
    const Decision da = a.decide(xi, all), db = b.decide(xi, all);
    REQUIRE(da.backbone == db.backbone);
    REQUIRE(da.head == db.head);
    ++seen[da.backbone];
  }
  for (int l = 0; l < kBackboneLevels; ++l) CHECK(seen[l] > 0);
}
