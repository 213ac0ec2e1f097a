#include "serve/gr00t_client.h"

#include <chrono>
#include <cstring>

#include <zmq.hpp>

#include "core/error.h"
#include "serve/gr00t_msgpack.h"
#include "serve/msgpack_numpy.h"

namespace evla::serve {

struct Gr00tClient::Socket {
  zmq::context_t ctx{1};
  zmq::socket_t sock{ctx, zmq::socket_type::req};
};

namespace {

std::vector<KeyDim> key_dims(const nlohmann::json& evla, const char* name, const std::string& url) {
  std::vector<KeyDim> out;
  if (!evla.contains(name) || !evla[name].is_array())
    throw Error(url + ": the modality config's evla entry has no '" + name + "' keys");
  for (const auto& k : evla[name]) out.push_back({k.at("key").get<std::string>(), k.at("dim").get<int>()});
  return out;
}

}  // namespace

Gr00tClient::Gr00tClient(const std::string& url, const RemoteOptions& opt)
    : url_(url), opt_(opt), sock_(std::make_unique<Socket>()) {
  const int ms = static_cast<int>(opt.timeout_s * 1000);
  try {
    sock_->sock.set(zmq::sockopt::linger, 0);
    sock_->sock.set(zmq::sockopt::rcvtimeo, ms);
    sock_->sock.set(zmq::sockopt::sndtimeo, ms);
    sock_->sock.connect(url);
  } catch (const zmq::error_t& e) {
    throw Error(url_ + ": " + e.what());
  }
  begin("get_modality_config");
  Packer(out_).pack_nil();
  call("get_modality_config");
  const nlohmann::json cfg = msgpack_to_json(doc_, 0);
  if (!cfg.is_object() || !cfg.contains("evla") || !cfg["evla"].is_object())
    throw Error(url_ + ": the modality config has no evla entry (not an evla serve?)");
  meta_ = cfg["evla"];
  try {
    for (const auto& v : meta_.at("video")) keys_.video.push_back(v.get<std::string>());
    keys_.state = key_dims(meta_, "state", url_);
    keys_.action = key_dims(meta_, "action", url_);
    keys_.language = meta_.at("language").get<std::string>();
  } catch (const nlohmann::json::exception& e) {
    throw Error(url_ + ": the modality config's evla entry: " + excerpt(e.what(), 300));
  }
}

Gr00tClient::~Gr00tClient() = default;

void Gr00tClient::begin(const char* endpoint) {
  out_.clear();
  Packer pk(out_);
  pk.pack_map(opt_.api_key.empty() ? 2 : 3);
  pack_str(pk, "endpoint");
  pack_str(pk, endpoint);
  if (!opt_.api_key.empty()) {
    pack_str(pk, "api_token");
    pack_str(pk, opt_.api_key);
  }
  pack_str(pk, "data");
}

void Gr00tClient::call(const char* endpoint) {
  zmq::message_t msg;
  try {
    if (!sock_->sock.send(zmq::const_buffer(out_.data(), out_.size()), zmq::send_flags::none))
      throw Error(url_ + ": " + endpoint + ": the request could not be sent within the timeout");
    if (!sock_->sock.recv(msg, zmq::recv_flags::none))
      throw Error(url_ + ": " + endpoint + ": no answer within " + format_number(opt_.timeout_s) + " s");
  } catch (const zmq::error_t& e) {
    throw Error(url_ + ": " + endpoint + ": " + e.what());
  }
  in_.assign(static_cast<const uint8_t*>(msg.data()), static_cast<const uint8_t*>(msg.data()) + msg.size());
  doc_.parse(in_);
  if (doc_.node(0).type == MsgType::Map) {
    const uint32_t e = doc_.find(0, "error", "reply");
    if (e != MsgDocument::kNone && doc_.node(e).type == MsgType::Str)
      throw Error(url_ + ": " + endpoint + ": the server answered: " + excerpt(doc_.bytes(e), 2000));
  }
}

const RemoteReply& Gr00tClient::step(const RemoteRequest& r) {
  if (r.images.size() != keys_.video.size())
    throw Error(url_ + ": " + std::to_string(r.images.size()) + " camera image(s), the server has " +
                std::to_string(keys_.video.size()) + " video key(s)");
  int state_dim = 0;
  for (const KeyDim& k : keys_.state) state_dim += k.dim;
  if (state_dim != static_cast<int>(r.state.size()))
    throw Error(url_ + ": a state of " + std::to_string(r.state.size()) + " values, the server's state keys hold " +
                std::to_string(state_dim));
  const auto t0 = std::chrono::steady_clock::now();
  if (r.reset) {
    begin("reset");
    Packer pk(out_);
    pk.pack_map(1);
    pack_str(pk, "options");
    pk.pack_map(static_cast<uint32_t>(r.episode.has_seed + r.episode.has_steps));
    if (r.episode.has_seed) {
      pack_str(pk, "seed");
      pk.pack_uint64(r.episode.seed);
    }
    if (r.episode.has_steps) {
      pack_str(pk, "episode_steps");
      pk.pack_uint64(static_cast<uint64_t>(r.episode.steps));
    }
    call("reset");
  }
  begin("get_action");
  Packer pk(out_);
  pk.pack_map(2);
  pack_str(pk, "observation");
  pk.pack_map(3);
  pack_str(pk, "video");
  pk.pack_map(static_cast<uint32_t>(keys_.video.size()));
  for (size_t c = 0; c < keys_.video.size(); ++c) {
    pack_str(pk, keys_.video[c]);
    const int64_t shape[5] = {1, 1, r.images[c].height, r.images[c].width, 3};
    pack_gr00t_array(pk, DType::U8, r.images[c].data, shape);
  }
  pack_str(pk, "state");
  pk.pack_map(static_cast<uint32_t>(keys_.state.size()));
  int col = 0;
  for (const KeyDim& k : keys_.state) {
    pack_str(pk, k.key);
    const int64_t shape[3] = {1, 1, k.dim};
    pack_gr00t_f32(pk, r.state.data() + col, shape);
    col += k.dim;
  }
  pack_str(pk, "language");
  pk.pack_map(1);
  pack_str(pk, keys_.language);
  pk.pack_array(1);
  pk.pack_array(1);
  pack_str(pk, r.prompt);
  pack_str(pk, "options");
  pk.pack_nil();
  call("get_action");

  if (doc_.node(0).type != MsgType::Array || doc_.node(0).count != 2 ||
      doc_.node(doc_.first_child(0)).type != MsgType::Map)
    throw Error(url_ + ": get_action: expected the reply [action, info]");
  const uint32_t actions = doc_.first_child(0), info = doc_.next(actions);
  int dim = 0;
  for (const KeyDim& k : keys_.action) dim += k.dim;
  reply_.action_dim = dim;
  col = 0;
  for (const KeyDim& k : keys_.action) {
    const uint32_t n = doc_.find(actions, k.key, "action");
    if (n == MsgDocument::kNone) throw Error(url_ + ": get_action: the reply has no action key '" + k.key + "'");
    const NdArray a = decode_gr00t_array(doc_, n, k.key);
    if (a.dtype != DType::F32 || a.rank != 3 || a.shape[0] != 1 || a.shape[2] != k.dim)
      throw Error(url_ + ": get_action: '" + k.key + "' is " + dtype_name(a.dtype) + " " + a.shape_text() +
                  ", expected float32 [1, horizon, " + std::to_string(k.dim) + "]");
    if (col == 0) {
      reply_.horizon = static_cast<int>(a.shape[1]);
      reply_.actions.assign(size_t(reply_.horizon) * size_t(dim), 0.f);
    } else if (a.shape[1] != reply_.horizon) {
      throw Error(url_ + ": get_action: the action keys disagree on the horizon");
    }
    for (int t = 0; t < reply_.horizon; ++t)
      std::memcpy(&reply_.actions[size_t(t) * dim + col], a.data.data() + (size_t(t) * k.dim) * sizeof(float),
                  size_t(k.dim) * sizeof(float));
    col += k.dim;
  }
  reply_.round_trip_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  reply_.server_ms = reply_number(doc_, info, "server_infer_ms");
  reply_.policy_ms = reply_number(doc_, info, "policy_infer_ms");
  reply_.flops = reply_number(doc_, info, "flops");
  reply_.full_flops = reply_number(doc_, info, "full_flops");
  reply_.backbone_level = static_cast<int>(reply_number(doc_, info, "backbone_level"));
  reply_.head_level = static_cast<int>(reply_number(doc_, info, "head_level"));
  reply_.episode_step = static_cast<int>(reply_number(doc_, info, "episode_step"));
  const uint32_t rs = doc_.find(info, "reset", "info");
  reply_.reset = rs != MsgDocument::kNone && doc_.node(rs).type == MsgType::Str ? std::string(doc_.bytes(rs)) : "";
  if (r.reset) reply_.reset = "key";  // the reset endpoint started this episode
  return reply_;
}

}  // namespace evla::serve
