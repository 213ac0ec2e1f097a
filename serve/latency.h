// Request latencies collected by a server (from any connection thread) and summarised for the
// periodic log line: count, p50, p99, max since the last summary.
#pragma once
#include <cstddef>
#include <mutex>
#include <vector>

namespace evla::serve {

struct LatencySummary {
  size_t count = 0;
  double p50 = 0, p99 = 0, max = 0;  // milliseconds; 0 when count is 0
};

// Nearest-rank percentile of unsorted samples (sorts them).
double percentile(std::vector<double>& samples, double p);

// The two sample buffers trade places at each take() and keep their capacity, so a server whose
// request rate has been reached once allocates nothing for its latency log.
class LatencyLog {
 public:
  void add(double ms);
  // The summary of the samples since the last take(), which are then dropped.
  LatencySummary take();

 private:
  std::mutex mutex_;       // guards samples_ (add() from any connection thread)
  std::mutex take_mutex_;  // one take() at a time: it owns taken_
  std::vector<double> samples_, taken_;
};

}  // namespace evla::serve
