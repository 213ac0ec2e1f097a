#include "scheduler/ppo/actor_critic.h"

#include <cmath>
#include <limits>
#include <nlohmann/json.hpp>

#include "core/checked_input.h"
#include "core/error.h"
#include "runtime/safetensors.h"

namespace evla::sched {

FeatureSubset FeatureSubset::parse(const std::string& spec) {
  FeatureSubset f;
  f.use.fill(false);
  size_t p = 0;
  while (p <= spec.size()) {
    size_t q = spec.find(',', p);
    std::string w = spec.substr(p, q == std::string::npos ? std::string::npos : q - p);
    if (w == "cka") f.use[0] = true;
    else if (w == "speed") f.use[1] = f.use[2] = f.use[3] = true;
    else if (w == "progress") f.use[4] = true;
    else if (w == "image") f.use[5] = f.use[6] = true;
    else if (w == "age") f.use[7] = true;
    else if (w == "plan") f.use[8] = f.use[9] = true;
    else if (w == "task") f.use[10] = f.use[11] = f.use[12] = f.use[13] = true;
    else throw Error("--obs '" + spec + "': unknown feature '" + w + "' (expected cka, speed, progress, image, age, plan, task)");
    if (q == std::string::npos) break;
    p = q + 1;
  }
  return f;
}

std::string FeatureSubset::name() const {
  std::string s;
  if (use[0]) s += "cka";
  if (use[1] || use[2] || use[3]) s += std::string(s.empty() ? "" : ",") + "speed";
  if (use[4]) s += std::string(s.empty() ? "" : ",") + "progress";
  if (use[5] || use[6]) s += std::string(s.empty() ? "" : ",") + "image";
  if (use[7]) s += std::string(s.empty() ? "" : ",") + "age";
  if (use[8] || use[9]) s += std::string(s.empty() ? "" : ",") + "plan";
  if (use[10]) s += std::string(s.empty() ? "" : ",") + "task";
  return s;
}

void MaskedCategorical::evaluate(const float* logits, const bool* valid, int n, float* probs, float* logp) {
  float mx = -std::numeric_limits<float>::infinity();
  for (int i = 0; i < n; ++i)
    if (valid[i]) mx = std::max(mx, logits[i]);
  double sum = 0;
  for (int i = 0; i < n; ++i) sum += valid[i] ? std::exp(double(logits[i]) - mx) : 0.0;
  const double lse = mx + std::log(sum);
  for (int i = 0; i < n; ++i) {
    logp[i] = valid[i] ? static_cast<float>(logits[i] - lse) : -std::numeric_limits<float>::infinity();
    probs[i] = valid[i] ? std::exp(logp[i]) : 0.f;
  }
}

float MaskedCategorical::entropy(const float* probs, const float* logp, int n) {
  double h = 0;
  for (int i = 0; i < n; ++i)
    if (probs[i] > 0) h -= double(probs[i]) * logp[i];
  return static_cast<float>(h);
}

int MaskedCategorical::argmax(const float* logits, const bool* valid, int n) {
  int best = -1;
  for (int i = 0; i < n; ++i)
    if (valid[i] && (best < 0 || logits[i] > logits[best])) best = i;
  return best < 0 ? 0 : best;
}

ActorCritic::ActorCritic(int hidden, uint64_t seed, int inputs)
    : pi({inputs, hidden, hidden, kLogits}), vf({inputs, hidden, hidden, 1}) {
  if (inputs < 1 || inputs > Signals::kSize)
    throw Error("scheduler network: 1.." + std::to_string(Signals::kSize) + " inputs, not " + std::to_string(inputs));
  pi.init(seed, 0.01f);  // sb3: small policy output gain, near-uniform start
  vf.init(seed + 7, 1.f);
}

void ActorCritic::input(const Signals& xi, float* x) const {
  xi.to_array(x);
  for (int i = 0; i < Signals::kSize; ++i)
    if (!features.use[i]) x[i] = 0.f;
}

void ActorCritic::save(const std::string& path, const std::string& metadata_json) const {
  std::vector<NamedTensor> t;
  auto add = [&](const std::string& prefix, const Mlp& m) {
    for (int l = 0; l < m.layers(); ++l) {
      const int in = m.sizes()[l], out = m.sizes()[l + 1];
      const float* w = m.params().data() + m.weight_offset(l);
      t.push_back({prefix + "." + std::to_string(l) + ".weight", {out, in}, std::vector<float>(w, w + int64_t(in) * out)});
      t.push_back({prefix + "." + std::to_string(l) + ".bias", {out}, std::vector<float>(w + int64_t(in) * out, w + int64_t(in) * out + out)});
    }
  };
  add("sched.pi", pi);
  add("sched.vf", vf);
  write_safetensors(path, t, {{"features", features.name()}, {"hidden", std::to_string(pi.sizes()[1])},
                              {"info", metadata_json}});
}

ActorCritic ActorCritic::load(const std::string& path) {
  SafeTensors st = SafeTensors::open(path);
  auto it = st.metadata().find("hidden");
  if (it == st.metadata().end()) throw Error(path + ": not a scheduler file (no 'hidden' metadata)");
  int64_t hidden = 0;
  if (!try_parse_int(it->second, hidden) || hidden < 1 || hidden > 4096)
    throw Error(path + ": metadata 'hidden' must be 1..4096 (a decimal integer), not '" + excerpt(it->second) + "'");
  auto f = st.metadata().find("features");
  const FeatureSubset features = FeatureSubset::parse(f == st.metadata().end() ? "cka,speed,progress" : f->second);
  ActorCritic ac(static_cast<int>(hidden), 0, features.inputs());
  ac.features = features;
  auto get = [&](const std::string& prefix, Mlp& m) {
    for (int l = 0; l < m.layers(); ++l) {
      const int in = m.sizes()[l], out = m.sizes()[l + 1];
      const std::string wname = prefix + "." + std::to_string(l) + ".weight";
      // Files written before the image features (5 inputs) or the age (7) have fewer input
      // columns: the missing ones are zero (those features are outside the file's subset,
      // zeroed at the input).
      int64_t legacy = 0;
      if (l == 0 && st.has(wname))
        for (int64_t n : {5, 7})
          if (n < in && st.info(wname).shape == std::vector<int64_t>{out, n}) legacy = n;
      Tensor w = st.get(wname, {out, legacy ? legacy : in});
      Tensor b = st.get(prefix + "." + std::to_string(l) + ".bias", {out});
      float* dst = m.params().data() + m.weight_offset(l);
      if (legacy) {
        for (int o = 0; o < out; ++o)
          for (int i = 0; i < in; ++i) dst[int64_t(o) * in + i] = i < legacy ? w.data[int64_t(o) * legacy + i] : 0.f;
      } else {
        std::copy(w.data, w.data + int64_t(in) * out, dst);
      }
      std::copy(b.data, b.data + out, dst + int64_t(in) * out);
    }
  };
  get("sched.pi", ac.pi);
  get("sched.vf", ac.vf);
  for (float v : ac.pi.params())
    if (!std::isfinite(v)) throw Error(path + ": non-finite scheduler weight");
  return ac;
}

ActorCritic ActorCritic::with_features(const FeatureSubset& more) const {
  FeatureSubset all = features;
  for (int i = 0; i < Signals::kSize; ++i) all.use[i] = all.use[i] || more.use[i];
  ActorCritic out(pi.sizes()[1], 0, std::max(all.inputs(), pi.sizes()[0]));
  out.features = all;
  auto widen = [](const Mlp& from, Mlp& to) {
    for (int l = 0; l < from.layers(); ++l) {
      const int in = from.sizes()[l], out_n = from.sizes()[l + 1], to_in = to.sizes()[l];
      const float* src = from.params().data() + from.weight_offset(l);
      float* dst = to.params().data() + to.weight_offset(l);
      for (int o = 0; o < out_n; ++o)
        for (int i = 0; i < to_in; ++i) dst[int64_t(o) * to_in + i] = i < in ? src[int64_t(o) * in + i] : 0.f;
      std::copy(src + int64_t(in) * out_n, src + int64_t(in) * out_n + out_n, dst + int64_t(to_in) * out_n);
    }
  };
  widen(pi, out.pi);
  widen(vf, out.vf);
  return out;
}

}  // namespace evla::sched
