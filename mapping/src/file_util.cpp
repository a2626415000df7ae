#include "file_util.hpp"

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>

namespace adit::mapping {

namespace {

Status ioError(const std::string& path, const char* what) {
  return {StatusCode::kInternal, std::string(what) + ": " + std::strerror(errno), path};
}

Status fsyncPath(const std::string& path, int flags) {
  const int fd = ::open(path.c_str(), flags);
  if (fd < 0) return ioError(path, "cannot open for fsync");
  const int rc = ::fsync(fd);
  ::close(fd);
  if (rc != 0) return ioError(path, "fsync failed");
  return Status::ok();
}

}  // namespace

std::uint64_t fnv1a64(std::string_view bytes) {
  std::uint64_t h = 1469598103934665603ULL;
  for (const char c : bytes) {
    h ^= static_cast<std::uint8_t>(c);
    h *= 1099511628211ULL;
  }
  return h;
}

Status commitTempFile(const std::string& tmp_path, const std::string& path) {
  if (Status s = fsyncPath(tmp_path, O_RDONLY); !s) return s;
  if (std::rename(tmp_path.c_str(), path.c_str()) != 0)
    return ioError(path, "cannot rename temporary file");
  std::filesystem::path dir = std::filesystem::path(path).parent_path();
  if (dir.empty()) dir = std::filesystem::current_path();
  return fsyncPath(dir.string(), O_RDONLY | O_DIRECTORY);
}

Status writeFileAtomic(const std::string& path, std::string_view bytes) {
  // (filesystem::path: GCC 12 warns falsely (-Wrestrict) on std::string + literal here)
  const std::string tmp = (std::filesystem::path(path) += ".tmp").string();
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  if (fd < 0) return ioError(tmp, "cannot create file");
  std::size_t done = 0;
  while (done < bytes.size()) {
    const ssize_t n = ::write(fd, bytes.data() + done, bytes.size() - done);
    if (n < 0) {
      if (errno == EINTR) continue;
      ::close(fd);
      return ioError(tmp, "write failed");
    }
    done += static_cast<std::size_t>(n);
  }
  if (::close(fd) != 0) return ioError(tmp, "close failed");
  return commitTempFile(tmp, path);
}

}  // namespace adit::mapping
