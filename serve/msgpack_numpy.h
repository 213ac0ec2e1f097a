// openpi's msgpack-numpy arrays (openpi_client.msgpack_numpy): an array is a msgpack map
//   {"__ndarray__": true, "data": <bin: the raw C-order bytes>, "dtype": "<f4", "shape": [..]}
// and a numpy scalar {"__npgeneric__": true, "data": <value>, "dtype": ".."}. Python clients
// write these keys as bin (bytes), and openpi's decoder looks them up as bytes, so the encoder
// below writes bin keys; the decoder takes str or bin keys. Only plain data: nothing in the
// format can execute code (no pickle, no object dtype).
#pragma once
#include <array>
#include <cstdint>
#include <span>
#include <string>
#include <string_view>

#include <msgpack.hpp>
#include <nlohmann/json_fwd.hpp>

#include "serve/msgpack_doc.h"

namespace evla::serve {

// The dtypes the decoder knows (numpy's dtype.str); which ones a field accepts is the
// mapping's business (serve/mapping.h). Only little-endian and single-byte types.
enum class DType : uint8_t { Bool, U8, I8, I32, I64, F32, F64 };
const char* dtype_name(DType t);  // "|b1", "|u1", "|i1", "<i4", "<i8", "<f4", "<f8"
int dtype_size(DType t);
// The known dtype named `name` (numpy's dtype.str); false when it is none of them.
bool parse_dtype(std::string_view name, DType& out);
std::string known_dtypes();  // "|b1, |u1, ..." for error messages

constexpr int kMaxArrayRank = 4;  // openpi's arrays (an image HxWx3 at most)
constexpr int kMaxStoredRank = 5;  // what NdArray holds: GR00T's videos are (B, T, H, W, C)

struct NdArray {
  DType dtype = DType::U8;
  int rank = 0;
  std::array<int64_t, kMaxStoredRank> shape{};
  std::span<const uint8_t> data;  // count() * dtype_size(dtype) bytes, inside the message
  int64_t count() const;
  // Element i as double (any dtype; unaligned data is read through memcpy).
  double value(int64_t i) const;
  std::string shape_text() const;  // "[224, 224, 3]"
};

// True when node `i` is a map holding the key "__ndarray__".
bool is_ndarray(const MsgDocument& doc, uint32_t i);
// Decodes the msgpack-numpy array at node `i`. Every error names `field`: not an array map,
// __ndarray__ not true, data not binary, dtype unknown or big-endian, shape not a list of at most
// 4 non-negative integers, data shorter ("truncated") or longer than the shape needs.
NdArray decode_ndarray(const MsgDocument& doc, uint32_t i, std::string_view field);
// The part every array form shares (msgpack-numpy, GR00T's msgpack_numpy): the shape list at node
// `shape` (at most max_rank non-negative integers, no overflow) and the binary data at node `data`,
// exactly the bytes the shape needs, into `a` (whose dtype is set). Errors name `field`.
void decode_shape_and_data(const MsgDocument& doc, uint32_t shape, uint32_t data, int max_rank, std::string_view field,
                           NdArray& a);
// A numpy scalar ({"__npgeneric__": true, "data": v, ...}) is replaced by its data node; any
// other node is returned as it is.
uint32_t unwrap_scalar(const MsgDocument& doc, uint32_t i);

using Packer = msgpack::packer<msgpack::sbuffer>;
// Writes an array [shape] of `dtype` with bin keys and the raw little-endian bytes.
void pack_ndarray(Packer& pk, DType dtype, const void* data, std::span<const int64_t> shape);
inline void pack_f32_array(Packer& pk, const float* data, std::span<const int64_t> shape) {
  pack_ndarray(pk, DType::F32, data, shape);
}
// Writes a JSON value (objects with string keys, arrays, strings, numbers, booleans, null) as
// msgpack: the server's metadata. Trusted, shallow values only (recursion per level).
void pack_json(Packer& pk, const nlohmann::json& v);
// The inverse for a client reading a server's metadata: maps with str keys, arrays, strings,
// numbers, booleans and nil; bin and ext values become null. Nesting is bounded by the parser.
nlohmann::json msgpack_to_json(const MsgDocument& doc, uint32_t i);
// A str value or key.
void pack_str(Packer& pk, std::string_view s);

}  // namespace evla::serve
