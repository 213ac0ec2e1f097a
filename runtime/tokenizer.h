// Word-level tokenizer over the model's vocab.txt (docs/MODEL.md, "Preprocessing").
#pragma once
#include <string>
#include <string_view>
#include <unordered_map>
#include <vector>

namespace evla {

class Tokenizer {
 public:
  static Tokenizer load(const std::string& vocab_path);
  // vocab.txt content: one word per line (LF or CRLF); `source` names it in errors.
  static Tokenizer from_text(const std::string& text, const std::string& source);
  static Tokenizer from_words(const std::vector<std::string>& words, const std::string& source);
  // Lower-cases, maps non [a-z0-9] to spaces, splits, looks up. Unknown words map to <unk> (id 0)
  // and are warned about once per word on stderr. Throws evla::Error for an empty instruction or
  // more than max_tokens words, naming the field "instruction". `ids` is cleared and filled;
  // reserve it once to keep steps allocation-free.
  void encode(std::string_view text, int max_tokens, std::vector<int>& ids) const;
  int size() const { return static_cast<int>(words_.size()); }
  // Unknown-word warnings on stderr (on by default; the fuzzer turns them off). At most
  // kMaxWarnedWords distinct words are reported (and remembered), so instructions from a
  // network client cannot grow the set without bound; one line says when the rest go unreported.
  void set_warnings(bool on) { warn_ = on; }
  static constexpr size_t kMaxWarnedWords = 256;
  size_t warned_words() const { return warned_.size(); }
  const std::string& word(int id) const { return words_[id]; }

 private:
  std::vector<std::string> words_;
  std::unordered_map<std::string, int> ids_;
  mutable std::unordered_map<std::string, bool> warned_;
  std::string source_;
  bool warn_ = true;
};

}  // namespace evla
