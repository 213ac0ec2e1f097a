// evla train-scheduler: two-stage Maskable PPO training of the learned scheduler
// (eval/scheduler_trainer.h documents the rewards).
#include <cstdio>

#include "tools/evla/checked_options.h"
#include "tools/evla/command.h"
#include "tools/evla/ladder_args.h"
#include "eval/ranks.h"
#include "eval/scheduler_trainer.h"

namespace evla::tool {
using namespace evla::eval;

namespace {

TrainerOptions args;

int run() {
  check_output_path("--out", args.out);  // written after the first iteration, minutes in
  TrainerReport r = train_scheduler(args);
  if (!Ranks::world().root()) return 0;  // rank 0 reports
  std::printf("train-scheduler: %d iterations, last rollout success %.0f%%, FLOPs speedup %.2fx; weights in %s\n",
              r.iterations, 100 * r.last_success, r.last_speedup, args.out.c_str());
  return 0;
}

Registrar reg{"train-scheduler",
              [](CLI::App& app) {
                auto* c = app.add_subcommand("train-scheduler", "train the learned scheduler with Maskable PPO (stage 1 or 2)");
                c->add_option("--model", args.model, "frozen VLA model directory")->required();
                c->add_option("--stage", args.stage, "1: teacher-shaped reward; 2: success and compute only")->check(CLI::Range(1, 2));
                c->add_option("--out", args.out, "scheduler weights / checkpoint written every iteration");
                c->add_option("--init", args.init, "start from these weights (stage 2: the stage-1 result)");
                c->add_option("--init-add-obs", args.init_add_obs,
                              "with --init: inputs to add to its network (e.g. task), their weights starting at zero");
                c->add_option("--resume", args.resume, "resume from a checkpoint written by --out");
                c->add_option("--log", args.log, "append one JSON line per iteration");
                c->add_option("--iterations", args.iterations, "PPO iterations (each >= n_steps decisions)")->check(CLI::PositiveNumber);
                c->add_option("--n-steps", args.ppo.n_steps, "decisions per iteration (whole episodes, at least this many)");
                c->add_option("--batch-size", args.ppo.batch_size, "minibatch size");
                c->add_option("--epochs", args.ppo.epochs, "epochs per iteration");
                c->add_option("--lr", args.ppo.lr, "Adam learning rate");
                c->add_option("--ent-coef", args.ppo.ent_coef, "entropy coefficient");
                c->add_option("--eval-every", args.eval_every, "greedy evaluation every N iterations (0: never)");
                c->add_option("--eval-episodes", args.eval_episodes, "validation episodes per task");
                c->add_option("--tasks", args.tasks, "all, or a comma-separated list");
                c->add_option("--variant", args.variant, "visual_matching | variant_aggregation | perturbed");
                c->add_option("--latency", args.latency, "none | measured | flops");
                c->add_option("--profile", args.profile, "device profile for --latency flops");
                c->add_option("--obs", args.obs, "scheduler inputs: a subset of cka,speed,progress,image,age,plan,task (default cka,speed,progress; docs/SCHEDULER.md, \"Signals\")");
                c->add_option("--execute-actions,--call-every", args.execute_actions, "cadence: a call every N control ticks")
                    ->check(CLI::PositiveNumber);
                add_ladder_options(c, args.ladder);  // as evla eval; evaluate with the same
                c->add_option("--ensemble", args.ensemble, "temporal ensembling of overlapping chunks (evla eval --ensemble)");
                c->add_flag("--reward-per-tick", args.reward_per_tick,
                            "scale the per-decision terms by N/8 (N the cadence): penalties per simulated 0.8 s, not per call");
                c->add_option("--hidden", args.hidden, "hidden width of the two MLPs");
                c->add_option("--seed", args.seed, "first training seed (default 1000000, disjoint from evaluation)");
                c->add_option("--threads", args.threads, "threads (0: all cores)");
                c->add_option("--lambda-c", args.lambda_c, "compute penalty weight");
                c->add_option("--teacher", args.teacher, "stage 1: the teacher's threshold parameters (the line of models/M/threshold.txt; default: built-in)");
                c->add_option("--lambda-b", args.lambda_b, "stage 1: backbone teacher disagreement weight");
                c->add_option("--lambda-h", args.lambda_h, "stage 1: head teacher disagreement weight");
                c->add_option("--lambda-r", args.lambda_r, "reuse-horizon penalty weight");
                c->add_option("--r-succ", args.r_succ, "reward for a successful episode");
                c->add_option("--r-succ-task", args.r_succ_task,
                              "per-task success rewards, TASK=VALUE,... (e.g. stack=3); other tasks get --r-succ");
                return c;
              },
              run};

}  // namespace
}  // namespace evla::tool
