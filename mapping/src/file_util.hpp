// Durable file writing shared by snapshot and keyframe files: write to "<path>.tmp", fsync,
// rename over `path`, fsync the directory. A crash leaves the old file or the new one.
#pragma once

#include <string>
#include <string_view>

#include "adit/mapping/status.hpp"

namespace adit::mapping {

// Writes `bytes` to `path` atomically and durably.
Status writeFileAtomic(const std::string& path, std::string_view bytes);
// Makes an already written temporary file durable and moves it over `path`.
Status commitTempFile(const std::string& tmp_path, const std::string& path);
// FNV-1a 64-bit checksum (detects truncation and corruption; not cryptographic).
std::uint64_t fnv1a64(std::string_view bytes);

}  // namespace adit::mapping
