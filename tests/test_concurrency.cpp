// One Policy per thread (README "Threads"): two policies stepping in two threads at the same time
// give bit-identical chunks to the same policies run one after the other. Each policy owns its
// model, arena, thread pool, scheduler and caches; nothing mutable is shared. Run under TSan in CI
// (.ci/run, stage "tsan"), which checks the claim for data races as well as for results.
#include <doctest/doctest.h>

#include <thread>

#include "runtime/policy.h"
#include "scheduler/factory.h"
#include "scheduler/scheduled_policy.h"
#include "tests/test_helpers.h"
#include "eval/model_source.h"

using namespace evla;

namespace {

// A deterministic 24-step episode of one model with the threshold scheduler: the image drifts and
// the state moves, so the ladder takes several levels. Returns every chunk, concatenated.
std::vector<float> run_episode(const std::string& model, int threads, uint64_t seed) {
  PolicyOptions po;
  po.threads = threads;
  auto p = Policy::load(test::data_path(model), po);
  auto sched = sched::make_scheduling_policy("threshold");
  sched::ScheduledPolicy sp(*p, *sched);
  eval::OwnedObservation obs = eval::load_observation(test::data_path(model) + "/io.safetensors");
  ActionChunk chunk = p->make_chunk();
  std::vector<float> all;
  sp.reset(seed, 24);
  for (int t = 0; t < 24; ++t) {
    if (t % 6 == 5)
      for (size_t i = 0; i < obs.pixels[0].size(); i += 7) obs.pixels[0][i] = uint8_t(obs.pixels[0][i] + 9);
    obs.state[0] += 0.004f * float(t % 4);
    sp.step(obs.view(), chunk);
    all.insert(all.end(), chunk.data.begin(), chunk.data.end());
  }
  return all;
}

}  // namespace

TEST_CASE("concurrency: two policies in two threads match one thread, bit for bit") {
  for (int threads : {1, 2}) {
    INFO("threads per policy: " << threads);
    const std::vector<float> ref_a = run_episode("golden_flow", threads, 11);
    const std::vector<float> ref_b = run_episode("golden_ddim", threads, 12);
    const std::vector<float> ref_c = run_episode("golden_flow", threads, 13);
    std::vector<float> a, b, c;
    std::thread ta([&] { a = run_episode("golden_flow", threads, 11); });
    std::thread tb([&] { b = run_episode("golden_ddim", threads, 12); });
    std::thread tc([&] { c = run_episode("golden_flow", threads, 13); });  // same model as ta, other seed
    ta.join();
    tb.join();
    tc.join();
    REQUIRE(a.size() == ref_a.size());
    CHECK(a == ref_a);
    CHECK(b == ref_b);
    CHECK(c == ref_c);
    CHECK(a != c);  // the seeds matter, so equality above is not vacuous
  }
}
