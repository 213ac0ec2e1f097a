// One exception type for every user-facing error: the message names the file, tensor or field.
#pragma once
#include <stdexcept>
#include <string>

namespace evla {

class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& what) : std::runtime_error(what) {}
};

}  // namespace evla
