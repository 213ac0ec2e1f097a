// ContextOptions::timestamps: every command of a Cmd gets a GPU timestamp, and a run reports
// them as kernel events (name, grid, back-to-back intervals ending when the run returned) to the
// calling thread's KernelProfile; without the option (or without a profile) nothing is recorded.
#include <doctest/doctest.h>

#include <string>

#include "kernels/kernel_profile.h"
#include "kernels/vulkan/context.h"
#include "kernels/vulkan/ops.h"
#include "tests/vulkan_testing.h"

using namespace evla;
using namespace evla::vk;
using namespace evla::vk::testing;

namespace {
ContextOptions options(bool timestamps) {
  ContextOptions o = test_options(4ull << 20, 1ull << 20);
  o.timestamps = timestamps;
  return o;
}
}  // namespace

EVLA_VK_TEST("vulkan: timestamps time every dispatch into an installed kernel profile") {
  Context ctx(options(true));
  if (ctx.device().timestamp_valid_bits == 0) {
    CHECK(!ctx.timestamps());  // documented fallback: untimed
    MESSAGE("SKIPPED: the device has no timestamps on its compute queue");
    return;
  }
  REQUIRE(ctx.timestamps());
  const uint32_t n = 4096;
  Buffer a = ctx.alloc_floats(n), b = ctx.alloc_floats(n), y = ctx.alloc_floats(n);
  ctx.fill(a, 0x3f800000u);  // 1.0f
  ctx.fill(b, 0x40000000u);  // 2.0f
  auto cmd = ctx.new_cmd();
  cmd->begin();
  vk::add(*cmd, a, b, y, n);             // y = 3
  vk::euler_step(*cmd, y, a, 0.5f, n);   // y = 3.5
  cmd->copy(y, b, uint64_t{n} * 4);      // b = 3.5
  cmd->end();
  CHECK(cmd->timed() == 3);
  CHECK(cmd->untimed() == 0);
  ctx.run(*cmd);  // no profile installed: nothing to report into
  KernelProfile profile(8);
  int64_t before = 0, after = 0;
  {
    ScopedKernelProfile installed(&profile);
    before = steady_now_ns();
    ctx.run(*cmd);
    after = steady_now_ns();
  }
  const auto ev = profile.events();
  REQUIRE(ev.size() == 3);
  CHECK(std::string(ev[2].name) == "copy");
  CHECK(ev[2].dims[0] == n);  // copy: floats
  for (size_t i = 0; i < ev.size(); ++i) {
    INFO("event " << i << " " << ev[i].name);
    CHECK(std::string(ev[i].name).size() > 0);
    CHECK(ev[i].end_ns >= ev[i].begin_ns);
    CHECK(ev[i].begin_ns >= before - 1000000000);  // laid back from the run's end by GPU time
    CHECK(ev[i].end_ns <= after);
    if (i > 0) CHECK(ev[i].begin_ns == ev[i - 1].end_ns);  // one timestamp ends one, begins the next
  }
  CHECK(ev[0].dims[0] >= 1);  // the workgroup grid
  float out[4];
  ctx.download(b, out, sizeof(out));
  CHECK(out[3] == 5.f);  // the timed commands still computed: run 1 b = 3.5, run 2 b = 1 + 3.5 + 0.5
  CHECK(ctx.validation_message_count() == 0);
}

EVLA_VK_TEST("vulkan: without ContextOptions::timestamps a run records nothing") {
  Context ctx(options(false));
  CHECK(!ctx.timestamps());
  const uint32_t n = 256;
  Buffer a = ctx.alloc_floats(n), b = ctx.alloc_floats(n), y = ctx.alloc_floats(n);
  auto cmd = ctx.new_cmd();
  cmd->begin();
  vk::add(*cmd, a, b, y, n);
  cmd->end();
  CHECK(cmd->timed() == 0);
  KernelProfile profile;
  ScopedKernelProfile installed(&profile);
  ctx.run(*cmd);
  CHECK(profile.events().empty());
  CHECK(ctx.validation_message_count() == 0);
}
