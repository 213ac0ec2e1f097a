// evla serve's GR00T transport: a ZeroMQ REP socket (cppzmq) speaking Isaac-GR00T's policy-server
// protocol (gr00t_protocol.h). REP answers requests strictly in turn and has no notion of a
// connection, so the server holds one session of the pool for its whole life: every client's
// requests step the same policy, and an episode starts at the `reset` endpoint (or a state
// jump). Run one server per robot. Every bad request is answered {"error": ...} and the server
// goes on. A clean stop. docs/SERVE.md, "GR00T".
#pragma once
#include <cstdint>
#include <functional>
#include <memory>
#include <string>

#include "serve/latency.h"
#include "serve/msgpack_doc.h"
#include "serve/session_pool.h"

namespace evla::serve {

struct Gr00tServerOptions {
  std::string host = "127.0.0.1";  // --host: an IPv4 / IPv6 address, "*" or "0.0.0.0": every interface
  int port = 5555;                 // 0: a free port, see Gr00tServer::port()
  std::string api_key;             // "": none; else each request's api_token must equal it
  MsgLimits limits;                // per request; larger ones (up to twice the limit) get an error
                                   // reply, beyond that ZeroMQ drops the sender's connection
  std::function<void(const std::string&)> log;  // one line per event; default: stderr
};

struct Gr00tCounters {
  uint64_t requests = 0;      // replies sent, errors included
  uint64_t actions = 0;       // get_action answered with actions
  uint64_t errors = 0;        // {"error": ...} replies
  uint64_t unauthorized = 0;  // of them, a missing or wrong api_token
  uint64_t resets = 0;        // reset endpoint calls
};

class Gr00tServer {
 public:
  // Binds (Error naming host and port when that fails) and takes one session from the pool;
  // serves after start().
  Gr00tServer(SessionPool& pool, Gr00tServerOptions opt);
  ~Gr00tServer();  // stop()
  Gr00tServer(const Gr00tServer&) = delete;
  Gr00tServer& operator=(const Gr00tServer&) = delete;

  int port() const;
  std::string address() const;  // "tcp://HOST:PORT"
  void start();                 // the serving thread
  // Stops serving (the request in progress is answered first), closes the socket, joins the
  // thread and gives the session back. Idempotent.
  void stop();

  LatencySummary take_server_latency();  // get_action: message to chunk ready
  LatencySummary take_policy_latency();  // the policy step alone
  Gr00tCounters counters() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace evla::serve
