#include "scheduler/ppo/maskable_ppo.h"

#include <algorithm>
#include <cmath>
#include <numeric>

#include "core/error.h"
#include "core/noise.h"

namespace evla::sched {

uint64_t Rng64::next() {
  s_ = splitmix64(s_);
  return s_;
}

// Every loop bound and step size of the update comes from here: a zero batch would never advance.
static void validate(const PpoConfig& c) {
  auto count = [](const char* name, int v, int hi) {
    if (v < 1 || v > hi)
      throw Error(std::string("PPO ") + name + ": " + std::to_string(v) + " must be in [1, " + std::to_string(hi) + "]");
  };
  count("n_steps (--n-steps)", c.n_steps, 1 << 24);
  count("batch_size (--batch-size)", c.batch_size, 1 << 24);
  count("epochs (--epochs)", c.epochs, 100000);
  auto in = [](const char* name, float v, float lo, float hi) {
    if (!(v >= lo && v <= hi))
      throw Error(std::string("PPO ") + name + ": " + std::to_string(v) + " must be finite and in [" +
                  std::to_string(lo) + ", " + std::to_string(hi) + "]");
  };
  in("lr (--lr)", c.lr, 0.f, 1.f);
  in("ent_coef (--ent-coef)", c.ent_coef, 0.f, 100.f);
  in("gamma", c.gamma, 0.f, 1.f);
  in("gae_lambda", c.gae_lambda, 0.f, 1.f);
  in("clip", c.clip, 0.f, 10.f);
  in("vf_coef", c.vf_coef, 0.f, 100.f);
  in("max_grad_norm", c.max_grad_norm, 0.f, 1e6f);
  in("adam_eps", c.adam_eps, 1e-12f, 1.f);
}

MaskablePpo::MaskablePpo(ActorCritic& net, PpoConfig cfg) : net_(net), cfg_(cfg) {
  validate(cfg_);
  m_pi_.assign(net.pi.param_count(), 0.f);
  v_pi_ = m_pi_;
  m_vf_.assign(net.vf.param_count(), 0.f);
  v_vf_ = m_vf_;
  buf_.reserve(cfg.n_steps + 512);
}

static int sample_from(const float* probs, int n, double u) {
  double c = 0;
  int last = 0;
  for (int i = 0; i < n; ++i) {
    if (probs[i] <= 0) continue;
    last = i;
    c += probs[i];
    if (u < c) return i;
  }
  return last;
}

Decision MaskablePpo::sample(const float* obs, const ActionMask& mask, Rng64& rng, float* logp, float* value) {
  const float* logits = net_.pi.forward(obs);
  float pb[kBackboneLevels], lb[kBackboneLevels], ph[kHeadLevels], lh[kHeadLevels];
  MaskedCategorical::evaluate(logits, mask.backbone.data(), kBackboneLevels, pb, lb);
  MaskedCategorical::evaluate(logits + kBackboneLevels, mask.head.data(), kHeadLevels, ph, lh);
  Decision d{sample_from(pb, kBackboneLevels, rng.uniform()), sample_from(ph, kHeadLevels, rng.uniform())};
  *logp = lb[d.backbone] + lh[d.head];
  *value = net_.vf.forward(obs)[0];
  return d;
}

float MaskablePpo::value(const float* obs) { return net_.vf.forward(obs)[0]; }

void MaskablePpo::compute_returns(float last_value) {
  float adv = 0;
  for (int t = static_cast<int>(buf_.size()) - 1; t >= 0; --t) {
    Transition& tr = buf_[t];
    const bool last = t + 1 == static_cast<int>(buf_.size());
    const float next_value = tr.done ? 0.f : (last ? last_value : buf_[t + 1].value);
    const float delta = tr.reward + cfg_.gamma * next_value - tr.value;
    adv = delta + (tr.done ? 0.f : cfg_.gamma * cfg_.gae_lambda * adv);
    tr.advantage = adv;
    tr.ret = adv + tr.value;
  }
}

double MaskablePpo::loss_and_grad(const std::vector<int>& idx, std::vector<float>& g_pi,
                                  std::vector<float>& g_vf, UpdateStats* stats) {
  std::fill(g_pi.begin(), g_pi.end(), 0.f);
  std::fill(g_vf.begin(), g_vf.end(), 0.f);
  const double n = static_cast<double>(idx.size());
  double mean = 0, var = 0;
  if (cfg_.normalize_advantage && idx.size() > 1) {
    for (int i : idx) mean += buf_[i].advantage;
    mean /= n;
    for (int i : idx) var += (buf_[i].advantage - mean) * (buf_[i].advantage - mean);
    var /= (n - 1);  // torch's std is unbiased
  }
  const double sd = cfg_.normalize_advantage && idx.size() > 1 ? std::sqrt(var) + 1e-8 : 1.0;
  if (!(cfg_.normalize_advantage && idx.size() > 1)) mean = 0;
  double total = 0, pl = 0, vl = 0, ent = 0, kl = 0, clipped = 0;
  for (int i : idx) {
    const Transition& tr = buf_[i];
    const float* logits = net_.pi.forward_train(tr.obs);
    float pb[kBackboneLevels], lb[kBackboneLevels], ph[kHeadLevels], lh[kHeadLevels];
    MaskedCategorical::evaluate(logits, tr.mask.backbone.data(), kBackboneLevels, pb, lb);
    MaskedCategorical::evaluate(logits + kBackboneLevels, tr.mask.head.data(), kHeadLevels, ph, lh);
    const double logp = double(lb[tr.action.backbone]) + lh[tr.action.head];
    const double ratio = std::exp(logp - tr.logp);
    const double A = (tr.advantage - mean) / sd;
    const double s1 = ratio * A, s2 = std::clamp(ratio, 1.0 - cfg_.clip, 1.0 + cfg_.clip) * A;
    const bool clip_active = s2 < s1;  // min picks the clipped term: no gradient through ratio
    const double policy_loss = -std::min(s1, s2);
    const double hb = MaskedCategorical::entropy(pb, lb, kBackboneLevels);
    const double hh = MaskedCategorical::entropy(ph, lh, kHeadLevels);
    total += (policy_loss - cfg_.ent_coef * (hb + hh)) / n;
    pl += policy_loss / n;
    ent += (hb + hh) / n;
    kl += ((ratio - 1) - (logp - tr.logp)) / n;  // sb3's approx_kl
    clipped += (std::fabs(ratio - 1) > cfg_.clip) / n;
    // d loss / d logits.
    float dlog[kLogits] = {};
    const double dlogp = clip_active ? 0.0 : -A * ratio / n;
    auto head_grad = [&](const float* p, const float* lp, int off, int k, int a, double h) {
      for (int j = 0; j < k; ++j) {
        if (p[j] <= 0) continue;  // masked: no gradient
        double g = dlogp * ((j == a) - p[j]);
        g += cfg_.ent_coef * p[j] * (lp[j] + h) / n;  // -ent_coef * dH/dlogit
        dlog[off + j] = static_cast<float>(g);
      }
    };
    head_grad(pb, lb, 0, kBackboneLevels, tr.action.backbone, hb);
    head_grad(ph, lh, kBackboneLevels, kHeadLevels, tr.action.head, hh);
    net_.pi.backward(dlog, g_pi);
    // Value: vf_coef * mean (R - V)^2.
    const float v = net_.vf.forward_train(tr.obs)[0];
    const double dv = double(v) - tr.ret;
    total += cfg_.vf_coef * dv * dv / n;
    vl += dv * dv / n;
    float dvo = static_cast<float>(2.0 * cfg_.vf_coef * dv / n);
    net_.vf.backward(&dvo, g_vf);
  }
  if (stats) {
    stats->policy_loss += pl;
    stats->value_loss += vl;
    stats->entropy += ent;
    stats->approx_kl += kl;
    stats->clip_fraction += clipped;
    stats->minibatches++;
  }
  return total;
}

void MaskablePpo::adam_step(std::vector<float>& p, const std::vector<float>& g, std::vector<float>& m,
                            std::vector<float>& v) {
  const double b1 = 0.9, b2 = 0.999;
  const double c1 = 1 - std::pow(b1, double(adam_t_)), c2 = 1 - std::pow(b2, double(adam_t_));
  for (size_t i = 0; i < p.size(); ++i) {
    m[i] = static_cast<float>(b1 * m[i] + (1 - b1) * g[i]);
    v[i] = static_cast<float>(b2 * v[i] + (1 - b2) * double(g[i]) * g[i]);
    const double mh = m[i] / c1, vh = v[i] / c2;
    p[i] -= static_cast<float>(cfg_.lr * mh / (std::sqrt(vh) + cfg_.adam_eps));
  }
}

UpdateStats MaskablePpo::update(Rng64& rng) {
  UpdateStats st;
  std::vector<int> order(buf_.size());
  std::iota(order.begin(), order.end(), 0);
  std::vector<float> g_pi(net_.pi.param_count()), g_vf(net_.vf.param_count());
  std::vector<int> mb;
  for (int epoch = 0; epoch < cfg_.epochs; ++epoch) {
    for (size_t i = order.size(); i > 1; --i) std::swap(order[i - 1], order[rng.next() % i]);
    for (size_t s = 0; s < order.size(); s += cfg_.batch_size) {
      mb.assign(order.begin() + s, order.begin() + std::min(order.size(), s + cfg_.batch_size));
      loss_and_grad(mb, g_pi, g_vf, &st);
      double norm2 = 0;
      for (float g : g_pi) norm2 += double(g) * g;
      for (float g : g_vf) norm2 += double(g) * g;
      const double norm = std::sqrt(norm2);
      st.grad_norm = norm;
      if (norm > cfg_.max_grad_norm) {
        const float k = static_cast<float>(cfg_.max_grad_norm / (norm + 1e-6));
        for (float& g : g_pi) g *= k;
        for (float& g : g_vf) g *= k;
      }
      ++adam_t_;
      adam_step(net_.pi.params(), g_pi, m_pi_, v_pi_);
      adam_step(net_.vf.params(), g_vf, m_vf_, v_vf_);
    }
  }
  if (st.minibatches) {
    st.policy_loss /= st.minibatches;
    st.value_loss /= st.minibatches;
    st.entropy /= st.minibatches;
    st.approx_kl /= st.minibatches;
    st.clip_fraction /= st.minibatches;
  }
  return st;
}

}  // namespace evla::sched
