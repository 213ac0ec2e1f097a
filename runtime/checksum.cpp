#include "runtime/checksum.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <vector>

#include "core/checked_input.h"
#include "core/error.h"

namespace evla {

uint64_t file_checksum(const std::string& path) {
  // O_NONBLOCK and the mode check: a FIFO or device would block or never end.
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK);
  if (fd < 0) throw Error(path + ": cannot open: " + std::strerror(errno));
  struct stat sb {};
  if (::fstat(fd, &sb) != 0 || !S_ISREG(sb.st_mode)) {
    ::close(fd);
    throw Error(path + ": not a regular file");
  }
  uint64_t h = 0xcbf29ce484222325ull;
  std::vector<uint8_t> buf(1 << 16);
  for (;;) {
    const ssize_t n = ::read(fd, buf.data(), buf.size());
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) {
      const std::string e = std::strerror(errno);
      ::close(fd);
      throw Error(path + ": cannot read: " + e);
    }
    if (n == 0) break;
    for (ssize_t i = 0; i < n; ++i) {
      h ^= buf[static_cast<size_t>(i)];
      h *= 0x100000001b3ull;
    }
  }
  ::close(fd);
  return h;
}

std::string checksum_hex(uint64_t c) {
  char s[17];
  std::snprintf(s, sizeof(s), "%016llx", static_cast<unsigned long long>(c));
  return s;
}

void verify_model_checksum(const std::string& dir) {
  const std::string list = dir + "/checksum.txt";
  struct stat sb {};
  if (::lstat(list.c_str(), &sb) != 0) return;  // none: nothing to verify
  std::string text = read_regular_file(list, "checksum file", 4096);
  const size_t b = text.find_first_not_of(" \t\r\n");
  const size_t e = text.find_last_not_of(" \t\r\n");
  const std::string want = b == std::string::npos ? "" : text.substr(b, e - b + 1);
  bool hex = want.size() == 16;
  for (char ch : want) hex = hex && ((ch >= '0' && ch <= '9') || (ch >= 'a' && ch <= 'f'));
  if (!hex) throw Error(list + ": expected the 16 lower-case hex digits of model.safetensors' checksum, found '" + excerpt(want) + "'");
  const std::string weights = dir + "/model.safetensors";
  const std::string got = checksum_hex(file_checksum(weights));
  if (got != want)
    throw Error(weights + ": checksum " + got + " differs from " + want + " in " + list +
                " (a corrupted or replaced weights file; --no-checksum skips this check)");
}

}  // namespace evla
