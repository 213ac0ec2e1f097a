// serve/msgpack_doc.h and serve/msgpack_numpy.h: the bounded msgpack reader and openpi's
// msgpack-numpy arrays, decoded and encoded (docs/SERVE.md, "Limits").
#include <doctest/doctest.h>

#include <cmath>
#include <cstring>
#include <nlohmann/json.hpp>

#include "core/error.h"
#include "eval/alloc_counter.h"
#include "serve/msgpack_doc.h"
#include "serve/msgpack_numpy.h"
#include "tests/serve_helpers.h"

using namespace evla;
using evla::serve::MsgDocument;
using evla::serve::MsgType;

namespace {

std::string packed(const msgpack::sbuffer& b) { return std::string(b.data(), b.size()); }

// Keeps the last message alive: the document points into it.
void parse(MsgDocument& d, const std::string& bytes, const serve::MsgLimits& lim = {}) {
  static std::string keep;
  keep = bytes;
  d.parse(test::as_bytes(keep), lim);
}

std::string nested_arrays(int depth) {
  msgpack::sbuffer b;
  msgpack::packer<msgpack::sbuffer> pk(b);
  for (int i = 0; i < depth; ++i) pk.pack_array(1);
  pk.pack_nil();
  return packed(b);
}

}  // namespace

TEST_CASE("serve msgpack: a document's nodes, values and keys (str and bin)") {
  msgpack::sbuffer b;
  msgpack::packer<msgpack::sbuffer> pk(b);
  pk.pack_map(4);
  pk.pack(std::string("n"));
  pk.pack_int64(-7);
  pk.pack_bin(3);
  pk.pack_bin_body("bin", 3);
  pk.pack_array(3);
  pk.pack_double(0.25);
  pk.pack(std::string("two"));
  pk.pack_map(0);
  pk.pack(std::string("f"));
  pk.pack_float(1.5f);
  pk.pack(std::string("u"));
  pk.pack_uint64(uint64_t{1} << 40);
  MsgDocument d;
  parse(d, packed(b));
  REQUIRE(d.size() == 12);
  CHECK(d.node(0).type == MsgType::Map);
  CHECK(d.node(0).count == 4);
  CHECK(d.node(0).end == 12);
  const uint32_t n = d.find(0, "n", "test");
  REQUIRE(n != MsgDocument::kNone);
  CHECK(d.node(n).type == MsgType::Int);
  CHECK(d.node(n).v.i == -7);
  const uint32_t arr = d.find(0, "bin", "test");  // a bin key
  REQUIRE(arr != MsgDocument::kNone);
  CHECK(d.node(arr).type == MsgType::Array);
  CHECK(d.node(arr).count == 3);
  const uint32_t e0 = d.first_child(arr), e1 = d.next(e0), e2 = d.next(e1);
  CHECK(d.node(e0).v.f == 0.25);
  CHECK(d.bytes(e1) == "two");
  CHECK(d.node(e2).type == MsgType::Map);
  CHECK(d.next(e2) == d.node(arr).end);
  CHECK(d.node(d.find(0, "f", "test")).v.f == 1.5);
  CHECK(d.node(d.find(0, "u", "test")).v.u == (uint64_t{1} << 40));
  CHECK(d.find(0, "missing", "test") == MsgDocument::kNone);
}

TEST_CASE("serve msgpack: empty, truncated, malformed, trailing, too deep, too many values, too large") {
  MsgDocument d;
  test::check_error_mentions([&] { parse(d, ""); }, {"msgpack: empty message"});
  const std::string good = test::MsgMap().str("prompt", "pick the cube").f32("s", {1, 2, 3}).bytes();
  parse(d, good);
  for (size_t cut : {size_t{1}, good.size() / 2, good.size() - 1}) {
    INFO("cut at " << cut);
    test::check_error_mentions([&] { parse(d, good.substr(0, cut)); }, {"msgpack: truncated message"});
  }
  test::check_error_mentions([&] { parse(d, std::string("\x92\x01\xc1", 3)); }, {"msgpack: malformed message at byte 2"});
  test::check_error_mentions([&] { parse(d, good + "\x01\x02"); }, {"2 trailing bytes"});
  parse(d, nested_arrays(64));  // the project's nesting limit (core/checked_input.h) holds ...
  CHECK(d.size() == 65);
  test::check_error_mentions([&] { parse(d, nested_arrays(65)); }, {"nested deeper than 64 levels"});  // ... and no more
  test::check_error_mentions([&] { parse(d, nested_arrays(100000)); }, {"nested deeper than 64 levels"});
  serve::MsgLimits small;
  small.max_values = 3;
  test::check_error_mentions([&] { parse(d, test::MsgMap().str("a", "b").str("c", "d").bytes(), small); },
                             {"more than 3 values"});
  small = {};
  small.max_bytes = 10;
  test::check_error_mentions([&] { parse(d, good, small); }, {"more than the limit of 10"});
  // An array that claims 2^32 - 1 items in a few bytes: truncated, and nothing sized from the claim.
  test::check_error_mentions([&] { parse(d, std::string("\xdd\xff\xff\xff\xff\xc0", 6)); }, {"truncated"});
  // A key present twice is refused where it is looked up.
  parse(d, test::MsgMap().str("k", "a").str("k", "b").bytes());
  test::check_error_mentions([&] { d.find(0, "k", "observation"); }, {"observation: key 'k' appears twice"});
}

TEST_CASE("serve msgpack-numpy: arrays decode with their dtype, shape and exact bytes") {
  const std::vector<float> v = {1.f, -2.5f, 3.25f, 1e-30f, -0.f, 7.f};
  const std::string msg = test::MsgMap().array("a", "<f4", {2, 3}, v.data(), 24).bytes();
  MsgDocument d;
  parse(d, msg);
  REQUIRE(serve::is_ndarray(d, d.find(0, "a", "t")));
  const serve::NdArray a = serve::decode_ndarray(d, d.find(0, "a", "t"), "a");
  CHECK(a.dtype == serve::DType::F32);
  CHECK(a.rank == 2);
  CHECK(a.shape[0] == 2);
  CHECK(a.shape[1] == 3);
  CHECK(a.count() == 6);
  CHECK(a.shape_text() == "[2, 3]");
  REQUIRE(a.data.size() == 24);
  CHECK(std::memcmp(a.data.data(), v.data(), 24) == 0);
  for (int i = 0; i < 6; ++i) CHECK(a.value(i) == double(v[i]));
  const std::vector<double> dv = {0.1, -1e300};
  parse(d, test::MsgMap().f64("d", dv).bytes());
  const serve::NdArray b = serve::decode_ndarray(d, d.find(0, "d", "t"), "d");
  CHECK(b.value(0) == 0.1);
  CHECK(b.value(1) == -1e300);
  const uint8_t px[2] = {0, 255};
  parse(d, test::MsgMap().array("s", "|u1", {}, px, 1).bytes());  // rank 0: one element
  CHECK(serve::decode_ndarray(d, d.find(0, "s", "t"), "s").count() == 1);
}

TEST_CASE("serve msgpack-numpy: malformed arrays are refused naming the field") {
  const float f[4] = {};
  MsgDocument d;
  auto refuses = [&](const std::string& value, const std::vector<std::string>& fragments) {
    parse(d, test::MsgMap().raw("observation/state", value).bytes());
    test::check_error_mentions([&] { serve::decode_ndarray(d, d.find(0, "observation/state", "t"), "observation/state"); },
                               fragments);
  };
  using test::MsgMap;
  refuses(MsgMap::pack_array("<f4", {3}, f, 8), {"observation/state", "needs 12 bytes, data has 8 (truncated)"});
  refuses(MsgMap::pack_array("<f4", {1}, f, 8), {"observation/state", "needs 4 bytes, data has 8 (too many bytes)"});
  refuses(MsgMap::pack_array("<f4", {1, 1, 1, 1, 1}, f, 4), {"observation/state", "rank 5, more than the limit of 4"});
  refuses(MsgMap::pack_array(">f4", {1}, f, 4), {"observation/state", "big-endian"});
  refuses(MsgMap::pack_array("O", {1}, f, 4), {"observation/state", "dtype 'O' is not supported", "<f4"});
  refuses(MsgMap::pack_array("<c8", {1}, f, 4), {"dtype '<c8' is not supported"});
  refuses(MsgMap::pack_array("<f4", {-1}, f, 4), {"shape[0] must be a non-negative integer"});
  refuses(MsgMap::pack_array("<f4", {int64_t{1} << 41}, f, 4), {"shape[0] must be a non-negative integer"});
  refuses(MsgMap::pack_array("<f4", {int64_t{1} << 40, int64_t{1} << 40, int64_t{1} << 40}, f, 4),
          {"shape [1099511627776, 1099511627776]... overflows"});
  // A map that is not an array, an array of wrong parts.
  refuses(MsgMap().str("x", "y").bytes(), {"observation/state", "without the key __ndarray__"});
  msgpack::sbuffer b;
  msgpack::packer<msgpack::sbuffer> pk(b);
  pk.pack_map(4);
  pk.pack(std::string("__ndarray__"));
  pk.pack_true();
  pk.pack(std::string("data"));
  pk.pack(std::string("not binary"));
  pk.pack(std::string("dtype"));
  pk.pack(std::string("<f4"));
  pk.pack(std::string("shape"));
  pk.pack_array(0);
  refuses(packed(b), {"observation/state", "data must be binary"});
  refuses(std::string("\x93\x01\x02\x03", 4), {"observation/state", "expected a msgpack-numpy array", "an array of 3 values"});
}

TEST_CASE("serve msgpack-numpy: encoded float32 arrays use bin keys and decode bit for bit") {
  const std::vector<float> v = {0.1f, -0.f, 1e-45f, 3.4e38f, -7.25f, 2.f};
  msgpack::sbuffer b;
  serve::Packer pk(b);
  pk.pack_map(1);
  serve::pack_str(pk, "actions");
  const int64_t shape[2] = {3, 2};
  serve::pack_f32_array(pk, v.data(), shape);
  MsgDocument d;
  parse(d, packed(b));
  const uint32_t a = d.find(0, "actions", "t");
  REQUIRE(a != MsgDocument::kNone);
  // openpi's Python decoder looks the keys up as bytes: they must be bin, the dtype a str.
  for (uint32_t k = d.first_child(a); k < d.node(a).end; k = d.next(d.next(k))) CHECK(d.node(k).type == MsgType::Bin);
  CHECK(d.node(d.find(a, "dtype", "t")).type == MsgType::Str);
  const serve::NdArray arr = serve::decode_ndarray(d, a, "actions");
  CHECK(arr.shape_text() == "[3, 2]");
  CHECK(std::memcmp(arr.data.data(), v.data(), v.size() * 4) == 0);

  msgpack::sbuffer m;
  serve::Packer mp(m);
  serve::pack_json(mp, nlohmann::json{{"model", "x"}, {"horizon", 6}, {"hz", 10.5}, {"ok", true}, {"keys", {"a", "b"}}, {"none", nullptr}});
  parse(d, packed(m));
  CHECK(d.bytes(d.find(0, "model", "t")) == "x");
  CHECK(d.node(d.find(0, "horizon", "t")).v.u == 6);
  CHECK(d.node(d.find(0, "hz", "t")).v.f == 10.5);
  CHECK(d.node(d.find(0, "ok", "t")).v.b);
  CHECK(d.node(d.find(0, "keys", "t")).count == 2);
  CHECK(d.node(d.find(0, "none", "t")).type == MsgType::Nil);
}

TEST_CASE("serve msgpack: a document parses its next message without allocating, errors included") {
  if (!diag::alloc_counting_available()) {
    MESSAGE("allocation counting is not available in this build (sanitizer)");
    return;
  }
  const std::string msg = test::openpi_observation(test::golden_observation()).bytes();
  const std::string truncated = msg.substr(0, msg.size() / 2);
  serve::MsgDocument d;
  d.parse(test::as_bytes(msg));  // grows the node list and makes the parser
  const uint32_t nodes = d.size();
  const uint64_t before = diag::thread_alloc_count();
  for (int i = 0; i < 10; ++i) d.parse(test::as_bytes(msg));
  CHECK(diag::thread_alloc_count() == before);
  CHECK(d.size() == nodes);
  // An error allocates its message; the document parses the next good message as before.
  CHECK_THROWS_WITH(d.parse(test::as_bytes(truncated)), doctest::Contains("truncated"));
  d.parse(test::as_bytes(msg));
  CHECK(d.size() == nodes);
  // A moved document starts a parser of its own.
  serve::MsgDocument moved = std::move(d);
  moved.parse(test::as_bytes(msg));
  CHECK(moved.size() == nodes);
}
