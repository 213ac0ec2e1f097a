// One asynchronous Asio operation run with a deadline: what makes the blocking clients (the
// websocket client, the serve tests' raw sockets) fail instead of hanging on a silent peer.
#pragma once
#include <chrono>
#include <cstdint>

#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core/error.hpp>

namespace evla::serve::beast_timeout {

// Starts the operation (start(handler)) and runs `ioc` for at most `timeout_s`; on timeout closes
// `sock`, lets the cancelled handler run, and returns asio::error::timed_out.
template <class Start>
boost::beast::error_code run_op(boost::asio::io_context& ioc, boost::asio::ip::tcp::socket& sock, Start&& start,
                                double timeout_s = 20) {
  boost::beast::error_code result;
  bool done = false;
  start([&](boost::beast::error_code ec, auto&&...) {
    result = ec;
    done = true;
  });
  ioc.restart();
  ioc.run_for(std::chrono::milliseconds(static_cast<int64_t>(timeout_s * 1000)));
  if (!done) {
    boost::beast::error_code ignored;
    sock.close(ignored);
    ioc.restart();
    ioc.run();
    return boost::asio::error::timed_out;
  }
  return result;
}

}  // namespace evla::serve::beast_timeout
