// evla load-test's engine (eval/serve_load.h) on small counts: both protocols over loopback, no
// errors, every request counted once (by the clients and by the server), no allocation in a
// policy step after the warm-up, bad options refused naming the option, the time limit; and the
// server's latency log, which the load test takes as evla serve does, reusing its buffers.
#include <doctest/doctest.h>

#include "core/error.h"
#include "eval/alloc_counter.h"
#include "eval/serve_load.h"
#include "serve/latency.h"
#include "tests/test_helpers.h"

using namespace evla;

namespace {

eval::ServeLoadOptions small_load(const char* protocol, const char* scheduler) {
  eval::ServeLoadOptions o;
  o.model = test::data_path("golden_flow");
  o.protocol = protocol;
  o.scheduler = scheduler;
  o.clients = 2;
  o.requests = 30;
  o.warmup = 5;
  o.time_limit_s = 120;
  return o;
}

void check_clean_run(const eval::ServeLoadReport& r, const eval::ServeLoadOptions& o) {
  INFO("first error: " << r.first_error);
  CHECK(r.errors == 0);
  CHECK_FALSE(r.timed_out);
  CHECK(r.first_error.empty());
  CHECK(r.measured_requests == o.clients * o.requests);
  CHECK(r.warmup_requests == o.clients * o.warmup);
  CHECK(r.requests == o.clients * (o.requests + o.warmup));
  CHECK(r.server_requests == r.requests);
  CHECK(r.rss_warm_mib > 0);
  CHECK(r.rss_max_mib >= r.rss_warm_mib);
  CHECK(r.latency_p50_ms > 0);
  CHECK(r.latency_p50_ms <= r.latency_p99_ms);
  CHECK(r.latency_p99_ms <= r.latency_max_ms);
  CHECK(r.server_p50_ms > 0);
  // Under sanitizers nothing is counted (reported as 0, never a failure).
  CHECK(r.alloc_counting == diag::alloc_counting_available());
  CHECK(r.step_thread_allocs == 0);
}

}  // namespace

TEST_CASE("serve load test: openpi, a session per client, no errors, no allocation in a policy step") {
  for (const char* scheduler : {"none", "threshold"}) {
    INFO("scheduler " << scheduler);
    const eval::ServeLoadOptions o = small_load("openpi", scheduler);
    const eval::ServeLoadReport r = eval::run_serve_load(o);
    CHECK(r.protocol == "openpi");
    CHECK(r.scheduler == scheduler);
    CHECK(r.sessions == 2);
    check_clean_run(r, o);
  }
}

TEST_CASE("serve load test: gr00t, the clients share the server's one session") {
  const eval::ServeLoadOptions o = small_load("gr00t", "none");
  const eval::ServeLoadReport r = eval::run_serve_load(o);
  CHECK(r.protocol == "gr00t");
  CHECK(r.sessions == 1);
  check_clean_run(r, o);
}

TEST_CASE("serve load test: a bad option is an error naming it") {
  auto with = [](auto change) {
    eval::ServeLoadOptions o = small_load("openpi", "none");
    change(o);
    return o;
  };
  using O = eval::ServeLoadOptions;
  auto refused = [](const O& o, std::vector<std::string> fragments) {
    test::check_error_mentions([&] { eval::run_serve_load(o); }, fragments);
    CHECK_THROWS_AS(eval::run_serve_load(o), Error);
  };
  refused(with([](O& o) { o.clients = 0; }), {"--clients 0"});
  refused(with([](O& o) { o.requests = 0; }), {"--requests 0"});
  refused(with([](O& o) { o.warmup = -1; }), {"--warmup -1"});
  refused(with([](O& o) { o.threads = -2; }), {"--threads -2"});
  refused(with([](O& o) { o.time_limit_s = 0; }), {"--time-limit"});
  refused(with([](O& o) { o.protocol = "grpc"; }), {"--protocol 'grpc'", "openpi or gr00t"});
  refused(with([](O& o) { o.model = test::data_path("no_such_model"); }), {"--model", "no_such_model"});
  refused(with([](O& o) { o.model.clear(); }), {"--model"});
  refused(with([](O& o) { o.scheduler = "stride-0"; }), {"--scheduler", "stride-0"});
}

TEST_CASE("serve load test: past the time limit the clients stop by themselves and the run reports it") {
  eval::ServeLoadOptions o = small_load("openpi", "none");
  o.time_limit_s = 1e-6;  // passed before the first request
  const eval::ServeLoadReport r = eval::run_serve_load(o);
  CHECK(r.timed_out);
  CHECK(r.errors == 0);
  CHECK(r.requests == 0);
  CHECK(r.first_error.find("time limit") != std::string::npos);
}

TEST_CASE("serve latency log: summaries of each window; once its size was reached, no allocation") {
  serve::LatencyLog log;
  for (int round = 0; round < 3; ++round) {
    for (int i = 1; i <= 100; ++i) log.add(double(i));
    const serve::LatencySummary s = log.take();
    CHECK(s.count == 100);
    CHECK(s.p50 == 50);
    CHECK(s.p99 == 99);
    CHECK(s.max == 100);
  }
  CHECK(log.take().count == 0);
  if (!diag::alloc_counting_available()) return;
  const uint64_t before = diag::thread_alloc_count();
  for (int round = 0; round < 3; ++round) {
    for (int i = 0; i < 100; ++i) log.add(1.0);
    CHECK(log.take().count == 100);
  }
  CHECK(diag::thread_alloc_count() - before == 0);
}
