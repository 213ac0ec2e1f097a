// Helpers for the Vulkan tests (tests/test_vulkan_*.cpp): one shared context with the Khronos
// validation layer, skip-by-name when there is no device, guarded output buffers (out-of-bounds
// writes are caught), NMSE. Header-only; include only from tests.
#pragma once
#include <doctest/doctest.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "kernels/vulkan/context.h"
#include "kernels/vulkan/ops.h"

namespace evla::vk::testing {

// Why the Vulkan tests cannot run here ("" when they can).
inline const std::string& skip_reason() {
  static const std::string reason = [] {
    std::string why;
    if (std::getenv("EVLA_VULKAN_SKIP")) return std::string("EVLA_VULKAN_SKIP is set");
    return vulkan_available(&why) ? std::string() : why;
  }();
  return reason;
}
inline bool should_skip() { return !skip_reason().empty(); }

// The shared context: validation layer on and required (EVLA_VULKAN_NO_VALIDATION=1 turns it
// off, e.g. on a board without vulkan-validationlayers). Created on first use; destroyed by
// release_context() when the test run ends (tests/test_vulkan_device.cpp's listener), not by a
// static destructor: at exit the validation layer's own statics may already be gone, and
// vkDestroyInstance would read freed memory inside the layer (found by ASan).
// Options of a test context: the validation layer on and required unless
// EVLA_VULKAN_NO_VALIDATION is set. Tests that need their own context (other options) start here.
inline ContextOptions test_options(uint64_t device_pool_bytes, uint64_t staging_bytes) {
  ContextOptions o;
  const bool no_val = std::getenv("EVLA_VULKAN_NO_VALIDATION") != nullptr;
  o.validation = !no_val;
  o.require_validation = !no_val;
  o.device_pool_bytes = device_pool_bytes;
  o.staging_bytes = staging_bytes;
  return o;
}
inline std::unique_ptr<Context>& context_holder() {
  static std::unique_ptr<Context> ctx;
  return ctx;
}
inline Context& context() {
  std::unique_ptr<Context>& ctx = context_holder();
  if (!ctx) ctx = std::make_unique<Context>(test_options(96ull << 20, 16ull << 20));
  return *ctx;
}
inline void release_context() { context_holder().reset(); }

// Per-test scope: pool space is returned at the end and no validation message may appear.
struct Scope {
  Context& ctx;
  uint64_t mark;
  uint64_t messages;
  Scope() : ctx(context()), mark(ctx.pool().mark()), messages(ctx.validation_message_count()) {}
  ~Scope() {
    ctx.wait();
    ctx.pool().reset(mark);
    auto msgs = ctx.validation_messages();
    for (size_t i = messages; i < msgs.size(); ++i) {
      std::fprintf(stderr, "validation: %s\n", msgs[i].c_str());
      FAIL_CHECK("Vulkan validation message: " << msgs[i]);
    }
  }
};

constexpr uint32_t kSentinel = 0x7FBADBADu;  // a NaN no kernel produces
constexpr uint32_t kGuard = 67;              // floats before and after every output

inline std::vector<float> random_vec(size_t n, uint32_t seed, float lo = -1.f, float hi = 1.f) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> d(lo, hi);
  std::vector<float> v(n);
  for (auto& x : v) x = d(rng);
  return v;
}

// Host data laid out [rows, stride] with the view's cols filled from `dense` ([rows, cols]).
inline Mat upload_mat(Context& ctx, const std::vector<float>& dense, uint32_t rows, uint32_t cols,
                      uint32_t stride = 0) {
  if (!stride) stride = cols;
  std::vector<float> h(rows ? size_t(rows - 1) * stride + cols : 0, 0.f);
  for (uint32_t r = 0; r < rows; ++r)
    for (uint32_t c = 0; c < cols; ++c) h[size_t(r) * stride + c] = dense[size_t(r) * cols + c];
  Buffer b = ctx.alloc_floats(std::max<size_t>(h.size(), 1));
  ctx.upload(b, h.data(), h.size() * 4);
  return Mat(b, rows, cols, stride);
}
inline Buffer upload_vec(Context& ctx, const std::vector<float>& v) {
  Buffer b = ctx.alloc_floats(std::max<size_t>(v.size(), 1));
  ctx.upload(b, v.data(), v.size() * 4);
  return b;
}

// An output view with kGuard sentinel floats before and after it, and sentinels in the gaps
// between its rows (stride > cols).
struct Guarded {
  Buffer whole;
  Mat view;
  uint32_t rows, cols, stride;
};
inline Guarded guarded(Context& ctx, uint32_t rows, uint32_t cols, uint32_t stride = 0,
                       const std::vector<float>* init = nullptr) {
  if (!stride) stride = cols;
  const uint64_t span = rows ? uint64_t(rows - 1) * stride + cols : 0;
  Guarded g;
  g.whole = ctx.alloc_floats(span + 2 * kGuard);
  g.rows = rows;
  g.cols = cols;
  g.stride = stride;
  g.view = Mat(g.whole.sub_floats(kGuard, span), rows, cols, stride);
  std::vector<uint32_t> h(span + 2 * kGuard, kSentinel);
  if (init)
    for (uint32_t r = 0; r < rows; ++r)
      std::memcpy(&h[kGuard + size_t(r) * stride], init->data() + size_t(r) * cols, cols * 4);
  ctx.upload(g.whole, h.data(), h.size() * 4);
  return g;
}
// The view's values ([rows, cols] dense); CHECKs that every float outside the view is intact.
inline std::vector<float> read_checked(Context& ctx, const Guarded& g) {
  std::vector<uint32_t> h(g.whole.floats());
  ctx.download(g.whole, h.data(), h.size() * 4);
  std::vector<float> out(size_t(g.rows) * g.cols);
  size_t clobbered = 0;
  for (size_t i = 0; i < h.size(); ++i) {
    bool inside = false;
    if (i >= kGuard && i < h.size() - kGuard) {
      size_t e = i - kGuard;
      size_t r = e / g.stride, c = e % g.stride;
      if (r < g.rows && c < g.cols) {
        inside = true;
        std::memcpy(&out[r * g.cols + c], &h[i], 4);
      }
    }
    if (!inside && h[i] != kSentinel) ++clobbered;
  }
  CHECK_MESSAGE(clobbered == 0, "out-of-bounds writes: " << clobbered << " guard floats changed");
  return out;
}
inline std::vector<float> read_buffer(Context& ctx, const Buffer& b, size_t n) {
  std::vector<float> out(n);
  ctx.download(b, out.data(), n * 4);
  return out;
}

// Normalised mean squared error: sum (a - ref)^2 / sum ref^2 (absolute when ref is all zero).
// NaN anywhere gives infinity.
inline double nmse(const std::vector<float>& a, const std::vector<float>& ref) {
  if (a.size() != ref.size()) return INFINITY;
  double num = 0, den = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    if (!std::isfinite(a[i])) return INFINITY;
    double d = double(a[i]) - ref[i];
    num += d * d;
    den += double(ref[i]) * ref[i];
  }
  return den > 0 ? num / den : num;
}

}  // namespace evla::vk::testing

// A Vulkan test case: skipped (by doctest, and named on stderr by the listener in
// tests/test_vulkan_device.cpp) when this machine has no usable Vulkan device.
#define EVLA_VK_TEST(name) \
  TEST_CASE(name * doctest::skip(::evla::vk::testing::should_skip()))
