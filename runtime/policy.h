// The Policy API: load a model directory, then step(observation) -> action chunk, with no heap
// allocation after the first step. Hooks (the scheduler) attach with set_hooks.
#pragma once
#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "runtime/hooks.h"
#include "runtime/observation.h"
#include "core/thread_pool.h"
#include "runtime/tokenizer.h"
#include "runtime/vla_model.h"

namespace evla::vk {
class Context;
}

namespace evla {

struct PolicyOptions {
  int threads = 0;              // 0: all cores
  std::string backend = "cpu";  // cpu | auto | vulkan (docs/VULKAN.md, "Choosing the backend")
  int vulkan_device = -1;       // >= 0: that Vulkan device (else EVLA_VULKAN_DEVICE, else ranked)
  bool vulkan_validation = false;  // the Khronos validation layer (must be installed)
  bool vulkan_f16 = false;         // linear weights as F16 on the device (16-bit storage)
  std::string vulkan_cpu_segments;  // groups kept on the CPU: vision,llm,head (debugging)
  bool vulkan_timestamps = false;   // time every dispatch (traces: vk::ContextOptions::timestamps)
  // >= 0: replaces the config's head.noise_scale (x^0 = scale * N(0, I)); < 0: the config's.
  float noise_scale = -1.f;
  // A Vulkan context to use instead of creating one (borrowed; must outlive the policy). Tests
  // share one context under the validation layer this way. A context has one queue and one
  // fence: policies that share it must step from one thread (one policy per thread otherwise).
  vk::Context* vulkan_context = nullptr;
  // Verify model.safetensors against <dir>/checksum.txt when that file exists (--no-checksum).
  bool verify_checksum = true;
  // A thread pool to use instead of creating one of `threads` (borrowed; must outlive the
  // policy). Policies that share a pool must step one at a time (evla serve's step thread).
  ThreadPool* pool = nullptr;
};

class Policy {
 public:
  // Bytes of the last instruction kept without allocating (a longer one allocates once).
  static constexpr size_t kInstructionReserve = 1024;

  // Loads <dir>/config.json, model.safetensors, vocab.txt; every error names the file.
  static std::unique_ptr<Policy> load(const std::string& dir, const PolicyOptions& options = {});

  // Starts an episode: fills the initial-noise buffer x^0 from the seed (core/noise.h),
  // times noise_scale().
  void reset(uint64_t seed);
  // Sets x^0 explicitly (golden tests, replay), used as given (not scaled). n = horizon * action_dim.
  void set_noise(std::span<const float> x0);
  std::span<const float> noise() const { return noise_; }  // x^0 of the next step
  float noise_scale() const { return noise_scale_; }  // head.noise_scale or the load option

  // One control step. Validates the observation (sizes, finite state, non-empty instruction),
  // runs the plan, writes the un-normalised chunk. Throws evla::Error naming the bad field.
  void step(const Observation& obs, ActionChunk& out);

  void set_hooks(ExecutionHooks* hooks) { hooks_ = hooks; }
  VlaModel& model() { return *model_; }
  const VlaModel& model() const { return *model_; }
  const Tokenizer& tokenizer() const { return tok_; }
  ThreadPool& pool() { return *pool_; }
  ActionChunk make_chunk() const;
  const std::string& directory() const { return dir_; }
  // "cpu" or "vulkan (<device name>)".
  const std::string& backend_name() const { return backend_; }
  // Why the policy is not (entirely) on the requested backend: auto falling back to the CPU,
  // segment groups kept on the CPU. "" otherwise; Policy::load also prints it to stderr.
  const std::string& backend_log() const { return backend_log_; }
  ~Policy();

 private:
  Policy() = default;
  void validate(const Observation& obs) const;
  void open_vulkan(const PolicyOptions& options);
  std::string dir_, backend_, backend_log_;
  std::unique_ptr<vk::Context> own_context_;  // declared before model_: destroyed after it
  std::unique_ptr<ThreadPool> own_pool_;
  ThreadPool* pool_ = nullptr;  // own_pool_ or PolicyOptions::pool
  std::unique_ptr<VlaModel> model_;
  Tokenizer tok_;
  ExecutionHooks* hooks_ = nullptr;
  std::string last_instruction_;
  std::vector<int> ids_;
  std::vector<float> noise_;
  float noise_scale_ = 1.f;
};

}  // namespace evla
