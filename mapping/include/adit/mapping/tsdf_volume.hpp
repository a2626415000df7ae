// TsdfVolume: a truncated signed distance field on OpenVDB whose voxels also remember the
// views that updated them (view banks, 002_520b8a1c6b683a35.txt Sect. IV-A) and the moments of
// the surface points that fell in them (002 Sect. III).
//
// Storage (the "one lookup per voxel update" rule of DESIGN.md):
//   * the topology -- which voxels are observed -- is an OpenVDB tree of value masks
//     (8^3 leaves of 64 bytes of bits; internal nodes of 8^3 and 16^3 children);
//   * each allocated leaf has a side block found through the leaf's transient data word, not
//     through a second tree: the observed voxels' distance (float), weight (float) and 16-bit
//     view mask, stored sparsely (10 bytes per observed voxel, in the order of the leaf's
//     mask), a palette of 16 view ids, and sparse per-voxel moments. One accessor lookup
//     reaches the leaf and with it everything the voxel owns; integrators resolve the leaf
//     once per batch of updates, expand it into a dense per-thread copy, and write it back.
//   Dense per-leaf arrays (an OpenVDB FloatTree for the distance plus dense weight and mask
//   arrays) cost 39 bytes per observed voxel on a scanned tunnel, whose leaves are only 28 %
//   full; the sparse layout costs 12. Snapshots write the distance as a standard level-set
//   FloatGrid, so `vdb_print` and OpenVDB's tools read the files unchanged.
//
// Geometry: voxel (i, j, k) is centred at (i, j, k) * voxel_size_m in the world frame W.
// A voxel is *observed* when its weight is positive; only observed voxels are active in the
// tree. Unobserved voxels read as distance = +truncation_m, weight = 0.
//
// Threading: a volume has one writer at a time (integrators, de-integration, snapshot
// loading); any number of readers may run concurrently with each other but not with a writer.
// Integrators use TBB internally; the tree's topology is only changed in their serial phases,
// and their parallel phases give each leaf to exactly one task (see integrators.hpp).
// A copy (copy constructor) is a deep, independent snapshot for readers.
#pragma once

#include <memory>
#include <optional>

#include "adit/mapping/status.hpp"
#include "adit/mapping/types.hpp"

namespace adit::mapping {

struct VolumeConfig {
  double voxel_size_m = 0.05;
  double truncation_m = 0.15;  // must be >= voxel_size_m
  // Weight cap: a voxel's accumulated weight never exceeds this, so that old data stays
  // correctable by new measurements. One measurement of the reference noise weighs 1.
  float max_weight = 1000.0f;
  // Accumulate per-voxel moments of the surface points (needed for planes / planarity).
  bool track_moments = true;

  Status validate() const;
};

struct VoxelState {
  float distance_m = 0;
  float weight = 0;
};

// A plane fitted to the surface points accumulated in one voxel (002 Sect. III).
struct VoxelPlane {
  Eigen::Vector3d centroid_W = Eigen::Vector3d::Zero();
  Eigen::Vector3d normal_W = Eigen::Vector3d::UnitZ();  // unit; sign is arbitrary
  // Eigenvalues of the point scatter, largest first (m^2).
  Eigen::Vector3d eigenvalues_m2 = Eigen::Vector3d::Zero();
  // 002 uses the scatter of a voxel's points as their "deviation from planarity":
  // rms_to_plane_m = sqrt(lambda3), and planarity = 1 - lambda3 / lambda2 in [0, 1] (1 for
  // points exactly on a plane, whatever the patch's shape; 0 when there is no preferred plane).
  double rms_to_plane_m = 0;
  double planarity = 0;
  double weight = 0;  // total weight of the points
};

struct MemoryUsage {
  // OpenVDB memUsage() of the topology tree, plus the observed voxels' distances and each
  // leaf's side-block bookkeeping (allocation headers included).
  std::size_t tree_bytes = 0;
  std::size_t weight_bytes = 0;     // weights of observed voxels (allocated capacity)
  std::size_t view_bank_bytes = 0;  // masks (allocated capacity), palettes, slot counts
  std::size_t moment_bytes = 0;     // sparse per-voxel moments
  std::size_t totalBytes() const {
    return tree_bytes + weight_bytes + view_bank_bytes + moment_bytes;
  }
};

class TsdfVolume {
 public:
  static constexpr int kLeafDim = 8;       // voxels per leaf edge
  static constexpr int kLeafVoxels = 512;  // kLeafDim^3
  static constexpr int kViewSlots = 16;    // view ids per leaf palette (bits per voxel mask)

  // Validates the config; the only way to make a volume from untrusted input.
  static StatusOr<std::unique_ptr<TsdfVolume>> create(const VolumeConfig& config);
  // Throws std::invalid_argument for an invalid config (a programming error).
  explicit TsdfVolume(const VolumeConfig& config);
  TsdfVolume(const TsdfVolume& other);  // deep copy
  TsdfVolume& operator=(const TsdfVolume&) = delete;
  ~TsdfVolume();

  const VolumeConfig& config() const { return config_; }
  double voxelSize() const { return config_.voxel_size_m; }

  // Index of the voxel containing the world point p_W (rounding to the nearest centre).
  VoxelIndex voxelIndexOf(const Eigen::Vector3d& p_W) const;
  Eigen::Vector3d voxelCenter(const VoxelIndex& ijk) const;
  static BlockIndex blockOf(const VoxelIndex& ijk);

  // The state of an observed voxel; nullopt for an unobserved one.
  std::optional<VoxelState> voxel(const VoxelIndex& ijk) const;
  // Trilinear distance at p_W when all eight surrounding voxels have weight >= min_weight.
  std::optional<double> sampleDistance(const Eigen::Vector3d& p_W, float min_weight = 0) const;
  // The views recorded in a voxel (view bank), ascending ids; empty if unobserved.
  std::vector<ViewId> viewsAt(const VoxelIndex& ijk) const;
  std::vector<ViewId> viewsAtPoint(const Eigen::Vector3d& p_W) const {
    return viewsAt(voxelIndexOf(p_W));
  }
  // The plane of the surface points in a voxel, if it has at least three (weighted) points.
  std::optional<VoxelPlane> planeAt(const VoxelIndex& ijk) const;

  std::size_t observedVoxelCount() const;
  std::size_t blockCount() const;
  std::vector<BlockIndex> blocks() const;  // sorted
  MemoryUsage memoryUsage() const;
  // Calls f for every observed voxel, in no particular order (single-threaded).
  void forEachObservedVoxel(
      const std::function<void(const VoxelIndex&, const VoxelState&)>& f) const;

  // Library-internal state (OpenVDB types); defined in mapping/src/volume_impl.hpp.
  struct Impl;
  Impl& impl() { return *impl_; }
  const Impl& impl() const { return *impl_; }

 private:
  VolumeConfig config_;
  std::unique_ptr<Impl> impl_;
};

}  // namespace adit::mapping
