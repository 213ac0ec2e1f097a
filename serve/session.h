// One client's policy state on a server: its own Policy (with a ScheduledPolicy when a scheduler
// is given), the observation mapper's buffers, the chunk, and the episode. Episodes start at
// creation, on the mapping's reset key set true, and when the state jumps beyond the mapping's
// bound: the scheduler's caches never carry across episodes (docs/SERVE.md, "Episodes").
#pragma once
#include <chrono>
#include <cstdint>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include <msgpack.hpp>
#include <nlohmann/json.hpp>

#include "runtime/policy.h"
#include "scheduler/scheduled_policy.h"
#include "serve/deadline.h"
#include "serve/mapping.h"
#include "serve/msgpack_doc.h"
#include "serve/step_thread.h"
#include "sim/action_ensemble.h"

namespace evla::serve {

struct SessionOptions {
  std::string scheduler;        // a --scheduler spec; "" or "none": the policy without hooks
  sched::LadderOptions ladder;  // --probe, --level1, --max-reuse, --head-reuse
  uint64_t seed = 0;            // every episode's noise seed (so a reset equals a fresh session)
  int episode_steps = 120;      // calls an episode is expected to take: the progress signal's T
  int warmup_steps = 2;         // full steps on a synthetic observation at creation
  int execute_actions = 8;      // chunk rows the client runs between two calls (ensemble, continuation)
  sim::EnsembleOptions ensemble;  // temporal ensembling in the server (none: the policy's chunk)
  double deadline_ms = 0;       // per call, from the message's arrival (0: none; serve/deadline.h)
};

enum class ResetReason { None, Key, StateJump };
const char* reset_reason_name(ResetReason r);  // "none", "key", "state_jump"

struct StepInfo {
  double step_ms = 0;     // the policy step alone (on the step thread)
  double flops = 0;       // executed, the scheduler's own included
  double full_flops = 0;  // a full step of the model
  int backbone_level = 0, head_level = 0;
  int episode_step = 0;   // this call's index in its episode (0: the first)
  ResetReason reset = ResetReason::None;  // why this call started a new episode
  DeadlineOutcome deadline = DeadlineOutcome::Off;  // Continued: no step ran (levels -1, flops 0)
};

// What both protocols report of a step (openpi's `evla` map, GR00T's info): deadline,
// backbone_level, head_level, flops, full_flops, episode_step, reset; kStepInfoFields pairs.
constexpr uint32_t kStepInfoFields = 7;
void pack_step_info(msgpack::packer<msgpack::sbuffer>& pk, const StepInfo& info);

class Session {
 public:
  // Takes the loaded policy; runs the warm-up steps (through `steps` when given) and starts the
  // first episode. Throws evla::Error for a bad scheduler spec or a mapping that does not fit.
  Session(std::unique_ptr<Policy> policy, const Mapping& mapping, const SessionOptions& opt,
          StepThread* steps = nullptr);
  ~Session();

  // One request: maps the observation (Error naming the key), starts a new episode when the
  // reset key is true or the state jumped, runs the policy step on the step thread.
  // `arrival`: when the request's message arrived (the deadline counts from it).
  using Clock = std::chrono::steady_clock;
  const StepInfo& step(const MsgDocument& observation, Clock::time_point arrival = Clock::now());
  // The same for an observation another protocol has mapped (its views valid during the call).
  // `prompt_field` names the instruction in errors ("" : the mapping's prompt key).
  // `episode`: the new episode's seed and length when reset_requested (unset: the options').
  const StepInfo& step(const Observation& obs, bool reset_requested, std::string_view prompt_field = {},
                       const EpisodeStart& episode = {}, Clock::time_point arrival = Clock::now());
  // A new episode (fresh caches, the episode noise from the seed): the options' seed and
  // episode_steps, or the client's.
  void reset(const EpisodeStart& episode = {});

  // The chunk for the client: the policy's, ensembled when the options say so, or continued.
  const ActionChunk& chunk() const { return chunk_; }
  const StepInfo& info() const { return info_; }
  const Policy& policy() const { return *policy_; }
  const Mapping& mapping() const { return mapper_.mapping(); }
  const SessionOptions& options() const { return opt_; }
  // The scheduler's name ("none" without one).
  std::string scheduler_name() const;
  // What every protocol's metadata says of this session: server, version, protocol, model,
  // horizon, action and state dims, control rate, action names and units, image, scheduler and
  // its ladder options, seed, episode steps, message limit.
  nlohmann::json describe(std::string_view protocol, size_t max_message_bytes) const;

 private:
  template <class Fn>
  void on_step_thread(Fn&& fn) {
    if (steps_) steps_->run(fn);
    else fn();
  }
  void step_policy(const Observation& obs, std::string_view prompt_field = {});  // on the step thread
  // The client's chunk from the policy's (raw_): the ensemble's actions for the next ticks, or a copy.
  void make_reply();
  // No step: the last chunk moved on by the executed actions (the ensemble's later ticks).
  void continue_reply();

  std::unique_ptr<Policy> policy_;
  SessionOptions opt_;
  StepThread* steps_;
  std::unique_ptr<sched::SchedulingPolicy> scheduler_;
  std::unique_ptr<sched::ScheduledPolicy> scheduled_;
  ObservationMapper mapper_;
  ActionChunk raw_, chunk_;  // the policy's output; what the client gets
  std::unique_ptr<sim::ActionEnsemble> ensemble_;
  DeadlinePlanner deadline_;
  bool have_chunk_ = false;  // this episode has a chunk to continue
  int64_t tick_ = 0;         // the episode's control tick of the next call's first row
  StepInfo info_;
  std::vector<float> last_state_;
  bool have_last_state_ = false;
  int episode_calls_ = 0;
  uint64_t episode_seed_ = 0;  // the current episode's
  int episode_steps_ = 0;
};

}  // namespace evla::serve
