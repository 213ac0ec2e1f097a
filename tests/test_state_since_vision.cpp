// head.state_since_vision (docs/MODEL.md, "State since vision"): the config key, the widened
// state_enc.fc1, the head's input after fresh and reused frames, and that with fresh frames the
// model computes what the same weights without the flag compute.
#include <doctest/doctest.h>

#include <fstream>

#include "tests/state_since_vision_check.h"

using namespace evla;

namespace {
PolicyOptions on_cpu() {
  PolicyOptions o;
  o.threads = 2;
  return o;
}
}  // namespace

TEST_CASE("config: head.state_since_vision parses, round-trips and must be a boolean") {
  const std::string text = config_to_json(load_config(test::data_path("golden_flow") + "/config.json"));
  ModelConfig c = parse_config(text, "config.json");
  CHECK_FALSE(c.head.state_since_vision);
  CHECK(c.head.state_input_dim() == c.head.state_dim);
  CHECK(config_to_json(c).find("state_since_vision") == std::string::npos);  // old files unchanged
  c.head.state_since_vision = true;
  const ModelConfig back = parse_config(config_to_json(c), "round-trip");
  CHECK(back.head.state_since_vision);
  CHECK(back.head.state_input_dim() == 2 * c.head.state_dim);
  std::string bad = config_to_json(c);
  const size_t at = bad.find("\"state_since_vision\": true");
  REQUIRE(at != std::string::npos);
  bad.replace(at, std::string("\"state_since_vision\": true").size(), "\"state_since_vision\": 1");
  test::check_error_mentions([&] { parse_config(bad, "cfg.json"); }, {"cfg.json", "head.state_since_vision", "true or false"});
}

TEST_CASE("model: head.state_since_vision needs state_enc.fc1 with twice state_dim columns") {
  test::TempDir d("since-vision-shape");
  ModelConfig c = test::since_vision_config("golden_flow", false);
  write_random_model(c, d.str("m"), 3);
  c.head.state_since_vision = true;  // the config says widened, the weights are not
  std::ofstream(d.str("m/config.json")) << config_to_json(c) << "\n";
  test::check_error_mentions([&] { Policy::load(d.str("m"), on_cpu()); }, {"head.state_enc.fc1.weight"});
}

TEST_CASE("model: with head.state_since_vision the head sees the state's change since the frames") {
  for (const char* golden : {"golden_flow", "golden_ddim"}) {
    INFO(golden);
    test::TempDir d("since-vision");
    test::write_since_vision_pair(golden, d.str("flag"), d.str("plain"), 21);
    auto flag = Policy::load(d.str("flag"), on_cpu());
    auto plain = Policy::load(d.str("plain"), on_cpu());
    CHECK(flag->model().config().head.state_input_dim() == 2 * flag->model().config().head.state_dim);
    const auto f = test::run_since_vision_steps(*flag, true);
    const auto p = test::run_since_vision_steps(*plain, false);
    // Fresh frames (steps 0 and 2): the change is zero, so the extra columns add nothing.
    CHECK(test::rel_error(f[0].data(), p[0].data(), p[0].size()) < 1e-6);
    CHECK(test::rel_error(f[2].data(), p[2].data(), p[2].size()) < 1e-6);
    // Reused z_bar (step 1): the change since the frames reaches the head, the plain model
    // cannot see it.
    CHECK(test::rel_error(f[1].data(), p[1].data(), p[1].size()) > 1e-3);
  }
}
