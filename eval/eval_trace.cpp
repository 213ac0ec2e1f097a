#include "eval/eval_trace.h"

#include <cmath>

#include "core/error.h"

namespace evla::eval {

nlohmann::ordered_json call_trace_json(const std::string& task, uint64_t episode, int step, const sched::StepRecord& r,
                               double wall_s, double deviation) {
  // Non-finite values become null explicitly (a line must stay valid JSON for every reader);
  // signals are rounded to 6 decimals so that a float's binary tail does not bloat every line.
  using J = nlohmann::ordered_json;  // keys in the documented order
  auto num = [](float v) -> J { return std::isfinite(v) ? J(std::round(double(v) * 1e6) / 1e6) : J(nullptr); };
  return {{"episode", episode},
          {"task", task},
          {"step", step},
          {"lB", r.decision.backbone},
          {"lH", r.decision.head},
          {"rho", num(r.xi.rho)},
          {"v_grip", num(r.xi.v_grip)},
          {"v_trans", num(r.xi.v_trans)},
          {"v_rot", num(r.xi.v_rot)},
          {"progress", num(r.xi.progress)},
          {"img_front", num(r.xi.img_front)},
          {"img_wrist", num(r.xi.img_wrist)},
          {"age", num(r.xi.age)},
          {"plan_trans", num(r.xi.plan_trans)},
          {"plan_grip", num(r.xi.plan_grip)},
          {"forced_full", r.forced_full},
          {"in_window", r.in_window},
          {"flops", r.flops},
          {"scheduler_flops", r.scheduler_flops},
          {"wall_ms", wall_s * 1e3},
          {"deviation", deviation >= 0 ? J(deviation) : J(nullptr)}};
}

CallTraceFile::CallTraceFile(const std::string& path) : path_(path), f_(path, std::ios::trunc) {
  if (!f_) throw Error(path + ": cannot open the trace file for writing");
}

void CallTraceFile::write(const nlohmann::ordered_json& line) { write_line(line.dump()); }

void CallTraceFile::write_line(const std::string& dumped) { f_ << dumped << '\n'; }

void CallTraceFile::close() {
  f_.flush();
  if (!f_) throw Error(path_ + ": cannot write the trace file");
  f_.close();
}

}  // namespace evla::eval
