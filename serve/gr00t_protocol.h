// Isaac-GR00T's ZeroMQ policy-server protocol (gr00t.policy.server_client.PolicyServer, msgpack
// form of N1.6 and later) without the transport: one request message into one reply message.
// A request is a msgpack map {"endpoint": str, "data": ..., "api_token": str (optional)}; the
// endpoints are ping, reset, get_action and get_modality_config. Every bad request is answered
// {"error": message} (what GR00T's PolicyClient raises as RuntimeError) and the server goes on.
// docs/SERVE.md, "GR00T".
#pragma once
#include <cstdint>
#include <span>
#include <string>
#include <vector>

#include <msgpack.hpp>
#include <nlohmann/json_fwd.hpp>

#include "serve/gr00t_observation.h"
#include "serve/msgpack_doc.h"
#include "serve/session.h"

namespace evla::serve {

struct Gr00tProtocolOptions {
  std::string api_key;  // "": none; else every request's api_token must equal it
  MsgLimits limits;     // per request message
};

enum class Gr00tEndpoint { None, Ping, Reset, GetAction, GetModalityConfig };

// A routed request: its endpoint and, for get_action, the observation's node.
struct Gr00tRequest {
  Gr00tEndpoint endpoint = Gr00tEndpoint::None;
  uint32_t observation = MsgDocument::kNone;
  EpisodeStart episode;  // reset: data.options.seed / data.options.episode_steps when given
};

// Parses `bytes` into `doc` and routes it, without a session: a pickle / torch.save payload,
// malformed msgpack or one over the limits, a request that is not a map, a missing or wrong
// api_token (`unauthorized` set), an endpoint that is not a string or not served, get_action
// without data.observation, reset with data other than a map or nil, or with options.seed /
// options.episode_steps that are not non-negative integers: each an Error naming it.
Gr00tRequest route_gr00t_request(MsgDocument& doc, std::span<const uint8_t> bytes, const Gr00tProtocolOptions& opt,
                                 bool& unauthorized);

// get_modality_config's answer as JSON: video, state, action and language as GR00T's
// ModalityConfig ({"__ModalityConfig_class__": true, "as_json": {delta_indices, modality_keys,
// ...}}), and "evla": the server, model, horizon, action dims and units, control rate, the keys.
nlohmann::json gr00t_modality_config(const Session& s, const MsgLimits& limits);

// One server's request and reply buffers (kept across requests).
class Gr00tExchange {
 public:
  explicit Gr00tExchange(const Session& s);
  // Answers one request for `session`; never throws for bad input (the reply is then
  // {"error": message}, and error() returns the message).
  std::span<const char> respond(Session& session, std::span<const uint8_t> request, const Gr00tProtocolOptions& opt);
  // The reply {"error": message} to a message the transport refused (too large, multipart).
  std::span<const char> error_reply(const std::string& message);

  const std::string& error() const { return error_; }  // "" after a good reply
  Gr00tEndpoint endpoint() const { return endpoint_; }  // of the last request (None: not parsed)
  bool unauthorized() const { return unauthorized_; }
  double last_server_ms() const { return server_ms_; }  // get_action: from the message to the chunk ready

 private:
  void handle(Session& session, std::span<const uint8_t> request, const Gr00tProtocolOptions& opt);
  void get_action(Session& session, uint32_t observation, double t0_ms);

  MsgDocument doc_;
  Gr00tObservationMapper mapper_;
  std::vector<float> split_;  // one action key's columns of the chunk, (horizon, dim)
  msgpack::sbuffer out_;
  std::string error_;
  Gr00tEndpoint endpoint_ = Gr00tEndpoint::None;
  bool unauthorized_ = false;
  double server_ms_ = 0;
};

}  // namespace evla::serve
