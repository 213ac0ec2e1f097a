// `evla eval --calls FILE`: one JSON object per line per policy call (JSON Lines), so that a long
// evaluation streams to disk and `grep`/`jq -c` work on it line by line. (`evla eval --trace` is
// the Chrome trace of eval/trace.h, whose call events carry the same keys as their args.)
// Keys of a line: README.md, "evla eval --calls".
#pragma once
#include <cstdint>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>

#include "scheduler/compute_ladder.h"

namespace evla::eval {

// One call's line: episode (its seed), task, step (call index in the episode), lB, lH, rho (null
// when not measured; signals rounded to 6 decimals), v_grip, v_trans, v_rot, progress, img_front,
// img_wrist, age, plan_trans, plan_grip, forced_full, in_window, flops,
// scheduler_flops, wall_ms, deviation (the chunk's relative L2 deviation from full compute with
// `evla eval --deviation`, else null).
nlohmann::ordered_json call_trace_json(const std::string& task, uint64_t episode, int step, const sched::StepRecord& r,
                               double wall_s, double deviation = -1);

class CallTraceFile {
 public:
  // Truncates path; throws Error if it cannot be opened.
  explicit CallTraceFile(const std::string& path);
  void write(const nlohmann::ordered_json& line);
  // One line already dumped (gathered from another rank).
  void write_line(const std::string& dumped);
  // Flushes; throws Error if any write failed.
  void close();

 private:
  std::string path_;
  std::ofstream f_;
};

}  // namespace evla::eval
