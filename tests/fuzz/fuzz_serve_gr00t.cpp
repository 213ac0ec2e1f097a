// libFuzzer entry point for the GR00T request harness (tests/fuzz/harness.h); built with EVLA_FUZZ, run by tools/fuzz.
#include "tests/fuzz/harness.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  evla::fuzz::serve_gr00t(data, size);
  return 0;
}
