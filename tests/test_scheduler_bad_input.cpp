// Bad scheduler input (docs/ROBUSTNESS.md): every malformed --scheduler spec and every bad learned
// scheduler file gets an evla::Error that names the spec or the file, never a crash.
#include <doctest/doctest.h>

#include <cmath>

#include "core/error.h"
#include "runtime/safetensors.h"
#include "scheduler/factory.h"
#include "scheduler/ladder_spec.h"
#include "scheduler/ppo/actor_critic.h"
#include "tests/test_helpers.h"

using namespace evla;

namespace {

std::string error_of(const std::string& spec) {
  try {
    sched::make_scheduling_policy(spec);
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

bool has(const std::string& s, const std::string& part) { return s.find(part) != std::string::npos; }

}  // namespace

TEST_CASE("scheduler bad input: malformed specs name themselves and the valid choices") {
  CHECK(has(error_of("gpt"), "unknown scheduler 'gpt'; expected one of: full, random[:p], stride-K"));
  CHECK(has(error_of("stride-0"), "'stride-0': stride-K needs K >= 1"));
  CHECK(has(error_of("stride-x"), "'stride-x': stride-K needs K >= 1"));
  CHECK(has(error_of("random:1.5"), "'random:1.5': p must be in [0, 1]"));
  CHECK(has(error_of("random:nan"), "'random:nan': p must be a number in [0, 1]"));
  CHECK(has(error_of("random:abc"), "'random:abc': p must be a number"));
  CHECK(has(error_of("learned"), "needs a weights file"));
  CHECK(has(error_of("force-llm-full:gpt"), "unknown scheduler 'gpt'"));
  CHECK(error_of("force-ah-full:stride-2").empty());
}

TEST_CASE("scheduler bad input: learned scheduler files are validated, naming the file") {
  test::TempDir dir("sched-bad");
  CHECK(has(error_of("learned:" + dir.str("missing.safetensors")), dir.str("missing.safetensors")));
  // A model's weights are not a scheduler.
  const std::string model = test::data_path("golden_flow") + "/model.safetensors";
  CHECK(has(error_of("learned:" + model), model + ": not a scheduler file"));
  // Wrong hidden size in the metadata: the tensors do not have the stated shape.
  sched::ActorCritic ac(16, 1);
  const std::string good = dir.str("good.safetensors");
  ac.save(good);
  CHECK(error_of("learned:" + good).empty());
  SafeTensors st = SafeTensors::open(good);
  std::vector<NamedTensor> tensors;
  for (const std::string& n : st.names()) {
    const TensorInfo& info = st.info(n);
    Tensor t = st.get(n);
    tensors.push_back({n, info.shape, std::vector<float>(t.data, t.data + t.numel())});
  }
  const std::string wrong_hidden = dir.str("hidden.safetensors");
  write_safetensors(wrong_hidden, tensors, {{"hidden", "32"}, {"features", "cka,speed,progress"}});
  const std::string e1 = error_of("learned:" + wrong_hidden);
  CHECK(has(e1, wrong_hidden));
  CHECK(has(e1, "sched.pi.0.weight"));
  const std::string bad_hidden = dir.str("hidden_text.safetensors");
  write_safetensors(bad_hidden, tensors, {{"hidden", "many"}});
  CHECK(has(error_of("learned:" + bad_hidden), "metadata 'hidden' must be 1..4096"));
  const std::string bad_features = dir.str("features.safetensors");
  write_safetensors(bad_features, tensors, {{"hidden", "16"}, {"features", "cka,colour"}});
  CHECK(has(error_of("learned:" + bad_features), "unknown feature 'colour'"));
  // A NaN weight is refused at load, not discovered as a NaN decision later.
  for (auto& t : tensors)
    if (t.name == "sched.pi.1.weight") t.data[5] = NAN;
  const std::string nan_file = dir.str("nan.safetensors");
  write_safetensors(nan_file, tensors, {{"hidden", "16"}});
  CHECK(has(error_of("learned:" + nan_file), nan_file + ": non-finite scheduler weight"));
}

TEST_CASE("scheduler bad input: --probe and --level1 values are checked, naming the option") {
  CHECK(sched::parse_probe_mode("probe-first") == sched::ProbeMode::ProbeFirst);
  CHECK(sched::parse_probe_mode("last-probe") == sched::ProbeMode::LastProbe);
  CHECK(sched::parse_level1_form("residual") == sched::Level1Form::ResidualDelta);
  CHECK(sched::parse_level1_form("plain") == sched::Level1Form::PlainReuse);
  test::check_error_mentions([] { sched::parse_probe_mode("first"); }, {"--probe", "'first'"});
  test::check_error_mentions([] { sched::parse_level1_form("delta"); }, {"--level1", "'delta'"});
}

TEST_CASE("scheduler: one LadderSpec gives every command's ladder options, derived shift included") {
  sched::LadderSpec s;
  const sched::LadderOptions d = s.options(8);  // the defaults are LadderOptions' own
  const sched::LadderOptions ref;
  CHECK(d.probe == ref.probe);
  CHECK(d.level1 == ref.level1);
  CHECK(d.max_reuse_steps == 0);
  CHECK(d.head_shift == 0);
  CHECK(!d.head_within);
  s = {"last-probe", "plain", "aligned", 5};
  const sched::LadderOptions a = s.options(3);
  CHECK(a.probe == sched::ProbeMode::LastProbe);
  CHECK(a.level1 == sched::Level1Form::PlainReuse);
  CHECK(a.max_reuse_steps == 5);
  CHECK(a.head_shift == 3);  // aligned: shifted by the executed actions per call
  CHECK(!a.head_within);
  s.head_reuse = "within";
  const sched::LadderOptions w = s.options(3);
  CHECK(w.head_shift == 0);
  CHECK(w.head_within);
  test::check_error_mentions([] { sched::LadderSpec{"first"}.options(1); }, {"--probe", "'first'"});
  test::check_error_mentions([] { sched::LadderSpec{"probe-first", "delta"}.options(1); }, {"--level1", "'delta'"});
  test::check_error_mentions([] { sched::LadderSpec{"probe-first", "residual", "shifted"}.options(1); }, {"--head-reuse", "'shifted'"});
  test::check_error_mentions([] { sched::LadderSpec{"probe-first", "residual", "aligned"}.options(0); }, {"--head-reuse aligned"});
  test::check_error_mentions([] { sched::LadderSpec{"probe-first", "residual", "fixed", -1}.options(1); }, {"--max-reuse", "-1"});
}

TEST_CASE("scheduler: threshold parameters from the spec; bad ones are named") {
  const sched::ThresholdParams d;
  const sched::ThresholdParams p = sched::parse_threshold_params("rho1=0.8,rho4=0.99,trans_fresh=3.5,grip=0.25", "t");
  CHECK(p.rho[0] == doctest::Approx(0.8));
  CHECK(p.rho[1] == d.rho[1]);
  CHECK(p.rho[3] == doctest::Approx(0.99));
  CHECK(p.trans_fresh == doctest::Approx(3.5));
  CHECK(p.grip_fresh == doctest::Approx(0.25));
  CHECK(p.trans_smooth == d.trans_smooth);
  CHECK(error_of("threshold:rho1=0.8").empty());
  CHECK(has(error_of("threshold:rho5=0.9"), "unknown threshold key 'rho5'"));
  CHECK(has(error_of("threshold:rho1"), "'rho1' must be key=number"));
  CHECK(has(error_of("threshold:rho1=0.9x"), "'rho1=0.9x' must be key=number"));
  CHECK(has(error_of("threshold:rho2=1.5"), "rho2 must be in [0, 1]"));
  CHECK(has(error_of("threshold:rho1=0.99"), "must not decrease"));
  CHECK(has(error_of("threshold:trans_fresh=inf"), "must be key=number"));
}
