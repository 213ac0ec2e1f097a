// Hostile input (docs/ROBUSTNESS.md "Hostile input"): crafted files, attributes and
// flags that once crashed, hung or grew memory without bound. Every case expects an evla::Error
// (sim::SimError for recordings) naming the file, field or attribute, and nothing else.
#include <doctest/doctest.h>

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <future>
#include <limits>
#include <list>
#include <nlohmann/json.hpp>
#include <string>
#include <thread>
#include <tuple>
#include <vector>

#include "kernels/cpu/op_registry.h"
#include "core/checked_input.h"
#include "runtime/checksum.h"
#include "runtime/config.h"
#include "core/error.h"
#include "core/output_file.h"
#include "runtime/policy.h"
#include "runtime/random_model.h"
#include "runtime/safetensors.h"
#include "core/thread_pool.h"
#include "runtime/tokenizer.h"
#include "scheduler/factory.h"
#include "scheduler/ppo/maskable_ppo.h"
#include "sim/action_ensemble.h"
#include "sim/batch.h"
#include "sim/episode_reader.h"
#include "sim/record.h"
#include "sim/runner.h"
#include "sim/types.h"
#include "test_helpers.h"
#include "runtime/weights.h"
#include "tools/evla/backend_args.h"
#include "tools/evla/checked_options.h"
#include "eval/model_source.h"

#if EVLA_HAVE_VULKAN
#include "kernels/vulkan/context.h"
#endif

#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define EVLA_TEST_SANITIZED 1
#endif
#if defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer)
#define EVLA_TEST_SANITIZED 1
#endif
#if __has_feature(thread_sanitizer)
#define EVLA_TEST_TSAN 1
#endif
#endif
#if defined(__SANITIZE_THREAD__)
#define EVLA_TEST_TSAN 1
#endif

using namespace evla;

namespace {

// The message of the evla::Error that fn throws; fails the check on no error or another type.
template <class Fn>
std::string error_of(Fn&& fn) {
  try {
    fn();
  } catch (const Error& e) {
    return e.what();
  } catch (const std::exception& e) {
    FAIL_CHECK("expected evla::Error, got another exception: " << e.what());
    return "";
  }
  FAIL_CHECK("expected an evla::Error, nothing was thrown");
  return "";
}

bool has(const std::string& s, const std::string& part) { return s.find(part) != std::string::npos; }

std::string le64(uint64_t n) {
  std::string s(8, '\0');
  for (int i = 0; i < 8; ++i) s[i] = static_cast<char>((n >> (8 * i)) & 0xff);
  return s;
}
std::string st_file(const std::string& header, const std::string& data = "") {
  return le64(header.size()) + header + data;
}
void write_bytes(const std::string& path, const std::string& bytes) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}
SafeTensors st_from(const std::string& bytes, const std::string& src) {
  return SafeTensors::from_bytes(reinterpret_cast<const uint8_t*>(bytes.data()), bytes.size(), src);
}

std::string nested(const std::string& open, const std::string& close, int depth, const std::string& inner) {
  std::string s;
  s.reserve((open.size() + close.size()) * depth + inner.size());
  for (int i = 0; i < depth; ++i) s += open;
  s += inner;
  for (int i = 0; i < depth; ++i) s += close;
  return s;
}

const char* kValidConfig = R"({
  "format": "evla-vla-1", "name": "tiny",
  "image": {"height": 16, "width": 16, "cameras": 1},
  "vision": {"patch": 8, "width": 32, "layers": 1, "heads": 2, "mlp": 64, "eps": 1e-6},
  "llm": {"width": 32, "layers": 2, "heads": 2, "kv_heads": 1, "head_dim": 16, "mlp": 64,
          "rope_theta": 10000, "eps": 1e-6, "max_text_tokens": 4},
  "head": {"type": "flow_dit", "width": 32, "layers": 1, "heads": 2, "mlp": 64, "eps": 1e-6,
           "steps": 2, "horizon": 4, "action_dim": 7, "state_dim": 8}
})";

// The valid config with the JSON text at `pointer` replaced by `raw` (raw text, not a value, so
// that it can be nested deeper than nlohmann itself would build in a test).
std::string config_with_raw(const std::string& pointer, const std::string& raw) {
  nlohmann::json j = nlohmann::json::parse(kValidConfig);
  j[nlohmann::json::json_pointer(pointer)] = "@@RAW@@";
  std::string s = j.dump();
  s.replace(s.find("\"@@RAW@@\""), 9, raw);
  return s;
}

// Peak resident memory growth (bytes) of fn, run in a forked child whose peak is reset first
// (/proc/self/clear_refs), so the parent's earlier peak does not hide it; -1 when it cannot be
// measured. The child must not throw.
template <class Fn>
long long peak_rss_growth(Fn&& fn) {
  int fds[2];
  if (pipe(fds) != 0) return -1;
  const pid_t pid = fork();
  if (pid == 0) {
    close(fds[0]);
    auto hwm = [] {
      std::ifstream f("/proc/self/status");
      std::string line;
      while (std::getline(f, line))
        if (line.rfind("VmHWM:", 0) == 0) return std::stoll(line.substr(6)) * 1024;
      return -1LL;
    };
    auto rss = [] {
      std::ifstream f("/proc/self/status");
      std::string line;
      while (std::getline(f, line))
        if (line.rfind("VmRSS:", 0) == 0) return std::stoll(line.substr(6)) * 1024;
      return -1LL;
    };
    long long r = -1;
    {
      std::ofstream c("/proc/self/clear_refs");
      c << "5";  // resets VmHWM to the current RSS
    }
    // After the reset the peak is the current size; a peak far above it means no reset.
    const long long now = rss(), before = hwm();
    if (now >= 0 && before >= 0 && before <= now + (16 << 20)) {
      fn();
      r = hwm() - before;
    }
    if (write(fds[1], &r, sizeof(r)) != sizeof(r)) _exit(2);
    _exit(0);
  }
  close(fds[1]);
  long long r = -1;
  if (read(fds[0], &r, sizeof(r)) != sizeof(r)) r = -1;
  close(fds[0]);
  int status = 0;
  waitpid(pid, &status, 0);
  return r;
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Class 1: deep nesting (once a stack overflow in json::dump on an error path).

TEST_CASE("hostile input: deep JSON nesting in a config is refused naming the file, at every depth and field") {
  for (int depth : {65, 1000, 100000}) {
    for (const char* ptr : {"/name", "/format", "/image", "/llm/width", "/head/type", "/normalization"}) {
      for (const auto& [open, close] : {std::pair{"[", "]"}, std::pair{"{\"a\":", "}"}}) {
        INFO("depth " << depth << " at " << ptr << " with " << open);
        const std::string msg = error_of([&] { parse_config(config_with_raw(ptr, nested(open, close, depth, "1")), "deep.json"); });
        CHECK(has(msg, "deep.json"));
        CHECK(has(msg, "nested deeper than 64"));
        CHECK(msg.size() < 400);
      }
    }
  }
  // The top level itself, and an unterminated nest (the scan refuses it before the parser).
  CHECK(has(error_of([] { parse_config(nested("[", "]", 200000, ""), "top.json"); }), "nested deeper than 64"));
  CHECK(has(error_of([] { parse_config(std::string(300000, '['), "open.json"); }), "open.json: JSON nested deeper"));
  // Brackets inside strings do not count; 63 levels inside a field are a type error, not a depth error.
  const std::string in_string = config_with_raw("/name", "\"" + std::string(1000, '[') + "\"");
  CHECK(parse_config(in_string, "s.json").name == std::string(1000, '['));
  const std::string shallow = error_of([] { parse_config(config_with_raw("/name", nested("[", "]", 63, "1")), "shallow.json"); });
  CHECK(has(shallow, "name: expected a string"));
  CHECK(!has(shallow, "nested deeper"));
}

TEST_CASE("hostile input: deep JSON nesting in safetensors headers is refused (weights, observation, scheduler, run-op input)") {
  test::TempDir td("hostile-deep");
  const std::vector<std::string> headers = {
      R"({"t":{"dtype":"F32","shape":)" + nested("[", "]", 100000, "1") + R"(,"data_offsets":[0,4]}})",
      R"({"t":{"dtype":"F32","shape":[1],"data_offsets":)" + nested("[", "]", 5000, "0") + "}}",
      R"({"__metadata__":)" + nested("{\"k\":", "}", 70, "\"v\"") + "}",
      R"({"t":)" + nested("[", "]", 65, "") + "}",
      nested("[", "]", 100000, ""),
  };
  for (size_t i = 0; i < headers.size(); ++i) {
    INFO("header " << i);
    const std::string bytes = st_file(headers[i], std::string(4, '\0'));
    const std::string m1 = error_of([&] { st_from(bytes, "mem.safetensors"); });
    CHECK(has(m1, "mem.safetensors: header: JSON nested deeper than 64"));
    const std::string path = td.str("deep" + std::to_string(i) + ".safetensors");
    write_bytes(path, bytes);
    CHECK(has(error_of([&] { SafeTensors::open(path); }), path));
    // The same file as an observation (evla step --observation), a scheduler and a run-op input.
    CHECK(has(error_of([&] { eval::load_observation(path); }), "nested deeper than 64"));
    CHECK(has(error_of([&] { sched::make_scheduling_policy("learned:" + path); }), "nested deeper than 64"));
    CHECK(has(error_of([&] { SafeTensors::open(path); }), "nested deeper than 64"));
  }
}

TEST_CASE("hostile input: deep JSON nesting in a recording's episode.json is a SimError naming the file") {
  for (int depth : {65, 100000}) {
    for (const std::string& text : {nested("[", "]", depth, ""), "{\"task\":" + nested("{\"a\":", "}", depth, "1") + "}"}) {
      sim::EpisodeFiles files;
      files["episode.json"] = std::vector<uint8_t>(text.begin(), text.end());
      try {
        sim::parse_episode(files, "rec");
        FAIL_CHECK("accepted");
      } catch (const sim::SimError& e) {
        CHECK(has(e.what(), "episode.json"));
        CHECK(has(e.what(), "nested deeper than 64"));
      }
    }
  }
}

TEST_CASE("hostile input: error messages carry bounded, printable excerpts of the input") {
  const std::string huge(1 << 20, 'x');
  const std::string ansi = "\x1b[31mred\x1b[0m";
  // Config: a huge string, a huge key, a huge array value, an escape sequence.
  for (const std::string& text :
       {config_with_raw("/format", "\"" + huge + "\""), config_with_raw("/image/" + huge, "1"),
        config_with_raw("/name", "[" + std::string(200000, '1') + "]"),
        config_with_raw("/head/type", "\"" + ansi + "\""), config_with_raw("/llm/" + ansi, "1"),
        std::string(kValidConfig) + huge}) {
    const std::string msg = error_of([&] { parse_config(text, "big.json"); });
    CHECK(has(msg, "big.json"));
    CHECK(msg.size() < 1200);
    CHECK(!has(msg, "\x1b"));
  }
  // Safetensors: a huge tensor name, a huge dtype, a shape with a million dimensions, escapes.
  std::string dims = "[";
  for (int i = 0; i < 1000000; ++i) dims += i ? ",-1" : "-1";
  dims += "]";
  for (const std::string& header :
       {R"({")" + huge + R"(":{"dtype":"F64","shape":[1],"data_offsets":[0,8]}})",
        R"({"t":{"dtype":")" + huge + R"(","shape":[1],"data_offsets":[0,8]}})",
        R"({"t":{"dtype":"F32","shape":)" + dims + R"(,"data_offsets":[0,8]}})",
        R"({"t":{"dtype":"F32","shape":[1.5],"data_offsets":[0,8]},"pad":")" + huge + R"("})",
        R"({"t)" + std::string("\\u001b[2J") + R"(":{"dtype":"X","shape":[1],"data_offsets":[0,8]}})",
        R"({"t":{"dtype":"F32","shape":[1],"data_offsets":[0,8]}, "x": tru)" + huge + "}"}) {
    const std::string msg = error_of([&] { st_from(st_file(header, std::string(8, '\0')), "big.safetensors"); });
    CHECK(has(msg, "big.safetensors"));
    CHECK(msg.size() < 1200);
    CHECK(!has(msg, "\x1b"));
  }
  // Scheduler specs.
  const std::string msg = error_of([&] { sched::make_scheduling_policy(huge + ansi); });
  CHECK(msg.size() < 1200);
  CHECK(!has(msg, "\x1b"));
  CHECK(excerpt(ansi) == "\\x1b[31mred\\x1b[0m");
  // A config name with a control character is refused (it is printed and names a folder).
  for (const char* name : {"\x1b[2Jtiny", "a\nb", "tab\there", "del\x7f"}) {
    nlohmann::json j = nlohmann::json::parse(kValidConfig);
    j["name"] = name;
    const std::string m = error_of([&] { parse_config(j.dump(), "n.json"); });
    CHECK(has(m, "n.json: name:"));
    CHECK(has(m, "control character"));
    CHECK(!has(m, "\x1b"));
  }
  CHECK(excerpt(huge, 10) == "xxxxxxxxxx... (1048576 bytes)");
}

// ---------------------------------------------------------------------------------------------
// Class 2: quadratic memory on nested objects (the duplicate-key check copied the path per level).

TEST_CASE("hostile input: nested objects with long keys parse in memory linear in the input") {
  // 60 levels (under the depth limit), keys of 256 KiB: 15 MiB of text. Copying the dotted path
  // at every level held 60 * 61 / 2 keys = 470 MiB.
  const std::string key(256 * 1024, 'k');
  std::string text;
  for (int i = 0; i < 60; ++i) text += "{\"" + key + std::to_string(i) + "\":";
  text += "1";
  for (int i = 0; i < 60; ++i) text += "}";
  for (bool duplicate : {false, true}) {
    INFO("duplicate key at the bottom: " << duplicate);
    std::string t = text;
    if (duplicate) t.insert(t.size() - 60, ",\"" + key + "59\":2");
    const long long growth = peak_rss_growth([&] {
      try {
        parse_config(t, "nest.json");
      } catch (const Error&) {
      }
    });
#ifdef EVLA_TEST_TSAN
    // ThreadSanitizer's shadow memory is resident too (several bytes per byte): no bound here.
    MESSAGE("peak RSS growth under ThreadSanitizer: " << growth << " bytes (not checked)");
#else
    if (growth < 0) {
      MESSAGE("peak RSS cannot be measured here (no /proc/self/clear_refs)");
    } else {
      CHECK(growth < 200ll * 1024 * 1024);
    }
#endif
    const std::string msg = error_of([&] { parse_config(t, "nest.json"); });
    CHECK(has(msg, "nest.json"));
    CHECK(has(msg, duplicate ? "key appears twice" : "unknown key"));
    CHECK(msg.size() < 1200);
  }
}

// ---------------------------------------------------------------------------------------------
// Class 3: one checked number parser for attributes, specs and flags.

TEST_CASE("hostile input: the checked number parser takes whole decimal strings in range only") {
  int64_t i = 0;
  double d = 0;
  for (const char* bad : {"", " 1", "1 ", "+1", "0x10", "1e3", "64abc", "1.0", "--1", "9223372036854775808",
                          "-9223372036854775809", "4294967298x", "\xef\xbc\x91"})
    CHECK_MESSAGE(!try_parse_int(bad, i), bad);
  CHECK(try_parse_int("-9223372036854775808", i));
  CHECK(i == std::numeric_limits<int64_t>::min());
  CHECK(try_parse_int("010", i));
  CHECK(i == 10);
  for (const char* bad : {"", "nan", "inf", "-inf", "1e400", "0x1p3", "0.5abc", " 0.5", "0.5 ", "+0.5", "1,5", "."})
    CHECK_MESSAGE(!try_parse_float(bad, d), bad);
  CHECK(try_parse_float("-2.5e-3", d));
  CHECK(d == -2.5e-3);
  CHECK(has(error_of([] { parse_int("4294967298", "heads", 1, 65536); }), "heads: 4294967298 must be in [1, 65536]"));
  CHECK(has(error_of([] { parse_int("99999999999999999999", "n", 0, 10); }), "n: '99999999999999999999' is out of range"));
  CHECK(has(error_of([] { parse_int("7z", "--hidden", 0, 10); }), "--hidden: '7z' is not an integer"));
  CHECK(has(error_of([] { parse_float("0.5abc", "p", 0, 1); }), "p: '0.5abc' is not a finite number"));
}

TEST_CASE("hostile input: run-op attributes are parsed whole and range-checked, naming the attribute") {
  ThreadPool pool(1);
  std::list<std::vector<float>> keep;  // stable addresses
  auto tensor = [&](std::initializer_list<int64_t> shape) {
    int64_t n = 1;
    for (int64_t s : shape) n *= s;
    keep.emplace_back(static_cast<size_t>(n), 0.25f);
    return Tensor(keep.back().data(), shape);
  };
  const cpu::OpInputs qkv{{"qkv", tensor({3, 32})}};
  const cpu::OpInputs qkv_split{{"q", tensor({3, 16})}, {"k", tensor({3, 8})}, {"v", tensor({3, 8})}};
  const cpu::OpInputs rope_in{{"x", tensor({3, 16})}};
  const cpu::OpInputs norm_in{{"x", tensor({3, 16})}, {"w", tensor({16})}};
  const cpu::OpInputs ln_in{{"x", tensor({3, 16})}};
  const cpu::OpInputs ada_in{{"x", tensor({3, 16})}, {"shift", tensor({16})}, {"scale", tensor({16})}};
  const cpu::OpInputs step_in{{"x", tensor({4})}, {"v", tensor({4})}};
  const cpu::OpInputs ddim_in{{"x", tensor({4})}, {"eps", tensor({4})}};
  struct Case {
    const char* op;
    const cpu::OpInputs* in;
    cpu::OpAttrs attrs;
    const char* attr;
  };
  const std::vector<Case> cases = {
      {"attention", &qkv, {{"heads", "2"}, {"kv_heads", "-1"}}, "kv_heads"},
      {"attention", &qkv, {{"heads", "2"}, {"kv_heads", "0"}}, "kv_heads"},
      {"attention", &qkv, {{"heads", "2"}, {"kv_heads", "3"}}, "kv_heads"},
      {"attention", &qkv, {{"heads", "3"}, {"kv_heads", "2"}}, "kv_heads"},
      {"attention", &qkv, {{"heads", "4294967298"}}, "heads"},
      {"attention", &qkv, {{"heads", "-4294967294"}}, "heads"},
      {"attention", &qkv, {{"heads", "2"}, {"kv_heads", "1"}, {"head_dim", "8589934600"}}, "head_dim"},
      {"attention", &qkv_split, {{"heads", "2abc"}}, "heads"},
      {"attention", &qkv_split, {{"heads", "0x2"}}, "heads"},
      {"attention", &qkv_split, {{"heads", " 2"}}, "heads"},
      {"attention", &qkv_split, {{"heads", "2"}, {"scale", "nan"}}, "scale"},
      {"attention", &qkv_split, {{"heads", "2"}, {"scale", "-1"}}, "scale"},
      {"rope", &rope_in, {{"heads", "2"}, {"theta", "0"}}, "theta"},
      {"rope", &rope_in, {{"heads", "2"}, {"theta", "-10000"}}, "theta"},
      {"rope", &rope_in, {{"heads", "2"}, {"theta", "inf"}}, "theta"},
      {"rope", &rope_in, {{"heads", "2"}, {"pos0", "-1"}}, "pos0"},
      {"rope", &rope_in, {{"heads", "2"}, {"pos0", "1e9"}}, "pos0"},
      {"rope", &rope_in, {{"heads", "4294967298"}}, "heads"},
      {"rmsnorm", &norm_in, {{"eps", "-1e-6"}}, "eps"},
      {"rmsnorm", &norm_in, {{"eps", "0"}}, "eps"},
      {"layernorm", &ln_in, {{"eps", "1e-6x"}}, "eps"},
      {"adaln_modulate", &ada_in, {{"eps", "-0.5"}}, "eps"},
      {"timestep_embedding", nullptr, {{"t", "1e300"}, {"dim", "16"}}, "t"},
      {"timestep_embedding", nullptr, {{"t", "inf"}, {"dim", "16"}}, "t"},
      {"timestep_embedding", nullptr, {{"t", "1"}, {"dim", "4294967312"}}, "dim"},
      {"timestep_embedding", nullptr, {{"t", "1"}, {"dim", "0"}}, "dim"},
      {"euler_step", &step_in, {{"dt", "1e300"}}, "dt"},
      {"ddim_step", &ddim_in, {{"alpha_bar", "0"}, {"alpha_bar_prev", "0.5"}}, "alpha_bar"},
      {"ddim_step", &ddim_in, {{"alpha_bar", "0.5"}, {"alpha_bar_prev", "1.5"}}, "alpha_bar_prev"},
  };
  const cpu::OpInputs none;
  for (const Case& c : cases) {
    std::string attrs;
    for (const auto& [k, v] : c.attrs) attrs += k + "=" + v + " ";
    INFO(c.op << " " << attrs);
    const std::string msg = error_of([&] { cpu::run_named_op(c.op, c.in ? *c.in : none, c.attrs, pool); });
    CHECK(has(msg, std::string("run-op ") + c.op));
    CHECK(has(msg, std::string("'") + c.attr + "'"));
  }
  // The same ops with attributes in range run and give finite outputs.
  for (const auto& [op, in, attrs] : std::vector<std::tuple<const char*, const cpu::OpInputs*, cpu::OpAttrs>>{
           {"attention", &qkv, {{"heads", "2"}, {"kv_heads", "1"}}},
           {"rope", &rope_in, {{"heads", "2"}, {"theta", "1"}, {"pos0", "16777216"}}},
           {"rmsnorm", &norm_in, {{"eps", "1e-30"}}},
           {"timestep_embedding", &none, {{"t", "1000000"}, {"dim", "16"}}}}) {
    INFO(op);
    cpu::OpOutputs out = cpu::run_named_op(op, *in, attrs, pool);
    for (const auto& [name, t] : out)
      for (float v : t.data) REQUIRE(std::isfinite(v));
  }
}

TEST_CASE("hostile input: scheduler specs take whole numbers only") {
  for (const char* spec : {"random:0.5abc", "random:0x1p-1", "random: 0.5", "random:", "random:inf", "stride-3xyz",
                           "stride-+3", "stride- 3", "stride-4294967297", "stride-3:x", "stride-0x3",
                           "threshold:rho1=0.5abc", "threshold:rho1=1e99", "threshold:grip=nan",
                           "threshold:rho1= 0.5", "force-llm-full:stride-2x"}) {
    INFO(spec);
    const std::string msg = error_of([&] { sched::make_scheduling_policy(spec); });
    CHECK(has(msg, "scheduler '"));
  }
  CHECK(sched::make_scheduling_policy("random:0.25") != nullptr);
  CHECK(sched::make_scheduling_policy("stride-3") != nullptr);
  CHECK(sched::make_scheduling_policy("threshold:rho1=0.5,grip=-0.25e-1") != nullptr);
}

TEST_CASE("hostile input: simulator specs and EVLA_VULKAN_DEVICE take whole numbers only") {
  for (const char* spec : {"act:0.5abc", "act: 0.5", "act:0x1p-1", "act:inf", "adaptive:nan", "adaptive:1e400", "act:+1"}) {
    INFO(spec);
    CHECK_THROWS_AS(sim::parse_ensemble(spec), sim::SimError);
  }
  CHECK(sim::parse_ensemble("act:0.5").m == 0.5);
  for (const char* profile : {" 50ms", "0x32ms", "50xms", "1e400ms", "-5ms", "infms", "ms", "50 ms", "1e7ms"}) {
    INFO(profile);
    CHECK_THROWS_AS(sim::device_profile(profile, 1.0), sim::SimError);
  }
  CHECK(sim::device_profile("50ms", 1.0).seconds_per_full_step == 0.05);
#if EVLA_HAVE_VULKAN
  const char* old = std::getenv("EVLA_VULKAN_DEVICE");
  const std::string saved = old ? old : "";
  for (const char* bad : {" 1", "1x", "0x1", "4294967296", "-1", "+1"}) {
    INFO(bad);
    setenv("EVLA_VULKAN_DEVICE", bad, 1);
    CHECK(vk::device_override_from_env() == -2);
  }
  setenv("EVLA_VULKAN_DEVICE", "1", 1);
  CHECK(vk::device_override_from_env() == 1);
  if (old)
    setenv("EVLA_VULKAN_DEVICE", saved.c_str(), 1);
  else
    unsetenv("EVLA_VULKAN_DEVICE");
#endif
}

TEST_CASE("hostile input: every numeric command-line option goes through the checked parser") {
  int n = 0;
  unsigned u = 0;
  int64_t big = 0;
  float f = 0;
  double d = 0;
  std::vector<int> list;
  auto parse = [&](std::vector<std::string> argv) -> std::string {
    CLI::App app{"t"};
    auto* sub = app.add_subcommand("sub", "");
    sub->add_option("--n", n);
    sub->add_option("--u", u);
    sub->add_option("--big", big);
    sub->add_option("--f", f);
    sub->add_option("--d", d);
    sub->add_option("--list", list);
    tool::check_numeric_options(app);
    std::vector<std::string> args = {"sub"};
    args.insert(args.end(), argv.begin(), argv.end());
    std::reverse(args.begin(), args.end());  // CLI11 takes the arguments reversed
    try {
      app.parse(args);
    } catch (const CLI::ParseError& e) {
      return std::string("error: ") + e.what();
    }
    return "";
  };
  for (const std::vector<std::string>& bad :
       std::vector<std::vector<std::string>>{{"--n", "64abc"}, {"--n", "0x40"}, {"--n", " 8"}, {"--n", "8 "},
                                             {"--n", "4294967298"}, {"--n", "1e3"}, {"--u", "-1"},
                                             {"--big", "99999999999999999999"}, {"--f", "nan"}, {"--f", "1e39"},
                                             {"--f", "0.5abc"}, {"--d", "inf"}, {"--d", "-1e400"},
                                             {"--list", "1", "2x"}}) {
    INFO(bad[0] << " " << bad.back());
    CHECK(has(parse(bad), "error:"));
  }
  uint64_t seed = 0;
  {
    CLI::App app{"t"};
    app.add_option("--seed", seed);
    tool::check_numeric_options(app);
    app.parse(std::vector<std::string>{"18446744073709551615", "--seed"});
    CHECK(seed == 18446744073709551615ull);
  }
  CHECK(parse({"--n", "010", "--u", "7", "--big", "-9000000000", "--f", "0.25", "--d", "-1e30", "--list", "1", "2"}) == "");
  CHECK(n == 10);  // decimal, not octal
  CHECK(u == 7);
  CHECK(big == -9000000000LL);
  CHECK(f == 0.25f);
  CHECK(d == -1e30);
  CHECK(list == std::vector<int>{1, 2});
}

// ---------------------------------------------------------------------------------------------
// Class 4: hangs.

TEST_CASE("hostile input: empty tensors with a huge extent are refused at load, for every op's input") {
  for (const std::string shape : {"[1099511627776,0]", "[0,1099511627776]", "[1048576,1048576,0]",
                                  "[33554432,0,1]", "[0,4294967296,4294967296]"}) {
    INFO(shape);
    const std::string bytes = st_file(R"({"x":{"dtype":"F32","shape":)" + shape + R"(,"data_offsets":[0,0]}})");
    const std::string msg = error_of([&] { st_from(bytes, "zw.safetensors"); });
    CHECK(has(msg, "zw.safetensors: tensor 'x'"));
    CHECK(has(msg, "no elements"));
  }
  // Empty tensors of a small extent still load and run through the row-wise ops at once.
  ThreadPool pool(2);
  const std::string bytes = st_file(R"({"x":{"dtype":"F32","shape":[16777216,0],"data_offsets":[0,0]},)"
                                    R"("y":{"dtype":"F32","shape":[16777216,0],"data_offsets":[0,0]},)"
                                    R"("w":{"dtype":"F32","shape":[0],"data_offsets":[0,0]},)"
                                    R"("gate":{"dtype":"F32","shape":[0],"data_offsets":[0,0]}})");
  SafeTensors st = st_from(bytes, "small.safetensors");
  const auto t0 = std::chrono::steady_clock::now();
  cpu::run_named_op("rmsnorm", {{"x", st.get("x")}, {"w", st.get("w")}}, {}, pool);
  cpu::run_named_op("gated_residual", {{"x", st.get("x")}, {"y", st.get("y")}, {"gate", st.get("gate")}}, {}, pool);
  CHECK(has(error_of([&] { cpu::run_named_op("rope", {{"x", st.get("x")}}, {{"heads", "1"}}, pool); }), "rope"));
  CHECK(std::chrono::steady_clock::now() - t0 < std::chrono::seconds(30));
}

TEST_CASE("hostile input: run-op output and scratch sizes are checked, not wrapped or left to bad_alloc") {
  ThreadPool pool(1);
  std::vector<float> tall(65536, 0.5f), anchor(1, 1.f);
  const Tensor x(tall.data(), {65536, 1});  // a Gram matrix of 2^32 values
  for (const char* op : {"centred_gram", "linear_cka", "cka_with_anchor"}) {
    INFO(op);
    cpu::OpInputs in{{"x", x}};
    if (std::string(op) == "linear_cka") in["y"] = x;
    if (std::string(op) == "cka_with_anchor") {
      in["anchor_gram"] = x;
      in["anchor_norm"] = Tensor(anchor.data(), {1});
    }
    const std::string msg = error_of([&] { cpu::run_named_op(op, in, {}, pool); });
    CHECK(has(msg, "values would be needed"));
  }
  CHECK(has(error_of([&] { cpu::run_named_op("timestep_embedding", {}, {{"t", "1"}, {"dim", "2097152"}}, pool); }), "'dim'"));
}

TEST_CASE("hostile input: PPO settings that would never advance are refused naming the flag") {
  sched::ActorCritic net(8, 1);
  for (auto [field, set] : std::vector<std::pair<const char*, void (*)(sched::PpoConfig&)>>{
           {"--batch-size", [](sched::PpoConfig& c) { c.batch_size = 0; }},
           {"--batch-size", [](sched::PpoConfig& c) { c.batch_size = -5; }},
           {"--n-steps", [](sched::PpoConfig& c) { c.n_steps = 0; }},
           {"--epochs", [](sched::PpoConfig& c) { c.epochs = 0; }},
           {"--lr", [](sched::PpoConfig& c) { c.lr = NAN; }},
           {"--ent-coef", [](sched::PpoConfig& c) { c.ent_coef = INFINITY; }}}) {
    INFO(field);
    sched::PpoConfig cfg;
    set(cfg);
    CHECK(has(error_of([&] { sched::MaskablePpo ppo(net, cfg); }), field));
  }
}

TEST_CASE("hostile input: config, vocabulary and weights must be regular files (FIFO, /dev/zero, directory, oversized)") {
  test::TempDir td("hostile-files");
  const std::string fifo = td.str("fifo");
  REQUIRE(mkfifo(fifo.c_str(), 0600) == 0);
  const std::string zero = td.str("zero");
  std::filesystem::create_symlink("/dev/zero", zero);
  const std::string dir = td.str("dir");
  std::filesystem::create_directory(dir);
  const std::string huge_cfg = td.str("huge.json");
  { std::ofstream(huge_cfg) << " "; }
  REQUIRE(truncate(huge_cfg.c_str(), static_cast<off_t>(kMaxConfigBytes) + 1) == 0);  // sparse
  const std::string huge_vocab = td.str("huge.txt");
  { std::ofstream(huge_vocab) << " "; }
  REQUIRE(truncate(huge_vocab.c_str(), static_cast<off_t>(kMaxVocabBytes) + 1) == 0);

  // Each load runs in another thread: a hang shows as a failed check (the FIFO is then opened
  // for writing so that the thread ends).
  auto within = [&](auto fn) -> std::string {
    auto fut = std::async(std::launch::async, [&] { return error_of(fn); });
    if (fut.wait_for(std::chrono::seconds(20)) != std::future_status::ready) {
      FAIL_CHECK("the load hung");
      const int fd = ::open(fifo.c_str(), O_WRONLY | O_NONBLOCK);
      if (fd >= 0) ::close(fd);
    }
    return fut.get();
  };
  for (const std::string& p : {fifo, zero, dir}) {
    INFO(p);
    CHECK(has(within([&] { load_config(p); }), p + ": the config file is not a regular file"));
    CHECK(has(within([&] { Tokenizer::load(p); }), p + ": the vocabulary file is not a regular file"));
    const std::string w = within([&] { SafeTensors::open(p); });
    CHECK(has(w, p));
    CHECK((has(w, "not a regular file") || has(w, "cannot open")));
  }
  CHECK(has(within([&] { load_config(huge_cfg); }), "more than the limit"));
  CHECK(has(within([&] { Tokenizer::load(huge_vocab); }), "more than the limit"));

  // A model directory whose files are such links fails naming the file.
  ModelConfig c = parse_config(kValidConfig, "tiny.json");
  const std::string model = td.str("model");
  write_random_model(c, model, 1);
  for (const char* name : {"config.json", "vocab.txt", "model.safetensors"}) {
    INFO(name);
    const std::string m2 = td.str(std::string("m-") + name);
    std::filesystem::copy(model, m2);
    std::filesystem::remove(m2 + "/" + name);
    std::filesystem::create_symlink("/dev/zero", m2 + "/" + name);
    const std::string msg = within([&] { Policy::load(m2); });
    CHECK(has(msg, m2 + "/" + name));
    CHECK(has(msg, "not a regular file"));
  }
}

TEST_CASE("hostile input: a recording's files must be regular files (FIFO, /dev/zero)") {
  test::TempDir td("hostile-rec");
  for (const char* name : {"episode.json", "state.npy", "images.npy"}) {
    for (bool fifo : {true, false}) {
      INFO(name << (fifo ? " as a FIFO" : " linked to /dev/zero"));
      const std::string dir = td.str(std::string(name) + (fifo ? "-fifo" : "-zero"));
      std::filesystem::create_directories(dir);
      const std::string p = dir + "/" + name;
      if (fifo)
        REQUIRE(mkfifo(p.c_str(), 0600) == 0);
      else
        std::filesystem::create_symlink("/dev/zero", p);
      auto fut = std::async(std::launch::async, [&] {
        try {
          sim::read_episode(dir);
        } catch (const sim::SimError& e) {
          return std::string(e.what());
        }
        return std::string();
      });
      if (fut.wait_for(std::chrono::seconds(20)) != std::future_status::ready) {
        FAIL_CHECK("reading the recording hung");
        if (fifo) {
          const int fd = ::open(p.c_str(), O_WRONLY | O_NONBLOCK);
          if (fd >= 0) ::close(fd);
        }
      }
      const std::string msg = fut.get();
      CHECK(has(msg, p + ": not a regular file"));
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Class 5: a thread that cannot be created mid-constructor.

TEST_CASE("hostile input: a thread pool whose threads cannot all start fails cleanly") {
  CHECK(has(error_of([] { ThreadPool p(ThreadPool::kMaxThreads + 1); }), "at most 1024"));
#ifdef EVLA_TEST_SANITIZED
  MESSAGE("the address-space limit part is skipped under sanitizers (it breaks their shadow memory)");
#else
  // In a child: limit the address space to the current use plus 64 MiB, then ask for 200
  // threads (8 MiB stacks). Exit 0: an Error naming the thread; 3: no error; killed or other
  // status: a crash; no exit within 20 s: a deadlock.
  for (int threads : {200, 1000}) {
    INFO(threads << " threads");
    const pid_t pid = fork();
    if (pid == 0) {
      std::ifstream f("/proc/self/statm");
      long long pages = 0;
      f >> pages;
      struct rlimit rl {};
      rl.rlim_cur = rl.rlim_max = static_cast<rlim_t>(pages) * sysconf(_SC_PAGESIZE) + (64ll << 20);
      if (setrlimit(RLIMIT_AS, &rl) != 0) _exit(4);
      // Where the limit is not enforced (qemu-user maps guest memory from a region reserved at
      // start), 128 MiB still map: the condition cannot be made here.
      void* probe = mmap(nullptr, 128ll << 20, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
      if (probe != MAP_FAILED) _exit(7);
      try {
        ThreadPool p(threads);
      } catch (const Error& e) {
        _exit(std::strstr(e.what(), "cannot start thread") ? 0 : 5);
      } catch (...) {
        _exit(6);
      }
      _exit(3);
    }
    REQUIRE(pid > 0);
    int status = 0;
    bool done = false;
    for (int i = 0; i < 200 && !done; ++i) {
      done = waitpid(pid, &status, WNOHANG) == pid;
      if (!done) usleep(100000);
    }
    if (!done) {
      kill(pid, SIGKILL);
      waitpid(pid, &status, 0);
    }
    CHECK_MESSAGE(done, "the constructor deadlocked");
    CHECK(WIFEXITED(status));
    if (WIFEXITED(status) && WEXITSTATUS(status) == 7) {
      MESSAGE("RLIMIT_AS is not enforced on this platform (e.g. qemu-user): the thread-start failure is not reached");
      continue;
    }
    CHECK(WEXITSTATUS(status) == 0);
  }
#endif
}

// ---------------------------------------------------------------------------------------------
// Class 6: random models for --config in a private folder, names sanitised, no planted links.

namespace {
// Sets TMPDIR for the scope (fs::temp_directory_path reads it on every call).
struct ScopedTmpdir {
  std::string old;
  bool had = false;
  explicit ScopedTmpdir(const std::string& dir) {
    if (const char* t = std::getenv("TMPDIR")) {
      had = true;
      old = t;
    }
    setenv("TMPDIR", dir.c_str(), 1);
  }
  ~ScopedTmpdir() {
    if (had)
      setenv("TMPDIR", old.c_str(), 1);
    else
      unsetenv("TMPDIR");
  }
};
bool empty_dir(const std::string& d) { return std::filesystem::is_empty(d); }
}  // namespace

TEST_CASE("hostile input: --config writes random weights only inside a private temp folder") {
  namespace fs = std::filesystem;
  test::TempDir td("hostile-tmp");
  const std::string tmp = td.str("tmp");
  fs::create_directories(tmp);
  const std::string victim = td.str("victim");
  fs::create_directories(victim);
  ScopedTmpdir scoped(tmp);
  const std::string root = tmp + "/evla-" + std::to_string(geteuid());

  for (const std::string& name : {std::string("a/../../x"), std::string("../../../../victim"), std::string("/abs/path"),
                                  std::string(".."), std::string("\xc3\xa9/.."), std::string(300, '/')}) {
    INFO(excerpt(name));
    nlohmann::json j = nlohmann::json::parse(kValidConfig);
    j["name"] = name;
    const std::string cfg = td.str("cfg.json");
    { std::ofstream(cfg) << j.dump(); }
    const std::string dir = eval::ModelSource{"", cfg, 7}.resolve();
    CHECK(fs::path(dir).parent_path() == fs::path(root));
    const std::string base = fs::path(dir).filename().string();
    CHECK(base.find('/') == std::string::npos);
    CHECK(base.rfind("random-", 0) == 0);
    CHECK(base.size() <= 7 + 64 + 2);
    CHECK(fs::exists(dir + "/model.safetensors"));
    // Nothing escaped: TMPDIR holds only the private folder, the folder above only td's entries.
    std::vector<std::string> in_tmp;
    for (const auto& e : fs::directory_iterator(tmp)) in_tmp.push_back(e.path().filename().string());
    CHECK(in_tmp == std::vector<std::string>{"evla-" + std::to_string(geteuid())});
    for (const auto& e : fs::directory_iterator(root)) CHECK(e.path().filename().string().rfind("random-", 0) == 0);
    CHECK(empty_dir(victim));
  }
  CHECK(eval::sanitize_name("a/../../x") == "a_.._.._x");
  CHECK(eval::sanitize_name("") == "model");
  CHECK(eval::sanitize_name(".hidden") == "_hidden");

  // The random model loads, and a second resolve replaces it in place.
  nlohmann::json j = nlohmann::json::parse(kValidConfig);
  const std::string cfg = td.str("tiny.json");
  { std::ofstream(cfg) << j.dump(); }
  const std::string d1 = eval::ModelSource{"", cfg, 3}.resolve();
  const std::string d2 = eval::ModelSource{"", cfg, 3}.resolve();
  CHECK(d1 == d2);
  CHECK(Policy::load(d1) != nullptr);

  // A link planted at the predictable path $TMPDIR/evla-random-<name>-<seed> is never followed.
  fs::create_directory_symlink(victim, tmp + "/evla-random-tiny-5");
  eval::ModelSource{"", cfg, 5}.resolve();
  CHECK(empty_dir(victim));
  // A planted link (or a foreign or open folder) in place of the private folder is refused.
  fs::remove_all(root);
  fs::create_directory_symlink(victim, root);
  CHECK(has(error_of([&] { eval::ModelSource{"", cfg, 5}.resolve(); }), "refusing to use it"));
  CHECK(empty_dir(victim));
  fs::remove(root);
  fs::create_directory(root);
  fs::permissions(root, fs::perms::all);
  CHECK(has(error_of([&] { eval::ModelSource{"", cfg, 5}.resolve(); }), "refusing to use it"));
  fs::permissions(root, fs::perms::owner_all);
  CHECK(fs::exists(eval::ModelSource{"", cfg, 5}.resolve() + "/config.json"));
  // A link planted inside the private folder (only this user can) is replaced, not followed.
  fs::remove_all(root + "/random-tiny-6");
  fs::create_directory_symlink(victim, root + "/random-tiny-6");
  const std::string d6 = eval::ModelSource{"", cfg, 6}.resolve();
  CHECK(!fs::is_symlink(d6));
  CHECK(empty_dir(victim));
}

// ---------------------------------------------------------------------------------------------
// Class 7: output writes checked, output paths checked before long runs.

TEST_CASE("hostile input: output files report write failures and unwritable paths") {
  test::TempDir td0("hostile-out0");
  CHECK(has(write_whole_file("/dev/full", std::string(100000, 'x')), "No space left on device"));
  CHECK(write_whole_file("/dev/null", "ok").empty());
  {
    // A FIFO nobody reads: an error at once, not a wait forever (run in a thread, bounded).
    test::TempDir tf("hostile-outfifo");
    const std::string fifo = tf.str("out.json");
    REQUIRE(mkfifo(fifo.c_str(), 0600) == 0);
    auto fut = std::async(std::launch::async, [&] { return write_whole_file(fifo, "x"); });
    if (fut.wait_for(std::chrono::seconds(20)) != std::future_status::ready) {
      FAIL_CHECK("writing to a FIFO without a reader hung");
      const int fd = ::open(fifo.c_str(), O_RDONLY | O_NONBLOCK);
      std::this_thread::sleep_for(std::chrono::seconds(1));
      if (fd >= 0) ::close(fd);
    }
    CHECK(has(fut.get(), "cannot open for writing"));
  }
  CHECK(has(write_whole_file(td0.str("missing/x.json"), "x"), "cannot open for writing"));
  test::TempDir td("hostile-out");
  const std::string file = td.str("file");
  { std::ofstream(file) << "x"; }
  for (const std::string& bad : {td0.str("missing/x.json"), file + "/x.json", td.str(), std::string("")}) {
    INFO(bad);
    CHECK(!output_path_problem(bad).empty());
    if (!bad.empty()) CHECK(has(error_of([&] { tool::check_output_path("--json", bad); }), "--json '" + bad + "'"));
  }
  CHECK(output_path_problem(td.str("new.json")).empty());
  CHECK(output_path_problem("/dev/full").empty());  // writable: the final write reports the full disk
  CHECK(output_path_problem("relative.json").empty());

  // A recorded episode and a simulation summary on a full disk fail naming the file.
  sim::EpisodeResult r;
  r.task = "pick_place";
  const std::string ep = td.str("ep");
  std::filesystem::create_directories(ep);
  std::filesystem::create_symlink("/dev/full", ep + "/episode.json");
  try {
    sim::write_episode(ep, r, sim::RecordInfo{}, false);
    FAIL_CHECK("a full disk was not reported");
  } catch (const sim::SimError& e) {
    CHECK(has(e.what(), "episode.json"));
    CHECK(has(e.what(), "No space left on device"));
  }
  sim::BatchOptions o;
  o.task = "pick_place";
  o.episodes = 1;
  o.max_ticks = 2;
  o.frame_episodes = 0;
  o.quiet = true;
  o.out = td.str("simout");
  // (A missing folder of --json is created, as before; a file in its place is an error.)
  for (const auto& [json, named] : {std::pair{std::string("/dev/full"), std::string("/dev/full")},
                                    std::pair{file + "/s.json", file}}) {
    INFO(json);
    o.json = json;
    try {
      sim::run_batch(o, nullptr, nullptr);
      FAIL_CHECK("the summary write failure was not reported");
    } catch (const sim::SimError& e) {
      CHECK(has(e.what(), named));
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Class 8: validation that once failed late or silently.

TEST_CASE("hostile input: the LLM token count is checked without overflow") {
  struct Case {
    int cameras, height, width, patch;
  };
  for (const Case& k : {Case{16777216, 16777216, 16777216, 1}, Case{1, 16777216, 16777216, 1},
                        Case{16777216, 8, 8, 8}, Case{4096, 4096, 4096, 2}, Case{2, 1024, 1024, 1}}) {
    INFO(k.cameras << " cameras " << k.height << "x" << k.width << " patch " << k.patch);
    nlohmann::json j = nlohmann::json::parse(kValidConfig);
    j["image"] = {{"height", k.height}, {"width", k.width}, {"cameras", k.cameras}};
    j["vision"]["patch"] = k.patch;
    const std::string msg = error_of([&] { parse_config(j.dump(), "tok.json"); });
    CHECK(has(msg, "tok.json: image:"));
    CHECK(has(msg, "exceed the limit"));
  }
}

TEST_CASE("hostile input: attention head dims beyond the kernels' limit are refused at load, naming the field") {
  auto with = [](const std::string& ptr, int v, const std::string& ptr2 = "", int v2 = 0) {
    nlohmann::json j = nlohmann::json::parse(kValidConfig);
    j[nlohmann::json::json_pointer(ptr)] = v;
    if (!ptr2.empty()) j[nlohmann::json::json_pointer(ptr2)] = v2;
    return j.dump();
  };
  CHECK(has(error_of([&] { parse_config(with("/llm/head_dim", 258), "hd.json"); }), "hd.json: llm.head_dim: gives an attention head_dim of 258"));
  CHECK(has(error_of([&] { parse_config(with("/llm/head_dim", 4096), "hd.json"); }), "llm.head_dim"));
  CHECK(has(error_of([&] { parse_config(with("/vision/width", 1028, "/vision/heads", 2), "hd.json"); }), "vision.width: gives an attention head_dim of 514"));
  CHECK(has(error_of([&] { parse_config(with("/head/width", 1040, "/head/heads", 2), "hd.json"); }), "head.width: gives an attention head_dim of 520"));
  CHECK(parse_config(with("/llm/head_dim", 256), "ok.json").llm.head_dim == 256);
}

TEST_CASE("hostile input: a config's weights are estimated before allocation and refused above the limit, naming the field") {
  const ModelConfig small = parse_config(kValidConfig, "tiny.json");
  // The estimate counts exactly the tensors random weights write.
  const int vocab = static_cast<int>(default_vocabulary().size());
  double want = 0;
  for (const NamedTensor& t : random_weights(small, vocab, 1)) want += 4.0 * static_cast<double>(t.data.size());
  CHECK(eval::estimate_model_memory(small, vocab).bytes == want);
  for (const char* ddim : {"flow_dit", "ddim_dit"}) {
    nlohmann::json j = nlohmann::json::parse(kValidConfig);
    j["head"]["type"] = ddim;
    j["vision"]["layers"] = 3;
    j["llm"]["layers"] = 5;
    j["head"]["layers"] = 4;
    const ModelConfig c = parse_config(j.dump(), "c.json");
    double w = 0;
    for (const NamedTensor& t : random_weights(c, vocab, 1)) w += 4.0 * static_cast<double>(t.data.size());
    CHECK(eval::estimate_model_memory(c, vocab).bytes == w);
  }
  // Huge layer counts, widths and images: refused at once, the field that drives it named.
  struct Case {
    const char* ptr;
    int value;
    const char* field;
  };
  for (const Case& k : {Case{"/llm/layers", 16777216, "llm.layers (16777216)"}, Case{"/vision/layers", 1000000, "vision.layers"},
                        Case{"/head/layers", 1000000, "head.layers"}, Case{"/llm/mlp", 16777216, "llm.layers (2)"},
                        Case{"/head/mlp", 16777216, "head.layers (1)"}}) {
    INFO(k.ptr);
    nlohmann::json j = nlohmann::json::parse(kValidConfig);
    j[nlohmann::json::json_pointer(k.ptr)] = k.value;
    const ModelConfig c = parse_config(j.dump(), "huge.json");
    const auto t0 = std::chrono::steady_clock::now();
    const std::string msg = error_of([&] { eval::check_memory_limit(c, "huge.json", 1073741824.0); });
    CHECK(std::chrono::steady_clock::now() - t0 < std::chrono::seconds(5));
    CHECK(has(msg, "huge.json: the weights need about"));
    CHECK(has(msg, "--memory-limit"));
    CHECK(has(msg, k.field));
  }
  // Through --config: nothing is written when the limit refuses it.
  test::TempDir td("hostile-mem");
  ScopedTmpdir scoped(td.str());
  nlohmann::json j = nlohmann::json::parse(kValidConfig);
  j["llm"]["layers"] = 100000;
  j["llm"]["width"] = 4096;
  j["llm"]["mlp"] = 16384;
  const std::string cfg = td.str("big.json");
  { std::ofstream(cfg) << j.dump(); }
  eval::ModelSource src{"", cfg, 1};
  CHECK(has(error_of([&] { src.resolve(); }), "llm.layers (100000)"));
  src.memory_limit_mib = 1;
  CHECK(has(error_of([&] { src.resolve(); }), "more than the memory limit of 1 MiB"));
  const std::string root = td.str("evla-" + std::to_string(geteuid()));
  CHECK((!std::filesystem::exists(root) || empty_dir(root)));
  eval::ModelSource ok{"", cfg, 1};
  nlohmann::json j2 = nlohmann::json::parse(kValidConfig);
  { std::ofstream(cfg) << j2.dump(); }
  ok.memory_limit_mib = 1;  // the tiny model fits in 1 MiB
  CHECK(std::filesystem::exists(ok.resolve() + "/model.safetensors"));
}

TEST_CASE("hostile input: an observation file without input.state says so") {
  test::TempDir td("hostile-obs");
  const std::string p = td.str("obs.safetensors");
  write_safetensors(p, {{"input.image.0", {2, 2, 3}, std::vector<float>(12, 7.f)}}, {{"instruction", "pick"}});
  const std::string msg = error_of([&] { eval::load_observation(p); });
  CHECK(has(msg, p + ": observation: no tensor 'input.state'"));
  CHECK(!has(msg, "missing from the weights file"));
}

TEST_CASE("hostile input: checksum.txt is verified at load; --no-checksum skips it") {
  namespace fs = std::filesystem;
  test::TempDir td("hostile-sum");
  const std::string model = td.str("m");
  fs::copy(test::source_dir() + "/models/tiny-gr00t", model);
  for (const auto& e : fs::directory_iterator(model))
    if (e.path().filename().string().rfind("scheduler", 0) == 0 || e.path().extension() == ".jsonl") fs::remove(e.path());
  CHECK(Policy::load(model) != nullptr);  // the committed checksum matches
  // One flipped bit in the data area (the header still parses).
  {
    std::fstream f(model + "/model.safetensors", std::ios::in | std::ios::out | std::ios::binary);
    f.seekg(-5, std::ios::end);
    char ch = 0;
    f.read(&ch, 1);
    ch ^= 0x10;
    f.seekp(-5, std::ios::end);
    f.write(&ch, 1);
  }
  const std::string msg = error_of([&] { Policy::load(model); });
  CHECK(has(msg, model + "/model.safetensors: checksum"));
  CHECK(has(msg, "checksum.txt"));
  PolicyOptions skip;
  skip.verify_checksum = false;
  CHECK(Policy::load(model, skip) != nullptr);
  // The flag parses and reaches the options.
  tool::BackendArgs ba;
  CLI::App app{"t"};
  ba.add_options(&app);
  app.parse(std::vector<std::string>{"--no-checksum"});
  PolicyOptions o;
  ba.apply(o);
  CHECK(!o.verify_checksum);
  const std::vector<std::string> av = ba.argv();
  CHECK(std::find(av.begin(), av.end(), "--no-checksum") != av.end());
  // A malformed or non-regular checksum.txt is an error; none at all is not checked.
  for (const std::string& text : {std::string("xyz"), std::string(""), std::string(10000, 'a')}) {
    { std::ofstream(model + "/checksum.txt") << text; }
    CHECK(has(error_of([&] { Policy::load(model); }), "checksum.txt"));
  }
  fs::remove(model + "/checksum.txt");
  fs::create_symlink("/dev/zero", model + "/checksum.txt");
  CHECK(has(error_of([&] { Policy::load(model); }), "not a regular file"));
  fs::remove(model + "/checksum.txt");
  CHECK(Policy::load(model) != nullptr);
}
