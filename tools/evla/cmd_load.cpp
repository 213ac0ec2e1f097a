// evla load-test: evla serve in this process on 127.0.0.1, N clients over the real protocol, a
// fixed number of requests each (eval/serve_load.h). Reports errors, resident-memory growth after
// the warm-up, heap allocations (the whole process per request, and the policy steps' own),
// round-trip latency and throughput. --check: exit status 1 when a limit is broken.
#include <cstdio>
#include <nlohmann/json.hpp>
#include <string>

#include "core/error.h"
#include "core/output_file.h"
#include "eval/serve_load.h"
#include "tools/evla/checked_options.h"
#include "tools/evla/command.h"

namespace evla::tool {
using namespace evla::eval;

namespace {

ServeLoadOptions opt;
std::string json_path;
double max_growth_mib = 1.0;
bool check = false, quiet = false;

int run_load_cmd() {
  check_output_path("--json", json_path);  // before the run, not after it
  opt.progress = !quiet;
  check_serve_load_options(opt);
  std::printf("evla load-test: model %s, protocol %s, scheduler %s, %d clients x %lld requests (warm-up %lld each), threads %d\n",
              opt.model.c_str(), opt.protocol.c_str(), opt.scheduler.c_str(), opt.clients, (long long)opt.requests,
              (long long)opt.warmup, opt.threads);
  std::fflush(stdout);
  const ServeLoadReport r = run_serve_load(opt);
  const int64_t expected = int64_t(opt.clients) * (opt.requests + opt.warmup);
  const bool req_ok = r.errors == 0 && !r.timed_out && r.requests == expected && r.server_requests == expected;
  const bool mem_ok = r.rss_growth_mib() <= max_growth_mib;
  const bool step_ok = !r.alloc_counting || r.step_thread_allocs == 0;
  auto verdict = [](bool ok) { return ok ? "PASS" : "FAIL"; };
  std::printf("server: %s, %d session(s)%s, scheduler %s\n", r.protocol.c_str(), r.sessions,
              r.protocol == "gr00t" ? " shared by every client (one REP socket)" : ", one per client", r.scheduler.c_str());
  std::printf("requests: %lld answered of %lld (%lld measured, %lld warm-up), the server counted %lld, errors %lld%s %s\n",
              (long long)r.requests, (long long)expected, (long long)r.measured_requests, (long long)r.warmup_requests,
              (long long)r.server_requests, (long long)r.errors, r.timed_out ? ", time limit passed" : "", verdict(req_ok));
  if (!r.first_error.empty()) std::printf("first error: %s\n", r.first_error.c_str());
  if (!req_ok)
    for (const std::string& line : r.server_log) std::fprintf(stderr, "%s\n", line.c_str());
  std::printf("round trip (client): p50 %.3f ms, p99 %.3f ms, max %.3f ms; server infer_ms p50 %.3f ms; policy step p50 %.3f ms\n",
              r.latency_p50_ms, r.latency_p99_ms, r.latency_max_ms, r.server_p50_ms, r.policy_p50_ms);
  std::printf("throughput: %lld requests in %.2f s, %.0f requests/s (%.2f s in all, model load included)\n",
              (long long)r.measured_requests, r.wall_s, r.requests_per_s(), r.total_wall_s);
  std::printf("resident memory: %.2f MiB after warm-up, max %.2f: growth %.3f MiB (limit %.3f) %s\n", r.rss_warm_mib,
              r.rss_max_mib, r.rss_growth_mib(), max_growth_mib, verdict(mem_ok));
  if (r.alloc_counting) {
    std::printf("allocations per request, whole process: %.2f (%lld in %lld requests): client threads %.2f, server %.2f, policy steps %.2f\n",
                r.per_request(r.process_allocs), (long long)r.process_allocs, (long long)r.measured_requests,
                r.per_request(r.client_allocs), r.per_request(r.server_allocs()), r.per_request(r.step_thread_allocs));
    std::printf("allocations in policy steps (the server's step thread) after warm-up: %lld %s\n",
                (long long)r.step_thread_allocs, verdict(step_ok));
  } else {
    std::printf("heap allocations: not counted in this build (sanitizer allocator)\n");
  }
  const bool ok = req_ok && mem_ok && step_ok;
  std::printf("load-test: %s\n", ok ? "PASS" : "FAIL");
  if (!json_path.empty()) {
    nlohmann::json j = {{"model", opt.model}, {"protocol", r.protocol}, {"scheduler", r.scheduler},
                        {"clients", r.clients}, {"sessions", r.sessions}, {"threads", opt.threads},
                        {"requests_per_client", opt.requests}, {"warmup_per_client", opt.warmup},
                        {"requests", r.requests}, {"measured_requests", r.measured_requests},
                        {"warmup_requests", r.warmup_requests}, {"server_requests", r.server_requests},
                        {"errors", r.errors}, {"first_error", r.first_error}, {"timed_out", r.timed_out},
                        {"rss_warm_mib", r.rss_warm_mib}, {"rss_max_mib", r.rss_max_mib},
                        {"rss_growth_mib", r.rss_growth_mib()}, {"alloc_counting", r.alloc_counting},
                        {"process_allocs", r.process_allocs}, {"allocs_per_request", r.per_request(r.process_allocs)},
                        {"client_allocs", r.client_allocs}, {"server_allocs", r.server_allocs()},
                        {"step_thread_allocs", r.step_thread_allocs},
                        {"latency_p50_ms", r.latency_p50_ms}, {"latency_p99_ms", r.latency_p99_ms},
                        {"latency_max_ms", r.latency_max_ms}, {"server_infer_p50_ms", r.server_p50_ms},
                        {"policy_p50_ms", r.policy_p50_ms}, {"wall_s", r.wall_s}, {"total_wall_s", r.total_wall_s},
                        {"requests_per_s", r.requests_per_s()}, {"pass", ok}};
    const std::string why = write_whole_file(json_path, j.dump(2) + "\n");
    if (!why.empty()) throw Error(json_path + ": " + why);
  }
  return check && !ok ? 1 : 0;
}

Registrar reg{"load-test",
              [](CLI::App& app) {
                auto* c = app.add_subcommand("load-test", "evla serve on 127.0.0.1 under N clients: errors, memory growth, allocations, latency");
                c->add_option("--model", opt.model, "model directory")->required();
                c->add_option("--protocol", opt.protocol, "openpi (a session per client) or gr00t (one session, shared)")->capture_default_str();
                c->add_option("--clients", opt.clients, "client threads")->capture_default_str();
                c->add_option("--requests", opt.requests, "measured requests per client, after its warm-up")->capture_default_str();
                c->add_option("--warmup", opt.warmup, "requests per client before anything is measured")->capture_default_str();
                c->add_option("--scheduler", opt.scheduler, "none, auto (learned:MODEL/scheduler.safetensors if present, else threshold) or any evla eval spec")->capture_default_str();
                c->add_option("--threads", opt.threads, "threads of the server's pool (0: all cores)")->capture_default_str();
                c->add_option("--seed", opt.seed, "the sessions' noise seed and the synthetic observation's")->capture_default_str();
                c->add_option("--time-limit", opt.time_limit_s, "seconds for the whole run; past it the clients stop and the run fails")->capture_default_str();
                c->add_option("--max-rss-growth", max_growth_mib, "allowed resident-memory growth after warm-up, MiB")->capture_default_str();
                c->add_option("--json", json_path, "write the report as JSON");
                c->add_flag("--check", check, "exit status 1 on an error, memory growth beyond the limit or an allocation in a policy step");
                c->add_flag("--quiet", quiet, "no progress line");
                return c;
              },
              run_load_cmd};

}  // namespace
}  // namespace evla::tool
