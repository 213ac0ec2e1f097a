// Whole-model golden tests: the C++ graph against tools/python/reference.py (PyTorch, float64),
// segment by segment, for both head types. Tolerance: relative L2 error per segment output.
#include <doctest/doctest.h>

#include "tests/golden_check.h"

using namespace evla;
using test::check_golden;

TEST_CASE("model: golden flow_dit (GR00T-like) matches the PyTorch float64 reference") {
  check_golden("golden_flow");
}

TEST_CASE("model: golden ddim_dit (CogACT-like, guidance on) matches the PyTorch float64 reference") {
  check_golden("golden_ddim");
}

TEST_CASE("model: golden ddim_dit with the last-token condition (head.pool last) matches the PyTorch float64 reference") {
  check_golden("golden_ddim_last");
}

TEST_CASE("model: the trained tiny-gr00t agrees with PyTorch float64 on a recorded observation") {
  // tests/data/agreement_tiny_gr00t/README.md: valid for the committed weights only.
  check_golden("agreement_tiny_gr00t", test::source_dir() + "/models/tiny-gr00t",
               test::data_path("agreement_tiny_gr00t/io.safetensors"));
}

TEST_CASE("model: the trained two-camera tiny-gr00t-wrist agrees with PyTorch float64 on a recorded observation") {
  // tests/data/agreement_tiny_gr00t_wrist/README.md: front + wrist images, valid for the committed weights only.
  check_golden("agreement_tiny_gr00t_wrist", test::source_dir() + "/models/tiny-gr00t-wrist",
               test::data_path("agreement_tiny_gr00t_wrist/io.safetensors"));
}

TEST_CASE("model: the trained two-camera tiny-cogact-wrist (DDIM) agrees with PyTorch float64 on a recorded observation") {
  // tests/data/agreement_tiny_cogact_wrist/README.md: front + wrist images, valid for the committed weights only.
  check_golden("agreement_tiny_cogact_wrist", test::source_dir() + "/models/tiny-cogact-wrist",
               test::data_path("agreement_tiny_cogact_wrist/io.safetensors"));
}

TEST_CASE("model: results do not depend on the thread count") {
  const std::string dir = test::data_path("golden_flow");
  eval::OwnedObservation obs = eval::load_observation(dir + "/io.safetensors");
  std::vector<float> first;
  for (int threads : {1, 2, 3}) {
    PolicyOptions opt;
    opt.threads = threads;
    auto p = Policy::load(dir, opt);
    p->reset(42);
    ActionChunk chunk = p->make_chunk();
    p->step(obs.view(), chunk);
    if (first.empty()) first = chunk.data;
    else CHECK(test::rel_error(chunk.data.data(), first.data(), first.size()) < 1e-6);
  }
}
