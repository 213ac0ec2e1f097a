// Word-level tokenizer (docs/MODEL.md "Preprocessing", docs/FORMATS.md "vocab.txt").
#include <doctest/doctest.h>

#include <unistd.h>

#include <atomic>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

#include "core/error.h"
#include "runtime/tokenizer.h"
#include "test_helpers.h"

using namespace evla;
namespace fs = std::filesystem;

namespace {

// A fresh temp directory (tests/test_helpers.h) that writes vocabulary files.
struct TempDir : test::TempDir {
  TempDir() : test::TempDir("io_tok") {}
  std::string write(const std::string& name, const std::string& text) const {
    const std::string p = str(name);
    std::ofstream f(p, std::ios::binary);
    f << text;
    return p;
  }
};

// Redirects std::cerr into a string for the scope.
struct CaptureCerr {
  std::ostringstream buf;
  std::streambuf* old;
  CaptureCerr() : old(std::cerr.rdbuf(buf.rdbuf())) {}
  ~CaptureCerr() { std::cerr.rdbuf(old); }
  std::string text() const { return buf.str(); }
};

int count_of(const std::string& hay, const std::string& needle) {
  int n = 0;
  for (size_t p = hay.find(needle); p != std::string::npos; p = hay.find(needle, p + 1)) ++n;
  return n;
}

bool contains(const std::string& hay, const std::string& needle) {
  return hay.find(needle) != std::string::npos;
}

const std::vector<std::string> kWords = {"<unk>", "<pad>", "pick", "up", "the", "red", "cube", "2"};

std::string error_of(const std::vector<std::string>& words) {
  try {
    Tokenizer::from_words(words, "vocab.txt");
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

}  // namespace

TEST_CASE("io: tokenizer maps known words to their line numbers") {
  TempDir td;
  const std::string path = td.write("vocab.txt", "<unk>\n<pad>\npick\nup\nthe\nred\ncube\n2\n");
  Tokenizer t = Tokenizer::load(path);
  CHECK(t.size() == 8);
  CHECK(t.word(0) == "<unk>");
  CHECK(t.word(1) == "<pad>");
  CHECK(t.word(6) == "cube");
  std::vector<int> ids;
  ids.reserve(16);
  CaptureCerr cap;
  t.encode("pick up the red cube", 16, ids);
  CHECK(ids == std::vector<int>{2, 3, 4, 5, 6});
  t.encode("the 2 cube", 3, ids);  // exactly at the limit; ids are cleared first
  CHECK(ids == std::vector<int>{4, 7, 6});
  CHECK(cap.text().empty());

  // CRLF line endings and a missing final newline are accepted.
  Tokenizer w = Tokenizer::load(td.write("crlf.txt", "<unk>\r\n<pad>\r\nopen\r\ndrawer"));
  CHECK(w.size() == 4);
  w.encode("open drawer", 4, ids);
  CHECK(ids == std::vector<int>{2, 3});
}

TEST_CASE("io: tokenizer folds case and punctuation") {
  Tokenizer t = Tokenizer::from_words(kWords, "vocab.txt");
  std::vector<int> ids;
  CaptureCerr cap;
  t.encode("  PICK-up\tThe RED,cube!!  ", 16, ids);
  CHECK(ids == std::vector<int>{2, 3, 4, 5, 6});
  t.encode("Pick... up\n(the) \"red\" cube. 2", 16, ids);
  CHECK(ids == std::vector<int>{2, 3, 4, 5, 6, 7});
  // Non-ASCII bytes separate words (only A-Z is lower-cased): "pick\xc3\xa9up" -> pick, up.
  t.encode("pick\xc3\xa9up", 16, ids);
  CHECK(ids == std::vector<int>{2, 3});
  CHECK(cap.text().empty());
}

TEST_CASE("io: tokenizer maps an unknown word to <unk> with one warning per word") {
  Tokenizer t = Tokenizer::from_words(kWords, "models/m/vocab.txt");
  std::vector<int> ids;
  CaptureCerr cap;
  t.encode("pick up the Zebra", 16, ids);
  CHECK(ids == std::vector<int>{2, 3, 4, 0});
  t.encode("zebra zebra giraffe red", 16, ids);
  CHECK(ids == std::vector<int>{0, 0, 0, 5});
  const std::string err = cap.text();
  CHECK(count_of(err, "warning:") == 2);
  CHECK(count_of(err, "'zebra'") == 1);
  CHECK(count_of(err, "'giraffe'") == 1);
  CHECK(contains(err, "warning: instruction word 'zebra' is not in models/m/vocab.txt; using <unk>"));
}

TEST_CASE("io: tokenizer reports at most kMaxWarnedWords unknown words (a network client cannot grow the set)") {
  Tokenizer t = Tokenizer::from_words(kWords, "vocab.txt");
  std::vector<int> ids;
  CaptureCerr cap;
  for (int i = 0; i < 40; ++i) {
    std::string text;
    for (int w = 0; w < 10; ++w) text += "unknown" + std::to_string(i * 10 + w) + " ";
    t.encode(text, 16, ids);
  }
  CHECK(t.warned_words() == Tokenizer::kMaxWarnedWords);
  const std::string err = cap.text();
  CHECK(count_of(err, "warning:") == int(Tokenizer::kMaxWarnedWords));
  CHECK(count_of(err, "further unknown words are not reported") == 1);
}

TEST_CASE("io: tokenizer bad input: empty instruction") {
  Tokenizer t = Tokenizer::from_words(kWords, "vocab.txt");
  std::vector<int> ids = {9, 9};
  for (const char* text : {"", "   ", "?!., -- \t\n", "\xc3\xa9\xc3\xa9"}) {
    CAPTURE(text);
    try {
      t.encode(text, 16, ids);
      FAIL("expected an error");
    } catch (const Error& e) {
      CHECK(contains(e.what(), "instruction"));
      CHECK(contains(e.what(), "empty"));
    }
    CHECK(ids.empty());
  }
}

TEST_CASE("io: tokenizer bad input: too many words") {
  Tokenizer t = Tokenizer::from_words(kWords, "vocab.txt");
  std::vector<int> ids;
  CaptureCerr cap;
  try {
    t.encode("pick up the red cube zebra", 5, ids);
    FAIL("expected an error");
  } catch (const Error& e) {
    const std::string msg = e.what();
    CHECK(contains(msg, "instruction"));
    CHECK(contains(msg, "6 words"));
    CHECK(contains(msg, "limit of 5"));
  }
  CHECK(ids.empty());
  CHECK(cap.text().empty());  // a rejected instruction warns about nothing
}

TEST_CASE("io: tokenizer bad input: bad vocab file") {
  {
    const std::string e = error_of({"<pad>", "<unk>", "a"});
    CHECK(contains(e, "vocab.txt:1:"));
    CHECK(contains(e, "<unk>"));
  }
  {
    const std::string e = error_of({"<unk>", "pad", "a"});
    CHECK(contains(e, "vocab.txt:2:"));
    CHECK(contains(e, "<pad>"));
  }
  {
    const std::string e = error_of({"<unk>", "<pad>", "cube", "red", "cube"});
    CHECK(contains(e, "vocab.txt:5:"));
    CHECK(contains(e, "duplicate word 'cube'"));
    CHECK(contains(e, "line 3"));
  }
  {
    const std::string e = error_of({"<unk>", "<pad>", "a", ""});
    CHECK(contains(e, "vocab.txt:4:"));
    CHECK(contains(e, "empty line"));
  }
  {
    const std::string e = error_of({"<unk>", "<pad>", "Red"});
    CHECK(contains(e, "vocab.txt:3:"));
    CHECK(contains(e, "'Red'"));
  }
  CHECK(contains(error_of({}), "empty vocabulary"));
  CHECK(contains(error_of({"<unk>"}), "<pad>"));
  CHECK(error_of({"<unk>", "<pad>", "<eos>", "a"}).empty());  // special tokens are fine

  TempDir td;
  const std::string path = td.write("vocab.txt", "<unk>\n<pad>\nx\ny\nx\n");
  try {
    Tokenizer::load(path);
    FAIL("expected an error");
  } catch (const Error& e) {
    CHECK(contains(e.what(), path + ":5:"));
  }
  try {
    Tokenizer::load(td.str("missing.txt"));
    FAIL("expected an error");
  } catch (const Error& e) {
    CHECK(contains(e.what(), "missing.txt"));
  }
}
