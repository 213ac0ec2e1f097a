// A scheduler signal that sees change where the policy looks, at no model FLOPs: per camera, the
// largest per-patch mean absolute pixel difference between the current frame and the anchor frame
// (the frame of the last full-backbone step), in [0, 1] (a patch whose every channel moved by 255
// is 1). A small object shifting inside one patch moves that patch's mean even when the rest of
// the frame is still, which a whole-frame statistic (or linear CKA of the layer-0 tokens, dominated
// by the rows that never change) averages away.
//
// Frames are kept at the model's configured size (nearest-neighbour samples of other sizes), so
// every buffer is allocated at construction and measure() never allocates.
#pragma once
#include <cstdint>
#include <span>
#include <vector>

#include "runtime/observation.h"

namespace evla::sched {

class ImageChange {
 public:
  static constexpr int kSignals = 2;  // [0] camera 0 (front), [1] the largest over the other cameras
  // cameras, height, width: the model's image configuration; patch: side of a square patch in
  // pixels (the last row / column of patches may be smaller).
  ImageChange(int cameras, int height, int width, int patch = 8);
  void reset();  // forgets the anchor
  bool has_anchor() const { return have_anchor_; }
  // Keeps the frames as the candidate anchor and writes the change against the current anchor
  // (0 without one) into out[0..kSignals). Returns false (and writes NaN) when a camera is missing
  // or an image is empty.
  bool measure(std::span<const ImageView> images, float* out);
  // The frames of the last measure() become the anchor (after a full-backbone step).
  void promote();
  // Integer operations of one measure(), counted as FLOPs: a subtraction and an accumulation per
  // sample and channel.
  double flops() const { return 2.0 * cameras_ * height_ * width_ * 3; }
  int patch() const { return patch_; }

 private:
  // Adds one same-size camera frame's per-patch sums into patch_sum_ and copies it into `now`.
  void accumulate_rows(const uint8_t* src, uint8_t* now, const uint8_t* anchor);
  int cameras_, height_, width_, patch_;
  std::vector<uint8_t> now_, anchor_;        // cameras x height x width x 3
  std::vector<uint32_t> patch_sum_;          // per patch of one camera
  std::vector<uint32_t> column_sum_;         // per byte column of one band of patch rows
  bool have_now_ = false, have_anchor_ = false;
};

}  // namespace evla::sched
