// The fuzz harnesses, shared by the libFuzzer executables (tests/fuzz/fuzz_*.cpp, built with
// EVLA_FUZZ) and the doctest suite, which replays the committed corpora and every crash found so
// far (tests/fuzz/regressions/) in every build. Each harness feeds bytes to one parser: a rejection
// must be the parser's documented error type; anything else (another exception, a broken property
// of an accepted input, a crash, a sanitizer report) is a bug. Broken properties throw
// PropertyViolation, which libFuzzer reports as a crash (uncaught exception).
#pragma once
#include <algorithm>
#include <cstdint>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

#include "kernels/cpu/op_registry.h"
#include "runtime/config.h"
#include "core/error.h"
#include "runtime/safetensors.h"
#include "core/thread_pool.h"
#include "runtime/tokenizer.h"
#include "serve/gr00t_observation.h"
#include "serve/gr00t_protocol.h"
#include "serve/mapping.h"
#include "serve/msgpack_doc.h"
#include "sim/episode_reader.h"
#include "sim/types.h"

namespace evla::fuzz {

struct PropertyViolation : std::logic_error {
  using std::logic_error::logic_error;
};

enum class Outcome { Accepted, Rejected };

// Safetensors reader: every accepted tensor's view agrees with its header and is readable in full.
inline Outcome safetensors(const uint8_t* data, size_t size) {
  try {
    SafeTensors st = SafeTensors::from_bytes(data, size, "fuzz.safetensors");
    for (const std::string& name : st.names()) {
      const TensorInfo& info = st.info(name);
      Tensor t = st.get(name);
      int64_t n = 1;
      for (int64_t d : info.shape) n *= d;
      if (t.ndim > 0 && t.numel() != n) throw PropertyViolation("tensor '" + name + "': view size differs from header");
      volatile float sink = 0;
      for (int64_t i = 0; i < (t.ndim > 0 ? t.numel() : 0); ++i) sink = sink + t.data[i];  // ASan checks bounds
      (void)sink;
    }
    return Outcome::Accepted;
  } catch (const Error&) {
    return Outcome::Rejected;
  }
}

// Config parser: an accepted config round-trips (parse(serialise(c)) serialises identically).
inline Outcome config(const uint8_t* data, size_t size) {
  ModelConfig c;
  try {
    c = parse_config(std::string(reinterpret_cast<const char*>(data), size), "fuzz/config.json");
  } catch (const Error&) {
    return Outcome::Rejected;
  }
  const std::string once = config_to_json(c);
  std::string twice;
  try {
    twice = config_to_json(parse_config(once, "fuzz/roundtrip.json"));
  } catch (const Error& e) {
    throw PropertyViolation(std::string("accepted config serialises to a rejected one: ") + e.what());
  }
  if (once != twice) throw PropertyViolation("config does not round-trip");
  return Outcome::Accepted;
}

// Vocabulary + tokenizer. Input: vocab.txt bytes, NUL, instruction (without a NUL: a fixed one).
// An accepted encoding has 1..max_tokens ids, each a valid index.
inline Outcome tokenizer(const uint8_t* data, size_t size) {
  const char* p = reinterpret_cast<const char*>(data);
  const void* nul = size ? std::memchr(p, 0, size) : nullptr;
  const size_t vsize = nul ? static_cast<size_t>(static_cast<const char*>(nul) - p) : size;
  const std::string vocab(p, vsize);
  const std::string instruction = nul ? std::string(p + vsize + 1, size - vsize - 1) : std::string("pick the red cube");
  try {
    Tokenizer tok = Tokenizer::from_text(vocab, "fuzz/vocab.txt");
    tok.set_warnings(false);
    std::vector<int> ids;
    const int max_tokens = 16;
    tok.encode(instruction, max_tokens, ids);
    if (ids.empty() || static_cast<int>(ids.size()) > max_tokens) throw PropertyViolation("token count out of range");
    for (int id : ids)
      if (id < 0 || id >= tok.size()) throw PropertyViolation("token id outside the vocabulary");
    return Outcome::Accepted;
  } catch (const Error&) {
    return Outcome::Rejected;
  }
}

// Episode reader. The first byte selects what the rest is: 0 an .npy file, 1 an episode.json, 2 a
// whole episode folder (episode.json, state.npy, actions.npy, chunks.npy, time.npy, images.npy,
// separated by the 4 bytes "\n--\n"). An accepted episode's arrays have the sizes it states.
inline Outcome episode(const uint8_t* data, size_t size) {
  if (size == 0) return Outcome::Rejected;
  static const char* const parts[] = {"episode.json", "state.npy", "actions.npy", "chunks.npy", "time.npy", "images.npy"};
  const int mode = data[0] % 3;
  const uint8_t* b = data + 1;
  const size_t n = size - 1;
  try {
    if (mode == 0) {
      sim::NpyArray a = sim::parse_npy(b, n, "fuzz.npy");
      if (a.bytes.size() != a.count() * a.element_size()) throw PropertyViolation("npy payload size");
      return Outcome::Accepted;
    }
    sim::EpisodeFiles files;
    if (mode == 1) {
      files["episode.json"].assign(b, b + n);
    } else {
      static const uint8_t sep[4] = {'\n', '-', '-', '\n'};
      size_t part = 0, start = 0;
      for (size_t i = 0; i + 4 <= n && part + 1 < std::size(parts); ++i) {
        if (std::equal(sep, sep + 4, b + i)) {
          files[parts[part++]].assign(b + start, b + i);
          start = i + 4;
          i += 3;
        }
      }
      files[parts[part]].assign(b + start, b + n);
    }
    const sim::RecordedEpisode e = sim::parse_episode(files, "fuzz-episode");
    const size_t T = e.records;
    if (e.state.size() != T * 8 || e.actions.size() != T * 7 || e.chunks.size() != T * size_t(e.horizon) * 7 ||
        e.time_s.size() != T)
      throw PropertyViolation("episode array sizes");
    if (!e.images.empty() && e.images.size() != T * size_t(e.image_size) * e.image_size * 3)
      throw PropertyViolation("episode image size");
    return Outcome::Accepted;
  } catch (const sim::SimError&) {
    return Outcome::Rejected;
  }
}

// evla run-op's attribute and tensor handling (kernels/cpu/op_registry.h). Input: one byte choosing
// the op, the attributes as "key=value" lines, the 4 bytes "\n--\n", then a safetensors file with
// the op's input tensors. A rejection is an Error (the attribute parser, the safetensors reader,
// the op's shape checks); an accepted op's outputs hold as many values as their shapes say.
// Inputs over 2^16 values are rejected unrun, to keep each run short.
inline Outcome run_op(const uint8_t* data, size_t size) {
  if (size == 0) return Outcome::Rejected;
  static const std::vector<std::string> ops = cpu::op_names();
  const std::string op = ops[data[0] % ops.size()];
  const std::string rest(reinterpret_cast<const char*>(data) + 1, size - 1);
  const size_t sep = rest.find("\n--\n");
  const std::string attr_text = rest.substr(0, sep);
  const std::string file = sep == std::string::npos ? std::string() : rest.substr(sep + 4);
  try {
    cpu::OpAttrs attrs;
    size_t pos = 0;
    while (pos < attr_text.size()) {
      size_t nl = attr_text.find('\n', pos);
      if (nl == std::string::npos) nl = attr_text.size();
      const std::string line = attr_text.substr(pos, nl - pos);
      pos = nl + 1;
      const size_t eq = line.find('=');
      if (eq == std::string::npos || eq == 0 || attrs.count(line.substr(0, eq))) return Outcome::Rejected;
      attrs[line.substr(0, eq)] = line.substr(eq + 1);
    }
    SafeTensors st;
    cpu::OpInputs inputs;
    int64_t total = 0;
    if (!file.empty()) {
      st = SafeTensors::from_bytes(reinterpret_cast<const uint8_t*>(file.data()), file.size(), "fuzz/in.safetensors");
      for (const std::string& n : st.names()) {
        inputs[n] = st.get(n);
        total += inputs[n].numel();
        if (total > (1 << 16)) return Outcome::Rejected;
      }
    }
    static ThreadPool pool(1);
    const cpu::OpOutputs out = cpu::run_named_op(op, inputs, attrs, pool);
    for (const auto& [name, t] : out) {
      int64_t n = 1;
      for (int64_t d : t.shape) n *= d;
      if (n != static_cast<int64_t>(t.data.size())) throw PropertyViolation("run-op output '" + name + "': shape and size differ");
    }
    return Outcome::Accepted;
  } catch (const Error&) {
    return Outcome::Rejected;
  }
}

// evla serve's observation decoder (serve/): a msgpack message read by MsgDocument and mapped by
// the default mapping of a model with two 4 x 6 cameras and an 8-value state (the seeds'
// layout: tests/fuzz/msgpack_min.py). An accepted observation's image views lie inside the
// message and are read in full, its state is finite, its prompt non-empty and within the limit.
inline Outcome serve(const uint8_t* data, size_t size) {
  static const ModelConfig config = [] {
    ModelConfig c;
    c.image = ImageConfig{4, 6, 2};
    c.head.state_dim = 8;
    c.head.action_dim = 7;
    return c;
  }();
  static serve::ObservationMapper mapper(serve::default_mapping(config), config);
  static serve::MsgDocument doc;
  try {
    doc.parse({data, size});
    mapper.map(doc);
  } catch (const Error&) {
    return Outcome::Rejected;
  }
  const Observation o = mapper.observation();
  const size_t image_bytes = size_t(config.image.height) * config.image.width * 3;
  volatile unsigned sink = 0;
  for (const ImageView& im : o.images) {
    if (im.data < data || im.data + image_bytes > data + size) throw PropertyViolation("image view outside the message");
    for (size_t i = 0; i < image_bytes; ++i) sink = sink + im.data[i];
  }
  (void)sink;
  if (o.state.size() != 8) throw PropertyViolation("state size");
  for (float v : o.state)
    if (!std::isfinite(v)) throw PropertyViolation("non-finite state accepted");
  if (o.instruction.empty() || o.instruction.size() > serve::max_prompt_bytes()) throw PropertyViolation("prompt size");
  return Outcome::Accepted;
}

// evla serve --protocol gr00t's request router and observation decoder (serve/gr00t_protocol.h,
// gr00t_observation.h, gr00t_msgpack.h): a request routed without a session and, for get_action,
// its observation mapped by the default mapping of the model above (video front / wrist, state
// eef (6) + gripper (2); the seeds' layout: tests/fuzz/msgpack_min.py). An accepted observation's
// image views lie inside the message and are read in full, its state is finite, its prompt
// non-empty and within the limit.
inline Outcome serve_gr00t(const uint8_t* data, size_t size) {
  static const ModelConfig config = [] {
    ModelConfig c;
    c.image = ImageConfig{4, 6, 2};
    c.head.state_dim = 8;
    c.head.action_dim = 7;
    return c;
  }();
  static serve::Gr00tObservationMapper mapper(serve::default_mapping(config), config);
  static serve::MsgDocument doc;
  serve::Gr00tRequest r;
  try {
    bool unauthorized = false;
    r = serve::route_gr00t_request(doc, {data, size}, serve::Gr00tProtocolOptions{}, unauthorized);
    if (r.endpoint != serve::Gr00tEndpoint::GetAction) return Outcome::Accepted;
    mapper.map(doc, r.observation);
  } catch (const Error&) {
    return Outcome::Rejected;
  }
  const Observation o = mapper.observation();
  const size_t image_bytes = size_t(config.image.height) * config.image.width * 3;
  volatile unsigned sink = 0;
  for (const ImageView& im : o.images) {
    if (im.data < data || im.data + image_bytes > data + size) throw PropertyViolation("image view outside the message");
    for (size_t i = 0; i < image_bytes; ++i) sink = sink + im.data[i];
  }
  (void)sink;
  if (o.state.size() != 8) throw PropertyViolation("state size");
  for (float v : o.state)
    if (!std::isfinite(v)) throw PropertyViolation("non-finite state accepted");
  if (o.instruction.empty() || o.instruction.size() > serve::max_prompt_bytes()) throw PropertyViolation("prompt size");
  return Outcome::Accepted;
}

}  // namespace evla::fuzz
