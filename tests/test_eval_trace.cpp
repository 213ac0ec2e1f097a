// `evla eval --calls` lines (eval/eval_trace.h), the per-call records PolicyAgent hands to
// on_record, with and without a scheduler, and `evla eval --trace`'s Chrome trace of the calls.
#include <doctest/doctest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>

#include "runtime/policy.h"
#include "scheduler/factory.h"
#include "sim/runner.h"
#include "sim/tasks.h"
#include "test_helpers.h"
#include "eval/eval_trace.h"
#include "eval/policy_agent.h"
#include "eval/trace.h"

using namespace evla;

TEST_CASE("eval trace: a call's line has every key, rho null when not measured, and parses back") {
  sched::StepRecord r;
  r.decision = {3, 1};
  r.xi.rho = std::numeric_limits<float>::quiet_NaN();
  r.xi.v_trans = 0.1f;
  r.xi.progress = 0.25f;
  r.flops = 1.5e6;
  r.in_window = true;
  const nlohmann::ordered_json j = eval::call_trace_json("stack", 42, 7, r, 0.0025);
  for (const char* k : {"episode", "task", "step", "lB", "lH", "rho", "v_grip", "v_trans", "v_rot", "progress",
                        "img_front", "img_wrist", "age", "plan_trans", "plan_grip", "forced_full", "in_window", "flops", "scheduler_flops", "wall_ms", "deviation"})
    CHECK_MESSAGE(j.contains(k), k);
  const nlohmann::json back = nlohmann::json::parse(j.dump());
  CHECK(back["rho"].is_null());
  CHECK(back["deviation"].is_null());  // not measured
  CHECK(eval::call_trace_json("stack", 42, 7, r, 0.0025, 0.125)["deviation"].get<double>() == 0.125);
  CHECK(back["lB"] == 3);
  CHECK(back["lH"] == 1);
  CHECK(back["episode"] == 42);
  CHECK(back["step"] == 7);
  CHECK(back["task"] == "stack");
  CHECK(back["v_trans"].get<double>() == 0.1);  // rounded to 6 decimals, not 0.10000000149
  CHECK(back["wall_ms"].get<double>() == doctest::Approx(2.5));
  CHECK(back["in_window"] == true);

  test::TempDir dir("trace");
  {
    eval::CallTraceFile f(dir.str("t.jsonl"));
    f.write(j);
    f.write(j);
    f.close();
  }
  std::ifstream in(dir.str("t.jsonl"));
  std::string line;
  int lines = 0;
  while (std::getline(in, line)) {
    CHECK(nlohmann::json::parse(line)["task"] == "stack");
    ++lines;
  }
  CHECK(lines == 2);
  CHECK_THROWS(eval::CallTraceFile(dir.str("no/such/dir/t.jsonl")));
}

namespace {
// The committed tiny-gr00t on pick-place, episodes of `calls` calls of 2 actions (no policy when
// the model is not there).
struct TinyEpisodes {
  std::unique_ptr<Policy> p;
  std::unique_ptr<sim::Env> env;
  sim::RunnerOptions ro;
  explicit TinyEpisodes(int calls) {
    const std::string model = test::source_dir() + "/models/tiny-gr00t";
    if (!std::filesystem::exists(model + "/model.safetensors")) return;
    PolicyOptions opt;
    opt.threads = 1;
    p = Policy::load(model, opt);
    sim::EnvConfig ec;
    ec.task = sim::TaskId::PickPlace;
    ec.image_size = p->model().config().image.height;
    env = std::make_unique<sim::Env>(ec);
    ro.execute_actions = 2;
    ro.max_ticks = 2 * calls;
  }
};
}  // namespace

TEST_CASE("eval trace: PolicyAgent reports every call to on_record, scheduled or not") {
  TinyEpisodes t(3);
  if (!t.p) {
    MESSAGE("SKIPPED: no models/tiny-gr00t");
    return;
  }
  for (bool scheduled : {false, true}) {
    INFO("scheduled " << scheduled);
    auto threshold = sched::make_scheduling_policy("threshold");
    eval::PolicyAgent agent(*t.p, scheduled ? threshold.get() : nullptr, {}, 8);
    int calls = 0;
    agent.on_record = [&](const sched::StepRecord& r) {
      CHECK(static_cast<int>(agent.episode_records().size()) == calls + 1);  // already recorded
      CHECK(agent.last_wall_s() > 0);
      CHECK(r.flops > 0);
      if (!scheduled) {
        CHECK(std::isnan(r.xi.rho));  // no CKA probe at plain full compute
        CHECK(r.decision.backbone == 0);
        CHECK(r.decision.head == 0);
      } else {
        CHECK(std::isfinite(r.xi.rho));
      }
      CHECK(r.xi.progress == doctest::Approx(calls / 8.0));
      ++calls;
    };
    sim::EpisodeResult er = sim::run_episode(*t.env, agent, 3, t.ro);
    CHECK(calls == er.calls);
    CHECK(calls == 3);
    CHECK(agent.stats().calls == 3);
  }
}

TEST_CASE("eval trace: --trace's Chrome trace has every call with its segments and kernels inside it") {
  TinyEpisodes t(4);
  if (!t.p) {
    MESSAGE("SKIPPED: no models/tiny-gr00t");
    return;
  }
  auto threshold = sched::make_scheduling_policy("threshold");
  test::TempDir dir("chrome");
  const std::string path = dir.str("eval.json");
  int calls = 0;
  {
    eval::TraceWriter trace(path, "test eval");
    eval::PolicyAgent agent(*t.p, threshold.get(), {}, 8);
    ScopedKernelProfile profile(&trace.kernels());
    agent.on_record = [&](const sched::StepRecord& r) {
      eval::add_policy_call(trace, calls, agent, t.p->model(),
                            eval::call_trace_json("pick_place", 3, calls, r, agent.last_wall_s()), true);
      ++calls;
    };
    sim::run_episode(*t.env, agent, 3, t.ro);
    trace.close();
  }
  REQUIRE(calls == 4);
  std::ifstream f(path);
  const nlohmann::json j = nlohmann::json::parse(f);
  std::map<int, std::pair<double, double>> call_span;
  int decisions = 0, kernels = 0, segments = 0;
  for (const auto& e : j["traceEvents"])
    if (e["ph"] == "X" && e["name"] == "step") {
      const int s = e["args"]["step"];
      call_span[s] = {e["ts"].get<double>(), e["ts"].get<double>() + e["dur"].get<double>()};
      CHECK(e["args"]["task"] == "pick_place");  // the --calls line's keys
      CHECK(e["args"]["episode_step"] == s);       // one episode: its index is the trace's
      CHECK(e["args"].contains("lB"));
      CHECK(e["args"].contains("rho"));
      CHECK(e["args"]["kernels"].get<int>() > 0);
    }
  REQUIRE(call_span.size() == 4);
  for (const auto& e : j["traceEvents"]) {
    if (e["ph"] == "i") {
      CHECK(e["name"] == "decision");
      ++decisions;
      continue;
    }
    if (e["ph"] != "X" || e["name"] == "step") continue;
    const int s = e["args"]["step"];
    const double t0 = e["ts"], t1 = t0 + e["dur"].get<double>();
    CHECK(t0 >= call_span[s].first - 0.01);
    CHECK(t1 <= call_span[s].second + 1.0);
    if (e["cat"] == "kernel") ++kernels;
    else ++segments;
  }
  CHECK(decisions == 4);
  CHECK(segments == 4 * static_cast<int>(t.p->model().plan().size()));
  CHECK(kernels > 4 * 10);
}
