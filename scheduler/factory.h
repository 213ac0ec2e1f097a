// Scheduling policies by name (the --scheduler option):
//   full | random[:p] | stride-K | threshold | learned:FILE |
//   force-llm-full[:INNER] | force-ah-full[:INNER]   (INNER defaults to threshold)
#pragma once
#include <memory>
#include <string>
#include <vector>

#include "scheduler/compute_ladder.h"
#include "scheduler/policies.h"

namespace evla::sched {

std::unique_ptr<SchedulingPolicy> make_scheduling_policy(const std::string& spec);
std::vector<std::string> scheduling_policy_names();
// --probe probe-first | last-probe and --level1 residual | plain; Error naming the option otherwise.
ProbeMode parse_probe_mode(const std::string& s);
Level1Form parse_level1_form(const std::string& s);

}  // namespace evla::sched
