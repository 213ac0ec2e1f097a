// evla soak: a long closed-loop run of a model with its scheduler, judging what a robot running for
// hours needs: resident memory flat after warm-up (growth <= 1 MiB), zero heap allocations per
// step, and the same actions as a fresh process for the same seed. Exit status 1 if any fails.
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdio>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "runtime/checksum.h"
#include "core/error.h"
#include "core/output_file.h"
#include "tools/evla/checked_options.h"
#include "tools/evla/command.h"
#include "tools/evla/ladder_args.h"
#include "eval/soak.h"
#include "tools/evla/backend_args.h"

extern char** environ;

namespace evla::tool {
using namespace evla::eval;

namespace {

SoakOptions opt;
BackendArgs backend;
std::string json_path;
double max_growth_mib = 1.0;
bool no_verify = false, quiet = false, checksum_only = false;

// Runs this executable again as `evla soak ... --steps 1 --checksum-only` and returns the first
// episode's checksum it prints.
uint64_t fresh_process_checksum(const std::string& scheduler) {
  std::vector<std::string> a = {"evla", "soak", "--model", opt.model, "--scheduler", scheduler,
                                "--tasks", opt.tasks, "--variant", opt.variant,
                                "--threads", std::to_string(opt.threads),
                                "--execute-actions", std::to_string(opt.execute_actions),
                                "--max-reuse", std::to_string(opt.ladder.max_reuse), "--probe", opt.ladder.probe,
                                "--level1", opt.ladder.level1, "--head-reuse", opt.ladder.head_reuse, "--seed", std::to_string(opt.seed),
                                "--steps", "1", "--warmup", "0", "--checksum-only"};
  for (const std::string& b : backend.argv()) a.push_back(b);
  std::vector<char*> argv;
  for (auto& s : a) argv.push_back(s.data());
  argv.push_back(nullptr);
  int fds[2];
  if (pipe(fds) != 0) throw Error("evla soak: pipe() failed");
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_adddup2(&fa, fds[1], 1);
  posix_spawn_file_actions_addclose(&fa, fds[0]);
  pid_t pid = 0;
  const int rc = posix_spawn(&pid, "/proc/self/exe", &fa, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&fa);
  close(fds[1]);
  if (rc != 0) {
    close(fds[0]);
    throw Error("evla soak: cannot start a fresh process (/proc/self/exe)");
  }
  std::string out;
  char buf[256];
  ssize_t n;
  while ((n = read(fds[0], buf, sizeof(buf))) > 0) out.append(buf, size_t(n));
  close(fds[0]);
  int status = 0;
  waitpid(pid, &status, 0);
  const std::string key = "first-episode checksum ";
  const size_t at = out.find(key);
  if (!WIFEXITED(status) || WEXITSTATUS(status) != 0 || at == std::string::npos)
    throw Error("evla soak: the fresh process failed (exit " + std::to_string(WEXITSTATUS(status)) + "): " + out);
  return std::stoull(out.substr(at + key.size(), 16), nullptr, 16);
}

int run_soak_cmd() {
  backend.apply(opt.backend);
  if (checksum_only) {
    opt.progress = false;
    SoakReport r = run_soak(opt);
    std::printf("first-episode checksum %s\n", checksum_hex(r.first_episode_checksum).c_str());
    return 0;
  }
  opt.progress = !quiet;
  check_output_path("--json", json_path);  // before the soak, not after it
  std::printf("evla soak: model %s, scheduler %s, backend %s, %lld steps (warm-up %lld), tasks %s, threads %d\n",
              opt.model.c_str(), resolve_soak_scheduler(opt.scheduler, opt.model).c_str(), backend.backend.c_str(),
              (long long)opt.steps, (long long)opt.warmup, opt.tasks.c_str(), opt.threads);
  std::fflush(stdout);
  const SoakReport r = run_soak(opt);
  bool fresh_ok = true;
  uint64_t fresh = 0;
  if (!no_verify) {
    fresh = fresh_process_checksum(r.scheduler);
    fresh_ok = fresh == r.first_episode_checksum;
  }
  const bool mem_ok = r.rss_growth_mib() <= max_growth_mib;
  const bool alloc_ok = !r.alloc_counting || r.allocs_after_warmup == 0;
  const bool rerun_ok = r.rerun_checksum == r.first_episode_checksum;
  auto verdict = [](bool ok) { return ok ? "PASS" : "FAIL"; };
  std::printf("steps %lld in %lld episodes (%lld successes), %.1f s, %.2f ms per step (policy + simulator)\n",
              (long long)r.steps, (long long)r.episodes, (long long)r.successes, r.wall_s, r.mean_step_ms);
  std::printf("levels: backbone 0-4 %lld %lld %lld %lld %lld, head 0-2 %lld %lld %lld, forced full %lld\n",
              (long long)r.backbone_hist[0], (long long)r.backbone_hist[1], (long long)r.backbone_hist[2],
              (long long)r.backbone_hist[3], (long long)r.backbone_hist[4], (long long)r.head_hist[0],
              (long long)r.head_hist[1], (long long)r.head_hist[2], (long long)r.forced_full);
  std::printf("resident memory: %.2f MiB after warm-up (%lld steps), max %.2f, end %.2f: growth %.3f MiB (limit %.3f) %s\n",
              r.rss_warm_mib, (long long)r.warmup_steps, r.rss_max_mib, r.rss_end_mib, r.rss_growth_mib(),
              max_growth_mib, verdict(mem_ok));
  if (r.alloc_counting)
    std::printf("heap allocations per step after warm-up (%s): %lld in %lld steps %s (warm-up: %lld)\n",
                r.alloc_scope.c_str(), (long long)r.allocs_after_warmup, (long long)(r.steps - r.warmup_steps),
                verdict(alloc_ok), (long long)r.allocs_warmup);
  else
    std::printf("heap allocations: not counted in this build (sanitizer allocator)\n");
  std::printf("first episode (%lld steps) checksum %s; rerun after the soak %s %s",
              (long long)r.first_episode_steps, checksum_hex(r.first_episode_checksum).c_str(),
              checksum_hex(r.rerun_checksum).c_str(), verdict(rerun_ok));
  if (!no_verify) std::printf("; fresh process %s %s", checksum_hex(fresh).c_str(), verdict(fresh_ok));
  std::printf("\n");
  const bool ok = mem_ok && alloc_ok && rerun_ok && fresh_ok;
  std::printf("soak: %s\n", ok ? "PASS" : "FAIL");
  if (!json_path.empty()) {
    nlohmann::json j = {{"model", opt.model}, {"scheduler", r.scheduler}, {"backend", r.backend_name}, {"alloc_scope", r.alloc_scope},
                        {"threads", opt.threads}, {"steps", r.steps}, {"episodes", r.episodes},
                        {"successes", r.successes}, {"warmup_steps", r.warmup_steps},
                        {"rss_warm_mib", r.rss_warm_mib}, {"rss_max_mib", r.rss_max_mib},
                        {"rss_end_mib", r.rss_end_mib}, {"rss_growth_mib", r.rss_growth_mib()},
                        {"alloc_counting", r.alloc_counting}, {"allocs_after_warmup", r.allocs_after_warmup},
                        {"backbone_levels", r.backbone_hist}, {"head_levels", r.head_hist},
                        {"forced_full", r.forced_full},
                        {"first_episode_checksum", checksum_hex(r.first_episode_checksum)},
                        {"rerun_checksum", checksum_hex(r.rerun_checksum)},
                        {"fresh_process_checksum", no_verify ? std::string() : checksum_hex(fresh)},
                        {"wall_s", r.wall_s}, {"mean_step_ms", r.mean_step_ms}, {"pass", ok}};
    const std::string why = write_whole_file(json_path, j.dump(2) + "\n");
    if (!why.empty()) throw Error(json_path + ": " + why);
  }
  return ok ? 0 : 1;
}

Registrar reg{"soak",
              [](CLI::App& app) {
                auto* c = app.add_subcommand("soak", "long closed-loop run: memory growth, heap allocations per step, reproducibility");
                c->add_option("--model", opt.model, "model directory")->required();
                c->add_option("--steps", opt.steps, "policy calls (whole episodes run until at least this many)");
                c->add_option("--warmup", opt.warmup, "calls before memory and allocations are judged (at least one episode per task)");
                c->add_option("--scheduler", opt.scheduler, "auto (learned:MODEL/scheduler.safetensors if present, else threshold) or any evla eval spec");
                backend.add_options(c);
                c->add_option("--tasks", opt.tasks, "all, or a comma-separated list (episodes cycle over them)");
                c->add_option("--variant", opt.variant, "visual_matching | variant_aggregation | perturbed");
                c->add_option("--threads", opt.threads, "threads (default 1; 0: all cores)");
                c->add_option("--execute-actions", opt.execute_actions, "actions of each chunk executed per call");
                add_ladder_options(c, opt.ladder);
                c->add_option("--seed", opt.seed, "first episode seed");
                c->add_option("--max-rss-growth", max_growth_mib, "allowed resident-memory growth after warm-up, MiB");
                c->add_option("--json", json_path, "write the report as JSON");
                c->add_flag("--no-verify", no_verify, "skip the fresh-process comparison");
                c->add_flag("--quiet", quiet, "no progress line");
                c->add_flag("--checksum-only", checksum_only, "(internal) print the first episode's checksum and exit");
                return c;
              },
              run_soak_cmd};

}  // namespace
}  // namespace evla::tool
