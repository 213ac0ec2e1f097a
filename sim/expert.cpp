// Deterministic float math on every x86/ARM machine: no fused multiply-add contraction in this file.
#pragma GCC optimize("fp-contract=off")
#include "sim/expert.h"

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <vector>

namespace evla::sim {

namespace {

constexpr double kHover = 0.10;      // m above the grasp point
constexpr double kLiftZ = 0.15;      // TCP height while carrying
constexpr double kStepPos = 0.03;    // m per action (below the 0.05 clamp)
constexpr double kStepRot = 0.2;     // rad per action
constexpr int kCloseTicks = 3;
constexpr int kOpenTicks = 3;

enum class Ph {
  Approach, Descend, Close, Lift, Transport, Lower, Release, Retreat,  // pick and place
  DApproach, DDescend, DClose, DPull, DRelease, DRetreat,              // open drawer
  CApproach, CDescend, CPush, CRetreat                                 // close drawer
};

struct Waypoint {
  V3 p;
  double yaw = 0;      // about world z, relative to the pointing-down orientation
  double grip = 1;     // gripper command 0 close .. 1 open
  int dwell = 0;       // > 0: a timed phase of that many ticks
};

double dist_xy(V3 a, V3 b) { return std::hypot(a.x - b.x, a.y - b.y); }

double yaw_of(const M3& r) {
  M3 rel = r * transpose(tcp_down_rotation());
  return std::atan2(rel.m[1][0], rel.m[0][0]);
}

class Expert final : public Agent {
 public:
  Expert(const Env& env, int horizon)
      : env_(env), horizon_(horizon), plan_pos_(size_t(horizon) + 1), plan_rot_(size_t(horizon) + 1), plan_phase_(size_t(horizon) + 1),
        plan_dwell_(size_t(horizon) + 1) {}
  int horizon() const override { return horizon_; }
  void reset(uint64_t) override {
    const TaskId t = env_.scene().task;
    phase_ = t == TaskId::OpenDrawer ? Ph::DApproach : (t == TaskId::CloseDrawer ? Ph::CApproach : Ph::Approach);
    phase_start_ = 0;
    grasp_yaw_set_ = false;
    offset_ = V3{};
    offset_set_ = false;
    have_plan_ = false;
    last_pick_ = -1;
  }

  StepResult act(const SimObservation& obs, float* chunk) override {
    auto t0 = std::chrono::steady_clock::now();
    update_phase(obs.time_s);
    // Plan open-loop from the commanded pose through the following phases.
    const World& w = env_.world();
    V3 vp = w.tcp_command().p;
    M3 vr = w.tcp_command().r;
    // Latency compensation: while this call "thinks", the previous chunk keeps executing. Estimate
    // the latency as the last call's (time since the last call minus the actions executed since the
    // switch) and plan from where the previous plan will be when this chunk takes over.
    double lat = 0;
    if (last_pick_ >= 0) {
      lat = std::clamp((obs.time_s - last_call_time_) - last_pick_ * kControlDt, 0.0, 0.5);
      double f = last_pick_ + lat / kControlDt;
      int i0 = std::min(int(f), horizon_);
      double fr = i0 < horizon_ ? f - i0 : 0.0;
      V3 shift = vp - plan_pos_[last_pick_];  // clamps and wind-up since the plan
      vp = (i0 < horizon_ ? plan_pos_[i0] * (1 - fr) + plan_pos_[i0 + 1] * fr : plan_pos_[horizon_]) + shift;
      // Re-orthonormalised: the plan inherits vr's scale error, and this product squares it
      // every call (1e-16 -> overflow after ~60 calls, e.g. a long episode replanned every tick).
      vr = orthonormalized(plan_rot_[fr > 0.5 ? i0 + 1 : i0] * transpose(plan_rot_[last_pick_]) * vr);
    }
    Ph vph = phase_;
    int dwell_done = int(std::lround((obs.time_s - phase_start_) / kControlDt));
    plan_time_ = obs.time_s + lat;
    last_call_time_ = obs.time_s;
    have_plan_ = true;
    plan_pos_[0] = vp;
    plan_rot_[0] = vr;
    plan_phase_[0] = vph;
    plan_dwell_[0] = dwell_done;
    for (int i = 0; i < horizon_; ++i) {
      double ahead = (i + 1) * kControlDt + lat;
      Waypoint wp = waypoint(vph, vp, ahead);
      V3 d = wp.p - vp;
      double n = norm(d);
      if (n > kStepPos) d = d * (kStepPos / n);
      M3 rt = rot_z(wp.yaw) * tcp_down_rotation();
      V3 dr = rot_log(rt * transpose(vr));
      double nr = norm(dr);
      if (nr > kStepRot) dr = dr * (kStepRot / nr);
      vp = vp + d;
      vr = rot_exp(dr) * vr;
      float* a = chunk + i * kActionDim;
      a[0] = float(d.x); a[1] = float(d.y); a[2] = float(d.z);
      a[3] = float(dr.x); a[4] = float(dr.y); a[5] = float(dr.z);
      a[6] = float(wp.grip);
      // Virtual phase progress for the rest of the chunk.
      if (wp.dwell > 0) {
        if (++dwell_done >= wp.dwell) {
          vph = next(vph);
          dwell_done = 0;
        }
      } else if (norm(wp.p - vp) < 1e-3 && norm(rot_log(rt * transpose(vr))) < 0.02 && !terminal(vph)) {
        vph = next(vph);
        dwell_done = 0;
      }
      plan_pos_[i + 1] = vp;
      plan_rot_[i + 1] = vr;
      plan_phase_[i + 1] = vph;
      plan_dwell_[i + 1] = dwell_done;
    }
    StepResult r;
    r.wall_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    r.flops = 0;
    return r;
  }

 private:
  static bool terminal(Ph p) { return p == Ph::Retreat || p == Ph::DRetreat || p == Ph::CRetreat; }
  static Ph next(Ph p) { return terminal(p) ? p : Ph(int(p) + 1); }

  // Predicted position of the target object `ahead` seconds from now (leads the conveyor belt).
  V3 target_pos(double ahead) const {
    const World& w = env_.world();
    const TaskScene& sc = env_.scene();
    V3 p = w.object_pose(sc.target).p;
    if (sc.task == TaskId::ConveyorPick && !w.holding(sc.target)) {
      const BeltInfo& b = w.belt();
      bool on_belt = p.z < b.centre.z + b.size.z / 2 + 0.04 && std::fabs(p.x - b.centre.x) < b.size.x / 2 &&
                     std::fabs(p.y - b.centre.y) < b.size.y / 2;
      if (on_belt) p = p + b.dir * (b.speed * ahead);
    }
    return p;
  }
  double target_yaw() {
    const World& w = env_.world();
    const TaskScene& sc = env_.scene();
    double cy = yaw_of(w.object_pose(sc.target).r);
    double cur = yaw_of(w.tcp_command().r);
    double best = cy, bd = 1e9;
    for (int k = -3; k <= 3; ++k) {
      double y = wrap_pi(cy + k * M_PI / 2);
      double dd = std::fabs(wrap_pi(y - cur));
      if (dd < bd && std::fabs(y) < 2.0) {
        bd = dd;
        best = y;
      }
    }
    return best;
  }
  V3 place_point() const {
    const World& w = env_.world();
    const TaskScene& sc = env_.scene();
    switch (sc.task) {
      case TaskId::Stack: {
        V3 b = w.object_pose(sc.reference).p;
        return {b.x, b.y, b.z + 0.02};
      }
      case TaskId::MoveNear: {
        V3 b = w.object_pose(sc.reference).p;
        V3 a0 = w.objects()[sc.target].start;
        V3 d = normalized(V3{a0.x - b.x, a0.y - b.y, 0});
        return {b.x + 0.065 * d.x, b.y + 0.065 * d.y, 0.0};
      }
      default:
        return {sc.place.x, sc.place.y, sc.plate_top};
    }
  }

  Waypoint waypoint(Ph ph, V3 vp, double ahead) {
    const World& w = env_.world();
    const TaskScene& sc = env_.scene();
    Waypoint wp;
    if (!grasp_yaw_set_ && sc.target >= 0) {
      grasp_yaw_ = target_yaw();
      grasp_yaw_set_ = true;
    }
    switch (ph) {
      case Ph::Approach: {
        V3 o = target_pos(ahead);
        wp.p = o + V3{0, 0, kHover};
        // Low and off to the side (a missed grasp, a nudged cube): straight up first, clear of it.
        if (vp.z < wp.p.z - 0.02 && dist_xy(vp, o) > 0.02) wp.p = {vp.x, vp.y, wp.p.z};
        wp.yaw = grasp_yaw_;
        wp.grip = 1;
        break;
      }
      case Ph::Descend: {
        wp.p = target_pos(ahead);
        wp.yaw = grasp_yaw_;
        wp.grip = 1;
        break;
      }
      case Ph::Close: {
        wp.p = sc.task == TaskId::ConveyorPick && !w.holding(sc.target) ? target_pos(ahead) : vp;
        wp.yaw = grasp_yaw_;
        wp.grip = 0;
        wp.dwell = kCloseTicks;
        break;
      }
      case Ph::Lift:
        wp.p = {vp.x, vp.y, kLiftZ};
        wp.yaw = grasp_yaw_;
        wp.grip = 0;
        break;
      case Ph::Transport: {
        V3 q = place_point();
        wp.p = {q.x - offset_.x, q.y - offset_.y, kLiftZ};
        wp.yaw = grasp_yaw_;
        wp.grip = 0;
        break;
      }
      case Ph::Lower: {
        V3 q = place_point();
        wp.p = {q.x - offset_.x, q.y - offset_.y, q.z + 0.02 + 0.006 - offset_.z};
        wp.yaw = grasp_yaw_;
        wp.grip = 0;
        break;
      }
      case Ph::Release:
        wp.p = vp;
        wp.yaw = grasp_yaw_;
        wp.grip = 1;
        wp.dwell = kOpenTicks;
        break;
      case Ph::Retreat:
        wp.p = {vp.x, vp.y, 0.25};
        wp.yaw = grasp_yaw_;
        wp.grip = 1;
        break;
      // --- open drawer: grasp the bar from above with the fingers closing along x, pull.
      case Ph::DApproach:
        wp.p = w.drawer_handle() + V3{0, 0, kHover};
        if (vp.z < wp.p.z - 0.02 && dist_xy(vp, w.drawer_handle()) > 0.02) wp.p = {vp.x, vp.y, wp.p.z};
        wp.yaw = M_PI / 2;
        wp.grip = 0.6;
        break;
      case Ph::DDescend:
        wp.p = w.drawer_handle() + V3{0, 0, -0.01};
        wp.yaw = M_PI / 2;
        wp.grip = 0.6;
        break;
      case Ph::DClose:
        wp.p = vp;
        wp.yaw = M_PI / 2;
        wp.grip = 0;
        wp.dwell = kCloseTicks;
        break;
      case Ph::DPull:
        wp.p = w.drawer().handle0 + V3{-0.21, 0, 0} - offset_;
        wp.yaw = M_PI / 2;
        wp.grip = 0;
        break;
      case Ph::DRelease:
        wp.p = vp;
        wp.yaw = M_PI / 2;
        wp.grip = 1;
        wp.dwell = kOpenTicks;
        break;
      case Ph::DRetreat:
        wp.p = {vp.x, vp.y, 0.25};
        wp.yaw = M_PI / 2;
        break;
      // --- close drawer: closed gripper in front of the bar, push it home.
      case Ph::CApproach:
        wp.p = w.drawer_handle() + V3{-0.045, 0, kHover};
        wp.grip = 0;
        break;
      case Ph::CDescend:
        wp.p = w.drawer_handle() + V3{-0.045, 0, -0.005};
        wp.grip = 0;
        break;
      case Ph::CPush:
        wp.p = w.drawer().handle0 + V3{-0.0175 + 0.012, 0, -0.005};
        wp.grip = 0;
        break;
      case Ph::CRetreat:
        wp.p = {vp.x - 0.05, vp.y, 0.25};
        wp.grip = 0;
        break;
    }
    return wp;
  }

  void set_phase(Ph p, double t) {
    if (std::getenv("EVLA_SIM_DEBUG")) {
      const World& w = env_.world();
      Pose a = w.tcp_pose();
      std::fprintf(stderr, "t=%.2f phase %d -> %d tcp %.3f %.3f %.3f open %.2f drawer %.3f\n", t, int(phase_), int(p),
                   a.p.x, a.p.y, a.p.z, w.gripper_opening(), w.drawer_position());
    }
    phase_ = p;
    phase_start_ = t;
  }

  // Works out where the last chunk got to (the commanded pose is matched against the poses the plan
  // predicted, ties broken by the elapsed time), then applies the events only the world knows:
  // grasped, dropped, missed, released.
  void update_phase(double now) {
    const World& w = env_.world();
    const TaskScene& sc = env_.scene();
    const Pose cmd = w.tcp_command();
    const Pose act = w.tcp_pose();
    if (have_plan_) {
      int k_time = int(std::lround((now - plan_time_) / kControlDt));
      double best = 1e9;
      for (int k = 0; k <= horizon_; ++k) best = std::min(best, norm(plan_pos_[k] - cmd.p));
      int pick = -1;
      for (int k = 0; k <= horizon_; ++k)
        if (norm(plan_pos_[k] - cmd.p) < best + 0.002 && (pick < 0 || std::abs(k - k_time) < std::abs(pick - k_time)))
          pick = k;
      last_pick_ = pick;
      if (plan_phase_[pick] != phase_) set_phase(plan_phase_[pick], now - plan_dwell_[pick] * kControlDt);
      else if (pick > 0) phase_start_ = now - plan_dwell_[pick] * kControlDt;
    }
    if (std::getenv("EVLA_SIM_DEBUG2")) {
      Waypoint wp = waypoint(phase_, cmd.p, 0.0);
      std::fprintf(stderr, "  t=%.2f ph %d wp %.3f %.3f %.3f yaw %.2f cmd %.3f %.3f %.3f yaw %.2f act %.3f %.3f %.3f\n", now,
                   int(phase_), wp.p.x, wp.p.y, wp.p.z, wp.yaw, cmd.p.x, cmd.p.y, cmd.p.z, yaw_of(cmd.r), act.p.x,
                   act.p.y, act.p.z);
    }
    const bool held = sc.target >= 0 && w.holding(sc.target);
    const bool drawer_held = w.has_drawer() && w.held_body() == w.drawer().body;
    // The object, the goal or the handle moved away from where the plan goes (a nudge, the belt's
    // speed changed): threshold on the xy distance.
    constexpr double kMoved = 0.025;
    switch (phase_) {
      case Ph::Approach:
      case Ph::Descend:
      case Ph::Close:
        if (held) {
          offset_ = w.object_pose(sc.target).p - act.p;
          set_phase(Ph::Lift, now);
        } else if (phase_ != Ph::Approach && dist_xy(target_pos(0), cmd.p) > kMoved) {
          set_phase(Ph::Approach, now);  // the cube is not under the gripper any more: approach again
        }
        break;
      case Ph::Lift:
      case Ph::Transport:
      case Ph::Lower:
        if (!held) {
          grasp_yaw_set_ = false;
          set_phase(Ph::Approach, now);  // missed or dropped: open and try again
        } else if (!offset_set_) {
          offset_ = w.object_pose(sc.target).p - act.p;
        } else if (phase_ == Ph::Lower && dist_xy(w.object_pose(sc.target).p, place_point()) > kMoved) {
          set_phase(Ph::Transport, now);  // the goal moved: carry it over again
        }
        break;
      case Ph::Release:
        if (held && dist_xy(w.object_pose(sc.target).p, place_point()) > kMoved) set_phase(Ph::Transport, now);
        break;
      case Ph::Retreat:
        // Released off the goal (it moved during an open-loop chunk) and now at rest: pick it up again.
        if (!held && !env_.success() && norm(w.object_velocity(sc.target)) < 0.05) {
          grasp_yaw_set_ = false;
          set_phase(Ph::Approach, now);
        }
        break;
      case Ph::DApproach:
      case Ph::DDescend:
      case Ph::DClose:
        if (drawer_held) {
          offset_ = w.drawer_handle() - act.p;
          set_phase(Ph::DPull, now);
        } else if (phase_ != Ph::DApproach && dist_xy(w.drawer_handle(), cmd.p) > kMoved) {
          set_phase(Ph::DApproach, now);  // the handle moved
        }
        break;
      case Ph::DPull:
        if (!drawer_held) set_phase(Ph::DApproach, now);
        break;
      case Ph::DRelease:
      case Ph::DRetreat:
        // A chunk ran past a missed grasp (the handle moved under it): the drawer is still shut.
        if (!drawer_held && !env_.success()) set_phase(Ph::DApproach, now);
        break;
      default:
        break;
    }
    offset_set_ = phase_ == Ph::Lift || phase_ == Ph::Transport || phase_ == Ph::Lower || phase_ == Ph::DPull;
  }

  const Env& env_;
  int horizon_;
  Ph phase_ = Ph::Approach;
  double phase_start_ = 0;
  bool grasp_yaw_set_ = false;
  double grasp_yaw_ = 0;
  V3 offset_;
  bool offset_set_ = false;
  bool have_plan_ = false;
  double plan_time_ = 0;
  double last_call_time_ = 0;
  int last_pick_ = -1;
  std::vector<V3> plan_pos_;
  std::vector<M3> plan_rot_;
  std::vector<Ph> plan_phase_;
  std::vector<int> plan_dwell_;
};

}  // namespace

std::unique_ptr<Agent> make_expert(const Env& env, int horizon) { return std::make_unique<Expert>(env, horizon); }

}  // namespace evla::sim
