// Output files written whole with every error checked (open, each write, close), and a check of
// an output path before a long run starts. Header-only so that the simulator (which does not link
// the runtime) uses the same code; callers throw their own error type with the reason.
#pragma once
#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <string>
#include <string_view>

namespace evla {

// Writes `data` to `path` (created or truncated). Returns "" on success, else the reason, e.g.
// "write failed: No space left on device".
inline std::string write_whole_file(const std::string& path, std::string_view data) {
  // O_NONBLOCK for the open only: a FIFO without a reader fails (ENXIO) instead of waiting forever.
  const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC | O_NONBLOCK, 0644);
  if (fd < 0) return std::string("cannot open for writing: ") + std::strerror(errno);
  const int flags = ::fcntl(fd, F_GETFL);
  if (flags >= 0) ::fcntl(fd, F_SETFL, flags & ~O_NONBLOCK);
  size_t done = 0;
  while (done < data.size()) {
    const ssize_t n = ::write(fd, data.data() + done, data.size() - done);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) {
      const std::string e = n < 0 ? std::strerror(errno) : "no progress";
      ::close(fd);
      return "write failed: " + e;
    }
    done += static_cast<size_t>(n);
  }
  if (::close(fd) != 0) return std::string("close failed: ") + std::strerror(errno);
  return "";
}

// "" when `path` can be written: its folder exists and is writable, and the path is not a
// folder and, when it exists, writable. Else the reason. Nothing is created.
inline std::string output_path_problem(const std::string& path) {
  if (path.empty()) return "the path is empty";
  const size_t slash = path.find_last_of('/');
  const std::string dir = slash == std::string::npos ? "." : (slash == 0 ? "/" : path.substr(0, slash));
  struct stat sb {};
  if (::stat(dir.c_str(), &sb) != 0) return "folder '" + dir + "': " + std::strerror(errno);
  if (!S_ISDIR(sb.st_mode)) return "'" + dir + "' is not a folder";
  if (::stat(path.c_str(), &sb) == 0) {
    if (S_ISDIR(sb.st_mode)) return "it is a folder";
    if (::access(path.c_str(), W_OK) != 0) return std::string("not writable: ") + std::strerror(errno);
    return "";
  }
  if (::access(dir.c_str(), W_OK | X_OK) != 0)
    return "folder '" + dir + "' is not writable: " + std::strerror(errno);
  return "";
}

}  // namespace evla
