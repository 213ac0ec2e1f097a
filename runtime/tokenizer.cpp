// Word-level tokenizer (docs/MODEL.md "Preprocessing"; vocab.txt rules in docs/FORMATS.md).
#include "runtime/tokenizer.h"

#include <algorithm>
#include <fstream>
#include <iostream>
#include <sstream>

#include "core/checked_input.h"
#include "core/error.h"

namespace evla {

namespace {

bool is_word_char(char c) { return (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9'); }

// A vocabulary entry is reachable when it is a non-empty run of [a-z0-9]; special tokens written
// `<...>` (such as <unk>, <pad>) are accepted although no instruction can produce them.
bool valid_entry(const std::string& w) {
  if (w.empty()) return false;
  if (w.size() >= 3 && w.front() == '<' && w.back() == '>') {
    for (size_t i = 1; i + 1 < w.size(); ++i)
      if (!(is_word_char(w[i]) || w[i] == '_' || w[i] == '|' || (w[i] >= 'A' && w[i] <= 'Z')))
        return false;
    return true;
  }
  for (char c : w)
    if (!is_word_char(c)) return false;
  return true;
}

// Bounded and without control bytes: words come from the file.
std::string printable(const std::string& w) { return excerpt(w, 80); }

}  // namespace

Tokenizer Tokenizer::from_words(const std::vector<std::string>& words, const std::string& source) {
  // Errors name the 1-based line of vocab.txt (line n holds id n-1).
  auto fail = [&](size_t id, const std::string& msg) -> void {
    throw Error(source + ":" + std::to_string(id + 1) + ": " + msg);
  };
  if (words.empty()) throw Error(source + ": empty vocabulary (line 1 must be <unk>, line 2 <pad>)");
  if (words[0] != "<unk>")
    fail(0, "the first line must be '<unk>' (id 0), found '" + printable(words[0]) + "'");
  if (words.size() < 2)
    throw Error(source + ": the vocabulary has only <unk>; line 2 must be '<pad>' (id 1)");
  if (words[1] != "<pad>")
    fail(1, "the second line must be '<pad>' (id 1), found '" + printable(words[1]) + "'");
  Tokenizer t;
  t.source_ = source;
  t.words_ = words;
  for (size_t i = 0; i < words.size(); ++i) {
    const std::string& w = words[i];
    if (!valid_entry(w))
      fail(i, w.empty() ? std::string("empty line (every line holds one word)")
                        : "word '" + printable(w) +
                              "' can never match an instruction (words are lower-case [a-z0-9]+; "
                              "special tokens are written <name>)");
    auto [it, inserted] = t.ids_.emplace(w, static_cast<int>(i));
    if (!inserted)
      fail(i, "duplicate word '" + w + "' (first on line " + std::to_string(it->second + 1) + ")");
  }
  return t;
}

Tokenizer Tokenizer::load(const std::string& vocab_path) {
  return from_text(read_regular_file(vocab_path, "vocabulary file", kMaxVocabBytes), vocab_path);
}

Tokenizer Tokenizer::from_text(const std::string& text, const std::string& source) {
  std::vector<std::string> words;
  size_t pos = 0;
  while (pos < text.size()) {
    size_t nl = text.find('\n', pos);
    if (nl == std::string::npos) nl = text.size();
    std::string line = text.substr(pos, nl - pos);
    if (!line.empty() && line.back() == '\r') line.pop_back();
    words.push_back(std::move(line));
    pos = nl + 1;
  }
  return from_words(words, source);
}

namespace {

// ASCII lower-casing only (docs/FORMATS.md): bytes of non-ASCII characters become separators.
inline char fold(char c) { return (c >= 'A' && c <= 'Z') ? static_cast<char>(c - 'A' + 'a') : c; }

// Calls fn(begin, end) for each word (maximal run of bytes that fold to [a-z0-9]).
template <class Fn>
void for_each_word(std::string_view text, Fn&& fn) {
  const size_t n = text.size();
  size_t i = 0;
  while (i < n) {
    while (i < n && !is_word_char(fold(text[i]))) ++i;
    if (i >= n) break;
    const size_t b = i;
    while (i < n && is_word_char(fold(text[i]))) ++i;
    fn(b, i);
  }
}

}  // namespace

void Tokenizer::encode(std::string_view text, int max_tokens, std::vector<int>& ids) const {
  ids.clear();
  // Pass 1: count, so that a rejected instruction produces no warnings.
  int count = 0;
  for_each_word(text, [&](size_t, size_t) { ++count; });
  if (count == 0)
    throw Error("instruction: empty (no word of [a-z0-9] after lower-casing; text was '" +
                printable(std::string(text.substr(0, 80))) + "')");
  if (count > max_tokens)
    throw Error("instruction: " + std::to_string(count) + " words, more than the limit of " +
                std::to_string(max_tokens) + " (llm.max_text_tokens)");
  // Pass 2: look up. The per-thread scratch word keeps its capacity, so steady-state calls do not
  // allocate (only the first warning about a new unknown word does).
  thread_local std::string word;
  for_each_word(text, [&](size_t b, size_t e) {
    word.clear();
    for (size_t i = b; i < e; ++i) word.push_back(fold(text[i]));
    auto it = ids_.find(word);
    if (it != ids_.end()) {
      ids.push_back(it->second);
      return;
    }
    ids.push_back(0);
    if (warn_ && warned_.size() < kMaxWarnedWords && warned_.find(word) == warned_.end()) {
      warned_.emplace(word, true);
      std::cerr << "warning: instruction word '" << printable(word) << "' is not in " << source_
                << "; using <unk>" << (warned_.size() == kMaxWarnedWords ? " (further unknown words are not reported)" : "")
                << "\n";
    }
  });
}

}  // namespace evla
