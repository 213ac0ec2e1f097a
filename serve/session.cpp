#include "serve/session.h"

#include <algorithm>
#include <chrono>
#include <cmath>

#include "core/error.h"
#include "scheduler/factory.h"
#include "serve/msgpack_numpy.h"

#ifndef EVLA_VERSION
#define EVLA_VERSION "unknown"
#endif

namespace evla::serve {

nlohmann::json Session::describe(std::string_view protocol, size_t max_message_bytes) const {
  const ModelConfig& c = policy_->model().config();
  const Mapping& m = mapping();
  return nlohmann::json{{"server", "evla serve"},
                        {"version", EVLA_VERSION},
                        {"protocol", std::string(protocol)},
                        {"model", c.name},
                        {"horizon", c.head.horizon},
                        {"action_dim", c.head.action_dim},
                        {"state_dim", c.head.state_dim},
                        {"control_hz", m.control_hz},
                        {"action_names", m.action_names},
                        {"action_units", m.action_units},
                        {"image", {{"height", c.image.height}, {"width", c.image.width}, {"cameras", c.image.cameras}}},
                        {"scheduler", scheduler_name()},
                        {"ladder",
                         {{"probe", opt_.ladder.probe == sched::ProbeMode::LastProbe ? "last-probe" : "probe-first"},
                          {"level1", opt_.ladder.level1 == sched::Level1Form::PlainReuse ? "plain" : "residual"},
                          {"head_reuse", opt_.ladder.head_within ? "within" : opt_.ladder.head_shift > 0 ? "aligned" : "fixed"},
                          {"head_shift", opt_.ladder.head_shift},
                          {"max_reuse", opt_.ladder.max_reuse_steps}}},
                        {"episode_steps", opt_.episode_steps},
                        {"seed", opt_.seed},
                        {"max_message_bytes", max_message_bytes}};
}

void pack_step_info(msgpack::packer<msgpack::sbuffer>& pk, const StepInfo& info) {
  pack_str(pk, "deadline");
  pack_str(pk, deadline_outcome_name(info.deadline));
  pack_str(pk, "backbone_level");
  pk.pack_int(info.backbone_level);
  pack_str(pk, "head_level");
  pk.pack_int(info.head_level);
  pack_str(pk, "flops");
  pk.pack_double(info.flops);
  pack_str(pk, "full_flops");
  pk.pack_double(info.full_flops);
  pack_str(pk, "episode_step");
  pk.pack_int(info.episode_step);
  pack_str(pk, "reset");
  pack_str(pk, reset_reason_name(info.reset));
}

const char* reset_reason_name(ResetReason r) {
  switch (r) {
    case ResetReason::None: return "none";
    case ResetReason::Key: return "key";
    case ResetReason::StateJump: return "state_jump";
  }
  return "?";
}

Session::Session(std::unique_ptr<Policy> policy, const Mapping& mapping, const SessionOptions& opt, StepThread* steps)
    : policy_(std::move(policy)), opt_(opt), steps_(steps), mapper_(mapping, policy_->model().config()) {
  if (opt_.episode_steps < 1) throw Error("episode steps: " + std::to_string(opt_.episode_steps) + " must be >= 1");
  if (!opt_.scheduler.empty() && opt_.scheduler != "none") {
    scheduler_ = sched::make_scheduling_policy(opt_.scheduler);
    scheduled_ = std::make_unique<sched::ScheduledPolicy>(*policy_, *scheduler_, opt_.ladder);
  }
  const ModelConfig& c = policy_->model().config();
  if (opt_.execute_actions < 1)
    throw Error("execute actions: " + std::to_string(opt_.execute_actions) + " must be >= 1");
  if (opt_.deadline_ms < 0 || !std::isfinite(opt_.deadline_ms))
    throw Error("deadline: " + std::to_string(opt_.deadline_ms) + " ms must be >= 0 (0: none)");
  raw_ = policy_->make_chunk();
  chunk_ = policy_->make_chunk();
  if (opt_.ensemble.enabled())
    ensemble_ = std::make_unique<sim::ActionEnsemble>(c.head.horizon, c.head.action_dim, opt_.ensemble);
  deadline_ = DeadlinePlanner(opt_.deadline_ms);
  deadline_.set_full_flops(policy_->model().full_step_flops());
  last_state_.assign(static_cast<size_t>(c.head.state_dim), 0.f);

  // Warm-up: steps on a mid-grey frame at the mean state touch every buffer and fill the
  // per-thread scratch of the step thread, so the first client's first call is not slower.
  std::vector<std::vector<uint8_t>> pixels(c.image.cameras,
                                           std::vector<uint8_t>(size_t(c.image.height) * c.image.width * 3, 128));
  std::vector<ImageView> views;
  for (const auto& p : pixels) views.push_back(ImageView{p.data(), c.image.height, c.image.width});
  std::vector<float> state = c.norm.state_mean;
  state.resize(static_cast<size_t>(c.head.state_dim), 0.f);
  // The longest instruction the model takes (max_text_tokens words): scratch that grows with the
  // token count is then at its largest before the first client's call.
  const Tokenizer& tok = policy_->tokenizer();
  const std::string word = tok.size() > 2 ? tok.word(tok.size() - 1) : std::string("go");
  std::string instruction;
  for (int i = 0; i < c.llm.max_text_tokens; ++i) instruction += (i ? " " : "") + word;
  const Observation obs{views, state, instruction};
  reset();
  for (int i = 0; i < opt_.warmup_steps; ++i) on_step_thread([&] { step_policy(obs); });
  reset();
}

Session::~Session() = default;

std::string Session::scheduler_name() const { return scheduler_ ? scheduler_->name() : std::string("none"); }

void Session::reset(const EpisodeStart& episode) {
  episode_seed_ = episode.has_seed ? episode.seed : opt_.seed;
  episode_steps_ = episode.has_steps ? episode.steps : opt_.episode_steps;
  if (scheduled_) scheduled_->reset(episode_seed_, episode_steps_);
  else policy_->reset(episode_seed_);
  episode_calls_ = 0;
  have_last_state_ = false;
  have_chunk_ = false;
  tick_ = 0;
  if (ensemble_) ensemble_->reset();
}

void Session::step_policy(const Observation& obs, std::string_view prompt_field) {
  const auto t0 = std::chrono::steady_clock::now();
  try {
    if (scheduled_) scheduled_->step(obs, raw_);
    else policy_->step(obs, raw_);
  } catch (const Error& e) {
    // The tokenizer names the field "instruction": say which observation key that is.
    const std::string msg = e.what();
    if (msg.rfind("instruction", 0) == 0) {
      const std::string_view field = prompt_field.empty() ? std::string_view(mapper_.mapping().prompt) : prompt_field;
      throw Error(excerpt(field, 160) + " (the " + msg + ")");
    }
    throw;
  }
  info_.step_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  info_.full_flops = policy_->model().full_step_flops();
  if (scheduled_) {
    const sched::StepRecord& r = scheduled_->record();
    info_.flops = r.flops;
    info_.backbone_level = r.decision.backbone;
    info_.head_level = r.decision.head;
  } else {
    double f = 0;
    for (const auto& s : policy_->model().last_stats()) f += s.flops;
    info_.flops = f;
    info_.backbone_level = info_.head_level = 0;
  }
  deadline_.observe(info_.step_ms, info_.flops, info_.backbone_level >= 2);
}

void Session::make_reply() {
  if (!ensemble_) {
    std::copy(raw_.data.begin(), raw_.data.end(), chunk_.data.begin());
    return;
  }
  ensemble_->add(raw_.data.data(), tick_);
  continue_reply();
}

void Session::continue_reply() {
  const int H = chunk_.horizon, A = chunk_.action_dim;
  if (ensemble_) {
    // Ticks past the newest chunk repeat its last action, as a chunk's tail does.
    for (int t = 0; t < H; ++t)
      if (!ensemble_->action(tick_ + t, &chunk_.data[size_t(t) * A]))
        std::copy_n(&chunk_.data[size_t(t - 1) * A], A, &chunk_.data[size_t(t) * A]);
    return;
  }
  // The previous reply moved up by the executed rows; the tail repeats its last row.
  const int k = std::min(opt_.execute_actions, H);
  std::copy(chunk_.data.begin() + size_t(k) * A, chunk_.data.end(), chunk_.data.begin());
  for (int t = H - k; t < H; ++t) std::copy_n(&chunk_.data[size_t(H - k - 1) * A], A, &chunk_.data[size_t(t) * A]);
}

const StepInfo& Session::step(const MsgDocument& observation, Clock::time_point arrival) {
  mapper_.map(observation);
  return step(mapper_.observation(), mapper_.reset_requested(), {}, mapper_.episode_start(), arrival);
}

const StepInfo& Session::step(const Observation& obs, bool reset_requested, std::string_view prompt_field,
                              const EpisodeStart& episode, Clock::time_point arrival) {
  ResetReason reason = ResetReason::None;
  if (reset_requested) {
    reason = ResetReason::Key;
  } else if (const StateJump& j = mapper_.mapping().state_jump; j.enabled() && have_last_state_) {
    for (int i : j.indices)
      if (std::fabs(double(obs.state[i]) - double(last_state_[i])) > j.max) reason = ResetReason::StateJump;
  }
  if (reason != ResetReason::None) reset(reason == ResetReason::Key ? episode : EpisodeStart{});
  on_step_thread([&] {
    if (!deadline_.enabled()) {
      step_policy(obs, prompt_field);
      make_reply();
      info_.deadline = DeadlineOutcome::Off;
      return;
    }
    const auto ms_since = [&] { return std::chrono::duration<double, std::milli>(Clock::now() - arrival).count(); };
    const DeadlinePlanner::Plan plan = deadline_.plan(
        deadline_.deadline_ms() - ms_since(), have_chunk_, scheduled_ && scheduled_->ladder().reuse_possible());
    if (plan == DeadlinePlanner::Plan::Continue) {
      continue_reply();
      info_.step_ms = 0;
      info_.flops = 0;
      info_.backbone_level = info_.head_level = -1;
      info_.deadline = DeadlineOutcome::Continued;
      return;
    }
    if (plan == DeadlinePlanner::Plan::Cheapest) scheduled_->ladder().force_cheapest_next();
    step_policy(obs, prompt_field);
    make_reply();
    info_.deadline = plan == DeadlinePlanner::Plan::Cheapest ? DeadlineOutcome::Cheapest
                     : ms_since() <= deadline_.deadline_ms() ? DeadlineOutcome::OnTime
                                                             : DeadlineOutcome::Late;
  });
  have_chunk_ = true;
  tick_ += opt_.execute_actions;
  info_.reset = reason;
  info_.episode_step = episode_calls_++;
  std::copy(obs.state.begin(), obs.state.end(), last_state_.begin());
  have_last_state_ = true;
  return info_;
}

}  // namespace evla::serve
