#include "serve/gr00t_server.h"

#include <atomic>
#include <cctype>
#include <chrono>
#include <cstdio>
#include <mutex>
#include <thread>

#include <zmq.hpp>

#include "core/checked_input.h"
#include "core/error.h"
#include "serve/gr00t_protocol.h"

namespace evla::serve {

struct Gr00tServer::Impl {
  SessionPool& pool;
  Gr00tServerOptions opt;
  Session* session = nullptr;
  std::unique_ptr<Gr00tExchange> ex;  // made with the session, before the thread starts
  zmq::context_t ctx{1};
  zmq::socket_t sock{ctx, zmq::socket_type::rep};
  int bound_port = 0;
  std::thread thread;
  std::mutex stop_mutex;
  bool started = false, stopped = false;
  std::atomic<bool> stopping{false};
  LatencyLog server_lat, policy_lat;
  std::atomic<uint64_t> n_requests{0}, n_actions{0}, n_errors{0}, n_unauthorized{0}, n_resets{0};
  std::mutex log_mutex;

  Impl(SessionPool& p, Gr00tServerOptions o) : pool(p), opt(std::move(o)) {}

  void log(const std::string& line) {
    std::lock_guard<std::mutex> lock(log_mutex);
    if (opt.log) opt.log(line);
    else std::fprintf(stderr, "%s\n", line.c_str());
  }
  void serve();
  void answer(Gr00tExchange& ex, const zmq::message_t& msg, size_t parts);
};

Gr00tServer::Gr00tServer(SessionPool& pool, Gr00tServerOptions opt) : impl_(std::make_unique<Impl>(pool, std::move(opt))) {
  Impl& im = *impl_;
  if (im.opt.port < 0 || im.opt.port > 65535) throw Error("--port " + std::to_string(im.opt.port) + ": must be in [0, 65535]");
  // An address, "*" or an interface name: letters, digits, '.', '-', ':' (IPv6), '*' only.
  bool name_ok = !im.opt.host.empty() && im.opt.host.size() <= 253;
  for (const char ch : im.opt.host)
    name_ok = name_ok && (std::isalnum(static_cast<unsigned char>(ch)) || ch == '.' || ch == '-' || ch == ':' || ch == '*');
  if (!name_ok) throw Error("--host '" + excerpt(im.opt.host, 100) + "': not an IP address or interface name");
  const bool v6 = im.opt.host.find(':') != std::string::npos;
  const std::string host = v6 ? "[" + im.opt.host + "]" : im.opt.host;
  const std::string where = excerpt(im.opt.host, 100) + ":" + std::to_string(im.opt.port);
  try {
    im.sock.set(zmq::sockopt::linger, 0);
    if (v6) im.sock.set(zmq::sockopt::ipv6, 1);
    // The hard cap: a larger message drops the sender's connection inside ZeroMQ (no reply);
    // up to it the protocol answers "larger than the limit".
    const size_t cap = im.opt.limits.max_bytes > (size_t{1} << 40) ? im.opt.limits.max_bytes : 2 * im.opt.limits.max_bytes;
    im.sock.set(zmq::sockopt::maxmsgsize, static_cast<int64_t>(cap));
    im.sock.bind("tcp://" + host + ":" + (im.opt.port == 0 ? std::string("*") : std::to_string(im.opt.port)));
    const std::string ep = im.sock.get(zmq::sockopt::last_endpoint);
    im.bound_port = std::stoi(ep.substr(ep.rfind(':') + 1));
  } catch (const zmq::error_t& e) {
    throw Error("cannot listen on " + where + ": " + e.what());
  }
  im.session = pool.acquire();
  if (!im.session) throw Error("gr00t server: no free session in the pool");
  try {
    im.ex = std::make_unique<Gr00tExchange>(*im.session);
  } catch (...) {
    pool.release(im.session);
    throw;
  }
}

Gr00tServer::~Gr00tServer() { stop(); }

int Gr00tServer::port() const { return impl_->bound_port; }

std::string Gr00tServer::address() const { return "tcp://" + impl_->opt.host + ":" + std::to_string(impl_->bound_port); }

void Gr00tServer::start() {
  std::lock_guard<std::mutex> lock(impl_->stop_mutex);
  if (impl_->started || impl_->stopped) return;
  impl_->started = true;
  impl_->thread = std::thread([this] { impl_->serve(); });
}

void Gr00tServer::stop() {
  Impl& im = *impl_;
  std::lock_guard<std::mutex> lock(im.stop_mutex);
  if (im.stopped) return;
  im.stopped = true;
  im.stopping = true;
  if (im.thread.joinable()) im.thread.join();
  im.sock.close();
  im.ctx.close();
  im.pool.release(im.session);
  im.session = nullptr;
}

LatencySummary Gr00tServer::take_server_latency() { return impl_->server_lat.take(); }
LatencySummary Gr00tServer::take_policy_latency() { return impl_->policy_lat.take(); }

Gr00tCounters Gr00tServer::counters() const {
  const Impl& im = *impl_;
  return Gr00tCounters{im.n_requests, im.n_actions, im.n_errors, im.n_unauthorized, im.n_resets};
}

void Gr00tServer::Impl::answer(Gr00tExchange& ex, const zmq::message_t& msg, size_t parts) {
  std::span<const char> out;
  if (parts > 1) {
    out = ex.error_reply("request: a multipart message of " + std::to_string(parts) +
                         " parts; the GR00T protocol sends one msgpack message");
  } else {
    out = ex.respond(*session, {static_cast<const uint8_t*>(msg.data()), msg.size()},
                     Gr00tProtocolOptions{opt.api_key, opt.limits});
  }
  // Counted and logged before the reply goes out: a client that has its reply sees them.
  ++n_requests;
  if (!ex.error().empty()) {
    ++n_errors;
    if (ex.unauthorized()) ++n_unauthorized;
    try {
      log("serve gr00t: error: " + excerpt(ex.error(), 400));
    } catch (const std::exception&) {  // out of memory for the line: the reply still goes out
    }
  } else if (ex.endpoint() == Gr00tEndpoint::Reset) {
    ++n_resets;
  } else if (ex.endpoint() == Gr00tEndpoint::GetAction) {
    ++n_actions;
    server_lat.add(ex.last_server_ms());
    policy_lat.add(session->info().step_ms);
  }
  sock.send(zmq::const_buffer(out.data(), out.size()), zmq::send_flags::none);
}

void Gr00tServer::Impl::serve() {
  Gr00tExchange& ex = *this->ex;
  zmq::message_t msg, extra;
  while (!stopping) {
    try {
      zmq::pollitem_t items[] = {{sock.handle(), 0, ZMQ_POLLIN, 0}};
      if (zmq::poll(items, 1, std::chrono::milliseconds(100)) == 0) continue;  // the timeout paces the stop check
      if (!sock.recv(msg, zmq::recv_flags::dontwait)) continue;
      size_t parts = 1;  // a REP socket reads every part of a request before it replies
      for (bool more = msg.more(); more; more = extra.more()) {
        if (!sock.recv(extra, zmq::recv_flags::none)) break;
        ++parts;
      }
      answer(ex, msg, parts);
    } catch (const zmq::error_t& e) {
      if (stopping || e.num() == ETERM) break;
      log(std::string("serve gr00t: socket error: ") + e.what());
    } catch (const std::exception& e) {  // e.g. out of memory building a log line: go on
      log(std::string("serve gr00t: ") + e.what());
    }
  }
}

}  // namespace evla::serve
