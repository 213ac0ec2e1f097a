// serve/mapping.h: the mapping file (docs/SERVE.md, "Mapping file") and the observation mapper's
// checks of every mapped key.
#include <doctest/doctest.h>

#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>

#include "runtime/config.h"
#include "core/error.h"
#include "serve/mapping.h"
#include "tests/serve_helpers.h"

using namespace evla;

namespace {

ModelConfig golden_config() { return load_config(test::data_path("golden_flow") + "/config.json"); }

}  // namespace

TEST_CASE("serve mapping: defaults fit openpi keys and the simulator's robot") {
  const ModelConfig c = golden_config();
  const serve::Mapping m = serve::default_mapping(c);
  CHECK(m.cameras == std::vector<std::string>{"observation/image", "observation/wrist_image"});
  CHECK(m.state == std::vector<std::string>{"observation/state"});
  CHECK(m.prompt == "prompt");
  CHECK(m.reset == "reset");
  CHECK(m.actions == "actions");
  CHECK(m.state_jump.indices == std::vector<int>{0, 1, 2});
  CHECK(m.state_jump.max == 0.5);
  CHECK(m.control_hz == 10);
  REQUIRE(m.action_names.size() == 7);
  CHECK(m.action_names[6] == "gripper");
  ModelConfig one = c;
  one.image.cameras = 1;
  one.head.state_dim = 5;
  const serve::Mapping m1 = serve::default_mapping(one);
  CHECK(m1.cameras == std::vector<std::string>{"observation/image"});
  CHECK(!m1.state_jump.enabled());  // not the simulator's state: no bound assumed
  CHECK(m1.action_names.empty());
}

TEST_CASE("serve mapping: a mapping file overrides keys; bad files are refused naming the key") {
  const ModelConfig c = golden_config();
  const serve::Mapping m = serve::parse_mapping(R"({
      "cameras": ["cam_high", "cam_wrist"], "state": ["joints", "gripper"], "prompt": "task",
      "default_prompt": "pick", "reset": "new_episode", "actions": "action_chunk",
      "state_jump": {"indices": [7], "max": 2.5}, "control_hz": 15})",
                                                "m.json", c);
  CHECK(m.cameras == std::vector<std::string>{"cam_high", "cam_wrist"});
  CHECK(m.state == std::vector<std::string>{"joints", "gripper"});
  CHECK(m.prompt == "task");
  CHECK(m.default_prompt == "pick");
  CHECK(m.reset == "new_episode");
  CHECK(m.actions == "action_chunk");
  CHECK(m.state_jump.indices == std::vector<int>{7});
  CHECK(m.state_jump.max == 2.5);
  CHECK(m.control_hz == 15);
  CHECK(serve::parse_mapping(R"({"state": "s", "state_jump": null})", "m.json", c).state == std::vector<std::string>{"s"});
  CHECK(!serve::parse_mapping(R"({"state_jump": null})", "m.json", c).state_jump.enabled());
  const nlohmann::json j = serve::mapping_to_json(m);
  CHECK(j["cameras"][1] == "cam_wrist");
  CHECK(j["state_jump"]["max"] == 2.5);

  auto refuses = [&](const std::string& text, const std::vector<std::string>& fragments) {
    INFO(text);
    test::check_error_mentions([&] { serve::parse_mapping(text, "m.json", c); }, fragments);
  };
  refuses(R"({"camera": ["a", "b"]})", {"m.json: camera: unknown key", "cameras"});
  refuses(R"({"cameras": ["a"]})", {"m.json: cameras: 1 key(s), the model has 2 camera(s)"});
  refuses(R"({"cameras": ["a", 3]})", {"m.json: cameras[1]: expected a string"});
  refuses(R"({"cameras": ["a", ""]})", {"cameras[1]: an empty key"});
  refuses(R"({"prompt": "p", "prompt": "q"})", {"m.json: prompt: key appears twice"});
  refuses(R"({"cameras": ["a", "b"], "state": "a"})", {"state[0]: key 'a' is used twice"});
  refuses(R"({"state_jump": {"indices": [8], "max": 1}})", {"state_jump.indices[0]", "[0, 8)"});
  refuses(R"({"state_jump": {"indices": [0], "max": -1}})", {"state_jump.max: expected a positive number"});
  refuses(R"({"state_jump": {"indices": [0]}})", {"state_jump: expected null or"});
  refuses(R"({"actions": "server_timing"})", {"actions: 'server_timing' is a key of the response"});
  refuses(R"({"action_names": ["a"]})", {"action_names: 1 entries, the model's action_dim is 7"});
  refuses(R"({"control_hz": 0})", {"control_hz: expected a positive number"});
  refuses(R"({"state": )", {"m.json: malformed JSON"});
  refuses(R"([1, 2])", {"(top level): expected a JSON object"});
  refuses(std::string(65, '[') + std::string(65, ']'), {"m.json: JSON nested deeper than 64 levels"});
  test::TempDir dir("serve-mapping");
  test::check_error_mentions([&] { serve::load_mapping(dir.str("missing.json"), c); }, {"missing.json"});
  std::ofstream(dir.str("ok.json")) << R"({"prompt": "instruction"})";
  CHECK(serve::load_mapping(dir.str("ok.json"), c).prompt == "instruction");
}

TEST_CASE("serve mapping: the mapper reads images, state and prompt, and names the key of every bad one") {
  const ModelConfig c = golden_config();  // 2 cameras of 16x24, state 8
  const eval::OwnedObservation o = test::golden_observation();
  serve::ObservationMapper mapper(serve::default_mapping(c), c);
  serve::MsgDocument d;
  const std::string good = test::openpi_observation(o).bytes();
  d.parse(test::as_bytes(good));
  mapper.map(d);
  Observation obs = mapper.observation();
  REQUIRE(obs.images.size() == 2);
  CHECK(obs.images[0].height == 16);
  CHECK(obs.images[0].width == 24);
  CHECK(std::memcmp(obs.images[1].data, o.pixels[1].data(), o.pixels[1].size()) == 0);
  CHECK(std::vector<float>(obs.state.begin(), obs.state.end()) == o.state);
  CHECK(obs.instruction == o.instruction);
  CHECK(!mapper.reset_requested());

  // The state split over two keys (joints + gripper), one of them float64.
  serve::Mapping split = serve::default_mapping(c);
  split.state = {"joints", "gripper"};
  serve::ObservationMapper m2(split, c);
  const std::vector<float> joints(o.state.begin(), o.state.begin() + 6);
  const std::vector<double> grip = {o.state[6], o.state[7]};
  const std::string two = test::openpi_observation(o).remove("observation/state").f32("joints", joints).f64("gripper", grip).bytes();
  d.parse(test::as_bytes(two));
  m2.map(d);
  CHECK(std::vector<float>(m2.observation().state.begin(), m2.observation().state.end()) == o.state);

  auto refuses = [&](const test::MsgMap& msg, const std::vector<std::string>& fragments) {
    const std::string bytes = msg.bytes();
    d.parse(test::as_bytes(bytes));
    test::check_error_mentions([&] { mapper.map(d); }, fragments);
  };
  const uint8_t big[32 * 32 * 3] = {};
  std::vector<float> nan_state = o.state;
  nan_state[3] = std::nanf("");
  std::vector<double> inf_state(o.state.begin(), o.state.end());
  inf_state[5] = 1e300;
  refuses(test::openpi_observation(o).remove("observation/wrist_image"), {"observation/wrist_image: missing key (camera 1 of 2"});
  refuses(test::openpi_observation(o).remove("observation/image").u8_image("observation/image", 32, 32, big),
          {"observation/image: 32x32 pixels, the model expects 16x24"});
  refuses(test::openpi_observation(o).remove("observation/image").u8_image("observation/image", 16, 24, big, 1),
          {"observation/image: shape [16, 24, 1], expected [height, width, 3] = [16, 24, 3]"});
  const std::vector<float> float_image(16 * 24 * 3, 0.5f);
  refuses(test::openpi_observation(o).remove("observation/image").array("observation/image", "<f4", {16, 24, 3},
                                                                       float_image.data(), float_image.size() * 4),
          {"observation/image: dtype <f4, images must be |u1"});
  refuses(test::openpi_observation(o).remove("observation/state").f32("observation/state", nan_state),
          {"observation/state: [3] is NaN"});
  refuses(test::openpi_observation(o).remove("observation/state").f64("observation/state", inf_state),
          {"observation/state: [5] = 1e+300 is outside the float32 range"});
  refuses(test::openpi_observation(o).remove("observation/state").f32("observation/state", {1, 2, 3}),
          {"observation/state: 3 values, the model expects 8 (head.state_dim)"});
  refuses(test::openpi_observation(o).remove("observation/state").array("observation/state", "|u1", {8}, big, 8),
          {"observation/state: dtype |u1, the state must be <f4 or <f8"});
  refuses(test::openpi_observation(o).remove("observation/state").array("observation/state", "<f4", {2, 4}, o.state.data(), 32),
          {"observation/state: shape [2, 4], the state must be a vector"});
  refuses(test::openpi_observation(o).remove("prompt"), {"prompt: missing key"});
  refuses(test::openpi_observation(o).remove("prompt").str("prompt", ""), {"prompt: empty instruction"});
  refuses(test::openpi_observation(o).remove("prompt").str("prompt", std::string(2000, 'a')),
          {"prompt: 2000 bytes, more than the limit of 1024"});
  refuses(test::openpi_observation(o).remove("prompt").boolean("prompt", true), {"prompt: expected a string", "the boolean true"});
  refuses(test::openpi_observation(o).str("reset", "yes"), {"reset: expected true or false", "the string 'yes'"});
  refuses(test::MsgMap(), {"observation/image: missing key"});
  test::OwnedDoc arr;
  arr.parse(std::string("\x91\x01", 2));
  test::check_error_mentions([&] { mapper.map(arr.doc); }, {"observation: expected a msgpack map", "an array of 1 values"});

  // The reset flag: a boolean, or a numpy bool scalar.
  refuses(test::openpi_observation(o).raw("reset", std::string("\x01", 1)), {"reset: expected true or false", "the integer 1"});
  test::OwnedDoc od;
  mapper.map(od.parse(test::openpi_observation(o).boolean("reset", true).bytes()));
  CHECK(mapper.reset_requested());
  msgpack::sbuffer b;
  msgpack::packer<msgpack::sbuffer> pk(b);
  pk.pack_map(3);
  pk.pack_bin(13);
  pk.pack_bin_body("__npgeneric__", 13);
  pk.pack_true();
  pk.pack_bin(4);
  pk.pack_bin_body("data", 4);
  pk.pack_true();
  pk.pack_bin(5);
  pk.pack_bin_body("dtype", 5);
  pk.pack(std::string("|b1"));
  mapper.map(od.parse(test::openpi_observation(o).raw("reset", std::string(b.data(), b.size())).bytes()));
  CHECK(mapper.reset_requested());
  // A default prompt stands in for an absent key.
  serve::Mapping dp = serve::default_mapping(c);
  dp.default_prompt = "close the drawer";
  serve::ObservationMapper m3(dp, c);
  m3.map(od.parse(test::openpi_observation(o).remove("prompt").bytes()));
  CHECK(m3.observation().instruction == "close the drawer");
}
