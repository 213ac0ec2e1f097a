// Deterministic float math on every x86/ARM machine: no fused multiply-add contraction in this file.
#pragma GCC optimize("fp-contract=off")
#include "sim/action_ensemble.h"

#include <cmath>
#include <cstdlib>
#include <cstring>

#include "core/number_parse.h"
#include "sim/types.h"

namespace evla::sim {

namespace {
[[noreturn]] void bad_spec(const std::string& spec) {
  throw SimError("unknown ensemble '" + spec +
                 "' (valid: none, act[:m], adaptive[:alpha], each optionally with ,grip=newest or ,grip=mean)");
}
bool parse_number(const std::string& s, double& v) { return evla::try_parse_float(s, v); }
}  // namespace

EnsembleOptions parse_ensemble(const std::string& spec) {
  EnsembleOptions o;
  std::string head = spec, grip;
  if (const size_t comma = spec.find(','); comma != std::string::npos) {
    head = spec.substr(0, comma);
    grip = spec.substr(comma + 1);
    if (grip == "grip=newest") o.newest_gripper = true;
    else if (grip != "grip=mean") bad_spec(spec);
  }
  const size_t colon = head.find(':');
  const std::string name = head.substr(0, colon);
  const bool has_value = colon != std::string::npos;
  double v = 0;
  if (has_value && !parse_number(head.substr(colon + 1), v)) bad_spec(spec);
  if (name == "none") {
    if (has_value || !grip.empty()) bad_spec(spec);
  } else if (name == "act") {
    o.mode = EnsembleMode::Exponential;
    if (has_value) o.m = v;
    if (std::fabs(o.m) > 10) throw SimError("ensemble act:m needs |m| <= 10, not " + head.substr(colon + 1));
  } else if (name == "adaptive") {
    o.mode = EnsembleMode::Adaptive;
    if (has_value) o.alpha = v;
    if (std::fabs(o.alpha) > 100) throw SimError("ensemble adaptive:alpha needs |alpha| <= 100, not " + head.substr(colon + 1));
  } else {
    bad_spec(spec);
  }
  return o;
}

std::string ensemble_name(const EnsembleOptions& o) {
  char buf[64];
  switch (o.mode) {
    case EnsembleMode::None: return "none";
    case EnsembleMode::Exponential: std::snprintf(buf, sizeof(buf), "act:%g", o.m); break;
    case EnsembleMode::Adaptive: std::snprintf(buf, sizeof(buf), "adaptive:%g", o.alpha); break;
  }
  return std::string(buf) + (o.newest_gripper ? ",grip=newest" : "");
}

ActionEnsemble::ActionEnsemble(int horizon, int action_dim, EnsembleOptions opt)
    : H_(horizon), A_(action_dim), opt_(opt) {
  if (H_ < 1 || A_ < 1 || A_ > kMaxAction)
    throw SimError("action ensemble: horizon must be >= 1 and the action size 1.." + std::to_string(kMaxAction));
  chunks_.assign(size_t(H_) * H_ * A_, 0.f);
  starts_.assign(size_t(H_), 0);
}

void ActionEnsemble::reset() { count_ = next_ = 0; }

void ActionEnsemble::add(const float* chunk, int64_t start) {
  if (count_ > 0 && start < starts_[size_t((next_ + H_ - 1) % H_)])
    throw SimError("action ensemble: chunk starts must not decrease");
  std::memcpy(&chunks_[size_t(next_) * H_ * A_], chunk, size_t(H_) * A_ * sizeof(float));
  starts_[size_t(next_)] = start;
  next_ = (next_ + 1) % H_;
  if (count_ < H_) ++count_;
}

int ActionEnsemble::predictions(int64_t tick) const {
  int n = 0;
  for (int k = 0; k < count_; ++k) {
    const int64_t r = tick - starts_[size_t((next_ - count_ + k + H_) % H_)];
    n += r >= 0 && r < H_;
  }
  return n;
}

bool ActionEnsemble::action(int64_t tick, float* out) const {
  // The stored chunks oldest first; row r of slot s predicts tick starts_[s] + r.
  auto row = [&](int k) -> const float* {
    const int s = (next_ - count_ + k + H_) % H_;
    const int64_t r = tick - starts_[size_t(s)];
    return r >= 0 && r < H_ ? &chunks_[(size_t(s) * H_ + size_t(r)) * A_] : nullptr;
  };
  const float* newest = nullptr;
  for (int k = count_ - 1; k >= 0 && !newest; --k) newest = row(k);
  if (!newest) return false;
  double newest_norm = 0;
  for (int j = 0; j < A_; ++j) newest_norm += double(newest[j]) * newest[j];
  newest_norm = std::sqrt(newest_norm);
  double acc[kMaxAction] = {};
  double wsum = 0;
  int i = 0;  // age rank among the predictions for this tick, 0 = oldest
  for (int k = 0; k < count_; ++k) {
    const float* a = row(k);
    if (!a) continue;
    double w = 1;
    if (opt_.mode == EnsembleMode::Exponential) {
      w = std::exp(-opt_.m * i);
    } else if (opt_.mode == EnsembleMode::Adaptive) {
      double dot = 0, n2 = 0;
      for (int j = 0; j < A_; ++j) {
        dot += double(a[j]) * newest[j];
        n2 += double(a[j]) * a[j];
      }
      const double den = std::sqrt(n2) * newest_norm;
      w = std::exp(opt_.alpha * (den > 0 ? dot / den : 1.0));  // two zero actions agree
    } else {
      // None: the newest chunk alone (the runner's plain chunking does not come here).
      w = a == newest ? 1 : 0;
    }
    for (int j = 0; j < A_; ++j) acc[j] += w * a[j];
    wsum += w;
    ++i;
  }
  for (int j = 0; j < A_; ++j) out[j] = float(acc[j] / wsum);
  if (opt_.newest_gripper && A_ > 6) out[6] = newest[6];
  return true;
}

}  // namespace evla::sim
