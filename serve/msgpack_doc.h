// A bounded, non-recursive msgpack reader: one message parsed into a flat pre-order list of
// nodes. Strings and binaries are views into the message bytes (no copy), so the bytes must
// outlive the document. Limits (message size, nesting depth, value count) are checked while
// parsing, before anything is built from the input (docs/SERVE.md, "Limits").
#pragma once
#include <cstddef>
#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "core/checked_input.h"

namespace evla::serve {

enum class MsgType : uint8_t { Nil, Bool, UInt, Int, Float, Str, Bin, Ext, Array, Map };

struct MsgNode {
  MsgType type = MsgType::Nil;
  uint32_t count = 0;  // Array: items; Map: key/value pairs; Str, Bin, Ext: bytes
  uint32_t end = 0;    // index one past this node's subtree (its next sibling)
  union {
    bool b;
    uint64_t u;     // UInt: a non-negative integer
    int64_t i;      // Int: a negative integer
    double f;       // Float: float32 or float64, exactly
    const char* p;  // Str, Bin, Ext: the bytes, inside the message
  } v{};
};

struct MsgLimits {
  size_t max_bytes = size_t{16} << 20;  // a whole message
  int max_depth = kMaxJsonDepth;        // the project's one nesting limit (core/checked_input.h)
  uint32_t max_values = 1u << 16;       // msgpack values of all kinds in one message
};

class MsgDocument {
 public:
  static constexpr uint32_t kNone = UINT32_MAX;

  // Parses exactly one msgpack value that spans all of `bytes`. Throws evla::Error starting
  // with "msgpack: " (empty, truncated, malformed, trailing bytes, over a limit). The node
  // buffer and the parser (made at the first call) are kept: a parse allocates nothing once
  // they have grown to the largest message's size.
  void parse(std::span<const uint8_t> bytes, const MsgLimits& limits = {});
  MsgDocument();
  ~MsgDocument();
  MsgDocument(MsgDocument&&) noexcept;
  MsgDocument& operator=(MsgDocument&&) noexcept;

  const MsgNode& node(uint32_t i) const { return nodes_[i]; }
  uint32_t size() const { return static_cast<uint32_t>(nodes_.size()); }
  // The bytes of a Str, Bin or Ext node.
  std::string_view bytes(uint32_t i) const { return {nodes_[i].v.p, nodes_[i].count}; }
  // Children: the first is i + 1, each next one starts at the previous one's end. In a map they
  // alternate key, value.
  uint32_t first_child(uint32_t i) const { return i + 1; }
  uint32_t next(uint32_t i) const { return nodes_[i].end; }
  // The value stored under `key` (a Str or Bin key) in map node `map`, or kNone. A key present
  // twice is an Error naming it and `where`.
  uint32_t find(uint32_t map, std::string_view key, std::string_view where) const;

 private:
  struct Parser;
  std::vector<MsgNode> nodes_;
  std::vector<uint32_t> open_;  // parse scratch: the containers being filled
  std::unique_ptr<Parser> parser_;
};

// "a map", "a string 'abc'", "the integer 3", ...: a node described for error messages (bounded).
std::string describe(const MsgDocument& doc, uint32_t i);
const char* type_name(MsgType t);
// A double as "%.9g" (1e+300, 0.25, nan).
std::string format_number(double v);

}  // namespace evla::serve
