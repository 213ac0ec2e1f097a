// ComputeLadder: the ElegantVLA execution of one control step at levels (lB, lH), written only
// against the model's segment hooks. It owns every cache (anchor H_tau with its centred Gram and
// norm, h1_tau, u, every Delta^m; z_bar is the model's z buffer and the cross-attention K/V stay
// in the model while z is unchanged), all allocated at construction.
#pragma once
#include <cstdint>
#include <span>
#include <string>

#include "core/arena.h"
#include "runtime/hooks.h"
#include "runtime/vla_model.h"
#include "scheduler/cka_probe.h"
#include "scheduler/image_change.h"
#include "scheduler/plan_change.h"
#include "scheduler/levels.h"
#include "scheduler/ladder_caches.h"
#include "scheduler/policies.h"
#include "scheduler/signals.h"

namespace evla::sched {

enum class ProbeMode {
  ProbeFirst,  // at a decision step, vision + LLM layer 0 run first, then the policy decides
  LastProbe,   // the decision uses the rho of the most recent step that ran layer 0
};
enum class Level1Form {
  ResidualDelta,  // input_of_last = h1_t + (u - h1_tau)   (default; docs/ARCHITECTURE.md)
  PlainReuse,     // input_of_last = u                      (ablation)
  // Ours (`--level1 camera`): every layer runs, but camera 0's vision tokens and their rows of the
  // causal LLM (a prefix) are reused from the last full step (VlaModel::enable_prefix_reuse), so
  // level 1 sees a fresh frame of every other camera. Valid for one refresh after each full one
  // (kFirstCameraRefreshes); a step at this level resets the age signal. CPU, last-probe only.
  FirstCamera,
};
// `--level1 camera`: level-1 steps allowed between two full steps.
constexpr int kFirstCameraRefreshes = 1;

struct LadderOptions {
  ProbeMode probe = ProbeMode::ProbeFirst;
  Level1Form level1 = Level1Form::ResidualDelta;
  MotionLayout motion;
  // Safety cap: after this many consecutive steps without a full backbone, lB = 0 is forced
  // (0: no cap).
  int max_reuse_steps = 0;
  // Aligned head reuse (ours, docs/SCHEDULER.md): the number of chunk actions executed between
  // two calls. Each call first moves every cached Delta^m up by this many rows (the tail repeats
  // the last row) and ScheduledPolicy advances x^0 along the episode's noise stream by as many,
  // so a reused step continues the cached plan instead of replaying its start. 0: the fixed
  // form (deltas applied row for row, one x^0 per episode; docs/SCHEDULER.md, "Head reuse").
  int head_shift = 0;
  // Within-call head reuse (ours): a reused refinement step m adds this call's own Delta^0
  // (step 0 always runs fresh at lH >= 1) instead of a cached delta of an earlier call, as
  // diffusion caching methods reuse the previous step's output. For a flow head's uniform Euler
  // steps that is the velocity of step 0 held over the reused steps; no cross-call cache, so
  // lH >= 1 is valid from an episode's first call. Excludes head_shift.
  bool head_within = false;
  // Actions executed between two calls (the cadence); the plan-change signal compares a fresh
  // chunk with the previous one moved by this many rows. 0: unknown, the signal stays 0.
  int executed_actions = 0;
};


// One step's record (for evaluation, plots and PPO).
struct StepRecord {
  Decision decision;
  Signals xi;
  ActionMask mask;
  bool forced_full = false;   // non-finite signal or hidden state forced (0, 0)
  bool in_window = false;     // lB was forced by a reuse window
  double flops = 0;           // model FLOPs executed plus the scheduler's own
  double scheduler_flops = 0;
  // Wall time of the scheduler's own work this step: the motion signals, the CKA probe (and
  // its anchor update) and the decision; not the cache copies (docs/PERFORMANCE.md's
  // "scheduler + CKA").
  double scheduler_seconds = 0;
};

class ComputeLadder : public ExecutionHooks {
 public:
  ComputeLadder(VlaModel& model, SchedulingPolicy& policy, LadderOptions opt = {});

  // A new episode: clears every cache (the first step is then full). max_steps gives p_t.
  void begin_episode(uint64_t seed, int max_steps);
  // Call before Policy::step with the observation's robot state and camera images; after it,
  // record() describes the step. Without images the image-change signals stay 0.
  void begin_step(std::span<const float> state, std::span<const ImageView> images = {});
  // Call after Policy::step with the chunk it returned: feeds the plan-change signal of the next
  // step (without it that signal stays 0).
  void end_step(const ActionChunk& chunk);
  const StepRecord& record() const { return rec_; }
  int step_index() const { return t_; }
  // Counters over the episode.
  int non_finite_count() const { return non_finite_; }
  // Calls made since begin_episode (0 before the first).
  int calls() const { return t_ + 1; }

  // The next step takes the cheapest valid levels instead of the policy's decision (a caller's
  // deadline: serve/deadline.h); a running reuse window and the safety rules still apply.
  void force_cheapest_next() { cheapest_next_ = true; }
  // Whether the next step may reuse the cached backbone (a full one is cached for this token
  // count and the --max-reuse cap does not force a full step).
  bool reuse_possible() const { return current_mask().backbone[2]; }

  bool before(const SegmentId& seg, SegmentIO& io) override;
  void after(const SegmentId& seg, SegmentIO& io, bool skipped) override;

  SchedulingPolicy& policy() { return policy_; }
  const LadderOptions& options() const { return opt_; }
  bool probe_on_device() const { return probe_.on_device(); }
  // The caches h1, u and the deltas live on the model's device (SegmentDevice::ladder()).
  bool caches_on_device() const { return caches_->on_device(); }
  size_t cache_bytes() const { return caches_->bytes() + probe_cache_bytes_; }

 private:
  ActionMask current_mask() const;
  void decide();
  bool backbone_ready() const;
  // No NaN / Inf in a segment's output (on the device when the caches are there).
  bool output_finite(const SegmentId& seg, const SegmentIO& io) const;
  // At a reuse step: x^0's tail rows <- its row K - 1 - moved (see the .cpp).
  void align_noise_tail(Tensor& x0) const;

  VlaModel& model_;
  SchedulingPolicy& policy_;
  LadderOptions opt_;
  CkaProbe probe_;
  MotionSignals motion_;
  ImageChange image_;
  PlanChange plan_;
  double plan_flops_ = 0;  // the last end_step's measurement, counted at the next step
  std::unique_ptr<LadderCaches> caches_;  // h1_t, h1_tau, u, Delta^m: host or device (ladder_caches.h)
  size_t probe_cache_bytes_ = 0;

  int L_ = 0, M_ = 0;
  int t_ = -1, max_steps_ = 1;
  StepRecord rec_;
  bool decided_ = false;
  bool cheapest_next_ = false;
  Signals xi_;
  float last_rho_ = 1.f;
  bool have_full_ = false;   // u, h1_tau, anchor valid for full_tokens_
  // This full step's layer-0 output was non-finite: it must not replace the reuse cache (u,
  // h1_tau), which keeps the last clean full step's consistent pair.
  bool keep_cache_ = false;
  int full_tokens_ = 0;
  bool have_deltas_ = false;
  int head_moves_ = 0;  // shift_deltas calls since the last full head (aligned head reuse)
  int window_left_ = 0, window_level_ = 0;
  int since_full_ = 0;     // steps since lB = 0 (the --max-reuse cap)
  int since_backbone_ = 0; // steps since every backbone layer last ran (the age signal)
  int camera_refreshes_ = 0;  // level-1 `camera` steps since lB = 0
  bool prefix_clean_ = false; // the model's first-camera cache is from a finite full step
  int non_finite_ = 0;
  bool state_ok_ = true;
};

}  // namespace evla::sched
