#include "serve/remote_policy.h"

#include <cstdlib>

#include "core/error.h"
#include "serve/gr00t_client.h"
#include "serve/openpi_client.h"

namespace evla::serve {

double reply_number(const MsgDocument& doc, uint32_t map, std::string_view key) {
  const uint32_t v = map == MsgDocument::kNone ? MsgDocument::kNone : doc.find(map, key, "reply");
  if (v == MsgDocument::kNone) return 0;
  const MsgNode& n = doc.node(v);
  if (n.type == MsgType::Float) return n.v.f;
  if (n.type == MsgType::UInt) return double(n.v.u);
  if (n.type == MsgType::Int) return double(n.v.i);
  return 0;
}

bool parse_remote_url(const std::string& url, std::string& scheme, std::string& host, int& port) {
  const size_t sep = url.find("://");
  if (sep == std::string::npos || sep == 0) return false;
  scheme = url.substr(0, sep);
  std::string rest = url.substr(sep + 3);
  if (!rest.empty() && rest.back() == '/') rest.pop_back();
  size_t colon;
  if (!rest.empty() && rest[0] == '[') {
    const size_t close = rest.find(']');
    if (close == std::string::npos || close + 1 >= rest.size() || rest[close + 1] != ':') return false;
    host = rest.substr(1, close - 1);
    colon = close + 1;
  } else {
    colon = rest.rfind(':');
    if (colon == std::string::npos) return false;
    host = rest.substr(0, colon);
  }
  const std::string p = rest.substr(colon + 1);
  if (host.empty() || p.empty() || p.size() > 5 || p.find_first_not_of("0123456789") != std::string::npos) return false;
  port = std::atoi(p.c_str());
  return port >= 1 && port <= 65535;
}

std::unique_ptr<RemotePolicy> connect_remote(const std::string& url, const RemoteOptions& opt) {
  std::string scheme, host;
  int port = 0;
  if (!parse_remote_url(url, scheme, host, port) || (scheme != "ws" && scheme != "tcp"))
    throw Error("remote '" + excerpt(url, 200) +
                "': expected ws://HOST:PORT (evla serve --protocol openpi) or tcp://HOST:PORT (--protocol gr00t)");
  if (scheme == "ws") return std::make_unique<OpenpiClient>(url, host, port, opt);
  return std::make_unique<Gr00tClient>(url, opt);
}

}  // namespace evla::serve
