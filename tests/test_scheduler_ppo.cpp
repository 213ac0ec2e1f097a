// Maskable PPO: analytic gradients against finite differences, masks respected when sampling,
// and a short seeded run on a toy environment raises its return.
#include <doctest/doctest.h>

#include <cmath>

#include "runtime/safetensors.h"
#include "scheduler/learned.h"
#include "scheduler/ppo/maskable_ppo.h"
#include "test_helpers.h"

using namespace evla::sched;

namespace {

ActionMask random_mask(Rng64& rng) {
  ActionMask m;
  for (auto& b : m.backbone) b = rng.uniform() < 0.7;
  for (auto& h : m.head) h = rng.uniform() < 0.7;
  m.backbone[rng.next() % kBackboneLevels] = true;  // at least one valid per head
  m.head[rng.next() % kHeadLevels] = true;
  return m;
}

void fill_buffer(ActorCritic& net, MaskablePpo& ppo, int n, uint64_t seed) {
  Rng64 rng(seed);
  ppo.buffer().clear();
  for (int i = 0; i < n; ++i) {
    Transition tr;
    for (float& x : tr.obs) x = static_cast<float>(rng.uniform() * 2 - 1);
    tr.mask = random_mask(rng);
    tr.action = ppo.sample(tr.obs, tr.mask, rng, &tr.logp, &tr.value);
    tr.logp += static_cast<float>((rng.uniform() - 0.5) * 0.1);  // "old" policy slightly different
    tr.reward = static_cast<float>(rng.uniform());
    tr.done = (i % 7) == 6;
    ppo.buffer().push_back(tr);
  }
  ppo.compute_returns(0.3f);
}

}  // namespace

TEST_CASE("ppo: analytic gradients match finite differences (policy, value, entropy)") {
  // ent_coef 0: the clipped surrogate alone; 1: the entropy term weighs as much as the rest.
  for (float ent_coef : {0.f, 1.f}) {
  INFO("ent_coef " << ent_coef);
  ActorCritic net(16, 3);
  // Larger output weights than the near-uniform init, so the policy gradient is not tiny.
  for (float& p : net.pi.params()) p *= 8.f;
  PpoConfig cfg;
  cfg.ent_coef = ent_coef;
  MaskablePpo ppo(net, cfg);
  fill_buffer(net, ppo, 32, 9);
  std::vector<int> idx(32);
  for (int i = 0; i < 32; ++i) idx[i] = i;
  std::vector<float> g_pi(net.pi.param_count()), g_vf(net.vf.param_count());
  ppo.loss_and_grad(idx, g_pi, g_vf, nullptr);
  std::vector<float> tmp_pi = g_pi, tmp_vf = g_vf;
  auto check = [&](std::vector<float>& params, const std::vector<float>& grad, const char* what) {
    int checked = 0, bad = 0;
    for (size_t i = 0; i < params.size(); i += 7) {
      const float orig = params[i];
      const float h = 1e-2f * std::max(1.f, std::fabs(orig));
      params[i] = orig + h;
      const double up = ppo.loss_and_grad(idx, tmp_pi, tmp_vf, nullptr);
      params[i] = orig - h;
      const double down = ppo.loss_and_grad(idx, tmp_pi, tmp_vf, nullptr);
      params[i] = orig;
      const double fd = (up - down) / (2 * h);
      // Float32 forward passes: central differences agree to ~1e-3 absolute at this scale.
      if (std::fabs(fd - grad[i]) > 2e-3 + 2e-2 * std::fabs(fd)) {
        ++bad;
        MESSAGE(what << "[" << i << "] analytic " << grad[i] << " numeric " << fd);
      }
      ++checked;
    }
    CHECK(checked > 20);
    CHECK(bad == 0);
  };
  check(net.pi.params(), g_pi, "pi");
  check(net.vf.params(), g_vf, "vf");
  double norm = 0;
  for (float g : g_pi) norm += std::fabs(g);
  CHECK(norm > 1e-3);  // the policy gradient is not trivially zero
  }
}

TEST_CASE("ppo: masked actions are never sampled, and logp is that of the masked distribution") {
  ActorCritic net(16, 5);
  MaskablePpo ppo(net, PpoConfig{});
  Rng64 rng(17);
  for (int i = 0; i < 2000; ++i) {
    float obs[Signals::kSize];
    for (float& x : obs) x = static_cast<float>(rng.uniform() * 4 - 2);
    ActionMask m = random_mask(rng);
    float logp, value;
    Decision d = ppo.sample(obs, m, rng, &logp, &value);
    REQUIRE(m.backbone_valid(d.backbone));
    REQUIRE(m.head_valid(d.head));
    CHECK(std::isfinite(logp));
    CHECK(logp <= 0.f);
  }
  // A single valid level has probability 1.
  float obs[Signals::kSize] = {0.1f, 0.2f, 0.3f, 0.4f, 0.5f};
  float logp, value;
  ppo.sample(obs, ActionMask::only(3, 1), rng, &logp, &value);
  CHECK(logp == doctest::Approx(0.0).epsilon(1e-6));
}

TEST_CASE("ppo: a short seeded run on a toy environment raises its return") {
  // One-step episodes: the right levels depend on the observation's sign pattern.
  ActorCritic net(32, 11);
  PpoConfig cfg;
  cfg.n_steps = 256;
  cfg.epochs = 4;
  cfg.lr = 1e-3f;
  MaskablePpo ppo(net, cfg);
  Rng64 env(23), rng(29);
  auto run_iteration = [&] {
    ppo.buffer().clear();
    double total = 0;
    for (int t = 0; t < cfg.n_steps; ++t) {
      Transition tr;
      for (float& x : tr.obs) x = static_cast<float>(env.uniform() * 2 - 1);
      tr.mask = ActionMask{};
      if (env.uniform() < 0.3) tr.mask.backbone[4] = false;  // sometimes level 4 is masked
      const int want_b = tr.obs[0] > 0 ? (tr.mask.backbone[4] ? 4 : 3) : 0;
      const int want_h = tr.obs[1] > 0 ? 2 : 0;
      tr.action = ppo.sample(tr.obs, tr.mask, rng, &tr.logp, &tr.value);
      REQUIRE(tr.mask.backbone_valid(tr.action.backbone));
      tr.reward = 0.5f * (tr.action.backbone == want_b) + 0.5f * (tr.action.head == want_h);
      tr.done = true;
      total += tr.reward;
      ppo.buffer().push_back(tr);
    }
    ppo.compute_returns(0.f);
    ppo.update(rng);
    return total / cfg.n_steps;
  };
  const double first = run_iteration();
  double last = 0;
  for (int it = 0; it < 25; ++it) last = run_iteration();
  MESSAGE("toy return: first iteration " << first << ", last " << last);
  CHECK(last > first + 0.3);
  CHECK(last > 0.75);
}

TEST_CASE("ppo: scheduler weights round-trip through safetensors and decide identically") {
  ActorCritic net(24, 31);
  net.features = FeatureSubset::parse("cka,progress");
  evla::test::TempDir dir("sched");
  net.save(dir.str("s.safetensors"));
  auto loaded = LearnedPolicy::load(dir.str("s.safetensors"));
  LearnedPolicy original(net);
  CHECK(loaded->net().features.name() == "cka,progress");
  Rng64 rng(2);
  for (int i = 0; i < 200; ++i) {
    Signals xi{static_cast<float>(rng.uniform()), static_cast<float>(rng.uniform()),
               static_cast<float>(rng.uniform()), static_cast<float>(rng.uniform()),
               static_cast<float>(rng.uniform())};
    ActionMask m = random_mask(rng);
    Decision a = original.decide(xi, m), b = loaded->decide(xi, m);
    CHECK(a.backbone == b.backbone);
    CHECK(a.head == b.head);
    CHECK(m.backbone_valid(a.backbone));
  }
  // The subset really hides features: changing a hidden speed changes nothing.
  Signals a{0.5f, 0.f, 0.f, 0.f, 0.3f}, b{0.5f, 9.f, 9.f, 9.f, 0.3f};
  ActionMask all;
  CHECK(original.decide(a, all).backbone == original.decide(b, all).backbone);
  evla::test::check_error_mentions([&] { FeatureSubset::parse("cka,colour"); }, {"colour"});
  CHECK(FeatureSubset::parse("speed,age").name() == "speed,age");
  CHECK(FeatureSubset::parse("age").use[7]);
}

TEST_CASE("ppo: scheduler files with fewer inputs (before the image or age features) load zero-padded") {
  // Files of 5 inputs (xi before the image features; the committed tiny-gr00t scheduler) and of 7
  // (before the age), written here by cutting a saved network's first layers.
  evla::test::TempDir dir("sched-legacy");
  std::vector<std::string> paths = {evla::test::source_dir() + "/models/tiny-gr00t/scheduler.safetensors"};
  for (int n : {5, 7}) {
    ActorCritic net(16, 40 + n);
    net.features = FeatureSubset::parse(n == 5 ? "cka,speed,progress" : "cka,speed,progress,image");
    net.save(dir.str("full.safetensors"));
    const evla::SafeTensors st = evla::SafeTensors::open(dir.str("full.safetensors"));
    std::vector<evla::NamedTensor> cut;
    for (const std::string& name : st.names()) {
      const auto& shape = st.info(name).shape;
      evla::Tensor t = st.get(name, shape);
      evla::NamedTensor nt{name, shape, std::vector<float>(t.data, t.data + t.numel())};
      if (name == "sched.pi.0.weight" || name == "sched.vf.0.weight") {
        nt.shape[1] = n;
        nt.data.clear();
        for (int64_t o = 0; o < shape[0]; ++o)
          for (int i = 0; i < n; ++i) nt.data.push_back(t.data[o * shape[1] + i]);
      }
      cut.push_back(nt);
    }
    const std::string path = dir.str("in" + std::to_string(n) + ".safetensors");
    evla::write_safetensors(path, cut, st.metadata());
    paths.push_back(path);
  }
  for (const std::string& path : paths) {
    INFO(path);
    const evla::SafeTensors st = evla::SafeTensors::open(path);
    const int64_t n_in = st.info("sched.pi.0.weight").shape[1];
    REQUIRE(n_in < Signals::kSize);
    ActorCritic ac = ActorCritic::load(path);
    const int in = ac.pi.sizes()[0], hidden = ac.pi.sizes()[1];
    REQUIRE(in == FeatureSubset::kInputsBeforePlan);  // padded to the 8 inputs before the plan signals
    const float* w = ac.pi.params().data() + ac.pi.weight_offset(0);
    evla::Tensor file_w = st.get("sched.pi.0.weight", {hidden, n_in});
    for (int o = 0; o < hidden; ++o)
      for (int i = 0; i < in; ++i)
        CHECK(w[int64_t(o) * in + i] == (i < n_in ? file_w.data[int64_t(o) * n_in + i] : 0.f));
    CHECK_FALSE(ac.features.use[7]);  // the age is outside its subset: zeroed at the input too
    Signals xi;
    xi.age = 0.75f;
    float x[Signals::kSize];
    ac.input(xi, x);
    CHECK(x[7] == 0.f);
  }
}

TEST_CASE("ppo: with_features adds zero input columns: the same outputs until those weights move") {
  ActorCritic net(16, 77);
  net.features = FeatureSubset::parse("speed,progress,age");
  const ActorCritic wide = net.with_features(FeatureSubset::parse("task"));
  CHECK(wide.features.name() == "speed,progress,age,task");
  REQUIRE(wide.pi.sizes()[0] == Signals::kSize);  // task is the last input
  CHECK(wide.pi.sizes()[1] == 16);
  ActorCritic a = net, b = wide;
  Rng64 rng(5);
  for (int i = 0; i < 50; ++i) {
    auto u = [&] { return static_cast<float>(rng.uniform() * 2 - 1); };
    Signals xi;
    xi.rho = u(), xi.v_grip = u(), xi.v_trans = u(), xi.v_rot = u(), xi.progress = u();
    xi.img_front = u(), xi.img_wrist = u(), xi.age = u(), xi.plan_trans = u(), xi.plan_grip = u();
    for (float& t : xi.task) t = u();
    float xa[Signals::kSize], xb[Signals::kSize];
    a.input(xi, xa);
    b.input(xi, xb);
    CHECK(xb[10] == xi.task[0]);  // the new input reaches the network ...
    const float* la = a.pi.forward(xa);
    const float* lb = b.pi.forward(xb);
    for (int k = 0; k < kLogits; ++k) CHECK(lb[k] == doctest::Approx(la[k]).epsilon(1e-6));  // ... with zero weight
    CHECK(b.vf.forward(xb)[0] == doctest::Approx(a.vf.forward(xa)[0]).epsilon(1e-6));
  }
  // A weight on a new column changes the output: the column is live, not dropped.
  Signals xi;
  xi.task[0] = 1.f;
  float x[Signals::kSize];
  b.input(xi, x);
  const float before = b.pi.forward(x)[0];
  b.pi.params()[b.pi.weight_offset(0) + 10] = 0.5f;  // hidden unit 0, input 10 (task[0])
  CHECK(b.pi.forward(x)[0] != before);
  // Already-known features change nothing.
  CHECK(net.with_features(FeatureSubset::parse("speed")).pi.sizes()[0] == net.pi.sizes()[0]);
}
