// evla step: run N control steps of a model on a synthetic or recorded observation and print the
// latency of every segment, the total and the control frequency.
#include <cstdio>
#include <memory>

#include "core/checked_input.h"
#include "scheduler/factory.h"
#include "scheduler/scheduled_policy.h"

#include "tools/evla/backend_args.h"
#include "tools/evla/command.h"
#include "eval/model_source.h"
#include "eval/step_timing.h"
#include "eval/trace.h"

namespace evla::tool {
using namespace evla::eval;

namespace {

struct StepArgs {
  ModelSource source;
  std::string observation;
  int steps = 20, warmup = 3, threads = 0;
  uint64_t seed = 0;
  BackendArgs backend;
  bool print_actions = false;
  std::string trace, scheduler;  // --trace FILE (Chrome trace JSON), --scheduler SPEC
} args;

int run_step() {
  // Opened first: a path that cannot be written fails before a long model load.
  std::unique_ptr<TraceWriter> trace;
  if (!args.trace.empty()) trace = std::make_unique<TraceWriter>(args.trace, "evla step");
  PolicyOptions opt;
  opt.threads = args.threads;
  args.backend.apply(opt);
  opt.vulkan_timestamps = trace != nullptr;  // the device's dispatches as kernel events
  auto policy = Policy::load(args.source.resolve(), opt);
  policy->reset(args.seed);
  OwnedObservation obs = args.observation.empty() ? synthetic_observation(*policy, args.seed)
                                                  : load_observation(args.observation);
  const auto& c = policy->model().config();
  std::printf("evla step: model %s (%s head), %d threads, backend %s, instruction \"%s\"\n",
              excerpt(c.name).c_str(), head_type_name(c.head.type), policy->pool().size(),
              policy->backend_name().c_str(), excerpt(obs.instruction, 200).c_str());
  StepTiming t;
  if (args.trace.empty() && args.scheduler.empty()) {
    t = time_steps(*policy, obs, args.steps, args.warmup);
  } else {
    // Through the scheduler's ladder when --scheduler is given; every timed step traced.
    std::unique_ptr<sched::SchedulingPolicy> sp;
    std::unique_ptr<sched::ScheduledPolicy> scheduled;
    if (!args.scheduler.empty()) {
      sp = sched::make_scheduling_policy(args.scheduler);
      scheduled = std::make_unique<sched::ScheduledPolicy>(*policy, *sp);
      scheduled->reset(args.seed, args.steps + args.warmup);
      std::printf("  scheduler %s (probe-first, residual level 1)\n", sp->name().c_str());
    }
    t = time_steps_traced(*policy, scheduled.get(), obs, args.steps, args.warmup, trace.get());
    if (trace) {
      trace->close();
      std::printf("  trace: %s (%zu events; open in chrome://tracing or ui.perfetto.dev)\n", args.trace.c_str(),
                  trace->size());
    }
  }
  print_step_timing(t, true);
  if (args.print_actions) {
    ActionChunk chunk = policy->make_chunk();
    policy->step(obs.view(), chunk);
    std::printf("  action chunk (%d x %d):\n", chunk.horizon, chunk.action_dim);
    for (int k = 0; k < chunk.horizon; ++k) {
      std::printf("   ");
      for (int d = 0; d < chunk.action_dim; ++d) std::printf(" %+.4f", chunk.at(k, d));
      std::printf("\n");
    }
  }
  return 0;
}

Registrar reg{"step",
              [](CLI::App& app) {
                auto* c = app.add_subcommand("step", "run N policy steps and print per-segment latency and Hz");
                args.source.add_options(c);
                c->add_option("--observation", args.observation,
                              "observation .safetensors (input.image.N, input.state, metadata instruction); default synthetic");
                c->add_option("--steps", args.steps, "timed steps")->check(CLI::PositiveNumber);
                c->add_option("--warmup", args.warmup, "untimed warm-up steps")->check(CLI::NonNegativeNumber);
                c->add_option("--threads", args.threads, "threads (0: all cores)")->check(CLI::NonNegativeNumber);
                c->add_option("--seed", args.seed, "episode seed (initial noise, synthetic image)");
                args.backend.add_options(c);
                c->add_flag("--print-actions", args.print_actions, "print the last action chunk");
                c->add_option("--trace", args.trace,
                              "write a Chrome trace JSON of the timed steps (segments, kernels, scheduler decisions)");
                c->add_option("--scheduler", args.scheduler,
                              "run the steps through the ElegantVLA ladder with this scheduling policy "
                              "(full, random[:p], stride-K, threshold, ...); default: no scheduler");
                return c;
              },
              run_step};

}  // namespace
}  // namespace evla::tool
