// DAgger recordings: a learner acts, the scripted expert labels every state the learner visits.
#pragma once
#include <memory>
#include <vector>

#include "sim/agent.h"
#include "sim/tasks.h"

namespace evla::eval {

// Executes `learner`'s chunks; each call also asks the privileged expert of `env` what it would do
// from this state and hands that chunk back as StepResult::label (what recordings store). The
// expert replans from the current commanded pose and re-derives its phase from the world (what is
// held, where the plan is), so it can label states off its own path.
class LabelingAgent : public sim::Agent {
 public:
  LabelingAgent(sim::Agent& learner, const sim::Env& env);
  void reset(uint64_t seed) override;
  sim::StepResult act(const sim::SimObservation& obs, float* chunk) override;
  bool label(const sim::SimObservation& obs, float* chunk) override;
  int horizon() const override { return learner_.horizon(); }

 private:
  sim::Agent& learner_;
  std::unique_ptr<sim::Agent> expert_;
  std::vector<float> label_;
};

}  // namespace evla::eval
