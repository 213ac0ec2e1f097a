// First-camera reuse for the level-1 form `camera` (runtime/vla_model.h, docs/SCHEDULER.md): the
// cache of camera 0's causal-prefix rows and the checks around it.
#include "core/error.h"
#include "runtime/vla_model.h"

namespace evla {

void VlaModel::enable_prefix_reuse() {
  if (prefix_.enabled) return;
  if (cfg_.image.cameras < 2)
    throw Error("model '" + cfg_.name + "': first-camera reuse needs two or more cameras, config image.cameras is " +
                std::to_string(cfg_.image.cameras));
  if (device_)
    throw Error("model '" + cfg_.name + "': first-camera reuse runs on the CPU backend only (--backend cpu)");
  const int64_t R = prefix_rows(), Dl = cfg_.llm.width, L = cfg_.llm.layers;
  const int64_t KVhd = int64_t(cfg_.llm.kv_heads) * cfg_.llm.head_dim;
  prefix_.store.assign(size_t(R * Dl * (1 + L) + 2 * R * KVhd * L), 0.f);
  float* p = prefix_.store.data();
  auto take = [&](int64_t cols) {
    Tensor t(p, {R, cols});
    p += R * cols;
    return t;
  };
  prefix_.rows.vision = take(Dl);
  for (int64_t i = 0; i < L; ++i) {
    prefix_.rows.out.push_back(take(Dl));
    prefix_.rows.k.push_back(take(KVhd));
    prefix_.rows.v.push_back(take(KVhd));
  }
  prefix_.enabled = true;
}

void VlaModel::reuse_prefix_next() {
  if (!prefix_.enabled) throw Error("model: reuse_prefix_next() before enable_prefix_reuse()");
  if (!prefix_.valid) throw Error("model: reuse_prefix_next() with no cached first-camera rows (run a full step first)");
  prefix_next_ = true;
}

}  // namespace evla
