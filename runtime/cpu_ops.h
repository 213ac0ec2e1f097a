// The CPU backend of the one forward (runtime/segment_forward.h): each op runs its kernel of
// kernels/kernels.h at once, on the model's thread pool. Views are Tensors, vectors host pointers,
// linear layers the bound weights with their packed panels.
#pragma once
#include <span>

#include "core/thread_pool.h"
#include "kernels/kernels.h"
#include "runtime/observation.h"
#include "runtime/weights.h"

namespace evla {

class CpuOps {
 public:
  using Types = CpuWeightTypes;
  using Mat = Tensor;
  using Vec = const float*;
  using Lin = Linear;

  CpuOps(ThreadPool& pool, std::span<const ImageView> images, int image_height, int image_width)
      : pool_(pool), images_(images), height_(image_height), width_(image_width) {}

  void linear(const Mat& x, const Lin& l, Mat y, cpu::Epilogue ep = cpu::Epilogue::None, bool accumulate = false) {
    cpu::linear(pool_, x, l.w, l.b, y, ep, accumulate, l.panels);
  }
  void layernorm(const Mat& x, Vec w, Vec b, float eps, Mat y) { cpu::layernorm(pool_, x, w, b, eps, y); }
  void rmsnorm(const Mat& x, Vec w, float eps, Mat y) { cpu::rmsnorm(pool_, x, w, eps, y); }
  void adaln_modulate(const Mat& x, Vec shift, Vec scale, float eps, Mat y) {
    cpu::adaln_modulate(pool_, x, shift, scale, eps, y);
  }
  void attention(const Mat& q, const Mat& k, const Mat& v, Mat out, const cpu::AttentionShape& s) {
    cpu::attention(pool_, q, k, v, out, s);
  }
  void rope(Mat x, int heads, int head_dim, float theta, int pos0) {
    cpu::rope(pool_, x, heads, head_dim, theta, pos0);
  }
  void gelu_mlp(const Mat& x, const Lin& fc1, const Lin& fc2, Mat y, const Mat& scratch, bool accumulate) {
    cpu::gelu_mlp(pool_, x, fc1.w, fc1.b, fc2.w, fc2.b, y, scratch.data, accumulate,
                  {fc1.panels, nullptr, fc2.panels});
  }
  void swiglu_mlp(const Mat& x, const Lin& gate, const Lin& up, const Lin& down, Mat y, const Mat& scratch,
                  bool accumulate) {
    cpu::swiglu_mlp(pool_, x, gate.w, up.w, down.w, y, scratch.data, accumulate,
                    {gate.panels, up.panels, down.panels});
  }
  void patch_embed(int camera, const Lin& l, const Mat& pos, Mat out, const Mat& scratch, int patch) {
    cpu::patch_embed(pool_, images_[camera].data, height_, width_, patch, l.w, l.b, pos, out,
                     scratch.data, l.panels);
  }
  // dst = src; a one-row src is copied to every row of dst.
  void copy(const Mat& src, const Mat& dst);
  // y = a + b elementwise (y may alias a).
  void add(const Mat& a, const Mat& b, const Mat& y);
  // y = a + s b elementwise.
  void axpy(const Mat& a, const Mat& b, float s, const Mat& y);
  // out[0] = the number of NaN / Inf floats in x.
  void count_nonfinite(const Mat& x, const Mat& out);
  // Row 0 of y = a + b over y.cols() floats.
  void add_vectors(Vec a, Vec b, const Mat& y) { cpu::add(a, b, y.data, y.cols()); }
  void gated_residual(Mat x, const Mat& y, Vec gate) { cpu::gated_residual(x, y, gate); }
  void mean_rows(const Mat& x, const Mat& out);
  void timestep_embedding(float t, const Mat& out) { cpu::timestep_embedding(t, static_cast<int>(out.cols()), out.data); }
  void euler_step(const Mat& x, const Mat& v, float dt) { cpu::euler_step(x.data, v.data, dt, x.numel()); }
  void ddim_step(const Mat& x, const Mat& eps, float alpha_bar, float alpha_bar_prev, float clip) {
    cpu::ddim_step(x.data, eps.data, alpha_bar, alpha_bar_prev, clip, x.numel());
  }
  // Classifier-free guidance: eps_c <- eps_n + scale (eps_c - eps_n) (`diff` is scratch on devices).
  void guidance(const Mat& eps_c, const Mat& eps_n, float scale, const Mat& diff);
  // The CKA probe (kernels.h, centred_gram): the centred Gram of x [T, D] into the first T x T
  // floats of `gram` and its norm into `norm` (a 4-float record holding ||K||_F as a double);
  // CKA of that Gram against an anchor's gram and norm into out[0].
  static int64_t cka_scratch_floats(int64_t tokens, int64_t width) { return cpu::centred_gram_scratch(tokens, width); }
  void centred_gram(const Mat& x, const Mat& gram, const Mat& norm, const Mat& scratch);
  void cka_with_anchor(const Mat& x, const Mat& gram, const Mat& norm, const Mat& anchor_gram,
                       const Mat& anchor_norm, const Mat& scratch, const Mat& out);
  static int64_t rows(const Mat& m) { return m.rows(); }
  // Row `row` of a matrix as a vector, from column `col` (n floats).
  Vec vec(const Mat& m, int64_t row, int64_t col = 0, int64_t n = 0) const { return m.row(row) + col; }

 private:
  ThreadPool& pool_;
  std::span<const ImageView> images_;
  int height_, width_;
};

}  // namespace evla
