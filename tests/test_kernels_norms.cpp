// Argument checks of the row-wise and elementwise kernels (RoPE, DDIM step, timestep
// embedding). Their values against float64 references are rows of the op table
// (tests/test_op_table.cpp).
#include "tests/test_kernels_common.h"

using namespace evla;
using namespace evla::ktest;

TEST_CASE("kernels: rope, ddim_step and timestep_embedding reject invalid arguments") {
  ThreadPool pool(1);
  Mat x(2, 30);
  Tensor xt = x.t();
  CHECK_THROWS(cpu::rope(pool, xt, 2, 15, 10000.f, 0));  // odd head_dim
  std::vector<float> d1 = {0.5f}, e1 = {0.2f};
  CHECK_THROWS(cpu::ddim_step(d1.data(), e1.data(), 0.f, 1.f, 0.f, 1));  // alpha_bar 0
  std::vector<float> te(3);
  CHECK_THROWS(cpu::timestep_embedding(1.f, 3, te.data()));  // odd dim
}
