// Durable file operations (POSIX): atomic replacement (temp + fsync + rename + directory fsync),
// directory creation whose entry is fsync'ed in the parent, whole-file reads.
#pragma once

#include <string>
#include <string_view>

#include "adit/mapping/status.hpp"

namespace adit::api::internal {

// fsync of a directory, so that entries created or renamed in it survive a crash.
Status fsyncDirectory(const std::string& dir);
// Creates `dir` and missing parents; fsyncs each parent whose entry it created.
Status createDirectoryDurable(const std::string& dir);
// Writes `bytes` to `path` atomically: a crash leaves the old file or the new one.
Status writeFileAtomic(const std::string& path, std::string_view bytes);
// kNotFound for a missing file, kUnavailable for other read errors (field = path).
StatusOr<std::string> readWholeFile(const std::string& path);

}  // namespace adit::api::internal
