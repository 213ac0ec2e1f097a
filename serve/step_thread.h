// One thread that runs every policy step of a server, in arrival order. Policies share one
// thread pool, so their steps must not overlap; running them all on one thread also keeps the
// per-thread scratch of the kernels and the tokenizer warm (a step on a fresh connection thread
// would allocate it: the first-call latency spike that the warm-up is there to remove).
#pragma once
#include <condition_variable>
#include <exception>
#include <mutex>
#include <thread>
#include <type_traits>

namespace evla::serve {

class StepThread {
 public:
  StepThread();
  ~StepThread();
  StepThread(const StepThread&) = delete;
  StepThread& operator=(const StepThread&) = delete;

  // Runs fn() on the step thread after the jobs queued before it, and returns when it has run;
  // an exception it throws is rethrown here. Queueing allocates nothing (the job lives on the
  // caller's stack).
  template <class Fn>
  void run(Fn&& fn) {
    using F = std::remove_reference_t<Fn>;
    Job job;
    job.call = [](void* ctx) { (*static_cast<F*>(ctx))(); };
    job.ctx = const_cast<void*>(static_cast<const void*>(&fn));
    submit(job);
  }

 private:
  struct Job {
    void (*call)(void*) = nullptr;
    void* ctx = nullptr;
    Job* next = nullptr;
    bool done = false;
    std::exception_ptr error;
  };
  void submit(Job& job);
  void loop();

  std::mutex mutex_;
  std::condition_variable wake_, done_;
  Job* head_ = nullptr;
  Job* tail_ = nullptr;
  bool stop_ = false;
  std::thread thread_;  // last: starts after the members above exist
};

}  // namespace evla::serve
