#include "eval/labeling_agent.h"

#include "sim/expert.h"

namespace evla::eval {

LabelingAgent::LabelingAgent(sim::Agent& learner, const sim::Env& env)
    : learner_(learner), expert_(sim::make_expert(env, learner.horizon())),
      label_(size_t(learner.horizon()) * sim::kActionDim) {}

void LabelingAgent::reset(uint64_t seed) {
  learner_.reset(seed);
  expert_->reset(seed);
}

sim::StepResult LabelingAgent::act(const sim::SimObservation& obs, float* chunk) {
  // The expert first: it only reads the world, so the learner's call sees the same state.
  expert_->act(obs, label_.data());
  sim::StepResult r = learner_.act(obs, chunk);
  r.label = label_.data();
  return r;
}

bool LabelingAgent::label(const sim::SimObservation& obs, float* chunk) {
  expert_->act(obs, chunk);
  return true;
}

}  // namespace evla::eval
