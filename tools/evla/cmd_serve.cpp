// evla serve: the policy behind openpi's websocket or Isaac-GR00T's ZeroMQ policy-server protocol
// (docs/SERVE.md). Only the options live here; the servers are serve/ (SessionPool, OpenpiServer,
// Gr00tServer).
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <ctime>
#include <pthread.h>

#include "core/error.h"
#include "scheduler/factory.h"
#include "serve/gr00t_server.h"
#include "serve/openpi_server.h"
#include "serve/session_pool.h"
#include "tools/evla/command.h"
#include "sim/action_ensemble.h"
#include "tools/evla/ladder_args.h"
#include "eval/model_source.h"

namespace evla::tool {
using namespace evla::eval;

namespace {

struct ServeArgs {
  ModelSource source;
  std::string protocol = "openpi", host = "127.0.0.1", mapping, api_key;
  std::string scheduler;
  sched::LadderSpec ladder;
  int port = -1, max_clients = 4, threads = 0, execute_actions = 8, episode_steps = 120;
  int max_message_mib = 16, stats_interval = 60;
  double idle_timeout = 0, deadline_ms = 0;
  std::string ensemble = "none";
  uint64_t seed = 0;
} args;

void print_summary(const serve::LatencySummary& s, const serve::LatencySummary& p, const std::string& totals, int seconds) {
  if (s.count == 0) {
    std::printf("serve: last %d s: no requests (%s)\n", seconds, totals.c_str());
  } else {
    std::printf("serve: last %d s: %zu requests; server infer_ms p50 %.2f p99 %.2f max %.2f; policy step p50 %.2f "
                "p99 %.2f max %.2f ms (%s)\n",
                seconds, s.count, s.p50, s.p99, s.max, p.p50, p.p99, p.max, totals.c_str());
  }
  std::fflush(stdout);
}

void print_summary(serve::OpenpiServer& server, int seconds) {
  const serve::ServerCounters c = server.counters();
  print_summary(server.take_server_latency(), server.take_policy_latency(),
                std::to_string(c.clients) + " clients so far, " + std::to_string(c.errors) + " closed on errors", seconds);
}

void print_summary(serve::Gr00tServer& server, int seconds) {
  const serve::Gr00tCounters c = server.counters();
  print_summary(server.take_server_latency(), server.take_policy_latency(),
                std::to_string(c.requests) + " requests so far, " + std::to_string(c.errors) + " answered with errors, " +
                    std::to_string(c.resets) + " resets",
                seconds);
}

// Waits for SIGINT / SIGTERM, printing the latency line every --stats-interval seconds.
template <class Server>
void serve_until_signal(Server& server, const sigset_t& stop_signals) {
  server.start();
  for (;;) {
    timespec wait{args.stats_interval, 0};
    const int sig = sigtimedwait(&stop_signals, nullptr, &wait);
    if (sig == SIGINT || sig == SIGTERM) {
      std::printf("evla serve: %s, stopping\n", sig == SIGINT ? "SIGINT" : "SIGTERM");
      break;
    }
    print_summary(server, args.stats_interval);
  }
  server.stop();
  print_summary(server, args.stats_interval);
}

int run_serve() {
  if (args.protocol != "openpi" && args.protocol != "gr00t")
    throw Error("--protocol '" + excerpt(args.protocol) + "': expected openpi or gr00t");
  const bool gr00t = args.protocol == "gr00t";
  if (args.port < 0) args.port = gr00t ? 5555 : 8000;
  if (gr00t) {
    // ZeroMQ REP serves requests in turn without connections: one session (docs/SERVE.md).
    if (args.max_clients != 4 && args.max_clients != 1)
      std::printf("evla serve: --protocol gr00t serves one session (a REP socket has no clients to tell apart); "
                  "--max-clients %d is not used\n", args.max_clients);
    args.max_clients = 1;
    if (args.idle_timeout > 0) std::printf("evla serve: --idle-timeout is not used with --protocol gr00t\n");
  }
  if (args.api_key.empty())
    if (const char* k = std::getenv("EVLA_SERVE_API_KEY")) args.api_key = k;

  // SIGINT / SIGTERM are taken by sigtimedwait below: blocked before any thread starts, so that
  // every thread inherits the mask and none of them is interrupted.
  sigset_t stop_signals;
  sigemptyset(&stop_signals);
  sigaddset(&stop_signals, SIGINT);
  sigaddset(&stop_signals, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &stop_signals, nullptr);
  std::signal(SIGPIPE, SIG_IGN);

  serve::PoolOptions po;
  po.model_dir = args.source.resolve();
  po.policy.threads = args.threads;
  po.mapping_file = args.mapping;
  po.sessions = args.max_clients;
  po.session.scheduler = args.scheduler;
  po.session.seed = args.seed;
  po.session.episode_steps = args.episode_steps;
  if (args.execute_actions < 1) throw Error("--execute-actions must be >= 1");
  po.session.execute_actions = args.execute_actions;
  po.session.ensemble = sim::parse_ensemble(args.ensemble);
  po.session.deadline_ms = args.deadline_ms;
  if (!args.scheduler.empty() && args.scheduler != "none") {
    sched::make_scheduling_policy(args.scheduler);  // a bad spec fails before the models load
    po.session.ladder = args.ladder.options(args.execute_actions);
  }
  std::printf("evla serve: loading %d session(s) of %s ...\n", args.max_clients, po.model_dir.c_str());
  std::fflush(stdout);
  serve::SessionPool pool(po);

  const ModelConfig& c = pool.front().policy().model().config();
  if (gr00t) {
    serve::Gr00tServerOptions go;
    go.host = args.host;
    go.port = args.port;
    go.api_key = args.api_key;
    go.limits.max_bytes = size_t(args.max_message_mib) << 20;
    serve::Gr00tServer server(pool, go);
    std::printf("evla serve: model %s, scheduler %s, 1 session, %d thread(s); listening on %s (GR00T ZeroMQ protocol)%s\n",
                excerpt(c.name).c_str(), pool.front().scheduler_name().c_str(), pool.thread_pool().size(),
                server.address().c_str(), args.api_key.empty() ? "" : ", API token required");
    std::fflush(stdout);
    serve_until_signal(server, stop_signals);
    return 0;
  }
  serve::OpenpiServerOptions so;
  so.host = args.host;
  so.port = args.port;
  so.api_key = args.api_key;
  so.limits.max_bytes = size_t(args.max_message_mib) << 20;
  so.idle_timeout_s = args.idle_timeout;
  serve::OpenpiServer server(pool, so);
  std::printf("evla serve: model %s, scheduler %s, %d session(s), %d thread(s); listening on %s (openpi protocol, "
              "GET /healthz)%s\n",
              excerpt(c.name).c_str(), pool.front().scheduler_name().c_str(), pool.size(), pool.thread_pool().size(),
              server.address().c_str(), args.api_key.empty() ? "" : ", API key required");
  std::fflush(stdout);
  serve_until_signal(server, stop_signals);
  return 0;
}

Registrar reg{"serve",
              [](CLI::App& app) {
                auto* c = app.add_subcommand("serve", "serve the policy over a network protocol (openpi websocket, GR00T ZeroMQ; docs/SERVE.md)");
                args.source.add_options(c);
                c->add_option("--protocol", args.protocol, "openpi (websocket) or gr00t (ZeroMQ)")->capture_default_str();
                c->add_option("--host", args.host, "address to listen on (0.0.0.0: every interface)")->capture_default_str();
                c->add_option("--port", args.port, "TCP port (0: any free port); default 8000 (openpi), 5555 (gr00t)")
                    ->check(CLI::Range(0, 65535));
                c->add_option("--ensemble", args.ensemble,
                              "temporal ensembling in the server: none | act[:m] | adaptive[:alpha] (docs/SIM.md); each "
                              "reply is then the ensembled actions of the next ticks, the client running --execute-actions of them per call")
                    ->capture_default_str();
                c->add_option("--deadline-ms", args.deadline_ms,
                              "per-call deadline from the request's arrival: a call that would miss it runs the cheapest "
                              "safe level or continues the last chunk, flagged in the reply (0: none)")
                    ->check(CLI::NonNegativeNumber);
                c->add_option("--mapping", args.mapping, "mapping file: observation keys -> cameras, state, prompt, reset (docs/SERVE.md)");
                c->add_option("--max-clients", args.max_clients, "concurrent clients, each with its own session (openpi; gr00t: one session)")
                    ->capture_default_str()->check(CLI::Range(1, 256));
                c->add_option("--api-key", args.api_key,
                              "openpi: require 'Authorization: Api-Key <key>' at the handshake; gr00t: each request's api_token "
                              "(or set EVLA_SERVE_API_KEY)");
                c->add_option("--threads", args.threads, "threads of the shared thread pool (0: all cores)")
                    ->check(CLI::NonNegativeNumber);
                c->add_option("--scheduler", args.scheduler, "ElegantVLA scheduling policy (full, stride-K, threshold, learned:FILE, ...); default none: no ladder");
                add_ladder_options(c, args.ladder);
                c->add_option("--execute-actions", args.execute_actions,
                              "actions the client executes per call (for --head-reuse aligned)")
                    ->check(CLI::PositiveNumber);
                c->add_option("--episode-steps", args.episode_steps, "calls an episode is expected to take (the progress signal)")
                    ->capture_default_str()->check(CLI::PositiveNumber);
                c->add_option("--seed", args.seed, "noise seed of every episode")->capture_default_str();
                c->add_option("--max-message-mib", args.max_message_mib, "largest observation message, MiB")
                    ->capture_default_str()->check(CLI::Range(1, 1024));
                c->add_option("--idle-timeout", args.idle_timeout, "seconds a client may wait between requests (0: no limit)")
                    ->check(CLI::NonNegativeNumber);
                c->add_option("--stats-interval", args.stats_interval, "seconds between latency lines")
                    ->capture_default_str()->check(CLI::Range(1, 86400));
                return c;
              },
              run_serve};

}  // namespace
}  // namespace evla::tool
