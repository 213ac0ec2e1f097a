// libFuzzer entry point for the serve observation harness (tests/fuzz/harness.h); built with EVLA_FUZZ, run by tools/fuzz.
#include "tests/fuzz/harness.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  evla::fuzz::serve(data, size);
  return 0;
}
