#include "scheduler/compute_ladder.h"

#include <chrono>
#include <cmath>
#include <cstring>

#include "kernels/kernels.h"
#include "core/error.h"
#include "scheduler/instruction_code.h"

namespace evla::sched {

ComputeLadder::ComputeLadder(VlaModel& model, SchedulingPolicy& policy, LadderOptions opt)
    : model_(model),
      policy_(policy),
      opt_(opt),
      probe_(model),
      motion_(opt.motion),
      image_(model.config().image.cameras, model.config().image.height, model.config().image.width),
      plan_(model.config().head.horizon, model.config().head.action_dim, opt.executed_actions) {
  const ModelConfig& c = model.config();
  L_ = c.llm.layers;
  M_ = c.head.steps;
  if (opt_.level1 == Level1Form::FirstCamera) {
    if (opt_.probe != ProbeMode::LastProbe)
      throw Error("--level1 camera needs --probe last-probe: camera 0's reuse is decided before vision runs");
    model.enable_prefix_reuse();  // throws for one camera
  }
  if (opt_.head_shift < 0) throw Error("ladder: head_shift must be >= 0, not " + std::to_string(opt_.head_shift));
  if (opt_.head_within && opt_.head_shift > 0) throw Error("ladder: within-call and aligned head reuse exclude each other");
  caches_ = make_ladder_caches(model, opt_.head_shift);
  probe_cache_bytes_ = probe_.bytes();
}

void ComputeLadder::begin_episode(uint64_t seed, int max_steps) {
  policy_.reset(seed);
  probe_.clear();
  motion_.reset();
  image_.reset();
  plan_.reset();
  plan_flops_ = 0;
  t_ = -1;
  max_steps_ = std::max(1, max_steps);
  have_full_ = have_deltas_ = false;
  head_moves_ = 0;
  window_left_ = window_level_ = 0;
  since_full_ = since_backbone_ = camera_refreshes_ = 0;
  prefix_clean_ = false;
  non_finite_ = 0;
  last_rho_ = 1.f;
}

void ComputeLadder::align_noise_tail(Tensor& x0) const {
  // The moved deltas' tail repeats the cached last row, computed (at the last full head, moved
  // since) from the noise now in row K - 1 - moved: give the tail rows that noise too, so x^1
  // and the deltas agree there. (Past the whole chunk no row of x^0 holds it: left as is.)
  const int64_t K = x0.rows(), s = int64_t(opt_.head_shift) * head_moves_;
  if (s <= 0 || s >= K) return;
  for (int64_t r = K - s; r < K; ++r) std::memcpy(x0.row(r), x0.row(K - 1 - s), x0.cols() * sizeof(float));
}

namespace {
using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}
}  // namespace

void ComputeLadder::begin_step(std::span<const float> state, std::span<const ImageView> images) {
  ++t_;
  if (opt_.head_shift > 0 && t_ > 0 && have_deltas_) {
    ++head_moves_;
    caches_->shift_deltas();
  }
  rec_ = StepRecord{};
  decided_ = false;
  keep_cache_ = false;
  const auto t0 = Clock::now();
  state_ok_ = motion_.update(state, xi_);
  xi_.img_front = xi_.img_wrist = 0.f;
  if (!images.empty()) {
    float img[ImageChange::kSignals];
    image_.measure(images, img);  // NaN for a missing camera: the step is forced full
    xi_.img_front = img[0];
    xi_.img_wrist = img[1];
    rec_.scheduler_flops += image_.flops();
  }
  rec_.scheduler_seconds += seconds_since(t0);
  xi_.progress = static_cast<float>(t_) / static_cast<float>(max_steps_);
  xi_.age = static_cast<float>(since_backbone_) / 4.f;
  xi_.rho = last_rho_;
  xi_.plan_trans = plan_.trans();
  xi_.plan_grip = plan_.grip();
  rec_.scheduler_flops += plan_flops_;
  plan_flops_ = 0;
}

void ComputeLadder::end_step(const ActionChunk& chunk) {
  const bool fresh = decided_ && rec_.decision.head < kHeadLevels - 1;
  const auto t0 = Clock::now();
  plan_.update(chunk, fresh);
  rec_.scheduler_seconds += seconds_since(t0);
  if (fresh) plan_flops_ = plan_.flops();
}

bool ComputeLadder::output_finite(const SegmentId& seg, const SegmentIO& io) const {
  return caches_->output_finite(seg, static_cast<int>(io.output.rows()));
}

bool ComputeLadder::backbone_ready() const { return have_full_ && full_tokens_ == model_.tokens(); }

ActionMask ComputeLadder::current_mask() const {
  ActionMask m;
  if (window_left_ > 0) {
    m.backbone.fill(false);
    m.backbone[window_level_] = true;
  } else if (!backbone_ready() || (opt_.max_reuse_steps > 0 && since_full_ >= opt_.max_reuse_steps)) {
    m.backbone.fill(false);
    m.backbone[0] = true;
  }
  // Level 1 `camera` reuses camera 0's rows of the last full step: only while they are cached
  // from a finite step, and kFirstCameraRefreshes times before the next full step.
  if (opt_.level1 == Level1Form::FirstCamera &&
      (!prefix_clean_ || !model_.prefix_cached() || camera_refreshes_ >= kFirstCameraRefreshes))
    m.backbone[1] = false;
  if (!have_deltas_ && !opt_.head_within) {
    m.head.fill(false);
    m.head[0] = true;
  }
  return m;
}

void ComputeLadder::decide() {
  const auto t0 = Clock::now();
  rec_.mask = current_mask();
  rec_.in_window = window_left_ > 0;
  // The instruction is tokenised by Policy::step before the forward that calls this.
  static_assert(sizeof(xi_.task) / sizeof(xi_.task[0]) == kInstructionCodeDims);
  instruction_code(model_.text_ids(), xi_.task);
  Decision d;
  if (!xi_.finite() || !state_ok_) {
    // A non-finite signal never drives reuse: full compute, counted (docs/ROBUSTNESS.md,
    // "Scheduler safety"). It overrides a running reuse window too (safety before schedule shape).
    d = Decision{0, 0};
    rec_.mask = ActionMask::only(0, 0);
    rec_.in_window = false;
    window_left_ = 0;
    rec_.forced_full = true;
    ++non_finite_;
  } else if (cheapest_next_) {
    // The most reuse the mask allows for this step alone (lB = 2: a window of one step).
    d.backbone = rec_.mask.backbone[2] ? 2 : rec_.mask.backbone[1] ? 1 : clamp_backbone(0, rec_.mask);
    d.head = clamp_head(kHeadLevels - 1, rec_.mask);
  } else {
    d = policy_.decide(xi_, rec_.mask);
    rec_.scheduler_flops += policy_.flops();
  }
  cheapest_next_ = false;
  if (!rec_.mask.backbone_valid(d.backbone) || !rec_.mask.head_valid(d.head))
    throw Error("scheduler " + policy_.name() + " chose a masked action (lB " + std::to_string(d.backbone) +
                ", lH " + std::to_string(d.head) + ")");
  if (rec_.in_window) {
    --window_left_;
  } else if (d.backbone >= 2) {
    window_level_ = d.backbone;
    window_left_ = reuse_window(d.backbone) - 1;  // the steps after this one
  }
  const bool camera_level1 = d.backbone == 1 && opt_.level1 == Level1Form::FirstCamera;
  since_full_ = d.backbone == 0 ? 0 : since_full_ + 1;
  since_backbone_ = d.backbone == 0 || camera_level1 ? 0 : since_backbone_ + 1;
  camera_refreshes_ = d.backbone == 0 ? 0 : camera_refreshes_ + (camera_level1 ? 1 : 0);
  if (d.backbone == 0) image_.promote();  // this step's frames anchor the reuse that follows
  rec_.decision = d;
  rec_.xi = xi_;
  decided_ = true;
  rec_.scheduler_seconds += seconds_since(t0);
}

bool ComputeLadder::before(const SegmentId& seg, SegmentIO& io) {
  switch (seg.kind) {
    case SegmentKind::Vision:
      // Probe-first runs vision and layer 0 before deciding, unless a window forces the backbone
      // or no cache exists (then only (0, 0) is valid anyway).
      if (window_left_ > 0 || opt_.probe == ProbeMode::LastProbe || !backbone_ready()) decide();
      if (decided_ && rec_.decision.backbone == 1 && opt_.level1 == Level1Form::FirstCamera) model_.reuse_prefix_next();
      return decided_ && rec_.decision.backbone >= 2;
    case SegmentKind::LlmLayer: {
      int lb = decided_ ? rec_.decision.backbone : 0;
      if (lb >= 2) return true;
      // Level 1 `camera` runs every layer (the model reuses camera 0's rows itself); it leaves
      // the layer-skip caches (u) as they are.
      if (lb == 1 && opt_.level1 == Level1Form::FirstCamera) return false;
      if (seg.index == 0) return false;
      if (seg.index < L_ - 1) return lb == 1;
      // The last layer.
      const int T_in = static_cast<int>(io.input.rows());
      if (lb == 1) caches_->level1_input(T_in, opt_.level1 != Level1Form::PlainReuse);
      else if (!keep_cache_) caches_->save_u(T_in);
      return false;
    }
    case SegmentKind::HeadKv:
      // Levels 2-4 keep z_bar, so the cross-attention K/V computed from it stay valid.
      if (!decided_) decide();
      return rec_.decision.backbone >= 2;
    case SegmentKind::HeadPrepare:
      if (!decided_) decide();  // (only when L == 1 would this be reached undecided)
      return false;
    case SegmentKind::HeadStep: {
      if (seg.index == 0 && opt_.head_shift > 0 && rec_.decision.head > 0) align_noise_tail(io.input);
      if (!head_step_reused(rec_.decision.head, seg.index, M_)) return false;
      caches_->apply_delta(seg.index, opt_.head_within ? 0 : seg.index);
      return true;
    }
  }
  return false;
}

void ComputeLadder::after(const SegmentId& seg, SegmentIO& io, bool skipped) {
  if (seg.kind == SegmentKind::HeadStep && seg.index == M_ - 1) {
    // The head's last step ends the plan: total what ran.
    double f = rec_.scheduler_flops;
    for (const auto& s : model_.last_stats()) f += s.flops;
    rec_.flops = f;
  }
  if (skipped) return;
  switch (seg.kind) {
    case SegmentKind::LlmLayer:
      if (seg.index == 0) {
        const bool finite = output_finite(seg, io);
        auto t0 = Clock::now();
        const double rho = finite ? probe_.measure(io.output) : NAN;
        rec_.scheduler_seconds += seconds_since(t0);
        rec_.scheduler_flops += probe_.flops(static_cast<int>(io.output.rows()));
        last_rho_ = static_cast<float>(rho);
        if (!decided_) {
          xi_.rho = last_rho_;
          decide();
        }
        keep_cache_ = rec_.decision.backbone == 0 && !finite;
        caches_->save_h1(static_cast<int>(io.output.rows()), rec_.decision.backbone == 0 && finite);
        t0 = Clock::now();
        if (rec_.decision.backbone == 0 && finite) probe_.promote_last_to_anchor();
        rec_.scheduler_seconds += seconds_since(t0);
      } else if (seg.index == L_ - 1 && rec_.decision.backbone == 0) {
        const bool finite = output_finite(seg, io);
        // The model's first-camera cache was rewritten by this step, clean or not.
        prefix_clean_ = finite && !keep_cache_;
        if (!keep_cache_) {
          have_full_ = finite;
          full_tokens_ = static_cast<int>(io.output.rows());
        }
      }
      break;
    case SegmentKind::HeadStep: {
      caches_->save_delta(seg.index);
      if (seg.index == M_ - 1 && rec_.decision.head == 0) {
        have_deltas_ = output_finite(seg, io);
        head_moves_ = 0;
      }
      break;
    }
    default: break;
  }
}

}  // namespace evla::sched
