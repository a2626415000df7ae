// Integrators: fuse posed measurements into a TsdfVolume and return the blocks they changed.
//
// Update rule (per voxel, weighted running average, as in KinectFusion / voxblox):
//   D' = (W D + w d) / (W + w),   W' = min(W + w, max_weight)
// De-integration calls the same rule with w negated, which restores (D, W) to float precision
// as long as the voxel's weight was not capped in between; a voxel whose weight returns to
// ~0 becomes unobserved again. The view bit of the measurement is set on integration and
// cleared on de-integration.
//
// Threading rule: an integrator is a writer of the volume (one at a time, see
// tsdf_volume.hpp). Internally it runs on TBB (std::threads under ThreadSanitizer, see
// src/parallel.hpp) in three phases: (1) parallel binning of rays into the leaf blocks they
// cross, (2) a parallel read-only search for those leaves, then serial allocation of the
// missing ones (the only tree topology change), (3) parallel update where each task owns one
// leaf, its side block and its moments exclusively. No voxel is written by two tasks, no locks
// are taken, and results are deterministic (rays are applied to a leaf in input order).
// integratePoints' ray walk (PointIntegrationOptions::Kernel::kRayWalk) is the exception: one
// serial pass over the rays in input order, allocating leaves as it reaches them; it gives
// the same volume as the per-leaf kernel.
#pragma once

#include <span>

#include "adit/mapping/tsdf_volume.hpp"

namespace adit::mapping {

// How much a single measurement of a voxel counts.
struct WeightModel {
  enum class Kind {
    kConstant,     // every measurement weighs `constant_weight`
    kStereoNoise,  // w = (sigma_ref / sigma_z)^2 with sigma_z = z^2 sigma_d / (f b)
  };
  Kind kind = Kind::kConstant;
  float constant_weight = 1.0f;
  // Stereo depth noise (002 Sect. III; the weight is the inverse depth variance, scaled so a
  // measurement with sigma_z = sigma_ref_m weighs 1 and the volume's cap keeps its meaning).
  double focal_px = 500;
  double baseline_m = 0.12;
  double sigma_disparity_px = 0.3;
  double sigma_ref_m = 0.01;
  // Linear drop-off behind the surface: full weight down to sdf = -drop_off_start_m (default
  // one voxel when < 0), falling linearly to zero at sdf = -truncation.
  bool drop_off = true;
  double drop_off_start_m = -1;

  Status validate() const;
};

struct PointIntegrationOptions {
  ViewId view_id = kNoView;  // recorded in every voxel the measurement updates
  WeightModel weights;
  // Optional per-point 1-sigma range noise (m); when given, a point weighs
  // (sigma_ref / sigma)^2 times the model's weight. Empty = none; else one per point.
  std::span<const float> sigma_m;
  // Carve free space: voxels of already allocated blocks between the origin and the start of
  // the truncation band are pulled towards +truncation (dynamic objects, stale surfaces).
  // Carving never allocates blocks, so free space costs no memory.
  bool space_carving = false;
  bool deintegrate = false;  // apply the measurement with negative weight
  // Lateral kernel radius (voxels). The distance a ray gives a voxel is measured along the
  // ray; for a voxel off the ray it is off by (lateral offset . surface normal) / cos of the
  // incidence angle. A ray's update of a voxel is weighted by 1 - (d / radius)^2, d its
  // distance from the voxel centre, and skipped beyond the radius. The default, half a
  // voxel, keeps zero crossings within 0.5 voxel of the surface on dense scans; sparse
  // scanners that need every voxel a ray crosses observed can raise it to 0.87 (the half
  // diagonal) at some cost in accuracy.
  double lateral_kernel_voxels = 0.5;
  // How the default point path (no carving, lateral_kernel_voxels <= 0.5) finds the voxels of
  // each ray's truncation band. Both kernels update the same voxels, each by the rays in input
  // order, with the same arithmetic: the volumes they give are identical (bit for bit; tested).
  // Carving and wider kernels always walk the voxels per leaf (the option does not apply).
  enum class Kernel {
    // kRayWalk when the call may use one thread only (TBB's max_allowed_parallelism or the
    // arena is 1) and there are at most kRayWalkMaxAutoPoints points (a laser line), else
    // kSlices.
    kAuto,
    // Each ray's band once, rays in input order, written straight into the dense copies of
    // the few leaves under the current rays (allocated on first touch). Serial. Best for a
    // laser line on one core; points in no spatial order make it reload leaves.
    kRayWalk,
    // Rays binned into the leaves their bands cross, then per leaf (leaves in parallel) the
    // slices of each ray's band inside it. For large point sets and several cores.
    kSlices,
  };
  static constexpr std::size_t kRayWalkMaxAutoPoints = 4096;
  Kernel kernel = Kernel::kAuto;
};

// Ray-casts each point from the sensor origin over [range - truncation, range + truncation].
// Points and origin are in the sensor frame S; T_W_S maps them into the world frame. For a
// laser line, points_S are the line's points. Points closer than one voxel to the origin or
// non-finite are skipped. Returns the changed blocks, or an error naming the bad field.
StatusOr<ChangedBlocks> integratePoints(TsdfVolume& volume, const Eigen::Isometry3d& T_W_S,
                                        const Eigen::Vector3d& origin_S,
                                        std::span<const Eigen::Vector3f> points_S,
                                        const PointIntegrationOptions& options);

struct DepthIntegrationOptions {
  ViewId view_id = kNoView;
  WeightModel weights;
  double min_depth_m = 0.1;
  double max_depth_m = 10.0;  // depths beyond are ignored (Open3D's depth_trunc)
  // Interpolate the depth bilinearly at the voxel's sub-pixel projection when the four
  // neighbouring pixels agree within `bilinear_max_step_m`; nearest pixel otherwise.
  bool bilinear = true;
  double bilinear_max_step_m = 0.05;
  // Depth-image carving: voxels of the candidate blocks in front of the band are updated
  // with +truncation (within the blocks the band touches only).
  bool space_carving = false;
  bool deintegrate = false;
};

// Projective integration of a depth image taken by a pinhole camera at pose T_W_C (camera
// frame C: x right, y down, z forward). The signed distance of a voxel is the depth at its
// projection minus its z in C. Only the leaf blocks that the truncation band of some pixel
// crosses are visited; inside them every voxel is projected.
StatusOr<ChangedBlocks> integrateDepth(TsdfVolume& volume, const DepthImageView& depth,
                                       const PinholeIntrinsics& intrinsics,
                                       const Eigen::Isometry3d& T_W_C,
                                       const DepthIntegrationOptions& options);

}  // namespace adit::mapping
