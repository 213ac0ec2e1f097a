#include "core/checked_input.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstring>
#include <limits>
#include <nlohmann/json.hpp>
#include <sstream>

#include "core/error.h"
#include "core/json_depth.h"
#include "core/number_parse.h"

namespace evla {

void check_json_depth(std::string_view text, const std::string& source, int max_depth) {
  const size_t at = json_depth_exceeded(text, max_depth);
  if (at != std::string_view::npos)
    throw Error(source + ": JSON nested deeper than " + std::to_string(max_depth) +
                " levels (at byte " + std::to_string(at) + ")");
}

std::string excerpt(std::string_view s, size_t max_bytes) {
  std::string r;
  const size_t n = std::min(s.size(), max_bytes);
  r.reserve(n + 24);
  static const char* hex = "0123456789abcdef";
  for (size_t i = 0; i < n; ++i) {
    const auto c = static_cast<unsigned char>(s[i]);
    if (c < 0x20 || c >= 0x7f || c == '\\') {
      if (c == '\\') {
        r += "\\\\";
      } else {
        r += "\\x";
        r += hex[c >> 4];
        r += hex[c & 15];
      }
    } else {
      r += static_cast<char>(c);
    }
  }
  if (s.size() > max_bytes) r += "... (" + std::to_string(s.size()) + " bytes)";
  return r;
}

namespace {
void json_brief(const nlohmann::json& v, std::string& out, size_t max_bytes) {
  if (out.size() > max_bytes) return;
  if (v.is_object() || v.is_array()) {
    const bool obj = v.is_object();
    out += obj ? '{' : '[';
    bool first = true;
    for (auto it = v.begin(); it != v.end() && out.size() <= max_bytes; ++it) {
      if (!first) out += ',';
      first = false;
      if (obj) out += '"' + excerpt(it.key(), max_bytes) + "\":";
      json_brief(*it, out, max_bytes);  // depth is bounded by check_json_depth
    }
    out += obj ? '}' : ']';
  } else if (v.is_string()) {
    out += '"' + excerpt(v.get_ref<const std::string&>(), max_bytes) + '"';
  } else {
    out += v.dump();
  }
}
}  // namespace

std::string json_excerpt(const nlohmann::json& v, size_t max_bytes) {
  std::string out;
  json_brief(v, out, max_bytes);
  if (out.size() > max_bytes) out = out.substr(0, max_bytes > 3 ? max_bytes - 3 : 0) + "...";
  return out;
}

namespace {
std::string num_str(double v) {
  std::ostringstream o;
  o << v;
  return o.str();
}
}  // namespace

int64_t parse_int(std::string_view s, const std::string& what, int64_t lo, int64_t hi) {
  int64_t v = 0;
  if (!try_parse_int(s, v)) {
    // Tell a too-large integer from a malformed one.
    bool digits = !s.empty();
    for (size_t i = 0; i < s.size(); ++i)
      digits = digits && ((s[i] >= '0' && s[i] <= '9') || (i == 0 && s[i] == '-' && s.size() > 1));
    if (digits)
      throw Error(what + ": '" + excerpt(s) + "' is out of range (must be in [" + std::to_string(lo) +
                  ", " + std::to_string(hi) + "])");
    throw Error(what + ": '" + excerpt(s) + "' is not an integer");
  }
  if (v < lo || v > hi)
    throw Error(what + ": " + std::to_string(v) + " must be in [" + std::to_string(lo) + ", " +
                std::to_string(hi) + "]");
  return v;
}

double parse_float(std::string_view s, const std::string& what, double lo, double hi) {
  double v = 0;
  if (!try_parse_float(s, v)) throw Error(what + ": '" + excerpt(s) + "' is not a finite number");
  if (!(v >= lo && v <= hi))
    throw Error(what + ": " + excerpt(s) + " must be in [" + num_str(lo) + ", " + num_str(hi) + "]");
  return v;
}

bool checked_mul(int64_t a, int64_t b, int64_t& out) {
  if (a < 0 || b < 0) return false;
  return !__builtin_mul_overflow(a, b, &out);
}

std::string read_regular_file(const std::string& path, const std::string& what, size_t max_bytes) {
  // O_NONBLOCK: opening a FIFO must not wait for a writer; the mode check below refuses it.
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK);
  if (fd < 0) throw Error(path + ": cannot open the " + what + ": " + std::strerror(errno));
  struct stat sb {};
  if (::fstat(fd, &sb) != 0) {
    const std::string e = std::strerror(errno);
    ::close(fd);
    throw Error(path + ": cannot stat the " + what + ": " + e);
  }
  if (!S_ISREG(sb.st_mode)) {
    ::close(fd);
    throw Error(path + ": the " + what + " is not a regular file");
  }
  if (static_cast<uint64_t>(sb.st_size) > max_bytes) {
    ::close(fd);
    throw Error(path + ": the " + what + " is " + std::to_string(sb.st_size) +
                " bytes, more than the limit " + std::to_string(max_bytes));
  }
  std::string out;
  out.resize(static_cast<size_t>(sb.st_size));
  size_t got = 0;
  // Read at most the cap plus one byte, in case the file grew after fstat.
  while (true) {
    if (got == out.size()) {
      if (out.size() > max_bytes) break;
      out.resize(std::min(max_bytes + 1, out.size() + 4096));
    }
    const ssize_t r = ::read(fd, out.data() + got, out.size() - got);
    if (r < 0) {
      if (errno == EINTR) continue;
      const std::string e = std::strerror(errno);
      ::close(fd);
      throw Error(path + ": cannot read the " + what + ": " + e);
    }
    if (r == 0) break;
    got += static_cast<size_t>(r);
  }
  ::close(fd);
  out.resize(got);
  if (got > max_bytes)
    throw Error(path + ": the " + what + " is more than the limit of " + std::to_string(max_bytes) +
                " bytes");
  return out;
}

}  // namespace evla
