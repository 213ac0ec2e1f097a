// Counts heap allocations in this process (malloc family and operator new, which calls malloc), for
// the zero-allocation tests and `evla soak`. Linked into evla and evla_tests as an object library
// (a static archive would not reliably pull in the malloc interposer).
// Interposes glibc's malloc; disabled under sanitizers, which bring their own allocator.
#pragma once
#include <atomic>
#include <cstdint>

namespace evla::diag {
bool alloc_counting_available();
// Every allocation in the process, on any thread.
uint64_t alloc_count();
// Allocations made by the calling thread outside Vulkan driver calls. The Vulkan context marks
// vkQueueSubmit / vkWaitForFences as driver calls (evla_driver_call_enter/exit below): a
// software driver such as lavapipe allocates inside them and on its own worker threads, which
// is the driver's doing, not the runtime's. The Vulkan zero-allocation test counts this.
uint64_t thread_alloc_count();
// Allocations the calling thread made inside driver calls (reported next to the count above).
uint64_t thread_driver_alloc_count();
}  // namespace evla::diag

// Called by kernels/vulkan/context.cpp around driver calls (weak there: without this object
// library linked in, nothing is called).
extern "C" void evla_driver_call_enter();
extern "C" void evla_driver_call_exit();
