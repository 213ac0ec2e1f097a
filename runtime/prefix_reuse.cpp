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
  // The host copy serves the segments that run on the CPU; a device keeps its own for the rest.
  ArenaPlanner measure;
  plan_prefix_rows(cfg_, measure, prefix_.rows);
  prefix_.arena.reserve(measure.bytes() + Arena::kAlign);
  ArenaPlanner alloc(&prefix_.arena);
  plan_prefix_rows(cfg_, alloc, prefix_.rows);
  if (device_) device_->enable_prefix_reuse();
  prefix_.enabled = true;
}

void VlaModel::reuse_prefix_next() {
  if (!prefix_.enabled) throw Error("model: reuse_prefix_next() before enable_prefix_reuse()");
  if (!prefix_.valid) throw Error("model: reuse_prefix_next() with no cached first-camera rows (run a full step first)");
  prefix_next_ = true;
}

}  // namespace evla
