#include "eval/trace.h"

#include <algorithm>
#include <fstream>
#include <vector>

#include "core/error.h"
#include "scheduler/scheduled_policy.h"

namespace evla::eval {

TraceWriter::TraceWriter(const std::string& path, std::string process_name)
    : path_(path), f_(path), t0_(Clock::now()) {
  if (!f_) throw Error(path + ": cannot open the trace file for writing");
  f_ << "{\"displayTimeUnit\":\"ms\",\"otherData\":{\"generator\":\"evla --trace\","
        "\"kernels\":\"calls of the kernels.h functions on the stepping thread\"},\"traceEvents\":[\n";
  emit({{"name", "process_name"}, {"ph", "M"}, {"pid", 1}, {"tid", 0}, {"args", {{"name", process_name}}}});
  thread_name(kStepTid, "control steps");
  thread_name(kSegmentTid, "segments");
  thread_name(kSchedulerTid, "scheduler");
  thread_name(kKernelTid, "kernels");
}

TraceWriter::~TraceWriter() {
  if (!closed_) {
    try {
      close();
    } catch (...) {
    }
  }
}

double TraceWriter::us_of(Clock::time_point t) const {
  return std::chrono::duration<double, std::micro>(t - t0_).count();
}

void TraceWriter::emit(const nlohmann::json& event) {
  if (closed_) throw Error(path_ + ": trace event after close()");
  if (events_ > 0) f_ << ",\n";
  f_ << event.dump();
  ++events_;
}

void TraceWriter::thread_name(int tid, const std::string& name) {
  emit({{"name", "thread_name"}, {"ph", "M"}, {"pid", 1}, {"tid", tid}, {"args", {{"name", name}}}});
}

void TraceWriter::complete(const std::string& name, const std::string& cat, double ts_us, double dur_us, int tid,
                           nlohmann::json args) {
  emit({{"name", name}, {"cat", cat}, {"ph", "X"}, {"ts", ts_us}, {"dur", std::max(0.0, dur_us)},
        {"pid", 1}, {"tid", tid}, {"args", std::move(args)}});
}

void TraceWriter::instant(const std::string& name, const std::string& cat, double ts_us, int tid,
                          nlohmann::json args) {
  emit({{"name", name}, {"cat", cat}, {"ph", "i"}, {"s", "t"}, {"ts", ts_us}, {"pid", 1},
        {"tid", tid}, {"args", std::move(args)}});
}

std::string kernel_shape(const KernelEvent& e) {
  std::string s;
  for (int64_t d : e.dims) {
    if (d < 0) break;
    if (!s.empty()) s += "x";
    s += std::to_string(d);
  }
  return s;
}

void TraceWriter::add_step(int index, Clock::time_point start, double dur_us, const VlaModel& model,
                           nlohmann::json step_args) {
  const double ts_us = us_of(start);
  double flops = 0, seg_us = 0;
  for (const SegmentStats& s : model.last_stats()) {
    const double d = s.skipped ? 0.0 : s.seconds * 1e6;
    nlohmann::json a = {{"mflop", s.flops / 1e6}, {"step", index}};
    if (s.skipped) a["skipped"] = true;
    // A segment the model did not run in this step (a stale start) sits at the step's start.
    const double t = s.start >= start ? us_of(s.start) : ts_us;
    complete(segment_label(s.id), s.skipped ? "segment,skipped" : "segment", t, d, kSegmentTid, std::move(a));
    seg_us += d;
    flops += s.flops;
  }
  const int64_t begin_ns = steady_ns(start);
  const int64_t end_ns = begin_ns + static_cast<int64_t>(dur_us * 1e3);
  int kernels = 0;
  for (const KernelEvent& e : kernels_.events()) {
    if (e.begin_ns < begin_ns || e.begin_ns > end_ns) continue;  // e.g. a shadow policy's step
    const double dus = static_cast<double>(e.end_ns - e.begin_ns) / 1e3;
    nlohmann::json a = {{e.device ? "grid" : "shape", kernel_shape(e)}, {"step", index}};
    if (e.device) a["device"] = true;
    if (e.flops > 0) {
      a["mflop"] = e.flops / 1e6;
      if (dus > 0) a["gflops"] = e.flops / (dus * 1e3);
    }
    complete(e.name, "kernel", ts_us + static_cast<double>(e.begin_ns - begin_ns) / 1e3, dus, kKernelTid,
             std::move(a));
    ++kernels;
  }
  if (!step_args.is_object()) step_args = nlohmann::json::object();
  step_args["step"] = index;
  step_args["mflop"] = flops / 1e6;
  step_args["hooks_us"] = std::max(0.0, dur_us - seg_us);
  step_args["kernels"] = kernels;
  if (kernels_.dropped() > 0) step_args["kernels_dropped"] = kernels_.dropped();
  complete("step", "step", ts_us, dur_us, kStepTid, std::move(step_args));
  kernels_.clear();
}

void TraceWriter::close() {
  if (closed_) return;
  closed_ = true;
  f_ << "\n]}\n";
  f_.flush();
  if (!f_) throw Error(path_ + ": cannot write the trace");
  f_.close();
}

void add_policy_call(TraceWriter& trace, int index, const PolicyAgent& agent, const VlaModel& model,
                     const nlohmann::ordered_json& line, bool scheduled) {
  // The line's `step` (the call's index in its episode) becomes episode_step: `step` is the
  // trace's call index, which ties the call's segments and kernels to it.
  nlohmann::json args(line);
  if (args.contains("step")) {
    args["episode_step"] = args["step"];
    args.erase("step");
  }
  if (scheduled) trace.instant("decision", "scheduler", trace.us_of(agent.last_start()), TraceWriter::kSchedulerTid, args);
  trace.add_step(index, agent.last_start(), agent.last_wall_s() * 1e6, model, args);
}

StepTiming time_steps_traced(Policy& p, sched::ScheduledPolicy* scheduled, const OwnedObservation& obs, int steps,
                             int warmup, TraceWriter* trace) {
  ActionChunk chunk = p.make_chunk();
  const Observation o = obs.view();
  auto step = [&] {
    if (scheduled) scheduled->step(o, chunk);
    else p.step(o, chunk);
  };
  for (int i = 0; i < warmup; ++i) step();
  const auto& plan = p.model().plan();
  StepTiming t;
  t.steps = steps;
  t.segments.resize(plan.size());
  for (size_t i = 0; i < plan.size(); ++i) t.segments[i].name = segment_label(plan[i]);
  std::vector<double> totals;
  double flops_sum = 0;
  // Kernels record into the trace's profile during the timed steps only.
  ScopedKernelProfile profile(trace ? &trace->kernels() : KernelProfile::installed());
  for (int s = 0; s < steps; ++s) {
    if (trace) trace->kernels().clear();
    auto t0 = std::chrono::steady_clock::now();
    const double ts = trace ? trace->us_of(t0) : 0.0;
    step();
    const double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    totals.push_back(ms);
    auto stats = p.model().last_stats();
    double f = 0;
    for (size_t i = 0; i < stats.size() && i < t.segments.size(); ++i) {
      t.segments[i].mean_ms += stats[i].seconds * 1e3 / steps;
      t.segments[i].flops += stats[i].flops / steps;
      f += stats[i].flops;
    }
    nlohmann::json args = nlohmann::json::object();
    if (scheduled) {
      const auto& r = scheduled->record();
      f = r.flops;
      args = {{"lB", r.decision.backbone}, {"lH", r.decision.head}};
      if (trace) {
        // The decision is taken inside the step (after LLM layer 0 with probe-first); it is drawn
        // at the step's start.
        trace->instant("decision", "scheduler", ts, TraceWriter::kSchedulerTid,
                       {{"step", s}, {"lB", r.decision.backbone}, {"lH", r.decision.head},
                        {"rho", r.xi.rho}, {"v_grip", r.xi.v_grip}, {"v_trans", r.xi.v_trans},
                        {"v_rot", r.xi.v_rot}, {"progress", r.xi.progress}, {"in_window", r.in_window},
                        {"forced_full", r.forced_full}, {"scheduler_mflop", r.scheduler_flops / 1e6}});
      }
    }
    flops_sum += f;
    if (trace) trace->add_step(s, t0, ms * 1e3, p.model(), args);
  }
  t.flops = steps > 0 ? flops_sum / steps : 0;
  summarise_step_times(totals, t);
  return t;
}

}  // namespace evla::eval
