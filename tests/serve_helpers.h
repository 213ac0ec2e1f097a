// Test helpers for serve/: msgpack observations written the way openpi's Python client writes
// them (str keys at the top, bin keys inside msgpack-numpy arrays), and the golden observation.
#pragma once
#include <cstdint>
#include <cstring>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include <msgpack.hpp>

#include "serve/msgpack_doc.h"
#include "serve/session_pool.h"
#include "tests/test_helpers.h"
#include "eval/model_source.h"

namespace evla::test {

// A msgpack map built entry by entry: add(...) appends one key and its value.
class MsgMap {
 public:
  MsgMap& array(const std::string& key, const std::string& dtype, std::vector<int64_t> shape, const void* data, size_t bytes) {
    entries_.push_back({key, pack_array(dtype, shape, data, bytes)});
    return *this;
  }
  MsgMap& u8_image(const std::string& key, int h, int w, const uint8_t* px, int channels = 3) {
    return array(key, "|u1", {h, w, channels}, px, size_t(h) * w * channels);
  }
  MsgMap& f32(const std::string& key, const std::vector<float>& v) {
    return array(key, "<f4", {int64_t(v.size())}, v.data(), v.size() * 4);
  }
  MsgMap& f64(const std::string& key, const std::vector<double>& v) {
    return array(key, "<f8", {int64_t(v.size())}, v.data(), v.size() * 8);
  }
  MsgMap& str(const std::string& key, const std::string& s) {
    msgpack::sbuffer b;
    msgpack::packer<msgpack::sbuffer>(b).pack(s);
    return raw(key, std::string(b.data(), b.size()));
  }
  MsgMap& boolean(const std::string& key, bool v) {
    msgpack::sbuffer b;
    msgpack::packer<msgpack::sbuffer>(b).pack(v);
    return raw(key, std::string(b.data(), b.size()));
  }
  // Any value, already packed.
  MsgMap& raw(const std::string& key, const std::string& packed) {
    entries_.push_back({key, packed});
    return *this;
  }
  MsgMap& remove(const std::string& key) {
    for (size_t i = 0; i < entries_.size(); ++i)
      if (entries_[i].first == key) entries_.erase(entries_.begin() + long(i--));
    return *this;
  }
  std::string bytes() const {
    msgpack::sbuffer b;
    msgpack::packer<msgpack::sbuffer> pk(b);
    pk.pack_map(uint32_t(entries_.size()));
    std::string out(b.data(), b.size());
    for (const auto& [k, v] : entries_) {
      msgpack::sbuffer kb;
      msgpack::packer<msgpack::sbuffer>(kb).pack(k);
      out += std::string(kb.data(), kb.size()) + v;
    }
    return out;
  }

  static std::string pack_array(const std::string& dtype, const std::vector<int64_t>& shape, const void* data, size_t bytes) {
    msgpack::sbuffer b;
    msgpack::packer<msgpack::sbuffer> pk(b);
    auto bin_key = [&](const char* s) {
      pk.pack_bin(uint32_t(std::strlen(s)));
      pk.pack_bin_body(s, uint32_t(std::strlen(s)));
    };
    pk.pack_map(4);
    bin_key("__ndarray__");
    pk.pack_true();
    bin_key("data");
    pk.pack_bin(uint32_t(bytes));
    pk.pack_bin_body(static_cast<const char*>(data), uint32_t(bytes));
    bin_key("dtype");
    pk.pack(dtype);
    bin_key("shape");
    pk.pack_array(uint32_t(shape.size()));
    for (int64_t d : shape) pk.pack_int64(d);
    return std::string(b.data(), b.size());
  }

 private:
  std::vector<std::pair<std::string, std::string>> entries_;
};

// tests/data/golden_flow's recorded observation (two cameras 16x24, state 8).
inline eval::OwnedObservation golden_observation() {
  return eval::load_observation(data_path("golden_flow") + "/io.safetensors");
}

// The observation as an openpi client sends it under the default mapping.
inline MsgMap openpi_observation(const eval::OwnedObservation& o) {
  MsgMap m;
  m.u8_image("observation/image", o.views[0].height, o.views[0].width, o.pixels[0].data());
  if (o.views.size() > 1) m.u8_image("observation/wrist_image", o.views[1].height, o.views[1].width, o.pixels[1].data());
  m.f32("observation/state", o.state);
  m.str("prompt", o.instruction);
  return m;
}

inline std::span<const uint8_t> as_bytes(const std::string& s) {
  return {reinterpret_cast<const uint8_t*>(s.data()), s.size()};
}
// A document points into its message: never parse a temporary.
std::span<const uint8_t> as_bytes(std::string&&) = delete;

// A parsed message that keeps its bytes.
struct OwnedDoc {
  std::string bytes;
  serve::MsgDocument doc;
  const serve::MsgDocument& parse(std::string b, const serve::MsgLimits& lim = {}) {
    bytes = std::move(b);
    doc.parse(as_bytes(bytes), lim);
    return doc;
  }
};

// The test servers' common part: the session pool on the golden flow model (one thread, 24-call
// episodes) and the server's log lines. Declared before the server in a test struct, so the log
// outlives the server's threads, which write to it until it stops.
struct GoldenPoolAndLog {
  std::mutex log_mutex;
  std::vector<std::string> log;
  std::unique_ptr<serve::SessionPool> pool;

  GoldenPoolAndLog(int sessions, const std::string& scheduler, uint64_t seed) {
    serve::PoolOptions po;
    po.model_dir = data_path("golden_flow");
    po.policy.threads = 1;
    po.sessions = sessions;
    po.session.scheduler = scheduler;
    po.session.seed = seed;
    po.session.episode_steps = 24;
    pool = std::make_unique<serve::SessionPool>(po);
  }
  std::function<void(const std::string&)> log_sink() {
    return [this](const std::string& line) {
      std::lock_guard<std::mutex> lock(log_mutex);
      log.push_back(line);
    };
  }
  std::string log_text() {
    std::lock_guard<std::mutex> lock(log_mutex);
    std::string s;
    for (const auto& l : log) s += l + "\n";
    return s;
  }
};

}  // namespace evla::test
