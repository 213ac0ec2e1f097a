// The one thread pool that owns the cores. parallel_for splits [0, n) into contiguous chunks;
// the caller runs chunk 0 itself. Workers sleep on a condition variable between calls (they never
// spin while OpenBLAS or another pool could use the core). No allocation per call.
#pragma once
#include <algorithm>
#include <condition_variable>
#include <cstdint>
#include <exception>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "core/error.h"

namespace evla {

class ThreadPool {
 public:
  // threads <= 0 means hardware concurrency; more than kMaxThreads is an Error. When a thread
  // cannot be started (out of memory or processes), the ones already started are stopped and
  // joined, and an Error says which thread failed.
  static constexpr int kMaxThreads = 1024;
  explicit ThreadPool(int threads = 1);
  ~ThreadPool();
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  int size() const { return static_cast<int>(workers_.size()) + 1; }

  // Calls fn(begin, end) over disjoint chunks covering [0, n), in parallel; returns when all ran.
  // min_chunk keeps tiny work on one thread.
  template <class Fn>
  void parallel_for(int64_t n, Fn&& fn, int64_t min_chunk = 1) {
    if (n <= 0) return;
    int parts = static_cast<int>(std::min<int64_t>(size(), (n + min_chunk - 1) / min_chunk));
    if (parts <= 1) { fn(int64_t{0}, n); return; }
    auto thunk = [](void* ctx, int64_t b, int64_t e) { (*static_cast<Fn*>(ctx))(b, e); };
    run(n, parts, thunk, &fn);
  }

 private:
  using Thunk = void (*)(void*, int64_t, int64_t);
  void run(int64_t n, int parts, Thunk thunk, void* ctx);
  void worker_loop(int index);
  void shutdown();

  std::vector<std::thread> workers_;
  std::mutex mutex_;
  std::condition_variable wake_, done_;
  uint64_t generation_ = 0;
  bool stop_ = false;
  // The current job.
  Thunk thunk_ = nullptr;
  void* ctx_ = nullptr;
  int64_t n_ = 0;
  int parts_ = 0;
  int pending_ = 0;
};



inline ThreadPool::ThreadPool(int threads) {
  if (threads <= 0) threads = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  if (threads > kMaxThreads)
    throw Error("thread pool: " + std::to_string(threads) + " threads requested, at most " +
                std::to_string(kMaxThreads));
  std::string failure;
  try {
    workers_.reserve(static_cast<size_t>(threads - 1));
    for (int i = 1; i < threads; ++i) {
      try {
        workers_.emplace_back([this, i] { worker_loop(i); });
      } catch (const std::exception& e) {
        failure = "thread pool: cannot start thread " + std::to_string(i + 1) + " of " +
                  std::to_string(threads) + ": " + e.what();
        break;
      }
    }
  } catch (const std::exception& e) {
    failure = std::string("thread pool: ") + e.what();
  }
  if (failure.empty()) return;
  // The destructor does not run for a throwing constructor: stop and join the started workers
  // before the members they wait on are destroyed.
  shutdown();
  throw Error(failure);
}

inline void ThreadPool::shutdown() {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    stop_ = true;
  }
  wake_.notify_all();
  for (auto& t : workers_) t.join();
  workers_.clear();
}

inline ThreadPool::~ThreadPool() { shutdown(); }

inline void thread_pool_chunk(int64_t n, int parts, int i, int64_t* b, int64_t* e) {
  *b = n * i / parts;
  *e = n * (i + 1) / parts;
}

inline void ThreadPool::run(int64_t n, int parts, Thunk thunk, void* ctx) {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    thunk_ = thunk;
    ctx_ = ctx;
    n_ = n;
    parts_ = parts;
    pending_ = parts - 1;
    ++generation_;
  }
  wake_.notify_all();
  int64_t b, e;
  thread_pool_chunk(n, parts, 0, &b, &e);
  thunk(ctx, b, e);
  std::unique_lock<std::mutex> lock(mutex_);
  done_.wait(lock, [this] { return pending_ == 0; });
}

inline void ThreadPool::worker_loop(int index) {
  uint64_t seen = 0;
  for (;;) {
    Thunk thunk;
    void* ctx;
    int64_t n;
    int parts;
    {
      std::unique_lock<std::mutex> lock(mutex_);
      wake_.wait(lock, [&] { return stop_ || generation_ != seen; });
      if (stop_) return;
      seen = generation_;
      thunk = thunk_;
      ctx = ctx_;
      n = n_;
      parts = parts_;
    }
    if (index < parts) {
      int64_t b, e;
      thread_pool_chunk(n, parts, index, &b, &e);
      thunk(ctx, b, e);
      std::lock_guard<std::mutex> lock(mutex_);
      if (--pending_ == 0) done_.notify_one();
    }
  }
}

}  // namespace evla
