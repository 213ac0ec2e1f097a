// The ladder's options as the command line names them (--probe, --level1, --head-reuse,
// --max-reuse), turned into LadderOptions in one place, with the fields derived from the loop
// (the executed shift of aligned head reuse). Every command that runs a ladder takes all four.
#pragma once
#include <string>

#include "scheduler/compute_ladder.h"

namespace evla::sched {

struct LadderSpec {
  std::string probe = "probe-first";  // probe-first | last-probe
  std::string level1 = "residual";    // residual | plain | camera
  std::string head_reuse = "fixed";   // fixed | aligned | within
  int max_reuse = 0;                  // consecutive steps without a full backbone (0: no cap)

  // executed_actions: the chunk actions the loop executes per call (aligned reuse shifts by
  // them). Error naming the option for a bad value.
  LadderOptions options(int executed_actions) const;
};

}  // namespace evla::sched
