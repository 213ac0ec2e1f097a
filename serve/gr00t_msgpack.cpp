#include "serve/gr00t_msgpack.h"

#include <cstdio>
#include <cstring>

#include "core/checked_input.h"
#include "core/error.h"

namespace evla::serve {

namespace {

[[noreturn]] void fail(std::string_view field, const std::string& msg) { throw Error(excerpt(field, 160) + ": " + msg); }

// The header numpy writes is a Python dict literal, e.g.
//   {'descr': '<f4', 'fortran_order': False, 'shape': (1, 16, 7), }
// This reads exactly that grammar: quoted keys and strings, True / False, a tuple of
// non-negative integers; anything else (a list descr of a structured dtype, expressions) is an
// error. Nothing is evaluated.
class HeaderReader {
 public:
  HeaderReader(std::string_view text, std::string_view field) : s_(text), field_(field) {}

  void read(std::string& descr, bool& fortran, NdArray& a) {
    bool have_descr = false, have_order = false, have_shape = false;
    skip();
    expect('{');
    for (;;) {
      skip();
      if (peek() == '}') {
        ++i_;
        break;
      }
      const std::string key = quoted("a header key");
      skip();
      expect(':');
      skip();
      if (key == "descr") {
        once(have_descr, key);
        if (peek() == '[') bad("descr is a list (a structured dtype); send a plain array");
        descr = quoted("descr (a dtype string)");
      } else if (key == "fortran_order") {
        once(have_order, key);
        fortran = boolean();
      } else if (key == "shape") {
        once(have_shape, key);
        shape(a);
      } else {
        bad("unknown header key '" + excerpt(key, 40) + "' (numpy writes descr, fortran_order, shape)");
      }
      skip();
      if (peek() == ',') {
        ++i_;
        continue;
      }
      skip();
      expect('}');
      break;
    }
    skip();
    if (i_ != s_.size()) bad("text after the header's dict");
    if (!have_descr || !have_order || !have_shape) bad("the header must name descr, fortran_order and shape");
  }

 private:
  [[noreturn]] void bad(const std::string& msg) { fail(field_, "npy header: " + msg); }
  char peek() const { return i_ < s_.size() ? s_[i_] : '\0'; }
  void skip() {
    while (i_ < s_.size() && (s_[i_] == ' ' || s_[i_] == '\n' || s_[i_] == '\t' || s_[i_] == '\r')) ++i_;
  }
  void expect(char c) {
    if (peek() != c) bad(std::string("expected '") + c + "' at byte " + std::to_string(i_));
    ++i_;
  }
  void once(bool& seen, const std::string& key) {
    if (seen) bad("key '" + key + "' appears twice");
    seen = true;
  }
  std::string quoted(const char* what) {
    const char q = peek();
    if (q != '\'' && q != '"') bad(std::string("expected ") + what + " in quotes at byte " + std::to_string(i_));
    const size_t start = ++i_;
    while (i_ < s_.size() && s_[i_] != q) {
      if (s_[i_] == '\\') bad("escapes in a header string are not supported");
      ++i_;
    }
    if (i_ == s_.size()) bad("unterminated string");
    return std::string(s_.substr(start, i_++ - start));
  }
  bool boolean() {
    if (s_.substr(i_, 4) == "True") {
      i_ += 4;
      return true;
    }
    if (s_.substr(i_, 5) == "False") {
      i_ += 5;
      return false;
    }
    bad("fortran_order must be True or False");
  }
  void shape(NdArray& a) {
    expect('(');
    a.rank = 0;
    for (;;) {
      skip();
      if (peek() == ')') {
        ++i_;
        return;
      }
      if (peek() < '0' || peek() > '9') bad("shape must be a tuple of non-negative integers");
      uint64_t v = 0;
      int digits = 0;
      while (peek() >= '0' && peek() <= '9') {
        if (++digits > 14) bad("a shape dimension above 2^40");
        v = v * 10 + uint64_t(peek() - '0');
        ++i_;
      }
      if (v > (uint64_t{1} << 40)) bad("a shape dimension above 2^40");
      if (a.rank == kGr00tMaxArrayRank)
        fail(field_, "array of rank above " + std::to_string(kGr00tMaxArrayRank) + ", more than the limit of " +
                         std::to_string(kGr00tMaxArrayRank));
      a.shape[a.rank++] = static_cast<int64_t>(v);
      skip();
      if (peek() == ',') {
        ++i_;
        continue;
      }
      skip();
      expect(')');
      return;
    }
  }

  std::string_view s_;
  std::string_view field_;
  size_t i_ = 0;
};

uint32_t le32(const uint8_t* p) { return uint32_t(p[0]) | uint32_t(p[1]) << 8 | uint32_t(p[2]) << 16 | uint32_t(p[3]) << 24; }

}  // namespace

NdArray parse_npy(std::span<const uint8_t> file, std::string_view field) {
  static const uint8_t kMagic[6] = {0x93, 'N', 'U', 'M', 'P', 'Y'};
  if (file.size() < 10 || std::memcmp(file.data(), kMagic, 6) != 0)
    fail(field, "as_npy is not a .npy file (np.save output starts with \\x93NUMPY)");
  const uint8_t major = file[6];
  size_t header_len = 0, start = 0;
  if (major == 1) {
    header_len = size_t(file[8]) | size_t(file[9]) << 8;
    start = 10;
  } else if (major == 2 || major == 3) {
    if (file.size() < 12) fail(field, "npy file truncated in its preamble");
    header_len = le32(file.data() + 8);
    start = 12;
  } else {
    fail(field, "npy format version " + std::to_string(major) + "." + std::to_string(file[7]) +
                    " is not supported (known: 1.0, 2.0, 3.0)");
  }
  if (header_len > kMaxNpyHeaderBytes)
    fail(field, "npy header of " + std::to_string(header_len) + " bytes, more than the limit of " +
                    std::to_string(kMaxNpyHeaderBytes));
  if (header_len > file.size() - start)
    fail(field, "npy header of " + std::to_string(header_len) + " bytes runs past the file's " +
                    std::to_string(file.size()) + " bytes (truncated)");
  const std::string_view header(reinterpret_cast<const char*>(file.data() + start), header_len);

  NdArray a;
  std::string descr;
  bool fortran = false;
  HeaderReader(header, field).read(descr, fortran, a);
  if (!parse_dtype(descr, a.dtype)) {
    if (!descr.empty() && descr[0] == '>')
      fail(field, "dtype '" + excerpt(descr) + "' is big-endian; send little-endian ('<') data");
    if (descr.find('O') != std::string::npos)
      fail(field, "dtype '" + excerpt(descr) + "' is an object array: it needs pickle, which this server never runs");
    fail(field, "dtype '" + excerpt(descr) + "' is not supported (known: " + known_dtypes() + ")");
  }
  if (fortran && a.rank > 1)
    fail(field, "a Fortran-order array; send C-order data (np.ascontiguousarray)");
  int64_t bytes = dtype_size(a.dtype);
  for (int k = 0; k < a.rank; ++k)
    if (!checked_mul(bytes, a.shape[k], bytes)) fail(field, "shape " + a.shape_text() + " overflows");
  const size_t data_at = start + header_len;
  const uint64_t have = file.size() - data_at;
  if (static_cast<uint64_t>(bytes) != have) {
    const std::string what = have < static_cast<uint64_t>(bytes) ? " (truncated)" : " (too many bytes)";
    fail(field, "shape " + a.shape_text() + " of " + dtype_name(a.dtype) + " needs " + std::to_string(bytes) +
                    " bytes, the npy data has " + std::to_string(have) + what);
  }
  a.data = file.subspan(data_at);
  return a;
}

namespace {

// msgpack_numpy's {b"nd": true, b"type": "<f4", b"kind": b"", b"shape": [..], b"data": <bin>}.
NdArray decode_nd(const MsgDocument& doc, uint32_t i, uint32_t flag, std::string_view field) {
  if (doc.node(flag).type != MsgType::Bool) fail(field, "nd must be true or false, got " + describe(doc, flag));
  if (!doc.node(flag).v.b) fail(field, "a numpy scalar (nd false) where an array is expected");
  if (const uint32_t k = doc.find(i, "kind", field); k != MsgDocument::kNone) {
    const MsgType t = doc.node(k).type;
    if (t != MsgType::Bin && t != MsgType::Str) fail(field, "kind must be bytes, got " + describe(doc, k));
    const std::string_view kind = doc.bytes(k);
    if (kind == "O") fail(field, "an object array (kind 'O'): msgpack_numpy pickles it, and this server never unpickles");
    if (!kind.empty()) fail(field, "kind '" + excerpt(kind, 8) + "' (a structured dtype); send a plain array");
  }
  const uint32_t type = doc.find(i, "type", field);
  const uint32_t shape = doc.find(i, "shape", field);
  const uint32_t data = doc.find(i, "data", field);
  if (type == MsgDocument::kNone) fail(field, "array without the key 'type'");
  if (shape == MsgDocument::kNone) fail(field, "array without the key 'shape'");
  if (data == MsgDocument::kNone) fail(field, "array without the key 'data'");
  const MsgType tt = doc.node(type).type;
  if (tt != MsgType::Str && tt != MsgType::Bin) fail(field, "array type must be a dtype string, got " + describe(doc, type));
  NdArray a;
  const std::string_view name = doc.bytes(type);
  if (!parse_dtype(name, a.dtype)) {
    if (!name.empty() && name[0] == '>') fail(field, "dtype '" + excerpt(name) + "' is big-endian; send little-endian ('<') data");
    fail(field, "dtype '" + excerpt(name) + "' is not supported (known: " + known_dtypes() + ")");
  }
  decode_shape_and_data(doc, shape, data, kGr00tMaxArrayRank, field, a);
  return a;
}

}  // namespace

NdArray decode_gr00t_array(const MsgDocument& doc, uint32_t i, std::string_view field, ArrayForm* form) {
  const MsgNode& m = doc.node(i);
  if (m.type != MsgType::Map)
    fail(field, "expected a GR00T array ({'__ndarray_class__': True, 'as_npy': <np.save bytes>}), got " + describe(doc, i));
  const uint32_t flag = doc.find(i, "__ndarray_class__", field);
  if (flag == MsgDocument::kNone) {
    if (const uint32_t nd = doc.find(i, "nd", field); nd != MsgDocument::kNone) {
      if (form) *form = ArrayForm::MsgpackNumpy;
      return decode_nd(doc, i, nd, field);
    }
    if (doc.find(i, "__ndarray__", field) != MsgDocument::kNone)
      fail(field, "an openpi msgpack-numpy array (__ndarray__); the GR00T protocol sends "
                  "{'__ndarray_class__': True, 'as_npy': <np.save bytes>}");
    fail(field, "expected a GR00T array, got a map without the key __ndarray_class__ (or nd)");
  }
  if (form) *form = ArrayForm::Npy;
  if (doc.node(flag).type != MsgType::Bool || !doc.node(flag).v.b)
    fail(field, "__ndarray_class__ must be true, got " + describe(doc, flag));
  const uint32_t npy = doc.find(i, "as_npy", field);
  if (npy == MsgDocument::kNone) fail(field, "array without the key 'as_npy'");
  if (doc.node(npy).type != MsgType::Bin) fail(field, "as_npy must be binary (bytes), got " + describe(doc, npy));
  const MsgNode& b = doc.node(npy);
  return parse_npy({reinterpret_cast<const uint8_t*>(b.v.p), b.count}, field);
}

namespace {
void pack_bin(Packer& pk, const void* p, size_t n) {
  pk.pack_bin(static_cast<uint32_t>(n));
  pk.pack_bin_body(static_cast<const char*>(p), static_cast<uint32_t>(n));
}
}  // namespace

void pack_gr00t_array(Packer& pk, DType dtype, const void* data, std::span<const int64_t> shape, ArrayForm form) {
  const size_t elem = static_cast<size_t>(dtype_size(dtype));
  int64_t n = 1;
  if (form == ArrayForm::MsgpackNumpy) {
    for (int64_t d : shape) n *= d;
    pk.pack_map(5);
    pack_bin(pk, "nd", 2);
    pk.pack_true();
    pack_bin(pk, "type", 4);
    pack_str(pk, dtype_name(dtype));
    pack_bin(pk, "kind", 4);
    pack_bin(pk, "", 0);
    pack_bin(pk, "shape", 5);
    pk.pack_array(static_cast<uint32_t>(shape.size()));
    for (int64_t d : shape) pk.pack_uint64(static_cast<uint64_t>(d));
    pack_bin(pk, "data", 4);
    pack_bin(pk, data, static_cast<size_t>(n) * elem);
    return;
  }
  char dims[160];
  size_t d = 0;
  for (size_t k = 0; k < shape.size(); ++k) {
    n *= shape[k];
    d += size_t(std::snprintf(dims + d, sizeof dims - d, "%s%lld", k ? ", " : "", static_cast<long long>(shape[k])));
  }
  if (shape.size() == 1) d += size_t(std::snprintf(dims + d, sizeof dims - d, ","));
  // 10 bytes of preamble, the dict, spaces, '\n': a multiple of 64 bytes, as numpy writes it.
  char header[256];
  int len = std::snprintf(header, sizeof header, "{'descr': '%s', 'fortran_order': False, 'shape': (%.*s), }",
                          dtype_name(dtype), static_cast<int>(d), dims);
  const int total = (10 + len + 1 + 63) / 64 * 64;
  while (10 + len + 1 < total) header[len++] = ' ';
  header[len++] = '\n';
  const uint8_t pre[10] = {0x93, 'N', 'U', 'M', 'P', 'Y', 1, 0, uint8_t(len & 0xff), uint8_t(len >> 8)};
  const auto data_bytes = static_cast<uint32_t>(static_cast<size_t>(n) * elem);

  pk.pack_map(2);
  pack_str(pk, "__ndarray_class__");
  pk.pack_true();
  pack_str(pk, "as_npy");
  pk.pack_bin(static_cast<uint32_t>(10 + len) + data_bytes);
  pk.pack_bin_body(reinterpret_cast<const char*>(pre), 10);
  pk.pack_bin_body(header, static_cast<uint32_t>(len));
  pk.pack_bin_body(static_cast<const char*>(data), data_bytes);
}

std::string pickle_payload(std::span<const uint8_t> b) {
  if (b.size() >= 2 && b[0] == 0x80 && b[1] >= 2 && b[1] <= 5)
    return "a pickle payload (protocol " + std::to_string(b[1]) + ")";
  if (b.size() >= 4 && b[0] == 'P' && b[1] == 'K' && b[2] == 3 && b[3] == 4) return "a torch.save (zip) payload";
  return "";
}

}  // namespace evla::serve
