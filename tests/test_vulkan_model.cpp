// The whole model on the Vulkan backend (runtime/vulkan_graph.h): golden parity for both head
// types, the per-segment CPU fallback, F16 weights, the scheduler's ladder unchanged, no heap
// allocation per step, the backend choice rules, and traced steps with the device's dispatches. Validation layer on (testing.h context).
#include <doctest/doctest.h>

#include <fstream>
#include <map>
#include <nlohmann/json.hpp>

#include "tests/scripted_policy.h"
#include "tests/vulkan_testing.h"
#include "runtime/vulkan_graph.h"
#include "scheduler/factory.h"
#include "scheduler/scheduled_policy.h"
#include "tests/golden_check.h"
#include "tests/head_reuse_check.h"
#include "tests/safety_helpers.h"
#include "tests/state_since_vision_check.h"
#include "eval/alloc_counter.h"
#include "eval/trace.h"

using namespace evla;
using namespace evla::vk::testing;

namespace {

PolicyOptions on_vulkan(const std::string& cpu_segments = "", bool f16 = false) {
  PolicyOptions o;
  o.threads = 2;
  o.backend = "vulkan";
  o.vulkan_context = &context();
  o.vulkan_cpu_segments = cpu_segments;
  o.vulkan_f16 = f16;
  return o;
}

// One step from the golden observation and noise; the un-normalised chunk.
std::vector<float> golden_chunk(const char* name, const PolicyOptions& opt) {
  auto p = Policy::load(test::data_path(name), opt);
  eval::OwnedObservation obs = eval::load_observation(test::data_path(name) + "/io.safetensors");
  p->reset(5);
  ActionChunk chunk = p->make_chunk();
  p->step(obs.view(), chunk);
  return chunk.data;
}

}  // namespace

EVLA_VK_TEST("vulkan: whole model, golden flow_dit and ddim_dit match the PyTorch float64 reference") {
  Scope s;
  // The same 1e-5 relative error per segment as the CPU (tests/test_model_golden.cpp).
  const double flow = test::check_golden("golden_flow", "", "", on_vulkan());
  const double ddim = test::check_golden("golden_ddim", "", "", on_vulkan());
  const double last = test::check_golden("golden_ddim_last", "", "", on_vulkan());  // head.pool last
  MESSAGE("vulkan golden: worst relative error flow_dit " << flow << ", ddim_dit " << ddim << ", last-token " << last);
}

EVLA_VK_TEST("vulkan: the trained tiny-gr00t agrees with PyTorch float64 on the device too") {
  Scope s;
  test::check_golden("agreement_tiny_gr00t", test::source_dir() + "/models/tiny-gr00t",
                     test::data_path("agreement_tiny_gr00t/io.safetensors"), on_vulkan());
}

EVLA_VK_TEST("vulkan: segment groups kept on the CPU give the all-device chunk (per-segment fallback)") {
  Scope s;
  for (const char* model : {"golden_flow", "golden_ddim", "golden_ddim_last"}) {
    const std::vector<float> device = golden_chunk(model, on_vulkan());
    PolicyOptions cpu;
    cpu.threads = 2;
    const std::vector<float> host = golden_chunk(model, cpu);
    CHECK(test::rel_error(device.data(), host.data(), host.size()) < 1e-5);
    for (const char* groups : {"vision", "llm", "head", "vision,head", "vision,llm,head"}) {
      INFO(std::string(model) << " with " << groups << " on the CPU");
      auto p = Policy::load(test::data_path(model), on_vulkan(groups));
      CHECK(p->backend_log().find("run on the CPU") != std::string::npos);
      const std::vector<float> mixed = golden_chunk(model, on_vulkan(groups));
      CHECK(test::rel_error(mixed.data(), device.data(), device.size()) < 1e-5);
      CHECK(mixed != device);  // some segment really moved: the result is not bit-identical
    }
  }
  CHECK_THROWS_WITH_AS(Policy::load(test::data_path("golden_flow"), on_vulkan("vision,decoder")),
                       doctest::Contains("'decoder' is not one of vision, llm, head"), Error);
}

EVLA_VK_TEST("vulkan: F16 weights (F32 arithmetic) stay within F16 rounding of the reference") {
  Scope s;
  if (!context().device().storage_16bit) {
    MESSAGE("SKIPPED vulkan F16 weights: the device has no 16-bit storage");
    return;
  }
  // F16 keeps 11 significant bits (relative rounding 2^-11 = 4.9e-4 per weight); through the
  // layers the outputs move by a few times that, never 1e-2.
  const double flow = test::check_golden("golden_flow", "", "", on_vulkan("", true), 1e-2);
  const double ddim = test::check_golden("golden_ddim", "", "", on_vulkan("", true), 1e-2);
  MESSAGE("vulkan F16 weights: worst relative error flow_dit " << flow << ", ddim_dit " << ddim);
  CHECK(flow > 1e-5);  // the weights really were F16 (an F32 run is below 1e-5)
}

namespace {

// One model and level-1 form of the ladder parity test below. A function of its own: the test's
// frame stays small (GCC 12 ASan with detect_stack_use_after_return crashed once, intermittently,
// on a zmm store into the fake stack frame of the one big test function).
__attribute__((noinline)) void check_ladder_parity(const char* model, sched::Level1Form form) {
  const std::string what = std::string(model) + (form == sched::Level1Form::PlainReuse      ? ", level 1 plain"
                                                 : form == sched::Level1Form::FirstCamera ? ", level 1 camera"
                                                                                          : ", level 1 residual");
  INFO(what);
  sched::LadderOptions lopt;
  lopt.level1 = form;
  if (form == sched::Level1Form::FirstCamera) lopt.probe = sched::ProbeMode::LastProbe;  // its requirement
  eval::OwnedObservation obs = eval::load_observation(test::data_path(model) + "/io.safetensors");
  PolicyOptions cpu;
  cpu.threads = 2;
  std::unique_ptr<Policy> pols[2] = {Policy::load(test::data_path(model), cpu),
                                     Policy::load(test::data_path(model), on_vulkan())};
  test::ScriptedPolicy scripts[2];
  std::vector<std::unique_ptr<sched::ScheduledPolicy>> runs;
  for (int b = 0; b < 2; ++b) {
    scripts[b].script = {{0, 0}, {1, 0}, {0, 1}, {0, 2}, {3, 0}, {3, 1}, {0, 0}, {4, 2}};
    runs.push_back(std::make_unique<sched::ScheduledPolicy>(*pols[b], scripts[b], lopt));
    runs[b]->reset(3, 100);
  }
  CHECK_FALSE(runs[0]->ladder().probe_on_device());
  CHECK(runs[1]->ladder().probe_on_device());  // CKA where the model runs
  CHECK_FALSE(runs[0]->ladder().caches_on_device());
  CHECK(runs[1]->ladder().caches_on_device());  // h1, u, deltas in device memory
  double rho_min = 1;
  for (size_t i = 0; i < scripts[0].script.size(); ++i) {
    obs.state[0] += 0.02f;  // a moving robot, so reuse is not exact
    for (size_t p = 0; p < obs.pixels[0].size(); p += 7) obs.pixels[0][p] += uint8_t(3 + i);  // a changing scene
    ActionChunk c[2] = {pols[0]->make_chunk(), pols[1]->make_chunk()};
    std::string pattern[2];
    for (int b = 0; b < 2; ++b) {
      runs[b]->step(obs.view(), c[b]);
      for (const auto& st : pols[b]->model().last_stats()) pattern[b] += st.skipped ? 's' : 'R';
    }
    INFO("step " << i << ": cpu " << pattern[0] << ", vulkan " << pattern[1]);
    CHECK(pattern[0] == pattern[1]);
    CHECK(test::rel_error(c[1].data.data(), c[0].data.data(), c[0].data.size()) < 1e-5);
    double flops[2] = {0, 0};
    for (int b = 0; b < 2; ++b)
      for (const auto& st : pols[b]->model().last_stats()) flops[b] += st.flops;
    CHECK(flops[0] == flops[1]);  // the same work, first-camera rows included
    const float rho_cpu = runs[0]->record().xi.rho, rho_vk = runs[1]->record().xi.rho;
    CHECK(std::isnan(rho_cpu) == std::isnan(rho_vk));  // last-probe measures only where layer 0 runs
    if (std::isnan(rho_cpu)) continue;
    CHECK(std::fabs(rho_cpu - rho_vk) < 1e-5);
    rho_min = std::min(rho_min, double(rho_cpu));
  }
  MESSAGE(std::string(model) << ": lowest rho " << rho_min);
  CHECK(rho_min < 0.999);  // the probe saw a different scene (the check above is not 1 == 1)
}

}  // namespace

EVLA_VK_TEST("vulkan: the scheduler's ladder on device caches: same skips, same chunks, same rho as the CPU") {
  Scope s;
  for (const char* model : {"golden_flow", "golden_ddim"})
    for (sched::Level1Form form : {sched::Level1Form::ResidualDelta, sched::Level1Form::PlainReuse})
      check_ladder_parity(model, form);
  check_ladder_parity("golden_flow", sched::Level1Form::FirstCamera);  // two cameras
}

EVLA_VK_TEST("vulkan: aligned head reuse on the device caches moves the deltas and x^0 like the CPU") {
  Scope s;
  for (const char* model : {"golden_flow", "golden_ddim"}) {
    INFO(model);
    auto p = Policy::load(test::data_path(model), on_vulkan());
    eval::OwnedObservation obs = eval::load_observation(test::data_path(model) + "/io.safetensors");
    REQUIRE(p->model().device() != nullptr);
    // The LLM and the head run on the device, so every ladder built on it keeps its caches there.
    REQUIRE(p->model().device()->runs(SegmentId{SegmentKind::LlmLayer, 0}));
    REQUIRE(p->model().device()->runs(SegmentId{SegmentKind::HeadStep, 0}));
    for (int shift : {0, 3}) test::check_head_reuse_form(*p, obs, shift);
    test::check_within_call_head_reuse(*p, obs);  // the device's apply_first_delta
    // And the same chunks as the CPU ladder over a changing scene (the host-written x^0 tail
    // reaches the device's head_step(0)).
    PolicyOptions cpu;
    cpu.threads = 2;
    auto c = Policy::load(test::data_path(model), cpu);
    test::HeadReuseScript sv, sc;
    sv.script = sc.script = {{0, 0}, {0, 2}, {0, 1}, {2, 2}, {0, 0}, {0, 1}};
    sched::LadderOptions opt;
    opt.head_shift = 3;
    sched::ScheduledPolicy on_dev(*p, sv, opt), on_cpu(*c, sc, opt);
    ActionChunk a = p->make_chunk(), b = c->make_chunk();
    on_dev.reset(9, 100);
    on_cpu.reset(9, 100);
    for (size_t i = 0; i < sv.script.size(); ++i) {
      obs.state[0] += 0.02f;
      on_dev.step(obs.view(), a);
      on_cpu.step(obs.view(), b);
      INFO("call " << i);
      CHECK(test::rel_error(a.data.data(), b.data.data(), a.data.size()) < 1e-5);
    }
  }
}

EVLA_VK_TEST("vulkan: no heap allocation by the runtime in 25 steps after warm-up, both head types") {
  Scope s;
  if (!diag::alloc_counting_available()) {
    MESSAGE("SKIPPED vulkan zero allocations: malloc counting is unavailable under sanitizers");
    return;
  }
  // The stepping thread's allocations outside driver calls (eval/alloc_counter.h): lavapipe
  // itself allocates inside vkQueueSubmit and on its worker threads, reported, not counted.
  // 25 steps, not the CPU test's 100: a step on lavapipe under the validation layer is slow
  // (docs/VULKAN.md, "Tests").
  for (const char* name : {"golden_flow", "golden_ddim"}) {
    auto p = Policy::load(test::data_path(name), on_vulkan());
    eval::OwnedObservation obs = eval::load_observation(test::data_path(name) + "/io.safetensors");
    ActionChunk chunk = p->make_chunk();
    const Observation o = obs.view();
    p->step(o, chunk);
    p->step(o, chunk);
    const uint64_t before = diag::thread_alloc_count(), driver = diag::thread_driver_alloc_count();
    for (int i = 0; i < 25; ++i) {
      obs.state[0] += 0.01f;
      p->step(o, chunk);
    }
    const uint64_t allocs = diag::thread_alloc_count() - before;
    MESSAGE(std::string(name) << ": " << allocs << " runtime allocations in 25 Vulkan steps; the driver made "
                 << diag::thread_driver_alloc_count() - driver << " inside its calls on this thread");
    CHECK(allocs == 0);
  }
  // The counter sees this thread's allocations (the check above could fail).
  const uint64_t before = diag::thread_alloc_count();
  void* (*volatile m)(size_t) = std::malloc;
  std::free(m(32));
  CHECK(diag::thread_alloc_count() - before == 1);
}

EVLA_VK_TEST("vulkan: backend rules: auto keeps a CPU-type device off, vulkan names a bad device") {
  Scope s;
  PolicyOptions o;
  o.backend = "auto";
  auto p = Policy::load(test::data_path("golden_flow"), o);
  if (context().device().type == VK_PHYSICAL_DEVICE_TYPE_CPU) {
    CHECK(p->backend_name() == "cpu");
    CHECK(p->backend_log().find("is a CPU device") != std::string::npos);
  } else {
    CHECK(p->backend_name().rfind("vulkan", 0) == 0);
  }
  PolicyOptions bad;
  bad.backend = "vulkan";
  bad.vulkan_device = 99;
  CHECK_THROWS_WITH_AS(Policy::load(test::data_path("golden_flow"), bad),
                       doctest::Contains("device 99 is not usable"), vk::VulkanError);
  auto v = Policy::load(test::data_path("golden_ddim"), on_vulkan());
  CHECK(v->backend_name() == "vulkan (" + context().device().name + ")");
  CHECK(v->backend_log().empty());
}

EVLA_VK_TEST("vulkan: out of device memory or a failing pipeline at load: auto takes the CPU, vulkan says why") {
  Scope s;
  PolicyOptions cpu;
  cpu.threads = 2;
  const std::vector<float> host = golden_chunk("golden_flow", cpu);
  for (const char* fault : {"pool", "pipeline"}) {
    INFO("EVLA_VULKAN_FAULT=" << std::string(fault));
    ::setenv("EVLA_VULKAN_FAULT", fault, 1);
    PolicyOptions o;
    o.threads = 2;
    o.backend = "auto";
    o.vulkan_device = 0;  // an explicit device: auto would take it, even lavapipe
    auto p = Policy::load(test::data_path("golden_flow"), o);
    CHECK(p->backend_name() == "cpu");
    CHECK(p->backend_log().find("backend auto: using the CPU") != std::string::npos);
    CHECK(p->backend_log().find("injected") != std::string::npos);
    const std::vector<float> got = golden_chunk("golden_flow", o);
    CHECK(got == host);  // really the CPU path, model reloaded intact
    o.backend = "vulkan";
    const char* want = std::string(fault) == "pool" ? "vkAllocateMemory failed" : "vkCreateComputePipelines failed";
    CHECK_THROWS_WITH_AS(Policy::load(test::data_path("golden_flow"), o), doctest::Contains(want), vk::VulkanError);
    ::unsetenv("EVLA_VULKAN_FAULT");
  }
}

EVLA_VK_TEST("vulkan: a NaN hidden state is found on the device; the step runs at full compute and is counted") {
  Scope s;
  auto p = Policy::load(test::data_path("golden_flow"), on_vulkan());
  {
    test::Level1Policy reuse;
    sched::ComputeLadder probe(p->model(), reuse);
    REQUIRE(probe.caches_on_device());  // the finiteness checks run on the device
  }
  test::check_nan_forces_full(*p);
}

EVLA_VK_TEST("vulkan: a traced step has the device's dispatches inside their segments (timestamps)") {
  vk::ContextOptions co = test_options(1ull << 20, vk::ContextOptions{}.staging_bytes);
  co.timestamps = true;
  vk::Context ctx(co);
  if (!ctx.timestamps()) {
    MESSAGE("SKIPPED: the device has no timestamps on its compute queue");
    return;
  }
  PolicyOptions opt = on_vulkan();
  opt.vulkan_context = &ctx;
  auto p = Policy::load(test::data_path("golden_flow"), opt);
  eval::OwnedObservation obs = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  test::TempDir dir("vktrace");
  const std::string path = dir.str("trace.json");
  {
    eval::TraceWriter tw(path, "test");
    eval::time_steps_traced(*p, nullptr, obs, 2, 1, &tw);
    tw.close();
  }
  std::ifstream f(path);
  const nlohmann::json j = nlohmann::json::parse(f);
  struct Span { double t0, t1; };
  std::map<int, std::vector<Span>> segs;
  std::vector<nlohmann::json> dispatches;
  for (const auto& e : j["traceEvents"]) {
    if (e["ph"] != "X") continue;
    if (e["cat"] == "segment") segs[e["args"]["step"]].push_back({e["ts"], e["ts"].get<double>() + e["dur"].get<double>()});
    if (e["cat"] == "kernel") dispatches.push_back(e);
  }
  REQUIRE(dispatches.size() > 20);
  for (const auto& e : dispatches) {
    CHECK(e["args"]["device"] == true);
    CHECK(e["args"].contains("grid"));
    const double t0 = e["ts"], t1 = t0 + e["dur"].get<double>();
    bool inside = false;
    for (const Span& s : segs[e["args"]["step"]]) inside |= t0 >= s.t0 - 0.01 && t1 <= s.t1 + 0.01;
    CHECK_MESSAGE(inside, e["name"] << " at " << t0 << " us lies in no segment");
  }
  // Recording the dispatches allocates nothing on the stepping thread either (driver calls aside).
  if (diag::alloc_counting_available()) {
    KernelProfile profile(4096);
    ScopedKernelProfile installed(&profile);
    ActionChunk chunk = p->make_chunk();
    p->step(obs.view(), chunk);
    profile.clear();
    const uint64_t before = diag::thread_alloc_count();
    p->step(obs.view(), chunk);
    CHECK(diag::thread_alloc_count() - before == 0);
    CHECK(profile.events().size() > 20);
  }
  CHECK(ctx.validation_message_count() == 0);
}

EVLA_VK_TEST("vulkan: head.state_since_vision feeds the head the change since the frames as the CPU does") {
  Scope s;
  for (const char* golden : {"golden_flow", "golden_ddim"}) {
    INFO(std::string(golden));
    test::TempDir d("vk-since-vision");
    test::write_since_vision_pair(golden, d.str("flag"), d.str("plain"), 21);
    PolicyOptions cpu;
    cpu.threads = 2;
    auto host = Policy::load(d.str("flag"), cpu);
    auto device = Policy::load(d.str("flag"), on_vulkan());
    auto plain = Policy::load(d.str("plain"), on_vulkan());
    const auto h = test::run_since_vision_steps(*host, true);
    const auto v = test::run_since_vision_steps(*device, true);  // checks the device's input too
    const auto p = test::run_since_vision_steps(*plain, false);
    // On the device as on the CPU: fresh frames add nothing, reused ones reach the head.
    CHECK(test::rel_error(v[0].data(), p[0].data(), p[0].size()) < 1e-6);
    CHECK(test::rel_error(v[2].data(), p[2].data(), p[2].size()) < 1e-6);
    CHECK(test::rel_error(v[1].data(), p[1].data(), p[1].size()) > 1e-3);
    // Random weights on a synthetic observation: ddim_dit's ten steps amplify the device's
    // rounding to about 1e-5 of the CPU's already at the fresh step (flow_dit: 1e-7).
    for (size_t t = 0; t < h.size(); ++t) {
      INFO("step " << t);
      const double e = test::rel_error(v[t].data(), h[t].data(), h[t].size());
      CHECK(e < 1e-4);
      MESSAGE(std::string(golden) << " step " << t << ": device vs CPU " << e);
    }
  }
}

EVLA_VK_TEST("vulkan: a first-camera level-1 step is a full run on the cached camera-0 frame, without allocating") {
  Scope s;
  auto p = Policy::load(test::data_path("golden_flow"), on_vulkan());
  REQUIRE(p->model().config().image.cameras == 2);
  auto* graph = dynamic_cast<VulkanGraph*>(p->model().device());
  REQUIRE(graph != nullptr);
  const size_t cmds_before = graph->command_buffers();
  sched::LadderOptions o;
  o.probe = sched::ProbeMode::LastProbe;
  o.level1 = sched::Level1Form::FirstCamera;
  test::ScriptedPolicy script;
  script.script = {{0, 0}, {1, 0}};
  sched::ScheduledPolicy sp(*p, script, o);
  // A variant of vision and of every LLM layer per token count reads the device's prefix rows.
  const auto& c = p->model().config();
  CHECK(graph->command_buffers() == cmds_before + size_t(1 + c.llm.layers * c.llm.max_text_tokens));
  CHECK(graph->memory().prefix > 0);
  eval::OwnedObservation a = eval::load_observation(test::data_path("golden_flow") + "/io.safetensors");
  eval::OwnedObservation b = a;
  for (auto& px : b.pixels)
    for (size_t i = 0; i < px.size(); i += 3) px[i] = uint8_t(px[i] + 41);
  b.state[0] += 0.05f;
  b = eval::OwnedObservation(b);
  eval::OwnedObservation mixed = b;  // camera 0 as in `a`
  mixed.pixels[0] = a.pixels[0];
  mixed = eval::OwnedObservation(mixed);
  ActionChunk got = p->make_chunk(), want = p->make_chunk();
  sp.reset(7, 100);
  sp.step(a.view(), got);
  sp.step(b.view(), got);
  REQUIRE(sp.record().decision.backbone == 1);
  CHECK(p->model().last_stats()[0].flops == doctest::Approx(p->model().segment_flops({SegmentKind::Vision, 0}) / 2));
  PolicyOptions cpu;
  cpu.threads = 2;
  auto ref = Policy::load(test::data_path("golden_flow"), cpu);
  ref->reset(7);
  ref->step(mixed.view(), want);
  CHECK(test::rel_error(got.data.data(), want.data.data(), want.data.size()) < 1e-5);
  ref->reset(7);
  ref->step(b.view(), want);
  CHECK(test::rel_error(got.data.data(), want.data.data(), want.data.size()) > 1e-3);  // camera 0 did change

  if (!diag::alloc_counting_available()) return;
  auto stride = sched::make_scheduling_policy("stride-2:l1=2");
  sched::ScheduledPolicy strided(*p, *stride, o);
  strided.reset(1, 200);
  for (int i = 0; i < 4; ++i) strided.step(a.view(), got);
  const uint64_t before = diag::thread_alloc_count();
  int level1 = 0;
  for (int i = 0; i < 12; ++i) {
    a.state[0] += 0.01f;
    strided.step(a.view(), got);
    level1 += strided.record().decision.backbone == 1;
  }
  const uint64_t allocs = diag::thread_alloc_count() - before;
  CHECK(level1 >= 2);
  CHECK(allocs == 0);
}
