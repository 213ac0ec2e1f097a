#include "kernels/kernel_profile.h"

namespace evla {

namespace {

thread_local KernelProfile* t_installed = nullptr;

}  // namespace

KernelProfile::KernelProfile(size_t capacity) : events_(capacity) {}

KernelProfile::~KernelProfile() {
  if (t_installed == this) t_installed = nullptr;
}

KernelProfile* KernelProfile::installed() { return t_installed; }

KernelProfile* KernelProfile::install(KernelProfile* p) {
  KernelProfile* prev = t_installed;
  t_installed = p;
  return prev;
}

int64_t KernelProfile::open(const char* name, double flops, int64_t d0, int64_t d1, int64_t d2,
                            int64_t d3) {
  if (size_ >= events_.size()) {
    ++dropped_;
    return -1;
  }
  KernelEvent& e = events_[size_];
  e.name = name;
  e.dims[0] = d0;
  e.dims[1] = d1;
  e.dims[2] = d2;
  e.dims[3] = d3;
  e.flops = flops;
  e.begin_ns = steady_now_ns();
  e.end_ns = e.begin_ns;
  e.device = false;
  return static_cast<int64_t>(size_++);
}

void KernelProfile::record(const char* name, double flops, int64_t d0, int64_t d1, int64_t d2, int64_t d3,
                           int64_t begin_ns, int64_t end_ns) {
  const int64_t i = open(name, flops, d0, d1, d2, d3);
  if (i < 0) return;
  events_[i].begin_ns = begin_ns;
  events_[i].end_ns = end_ns;
  events_[i].device = true;
}

void KernelProfile::close(int64_t index) {
  // An index past size_ was cleared while its kernel ran (clear() inside a kernel: not done).
  if (index >= 0 && static_cast<size_t>(index) < size_) events_[index].end_ns = steady_now_ns();
}

}  // namespace evla
