// Comparing a client's API key or token with the server's: in time that depends only on the
// lengths, so a key is not found byte by byte through response times.
#pragma once
#include <string_view>

namespace evla::serve {

bool same_secret(std::string_view a, std::string_view b);

}  // namespace evla::serve
