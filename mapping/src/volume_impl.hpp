// Library-internal view of a TsdfVolume: the OpenVDB topology tree and the per-leaf side blocks.
// Only mapping/src includes this (it pulls in OpenVDB).
#pragma once

#include <openvdb/openvdb.h>

#include <array>
#include <bit>
#include <cstring>
#include <deque>
#include <memory>
#include <vector>

#include "adit/mapping/tsdf_volume.hpp"

namespace adit::mapping {

// Topology: which voxels are observed, as an OpenVDB tree of value masks (8^3 leaves of 64
// bytes of bits, no per-voxel payload). The internal nodes are 8^3 / 16^3 (Tree4<.., 4, 3, 3>)
// instead of OpenVDB's default 16^3 / 32^3: a tunnel or a survey corridor fills few voxels of
// a default 32^3 node, whose child table alone is 256 KB.
using VoxelTree = openvdb::tree::Tree4<openvdb::ValueMask, 4, 3, 3>::Type;
using VoxelGrid = openvdb::Grid<VoxelTree>;
using VoxelLeaf = VoxelTree::LeafNodeType;
using VoxelAccessor = openvdb::tree::ValueAccessor<VoxelTree>;
using ConstVoxelAccessor = openvdb::tree::ValueAccessor<const VoxelTree>;
static_assert(VoxelLeaf::DIM == TsdfVolume::kLeafDim);
static_assert(VoxelLeaf::SIZE == TsdfVolume::kLeafVoxels);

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

// The observed voxels of one leaf, stored sparsely: distance (m), weight and view mask of the
// k-th active voxel of the leaf's value mask (in offset order) at index k. 10 bytes per
// observed voxel in one allocation (structure of arrays), instead of 10 bytes per voxel of the
// leaf: at the 20-40 % leaf fill of scanned surfaces that is most of the volume's memory.
// Capacity is the count rounded up to kGranule, so a leaf that gains a few voxels per scan
// reallocates only every kGranule new voxels.
class CompactVoxels {
 public:
  static constexpr std::uint32_t kGranule = 8;
  static constexpr std::size_t kBytesPerVoxel = 2 * sizeof(float) + sizeof(std::uint16_t);

  CompactVoxels() = default;
  CompactVoxels(const CompactVoxels& o) : size_(o.size_), capacity_(o.capacity_) {
    if (capacity_) {
      data_ = std::make_unique<std::byte[]>(capacity_ * kBytesPerVoxel);
      std::memcpy(data_.get(), o.data_.get(), capacity_ * kBytesPerVoxel);
    }
  }
  CompactVoxels& operator=(const CompactVoxels& o) {
    if (this != &o) *this = CompactVoxels(o);
    return *this;
  }
  CompactVoxels(CompactVoxels&&) noexcept = default;
  CompactVoxels& operator=(CompactVoxels&&) noexcept = default;

  std::uint32_t size() const { return size_; }
  std::size_t heapBytes() const { return capacity_ * kBytesPerVoxel; }
  const std::byte* data() const { return data_.get(); }
  float* distance() { return reinterpret_cast<float*>(data_.get()); }
  const float* distance() const { return reinterpret_cast<const float*>(data_.get()); }
  float* weight() { return distance() + capacity_; }
  const float* weight() const { return distance() + capacity_; }
  std::uint16_t* viewMask() { return reinterpret_cast<std::uint16_t*>(weight() + capacity_); }
  const std::uint16_t* viewMask() const {
    return reinterpret_cast<const std::uint16_t*>(weight() + capacity_);
  }

  // Sets the size to n, reallocating when n does not fit or leaves more than two granules
  // unused. Contents are undefined afterwards (the caller rewrites them all).
  void resizeDiscard(std::uint32_t n) {
    const std::uint32_t want = (n + kGranule - 1) / kGranule * kGranule;
    if (want > capacity_ || capacity_ > want + 2 * kGranule) {
      data_ = want ? std::make_unique_for_overwrite<std::byte[]>(want * kBytesPerVoxel) : nullptr;
      capacity_ = want;
    }
    size_ = n;
  }

 private:
  std::unique_ptr<std::byte[]> data_;
  std::uint32_t size_ = 0;
  std::uint32_t capacity_ = 0;
};

// Index of voxel `offset` among the active voxels of `mask` (the number of active voxels with
// a smaller offset): where an active voxel's data sits in its CompactVoxels.
inline std::uint32_t activeRank(const VoxelLeaf::NodeMaskType& mask, std::uint32_t offset) {
  const std::uint32_t word = offset >> 6;
  std::uint32_t r = 0;
  for (std::uint32_t i = 0; i < word; ++i) r += std::popcount(mask.getWord<std::uint64_t>(i));
  const std::uint64_t below = (std::uint64_t{1} << (offset & 63)) - 1;
  return r + static_cast<std::uint32_t>(std::popcount(mask.getWord<std::uint64_t>(word) & below));
}

// Everything a leaf owns besides its topology. Reached via the leaf's transient data word
// (index + 1; 0 = no side block yet).
struct LeafSide {
  CompactVoxels voxels;
  // Palette of view ids; bit s of a voxel mask refers to palette[s]. kNoView = free slot.
  std::array<ViewId, TsdfVolume::kViewSlots> palette{};
  // slot_refs[s]: observed voxels whose mask has bit s, kept up to date by the writers so that
  // eviction need not count the masks.
  std::array<std::uint16_t, TsdfVolume::kViewSlots> slot_refs{};
  std::vector<VoxelMoments> moments;  // sorted by offset

  void reset() { *this = LeafSide{}; }
};

struct TsdfVolume::Impl {
  VoxelGrid::Ptr grid;            // topology and transform (voxel size)
  float background_distance = 0;  // distance of unobserved voxels (+truncation)
  std::deque<LeafSide> sides;     // stable addresses
  std::vector<std::uint32_t> free_sides;
  std::vector<float> depth_scratch;   // integrateDepth's converted image (writer-only)
  std::vector<PointRay> ray_scratch;  // integratePoints' rays (writer-only)

  LeafSide& side(const VoxelLeaf& leaf) { return sides[leaf.transientData() - 1]; }
  const LeafSide& side(const VoxelLeaf& leaf) const { return sides[leaf.transientData() - 1]; }
  // Gives a freshly allocated leaf its (cleared) side block. Serial phases only.
  LeafSide& attachSide(VoxelLeaf& leaf);
  // Removes a leaf that has no observed voxel left, recycling its side block. Serial only.
  void removeLeaf(const openvdb::Coord& origin);
  float background() const { return background_distance; }
  VoxelTree& tree() { return grid->tree(); }
  const VoxelTree& tree() const { return grid->tree(); }
};

struct FieldSample {
  double distance_m = 0;
  Eigen::Vector3d gradient = Eigen::Vector3d::Zero();  // per metre
};

// Trilinear distance and its gradient from the eight voxels around p_W, when all eight are
// observed with weight >= min_weight (TsdfVolume::sampleDistance and the comparison
// primitive). The caller's accessor makes repeated queries cheap.
bool sampleField(const ConstVoxelAccessor& acc, const TsdfVolume::Impl& impl, double voxel_size,
                 float min_weight, const Eigen::Vector3d& p_W, FieldSample& out);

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
// Recomputes side.slot_refs from the voxels' masks (after loading a snapshot).
void recountSlotRefs(LeafSide& side);
// The bit of `view` in the palette, 0 when absent.
std::uint16_t paletteFindBit(const std::array<ViewId, TsdfVolume::kViewSlots>& palette,
                             ViewId view);

}  // namespace adit::mapping
