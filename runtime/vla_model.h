// The VLA model graph: vision encoder, LLM and action head as an explicit plan of segments
// (docs/MODEL.md), run with hooks. Every buffer lives in one arena sized from the config at load.
#pragma once
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "core/arena.h"
#include "runtime/config.h"
#include "runtime/hooks.h"
#include "kernels/kernels.h"
#include "runtime/observation.h"
#include "runtime/activations.h"
#include "runtime/segment_forward.h"
#include "runtime/packed_weights.h"
#include "runtime/safetensors.h"
#include "runtime/segment_device.h"
#include "core/thread_pool.h"
#include "runtime/weights.h"

namespace evla {

// The buffers segments read and write across the plan (SegmentIO views point into them): the
// LLM hidden ping-pong, z, the normalised state and x^0..x^M. In the arena on the CPU; in
// host-visible device memory when a SegmentDevice is attached.
using ModelIo = ModelIoT<Tensor>;

class VlaModel {
 public:
  // Takes ownership of the weights file; checks it against the config; reserves the arena.
  VlaModel(ModelConfig config, SafeTensors weights, ThreadPool& pool);

  const ModelConfig& config() const { return cfg_; }
  ThreadPool& pool() { return pool_; }
  const SafeTensors& weights_file() const { return st_; }
  int vocab_size() const { return w_.vocab_size; }

  // Inputs of the next run. Images: config.image.cameras views of the configured size (checked
  // by Policy). text ids: 1..max_text_tokens ids < vocab. state: normalised, state_dim floats.
  void set_images(std::span<const ImageView> images);
  void set_text(std::span<const int> ids);
  float* state_input() { return io_.state.data; }
  float* noise_input() { return io_.xs[0].data; }  // x^0, horizon x action_dim

  // Runs the plan; hooks may be null. The result is final_actions() (normalised).
  void run(ExecutionHooks* hooks);
  const Tensor& final_actions() const { return io_.xs[cfg_.head.steps]; }

  // The plan: vision, llm_layer(0..L-1), head_kv (flow_dit), head_prepare, head_step(0..M-1).
  // plan_index(s): the position of segment s in it (s must be in the plan).
  const std::vector<SegmentId>& plan() const { return plan_; }
  size_t plan_index(const SegmentId& s) const;
  std::span<const SegmentStats> last_stats() const { return stats_; }
  int tokens() const { return vis_tokens_ + n_text_; }
  // Analytic FLOPs of one segment for the current token count (docs/MODEL.md, "FLOPs").
  // `reused_rows` > 0: vision and LLM under first-camera reuse (that many prefix rows reused).
  double segment_flops(const SegmentId& s, int reused_rows = 0) const;
  double full_step_flops() const;
  // FLOPs per module for a full step: vision (incl. projector), llm, head.
  struct ModuleFlops { double vision = 0, llm = 0, head_kv = 0, head_prepare = 0, head_steps = 0; };
  ModuleFlops module_flops() const;

  size_t arena_bytes() const { return arena_.capacity(); }
  // Bytes of the weights repacked at load for the few-row GEMM (runtime/packed_weights.h).
  size_t packed_weight_bytes() const { return packed_.bytes(); }
  // Bytes of the weights file's pages given back after packing (the copies replace them).
  size_t released_weight_bytes() const { return packed_.released_bytes(); }
  size_t arena_used() const { return arena_.used(); }

  // ---- First-camera reuse (level-1 form `camera`, docs/SCHEDULER.md) ----
  // Camera 0's vision tokens are rows 0..prefix_rows()-1 of the causal LLM input, so their rows of
  // every layer, and their K/V, depend on that camera's frame alone. enable_prefix_reuse() (at
  // load: it allocates) keeps a copy of them, refreshed by every run that computes them;
  // reuse_prefix_next() makes the next run take them from that copy: camera 0's ViT is skipped
  // and each LLM layer computes only the rows after them. The outputs are those of a full run on
  // the cached frame of camera 0. Needs two or more cameras; an attached device keeps its own copy
  // (SegmentDevice::enable_prefix_reuse), so call it after attach_device.
  void enable_prefix_reuse();
  bool prefix_cached() const { return prefix_.valid; }
  void reuse_prefix_next();
  int prefix_rows() const { return cfg_.patches_per_camera(); }

  // Buffers a scheduler may read (valid between runs): z, the LLM hidden ping-pong, x^m.
  const Tensor& z() const { return io_.z; }
  const Tensor& step_state(int m) const { return io_.xs[m]; }

  // ---- devices (runtime/segment_device.h) ----
  // Moves the segment buffers (ModelIo) to `io` (same shapes; contents are not copied).
  void set_io(const ModelIo& io);
  const ModelIo& io() const { return io_; }
  // Hands segments to a device from now on (null: the CPU again). The device must have called
  // set_io with its host-visible buffers first.
  void attach_device(std::unique_ptr<SegmentDevice> device);
  SegmentDevice* device() const { return device_.get(); }
  // What a device needs to build its graph: the bound weights, the inputs, the ddim schedule.
  const ModelWeights& weights() const { return w_; }
  // flow_dit: row m = every block's adaLN modulation (layers x 6 width), the final one
  // (2 width), then the action encoder's timestep embedding temb(tau_m) (width) at head step m,
  // computed at load (an empty tensor for ddim_dit). Column offsets: flow_modulation_cols.
  const Tensor& flow_modulation() const { return flow_mod_; }
  std::span<const ImageView> images() const { return images_; }
  std::span<const int> text_ids() const { return {text_ids_.data(), static_cast<size_t>(n_text_)}; }
  int vision_tokens() const { return vis_tokens_; }
  // ddim_dit only: alpha_bar at train timestep i, and the M timesteps of the DDIM schedule.
  float alpha_bar(int i) const { return alpha_bar_[i]; }
  int ddim_timestep(int m) const { return ddim_timesteps_[m]; }
  DdimSchedule ddim_schedule() const { return {alpha_bar_, ddim_timesteps_}; }

 private:
  void alloc_buffers();
  SegmentIO segment_io(const SegmentId& s);
  void run_segment(const SegmentId& s, SegmentIO& io);
  void write_text_rows(const Tensor& out);  // the instruction embeddings, rows vis_tokens.. of out
  void precompute_flow_modulation();

  ModelConfig cfg_;
  SafeTensors st_;
  ModelWeights w_;
  PackedWeights packed_;  // few-row weights in the panel layout; w_'s `panels` point here
  ThreadPool& pool_;
  Arena arena_;
  std::vector<SegmentId> plan_;
  std::vector<SegmentStats> stats_;

  // Inputs.
  std::vector<ImageView> images_;
  int vis_tokens_ = 0, n_text_ = 0;
  std::vector<int> text_ids_;
  ModelIo io_;
  std::unique_ptr<SegmentDevice> device_;

  Activations<Tensor> act_;  // the segments' scratch (runtime/activations.h)
  // flow_dit: the adaLN modulation of every block and the final one, per head step m (row m:
  // layers x 6 Dh, then 2 Dh, then temb). The condition is a function of the step's timestep
  // alone, so it is computed once at load instead of streaming the ada weights at every step.
  Tensor flow_mod_;
  // head.state_since_vision: the normalised state when the vision segment last ran; head_prepare
  // gets state - vision_state_ in the second half of its state input.
  std::vector<float> vision_state_;
  void write_state_since_vision();
  // First-camera reuse: camera 0's rows of the vision output and of each layer's output and
  // K/V (post-RoPE), from the last run that computed them.
  struct PrefixCache {
    Arena arena;
    PrefixRows<Tensor> rows;
    bool enabled = false, valid = false;
  } prefix_;
  bool prefix_next_ = false;  // reuse_prefix_next() was called for the coming run
  int prefix_now_ = 0;        // rows reused in the running step (0: none)
  std::vector<float> alpha_bar_;           // ddim schedule, computed at load
  std::vector<int> ddim_timesteps_;
};

// Loads models/<name>/: config.json, model.safetensors (checked against each other).
std::unique_ptr<VlaModel> load_model(const std::string& dir, ThreadPool& pool);

}  // namespace evla
