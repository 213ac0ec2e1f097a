// Reads an episode recorded by `evla sim --record` (sim/record.h): NPY v1 arrays and episode.json.
// Everything is validated: the NPY magic, version, header dictionary, dtype, shape against the
// file size, and the arrays against each other and against episode.json. Every error names the
// file (and the field or array), since recordings come from other machines and other tools.
#pragma once
#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace evla::sim {

struct NpyArray {
  std::string descr;           // "|u1", "<f4" or "<f8" (the dtypes write_npy produces)
  std::vector<size_t> shape;   // C order
  std::vector<uint8_t> bytes;  // little-endian payload, element_size() * count() bytes
  size_t count() const;        // product of shape (1 for a scalar)
  size_t element_size() const;
};

// Parses an in-memory .npy file; `source` names it in errors.
NpyArray parse_npy(const uint8_t* data, size_t size, const std::string& source);
NpyArray read_npy(const std::string& path);

struct RecordedEpisode {
  std::string task, variant, instruction;
  uint64_t seed = 0;
  bool success = false;
  int image_size = 0, horizon = 0, execute_actions = 0;
  size_t records = 0;           // T: agent calls recorded
  std::vector<uint8_t> images;  // [T, S, S, 3] front camera (empty when not recorded)
  std::vector<uint8_t> wrist;   // [T, S, S, 3] wrist camera (empty when not recorded)
  std::vector<float> state;     // [T, 8]
  std::vector<float> actions;   // [T, 7]
  std::vector<float> chunks;    // [T, horizon, 7]
  std::vector<double> time_s;   // [T]
  const uint8_t* image(size_t t) const { return images.data() + t * size_t(image_size) * image_size * 3; }
  const float* state_at(size_t t) const { return state.data() + t * 8; }
  const float* chunk_at(size_t t) const { return chunks.data() + t * size_t(horizon) * 7; }
};

// The files of one episode folder by name ("episode.json", "state.npy", ...), as bytes; files not
// present are simply absent. Parsing from memory lets the fuzzer reach every check.
using EpisodeFiles = std::map<std::string, std::vector<uint8_t>>;
RecordedEpisode parse_episode(const EpisodeFiles& files, const std::string& dir);
// Reads DIR/episode.json, state.npy, actions.npy, chunks.npy, time.npy and, if present, images.npy
// and wrist.npy. Throws SimError naming the file for anything missing, malformed or inconsistent.
RecordedEpisode read_episode(const std::string& dir);

}  // namespace evla::sim
