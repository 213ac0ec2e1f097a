// The image-change signal (scheduler/image_change.h): values computed by hand on synthetic frames,
// the anchor rule inside the ladder, and the threshold keys that use it.
#include <doctest/doctest.h>

#include <cmath>
#include <vector>

#include "core/error.h"
#include "runtime/policy.h"
#include "scheduler/factory.h"
#include "scheduler/image_change.h"
#include "scheduler/scheduled_policy.h"
#include "test_helpers.h"
#include "eval/model_source.h"

using namespace evla;
using namespace evla::sched;

namespace {
std::vector<uint8_t> frame(int h, int w, uint8_t v) { return std::vector<uint8_t>(size_t(h) * w * 3, v); }
void set_pixel(std::vector<uint8_t>& f, int w, int y, int x, uint8_t v) {
  for (int k = 0; k < 3; ++k) f[(size_t(y) * w + x) * 3 + k] = v;
}
// The golden_flow test model on one thread, its observation and a chunk buffer.
struct GoldenFlow {
  std::unique_ptr<Policy> policy = Policy::load(test::data_path("golden_flow"), [] {
    PolicyOptions o;
    o.threads = 1;
    return o;
  }());
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  ActionChunk chunk = policy->make_chunk();
};
}  // namespace

TEST_CASE("image change: largest per-patch mean absolute change, per camera, against the anchor") {
  // 16 x 12 frames, 8-pixel patches: rows of 8 + 8, columns of 8 + 4 (the last column narrower).
  ImageChange ic(2, 16, 12, 8);
  std::vector<uint8_t> front = frame(16, 12, 100), wrist = frame(16, 12, 50);
  std::vector<ImageView> views{{front.data(), 16, 12}, {wrist.data(), 16, 12}};
  float out[2] = {-1, -1};
  REQUIRE(ic.measure(views, out));
  CHECK(out[0] == 0.f);  // no anchor yet
  CHECK(out[1] == 0.f);
  CHECK_FALSE(ic.has_anchor());
  ic.promote();
  CHECK(ic.has_anchor());

  // Front: one pixel of the top-left 8x8 patch moves by 155 in every channel:
  // 3 * 155 / (8 * 8 * 3 * 255) = 155 / 16320.
  set_pixel(front, 12, 2, 3, 255);
  // Wrist: one pixel of the narrow bottom-right 8x4 patch moves by 205: 205 / (8 * 4 * 255).
  set_pixel(wrist, 12, 15, 11, 255);
  REQUIRE(ic.measure(views, out));
  CHECK(out[0] == doctest::Approx(155.0 / 16320.0));
  CHECK(out[1] == doctest::Approx(205.0 / (32.0 * 255.0)));

  // Not promoted: the anchor stays the first frame, so a second changed pixel in another patch
  // does not lower the maximum and the same patch doubles.
  set_pixel(front, 12, 3, 3, 255);
  REQUIRE(ic.measure(views, out));
  CHECK(out[0] == doctest::Approx(2 * 155.0 / 16320.0));
  // Promoted: the current frames become the anchor, the change is 0 again.
  ic.promote();
  REQUIRE(ic.measure(views, out));
  CHECK(out[0] == 0.f);
  CHECK(out[1] == 0.f);

  // A whole patch inverted (0 -> 255 from a 0 anchor) is 1.
  ImageChange one(1, 8, 8, 8);
  std::vector<uint8_t> black = frame(8, 8, 0), white = frame(8, 8, 255);
  std::vector<ImageView> vb{{black.data(), 8, 8}}, vw{{white.data(), 8, 8}};
  one.measure(vb, out);
  one.promote();
  REQUIRE(one.measure(vw, out));
  CHECK(out[0] == 1.f);
  CHECK(out[1] == 0.f);  // one camera: no other cameras

  // A missing camera or an empty image: NaN (the ladder forces full compute).
  std::vector<ImageView> only_front{{front.data(), 16, 12}};
  CHECK_FALSE(ic.measure(only_front, out));
  CHECK(std::isnan(out[0]));
  std::vector<ImageView> empty{{nullptr, 0, 0}, {wrist.data(), 16, 12}};
  CHECK_FALSE(ic.measure(empty, out));
  CHECK_THROWS_AS(ImageChange(0, 8, 8), Error);
}

TEST_CASE("image change: frames of another size are sampled to the configured size") {
  // Configured 8 x 8, given 16 x 16: pixel (y, x) samples (2y, 2x).
  ImageChange ic(1, 8, 8, 4);
  std::vector<uint8_t> f = frame(16, 16, 0);
  std::vector<ImageView> v{{f.data(), 16, 16}};
  float out[2];
  ic.measure(v, out);
  ic.promote();
  set_pixel(f, 16, 1, 1, 255);  // odd row and column: never sampled
  ic.measure(v, out);
  CHECK(out[0] == 0.f);
  set_pixel(f, 16, 2, 2, 255);  // sampled as (1, 1), inside the first 4x4 patch: 1 / 16
  ic.measure(v, out);
  CHECK(out[0] == doctest::Approx(1.0 / 16.0));
}

TEST_CASE("image change: same-size frames give the sampled path's values, partial patches included") {
  // A 12 x 20 frame (patch 8: a 4-row band and 4-column patches at the edges), and the same
  // frame at twice the size, every pixel doubled: nearest-neighbour sampling takes exactly the
  // 12 x 20 pixels back, so the per-row path of the first and the sampled path of the second
  // must agree bit for bit, for both cameras.
  const int h = 12, w = 20;
  uint32_t state = 12345;
  auto next = [&] { return uint8_t((state = state * 1664525u + 1013904223u) >> 24); };
  std::vector<std::vector<uint8_t>> small(2), big(2);
  ImageChange a(2, h, w, 8), b(2, h, w, 8);
  float oa[2], ob[2];
  for (int round = 0; round < 3; ++round) {
    for (int c = 0; c < 2; ++c) {
      small[c].resize(size_t(h) * w * 3);
      for (auto& v : small[c]) v = next();
      big[c].assign(size_t(2 * h) * 2 * w * 3, 0);
      for (int y = 0; y < 2 * h; ++y)
        for (int x = 0; x < 2 * w; ++x)
          for (int k = 0; k < 3; ++k) big[c][(size_t(y) * 2 * w + x) * 3 + k] = small[c][(size_t(y / 2) * w + x / 2) * 3 + k];
    }
    std::vector<ImageView> va{{small[0].data(), h, w}, {small[1].data(), h, w}};
    std::vector<ImageView> vb{{big[0].data(), 2 * h, 2 * w}, {big[1].data(), 2 * h, 2 * w}};
    REQUIRE(a.measure(va, oa));
    REQUIRE(b.measure(vb, ob));
    INFO("round " << round);
    CHECK(oa[0] == ob[0]);
    CHECK(oa[1] == ob[1]);
    if (round > 0) CHECK(oa[0] > 0.f);
    a.promote();
    b.promote();
  }
}

TEST_CASE("threshold: img1..img4 cap the backbone level, img_fresh forces a fresh head") {
  const ThresholdParams p = parse_threshold_params("rho1=0,rho2=0,rho3=0,rho4=0,img1=0.3,img2=0.2,img3=0.1,img4=0.05,img_fresh=0.25", "t");
  ThresholdPolicy t(p);
  Signals xi;
  xi.rho = 1.f;
  // Levels at and around each threshold (the larger of the two cameras counts).
  const struct { float front, wrist; int lb; } rows[] = {
      {0.0f, 0.0f, 4}, {0.05f, 0.0f, 4}, {0.0f, 0.06f, 3}, {0.1f, 0.0f, 3}, {0.11f, 0.0f, 2},
      {0.0f, 0.2f, 2}, {0.21f, 0.1f, 1}, {0.3f, 0.0f, 1}, {0.31f, 0.0f, 0}, {0.0f, 0.9f, 0}};
  for (const auto& r : rows) {
    xi.img_front = r.front;
    xi.img_wrist = r.wrist;
    CAPTURE(r.front);
    CAPTURE(r.wrist);
    CHECK(t.teacher(xi).backbone == r.lb);
  }
  xi.img_wrist = 0.f;
  xi.img_front = 0.25f;
  CHECK(t.teacher(xi).head == 2);  // v_trans 0 < trans_smooth, at the img_fresh bound
  xi.img_front = 0.26f;
  CHECK(t.teacher(xi).head == 0);
  // Without img keys the rule is the paper's: rho alone.
  ThresholdPolicy plain;
  xi.img_front = 1.f;
  CHECK(plain.teacher(xi).backbone == 4);
  CHECK_THROWS_AS(parse_threshold_params("img1=0.1,img2=0.2", "t"), Error);  // must not increase
  CHECK_THROWS_AS(parse_threshold_params("img1=-1", "t"), Error);
}

TEST_CASE("threshold: tr1..tr4 gate backbone reuse on travel speed, grip_b on gripper motion") {
  ThresholdPolicy t(parse_threshold_params("rho1=0,rho2=0,rho3=0,rho4=0,tr1=0.5,tr2=1,tr3=1,tr4=2,grip_b=0.3", "t"));
  Signals xi;
  xi.rho = 1.f;
  const struct { float v_trans, v_grip; int lb; } rows[] = {
      {0.f, 0.f, 0}, {0.49f, 0.f, 0}, {0.5f, 0.f, 1}, {0.99f, 0.f, 1}, {1.f, 0.f, 3},
      {1.99f, 0.f, 3}, {2.f, 0.f, 4}, {5.f, 0.3f, 4}, {5.f, 0.31f, 0}};
  for (const auto& r : rows) {
    xi.v_trans = r.v_trans;
    xi.v_grip = r.v_grip;
    CAPTURE(r.v_trans);
    CAPTURE(r.v_grip);
    CHECK(t.teacher(xi).backbone == r.lb);
  }
  CHECK_THROWS_AS(parse_threshold_params("tr1=2,tr2=1", "t"), Error);
}

TEST_CASE("threshold: age_fresh renews the backbone sooner when the head would run fresh") {
  // stride-4's refresh when calm (age_full 0.75), stride-3's while the gripper moves (age_fresh 0.5).
  ThresholdPolicy t(parse_threshold_params(
      "rho1=0,rho2=0,rho3=0,rho4=0,b_max=2,age_full=0.75,age_fresh=0.5,grip=0.7,trans_fresh=100,rot=100,trans_smooth=0", "t"));
  Signals xi;
  xi.rho = 1.f;
  const struct { float age, v_grip; int lb, lh; } rows[] = {
      {0.25f, 0.f, 2, 1}, {0.5f, 0.f, 2, 1}, {0.75f, 0.f, 0, 0},  // calm: three reuse steps
      {0.25f, 1.f, 2, 0}, {0.5f, 1.f, 0, 0}, {0.5f, 0.7f, 2, 1}};  // gripper above 0.7: refresh at 0.5
  for (const auto& r : rows) {
    xi.age = r.age;
    xi.v_grip = r.v_grip;
    CAPTURE(r.age);
    CAPTURE(r.v_grip);
    CHECK(t.teacher(xi).backbone == r.lb);
    CHECK(t.teacher(xi).head == r.lh);
  }
  // Off by default: the gripper alone never forces a full step.
  xi.age = 0.5f;
  xi.v_grip = 1.f;
  CHECK(ThresholdPolicy(parse_threshold_params("rho1=0,rho2=0,rho3=0,rho4=0,b_max=2", "t")).teacher(xi).backbone == 2);
  for (const char* bad : {"age_fresh=0", "age_fresh=-0.5"}) CHECK_THROWS_AS(parse_threshold_params(bad, "t"), Error);
}

TEST_CASE("threshold: b_max caps the backbone level, age_full gives a full step at that age") {
  ThresholdPolicy t(parse_threshold_params("rho1=0,rho2=0,rho3=0,rho4=0,b_max=3,age_full=0.5,trans_smooth=0", "t"));
  Signals xi;
  xi.rho = 1.f;
  const struct { float age, v_trans; int lb, lh; } rows[] = {
      {0.f, 0.5f, 3, 1}, {0.25f, 0.5f, 3, 1}, {0.49f, 0.5f, 3, 1}, {0.5f, 0.5f, 0, 0}, {0.75f, 0.f, 0, 0}};
  for (const auto& r : rows) {
    xi.age = r.age;
    xi.v_trans = r.v_trans;
    CAPTURE(r.age);
    CHECK(t.teacher(xi).backbone == r.lb);
    CHECK(t.teacher(xi).head == r.lh);
  }
  CHECK(ThresholdPolicy(parse_threshold_params("rho1=0,rho2=0,rho3=0,rho4=0", "t")).teacher(xi).backbone == 4);
  CHECK(ThresholdPolicy(parse_threshold_params("rho1=0,rho2=0,rho3=0,rho4=0,b_max=0", "t")).teacher(xi).backbone == 0);
  for (const char* bad : {"b_max=5", "b_max=2.5", "b_max=-1", "age_full=0", "age_full=-1"})
    CHECK_THROWS_AS(parse_threshold_params(bad, "t"), Error);
  // In closed loop on a model: the teacher as a scheduler is stride-3.
  GoldenFlow g;
  Policy* policy = g.policy.get();
  eval::OwnedObservation& obs = g.obs;
  ActionChunk& chunk = g.chunk;
  auto a = make_scheduling_policy("threshold:rho1=0,rho2=0,rho3=0,rho4=0,b_max=3,age_full=0.5");
  auto b = make_scheduling_policy("stride-3");
  ScheduledPolicy sa(*policy, *a);
  sa.reset(1, 100);
  std::vector<int> la;
  for (int i = 0; i < 9; ++i) {
    sa.step(obs.view(), chunk);
    la.push_back(sa.record().decision.backbone);
  }
  ScheduledPolicy sb(*policy, *b);
  sb.reset(1, 100);
  for (int i = 0; i < 9; ++i) {
    sb.step(obs.view(), chunk);
    CHECK(sb.record().decision.backbone == la[i]);
  }
}

TEST_CASE("scheduler: the age counts the steps since the last full backbone, / 4") {
  GoldenFlow g;
  Policy* policy = g.policy.get();
  eval::OwnedObservation& obs = g.obs;
  ActionChunk& chunk = g.chunk;
  for (const char* spec : {"stride-3", "stride-2", "full"}) {
    INFO(spec);
    auto p = make_scheduling_policy(spec);
    ScheduledPolicy s(*policy, *p);
    s.reset(1, 100);
    const int k = spec[0] == 's' ? spec[7] - '0' : 1;
    for (int t = 0; t < 9; ++t) {
      s.step(obs.view(), chunk);
      // Step t of a full-every-k schedule: the last full backbone was at t - t % k (t itself
      // when t % k == 0, then the previous one at t - k); the age is measured before deciding.
      const int since = t == 0 ? 0 : (t % k == 0 ? k - 1 : t % k - 1);
      CHECK(s.record().xi.age == doctest::Approx(since / 4.0));
      CHECK(s.record().decision.backbone == (t % k == 0 ? 0 : (k == 1 ? 0 : std::min(k, 4))));
    }
  }
}

TEST_CASE("scheduler: the image change is measured against the frame of the last full backbone") {
  GoldenFlow g;
  Policy* policy = g.policy.get();
  eval::OwnedObservation& obs = g.obs;
  ActionChunk& chunk = g.chunk;
  auto stride = make_scheduling_policy("stride-3");
  ScheduledPolicy s(*policy, *stride);
  s.reset(1, 100);
  s.step(obs.view(), chunk);  // full: the anchor
  CHECK(s.record().decision.backbone == 0);
  CHECK(s.record().xi.img_front == 0.f);
  eval::OwnedObservation moved = obs;
  const int w = moved.views[0].width;
  for (int k = 0; k < 3; ++k) moved.pixels[0][size_t(w + 1) * 3 + k] = uint8_t(255 - moved.pixels[0][size_t(w + 1) * 3 + k]);
  s.step(moved.view(), chunk);  // reuse (stride): still against the first frame
  CHECK(s.record().decision.backbone == 3);
  const float first = s.record().xi.img_front;
  CHECK(first > 0.f);
  s.step(moved.view(), chunk);  // the same frame, the anchor unchanged: the same change
  CHECK(s.record().xi.img_front == first);
  s.step(moved.view(), chunk);  // full again: this frame becomes the anchor
  CHECK(s.record().decision.backbone == 0);
  s.step(moved.view(), chunk);
  CHECK(s.record().xi.img_front == 0.f);
  CHECK(s.record().scheduler_flops >= 2.0 * 3 * moved.views[0].height * w);
}

TEST_CASE("ladder: force_cheapest_next takes the most reuse the mask allows for one step, then the policy decides again") {
  GoldenFlow g;
  auto full = make_scheduling_policy("full");
  ScheduledPolicy sp(*g.policy, *full);
  sp.reset(1, 100);
  sp.ladder().force_cheapest_next();  // nothing cached yet: only (0, 0)
  CHECK(!sp.ladder().reuse_possible());
  sp.step(g.obs.view(), g.chunk);
  CHECK(sp.record().decision.backbone == 0);
  CHECK(sp.record().decision.head == 0);
  CHECK(sp.ladder().reuse_possible());
  const std::vector<float> fresh = g.chunk.data;
  sp.ladder().force_cheapest_next();
  sp.step(g.obs.view(), g.chunk);
  CHECK(sp.record().decision.backbone == 2);  // z_bar reused for this step alone
  CHECK(sp.record().decision.head == 2);      // every refinement step after the first reused
  CHECK(sp.record().flops < 0.5 * g.policy->model().full_step_flops());
  sp.step(g.obs.view(), g.chunk);
  CHECK(sp.record().decision.backbone == 0);  // the policy's own choice again
  CHECK(g.chunk.data == fresh);               // same observation, full compute: the same chunk
  // Under --max-reuse 1 a reuse step forces the next one full: the mask wins.
  LadderOptions lo;
  lo.max_reuse_steps = 1;
  ScheduledPolicy capped(*g.policy, *full, lo);
  capped.reset(1, 100);
  capped.step(g.obs.view(), g.chunk);
  capped.ladder().force_cheapest_next();
  capped.step(g.obs.view(), g.chunk);
  CHECK(capped.record().decision.backbone == 2);
  CHECK(!capped.ladder().reuse_possible());
  capped.ladder().force_cheapest_next();
  capped.step(g.obs.view(), g.chunk);
  CHECK(capped.record().decision.backbone == 0);
}
