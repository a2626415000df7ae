// Small value types shared by the mapping library's interfaces. No OpenVDB here: the public
// headers stay light so that other modules compile fast (DESIGN.md, "Heavy headers").
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstdint>
#include <functional>
#include <span>
#include <vector>

namespace adit::mapping {

// Identifies one view (a keyframe: one sensor pose at one time). 0 means "no view".
using ViewId = std::uint32_t;
inline constexpr ViewId kNoView = 0;

// Integer voxel coordinates (index space). Voxel (i, j, k) has its centre at
// (i, j, k) * voxel_size_m in the world frame W.
using VoxelIndex = Eigen::Vector3i;

// A leaf block of the volume, named by the index of its first voxel (every component a
// multiple of TsdfVolume::kLeafDim).
struct BlockIndex {
  std::int32_t x = 0, y = 0, z = 0;
  friend bool operator==(const BlockIndex&, const BlockIndex&) = default;
  friend auto operator<=>(const BlockIndex&, const BlockIndex&) = default;
};

struct BlockIndexHash {
  std::size_t operator()(const BlockIndex& b) const noexcept {
    // Origins are multiples of 8: hash the block coordinates, not the voxel indices, or every
    // hash is a multiple of 8 and power-of-two tables use an eighth of their buckets.
    const auto h = static_cast<std::uint64_t>(static_cast<std::uint32_t>(b.x >> 3)) * 73856093ULL ^
                   static_cast<std::uint64_t>(static_cast<std::uint32_t>(b.y >> 3)) * 19349669ULL ^
                   static_cast<std::uint64_t>(static_cast<std::uint32_t>(b.z >> 3)) * 83492791ULL;
    return static_cast<std::size_t>(h);
  }
};

// The leaf blocks an operation changed, sorted and unique. The mesher, the view bank and
// streaming clients consume this set.
using ChangedBlocks = std::vector<BlockIndex>;

// Pinhole camera intrinsics in pixels. A pixel (u, v) has its centre at integer coordinates.
struct PinholeIntrinsics {
  int width_px = 0;
  int height_px = 0;
  double fx_px = 0, fy_px = 0, cx_px = 0, cy_px = 0;
};

// A depth image: either float metres or uint16 raw values with a scale (raw / scale = metres,
// e.g. 1000 for millimetres). Zero, negative or non-finite depths are "no measurement".
// Row-major, `width_px * height_px` values, no padding. The image is borrowed, not copied.
struct DepthImageView {
  const float* depth_m = nullptr;  // set exactly one of these two
  const std::uint16_t* depth_raw = nullptr;
  double raw_per_m = 1000.0;  // used with depth_raw only
  int width_px = 0;
  int height_px = 0;
};

}  // namespace adit::mapping
