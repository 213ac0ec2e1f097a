// openpi's websocket protocol, client side (openpi_client.websocket_client_policy in C++): the
// metadata frame at connect, then one msgpack observation per call answered by the action dict.
#pragma once
#include <msgpack.hpp>

#include "serve/msgpack_doc.h"
#include "serve/remote_policy.h"
#include "serve/websocket_client.h"

namespace evla::serve {

class OpenpiClient : public RemotePolicy {
 public:
  OpenpiClient(const std::string& url, const std::string& host, int port, const RemoteOptions& opt);
  const nlohmann::json& metadata() const override { return meta_; }
  const RemoteReply& step(const RemoteRequest& request) override;
  const std::string& url() const override { return url_; }

 private:
  std::string url_;
  WebsocketClient ws_;
  nlohmann::json meta_;
  Mapping keys_;  // the server's mapping (cameras, state, prompt, reset, episode keys, actions)
  msgpack::sbuffer out_;
  MsgDocument doc_;
  RemoteReply reply_;
};

}  // namespace evla::serve
