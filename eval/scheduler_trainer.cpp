#include "eval/scheduler_trainer.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <type_traits>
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
#include "eval/ranks.h"

namespace evla::eval {
namespace {

using clock_type = std::chrono::steady_clock;

// Everything one task needs: its environment, its full-step FLOPs and its success reward.
struct TaskSlot {
  sim::TaskId id;
  std::unique_ptr<sim::Env> env;
  double full_flops = 0;
  int max_calls = 0;
  float r_succ = 1.f;  // the task's success reward (--r-succ-task, else --r-succ)
};

// The info metadata says how the weights were trained: evaluate them the same way.
void save_checkpoint(const std::string& path, const sched::ActorCritic& net, const sched::MaskablePpo& ppo,
                     int iteration, const TrainerOptions& o) {
  nlohmann::json info = {{"iteration", iteration}, {"stage", o.stage}, {"updates", ppo.updates()},
                         {"head_reuse", o.ladder.head_reuse}, {"probe", o.ladder.probe}, {"level1", o.ladder.level1}, {"max_reuse", o.ladder.max_reuse}, {"execute_actions", o.execute_actions},
                         {"ensemble", o.ensemble}, {"reward_per_tick", o.reward_per_tick}};
  if (!o.r_succ_task.empty()) info["r_succ_task"] = o.r_succ_task;
  if (!o.init_add_obs.empty()) info["init_add_obs"] = o.init_add_obs;
  net.save(path, info.dump());
}

// One rollout episode's share of an iteration: its decisions and the row's sums.
struct EpisodeRollout {
  std::vector<sched::Transition> transitions;
  bool success = false;
  double flops = 0, full = 0;
};
static_assert(std::is_trivially_copyable_v<sched::Transition>, "transitions are gathered as bytes");

std::string pack(const EpisodeRollout& e) {
  std::string b(sizeof(uint64_t) + 2 * sizeof(double) + 1, '\0');
  const uint64_t n = e.transitions.size();
  char* p = b.data();
  std::memcpy(p, &n, sizeof n);
  std::memcpy(p + 8, &e.flops, 8);
  std::memcpy(p + 16, &e.full, 8);
  p[24] = e.success ? 1 : 0;
  b.append(reinterpret_cast<const char*>(e.transitions.data()), n * sizeof(sched::Transition));
  return b;
}
EpisodeRollout unpack(const std::string& b) {
  EpisodeRollout e;
  uint64_t n = 0;
  if (b.size() < 25) throw Error("train-scheduler: a gathered rollout is truncated");
  std::memcpy(&n, b.data(), 8);
  std::memcpy(&e.flops, b.data() + 8, 8);
  std::memcpy(&e.full, b.data() + 16, 8);
  e.success = b[24] != 0;
  if (b.size() != 25 + n * sizeof(sched::Transition)) throw Error("train-scheduler: a gathered rollout has the wrong size");
  e.transitions.resize(n);
  std::memcpy(e.transitions.data(), b.data() + 25, n * sizeof(sched::Transition));
  return e;
}

// The networks' weights from rank 0 to every rank (after rank 0's update).
void broadcast_weights(const Ranks& ranks, sched::ActorCritic& net) {
  if (!ranks.distributed()) return;
  for (sched::Mlp* m : {&net.pi, &net.vf}) {
    std::vector<float>& w = m->params();
    std::string bytes(reinterpret_cast<const char*>(w.data()), w.size() * sizeof(float));
    bytes = ranks.broadcast(bytes);
    if (bytes.size() != w.size() * sizeof(float)) throw Error("train-scheduler: broadcast weights of the wrong size");
    std::memcpy(w.data(), bytes.data(), bytes.size());
  }
}

// The sampling stream of rollout episode `episode`: fixed by the seed and the episode's index.
uint64_t sampler_seed(int64_t seed, int64_t episode) {
  return static_cast<uint64_t>(seed) * 1000003ull + static_cast<uint64_t>(episode);
}

}  // namespace

float task_success_reward(const std::string& spec, sim::TaskId task, float base) {
  float value = base;
  std::vector<sim::TaskId> seen;
  size_t p = 0;
  while (!spec.empty() && p <= spec.size()) {
    const size_t q = spec.find(',', p);
    const std::string entry = spec.substr(p, q == std::string::npos ? std::string::npos : q - p);
    const size_t eq = entry.find('=');
    if (eq == std::string::npos)
      throw Error("--r-succ-task '" + spec + "': entry '" + entry + "' is not TASK=VALUE");
    sim::TaskId t;
    try {
      t = sim::parse_task(entry.substr(0, eq));
    } catch (const std::exception& e) {
      throw Error("--r-succ-task '" + spec + "': " + e.what());
    }
    if (std::find(seen.begin(), seen.end(), t) != seen.end())
      throw Error("--r-succ-task '" + spec + "': task '" + entry.substr(0, eq) + "' given twice");
    seen.push_back(t);
    double v = 0;
    if (!try_parse_float(entry.substr(eq + 1), v) || !std::isfinite(v) || v < 0)
      throw Error("--r-succ-task '" + spec + "': the value of '" + entry + "' must be a finite number >= 0");
    if (t == task) value = static_cast<float>(v);
    if (q == std::string::npos) break;
    p = q + 1;
  }
  return value;
}

namespace {

// Where this rank is, for the message that ends an MPI job when one rank fails.
std::string rank_position;

TrainerReport train_here(const TrainerOptions& o, const Ranks& ranks) {
  if (o.stage != 1 && o.stage != 2) throw Error("--stage must be 1 or 2");
  if (o.model.empty()) throw Error("--model is required");
  PolicyOptions popt;
  popt.threads = o.threads;
  auto policy = Policy::load(o.model, popt);
  const ModelConfig& c = policy->model().config();

  if (!o.init_add_obs.empty() && o.init.empty())
    throw Error("train-scheduler: --init-add-obs adds inputs to the --init network; give --init");
  const sched::FeatureSubset features = sched::FeatureSubset::parse(o.obs);
  sched::ActorCritic net(o.hidden, static_cast<uint64_t>(o.seed), features.inputs());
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
    if (!o.init_add_obs.empty()) net = net.with_features(sched::FeatureSubset::parse(o.init_add_obs));
  } else {
    net.features = features;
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
    s.r_succ = task_success_reward(o.r_succ_task, t, o.r_succ);
    slots.push_back(std::move(s));
  }
  std::ofstream log;
  if (!o.log.empty() && ranks.root()) {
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
    int episodes = 0, successes = 0;
    double flops = 0, full = 0, ret = 0;
    // Rounds of one episode per rank (rank r runs episode counter + r); rank 0 takes the
    // episodes in index order until n_steps decisions, so the batch is the same whatever the
    // rank count (episodes past it are run again next iteration, as one process would).
    std::vector<sched::Transition> batch;
    bool filled = false;
    while (!filled) {
      const int64_t episode = episode_counter + ranks.rank();
      TaskSlot& slot = slots[episode % slots.size()];
      ro.profile = sim::device_profile(o.profile, slot.full_flops);
      PolicyAgent agent(*policy, &sampler, lopt, slot.max_calls);
      ppo.buffer().clear();
      EpisodeRollout mine;
      // Reward of each decision from the step's record (FLOPs, levels, teacher).
      agent.on_record = [&](const sched::StepRecord& r) {
        if (r.forced_full || ppo.buffer().empty()) return;  // no decision was sampled
        ppo.buffer().back().reward = sched::decision_reward(o.reward_weights(), r, teacher.teacher(r.xi), slot.full_flops);
        mine.flops += r.flops;
        mine.full += slot.full_flops;
      };
      sampler.reseed(sampler_seed(o.seed, episode));
      const uint64_t seed = static_cast<uint64_t>(o.seed + episode);
      rank_position = "iteration " + std::to_string(it + 1) + ", episode seed " + std::to_string(seed) + ": ";
      sim::EpisodeResult er = sim::run_episode(*slot.env, agent, seed, ro);
      sched::end_episode(ppo.buffer(), 0, er.success, slot.r_succ);
      mine.success = er.success;
      mine.transitions = ppo.buffer();
      int64_t taken = 0;
      if (ranks.root()) {
        for (const std::string& part : ranks.gather(pack(mine))) {
          if (filled) break;
          const EpisodeRollout e = ranks.distributed() ? unpack(part) : std::move(mine);
          for (const auto& t : e.transitions) ret += t.reward;
          batch.insert(batch.end(), e.transitions.begin(), e.transitions.end());
          flops += e.flops;
          full += e.full;
          ++episodes;
          successes += e.success;
          ++taken;
          filled = static_cast<int>(batch.size()) >= o.ppo.n_steps;
        }
      } else {
        ranks.gather(pack(mine));
      }
      // How many episodes rank 0 took, and whether the batch is full (negative).
      int64_t decision = filled ? -taken - 1 : taken;
      if (ranks.distributed()) {
        std::string b(reinterpret_cast<const char*>(&decision), sizeof decision);
        b = ranks.broadcast(b);
        std::memcpy(&decision, b.data(), sizeof decision);
      }
      filled = decision < 0;
      episode_counter += filled ? -decision - 1 : decision;
    }
    rank_position.clear();
    if (!ranks.root()) {
      broadcast_weights(ranks, net);  // rank 0's update
      continue;
    }
    ppo.buffer() = std::move(batch);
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
    broadcast_weights(ranks, net);
  }
  return rep;
}

}  // namespace

TrainerReport train_scheduler(const TrainerOptions& o) {
  const Ranks& ranks = Ranks::world();
  if (!ranks.distributed()) return train_here(o, ranks);
  // One failing rank ends the job (the others would wait in the gather) with where it was.
  try {
    return train_here(o, ranks);
  } catch (const std::exception& e) {
    ranks.abort("train-scheduler: " + rank_position + e.what());
  }
}

}  // namespace evla::eval
