// Chrome trace JSON (the Trace Event Format read by chrome://tracing, Perfetto and speedscope)
// for `evla step --trace` and `evla eval --trace`: "X" complete events (ts / dur in
// microseconds) for every control step, every segment of it at its measured start time, and
// every kernel the calling thread ran inside the step (kernels/kernel_profile.h: name, shape,
// MFLOP, GFLOP/s; a kernel called by another nests inside it); "i" instant events for the
// scheduler's decisions (args lB, lH, rho, ...). One row per kind: control steps, segments,
// scheduler, kernels (and episodes for `evla eval`). The hooks' time (scheduler, CKA probe,
// cache copies) is the gap between segments; their CKA kernels show on the kernel row. Skipped
// segments get a zero-length event with args.skipped = true.
//
// Events stream to the file as they are added, so a long evaluation never holds them in
// memory; close() (or the destructor) ends the document.
#pragma once
#include <chrono>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>

#include "kernels/kernel_profile.h"
#include "runtime/policy.h"
#include "eval/model_source.h"
#include "eval/policy_agent.h"
#include "eval/step_timing.h"

namespace evla::sched {
class ScheduledPolicy;
}

namespace evla::eval {

class TraceWriter {
 public:
  using Clock = std::chrono::steady_clock;
  // Truncates path and writes the document's head; throws Error naming the path if it cannot.
  explicit TraceWriter(const std::string& path, std::string process_name = "evla");
  ~TraceWriter();  // ends the document if close() was not called (errors are not reported there)
  TraceWriter(const TraceWriter&) = delete;
  TraceWriter& operator=(const TraceWriter&) = delete;

  // Microseconds since this writer was made (the trace's time axis).
  double now_us() const { return us_of(Clock::now()); }
  double us_of(Clock::time_point t) const;
  void complete(const std::string& name, const std::string& cat, double ts_us, double dur_us, int tid,
                nlohmann::json args = nlohmann::json::object());
  void instant(const std::string& name, const std::string& cat, double ts_us, int tid,
               nlohmann::json args = nlohmann::json::object());
  void thread_name(int tid, const std::string& name);

  // The profile to install on the stepping thread (ScopedKernelProfile) while steps run.
  KernelProfile& kernels() { return kernels_; }
  // One control step that started at `start` and took dur_us: a "step" event (step_args plus
  // step, mflop, hooks_us, kernels), its segments (model.last_stats()) and the profile's kernels
  // that began inside the step. Clears the profile.
  void add_step(int index, Clock::time_point start, double dur_us, const VlaModel& model,
                nlohmann::json step_args = {});

  // Ends the document and flushes; throws Error naming the path if any write failed.
  void close();
  const std::string& path() const { return path_; }
  size_t size() const { return events_; }  // events written

  static constexpr int kStepTid = 1, kSegmentTid = 2, kSchedulerTid = 3, kKernelTid = 4, kEpisodeTid = 5;

 private:
  void emit(const nlohmann::json& event);

  std::string path_;
  std::ofstream f_;
  Clock::time_point t0_;
  KernelProfile kernels_;
  size_t events_ = 0;
  bool closed_ = false;
};

// The shape of a kernel event as "17x1536x1536" (its dims up to the first -1).
std::string kernel_shape(const KernelEvent& e);

// `evla eval --trace`: the policy call the agent just made (from on_record), as step `index`
// whose args are the call's `--calls` line (eval_trace.h; its `step`, the index in the episode,
// renamed episode_step), with its segments and kernels, and a "decision" instant with the same
// args when a scheduler chose its levels.
void add_policy_call(TraceWriter& trace, int index, const PolicyAgent& agent, const VlaModel& model,
                     const nlohmann::ordered_json& line, bool scheduled);

// Times `steps` steps after `warmup` untimed ones, like time_steps, and records each timed step
// in the trace (when trace is not null), kernels included. With a ScheduledPolicy the steps go
// through its ladder and every decision becomes an instant event; StepTiming::flops is then the
// mean executed FLOPs.
StepTiming time_steps_traced(Policy& p, sched::ScheduledPolicy* scheduled, const OwnedObservation& obs,
                             int steps, int warmup, TraceWriter* trace);

}  // namespace evla::eval
