#include "scheduler/ladder_spec.h"

#include "core/error.h"
#include "scheduler/factory.h"

namespace evla::sched {

LadderOptions LadderSpec::options(int executed_actions) const {
  if (max_reuse < 0) throw Error("--max-reuse must be >= 0, not " + std::to_string(max_reuse));
  LadderOptions o;
  o.probe = parse_probe_mode(probe);
  o.level1 = parse_level1_form(level1);
  o.max_reuse_steps = max_reuse;
  apply_head_reuse(head_reuse, executed_actions, o);
  o.executed_actions = executed_actions;
  return o;
}

}  // namespace evla::sched
