#include "tools/evla/checked_options.h"

#include <charconv>
#include <cmath>
#include <cstdint>
#include <string>

#include "core/checked_input.h"
#include "core/error.h"
#include "core/output_file.h"

namespace evla::tool {

namespace {

// CLI11 names an option's value type INT, UINT or FLOAT (for vectors too).
CLI::Validator number_check(const std::string& type) {
  return CLI::Validator(
      [type](std::string& s) -> std::string {
        if (type == "FLOAT") {
          double v = 0;
          // Finite and within float range: a float option must not turn into inf.
          if (!try_parse_float(s, v) || std::fabs(v) > 3.4e38)
            return "'" + excerpt(s) + "' is not a finite decimal number";
          return "";
        }
        // CLI11 converts with base 0: the canonical decimal form keeps "010" at 10, not octal 8.
        if (type == "UINT") {
          uint64_t u = 0;
          const auto r = std::from_chars(s.data(), s.data() + s.size(), u, 10);
          if (s.empty() || r.ec != std::errc() || r.ptr != s.data() + s.size())
            return "'" + excerpt(s) + "' is not a non-negative decimal integer (or out of range)";
          s = std::to_string(u);
          return "";
        }
        int64_t v = 0;
        if (!try_parse_int(s, v)) return "'" + excerpt(s) + "' is not a decimal integer (or out of range)";
        s = std::to_string(v);
        return "";
      },
      "", "checked " + type);
}

}  // namespace

void check_numeric_options(CLI::App& app) {
  for (CLI::Option* o : app.get_options()) {
    const std::string t = o->get_type_name();
    if (t == "INT" || t == "UINT" || t == "FLOAT") o->transform(number_check(t));
  }
  for (CLI::App* sub : app.get_subcommands([](CLI::App*) { return true; })) check_numeric_options(*sub);
}

void check_output_path(const std::string& flag, const std::string& path) {
  if (path.empty()) return;
  const std::string why = output_path_problem(path);
  if (!why.empty()) throw Error(flag + " '" + path + "': cannot write there: " + why);
}

}  // namespace evla::tool
