#include "eval/step_timing.h"

#include <algorithm>
#include <chrono>
#include <cstdio>

namespace evla::eval {

std::string segment_label(const SegmentId& s) {
  std::string n = segment_kind_name(s.kind);
  if (s.kind == SegmentKind::LlmLayer || s.kind == SegmentKind::HeadStep)
    n += "(" + std::to_string(s.index) + ")";
  return n;
}

void summarise_step_times(std::vector<double> ms, StepTiming& t) {
  if (ms.empty()) return;
  double sum = 0;
  for (double v : ms) sum += v;
  t.mean_ms = sum / ms.size();
  std::sort(ms.begin(), ms.end());
  t.median_ms = ms[ms.size() / 2];
  t.min_ms = ms.front();
  t.hz = 1e3 / t.mean_ms;
}

StepTiming time_steps(Policy& p, const OwnedObservation& obs, int steps, int warmup) {
  ActionChunk chunk = p.make_chunk();
  const Observation o = obs.view();
  for (int i = 0; i < warmup; ++i) p.step(o, chunk);
  const auto& plan = p.model().plan();
  StepTiming t;
  t.steps = steps;
  t.segments.resize(plan.size());
  for (size_t i = 0; i < plan.size(); ++i) t.segments[i].name = segment_label(plan[i]);
  std::vector<double> totals;
  for (int s = 0; s < steps; ++s) {
    auto t0 = std::chrono::steady_clock::now();
    p.step(o, chunk);
    totals.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
    auto stats = p.model().last_stats();
    for (size_t i = 0; i < stats.size(); ++i) {
      t.segments[i].mean_ms += stats[i].seconds * 1e3 / steps;
      t.segments[i].flops = stats[i].flops;
    }
  }
  for (const auto& sg : t.segments) t.flops += sg.flops;
  summarise_step_times(totals, t);
  return t;
}

void print_step_timing(const StepTiming& t, bool per_segment) {
  if (per_segment) {
    std::printf("  %-18s %10s %10s %9s\n", "segment", "ms", "MFLOP", "GFLOP/s");
    for (const auto& s : t.segments)
      std::printf("  %-18s %10.3f %10.2f %9.2f\n", s.name.c_str(), s.mean_ms, s.flops / 1e6,
                  s.mean_ms > 0 ? s.flops / (s.mean_ms * 1e6) : 0.0);
  }
  std::printf("  step: mean %.3f ms, median %.3f ms, min %.3f ms over %d steps -> %.1f Hz, %.2f MFLOP (%.2f GFLOP/s)\n",
              t.mean_ms, t.median_ms, t.min_ms, t.steps, t.hz, t.flops / 1e6,
              t.mean_ms > 0 ? t.flops / (t.mean_ms * 1e6) : 0.0);
}

}  // namespace evla::eval
