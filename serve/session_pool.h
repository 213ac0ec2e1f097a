// The sessions of a server, created and warmed up once at start: one per allowed client, each
// with its own Policy, all on one shared thread pool and one step thread. A connection takes a
// free session and gives it back (with a new episode) when it ends; when none is free the
// client is refused. Protocol-independent (the openpi server takes one per connection; the GR00T
// server holds one for its life).
#pragma once
#include <condition_variable>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "runtime/policy.h"
#include "core/thread_pool.h"
#include "serve/mapping.h"
#include "serve/session.h"
#include "serve/step_thread.h"

namespace evla::serve {

struct PoolOptions {
  std::string model_dir;
  PolicyOptions policy;      // threads: the size of the shared thread pool (0: all cores)
  std::string mapping_file;  // "": default_mapping of the model
  SessionOptions session;
  int sessions = 4;          // --max-clients
};

class SessionPool {
 public:
  // Loads the model once per session; throws evla::Error (model, mapping, scheduler spec).
  explicit SessionPool(const PoolOptions& opt);
  ~SessionPool();

  // A free session, or nullptr when all are taken.
  Session* acquire();
  // Gives a session back; it starts a new episode for its next client.
  void release(Session* s);
  int size() const { return static_cast<int>(sessions_.size()); }
  int in_use() const;
  // Waits until at most `n` sessions are in use (a connection gives its session back just after
  // it closes); false when `timeout_s` passes first.
  bool wait_in_use_at_most(int n, double timeout_s) const;
  // Any session (for what all share: the model's config, the mapping, the scheduler).
  const Session& front() const { return *sessions_.front(); }
  StepThread& steps() { return *steps_; }
  ThreadPool& thread_pool() { return *pool_; }

 private:
  std::unique_ptr<ThreadPool> pool_;  // declared first: destroyed after the sessions
  std::unique_ptr<StepThread> steps_;
  std::vector<std::unique_ptr<Session>> sessions_;
  std::vector<bool> taken_;
  mutable std::mutex mutex_;
  mutable std::condition_variable released_;
};

}  // namespace evla::serve
