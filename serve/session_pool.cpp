#include "serve/session_pool.h"

#include <chrono>

#include "core/error.h"

namespace evla::serve {

SessionPool::SessionPool(const PoolOptions& opt) {
  if (opt.sessions < 1 || opt.sessions > 256)
    throw Error("max clients: " + std::to_string(opt.sessions) + " must be in [1, 256]");
  pool_ = std::make_unique<ThreadPool>(opt.policy.threads);
  steps_ = std::make_unique<StepThread>();
  PolicyOptions po = opt.policy;
  po.pool = pool_.get();
  Mapping mapping;
  for (int i = 0; i < opt.sessions; ++i) {
    std::unique_ptr<Policy> p = Policy::load(opt.model_dir, po);
    if (i == 0)
      mapping = opt.mapping_file.empty() ? default_mapping(p->model().config())
                                         : load_mapping(opt.mapping_file, p->model().config());
    sessions_.push_back(std::make_unique<Session>(std::move(p), mapping, opt.session, steps_.get()));
  }
  taken_.assign(sessions_.size(), false);
}

SessionPool::~SessionPool() {
  sessions_.clear();  // before the step thread and the thread pool they use
  steps_.reset();
}

Session* SessionPool::acquire() {
  std::lock_guard<std::mutex> lock(mutex_);
  for (size_t i = 0; i < sessions_.size(); ++i)
    if (!taken_[i]) {
      taken_[i] = true;
      return sessions_[i].get();
    }
  return nullptr;
}

void SessionPool::release(Session* s) {
  if (!s) return;
  s->reset();
  {
    std::lock_guard<std::mutex> lock(mutex_);
    for (size_t i = 0; i < sessions_.size(); ++i)
      if (sessions_[i].get() == s) taken_[i] = false;
  }
  released_.notify_all();
}

bool SessionPool::wait_in_use_at_most(int n, double timeout_s) const {
  std::unique_lock<std::mutex> lock(mutex_);
  return released_.wait_for(lock, std::chrono::duration<double>(timeout_s), [&] {
    int used = 0;
    for (bool t : taken_) used += t;
    return used <= n;
  });
}

int SessionPool::in_use() const {
  std::lock_guard<std::mutex> lock(mutex_);
  int n = 0;
  for (bool t : taken_) n += t;
  return n;
}

}  // namespace evla::serve
