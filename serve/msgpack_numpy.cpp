#include "serve/msgpack_numpy.h"

#include <bit>
#include <cstring>
#include <nlohmann/json.hpp>

#include "core/error.h"

namespace evla::serve {

static_assert(std::endian::native == std::endian::little, "msgpack-numpy data is read as little-endian");

namespace {

struct DTypeInfo {
  DType type;
  const char* name;
  int size;
};
constexpr DTypeInfo kDTypes[] = {{DType::Bool, "|b1", 1}, {DType::U8, "|u1", 1},  {DType::I8, "|i1", 1},
                                 {DType::I32, "<i4", 4},  {DType::I64, "<i8", 8}, {DType::F32, "<f4", 4},
                                 {DType::F64, "<f8", 8}};

[[noreturn]] void fail(std::string_view field, const std::string& msg) {
  throw Error(excerpt(field, 160) + ": " + msg);
}

template <class T>
T load(const uint8_t* p) {
  T v;
  std::memcpy(&v, p, sizeof(T));
  return v;
}

}  // namespace

const char* dtype_name(DType t) {
  for (const DTypeInfo& d : kDTypes)
    if (d.type == t) return d.name;
  return "?";
}

int dtype_size(DType t) {
  for (const DTypeInfo& d : kDTypes)
    if (d.type == t) return d.size;
  return 1;
}

std::string known_dtypes() {
  std::string s;
  for (const DTypeInfo& d : kDTypes) s += (s.empty() ? "" : ", ") + std::string(d.name);
  return s;
}

bool parse_dtype(std::string_view name, DType& out) {
  for (const DTypeInfo& d : kDTypes)
    if (name == d.name) {
      out = d.type;
      return true;
    }
  return false;
}

int64_t NdArray::count() const {
  int64_t n = 1;
  for (int i = 0; i < rank; ++i) n *= shape[i];
  return n;
}

double NdArray::value(int64_t i) const {
  const uint8_t* p = data.data() + i * dtype_size(dtype);
  switch (dtype) {
    case DType::Bool: return *p ? 1.0 : 0.0;
    case DType::U8: return *p;
    case DType::I8: return static_cast<int8_t>(*p);
    case DType::I32: return load<int32_t>(p);
    case DType::I64: return static_cast<double>(load<int64_t>(p));
    case DType::F32: return load<float>(p);
    case DType::F64: return load<double>(p);
  }
  return 0;
}

std::string NdArray::shape_text() const {
  std::string s = "[";
  for (int i = 0; i < rank; ++i) s += (i ? ", " : "") + std::to_string(shape[i]);
  return s + "]";
}

bool is_ndarray(const MsgDocument& doc, uint32_t i) {
  return doc.node(i).type == MsgType::Map && doc.find(i, "__ndarray__", "array") != MsgDocument::kNone;
}

void decode_shape_and_data(const MsgDocument& doc, uint32_t shape, uint32_t data, int max_rank, std::string_view field,
                           NdArray& a) {
  const MsgNode& s = doc.node(shape);
  if (s.type != MsgType::Array) fail(field, "array shape must be a list of integers, got " + describe(doc, shape));
  if (s.count > static_cast<uint32_t>(max_rank))
    fail(field, "array of rank " + std::to_string(s.count) + ", more than the limit of " + std::to_string(max_rank));
  a.rank = static_cast<int>(s.count);
  int64_t bytes = dtype_size(a.dtype);
  uint32_t d = doc.first_child(shape);
  for (int k = 0; k < a.rank; ++k, d = doc.next(d)) {
    const MsgNode& e = doc.node(d);
    if (e.type != MsgType::UInt || e.v.u > (uint64_t{1} << 40))
      fail(field, "shape[" + std::to_string(k) + "] must be a non-negative integer (at most 2^40), got " + describe(doc, d));
    a.shape[k] = static_cast<int64_t>(e.v.u);
    if (!checked_mul(bytes, a.shape[k], bytes)) {
      a.rank = k + 1;  // the dimensions read so far
      fail(field, "shape " + a.shape_text() + "... overflows");
    }
  }
  if (doc.node(data).type != MsgType::Bin) fail(field, "array data must be binary (bytes), got " + describe(doc, data));
  const uint64_t have = doc.node(data).count;
  if (static_cast<uint64_t>(bytes) != have) {
    const std::string what = have < static_cast<uint64_t>(bytes) ? " (truncated)" : " (too many bytes)";
    fail(field, "shape " + a.shape_text() + " of " + dtype_name(a.dtype) + " needs " + std::to_string(bytes) +
                    " bytes, data has " + std::to_string(have) + what);
  }
  a.data = {reinterpret_cast<const uint8_t*>(doc.node(data).v.p), static_cast<size_t>(have)};
}

NdArray decode_ndarray(const MsgDocument& doc, uint32_t i, std::string_view field) {
  const MsgNode& m = doc.node(i);
  if (m.type != MsgType::Map)
    fail(field, "expected a msgpack-numpy array (a map with __ndarray__, data, dtype, shape), got " + describe(doc, i));
  const uint32_t flag = doc.find(i, "__ndarray__", field);
  if (flag == MsgDocument::kNone)
    fail(field, "expected a msgpack-numpy array, got a map without the key __ndarray__");
  if (doc.node(flag).type != MsgType::Bool || !doc.node(flag).v.b)
    fail(field, "__ndarray__ must be true, got " + describe(doc, flag));
  const uint32_t data = doc.find(i, "data", field);
  const uint32_t dtype = doc.find(i, "dtype", field);
  const uint32_t shape = doc.find(i, "shape", field);
  if (data == MsgDocument::kNone) fail(field, "array without the key 'data'");
  if (dtype == MsgDocument::kNone) fail(field, "array without the key 'dtype'");
  if (shape == MsgDocument::kNone) fail(field, "array without the key 'shape'");
  if (doc.node(data).type != MsgType::Bin) fail(field, "array data must be binary (bytes), got " + describe(doc, data));
  const MsgType dt = doc.node(dtype).type;
  if (dt != MsgType::Str && dt != MsgType::Bin) fail(field, "array dtype must be a string, got " + describe(doc, dtype));
  const std::string_view name = doc.bytes(dtype);

  NdArray a;
  if (!parse_dtype(name, a.dtype)) {
    if (!name.empty() && name[0] == '>')
      fail(field, "dtype '" + excerpt(name) + "' is big-endian; send little-endian ('<') data");
    fail(field, "dtype '" + excerpt(name) + "' is not supported (known: " + known_dtypes() + ")");
  }

  decode_shape_and_data(doc, shape, data, kMaxArrayRank, field, a);
  return a;
}

uint32_t unwrap_scalar(const MsgDocument& doc, uint32_t i) {
  if (doc.node(i).type != MsgType::Map) return i;
  if (doc.find(i, "__npgeneric__", "numpy scalar") == MsgDocument::kNone) return i;
  const uint32_t data = doc.find(i, "data", "numpy scalar");
  return data == MsgDocument::kNone ? i : data;
}

void pack_str(Packer& pk, std::string_view s) {
  pk.pack_str(static_cast<uint32_t>(s.size()));
  pk.pack_str_body(s.data(), static_cast<uint32_t>(s.size()));
}

namespace {
void pack_bin_key(Packer& pk, std::string_view s) {
  pk.pack_bin(static_cast<uint32_t>(s.size()));
  pk.pack_bin_body(s.data(), static_cast<uint32_t>(s.size()));
}
}  // namespace

void pack_ndarray(Packer& pk, DType dtype, const void* data, std::span<const int64_t> shape) {
  int64_t n = 1;
  for (int64_t d : shape) n *= d;
  pk.pack_map(4);
  pack_bin_key(pk, "__ndarray__");
  pk.pack_true();
  pack_bin_key(pk, "data");
  const auto bytes = static_cast<uint32_t>(n * dtype_size(dtype));
  pk.pack_bin(bytes);
  pk.pack_bin_body(static_cast<const char*>(data), bytes);
  pack_bin_key(pk, "dtype");
  pack_str(pk, dtype_name(dtype));
  pack_bin_key(pk, "shape");
  pk.pack_array(static_cast<uint32_t>(shape.size()));
  for (int64_t d : shape) pk.pack_uint64(static_cast<uint64_t>(d));
}

nlohmann::json msgpack_to_json(const MsgDocument& doc, uint32_t i) {
  const MsgNode& n = doc.node(i);
  switch (n.type) {
    case MsgType::Bool: return n.v.b;
    case MsgType::UInt: return n.v.u;
    case MsgType::Int: return n.v.i;
    case MsgType::Float: return n.v.f;
    case MsgType::Str: return std::string(doc.bytes(i));
    case MsgType::Array: {
      nlohmann::json a = nlohmann::json::array();
      for (uint32_t k = 0, c = doc.first_child(i); k < n.count; ++k, c = doc.next(c)) a.push_back(msgpack_to_json(doc, c));
      return a;
    }
    case MsgType::Map: {
      nlohmann::json o = nlohmann::json::object();
      for (uint32_t k = 0, c = doc.first_child(i); k < n.count; ++k) {
        const uint32_t v = doc.next(c);
        if (doc.node(c).type == MsgType::Str || doc.node(c).type == MsgType::Bin)
          o[std::string(doc.bytes(c))] = msgpack_to_json(doc, v);
        c = doc.next(v);
      }
      return o;
    }
    default: return nullptr;
  }
}

void pack_json(Packer& pk, const nlohmann::json& v) {
  switch (v.type()) {
    case nlohmann::json::value_t::object:
      pk.pack_map(static_cast<uint32_t>(v.size()));
      for (auto it = v.begin(); it != v.end(); ++it) {
        pack_str(pk, it.key());
        pack_json(pk, it.value());
      }
      break;
    case nlohmann::json::value_t::array:
      pk.pack_array(static_cast<uint32_t>(v.size()));
      for (const auto& e : v) pack_json(pk, e);
      break;
    case nlohmann::json::value_t::string: pack_str(pk, v.get_ref<const std::string&>()); break;
    case nlohmann::json::value_t::boolean: v.get<bool>() ? pk.pack_true() : pk.pack_false(); break;
    case nlohmann::json::value_t::number_integer: pk.pack_int64(v.get<int64_t>()); break;
    case nlohmann::json::value_t::number_unsigned: pk.pack_uint64(v.get<uint64_t>()); break;
    case nlohmann::json::value_t::number_float: pk.pack_double(v.get<double>()); break;
    default: pk.pack_nil(); break;
  }
}

}  // namespace evla::serve
