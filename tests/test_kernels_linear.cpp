// linear and patch_embed argument checks. Their values against float64 references are rows of
// the op table (tests/test_op_table.cpp).
#include "tests/test_kernels_common.h"

using namespace evla;
using namespace evla::ktest;

TEST_CASE("kernels: linear rejects mismatched shapes") {
  ThreadPool pool(1);
  Mat x(3, 4), w(5, 6), y(3, 5);
  Tensor xt = x.t(), wt = w.t(), yt = y.t();
  CHECK_THROWS(cpu::linear(pool, xt, wt, nullptr, yt));
}

TEST_CASE("kernels: patch_embed rejects an image that is not a whole number of patches") {
  ThreadPool pool(1);
  std::vector<uint8_t> img(10 * 10 * 3);
  Mat w(4, 48), pos(4, 4), out(4, 4);
  std::vector<float> scratch(4 * 48);
  Tensor ot = out.t();
  CHECK_THROWS(cpu::patch_embed(pool, img.data(), 10, 10, 4, w.t(), nullptr, pos.t(), ot, scratch.data()));
}
