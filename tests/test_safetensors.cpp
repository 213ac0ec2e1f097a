// safetensors reader/writer and the F16/BF16 conversions (docs/FORMATS.md, "Weights file").
#include <doctest/doctest.h>

#include <atomic>
#include <bit>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <string>
#include <vector>

#include "core/error.h"
#include "core/f16.h"
#include "runtime/safetensors.h"
#include "test_helpers.h"

#include <unistd.h>

using namespace evla;
namespace fs = std::filesystem;

namespace {

// A fresh temp directory (tests/test_helpers.h) with the name helper these tests use.
struct TempDir : test::TempDir {
  TempDir() : test::TempDir("io_st") {}
  std::string file(const std::string& name) const { return str(name); }
};

std::string le64(uint64_t n) {
  std::string s(8, '\0');
  for (int i = 0; i < 8; ++i) s[i] = static_cast<char>((n >> (8 * i)) & 0xff);
  return s;
}

// Raw file: 8-byte length, header text, data bytes.
std::string raw_file(const std::string& header, const std::string& data) {
  return le64(header.size()) + header + data;
}

void write_bytes(const std::string& path, const std::string& bytes) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

std::string floats_bytes(const std::vector<float>& v) {
  std::string s(v.size() * 4, '\0');
  std::memcpy(s.data(), v.data(), s.size());
  return s;
}

// Opens `bytes` as a file and returns the error message (empty if it opened).
std::string open_error(const TempDir& td, const std::string& name, const std::string& bytes) {
  const std::string path = td.file(name);
  write_bytes(path, bytes);
  try {
    SafeTensors st = SafeTensors::open(path);
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

bool contains(const std::string& hay, const std::string& needle) {
  return hay.find(needle) != std::string::npos;
}

uint32_t bits(float f) { return std::bit_cast<uint32_t>(f); }

}  // namespace

// ---------------------------------------------------------------------------------------------
// Conversions

TEST_CASE("io: f16 -> f32 is exact for zeros, subnormals, normals, inf and NaN") {
  CHECK(bits(f16_to_f32(0x0000)) == bits(0.0f));
  CHECK(bits(f16_to_f32(0x8000)) == bits(-0.0f));
  CHECK(f16_to_f32(0x0001) == 0x1p-24f);            // smallest subnormal
  CHECK(f16_to_f32(0x8001) == -0x1p-24f);
  CHECK(f16_to_f32(0x03ff) == 1023.0f * 0x1p-24f);  // largest subnormal
  CHECK(f16_to_f32(0x0400) == 0x1p-14f);            // smallest normal
  CHECK(f16_to_f32(0x3c00) == 1.0f);
  CHECK(f16_to_f32(0x3c01) == 1.0f + 0x1p-10f);
  CHECK(f16_to_f32(0xc000) == -2.0f);
  CHECK(f16_to_f32(0x3555) == 0x1.554p-2f);
  CHECK(f16_to_f32(0x7bff) == 65504.0f);
  CHECK(f16_to_f32(0xfbff) == -65504.0f);
  CHECK(f16_to_f32(0x7c00) == std::numeric_limits<float>::infinity());
  CHECK(f16_to_f32(0xfc00) == -std::numeric_limits<float>::infinity());
  CHECK(std::isnan(f16_to_f32(0x7e00)));
  CHECK(std::isnan(f16_to_f32(0x7c01)));  // signalling NaN stays NaN
  CHECK(std::signbit(f16_to_f32(0xfe00)));
  CHECK(bits(f16_to_f32(0x7e00)) == 0x7fc00000u);  // payload kept in the top mantissa bits
  CHECK(bits(f16_to_f32(0x7d23)) == (0x7f800000u | (0x123u << 13)));

  // Every non-NaN F16 survives f16 -> f32 -> f16 unchanged; NaNs stay NaN with their sign.
  for (uint32_t h = 0; h <= 0xffff; ++h) {
    const uint16_t u = static_cast<uint16_t>(h);
    const float f = f16_to_f32(u);
    const bool nan = (u & 0x7c00) == 0x7c00 && (u & 0x3ff) != 0;
    if (nan) {
      REQUIRE(std::isnan(f));
      const uint16_t back = f32_to_f16(f);
      REQUIRE((back & 0x7c00) == 0x7c00);
      REQUIRE((back & 0x3ff) != 0);
      REQUIRE((back & 0x8000) == (u & 0x8000));
    } else {
      REQUIRE(f32_to_f16(f) == u);
    }
  }
}

TEST_CASE("io: f32 -> f16 rounds to nearest even, overflows to inf, underflows through subnormals") {
  CHECK(f32_to_f16(0.0f) == 0x0000);
  CHECK(f32_to_f16(-0.0f) == 0x8000);
  CHECK(f32_to_f16(1.0f + 0x1p-11f) == 0x3c00);         // tie -> even (down)
  CHECK(f32_to_f16(1.0f + 3 * 0x1p-11f) == 0x3c02);     // tie -> even (up)
  CHECK(f32_to_f16(1.0f + 0x1p-11f + 0x1p-20f) == 0x3c01);  // above the tie
  CHECK(f32_to_f16(65504.0f) == 0x7bff);
  CHECK(f32_to_f16(65519.0f) == 0x7bff);
  CHECK(f32_to_f16(65520.0f) == 0x7c00);  // tie between 65504 (odd) and 65536 -> inf
  CHECK(f32_to_f16(-1e10f) == 0xfc00);
  CHECK(f32_to_f16(std::numeric_limits<float>::infinity()) == 0x7c00);
  CHECK(f32_to_f16(-std::numeric_limits<float>::infinity()) == 0xfc00);
  CHECK(f32_to_f16(0x1p-24f) == 0x0001);
  CHECK(f32_to_f16(0x1p-25f) == 0x0000);                 // tie -> even (zero)
  CHECK(f32_to_f16(0x1.000002p-25f) == 0x0001);          // just above the tie
  CHECK(f32_to_f16(3 * 0x1p-25f) == 0x0002);             // tie between 1 and 2 -> 2
  CHECK(f32_to_f16(-5 * 0x1p-25f) == 0x8002);            // tie between 2 and 3 -> 2
  CHECK(f32_to_f16(1023.5f * 0x1p-24f) == 0x0400);       // largest subnormal rounds up to normal
  CHECK(f32_to_f16(1e-30f) == 0x0000);
  CHECK(f32_to_f16(-1e-30f) == 0x8000);
  CHECK(f32_to_f16(std::numeric_limits<float>::denorm_min()) == 0x0000);
  const uint16_t qn = f32_to_f16(std::numeric_limits<float>::quiet_NaN());
  CHECK((qn & 0x7c00) == 0x7c00);
  CHECK((qn & 0x3ff) != 0);
  // An F32 NaN whose payload lives only in the low bits must not turn into inf.
  const uint16_t low = f32_to_f16(std::bit_cast<float>(0x7f800001u));
  CHECK((low & 0x3ff) != 0);

// aarch64 GCC 12 defines __FLT16_MAX__ but its C++ front end has no _Float16 (GCC 13 has).
#if defined(__FLT16_MAX__) && (defined(__x86_64__) || defined(__clang__) || __GNUC__ >= 13)
  // Cross-check against the compiler's own (IEEE, round-to-nearest-even) conversion.
  for (uint64_t x = 0; x <= 0xffffffffull; x += 0x10001ull) {
    const float f = std::bit_cast<float>(static_cast<uint32_t>(x));
    if (std::isnan(f)) continue;
    const _Float16 ref = static_cast<_Float16>(f);
    REQUIRE(f32_to_f16(f) == std::bit_cast<uint16_t>(ref));
  }
#endif
}

TEST_CASE("io: bf16 <-> f32 conversion is exact on widening and rounds to nearest even") {
  CHECK(bits(bf16_to_f32(0x0000)) == bits(0.0f));
  CHECK(bits(bf16_to_f32(0x8000)) == bits(-0.0f));
  CHECK(bf16_to_f32(0x0001) == 0x1p-133f);  // smallest subnormal BF16
  CHECK(bf16_to_f32(0x3f80) == 1.0f);
  CHECK(bf16_to_f32(0xc040) == -3.0f);
  CHECK(bf16_to_f32(0x7f7f) == 0x1.fep127f);
  CHECK(bf16_to_f32(0x7f80) == std::numeric_limits<float>::infinity());
  CHECK(bf16_to_f32(0xff80) == -std::numeric_limits<float>::infinity());
  CHECK(std::isnan(bf16_to_f32(0x7fc0)));
  CHECK(std::isnan(bf16_to_f32(0x7f81)));
  CHECK(bits(bf16_to_f32(0xffc1)) == 0xffc10000u);

  CHECK(f32_to_bf16(1.0f + 0x1p-8f) == 0x3f80);      // tie -> even (down)
  CHECK(f32_to_bf16(1.0f + 3 * 0x1p-8f) == 0x3f82);  // tie -> even (up)
  CHECK(f32_to_bf16(1.0f + 0x1p-8f + 0x1p-20f) == 0x3f81);
  CHECK(f32_to_bf16(-0.0f) == 0x8000);
  CHECK(f32_to_bf16(std::numeric_limits<float>::max()) == 0x7f80);  // rounds up to inf
  CHECK(f32_to_bf16(std::numeric_limits<float>::infinity()) == 0x7f80);
  CHECK(f32_to_bf16(std::numeric_limits<float>::denorm_min()) == 0x0000);
  CHECK(f32_to_bf16(std::bit_cast<float>(0x00018000u)) == 0x0002);  // subnormal tie -> even
  const uint16_t n = f32_to_bf16(std::bit_cast<float>(0x7f800001u));  // low-payload NaN
  CHECK((n & 0x7f80) == 0x7f80);
  CHECK((n & 0x7f) != 0);
  CHECK(f32_to_bf16(std::bit_cast<float>(0xffc00000u)) == 0xffc0);

  for (uint32_t h = 0; h <= 0xffff; ++h) {
    const uint16_t u = static_cast<uint16_t>(h);
    const float f = bf16_to_f32(u);
    if (std::isnan(f)) {
      REQUIRE(std::isnan(bf16_to_f32(f32_to_bf16(f))));
    } else {
      REQUIRE(f32_to_bf16(f) == u);
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Round trips

TEST_CASE("io: safetensors F32 round trip with metadata, scalars and empty tensors") {
  TempDir td;
  const std::string path = td.file("w.safetensors");
  std::vector<NamedTensor> ts = {
      {"a.weight", {2, 3}, {1, -2, 3.5f, 0, -0.0f, 1e-40f}},
      {"b", {3}, {std::numeric_limits<float>::infinity(), -7, 0.25f}},
      {"scalar", {}, {42}},
      {"empty", {0, 4}, {}},
      {"c.d.e", {1, 1, 2, 1}, {5, 6}},
  };
  write_safetensors(path, ts, {{"producer", "test"}, {"version", "1"}});
  SafeTensors st = SafeTensors::open(path);
  CHECK(st.path() == path);
  CHECK(st.names() == std::vector<std::string>{"a.weight", "b", "c.d.e", "empty", "scalar"});
  CHECK(st.metadata().at("producer") == "test");
  CHECK(st.metadata().at("version") == "1");
  CHECK(st.has("b"));
  CHECK_FALSE(st.has("nope"));
  CHECK(st.info("a.weight").dtype == DType::F32);
  CHECK(st.info("a.weight").shape == std::vector<int64_t>{2, 3});

  Tensor a = st.get("a.weight", {2, 3});
  REQUIRE(a.ndim == 2);
  CHECK(a.shape[0] == 2);
  CHECK(a.shape[1] == 3);
  CHECK(a.stride[0] == 3);
  CHECK(a.contiguous());
  for (int i = 0; i < 6; ++i) CHECK(bits(a.data[i]) == bits(ts[0].data[i]));
  CHECK(reinterpret_cast<uintptr_t>(a.data) % 4 == 0);
  Tensor b = st.get("b");
  CHECK(b.data[0] == std::numeric_limits<float>::infinity());
  CHECK(b.data[2] == 0.25f);
  Tensor s = st.get("scalar");
  CHECK(s.ndim == 1);
  CHECK(s.numel() == 1);
  CHECK(s.data[0] == 42);
  Tensor e = st.get("empty", {0, 4});
  CHECK(e.numel() == 0);
  Tensor c = st.get("c.d.e", {1, 1, 2, 1});
  CHECK(c.ndim == 4);
  CHECK(c.data[1] == 6);

  // The header is padded so that the data area starts 8-byte aligned.
  std::ifstream f(path, std::ios::binary);
  uint8_t len[8];
  f.read(reinterpret_cast<char*>(len), 8);
  uint64_t n = 0;
  for (int i = 7; i >= 0; --i) n = (n << 8) | len[i];
  CHECK((8 + n) % 8 == 0);

  // Move construction and assignment keep the views valid.
  SafeTensors moved(std::move(st));
  CHECK(moved.get("a.weight").data == a.data);
  SafeTensors other = SafeTensors::open(path);
  other = std::move(moved);
  CHECK(other.get("a.weight").data == a.data);
  CHECK(other.get("b").data[1] == -7);
}

namespace {
size_t rss_bytes() {
  std::ifstream f("/proc/self/statm");
  size_t pages = 0, rss = 0;
  f >> pages >> rss;
  return rss * static_cast<size_t>(sysconf(_SC_PAGESIZE));
}
}  // namespace

TEST_CASE("io: release_pages drops a mapped tensor's pages; a later read gets the file's values") {
  TempDir td;
  const std::string path = td.file("big.safetensors");
  const int64_t n = 4 * 1024 * 1024;  // 16 MiB
  std::vector<float> big(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i) big[static_cast<size_t>(i)] = static_cast<float>(i % 1000) - 0.5f;
  write_safetensors(path, {{"big", {n}, big}, {"small", {3}, {1, 2, 3}}});
  SafeTensors st = SafeTensors::open(path);
  Tensor t = st.get("big");
  double sum = 0;
  for (int64_t i = 0; i < n; ++i) sum += t.data[i];  // every page resident
  const size_t before = rss_bytes();
  const size_t released = st.release_pages(t.data, static_cast<size_t>(n) * sizeof(float));
  const size_t page = static_cast<size_t>(sysconf(_SC_PAGESIZE));
  CHECK(released >= static_cast<size_t>(n) * sizeof(float) - 2 * page);  // all but the 2 edges
  CHECK(released % page == 0);
#if defined(__x86_64__)
  // (qemu-user, which runs the aarch64 suite, does not pass madvise on to the host.)
  const size_t after = rss_bytes();
  INFO("RSS before " << before << ", after " << after);
  CHECK(after + released / 2 < before);
#else
  (void)before;
#endif
  // Read again: the pages come back from the file, bit for bit.
  double again = 0;
  bool same = true;
  for (int64_t i = 0; i < n; ++i) {
    again += t.data[i];
    same = same && bits(t.data[i]) == bits(big[static_cast<size_t>(i)]);
  }
  CHECK(same);
  CHECK(again == sum);
  CHECK(st.get("small").data[2] == 3.f);
  // Outside the mapping, empty, or an in-memory copy: nothing to release.
  CHECK(st.release_pages(big.data(), big.size() * sizeof(float)) == 0);
  CHECK(st.release_pages(t.data, 0) == 0);
  std::ifstream f(path, std::ios::binary);
  const std::string bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  SafeTensors mem = SafeTensors::from_bytes(reinterpret_cast<const uint8_t*>(bytes.data()),
                                            bytes.size(), "mem");
  Tensor m = mem.get("big");
  CHECK(mem.release_pages(m.data, static_cast<size_t>(n) * sizeof(float)) == 0);
  CHECK(m.data[n - 1] == big.back());
}

TEST_CASE("io: safetensors F16 and BF16 files convert to F32 on load, exactly") {
  TempDir td;
  const float inf = std::numeric_limits<float>::infinity();
  const float nan = std::numeric_limits<float>::quiet_NaN();
  // Values exactly representable in both F16 and BF16 (plus specials).
  const std::vector<float> v = {0.0f, -0.0f, 1.0f, -2.5f, 0.15625f, 0x1p-14f, 3.0f * 0x1p-24f,
                                inf, -inf, nan, 448.0f};
  for (DType dt : {DType::F16, DType::BF16}) {
    CAPTURE(static_cast<int>(dt));
    const std::string path = td.file(dt == DType::F16 ? "h.safetensors" : "bh.safetensors");
    write_safetensors_dtype(path, {{"x", {11}, v}, {"y", {1, 3}, {1.0f / 3, 65504.f, 1e-3f}}}, dt);
    SafeTensors st = SafeTensors::open(path);
    CHECK(st.info("x").dtype == dt);
    CHECK(st.info("x").end - st.info("x").begin == 22);
    Tensor x = st.get("x", {11});
    CHECK(reinterpret_cast<uintptr_t>(x.data) % alignof(float) == 0);
    for (size_t i = 0; i < v.size(); ++i) {
      CAPTURE(i);
      if (std::isnan(v[i]))
        CHECK(std::isnan(x.data[i]));
      else
        CHECK(bits(x.data[i]) == bits(v[i]));  // includes the sign of -0
    }
    Tensor y = st.get("y", {1, 3});
    if (dt == DType::F16) {
      CHECK(y.data[0] == f16_to_f32(0x3555));  // 1/3 rounded to nearest F16
      CHECK(y.data[1] == 65504.f);
      CHECK(y.data[2] == f16_to_f32(f32_to_f16(1e-3f)));
    } else {
      CHECK(y.data[0] == bf16_to_f32(0x3eab));  // 1/3 rounded to nearest BF16
      CHECK(y.data[1] == 65536.f);               // 65504 rounds to 2^16 in BF16
      CHECK(y.data[2] == bf16_to_f32(f32_to_bf16(1e-3f)));
    }
  }
}

TEST_CASE("io: safetensors from_bytes, misaligned F32 is copied, unpadded header accepted") {
  // Unpadded header: the data area starts at an offset that is not a multiple of 4.
  const std::string header = R"({"t":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})";
  REQUIRE((8 + header.size()) % 4 != 0);
  const std::string bytes = raw_file(header, floats_bytes({1.5f, -3.0f}));
  SafeTensors st = SafeTensors::from_bytes(reinterpret_cast<const uint8_t*>(bytes.data()),
                                           bytes.size(), "mem.safetensors");
  CHECK(st.path() == "mem.safetensors");
  Tensor t = st.get("t", {2});
  CHECK(reinterpret_cast<uintptr_t>(t.data) % alignof(float) == 0);
  CHECK(t.data[0] == 1.5f);
  CHECK(t.data[1] == -3.0f);
  CHECK(st.metadata().empty());

  // A data area with an unused hole, trailing whitespace in the header: accepted.
  const std::string h2 = R"({"u":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}   )";
  const std::string b2 = raw_file(h2, floats_bytes({9.f, 7.f}));
  SafeTensors st2 = SafeTensors::from_bytes(reinterpret_cast<const uint8_t*>(b2.data()), b2.size(),
                                            "hole");
  CHECK(st2.get("u").data[0] == 7.f);
}

// ---------------------------------------------------------------------------------------------
// Bad input: one test per case, each checking the file and the tensor are named.

TEST_CASE("io: safetensors bad input: truncated file") {
  TempDir td;
  const std::string msg = open_error(td, "trunc.safetensors", std::string("\x10\x00\x00", 3));
  CHECK(contains(msg, td.file("trunc.safetensors")));
  CHECK(contains(msg, "truncated"));
  const std::string empty = open_error(td, "empty.safetensors", "");
  CHECK(contains(empty, "empty.safetensors"));
  CHECK(contains(empty, "truncated"));
}

TEST_CASE("io: safetensors bad input: header length past the end of the file") {
  TempDir td;
  const std::string msg = open_error(td, "hlen.safetensors", le64(1000) + "{}");
  CHECK(contains(msg, "hlen.safetensors"));
  CHECK(contains(msg, "header length 1000"));
  CHECK(contains(msg, "past the end"));
  // A length so large that 8 + N overflows.
  const std::string huge = open_error(td, "huge.safetensors", le64(~0ull) + "{}");
  CHECK(contains(huge, "huge.safetensors"));
  CHECK(contains(huge, "past the end"));
}

TEST_CASE("io: safetensors bad input: malformed JSON header") {
  TempDir td;
  const std::string msg = open_error(
      td, "json.safetensors", raw_file(R"({"t": {"dtype": "F32", "shape": [1], )", "abcd"));
  CHECK(contains(msg, "json.safetensors"));
  CHECK(contains(msg, "malformed JSON"));
  const std::string arr = open_error(td, "arr.safetensors", raw_file("[1, 2]", ""));
  CHECK(contains(arr, "arr.safetensors"));
  CHECK(contains(arr, "not a JSON object"));
  const std::string dup = open_error(
      td, "dup.safetensors",
      raw_file(R"({"t":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},)"
               R"("t":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})",
               floats_bytes({1, 2})));
  CHECK(contains(dup, "dup.safetensors"));
  CHECK(contains(dup, "'t'"));
  CHECK(contains(dup, "twice"));
}

TEST_CASE("io: safetensors bad input: unknown dtype") {
  TempDir td;
  const std::string msg = open_error(
      td, "dtype.safetensors",
      raw_file(R"({"layer.w":{"dtype":"F64","shape":[1],"data_offsets":[0,8]}})", "12345678"));
  CHECK(contains(msg, "dtype.safetensors"));
  CHECK(contains(msg, "layer.w"));
  CHECK(contains(msg, "unknown dtype 'F64'"));
}

TEST_CASE("io: safetensors bad input: byte range disagrees with the shape") {
  TempDir td;
  const std::string msg = open_error(
      td, "range.safetensors",
      raw_file(R"({"blk.q":{"dtype":"F32","shape":[2,3],"data_offsets":[0,20]}})",
               std::string(24, '\0')));
  CHECK(contains(msg, "range.safetensors"));
  CHECK(contains(msg, "blk.q"));
  CHECK(contains(msg, "[2, 3]"));
  CHECK(contains(msg, "needs 24"));
  // Negative dimension and an overflowing shape are reported the same way.
  const std::string neg = open_error(
      td, "neg.safetensors",
      raw_file(R"({"n":{"dtype":"F32","shape":[-1,4],"data_offsets":[0,0]}})", ""));
  CHECK(contains(neg, "neg.safetensors"));
  CHECK(contains(neg, "'n'"));
  CHECK(contains(neg, "negative"));
  const std::string ovf = open_error(
      td, "ovf.safetensors",
      raw_file(R"({"o":{"dtype":"F16","shape":[4294967296,4294967296],"data_offsets":[0,0]}})", ""));
  CHECK(contains(ovf, "ovf.safetensors"));
  CHECK(contains(ovf, "'o'"));
  CHECK(contains(ovf, "overflow"));
}

TEST_CASE("io: safetensors bad input: overlapping byte ranges") {
  TempDir td;
  const std::string msg = open_error(
      td, "overlap.safetensors",
      raw_file(R"({"first":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
               R"("second":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})",
               std::string(12, '\0')));
  CHECK(contains(msg, "overlap.safetensors"));
  CHECK(contains(msg, "first"));
  CHECK(contains(msg, "second"));
  CHECK(contains(msg, "overlapping"));
}

TEST_CASE("io: safetensors bad input: byte range past the end of the data area") {
  TempDir td;
  const std::string msg = open_error(
      td, "past.safetensors",
      raw_file(R"({"head.out.bias":{"dtype":"F32","shape":[4],"data_offsets":[8,24]}})",
               std::string(16, '\0')));
  CHECK(contains(msg, "past.safetensors"));
  CHECK(contains(msg, "head.out.bias"));
  CHECK(contains(msg, "past the end of the data area"));
}

TEST_CASE("io: safetensors bad input: missing tensor on get") {
  TempDir td;
  const std::string path = td.file("miss.safetensors");
  write_safetensors(path, {{"present", {1}, {1.f}}});
  SafeTensors st = SafeTensors::open(path);
  try {
    st.get("llm.layers.3.attn.q.weight");
    FAIL("expected an error");
  } catch (const Error& e) {
    const std::string msg = e.what();
    CHECK(contains(msg, path));
    CHECK(contains(msg, "llm.layers.3.attn.q.weight"));
    CHECK(contains(msg, "missing"));
  }
  CHECK_THROWS_AS(st.info("absent"), Error);
}

TEST_CASE("io: safetensors bad input: shape mismatch on get") {
  TempDir td;
  const std::string path = td.file("shape.safetensors");
  write_safetensors(path, {{"vision.proj.weight", {4, 2}, std::vector<float>(8, 0.f)}});
  SafeTensors st = SafeTensors::open(path);
  try {
    st.get("vision.proj.weight", {2, 4});
    FAIL("expected an error");
  } catch (const Error& e) {
    const std::string msg = e.what();
    CHECK(contains(msg, path));
    CHECK(contains(msg, "vision.proj.weight"));
    CHECK(contains(msg, "expected [2, 4]"));
    CHECK(contains(msg, "found [4, 2]"));
  }
  CHECK_NOTHROW(st.get("vision.proj.weight", {4, 2}));
}

TEST_CASE("io: safetensors writer rejects inconsistent tensors, naming them") {
  TempDir td;
  const std::string path = td.file("bad_write.safetensors");
  try {
    write_safetensors(path, {{"w", {2, 2}, {1, 2, 3}}});
    FAIL("expected an error");
  } catch (const Error& e) {
    CHECK(contains(e.what(), path));
    CHECK(contains(e.what(), "'w'"));
  }
  CHECK_THROWS_AS(write_safetensors(path, {{"w", {1}, {1}}, {"w", {1}, {2}}}), Error);
}

TEST_CASE("io: safetensors from_bytes rejects corrupted files with evla::Error only") {
  // A valid file with three dtypes; then deterministic corruptions: truncations, byte flips in the
  // length, the header and the data. Each must either load (and give in-range views) or throw Error.
  TempDir td;
  const std::string path = td.file("fuzz.safetensors");
  write_safetensors(path, {{"a", {2, 3}, {1, 2, 3, 4, 5, 6}}, {"b", {4}, {7, 8, 9, 10}}},
                    {{"k", "v"}});
  std::ifstream f(path, std::ios::binary);
  const std::string good((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  uint64_t state = 0x9e3779b97f4a7c15ull;
  auto next = [&]() {
    state ^= state << 13;
    state ^= state >> 7;
    state ^= state << 17;
    return state;
  };
  int loaded = 0, rejected = 0;
  for (int it = 0; it < 4000; ++it) {
    std::string b = good;
    const int kind = it % 4;
    if (kind == 0) {
      b.resize(next() % b.size());
    } else {
      const int flips = 1 + static_cast<int>(next() % 3);
      for (int k = 0; k < flips; ++k) {
        const size_t pos = kind == 1 ? next() % 8 : next() % b.size();
        b[pos] = static_cast<char>(kind == 3 ? "{}[]\",:0123456789-e "[next() % 21] : next());
      }
    }
    try {
      SafeTensors st = SafeTensors::from_bytes(reinterpret_cast<const uint8_t*>(b.data()), b.size(),
                                               "fuzz");
      for (const std::string& n : st.names()) {
        Tensor t = st.get(n);
        volatile float sink = 0;
        for (int64_t i = 0; i < t.numel(); ++i) sink = sink + t.data[i];
        (void)sink;
      }
      ++loaded;
    } catch (const Error& e) {
      REQUIRE(contains(e.what(), "fuzz"));
      ++rejected;
    }
  }
  CHECK(loaded > 0);
  CHECK(rejected > 0);
}
