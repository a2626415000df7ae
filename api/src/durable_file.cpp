#include "durable_file.hpp"

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>

namespace adit::api::internal {

namespace fs = std::filesystem;

namespace {
Status errnoStatus(const std::string& what, const std::string& path) {
  return Status(StatusCode::kUnavailable, what + ": " + std::strerror(errno), path);
}
}  // namespace

Status fsyncDirectory(const std::string& dir) {
  const int fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd < 0) return errnoStatus("cannot open directory", dir);
  const int rc = ::fsync(fd);
  ::close(fd);
  if (rc != 0) return errnoStatus("cannot fsync directory", dir);
  return Status::ok();
}

Status createDirectoryDurable(const std::string& dir) {
  std::error_code ec;
  if (fs::is_directory(dir, ec)) return Status::ok();
  const fs::path p(dir);
  if (p.has_parent_path() && p.parent_path() != p) {
    if (Status s = createDirectoryDurable(p.parent_path().string()); !s) return s;
  }
  if (!fs::create_directory(p, ec) && !fs::is_directory(p)) {
    return Status(StatusCode::kUnavailable, "cannot create directory: " + ec.message(), dir);
  }
  const fs::path parent = p.has_parent_path() ? p.parent_path() : fs::path(".");
  return fsyncDirectory(parent.empty() ? "." : parent.string());
}

Status writeFileAtomic(const std::string& path, std::string_view bytes) {
  const std::string tmp = path + ".tmp";
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) return errnoStatus("cannot create", tmp);
  std::size_t done = 0;
  while (done < bytes.size()) {
    const ssize_t n = ::write(fd, bytes.data() + done, bytes.size() - done);
    if (n < 0) {
      if (errno == EINTR) continue;
      Status s = errnoStatus("cannot write", tmp);
      ::close(fd);
      return s;
    }
    done += static_cast<std::size_t>(n);
  }
  if (::fsync(fd) != 0) {
    Status s = errnoStatus("cannot fsync", tmp);
    ::close(fd);
    return s;
  }
  ::close(fd);
  if (::rename(tmp.c_str(), path.c_str()) != 0) return errnoStatus("cannot rename over", path);
  fs::path parent = fs::path(path).parent_path();
  return fsyncDirectory(parent.empty() ? "." : parent.string());
}

StatusOr<std::string> readWholeFile(const std::string& path) {
  std::error_code ec;
  if (!fs::exists(path, ec)) return Status(StatusCode::kNotFound, "no such file", path);
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status(StatusCode::kUnavailable, "cannot open", path);
  std::ostringstream ss;
  ss << in.rdbuf();
  if (in.bad()) return Status(StatusCode::kUnavailable, "cannot read", path);
  return ss.str();
}

}  // namespace adit::api::internal
