// head.state_since_vision (docs/MODEL.md): models with it written for the tests, a hook that
// reuses z_bar (skips vision and the LLM, as the ladder does at lB >= 2), and a run of three
// steps shared by the CPU and the Vulkan tests.
#pragma once
#include <doctest/doctest.h>

#include <string>
#include <vector>

#include "runtime/config.h"
#include "runtime/policy.h"
#include "runtime/random_model.h"
#include "runtime/safetensors.h"
#include "runtime/weights.h"
#include "tests/test_helpers.h"
#include "eval/model_source.h"

namespace evla::test {

// golden_flow's (or golden_ddim's) architecture with head.state_since_vision, random weights.
inline ModelConfig since_vision_config(const char* golden, bool flag) {
  ModelConfig c = load_config(data_path(golden) + "/config.json");
  c.head.state_since_vision = flag;
  return c;
}

// Writes dir_flag (the flag on, random weights) and dir_plain (the flag off, the same weights
// with state_enc.fc1 cut to its first state_dim columns).
inline void write_since_vision_pair(const char* golden, const std::string& dir_flag,
                                    const std::string& dir_plain, uint64_t seed) {
  const ModelConfig cf = since_vision_config(golden, true), cp = since_vision_config(golden, false);
  write_random_model(cf, dir_flag, seed);
  write_random_model(cp, dir_plain, seed);
  std::vector<NamedTensor> w = random_weights(cf, static_cast<int>(default_vocabulary().size()), seed);
  const int64_t S = cf.head.state_dim;
  bool cut = false;
  for (NamedTensor& t : w)
    if (t.name == "head.state_enc.fc1.weight") {
      REQUIRE(t.shape.size() == 2);
      REQUIRE(t.shape[1] == 2 * S);
      std::vector<float> d;
      for (int64_t r = 0; r < t.shape[0]; ++r)
        d.insert(d.end(), t.data.begin() + r * 2 * S, t.data.begin() + r * 2 * S + S);
      t.data = d;
      t.shape[1] = S;
      cut = true;
    }
  REQUIRE(cut);
  write_safetensors(dir_plain + "/model.safetensors", w);
}

// Skips vision, every LLM layer and the K/V on chosen steps: z keeps the last step's value (z_bar).
struct ReuseBackbone : ExecutionHooks {
  bool reuse = false;
  bool before(const SegmentId& s, SegmentIO&) override {
    return reuse && (s.kind == SegmentKind::Vision || s.kind == SegmentKind::LlmLayer || s.kind == SegmentKind::HeadKv);
  }
};

// Three steps: full (state a), z_bar reused (state b), full (state b). Returns the chunks; checks
// the state input the head saw after each step: its change since vision is 0, b - a, 0.
inline std::vector<std::vector<float>> run_since_vision_steps(Policy& p, bool check_input) {
  eval::OwnedObservation obs = eval::synthetic_observation(p, 7);
  const ModelConfig& c = p.model().config();
  const int S = c.head.state_dim;
  std::vector<float> a = obs.state, b = obs.state;
  for (int i = 0; i < S; ++i) b[i] += 0.5f * c.norm.state_std[i] * static_cast<float>(i % 3 + 1);
  ReuseBackbone hooks;
  p.set_hooks(&hooks);
  p.reset(11);
  ActionChunk chunk = p.make_chunk();
  std::vector<std::vector<float>> out;
  for (int t = 0; t < 3; ++t) {
    obs.state = t == 0 ? a : b;
    hooks.reuse = t == 1;
    p.step(obs.view(), chunk);
    out.push_back(chunk.data);
    if (!check_input || !c.head.state_since_vision) continue;
    const float* in = p.model().state_input();
    for (int i = 0; i < S; ++i) {
      const float expect = t == 1 ? (b[i] - a[i]) / c.norm.state_std[i] : 0.f;
      CHECK(in[S + i] == doctest::Approx(expect).epsilon(1e-5));
      CHECK(in[i] == doctest::Approx((obs.state[i] - c.norm.state_mean[i]) / c.norm.state_std[i]).epsilon(1e-6));
    }
  }
  p.set_hooks(nullptr);
  return out;
}

}  // namespace evla::test
