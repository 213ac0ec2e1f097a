// Scheduling policies by name (the --scheduler option):
//   full | random[:p] | stride-K | threshold[:key=value,...] | learned:FILE |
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
// "threshold:rho1=0.9,rho4=0.99,trans_fresh=3": the rule teacher's parameters (ThresholdParams;
// keys rho1..rho4, grip, rot, trans_fresh, trans_smooth; unset keys keep their defaults).
ThresholdParams parse_threshold_params(const std::string& args, const std::string& spec);
// --probe probe-first | last-probe and --level1 residual | plain; Error naming the option otherwise.
ProbeMode parse_probe_mode(const std::string& s);
Level1Form parse_level1_form(const std::string& s);
// --head-reuse fixed | aligned: LadderOptions::head_shift (0 for fixed; for aligned the actions
// executed per call, which must be >= 1).
int parse_head_reuse(const std::string& form, int executed_actions);
// --head-reuse fixed | aligned | within into the ladder options (head_shift, head_within).
void apply_head_reuse(const std::string& form, int executed_actions, LadderOptions& opt);

}  // namespace evla::sched
