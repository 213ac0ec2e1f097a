#include "serve/latency.h"

#include <algorithm>
#include <cmath>

namespace evla::serve {

double percentile(std::vector<double>& s, double p) {
  if (s.empty()) return 0;
  std::sort(s.begin(), s.end());
  const double rank = std::ceil(p / 100.0 * static_cast<double>(s.size()));
  const size_t i = static_cast<size_t>(std::clamp(rank, 1.0, static_cast<double>(s.size()))) - 1;
  return s[i];
}

void LatencyLog::add(double ms) {
  std::lock_guard<std::mutex> lock(mutex_);
  // A bounded window: a server nobody summarises does not grow without limit.
  if (samples_.size() < (size_t{1} << 20)) samples_.push_back(ms);
}

LatencySummary LatencyLog::take() {
  std::lock_guard<std::mutex> taking(take_mutex_);
  std::vector<double>& s = taken_;
  s.clear();
  {
    std::lock_guard<std::mutex> lock(mutex_);
    s.swap(samples_);  // samples_ gets the previous buffer back, empty, with its capacity
  }
  LatencySummary r;
  r.count = s.size();
  if (s.empty()) return r;
  r.p50 = percentile(s, 50);
  r.p99 = percentile(s, 99);
  r.max = s.back();
  return r;
}

}  // namespace evla::serve
