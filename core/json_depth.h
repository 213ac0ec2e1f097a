// Bracket-depth pre-scan of JSON text, header-only so that every library (the simulator's too)
// bounds nesting before it parses: nlohmann parses iteratively, but copying or dumping a value
// recurses once per level, and 100k levels overflow the stack.
#pragma once
#include <cstddef>
#include <string_view>

namespace evla {

// The byte offset at which the text opens its (max_depth + 1)-th nested array/object, or npos
// when it never nests deeper than max_depth. Brackets inside strings do not count. Linear time.
inline size_t json_depth_exceeded(std::string_view text, int max_depth) {
  int depth = 0;
  bool in_string = false, escaped = false;
  for (size_t i = 0; i < text.size(); ++i) {
    const char ch = text[i];
    if (in_string) {
      if (escaped)
        escaped = false;
      else if (ch == '\\')
        escaped = true;
      else if (ch == '"')
        in_string = false;
    } else if (ch == '"') {
      in_string = true;
    } else if (ch == '[' || ch == '{') {
      if (++depth > max_depth) return i;
    } else if ((ch == ']' || ch == '}') && depth > 0) {
      --depth;
    }
  }
  return std::string_view::npos;
}

}  // namespace evla
