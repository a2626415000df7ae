// Snapshots: a TsdfVolume written to an OpenVDB .vdb file (readable by any OpenVDB tool,
// e.g. `vdb_print -l map.vdb`) and its keyframe store beside it.
//
// The .vdb holds these grids, all with the same voxel transform:
//   distance      FloatGrid, level-set class: the signed distance (m); active = observed
//   weight        FloatGrid: accumulated weight, same topology as `distance`
//   view_mask     Int32Grid: per-voxel bitmask into the leaf palette
//   view_palette  Int64Grid: palette slot s of a leaf at origin + (0, s / 8, s % 8)
//   moment_weight FloatGrid, moment_sum / moment_sq_a / moment_sq_b Vec3SGrids: per-voxel
//                 point moments relative to the voxel centre (sum; xx xy xz; yy yz zz)
// and file metadata: adit_format (1), voxel_size_m, truncation_m, max_weight, track_moments,
// plus the caller's string metadata. Values are stored in full float precision (no half
// floats, lossless compression), so a round trip is bit-exact.
//
// Writing goes to a temporary file that is fsync'ed and renamed, so a crash never leaves a
// torn snapshot behind. Writing is a reader of the volume; reading creates a new volume.
#pragma once

#include <map>
#include <string>

#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/tsdf_volume.hpp"

namespace adit::mapping {

using SnapshotMetadata = std::map<std::string, std::string>;

// Writes `vdb_path` and, when keyframes is given, `keyframesPathFor(vdb_path)`.
Status writeSnapshot(const TsdfVolume& volume, const KeyframeStore* keyframes,
                     const std::string& vdb_path, const SnapshotMetadata& metadata = {});

struct Snapshot {
  std::unique_ptr<TsdfVolume> volume;
  KeyframeStore keyframes;  // empty when the snapshot has no keyframe file
  SnapshotMetadata metadata;
};

// Reads a snapshot written by writeSnapshot. kNotFound for a missing file, kDataLoss for a
// corrupt one, kInvalidArgument (naming the grid) for a .vdb that is not an adit map.
StatusOr<Snapshot> readSnapshot(const std::string& vdb_path);

// "<dir>/map.vdb" -> "<dir>/map.keyframes"
std::string keyframesPathFor(const std::string& vdb_path);

}  // namespace adit::mapping
