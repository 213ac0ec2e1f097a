// evla serve's openpi transport: a websocket server (Boost.Beast, one thread per connection)
// speaking openpi's policy-server protocol on one port, with GET /healthz beside it, an optional
// API key checked at the handshake, at most one connection per session of the pool (more get
// HTTP 503), and a clean stop. An error in one request sends its message as a text frame and
// closes that connection with code 1011; the server and its other clients go on. docs/SERVE.md.
#pragma once
#include <cstdint>
#include <functional>
#include <memory>
#include <string>

#include "serve/latency.h"
#include "serve/msgpack_doc.h"
#include "serve/session_pool.h"

namespace evla::serve {

struct OpenpiServerOptions {
  std::string host = "127.0.0.1";  // --host (an address or a name that resolves to one)
  int port = 8000;                 // 0: a free port, see OpenpiServer::port()
  std::string api_key;             // "": none; else "Authorization: Api-Key <key>" is required
  MsgLimits limits;                // per message
  double handshake_timeout_s = 10;  // from accept to a completed handshake
  double close_timeout_s = 5;       // for the client to answer our close after an error
  double idle_timeout_s = 0;        // between requests of a client (0: none)
  // Connections beyond the pool's sessions that may be in their HTTP handshake at once (to be
  // answered 503 or /healthz); past that a new connection is closed at once.
  int extra_connections = 16;
  std::function<void(const std::string&)> log;  // one line per event; default: stderr
};

struct ServerCounters {
  uint64_t clients = 0;       // websocket connections accepted
  uint64_t requests = 0;      // observations answered with actions
  uint64_t errors = 0;        // connections closed with 1011
  uint64_t refused_busy = 0;  // 503: every session taken
  uint64_t refused_auth = 0;  // 401: API key missing or wrong
  uint64_t health = 0;        // GET /healthz answered
};

class OpenpiServer {
 public:
  // Binds and listens (Error naming host and port when that fails); serves after start().
  OpenpiServer(SessionPool& pool, OpenpiServerOptions opt);
  ~OpenpiServer();  // stop()
  OpenpiServer(const OpenpiServer&) = delete;
  OpenpiServer& operator=(const OpenpiServer&) = delete;

  int port() const;            // the bound port (the one chosen for port 0)
  std::string address() const;  // "ws://HOST:PORT"
  void start();                // the accept thread
  // Stops accepting, ends every connection (a step in progress finishes first) and joins all
  // threads. Idempotent, callable from any thread but the server's own.
  void stop();

  // Latency since the last call: the server's infer_ms (decode, queue, step) and the policy
  // step alone.
  LatencySummary take_server_latency();
  LatencySummary take_policy_latency();
  ServerCounters counters() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace evla::serve
