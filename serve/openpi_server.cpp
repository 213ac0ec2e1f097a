#include "serve/openpi_server.h"

#include <fcntl.h>
#include <poll.h>
#include <sys/eventfd.h>
#include <sys/socket.h>
#include <unistd.h>

#include <atomic>
#include <cctype>
#include <chrono>
#include <cstdio>
#include <list>
#include <mutex>
#include <thread>
#include <vector>

#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>

#include "core/checked_input.h"
#include "core/error.h"
#include "serve/openpi_protocol.h"
#include "serve/secret.h"

namespace evla::serve {

namespace {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace http = beast::http;
namespace websocket = beast::websocket;
using tcp = asio::ip::tcp;
using Clock = std::chrono::steady_clock;

int64_t now_ns() { return std::chrono::duration_cast<std::chrono::nanoseconds>(Clock::now().time_since_epoch()).count(); }
int64_t after_ns(double seconds) { return now_ns() + static_cast<int64_t>(seconds * 1e9); }
double ms_since(Clock::time_point t) { return std::chrono::duration<double, std::milli>(Clock::now() - t).count(); }

constexpr const char* kCloseReason = "Internal server error. Error message included in previous frame.";

}  // namespace

// One accepted TCP connection. `fd` is a dup of the socket's descriptor owned by the server
// (closed after the thread is joined), so stop() and the deadline check can shut the socket
// down from the accept thread without racing the connection thread's own close.
struct Connection {
  ~Connection() {
    if (fd >= 0) ::close(fd);
  }
  int fd = -1;
  std::atomic<int64_t> deadline{0};  // steady-clock ns after which the socket is shut down; 0: none
  std::atomic<bool> finished{false};
  std::thread thread;
  std::string peer;
};

struct OpenpiServer::Impl {
  SessionPool& pool;
  OpenpiServerOptions opt;
  asio::io_context ioc;
  tcp::acceptor acceptor{ioc};
  int wake_fd = -1;
  int bound_port = 0;
  std::thread accept_thread;
  std::mutex stop_mutex;
  bool started = false, stopped = false;
  std::atomic<bool> stopping{false};
  std::list<std::unique_ptr<Connection>> conns;  // the accept thread's alone
  LatencyLog server_lat, policy_lat;
  std::atomic<uint64_t> n_clients{0}, n_requests{0}, n_errors{0}, n_busy{0}, n_auth{0}, n_health{0};
  std::mutex log_mutex;

  Impl(SessionPool& p, OpenpiServerOptions o) : pool(p), opt(std::move(o)) {}

  void log(const std::string& line) {
    std::lock_guard<std::mutex> lock(log_mutex);
    if (opt.log) opt.log(line);
    else std::fprintf(stderr, "%s\n", line.c_str());
  }

  void accept_loop();
  void accept_one();
  void check_deadlines();
  void reap(bool all);
  void run_connection(Connection& c, tcp::socket sock);
  void handle(Connection& c, tcp::socket& sock);
  void serve_websocket(Connection& c, websocket::stream<tcp::socket&>& ws, Session& session);
  void fail(Connection& c, websocket::stream<tcp::socket&>& ws, const std::string& what);
};

OpenpiServer::OpenpiServer(SessionPool& pool, OpenpiServerOptions opt) : impl_(std::make_unique<Impl>(pool, std::move(opt))) {
  Impl& im = *impl_;
  if (im.opt.port < 0 || im.opt.port > 65535) throw Error("--port " + std::to_string(im.opt.port) + ": must be in [0, 65535]");
  const std::string where = excerpt(im.opt.host, 100) + ":" + std::to_string(im.opt.port);
  beast::error_code ec;
  // An address or a host name: letters, digits, '.', '-', ':' (IPv6), nothing else is sent to
  // the resolver.
  bool name_ok = !im.opt.host.empty() && im.opt.host.size() <= 253;
  for (const char ch : im.opt.host)
    name_ok = name_ok && (std::isalnum(static_cast<unsigned char>(ch)) || ch == '.' || ch == '-' || ch == ':');
  if (!name_ok) throw Error("--host '" + excerpt(im.opt.host, 100) + "': not an IP address or host name");
  tcp::resolver resolver(im.ioc);
  const auto results = resolver.resolve(im.opt.host, std::to_string(im.opt.port),
                                        tcp::resolver::passive | tcp::resolver::numeric_service, ec);
  if (ec || results.empty()) throw Error("--host " + excerpt(im.opt.host, 100) + ": cannot resolve it (" + ec.message() + ")");
  const tcp::endpoint ep = results.begin()->endpoint();
  im.acceptor.open(ep.protocol(), ec);
  if (!ec) im.acceptor.set_option(asio::socket_base::reuse_address(true), ec);
  if (!ec) im.acceptor.bind(ep, ec);
  if (!ec) im.acceptor.listen(asio::socket_base::max_listen_connections, ec);
  if (!ec) im.acceptor.non_blocking(true, ec);
  if (ec) throw Error("cannot listen on " + where + ": " + ec.message());
  im.bound_port = im.acceptor.local_endpoint(ec).port();
  im.wake_fd = ::eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK);
  if (im.wake_fd < 0) throw Error("serve: eventfd failed");
}

OpenpiServer::~OpenpiServer() {
  stop();
  if (impl_->wake_fd >= 0) ::close(impl_->wake_fd);
}

int OpenpiServer::port() const { return impl_->bound_port; }

std::string OpenpiServer::address() const { return "ws://" + impl_->opt.host + ":" + std::to_string(impl_->bound_port); }

void OpenpiServer::start() {
  std::lock_guard<std::mutex> lock(impl_->stop_mutex);
  if (impl_->started || impl_->stopped) return;
  impl_->started = true;
  impl_->accept_thread = std::thread([this] { impl_->accept_loop(); });
}

void OpenpiServer::stop() {
  Impl& im = *impl_;
  std::lock_guard<std::mutex> lock(im.stop_mutex);
  if (im.stopped) return;
  im.stopped = true;
  im.stopping = true;
  const uint64_t one = 1;
  if (::write(im.wake_fd, &one, sizeof one) < 0) {
    // The eventfd cannot be full; the poll timeout would still see `stopping`.
  }
  if (im.accept_thread.joinable()) im.accept_thread.join();
  beast::error_code ec;
  im.acceptor.close(ec);
}

LatencySummary OpenpiServer::take_server_latency() { return impl_->server_lat.take(); }
LatencySummary OpenpiServer::take_policy_latency() { return impl_->policy_lat.take(); }

ServerCounters OpenpiServer::counters() const {
  const Impl& im = *impl_;
  return ServerCounters{im.n_clients, im.n_requests, im.n_errors, im.n_busy, im.n_auth, im.n_health};
}

void OpenpiServer::Impl::accept_loop() {
  while (!stopping) {
    pollfd fds[2] = {{acceptor.native_handle(), POLLIN, 0}, {wake_fd, POLLIN, 0}};
    const int r = ::poll(fds, 2, 200);  // the timeout paces the deadline checks
    check_deadlines();
    reap(false);
    if (stopping) break;
    if (r > 0 && (fds[0].revents & POLLIN)) {
      try {
        accept_one();
      } catch (const std::exception& e) {  // out of memory for one more connection: refuse it, go on
        log(std::string("serve: cannot take a connection: ") + e.what());
      }
    }
  }
  for (auto& c : conns) ::shutdown(c->fd, SHUT_RDWR);
  reap(true);
}

void OpenpiServer::Impl::check_deadlines() {
  const int64_t now = now_ns();
  for (auto& c : conns) {
    const int64_t d = c->deadline.load();
    if (d != 0 && now > d && !c->finished) {
      c->deadline = 0;
      log("serve: client " + c->peer + ": timed out, disconnecting");
      ::shutdown(c->fd, SHUT_RDWR);
    }
  }
}

void OpenpiServer::Impl::reap(bool all) {
  for (auto it = conns.begin(); it != conns.end();) {
    Connection& c = **it;
    if (all || c.finished) {
      if (c.thread.joinable()) c.thread.join();
      it = conns.erase(it);  // closes the descriptor
    } else {
      ++it;
    }
  }
}

void OpenpiServer::Impl::accept_one() {
  beast::error_code ec;
  tcp::socket sock(ioc);
  acceptor.accept(sock, ec);
  if (ec) return;  // nothing pending after all, or the peer already left
  sock.set_option(tcp::no_delay(true), ec);
  const std::string peer = [&] {
    beast::error_code e;
    const tcp::endpoint p = sock.remote_endpoint(e);
    return e ? std::string("?") : p.address().to_string() + ":" + std::to_string(p.port());
  }();
  if (static_cast<int>(conns.size()) >= pool.size() + std::max(0, opt.extra_connections)) {
    log("serve: " + peer + ": too many connections in progress, closing it");
    return;  // the socket closes here
  }
  auto c = std::make_unique<Connection>();
  c->fd = ::fcntl(sock.native_handle(), F_DUPFD_CLOEXEC, 0);
  if (c->fd < 0) {
    log("serve: " + peer + ": out of file descriptors, closing it");
    return;
  }
  c->peer = peer;
  c->deadline = after_ns(opt.handshake_timeout_s);
  Connection* raw = c.get();
  conns.push_back(std::move(c));
  try {
    raw->thread = std::thread([this, raw, s = std::move(sock)]() mutable { run_connection(*raw, std::move(s)); });
  } catch (const std::system_error& e) {
    log("serve: " + peer + ": cannot start a thread (" + e.what() + "), closing it");
    raw->finished = true;
  }
}

void OpenpiServer::Impl::run_connection(Connection& c, tcp::socket sock) {
  try {
    handle(c, sock);
  } catch (const std::exception& e) {
    log("serve: client " + c.peer + ": " + excerpt(e.what(), 400));
  } catch (...) {
    log("serve: client " + c.peer + ": unknown exception");
  }
  beast::error_code ec;
  sock.shutdown(tcp::socket::shutdown_both, ec);
  sock.close(ec);
  c.finished = true;
}

void OpenpiServer::Impl::handle(Connection& c, tcp::socket& sock) {
  beast::flat_buffer buf;
  http::request_parser<http::string_body> parser;
  parser.header_limit(16 * 1024);
  parser.body_limit(4 * 1024);
  beast::error_code ec;
  http::read(sock, buf, parser, ec);
  if (ec == http::error::end_of_stream || ec == asio::error::eof || ec == asio::error::connection_reset) return;
  const unsigned version = ec ? 11 : parser.get().version();
  auto reply = [&](http::status status, const std::string& body, http::field extra = http::field::unknown,
                   const std::string& extra_value = "") {
    http::response<http::string_body> res{status, version};
    res.set(http::field::server, "evla-serve");
    res.set(http::field::content_type, "text/plain; charset=utf-8");
    if (extra != http::field::unknown) res.set(extra, extra_value);
    res.keep_alive(false);
    res.body() = body;
    res.prepare_payload();
    beast::error_code wec;
    http::write(sock, res, wec);
  };
  if (ec) {
    reply(http::status::bad_request, "bad HTTP request: " + ec.message() + "\n");
    return;
  }
  const auto& req = parser.get();
  std::string_view target(req.target().data(), req.target().size());
  // The absolute form (a proxy's "http://host:port/healthz") names the same path.
  if (const size_t scheme = target.find("://"); scheme != std::string_view::npos && target.substr(0, 1) != "/") {
    const size_t path = target.find('/', scheme + 3);
    target = path == std::string_view::npos ? std::string_view("/") : target.substr(path);
  }
  target = target.substr(0, target.find('?'));
  if (target == "/healthz") {
    ++n_health;
    if (req.method() != http::verb::get && req.method() != http::verb::head) {
      reply(http::status::method_not_allowed, "GET /healthz\n", http::field::allow, "GET, HEAD");
      return;
    }
    reply(http::status::ok, "OK\n");
    return;
  }
  if (!websocket::is_upgrade(req)) {
    reply(http::status::upgrade_required, "evla serve: connect with a websocket client (openpi protocol), or GET /healthz\n",
          http::field::upgrade, "websocket");
    return;
  }
  if (!opt.api_key.empty()) {
    const auto h = req[http::field::authorization];
    if (!same_secret(std::string_view(h.data(), h.size()), "Api-Key " + opt.api_key)) {
      ++n_auth;
      log("serve: " + c.peer + ": refused, API key missing or wrong (401)");
      reply(http::status::unauthorized, "an API key is required: send the header 'Authorization: Api-Key <key>'\n",
            http::field::www_authenticate, "Api-Key");
      return;
    }
  }
  Session* session = pool.acquire();
  if (!session) {
    ++n_busy;
    log("serve: " + c.peer + ": refused, all " + std::to_string(pool.size()) + " sessions in use (503)");
    reply(http::status::service_unavailable,
          "server busy: " + std::to_string(pool.size()) + " clients connected, the limit (--max-clients " +
              std::to_string(pool.size()) + ")\n",
          http::field::retry_after, "5");
    return;
  }
  struct Release {
    SessionPool& pool;
    Session* s;
    ~Release() { pool.release(s); }
  } release{pool, session};

  websocket::stream<tcp::socket&> ws(sock);
  ws.set_option(websocket::stream_base::decorator(
      [](websocket::response_type& r) { r.set(http::field::server, "evla-serve"); }));
  ws.read_message_max(0);  // the limit is ours (serve_websocket): it answers with a text frame first
  ws.auto_fragment(false);
  ws.accept(req, ec);
  if (ec) {
    log("serve: " + c.peer + ": websocket handshake failed: " + ec.message());
    return;
  }
  ++n_clients;
  c.deadline = 0;
  log("serve: client " + c.peer + " connected (" + std::to_string(pool.in_use()) + " of " + std::to_string(pool.size()) +
      " sessions in use)");
  serve_websocket(c, ws, *session);
}

void OpenpiServer::Impl::fail(Connection& c, websocket::stream<tcp::socket&>& ws, const std::string& what) {
  ++n_errors;
  const std::string text = excerpt(what, 4000);  // ASCII only: a text frame must be valid UTF-8
  log("serve: client " + c.peer + ": error: " + text + " (closing with 1011)");
  c.deadline = after_ns(opt.close_timeout_s);
  beast::error_code ec;
  ws.text(true);
  ws.write(asio::buffer(text), ec);
  if (!ec) ws.close(websocket::close_reason(websocket::close_code::internal_error, kCloseReason), ec);
}

void OpenpiServer::Impl::serve_websocket(Connection& c, websocket::stream<tcp::socket&>& ws, Session& session) {
  OpenpiExchange ex;
  beast::error_code ec;
  const std::span<const char> meta = ex.metadata(session, opt.limits);
  ws.binary(true);
  ws.write(asio::buffer(meta.data(), meta.size()), ec);
  if (ec) return;
  std::vector<uint8_t> msg;
  double prev_total_ms = -1;
  const size_t limit = opt.limits.max_bytes;
  for (;;) {
    if (opt.idle_timeout_s > 0) c.deadline = after_ns(opt.idle_timeout_s);
    const auto t_wait = Clock::now();
    size_t total = 0;
    bool too_big = false, text = false;
    do {
      if (total == limit) {
        too_big = true;
        break;
      }
      if (msg.size() == total) msg.resize(std::min(limit, std::max<size_t>(2 * total, size_t{64} << 10)));
      total += ws.read_some(asio::buffer(msg.data() + total, msg.size() - total), ec);
      if (ec) break;
      if (ws.got_text()) {
        text = true;
        break;
      }
    } while (!ws.is_message_done());
    c.deadline = 0;
    if (ec) {
      if (ec == websocket::error::closed) log("serve: client " + c.peer + " disconnected");
      else if (!stopping) log("serve: client " + c.peer + ": connection lost (" + ec.message() + ")");
      return;
    }
    if (text) {
      fail(c, ws, "observation: a text frame; the openpi protocol sends observations as binary msgpack frames");
      return;
    }
    if (too_big) {
      fail(c, ws, "observation: message larger than the limit of " + std::to_string(limit) + " bytes");
      return;
    }
    std::string error;
    std::span<const char> out;
    try {
      out = ex.respond(session, {msg.data(), total}, opt.limits, prev_total_ms);
    } catch (const Error& e) {
      error = e.what();
    } catch (const std::bad_alloc&) {
      error = "out of memory while handling the observation";
    } catch (const std::exception& e) {
      error = std::string("internal error: ") + e.what();
    }
    if (!error.empty()) {
      fail(c, ws, error);
      return;
    }
    ws.binary(true);
    ws.write(asio::buffer(out.data(), out.size()), ec);
    if (ec) {
      if (!stopping) log("serve: client " + c.peer + ": connection lost (" + ec.message() + ")");
      return;
    }
    ++n_requests;
    server_lat.add(ex.last_server_ms());
    policy_lat.add(session.info().step_ms);
    prev_total_ms = ms_since(t_wait);
  }
}

}  // namespace evla::serve
