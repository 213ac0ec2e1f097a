// Counts heap allocations in this process (malloc family and operator new, which calls malloc), for
// the zero-allocation tests and `evla soak`. Linked into evla and evla_tests as an object library
// (a static archive would not reliably pull in the malloc interposer).
// Interposes glibc's malloc; disabled under sanitizers, which bring their own allocator.
#pragma once
#include <atomic>
#include <cstdint>

namespace evla::diag {
bool alloc_counting_available();
uint64_t alloc_count();
}  // namespace evla::diag
