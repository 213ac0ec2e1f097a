// The client side of evla serve (serve/remote_policy.h) and `evla eval --remote`'s agent
// (eval/remote_agent.h): whole simulated episodes driven through an openpi and a GR00T server
// give the in-process PolicyAgent's chunks bit for bit, with a scheduler and per-episode seeds;
// the episode keys (episode_seed, episode_steps, GR00T's reset options) and the URL parser.
#include <doctest/doctest.h>

#include <cstring>
#include <mutex>

#include "eval/policy_agent.h"
#include "eval/remote_agent.h"
#include "scheduler/factory.h"
#include "serve/gr00t_protocol.h"
#include "serve/gr00t_server.h"
#include "serve/openpi_server.h"
#include "serve/remote_policy.h"
#include "serve/session.h"
#include "serve/session_pool.h"
#include "sim/runner.h"
#include "tests/serve_helpers.h"

using namespace evla;

namespace {

const char* kScheduler = "stride-3";

serve::PoolOptions pool_options(const std::string& model) {
  serve::PoolOptions po;
  po.model_dir = model;
  po.policy.threads = 1;
  po.policy.noise_scale = 1.f;  // the noise, and so the episode seed, changes the chunk
  po.sessions = 1;
  po.session.scheduler = kScheduler;
  po.session.ladder.head_shift = 1;  // aligned head reuse at one call per tick
  po.session.ladder.probe = sched::ProbeMode::LastProbe;
  po.session.seed = 999;             // every episode below sends its own
  po.session.episode_steps = 7;
  return po;
}

// Records every chunk an agent returns.
class Recorder : public sim::Agent {
 public:
  explicit Recorder(sim::Agent& inner) : inner_(inner) {}
  void reset(uint64_t seed) override { inner_.reset(seed); }
  sim::StepResult act(const sim::SimObservation& obs, float* chunk) override {
    const sim::StepResult r = inner_.act(obs, chunk);
    chunks.emplace_back(chunk, chunk + horizon() * sim::kActionDim);
    return r;
  }
  int horizon() const override { return inner_.horizon(); }
  std::vector<std::vector<float>> chunks;

 private:
  sim::Agent& inner_;
};

struct Run {
  std::vector<std::vector<float>> chunks;
  std::vector<bool> success;
  std::vector<int> backbone_levels;
};

Run run_episodes(eval::EvalAgent& agent, const ModelConfig& c, const std::vector<uint64_t>& seeds) {
  sim::Env env(eval::env_config_for(c, sim::TaskId::PickPlace, "visual_matching"));
  sim::RunnerOptions ro;
  ro.execute_actions = 1;
  ro.ensemble = sim::parse_ensemble("act:-0.5");
  Recorder rec(agent);
  Run run;
  for (uint64_t seed : seeds) {
    run.success.push_back(sim::run_episode(env, rec, seed, ro).success);
    for (const auto& r : agent.episode_records()) run.backbone_levels.push_back(r.decision.backbone);
  }
  run.chunks = rec.chunks;
  return run;
}

}  // namespace

TEST_CASE("serve remote: episodes through openpi and GR00T servers give the in-process chunks bit for bit") {
  const std::string model = test::source_dir() + "/models/tiny-gr00t-wrist";
  const serve::PoolOptions po = pool_options(model);
  const std::vector<uint64_t> seeds = {5, 6};
  auto policy = Policy::load(model, po.policy);
  const ModelConfig& c = policy->model().config();
  const int max_calls = 30;

  // In process: the agent evla eval runs without --remote, with its own scheduler.
  auto scheduler = sched::make_scheduling_policy(kScheduler);
  eval::PolicyAgent local(*policy, scheduler.get(), po.session.ladder, max_calls);
  const Run ref = run_episodes(local, c, seeds);
  REQUIRE(ref.chunks.size() > 20);
  int reused = 0;
  for (int l : ref.backbone_levels) reused += l > 0;
  CHECK(reused > 0);  // the ladder runs

  // The episode seed reaches the chunk (the same observation, another noise seed), so a server
  // that ignored the seed it is sent would answer differently.
  {
    sim::Env env(eval::env_config_for(c, sim::TaskId::PickPlace, "visual_matching"));
    env.reset(5);
    sim::SimObservation obs = env.make_observation();
    env.observe(obs);
    eval::PolicyAgent probe(*policy, scheduler.get(), po.session.ladder, max_calls);
    std::vector<float> a(size_t(c.head.horizon) * sim::kActionDim), b(a.size());
    probe.reset(5);
    probe.act(obs, a.data());
    probe.reset(6);
    probe.act(obs, b.data());
    CHECK(a == ref.chunks[0]);
    CHECK(b != a);
  }

  // Through the wire: the same episodes from a RemoteAgent, call for call.
  auto check_remote = [&](const std::string& url) {
    auto remote = serve::connect_remote(url);
    CHECK(remote->metadata()["model"] == c.name);
    CHECK(remote->metadata()["ladder"]["head_reuse"] == "aligned");
    eval::RemoteAgent agent(*remote, c.head.horizon, c.head.action_dim, c.image.cameras, max_calls);
    const Run got = run_episodes(agent, c, seeds);
    CHECK(got.success == ref.success);
    CHECK(got.backbone_levels == ref.backbone_levels);
    REQUIRE(got.chunks.size() == ref.chunks.size());
    for (size_t i = 0; i < ref.chunks.size(); ++i) CHECK_MESSAGE(got.chunks[i] == ref.chunks[i], "call " << i);
    CHECK(agent.stats().calls == static_cast<int64_t>(ref.chunks.size()));
    CHECK(agent.times().round_trip.size() == ref.chunks.size());
    CHECK(agent.times().round_trip[0] >= agent.times().server[0]);
  };
  std::mutex log_mutex;
  auto quiet = [&](const std::string&) { std::lock_guard<std::mutex> l(log_mutex); };
  SUBCASE("openpi") {
    serve::SessionPool pool(po);
    serve::OpenpiServerOptions so;
    so.port = 0;
    so.log = quiet;
    serve::OpenpiServer server(pool, so);
    server.start();
    check_remote("ws://127.0.0.1:" + std::to_string(server.port()));
    server.stop();
  }
  SUBCASE("gr00t") {
    serve::SessionPool pool(po);
    serve::Gr00tServerOptions so;
    so.port = 0;
    so.log = quiet;
    serve::Gr00tServer server(pool, so);
    server.start();
    check_remote("tcp://127.0.0.1:" + std::to_string(server.port()));
    server.stop();
  }
}

TEST_CASE("serve remote: episode_seed and episode_steps start the episode they name; bad ones are refused naming the key") {
  PolicyOptions popt;
  popt.threads = 1;
  popt.noise_scale = 1.f;
  auto make = [&](uint64_t seed) {
    auto p = Policy::load(test::data_path("golden_flow"), popt);
    const serve::Mapping m = serve::default_mapping(p->model().config());
    serve::SessionOptions so;
    so.scheduler = "stride-3";
    so.seed = seed;
    so.episode_steps = 24;
    return std::make_unique<serve::Session>(std::move(p), m, so);
  };
  const eval::OwnedObservation o = test::golden_observation();
  auto step = [&](serve::Session& s, const test::MsgMap& obs) {
    const std::string bytes = obs.bytes();
    serve::MsgDocument d;
    d.parse(test::as_bytes(bytes));
    s.step(d);
    return s.chunk().data;
  };
  auto seeded = [&](const test::MsgMap& m, uint64_t seed) {
    test::MsgMap x = m;
    return x.raw("episode_seed", [&] {
      msgpack::sbuffer b;
      msgpack::packer<msgpack::sbuffer>(b).pack_uint64(seed);
      return std::string(b.data(), b.size());
    }());
  };
  auto fresh42 = make(42);
  const std::vector<float> want = step(*fresh42, test::openpi_observation(o));
  auto s = make(7);
  const std::vector<float> seven = step(*s, test::openpi_observation(o));
  CHECK(seven != want);  // the seed matters
  CHECK(step(*s, seeded(test::openpi_observation(o).boolean("reset", true), 42)) == want);
  CHECK(s->info().episode_step == 0);
  // The next reset without a seed is the server's --seed again.
  CHECK(step(*s, test::openpi_observation(o).boolean("reset", true)) == seven);

  auto refused = [&](const test::MsgMap& m, const std::string& start) {
    try {
      step(*s, m);
      FAIL("accepted");
    } catch (const Error& e) {
      CHECK_MESSAGE(std::string(e.what()).rfind(start, 0) == 0, e.what());
    }
  };
  refused(seeded(test::openpi_observation(o), 42), "episode_seed: given without reset true");
  refused(test::openpi_observation(o).boolean("reset", true).str("episode_seed", "42"),
          "episode_seed: expected a non-negative integer");
  refused(test::openpi_observation(o).boolean("reset", true).raw("episode_steps", std::string("\x00", 1)),
          "episode_steps: 0 is outside 1..1000000");
  refused(test::openpi_observation(o).boolean("reset", true).raw("episode_steps", std::string("\xff", 1)),
          "episode_steps: expected a non-negative integer");
}

TEST_CASE("serve remote: GR00T's reset takes options.seed and options.episode_steps; bad ones are refused") {
  auto route = [](const std::string& bytes) {
    serve::MsgDocument doc;
    bool unauthorized = false;
    return serve::route_gr00t_request(doc, test::as_bytes(bytes), {}, unauthorized);
  };
  auto reset_with = [](const std::function<void(msgpack::packer<msgpack::sbuffer>&)>& options) {
    msgpack::sbuffer b;
    msgpack::packer<msgpack::sbuffer> pk(b);
    pk.pack_map(2);
    pk.pack(std::string("endpoint"));
    pk.pack(std::string("reset"));
    pk.pack(std::string("data"));
    pk.pack_map(1);
    pk.pack(std::string("options"));
    options(pk);
    return std::string(b.data(), b.size());
  };
  const serve::Gr00tRequest r = route(reset_with([](auto& pk) {
    pk.pack_map(3);
    pk.pack(std::string("seed"));
    pk.pack_uint64(12345678901234ull);
    pk.pack(std::string("episode_steps"));
    pk.pack(120);
    pk.pack(std::string("unrelated"));
    pk.pack(true);
  }));
  CHECK(r.endpoint == serve::Gr00tEndpoint::Reset);
  CHECK(r.episode.has_seed);
  CHECK(r.episode.seed == 12345678901234ull);
  CHECK(r.episode.has_steps);
  CHECK(r.episode.steps == 120);
  const serve::Gr00tRequest none = route(reset_with([](auto& pk) { pk.pack_nil(); }));
  CHECK(!none.episode.has_seed);
  CHECK(!none.episode.has_steps);
  CHECK_THROWS_WITH(route(reset_with([](auto& pk) {
                      pk.pack_map(1);
                      pk.pack(std::string("seed"));
                      pk.pack(-3);
                    })),
                    doctest::Contains("options.seed: expected a non-negative integer"));
  CHECK_THROWS_WITH(route(reset_with([](auto& pk) {
                      pk.pack_map(1);
                      pk.pack(std::string("episode_steps"));
                      pk.pack(2000000);
                    })),
                    doctest::Contains("options.episode_steps: 2000000 is outside 1..1000000"));
}

TEST_CASE("serve remote: URLs are ws:// or tcp://HOST:PORT; a server that is not there is an error naming the URL") {
  std::string scheme, host;
  int port = 0;
  CHECK(serve::parse_remote_url("ws://127.0.0.1:8000", scheme, host, port));
  CHECK(scheme == "ws");
  CHECK(host == "127.0.0.1");
  CHECK(port == 8000);
  CHECK(serve::parse_remote_url("tcp://[::1]:5555/", scheme, host, port));
  CHECK(host == "::1");
  CHECK(port == 5555);
  for (const char* bad : {"127.0.0.1:8000", "ws://host", "ws://host:", "ws://:80", "ws://h:99999", "ws://h:8o"})
    CHECK_MESSAGE(!serve::parse_remote_url(bad, scheme, host, port), bad);
  CHECK_THROWS_WITH(serve::connect_remote("http://127.0.0.1:80"), doctest::Contains("expected ws://HOST:PORT"));
  // A closed port: refused at once (websocket) or no answer within the timeout (ZeroMQ connects lazily).
  CHECK_THROWS_WITH(serve::connect_remote("ws://127.0.0.1:1"), doctest::Contains("ws://127.0.0.1:1: connect to"));
  CHECK_THROWS_WITH(serve::connect_remote("tcp://127.0.0.1:1", {"", 0.2}),
                    doctest::Contains("tcp://127.0.0.1:1: get_modality_config: no answer within 0.2 s"));
}
