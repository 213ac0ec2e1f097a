// A device that runs segments of the model's plan instead of the CPU kernels (the Vulkan graph,
// runtime/vulkan_graph.h). The segment inputs and outputs (hidden states, z, the state, x^m) live
// in host-visible memory the device shares with the model (VlaModel::set_io), so hooks read and
// write them exactly as on the CPU and the scheduler runs unchanged on both backends.
#pragma once
#include <string>

#include "runtime/hooks.h"

namespace evla {

// The scheduler's CKA probe on the device (scheduler/signals.h, CkaProbe): the centred Gram of
// llm_layer(0)'s output, the anchor's Gram and norm, and the Frobenius product stay in device
// memory; one float comes back.
class DeviceCka {
 public:
  virtual ~DeviceCka() = default;
  // Centred Gram of llm_layer(0)'s last output over `tokens` rows, kept as the candidate anchor;
  // returns linear CKA against the anchor (meaningful only when the anchor had `tokens` rows,
  // which the caller tracks).
  virtual double measure(int tokens) = 0;
  // The last measured Gram becomes the anchor.
  virtual void promote() = 0;
};

// The compute ladder's caches on the device (scheduler/compute_ladder.h): h1 (llm_layer(0)'s
// output) now and at the last full step, u (the last layer's input at the last full step) and the
// head deltas, with the ops the ladder applies to them. Each op is a recorded command buffer.
class DeviceLadder {
 public:
  virtual ~DeviceLadder() = default;
  // h1_now <- llm_layer(0)'s output rows; also h1_tau <- them when `anchor` (a full step).
  virtual void save_h1(int tokens, bool anchor) = 0;
  // u <- the last layer's input (a full step).
  virtual void save_u(int tokens) = 0;
  // The last layer's input <- h1_now + (u - h1_tau) (residual) or u (plain): backbone level 1.
  virtual void level1_input(int tokens, bool residual) = 0;
  // delta^m <- x^{m+1} - x^m (after a computed step); x^{m+1} <- x^m + delta^m (a reused step).
  virtual void save_delta(int m) = 0;
  virtual void apply_delta(int m) = 0;
  // Within-call head reuse: x^{m+1} <- x^m + delta^0 (this call's first step), m >= 1.
  virtual void apply_first_delta(int m) = 0;
  // Aligned head reuse: records the op (at load time) that moves every delta up by `rows` rows,
  // the tail repeating the last row; shift_deltas() runs it.
  virtual void prepare_shift(int rows) = 0;
  virtual void shift_deltas() = 0;
  // True when the output of llm_layer(0), llm_layer(L-1) (z) or head_step(M-1) (the chunk) has
  // no NaN or Inf: counted on the device, one float read back.
  virtual bool output_finite(const SegmentId& s, int tokens) = 0;
};

class SegmentDevice {
 public:
  virtual ~SegmentDevice() = default;
  virtual std::string name() const = 0;
  // False for a segment the device does not run; the model then runs it with the CPU kernels
  // (the per-segment fallback, docs/VULKAN.md "Fallback").
  virtual bool runs(const SegmentId& s) const = 0;
  // Runs one segment to completion (the outputs are readable on the host when it returns).
  // tokens: the current sequence length; with_kv: head_prepare recomputes the cross-attention K/V.
  virtual void run(const SegmentId& s, int tokens, bool with_kv) = 0;
  // The device's CKA probe, or null (then the probe runs on the host).
  virtual DeviceCka* cka() { return nullptr; }
  // The ladder's caches on the device, or null (host arrays). Needs the LLM and the head here.
  virtual DeviceLadder* ladder() { return nullptr; }
};

}  // namespace evla
