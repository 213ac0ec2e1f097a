// Shared by the subcommands: where the model comes from (--model DIR or --config FILE with random
// weights) and a synthetic or recorded observation that owns its buffers.
#pragma once
#include <CLI/CLI.hpp>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "runtime/observation.h"
#include "runtime/policy.h"

namespace evla::eval {

struct ModelSource {
  std::string model_dir;    // --model
  std::string config_path;  // --config (random weights, seed --weights-seed)
  uint64_t weights_seed = 1;
  int64_t memory_limit_mib = 0;  // --memory-limit (0: the machine's physical memory)
  void add_options(CLI::App* app);
  // Resolves to a model directory (writing a random one under the temp dir for --config).
  std::string resolve() const;
};

struct OwnedObservation {
  OwnedObservation() = default;
  // Copies re-point the image views at their own pixels.
  OwnedObservation(const OwnedObservation& o) { *this = o; }
  OwnedObservation& operator=(const OwnedObservation& o) {
    pixels = o.pixels;
    views = o.views;
    for (size_t i = 0; i < views.size(); ++i) views[i].data = pixels[i].data();
    state = o.state;
    instruction = o.instruction;
    return *this;
  }
  OwnedObservation(OwnedObservation&&) = default;  // vector moves keep the pixel storage
  OwnedObservation& operator=(OwnedObservation&&) = default;
  std::vector<std::vector<uint8_t>> pixels;
  std::vector<ImageView> views;
  std::vector<float> state;
  std::string instruction;
  Observation view() const { return Observation{views, state, instruction}; }
};

// Random models for --config live in a private folder, TMPDIR/evla-<uid> (created with mode 0700;
// refused when it is a symlink, another user's, or open to group or others), so nobody else can
// plant a link at a path evla writes. Returns that folder.
std::string private_temp_root();
// A config name as a path component: [A-Za-z0-9._-] kept, every other byte '_', no leading '.',
// at most 64 bytes ("a/../../x" -> "a_.._.._x").
std::string sanitize_name(const std::string& name);
// The folder of the random model of `c` and `seed`: private_temp_root()/random-<name>-<seed>.
std::string random_model_path(const ModelConfig& c, uint64_t seed);
// Writes the random model into a fresh mkdtemp folder in the private root (with `marker_text`
// in evla-bench-complete when not empty) and then moves it to random_model_path: a reader never
// sees a half-written model. Returns the final folder.
std::string publish_random_model(const ModelConfig& c, uint64_t seed, const std::string& marker_text = "");

// The weights' memory of a config, counted from its tensor shapes before anything is allocated
// (4 bytes per parameter: a lower bound of what writing and running the model takes), and the
// part that dominates it, named by its config fields.
struct MemoryEstimate {
  double bytes = 0;
  std::string driver;  // e.g. "llm.layers (4096) x 288.0 MiB per layer (llm.width 8192, llm.mlp 22016)"
};
MemoryEstimate estimate_model_memory(const ModelConfig& c, int vocab_size);
// Throws Error("<source>: <driver field>: ...") when the estimate exceeds `limit_bytes`.
void check_memory_limit(const ModelConfig& c, const std::string& source, double limit_bytes);
// The machine's physical memory in bytes (the default --memory-limit).
double physical_memory_bytes();

// A deterministic synthetic observation matching the model's config.
OwnedObservation synthetic_observation(const Policy& p, uint64_t seed);
// An observation from a safetensors file (tests/data/golden_*/io.safetensors layout:
// input.image.{c} [H, W, 3] values 0..255, input.state, metadata "instruction").
OwnedObservation load_observation(const std::string& path);

}  // namespace evla::eval
