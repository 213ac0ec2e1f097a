// A blocking websocket client (Boost.Beast) with a timeout on every operation, so a server that
// stops answering gives an error instead of a hang: `evla eval --remote ws://` and the serve tests.
#pragma once
#include <memory>
#include <string>

namespace evla::serve {

struct WsFrame {
  enum Kind { Binary, Text, Closed, Failed } kind = Failed;
  std::string data;        // the message (Binary, Text), the close reason (Closed) or the error (Failed)
  int close_code = 0;      // Closed: the server's close code
  bool timed_out = false;  // Failed: nothing came within the timeout
};

class WebsocketClient {
 public:
  // Connects to host:port (an address or a name) and runs the websocket handshake on `target`
  // (with "Authorization: Api-Key <key>" when api_key is not empty). open() tells whether it
  // worked; status() is the HTTP status (101 on success), error() says what failed.
  WebsocketClient(const std::string& host, int port, const std::string& api_key = "", double timeout_s = 20,
                  const std::string& target = "/");
  ~WebsocketClient();
  WebsocketClient(const WebsocketClient&) = delete;
  WebsocketClient& operator=(const WebsocketClient&) = delete;

  bool open() const;
  int status() const;
  const std::string& body() const;   // the HTTP body of a refused handshake
  const std::string& error() const;  // "" while open

  // Reads one message into a frame; its buffer is reused across calls.
  const WsFrame& recv(double timeout_s = -1);
  bool send(const void* data, size_t bytes, bool text = false);
  bool send(const std::string& bytes, bool text = false) { return send(bytes.data(), bytes.size(), text); }
  // Sends and reads the answer.
  const WsFrame& exchange(const void* data, size_t bytes);
  void close();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace evla::serve
