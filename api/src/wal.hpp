// The write-ahead log of one map: a directory of segment files named by the sequence number of
// their first record ("00000000000000000042.wal"), each a sequence of records
//
//   u32 magic 'AWAL' | u32 payload length | u64 seq | u32 CRC-32 of (length, seq, payload) |
//   payload
//
// (little-endian). A record is acknowledged only after write() and fdatasync() of its segment
// returned; a new segment is followed by an fsync of the directory. A write or sync error cuts
// the segment back to its last good length (or, if that fails too, refuses all further
// appends), so a failed append never leaves garbage in front of a later acknowledged record.
//
// Recovery reads the segments in order and stops a segment at its first torn record (short
// header or payload, bad magic, bad checksum, absurd length): that tail is cut off
// (ftruncate + fsync), which is what a crash during a write leaves behind.
//
// Group commit: write() appends a record without syncing and syncHandle() hands out a
// duplicate of the current segment's descriptor; a caller fdatasync()s it outside the writer's
// lock (WalSync), so while one thread waits for the disk the next batches are written, and one
// fdatasync makes every record written before it durable. Records of a segment closed by
// rotation are synced before it is closed.
//
// Thread safety: a WalWriter is used by one thread at a time (the map's ingest mutex); a
// WalSync handle may be used by another thread concurrently.
#pragma once

#include <cstdint>
#include <functional>
#include <string>
#include <string_view>
#include <vector>

#include "adit/mapping/status.hpp"

namespace adit::api::internal {

inline constexpr std::uint32_t kWalMagic = 0x4C415741u;  // "AWAL"
inline constexpr std::size_t kWalHeaderBytes = 20;
inline constexpr std::uint32_t kWalMaxPayload = 1u << 30;

struct WalSegment {
  std::uint64_t first_seq = 0;
  std::string path;
  std::uint64_t bytes = 0;
};

// Segments of `dir`, ascending first_seq (files that do not match the naming are ignored).
std::vector<WalSegment> listWalSegments(const std::string& dir);

// fdatasync()s and closes a handle from WalWriter::syncHandle() (-1: nothing to do).
Status syncWalHandle(int fd, const std::string& dir);
std::string walSegmentPath(const std::string& dir, std::uint64_t first_seq);

struct WalScan {
  std::uint64_t valid_bytes = 0;      // length of the intact prefix
  std::uint64_t truncated_bytes = 0;  // torn tail (cut off when `repair`)
  std::uint64_t records = 0;
};
// Calls `on_record(seq, payload)` for every intact record of the segment in file order; stops
// at the first torn one. With `repair`, truncates the file to its intact prefix and fsyncs it.
// Errors: the file cannot be read or repaired (kUnavailable), `on_record` failed (its status).
StatusOr<WalScan> scanWalSegment(
    const std::string& path, bool repair,
    const std::function<Status(std::uint64_t seq, std::string_view payload)>& on_record);

class WalWriter {
 public:
  WalWriter() = default;
  ~WalWriter();
  WalWriter(const WalWriter&) = delete;
  WalWriter& operator=(const WalWriter&) = delete;

  // Starts a new segment whose first record will be `next_seq` in `dir` (which must exist).
  Status open(const std::string& dir, std::uint64_t next_seq, std::uint64_t segment_limit_bytes,
              bool sync);
  // Appends one record and makes it durable (write + fdatasync). Rotates to a new segment
  // first when the current one is over the limit.
  Status append(std::uint64_t seq, std::string_view payload);
  // Appends one record without syncing it (group commit: make it durable with syncHandle()).
  // A failed write cuts the partial record off (or marks the writer broken).
  Status write(std::uint64_t seq, std::string_view payload);
  // A descriptor of the current segment (dup'ed, so rotation may close the writer's own) to
  // fdatasync outside the writer's lock, or -1 when sync is off; kUnavailable when broken.
  StatusOr<int> syncHandle();
  // After a failed fdatasync of a handle: the page cache state is unknown, refuse appends.
  void markBroken() { broken_ = true; }
  // Closes the current segment and starts a new one at `next_seq` (no-op when the current
  // segment is still empty).
  Status rotate(std::uint64_t next_seq);
  void close();

  std::uint64_t currentSegmentFirstSeq() const { return first_seq_; }
  const std::string& dir() const { return dir_; }

 private:
  Status startSegment(std::uint64_t first_seq);

  std::string dir_;
  int fd_ = -1;
  std::uint64_t first_seq_ = 0;
  std::uint64_t segment_bytes_ = 0;
  std::uint64_t segment_limit_ = 64ull << 20;
  bool sync_ = true;
  bool broken_ = false;
};

}  // namespace adit::api::internal
