// evla step --trace (eval/trace.h): the file is valid Chrome trace JSON with a complete
// event per step, per segment (at its measured start, in plan order, inside the step) and per
// kernel (inside its step; the model's kernels inside a run segment), and an instant event per
// scheduler decision carrying lB, lH and rho.
#include <doctest/doctest.h>

#include <fstream>
#include <map>
#include <string>
#include <vector>
#include <nlohmann/json.hpp>

#include "runtime/policy.h"
#include "scheduler/factory.h"
#include "scheduler/scheduled_policy.h"
#include "test_helpers.h"
#include "eval/trace.h"

using namespace evla;

TEST_CASE("trace: Chrome trace JSON with steps, segments and scheduler decisions") {
  PolicyOptions opt;
  opt.threads = 1;
  auto p = Policy::load(test::data_path("golden_flow"), opt);
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  auto sp = sched::make_scheduling_policy("stride-2");
  sched::ScheduledPolicy scheduled(*p, *sp);
  scheduled.reset(3, 10);
  test::TempDir dir("trace");
  const std::string path = dir.str("trace.json");
  eval::TraceWriter tw(path, "test");
  const int steps = 4;
  auto t = eval::time_steps_traced(*p, &scheduled, obs, steps, 1, &tw);
  CHECK(t.steps == steps);
  CHECK(t.mean_ms > 0);
  CHECK(KernelProfile::installed() == nullptr);  // only during the timed steps
  tw.close();

  std::ifstream f(path);
  nlohmann::json j = nlohmann::json::parse(f);  // throws on invalid JSON
  REQUIRE(j.contains("traceEvents"));
  const auto& ev = j["traceEvents"];
  REQUIRE(ev.is_array());
  const size_t plan = p->model().plan().size();
  int step_events = 0, seg_events = 0, decisions = 0, skipped = 0;
  std::map<int, double> step_ts, step_end;
  std::map<int, double> last_seg_end;
  struct Span { double t0, t1; bool skipped; };
  std::map<int, std::vector<Span>> segs;
  std::vector<nlohmann::json> kernels;
  std::map<int, int> step_kernel_count;
  for (const auto& e : ev) {
    REQUIRE(e.contains("ph"));
    REQUIRE(e.contains("pid"));
    REQUIRE(e.contains("tid"));
    const std::string ph = e["ph"];
    if (ph == "M") continue;
    REQUIRE(e["ts"].is_number());
    CHECK(e["ts"].get<double>() >= 0);
    if (ph == "X") {
      REQUIRE(e["dur"].is_number());
      CHECK(e["dur"].get<double>() >= 0);
      const int s = e["args"]["step"];
      if (e["name"] == "step") {
        ++step_events;
        step_ts[s] = e["ts"];
        step_end[s] = e["ts"].get<double>() + e["dur"].get<double>();
        CHECK(e["args"].contains("lB"));
        CHECK(e["args"].contains("lH"));
        step_kernel_count[s] = e["args"]["kernels"];
      } else if (e["cat"] == "kernel") {
        CHECK(e["tid"] == eval::TraceWriter::kKernelTid);
        kernels.push_back(e);
      } else {
        ++seg_events;
        const bool skip = e["args"].value("skipped", false);
        if (skip) ++skipped;
        // In plan order at their measured starts: none begins before the previous one ended.
        const double t0 = e["ts"], t1 = t0 + e["dur"].get<double>();
        if (last_seg_end.count(s)) CHECK(t0 >= last_seg_end[s] - 0.01);
        last_seg_end[s] = t1;
        segs[s].push_back({t0, t1, skip});
      }
    } else if (ph == "i") {
      CHECK(e["name"] == "decision");
      CHECK(e["args"].contains("lB"));
      CHECK(e["args"].contains("lH"));
      CHECK(e["args"].contains("rho"));
      ++decisions;
    }
  }
  CHECK(step_events == steps);
  CHECK(seg_events == static_cast<int>(steps * plan));
  CHECK(decisions == steps);
  CHECK(skipped > 0);  // stride-2 reuses something on every other step
  for (const auto& [s, end] : last_seg_end) CHECK(end <= step_end[s] + 1.0);
  for (const auto& [s, v] : segs) CHECK(v.front().t0 >= step_ts[s] - 0.01);
  // Kernels: inside their step; the model's (linear, attention) inside a segment that ran.
  REQUIRE(!kernels.empty());
  std::map<std::string, int> by_name;
  std::map<int, int> per_step;
  for (const auto& e : kernels) {
    const int s = e["args"]["step"];
    const double t0 = e["ts"], t1 = t0 + e["dur"].get<double>();
    CHECK(t0 >= step_ts[s] - 0.01);
    CHECK(t1 <= step_end[s] + 1.0);
    const std::string name = e["name"];
    by_name[name]++;
    per_step[s]++;
    if (name == "linear" || name == "attention") {
      bool inside = false;
      for (const Span& g : segs[s]) inside |= !g.skipped && t0 >= g.t0 - 0.01 && t1 <= g.t1 + 0.01;
      CHECK_MESSAGE(inside, name << " at " << t0 << " us of step " << s << " lies in no run segment");
      CHECK(e["args"]["mflop"].get<double>() > 0);
      CHECK(e["args"]["shape"].get<std::string>().find('x') != std::string::npos);
    }
  }
  CHECK(by_name["linear"] > 0);
  CHECK(by_name["attention"] > 0);
  CHECK(by_name["centred_gram"] > 0);  // the scheduler's CKA probe, between segments
  for (const auto& [s, n] : per_step) CHECK(step_kernel_count[s] == n);
  CHECK(per_step.size() == static_cast<size_t>(steps));
  // Segment names follow the plan.
  bool vision = false, layer0 = false, head0 = false;
  for (const auto& e : ev) {
    if (e["ph"] != "X") continue;
    vision |= e["name"] == "vision";
    layer0 |= e["name"] == "llm_layer(0)";
    head0 |= e["name"] == "head_step(0)";
  }
  CHECK(vision);
  CHECK(layer0);
  CHECK(head0);
}
