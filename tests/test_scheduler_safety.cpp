// Scheduler safety (docs/ROBUSTNESS.md): NaN/Inf in a signal or hidden state forces full compute and is
// counted; a bad state neither runs nor poisons later steps; a non-finite action chunk is never
// returned, not even in the caller's buffer. (The reuse cap: test_scheduler_ladder.cpp.)
#include <doctest/doctest.h>

#include <cmath>
#include <filesystem>

#include "core/error.h"
#include "runtime/policy.h"
#include "runtime/safetensors.h"
#include "scheduler/compute_ladder.h"
#include "scheduler/policies.h"
#include "tests/safety_helpers.h"
#include "tests/test_helpers.h"
#include "eval/model_source.h"

using namespace evla;
using namespace evla::sched;

TEST_CASE("safety: a NaN hidden state makes rho non-finite; the step runs at full compute and is counted") {
  auto p = Policy::load(test::data_path("golden_flow"), PolicyOptions{});
  test::check_nan_forces_full(*p);
}

TEST_CASE("safety: a full step whose layer-0 output is non-finite leaves the reuse cache as it was") {
  // Level 1 reuses (u, h1_tau) from the last full step. A forced-full step that saw a NaN at
  // layer 0 must not overwrite that pair: the next reuse step then computes exactly what it
  // computes when the NaN step was an ordinary reuse step (the pair of step 0 in both runs).
  // Before the fix the NaN went into h1_tau and step 4's hidden states were NaN.
  std::vector<float> chunk4[2];
  for (int run = 0; run < 2; ++run) {
    auto p = Policy::load(test::data_path("golden_flow"), PolicyOptions{});
    eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
    ActionChunk chunk = p->make_chunk();
    test::Level1Policy reuse;
    ComputeLadder ladder(p->model(), reuse);
    test::NanInjector hooks(ladder);
    p->set_hooks(&hooks);
    ladder.begin_episode(3, 50);
    for (int t = 0; t <= 4; ++t) {
      hooks.inject = run == 1 && t == 3;
      ladder.begin_step(obs.state);
      p->step(obs.view(), chunk);
      CHECK(ladder.record().forced_full == hooks.inject);
    }
    CHECK(ladder.record().decision.backbone == 1);
    chunk4[run] = chunk.data;
    p->set_hooks(nullptr);
  }
  CHECK(chunk4[1] == chunk4[0]);
}

TEST_CASE("safety: an Inf state is an error naming the state, and the next steps run normally") {
  auto p = Policy::load(test::data_path("golden_flow"), PolicyOptions{});
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  ActionChunk chunk = p->make_chunk();
  StridePolicy reuse(100);
  ComputeLadder ladder(p->model(), reuse);
  p->set_hooks(&ladder);
  ladder.begin_episode(3, 50);
  for (int t = 0; t < 2; ++t) {
    ladder.begin_step(obs.state);
    p->step(obs.view(), chunk);
  }
  const std::vector<float> before = chunk.data;
  eval::OwnedObservation bad = obs;
  bad.state[1] = INFINITY;
  ladder.begin_step(bad.state);
  try {
    p->step(bad.view(), chunk);
    FAIL("an Inf state was accepted");
  } catch (const Error& e) {
    CHECK(std::string(e.what()).find("state") != std::string::npos);
  }
  CHECK(chunk.data == before);  // nothing was written
  ladder.begin_step(obs.state);
  p->step(obs.view(), chunk);
  CHECK_FALSE(ladder.record().forced_full);  // the speeds were measured against the last valid state
  CHECK(std::isfinite(ladder.record().xi.v_trans));
  p->set_hooks(nullptr);
}

TEST_CASE("safety: weights that give a non-finite chunk raise an error and leave the caller's chunk untouched") {
  test::TempDir dir("nan-model");
  const std::string src = test::data_path("golden_flow");
  for (const char* f : {"config.json", "vocab.txt"})
    std::filesystem::copy_file(src + "/" + f, dir.str(f));
  // Copy the weights with one huge value in the head's output projection: the chunk overflows.
  SafeTensors st = SafeTensors::open(src + "/model.safetensors");
  std::vector<NamedTensor> out;
  bool poisoned = false;
  for (const std::string& name : st.names()) {
    const TensorInfo& info = st.info(name);
    Tensor t = st.get(name);
    NamedTensor nt{name, info.shape, std::vector<float>(t.data, t.data + (info.shape.empty() ? 1 : t.numel()))};
    if (name == "head.action_dec.fc2.weight") {
      for (float& v : nt.data) v = 3e38f;
      poisoned = true;
    }
    out.push_back(std::move(nt));
  }
  REQUIRE(poisoned);
  write_safetensors(dir.str("model.safetensors"), out);
  auto p = Policy::load(dir.str(), PolicyOptions{});
  eval::OwnedObservation obs = eval::load_observation(src + "/io.safetensors");
  ActionChunk chunk = p->make_chunk();
  std::fill(chunk.data.begin(), chunk.data.end(), 0.25f);
  try {
    p->step(obs.view(), chunk);
    FAIL("a non-finite chunk was returned");
  } catch (const Error& e) {
    CHECK(std::string(e.what()).find("not finite") != std::string::npos);
  }
  for (float v : chunk.data) CHECK(v == 0.25f);
}
