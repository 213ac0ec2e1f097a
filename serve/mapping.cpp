#include "serve/mapping.h"

#include <cmath>
#include <set>

#include <nlohmann/json.hpp>

#include "core/checked_input.h"
#include "core/error.h"
#include "runtime/policy.h"
#include "serve/msgpack_numpy.h"

namespace evla::serve {

namespace {

using json = nlohmann::json;

constexpr size_t kMaxMappingBytes = size_t{1} << 20;
constexpr size_t kMaxKeyBytes = 256;

[[noreturn]] void fail(const std::string& source, const std::string& field, const std::string& msg) {
  throw Error(source + ": " + excerpt(field, 160) + ": " + excerpt(msg, 600));
}

std::string json_type(const json& v) { return std::string(v.type_name()) + " " + json_excerpt(v, 40); }

std::string get_key(const json& v, const std::string& source, const std::string& field) {
  if (!v.is_string()) fail(source, field, "expected a string (an observation key), found " + json_type(v));
  const std::string s = v.get<std::string>();
  if (s.empty()) fail(source, field, "an empty key");
  if (s.size() > kMaxKeyBytes) fail(source, field, "a key of more than " + std::to_string(kMaxKeyBytes) + " bytes");
  return s;
}

std::vector<std::string> get_key_list(const json& v, const std::string& source, const std::string& field,
                                      bool allow_single) {
  std::vector<std::string> out;
  if (allow_single && v.is_string()) {
    out.push_back(get_key(v, source, field));
    return out;
  }
  if (!v.is_array())
    fail(source, field, std::string("expected a list of keys") + (allow_single ? " or one key" : "") + ", found " + json_type(v));
  for (size_t i = 0; i < v.size(); ++i) out.push_back(get_key(v[i], source, field + "[" + std::to_string(i) + "]"));
  return out;
}

std::vector<std::string> get_string_list(const json& v, const std::string& source, const std::string& field, size_t n) {
  if (!v.is_array()) fail(source, field, "expected a list of strings, found " + json_type(v));
  if (!v.empty() && v.size() != n)
    fail(source, field, std::to_string(v.size()) + " entries, the model's action_dim is " + std::to_string(n));
  std::vector<std::string> out;
  for (size_t i = 0; i < v.size(); ++i) {
    if (!v[i].is_string()) fail(source, field + "[" + std::to_string(i) + "]", "expected a string, found " + json_type(v[i]));
    out.push_back(v[i].get<std::string>());
  }
  return out;
}

std::vector<KeyDim> get_key_dims(const json& v, const std::string& source, const std::string& field, int total,
                                 const char* what) {
  if (!v.is_array() || v.empty())
    fail(source, field, "expected a non-empty list of {\"key\": ..., \"dim\": n}, found " + json_type(v));
  std::vector<KeyDim> out;
  int sum = 0;
  for (size_t i = 0; i < v.size(); ++i) {
    const std::string f = field + "[" + std::to_string(i) + "]";
    const json& e = v[i];
    if (!e.is_object() || e.size() != 2 || !e.contains("key") || !e.contains("dim"))
      fail(source, f, "expected {\"key\": ..., \"dim\": n}, found " + json_type(e));
    KeyDim kd;
    kd.key = get_key(e["key"], source, f + ".key");
    const json& d = e["dim"];
    if (!d.is_number_integer() || d.get<int64_t>() < 1 || d.get<int64_t>() > total)
      fail(source, f + ".dim", "expected an integer in [1, " + std::to_string(total) + "], found " + json_type(d));
    kd.dim = d.get<int>();
    for (const KeyDim& o : out)
      if (o.key == kd.key) fail(source, f + ".key", "key '" + kd.key + "' is used twice");
    sum += kd.dim;
    out.push_back(kd);
  }
  if (sum != total)
    fail(source, field, "the dims add up to " + std::to_string(sum) + ", the model's " + what + " is " + std::to_string(total));
  return out;
}

void parse_gr00t(const json& g, const std::string& source, const ModelConfig& c, Gr00tKeys& k) {
  if (!g.is_object()) fail(source, "gr00t", "expected an object, found " + json_type(g));
  for (auto it = g.begin(); it != g.end(); ++it)
    if (it.key() != "video" && it.key() != "state" && it.key() != "language" && it.key() != "action")
      fail(source, "gr00t." + it.key(), "unknown key (allowed: video, state, language, action)");
  if (g.contains("video")) {
    k.video = get_key_list(g["video"], source, "gr00t.video", false);
    if (static_cast<int>(k.video.size()) != c.image.cameras)
      fail(source, "gr00t.video", std::to_string(k.video.size()) + " key(s), the model has " +
                                      std::to_string(c.image.cameras) + " camera(s) (image.cameras)");
    for (size_t i = 0; i < k.video.size(); ++i)
      for (size_t j = 0; j < i; ++j)
        if (k.video[i] == k.video[j]) fail(source, "gr00t.video[" + std::to_string(i) + "]", "key '" + k.video[i] + "' is used twice");
  }
  if (g.contains("state")) k.state = get_key_dims(g["state"], source, "gr00t.state", c.head.state_dim, "head.state_dim");
  if (g.contains("action")) k.action = get_key_dims(g["action"], source, "gr00t.action", c.head.action_dim, "head.action_dim");
  if (g.contains("language")) k.language = get_key(g["language"], source, "gr00t.language");
}

[[noreturn]] void fail_obs(std::string_view key, const std::string& msg) { throw Error(excerpt(key, 160) + ": " + msg); }

}  // namespace

size_t max_prompt_bytes() { return Policy::kInstructionReserve; }

Mapping default_mapping(const ModelConfig& c) {
  Mapping m;
  for (int i = 0; i < c.image.cameras; ++i)
    m.cameras.push_back(i == 0 ? "observation/image" : i == 1 ? "observation/wrist_image" : "observation/image_" + std::to_string(i));
  m.state = {"observation/state"};
  for (int i = 0; i < c.image.cameras; ++i)
    m.gr00t.video.push_back(i == 0 ? "front" : i == 1 ? "wrist" : "camera_" + std::to_string(i));
  m.gr00t.state = {{"state", c.head.state_dim}};
  m.gr00t.action = {{"action", c.head.action_dim}};
  // The simulator's robot (docs/SIM.md): state [0..2] is the TCP position in metres, which
  // moves at most 0.05 m per 100 ms control tick; 0.5 m between two calls is a new episode.
  if (c.head.state_dim == 8 && c.head.action_dim == 7) {
    m.state_jump.indices = {0, 1, 2};
    m.state_jump.max = 0.5;
    m.gr00t.state = {{"eef", 6}, {"gripper", 2}};    // TCP position + orientation; opening, command
    m.gr00t.action = {{"eef", 6}, {"gripper", 1}};   // TCP delta (position, rotation vector); gripper
    m.action_names = {"dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"};
    m.action_units = {"m per tick, base frame", "m per tick, base frame", "m per tick, base frame",
                      "rad per tick, rotation vector, base frame", "rad per tick, rotation vector, base frame",
                      "rad per tick, rotation vector, base frame", "target opening: 0 closed .. 1 open"};
  }
  return m;
}

Mapping parse_mapping(std::string_view text, const std::string& source, const ModelConfig& c) {
  check_json_depth(text, source);
  // Duplicate keys are errors (nlohmann keeps the last one silently).
  std::vector<std::set<std::string>> open;
  std::string dup;
  json::parser_callback_t cb = [&](int, json::parse_event_t ev, json& parsed) {
    if (ev == json::parse_event_t::object_start) open.emplace_back();
    else if (ev == json::parse_event_t::object_end && !open.empty()) open.pop_back();
    else if (ev == json::parse_event_t::key && !open.empty() && !open.back().insert(parsed.get<std::string>()).second &&
             dup.empty())
      dup = parsed.get<std::string>();
    return true;
  };
  json j;
  try {
    j = json::parse(text, cb, true, false);
  } catch (const json::exception& e) {
    throw Error(source + ": malformed JSON: " + excerpt(e.what(), 300));
  }
  if (!dup.empty()) fail(source, dup, "key appears twice");
  if (!j.is_object()) fail(source, "(top level)", "expected a JSON object, found " + json_type(j));

  Mapping m = default_mapping(c);
  static const char* const kAllowed[] = {"cameras", "state", "prompt", "default_prompt", "reset", "episode_seed",
                                         "episode_steps", "actions", "state_jump", "control_hz", "action_names", "action_units", "gr00t"};
  for (auto it = j.begin(); it != j.end(); ++it) {
    bool ok = false;
    for (const char* a : kAllowed) ok = ok || it.key() == a;
    if (!ok) {
      std::string list;
      for (const char* a : kAllowed) list += (list.empty() ? "" : ", ") + std::string(a);
      fail(source, it.key(), "unknown key (allowed: " + list + ")");
    }
  }
  if (j.contains("cameras")) {
    m.cameras = get_key_list(j["cameras"], source, "cameras", false);
    if (static_cast<int>(m.cameras.size()) != c.image.cameras)
      fail(source, "cameras", std::to_string(m.cameras.size()) + " key(s), the model has " +
                                  std::to_string(c.image.cameras) + " camera(s) (image.cameras)");
  }
  if (j.contains("state")) {
    m.state = get_key_list(j["state"], source, "state", true);
    if (m.state.empty()) fail(source, "state", "no key");
  }
  if (j.contains("prompt")) m.prompt = get_key(j["prompt"], source, "prompt");
  if (j.contains("reset")) m.reset = get_key(j["reset"], source, "reset");
  if (j.contains("episode_seed")) m.episode_seed = get_key(j["episode_seed"], source, "episode_seed");
  if (j.contains("episode_steps")) m.episode_steps = get_key(j["episode_steps"], source, "episode_steps");
  if (j.contains("actions")) {
    m.actions = get_key(j["actions"], source, "actions");
    for (const char* r : {"server_timing", "policy_timing", "evla"})
      if (m.actions == r) fail(source, "actions", std::string("'") + r + "' is a key of the response already");
  }
  if (j.contains("default_prompt")) {
    const json& v = j["default_prompt"];
    if (!v.is_string()) fail(source, "default_prompt", "expected a string, found " + json_type(v));
    m.default_prompt = v.get<std::string>();
    if (m.default_prompt.size() > max_prompt_bytes())
      fail(source, "default_prompt", "more than " + std::to_string(max_prompt_bytes()) + " bytes");
  }
  if (j.contains("state_jump")) {
    const json& v = j["state_jump"];
    m.state_jump = {};
    if (!v.is_null()) {
      if (!v.is_object() || !v.contains("indices") || !v.contains("max") || v.size() != 2)
        fail(source, "state_jump", "expected null or {\"indices\": [...], \"max\": number}, found " + json_type(v));
      const json& idx = v["indices"];
      if (!idx.is_array() || idx.empty()) fail(source, "state_jump.indices", "expected a non-empty list of state indices");
      for (size_t i = 0; i < idx.size(); ++i) {
        if (!idx[i].is_number_integer() || idx[i].get<int64_t>() < 0 || idx[i].get<int64_t>() >= c.head.state_dim)
          fail(source, "state_jump.indices[" + std::to_string(i) + "]",
               json_excerpt(idx[i]) + " is not a state index in [0, " + std::to_string(c.head.state_dim) + ")");
        m.state_jump.indices.push_back(idx[i].get<int>());
      }
      const json& mx = v["max"];
      if (!mx.is_number() || !std::isfinite(mx.get<double>()) || mx.get<double>() <= 0)
        fail(source, "state_jump.max", "expected a positive number, found " + json_type(mx));
      m.state_jump.max = mx.get<double>();
    }
  }
  if (j.contains("control_hz")) {
    const json& v = j["control_hz"];
    if (!v.is_number() || !std::isfinite(v.get<double>()) || v.get<double>() <= 0)
      fail(source, "control_hz", "expected a positive number, found " + json_type(v));
    m.control_hz = v.get<double>();
  }
  if (j.contains("gr00t")) parse_gr00t(j["gr00t"], source, c, m.gr00t);
  const size_t A = static_cast<size_t>(c.head.action_dim);
  if (j.contains("action_names")) m.action_names = get_string_list(j["action_names"], source, "action_names", A);
  if (j.contains("action_units")) m.action_units = get_string_list(j["action_units"], source, "action_units", A);

  // One observation key feeds one input.
  std::set<std::string> seen;
  auto unique = [&](const std::string& k, const std::string& field) {
    if (!seen.insert(k).second) fail(source, field, "key '" + k + "' is used twice in the mapping");
  };
  for (size_t i = 0; i < m.cameras.size(); ++i) unique(m.cameras[i], "cameras[" + std::to_string(i) + "]");
  for (size_t i = 0; i < m.state.size(); ++i) unique(m.state[i], "state[" + std::to_string(i) + "]");
  unique(m.prompt, "prompt");
  unique(m.reset, "reset");
  unique(m.episode_seed, "episode_seed");
  unique(m.episode_steps, "episode_steps");
  return m;
}

Mapping load_mapping(const std::string& path, const ModelConfig& c) {
  return parse_mapping(read_regular_file(path, "mapping file", kMaxMappingBytes), path, c);
}

nlohmann::json mapping_to_json(const Mapping& m) {
  json j = {{"cameras", m.cameras}, {"state", m.state}, {"prompt", m.prompt}, {"default_prompt", m.default_prompt},
            {"reset", m.reset},     {"episode_seed", m.episode_seed}, {"episode_steps", m.episode_steps},
            {"actions", m.actions}, {"control_hz", m.control_hz},
            {"action_names", m.action_names}, {"action_units", m.action_units}};
  auto key_dims = [](const std::vector<KeyDim>& v) {
    json a = json::array();
    for (const KeyDim& k : v) a.push_back({{"key", k.key}, {"dim", k.dim}});
    return a;
  };
  j["gr00t"] = {{"video", m.gr00t.video}, {"state", key_dims(m.gr00t.state)}, {"language", m.gr00t.language},
                {"action", key_dims(m.gr00t.action)}};
  j["state_jump"] = m.state_jump.enabled() ? json{{"indices", m.state_jump.indices}, {"max", m.state_jump.max}} : json(nullptr);
  return j;
}

ObservationMapper::ObservationMapper(Mapping m, const ModelConfig& c)
    : m_(std::move(m)), height_(c.image.height), width_(c.image.width), state_dim_(c.head.state_dim) {
  if (static_cast<int>(m_.cameras.size()) != c.image.cameras)
    throw Error("mapping: " + std::to_string(m_.cameras.size()) + " camera key(s), the model has " +
                std::to_string(c.image.cameras) + " camera(s) (image.cameras)");
  images_.resize(m_.cameras.size());
  state_.resize(static_cast<size_t>(state_dim_));
}

void ObservationMapper::map(const MsgDocument& doc) {
  if (doc.size() == 0 || doc.node(0).type != MsgType::Map)
    fail_obs("observation", "expected a msgpack map (a dict of keys to values), got " +
                                (doc.size() ? describe(doc, 0) : std::string("nothing")));
  const uint32_t root = 0;
  auto find = [&](const std::string& key) { return doc.find(root, key, "observation"); };

  for (size_t c = 0; c < m_.cameras.size(); ++c) {
    const std::string& key = m_.cameras[c];
    const uint32_t n = find(key);
    if (n == MsgDocument::kNone)
      fail_obs(key, "missing key (camera " + std::to_string(c) + " of " + std::to_string(m_.cameras.size()) +
                        ", mapping 'cameras')");
    const NdArray a = decode_ndarray(doc, n, key);
    if (a.dtype != DType::U8)
      fail_obs(key, std::string("dtype ") + dtype_name(a.dtype) + ", images must be |u1 (uint8 RGB)");
    if (a.rank != 3 || a.shape[2] != 3)
      fail_obs(key, "shape " + a.shape_text() + ", expected [height, width, 3] = [" + std::to_string(height_) + ", " +
                        std::to_string(width_) + ", 3] (uint8 RGB, channels last)");
    if (a.shape[0] != height_ || a.shape[1] != width_)
      fail_obs(key, std::to_string(a.shape[0]) + "x" + std::to_string(a.shape[1]) + " pixels, the model expects " +
                        std::to_string(height_) + "x" + std::to_string(width_) +
                        " (height x width; resize on the client)");
    images_[c] = ImageView{a.data.data(), height_, width_};
  }

  int64_t filled = 0;
  for (const std::string& key : m_.state) {
    const uint32_t n = find(key);
    if (n == MsgDocument::kNone) fail_obs(key, "missing key (mapping 'state')");
    const NdArray a = decode_ndarray(doc, n, key);
    if (a.dtype != DType::F32 && a.dtype != DType::F64)
      fail_obs(key, std::string("dtype ") + dtype_name(a.dtype) + ", the state must be <f4 or <f8 (float32 or float64)");
    if (a.rank != 1) fail_obs(key, "shape " + a.shape_text() + ", the state must be a vector (rank 1)");
    const int64_t len = a.count();
    if (filled + len > state_dim_) {
      if (m_.state.size() == 1)
        fail_obs(key, std::to_string(len) + " values, the model expects " + std::to_string(state_dim_) + " (head.state_dim)");
      fail_obs(key, "the state keys hold more than the model's " + std::to_string(state_dim_) + " values (head.state_dim)");
    }
    for (int64_t i = 0; i < len; ++i) {
      const double x = a.value(i);
      if (!std::isfinite(x))
        fail_obs(key, "[" + std::to_string(i) + "] is " + (std::isnan(x) ? "NaN" : "infinite") +
                          ": the state must be finite");
      const float f = static_cast<float>(x);
      if (!std::isfinite(f))
        fail_obs(key, "[" + std::to_string(i) + "] = " + format_number(x) + " is outside the float32 range");
      state_[static_cast<size_t>(filled + i)] = f;
    }
    filled += len;
  }
  if (filled != state_dim_) {
    std::string keys;
    for (const std::string& k : m_.state) keys += (keys.empty() ? "" : " + ") + excerpt(k, 80);
    throw Error(keys + ": " + std::to_string(filled) + " values, the model expects " + std::to_string(state_dim_) +
                " (head.state_dim)");
  }

  const uint32_t p = find(m_.prompt);
  if (p == MsgDocument::kNone) {
    if (m_.default_prompt.empty()) fail_obs(m_.prompt, "missing key (the instruction; mapping 'prompt')");
    prompt_ = m_.default_prompt;
  } else {
    const uint32_t s = unwrap_scalar(doc, p);
    if (doc.node(s).type != MsgType::Str) fail_obs(m_.prompt, "expected a string (the instruction), got " + describe(doc, s));
    prompt_ = doc.bytes(s);
    if (prompt_.empty()) fail_obs(m_.prompt, "empty instruction");
    if (prompt_.size() > max_prompt_bytes())
      fail_obs(m_.prompt, std::to_string(prompt_.size()) + " bytes, more than the limit of " +
                              std::to_string(max_prompt_bytes()));
  }

  reset_ = false;
  const uint32_t r = find(m_.reset);
  if (r != MsgDocument::kNone) {
    const uint32_t s = unwrap_scalar(doc, r);
    if (doc.node(s).type != MsgType::Bool)
      fail_obs(m_.reset, "expected true or false (starts a new episode), got " + describe(doc, s));
    reset_ = doc.node(s).v.b;
  }
  episode_ = {};
  for (const std::string* key : {&m_.episode_seed, &m_.episode_steps}) {
    const uint32_t n = find(*key);
    if (n == MsgDocument::kNone) continue;
    if (!reset_) fail_obs(*key, "given without " + excerpt(m_.reset, 80) + " true (it sets a new episode's parameter)");
    if (key == &m_.episode_seed) read_episode_seed(doc, n, *key, episode_);
    else read_episode_steps(doc, n, *key, episode_);
  }
}

namespace {
uint64_t read_episode_integer(const MsgDocument& doc, uint32_t i, std::string_view field, const char* what) {
  const uint32_t s = unwrap_scalar(doc, i);
  if (doc.node(s).type != MsgType::UInt)
    fail_obs(field, std::string("expected a non-negative integer (") + what + "), got " + describe(doc, s));
  return doc.node(s).v.u;
}
}  // namespace

void read_episode_seed(const MsgDocument& doc, uint32_t i, std::string_view field, EpisodeStart& e) {
  e.seed = read_episode_integer(doc, i, field, "the episode's noise seed");
  e.has_seed = true;
}

void read_episode_steps(const MsgDocument& doc, uint32_t i, std::string_view field, EpisodeStart& e) {
  const uint64_t v = read_episode_integer(doc, i, field, "the calls the episode is expected to take");
  if (v < 1 || v > uint64_t(kMaxEpisodeSteps))
    fail_obs(field, std::to_string(v) + " is outside 1.." + std::to_string(kMaxEpisodeSteps));
  e.steps = static_cast<int>(v);
  e.has_steps = true;
}

}  // namespace evla::serve
