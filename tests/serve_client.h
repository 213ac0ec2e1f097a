// A websocket client for the serve tests (Boost.Beast): every operation has a timeout, so a
// server that stops answering fails a check instead of hanging the suite.
#pragma once
#include <chrono>
#include <string>

#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>

namespace evla::test {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace http = beast::http;
namespace websocket = beast::websocket;
using tcp = asio::ip::tcp;

struct Frame {
  enum Kind { Binary, Text, Closed, Failed } kind = Failed;
  std::string data;    // the message (Binary, Text) or the error (Failed)
  int close_code = 0;  // Closed: the server's close code
  bool timed_out = false;  // Failed: nothing came within the timeout
};

// Runs one asynchronous operation on `ioc` for at most `timeout_s`; on timeout closes `sock`
// and returns asio::error::timed_out.
template <class Start>
beast::error_code run_op(asio::io_context& ioc, tcp::socket& sock, Start&& start, double timeout_s = 20) {
  beast::error_code result;
  bool done = false;
  start([&](beast::error_code ec, auto&&...) {
    result = ec;
    done = true;
  });
  ioc.restart();
  ioc.run_for(std::chrono::milliseconds(static_cast<int64_t>(timeout_s * 1000)));
  if (!done) {
    beast::error_code ignored;
    sock.close(ignored);
    ioc.restart();
    ioc.run();
    return asio::error::timed_out;
  }
  return result;
}

class WsClient {
 public:
  // Connects to 127.0.0.1:port and runs the websocket handshake (with "Authorization: Api-Key
  // <key>" when api_key is not empty). status: 101 on success, else the server's HTTP status.
  explicit WsClient(int port, const std::string& api_key = "") : ws_(ioc_) {
    tcp::socket& s = ws_.next_layer();
    const tcp::endpoint ep(asio::ip::make_address("127.0.0.1"), static_cast<unsigned short>(port));
    beast::error_code ec = run_op(ioc_, s, [&](auto h) { s.async_connect(ep, h); });
    if (ec) {
      error = "connect: " + ec.message();
      return;
    }
    if (!api_key.empty())
      ws_.set_option(websocket::stream_base::decorator(
          [api_key](websocket::request_type& r) { r.set(http::field::authorization, "Api-Key " + api_key); }));
    ec = run_op(ioc_, s, [&](auto h) { ws_.async_handshake(res_, "127.0.0.1", "/", h); });
    status = res_.result_int();
    body = res_.body();
    if (ec) error = "handshake: " + ec.message();
  }
  bool open() const { return error.empty() && status == 101; }

  Frame recv(double timeout_s = 20) {
    beast::flat_buffer buf;
    const beast::error_code ec = run_op(ioc_, ws_.next_layer(), [&](auto h) { ws_.async_read(buf, h); }, timeout_s);
    Frame f;
    if (ec == websocket::error::closed) {
      f.kind = Frame::Closed;
      f.close_code = ws_.reason().code;
      f.data = std::string(ws_.reason().reason.data(), ws_.reason().reason.size());
    } else if (ec) {
      f.kind = Frame::Failed;
      f.data = ec.message();
      f.timed_out = ec == asio::error::timed_out;
    } else {
      f.kind = ws_.got_text() ? Frame::Text : Frame::Binary;
      f.data = beast::buffers_to_string(buf.data());
    }
    return f;
  }
  bool send(const std::string& bytes, bool text = false) {
    ws_.text(text);
    const beast::error_code ec =
        run_op(ioc_, ws_.next_layer(), [&](auto h) { ws_.async_write(asio::buffer(bytes), h); });
    return !ec;
  }
  // Sends the observation and returns the response (Binary) or what came instead.
  Frame infer(const std::string& bytes) {
    if (!send(bytes)) return Frame{Frame::Failed, "send failed", 0, false};
    return recv();
  }
  void close() {
    run_op(ioc_, ws_.next_layer(), [&](auto h) { ws_.async_close(websocket::close_code::normal, h); });
  }

  int status = 0;
  std::string body, error;

 private:
  asio::io_context ioc_;
  websocket::stream<tcp::socket> ws_;
  websocket::response_type res_;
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
