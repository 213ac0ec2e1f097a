// The optional per-call deadline of `evla serve --deadline-ms` (docs/SERVE.md, "Deadline"): when
// a request reaches the step thread, the time left is compared with the step's cost estimated
// from the scheduler's FLOPs (milliseconds per FLOP measured on this session's own steps). A call
// that would miss it with a full step runs the cheapest safe level (the cached backbone and the
// cached denoising deltas reused, when the ladder has them), and when even that does not fit,
// returns the continuation of the last chunk without a step. The reply says which.
#pragma once

namespace evla::serve {

enum class DeadlineOutcome {
  Off,        // no deadline
  OnTime,     // a normal step, answered within the deadline
  Late,       // a normal step (the first of an episode, or the estimate was wrong), answered late
  Cheapest,   // the cheapest safe level instead of the scheduler's choice
  Continued,  // no step: the last chunk continued by the executed actions
};
const char* deadline_outcome_name(DeadlineOutcome o);  // "off", "on_time", "late", "cheapest", "continued"

class DeadlinePlanner {
 public:
  enum class Plan { Step, Cheapest, Continue };

  explicit DeadlinePlanner(double deadline_ms = 0) : deadline_ms_(deadline_ms) {}
  bool enabled() const { return deadline_ms_ > 0; }
  double deadline_ms() const { return deadline_ms_; }
  void set_full_flops(double flops) { full_flops_ = flops; }

  // What a call with `remaining_ms` left does. Without a chunk to continue (an episode's first
  // call) it always steps; Cheapest only when the ladder can reuse (`can_reuse`) and a step that
  // reused the backbone has been measured (the cheapest level costs at most what it cost).
  Plan plan(double remaining_ms, bool have_chunk, bool can_reuse) const;
  // A step ran: step_ms for `flops` (executed); `reused_backbone` when its lB >= 2 (its FLOPs
  // bound the cheapest step's from above).
  void observe(double step_ms, double flops, bool reused_backbone);
  double estimate_full_ms() const { return ms_per_flop_ * full_flops_; }
  double estimate_cheapest_ms() const { return ms_per_flop_ * cheapest_flops_; }
  bool calibrated() const { return ms_per_flop_ > 0; }

 private:
  double deadline_ms_;
  double full_flops_ = 0, cheapest_flops_ = 0;  // 0: not measured
  double ms_per_flop_ = 0;                      // exponential average over the session's steps
};

}  // namespace evla::serve
