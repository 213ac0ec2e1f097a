// The Vulkan backend of the one forward (runtime/segment_forward.h): each op records its compute
// shader into a command buffer (kernels/vulkan/ops.h), run later as the segment. Views are vk::Mats,
// vectors vk::Buffers, linear layers a device matrix (F32 or F16) and a bias buffer.
#pragma once
#if EVLA_HAVE_VULKAN
#include <memory>
#include <string>
#include <vector>

#include "core/error.h"
#include "kernels/vulkan/context.h"
#include "kernels/vulkan/ops.h"
#include "runtime/weights.h"

namespace evla {

namespace vk {
// Two passes over one allocation list (plan_io, plan_activations, ...): the first (no pool)
// measures, the second allocates from a pool of exactly that size, so pools are sized at load
// and never grow.
class PoolPlanner {
 public:
  using Mat = vk::Mat;
  explicit PoolPlanner(Pool* pool = nullptr) : pool_(pool) {}
  Buffer alloc(uint64_t bytes) {
    if (pool_) return pool_->alloc(bytes);
    Buffer b;
    b.offset = total_;
    b.size = (bytes + 3) & ~uint64_t{3};
    total_ += (bytes + 255) / 256 * 256;
    return b;
  }
  Mat mat(int64_t rows, int64_t cols, const char* = nullptr) {
    return Mat(alloc(uint64_t(rows) * cols * 4), uint32_t(rows), uint32_t(cols));
  }
  bool real() const { return pool_ != nullptr; }
  uint64_t total() const { return total_ + 256; }

 private:
  Pool* pool_;
  uint64_t total_ = 0;
};
}  // namespace vk

struct DeviceLinear {
  vk::Mat w;
  vk::Buffer b;  // empty when the layer has no bias
};
struct DeviceWeightTypes {
  using Vec = vk::Buffer;
  using Mat = vk::Mat;
  using Lin = DeviceLinear;
};
using DeviceWeights = ModelW<DeviceWeightTypes>;

class VulkanOps {
 public:
  using Types = DeviceWeightTypes;
  using Mat = vk::Mat;
  using Vec = vk::Buffer;
  using Lin = DeviceLinear;

  // `images`: the cameras' RGB bytes in device memory (image_height x image_width x 3 each).
  VulkanOps(vk::Cmd& cmd, const std::vector<vk::Buffer>& images, int image_height, int image_width)
      : cmd_(cmd), images_(images), height_(image_height), width_(image_width) {}
  // Without camera images (programs that do not run patch_embed).
  explicit VulkanOps(vk::Cmd& cmd) : VulkanOps(cmd, no_images(), 0, 0) {}

  void linear(const Mat& x, const Lin& l, const Mat& y, cpu::Epilogue ep = cpu::Epilogue::None, bool accumulate = false) {
    vk::linear(cmd_, x, l.w, l.b, y, ep, accumulate);
  }
  void layernorm(const Mat& x, const Vec& w, const Vec& b, float eps, const Mat& y) { vk::layernorm(cmd_, x, w, b, eps, y); }
  void rmsnorm(const Mat& x, const Vec& w, float eps, const Mat& y) { vk::rmsnorm(cmd_, x, w, eps, y); }
  void adaln_modulate(const Mat& x, const Vec& shift, const Vec& scale, float eps, const Mat& y) {
    vk::adaln_modulate(cmd_, x, shift, scale, eps, y);
  }
  void attention(const Mat& q, const Mat& k, const Mat& v, const Mat& out, const cpu::AttentionShape& s) {
    vk::attention(cmd_, q, k, v, out, s);
  }
  void rope(const Mat& x, int heads, int head_dim, float theta, int pos0) { vk::rope(cmd_, x, heads, head_dim, theta, pos0); }
  void gelu_mlp(const Mat& x, const Lin& fc1, const Lin& fc2, const Mat& y, const Mat& scratch, bool accumulate) {
    vk::gelu_mlp(cmd_, x, fc1.w, fc1.b, fc2.w, fc2.b, y, scratch.buf, accumulate);
  }
  void swiglu_mlp(const Mat& x, const Lin& gate, const Lin& up, const Lin& down, const Mat& y, const Mat& scratch,
                  bool accumulate) {
    vk::swiglu_mlp(cmd_, x, gate.w, up.w, down.w, y, scratch.buf, accumulate);
  }
  void patch_embed(int camera, const Lin& l, const Mat& pos, const Mat& out, const Mat& scratch, int patch) {
    vk::patch_embed(cmd_, images_[camera], uint32_t(height_), uint32_t(width_), uint32_t(patch), l.w, l.b, pos, out,
                    scratch.buf);
  }
  void copy(const Mat& src, const Mat& dst) { vk::copy(cmd_, src, dst); }
  void add(const Mat& a, const Mat& b, const Mat& y) { vk::add(cmd_, a, b, y); }
  void axpy(const Mat& a, const Mat& b, float s, const Mat& y) { vk::axpy(cmd_, a, b, s, y); }
  // out[0] = the number of NaN / Inf floats in x.
  void count_nonfinite(const Mat& x, const Mat& out) { vk::count_nonfinite(cmd_, x, out.buf); }
  void add_vectors(const Vec& a, const Vec& b, const Mat& y) { vk::add(cmd_, a, b, y.buf, y.cols); }
  void gated_residual(const Mat& x, const Mat& y, const Vec& gate) { vk::gated_residual(cmd_, x, y, gate); }
  void mean_rows(const Mat& x, const Mat& out) { vk::mean_rows(cmd_, x, out.buf); }
  void timestep_embedding(float t, const Mat& out) { vk::timestep_embedding(cmd_, t, out.cols, out.buf); }
  void euler_step(const Mat& x, const Mat& v, float dt) {
    vk::euler_step(cmd_, x.buf, v.buf, dt, x.rows * x.cols);
  }
  void ddim_step(const Mat& x, const Mat& eps, float alpha_bar, float alpha_bar_prev, float clip) {
    vk::ddim_step(cmd_, x.buf, eps.buf, alpha_bar, alpha_bar_prev, clip, x.rows * x.cols);
  }
  void guidance(const Mat& eps_c, const Mat& eps_n, float scale, const Mat& diff) {
    vk::axpy(cmd_, eps_c, eps_n, -1.f, diff);     // eps_c - eps_n
    vk::axpy(cmd_, eps_n, diff, scale, eps_c);    // eps_n + s (eps_c - eps_n)
  }
  // The CKA probe on the device (kernels/vulkan/ops.h): the Grams and norms stay in device memory.
  static int64_t cka_scratch_floats(int64_t tokens, int64_t width) {
    return int64_t(vk::cka_scratch_floats(uint32_t(tokens), uint32_t(width)));
  }
  void centred_gram(const Mat& x, const Mat& gram, const Mat& norm, const Mat& scratch) {
    vk::centred_gram(cmd_, x, gram.buf, norm.buf, scratch.buf);
  }
  void cka_with_anchor(const Mat& x, const Mat&, const Mat&, const Mat& anchor_gram, const Mat& anchor_norm,
                       const Mat& scratch, const Mat& out) {
    vk::cka_with_anchor(cmd_, x, anchor_gram.buf, anchor_norm.buf, scratch.buf, out.buf);
  }
  static int64_t rows(const Mat& m) { return m.rows; }
  Vec vec(const Mat& m, int64_t row, int64_t col = 0, int64_t n = 0) const {
    return m.buf.sub_floats(uint64_t(row) * m.stride + uint64_t(col), n > 0 ? uint64_t(n) : m.cols - uint64_t(col));
  }

 private:
  static const std::vector<vk::Buffer>& no_images() {
    static const std::vector<vk::Buffer> none;
    return none;
  }
  vk::Cmd& cmd_;
  const std::vector<vk::Buffer>& images_;
  int height_, width_;
};

// A command buffer holding what body(VulkanOps&) records (a program run later with ctx.run).
template <class F>
std::unique_ptr<vk::Cmd> record_program(vk::Context& ctx, F&& body) {
  auto cmd = ctx.new_cmd();
  cmd->begin();
  VulkanOps ops(*cmd);
  body(ops);
  cmd->end();
  return cmd;
}

// Programs recorded once per instruction length: [n_text] holds the one for
// vision_tokens + n_text tokens (n_text 1..max_text_tokens; [0] unused).
using ProgramsByText = std::vector<std::unique_ptr<vk::Cmd>>;
// The program for `tokens`; an Error naming `who` when none was recorded for it.
inline const vk::Cmd& program_for_tokens(const ProgramsByText& programs, int tokens, int vision_tokens, const char* who) {
  const int n_text = tokens - vision_tokens;
  if (n_text < 1 || n_text >= int(programs.size()) || !programs[n_text])
    throw Error(std::string(who) + ": no device command buffer for " + std::to_string(tokens) + " tokens");
  return *programs[n_text];
}

}  // namespace evla
#endif  // EVLA_HAVE_VULKAN
