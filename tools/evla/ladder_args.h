// The ladder options every scheduler-running command takes (evla eval, serve, soak, bench eval,
// train-scheduler): --probe, --level1, --head-reuse, --max-reuse (docs/SCHEDULER.md).
#pragma once
#include <CLI/CLI.hpp>

#include "scheduler/ladder_spec.h"

namespace evla::tool {

void add_ladder_options(CLI::App* c, sched::LadderSpec& spec);

}  // namespace evla::tool
