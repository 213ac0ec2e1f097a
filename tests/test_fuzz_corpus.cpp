// Replays the fuzzers' committed inputs through the same harnesses (tests/fuzz/harness.h) in every
// build, so a parser bug found once by `tools/fuzz` stays fixed even where libFuzzer is not built:
// tests/fuzz/corpus/<target>/ holds seed files (each must be accepted, except names starting with
// "reject", which must be rejected), and
// tests/fuzz/regressions/<target>/ the inputs that once crashed (each must now run cleanly; a name
// starting with "reject" must be rejected with the parser's error).
#include <doctest/doctest.h>

#include <filesystem>
#include <fstream>
#include <iterator>

#include "tests/fuzz/harness.h"
#include "tests/test_helpers.h"

namespace fs = std::filesystem;
using evla::fuzz::Outcome;

namespace {

using Harness = Outcome (*)(const uint8_t*, size_t);

struct Target {
  const char* name;
  Harness run;
};
const Target kTargets[] = {{"safetensors", evla::fuzz::safetensors},
                           {"config", evla::fuzz::config},
                           {"tokenizer", evla::fuzz::tokenizer},
                           {"episode", evla::fuzz::episode},
                           {"run_op", evla::fuzz::run_op},
                           {"serve", evla::fuzz::serve},
                           {"serve_gr00t", evla::fuzz::serve_gr00t}};

std::vector<uint8_t> read_bytes(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  return std::vector<uint8_t>(std::istreambuf_iterator<char>(f), {});
}

}  // namespace

TEST_CASE("fuzz corpora: every seed gets the outcome its name states") {
  const fs::path root = fs::path(evla::test::source_dir()) / "tests" / "fuzz" / "corpus";
  for (const Target& t : kTargets) {
    int files = 0;
    for (const auto& entry : fs::directory_iterator(root / t.name)) {
      const std::vector<uint8_t> b = read_bytes(entry.path());
      INFO(entry.path().string());
      Outcome o = Outcome::Rejected;
      CHECK_NOTHROW(o = t.run(b.data(), b.size()));
      const bool reject = entry.path().filename().string().rfind("reject", 0) == 0;
      CHECK(o == (reject ? Outcome::Rejected : Outcome::Accepted));
      ++files;
    }
    INFO(t.name);
    CHECK(files >= 3);  // the seeds reach past the first checks (tests/fuzz/make_corpus.py)
  }
}

TEST_CASE("fuzz regressions: inputs that once crashed run cleanly") {
  const fs::path root = fs::path(evla::test::source_dir()) / "tests" / "fuzz" / "regressions";
  for (const Target& t : kTargets) {
    INFO(t.name);
    // Every target has regression inputs (tests/fuzz/make_regressions.py writes the hand-made
    // ones): a missing or empty folder would make this case pass without replaying anything.
    REQUIRE_MESSAGE(fs::is_directory(root / t.name), (root / t.name).string() << " is missing");
    int files = 0;
    for (const auto& entry : fs::directory_iterator(root / t.name)) {
      const std::vector<uint8_t> b = read_bytes(entry.path());
      INFO(entry.path().string());
      Outcome o = Outcome::Accepted;
      CHECK_NOTHROW(o = t.run(b.data(), b.size()));
      if (entry.path().filename().string().rfind("reject", 0) == 0) CHECK(o == Outcome::Rejected);
      ++files;
    }
    CHECK_MESSAGE(files >= 1, (root / t.name).string() << " is empty");
  }
}

TEST_CASE("fuzz harnesses reject what they should") {
  const std::string garbage = "not a file at all";
  const auto* g = reinterpret_cast<const uint8_t*>(garbage.data());
  for (const Target& t : kTargets) {
    INFO(t.name);
    CHECK(t.run(g, garbage.size()) == Outcome::Rejected);
  }
}
