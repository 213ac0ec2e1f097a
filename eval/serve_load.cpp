#include "eval/serve_load.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "core/error.h"
#include "eval/alloc_counter.h"
#include "eval/model_source.h"
#include "eval/soak.h"
#include "scheduler/factory.h"
#include "serve/gr00t_server.h"
#include "serve/latency.h"
#include "serve/msgpack_doc.h"
#include "serve/openpi_server.h"
#include "serve/remote_policy.h"
#include "serve/session_pool.h"

namespace evla::eval {

void check_serve_load_options(const ServeLoadOptions& o) {
  if (o.model.empty()) throw Error("--model: a model directory is required");
  if (!std::filesystem::is_directory(o.model)) throw Error("--model '" + o.model + "': no such directory");
  if (o.protocol != "openpi" && o.protocol != "gr00t")
    throw Error("--protocol '" + o.protocol + "': expected openpi or gr00t");
  if (o.clients < 1 || o.clients > 64) throw Error("--clients " + std::to_string(o.clients) + ": must be in [1, 64]");
  if (o.requests < 1) throw Error("--requests " + std::to_string(o.requests) + ": must be >= 1");
  if (o.warmup < 0) throw Error("--warmup " + std::to_string(o.warmup) + ": must be >= 0");
  if (o.threads < 0) throw Error("--threads " + std::to_string(o.threads) + ": must be >= 0");
  if (!(o.time_limit_s > 0)) throw Error("--time-limit: must be > 0 seconds");
}

namespace {

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

// The clients' meeting points: every client reports at the end of its warm-up and at the end of
// its measured requests, and waits there until the main thread has taken its measurements, so
// that nothing of the warm-up or of the connections' teardown falls into the measured phase.
struct Run {
  std::mutex mutex;
  std::condition_variable cv;
  int warm_arrived = 0, done_arrived = 0;
  bool go = false, release = false;
  std::atomic<int64_t> answered{0};
  int64_t errors = 0;
  bool timed_out = false;
  std::string first_error;
  Clock::time_point deadline;

  void fail(const std::string& why, bool time_limit = false) {
    std::lock_guard<std::mutex> lock(mutex);
    if (time_limit) timed_out = true;
    else ++errors;
    if (first_error.empty()) first_error = why;
  }
  void arrive(int& count, const bool& until) {
    std::unique_lock<std::mutex> lock(mutex);
    ++count;
    cv.notify_all();
    cv.wait(lock, [&] { return until; });
  }
  void open(bool& flag) {
    {
      std::lock_guard<std::mutex> lock(mutex);
      flag = true;
    }
    cv.notify_all();
  }
};

struct Client {
  OwnedObservation obs;
  std::vector<double> round_trip_ms, server_ms, policy_ms;  // measured requests only
  int64_t warm_answered = 0, measured_answered = 0;
  int64_t allocs = 0;  // this client thread's, in the measured phase
};

void client_main(Run& run, Client& c, int index, const ServeLoadOptions& opt, const std::string& url) {
  const std::string who = "client " + std::to_string(index) + ": ";
  serve::RemoteOptions ro;
  // A call that hangs ends after this, so a run ends at most this long after its time limit.
  ro.timeout_s = std::clamp(opt.time_limit_s, 1.0, 30.0);
  std::unique_ptr<serve::RemotePolicy> remote;
  bool alive = true;
  auto time_is_up = [&] {
    if (Clock::now() <= run.deadline) return false;
    run.fail(who + "the time limit of " + serve::format_number(opt.time_limit_s) + " s passed after " +
                 std::to_string(c.warm_answered + c.measured_answered) + " of its requests",
             true);
    alive = false;
    return true;
  };
  try {
    if (!time_is_up()) remote = serve::connect_remote(url, ro);
  } catch (const std::exception& e) {
    run.fail(who + e.what());
    alive = false;
  }
  serve::RemoteRequest req;
  req.images = c.obs.views;
  req.state = c.obs.state;
  req.prompt = c.obs.instruction;
  auto one = [&](int64_t i, bool measured) {
    if (!alive || time_is_up()) return;
    c.obs.pixels[0][0] = static_cast<uint8_t>(i * 7 + index);  // one pixel changes per request
    req.reset = i == 0;  // the first request starts an episode
    try {
      const serve::RemoteReply& r = remote->step(req);
      if (measured) {
        const size_t k = static_cast<size_t>(c.measured_answered++);
        c.round_trip_ms[k] = r.round_trip_ms;
        c.server_ms[k] = r.server_ms;
        c.policy_ms[k] = r.policy_ms;
      } else {
        ++c.warm_answered;
      }
      run.answered.fetch_add(1, std::memory_order_relaxed);
    } catch (const std::exception& e) {
      run.fail(who + "request " + std::to_string(i) + ": " + e.what());
      alive = false;
    }
  };
  for (int64_t i = 0; i < opt.warmup; ++i) one(i, false);
  run.arrive(run.warm_arrived, run.go);
  const uint64_t allocs_before = diag::thread_alloc_count();
  for (int64_t i = 0; i < opt.requests; ++i) one(opt.warmup + i, true);
  c.allocs = static_cast<int64_t>(diag::thread_alloc_count() - allocs_before);
  run.arrive(run.done_arrived, run.release);
  remote.reset();  // closes the connection after the final measurements
}

// The server of either protocol behind one interface.
struct AnyServer {
  std::unique_ptr<serve::OpenpiServer> openpi;
  std::unique_ptr<serve::Gr00tServer> gr00t;
  std::string address() const { return openpi ? openpi->address() : gr00t->address(); }
  int64_t answered() const {
    return openpi ? int64_t(openpi->counters().requests) : int64_t(gr00t->counters().actions);
  }
  // Drops the latency samples collected since the last call, as evla serve's stats line does.
  void take_latency() {
    if (openpi) {
      openpi->take_server_latency();
      openpi->take_policy_latency();
    }
    if (gr00t) {
      gr00t->take_server_latency();
      gr00t->take_policy_latency();
    }
  }
  void stop() {
    if (openpi) openpi->stop();
    if (gr00t) gr00t->stop();
  }
};

double median(std::vector<double>& v) { return serve::percentile(v, 50); }

}  // namespace

ServeLoadReport run_serve_load(const ServeLoadOptions& opt) {
  check_serve_load_options(opt);
  ServeLoadReport rep;
  rep.protocol = opt.protocol;
  rep.clients = opt.clients;
  rep.scheduler = opt.scheduler == "auto" ? resolve_soak_scheduler("auto", opt.model) : opt.scheduler;
  if (rep.scheduler.empty()) rep.scheduler = "none";
  if (rep.scheduler != "none") {
    try {
      sched::make_scheduling_policy(rep.scheduler);
    } catch (const Error& e) {
      throw Error(std::string("--scheduler: ") + e.what());
    }
  }
  const auto t_start = Clock::now();

  serve::PoolOptions po;
  po.model_dir = opt.model;
  po.policy.threads = opt.threads;
  po.sessions = opt.protocol == "openpi" ? opt.clients : 1;  // GR00T's REP socket: one session for all
  po.session.scheduler = rep.scheduler == "none" ? "" : rep.scheduler;
  po.session.seed = opt.seed;
  serve::SessionPool pool(po);
  rep.sessions = pool.size();

  // The server's log lines (connections, errors): kept, so they are not printed in the run.
  std::mutex log_mutex;
  std::vector<std::string> log;
  auto keep_log = [&](const std::string& line) {
    std::lock_guard<std::mutex> lock(log_mutex);
    log.push_back(line);
  };
  AnyServer server;
  if (opt.protocol == "openpi") {
    serve::OpenpiServerOptions so;
    so.host = "127.0.0.1";
    so.port = 0;
    so.log = keep_log;
    server.openpi = std::make_unique<serve::OpenpiServer>(pool, so);
    server.openpi->start();
  } else {
    serve::Gr00tServerOptions so;
    so.host = "127.0.0.1";
    so.port = 0;
    so.log = keep_log;
    server.gr00t = std::make_unique<serve::Gr00tServer>(pool, so);
    server.gr00t->start();
  }
  const std::string url = server.address();

  Run run;
  run.deadline = t_start + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(opt.time_limit_s));
  std::vector<Client> clients(static_cast<size_t>(opt.clients));
  const OwnedObservation obs = synthetic_observation(pool.front().policy(), opt.seed);
  for (Client& c : clients) {
    // Written before the warm-up ends (resize, not reserve): their pages are not growth.
    c.obs = obs;
    c.round_trip_ms.resize(static_cast<size_t>(opt.requests));
    c.server_ms.resize(static_cast<size_t>(opt.requests));
    c.policy_ms.resize(static_cast<size_t>(opt.requests));
  }
  const int64_t total = int64_t(opt.clients) * (opt.warmup + opt.requests);
  auto step_thread_allocs = [&] {
    uint64_t n = 0;
    pool.steps().run([&] { n = diag::thread_alloc_count(); });
    return n;
  };

  std::vector<std::thread> threads;
  // On any way out: lets waiting clients go and joins them.
  struct Joiner {
    Run& run;
    std::vector<std::thread>& threads;
    ~Joiner() {
      run.open(run.go);
      run.open(run.release);
      for (std::thread& t : threads)
        if (t.joinable()) t.join();
    }
  } joiner{run, threads};
  for (int i = 0; i < opt.clients; ++i)
    threads.emplace_back(client_main, std::ref(run), std::ref(clients[size_t(i)]), i, std::cref(opt), std::cref(url));

  // Waits for every client at a meeting point, sampling resident memory (after the warm-up) and
  // printing progress meanwhile. Once a second the server's latency window is taken, as evla
  // serve's stats line takes it (every --stats-interval seconds): the window stays bounded.
  bool warm = false;
  auto last_tick = Clock::now();
  auto wait_all = [&](const int& arrived) {
    std::unique_lock<std::mutex> lock(run.mutex);
    while (!run.cv.wait_for(lock, std::chrono::milliseconds(100), [&] { return arrived == opt.clients; })) {
      if (warm) rep.rss_max_mib = std::max(rep.rss_max_mib, resident_mib());
      if (seconds_since(last_tick) < 1.0) continue;
      last_tick = Clock::now();
      server.take_latency();
      if (opt.progress) {
        std::fprintf(stderr, "\rload-test: %lld/%lld requests, %.0f s   ",
                     (long long)run.answered.load(std::memory_order_relaxed), (long long)total, seconds_since(t_start));
      }
    }
  };

  wait_all(run.warm_arrived);
  server.take_latency();
  // Resident memory and the counters last, so that nothing before them falls into the window.
  rep.rss_warm_mib = rep.rss_max_mib = resident_mib();
  const uint64_t step_warm = step_thread_allocs();
  const uint64_t process_warm = diag::alloc_count();
  const auto t_measure = Clock::now();
  warm = true;
  run.open(run.go);

  wait_all(run.done_arrived);
  const uint64_t process_done = diag::alloc_count();
  rep.wall_s = seconds_since(t_measure);
  const uint64_t step_done = step_thread_allocs();
  rep.rss_max_mib = std::max(rep.rss_max_mib, resident_mib());
  run.open(run.release);
  for (std::thread& t : threads) t.join();
  server.stop();
  rep.total_wall_s = seconds_since(t_start);
  if (opt.progress) std::fprintf(stderr, "\n");

  rep.alloc_counting = diag::alloc_counting_available();
  if (rep.alloc_counting) {
    rep.process_allocs = static_cast<int64_t>(process_done - process_warm);
    rep.step_thread_allocs = static_cast<int64_t>(step_done - step_warm);
    for (const Client& c : clients) rep.client_allocs += c.allocs;
  }
  std::vector<double> rtt, server_ms, policy_ms;
  for (Client& c : clients) {
    rep.warmup_requests += c.warm_answered;
    rep.measured_requests += c.measured_answered;
    const auto n = static_cast<std::ptrdiff_t>(c.measured_answered);
    rtt.insert(rtt.end(), c.round_trip_ms.begin(), c.round_trip_ms.begin() + n);
    server_ms.insert(server_ms.end(), c.server_ms.begin(), c.server_ms.begin() + n);
    policy_ms.insert(policy_ms.end(), c.policy_ms.begin(), c.policy_ms.begin() + n);
  }
  rep.requests = rep.warmup_requests + rep.measured_requests;
  rep.server_requests = server.answered();
  rep.errors = run.errors;
  rep.timed_out = run.timed_out;
  rep.first_error = run.first_error;
  rep.latency_p50_ms = serve::percentile(rtt, 50);
  rep.latency_p99_ms = serve::percentile(rtt, 99);
  rep.latency_max_ms = rtt.empty() ? 0 : rtt.back();  // percentile() sorted it
  rep.server_p50_ms = median(server_ms);
  rep.policy_p50_ms = median(policy_ms);
  {
    std::lock_guard<std::mutex> lock(log_mutex);
    rep.server_log = log;
  }
  return rep;
}

}  // namespace evla::eval
