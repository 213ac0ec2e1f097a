// Guards for input from files and the command line (docs/ROBUSTNESS.md, "Hostile input"): one
// checked number parser for every attribute, flag and spec; a nesting limit applied before any
// JSON is parsed; bounded, printable excerpts of untrusted text in error messages; regular files
// only, read with a size cap.
#pragma once
#include <cstddef>
#include <cstdint>
#include <string>
#include <string_view>

#include <nlohmann/json_fwd.hpp>

#include "core/number_parse.h"

namespace evla {

// Deepest JSON nesting accepted anywhere (the formats need at most 3 levels).
constexpr int kMaxJsonDepth = 64;

// Throws Error("<source>: JSON nested deeper than 64 levels (at byte N)") when the text opens more
// than `max_depth` arrays/objects at once. Brackets inside strings do not count. Linear time, no
// recursion: run it before handing the text to a parser whose later uses (dump, copy) recurse.
void check_json_depth(std::string_view text, const std::string& source,
                      int max_depth = kMaxJsonDepth);

// At most `max_bytes` of `s`, with control and non-ASCII bytes written as \xNN (an ANSI escape in
// a file name or instruction is never sent to the terminal raw), and "... (N bytes)" when cut.
std::string excerpt(std::string_view s, size_t max_bytes = 80);

// A JSON value serialised to at most about `max_bytes` (strings and keys through excerpt), for
// error messages: never the whole of an unbounded value.
std::string json_excerpt(const nlohmann::json& v, size_t max_bytes = 40);

// The whole string as a decimal integer in [lo, hi]: no sign other than a leading '-', no
// leading spaces, no base prefix, no trailing characters. Errors name `what` (the attribute,
// flag or field) and the value: "<what>: '<s>' is not an integer", "... must be in [lo, hi]".
int64_t parse_int(std::string_view s, const std::string& what, int64_t lo, int64_t hi);
// The whole string as a finite decimal number in [lo, hi] (no nan, inf, hex floats).
double parse_float(std::string_view s, const std::string& what, double lo, double hi);
// try_parse_int / try_parse_float: the same rules without a throw (core/number_parse.h).

// a * b when it fits in int64 and both are >= 0; otherwise false.
bool checked_mul(int64_t a, int64_t b, int64_t& out);

// Reads a whole file that must be a regular file (not a FIFO, device or directory; a symlink to
// one is followed and then refused) of at most `max_bytes`. `what` names it in errors:
// "<path>: <what> is not a regular file", "... is N bytes, more than the limit M".
std::string read_regular_file(const std::string& path, const std::string& what, size_t max_bytes);

// Size caps of the text files a model directory holds.
constexpr size_t kMaxConfigBytes = size_t{1} << 24;  // config.json: 16 MiB
constexpr size_t kMaxVocabBytes = size_t{1} << 26;   // vocab.txt: 64 MiB

}  // namespace evla
