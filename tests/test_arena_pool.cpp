#include <doctest/doctest.h>

#include <atomic>
#include <cstdint>
#include <vector>

#include "core/arena.h"
#include "core/error.h"
#include "core/thread_pool.h"

using namespace evla;

TEST_CASE("arena: aligned bump allocation and a clear error when full") {
  Arena a(1024);
  float* p = a.alloc_floats(3, "x");
  float* q = a.alloc_floats(5, "y");
  CHECK(reinterpret_cast<uintptr_t>(p) % Arena::kAlign == 0);
  CHECK(reinterpret_cast<uintptr_t>(q) % Arena::kAlign == 0);
  CHECK(q - p == 16);  // 3 floats rounded up to 64 bytes
  try {
    a.alloc_floats(10000, "big cache");
    FAIL("expected an error");
  } catch (const Error& e) {
    CHECK(std::string(e.what()).find("big cache") != std::string::npos);
  }
}

TEST_CASE("thread pool: every index covered exactly once, many calls") {
  for (int threads : {1, 2, 3}) {
    ThreadPool pool(threads);
    CHECK(pool.size() == threads);
    for (int64_t n : {1, 2, 7, 100, 1001}) {
      std::vector<std::atomic<int>> hits(n);
      for (int rep = 0; rep < 20; ++rep)
        pool.parallel_for(n, [&](int64_t b, int64_t e) {
          for (int64_t i = b; i < e; ++i) hits[i]++;
        });
      for (int64_t i = 0; i < n; ++i) CHECK(hits[i] == 20);
    }
  }
}
