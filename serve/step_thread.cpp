#include "serve/step_thread.h"

namespace evla::serve {

StepThread::StepThread() : thread_([this] { loop(); }) {}

StepThread::~StepThread() {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    stop_ = true;
  }
  wake_.notify_all();
  thread_.join();
}

void StepThread::submit(Job& job) {
  std::unique_lock<std::mutex> lock(mutex_);
  if (tail_) tail_->next = &job;
  else head_ = &job;
  tail_ = &job;
  wake_.notify_one();
  done_.wait(lock, [&] { return job.done; });
  if (job.error) std::rethrow_exception(job.error);
}

void StepThread::loop() {
  std::unique_lock<std::mutex> lock(mutex_);
  for (;;) {
    wake_.wait(lock, [&] { return stop_ || head_; });
    if (!head_) return;  // stopping with nothing queued
    Job* job = head_;
    head_ = job->next;
    if (!head_) tail_ = nullptr;
    lock.unlock();
    try {
      job->call(job->ctx);
    } catch (...) {
      job->error = std::current_exception();
    }
    lock.lock();
    job->done = true;
    done_.notify_all();
  }
}

}  // namespace evla::serve
