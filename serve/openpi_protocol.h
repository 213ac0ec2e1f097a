// openpi's policy-server protocol (openpi.serving.websocket_policy_server), without the
// transport: the metadata sent on connect, and one request (a msgpack observation dict) turned
// into its response (a msgpack dict with the action chunk and timings). docs/SERVE.md.
#pragma once
#include <cstdint>
#include <span>
#include <string_view>

#include <msgpack.hpp>
#include <nlohmann/json_fwd.hpp>

#include "serve/msgpack_doc.h"
#include "serve/session.h"

namespace evla::serve {

// The metadata map: server, protocol, model, horizon, action_dim, state_dim, control_hz, action
// names and units, image size and cameras, the scheduler, the mapping, the message limit.
nlohmann::json openpi_metadata(const Session& s, const MsgLimits& limits);

// One connection's request/response buffers (kept across requests: a steady stream of requests
// reuses them; what still allocates is listed in docs/SERVE.md, "Allocation").
class OpenpiExchange {
 public:
  // Decodes `request`, steps `session`, encodes the response. prev_total_ms < 0: the first
  // request of the connection (no prev_total_ms key). Throws evla::Error naming the problem.
  std::span<const char> respond(Session& session, std::span<const uint8_t> request, const MsgLimits& limits,
                                double prev_total_ms);
  // The metadata frame.
  std::span<const char> metadata(const Session& session, const MsgLimits& limits);
  double last_server_ms() const { return server_ms_; }

 private:
  MsgDocument doc_;
  msgpack::sbuffer out_;
  double server_ms_ = 0;
};

}  // namespace evla::serve
