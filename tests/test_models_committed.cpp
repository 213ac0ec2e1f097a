// Committed models (models/<name>/ with a model.safetensors): the config parses and matches the
// weights, the checksum matches checksum.txt, and two short closed-loop episodes reproduce the
// recorded result (tests/data/models/<name>.json). EVLA_UPDATE_GOLDEN=1 rewrites the record.
#include <doctest/doctest.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>

#include "kernels/cpu/panel_gemm.h"
#include "runtime/checksum.h"
#include "runtime/policy.h"
#include "sim/runner.h"
#include "sim/tasks.h"
#include "test_helpers.h"
#include "eval/policy_agent.h"

using namespace evla;
namespace fs = std::filesystem;

namespace {

std::vector<std::string> committed_models() {
  std::vector<std::string> names;
  const fs::path dir = fs::path(test::source_dir()) / "models";
  if (!fs::is_directory(dir)) return names;
  for (const auto& e : fs::directory_iterator(dir))
    if (fs::exists(e.path() / "model.safetensors")) names.push_back(e.path().filename().string());
  std::sort(names.begin(), names.end());
  return names;
}

// Two short episodes (pick_place and open_drawer, 6 control ticks, 2 actions per call): the first chunk and
// the end-effector position at the end.
nlohmann::json run_short_episodes(Policy& p) {
  nlohmann::json out = nlohmann::json::array();
  const ModelConfig& c = p.model().config();
  for (auto [task, seed] : {std::pair{sim::TaskId::PickPlace, 3}, std::pair{sim::TaskId::OpenDrawer, 4}}) {
    sim::EnvConfig ec;
    ec.task = task;
    ec.image_size = c.image.height;
    ec.wrist_camera = c.image.cameras > 1;
    sim::Env env(ec);
    sim::RunnerOptions ro;
    ro.max_ticks = 6;
    ro.execute_actions = 2;  // three policy calls in the 6 ticks
    ro.record_steps = true;
    eval::PolicyAgent agent(p, nullptr, {}, 8);
    sim::EpisodeResult r = sim::run_episode(env, agent, seed, ro);
    REQUIRE(!r.steps.empty());
    out.push_back({{"task", sim::task_name(task)}, {"seed", seed}, {"calls", r.calls},
                   {"first_chunk", r.steps.front().chunk}, {"last_state", r.steps.back().state}});
  }
  return out;
}

}  // namespace

TEST_CASE("models: every committed model loads, matches its checksum and its recorded episodes") {
  const auto names = committed_models();
  if (names.empty()) {
    MESSAGE("SKIPPED models: no committed model under models/");
    return;
  }
  for (const auto& name : names) {
    INFO("model " << name);
    const std::string dir = test::source_dir() + "/models/" + name;
    PolicyOptions opt;
    opt.threads = 2;
    auto p = Policy::load(dir, opt);  // config validated against the weights
    CHECK(p->model().config().name.size() > 0);
    // 24-token models: every linear runs at <= 96 rows, so the loader packs them (AVX-512 builds).
    CHECK((p->model().packed_weight_bytes() > 0) == cpu::panel_gemm_available());
    // The packed weights' file pages went back to the kernel; the episodes below run without them.
    CHECK((p->model().released_weight_bytes() > 0) == cpu::panel_gemm_available());
    std::ifstream cf(dir + "/checksum.txt");
    REQUIRE_MESSAGE(cf.good(), dir << "/checksum.txt is missing (evla info prints the checksum)");
    std::string want;
    cf >> want;
    CHECK(checksum_hex(file_checksum(dir + "/model.safetensors")) == want);

    const std::string record = test::data_path("models/" + name + ".json");
    nlohmann::json got = run_short_episodes(*p);
    if (std::getenv("EVLA_UPDATE_GOLDEN")) {
      fs::create_directories(fs::path(record).parent_path());
      std::ofstream(record) << got.dump(1) << "\n";
    }
    std::ifstream rf(record);
    REQUIRE_MESSAGE(rf.good(), record << " is missing (run the test with EVLA_UPDATE_GOLDEN=1)");
    nlohmann::json want_eps = nlohmann::json::parse(rf);
    REQUIRE(want_eps.size() == got.size());
    for (size_t e = 0; e < got.size(); ++e) {
      CHECK(got[e]["calls"] == want_eps[e]["calls"]);
      std::vector<float> a = got[e]["first_chunk"], b = want_eps[e]["first_chunk"];
      REQUIRE(a.size() == b.size());
      // Same weights and observation; only the summation order of the CPU's vector width may
      // differ between machines (AVX-512 vs AVX2 vs NEON): 1e-4 relative.
      CHECK(test::rel_error(a.data(), b.data(), a.size()) < 1e-4);
      std::vector<float> s = got[e]["last_state"], t = want_eps[e]["last_state"];
      for (int k = 0; k < 3; ++k) CHECK(std::fabs(s[k] - t[k]) < 2e-3);  // metres after 6 ticks
    }
  }
}
