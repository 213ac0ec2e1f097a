// Bad input at the model and policy level: each gives an error naming the file, tensor or field.
#include <doctest/doctest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>

#include "runtime/policy.h"
#include "runtime/safetensors.h"
#include "test_helpers.h"
#include "eval/model_source.h"
#include "eval/policy_agent.h"

using namespace evla;
namespace fs = std::filesystem;

namespace {

std::string read_file(const std::string& p) {
  std::ifstream f(p);
  std::stringstream ss;
  ss << f.rdbuf();
  return ss.str();
}
void write_file(const std::string& p, const std::string& s) { std::ofstream(p) << s; }

// A copy of the golden flow model in a temp dir, to be damaged by each test.
struct ModelCopy {
  test::TempDir dir{"badmodel"};
  ModelCopy() {
    for (const char* f : {"config.json", "model.safetensors", "vocab.txt"})
      fs::copy_file(test::data_path("golden_flow/") + f, dir.str(f));
  }
  void replace_in_config(const std::string& from, const std::string& to) {
    std::string c = read_file(dir.str("config.json"));
    auto pos = c.find(from);
    REQUIRE(pos != std::string::npos);
    c.replace(pos, from.size(), to);
    write_file(dir.str("config.json"), c);
  }
};

}  // namespace

TEST_CASE("policy: a config width that disagrees with a weight names the tensor and both shapes") {
  ModelCopy m;
  m.replace_in_config("\"mlp\": 80", "\"mlp\": 96");  // llm.mlp
  test::check_error_mentions([&] { Policy::load(m.dir.str()); },
                             {"model.safetensors", "llm.layers.0.mlp.gate.weight", "96", "80"});
}

TEST_CASE("policy: a missing tensor is named") {
  ModelCopy m;
  SafeTensors st = SafeTensors::open(m.dir.str("model.safetensors"));
  std::vector<NamedTensor> kept;
  for (const auto& n : st.names()) {
    if (n == "head.final_ada.bias") continue;
    Tensor t = st.get(n);
    kept.push_back({n, st.info(n).shape, std::vector<float>(t.data, t.data + t.numel())});
  }
  write_safetensors(m.dir.str("model.safetensors"), kept);
  test::check_error_mentions([&] { Policy::load(m.dir.str()); }, {"model.safetensors", "head.final_ada.bias"});
}

TEST_CASE("policy: an extra tensor the architecture does not use is an error") {
  ModelCopy m;
  m.replace_in_config("\"layers\": 4,\n    \"heads\": 4", "\"layers\": 3,\n    \"heads\": 4");  // llm.layers
  test::check_error_mentions([&] { Policy::load(m.dir.str()); }, {"llm.layers.3", "not part of"});
}

TEST_CASE("policy: a vocabulary that disagrees with the embedding names vocab.txt") {
  ModelCopy m;
  write_file(m.dir.str("vocab.txt"), read_file(m.dir.str("vocab.txt")) + "extraword\n");
  test::check_error_mentions([&] { Policy::load(m.dir.str()); }, {"vocab.txt", "llm.embed.weight"});
}

TEST_CASE("policy: missing model directory and unknown backend") {
  test::check_error_mentions([&] { Policy::load("/nonexistent/model"); }, {"/nonexistent/model"});
  PolicyOptions opt;
  opt.backend = "tpu";
  test::check_error_mentions([&] { Policy::load(test::data_path("golden_flow"), opt); }, {"tpu"});
}

TEST_CASE("policy: bad observations name the field") {
  auto p = Policy::load(test::data_path("golden_flow"));
  eval::OwnedObservation good = eval::load_observation(test::data_path("golden_flow/io.safetensors"));
  ActionChunk chunk = p->make_chunk();
  p->step(good.view(), chunk);  // the good one works

  SUBCASE("image of the wrong size") {
    eval::OwnedObservation o = good;
    o.views[1].width = 16;
    test::check_error_mentions([&] { p->step(o.view(), chunk); }, {"observation.images[1]", "16x24"});
  }
  SUBCASE("wrong number of cameras") {
    eval::OwnedObservation o = good;
    o.views.pop_back();
    test::check_error_mentions([&] { p->step(o.view(), chunk); }, {"observation.images", "image.cameras"});
  }
  SUBCASE("NaN in the state") {
    eval::OwnedObservation o = good;
    o.state[3] = std::numeric_limits<float>::quiet_NaN();
    test::check_error_mentions([&] { p->step(o.view(), chunk); }, {"observation.state[3]", "NaN"});
  }
  SUBCASE("Inf in the state") {
    eval::OwnedObservation o = good;
    o.state[0] = std::numeric_limits<float>::infinity();
    test::check_error_mentions([&] { p->step(o.view(), chunk); }, {"observation.state[0]", "infinite"});
  }
  SUBCASE("state of the wrong length") {
    eval::OwnedObservation o = good;
    o.state.pop_back();
    test::check_error_mentions([&] { p->step(o.view(), chunk); }, {"observation.state", "state_dim"});
  }
  SUBCASE("empty instruction") {
    eval::OwnedObservation o = good;
    o.instruction.clear();
    test::check_error_mentions([&] { p->step(o.view(), chunk); }, {"instruction"});
  }
  SUBCASE("instruction of punctuation only") {
    eval::OwnedObservation o = good;
    o.instruction = "?! ...";
    test::check_error_mentions([&] { p->step(o.view(), chunk); }, {"instruction"});
  }
  SUBCASE("instruction longer than max_text_tokens") {
    eval::OwnedObservation o = good;
    o.instruction = "pick pick pick pick pick pick pick pick pick pick";
    test::check_error_mentions([&] { p->step(o.view(), chunk); }, {"instruction", "8"});
  }
}

TEST_CASE("policy agent: a simulator rendering fewer cameras than the model needs is an error naming both") {
  auto p = Policy::load(test::data_path("golden_flow"));  // two cameras
  eval::PolicyAgent agent(*p, nullptr, sched::LadderOptions{}, 10);
  agent.reset(1);
  sim::SimObservation o;
  o.height = o.width = p->model().config().image.height;
  o.images.assign(1, std::vector<uint8_t>(size_t(o.height) * o.width * 3, 128));
  o.state.assign(8, 0.f);
  o.instruction = "pick the red cube";
  std::vector<float> chunk(size_t(agent.horizon()) * 7);
  test::check_error_mentions([&] { agent.act(o, chunk.data()); }, {"renders 1 camera(s)", "needs 2"});
}

TEST_CASE("policy agent: a model with a non-square image cannot be simulated, and says so") {
  ModelConfig c = load_config(test::data_path("golden_flow") + "/config.json");  // 16x24
  test::check_error_mentions([&] { eval::env_config_for(c, sim::TaskId::Stack, "visual_matching"); },
                             {"square", "16x24"});
  c.image.width = c.image.height;
  const sim::EnvConfig ec = eval::env_config_for(c, sim::TaskId::Stack, "visual_matching");
  CHECK(ec.image_size == 16);
  CHECK(ec.wrist_camera);  // two cameras
}
