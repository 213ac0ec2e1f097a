// serve/openpi_server.h over real sockets: openpi's websocket protocol on an ephemeral port of
// 127.0.0.1, driven by a Beast client (tests/serve_client.h). Metadata on connect; actions
// equal to an in-process Policy::step bit for bit; every bad input answered with a text frame
// naming it and close code 1011 while another client keeps getting correct answers; the
// max-clients refusal (503), the API key (401), /healthz, episode resets, stop().
#include <doctest/doctest.h>

#include <cstring>
#include <mutex>

#include "runtime/policy.h"
#include "scheduler/factory.h"
#include "scheduler/scheduled_policy.h"
#include "serve/msgpack_numpy.h"
#include "serve/openpi_server.h"
#include "serve/session_pool.h"
#include "tests/serve_client.h"
#include "tests/serve_helpers.h"

using namespace evla;
using test::Frame;
using test::WsClient;

namespace {

struct TestServer : test::GoldenPoolAndLog {
  std::unique_ptr<serve::OpenpiServer> server;

  explicit TestServer(int sessions, const std::string& scheduler = "", const std::string& api_key = "",
                      size_t max_bytes = size_t{16} << 20, uint64_t seed = 0, double handshake_s = 10, double idle_s = 0)
      : GoldenPoolAndLog(sessions, scheduler, seed) {
    serve::OpenpiServerOptions so;
    so.port = 0;
    so.api_key = api_key;
    so.limits.max_bytes = max_bytes;
    so.handshake_timeout_s = handshake_s;
    so.idle_timeout_s = idle_s;
    so.log = log_sink();
    server = std::make_unique<serve::OpenpiServer>(*pool, so);
    server->start();
  }
  int port() const { return server->port(); }
};

struct Response {
  serve::MsgDocument doc;
  std::string bytes;
  uint32_t find(const std::string& key) const { return doc.find(0, key, "response"); }
  std::vector<float> actions() const {
    const serve::NdArray a = serve::decode_ndarray(doc, find("actions"), "actions");
    std::vector<float> v(static_cast<size_t>(a.count()));
    std::memcpy(v.data(), a.data.data(), a.data.size());
    return v;
  }
  double number(uint32_t map, const std::string& key) const {
    const serve::MsgNode& n = doc.node(doc.find(map, key, "response"));
    return n.type == serve::MsgType::Float ? n.v.f : n.type == serve::MsgType::UInt ? double(n.v.u) : double(n.v.i);
  }
  std::string text(uint32_t map, const std::string& key) const { return std::string(doc.bytes(doc.find(map, key, "response"))); }
};

// Parses a binary frame; fails the test case for anything else.
void parse_response(const Frame& f, Response& r) {
  REQUIRE_MESSAGE(f.kind == Frame::Binary, "frame kind " << int(f.kind) << ": " << f.data);
  r.bytes = f.data;
  r.doc.parse(test::as_bytes(r.bytes));
}

std::vector<float> in_process_chunk(const eval::OwnedObservation& o, uint64_t seed) {
  PolicyOptions po;
  po.threads = 1;
  auto p = Policy::load(test::data_path("golden_flow"), po);
  p->reset(seed);
  ActionChunk c = p->make_chunk();
  p->step(o.view(), c);
  return c.data;
}

std::string nested_value(int depth) {
  std::string s(static_cast<size_t>(depth), '\x91');  // fixarray of one item, depth times
  return s + '\xc0';
}

}  // namespace

TEST_CASE("serve server: metadata on connect, then actions equal to an in-process Policy::step, bit for bit") {
  TestServer ts(2, "", "", size_t{16} << 20, 9);
  CHECK(ts.port() > 0);
  CHECK(ts.server->address() == "ws://127.0.0.1:" + std::to_string(ts.port()));
  WsClient c(ts.port());
  REQUIRE_MESSAGE(c.open(), c.status << " " << c.error);
  Response meta;
  parse_response(c.recv(), meta);
  CHECK(meta.text(0, "protocol") == "openpi");
  CHECK(meta.text(0, "model") == "golden-flow");
  CHECK(meta.number(0, "horizon") == 6);
  CHECK(meta.number(0, "action_dim") == 7);
  CHECK(meta.number(0, "state_dim") == 8);
  CHECK(meta.number(0, "control_hz") == 10);
  CHECK(meta.number(0, "seed") == 9);
  CHECK(meta.text(0, "scheduler") == "none");
  const uint32_t image = meta.find("image");
  CHECK(meta.number(image, "height") == 16);
  CHECK(meta.number(image, "width") == 24);
  CHECK(meta.number(image, "cameras") == 2);
  const uint32_t mapping = meta.find("mapping");
  const uint32_t cams = meta.doc.find(mapping, "cameras", "m");
  CHECK(meta.doc.bytes(meta.doc.first_child(cams)) == "observation/image");
  CHECK(meta.doc.bytes(meta.doc.next(meta.doc.first_child(cams))) == "observation/wrist_image");
  CHECK(meta.text(mapping, "prompt") == "prompt");

  const eval::OwnedObservation o = test::golden_observation();
  const std::vector<float> expected = in_process_chunk(o, 9);
  for (int call = 0; call < 3; ++call) {
    INFO("call " << call);
    Response r;
    parse_response(c.infer(test::openpi_observation(o).bytes()), r);
    const std::vector<float> got = r.actions();
    REQUIRE(got.size() == expected.size());
    CHECK(std::memcmp(got.data(), expected.data(), got.size() * sizeof(float)) == 0);
    const serve::NdArray a = serve::decode_ndarray(r.doc, r.find("actions"), "actions");
    CHECK(a.shape_text() == "[6, 7]");
    const uint32_t st = r.find("server_timing"), pt = r.find("policy_timing"), ev = r.find("evla");
    REQUIRE(st != serve::MsgDocument::kNone);
    REQUIRE(pt != serve::MsgDocument::kNone);
    REQUIRE(ev != serve::MsgDocument::kNone);
    CHECK(r.number(st, "infer_ms") > 0);
    CHECK(r.number(st, "infer_ms") >= r.number(pt, "infer_ms"));
    CHECK((r.doc.find(st, "prev_total_ms", "t") != serve::MsgDocument::kNone) == (call > 0));
    CHECK(r.number(ev, "episode_step") == call);
    CHECK(r.number(ev, "backbone_level") == 0);
    CHECK(r.number(ev, "flops") == doctest::Approx(r.number(ev, "full_flops")));
    CHECK(r.text(ev, "reset") == "none");
  }
  c.close();
  CHECK(ts.pool->wait_in_use_at_most(0, 10));
  CHECK(ts.server->counters().requests == 3);
  CHECK(ts.server->take_server_latency().count == 3);
  CHECK(ts.server->take_policy_latency().count == 3);
  CHECK(ts.server->take_server_latency().count == 0);  // taken
}

TEST_CASE("serve server: bad input gets a text frame naming it and close 1011; another client goes on") {
  TestServer ts(3, "", "", size_t{256} << 10);
  const eval::OwnedObservation o = test::golden_observation();
  const std::vector<float> expected = in_process_chunk(o, 0);
  WsClient steady(ts.port());
  REQUIRE(steady.open());
  REQUIRE(steady.recv().kind == Frame::Binary);

  std::vector<float> nan_state = o.state;
  nan_state[3] = std::nanf("");
  const uint8_t big[32 * 32 * 3] = {};
  const std::vector<float> float_image(16 * 24 * 3, 0.5f);
  const std::string good = test::openpi_observation(o).bytes();
  const std::string oversized = test::openpi_observation(o).raw("padding", test::MsgMap::pack_array("|u1", {300000}, std::string(300000, 'x').data(), 300000)).bytes();
  struct Case {
    const char* name;
    std::string bytes;
    std::string fragment;
    bool text = false;
  };
  const std::vector<Case> cases = {
      {"malformed msgpack", std::string("\xc1\x00", 2), "msgpack: malformed message at byte 0"},
      {"truncated message", good.substr(0, good.size() - 10), "msgpack: truncated message"},
      {"truncated array", test::openpi_observation(o).remove("observation/state").array("observation/state", "<f4", {8}, o.state.data(), 28).bytes(),
       "observation/state: shape [8] of <f4 needs 32 bytes, data has 28 (truncated)"},
      {"oversized message", oversized, "observation: message larger than the limit of 262144 bytes"},
      {"wrong dtype", test::openpi_observation(o).remove("observation/image").array("observation/image", "<f4", {16, 24, 3}, float_image.data(), float_image.size() * 4).bytes(),
       "observation/image: dtype <f4, images must be |u1"},
      {"wrong rank", test::openpi_observation(o).remove("observation/state").array("observation/state", "<f4", {2, 4}, o.state.data(), 32).bytes(),
       "observation/state: shape [2, 4], the state must be a vector (rank 1)"},
      {"wrong shape", test::openpi_observation(o).remove("observation/wrist_image").u8_image("observation/wrist_image", 16, 24, big, 4).bytes(),
       "observation/wrist_image: shape [16, 24, 4], expected [height, width, 3] = [16, 24, 3]"},
      {"image size mismatch", test::openpi_observation(o).remove("observation/image").u8_image("observation/image", 32, 32, big).bytes(),
       "observation/image: 32x32 pixels, the model expects 16x24"},
      {"NaN state", test::openpi_observation(o).remove("observation/state").f32("observation/state", nan_state).bytes(),
       "observation/state: [3] is NaN"},
      {"missing key", test::openpi_observation(o).remove("prompt").bytes(), "prompt: missing key"},
      {"nesting too deep", test::openpi_observation(o).raw("extra", nested_value(70)).bytes(), "msgpack: nested deeper than 64 levels"},
      {"unknown reset value", test::openpi_observation(o).str("reset", "yes").bytes(), "reset: expected true or false (starts a new episode), got the string 'yes'"},
      {"not a map", std::string("\x92\x01\x02", 3), "observation: expected a msgpack map"},
      {"too many words", test::openpi_observation(o).remove("prompt").str("prompt", "a b c d e f g h i j k").bytes(),
       "prompt (the instruction: 11 words, more than the limit of 8"},
      {"text frame", "{\"observation/state\": [1, 2]}", "a text frame; the openpi protocol sends observations as binary msgpack", true},
  };
  for (const Case& k : cases) {
    INFO(k.name);
    WsClient bad(ts.port());
    REQUIRE_MESSAGE(bad.open(), bad.status << " " << bad.error);
    REQUIRE(bad.recv().kind == Frame::Binary);
    REQUIRE(bad.send(k.bytes, k.text));
    const Frame f = bad.recv();
    CHECK(f.kind == Frame::Text);
    CHECK_MESSAGE(f.data.find(k.fragment) != std::string::npos, "got: " << f.data);
    const Frame closed = bad.recv();
    CHECK(closed.kind == Frame::Closed);
    CHECK(closed.close_code == 1011);
    // The other client, connected all along, still gets the right chunk.
    Response r;
    parse_response(steady.infer(good), r);
    const std::vector<float> got = r.actions();
    CHECK(std::memcmp(got.data(), expected.data(), got.size() * sizeof(float)) == 0);
    REQUIRE(ts.pool->wait_in_use_at_most(1, 10));  // the bad client's session is back in the pool
  }
  CHECK(ts.server->counters().errors == cases.size());
  CHECK(ts.log_text().find("error: observation/state: [3] is NaN: the state must be finite (closing with 1011)") != std::string::npos);
  // A client whose session saw an error starts fresh: the same answer as a new session.
  WsClient after(ts.port());
  REQUIRE(after.open());
  REQUIRE(after.recv().kind == Frame::Binary);
  Response r;
  parse_response(after.infer(good), r);
  CHECK(r.actions() == expected);
}

TEST_CASE("serve server: more clients than --max-clients get HTTP 503 at the handshake") {
  TestServer ts(2);
  WsClient a(ts.port()), b(ts.port());
  REQUIRE(a.open());
  REQUIRE(b.open());
  CHECK(a.recv().kind == Frame::Binary);
  CHECK(b.recv().kind == Frame::Binary);
  WsClient c(ts.port());
  CHECK(!c.open());
  CHECK(c.status == 503);
  CHECK(c.body.find("--max-clients 2") != std::string::npos);
  CHECK(ts.server->counters().refused_busy == 1);
  // The two connected clients are unaffected; when one leaves, a new client gets its session.
  const eval::OwnedObservation o = test::golden_observation();
  Response r;
  parse_response(b.infer(test::openpi_observation(o).bytes()), r);
  CHECK(r.actions() == in_process_chunk(o, 0));
  a.close();
  REQUIRE(ts.pool->wait_in_use_at_most(1, 10));
  WsClient d(ts.port());
  REQUIRE(d.open());
  CHECK(d.recv().kind == Frame::Binary);
}

TEST_CASE("serve server: with an API key, a handshake without it or with another gets 401") {
  TestServer ts(1, "", "s3cret");
  WsClient none(ts.port());
  CHECK(!none.open());
  CHECK(none.status == 401);
  CHECK(none.body.find("Authorization: Api-Key") != std::string::npos);
  WsClient wrong(ts.port(), "s3cre");
  CHECK(wrong.status == 401);
  CHECK(ts.server->counters().refused_auth == 2);
  WsClient right(ts.port(), "s3cret");
  REQUIRE(right.open());
  CHECK(right.recv().kind == Frame::Binary);
  // /healthz needs no key.
  CHECK(test::http_request(ts.port(), test::http::verb::get, "/healthz").status == 200);
}

TEST_CASE("serve server: GET /healthz answers 200 OK on the same port") {
  TestServer ts(1);
  const test::HttpReply h = test::http_request(ts.port(), test::http::verb::get, "/healthz");
  CHECK(h.status == 200);
  CHECK(h.body == "OK\n");
  CHECK(test::http_request(ts.port(), test::http::verb::get, "/healthz?probe=1").status == 200);
  CHECK(test::http_request(ts.port(), test::http::verb::get, "http://127.0.0.1/healthz").status == 200);  // via a proxy
  CHECK(test::http_request(ts.port(), test::http::verb::post, "/healthz").status == 405);
  const test::HttpReply other = test::http_request(ts.port(), test::http::verb::get, "/");
  CHECK(other.status == 426);
  CHECK(other.body.find("websocket") != std::string::npos);
  CHECK(ts.server->counters().health == 4);
  CHECK(ts.pool->in_use() == 0);  // plain HTTP requests take no session
}

TEST_CASE("serve server: the reset key starts a new episode: the next step equals a fresh session's") {
  TestServer ts(3, "stride-3");
  const eval::OwnedObservation a = test::golden_observation();
  eval::OwnedObservation b = a;
  for (auto& px : b.pixels)
    for (size_t i = 0; i < px.size(); i += 3) px[i] = uint8_t(px[i] + 40);
  b.state[0] += 0.02f;
  auto meta_then = [&](WsClient& c) {
    REQUIRE(c.open());
    Response m;
    parse_response(c.recv(), m);
    CHECK(m.text(0, "scheduler") == "stride-3");
  };
  WsClient fresh(ts.port()), kept(ts.port()), reset(ts.port());
  meta_then(fresh);
  meta_then(kept);
  meta_then(reset);
  Response rf, rk, rr;
  parse_response(fresh.infer(test::openpi_observation(b).bytes()), rf);
  parse_response(kept.infer(test::openpi_observation(a).bytes()), rk);
  parse_response(kept.infer(test::openpi_observation(b).bytes()), rk);
  CHECK(rk.number(rk.find("evla"), "backbone_level") == 3);  // stride-3 reuses at its second call
  CHECK(rk.actions() != rf.actions());
  parse_response(reset.infer(test::openpi_observation(a).bytes()), rr);
  parse_response(reset.infer(test::openpi_observation(b).boolean("reset", true).bytes()), rr);
  const uint32_t ev = rr.find("evla");
  CHECK(rr.text(ev, "reset") == "key");
  CHECK(rr.number(ev, "episode_step") == 0);
  CHECK(rr.number(ev, "backbone_level") == 0);
  CHECK(rr.actions() == rf.actions());
}

TEST_CASE("serve server: stop() ends connected clients and returns; binding a used port is an error naming it") {
  auto ts = std::make_unique<TestServer>(2);
  WsClient c(ts->port());
  REQUIRE(c.open());
  REQUIRE(c.recv().kind == Frame::Binary);
  const int port = ts->port();
  serve::OpenpiServerOptions so;
  so.port = port;
  so.log = [](const std::string&) {};
  test::check_error_mentions([&] { serve::OpenpiServer(*ts->pool, so); },
                             {"cannot listen on 127.0.0.1:" + std::to_string(port)});
  ts->server->stop();
  ts->server->stop();  // idempotent
  const Frame f = c.recv(10);
  CHECK((f.kind == Frame::Closed || f.kind == Frame::Failed));
  CHECK(ts->pool->in_use() == 0);
  so.host = "not a host name";
  so.port = 0;
  test::check_error_mentions([&] { serve::OpenpiServer(*ts->pool, so); }, {"--host 'not a host name': not an IP address or host name"});
}

TEST_CASE("serve server: a client silent in its handshake, or idle past --idle-timeout, is disconnected") {
  TestServer ts(1, "", "", size_t{16} << 20, 0, 1.0, 0.5);  // a handshake within 1 s, idle 0.5 s
  test::asio::io_context ioc;
  test::tcp::socket raw(ioc);
  const test::tcp::endpoint ep(test::asio::ip::make_address("127.0.0.1"), static_cast<unsigned short>(ts.port()));
  REQUIRE(!test::run_op(ioc, raw, [&](auto h) { raw.async_connect(ep, h); }));
  char byte = 0;
  // Nothing sent: the server's deadline closes the socket (a read ends with EOF, not our timeout).
  const auto ec = test::run_op(ioc, raw, [&](auto h) { raw.async_read_some(test::asio::buffer(&byte, 1), h); }, 10);
  CHECK(ec == test::asio::error::eof);
  WsClient idle(ts.port());
  REQUIRE(idle.open());
  REQUIRE(idle.recv().kind == Frame::Binary);
  const Frame f = idle.recv(10);  // the client sends nothing more
  CHECK((f.kind == Frame::Failed || f.kind == Frame::Closed));
  CHECK(!f.timed_out);
  CHECK(ts.pool->wait_in_use_at_most(0, 10));
  CHECK(ts.log_text().find("timed out, disconnecting") != std::string::npos);
}
