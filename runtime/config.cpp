// config.json parsing and validation. The schema (every key, type, default and constraint) is
// documented in docs/FORMATS.md ("config.json") and docs/MODEL.md ("Config").
#include "runtime/config.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <fstream>
#include <initializer_list>
#include <limits>
#include <nlohmann/json.hpp>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "kernels/kernels.h"
#include "core/checked_input.h"
#include "core/error.h"

namespace evla {

namespace {

using json = nlohmann::json;

constexpr const char* kFormat = "evla-vla-1";
// Upper bound on every integer field and on the derived token count: keeps all derived sizes
// (tokens x width, patches) far from int overflow.
constexpr int64_t kMaxInt = 1 << 24;
constexpr int64_t kMaxTokens = 1 << 20;

class Parser {
 public:
  explicit Parser(const std::string& src) : src_(src) {}

  // Field and message are bounded and made printable: both can carry keys and strings of the file.
  [[noreturn]] void fail(const std::string& field, const std::string& msg) const {
    throw Error(src_ + ": " + excerpt(field, 160) + ": " + excerpt(msg, 600));
  }

  // Checks `v` is an object whose keys are all in `allowed`; names the first unknown key.
  void check_object(const json& v, const std::string& path,
                    std::initializer_list<const char*> allowed) const {
    if (!v.is_object())
      fail(path.empty() ? "(top level)" : path,
           std::string("expected a JSON object, found ") + describe(v));
    for (auto it = v.begin(); it != v.end(); ++it) {
      bool ok = false;
      for (const char* a : allowed) ok = ok || it.key() == a;
      if (!ok) {
        std::string list;
        for (const char* a : allowed) list += (list.empty() ? "" : ", ") + std::string(a);
        fail(join(path, it.key()), "unknown key (allowed here: " + list + ")");
      }
    }
  }

  const json* find(const json& obj, const std::string& path, const char* key, bool required) const {
    auto it = obj.find(key);
    if (it == obj.end()) {
      if (required) fail(join(path, key), "required key is missing");
      return nullptr;
    }
    return &*it;
  }

  int get_int(const json& obj, const std::string& path, const char* key, int def, bool required,
              int64_t min_value) const {
    const json* v = find(obj, path, key, required);
    if (!v) return def;
    const std::string f = join(path, key);
    if (!v->is_number_integer()) fail(f, "expected an integer, found " + describe(*v));
    if (v->is_number_unsigned() && v->get<uint64_t>() > static_cast<uint64_t>(kMaxInt))
      fail(f, json_excerpt(*v) + " is too large (at most " + std::to_string(kMaxInt) + ")");
    const int64_t x = v->get<int64_t>();
    if (x < min_value) fail(f, std::to_string(x) + " must be at least " + std::to_string(min_value));
    if (x > kMaxInt) fail(f, std::to_string(x) + " is too large (at most " + std::to_string(kMaxInt) + ")");
    return static_cast<int>(x);
  }

  float to_float(const json& v, const std::string& f) const {
    if (!v.is_number()) fail(f, "expected a number, found " + describe(v));
    const double d = v.get<double>();
    const float x = static_cast<float>(d);
    if (!std::isfinite(d) || !std::isfinite(x))
      fail(f, json_excerpt(v) + " is not a finite single-precision number");
    return x;
  }

  float get_float(const json& obj, const std::string& path, const char* key, float def,
                  bool required) const {
    const json* v = find(obj, path, key, required);
    if (!v) return def;
    return to_float(*v, join(path, key));
  }

  std::string get_string(const json& obj, const std::string& path, const char* key) const {
    const json* v = find(obj, path, key, true);
    if (!v->is_string()) fail(join(path, key), "expected a string, found " + describe(*v));
    return v->get<std::string>();
  }

  // A vector of `n` finite floats (default `def` each when the key is absent).
  std::vector<float> get_vector(const json* obj, const std::string& path, const char* key, int n,
                                float def, const std::string& size_field) const {
    const json* v = obj ? find(*obj, path, key, false) : nullptr;
    if (!v) return std::vector<float>(static_cast<size_t>(n), def);
    const std::string f = join(path, key);
    if (!v->is_array()) fail(f, "expected an array of numbers, found " + describe(*v));
    if (v->size() != static_cast<size_t>(n))
      fail(f, "length " + std::to_string(v->size()) + " differs from " + size_field + " " +
                  std::to_string(n));
    std::vector<float> r;
    r.reserve(static_cast<size_t>(n));
    for (size_t i = 0; i < v->size(); ++i)
      r.push_back(to_float((*v)[i], f + "[" + std::to_string(i) + "]"));
    return r;
  }

  static std::string join(const std::string& path, const std::string& key) {
    return path.empty() ? key : path + "." + key;
  }

  static std::string describe(const json& v) {
    if (v.is_null()) return "null";
    return std::string(v.type_name()) + " " + json_excerpt(v, 40);
  }

 private:
  const std::string& src_;
};

// Shortest decimal that round-trips the float, as a double, so the JSON reads "1e-06", not
// "9.99999997e-07".
double pretty(float f) {
  char buf[64];
  auto r = std::to_chars(buf, buf + sizeof(buf), f);
  *r.ptr = '\0';
  return std::strtod(buf, nullptr);
}

nlohmann::ordered_json pretty_vec(const std::vector<float>& v) {
  nlohmann::ordered_json a = nlohmann::ordered_json::array();
  for (float x : v) a.push_back(pretty(x));
  return a;
}

}  // namespace

const char* head_pool_name(HeadPool p) { return p == HeadPool::Last ? "last" : "mean"; }

const char* head_type_name(HeadType t) {
  switch (t) {
    case HeadType::FlowDit: return "flow_dit";
    case HeadType::DdimDit: return "ddim_dit";
  }
  return "?";
}

ModelConfig parse_config(const std::string& json_text, const std::string& source) {
  Parser p(source);

  // Nesting is bounded before parsing: later uses of the value (copies, dumps) recurse.
  check_json_depth(json_text, source);
  // Duplicate keys are errors (nlohmann would silently keep the last one). Each open object keeps
  // its keys and the key being parsed; a dotted path is built only for the error.
  struct Frame { std::set<std::string> keys; std::string last_key; };
  std::vector<Frame> frames;
  std::string dup;
  json::parser_callback_t cb = [&](int, json::parse_event_t ev, json& parsed) {
    if (ev == json::parse_event_t::object_start) {
      frames.push_back({});
    } else if (ev == json::parse_event_t::object_end) {
      if (!frames.empty()) frames.pop_back();
    } else if (ev == json::parse_event_t::key && !frames.empty()) {
      Frame& f = frames.back();
      f.last_key = parsed.get<std::string>();
      if (!f.keys.insert(f.last_key).second && dup.empty())
        for (const Frame& g : frames) dup = Parser::join(dup, g.last_key);
    }
    return true;
  };
  json j;
  try {
    j = json::parse(json_text, cb, /*allow_exceptions=*/true, /*ignore_comments=*/false);
  } catch (const json::exception& e) {
    throw Error(source + ": malformed JSON: " + excerpt(e.what(), 300));
  }
  if (!dup.empty()) p.fail(dup, "key appears twice");

  p.check_object(j, "", {"format", "name", "image", "vision", "llm", "head", "normalization"});
  const std::string format = p.get_string(j, "", "format");
  if (format != kFormat)
    p.fail("format", "'" + format + "' is not supported (expected '" + kFormat + "')");

  ModelConfig c;
  c.name = p.get_string(j, "", "name");
  if (c.name.empty()) p.fail("name", "must not be empty");
  for (unsigned char ch : c.name)  // the name is printed and becomes part of a folder name
    if (ch < 0x20 || ch == 0x7f) p.fail("name", "'" + excerpt(c.name) + "' contains a control character");

  // image
  {
    const json& o = *p.find(j, "", "image", true);
    p.check_object(o, "image", {"height", "width", "cameras"});
    c.image.height = p.get_int(o, "image", "height", 0, true, 1);
    c.image.width = p.get_int(o, "image", "width", 0, true, 1);
    c.image.cameras = p.get_int(o, "image", "cameras", 0, true, 1);
  }
  // vision
  {
    const json& o = *p.find(j, "", "vision", true);
    p.check_object(o, "vision", {"patch", "width", "layers", "heads", "mlp", "eps"});
    c.vision.patch = p.get_int(o, "vision", "patch", 0, true, 1);
    c.vision.width = p.get_int(o, "vision", "width", 0, true, 1);
    c.vision.layers = p.get_int(o, "vision", "layers", 0, true, 1);
    c.vision.heads = p.get_int(o, "vision", "heads", 0, true, 1);
    c.vision.mlp = p.get_int(o, "vision", "mlp", 0, true, 1);
    c.vision.eps = p.get_float(o, "vision", "eps", 0, true);
  }
  // llm
  {
    const json& o = *p.find(j, "", "llm", true);
    p.check_object(o, "llm", {"width", "layers", "heads", "kv_heads", "head_dim", "mlp",
                              "rope_theta", "eps", "max_text_tokens"});
    c.llm.width = p.get_int(o, "llm", "width", 0, true, 1);
    c.llm.layers = p.get_int(o, "llm", "layers", 0, true, 1);
    c.llm.heads = p.get_int(o, "llm", "heads", 0, true, 1);
    c.llm.kv_heads = p.get_int(o, "llm", "kv_heads", 0, true, 1);
    c.llm.head_dim = p.get_int(o, "llm", "head_dim", 0, true, 1);
    c.llm.mlp = p.get_int(o, "llm", "mlp", 0, true, 1);
    c.llm.rope_theta = p.get_float(o, "llm", "rope_theta", 0, true);
    c.llm.eps = p.get_float(o, "llm", "eps", 0, true);
    c.llm.max_text_tokens = p.get_int(o, "llm", "max_text_tokens", 0, true, 1);
  }
  // head
  {
    const json& o = *p.find(j, "", "head", true);
    p.check_object(o, "head", {"type", "width", "layers", "heads", "mlp", "eps", "steps", "horizon",
                               "action_dim", "state_dim", "train_timesteps", "beta_start",
                               "beta_end", "cfg_scale", "clip_sample", "noise_scale", "pool",
                               "state_since_vision"});
    const std::string type = p.get_string(o, "head", "type");
    if (type == "flow_dit")
      c.head.type = HeadType::FlowDit;
    else if (type == "ddim_dit")
      c.head.type = HeadType::DdimDit;
    else
      p.fail("head.type", "'" + type + "' is not a head type (expected 'flow_dit' or 'ddim_dit')");
    c.head.width = p.get_int(o, "head", "width", 0, true, 1);
    c.head.layers = p.get_int(o, "head", "layers", 0, true, 1);
    c.head.heads = p.get_int(o, "head", "heads", 0, true, 1);
    c.head.mlp = p.get_int(o, "head", "mlp", 0, true, 1);
    c.head.eps = p.get_float(o, "head", "eps", 0, true);
    c.head.steps = p.get_int(o, "head", "steps", 0, true, 1);
    c.head.horizon = p.get_int(o, "head", "horizon", 0, true, 1);
    c.head.action_dim = p.get_int(o, "head", "action_dim", 0, true, 1);
    c.head.state_dim = p.get_int(o, "head", "state_dim", 0, true, 1);
    const HeadConfig d;  // defaults of the ddim_dit-only keys
    c.head.train_timesteps = p.get_int(o, "head", "train_timesteps", d.train_timesteps, false, 1);
    c.head.beta_start = p.get_float(o, "head", "beta_start", d.beta_start, false);
    c.head.beta_end = p.get_float(o, "head", "beta_end", d.beta_end, false);
    c.head.cfg_scale = p.get_float(o, "head", "cfg_scale", d.cfg_scale, false);
    c.head.clip_sample = p.get_float(o, "head", "clip_sample", d.clip_sample, false);
    c.head.noise_scale = p.get_float(o, "head", "noise_scale", d.noise_scale, false);
    if (o.contains("state_since_vision")) {
      const json& v = o["state_since_vision"];
      if (!v.is_boolean()) p.fail("head.state_since_vision", "must be true or false");
      c.head.state_since_vision = v.get<bool>();
    }
    if (o.contains("pool")) {
      const std::string pool = p.get_string(o, "head", "pool");
      if (pool == "mean")
        c.head.pool = HeadPool::Mean;
      else if (pool == "last")
        c.head.pool = HeadPool::Last;
      else
        p.fail("head.pool", "'" + pool + "' is not a pooling (expected 'mean' or 'last')");
    }
  }
  // normalization (optional, each vector optional)
  {
    const json* o = p.find(j, "", "normalization", false);
    if (o) p.check_object(*o, "normalization", {"state_mean", "state_std", "action_mean", "action_std"});
    const int sd = c.head.state_dim, ad = c.head.action_dim;
    c.norm.state_mean = p.get_vector(o, "normalization", "state_mean", sd, 0.f, "head.state_dim");
    c.norm.state_std = p.get_vector(o, "normalization", "state_std", sd, 1.f, "head.state_dim");
    c.norm.action_mean = p.get_vector(o, "normalization", "action_mean", ad, 0.f, "head.action_dim");
    c.norm.action_std = p.get_vector(o, "normalization", "action_std", ad, 1.f, "head.action_dim");
    for (const auto* v : {&c.norm.state_std, &c.norm.action_std}) {
      const char* key = v == &c.norm.state_std ? "normalization.state_std" : "normalization.action_std";
      for (size_t i = 0; i < v->size(); ++i)
        if (!((*v)[i] > 0.f)) {
          std::ostringstream s;
          s << (*v)[i] << " must be > 0";
          p.fail(std::string(key) + "[" + std::to_string(i) + "]", s.str());
        }
    }
  }

  // Constraints (docs/MODEL.md, "Constraints checked at load", plus the ones documented in
  // docs/FORMATS.md that keep the arithmetic well defined).
  auto divisible = [&](const std::string& field, int value, const std::string& by, int divisor) {
    if (value % divisor != 0)
      p.fail(field, std::to_string(value) + " is not divisible by " + by + " " +
                        std::to_string(divisor));
  };
  divisible("image.height", c.image.height, "vision.patch", c.vision.patch);
  divisible("image.width", c.image.width, "vision.patch", c.vision.patch);
  divisible("vision.width", c.vision.width, "heads", c.vision.heads);
  divisible("llm.heads", c.llm.heads, "kv_heads", c.llm.kv_heads);
  divisible("head.width", c.head.width, "heads", c.head.heads);
  if (c.head.width % 2 != 0)
    p.fail("head.width", std::to_string(c.head.width) +
                             " must be even (the sinusoidal timestep embedding has cos and sin halves)");
  if (c.llm.head_dim % 2 != 0)
    p.fail("llm.head_dim", std::to_string(c.llm.head_dim) + " must be even (RoPE rotates halves)");
  // The attention kernel's limit, checked here rather than at the first step.
  for (const auto& [field, hd] : {std::pair{"llm.head_dim", c.llm.head_dim},
                                  std::pair{"vision.width", c.vision.width / c.vision.heads},
                                  std::pair{"head.width", c.head.width / c.head.heads}})
    if (hd > cpu::kMaxAttentionHeadDim)
      p.fail(field, "gives an attention head_dim of " + std::to_string(hd) + ", more than the kernels' limit " +
                        std::to_string(cpu::kMaxAttentionHeadDim));
  if (c.llm.layers < 2)
    p.fail("llm.layers", std::to_string(c.llm.layers) +
                             " must be at least 2 (layer 0 and the last layer are distinct)");
  if (c.head.steps < 1) p.fail("head.steps", std::to_string(c.head.steps) + " must be at least 1");
  auto positive = [&](const std::string& field, float v) {
    if (!(v > 0.f)) {
      std::ostringstream s;
      s << v << " must be > 0";
      p.fail(field, s.str());
    }
  };
  positive("vision.eps", c.vision.eps);
  positive("llm.eps", c.llm.eps);
  positive("llm.rope_theta", c.llm.rope_theta);
  positive("head.eps", c.head.eps);
  if (c.head.clip_sample < 0.f) {
    std::ostringstream s;
    s << c.head.clip_sample << " must be >= 0 (0 disables clipping)";
    p.fail("head.clip_sample", s.str());
  }
  if (!(c.head.noise_scale >= 0.f && std::isfinite(c.head.noise_scale))) {
    std::ostringstream s;
    s << c.head.noise_scale << " must be finite and >= 0 (1: the trained noise, 0: a deterministic chunk)";
    p.fail("head.noise_scale", s.str());
  }
  if (c.head.type == HeadType::DdimDit) {
    if (c.head.train_timesteps < 2)
      p.fail("head.train_timesteps", std::to_string(c.head.train_timesteps) + " must be at least 2");
    if (c.head.train_timesteps < c.head.steps)
      p.fail("head.train_timesteps", std::to_string(c.head.train_timesteps) +
                                         " is less than head.steps " + std::to_string(c.head.steps));
    if (!(c.head.beta_start > 0.f && c.head.beta_start < 1.f)) {
      std::ostringstream s;
      s << c.head.beta_start << " must be in (0, 1)";
      p.fail("head.beta_start", s.str());
    }
    if (!(c.head.beta_end >= c.head.beta_start && c.head.beta_end < 1.f)) {
      std::ostringstream s;
      s << c.head.beta_end << " must be in [beta_start " << c.head.beta_start << ", 1)";
      p.fail("head.beta_end", s.str());
    }
  }
  // Each factor is at most kMaxInt, so the product is checked (three of them overflow int64).
  int64_t tokens = 0;
  const int64_t rows = c.image.height / c.vision.patch, cols = c.image.width / c.vision.patch;
  if (!checked_mul(c.image.cameras, rows, tokens) || !checked_mul(tokens, cols, tokens) ||
      (tokens += c.llm.max_text_tokens) > kMaxTokens)
    p.fail("image", std::to_string(c.image.cameras) + " camera(s) x " + std::to_string(rows) + " x " +
                        std::to_string(cols) + " patches + " + std::to_string(c.llm.max_text_tokens) +
                        " text tokens exceed the limit of " + std::to_string(kMaxTokens) + " LLM tokens");
  return c;
}

ModelConfig load_config(const std::string& path) {
  return parse_config(read_regular_file(path, "config file", kMaxConfigBytes), path);
}

std::string config_to_json(const ModelConfig& c) {
  nlohmann::ordered_json j;
  j["format"] = kFormat;
  j["name"] = c.name;
  j["image"] = {{"height", c.image.height}, {"width", c.image.width}, {"cameras", c.image.cameras}};
  j["vision"] = {{"patch", c.vision.patch}, {"width", c.vision.width}, {"layers", c.vision.layers},
                 {"heads", c.vision.heads}, {"mlp", c.vision.mlp}, {"eps", pretty(c.vision.eps)}};
  j["llm"] = {{"width", c.llm.width},
              {"layers", c.llm.layers},
              {"heads", c.llm.heads},
              {"kv_heads", c.llm.kv_heads},
              {"head_dim", c.llm.head_dim},
              {"mlp", c.llm.mlp},
              {"rope_theta", pretty(c.llm.rope_theta)},
              {"eps", pretty(c.llm.eps)},
              {"max_text_tokens", c.llm.max_text_tokens}};
  j["head"] = {{"type", head_type_name(c.head.type)},
               {"width", c.head.width},
               {"layers", c.head.layers},
               {"heads", c.head.heads},
               {"mlp", c.head.mlp},
               {"eps", pretty(c.head.eps)},
               {"steps", c.head.steps},
               {"horizon", c.head.horizon},
               {"action_dim", c.head.action_dim},
               {"state_dim", c.head.state_dim},
               {"train_timesteps", c.head.train_timesteps},
               {"beta_start", pretty(c.head.beta_start)},
               {"beta_end", pretty(c.head.beta_end)},
               {"cfg_scale", pretty(c.head.cfg_scale)},
               {"clip_sample", pretty(c.head.clip_sample)},
               {"noise_scale", pretty(c.head.noise_scale)},
               {"pool", head_pool_name(c.head.pool)}};
  if (c.head.state_since_vision) j["head"]["state_since_vision"] = true;
  // All four normalization vectors are always written; an empty one (a config built in code)
  // is written as its default (mean 0, std 1), which is what parsing it would give.
  auto vec = [](const std::vector<float>& v, int n, float def) {
    return pretty_vec(v.empty() ? std::vector<float>(static_cast<size_t>(std::max(n, 0)), def) : v);
  };
  j["normalization"] = {{"state_mean", vec(c.norm.state_mean, c.head.state_dim, 0.f)},
                        {"state_std", vec(c.norm.state_std, c.head.state_dim, 1.f)},
                        {"action_mean", vec(c.norm.action_mean, c.head.action_dim, 0.f)},
                        {"action_std", vec(c.norm.action_std, c.head.action_dim, 1.f)}};
  return j.dump(2) + "\n";
}

}  // namespace evla
