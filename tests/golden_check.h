// The whole-model golden check (tests/data/golden_*: tools/python/reference.py, PyTorch float64),
// shared by the CPU and Vulkan golden tests.
#pragma once
#include <doctest/doctest.h>

#include <algorithm>
#include <map>
#include <string>
#include <vector>

#include "runtime/policy.h"
#include "runtime/safetensors.h"
#include "tests/test_helpers.h"
#include "eval/model_source.h"

namespace evla::test {

using namespace evla;

// Copies every segment's output after it runs.
struct SegmentRecorder : ExecutionHooks {
  std::map<std::string, std::vector<float>> outputs;
  void after(const SegmentId& s, SegmentIO& io, bool) override {
    std::string key;
    switch (s.kind) {
      case SegmentKind::Vision: key = "out.vision"; break;
      case SegmentKind::LlmLayer: key = "out.llm_layer." + std::to_string(s.index); break;
      case SegmentKind::HeadStep: key = "out.head_step." + std::to_string(s.index); break;
      case SegmentKind::HeadKv:
      case SegmentKind::HeadPrepare: return;
    }
    const Tensor& t = io.output;
    std::vector<float> v;
    for (int64_t r = 0; r < t.rows(); ++r) v.insert(v.end(), t.row(r), t.row(r) + t.cols());
    outputs[key] = v;
  }
};

// F32 through a few layers of F32 math against a float64 reference: 1e-5 relative per segment
// (docs/PYTHON.md, "Measured float32 vs float64").
constexpr double kTolerance = 1e-5;

// Checks every segment output and the chunk against the reference; returns the largest
// relative error seen. `opt` picks the backend (threads 2 unless set).
inline double check_golden(const std::string& name, std::string dir = "", std::string io_path = "",
                           PolicyOptions opt = {}, double tolerance = kTolerance) {
  if (dir.empty()) dir = test::data_path(name);
  if (io_path.empty()) io_path = dir + "/io.safetensors";
  if (opt.threads == 0) opt.threads = 2;
  auto policy = Policy::load(dir, opt);
  SafeTensors io = SafeTensors::open(io_path);
  eval::OwnedObservation obs = eval::load_observation(io_path);
  Tensor noise = io.get("input.noise");
  policy->set_noise({noise.data, static_cast<size_t>(noise.numel())});
  SegmentRecorder rec;
  policy->set_hooks(&rec);
  ActionChunk chunk = policy->make_chunk();
  policy->step(obs.view(), chunk);
  int compared = 0;
  double worst = 0;
  for (const auto& [key, got] : rec.outputs) {
    REQUIRE_MESSAGE(io.has(key), key);
    Tensor ref = io.get(key);
    REQUIRE(static_cast<size_t>(ref.numel()) == got.size());
    const double err = test::rel_error(got.data(), ref.data, got.size());
    INFO(name << " " << key << " relative error " << err);
    CHECK(err < tolerance);
    worst = std::max(worst, err);
    ++compared;
  }
  const auto& c = policy->model().config();
  CHECK(compared == 1 + c.llm.layers + c.head.steps);
  Tensor ref = io.get("out.actions");
  const double err = test::rel_error(chunk.data.data(), ref.data, chunk.data.size());
  INFO(name << " actions relative error " << err);
  CHECK(err < tolerance);
  worst = std::max(worst, err);
  // Token ids: the reference's tokenisation (with one unknown word) must agree with ours.
  auto it = io.metadata().find("token_ids");
  REQUIRE(it != io.metadata().end());
  std::vector<int> ids;
  policy->tokenizer().encode(obs.instruction, c.llm.max_text_tokens, ids);
  std::string ours = "[";
  for (size_t i = 0; i < ids.size(); ++i) ours += (i ? ", " : "") + std::to_string(ids[i]);
  ours += "]";
  CHECK(ours == it->second);
  return worst;
}

}  // namespace evla::test
