#include "serve/websocket_client.h"

#include <chrono>

#include <boost/asio/connect.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>

#include "serve/beast_timeout.h"

namespace evla::serve {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace http = beast::http;
namespace websocket = beast::websocket;
using tcp = asio::ip::tcp;
using beast_timeout::run_op;


struct WebsocketClient::Impl {
  asio::io_context ioc;
  websocket::stream<tcp::socket> ws{ioc};
  websocket::response_type res;
  beast::flat_buffer buf;
  WsFrame frame;
  double timeout_s = 20;
  int status = 0;
  std::string body, error;
  tcp::socket& sock() { return ws.next_layer(); }
};

WebsocketClient::WebsocketClient(const std::string& host, int port, const std::string& api_key, double timeout_s,
                                 const std::string& target)
    : impl_(std::make_unique<Impl>()) {
  Impl& m = *impl_;
  m.timeout_s = timeout_s;
  tcp::resolver resolver(m.ioc);
  beast::error_code ec;
  const auto endpoints = resolver.resolve(host, std::to_string(port), ec);
  if (ec) {
    m.error = "resolve " + host + ": " + ec.message();
    return;
  }
  ec = run_op(m.ioc, m.sock(), [&](auto h) { asio::async_connect(m.sock(), endpoints, h); }, timeout_s);
  if (ec) {
    m.error = "connect to " + host + ":" + std::to_string(port) + ": " + ec.message();
    return;
  }
  m.sock().set_option(tcp::no_delay(true), ec);
  m.ws.read_message_max(size_t{64} << 20);
  if (!api_key.empty())
    m.ws.set_option(websocket::stream_base::decorator(
        [api_key](websocket::request_type& r) { r.set(http::field::authorization, "Api-Key " + api_key); }));
  ec = run_op(m.ioc, m.sock(), [&](auto h) { m.ws.async_handshake(m.res, host, target, h); }, timeout_s);
  m.status = m.res.result_int();
  m.body = m.res.body();
  if (ec) m.error = "websocket handshake with " + host + ":" + std::to_string(port) + ": " + ec.message();
}

WebsocketClient::~WebsocketClient() = default;

bool WebsocketClient::open() const { return impl_->error.empty() && impl_->status == 101; }
int WebsocketClient::status() const { return impl_->status; }
const std::string& WebsocketClient::body() const { return impl_->body; }
const std::string& WebsocketClient::error() const { return impl_->error; }

const WsFrame& WebsocketClient::recv(double timeout_s) {
  Impl& m = *impl_;
  m.buf.clear();
  const beast::error_code ec = run_op(
      m.ioc, m.sock(), [&](auto h) { m.ws.async_read(m.buf, h); }, timeout_s < 0 ? m.timeout_s : timeout_s);
  WsFrame& f = m.frame;
  f.close_code = 0;
  f.timed_out = false;
  if (ec == websocket::error::closed) {
    f.kind = WsFrame::Closed;
    f.close_code = m.ws.reason().code;
    f.data.assign(m.ws.reason().reason.data(), m.ws.reason().reason.size());
  } else if (ec) {
    f.kind = WsFrame::Failed;
    f.data = ec.message();
    f.timed_out = ec == asio::error::timed_out;
  } else {
    f.kind = m.ws.got_text() ? WsFrame::Text : WsFrame::Binary;
    const auto bytes = m.buf.data();
    f.data.assign(static_cast<const char*>(bytes.data()), bytes.size());
  }
  return f;
}

bool WebsocketClient::send(const void* data, size_t bytes, bool text) {
  Impl& m = *impl_;
  m.ws.text(text);
  const beast::error_code ec = run_op(
      m.ioc, m.sock(), [&](auto h) { m.ws.async_write(asio::buffer(data, bytes), h); }, m.timeout_s);
  return !ec;
}

const WsFrame& WebsocketClient::exchange(const void* data, size_t bytes) {
  if (!send(data, bytes)) {
    WsFrame& f = impl_->frame;
    f = WsFrame{WsFrame::Failed, "send failed", 0, false};
    return f;
  }
  return recv();
}

void WebsocketClient::close() {
  Impl& m = *impl_;
  run_op(m.ioc, m.sock(), [&](auto h) { m.ws.async_close(websocket::close_code::normal, h); }, m.timeout_s);
}

}  // namespace evla::serve
