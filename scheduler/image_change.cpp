#include "scheduler/image_change.h"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <string>

#include "core/error.h"

namespace evla::sched {

ImageChange::ImageChange(int cameras, int height, int width, int patch)
    : cameras_(cameras), height_(height), width_(width), patch_(patch) {
  if (cameras < 1 || height < 1 || width < 1 || patch < 1)
    throw Error("image change signal: cameras, image size and patch must be >= 1");
  const size_t frame = size_t(height) * width * 3;
  now_.assign(frame * cameras, 0);
  anchor_.assign(frame * cameras, 0);
  const int py = (height + patch - 1) / patch, px = (width + patch - 1) / patch;
  patch_sum_.assign(size_t(py) * px, 0);
  column_sum_.assign(size_t(width) * 3, 0);
}

void ImageChange::reset() { have_now_ = have_anchor_ = false; }

void ImageChange::accumulate_rows(const uint8_t* src, uint8_t* now, const uint8_t* anchor) {
  // Same-size frames: each band of `patch` rows sums its absolute differences per byte column
  // (contiguous, vectorisable), then each patch adds its columns; the sums are the same integers
  // as the sampled path's.
  const size_t row = size_t(width_) * 3;
  const int px = (width_ + patch_ - 1) / patch_;
  uint32_t* col = column_sum_.data();
  for (int y0 = 0; y0 < height_; y0 += patch_) {
    std::fill(column_sum_.begin(), column_sum_.end(), 0u);
    for (int y = y0; y < std::min(y0 + patch_, height_); ++y) {
      const uint8_t* s = src + row * y;
      const uint8_t* a = anchor + row * y;
      std::memcpy(now + row * y, s, row);
      for (size_t i = 0; i < row; ++i) col[i] += uint32_t(s[i] > a[i] ? s[i] - a[i] : a[i] - s[i]);
    }
    uint32_t* sums = &patch_sum_[size_t(y0 / patch_) * px];
    for (int p = 0; p < px; ++p) {
      const size_t b = size_t(p) * patch_ * 3, e = std::min(size_t(p + 1) * patch_, size_t(width_)) * 3;
      uint32_t d = 0;
      for (size_t i = b; i < e; ++i) d += col[i];
      sums[p] += d;
    }
  }
}

bool ImageChange::measure(std::span<const ImageView> images, float* out) {
  have_now_ = false;
  if (static_cast<int>(images.size()) < cameras_) {
    std::fill(out, out + kSignals, NAN);
    return false;
  }
  for (int c = 0; c < cameras_; ++c)
    if (!images[c].data || images[c].height < 1 || images[c].width < 1) {
      std::fill(out, out + kSignals, NAN);
      return false;
    }
  const size_t frame = size_t(height_) * width_ * 3;
  const int px = (width_ + patch_ - 1) / patch_;
  std::fill(out, out + kSignals, 0.f);
  for (int c = 0; c < cameras_; ++c) {
    const ImageView& v = images[c];
    uint8_t* now = &now_[frame * c];
    const uint8_t* anc = &anchor_[frame * c];
    std::fill(patch_sum_.begin(), patch_sum_.end(), 0u);
    if (v.height == height_ && v.width == width_) {
      accumulate_rows(v.data, now, anc);
    } else {
      for (int y = 0; y < height_; ++y) {
        const int sy = v.height == height_ ? y : int(int64_t(y) * v.height / height_);
        for (int x = 0; x < width_; ++x) {
          const int sx = v.width == width_ ? x : int(int64_t(x) * v.width / width_);
          const uint8_t* src = v.data + (size_t(sy) * v.width + sx) * 3;
          uint8_t* dst = now + (size_t(y) * width_ + x) * 3;
          const uint8_t* a = anc + (size_t(y) * width_ + x) * 3;
          uint32_t d = 0;
          for (int k = 0; k < 3; ++k) {
            dst[k] = src[k];
            d += uint32_t(std::abs(int(src[k]) - int(a[k])));
          }
          patch_sum_[size_t(y / patch_) * px + x / patch_] += d;
        }
      }
    }
    if (!have_anchor_) continue;
    float worst = 0.f;
    for (size_t p = 0; p < patch_sum_.size(); ++p) {
      const int py0 = int(p / px) * patch_, px0 = int(p % px) * patch_;
      const int n = (std::min(py0 + patch_, height_) - py0) * (std::min(px0 + patch_, width_) - px0) * 3;
      worst = std::max(worst, float(double(patch_sum_[p]) / (255.0 * n)));
    }
    float& slot = out[c == 0 ? 0 : 1];
    slot = std::max(slot, worst);
  }
  have_now_ = true;
  return true;
}

void ImageChange::promote() {
  if (!have_now_) return;
  now_.swap(anchor_);
  have_anchor_ = true;
  have_now_ = false;
}

}  // namespace evla::sched
