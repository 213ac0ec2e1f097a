// evla bench sim: the simulator's cost per control step (physics of one tick + rendering), per
// task, against the 2 ms budget (the simulator must never dominate policy evaluation).
#include <cstdio>

#include "sim/bench.h"
#include "bench/bench_registry.h"

namespace evla::tool {
using namespace evla::bench;

namespace {

struct {
  std::string tasks = "all";
  int steps = 200, image_size = 64;
  bool wrist = false;
} args;

int run() {
  const std::vector<sim::TaskId> tasks = sim::parse_task_list(args.tasks);
  std::printf("%-14s %10s %10s %10s %10s\n", "task", "ms/step", "physics", "render", "budget");
  for (sim::TaskId t : tasks) {
    sim::SimBenchResult r = sim::bench_sim(t, args.steps, args.image_size, args.wrist);
    std::printf("%-14s %10.3f %10.3f %10.3f %9.0f%%\n", sim::task_name(t).c_str(), r.ms_per_step, r.physics_ms,
                r.render_ms, 100 * r.ms_per_step / 2.0);
  }
  std::printf("(budget: 2 ms per control step; %d steps, %dx%d image%s)\n", args.steps, args.image_size,
              args.image_size, args.wrist ? ", wrist camera" : "");
  return 0;
}

BenchRegistrar reg{"sim", [](CLI::App& bench) {
  auto* c = bench.add_subcommand("sim", "simulator physics + rendering per control step");
  c->add_option("--task", args.tasks, "all, or a comma-separated list of tasks");
  c->add_option("--steps", args.steps, "control steps timed per task");
  c->add_option("--image-size", args.image_size, "camera resolution (square)");
  c->add_flag("--wrist-camera", args.wrist, "render the wrist camera too");
  return c;
}, run};

}  // namespace
}  // namespace evla::tool
