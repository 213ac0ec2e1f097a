// The client side of `evla serve`: a policy behind a running server, asked for one chunk per
// call over openpi's websocket protocol (ws://host:port) or GR00T's ZeroMQ one (tcp://host:port).
// `evla eval --remote` drives the simulator with it (eval/remote_agent.h). The keys come from the
// server's own metadata (openpi: its "mapping"; GR00T: get_modality_config's "evla" entry).
#pragma once
#include <memory>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include <nlohmann/json.hpp>

#include "runtime/observation.h"
#include "serve/mapping.h"
#include "serve/msgpack_doc.h"

namespace evla::serve {

struct RemoteOptions {
  std::string api_key;     // openpi: Authorization: Api-Key; GR00T: api_token ("": none)
  double timeout_s = 30;   // every connect, send and receive
};

// One call: the cameras in the server's order, the state, the instruction; `reset` starts a new
// episode with `episode`'s seed and length (each optional).
struct RemoteRequest {
  std::span<const ImageView> images;
  std::span<const float> state;
  std::string_view prompt;
  bool reset = false;
  EpisodeStart episode;
};

// What one call returned: the chunk and the server's account of it (docs/SERVE.md).
struct RemoteReply {
  std::vector<float> actions;  // horizon x action_dim, row-major
  int horizon = 0, action_dim = 0;
  double round_trip_ms = 0;    // measured here, from before the send to the decoded reply
  double server_ms = 0;        // the server's infer_ms: from the message to the chunk ready
  double policy_ms = 0;        // the policy step alone
  double flops = 0, full_flops = 0;
  int backbone_level = 0, head_level = 0, episode_step = 0;
  std::string reset;           // "none", "key", "state_jump"
};

class RemotePolicy {
 public:
  virtual ~RemotePolicy() = default;
  // The server's description (Session::describe: model, horizon, action_dim, state_dim, image,
  // scheduler, seed, ...).
  virtual const nlohmann::json& metadata() const = 0;
  // One call. Throws evla::Error with the server's message or the transport's failure.
  virtual const RemoteReply& step(const RemoteRequest& request) = 0;
  virtual const std::string& url() const = 0;
};

// Connects to ws://HOST:PORT (openpi) or tcp://HOST:PORT (GR00T) and reads the metadata; Error
// naming the URL when it is malformed or the server does not answer.
std::unique_ptr<RemotePolicy> connect_remote(const std::string& url, const RemoteOptions& opt = {});

// The number under `key` in map node `map` of a reply (0 when the map or the key is absent, or
// the value is not a number): the optional timing and level fields both protocols answer with.
double reply_number(const MsgDocument& doc, uint32_t map, std::string_view key);

// Splits "scheme://host:port" (host may be [v6]); false when it is not that form.
bool parse_remote_url(const std::string& url, std::string& scheme, std::string& host, int& port);

}  // namespace evla::serve
