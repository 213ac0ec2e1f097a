// Vulkan backend: device choice, errors, memory pools, transfers, barriers, command-buffer reuse.
// Every TEST_CASE name starts with "vulkan:"; without a usable device they are skipped by name.
#include <doctest/doctest.h>

#include <cstdio>
#include <cstring>

#include "kernels/vulkan/context.h"
#include "kernels/vulkan/ops.h"
#include "tests/vulkan_testing.h"

using namespace evla::vk;
using namespace evla::vk::testing;

namespace {
// Names each skipped Vulkan test on stderr: "SKIPPED vulkan: <test>: <reason>".
struct VulkanSkipListener : doctest::IReporter {
  explicit VulkanSkipListener(const doctest::ContextOptions&) {}
  void report_query(const doctest::QueryData&) override {}
  void test_run_start() override {}
  // The shared context goes before exit (see testing.h, context()).
  void test_run_end(const doctest::TestRunStats&) override { release_context(); }
  void test_case_start(const doctest::TestCaseData&) override {}
  void test_case_reenter(const doctest::TestCaseData&) override {}
  void test_case_end(const doctest::CurrentTestCaseStats&) override {}
  void test_case_exception(const doctest::TestCaseException&) override {}
  void subcase_start(const doctest::SubcaseSignature&) override {}
  void subcase_end() override {}
  void log_assert(const doctest::AssertData&) override {}
  void log_message(const doctest::MessageData&) override {}
  void test_case_skipped(const doctest::TestCaseData& tc) override {
    if (tc.m_skip && std::strncmp(tc.m_name, "vulkan:", 7) == 0)
      std::fprintf(stderr, "SKIPPED %s: %s\n", tc.m_name, skip_reason().c_str());
  }
};
}  // namespace
REGISTER_LISTENER("vulkan_skips", 1, VulkanSkipListener);

TEST_CASE("vulkan: device ranking prefers GPUs over CPU devices") {
  // Pure logic: runs with or without a device.
  std::vector<DeviceInfo> devs(4);
  devs[0].index = 0; devs[0].type = VK_PHYSICAL_DEVICE_TYPE_CPU;
  devs[1].index = 1; devs[1].type = VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU;
  devs[2].index = 2; devs[2].type = VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU;
  devs[2].unsuitable = "Vulkan 1.0.0 < 1.1";
  devs[3].index = 3; devs[3].type = VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU;
  CHECK(choose_device(devs) == 3);
  CHECK(choose_device(devs, 0) == 0);   // explicit override wins
  CHECK(choose_device(devs, 2) == -1);  // ... but never an unsuitable device
  CHECK(choose_device(devs, 9) == -1);
  devs[3].unsuitable = "no compute queue";
  CHECK(choose_device(devs) == 1);
  devs[1].unsuitable = "x";
  CHECK(choose_device(devs) == 0);
  CHECK(subgroup_ops_string(VK_SUBGROUP_FEATURE_BASIC_BIT | VK_SUBGROUP_FEATURE_ARITHMETIC_BIT) ==
        "basic,arithmetic");
}

EVLA_VK_TEST("vulkan: context reports its device and features") {
  Scope s;
  const DeviceInfo& d = s.ctx.device();
  MESSAGE("device: " << d.name << " (" << std::string(device_type_name(d.type)) << ", Vulkan "
                     << version_string(d.api_version) << ", subgroup " << d.subgroup_size << ")");
  CHECK(!d.name.empty());
  CHECK(d.api_version >= VK_API_VERSION_1_1);
  CHECK(d.shared_memory >= 16384);
  CHECK(d.compute_queue_family >= 0);
  CHECK(s.ctx.validation_enabled() == (std::getenv("EVLA_VULKAN_NO_VALIDATION") == nullptr));
  auto all = enumerate_devices();
  CHECK(!all.empty());
  CHECK(choose_device(all, device_override_from_env()) == d.index);
}

EVLA_VK_TEST("vulkan: clear errors for bad devices, features, memory and shaders") {
  Scope s;
  {
    ContextOptions o;
    o.device_index = 999;
    try {
      Context c(o);
      FAIL("no error for device 999");
    } catch (const VulkanError& e) {
      CHECK(e.kind() == ErrorKind::NoDevice);
      CHECK(std::string(e.what()).find("device 999") != std::string::npos);
    }
  }
  {
    ContextOptions o;
    o.min_shared_memory = 1u << 30;  // no device has 1 GiB of shared memory
    try {
      Context c(o);
      FAIL("no error for a missing feature");
    } catch (const VulkanError& e) {
      CHECK(e.kind() == ErrorKind::MissingFeature);
      CHECK(std::string(e.what()).find("shared memory") != std::string::npos);
    }
  }
  // Out of device memory at load: a pool larger than the heap (or the buffer range).
  CHECK_THROWS_AS(s.ctx.create_pool(uint64_t(1) << 46, MemoryKind::DeviceLocal, "huge"), VulkanError);
  try {
    s.ctx.create_pool(uint64_t(1) << 46, MemoryKind::DeviceLocal, "huge");
  } catch (const VulkanError& e) {
    CHECK(e.kind() == ErrorKind::OutOfMemory);
    CHECK(std::string(e.what()).find("huge") != std::string::npos);
  }
  // A pool that is used up says so.
  auto small = s.ctx.create_pool(4096, MemoryKind::DeviceLocal, "small");
  small->alloc(4000);
  try {
    small->alloc(1000);
    FAIL("no error for an exhausted pool");
  } catch (const VulkanError& e) {
    CHECK(e.kind() == ErrorKind::OutOfMemory);
    CHECK(std::string(e.what()).find("exhausted") != std::string::npos);
  }
  // A shader that is not there.
  try {
    s.ctx.pipeline("no_such_shader", nullptr, 0, 1);
    FAIL("no error for a missing shader");
  } catch (const VulkanError& e) {
    CHECK(e.kind() == ErrorKind::Pipeline);
  }
  // Shape errors are caught while recording.
  auto cmd = s.ctx.new_cmd();
  cmd->begin();
  Mat x = alloc_mat(s.ctx, 4, 8), w = alloc_mat(s.ctx, 5, 9), y = alloc_mat(s.ctx, 4, 5);
  CHECK_THROWS_AS(linear(*cmd, x, w, Buffer{}, y), VulkanError);
  cmd->end();
}

EVLA_VK_TEST("vulkan: upload, download, fill and pool suballocation") {
  Scope s;
  Pool& p = s.ctx.pool();
  Buffer a = p.alloc(1000), b = p.alloc(12);
  CHECK(a.offset % 256 == 0);
  CHECK(b.offset % 256 == 0);
  CHECK(b.offset >= a.offset + a.size);
  // Larger than the staging pool: chunked transfers.
  const size_t n = (s.ctx.staging().size() / 4) * 2 + 123;
  auto host = random_vec(n, 7);
  Buffer big = s.ctx.alloc_floats(n);
  s.ctx.upload(big, host.data(), n * 4);
  auto back = read_buffer(s.ctx, big, n);
  CHECK(std::memcmp(back.data(), host.data(), n * 4) == 0);
  // Host-visible staging buffers round-trip without a copy; odd byte counts work.
  Buffer st = s.ctx.staging().alloc(64);
  s.ctx.upload(st, host.data(), 13);
  std::vector<uint8_t> st_back(13);
  s.ctx.download(st, st_back.data(), 13);
  CHECK(std::memcmp(st_back.data(), host.data(), 13) == 0);
  const std::vector<float> zeros(1000, 0.f);
  s.ctx.upload(big, zeros.data(), 1000 * 4);  // transfers leave staging allocations alone
  s.ctx.download(st, st_back.data(), 13);
  CHECK(std::memcmp(st_back.data(), host.data(), 13) == 0);
  s.ctx.staging().reset();
  std::vector<uint8_t> odd(7, 0xAB), odd_back(7);
  s.ctx.upload(b, odd.data(), 7);
  s.ctx.download(b, odd_back.data(), 7);
  CHECK(odd_back == odd);
  s.ctx.fill(b, 0x3F800000u);  // 1.0f
  auto ones = read_buffer(s.ctx, b, 3);
  CHECK(ones == std::vector<float>{1.f, 1.f, 1.f});
}

EVLA_VK_TEST("vulkan: barriers only between dependent dispatches; command buffers are reused") {
  Scope s;
  const uint32_t n = 1000;
  auto x0 = random_vec(n, 1), v0 = random_vec(n, 2), u0 = random_vec(n, 3);
  Buffer x = upload_vec(s.ctx, x0), v = upload_vec(s.ctx, v0), u = upload_vec(s.ctx, u0);
  Buffer y = s.ctx.alloc_floats(n);
  auto cmd = s.ctx.new_cmd();
  cmd->begin();
  euler_step(*cmd, x, v, 0.25f, n);  // writes x
  euler_step(*cmd, u, v, 0.5f, n);   // independent: reads v, writes u
  CHECK(cmd->barriers() == 0);
  add(*cmd, x, u, y, n);             // reads x and u: one barrier
  CHECK(cmd->barriers() == 1);
  euler_step(*cmd, v, v, 1.f, n);    // writes v, which the first two read: WAR, but they are
  CHECK(cmd->barriers() == 1);       // already behind the barrier
  cmd->end();
  CHECK(cmd->dispatches() == 4);
  const size_t sets = s.ctx.descriptor_set_count();
  for (int rep = 0; rep < 3; ++rep) s.ctx.run(*cmd);  // the same recording, three times
  CHECK(s.ctx.descriptor_set_count() == sets);        // nothing allocated by a submit
  // Reference of three runs: v doubles each run (v += v), x += dt v with the current v.
  std::vector<float> xr = x0, ur = u0, vr = v0, yr(n);
  for (int rep = 0; rep < 3; ++rep)
    for (uint32_t i = 0; i < n; ++i) {
      xr[i] += 0.25f * vr[i];
      ur[i] += 0.5f * vr[i];
      yr[i] = xr[i] + ur[i];
      vr[i] += vr[i];
    }
  CHECK(nmse(read_buffer(s.ctx, y, n), yr) < 1e-12);
  CHECK(nmse(read_buffer(s.ctx, v, n), vr) == 0);
}

EVLA_VK_TEST("vulkan: the validation messenger catches API misuse") {
  // A separate context, so the deliberate error does not count against the shared one.
  if (std::getenv("EVLA_VULKAN_NO_VALIDATION")) return;
  ContextOptions o;
  o.validation = true;
  o.require_validation = true;
  o.device_pool_bytes = 1 << 20;
  o.staging_bytes = 1 << 16;
  Context c(o);
  REQUIRE(c.validation_enabled());
  auto cmd = c.new_cmd();
  cmd->begin();
  Buffer b = c.alloc(64);
  cmd->fill(Buffer{b.pool, b.offset + 2, 8}, 0);  // vkCmdFillBuffer offset not a multiple of 4
  cmd->end();
  CHECK(c.validation_message_count() >= 1);
}

#include "kernels/vulkan/backend.h"

TEST_CASE("vulkan: backend auto|cpu|vulkan decision rules") {
  // Pure logic on synthetic device lists: runs with or without a device.
  std::vector<DeviceInfo> none;
  std::vector<DeviceInfo> cpu_only(1), gpu_and_cpu(2);
  cpu_only[0].index = 0; cpu_only[0].type = VK_PHYSICAL_DEVICE_TYPE_CPU; cpu_only[0].name = "llvmpipe";
  gpu_and_cpu[0] = cpu_only[0];
  gpu_and_cpu[1].index = 1; gpu_and_cpu[1].type = VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU;
  gpu_and_cpu[1].name = "Mali-G610";

  CHECK(decide_backend("cpu", gpu_and_cpu, "").backend == Backend::Cpu);
  CHECK_THROWS_AS(decide_backend("gpu", gpu_and_cpu, ""), evla::Error);

  // auto: a GPU is taken; a CPU-type device is not (unless named); nothing -> CPU with a log.
  auto a = decide_backend("auto", gpu_and_cpu, "");
  CHECK(a.backend == Backend::Vulkan);
  CHECK(a.device == 1);
  CHECK(a.log.empty());
  a = decide_backend("auto", cpu_only, "");
  CHECK(a.backend == Backend::Cpu);
  CHECK(a.log.find("CPU device") != std::string::npos);
  CHECK(decide_backend("auto", cpu_only, "", 0).backend == Backend::Vulkan);
  a = decide_backend("auto", none, "no Vulkan driver (ICD) found");
  CHECK(a.backend == Backend::Cpu);
  CHECK(a.log.find("no Vulkan driver") != std::string::npos);

  // vulkan: any usable device, including lavapipe; nothing usable is a clear error.
  auto v = decide_backend("vulkan", cpu_only, "");
  CHECK(v.backend == Backend::Vulkan);
  CHECK(v.device == 0);
  try {
    decide_backend("vulkan", none, "no Vulkan loader (libvulkan.so.1)");
    FAIL("no error");
  } catch (const VulkanError& e) {
    CHECK(e.kind() == ErrorKind::NoDevice);
    CHECK(std::string(e.what()).find("libvulkan.so.1") != std::string::npos);
  }
  cpu_only[0].unsuitable = "shared memory 8192 B < required 16384 B";
  try {
    decide_backend("vulkan", cpu_only, "");
    FAIL("no error");
  } catch (const VulkanError& e) {
    CHECK(e.kind() == ErrorKind::MissingFeature);
    CHECK(std::string(e.what()).find("shared memory") != std::string::npos);
  }
  CHECK_THROWS_AS(decide_backend("vulkan", gpu_and_cpu, "", 7), VulkanError);
}

EVLA_VK_TEST("vulkan: open_backend falls back under auto, fails under vulkan") {
  Scope s;
  std::string log;
  ContextOptions o;
  o.device_pool_bytes = 1 << 20;
  o.staging_bytes = 1 << 16;
  CHECK(open_backend("cpu", o, &log) == nullptr);
  auto ctx = open_backend("vulkan", o, &log);
  REQUIRE(ctx != nullptr);
  CHECK(ctx->device().index == s.ctx.device().index);
  // Initialisation failure (a pool larger than any heap): auto -> CPU with a log line.
  o.device_pool_bytes = uint64_t(1) << 46;
  o.device_index = s.ctx.device().index;  // so that auto takes even a CPU-type device
  CHECK_THROWS_AS(open_backend("vulkan", o, &log), VulkanError);
  auto fallback = open_backend("auto", o, &log);
  CHECK(fallback == nullptr);
  CHECK(log.find("backend auto: using the CPU") != std::string::npos);
}

#include "kernels/vulkan/bench.h"

EVLA_VK_TEST("vulkan: kernel micro-benchmark runs (quick shapes)") {
  Scope s;
  BenchOptions o;
  o.quick = true;
  o.reps = 2;
  o.rounds = 1;
  auto r = bench_kernels(s.ctx, o);
  CHECK(r.size() == 5);
  for (auto& x : r) CHECK(x.ms > 0);
}

EVLA_VK_TEST("vulkan: destroying a pool frees the descriptor sets that name it") {
  Scope s;
  const size_t before = s.ctx.descriptor_set_count();
  for (int round = 0; round < 3; ++round) {  // a new pool may reuse the old VkBuffer handle
    auto p = s.ctx.create_pool(1 << 16, MemoryKind::DeviceLocal, "scratch");
    Buffer a = p->alloc_floats(100), b = p->alloc_floats(100);
    std::vector<float> one(100, 1.f);
    s.ctx.upload(a, one.data(), 400);
    s.ctx.upload(b, one.data(), 400);
    auto cmd = s.ctx.new_cmd();
    cmd->begin();
    euler_step(*cmd, a, b, 2.f, 100);
    cmd->end();
    s.ctx.run(*cmd);
    CHECK(s.ctx.descriptor_set_count() == before + 1);
    CHECK(read_buffer(s.ctx, a, 100) == std::vector<float>(100, 3.f));
  }
  CHECK(s.ctx.descriptor_set_count() == before);
}
