// Library-internal view of a TsdfVolume: the OpenVDB tree and the per-leaf side blocks.
// Only mapping/src includes this (it pulls in OpenVDB).
#pragma once

#include <openvdb/openvdb.h>

#include <array>
#include <deque>
#include <vector>

#include "adit/mapping/tsdf_volume.hpp"

namespace adit::mapping {

using DistanceTree = openvdb::FloatTree;
using DistanceGrid = openvdb::FloatGrid;
using DistanceLeaf = DistanceTree::LeafNodeType;
static_assert(DistanceLeaf::DIM == TsdfVolume::kLeafDim);
static_assert(DistanceLeaf::SIZE == TsdfVolume::kLeafVoxels);

// Moments of the surface points that fell into one voxel, relative to the voxel centre (so
// float keeps its precision far from the origin). Weighted: sum w, sum w p, sum w p p^T.
struct VoxelMoments {
  std::uint16_t offset = 0;  // voxel offset inside the leaf
  float weight = 0;
  std::array<float, 3> sum{};     // metres
  std::array<float, 6> sum_sq{};  // xx, xy, xz, yy, yz, zz (m^2)
};

// One ray of integratePoints in grid space: unit direction (and its reciprocal), range (voxels; 0 =
// unusable point) and the measurement's weight.
struct PointRay {
  Eigen::Vector3f u;
  Eigen::Vector3f inv_u;  // component-wise 1 / u
  float r;
  float w;
};

// Everything a leaf owns besides the distance. Reached via the leaf's transient data word
// (index + 1; 0 = no side block yet).
struct LeafSide {
  std::array<float, TsdfVolume::kLeafVoxels> weight{};
  std::array<std::uint16_t, TsdfVolume::kLeafVoxels> view_mask{};
  // Palette of view ids; bit s of a voxel mask refers to palette[s]. kNoView = free slot.
  std::array<ViewId, TsdfVolume::kViewSlots> palette{};
  std::vector<VoxelMoments> moments;  // sorted by offset

  void reset() { *this = LeafSide{}; }
};

struct TsdfVolume::Impl {
  DistanceGrid::Ptr distance;
  std::deque<LeafSide> sides;  // stable addresses
  std::vector<std::uint32_t> free_sides;
  std::vector<float> depth_scratch;   // integrateDepth's converted image (writer-only)
  std::vector<PointRay> ray_scratch;  // integratePoints' rays (writer-only)

  LeafSide& side(const DistanceLeaf& leaf) { return sides[leaf.transientData() - 1]; }
  const LeafSide& side(const DistanceLeaf& leaf) const { return sides[leaf.transientData() - 1]; }
  // Gives a freshly allocated leaf its (cleared) side block. Serial phases only.
  LeafSide& attachSide(DistanceLeaf& leaf);
  // Removes a leaf that has no observed voxel left, recycling its side block. Serial only.
  void removeLeaf(const openvdb::Coord& origin);
  float background() const { return distance->background(); }
};

struct FieldSample {
  double distance_m = 0;
  Eigen::Vector3d gradient = Eigen::Vector3d::Zero();  // per metre
};

// Trilinear distance and its gradient from the eight voxels around p_W, when all eight are
// observed with weight >= min_weight (TsdfVolume::sampleDistance and the comparison
// primitive). The caller's accessor makes repeated queries cheap.
bool sampleField(const openvdb::tree::ValueAccessor<const DistanceTree>& acc,
                 const TsdfVolume::Impl& impl, double voxel_size, float min_weight,
                 const Eigen::Vector3d& p_W, FieldSample& out);

// Packs a block origin into one 64-bit key (21 bits per axis of origin / 8, offset binary).
inline std::uint64_t blockKey(int bx, int by, int bz) {
  constexpr std::int64_t kBias = 1 << 20;
  return (static_cast<std::uint64_t>(bx + kBias) << 42) |
         (static_cast<std::uint64_t>(by + kBias) << 21) | static_cast<std::uint64_t>(bz + kBias);
}
// Inverse of blockKey, returning the leaf origin in voxel indices.
inline openvdb::Coord blockOriginFromKey(std::uint64_t key) {
  constexpr std::int64_t kBias = 1 << 20;
  constexpr std::uint64_t kMask = (1ULL << 21) - 1;
  const auto bx = static_cast<std::int32_t>(static_cast<std::int64_t>((key >> 42) & kMask) - kBias);
  const auto by = static_cast<std::int32_t>(static_cast<std::int64_t>((key >> 21) & kMask) - kBias);
  const auto bz = static_cast<std::int32_t>(static_cast<std::int64_t>(key & kMask) - kBias);
  return {bx * TsdfVolume::kLeafDim, by * TsdfVolume::kLeafDim, bz * TsdfVolume::kLeafDim};
}

inline BlockIndex toBlockIndex(const openvdb::Coord& origin) {
  return {origin.x(), origin.y(), origin.z()};
}
inline openvdb::Coord toCoord(const BlockIndex& b) { return {b.x, b.y, b.z}; }

// Finds (or allocates) the slot of `view` in a leaf palette, evicting when full.
// Eviction rule: the slot referenced by the fewest voxels of the leaf is reused (its bit is
// cleared from every voxel); ties go to the slot with the smallest (oldest) view id, so
// views that explain much of a leaf survive and long-lived surfaces keep their earliest views.
// Returns the bit for the view's slot.
std::uint16_t paletteSlotBit(LeafSide& side, ViewId view);
// The bit of `view` in the palette, 0 when absent.
std::uint16_t paletteFindBit(const LeafSide& side, ViewId view);

}  // namespace adit::mapping
