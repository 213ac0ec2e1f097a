#include "bench/bench_ladder.h"

#include <sys/resource.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "core/error.h"
#include "runtime/random_model.h"
#include "scheduler/scheduled_policy.h"

namespace evla::bench {
using namespace evla::eval;


sched::Decision ScriptedPolicy::decide(const sched::Signals&, const sched::ActionMask& m) {
  sched::Decision d = target;
  if (!m.backbone_valid(d.backbone)) {
    d.backbone = 0;
    for (int l = 0; l < sched::kBackboneLevels; ++l)
      if (m.backbone_valid(l)) { d.backbone = l; break; }
  }
  if (!m.head_valid(d.head)) d.head = 0;
  return d;
}

size_t peak_rss_bytes() {
  struct rusage ru {};
  if (getrusage(RUSAGE_SELF, &ru) != 0) return 0;
  return static_cast<size_t>(ru.ru_maxrss) * 1024;  // Linux: kilobytes
}

size_t current_rss_bytes() {
  std::ifstream f("/proc/self/statm");
  size_t pages = 0, rss = 0;
  if (!(f >> pages >> rss)) return 0;
  return rss * static_cast<size_t>(sysconf(_SC_PAGESIZE));
}

std::string resolve_cached(const ModelSource& src, bool* reused) {
  if (reused) *reused = false;
  if (src.config_path.empty()) return src.resolve();
  namespace fs = std::filesystem;
  ModelConfig c = load_config(src.config_path);
  check_memory_limit(c, src.config_path,
                     src.memory_limit_mib > 0 ? static_cast<double>(src.memory_limit_mib) * 1048576.0
                                              : physical_memory_bytes());
  // The folder is in the private temp root (model_source.h): only this user writes there.
  const fs::path dir = random_model_path(c, src.weights_seed);
  const std::string stamp = config_to_json(c) + "\nseed " + std::to_string(src.weights_seed) + "\n";
  const fs::path marker = dir / "evla-bench-complete";
  {
    std::ifstream f(marker);
    std::stringstream ss;
    ss << f.rdbuf();
    if (f && ss.str() == stamp && fs::exists(dir / "model.safetensors")) {
      if (reused) *reused = true;
      return dir.string();
    }
  }
  return publish_random_model(c, src.weights_seed, stamp);
}

namespace {

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

}  // namespace

LadderBench bench_ladder_levels(Policy& p, const OwnedObservation& obs, int reps, sched::ProbeMode probe) {
  LadderBench out;
  out.probe = probe == sched::ProbeMode::ProbeFirst ? "probe-first" : "last-probe";
  ScriptedPolicy script;
  sched::LadderOptions lo;
  lo.probe = probe;
  sched::ScheduledPolicy sp(p, script, lo);
  sp.reset(1, 1000);
  ActionChunk chunk = p.make_chunk();
  const Observation o = obs.view();
  const auto& plan = p.model().plan();
  out.full_flops = p.model().full_step_flops();
  out.arena_bytes = p.model().arena_bytes();
  out.cache_bytes = sp.ladder().cache_bytes();

  // A full step with every cache refreshed, leaving no reuse window open.
  auto full_step = [&] {
    script.target = {0, 0};
    for (int i = 0; i < 8; ++i) {
      sp.step(o, chunk);
      const auto& r = sp.record();
      if (r.decision.backbone == 0 && r.decision.head == 0 && !r.in_window) return;
    }
    throw Error("bench step --levels: no full step after 8 tries (reuse window never closed)");
  };
  full_step();  // first step: builds every cache
  for (int lb = 0; lb < sched::kBackboneLevels; ++lb)
    for (int lh = 0; lh < sched::kHeadLevels; ++lh) {
      LevelTiming t;
      t.backbone = lb;
      t.head = lh;
      t.steps = reps;
      t.segments.resize(plan.size());
      for (size_t i = 0; i < plan.size(); ++i) t.segments[i].name = segment_label(plan[i]);
      std::vector<double> totals, hooks, sched_ms;
      for (int r = 0; r < reps; ++r) {
        full_step();
        script.target = {lb, lh};
        auto t0 = std::chrono::steady_clock::now();
        sp.step(o, chunk);
        const double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
        const auto& rec = sp.record();
        if (rec.decision.backbone != lb || rec.decision.head != lh)
          throw Error("bench step --levels: asked for (" + std::to_string(lb) + ", " + std::to_string(lh) +
                      ") but the ladder ran (" + std::to_string(rec.decision.backbone) + ", " +
                      std::to_string(rec.decision.head) + ")");
        totals.push_back(ms);
        sched_ms.push_back(rec.scheduler_seconds * 1e3);
        t.flops += rec.flops / reps;
        t.scheduler_flops += rec.scheduler_flops / reps;
        double seg_ms = 0;
        auto stats = p.model().last_stats();
        for (size_t i = 0; i < stats.size() && i < t.segments.size(); ++i) {
          const double s = stats[i].seconds * 1e3;
          seg_ms += s;
          t.segments[i].mean_ms += s / reps;
          t.segments[i].flops = stats[i].flops;
          switch (stats[i].id.kind) {
            case SegmentKind::Vision: t.vision_ms += s / reps; break;
            case SegmentKind::LlmLayer: t.llm_ms += s / reps; break;
            case SegmentKind::HeadKv:
            case SegmentKind::HeadPrepare: t.prepare_ms += s / reps; break;
            case SegmentKind::HeadStep: t.head_steps_ms += s / reps; break;
          }
        }
        hooks.push_back(ms - seg_ms);
      }
      // The hooks' cost is a difference of two timers over a few steps: one preempted step on a
      // shared machine would dominate a mean, so the median is reported.
      t.hooks_ms = median(hooks);
      t.scheduler_ms = median(sched_ms);
      double sum = 0;
      for (double v : totals) sum += v;
      t.mean_ms = sum / std::max<size_t>(1, totals.size());
      t.median_ms = median(totals);
      t.min_ms = totals.empty() ? 0 : *std::min_element(totals.begin(), totals.end());
      t.hz = t.mean_ms > 0 ? 1e3 / t.mean_ms : 0;
      out.levels.push_back(t);
    }
  return out;
}

void print_ladder_bench(const LadderBench& b) {
  std::printf("  ladder levels (%s; each timed step follows a full step; mean of the timed steps):\n", b.probe.c_str());
  std::printf("  %2s %2s %10s %8s %10s %8s %9s %9s %9s %9s %9s %9s\n", "lB", "lH", "total ms", "Hz", "MFLOP",
              "FLOPx", "vision", "llm", "prepare", "steps", "hooks", "sched");
  for (const auto& t : b.levels)
    std::printf("  %2d %2d %10.3f %8.1f %10.2f %8.2f %9.3f %9.3f %9.3f %9.3f %9.3f %9.4f\n", t.backbone, t.head,
                t.mean_ms, t.hz, t.flops / 1e6, t.flops > 0 ? b.full_flops / t.flops : 0.0, t.vision_ms, t.llm_ms,
                t.prepare_ms, t.head_steps_ms, t.hooks_ms, t.scheduler_ms);
  std::printf("  (FLOPx: full-step FLOPs / executed FLOPs; hooks: step wall time not in any segment = scheduler, "
              "CKA probe, cache copies; sched: of which the motion signals, CKA probe and decision, timed "
              "inside the ladder)\n");
  std::printf("  arena %.2f MiB, ladder caches %.2f MiB\n", b.arena_bytes / 1048576.0, b.cache_bytes / 1048576.0);
}

}  // namespace evla::bench
