// The model config (models/<name>/config.json), parsed and validated as docs/MODEL.md defines.
#pragma once
#include <string>
#include <vector>

namespace evla {

enum class HeadType { FlowDit, DdimDit };
// ddim_dit condition from z: the mean over the tokens, or the last token's z (CogACT's cognition
// feature: in the causal LLM the last token attends to every token).
enum class HeadPool { Mean, Last };

struct ImageConfig { int height = 64, width = 64, cameras = 1; };
struct VisionConfig { int patch = 8, width = 128, layers = 4, heads = 4, mlp = 512; float eps = 1e-6f; };
struct LlmConfig {
  int width = 192, layers = 8, heads = 6, kv_heads = 2, head_dim = 32, mlp = 512;
  float rope_theta = 10000.f, eps = 1e-6f;
  int max_text_tokens = 16;
};
struct HeadConfig {
  HeadType type = HeadType::FlowDit;
  int width = 128, layers = 4, heads = 4, mlp = 512;
  float eps = 1e-6f;
  int steps = 4, horizon = 16, action_dim = 7, state_dim = 8;
  int train_timesteps = 1000;
  float beta_start = 1e-4f, beta_end = 0.02f;
  float cfg_scale = 1.f, clip_sample = 0.f;
  // x^0 = noise_scale * N(0, I) (docs/MODEL.md, "Initial noise"): 1 samples the trained
  // distribution; below 1 moves the start towards its centre (0: one deterministic chunk).
  float noise_scale = 1.f;
  HeadPool pool = HeadPool::Mean;  // ddim_dit only
  // The head's state input also carries the state change since the camera frames the backbone
  // last encoded (docs/MODEL.md, "State since vision"): zero when the vision segment ran this
  // step, the robot's motion since then when the scheduler reuses z_bar.
  bool state_since_vision = false;
  int state_input_dim() const { return state_since_vision ? 2 * state_dim : state_dim; }
};
struct Normalization {
  std::vector<float> state_mean, state_std, action_mean, action_std;
};

struct ModelConfig {
  std::string name;
  ImageConfig image;
  VisionConfig vision;
  LlmConfig llm;
  HeadConfig head;
  Normalization norm;  // always filled (defaults mean 0, std 1) after parsing

  int patches_per_camera() const { return (image.height / vision.patch) * (image.width / vision.patch); }
  int vision_tokens() const { return image.cameras * patches_per_camera(); }
  int max_tokens() const { return vision_tokens() + llm.max_text_tokens; }
};

// Parses and validates JSON text; `source` (a file path) names the origin in every error,
// together with the offending field, e.g. "config.json: llm.kv_heads: 4 does not divide heads 6".
ModelConfig parse_config(const std::string& json_text, const std::string& source);
ModelConfig load_config(const std::string& path);
// Serialises back to JSON (used by tools and tests; round-trips through parse_config).
std::string config_to_json(const ModelConfig& c);
const char* head_type_name(HeadType t);
const char* head_pool_name(HeadPool p);

}  // namespace evla
