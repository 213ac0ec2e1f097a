#include "eval/alloc_counter.h"

#include <cstddef>

#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define EVLA_NO_MALLOC_HOOK 1
#endif
#if defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer)
#define EVLA_NO_MALLOC_HOOK 1
#endif
#endif

namespace {
std::atomic<uint64_t> g_allocs{0};
// Static TLS of the executable (this file is linked in, never dlopened): no allocation on access.
thread_local uint64_t tl_allocs = 0, tl_driver_allocs = 0;
thread_local int tl_driver_depth = 0;

inline void count() {
  g_allocs.fetch_add(1, std::memory_order_relaxed);
  if (tl_driver_depth) ++tl_driver_allocs;
  else ++tl_allocs;
}
}  // namespace

extern "C" void evla_driver_call_enter() { ++tl_driver_depth; }
extern "C" void evla_driver_call_exit() { --tl_driver_depth; }

namespace evla::diag {
uint64_t alloc_count() { return g_allocs.load(std::memory_order_relaxed); }
uint64_t thread_alloc_count() { return tl_allocs; }
uint64_t thread_driver_alloc_count() { return tl_driver_allocs; }
#ifdef EVLA_NO_MALLOC_HOOK
bool alloc_counting_available() { return false; }
#else
bool alloc_counting_available() { return true; }
#endif
}  // namespace evla::diag

#ifndef EVLA_NO_MALLOC_HOOK
extern "C" {
void* __libc_malloc(size_t);
void* __libc_calloc(size_t, size_t);
void* __libc_realloc(void*, size_t);
void* __libc_memalign(size_t, size_t);

void* malloc(size_t n) {
  count();
  return __libc_malloc(n);
}
void* calloc(size_t a, size_t b) {
  count();
  return __libc_calloc(a, b);
}
void* realloc(void* p, size_t n) {
  count();
  return __libc_realloc(p, n);
}
void* memalign(size_t al, size_t n) {
  count();
  return __libc_memalign(al, n);
}
void* aligned_alloc(size_t al, size_t n) {
  count();
  return __libc_memalign(al, n);
}
int posix_memalign(void** out, size_t al, size_t n) {
  count();
  *out = __libc_memalign(al, n);
  return *out ? 0 : 12;  // ENOMEM
}
}
#endif
