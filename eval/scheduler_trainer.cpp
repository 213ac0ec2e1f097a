#include "eval/scheduler_trainer.h"

#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <nlohmann/json.hpp>

#include "core/checked_input.h"
#include "core/error.h"
#include "runtime/safetensors.h"
#include "scheduler/factory.h"
#include "scheduler/learned.h"
#include "sim/runner.h"
#include "sim/tasks.h"
#include "eval/policy_agent.h"

namespace evla::eval {
namespace {

using clock_type = std::chrono::steady_clock;

// Everything one task needs: its environment and its full-step FLOPs.
struct TaskSlot {
  sim::TaskId id;
  std::unique_ptr<sim::Env> env;
  double full_flops = 0;
  int max_calls = 0;
};

// The info metadata says how the weights were trained: evaluate them the same way.
void save_checkpoint(const std::string& path, const sched::ActorCritic& net, const sched::MaskablePpo& ppo,
                     int iteration, const TrainerOptions& o) {
  nlohmann::json info = {{"iteration", iteration}, {"stage", o.stage}, {"updates", ppo.updates()},
                         {"head_reuse", o.ladder.head_reuse}, {"probe", o.ladder.probe}, {"level1", o.ladder.level1}, {"max_reuse", o.ladder.max_reuse}, {"execute_actions", o.execute_actions},
                         {"ensemble", o.ensemble}, {"reward_per_tick", o.reward_per_tick}};
  net.save(path, info.dump());
}

}  // namespace

float decision_reward(const TrainerOptions& o, const sched::StepRecord& r, const sched::Decision& teacher,
                      double full_flops) {
  float rew = -o.lambda_c * static_cast<float>(r.flops / full_flops) -
              o.lambda_r * sched::reuse_horizon(r.decision.backbone) / 3.f;
  if (o.stage == 1)
    rew -= o.lambda_b * std::abs(r.decision.backbone - teacher.backbone) / 4.f +
           o.lambda_h * std::abs(r.decision.head - teacher.head) / 2.f;
  return o.reward_per_tick ? rew * static_cast<float>(o.execute_actions) / 8.f : rew;
}

void end_episode(std::vector<sched::Transition>& buffer, size_t first, bool success, float r_succ) {
  if (buffer.size() <= first) return;  // no decision was sampled in this episode
  buffer.back().reward += success ? r_succ : 0.f;
  buffer.back().done = true;
}

TrainerReport train_scheduler(const TrainerOptions& o) {
  if (o.stage != 1 && o.stage != 2) throw Error("--stage must be 1 or 2");
  if (o.model.empty()) throw Error("--model is required");
  PolicyOptions popt;
  popt.threads = o.threads;
  auto policy = Policy::load(o.model, popt);
  const ModelConfig& c = policy->model().config();

  sched::ActorCritic net(o.hidden, static_cast<uint64_t>(o.seed));
  int start_iteration = 0;
  if (!o.resume.empty()) {
    net = sched::ActorCritic::load(o.resume);
    SafeTensors st = SafeTensors::open(o.resume);
    auto it = st.metadata().find("info");
    if (it != st.metadata().end()) {
      check_json_depth(it->second, o.resume + ": metadata 'info'");
      try {
        const nlohmann::json info = nlohmann::json::parse(it->second);
        const nlohmann::json iteration = info.is_object() ? info.value("iteration", nlohmann::json(0)) : nlohmann::json();
        if (!iteration.is_number_integer() || iteration.get<int64_t>() < 0 || iteration.get<int64_t>() > (1 << 30))
          throw Error(o.resume + ": metadata 'info': 'iteration' must be an integer in [0, 2^30]");
        start_iteration = iteration.get<int>();
      } catch (const nlohmann::json::exception& e) {
        throw Error(o.resume + ": metadata 'info' is not JSON: " + excerpt(e.what(), 200));
      }
    }
  } else if (!o.init.empty()) {
    net = sched::ActorCritic::load(o.init);  // stage 2 starts from stage 1
  } else {
    net.features = sched::FeatureSubset::parse(o.obs);
  }
  sched::MaskablePpo ppo(net, o.ppo);
  sched::PpoSamplingPolicy sampler(net, ppo, static_cast<uint64_t>(o.seed) + start_iteration);
  sched::ThresholdPolicy teacher(sched::parse_threshold_params(o.teacher, "teacher " + o.teacher));
  const sched::LadderOptions lopt = o.ladder.options(o.execute_actions);

  std::vector<TaskSlot> slots;
  for (sim::TaskId t : sim::parse_task_list(o.tasks)) {
    TaskSlot s;
    s.id = t;
    s.env = std::make_unique<sim::Env>(env_config_for(c, t, o.variant));
    std::vector<int> ids;
    policy->tokenizer().encode(sim::task_instruction(t), c.llm.max_text_tokens, ids);
    policy->model().set_text(ids);
    s.full_flops = policy->model().full_step_flops();
    s.max_calls = s.env->step_limit() / std::max(1, o.execute_actions) + 2;
    slots.push_back(std::move(s));
  }
  std::ofstream log;
  if (!o.log.empty()) {
    log.open(o.log, std::ios::app);
    if (!log) throw Error(o.log + ": cannot open the training log for appending");
  }

  sim::RunnerOptions ro;
  ro.execute_actions = o.execute_actions;
  ro.ensemble = sim::parse_ensemble(o.ensemble);
  ro.latency = sim::parse_latency_mode(o.latency);
  sched::Rng64 update_rng(static_cast<uint64_t>(o.seed) * 3 + start_iteration);
  TrainerReport rep;
  int64_t episode_counter = int64_t(start_iteration) * 1000;
  const auto t_start = clock_type::now();
  for (int it = start_iteration; it < o.iterations; ++it) {
    ppo.buffer().clear();
    int episodes = 0, successes = 0;
    double flops = 0, full = 0, ret = 0;
    while (static_cast<int>(ppo.buffer().size()) < o.ppo.n_steps) {
      TaskSlot& slot = slots[episode_counter % slots.size()];
      ro.profile = sim::device_profile(o.profile, slot.full_flops);
      PolicyAgent agent(*policy, &sampler, lopt, slot.max_calls);
      const size_t first = ppo.buffer().size();
      // Reward of each decision from the step's record (FLOPs, levels, teacher).
      agent.on_record = [&](const sched::StepRecord& r) {
        if (r.forced_full || ppo.buffer().size() == first) return;  // no decision was sampled
        ppo.buffer().back().reward = decision_reward(o, r, teacher.teacher(r.xi), slot.full_flops);
        flops += r.flops;
        full += slot.full_flops;
      };
      const uint64_t seed = static_cast<uint64_t>(o.seed + episode_counter++);
      sim::EpisodeResult er = sim::run_episode(*slot.env, agent, seed, ro);
      end_episode(ppo.buffer(), first, er.success, o.r_succ);
      for (size_t i = first; i < ppo.buffer().size(); ++i) ret += ppo.buffer()[i].reward;
      ++episodes;
      successes += er.success;
    }
    ppo.compute_returns(0.f);
    sched::UpdateStats us = ppo.update(update_rng);
    const double elapsed = std::chrono::duration<double>(clock_type::now() - t_start).count();
    const int done = it + 1 - start_iteration, left = o.iterations - it - 1;
    rep.iterations = it + 1;
    rep.last_success = double(successes) / episodes;
    rep.last_speedup = flops > 0 ? full / flops : 0;
    rep.last_return = ret / episodes;
    if (!o.quiet)
      std::printf("[stage %d] iteration %d/%d: %d episodes, success %.0f%%, FLOPs speedup %.2fx, return %.3f, "
                  "policy loss %.4f, value loss %.4f, entropy %.3f, kl %.4f | %.0f s, ETA %.0f s\n",
                  o.stage, it + 1, o.iterations, episodes, 100 * rep.last_success, rep.last_speedup,
                  rep.last_return, us.policy_loss, us.value_loss, us.entropy, us.approx_kl, elapsed,
                  elapsed / done * left);
    std::fflush(stdout);
    nlohmann::json row = {{"iteration", it + 1}, {"stage", o.stage}, {"episodes", episodes},
                          {"success", rep.last_success}, {"flops_speedup", rep.last_speedup},
                          {"return", rep.last_return}, {"policy_loss", us.policy_loss},
                          {"value_loss", us.value_loss}, {"entropy", us.entropy}, {"approx_kl", us.approx_kl},
                          {"clip_fraction", us.clip_fraction}, {"seconds", elapsed}};
    // Periodic greedy evaluation on validation seeds (2,000,000+), disjoint from both sets.
    if (o.eval_every > 0 && ((it + 1) % o.eval_every == 0 || it + 1 == o.iterations)) {
      sched::LearnedPolicy greedy(net);
      int ok = 0, n = 0;
      double ef = 0, efull = 0;
      for (auto& slot : slots) {
        ro.profile = sim::device_profile(o.profile, slot.full_flops);
        PolicyAgent agent(*policy, &greedy, lopt, slot.max_calls);
        for (int e = 0; e < o.eval_episodes; ++e) {
          sim::EpisodeResult er = sim::run_episode(*slot.env, agent, 2000000 + e, ro);
          ok += er.success;
          ++n;
        }
        ef += agent.stats().flops;
        efull += slot.full_flops * agent.stats().calls;
      }
      row["eval_success"] = double(ok) / n;
      row["eval_flops_speedup"] = ef > 0 ? efull / ef : 0;
      if (!o.quiet)
        std::printf("  eval (greedy, %d episodes): success %.0f%%, FLOPs speedup %.2fx\n", n, 100.0 * ok / n,
                    (double)row["eval_flops_speedup"]);
    }
    if (!o.log.empty()) {
      log << row.dump() << "\n" << std::flush;
      if (!log) throw Error(o.log + ": write failed (disk full?)");
    }
    save_checkpoint(o.out, net, ppo, it + 1, o);
  }
  return rep;
}

}  // namespace evla::eval
