#include "sim/episode_reader.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>

#include "core/json_depth.h"
#include "sim/types.h"

namespace evla::sim {

namespace fs = std::filesystem;

size_t NpyArray::count() const {
  size_t n = 1;
  for (size_t d : shape) n *= d;
  return n;
}

size_t NpyArray::element_size() const { return descr == "|u1" ? 1 : descr == "<f4" ? 4 : 8; }

namespace {

[[noreturn]] void fail(const std::string& source, const std::string& msg) { throw SimError(source + ": " + msg); }

// A cursor over the NPY header dictionary, e.g. {'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }
// Only the grammar numpy writes is accepted (Python literal dict with these three keys).
struct HeaderParser {
  const std::string& s;
  const std::string& source;
  size_t i = 0;
  void ws() {
    while (i < s.size() && (s[i] == ' ' || s[i] == '\t' || s[i] == '\n')) ++i;
  }
  bool eat(char c) {
    ws();
    if (i < s.size() && s[i] == c) {
      ++i;
      return true;
    }
    return false;
  }
  void expect(char c, const char* what) {
    if (!eat(c)) fail(source, std::string("NPY header: expected '") + c + "' " + what + " at byte " + std::to_string(i));
  }
  std::string quoted() {
    ws();
    if (i >= s.size() || (s[i] != '\'' && s[i] != '"')) fail(source, "NPY header: expected a quoted string at byte " + std::to_string(i));
    const char q = s[i++];
    const size_t b = i;
    while (i < s.size() && s[i] != q) ++i;
    if (i >= s.size()) fail(source, "NPY header: unterminated string");
    return s.substr(b, i++ - b);
  }
  size_t number() {
    ws();
    const size_t b = i;
    size_t v = 0;
    while (i < s.size() && s[i] >= '0' && s[i] <= '9') {
      if (v > (size_t(1) << 40)) fail(source, "NPY header: dimension too large");
      v = v * 10 + size_t(s[i++] - '0');
    }
    if (i == b) fail(source, "NPY header: expected a non-negative dimension at byte " + std::to_string(b));
    return v;
  }
};

}  // namespace

NpyArray parse_npy(const uint8_t* data, size_t size, const std::string& source) {
  static const uint8_t magic[6] = {0x93, 'N', 'U', 'M', 'P', 'Y'};
  if (size < 10 || std::memcmp(data, magic, 6) != 0) fail(source, "not an NPY file (bad magic or shorter than 10 bytes)");
  const int major = data[6];
  size_t header_len = 0, pre = 0;
  if (major == 1) {
    header_len = size_t(data[8]) | size_t(data[9]) << 8;
    pre = 10;
  } else if (major == 2 || major == 3) {
    if (size < 12) fail(source, "NPY header truncated");
    header_len = size_t(data[8]) | size_t(data[9]) << 8 | size_t(data[10]) << 16 | size_t(data[11]) << 24;
    pre = 12;
  } else {
    fail(source, "unsupported NPY version " + std::to_string(major) + "." + std::to_string(data[7]));
  }
  if (header_len > size - pre)
    fail(source, "NPY header length " + std::to_string(header_len) + " runs past the end of the file (" +
                     std::to_string(size) + " bytes)");
  const std::string header(reinterpret_cast<const char*>(data + pre), header_len);
  HeaderParser p{header, source};
  NpyArray a;
  bool have_descr = false, have_order = false, have_shape = false;
  p.expect('{', "to open the header dictionary");
  while (!p.eat('}')) {
    const std::string key = p.quoted();
    p.expect(':', "after a key");
    if (key == "descr") {
      a.descr = p.quoted();
      if (a.descr != "|u1" && a.descr != "<f4" && a.descr != "<f8")
        fail(source, "NPY dtype '" + a.descr + "' is not one of |u1, <f4, <f8");
      have_descr = true;
    } else if (key == "fortran_order") {
      p.ws();
      if (header.compare(p.i, 5, "False") == 0) {
        p.i += 5;
      } else if (header.compare(p.i, 4, "True") == 0) {
        fail(source, "NPY arrays in Fortran order are not supported");
      } else {
        fail(source, "NPY header: fortran_order must be True or False");
      }
      have_order = true;
    } else if (key == "shape") {
      p.expect('(', "to open the shape tuple");
      while (!p.eat(')')) {
        if (a.shape.size() >= 8) fail(source, "NPY shape has more than 8 dimensions");
        a.shape.push_back(p.number());
        if (!p.eat(',')) {
          p.expect(')', "to close the shape tuple");
          break;
        }
      }
      have_shape = true;
    } else {
      fail(source, "NPY header: unknown key '" + key + "'");
    }
    if (!p.eat(',')) {
      p.expect('}', "to close the header dictionary");
      break;
    }
  }
  if (!have_descr || !have_order || !have_shape) fail(source, "NPY header lacks descr, fortran_order or shape");
  // Overflow-safe byte count: every dimension is below 2^40 and the product is checked per factor.
  size_t bytes = a.element_size();
  for (size_t d : a.shape) {
    if (d != 0 && bytes > (size_t(1) << 52) / d) fail(source, "NPY array too large");
    bytes *= d;
  }
  const size_t payload = size - pre - header_len;
  if (payload != bytes)
    fail(source, "NPY payload is " + std::to_string(payload) + " bytes, the header's shape and dtype need " +
                     std::to_string(bytes) + (payload < bytes ? " (truncated file)" : " (trailing bytes)"));
  a.bytes.assign(data + pre + header_len, data + size);
  return a;
}

namespace {

// Regular files only, opened non-blocking (a FIFO would wait for a writer, /dev/zero never end),
// at most 4 GiB.
std::vector<uint8_t> slurp(const std::string& path) {
  constexpr uint64_t kMaxBytes = uint64_t{1} << 32;
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK);
  if (fd < 0) throw SimError(path + ": cannot open: " + std::strerror(errno));
  struct stat sb {};
  if (::fstat(fd, &sb) != 0 || !S_ISREG(sb.st_mode) || static_cast<uint64_t>(sb.st_size) > kMaxBytes) {
    const bool regular = S_ISREG(sb.st_mode);
    ::close(fd);
    throw SimError(path + (regular ? ": more than 4 GiB" : ": not a regular file"));
  }
  std::vector<uint8_t> out(static_cast<size_t>(sb.st_size));
  size_t got = 0;
  while (got < out.size()) {
    const ssize_t n = ::read(fd, out.data() + got, out.size() - got);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) break;
    got += static_cast<size_t>(n);
  }
  ::close(fd);
  if (got != out.size()) throw SimError(path + ": cannot read (the file changed while being read?)");
  return out;
}

// Checks an array's dtype and shape; `dims` entries < 0 are free and returned in `got`.
const NpyArray& require(const std::map<std::string, NpyArray>& arrays, const std::string& dir, const std::string& name,
                        const std::string& descr, const std::vector<long long>& dims) {
  auto it = arrays.find(name);
  if (it == arrays.end()) fail((fs::path(dir) / name).string(), "missing");
  const NpyArray& a = it->second;
  const std::string src = (fs::path(dir) / name).string();
  if (a.descr != descr) fail(src, "dtype " + a.descr + ", expected " + descr);
  bool ok = a.shape.size() == dims.size();
  for (size_t i = 0; ok && i < dims.size(); ++i) ok = dims[i] < 0 || a.shape[i] == size_t(dims[i]);
  if (!ok) {
    std::string want = "[", got = "[";
    for (size_t i = 0; i < dims.size(); ++i) want += (i ? ", " : "") + (dims[i] < 0 ? std::string("*") : std::to_string(dims[i]));
    for (size_t i = 0; i < a.shape.size(); ++i) got += (i ? ", " : "") + std::to_string(a.shape[i]);
    fail(src, "shape " + got + "], expected " + want + "] (episode.json and the other arrays)");
  }
  return a;
}

template <class T>
std::vector<T> as_vector(const NpyArray& a) {
  std::vector<T> v(a.count());
  if (!v.empty()) std::memcpy(v.data(), a.bytes.data(), v.size() * sizeof(T));
  return v;
}

}  // namespace

RecordedEpisode parse_episode(const EpisodeFiles& files, const std::string& dir) {
  const std::string jpath = (fs::path(dir) / "episode.json").string();
  auto jt = files.find("episode.json");
  if (jt == files.end()) fail(jpath, "missing (not a folder written by evla sim --record?)");
  // Nesting is bounded before parsing (the same 64 levels as the runtime's files).
  if (const size_t at = evla::json_depth_exceeded(std::string_view(reinterpret_cast<const char*>(jt->second.data()), jt->second.size()), 64); at != std::string_view::npos)
    fail(jpath, "JSON nested deeper than 64 levels (at byte " + std::to_string(at) + ")");
  nlohmann::json j = nlohmann::json::parse(jt->second.begin(), jt->second.end(), nullptr, false);
  if (j.is_discarded() || !j.is_object()) fail(jpath, "not a JSON object");
  RecordedEpisode e;
  auto field = [&](const char* k, auto& out, auto check) {
    if (!j.contains(k)) fail(jpath, std::string("field '") + k + "' missing");
    const auto& v = j[k];
    using T = std::decay_t<decltype(out)>;
    if constexpr (std::is_same_v<T, std::string>) {
      if (!v.is_string()) fail(jpath, std::string("field '") + k + "' must be a string");
      out = v.get<std::string>();
    } else if constexpr (std::is_same_v<T, bool>) {
      if (!v.is_boolean()) fail(jpath, std::string("field '") + k + "' must be true or false");
      out = v.get<bool>();
    } else {
      if (!v.is_number_integer() && !v.is_number_unsigned()) fail(jpath, std::string("field '") + k + "' must be an integer");
      const long long x = v.is_number_unsigned() ? static_cast<long long>(std::min<uint64_t>(v.get<uint64_t>(), INT64_MAX))
                                                 : v.get<long long>();
      if (!check(x)) fail(jpath, std::string("field '") + k + "' out of range: " + std::to_string(x));
      out = static_cast<T>(x);
    }
  };
  auto any = [](long long) { return true; };
  field("task", e.task, any);
  field("variant", e.variant, any);
  field("instruction", e.instruction, any);
  field("success", e.success, any);
  field("seed", e.seed, [](long long x) { return x >= 0; });
  field("image_size", e.image_size, [](long long x) { return x >= 1 && x <= 4096; });
  field("horizon", e.horizon, [](long long x) { return x >= 1 && x <= 4096; });
  field("execute_actions", e.execute_actions, [](long long x) { return x >= 1 && x <= 4096; });
  field("records", e.records, [](long long x) { return x >= 0 && x <= (1 << 24); });

  std::map<std::string, NpyArray> arrays;
  for (const char* n : {"images.npy", "wrist.npy", "state.npy", "actions.npy", "chunks.npy", "time.npy"}) {
    auto it = files.find(n);
    if (it == files.end()) continue;
    arrays.emplace(n, parse_npy(it->second.data(), it->second.size(), (fs::path(dir) / n).string()));
  }
  const long long T = static_cast<long long>(e.records), S = e.image_size, K = e.horizon;
  e.state = as_vector<float>(require(arrays, dir, "state.npy", "<f4", {T, 8}));
  e.actions = as_vector<float>(require(arrays, dir, "actions.npy", "<f4", {T, 7}));
  e.chunks = as_vector<float>(require(arrays, dir, "chunks.npy", "<f4", {T, K, 7}));
  e.time_s = as_vector<double>(require(arrays, dir, "time.npy", "<f8", {T}));
  if (arrays.count("images.npy")) e.images = require(arrays, dir, "images.npy", "|u1", {T, S, S, 3}).bytes;
  if (arrays.count("wrist.npy")) e.wrist = require(arrays, dir, "wrist.npy", "|u1", {T, S, S, 3}).bytes;
  return e;
}

RecordedEpisode read_episode(const std::string& dir) {
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) throw SimError(dir + ": not a folder (expected an episode folder of evla sim --record)");
  EpisodeFiles files;
  for (const char* n : {"episode.json", "images.npy", "wrist.npy", "state.npy", "actions.npy", "chunks.npy", "time.npy"}) {
    const fs::path p = fs::path(dir) / n;
    if (fs::exists(p, ec)) files.emplace(n, slurp(p.string()));
  }
  return parse_episode(files, dir);
}

NpyArray read_npy(const std::string& path) {
  const std::vector<uint8_t> b = slurp(path);
  return parse_npy(b.data(), b.size(), path);
}

}  // namespace evla::sim
