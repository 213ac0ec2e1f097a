#include "runtime/policy.h"

#include <cmath>
#include <cstring>
#include <cstdio>
#include <filesystem>

#include "kernels/kernels.h"
#include "runtime/checksum.h"
#include "core/error.h"
#include "core/noise.h"
#include "runtime/vulkan_graph.h"
#if EVLA_HAVE_VULKAN
#include "kernels/vulkan/backend.h"
#else
namespace evla::vk {
class Context {};  // never created in a build without the Vulkan backend
}  // namespace evla::vk
#endif

namespace evla {

Policy::~Policy() = default;

std::unique_ptr<Policy> Policy::load(const std::string& dir, const PolicyOptions& options) {
  namespace fs = std::filesystem;
  std::unique_ptr<Policy> p(new Policy());
  p->dir_ = dir;
  if (options.backend != "cpu" && options.backend != "auto" && options.backend != "vulkan")
    throw Error("backend '" + options.backend + "': expected cpu, auto or vulkan");
  p->backend_ = "cpu";
  cpu::init_blas_single_thread();
  if (options.pool) {
    p->pool_ = options.pool;
  } else {
    p->own_pool_ = std::make_unique<ThreadPool>(options.threads);
    p->pool_ = p->own_pool_.get();
  }
  if (options.verify_checksum) verify_model_checksum(dir);
  p->model_ = load_model(dir, *p->pool_);
  const std::string vocab = (fs::path(dir) / "vocab.txt").string();
  p->tok_ = Tokenizer::load(vocab);
  if (p->tok_.size() != p->model_->vocab_size())
    throw Error(vocab + ": " + std::to_string(p->tok_.size()) + " words, but llm.embed.weight has " +
                std::to_string(p->model_->vocab_size()) + " rows");
  if (options.backend != "cpu") p->open_vulkan(options);
  if (!p->backend_log_.empty()) std::fprintf(stderr, "%s\n", p->backend_log_.c_str());
  const auto& h = p->model_->config().head;
  if (!(options.noise_scale < 0.f) && !std::isfinite(options.noise_scale))  // NaN too
    throw Error("noise scale: " + std::to_string(options.noise_scale) + " is not finite");
  p->noise_scale_ = options.noise_scale >= 0.f ? options.noise_scale : h.noise_scale;
  p->noise_.resize(static_cast<size_t>(h.horizon) * h.action_dim);
  p->ids_.reserve(p->model_->config().llm.max_text_tokens + 1);
  p->last_instruction_.reserve(kInstructionReserve);
  p->reset(0);
  return p;
}

// --backend auto|vulkan (docs/VULKAN.md, "Choosing the backend"): under auto every failure
// leaves the policy on the CPU with one log line; under vulkan it is an error.
void Policy::open_vulkan(const PolicyOptions& options) {
#if EVLA_HAVE_VULKAN
  const bool strict = options.backend == "vulkan";
  vk::Context* ctx = options.vulkan_context;
  try {
    if (!ctx) {
      vk::ContextOptions co;
      co.device_index = options.vulkan_device;
      co.validation = co.require_validation = options.vulkan_validation;
      co.timestamps = options.vulkan_timestamps;
      co.device_pool_bytes = 1ull << 20;  // the model sizes its own pools
      std::string log;
      own_context_ = vk::open_backend(options.backend, co, &log);
      backend_log_ = log;
      if (!own_context_) return;  // auto chose the CPU (log says why)
      ctx = own_context_.get();
    }
    VulkanGraphOptions go;
    go.f16_weights = options.vulkan_f16;
    go.cpu_segments = options.vulkan_cpu_segments;
    auto graph = std::make_unique<VulkanGraph>(*ctx, *model_, go);
    backend_ = graph->name();
    backend_log_ = graph->fallback_log();
    model_->attach_device(std::move(graph));
  } catch (const vk::VulkanError& e) {
    if (strict) throw;
    // The graph may have moved the model's buffers: reload on the CPU from scratch.
    model_->attach_device(nullptr);
    model_ = load_model(dir_, *pool_);
    own_context_.reset();
    backend_ = "cpu";
    backend_log_ = std::string("backend auto: using the CPU (") + e.what() + ")";
  }
#else
  if (options.backend == "vulkan")
    throw Error("backend vulkan: this evla was built without the Vulkan backend (EVLA_VULKAN=OFF)");
  backend_log_ = "backend auto: using the CPU (built without the Vulkan backend)";
#endif
}

void Policy::reset(uint64_t seed) {
  fill_normal(seed, noise_.data(), static_cast<int64_t>(noise_.size()));
  if (noise_scale_ != 1.f)
    for (float& v : noise_) v *= noise_scale_;
}

void Policy::set_noise(std::span<const float> x0) {
  if (x0.size() != noise_.size())
    throw Error("noise: " + std::to_string(x0.size()) + " values, expected horizon x action_dim = " +
                std::to_string(noise_.size()));
  std::copy(x0.begin(), x0.end(), noise_.begin());
}

ActionChunk Policy::make_chunk() const {
  const auto& h = model_->config().head;
  ActionChunk c;
  c.horizon = h.horizon;
  c.action_dim = h.action_dim;
  c.data.assign(static_cast<size_t>(h.horizon) * h.action_dim, 0.f);
  return c;
}

void Policy::validate(const Observation& obs) const {
  const ModelConfig& c = model_->config();
  if (static_cast<int>(obs.images.size()) != c.image.cameras)
    throw Error("observation.images: " + std::to_string(obs.images.size()) +
                " images, the model expects " + std::to_string(c.image.cameras) + " (image.cameras)");
  for (size_t i = 0; i < obs.images.size(); ++i) {
    const ImageView& im = obs.images[i];
    if (!im.data) throw Error("observation.images[" + std::to_string(i) + "]: no pixel data");
    if (im.height != c.image.height || im.width != c.image.width)
      throw Error("observation.images[" + std::to_string(i) + "]: " + std::to_string(im.height) +
                  "x" + std::to_string(im.width) + " pixels, the model expects " +
                  std::to_string(c.image.height) + "x" + std::to_string(c.image.width));
  }
  if (static_cast<int>(obs.state.size()) != c.head.state_dim)
    throw Error("observation.state: " + std::to_string(obs.state.size()) +
                " values, the model expects " + std::to_string(c.head.state_dim) + " (head.state_dim)");
  for (size_t i = 0; i < obs.state.size(); ++i)
    if (!std::isfinite(obs.state[i]))
      throw Error("observation.state[" + std::to_string(i) + "] is " +
                  (std::isnan(obs.state[i]) ? "NaN" : "infinite"));
  if (obs.instruction.empty()) throw Error("observation.instruction is empty");
}

void Policy::step(const Observation& obs, ActionChunk& out) {
  validate(obs);
  const ModelConfig& c = model_->config();
  // Tokenise only when the instruction changes; a steady instruction costs a compare. Neither
  // allocates (ids_ and last_instruction_ are reserved at load) unless the instruction is longer
  // than kInstructionReserve bytes or has a word new to the vocabulary (its one-time warning).
  if (obs.instruction != last_instruction_ || ids_.empty()) {
    tok_.encode(obs.instruction, c.llm.max_text_tokens, ids_);
    last_instruction_.assign(obs.instruction);
  }
  model_->set_images(obs.images);
  model_->set_text(ids_);
  float* s = model_->state_input();
  for (int i = 0; i < c.head.state_dim; ++i)
    s[i] = (obs.state[i] - c.norm.state_mean[i]) / c.norm.state_std[i];
  std::memcpy(model_->noise_input(), noise_.data(), noise_.size() * sizeof(float));
  model_->run(hooks_);
  const Tensor& x = model_->final_actions();
  const size_t n = static_cast<size_t>(c.head.horizon) * c.head.action_dim;
  // Check before writing: a non-finite chunk is never handed out, not even in the caller's buffer.
  for (size_t i = 0; i < n; ++i) {
    const size_t d = i % static_cast<size_t>(c.head.action_dim);
    if (!std::isfinite(x.data[i] * c.norm.action_std[d] + c.norm.action_mean[d]))
      throw Error("policy: the action chunk is not finite (element " + std::to_string(i) +
                  "); refusing to return it");
  }
  if (out.data.size() != n) {
    out.horizon = c.head.horizon;
    out.action_dim = c.head.action_dim;
    out.data.resize(n);
  }
  for (int k = 0; k < c.head.horizon; ++k)
    for (int d = 0; d < c.head.action_dim; ++d) {
      const size_t i = static_cast<size_t>(k) * c.head.action_dim + d;
      out.data[i] = x.data[i] * c.norm.action_std[d] + c.norm.action_mean[d];
    }
}

}  // namespace evla
