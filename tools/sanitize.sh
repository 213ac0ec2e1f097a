#!/usr/bin/env bash
# Builds and runs the test suite under a sanitizer (docs/ROBUSTNESS.md, "Sanitizers"):
#   tools/sanitize.sh asan    AddressSanitizer + UndefinedBehaviorSanitizer, the whole suite
#                             (Vulkan tests included, on lavapipe), build-asan/
#   tools/sanitize.sh tsan    ThreadSanitizer, the whole suite without the Vulkan backend
#                             (the threaded code: pool, kernels, policies in threads), build-tsan/
# Any report fails the run (halt_on_error); doctest arguments may follow, e.g. -tc='concurrency*'.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
kind="${1:-}"
shift || true
export CCACHE_BASEDIR="${CCACHE_BASEDIR:-$here}"
# -g builds: ccache would hash the working directory, so a fresh clone (CI) never hits.
export CCACHE_NOHASHDIR="${CCACHE_NOHASHDIR:-1}"
case "$kind" in
  asan)
    dir="$here/build-asan"
    cmake -S "$here" -B "$dir" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo -DEVLA_ASAN=ON >/dev/null
    export ASAN_OPTIONS="${ASAN_OPTIONS:-detect_leaks=1:abort_on_error=1:strict_string_checks=1:detect_stack_use_after_return=1}"
    export UBSAN_OPTIONS="${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1}"
    # Leaks inside the system's Vulkan driver (lavapipe/LLVM) are not ours: tests/lsan.supp.
    export LSAN_OPTIONS="${LSAN_OPTIONS:-suppressions=$here/tests/lsan.supp:print_suppressions=0}"
    ;;
  tsan)
    dir="$here/build-tsan"
    cmake -S "$here" -B "$dir" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo -DEVLA_TSAN=ON -DEVLA_VULKAN=OFF >/dev/null
    # libzmq's internal hand-offs are invisible to TSan: tests/tsan.supp.
    export TSAN_OPTIONS="${TSAN_OPTIONS:-halt_on_error=1:second_deadlock_stack=1:suppressions=$here/tests/tsan.supp}"
    ;;
  *) echo "usage: tools/sanitize.sh asan|tsan [doctest options]" >&2; exit 2 ;;
esac
cmake --build "$dir" -j"$(nproc)" --target evla_tests
cd "$dir"
if [ "$kind" = asan ] && [ $# -eq 0 ]; then
  # The Vulkan cases run without leak checking: on some machines the loader unloads the system
  # driver (lavapipe) before LeakSanitizer reports at exit, and the driver's own leftover
  # allocations then come from an unknown module that tests/lsan.supp cannot name. Every other
  # case (the CPU runtime, scheduler, simulator) keeps leak checking, with no Vulkan driver to
  # load (a missing ICD file: a case that would open a device takes the CPU); addressing and UB
  # errors are checked everywhere.
  VK_DRIVER_FILES=/nonexistent/icd.json VK_ICD_FILENAMES=/nonexistent/icd.json \
    EVLA_SOURCE_DIR="$here" ./evla_tests -tce='vulkan*'
  ASAN_OPTIONS="$ASAN_OPTIONS:detect_leaks=0" EVLA_SOURCE_DIR="$here" ./evla_tests -tc='vulkan*'
else
  EVLA_SOURCE_DIR="$here" ./evla_tests "$@"
fi
