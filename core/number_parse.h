// The checked number parser's core, header-only so that every library (the simulator and the
// Vulkan backend, which do not link the runtime) parses numbers from flags, specs and the
// environment the same way; core/checked_input.h adds range checks and errors naming the
// field. Whole string only: no leading or trailing spaces, no '+', no base prefix or hex float.
#pragma once
#include <charconv>
#include <cmath>
#include <cstdint>
#include <string_view>
#include <system_error>

namespace evla {

// A decimal integer that fits int64 ("-12", not "1e3", "0x10" or " 5"); false otherwise.
inline bool try_parse_int(std::string_view s, int64_t& out) {
  if (s.empty()) return false;
  int64_t v = 0;
  const auto r = std::from_chars(s.data(), s.data() + s.size(), v, 10);
  if (r.ec != std::errc() || r.ptr != s.data() + s.size()) return false;
  out = v;
  return true;
}

// A finite decimal number ("-2.5e-3"; not "nan", "inf", "1e400", "0x1p3" or "0.5abc").
inline bool try_parse_float(std::string_view s, double& out) {
  if (s.empty() || s[0] == '+') return false;
  for (char ch : s)
    if (!((ch >= '0' && ch <= '9') || ch == '.' || ch == 'e' || ch == 'E' || ch == '-' || ch == '+'))
      return false;
  double v = 0;
  const auto r = std::from_chars(s.data(), s.data() + s.size(), v, std::chars_format::general);
  if (r.ec != std::errc() || r.ptr != s.data() + s.size() || !std::isfinite(v)) return false;
  out = v;
  return true;
}

}  // namespace evla
