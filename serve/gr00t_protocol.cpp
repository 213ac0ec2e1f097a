#include "serve/gr00t_protocol.h"

#include <chrono>
#include <nlohmann/json.hpp>

#include "core/checked_input.h"
#include "core/error.h"
#include "serve/gr00t_msgpack.h"
#include "serve/msgpack_numpy.h"
#include "serve/secret.h"


namespace evla::serve {

namespace {

using json = nlohmann::json;

double now_ms() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

json modality(std::vector<int> delta_indices, const json& keys, const json& action_configs = nullptr) {
  // Both markers: GR00T N1.6's MsgSerializer looks for the first, later ones for the second.
  return json{{"__ModalityConfig_class__", true},
              {"__ModalityConfig__", true},
              {"as_json",
               {{"delta_indices", delta_indices},
                {"modality_keys", keys},
                {"sin_cos_embedding_keys", nullptr},
                {"mean_std_embedding_keys", nullptr},
                {"action_configs", action_configs}}}};
}

json key_list(const std::vector<KeyDim>& v) {
  json a = json::array();
  for (const KeyDim& k : v) a.push_back(k.key);
  return a;
}

}  // namespace

json gr00t_modality_config(const Session& s, const MsgLimits& limits) {
  const ModelConfig& c = s.policy().model().config();
  const Mapping& m = s.mapping();
  const Gr00tKeys& g = m.gr00t;
  std::vector<int> horizon;
  for (int i = 0; i < c.head.horizon; ++i) horizon.push_back(i);
  // The simulator's action (docs/SIM.md) in GR00T's ActionConfig terms, when the mapping splits
  // it the default way: a TCP delta (position, rotation vector) and an absolute gripper target.
  json action_configs = nullptr;
  const bool sim_split = g.action.size() == 2 && g.action[0].dim == 6 && g.action[1].dim == 1 && m.action_names.size() == 7;
  if (sim_split)
    action_configs = json::array({json{{"rep", "DELTA"}, {"type", "EEF"}, {"format", "XYZ_ROTVEC"}, {"state_key", nullptr}},
                                  json{{"rep", "ABSOLUTE"}, {"type", "NON_EEF"}, {"format", "DEFAULT"}, {"state_key", nullptr}}});
  auto key_dims = [](const std::vector<KeyDim>& v) {
    json o = json::array();
    for (const KeyDim& k : v) o.push_back({{"key", k.key}, {"dim", k.dim}});
    return o;
  };
  json evla = s.describe("gr00t", limits.max_bytes);
  evla["video"] = g.video;
  evla["state"] = key_dims(g.state);
  evla["action"] = key_dims(g.action);
  evla["language"] = g.language;
  return json{{"video", modality({0}, g.video)},
              {"state", modality({0}, key_list(g.state))},
              {"action", modality(horizon, key_list(g.action), action_configs)},
              {"language", modality({0}, json::array({g.language}))},
              {"evla", evla}};
}

Gr00tExchange::Gr00tExchange(const Session& s) : mapper_(s.mapping(), s.policy().model().config()) {
  const ModelConfig& c = s.policy().model().config();
  int cols = 0;
  for (const KeyDim& k : s.mapping().gr00t.action) cols += k.dim;
  if (cols != c.head.action_dim)
    throw Error("mapping: gr00t.action holds " + std::to_string(cols) + " values, the model's head.action_dim is " +
                std::to_string(c.head.action_dim));
  split_.resize(size_t(c.head.horizon) * size_t(c.head.action_dim));
}

std::span<const char> Gr00tExchange::error_reply(const std::string& message) {
  error_ = excerpt(message, 4000);
  out_.clear();
  Packer pk(out_);
  pk.pack_map(1);
  pack_str(pk, "error");
  pack_str(pk, error_);
  return {out_.data(), out_.size()};
}

std::span<const char> Gr00tExchange::respond(Session& session, std::span<const uint8_t> request,
                                             const Gr00tProtocolOptions& opt) {
  error_.clear();
  endpoint_ = Gr00tEndpoint::None;
  unauthorized_ = false;
  try {
    handle(session, request, opt);
    return {out_.data(), out_.size()};
  } catch (const Error& e) {
    return error_reply(e.what());
  } catch (const std::bad_alloc&) {
    return error_reply("out of memory while handling the request");
  } catch (const std::exception& e) {
    return error_reply(std::string("internal error: ") + e.what());
  }
}

Gr00tRequest route_gr00t_request(MsgDocument& doc, std::span<const uint8_t> bytes, const Gr00tProtocolOptions& opt,
                                 bool& unauthorized) {
  unauthorized = false;
  if (const std::string p = pickle_payload(bytes); !p.empty())
    throw Error("request: " + p + ". This server speaks GR00T's msgpack protocol (N1.6 and later, "
                "gr00t.policy.server_client.PolicyClient) and never unpickles; GR00T N1.5's torch.save / pickle "
                "clients are not supported");
  doc.parse(bytes, opt.limits);
  if (doc.node(0).type != MsgType::Map)
    throw Error("request: expected a msgpack map {\"endpoint\": ..., \"data\": ...}, got " + describe(doc, 0));
  if (!opt.api_key.empty()) {
    const uint32_t t = doc.find(0, "api_token", "request");
    if (t == MsgDocument::kNone || doc.node(t).type != MsgType::Str || !same_secret(doc.bytes(t), opt.api_key)) {
      unauthorized = true;
      throw Error("Unauthorized: Invalid API token");
    }
  }
  std::string_view name = "get_action";  // GR00T's default when the key is absent
  if (const uint32_t e = doc.find(0, "endpoint", "request"); e != MsgDocument::kNone) {
    if (doc.node(e).type != MsgType::Str) throw Error("endpoint: expected a string, got " + describe(doc, e));
    name = doc.bytes(e);
  }
  const uint32_t data = doc.find(0, "data", "request");
  Gr00tRequest r;
  if (name == "ping") {
    r.endpoint = Gr00tEndpoint::Ping;
  } else if (name == "get_modality_config") {
    r.endpoint = Gr00tEndpoint::GetModalityConfig;
  } else if (name == "reset") {
    r.endpoint = Gr00tEndpoint::Reset;
    if (data != MsgDocument::kNone && doc.node(data).type != MsgType::Map && doc.node(data).type != MsgType::Nil)
      throw Error("data: expected a map {\"options\": ...} or nil, got " + describe(doc, data));
    const uint32_t o = data == MsgDocument::kNone || doc.node(data).type != MsgType::Map
                           ? MsgDocument::kNone
                           : doc.find(data, "options", "data");
    if (o != MsgDocument::kNone && doc.node(o).type == MsgType::Map) {
      // GR00T's reset options are the policy's own; these two start the episode as in-process runs do.
      if (const uint32_t v = doc.find(o, "seed", "options"); v != MsgDocument::kNone)
        read_episode_seed(doc, v, "options.seed", r.episode);
      if (const uint32_t v = doc.find(o, "episode_steps", "options"); v != MsgDocument::kNone)
        read_episode_steps(doc, v, "options.episode_steps", r.episode);
    }
  } else if (name == "get_action") {
    r.endpoint = Gr00tEndpoint::GetAction;
    const char* form = " (get_action takes {\"observation\": {...}, \"options\": ...})";
    if (data == MsgDocument::kNone) throw Error(std::string("data: missing key") + form);
    if (doc.node(data).type != MsgType::Map) throw Error("data: expected a map, got " + describe(doc, data) + form);
    r.observation = doc.find(data, "observation", "data");
    if (r.observation == MsgDocument::kNone) throw Error(std::string("observation: missing key") + form);
  } else if (name == "kill") {
    throw Error("endpoint 'kill' is not served: stop evla serve with SIGINT or SIGTERM on its host");
  } else {
    throw Error("Unknown endpoint: '" + excerpt(name, 80) + "' (served: ping, reset, get_action, get_modality_config)");
  }
  return r;
}

void Gr00tExchange::handle(Session& session, std::span<const uint8_t> request, const Gr00tProtocolOptions& opt) {
  const double t0 = now_ms();
  const Gr00tRequest r = route_gr00t_request(doc_, request, opt, unauthorized_);
  endpoint_ = r.endpoint;
  out_.clear();
  Packer pk(out_);
  switch (r.endpoint) {
    case Gr00tEndpoint::Ping:
      pk.pack_map(2);
      pack_str(pk, "status");
      pack_str(pk, "ok");
      pack_str(pk, "message");
      pack_str(pk, "Server is running");
      break;
    case Gr00tEndpoint::GetModalityConfig: pack_json(pk, gr00t_modality_config(session, opt.limits)); break;
    case Gr00tEndpoint::Reset:
      session.reset(r.episode);
      pk.pack_map(0);  // GR00T's policies answer reset with an empty info dict
      break;
    case Gr00tEndpoint::GetAction: get_action(session, r.observation, t0); break;
    case Gr00tEndpoint::None: break;
  }
}

void Gr00tExchange::get_action(Session& session, uint32_t observation, double t0) {
  mapper_.map(doc_, observation);
  const std::chrono::steady_clock::time_point arrival{
      std::chrono::duration_cast<std::chrono::steady_clock::duration>(std::chrono::duration<double, std::milli>(t0))};
  const StepInfo& info = session.step(mapper_.observation(), false, mapper_.prompt_field(), {}, arrival);
  server_ms_ = now_ms() - t0;

  const ActionChunk& chunk = session.chunk();
  const Gr00tKeys& g = session.mapping().gr00t;
  out_.clear();
  Packer pk(out_);
  pk.pack_array(2);
  pk.pack_map(static_cast<uint32_t>(g.action.size()));
  int col = 0;
  for (const KeyDim& k : g.action) {
    for (int t = 0; t < chunk.horizon; ++t)
      for (int d = 0; d < k.dim; ++d) split_[size_t(t) * k.dim + d] = chunk.data[size_t(t) * chunk.action_dim + col + d];
    pack_str(pk, k.key);
    const int64_t shape[3] = {1, chunk.horizon, k.dim};
    pack_gr00t_f32(pk, split_.data(), shape, mapper_.form());  // in the form the request used
    col += k.dim;
  }
  pk.pack_map(kStepInfoFields + 3);
  pack_step_info(pk, info);
  pack_str(pk, "server_infer_ms");
  pk.pack_double(server_ms_);
  pack_str(pk, "policy_infer_ms");
  pk.pack_double(info.step_ms);
  pack_str(pk, "scheduler");
  pack_str(pk, session.scheduler_name());
}

}  // namespace evla::serve
