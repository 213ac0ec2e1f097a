#include "serve/openpi_client.h"

#include <chrono>
#include <cstring>

#include "core/error.h"
#include "serve/msgpack_numpy.h"

namespace evla::serve {

namespace {

std::string key_of(const nlohmann::json& m, const char* name, const std::string& url) {
  if (!m.contains(name) || !m[name].is_string())
    throw Error(url + ": the server's metadata has no mapping." + name +
                " (an evla serve older than this client? evla eval --remote needs the same version)");
  return m[name].get<std::string>();
}

}  // namespace

OpenpiClient::OpenpiClient(const std::string& url, const std::string& host, int port, const RemoteOptions& opt)
    : url_(url), ws_(host, port, opt.api_key, opt.timeout_s) {
  if (!ws_.open()) {
    std::string why = ws_.error();
    if (ws_.status() != 0 && ws_.status() != 101)
      why += " (HTTP " + std::to_string(ws_.status()) + ": " + excerpt(ws_.body(), 300) + ")";
    throw Error(url_ + ": " + why);
  }
  const WsFrame& f = ws_.recv();
  if (f.kind != WsFrame::Binary)
    throw Error(url_ + ": expected the server's metadata frame, got " +
                (f.kind == WsFrame::Text ? "a text frame: " + excerpt(f.data, 300) : excerpt(f.data, 300)));
  doc_.parse({reinterpret_cast<const uint8_t*>(f.data.data()), f.data.size()});
  meta_ = msgpack_to_json(doc_, 0);
  if (!meta_.is_object() || !meta_.contains("mapping") || !meta_["mapping"].is_object())
    throw Error(url_ + ": the server's metadata has no mapping (not an evla serve?)");
  const nlohmann::json& m = meta_["mapping"];
  if (!m.contains("cameras") || !m["cameras"].is_array() || !m.contains("state") || !m["state"].is_array())
    throw Error(url_ + ": the server's metadata has no mapping.cameras / mapping.state");
  for (const auto& c : m["cameras"]) keys_.cameras.push_back(c.get<std::string>());
  for (const auto& s : m["state"]) keys_.state.push_back(s.get<std::string>());
  if (keys_.state.size() != 1)
    throw Error(url_ + ": the server's mapping splits the state into " + std::to_string(keys_.state.size()) +
                " keys; this client sends the state as one array");
  keys_.prompt = key_of(m, "prompt", url_);
  keys_.reset = key_of(m, "reset", url_);
  keys_.episode_seed = key_of(m, "episode_seed", url_);
  keys_.episode_steps = key_of(m, "episode_steps", url_);
  keys_.actions = key_of(m, "actions", url_);
}

const RemoteReply& OpenpiClient::step(const RemoteRequest& r) {
  if (r.images.size() != keys_.cameras.size())
    throw Error(url_ + ": " + std::to_string(r.images.size()) + " camera image(s), the server's mapping has " +
                std::to_string(keys_.cameras.size()));
  out_.clear();
  Packer pk(out_);
  const bool ep_seed = r.reset && r.episode.has_seed, ep_steps = r.reset && r.episode.has_steps;
  pk.pack_map(static_cast<uint32_t>(keys_.cameras.size() + 3 + ep_seed + ep_steps));
  for (size_t c = 0; c < keys_.cameras.size(); ++c) {
    pack_str(pk, keys_.cameras[c]);
    const int64_t shape[3] = {r.images[c].height, r.images[c].width, 3};
    pack_ndarray(pk, DType::U8, r.images[c].data, shape);
  }
  pack_str(pk, keys_.state[0]);
  const int64_t sshape[1] = {static_cast<int64_t>(r.state.size())};
  pack_f32_array(pk, r.state.data(), sshape);
  pack_str(pk, keys_.prompt);
  pack_str(pk, r.prompt);
  pack_str(pk, keys_.reset);
  pk.pack(r.reset);
  if (ep_seed) {
    pack_str(pk, keys_.episode_seed);
    pk.pack_uint64(r.episode.seed);
  }
  if (ep_steps) {
    pack_str(pk, keys_.episode_steps);
    pk.pack_uint64(static_cast<uint64_t>(r.episode.steps));
  }

  const auto t0 = std::chrono::steady_clock::now();
  const WsFrame& f = ws_.exchange(out_.data(), out_.size());
  if (f.kind == WsFrame::Text) throw Error(url_ + ": the server refused the observation: " + excerpt(f.data, 2000));
  if (f.kind == WsFrame::Closed)
    throw Error(url_ + ": the server closed the connection (code " + std::to_string(f.close_code) + ")");
  if (f.kind == WsFrame::Failed) throw Error(url_ + ": " + (f.timed_out ? "no answer within the timeout" : f.data));
  doc_.parse({reinterpret_cast<const uint8_t*>(f.data.data()), f.data.size()});
  if (doc_.node(0).type != MsgType::Map) throw Error(url_ + ": the response is not a map");
  const uint32_t a = doc_.find(0, keys_.actions, "response");
  if (a == MsgDocument::kNone) throw Error(url_ + ": the response has no '" + keys_.actions + "'");
  const NdArray arr = decode_ndarray(doc_, a, keys_.actions);
  if (arr.dtype != DType::F32 || arr.rank != 2)
    throw Error(url_ + ": '" + keys_.actions + "' is " + dtype_name(arr.dtype) + " " + arr.shape_text() +
                ", expected float32 [horizon, action_dim]");
  reply_.horizon = static_cast<int>(arr.shape[0]);
  reply_.action_dim = static_cast<int>(arr.shape[1]);
  reply_.actions.resize(static_cast<size_t>(arr.count()));
  std::memcpy(reply_.actions.data(), arr.data.data(), arr.data.size());
  reply_.round_trip_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  reply_.server_ms = reply_number(doc_, doc_.find(0, "server_timing", "response"), "infer_ms");
  reply_.policy_ms = reply_number(doc_, doc_.find(0, "policy_timing", "response"), "infer_ms");
  const uint32_t e = doc_.find(0, "evla", "response");
  reply_.flops = reply_number(doc_, e, "flops");
  reply_.full_flops = reply_number(doc_, e, "full_flops");
  reply_.backbone_level = static_cast<int>(reply_number(doc_, e, "backbone_level"));
  reply_.head_level = static_cast<int>(reply_number(doc_, e, "head_level"));
  reply_.episode_step = static_cast<int>(reply_number(doc_, e, "episode_step"));
  const uint32_t rs = e == MsgDocument::kNone ? MsgDocument::kNone : doc_.find(e, "reset", "evla");
  reply_.reset = rs != MsgDocument::kNone && doc_.node(rs).type == MsgType::Str ? std::string(doc_.bytes(rs)) : "";
  return reply_;
}

}  // namespace evla::serve
