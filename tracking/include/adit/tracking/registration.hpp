// Registration of a point cloud (a fused model: mesh vertices or surface samples) to a reference
// cloud (a ground-truth mesh sampled to points, or another run's model) by ICP, the way
// 002_520b8a1c6b683a35.txt Sect. V-A registers its stereo models to the laser ground truth:
//   1. the model is brought into the reference frame by an initial alignment (the paper aligns
//      "approximately by hand"; here a given T_R_M_initial);
//   2. outlier clipping: model points farther than `clip_distance_m` from every reference
//      point after the initial alignment are dropped ("we clip the points of the estimated
//      model to eliminate outliers");
//   3. depth-binned thinning: "sorting on depth and binning into depth intervals of 0.1 meter.
//      The points in each depth bin are then sorted on y (height) and decimated to a maximum
//      of 200 points per bin" -- depth relative to a sensor pose, or along an axis;
//   4. pcl::IterativeClosestPoint (point-to-point, SVD) of the remaining points to the
//      reference;
//   5. the transform, the residual RMS before and after, the inlier count and the converged
//      flag are reported.
// The same routine scores a map against ground truth, measures the outbound-versus-return
// offset of two models of one tunnel (002 Fig. 7) and serves the server's run comparison.
//
// Frames: M the model's frame, R the reference's frame (the world W for ground truth).
// T_R_M maps model points into R. Units: metres.
// PCL stays inside registration.cpp (it pulls heavy headers); this header has only Eigen.
// Thread safety: free functions, reentrant; registerPointCloud runs on the calling thread.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstddef>
#include <optional>
#include <span>
#include <vector>

#include "adit/mapping/status.hpp"

namespace adit::tracking {

// Depth-binned thinning (002 Sect. V-A). Depth and height of a point p_M are taken either
//   * relative to a sensor pose T_M_S (camera convention of camera.hpp: z forward, y down):
//     depth = z_S, height = -y_S; or
//   * along axes: depth = depth_axis_M . p_M, height = up_axis_M . p_M.
// Points fall into bins floor(depth / depth_bin_m); a bin of n points keeps all of them when
// n <= max_points_per_bin, otherwise the max_points_per_bin points of ranks
// floor(k n / max_points_per_bin), k = 0 .. max-1, in the bin's order by height (ties by input
// order): an even decimation over the height range, so floor and roof both survive.
struct ThinningConfig {
  double depth_bin_m = 0.1;                // 002: "depth intervals of 0.1 meter"
  std::size_t max_points_per_bin = 200;    // 002: "a maximum of 200 points per bin"
  std::optional<Eigen::Isometry3d> T_M_S;  // sensor pose; when empty the axes below are used
  Eigen::Vector3d depth_axis_M = Eigen::Vector3d::UnitX();  // a tunnel's direction
  Eigen::Vector3d up_axis_M = Eigen::Vector3d::UnitZ();

  // Names the bad field ("depth_bin_m", "max_points_per_bin", "depth_axis_M", ...).
  Status validate() const;
};

// Indices (ascending) of the points the thinning keeps. Non-finite points are never kept.
// Errors: those of ThinningConfig::validate.
StatusOr<std::vector<std::size_t>> thinByDepthBins(std::span<const Eigen::Vector3f> points_M,
                                                   const ThinningConfig& config);

// How ICP scores a correspondence. 002 does not say which ICP variant it ran; both are
// pcl::IterativeClosestPoint, with a different transformation estimation.
enum class IcpMetric {
  // Point to point (SVD; Besl & McKay). Against a sampled reference its optimum is biased
  // towards the sample positions: along a gently curved wall (a tunnel rolled about its axis)
  // the nearest samples hold the model in place, so it stops up to about a sample spacing off.
  kPointToPoint,
  // Point to plane (linear least squares; Chen & Medioni), the reference's normals from the
  // principal axes of its `normal_neighbours` nearest points: slides along the surface freely,
  // so it converges to the surface, not to the samples.
  kPointToPlane,
};

struct RegistrationConfig {
  // Initial alignment (model into reference), the starting point of ICP and of the clipping.
  Eigen::Isometry3d T_R_M_initial = Eigen::Isometry3d::Identity();
  // Model points farther than this from the reference after the initial alignment are
  // outliers and left out (0 = no clipping). Should exceed the expected misalignment.
  double clip_distance_m = 0.3;
  bool thin = true;
  ThinningConfig thinning;
  IcpMetric metric = IcpMetric::kPointToPlane;
  int normal_neighbours = 12;  // kPointToPlane: points per reference normal (>= 3)
  // ICP (pcl::IterativeClosestPoint): pairs farther apart than this are not used.
  double max_correspondence_distance_m = 0.2;
  int max_iterations = 100;
  // Stop when an iteration changes the translation by less than sqrt(this) (1e-8: 0.1 mm) and
  // the rotation's cosine by less than this (PCL evaluates it in float: in effect a step below
  // about 3e-4 rad), or the mean squared error by less than euclidean_fitness_epsilon relative
  // to its previous value. Reaching max_iterations first is reported as not converged.
  double transformation_epsilon = 1e-8;
  double euclidean_fitness_epsilon = 1e-6;
  // A registered point is an inlier when its nearest reference point is within this.
  double inlier_distance_m = 0.05;
  // Fewer points than this left for ICP after clipping and thinning is an error.
  std::size_t min_points = 10;

  Status validate() const;
};

struct RegistrationResult {
  Eigen::Isometry3d T_R_M = Eigen::Isometry3d::Identity();  // the registered pose (absolute)
  // T_R_M * T_R_M_initial^-1: what ICP changed, in R.
  Eigen::Isometry3d correction_R = Eigen::Isometry3d::Identity();
  bool converged = false;
  std::size_t input_points = 0;    // finite model points given
  std::size_t clipped_points = 0;  // dropped as outliers by clip_distance_m
  std::size_t icp_points = 0;      // left after clipping and thinning, given to ICP
  // Over the ICP points: RMS of the distance to the nearest reference point at the initial
  // alignment and at the registered pose (point to point, as the paper reports it).
  double rms_before_m = 0;
  double rms_after_m = 0;
  // ICP points within inlier_distance_m of the reference at the registered pose, and their RMS.
  std::size_t inliers = 0;
  double inlier_rms_m = 0;
  // Mean |T_R_M p - T_R_M_initial p| over the ICP points: how far the registration moved the
  // model (the outbound-versus-return offset when the reference is the other run's model).
  double mean_displacement_m = 0;
};

// Registers model_M to reference_R. Non-finite points of either cloud are ignored.
// Errors (kInvalidArgument): invalid config (its field), fewer than 3 finite reference points
// ("reference"), fewer than config.min_points model points left after clipping and thinning
// ("model").
StatusOr<RegistrationResult> registerPointCloud(std::span<const Eigen::Vector3f> model_M,
                                                std::span<const Eigen::Vector3f> reference_R,
                                                const RegistrationConfig& config = {});

// Distance from each query point to its nearest reference point (a k-d tree over the
// reference); NaN for a non-finite query. Errors: no finite reference point ("reference").
StatusOr<std::vector<double>> nearestNeighbourDistances(std::span<const Eigen::Vector3f> query,
                                                        std::span<const Eigen::Vector3f> reference);

}  // namespace adit::tracking
