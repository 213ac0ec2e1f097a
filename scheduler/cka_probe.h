// The CKA probe rho_t = CKA(H_t, H_tau) of llm_layer(0)'s output against the anchor (the last full
// step's), Gram form: the anchor's centred Gram and norm are kept, so a measurement costs one Gram
// and a Frobenius product (docs/SCHEDULER.md, "Signals"). The probe's operations are written once
// (CkaProbeOps) over a backend's ops; they run where llm_layer(0) runs: at once on the host, or
// recorded per token count on the model's Vulkan device, where one float is read back.
#pragma once
#include <cstddef>
#include <memory>

#include "core/tensor.h"

namespace evla {
class VlaModel;
}

namespace evla::sched {

template <class Ops>
struct CkaProbeOps {
  using M = typename Ops::Mat;
  M gram_now, gram_anchor, norm_now, norm_anchor, scratch, rho;

  // `shared`: the planner of host-readable memory (rho).
  template <class P>
  void plan(int64_t max_tokens, int64_t width, P& p, P& shared) {
    // The Grams are flat: the first T x T floats hold a T-token Gram.
    gram_now = p.mat(1, max_tokens * max_tokens, "cka gram");
    gram_anchor = p.mat(1, max_tokens * max_tokens, "cka anchor gram");
    norm_now = p.mat(1, 4, "cka norm");
    norm_anchor = p.mat(1, 4, "cka anchor norm");
    scratch = p.mat(1, Ops::cka_scratch_floats(max_tokens, width), "cka scratch");
    rho = shared.mat(1, 4, "cka rho");
  }
  // The centred Gram of h (T rows), kept as the candidate anchor.
  void measure_gram(Ops& ops, const M& h) const { ops.centred_gram(h, gram_now, norm_now, scratch); }
  // rho[0] <- CKA of the last measured Gram against the anchor's (both T x T).
  void against_anchor(Ops& ops, const M& h) const {
    ops.cka_with_anchor(h, gram_now, norm_now, gram_anchor, norm_anchor, scratch, rho);
  }
  // The last measured Gram (of T tokens: its first T x T floats) and norm become the anchor's.
  void promote(Ops& ops, int64_t T) const {
    ops.copy(gram_now.col_slice(0, T * T), gram_anchor.col_slice(0, T * T));
    ops.copy(norm_now, norm_anchor);
  }
};

class CkaProbe {
 public:
  // On the model's device when llm_layer(0) runs there, else on the host.
  explicit CkaProbe(VlaModel& model);
  ~CkaProbe();
  bool on_device() const;
  // Gram of H_t = h (llm_layer(0)'s output, T rows; kept as the candidate anchor) and rho against
  // the current anchor (1 if there is none for T tokens).
  double measure(const Tensor& h);
  // Makes the last measured H_t the anchor (after a full step).
  void promote_last_to_anchor();
  bool has_anchor() const { return anchor_tokens_ > 0; }
  int anchor_tokens() const { return anchor_tokens_; }
  void clear() { anchor_tokens_ = 0; }
  // FLOPs of one measure() for t tokens (the Gram and the Frobenius product).
  double flops(int tokens) const { return 2.0 * tokens * tokens * width_ + 2.0 * tokens * tokens; }
  size_t bytes() const;

  class Store;  // the buffers and programs: host or device (cka_probe.cpp)

 private:
  std::unique_ptr<Store> store_;
  int width_;
  int now_tokens_ = 0, anchor_tokens_ = 0;
};

}  // namespace evla::sched
