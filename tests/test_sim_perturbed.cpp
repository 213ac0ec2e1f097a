// The perturbed variant: visual_matching's scenes plus one state-triggered perturbation per episode
// (docs/SIM.md "Perturbed variant").
#include <doctest/doctest.h>

#include <cmath>
#include <nlohmann/json.hpp>

#include "sim/expert.h"
#include "sim/record.h"
#include "sim/runner.h"

using namespace evla::sim;

namespace {
double dxy(V3 a, V3 b) { return std::hypot(a.x - b.x, a.y - b.y); }

EnvConfig config(TaskId t, Variant v, bool render = false) {
  EnvConfig c;
  c.task = t;
  c.variant = v;
  c.render = render;
  return c;
}

// The world one physics step before the end of a tick.
struct Snapshot {
  bool success = false, held = false;
  V3 tcp, target, handle, place, reference;
  double drawer = 0;
  std::vector<V3> objects;
};
Snapshot snapshot(const Env& env) {
  const World& w = env.world();
  const TaskScene& sc = env.scene();
  Snapshot s;
  s.success = env.success();
  s.held = sc.target >= 0 && w.holding(sc.target);
  s.tcp = w.tcp_pose().p;
  if (sc.target >= 0) s.target = w.object_pose(sc.target).p;
  if (sc.reference >= 0) s.reference = w.object_pose(sc.reference).p;
  if (w.has_drawer()) {
    s.handle = w.drawer_handle();
    s.drawer = w.drawer_position();
  }
  s.place = sc.place;
  for (size_t i = 0; i < w.objects().size(); ++i) s.objects.push_back(w.object_pose(int(i)).p);
  return s;
}

struct Event {
  int transitions = 0;  // ticks at whose end `applied` turned true (must be 1)
  int tick = -1;        // ticks elapsed at the transition
  Snapshot before, after;
};

// The expert, `exec` actions per call, no latency, the perturbation watched tick by tick.
Event drive(Env& env, Agent& ex, uint64_t seed, bool& success, int exec = 8) {
  env.reset(seed);
  ex.reset(seed);
  SimObservation obs = env.make_observation();
  std::vector<float> chunk(size_t(ex.horizon()) * kActionDim);
  Event ev;
  bool was = env.perturbation().applied;
  success = false;
  int tick = 0;
  while (tick < env.step_limit() && !success) {
    env.observe(obs);
    ex.act(obs, chunk.data());
    for (int a = 0; a < exec && tick < env.step_limit() && !success; ++a) {
      env.set_action(&chunk[size_t(a) * kActionDim]);
      Snapshot pre;
      for (int k = 0; k < kStepsPerTick; ++k) {
        if (k == kStepsPerTick - 1) pre = snapshot(env);
        env.step_physics();
      }
      ++tick;
      if (env.perturbation().applied != was) {
        ++ev.transitions;
        ev.tick = tick;
        ev.before = pre;
        ev.after = snapshot(env);
        was = true;
      }
      success = env.success();
    }
  }
  return ev;
}

// The cube poses and the belt, drawer and plate after an episode.
std::vector<double> final_state(const Env& env) {
  std::vector<double> v;
  const World& w = env.world();
  for (size_t i = 0; i < w.objects().size(); ++i) {
    const Pose p = w.object_pose(int(i));
    v.insert(v.end(), {p.p.x, p.p.y, p.p.z, p.r.m[0][0], p.r.m[1][0]});
  }
  const Pose t = w.tcp_pose();
  v.insert(v.end(), {t.p.x, t.p.y, t.p.z, w.drawer_position(), w.belt().speed, env.scene().place.x,
                     env.scene().place.y, double(w.physics_steps())});
  return v;
}
}  // namespace

TEST_CASE("sim perturbed: names round trip; a bad variant lists the three") {
  for (Variant v : {Variant::VisualMatching, Variant::VariantAggregation, Variant::Perturbed})
    CHECK(parse_variant(variant_name(v)) == v);
  CHECK(variant_name(Variant::Perturbed) == "perturbed");
  std::string msg;
  try {
    parse_variant("shaken");
  } catch (const SimError& e) {
    msg = e.what();
  }
  CHECK(msg.find("unknown variant 'shaken'") != std::string::npos);
  CHECK(msg.find("visual_matching, variant_aggregation, perturbed") != std::string::npos);
  CHECK(perturbation_kind_name(PerturbationKind::TargetNudge) == "target_nudge");
  CHECK(perturbation_kind_name(PerturbationKind::GoalNudge) == "goal_nudge");
  CHECK(perturbation_kind_name(PerturbationKind::DrawerShift) == "drawer_shift");
  CHECK(perturbation_kind_name(PerturbationKind::BeltSpeed) == "belt_speed");
  CHECK(perturbation_phase_name(PerturbationPhase::Carry) == "carry");
}

TEST_CASE("sim perturbed: the base scene of a seed is visual_matching's, pixel for pixel") {
  for (TaskId t : all_tasks()) {
    Env a(config(t, Variant::VisualMatching, true)), b(config(t, Variant::Perturbed, true));
    for (uint64_t seed : {uint64_t(3), uint64_t(40)}) {
      INFO(task_name(t), " seed ", seed);
      a.reset(seed);
      b.reset(seed);
      const World &wa = a.world(), &wb = b.world();
      REQUIRE(wa.objects().size() == wb.objects().size());
      for (size_t i = 0; i < wa.objects().size(); ++i) {
        const Pose pa = wa.object_pose(int(i)), pb = wb.object_pose(int(i));
        CHECK(pa.p.x == pb.p.x);
        CHECK(pa.p.y == pb.p.y);
        CHECK(pa.p.z == pb.p.z);
        CHECK(pa.r.m[0][1] == pb.r.m[0][1]);
      }
      CHECK(a.scene().place.x == b.scene().place.x);
      CHECK(a.scene().place.y == b.scene().place.y);
      CHECK(wa.drawer_position() == wb.drawer_position());
      CHECK(wa.belt().speed == wb.belt().speed);
      CHECK(wa.visuals().size() == wb.visuals().size());
      SimObservation oa = a.make_observation(), ob = b.make_observation();
      a.observe(oa);
      b.observe(ob);
      CHECK(oa.images[0] == ob.images[0]);
      // Planned, not yet applied; the other variants plan nothing.
      CHECK(b.perturbation().kind != PerturbationKind::None);
      CHECK_FALSE(b.perturbation().applied);
      CHECK(b.perturbation().tick == -1);
      CHECK(a.perturbation().kind == PerturbationKind::None);
    }
  }
}

TEST_CASE("sim perturbed: one perturbation per episode, inside its phase, of the documented size; the scene stays valid") {
  int phases[2] = {0, 0};
  for (TaskId t : all_tasks()) {
    Env env(config(t, Variant::Perturbed));
    auto ex = make_expert(env);
    for (uint64_t seed = 0; seed < 6; ++seed) {
      INFO(task_name(t), " seed ", seed);
      bool success = false;
      const Event ev = drive(env, *ex, seed, success);
      const Perturbation& p = env.perturbation();
      CHECK(success);
      REQUIRE(ev.transitions == 1);
      CHECK(p.applied);
      CHECK(p.tick == ev.tick);
      CHECK(p.time_s == doctest::Approx(ev.tick * kControlDt));
      CHECK(p.tick >= 1);
      CHECK_FALSE(ev.before.success);  // never once the task is complete
      ++phases[int(p.phase)];
      const World& w = env.world();
      const TaskScene& sc = env.scene();
      // Inside the phase (one physics step before the end of the tick: 2 ms of motion).
      if (p.phase == PerturbationPhase::Approach) {
        CHECK_FALSE(ev.before.held);
        const V3 at = w.has_drawer() ? ev.before.handle : ev.before.target;
        CHECK(norm(ev.before.tcp - at) <= p.trigger_distance + 0.005);
        CHECK(p.trigger_distance >= 0.12);
        CHECK(p.trigger_distance <= 0.17);
      } else {
        CHECK(ev.before.held);
        CHECK(ev.before.target.z >= 0.069);
      }
      const double m = norm(p.displacement);
      switch (p.kind) {
        case PerturbationKind::TargetNudge:
          CHECK(p.phase == PerturbationPhase::Approach);
          CHECK(m >= 0.04 - 1e-9);
          CHECK(m <= 0.06 + 1e-9);
          CHECK(p.object == sc.target);
          // The cube moved by the displacement (plus 2 ms of its own motion) and rests on the table.
          CHECK(dxy(ev.after.target, ev.before.target + p.displacement) < 0.003);
          CHECK(ev.after.target.z == doctest::Approx(0.02).epsilon(0.1));
          break;
        case PerturbationKind::GoalNudge:
          CHECK(p.phase == PerturbationPhase::Carry);
          CHECK(m >= 0.04 - 1e-9);
          CHECK(m <= 0.07 + 1e-9);
          if (sc.reference >= 0) {
            CHECK(p.object == sc.reference);
            CHECK(dxy(ev.after.reference, ev.before.reference + p.displacement) < 0.003);
          } else {
            CHECK(p.subject == "plate");
            CHECK(dxy(ev.after.place, ev.before.place + p.displacement) < 1e-12);
          }
          break;
        case PerturbationKind::DrawerShift:
          CHECK(std::fabs(p.displacement.x) >= 0.04 - 1e-9);
          CHECK(std::fabs(p.displacement.x) <= 0.07 + 1e-9);
          CHECK(ev.after.drawer - ev.before.drawer == doctest::Approx(-p.displacement.x).epsilon(0.05));
          // Pulled open toward -x (open_drawer) / pushed back toward +x (close_drawer), still unsolved.
          CHECK((t == TaskId::OpenDrawer ? p.displacement.x < 0 : p.displacement.x > 0));
          CHECK(ev.after.drawer <= 0.25);
          if (t == TaskId::OpenDrawer) CHECK(ev.after.drawer < 0.15);
          else CHECK(ev.after.drawer > 0.05);
          break;
        case PerturbationKind::BeltSpeed:
          CHECK(p.belt_speed_before >= 0.03);
          CHECK((p.belt_speed_after == 0.0 || p.belt_speed_after - p.belt_speed_before >= 0.035 - 1e-9));
          break;
        case PerturbationKind::None:
          FAIL("no perturbation planned");
      }
      // Valid scene: a nudged cube inside the workspace and clear of every other resting cube (and of
      // the plate); a nudged plate inside the workspace and off the belt.
      if (p.object >= 0) {
        const V3 o = ev.after.objects[size_t(p.object)];
        CHECK(o.x >= 0.33 - 1e-9);
        CHECK(o.x <= 0.67 + 1e-9);
        CHECK(std::fabs(o.y) <= 0.30 + 1e-9);
        for (size_t i = 0; i < ev.after.objects.size(); ++i)
          if (int(i) != p.object && !(int(i) == sc.target && ev.before.held)) CHECK(dxy(ev.after.objects[i], o) >= 0.07 - 0.003);
        if (sc.plate_radius > 0) CHECK(dxy(o, ev.after.place) >= 0.12 - 0.003);
        if (t == TaskId::MoveNear) CHECK(dxy(ev.after.target, ev.after.reference) >= 0.12 - 0.003);
      }
      if (p.subject == "plate") {
        CHECK(std::fabs(ev.after.place.y) <= 0.30 + 1e-9);
        if (w.belt().geom) {
          CHECK(ev.after.place.x >= 0.30 - 1e-9);
          CHECK(ev.after.place.x + 0.07 < w.belt().centre.x - w.belt().size.x / 2);
        } else {
          CHECK(ev.after.place.x >= 0.33 - 1e-9);
        }
      }
    }
  }
  // Both phases are drawn across seeds.
  CHECK(phases[0] > 0);
  CHECK(phases[1] > 0);
}

TEST_CASE("sim perturbed: a seed replays bit for bit; the runner and episode.json carry the event") {
  for (TaskId t : {TaskId::PickPlace, TaskId::ConveyorPick, TaskId::OpenDrawer}) {
    Env env(config(t, Variant::Perturbed));
    auto ex = make_expert(env);
    RunnerOptions o;
    EpisodeResult r1 = run_episode(env, *ex, 21, o);
    const Perturbation p1 = env.perturbation();
    const std::vector<double> s1 = final_state(env);
    EpisodeResult r2 = run_episode(env, *ex, 21, o);
    const Perturbation p2 = env.perturbation();
    INFO(task_name(t));
    CHECK(r1.success);
    CHECK(r1.ticks == r2.ticks);
    CHECK(p1.applied);
    CHECK(p1.tick == p2.tick);
    CHECK(p1.tick < r1.ticks);
    CHECK(p1.displacement.x == p2.displacement.x);
    CHECK(p1.displacement.y == p2.displacement.y);
    CHECK(s1 == final_state(env));
    RecordInfo info;
    info.perturbation = p1;
    const nlohmann::json j = nlohmann::json::parse(episode_json(r1, info));
    CHECK(j["variant"] == "perturbed");
    CHECK(j["perturbation"]["kind"] == perturbation_kind_name(p1.kind));
    CHECK(j["perturbation"]["tick"] == p1.tick);
    CHECK(j["perturbation"]["applied"] == true);
    CHECK(j["perturbation"]["displacement_m"].size() == 3);
    CHECK(nlohmann::json::parse(episode_json(r1, RecordInfo{})).count("perturbation") == 0);
  }
}

TEST_CASE("sim perturbed: the expert succeeds with one action per call and with 72 ms latency") {
  for (TaskId t : all_tasks()) {
    Env env(config(t, Variant::Perturbed));
    auto ex = make_expert(env);
    RunnerOptions o;
    o.execute_actions = 1;
    EpisodeResult a = run_episode(env, *ex, 7, o);
    CHECK_MESSAGE(a.success, task_name(t), " execute 1");
    CHECK(env.perturbation().applied);
    o.execute_actions = 8;
    o.latency = LatencyMode::Fixed;
    o.fixed_latency_s = 0.072;
    EpisodeResult b = run_episode(env, *ex, 8, o);
    CHECK_MESSAGE(b.success, task_name(t), " latency 72 ms");
    CHECK(env.perturbation().applied);
  }
}
