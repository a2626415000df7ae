#include "wal.hpp"

#include <fcntl.h>
#include <sys/uio.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <filesystem>

#include "codec.hpp"
#include "durable_file.hpp"

namespace adit::api::internal {

namespace fs = std::filesystem;

namespace {

Status errnoStatus(const std::string& what, const std::string& path) {
  return Status(StatusCode::kUnavailable, what + ": " + std::strerror(errno), path);
}

std::uint32_t recordCrc(std::uint32_t length, std::uint64_t seq, std::string_view payload) {
  char head[12];
  std::memcpy(head, &length, 4);
  std::memcpy(head + 4, &seq, 8);
  return crc32(payload, crc32(std::string_view(head, 12)));
}

// Writes the header and the payload with as few writev() calls as the kernel allows (no copy
// of the payload into a record buffer).
bool writeAll(int fd, std::string_view head, std::string_view payload) {
  iovec iov[2] = {{const_cast<char*>(head.data()), head.size()},
                  {const_cast<char*>(payload.data()), payload.size()}};
  int first = 0;
  while (first < 2) {
    const ssize_t w = ::writev(fd, iov + first, 2 - first);
    if (w < 0) {
      if (errno == EINTR) continue;
      return false;
    }
    auto left = static_cast<std::size_t>(w);
    while (first < 2 && left >= iov[first].iov_len) {
      left -= iov[first].iov_len;
      ++first;
    }
    if (first < 2) {
      iov[first].iov_base = static_cast<char*>(iov[first].iov_base) + left;
      iov[first].iov_len -= left;
    }
  }
  return true;
}

}  // namespace

std::string walSegmentPath(const std::string& dir, std::uint64_t first_seq) {
  char name[32];
  std::snprintf(name, sizeof name, "%020llu.wal", static_cast<unsigned long long>(first_seq));
  return (fs::path(dir) / name).string();
}

std::vector<WalSegment> listWalSegments(const std::string& dir) {
  std::vector<WalSegment> out;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(dir, ec)) {
    const std::string name = e.path().filename().string();
    if (name.size() != 24 || name.substr(20) != ".wal") continue;
    if (!std::all_of(name.begin(), name.begin() + 20, [](char c) { return c >= '0' && c <= '9'; }))
      continue;
    WalSegment s;
    s.first_seq = std::stoull(name.substr(0, 20));
    s.path = e.path().string();
    s.bytes = static_cast<std::uint64_t>(e.file_size(ec));
    out.push_back(std::move(s));
  }
  std::sort(out.begin(), out.end(),
            [](const WalSegment& a, const WalSegment& b) { return a.first_seq < b.first_seq; });
  return out;
}

StatusOr<WalScan> scanWalSegment(
    const std::string& path, bool repair,
    const std::function<Status(std::uint64_t, std::string_view)>& on_record) {
  StatusOr<std::string> bytes = readWholeFile(path);
  if (!bytes) return bytes.status();
  const std::string& b = *bytes;
  WalScan scan;
  std::size_t pos = 0;
  while (b.size() - pos >= kWalHeaderBytes) {
    Reader r(std::string_view(b).substr(pos, kWalHeaderBytes));
    const std::uint32_t magic = r.u32();
    const std::uint32_t length = r.u32();
    const std::uint64_t seq = r.u64();
    const std::uint32_t crc = r.u32();
    if (magic != kWalMagic || length > kWalMaxPayload) break;
    if (b.size() - pos - kWalHeaderBytes < length) break;
    const std::string_view payload = std::string_view(b).substr(pos + kWalHeaderBytes, length);
    if (recordCrc(length, seq, payload) != crc) break;
    if (Status s = on_record(seq, payload); !s) return s;
    pos += kWalHeaderBytes + length;
    ++scan.records;
  }
  scan.valid_bytes = pos;
  scan.truncated_bytes = b.size() - pos;
  if (repair && scan.truncated_bytes > 0) {
    const int fd = ::open(path.c_str(), O_WRONLY | O_CLOEXEC);
    if (fd < 0) return errnoStatus("cannot open to truncate the torn tail", path);
    const bool ok = ::ftruncate(fd, static_cast<off_t>(pos)) == 0 && ::fsync(fd) == 0;
    Status s = ok ? Status::ok() : errnoStatus("cannot truncate the torn tail", path);
    ::close(fd);
    if (!s) return s;
  }
  return scan;
}

WalWriter::~WalWriter() { close(); }

void WalWriter::close() {
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

Status WalWriter::open(const std::string& dir, std::uint64_t next_seq,
                       std::uint64_t segment_limit_bytes, bool sync) {
  close();
  dir_ = dir;
  segment_limit_ = segment_limit_bytes;
  sync_ = sync;
  broken_ = false;
  return startSegment(next_seq);
}

Status WalWriter::startSegment(std::uint64_t first_seq) {
  // Records written but not yet synced by a group commit must be durable before their segment
  // is closed (a sync handle taken later refers to the new segment).
  if (fd_ >= 0 && sync_ && segment_bytes_ > 0 && ::fdatasync(fd_) != 0) {
    broken_ = true;
    return errnoStatus("cannot fsync WAL segment", walSegmentPath(dir_, first_seq_));
  }
  close();
  const std::string path = walSegmentPath(dir_, first_seq);
  // A file of that name can only be a segment left with no intact record (its first record
  // would have this seq, which is not acked yet): start it afresh.
  fd_ = ::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd_ < 0) return errnoStatus("cannot create WAL segment", path);
  first_seq_ = first_seq;
  segment_bytes_ = 0;
  if (sync_) {
    if (::fsync(fd_) != 0) return errnoStatus("cannot fsync WAL segment", path);
    if (Status s = fsyncDirectory(dir_); !s) return s;
  }
  return Status::ok();
}

Status WalWriter::rotate(std::uint64_t next_seq) {
  if (broken_) return Status(StatusCode::kUnavailable, "the WAL had a write error", dir_);
  if (fd_ >= 0 && segment_bytes_ == 0) {
    if (next_seq == first_seq_) return Status::ok();
    // Rename the empty segment to its new first seq.
    close();
    std::error_code ec;
    fs::remove(walSegmentPath(dir_, first_seq_), ec);
  }
  return startSegment(next_seq);
}

Status WalWriter::write(std::uint64_t seq, std::string_view payload) {
  if (broken_ || fd_ < 0)
    return Status(StatusCode::kUnavailable, "the WAL had a write error; restart to recover", dir_);
  if (payload.size() > kWalMaxPayload)
    return Status(StatusCode::kResourceExhausted, "batch too large for one WAL record",
                  "measurements");
  if (segment_bytes_ > 0 && segment_bytes_ >= segment_limit_) {
    if (Status s = rotate(seq); !s) return s;
  }
  const auto length = static_cast<std::uint32_t>(payload.size());
  Writer w;
  w.u32(kWalMagic);
  w.u32(length);
  w.u64(seq);
  w.u32(recordCrc(length, seq, payload));
  if (!writeAll(fd_, w.bytes(), payload)) {
    Status s = errnoStatus("cannot append to WAL segment", walSegmentPath(dir_, first_seq_));
    if (::ftruncate(fd_, static_cast<off_t>(segment_bytes_)) != 0 ||
        ::lseek(fd_, 0, SEEK_END) < 0) {
      // Cut the partial record off, so a later acked record is not hidden behind garbage.
      broken_ = true;
    }
    return s;
  }
  segment_bytes_ += kWalHeaderBytes + payload.size();
  return Status::ok();
}

StatusOr<int> WalWriter::syncHandle() {
  if (broken_ || fd_ < 0)
    return Status(StatusCode::kUnavailable, "the WAL had a write error; restart to recover", dir_);
  if (!sync_) return -1;
  const int fd = ::fcntl(fd_, F_DUPFD_CLOEXEC, 0);
  if (fd < 0) return errnoStatus("cannot duplicate the WAL descriptor", dir_);
  return fd;
}

Status syncWalHandle(int fd, const std::string& dir) {
  if (fd < 0) return Status::ok();
  const bool ok = ::fdatasync(fd) == 0;
  Status s = ok ? Status::ok() : errnoStatus("cannot fsync WAL segment", dir);
  ::close(fd);
  return s;
}

Status WalWriter::append(std::uint64_t seq, std::string_view payload) {
  if (Status s = write(seq, payload); !s) return s;
  StatusOr<int> fd = syncHandle();
  if (!fd) return fd.status();
  if (Status s = syncWalHandle(*fd, dir_); !s) {
    // After a failed fsync the page cache state is unknown (Linux may drop the dirty
    // pages): refuse further appends; a restart recovers from what is on disk.
    broken_ = true;
    return s;
  }
  return Status::ok();
}

}  // namespace adit::api::internal
