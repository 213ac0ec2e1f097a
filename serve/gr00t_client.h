// GR00T's ZeroMQ protocol, client side (gr00t.policy.server_client.PolicyClient in C++, msgpack
// form): a REQ socket; reset with options.seed / options.episode_steps, then get_action with the
// nested (B=1, T=1) observation; the reply's action keys are joined back into one chunk.
#pragma once
#include <memory>

#include <msgpack.hpp>

#include "serve/msgpack_doc.h"
#include "serve/remote_policy.h"

namespace evla::serve {

class Gr00tClient : public RemotePolicy {
 public:
  Gr00tClient(const std::string& url, const RemoteOptions& opt);
  ~Gr00tClient() override;
  const nlohmann::json& metadata() const override { return meta_; }
  const RemoteReply& step(const RemoteRequest& request) override;
  const std::string& url() const override { return url_; }

 private:
  // Sends out_ and parses the reply into doc_; Error for a timeout or an {"error": ...} reply.
  void call(const char* endpoint);
  void begin(const char* endpoint);  // starts out_ as {"endpoint": .., ["api_token": ..,] "data": <next>}

  std::string url_;
  RemoteOptions opt_;
  struct Socket;
  std::unique_ptr<Socket> sock_;
  nlohmann::json meta_;
  Gr00tKeys keys_;
  msgpack::sbuffer out_;
  std::vector<uint8_t> in_;
  MsgDocument doc_;
  RemoteReply reply_;
};

}  // namespace evla::serve
