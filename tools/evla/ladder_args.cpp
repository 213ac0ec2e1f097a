#include "tools/evla/ladder_args.h"

namespace evla::tool {

void add_ladder_options(CLI::App* c, sched::LadderSpec& spec) {
  c->add_option("--probe", spec.probe, "probe-first | last-probe (where the CKA probe decides)");
  c->add_option("--level1", spec.level1, "residual | plain | camera (level-1 form: the middle LLM layers skipped with a residual or plain correction, or camera 0 reused; docs/SCHEDULER.md)");
  c->add_option("--head-reuse", spec.head_reuse,
                "fixed | aligned (cached deltas and x^0 follow the executed actions) | within (a reused step adds this "
                "call's first delta); docs/SCHEDULER.md");
  c->add_option("--max-reuse", spec.max_reuse, "cap on consecutive steps without a full backbone (0: none)");
}

}  // namespace evla::tool
