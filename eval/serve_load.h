// The load test behind `evla load-test`: `evla serve` started in this process on 127.0.0.1 (a free
// port), driven by N client threads over the real protocol (openpi's websocket or GR00T's
// ZeroMQ, through serve::RemotePolicy) for a fixed number of requests each, while resident memory,
// heap allocations and round-trip latency are measured after a warm-up. Bounded in count and
// time: it stops by itself. docs/ROBUSTNESS.md, "Load test".
#pragma once
#include <cstdint>
#include <string>
#include <vector>

namespace evla::eval {

struct ServeLoadOptions {
  std::string model;               // model directory
  std::string protocol = "openpi";  // "openpi" (a session per client) or "gr00t" (one shared session)
  int clients = 4;
  int64_t requests = 2000;  // measured requests per client, after its warm-up
  int64_t warmup = 50;      // requests per client before anything is measured (the first resets)
  std::string scheduler = "none";  // none, auto (as evla soak) or any --scheduler spec
  int threads = 1;                 // the server's thread pool (0: all cores)
  uint64_t seed = 0;               // the sessions' episode seed and the synthetic observation's
  double time_limit_s = 300;       // the whole run; past it the clients stop and the run fails
  bool progress = false;           // a progress line on stderr
};

struct ServeLoadReport {
  std::string protocol, scheduler;  // scheduler: the resolved spec ("none" without one)
  int clients = 0, sessions = 0;    // sessions: server sessions (gr00t: 1, shared by the clients)
  int64_t requests = 0;             // answered, warm-up included
  int64_t warmup_requests = 0;      // of them, in the warm-up
  int64_t measured_requests = 0;    // answered after the warm-up (latency and allocations cover these)
  int64_t server_requests = 0;      // observations the server answered with actions (its own counter)
  int64_t errors = 0;               // failed requests (a client stops at its first)
  std::string first_error;          // "" when none
  bool timed_out = false;           // the time limit passed before every request was sent
  double rss_warm_mib = 0;          // resident memory when every client had finished its warm-up
  double rss_max_mib = 0;           // highest resident memory seen after that
  double rss_growth_mib() const { return rss_max_mib - rss_warm_mib; }
  bool alloc_counting = false;      // false under sanitizers: nothing below is counted
  // Every heap allocation in the process during the measured phase: the clients' packing and
  // parsing, the transport on both sides, the server's decoding and the policy steps.
  int64_t process_allocs = 0;
  int64_t client_allocs = 0;        // of them, on the client threads (packing, transport, parsing)
  int64_t step_thread_allocs = 0;   // of them, on the server's step thread (the policy steps)
  // The rest of the process: the server's connection and serving threads (transport, decoding,
  // the reply) and ZeroMQ's I/O threads.
  int64_t server_allocs() const { return process_allocs - client_allocs - step_thread_allocs; }
  double per_request(int64_t allocs) const {
    return measured_requests ? double(allocs) / double(measured_requests) : 0;
  }
  double latency_p50_ms = 0, latency_p99_ms = 0, latency_max_ms = 0;  // client round trip
  double server_p50_ms = 0;  // the server's infer_ms (message in to chunk ready), median
  double policy_p50_ms = 0;  // the policy step alone, median
  double wall_s = 0;         // the measured phase
  double total_wall_s = 0;   // from the server's start to the last client's end
  std::vector<std::string> server_log;  // the server's log lines (connections, errors)
  double requests_per_s() const { return wall_s > 0 ? double(measured_requests) / wall_s : 0; }
};

// Throws evla::Error naming the option for a bad one (clients, requests, warm-up, protocol,
// threads, time limit, a missing model).
void check_serve_load_options(const ServeLoadOptions& opt);
// Checks the options (and the scheduler spec) as above; a failing request is reported, not thrown.
ServeLoadReport run_serve_load(const ServeLoadOptions& opt);

}  // namespace evla::eval
