#include "scheduler/policies.h"

#include <algorithm>

#include "core/noise.h"

namespace evla::sched {

int clamp_backbone(int wanted, const ActionMask& m) {
  for (int l = std::min(wanted, kBackboneLevels - 1); l >= 0; --l)
    if (m.backbone[l]) return l;
  for (int l = 0; l < kBackboneLevels; ++l)
    if (m.backbone[l]) return l;  // only more-aggressive levels valid (a reuse window)
  return 0;
}

int clamp_head(int wanted, const ActionMask& m) {
  for (int l = std::min(wanted, kHeadLevels - 1); l >= 0; --l)
    if (m.head[l]) return l;
  for (int l = 0; l < kHeadLevels; ++l)
    if (m.head[l]) return l;
  return 0;
}

Decision FullPolicy::decide(const Signals&, const ActionMask& m) {
  return {clamp_backbone(0, m), clamp_head(0, m)};
}

double RandomPolicy::uniform() {
  state_ = splitmix64(state_);
  return static_cast<double>(state_ >> 11) * 0x1.0p-53;
}

Decision RandomPolicy::decide(const Signals&, const ActionMask& m) {
  auto pick = [&](const bool* valid, int n) {
    int count = 0;
    for (int l = 1; l < n; ++l) count += valid[l];
    if (!valid[0] || (count > 0 && uniform() < p_reuse_)) {
      int k = static_cast<int>(uniform() * count);
      for (int l = 1; l < n; ++l)
        if (valid[l] && k-- == 0) return l;
      for (int l = 0; l < n; ++l)
        if (valid[l]) return l;
    }
    return 0;
  };
  return {pick(m.backbone.data(), kBackboneLevels), pick(m.head.data(), kHeadLevels)};
}

std::string StridePolicy::name() const {
  std::string n = "stride-" + std::to_string(k_);
  if (l1_ > 1 || lh_ != 1 || rh_ > 1)
    n += ":l1=" + std::to_string(l1_) + ",lh=" + std::to_string(lh_) + ",rh=" + std::to_string(rh_);
  return n;
}

Decision StridePolicy::decide(const Signals&, const ActionMask& m) {
  const int t = t_++;
  if (t % k_ == 0) {
    const bool level1 = l1_ > 1 && (t / k_) % l1_ != 0;
    const bool head_reuse = rh_ > 1 && (t / k_) % rh_ != 0;
    return {clamp_backbone(level1 ? 1 : 0, m), clamp_head(head_reuse ? 1 : 0, m)};
  }
  return {clamp_backbone(std::min(k_, 4), m), clamp_head(lh_, m)};
}

Decision ThresholdPolicy::teacher(const Signals& xi) const {
  Decision d;
  const float img = std::max(xi.img_front, xi.img_wrist);
  if (xi.age >= p_.age_full) return {p_.refresh_l1 ? 1 : 0, 0};
  const bool fresh = xi.v_grip > p_.grip_fresh || xi.v_rot > p_.rot_fresh || xi.v_trans > p_.trans_fresh ||
                     img > p_.img_fresh || xi.plan_trans > p_.plan_fresh || xi.plan_grip > p_.plan_grip_fresh;
  if (fresh && xi.age >= p_.age_fresh) return {0, 0};
  for (int j = p_.max_backbone; j >= 1; --j)
    if (xi.rho >= p_.rho[j - 1] && img <= p_.img[j - 1] && xi.v_trans >= p_.trans_reuse[j - 1] &&
        xi.v_grip <= p_.grip_reuse) {
      d.backbone = j;
      break;
    }
  if (fresh) d.head = 0;
  else if (xi.v_trans < p_.trans_smooth) d.head = 2;
  else d.head = 1;
  return d;
}

Decision ThresholdPolicy::decide(const Signals& xi, const ActionMask& m) {
  Decision d = teacher(xi);
  return {clamp_backbone(d.backbone, m), clamp_head(d.head, m)};
}

Decision ForceFullPolicy::decide(const Signals& xi, const ActionMask& m) {
  Decision d = inner_->decide(xi, m);
  if (b_ == Backbone) d.backbone = clamp_backbone(0, m);
  else d.head = clamp_head(0, m);
  return d;
}

}  // namespace evla::sched
