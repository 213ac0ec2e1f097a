// Kernel-level timing for traces (`evla step --trace`, `evla eval --trace`). Every public kernel
// of kernels.h opens a KernelScope. While a KernelProfile is installed on the calling thread the
// scope writes the kernel's name, shape, FLOPs and begin / end times into the profile's events,
// preallocated at construction (a full profile counts the rest as dropped: no allocation while
// a step runs). With none installed a scope costs a thread-local read and a branch.
// Only the installing thread records: the work a kernel hands to the pool's workers is inside its
// caller's event, and a kernel called by another kernel (linear inside gelu_mlp) nests inside it.
#pragma once
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <span>
#include <vector>

namespace evla {

// The clock of KernelEvent times: std::chrono::steady_clock in ns since its epoch.
inline int64_t steady_ns(std::chrono::steady_clock::time_point t) {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(t.time_since_epoch()).count();
}
inline int64_t steady_now_ns() { return steady_ns(std::chrono::steady_clock::now()); }

struct KernelEvent {
  const char* name = "";   // the kernel's function name (a string literal)
  int64_t dims[4] = {-1, -1, -1, -1};  // its shape, -1 past the last (linear: M, N, K)
  double flops = 0;        // analytic FLOPs (0 for memory-bound ops)
  int64_t begin_ns = 0, end_ns = 0;  // steady_ns()
  bool device = false;     // timed on a device (record()): dims are its workgroup grid
};

class KernelProfile {
 public:
  explicit KernelProfile(size_t capacity = size_t{1} << 16);
  KernelProfile(const KernelProfile&) = delete;
  KernelProfile& operator=(const KernelProfile&) = delete;
  ~KernelProfile();  // uninstalls itself from the calling thread if installed there

  // Events since the last clear, in begin order (a nested kernel follows its caller).
  std::span<const KernelEvent> events() const { return {events_.data(), size_}; }
  size_t dropped() const { return dropped_; }
  size_t capacity() const { return events_.size(); }
  void clear() { size_ = 0; dropped_ = 0; }

  // The profile that the calling thread's kernels record into (nullptr: none).
  static KernelProfile* installed();
  // Makes p the calling thread's profile (nullptr uninstalls); returns the previous one.
  static KernelProfile* install(KernelProfile* p);

  // A finished device event whose times are known (a GPU dispatch, kernels/vulkan/context.h).
  void record(const char* name, double flops, int64_t d0, int64_t d1, int64_t d2, int64_t d3,
              int64_t begin_ns, int64_t end_ns);
  // For KernelScope: opens an event (its index, or -1 when full) and closes it.
  int64_t open(const char* name, double flops, int64_t d0, int64_t d1, int64_t d2, int64_t d3);
  void close(int64_t index);

 private:
  std::vector<KernelEvent> events_;
  size_t size_ = 0, dropped_ = 0;
};

// Installs a profile on the calling thread for a scope, restoring the previous one after.
class ScopedKernelProfile {
 public:
  explicit ScopedKernelProfile(KernelProfile* p) : prev_(KernelProfile::install(p)) {}
  ~ScopedKernelProfile() { KernelProfile::install(prev_); }
  ScopedKernelProfile(const ScopedKernelProfile&) = delete;
  ScopedKernelProfile& operator=(const ScopedKernelProfile&) = delete;

 private:
  KernelProfile* prev_;
};

// One kernel call, first in its body: `KernelScope scope("linear", 2.0 * M * N * K, M, N, K);`
// (flops 0 for memory-bound ops; up to 4 dims).
class KernelScope {
 public:
  KernelScope(const char* name, double flops, int64_t d0 = -1, int64_t d1 = -1, int64_t d2 = -1,
              int64_t d3 = -1)
      : profile_(KernelProfile::installed()) {
    if (profile_) index_ = profile_->open(name, flops, d0, d1, d2, d3);
  }
  ~KernelScope() {
    if (profile_) profile_->close(index_);
  }
  KernelScope(const KernelScope&) = delete;
  KernelScope& operator=(const KernelScope&) = delete;

 private:
  KernelProfile* profile_;
  int64_t index_ = -1;
};

}  // namespace evla
