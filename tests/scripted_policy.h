// A scheduling policy that returns a fixed list of decisions, one per call, for tests that drive
// the ladder through known levels (throws std::out_of_range past the end of the list).
#pragma once
#include <string>
#include <utility>
#include <vector>

#include "scheduler/policies.h"

namespace evla::test {

struct ScriptedPolicy : sched::SchedulingPolicy {
  std::vector<sched::Decision> script;
  size_t next = 0;
  ScriptedPolicy() = default;
  explicit ScriptedPolicy(std::vector<sched::Decision> s) : script(std::move(s)) {}
  sched::Decision decide(const sched::Signals&, const sched::ActionMask&) override { return script.at(next++); }
  std::string name() const override { return "scripted"; }
};

}  // namespace evla::test
