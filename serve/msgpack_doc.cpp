#include "serve/msgpack_doc.h"

#include <cstdio>

#include <msgpack.hpp>

#include "core/error.h"

namespace evla::serve {

namespace {

// msgpack-c++'s parser drives this visitor (SAX style, an explicit stack, no recursion); the
// visitor appends nodes and enforces the limits. str / bin / ext pointers come straight from
// the input buffer. Returning true everywhere: errors are thrown.
class Builder {
 public:
  Builder(std::vector<MsgNode>& nodes, std::vector<uint32_t>& open) : nodes_(nodes), open_(open) {}
  // Before each message.
  void start(const MsgLimits& lim) {
    open_.clear();
    lim_ = &lim;
    error_ = nullptr;
    error_at_ = 0;
  }
  void init() {}  // msgpack's context calls it when it is reset

  bool visit_nil() {
    leaf(MsgType::Nil);
    return true;
  }
  bool visit_boolean(bool v) {
    leaf(MsgType::Bool).v.b = v;
    return true;
  }
  bool visit_positive_integer(uint64_t v) {
    leaf(MsgType::UInt).v.u = v;
    return true;
  }
  bool visit_negative_integer(int64_t v) {
    leaf(MsgType::Int).v.i = v;
    return true;
  }
  bool visit_float32(float v) {
    leaf(MsgType::Float).v.f = v;
    return true;
  }
  bool visit_float64(double v) {
    leaf(MsgType::Float).v.f = v;
    return true;
  }
  bool visit_str(const char* p, uint32_t n) { return bytes(MsgType::Str, p, n); }
  bool visit_bin(const char* p, uint32_t n) { return bytes(MsgType::Bin, p, n); }
  bool visit_ext(const char* p, uint32_t n) { return bytes(MsgType::Ext, p, n); }
  bool start_array(uint32_t n) { return open(MsgType::Array, n); }
  bool start_array_item() { return true; }
  bool end_array_item() { return true; }
  bool end_array() { return close(); }
  bool start_map(uint32_t n) { return open(MsgType::Map, n); }
  bool start_map_key() { return true; }
  bool end_map_key() { return true; }
  bool start_map_value() { return true; }
  bool end_map_value() { return true; }
  bool end_map() { return close(); }
  void parse_error(size_t /*parsed*/, size_t at) { error_ = "malformed"; error_at_ = at; }
  void insufficient_bytes(size_t /*parsed*/, size_t at) { error_ = "truncated"; error_at_ = at; }
  bool referenced() const { return false; }
  void set_referenced(bool) {}

  const char* error() const { return error_; }
  size_t error_at() const { return error_at_; }

 private:
  MsgNode& push(MsgType t) {
    if (nodes_.size() >= lim_->max_values)
      throw Error("msgpack: more than " + std::to_string(lim_->max_values) + " values in one message (the limit)");
    MsgNode& n = nodes_.emplace_back();
    n.type = t;
    n.end = static_cast<uint32_t>(nodes_.size());
    return n;
  }
  MsgNode& leaf(MsgType t) { return push(t); }
  bool bytes(MsgType t, const char* p, uint32_t n) {
    MsgNode& node = push(t);
    node.count = n;
    node.v.p = p;
    return true;
  }
  bool open(MsgType t, uint32_t n) {
    if (static_cast<int>(open_.size()) >= lim_->max_depth)
      throw Error("msgpack: nested deeper than " + std::to_string(lim_->max_depth) + " levels");
    push(t).count = n;
    open_.push_back(static_cast<uint32_t>(nodes_.size() - 1));
    return true;
  }
  bool close() {
    nodes_[open_.back()].end = static_cast<uint32_t>(nodes_.size());
    open_.pop_back();
    return true;
  }

  std::vector<MsgNode>& nodes_;
  std::vector<uint32_t>& open_;  // the containers being filled, outermost first
  const MsgLimits* lim_ = nullptr;
  const char* error_ = nullptr;
  size_t error_at_ = 0;
};

}  // namespace

struct MsgDocument::Parser {
  Parser(std::vector<MsgNode>& nodes, std::vector<uint32_t>& open) : builder(nodes, open), helper(builder) {}
  Builder builder;
  msgpack::detail::parse_helper<Builder> helper;
};

MsgDocument::MsgDocument() = default;
MsgDocument::~MsgDocument() = default;
MsgDocument::MsgDocument(MsgDocument&& o) noexcept
    : nodes_(std::move(o.nodes_)), open_(std::move(o.open_)) {}  // the parser refers to o's vectors
MsgDocument& MsgDocument::operator=(MsgDocument&& o) noexcept {
  nodes_ = std::move(o.nodes_);
  open_ = std::move(o.open_);
  parser_.reset();
  return *this;
}

void MsgDocument::parse(std::span<const uint8_t> bytes, const MsgLimits& limits) {
  nodes_.clear();
  if (bytes.empty()) throw Error("msgpack: empty message");
  if (bytes.size() > limits.max_bytes)
    throw Error("msgpack: message of " + std::to_string(bytes.size()) + " bytes, more than the limit of " +
                std::to_string(limits.max_bytes));
  if (!parser_) parser_ = std::make_unique<Parser>(nodes_, open_);
  Builder& b = parser_->builder;
  b.start(limits);
  parser_->helper.init();
  size_t off = 0;
  // msgpack::parse without its per-call parser (and that parser's stack allocation).
  const msgpack::parse_return ret = parser_->helper.execute(reinterpret_cast<const char*>(bytes.data()), bytes.size(), off);
  if (ret == msgpack::PARSE_CONTINUE) b.insufficient_bytes(off, off);
  const bool ok = ret == msgpack::PARSE_SUCCESS;
  if (!ok || b.error()) {
    nodes_.clear();
    const std::string what = b.error() ? b.error() : "malformed";
    if (what == "truncated")
      throw Error("msgpack: truncated message: " + std::to_string(bytes.size()) +
                  " bytes end inside a value (a value or its length runs past the end)");
    throw Error("msgpack: malformed message at byte " + std::to_string(b.error_at()) + " of " +
                std::to_string(bytes.size()));
  }
  if (off != bytes.size()) {
    nodes_.clear();
    throw Error("msgpack: " + std::to_string(bytes.size() - off) + " trailing bytes after the message's value (at byte " +
                std::to_string(off) + ")");
  }
}

uint32_t MsgDocument::find(uint32_t map, std::string_view key, std::string_view where) const {
  const MsgNode& m = nodes_[map];
  uint32_t found = kNone;
  uint32_t k = first_child(map);
  for (uint32_t pair = 0; pair < m.count; ++pair) {
    const uint32_t v = next(k);
    const MsgNode& kn = nodes_[k];
    if ((kn.type == MsgType::Str || kn.type == MsgType::Bin) && bytes(k) == key) {
      if (found != kNone)
        throw Error(std::string(excerpt(where, 160)) + ": key '" + excerpt(key) + "' appears twice");
      found = v;
    }
    k = next(v);
  }
  return found;
}

const char* type_name(MsgType t) {
  switch (t) {
    case MsgType::Nil: return "nil";
    case MsgType::Bool: return "a boolean";
    case MsgType::UInt:
    case MsgType::Int: return "an integer";
    case MsgType::Float: return "a float";
    case MsgType::Str: return "a string";
    case MsgType::Bin: return "binary data";
    case MsgType::Ext: return "an ext value";
    case MsgType::Array: return "an array";
    case MsgType::Map: return "a map";
  }
  return "?";
}

std::string format_number(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.9g", v);
  return buf;
}

std::string describe(const MsgDocument& doc, uint32_t i) {
  const MsgNode& n = doc.node(i);
  switch (n.type) {
    case MsgType::Bool: return n.v.b ? "the boolean true" : "the boolean false";
    case MsgType::UInt: return "the integer " + std::to_string(n.v.u);
    case MsgType::Int: return "the integer " + std::to_string(n.v.i);
    case MsgType::Float: return "the float " + format_number(n.v.f);
    case MsgType::Str: return "the string '" + excerpt(doc.bytes(i), 40) + "'";
    case MsgType::Bin: return "binary data of " + std::to_string(n.count) + " bytes";
    case MsgType::Array: return "an array of " + std::to_string(n.count) + " values";
    case MsgType::Map: return "a map of " + std::to_string(n.count) + " keys";
    default: return type_name(n.type);
  }
}

}  // namespace evla::serve
