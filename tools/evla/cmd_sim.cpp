// `evla sim`: closed-loop episodes of the ODE arm simulation with the scripted expert (the runtime's
// policy plugs into evla::sim::BatchOptions::make_agent). See docs/SIM.md.
#include <cstdio>

#include "sim/batch.h"
#include "tools/evla/command.h"

namespace evla::tool {

namespace {

sim::BatchOptions sim_args;

CLI::App* add_sim(CLI::App& app) {
  auto* c = app.add_subcommand("sim", "run simulated episodes (ODE arm, six tasks) and report task success");
  c->add_option("--task", sim_args.task,
                "pick_place | stack | open_drawer | close_drawer | move_near | conveyor_pick | all")
      ->capture_default_str();
  c->add_option("--policy", sim_args.policy, "agent: expert")->capture_default_str();
  c->add_option("--episodes", sim_args.episodes, "episodes per task")->capture_default_str();
  c->add_option("--seed", sim_args.seed, "first episode seed (episode i uses seed + i)")->capture_default_str();
  c->add_option("--out", sim_args.out, "output folder (per-episode JSON, PNG frames, contact sheets)")
      ->capture_default_str();
  c->add_option("--variant", sim_args.variant, "visual_matching | variant_aggregation | perturbed")->capture_default_str();
  c->add_option("--json", sim_args.json, "write the success summary as JSON to this file");
  c->add_flag("--record", sim_args.record, "write NPY recordings (images, state, actions, chunks) of every episode");
  c->add_flag("--wrist-camera", sim_args.wrist_camera, "also render the wrist camera");
  c->add_option("--image-size", sim_args.image_size, "camera image size in pixels (16..224)")->capture_default_str();
  c->add_option("--execute-actions", sim_args.execute_actions, "actions of each chunk executed before the next call")
      ->capture_default_str();
  c->add_option("--action-noise", sim_args.action_noise_m,
                 "DART demonstrations: Gaussian noise (m per tick) on each executed action's "
                 "translation; the recorded chunks stay clean")
      ->capture_default_str();
  c->add_option("--latency", sim_args.latency, "none | measured | flops | fixed")->capture_default_str();
  c->add_option("--latency-ms", sim_args.latency_ms, "simulated latency per call for --latency fixed")
      ->capture_default_str();
  c->add_option("--profile", sim_args.profile, "device profile for --latency flops: robot-72ms | robot-36ms | "
                                               "robot-144ms | <N>ms")
      ->capture_default_str();
  c->add_option("--frame-episodes", sim_args.frame_episodes, "episodes per task whose PNG frames are written")
      ->capture_default_str();
  c->add_option("--max-steps", sim_args.max_ticks, "control-step limit per episode (0: the task's own)")
      ->capture_default_str();
  c->add_flag("--quiet", sim_args.quiet, "no progress line");
  return c;
}

int run_sim() {
  sim::BatchSummary s = sim::run_batch(sim_args, stderr, stdout);
  return s.overall.episodes > 0 ? 0 : 1;
}

Registrar sim_reg{"sim", add_sim, run_sim};

}  // namespace
}  // namespace evla::tool
