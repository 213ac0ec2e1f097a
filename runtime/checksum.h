// A 64-bit FNV-1a checksum of a file (committed models list theirs in checksum.txt; `evla info`
// prints it): catches a truncated or swapped weights file, not an adversary.
#pragma once
#include <cstdint>
#include <string>

namespace evla {

uint64_t file_checksum(const std::string& path);
std::string checksum_hex(uint64_t c);

// When <dir>/checksum.txt exists: it must be a regular file holding the 16 hex digits of
// file_checksum(<dir>/model.safetensors) (whitespace around them allowed), else an Error naming
// the file and both checksums. No checksum.txt: nothing is checked (random and shape models).
void verify_model_checksum(const std::string& dir);

}  // namespace evla
