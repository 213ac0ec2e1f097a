#include "scheduler/mlp.h"

#include <algorithm>
#include <cmath>
#include <cstring>

#include "core/noise.h"

namespace evla::sched {

Mlp::Mlp(std::vector<int> sizes) : sizes_(std::move(sizes)) {
  int64_t off = 0;
  for (size_t l = 0; l + 1 < sizes_.size(); ++l) {
    offsets_.push_back(off);
    off += int64_t(sizes_[l + 1]) * sizes_[l] + sizes_[l + 1];
  }
  params_.assign(off, 0.f);
  act_.resize(sizes_.size());
  int widest = 0;
  for (size_t l = 0; l < sizes_.size(); ++l) {
    act_[l].assign(sizes_[l], 0.f);
    widest = std::max(widest, sizes_[l]);
  }
  grad_a_.assign(widest, 0.f);
  grad_b_.assign(widest, 0.f);
}

void Mlp::init(uint64_t seed, float out_gain) {
  for (int l = 0; l < layers(); ++l) {
    const int in = sizes_[l], out = sizes_[l + 1];
    float* w = params_.data() + offsets_[l];
    fill_normal(seed * 131 + l, w, int64_t(in) * out);
    const float gain = l + 1 == layers() ? out_gain : std::sqrt(2.f);
    const float s = gain / std::sqrt(static_cast<float>(in));
    for (int64_t i = 0; i < int64_t(in) * out; ++i) w[i] *= s;
    std::memset(w + int64_t(in) * out, 0, out * sizeof(float));
  }
}

const float* Mlp::forward(const float* x) { return forward_train(x); }

const float* Mlp::forward_train(const float* x) {
  std::memcpy(act_[0].data(), x, sizes_[0] * sizeof(float));
  for (int l = 0; l < layers(); ++l) {
    const int in = sizes_[l], out = sizes_[l + 1];
    const float* w = params_.data() + offsets_[l];
    const float* b = w + int64_t(in) * out;
    const float* a = act_[l].data();
    float* y = act_[l + 1].data();
    for (int o = 0; o < out; ++o) {
      float s = b[o];
      const float* wr = w + int64_t(o) * in;
      for (int i = 0; i < in; ++i) s += wr[i] * a[i];
      y[o] = l + 1 < layers() ? std::tanh(s) : s;
    }
  }
  return act_.back().data();
}

void Mlp::backward(const float* dy, std::vector<float>& grad) {
  // grad_b_ holds dL/d(pre-activation) of the current layer, grad_a_ dL/d(its input).
  std::memcpy(grad_b_.data(), dy, out() * sizeof(float));
  for (int l = layers() - 1; l >= 0; --l) {
    const int in = sizes_[l], out = sizes_[l + 1];
    const float* w = params_.data() + offsets_[l];
    float* gw = grad.data() + offsets_[l];
    float* gb = gw + int64_t(in) * out;
    const float* a = act_[l].data();
    for (int i = 0; i < in; ++i) grad_a_[i] = 0.f;
    for (int o = 0; o < out; ++o) {
      const float g = grad_b_[o];
      gb[o] += g;
      float* gwr = gw + int64_t(o) * in;
      const float* wr = w + int64_t(o) * in;
      for (int i = 0; i < in; ++i) {
        gwr[i] += g * a[i];
        grad_a_[i] += g * wr[i];
      }
    }
    if (l > 0)  // through tanh of the previous layer: d/ds tanh(s) = 1 - tanh^2
      for (int i = 0; i < in; ++i) grad_b_[i] = grad_a_[i] * (1.f - a[i] * a[i]);
  }
}

double Mlp::flops() const {
  double f = 0;
  for (int l = 0; l < layers(); ++l) f += 2.0 * sizes_[l] * sizes_[l + 1];
  return f;
}

}  // namespace evla::sched
