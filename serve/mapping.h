// Which keys of a client's observation dict feed the model, and under which key the action chunk
// goes back: the mapping file (JSON, docs/SERVE.md "Mapping file"). The defaults fit openpi-style
// keys and the simulator (docs/SIM.md): observation/image, observation/wrist_image,
// observation/state, prompt, reset; actions.
#pragma once
#include <string>
#include <string_view>
#include <vector>

#include <nlohmann/json_fwd.hpp>

#include "runtime/config.h"
#include "runtime/observation.h"
#include "serve/msgpack_doc.h"

namespace evla::serve {

// Reset the episode when the state moves more than `max` (state units) between two calls of a
// session in any of `indices`: a robot back at its start pose is a new episode.
struct StateJump {
  std::vector<int> indices;
  double max = 0;  // <= 0: off
  bool enabled() const { return max > 0 && !indices.empty(); }
};

// One key of GR00T's nested observation or action dict and the values it holds (its last
// dimension D of (B, T, D)).
struct KeyDim {
  std::string key;
  int dim = 0;
};

// GR00T's keys (the "gr00t" object of the mapping file, docs/SERVE.md "GR00T"): one video key
// per model camera (observation["video"][key]), the state keys whose values are concatenated in
// order into the model's state, the language key, and the action keys the chunk is split into
// (consecutive action columns, in order).
struct Gr00tKeys {
  std::vector<std::string> video;
  std::vector<KeyDim> state, action;
  std::string language = "annotation.human.task_description";
};

struct Mapping {
  std::vector<std::string> cameras;  // one key per model camera, in the model's order
  std::vector<std::string> state;    // float arrays concatenated in this order into the state
  std::string prompt = "prompt";     // the instruction (a string)
  std::string default_prompt;        // used when the prompt key is absent ("": the key is required)
  std::string reset = "reset";       // true: this call starts a new episode
  // Optional with reset true: the new episode's noise seed and expected length (the progress
  // signal's T), so a remote evaluation's episodes equal in-process ones (evla eval --remote).
  std::string episode_seed = "episode_seed";
  std::string episode_steps = "episode_steps";
  std::string actions = "actions";   // the response key of the action chunk
  StateJump state_jump;
  double control_hz = 10;                               // reported in the metadata
  std::vector<std::string> action_names, action_units;  // reported in the metadata ({} or action_dim each)
  Gr00tKeys gr00t;                                      // --protocol gr00t
};

// The defaults for a model (the camera keys for its camera count; the simulator's action names,
// units and state-jump bound when its state and action sizes are the simulator's).
Mapping default_mapping(const ModelConfig& c);
// Parses a mapping file's JSON text over the defaults (every key optional); `source` names the
// file in every error, with the key: "<source>: cameras: 1 key(s), the model has 2 cameras".
Mapping parse_mapping(std::string_view json_text, const std::string& source, const ModelConfig& c);
Mapping load_mapping(const std::string& path, const ModelConfig& c);
nlohmann::json mapping_to_json(const Mapping& m);

// The longest prompt accepted, in bytes: what the policy keeps without allocating.
size_t max_prompt_bytes();

// A new episode's parameters from the client; unset ones take the server's --seed / --episode-steps.
struct EpisodeStart {
  bool has_seed = false, has_steps = false;
  uint64_t seed = 0;
  int steps = 0;
};
constexpr int64_t kMaxEpisodeSteps = 1000000;

// One session's view of a decoded observation: image views into the message, the state copied
// into a float buffer, the prompt, the reset flag. Buffers are sized once at construction.
class ObservationMapper {
 public:
  ObservationMapper(Mapping m, const ModelConfig& c);
  // Reads the mapped keys of `doc` (a msgpack map). Throws evla::Error naming the key: missing,
  // wrong type or dtype, wrong rank or shape, image size other than the model's, state of the
  // wrong length or not finite, empty or overlong prompt, a reset value other than a boolean.
  // Keys the mapping does not name are ignored. The views stay valid while `doc`'s bytes do.
  void map(const MsgDocument& doc);
  Observation observation() const { return Observation{images_, state_, prompt_}; }
  bool reset_requested() const { return reset_; }
  // The episode_seed / episode_steps values of the last map() (only ever set with reset true).
  const EpisodeStart& episode_start() const { return episode_; }
  const Mapping& mapping() const { return m_; }

 private:
  Mapping m_;
  int height_, width_, state_dim_;
  std::vector<ImageView> images_;
  std::vector<float> state_;
  std::string_view prompt_;
  bool reset_ = false;
  EpisodeStart episode_;
};

// Reads an episode parameter at node `i` (a non-negative msgpack integer or numpy integer scalar;
// steps in 1..kMaxEpisodeSteps) into `e`. Errors name `field`. Shared by both protocols.
void read_episode_seed(const MsgDocument& doc, uint32_t i, std::string_view field, EpisodeStart& e);
void read_episode_steps(const MsgDocument& doc, uint32_t i, std::string_view field, EpisodeStart& e);

}  // namespace evla::serve
