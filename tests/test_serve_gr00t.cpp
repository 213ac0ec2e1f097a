// evla serve --protocol gr00t: Isaac-GR00T's ZeroMQ policy-server protocol. The .npy array codec
// (serve/gr00t_msgpack.h), the mapping's gr00t keys, and serve/gr00t_server.h over a real REP
// socket on an ephemeral port of 127.0.0.1, driven by a cppzmq REQ client: ping,
// get_modality_config, get_action equal to an in-process Policy::step bit for bit, reset, every
// bad request answered {"error": ...} while the server goes on, the API token, no allocation in
// the policy steps, stop().
#include <doctest/doctest.h>

#include <cmath>
#include <cstring>
#include <mutex>

#include <nlohmann/json.hpp>
#include <zmq.hpp>

#include "runtime/policy.h"
#include "serve/gr00t_msgpack.h"
#include "serve/gr00t_observation.h"
#include "serve/gr00t_protocol.h"
#include "serve/gr00t_server.h"
#include "serve/session_pool.h"
#include "tests/serve_helpers.h"
#include "eval/alloc_counter.h"

using namespace evla;

namespace {

// A .npy file as np.save writes it (format 1.0, the header padded to 64 bytes), written here
// independently of the server's encoder.
std::string npy(const std::string& descr, const std::vector<int64_t>& shape, const void* data, size_t bytes,
                bool fortran = false) {
  std::string dims;
  for (size_t i = 0; i < shape.size(); ++i) dims += (i ? ", " : "") + std::to_string(shape[i]);
  if (shape.size() == 1) dims += ",";
  std::string h = "{'descr': '" + descr + "', 'fortran_order': " + (fortran ? "True" : "False") + ", 'shape': (" + dims + "), }";
  while ((10 + h.size() + 1) % 64) h += ' ';
  h += '\n';
  std::string out = std::string("\x93NUMPY\x01\x00", 8);
  out += char(h.size() & 0xff);
  out += char(h.size() >> 8);
  return out + h + std::string(static_cast<const char*>(data), bytes);
}

std::string packed(const std::function<void(msgpack::packer<msgpack::sbuffer>&)>& fn) {
  msgpack::sbuffer b;
  msgpack::packer<msgpack::sbuffer> pk(b);
  fn(pk);
  return std::string(b.data(), b.size());
}

// {"__ndarray_class__": True, "as_npy": <file>}, as GR00T's MsgSerializer writes it.
std::string gr00t_array(const std::string& npy_file) {
  test::MsgMap m;
  m.boolean("__ndarray_class__", true);
  m.raw("as_npy", packed([&](auto& pk) {
          pk.pack_bin(uint32_t(npy_file.size()));
          pk.pack_bin_body(npy_file.data(), uint32_t(npy_file.size()));
        }));
  return m.bytes();
}
// {b"nd": True, b"type": descr, b"kind": b"", b"shape": [...], b"data": <bytes>}, as msgpack_numpy
// (later GR00T clients) writes it: bin keys.
std::string nd_array(const std::string& descr, const std::vector<int64_t>& shape, const void* data, size_t bytes,
                     const std::string& kind = "") {
  return packed([&](auto& pk) {
    auto bin = [&](const std::string& b) {
      pk.pack_bin(uint32_t(b.size()));
      pk.pack_bin_body(b.data(), uint32_t(b.size()));
    };
    pk.pack_map(5);
    bin("nd");
    pk.pack_true();
    bin("type");
    pk.pack(descr);
    bin("kind");
    bin(kind);
    bin("shape");
    pk.pack_array(uint32_t(shape.size()));
    for (int64_t d : shape) pk.pack_int64(d);
    bin("data");
    bin(std::string(static_cast<const char*>(data), bytes));
  });
}
// An array in either form.
std::string any_array(bool nd, const std::string& descr, const std::vector<int64_t>& shape, const void* data, size_t bytes) {
  return nd ? nd_array(descr, shape, data, bytes) : gr00t_array(npy(descr, shape, data, bytes));
}
std::string f32_array(const std::vector<int64_t>& shape, const float* v, size_t n) {
  return gr00t_array(npy("<f4", shape, v, n * 4));
}

std::string str_list_list(const std::string& s) {
  return packed([&](auto& pk) {
    pk.pack_array(1);
    pk.pack_array(1);
    pk.pack(s);
  });
}

// The golden observation in GR00T's nested form under the default mapping (video front / wrist,
// state eef (6) + gripper (2), language annotation.human.task_description), B = 1, `frames`
// frames of which the last is the observation (the earlier ones zeros).
struct Gr00tObs {
  test::MsgMap video, state, language;
};
Gr00tObs gr00t_observation(const eval::OwnedObservation& o, int frames = 1, bool nd = false) {
  Gr00tObs g;
  const int h = o.views[0].height, w = o.views[0].width;
  const char* cams[2] = {"front", "wrist"};
  for (size_t c = 0; c < 2; ++c) {
    std::string px(size_t(frames - 1) * h * w * 3, '\0');
    px.append(reinterpret_cast<const char*>(o.pixels[c].data()), size_t(h) * w * 3);
    g.video.raw(cams[c], any_array(nd, "|u1", {1, frames, h, w, 3}, px.data(), px.size()));
  }
  std::vector<float> eef(size_t(frames) * 6, 0.f), grip(size_t(frames) * 2, 0.f);
  std::copy(o.state.begin(), o.state.begin() + 6, eef.end() - 6);
  std::copy(o.state.begin() + 6, o.state.begin() + 8, grip.end() - 2);
  g.state.raw("eef", any_array(nd, "<f4", {1, frames, 6}, eef.data(), eef.size() * 4));
  g.state.raw("gripper", any_array(nd, "<f4", {1, frames, 2}, grip.data(), grip.size() * 4));
  g.language.raw("annotation.human.task_description", str_list_list(o.instruction));
  return g;
}

std::string observation_map(const Gr00tObs& g) {
  test::MsgMap m;
  m.raw("video", g.video.bytes()).raw("state", g.state.bytes()).raw("language", g.language.bytes());
  return m.bytes();
}

std::string request(const std::string& endpoint, const std::string& data_packed = "", const std::string& token = "") {
  test::MsgMap m;
  m.str("endpoint", endpoint);
  if (!data_packed.empty()) m.raw("data", data_packed);
  if (!token.empty()) m.str("api_token", token);
  return m.bytes();
}
std::string get_action(const std::string& observation_packed, const std::string& token = "") {
  test::MsgMap data;
  data.raw("observation", observation_packed).raw("options", std::string("\xc0", 1));
  return request("get_action", data.bytes(), token);
}

// A REQ client with timeouts on both directions: a server that stops answering fails a check.
struct ZmqClient {
  zmq::context_t ctx{1};
  std::unique_ptr<zmq::socket_t> sock;
  int port;
  explicit ZmqClient(int p) : port(p) { open(); }
  void open() {
    sock = std::make_unique<zmq::socket_t>(ctx, zmq::socket_type::req);
    sock->set(zmq::sockopt::linger, 0);
    sock->set(zmq::sockopt::rcvtimeo, 10000);
    sock->set(zmq::sockopt::sndtimeo, 10000);
    sock->connect("tcp://127.0.0.1:" + std::to_string(port));
  }
  // The reply, or "" on a timeout (the socket is then made anew).
  std::string call(const std::string& bytes) {
    if (!sock->send(zmq::buffer(bytes), zmq::send_flags::none)) {
      open();
      return "";
    }
    zmq::message_t reply;
    if (!sock->recv(reply, zmq::recv_flags::none)) {
      open();
      return "";
    }
    return reply.to_string();
  }
  std::string call_multipart(const std::vector<std::string>& parts) {
    for (size_t i = 0; i < parts.size(); ++i)
      sock->send(zmq::buffer(parts[i]), i + 1 < parts.size() ? zmq::send_flags::sndmore : zmq::send_flags::none);
    zmq::message_t reply;
    if (!sock->recv(reply, zmq::recv_flags::none)) return "";
    return reply.to_string();
  }
};

struct Reply {
  test::OwnedDoc d;
  const serve::MsgDocument& doc() const { return d.doc; }
  // "" when the reply is not {"error": ...}.
  std::string error() const {
    if (d.doc.node(0).type != serve::MsgType::Map) return "";
    const uint32_t e = d.doc.find(0, "error", "reply");
    return e == serve::MsgDocument::kNone ? "" : std::string(d.doc.bytes(e));
  }
  uint32_t find(uint32_t map, const std::string& key) const { return d.doc.find(map, key, "reply"); }
  double number(uint32_t map, const std::string& key) const {
    const serve::MsgNode& n = d.doc.node(find(map, key));
    return n.type == serve::MsgType::Float ? n.v.f : n.type == serve::MsgType::UInt ? double(n.v.u) : double(n.v.i);
  }
  std::string text(uint32_t map, const std::string& key) const { return std::string(d.doc.bytes(find(map, key))); }
};

void parse_reply(const std::string& bytes, Reply& r) {
  REQUIRE_MESSAGE(!bytes.empty(), "no reply (timed out)");
  r.d.parse(bytes);
}

// The action chunk [horizon x 7] of a get_action reply, reassembled from eef (6) and gripper (1).
std::vector<float> reply_chunk(const Reply& r, int horizon = 6, serve::ArrayForm expect_form = serve::ArrayForm::Npy) {
  REQUIRE_MESSAGE(r.error().empty(), r.error());
  const serve::MsgDocument& d = r.doc();
  REQUIRE(d.node(0).type == serve::MsgType::Array);
  REQUIRE(d.node(0).count == 2);
  const uint32_t action = d.first_child(0);
  REQUIRE(d.node(action).count == 2);
  serve::ArrayForm form = serve::ArrayForm::Npy, form2 = serve::ArrayForm::Npy;
  const serve::NdArray eef = serve::decode_gr00t_array(d, d.find(action, "eef", "a"), "eef", &form);
  const serve::NdArray grip = serve::decode_gr00t_array(d, d.find(action, "gripper", "a"), "gripper", &form2);
  CHECK(form == expect_form);
  CHECK(form2 == expect_form);
  CHECK(eef.dtype == serve::DType::F32);
  CHECK(eef.shape_text() == "[1, " + std::to_string(horizon) + ", 6]");
  CHECK(grip.shape_text() == "[1, " + std::to_string(horizon) + ", 1]");
  std::vector<float> chunk(size_t(horizon) * 7);
  for (int t = 0; t < horizon; ++t) {
    std::memcpy(&chunk[size_t(t) * 7], eef.data.data() + size_t(t) * 24, 24);
    std::memcpy(&chunk[size_t(t) * 7 + 6], grip.data.data() + size_t(t) * 4, 4);
  }
  return chunk;
}
uint32_t reply_info(const Reply& r) { return r.doc().next(r.doc().first_child(0)); }

std::vector<float> in_process_chunk(const eval::OwnedObservation& o, uint64_t seed) {
  PolicyOptions po;
  po.threads = 1;
  auto p = Policy::load(test::data_path("golden_flow"), po);
  p->reset(seed);
  ActionChunk c = p->make_chunk();
  p->step(o.view(), c);
  return c.data;
}

struct TestGr00tServer : test::GoldenPoolAndLog {
  std::unique_ptr<serve::Gr00tServer> server;

  explicit TestGr00tServer(const std::string& scheduler = "", const std::string& api_key = "",
                           size_t max_bytes = size_t{16} << 20, uint64_t seed = 0)
      : GoldenPoolAndLog(1, scheduler, seed) {
    serve::Gr00tServerOptions so;
    so.port = 0;
    so.api_key = api_key;
    so.limits.max_bytes = max_bytes;
    so.log = log_sink();
    server = std::make_unique<serve::Gr00tServer>(*pool, so);
    server->start();
  }
  int port() const { return server->port(); }
};

eval::OwnedObservation moved(eval::OwnedObservation o) {
  for (auto& px : o.pixels)
    for (size_t i = 0; i < px.size(); i += 3) px[i] = uint8_t(px[i] + 40);
  o.state[0] += 0.02f;
  return o;
}

}  // namespace

TEST_CASE("serve gr00t msgpack: npy arrays decode with dtype, shape and exact bytes; bad ones are refused naming the field") {
  const float v[6] = {1.5f, -2.f, 0.f, 3.25f, 1e-3f, 7.f};
  const std::string f = npy("<f4", {1, 2, 3}, v, sizeof v);
  CHECK(f.size() % 64 == 24);  // the 64-byte header alignment, then 24 bytes of data
  const serve::NdArray a = serve::parse_npy(test::as_bytes(f), "x");
  CHECK(a.dtype == serve::DType::F32);
  CHECK(a.shape_text() == "[1, 2, 3]");
  REQUIRE(a.data.size() == sizeof v);
  CHECK(std::memcmp(a.data.data(), v, sizeof v) == 0);
  const std::string u = npy("|u1", {5}, "abcde", 5);
  CHECK(serve::parse_npy(test::as_bytes(u), "x").shape_text() == "[5]");
  const std::string scalar = npy("<f8", {}, "\0\0\0\0\0\0\xf0\x3f", 8);
  CHECK(serve::parse_npy(test::as_bytes(scalar), "x").value(0) == 1.0);
  // Format 2.0 (a 4-byte header length).
  std::string v2 = f;
  v2.replace(6, 4, std::string("\x02\x00", 2) + v2.substr(8, 2) + std::string("\0\0", 2));
  CHECK(serve::parse_npy(test::as_bytes(v2), "x").shape_text() == "[1, 2, 3]");

  auto refuses = [](const std::string& file, const std::vector<std::string>& fragments) {
    test::check_error_mentions([&] { serve::parse_npy(test::as_bytes(file), "state.eef"); }, fragments);
  };
  refuses("not a npy file", {"state.eef: as_npy is not a .npy file"});
  refuses(npy("<f4", {1, 2, 3}, v, 20), {"state.eef: shape [1, 2, 3] of <f4 needs 24 bytes, the npy data has 20 (truncated)"});
  refuses(npy("<f4", {1, 1}, v, 8), {"needs 4 bytes, the npy data has 8 (too many bytes)"});
  refuses(npy(">f4", {1}, v, 4), {"dtype '>f4' is big-endian"});
  refuses(npy("|O", {1}, v, 8), {"object array: it needs pickle, which this server never runs"});
  refuses(npy("<c8", {1}, v, 8), {"dtype '<c8' is not supported"});
  refuses(npy("<f4", {2, 3}, v, 24, true), {"Fortran-order array"});
  refuses(npy("<f4", {1, 1, 1, 1, 1, 1}, v, 4), {"more than the limit of 5"});
  refuses(npy("<f4", {1ll << 40, 1ll << 40}, v, 0), {"overflows"});
  refuses(npy("<f4", {(1ll << 40) + 1}, v, 0), {"above 2^40"});
  std::string header_long = f;
  header_long[8] = '\xff';
  header_long[9] = '\x7f';
  refuses(header_long, {"npy header of 32767 bytes, more than the limit of 10000"});
  std::string past_end = f.substr(0, 40);
  refuses(past_end, {"runs past the file"});
  std::string evil = f;
  const size_t at = evil.find("'shape'");
  evil.replace(at, 7, "'shapf'");
  refuses(evil, {"npy header: unknown header key 'shapf'"});
  std::string expr = npy("<f4", {1}, v, 4);
  expr.replace(expr.find("False"), 5, "__imp");
  refuses(expr, {"fortran_order must be True or False"});

  // The encoder: a .npy 1.0 file whose header is padded as numpy pads it; decodes bit for bit.
  msgpack::sbuffer b;
  serve::Packer pk(b);
  const int64_t shape[3] = {1, 2, 3};
  serve::pack_gr00t_f32(pk, v, shape);
  serve::MsgDocument d;
  d.parse({reinterpret_cast<const uint8_t*>(b.data()), b.size()});
  CHECK(d.node(d.find(0, "__ndarray_class__", "a")).type == serve::MsgType::Bool);
  CHECK(d.node(d.first_child(0)).type == serve::MsgType::Str);  // str keys, as Python's msgpack writes them
  const uint32_t as_npy = d.find(0, "as_npy", "a");
  CHECK((d.node(as_npy).count - 24) % 64 == 0);
  const std::string header = "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 2, 3), }";
  CHECK(d.bytes(as_npy).substr(10, header.size()) == header);
  const serve::NdArray back = serve::decode_gr00t_array(d, 0, "a");
  CHECK(back.shape_text() == "[1, 2, 3]");
  CHECK(std::memcmp(back.data.data(), v, sizeof v) == 0);

  // msgpack_numpy's form: decoded the same, and written back in it.
  const std::string nd = nd_array("<f4", {1, 2, 3}, v, sizeof v);
  serve::MsgDocument nd_doc;
  nd_doc.parse(test::as_bytes(nd));
  serve::ArrayForm form = serve::ArrayForm::Npy;
  const serve::NdArray from_nd = serve::decode_gr00t_array(nd_doc, 0, "a", &form);
  CHECK(form == serve::ArrayForm::MsgpackNumpy);
  CHECK(from_nd.shape_text() == "[1, 2, 3]");
  CHECK(std::memcmp(from_nd.data.data(), v, sizeof v) == 0);
  msgpack::sbuffer nb;
  serve::Packer npk(nb);
  serve::pack_gr00t_f32(npk, v, shape, serve::ArrayForm::MsgpackNumpy);
  serve::MsgDocument nd_back;
  nd_back.parse({reinterpret_cast<const uint8_t*>(nb.data()), nb.size()});
  CHECK(nd_back.node(nd_back.first_child(0)).type == serve::MsgType::Bin);  // bin keys, as msgpack_numpy writes them
  CHECK(std::memcmp(serve::decode_gr00t_array(nd_back, 0, "a", &form).data.data(), v, sizeof v) == 0);
  CHECK(form == serve::ArrayForm::MsgpackNumpy);
  auto nd_refuses = [](const std::string& bytes, const std::vector<std::string>& fragments) {
    test::OwnedDoc od;
    od.parse(bytes);
    test::check_error_mentions([&] { serve::decode_gr00t_array(od.doc, 0, "state.eef"); }, fragments);
  };
  nd_refuses(nd_array("|O", {1}, v, 8, "O"), {"state.eef: an object array (kind 'O'): msgpack_numpy pickles it, and this server never unpickles"});
  nd_refuses(nd_array("<f4", {1, 2, 3}, v, 20), {"needs 24 bytes, data has 20 (truncated)"});
  nd_refuses(nd_array("<f4", {1, 1, 1, 1, 1, 1}, v, 4), {"array of rank 6, more than the limit of 5"});
  nd_refuses(nd_array(">f4", {1}, v, 4), {"big-endian"});
  nd_refuses(test::MsgMap().boolean("nd", false).raw("type", packed([](auto& pk) { pk.pack(std::string("<f4")); })).bytes(),
             {"a numpy scalar (nd false) where an array is expected"});

  const std::string pickle("\x80\x04\x95", 3), zip("PK\x03\x04", 4), empty_map("\x80", 1), ping = request("ping");
  CHECK(serve::pickle_payload(test::as_bytes(pickle)) == "a pickle payload (protocol 4)");
  CHECK(serve::pickle_payload(test::as_bytes(zip)) == "a torch.save (zip) payload");
  CHECK(serve::pickle_payload(test::as_bytes(empty_map)).empty());  // msgpack's empty map
  CHECK(serve::pickle_payload(test::as_bytes(ping)).empty());
}

TEST_CASE("serve gr00t mapping: defaults fit the simulator; a mapping file's gr00t keys; bad ones refused naming the key") {
  PolicyOptions po;
  po.threads = 1;
  const ModelConfig c = Policy::load(test::data_path("golden_flow"), po)->model().config();
  const serve::Mapping m = serve::default_mapping(c);
  CHECK(m.gr00t.video == std::vector<std::string>{"front", "wrist"});
  REQUIRE(m.gr00t.state.size() == 2);
  CHECK(m.gr00t.state[0].key == "eef");
  CHECK(m.gr00t.state[0].dim == 6);
  CHECK(m.gr00t.state[1].dim == 2);
  REQUIRE(m.gr00t.action.size() == 2);
  CHECK(m.gr00t.action[1].key == "gripper");
  CHECK(m.gr00t.action[1].dim == 1);
  CHECK(m.gr00t.language == "annotation.human.task_description");
  ModelConfig other = c;
  other.head.state_dim = 5;
  const serve::Mapping mo = serve::default_mapping(other);
  REQUIRE(mo.gr00t.state.size() == 1);
  CHECK(mo.gr00t.state[0].key == "state");
  CHECK(mo.gr00t.action[0].key == "action");
  CHECK(mo.gr00t.action[0].dim == 7);

  const serve::Mapping f = serve::parse_mapping(R"({"gr00t": {"video": ["ego_view", "wrist_view"],
      "state": [{"key": "single_arm", "dim": 7}, {"key": "gripper", "dim": 1}], "language": "task",
      "action": [{"key": "joints", "dim": 7}]}})", "m.json", c);
  CHECK(f.gr00t.video[0] == "ego_view");
  CHECK(f.gr00t.state[0].key == "single_arm");
  CHECK(f.gr00t.language == "task");
  CHECK(f.gr00t.action[0].dim == 7);
  CHECK(serve::mapping_to_json(f)["gr00t"]["action"][0]["key"] == "joints");

  auto refuses = [&](const std::string& text, const std::vector<std::string>& fragments) {
    INFO(text);
    test::check_error_mentions([&] { serve::parse_mapping(text, "m.json", c); }, fragments);
  };
  refuses(R"({"gr00t": {"videos": []}})", {"m.json: gr00t.videos: unknown key"});
  refuses(R"({"gr00t": {"video": ["a"]}})", {"gr00t.video: 1 key(s), the model has 2 camera(s)"});
  refuses(R"({"gr00t": {"video": ["a", "a"]}})", {"gr00t.video[1]: key 'a' is used twice"});
  refuses(R"({"gr00t": {"state": [{"key": "s", "dim": 7}]}})", {"gr00t.state: the dims add up to 7, the model's head.state_dim is 8"});
  refuses(R"({"gr00t": {"action": [{"key": "a", "dim": 0}, {"key": "b", "dim": 7}]}})", {"gr00t.action[0].dim: expected an integer in [1, 7]"});
  refuses(R"({"gr00t": {"action": [{"key": "a", "dim": 3}, {"key": "a", "dim": 4}]}})", {"gr00t.action[1].key: key 'a' is used twice"});
  refuses(R"({"gr00t": {"state": "s"}})", {"gr00t.state: expected a non-empty list"});
  refuses(R"({"gr00t": []})", {"m.json: gr00t: expected an object"});
}

TEST_CASE("serve gr00t server: ping, get_modality_config, then get_action equal to an in-process Policy::step, bit for bit") {
  TestGr00tServer ts("", "", size_t{16} << 20, 9);
  CHECK(ts.port() > 0);
  CHECK(ts.server->address() == "tcp://127.0.0.1:" + std::to_string(ts.port()));
  ZmqClient c(ts.port());
  Reply ping;
  parse_reply(c.call(request("ping")), ping);
  CHECK(ping.text(0, "status") == "ok");
  CHECK(ping.text(0, "message") == "Server is running");

  Reply mc;
  parse_reply(c.call(request("get_modality_config")), mc);
  REQUIRE(mc.error().empty());
  const serve::MsgDocument& d = mc.doc();
  auto as_json = [&](const char* modality) {
    const uint32_t m = mc.find(0, modality);
    REQUIRE(m != serve::MsgDocument::kNone);
    CHECK(d.node(d.find(m, "__ModalityConfig_class__", "m")).v.b);
    CHECK(d.node(d.find(m, "__ModalityConfig__", "m")).v.b);
    return d.find(m, "as_json", "m");
  };
  auto strings = [&](uint32_t list) {
    std::vector<std::string> v;
    for (uint32_t i = 0, k = d.first_child(list); i < d.node(list).count; ++i, k = d.next(k)) v.push_back(std::string(d.bytes(k)));
    return v;
  };
  CHECK(strings(d.find(as_json("video"), "modality_keys", "m")) == std::vector<std::string>{"front", "wrist"});
  CHECK(strings(d.find(as_json("state"), "modality_keys", "m")) == std::vector<std::string>{"eef", "gripper"});
  CHECK(strings(d.find(as_json("action"), "modality_keys", "m")) == std::vector<std::string>{"eef", "gripper"});
  CHECK(strings(d.find(as_json("language"), "modality_keys", "m")) == std::vector<std::string>{"annotation.human.task_description"});
  CHECK(d.node(d.find(as_json("action"), "delta_indices", "m")).count == 6);  // the horizon
  CHECK(d.node(d.find(as_json("action"), "action_configs", "m")).count == 2);
  const uint32_t evla = mc.find(0, "evla");
  CHECK(mc.text(evla, "protocol") == "gr00t");
  CHECK(mc.text(evla, "model") == "golden-flow");
  CHECK(mc.number(evla, "horizon") == 6);
  CHECK(mc.number(evla, "action_dim") == 7);
  CHECK(mc.number(evla, "control_hz") == 10);
  CHECK(mc.number(evla, "seed") == 9);
  CHECK(d.node(mc.find(evla, "action_units")).count == 7);

  const eval::OwnedObservation o = test::golden_observation();
  const std::vector<float> expected = in_process_chunk(o, 9);
  for (int call = 0; call < 3; ++call) {
    INFO("call " << call);
    Reply r;
    // Two frames on the second call: the last one is used.
    parse_reply(c.call(get_action(observation_map(gr00t_observation(o, call == 1 ? 2 : 1)))), r);
    const std::vector<float> got = reply_chunk(r);
    REQUIRE(got.size() == expected.size());
    CHECK(std::memcmp(got.data(), expected.data(), got.size() * sizeof(float)) == 0);
    const uint32_t info = reply_info(r);
    CHECK(r.number(info, "episode_step") == call);
    CHECK(r.number(info, "server_infer_ms") >= r.number(info, "policy_infer_ms"));
    CHECK(r.text(info, "reset") == "none");
  }
  // Arrays in msgpack_numpy's form (later GR00T clients): the same chunk, answered in that form.
  for (int frames : {1, 2}) {
    Reply r;
    parse_reply(c.call(get_action(observation_map(gr00t_observation(o, frames, true)))), r);
    const std::vector<float> got = reply_chunk(r, 6, serve::ArrayForm::MsgpackNumpy);
    CHECK(std::memcmp(got.data(), expected.data(), got.size() * sizeof(float)) == 0);
  }
  // The endpoint defaults to get_action, as in GR00T's server.
  test::MsgMap no_endpoint;
  no_endpoint.raw("data", test::MsgMap().raw("observation", observation_map(gr00t_observation(o))).bytes());
  Reply r;
  parse_reply(c.call(no_endpoint.bytes()), r);
  CHECK(reply_chunk(r).size() == expected.size());
  CHECK(ts.server->counters().actions == 6);
  CHECK(ts.server->counters().errors == 0);
  CHECK(ts.server->take_server_latency().count == 6);
  CHECK(ts.server->take_policy_latency().count == 6);
}

TEST_CASE("serve gr00t server: reset starts a new episode: the next step equals a fresh session's") {
  const eval::OwnedObservation a = test::golden_observation();
  const eval::OwnedObservation b = moved(a);
  TestGr00tServer fresh_server("stride-3");
  ZmqClient fresh(fresh_server.port());
  Reply rf;
  parse_reply(fresh.call(get_action(observation_map(gr00t_observation(b)))), rf);
  const std::vector<float> fresh_b = reply_chunk(rf);

  TestGr00tServer ts("stride-3");
  ZmqClient c(ts.port());
  Reply r;
  parse_reply(c.call(get_action(observation_map(gr00t_observation(a)))), r);
  parse_reply(c.call(get_action(observation_map(gr00t_observation(b)))), r);
  CHECK(r.number(reply_info(r), "backbone_level") == 3);  // stride-3 reuses at its second call
  CHECK(reply_chunk(r) != fresh_b);                        // so the check below can fail
  Reply reset;
  parse_reply(c.call(request("reset", test::MsgMap().raw("options", std::string("\xc0", 1)).bytes())), reset);
  CHECK(reset.error().empty());
  CHECK(reset.doc().node(0).type == serve::MsgType::Map);
  CHECK(reset.doc().node(0).count == 0);
  parse_reply(c.call(get_action(observation_map(gr00t_observation(b)))), r);
  CHECK(r.number(reply_info(r), "episode_step") == 0);
  CHECK(r.number(reply_info(r), "backbone_level") == 0);
  CHECK(reply_chunk(r) == fresh_b);
  parse_reply(c.call(request("reset")), reset);  // without data, as GR00T's client may send it
  CHECK(reset.error().empty());
  CHECK(ts.server->counters().resets == 2);
}

TEST_CASE("serve gr00t server: bad requests get {error} naming the problem, and the server answers the next one") {
  TestGr00tServer ts("", "", size_t{256} << 10);
  const eval::OwnedObservation o = test::golden_observation();
  const std::vector<float> expected = in_process_chunk(o, 0);
  const int h = 16, w = 24;
  const std::string good = get_action(observation_map(gr00t_observation(o)));
  auto with_video = [&](const std::string& front) {
    Gr00tObs g = gr00t_observation(o);
    g.video.remove("front").raw("front", front);
    return get_action(observation_map(g));
  };
  auto with_eef = [&](const std::string& eef) {
    Gr00tObs g = gr00t_observation(o);
    g.state.remove("eef").raw("eef", eef);
    return get_action(observation_map(g));
  };
  std::vector<float> nan_state(o.state.begin(), o.state.begin() + 6);
  nan_state[3] = std::nanf("");
  const std::vector<uint8_t> px2(size_t(2) * h * w * 3, 7);
  const std::vector<float> fimg(size_t(h) * w * 3, 0.5f);
  const int64_t big_eef[6] = {};
  Gr00tObs no_wrist = gr00t_observation(o);
  no_wrist.video.remove("wrist");
  Gr00tObs two_prompts = gr00t_observation(o);
  two_prompts.language.remove("annotation.human.task_description")
      .raw("annotation.human.task_description", packed([](auto& pk) {
             pk.pack_array(2);
             pk.pack_array(1);
             pk.pack(std::string("a"));
             pk.pack_array(1);
             pk.pack(std::string("b"));
           }));
  Gr00tObs empty_prompt = gr00t_observation(o);
  empty_prompt.language.remove("annotation.human.task_description")
      .raw("annotation.human.task_description", str_list_list(""));
  Gr00tObs no_state = gr00t_observation(o);
  test::MsgMap obs_without_state;
  obs_without_state.raw("video", no_state.video.bytes()).raw("language", no_state.language.bytes());
  const std::string openpi_form = test::MsgMap::pack_array("<f4", {1, 1, 6}, o.state.data(), 24);
  const std::string oversized = get_action(test::MsgMap()
                                               .raw("video", gr00t_observation(o).video.bytes())
                                               .raw("padding", gr00t_array(npy("|u1", {300000}, std::string(300000, 'x').data(), 300000)))
                                               .bytes());
  std::string deep(70, '\x91');
  deep += '\xc0';
  struct Case {
    const char* name;
    std::string bytes;
    std::string fragment;
  };
  const std::vector<Case> cases = {
      {"pickle payload", std::string("\x80\x04\x95\x10\x00\x00\x00", 7) + "junk", "request: a pickle payload (protocol 4). This server speaks GR00T's msgpack protocol"},
      {"torch.save payload", std::string("PK\x03\x04", 4) + "archive", "a torch.save (zip) payload"},
      {"unknown endpoint", request("get_actions"), "Unknown endpoint: 'get_actions' (served: ping, reset, get_action, get_modality_config)"},
      {"kill", request("kill"), "endpoint 'kill' is not served"},
      {"endpoint not a string", test::MsgMap().boolean("endpoint", true).bytes(), "endpoint: expected a string, got the boolean true"},
      {"missing data", request("get_action"), "data: missing key (get_action takes"},
      {"missing observation", request("get_action", test::MsgMap().raw("options", std::string("\xc0", 1)).bytes()), "observation: missing key"},
      {"missing modality", get_action(obs_without_state.bytes()), "observation.state: missing key"},
      {"missing observation key", get_action(observation_map(no_wrist)), "video.wrist: missing key (camera 1 of 2, mapping gr00t.video)"},
      {"wrong dtype (float video)", with_video(f32_array({1, 1, h, w, 3}, fimg.data(), fimg.size())), "video.front: dtype <f4, video must be |u1"},
      {"wrong dtype (int state)", with_eef(gr00t_array(npy("<i8", {1, 1, 6}, big_eef, 48))), "state.eef: dtype <i8, the state must be <f4"},
      {"wrong shape (state)", with_eef(f32_array({1, 1, 5}, o.state.data(), 5)), "state.eef: shape [1, 1, 5], expected (B, T, D) = (1, T, 6)"},
      {"wrong rank (video)", with_video(gr00t_array(npy("|u1", {1, h, w, 3}, o.pixels[0].data(), o.pixels[0].size()))), "video.front: shape [1, 16, 24, 3], expected (B, T, height, width, 3)"},
      {"image size", with_video(gr00t_array(npy("|u1", {1, 1, 8, 12, 3}, px2.data(), 8 * 12 * 3))), "video.front: 8x12 pixels, the model expects 16x24"},
      {"B != 1", with_video(gr00t_array(npy("|u1", {2, 1, h, w, 3}, px2.data(), px2.size()))), "video.front: batch size 2 (shape [2, 1, 16, 24, 3]): this server steps one robot per request, B must be 1"},
      {"language B != 1", get_action(observation_map(two_prompts)), "language.annotation.human.task_description: batch size 2"},
      {"empty instruction", get_action(observation_map(empty_prompt)), "language.annotation.human.task_description: empty instruction"},
      {"NaN state", with_eef(f32_array({1, 1, 6}, nan_state.data(), 6)), "state.eef: [3] is NaN: the state must be finite"},
      {"openpi array form", with_eef(openpi_form), "state.eef: an openpi msgpack-numpy array (__ndarray__)"},
      {"truncated npy", with_eef(gr00t_array(npy("<f4", {1, 1, 6}, o.state.data(), 20))), "state.eef: shape [1, 1, 6] of <f4 needs 24 bytes, the npy data has 20 (truncated)"},
      {"truncated msgpack", good.substr(0, good.size() - 10), "msgpack: truncated message"},
      {"malformed msgpack", std::string("\xc1\x00", 2), "msgpack: malformed message at byte 0"},
      {"oversize message", oversized, "msgpack: message of"},
      {"nesting too deep", test::MsgMap().str("endpoint", "ping").raw("extra", deep).bytes(), "msgpack: nested deeper than 64 levels"},
      {"not a map", std::string("\x92\x01\x02", 3), "request: expected a msgpack map"},
  };
  ZmqClient c(ts.port());
  for (const Case& k : cases) {
    INFO(k.name);
    Reply bad;
    parse_reply(c.call(k.bytes), bad);
    CHECK_MESSAGE(bad.error().find(k.fragment) != std::string::npos, "got: " << bad.error());
    // The same client's next request is answered correctly.
    Reply r;
    parse_reply(c.call(good), r);
    const std::vector<float> got = reply_chunk(r);
    CHECK(std::memcmp(got.data(), expected.data(), got.size() * sizeof(float)) == 0);
  }
  {  // A multipart request: one error reply, then the next request is served.
    Reply bad;
    parse_reply(c.call_multipart({request("ping"), request("ping")}), bad);
    CHECK(bad.error().find("a multipart message of 2 parts") != std::string::npos);
    Reply r;
    parse_reply(c.call(request("ping")), r);
    CHECK(r.text(0, "status") == "ok");
  }
  const serve::Gr00tCounters n = ts.server->counters();
  CHECK(n.errors == cases.size() + 1);
  CHECK(n.actions == cases.size());
  CHECK(ts.log_text().find("serve gr00t: error: state.eef: [3] is NaN: the state must be finite") != std::string::npos);
}

TEST_CASE("serve gr00t server: with an API token, a request without it or with another gets Unauthorized") {
  TestGr00tServer ts("", "s3cret");
  ZmqClient c(ts.port());
  for (const std::string& bytes : {request("ping"), request("ping", "", "s3cre"), request("ping", "", "s3cret!"),
                                   test::MsgMap().str("endpoint", "ping").boolean("api_token", true).bytes()}) {
    Reply r;
    parse_reply(c.call(bytes), r);
    CHECK(r.error() == "Unauthorized: Invalid API token");
  }
  Reply r;
  parse_reply(c.call(request("ping", "", "s3cret")), r);
  CHECK(r.text(0, "status") == "ok");
  parse_reply(c.call(get_action(observation_map(gr00t_observation(test::golden_observation())), "s3cret")), r);
  CHECK(reply_chunk(r).size() == 42);
  CHECK(ts.server->counters().unauthorized == 4);
}

TEST_CASE("serve gr00t server: policy steps allocate nothing on the step thread after warm-up") {
  if (!diag::alloc_counting_available()) {
    MESSAGE("SKIPPED serve gr00t allocations: malloc counting is unavailable under sanitizers");
    return;
  }
  for (const char* scheduler : {"", "threshold"}) {
    INFO("scheduler '" << std::string(scheduler) << "'");
    TestGr00tServer ts(scheduler);
    ZmqClient c(ts.port());
    eval::OwnedObservation o = test::golden_observation();
    std::vector<std::string> msgs;
    for (int t = 0; t < 12; ++t) {
      o.state[0] += 0.004f;
      msgs.push_back(get_action(observation_map(gr00t_observation(o))));
    }
    Reply r;
    parse_reply(c.call(msgs[0]), r);  // the server's first request (its buffers grow once)
    serve::StepThread& steps = ts.pool->steps();
    uint64_t before = 0, after = 0;
    steps.run([&] { before = diag::thread_alloc_count(); });
    for (size_t i = 1; i < msgs.size(); ++i) {
      parse_reply(c.call(msgs[i]), r);
      CHECK(reply_chunk(r).size() == 42);
    }
    steps.run([&] { after = diag::thread_alloc_count(); });
    CHECK(after - before == 0);
    // The counter sees allocations on that thread (the check above could fail).
    steps.run([&] { before = diag::thread_alloc_count(); });
    steps.run([&] { std::vector<int>* volatile v = new std::vector<int>(100); delete v; });
    steps.run([&] { after = diag::thread_alloc_count(); });
    CHECK(after - before >= 2);
  }
}

TEST_CASE("serve gr00t server: stop() returns and gives the session back; binding a used port is an error naming it") {
  auto ts = std::make_unique<TestGr00tServer>();
  ZmqClient c(ts->port());
  Reply r;
  parse_reply(c.call(request("ping")), r);
  CHECK(ts->pool->in_use() == 1);  // the server holds the one session
  serve::Gr00tServerOptions so;
  so.port = ts->port();
  so.log = [](const std::string&) {};
  test::check_error_mentions([&] { serve::Gr00tServer(*ts->pool, so); }, {"cannot listen on 127.0.0.1:" + std::to_string(so.port)});
  ts->server->stop();
  ts->server->stop();  // idempotent
  CHECK(ts->pool->in_use() == 0);
  so.host = "not a host";
  so.port = 0;
  test::check_error_mentions([&] { serve::Gr00tServer(*ts->pool, so); }, {"--host 'not a host': not an IP address"});
}
