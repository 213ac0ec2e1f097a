// config.json parsing and validation (docs/MODEL.md "Config", docs/FORMATS.md "config.json").
#include <doctest/doctest.h>

#include <unistd.h>

#include <atomic>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "runtime/config.h"
#include "core/error.h"

using namespace evla;
using json = nlohmann::json;
namespace fs = std::filesystem;

namespace {

const char* kValid = R"({
  "format": "evla-vla-1",
  "name": "tiny-gr00t",
  "image":  {"height": 64, "width": 48, "cameras": 2},
  "vision": {"patch": 8, "width": 128, "layers": 4, "heads": 4, "mlp": 512, "eps": 1e-6},
  "llm":    {"width": 192, "layers": 8, "heads": 6, "kv_heads": 2, "head_dim": 32, "mlp": 512,
             "rope_theta": 10000.0, "eps": 1e-5, "max_text_tokens": 16},
  "head":   {"type": "flow_dit", "width": 128, "layers": 4, "heads": 4, "mlp": 384, "eps": 1e-6,
             "steps": 4, "horizon": 16, "action_dim": 3, "state_dim": 2,
             "train_timesteps": 100, "beta_start": 1e-4, "beta_end": 0.02,
             "cfg_scale": 1.5, "clip_sample": 0.0, "noise_scale": 0.25},
  "normalization": {"state_mean": [0.5, -1], "state_std": [2, 0.25],
                    "action_mean": [0, 0.1, 0.2], "action_std": [1, 1, 3]}
})";

const std::string kSrc = "models/x/config.json";

// Parses kValid with one modification: set `ptr` to `value`, or remove it when `remove`.
std::string error_for(const std::string& ptr, const json& value, bool remove = false) {
  json j = json::parse(kValid);
  const json::json_pointer p(ptr);
  if (remove) {
    j[p.parent_pointer()].erase(p.back());
  } else {
    j[p] = value;
  }
  try {
    parse_config(j.dump(), kSrc);
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

bool contains(const std::string& hay, const std::string& needle) {
  return hay.find(needle) != std::string::npos;
}

// Checks that `msg` starts with "<source>: <field>: " and contains `detail`.
void check_error(const std::string& msg, const std::string& field, const std::string& detail) {
  CAPTURE(msg);
  CHECK(msg.rfind(kSrc + ": " + field + ": ", 0) == 0);
  CHECK(contains(msg, detail));
}

}  // namespace

TEST_CASE("io: config valid file parses with every field") {
  ModelConfig c = parse_config(kValid, kSrc);
  CHECK(c.name == "tiny-gr00t");
  CHECK(c.image.height == 64);
  CHECK(c.image.width == 48);
  CHECK(c.image.cameras == 2);
  CHECK(c.vision.patch == 8);
  CHECK(c.vision.width == 128);
  CHECK(c.vision.layers == 4);
  CHECK(c.vision.heads == 4);
  CHECK(c.vision.mlp == 512);
  CHECK(c.vision.eps == 1e-6f);
  CHECK(c.llm.width == 192);
  CHECK(c.llm.layers == 8);
  CHECK(c.llm.heads == 6);
  CHECK(c.llm.kv_heads == 2);
  CHECK(c.llm.head_dim == 32);
  CHECK(c.llm.mlp == 512);
  CHECK(c.llm.rope_theta == 10000.f);
  CHECK(c.llm.eps == 1e-5f);
  CHECK(c.llm.max_text_tokens == 16);
  CHECK(c.head.type == HeadType::FlowDit);
  CHECK(c.head.width == 128);
  CHECK(c.head.layers == 4);
  CHECK(c.head.heads == 4);
  CHECK(c.head.mlp == 384);
  CHECK(c.head.steps == 4);
  CHECK(c.head.horizon == 16);
  CHECK(c.head.action_dim == 3);
  CHECK(c.head.state_dim == 2);
  CHECK(c.head.train_timesteps == 100);
  CHECK(c.head.beta_start == 1e-4f);
  CHECK(c.head.beta_end == 0.02f);
  CHECK(c.head.cfg_scale == 1.5f);
  CHECK(c.head.clip_sample == 0.f);
  CHECK(c.head.noise_scale == 0.25f);
  CHECK(c.norm.state_mean == std::vector<float>{0.5f, -1.f});
  CHECK(c.norm.state_std == std::vector<float>{2.f, 0.25f});
  CHECK(c.norm.action_mean == std::vector<float>{0.f, 0.1f, 0.2f});
  CHECK(c.norm.action_std == std::vector<float>{1.f, 1.f, 3.f});
  CHECK(c.patches_per_camera() == 48);
  CHECK(c.vision_tokens() == 96);
  CHECK(c.max_tokens() == 112);
  CHECK(std::string(head_type_name(c.head.type)) == "flow_dit");
  CHECK(std::string(head_type_name(HeadType::DdimDit)) == "ddim_dit");
}

TEST_CASE("io: config defaults for the ddim keys and the normalization") {
  json j = json::parse(kValid);
  for (const char* k : {"train_timesteps", "beta_start", "beta_end", "cfg_scale", "clip_sample", "noise_scale"})
    j["head"].erase(k);
  j.erase("normalization");
  j["head"]["type"] = "ddim_dit";
  j["head"]["steps"] = 10;
  ModelConfig c = parse_config(j.dump(), kSrc);
  CHECK(c.head.type == HeadType::DdimDit);
  CHECK(c.head.train_timesteps == 1000);
  CHECK(c.head.beta_start == 1e-4f);
  CHECK(c.head.beta_end == 0.02f);
  CHECK(c.head.cfg_scale == 1.f);
  CHECK(c.head.clip_sample == 0.f);
  CHECK(c.head.noise_scale == 1.f);
  CHECK(c.head.pool == HeadPool::Mean);
  CHECK(c.norm.state_mean == std::vector<float>(2, 0.f));
  CHECK(c.norm.state_std == std::vector<float>(2, 1.f));
  CHECK(c.norm.action_mean == std::vector<float>(3, 0.f));
  CHECK(c.norm.action_std == std::vector<float>(3, 1.f));

  // A partial normalization object: the missing vectors default.
  j["normalization"] = {{"action_std", {2, 2, 2}}};
  ModelConfig p = parse_config(j.dump(), kSrc);
  CHECK(p.norm.action_std == std::vector<float>(3, 2.f));
  CHECK(p.norm.state_std == std::vector<float>(2, 1.f));
  // Integers are accepted where a float is expected.
  j["llm"]["rope_theta"] = 500000;
  CHECK(parse_config(j.dump(), kSrc).llm.rope_theta == 500000.f);
}

TEST_CASE("io: config_to_json round-trips through parse_config") {
  ModelConfig a = parse_config(kValid, kSrc);
  a.head.type = HeadType::DdimDit;
  a.head.steps = 10;
  a.head.clip_sample = 1.5f;
  a.head.pool = HeadPool::Last;
  a.llm.eps = 1e-6f;
  const std::string text = config_to_json(a);
  CHECK(contains(text, "\"format\": \"evla-vla-1\""));
  CHECK(contains(text, "1e-06"));  // floats written in their shortest form
  ModelConfig b = parse_config(text, "roundtrip");
  CHECK(config_to_json(b) == text);
  CHECK(b.name == a.name);
  CHECK(b.image.cameras == a.image.cameras);
  CHECK(b.vision.eps == a.vision.eps);
  CHECK(b.llm.eps == a.llm.eps);
  CHECK(b.llm.rope_theta == a.llm.rope_theta);
  CHECK(b.head.type == HeadType::DdimDit);
  CHECK(b.head.steps == 10);
  CHECK(b.head.clip_sample == 1.5f);
  CHECK(b.head.noise_scale == 0.25f);
  CHECK(b.head.pool == HeadPool::Last);
  CHECK(contains(text, "\"pool\": \"last\""));
  CHECK(b.head.beta_start == a.head.beta_start);
  CHECK(b.norm.action_mean == a.norm.action_mean);
  CHECK(b.norm.state_std == a.norm.state_std);

  // A default-constructed config (empty normalization) also round-trips and gets the defaults.
  ModelConfig d;
  d.name = "defaults";
  const std::string dtext = config_to_json(d);
  CHECK(contains(dtext, "\"state_std\": ["));  // the defaults are written out explicitly
  ModelConfig e = parse_config(dtext, "defaults");
  CHECK(e.norm.state_std == std::vector<float>(8, 1.f));
  CHECK(e.norm.action_mean == std::vector<float>(7, 0.f));
}

TEST_CASE("io: config bad input: missing key names the field") {
  check_error(error_for("/llm/kv_heads", nullptr, true), "llm.kv_heads", "missing");
  check_error(error_for("/image", nullptr, true), "image", "missing");
  check_error(error_for("/head/state_dim", nullptr, true), "head.state_dim", "missing");
  check_error(error_for("/format", nullptr, true), "format", "missing");
  check_error(error_for("/name", nullptr, true), "name", "missing");
  check_error(error_for("/vision/eps", nullptr, true), "vision.eps", "missing");
}

TEST_CASE("io: config bad input: unknown key names it") {
  check_error(error_for("/llm/kv_head", 2), "llm.kv_head", "unknown key");
  check_error(error_for("/extra", 1), "extra", "unknown key");
  check_error(error_for("/normalization/state_var", json::array({1, 1})),
              "normalization.state_var", "unknown key");
  check_error(error_for("/head/dropout", 0.1), "head.dropout", "unknown key");
}

TEST_CASE("io: config bad input: wrong types name the field") {
  check_error(error_for("/llm/heads", 6.5), "llm.heads", "expected an integer");
  check_error(error_for("/llm/heads", 6.0), "llm.heads", "expected an integer");
  check_error(error_for("/image/height", "64"), "image.height", "expected an integer");
  check_error(error_for("/image/cameras", true), "image.cameras", "expected an integer");
  check_error(error_for("/llm/rope_theta", "10000"), "llm.rope_theta", "expected a number");
  check_error(error_for("/vision/eps", false), "vision.eps", "expected a number");
  check_error(error_for("/name", 3), "name", "expected a string");
  check_error(error_for("/head/type", 1), "head.type", "expected a string");
  check_error(error_for("/vision", json::array({1})), "vision", "expected a JSON object");
  check_error(error_for("/normalization", nullptr), "normalization", "expected a JSON object, found null");
  check_error(error_for("/normalization/state_std", 1.0), "normalization.state_std",
              "expected an array");
  check_error(error_for("/normalization/state_mean", json::array({0, "x"})),
              "normalization.state_mean[1]", "expected a number");
  check_error(error_for("/llm/eps", 1e300), "llm.eps", "finite");
  check_error(error_for("/llm/width", -192), "llm.width", "at least 1");
  check_error(error_for("/llm/width", 0), "llm.width", "at least 1");
  check_error(error_for("/llm/mlp", 1e12), "llm.mlp", "expected an integer");
  check_error(error_for("/llm/mlp", 4000000000000LL), "llm.mlp", "too large");
}

TEST_CASE("io: config bad input: format, head type, malformed JSON, duplicate key") {
  check_error(error_for("/format", "evla-vla-2"), "format", "'evla-vla-2' is not supported");
  check_error(error_for("/head/type", "diffusion"), "head.type", "'diffusion'");
  check_error(error_for("/name", ""), "name", "empty");
  try {
    parse_config("{\"format\": \"evla-vla-1\", ", kSrc);
    FAIL("expected an error");
  } catch (const Error& e) {
    CHECK(contains(e.what(), kSrc));
    CHECK(contains(e.what(), "malformed JSON"));
  }
  try {
    parse_config("[1, 2]", kSrc);
    FAIL("expected an error");
  } catch (const Error& e) {
    CHECK(contains(e.what(), kSrc));
    CHECK(contains(e.what(), "expected a JSON object"));
  }
  std::string dup = kValid;
  dup.replace(dup.find("\"heads\": 6"), 10, "\"heads\": 6, \"heads\": 3");
  try {
    parse_config(dup, kSrc);
    FAIL("expected an error");
  } catch (const Error& e) {
    check_error(e.what(), "llm.heads", "twice");
  }
}

TEST_CASE("io: config bad input: every load-time constraint names the field") {
  check_error(error_for("/image/height", 60), "image.height", "60 is not divisible by vision.patch 8");
  check_error(error_for("/image/width", 50), "image.width", "50 is not divisible by vision.patch 8");
  check_error(error_for("/vision/heads", 3), "vision.width", "128 is not divisible by heads 3");
  check_error(error_for("/llm/kv_heads", 4), "llm.heads", "6 is not divisible by kv_heads 4");
  check_error(error_for("/head/heads", 3), "head.width", "128 is not divisible by heads 3");
  {
    json j = json::parse(kValid);
    j["head"]["width"] = 129;
    j["head"]["heads"] = 3;
    try {
      parse_config(j.dump(), kSrc);
      FAIL("expected an error");
    } catch (const Error& e) {
      check_error(e.what(), "head.width", "must be even");
    }
  }
  check_error(error_for("/llm/layers", 1), "llm.layers", "at least 2");
  check_error(error_for("/head/steps", 0), "head.steps", "at least 1");
  check_error(error_for("/llm/head_dim", 33), "llm.head_dim", "must be even");
  check_error(error_for("/normalization/state_mean", json::array({0, 0, 0})),
              "normalization.state_mean", "length 3 differs from head.state_dim 2");
  check_error(error_for("/normalization/action_std", json::array({1, 1})),
              "normalization.action_std", "length 2 differs from head.action_dim 3");
  check_error(error_for("/normalization/state_std", json::array({1, 0})),
              "normalization.state_std[1]", "must be > 0");
  check_error(error_for("/normalization/action_std", json::array({1, -2, 1})),
              "normalization.action_std[1]", "must be > 0");
  check_error(error_for("/llm/eps", 0), "llm.eps", "must be > 0");
  check_error(error_for("/llm/rope_theta", -1), "llm.rope_theta", "must be > 0");
  check_error(error_for("/head/clip_sample", -1), "head.clip_sample", "must be >= 0");
  check_error(error_for("/head/noise_scale", -0.5), "head.noise_scale", "must be finite and >= 0");
  check_error(error_for("/head/pool", "max"), "head.pool", "'max' is not a pooling");
  check_error(error_for("/head/pool", 1), "head.pool", "expected a string");
  check_error(error_for("/image/height", 1 << 20), "image", "exceed the limit");
  // ddim_dit-only constraints.
  auto ddim_error = [](const char* key, const json& value) -> std::string {
    json j = json::parse(kValid);
    j["head"]["type"] = "ddim_dit";
    j["head"][key] = value;
    try {
      parse_config(j.dump(), kSrc);
    } catch (const Error& e) {
      return e.what();
    }
    return "";
  };
  check_error(ddim_error("train_timesteps", 3), "head.train_timesteps", "less than head.steps 4");
  check_error(ddim_error("train_timesteps", 1), "head.train_timesteps", "at least 2");
  check_error(ddim_error("beta_start", 0), "head.beta_start", "(0, 1)");
  check_error(ddim_error("beta_end", 1e-5), "head.beta_end", "beta_start");
  CHECK(ddim_error("cfg_scale", 3.0).empty());
}

TEST_CASE("io: load_config reads a file and names it in errors") {
  static std::atomic<int> counter{0};
  const fs::path dir = fs::temp_directory_path() /
                       ("evla_io_cfg_" + std::to_string(::getpid()) + "_" + std::to_string(counter++));
  fs::create_directories(dir);
  const std::string path = (dir / "config.json").string();
  {
    std::ofstream f(path);
    f << kValid;
  }
  CHECK(load_config(path).name == "tiny-gr00t");
  {
    json j = json::parse(kValid);
    j["llm"]["kv_heads"] = 4;
    std::ofstream f(path);
    f << j.dump(2);
  }
  try {
    load_config(path);
    FAIL("expected an error");
  } catch (const Error& e) {
    CHECK(std::string(e.what()) == path + ": llm.heads: 6 is not divisible by kv_heads 4");
  }
  try {
    load_config((dir / "absent.json").string());
    FAIL("expected an error");
  } catch (const Error& e) {
    CHECK(contains(e.what(), "absent.json"));
  }
  std::error_code ec;
  fs::remove_all(dir, ec);
}
