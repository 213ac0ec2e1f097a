// Committed schedulers (models/<name>/scheduler*.safetensors and threshold.txt) replayed in closed
// loop against their recorded result, tests/data/schedulers/<name>.json: per scheduler two short
// episodes with the levels (lB, lH) of every call, the first and the last chunk and the final
// end-effector position. A retrained or retuned scheduler changes its record; regenerate all of
// them with
//   EVLA_UPDATE_GOLDEN=1 build/evla_tests -tc='schedulers: every committed scheduler*'
// (docs/ROBUSTNESS.md, "Committed records").
#include <doctest/doctest.h>

#include <algorithm>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include "runtime/policy.h"
#include "runtime/safetensors.h"
#include "scheduler/factory.h"
#include "sim/runner.h"
#include "sim/tasks.h"
#include "test_helpers.h"
#include "eval/policy_agent.h"

using namespace evla;
namespace fs = std::filesystem;

namespace {

struct Committed {
  std::string file;  // under models/<model>/
  std::string spec;  // --scheduler
  bool aligned = false;
  bool camera = false;  // trained with --level1 camera (then with --probe last-probe)
};

// The model's scheduler files, by name: every scheduler*.safetensors (learned) and threshold.txt.
std::vector<Committed> committed_schedulers(const fs::path& dir) {
  std::vector<Committed> out;
  for (const auto& e : fs::directory_iterator(dir)) {
    const std::string name = e.path().filename().string();
    if (name.rfind("scheduler", 0) == 0 && e.path().extension() == ".safetensors") {
      Committed c{name, "learned:" + e.path().string()};
      // Trained under aligned head reuse or the level-1 form `camera`: replayed with it (the info
      // metadata says which).
      const auto meta = SafeTensors::open(e.path().string()).metadata();
      if (auto it = meta.find("info"); it != meta.end()) {
        const nlohmann::json info = nlohmann::json::parse(it->second);
        c.aligned = info.value("head_reuse", "fixed") == "aligned";
        c.camera = info.value("level1", "residual") == "camera";
      }
      out.push_back(c);
    } else if (name == "threshold.txt") {
      std::ifstream f(e.path());
      std::string line;
      std::getline(f, line);
      out.push_back({name, "threshold:" + line});
    }
  }
  std::sort(out.begin(), out.end(), [](const Committed& a, const Committed& b) { return a.file < b.file; });
  return out;
}

std::vector<std::string> scheduled_models() {
  std::vector<std::string> names;
  const fs::path dir = fs::path(test::source_dir()) / "models";
  if (!fs::is_directory(dir)) return names;
  for (const auto& e : fs::directory_iterator(dir))
    if (fs::exists(e.path() / "model.safetensors") && !committed_schedulers(e.path()).empty())
      names.push_back(e.path().filename().string());
  std::sort(names.begin(), names.end());
  return names;
}

constexpr int kExecute = 4;  // actions per call: 12 calls in 48 ticks

// Two episodes (pick_place seed 3, conveyor_pick seed 5; 48 ticks each, or only their first call
// where `first_call_only`) under one scheduler.
nlohmann::json replay(Policy& p, const Committed& c, bool first_call_only) {
  nlohmann::json out = nlohmann::json::array();
  const ModelConfig& cfg = p.model().config();
  auto scheduler = sched::make_scheduling_policy(c.spec);
  sched::LadderOptions lopt;
  lopt.head_shift = c.aligned ? kExecute : 0;
  if (c.camera) {
    lopt.level1 = sched::Level1Form::FirstCamera;
    lopt.probe = sched::ProbeMode::LastProbe;
  }
  for (auto [task, seed] : {std::pair{sim::TaskId::PickPlace, 3}, std::pair{sim::TaskId::ConveyorPick, 5}}) {
    sim::EnvConfig ec;
    ec.task = task;
    ec.image_size = cfg.image.height;
    ec.wrist_camera = cfg.image.cameras > 1;
    sim::Env env(ec);
    sim::RunnerOptions ro;
    ro.max_ticks = first_call_only ? kExecute : 48;
    ro.execute_actions = kExecute;
    ro.record_steps = true;
    eval::PolicyAgent agent(p, scheduler.get(), lopt, 60);
    nlohmann::json levels = nlohmann::json::array();
    int forced = 0;
    agent.on_record = [&](const sched::StepRecord& r) {
      levels.push_back({r.decision.backbone, r.decision.head});
      forced += r.forced_full;
    };
    sim::EpisodeResult res = sim::run_episode(env, agent, seed, ro);
    REQUIRE(!res.steps.empty());
    out.push_back({{"task", sim::task_name(task)}, {"seed", seed}, {"calls", res.calls}, {"levels", levels},
                   {"forced_full", forced}, {"first_chunk", res.steps.front().chunk},
                   {"last_chunk", res.steps.back().chunk}, {"last_state", res.steps.back().state}});
  }
  return out;
}

// The kernels' vector path of this build (-march=native picks it): the summation order, so
// whether a closed-loop replay can be exact.
std::string kernel_isa() {
#if defined(__x86_64__) && defined(__AVX512F__)
  return "x86_64-avx512";
#elif defined(__x86_64__) && defined(__AVX2__) && defined(__FMA__)
  return "x86_64-avx2";
#elif defined(__x86_64__)
  return "x86_64";
#elif defined(__aarch64__)
  return "aarch64";
#else
  return "other";
#endif
}

}  // namespace

TEST_CASE("schedulers: every committed scheduler replays its recorded closed-loop levels and chunks") {
  const auto models = scheduled_models();
  REQUIRE_MESSAGE(!models.empty(), "no committed model with a scheduler under models/");
  const bool update = std::getenv("EVLA_UPDATE_GOLDEN") != nullptr;
  int replayed = 0, reused_calls = 0;
  for (const auto& name : models) {
    INFO("model " << name);
    const fs::path dir = fs::path(test::source_dir()) / "models" / name;
    PolicyOptions opt;
    opt.threads = 2;
    auto p = Policy::load(dir.string(), opt);
    const std::string record = test::data_path("schedulers/" + name + ".json");
    std::ifstream rf(record);
    REQUIRE_MESSAGE(bool(update || rf.good()), record << " is missing (regenerate: EVLA_UPDATE_GOLDEN=1 build/evla_tests "
                                                   "-tc='schedulers: every committed scheduler*')");
    nlohmann::json want = update ? nlohmann::json::object() : nlohmann::json::parse(rf);
    REQUIRE_MESSAGE(bool(update || want.contains("isa")),
                    record << ": no \"isa\" (the kernels' vector path it was recorded with)");
    const std::string record_isa = update ? kernel_isa() : want["isa"].get<std::string>();
    want.erase("isa");
    // Exact replay only with the recording's summation order (same ISA path); otherwise a
    // decision at a threshold's edge can flip and the episode take another path, so only each
    // episode's first call (full compute, before any decision depends on a signal) is run and
    // compared.
    const bool exact = record_isa == kernel_isa();
    INFO("recorded with " << record_isa << ", this build " << kernel_isa());
    nlohmann::json got = nlohmann::json::object();
    for (const Committed& c : committed_schedulers(dir)) got[c.file] = replay(*p, c, !exact);
    if (update) {
      nlohmann::json out = got;
      out["isa"] = kernel_isa();
      fs::create_directories(fs::path(record).parent_path());
      std::ofstream(record) << out.dump(1) << "\n";
      want = got;
    }
    // The record names exactly the committed schedulers: a new, renamed or removed file needs a
    // new record.
    std::vector<std::string> got_names, want_names;
    for (const auto& [k, v] : got.items()) got_names.push_back(k);
    for (const auto& [k, v] : want.items()) want_names.push_back(k);
    CHECK(got_names == want_names);
    for (const auto& [file, episodes] : got.items()) {
      INFO("scheduler " << file);
      if (!want.contains(file)) continue;
      const nlohmann::json& w = want[file];
      REQUIRE(w.size() == episodes.size());
      for (size_t e = 0; e < episodes.size(); ++e) {
        INFO("episode " << episodes[e]["task"].get<std::string>());
        if (!exact) {
          std::vector<float> a = episodes[e]["first_chunk"], b = w[e]["first_chunk"];
          REQUIRE(a.size() == b.size());
          CHECK(test::rel_error(a.data(), b.data(), a.size()) < 1e-4);
          CHECK(episodes[e]["levels"][0].dump() == w[e]["levels"][0].dump());
          for (const auto& l : w[e]["levels"]) reused_calls += l[0].get<int>() > 0 || l[1].get<int>() > 0;
          ++replayed;
          continue;
        }
        CHECK(episodes[e]["calls"] == w[e]["calls"]);
        // The decisions, call by call.
        CHECK(episodes[e]["levels"].dump() == w[e]["levels"].dump());
        CHECK(episodes[e]["forced_full"] == w[e]["forced_full"]);
        for (const char* key : {"first_chunk", "last_chunk"}) {
          INFO(key);
          std::vector<float> a = episodes[e][key], b = w[e][key];
          REQUIRE(a.size() == b.size());
          // As test_models_committed.cpp: only the summation order of the CPU's vector width may
          // differ between machines: 1e-4 relative.
          CHECK(test::rel_error(a.data(), b.data(), a.size()) < 1e-4);
        }
        std::vector<float> s = episodes[e]["last_state"], t = w[e]["last_state"];
        for (int k = 0; k < 3; ++k) CHECK(std::fabs(s[k] - t[k]) < 2e-3);
        for (const auto& l : episodes[e]["levels"]) reused_calls += l[0].get<int>() > 0 || l[1].get<int>() > 0;
        ++replayed;
      }
    }
  }
  MESSAGE(replayed << " scheduled episodes replayed, " << reused_calls << " calls with reuse");
  CHECK(replayed >= 2);
  CHECK(reused_calls > 0);  // the records exercise the reuse levels, not only full compute
}
