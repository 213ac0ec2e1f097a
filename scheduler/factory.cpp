#include "scheduler/factory.h"

#include <cmath>

#include "core/checked_input.h"
#include "core/error.h"
#include "scheduler/learned.h"

namespace evla::sched {

namespace {
// Calls fn with each comma-separated item of a spec's arguments ("" has none).
template <class Fn>
void for_each_item(const std::string& args, Fn&& fn) {
  size_t pos = 0;
  while (pos < args.size()) {
    size_t end = args.find(',', pos);
    if (end == std::string::npos) end = args.size();
    fn(args.substr(pos, end - pos));
    pos = end + 1;
  }
}
}  // namespace

std::vector<std::string> scheduling_policy_names() {
  return {"full", "random[:p]", "stride-K[:l1=N,lh=H,rh=N]", "threshold[:k=v,...]", "learned:FILE", "force-llm-full[:INNER]", "force-ah-full[:INNER]"};
}

std::unique_ptr<SchedulingPolicy> make_scheduling_policy(const std::string& spec) {
  const auto colon = spec.find(':');
  const std::string head = spec.substr(0, colon);
  const std::string arg = colon == std::string::npos ? "" : spec.substr(colon + 1);
  auto list = [] {
    std::string s;
    for (const auto& n : scheduling_policy_names()) s += (s.empty() ? "" : ", ") + n;
    return s;
  };
  if (head == "full") return std::make_unique<FullPolicy>();
  if (head == "threshold") return std::make_unique<ThresholdPolicy>(parse_threshold_params(arg, spec));
  if (head == "learned") {
    if (arg.empty()) throw Error("scheduler 'learned' needs a weights file: learned:FILE.safetensors");
    return LearnedPolicy::load(arg);
  }
  // Numbers in a spec go through the one checked parser (whole string, range-checked).
  if (head == "random") {
    double p = 0.5;
    if (colon != std::string::npos) {
      if (!try_parse_float(arg, p)) throw Error("scheduler '" + excerpt(spec) + "': p must be a number in [0, 1]");
      if (!(p >= 0.0 && p <= 1.0)) throw Error("scheduler '" + excerpt(spec) + "': p must be in [0, 1]");
    }
    return std::make_unique<RandomPolicy>(static_cast<float>(p));
  }
  if (head.rfind("stride-", 0) == 0) {
    int64_t k = 0;
    if (!try_parse_int(std::string_view(head).substr(7), k) || k < 1 || k > (1 << 20))
      throw Error("scheduler '" + excerpt(spec) + "': stride-K needs K >= 1 (a decimal integer up to 2^20)");
    int64_t l1 = 1, lh = 1, rh = 1;
    for_each_item(arg, [&](const std::string& kv) {
      const size_t eq = kv.find('=');
      const std::string key = kv.substr(0, eq);
      int64_t v = 0;
      const bool num = eq != std::string::npos && try_parse_int(std::string_view(kv).substr(eq + 1), v);
      if (key == "l1" && num && v >= 1 && v <= (1 << 20)) l1 = v;
      else if (key == "lh" && num && v >= 0 && v < kHeadLevels) lh = v;
      else if (key == "rh" && num && v >= 1 && v <= (1 << 20)) rh = v;
      else
        throw Error("scheduler '" + excerpt(spec) + "': '" + excerpt(kv) +
                    "': stride-K takes l1=N (N >= 1: of every N refreshes the first full, the others level 1) and "
                    "lh=0..2 (the head level of the reuse steps) and rh=N (of every N refreshes the first runs the head "
                    "fresh, the others at level 1)");
    });
    return std::make_unique<StridePolicy>(static_cast<int>(k), static_cast<int>(l1), static_cast<int>(lh),
                                          static_cast<int>(rh));
  }
  if (head == "force-llm-full" || head == "force-ah-full") {
    auto inner = make_scheduling_policy(arg.empty() ? "threshold" : arg);
    return std::make_unique<ForceFullPolicy>(std::move(inner), head == "force-llm-full"
                                                                   ? ForceFullPolicy::Backbone
                                                                   : ForceFullPolicy::Head);
  }
  throw Error("unknown scheduler '" + excerpt(spec) + "'; expected one of: " + list());
}

ThresholdParams parse_threshold_params(const std::string& args, const std::string& spec) {
  ThresholdParams p;
  for_each_item(args, [&](const std::string& kv) {
    const size_t eq = kv.find('=');
    const std::string key = kv.substr(0, eq);
    double parsed = NAN;
    if (eq == std::string::npos || !try_parse_float(std::string_view(kv).substr(eq + 1), parsed) ||
        std::fabs(parsed) > 3.0e38)
      parsed = NAN;
    const float v = static_cast<float>(parsed);
    if (!std::isfinite(v))
      throw Error("scheduler '" + excerpt(spec) + "': '" + excerpt(kv) +
                  "' must be key=number (keys rho1..rho4, img1..img4, tr1..tr4, grip_b, grip, rot, trans_fresh, trans_smooth, img_fresh, plan_fresh, plan_grip_fresh, b_max, age_full, age_fresh, refresh_l1)");
    if (key.size() == 4 && key.rfind("rho", 0) == 0 && key[3] >= '1' && key[3] <= '4') {
      if (v < 0.f || v > 1.f) throw Error("scheduler '" + spec + "': " + key + " must be in [0, 1]");
      p.rho[key[3] - '1'] = v;
    } else if (key.size() == 4 && key.rfind("img", 0) == 0 && key[3] >= '1' && key[3] <= '4') {
      if (v < 0.f) throw Error("scheduler '" + spec + "': " + key + " must be >= 0");
      p.img[key[3] - '1'] = v;
    } else if (key.size() == 3 && key.rfind("tr", 0) == 0 && key[2] >= '1' && key[2] <= '4') {
      if (v < 0.f) throw Error("scheduler '" + spec + "': " + key + " must be >= 0");
      p.trans_reuse[key[2] - '1'] = v;
    } else if (key == "grip_b") {
      p.grip_reuse = v;
    } else if (key == "b_max") {
      if (v != std::floor(v) || v < 0.f || v > 4.f) throw Error("scheduler '" + excerpt(spec) + "': b_max must be an integer 0..4");
      p.max_backbone = static_cast<int>(v);
    } else if (key == "age_full") {
      if (v <= 0.f) throw Error("scheduler '" + excerpt(spec) + "': age_full must be > 0 (steps since the full backbone / 4)");
      p.age_full = v;
    } else if (key == "age_fresh") {
      if (v <= 0.f) throw Error("scheduler '" + excerpt(spec) + "': age_fresh must be > 0 (steps since the full backbone / 4)");
      p.age_fresh = v;
    } else if (key == "refresh_l1") {
      if (v != 0.f && v != 1.f) throw Error("scheduler '" + excerpt(spec) + "': refresh_l1 must be 0 or 1");
      p.refresh_l1 = v == 1.f;
    } else if (key == "img_fresh") {
      p.img_fresh = v;
    } else if (key == "plan_fresh") {
      p.plan_fresh = v;
    } else if (key == "plan_grip_fresh") {
      p.plan_grip_fresh = v;
    } else if (key == "grip") {
      p.grip_fresh = v;
    } else if (key == "rot") {
      p.rot_fresh = v;
    } else if (key == "trans_fresh") {
      p.trans_fresh = v;
    } else if (key == "trans_smooth") {
      p.trans_smooth = v;
    } else {
      throw Error("scheduler '" + excerpt(spec) + "': unknown threshold key '" + excerpt(key) +
                  "' (keys rho1..rho4, img1..img4, tr1..tr4, grip_b, grip, rot, trans_fresh, trans_smooth, img_fresh, plan_fresh, plan_grip_fresh, b_max, age_full, age_fresh, refresh_l1)");
    }
  });
  for (int j = 1; j < 4; ++j)
    if (p.rho[j] < p.rho[j - 1])
      throw Error("scheduler '" + spec + "': rho1..rho4 must not decrease (a deeper level needs more similarity)");
  for (int j = 1; j < 4; ++j)
    if (p.img[j] > p.img[j - 1])
      throw Error("scheduler '" + spec + "': img1..img4 must not increase (a deeper level needs less change)");
  for (int j = 1; j < 4; ++j)
    if (p.trans_reuse[j] < p.trans_reuse[j - 1])
      throw Error("scheduler '" + spec + "': tr1..tr4 must not decrease (a deeper level needs faster travel)");
  return p;
}

ProbeMode parse_probe_mode(const std::string& s) {
  if (s == "probe-first") return ProbeMode::ProbeFirst;
  if (s == "last-probe") return ProbeMode::LastProbe;
  throw Error("--probe must be probe-first or last-probe, not '" + s + "'");
}

Level1Form parse_level1_form(const std::string& s) {
  if (s == "residual") return Level1Form::ResidualDelta;
  if (s == "plain") return Level1Form::PlainReuse;
  if (s == "camera") return Level1Form::FirstCamera;
  throw Error("--level1 must be residual, plain or camera, not '" + s + "'");
}

int parse_head_reuse(const std::string& form, int executed_actions) {
  if (form == "fixed") return 0;
  if (form == "aligned") {
    if (executed_actions < 1)
      throw Error("--head-reuse aligned needs the actions executed per call (>= 1), not " + std::to_string(executed_actions));
    return executed_actions;
  }
  if (form == "within") return 0;
  throw Error("--head-reuse must be fixed, aligned or within, not '" + form + "'");
}

void apply_head_reuse(const std::string& form, int executed_actions, LadderOptions& opt) {
  opt.head_shift = parse_head_reuse(form, executed_actions);
  opt.head_within = form == "within";
}

}  // namespace evla::sched
