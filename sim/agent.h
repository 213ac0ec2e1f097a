// The closed-loop agent interface: the scripted experts implement it here, the runtime's policy in tools/.
#pragma once
#include <cstdint>

#include "sim/types.h"

namespace evla::sim {

class Agent {
 public:
  virtual ~Agent() = default;
  // Called at the start of every episode with the episode seed.
  virtual void reset(uint64_t seed) = 0;
  // Writes horizon() x kActionDim floats (row-major) into chunk for the observation.
  virtual StepResult act(const SimObservation& obs, float* chunk) = 0;
  virtual int horizon() const = 0;
  // A label-only call between the agent's own calls (RunnerOptions::label_every_tick): writes the
  // chunk a recording would store for this observation (DAgger: the expert's) and returns true, or
  // returns false when the agent has no labeller (the default). Must not change what act() does next.
  virtual bool label(const SimObservation& obs, float* chunk) {
    (void)obs;
    (void)chunk;
    return false;
  }
};

}  // namespace evla::sim
