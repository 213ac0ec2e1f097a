// The serve tests' clients: serve::WebsocketClient with the handshake's outcome as members, and
// one plain HTTP request; every operation has a timeout, so a silent server fails a check.
#pragma once
#include <chrono>
#include <string>

#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>

#include "serve/beast_timeout.h"
#include "serve/websocket_client.h"

namespace evla::test {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace http = beast::http;
namespace websocket = beast::websocket;
using tcp = asio::ip::tcp;

using Frame = serve::WsFrame;
using serve::beast_timeout::run_op;

// serve::WebsocketClient to 127.0.0.1:port, with the handshake's outcome as members.
class WsClient : public serve::WebsocketClient {
 public:
  explicit WsClient(int port, const std::string& api_key = "")
      : WebsocketClient("127.0.0.1", port, api_key),
        status(WebsocketClient::status()),
        body(WebsocketClient::body()),
        error(WebsocketClient::error()) {}
  Frame recv(double timeout_s = 20) { return WebsocketClient::recv(timeout_s); }
  // Sends the observation and returns the response (Binary) or what came instead.
  Frame infer(const std::string& bytes) { return exchange(bytes.data(), bytes.size()); }

  int status = 0;
  std::string body, error;
};

struct HttpReply {
  int status = 0;
  std::string body, error;
};

// One plain HTTP request to 127.0.0.1:port.
inline HttpReply http_request(int port, http::verb verb, const std::string& target) {
  asio::io_context ioc;
  tcp::socket s(ioc);
  HttpReply r;
  const tcp::endpoint ep(asio::ip::make_address("127.0.0.1"), static_cast<unsigned short>(port));
  beast::error_code ec = run_op(ioc, s, [&](auto h) { s.async_connect(ep, h); });
  http::request<http::empty_body> req{verb, target, 11};
  req.set(http::field::host, "127.0.0.1");
  if (!ec) ec = run_op(ioc, s, [&](auto h) { http::async_write(s, req, h); });
  beast::flat_buffer buf;
  http::response<http::string_body> res;
  if (!ec) ec = run_op(ioc, s, [&](auto h) { http::async_read(s, buf, res, h); });
  if (ec) {
    r.error = ec.message();
    return r;
  }
  r.status = res.result_int();
  r.body = res.body();
  return r;
}

}  // namespace evla::test
