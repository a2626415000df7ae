// Least-squares sphere fit to surface points (the ball bar of 004_eb51918cca1b8cdd.txt,
// Sect. 5.2: sphere radii, centre distance and the points' distances to the fitted sphere).
//
//  1. Algebraic fit (Kasa): |p|^2 = 2 c . p + (r^2 - |c|^2) is linear in (c, r^2 - |c|^2); solved
//     by least squares on points centred at their mean (for conditioning). It is biased when the
//     points cover only a cap of the sphere with noise, so it only starts step 2.
//  2. Geometric fit: Gauss-Newton on the residuals e_i = |p_i - c| - r (the distance of each
//     point to the sphere surface, positive outside), until the step is below convergence_m.
//  3. Optional outlier rejection: points with |e_i| > max(outlier_sigma_factor * sigma,
//     min_outlier_threshold_m), sigma = 1.4826 * the median |e_i| (MAD about zero), are dropped
//     and step 2 repeats from the current estimate, up to outlier_rounds times.
//
// Units: metres (any consistent unit works). Thread safety: reentrant.
#pragma once

#include <Eigen/Core>
#include <cstddef>
#include <span>
#include <vector>

#include "adit/mapping/status.hpp"

namespace adit::tracking {

struct SphereFitOptions {
  int max_iterations = 50;       // Gauss-Newton iterations per round
  double convergence_m = 1e-12;  // stop when the step's norm is below this
  // Outlier rejection (0 = keep every point).
  double outlier_sigma_factor = 0;
  double min_outlier_threshold_m = 0;
  int outlier_rounds = 3;
  Status validate() const;  // names the bad field
};

struct SphereFit {
  Eigen::Vector3d centre = Eigen::Vector3d::Zero();
  double radius_m = 0;
  std::size_t used = 0;      // points in the final fit (inliers)
  double rms_m = 0;          // of the residuals of the used points
  double max_outside_m = 0;  // largest positive residual (point outside), used points
  double max_inside_m = 0;   // largest |negative residual| (point inside), used points
  std::vector<char> inlier;  // per input point
  int iterations = 0;        // Gauss-Newton iterations, all rounds
  double maxAbsResidual() const {
    return max_outside_m > max_inside_m ? max_outside_m : max_inside_m;
  }
};

// Errors: kInvalidArgument naming "points" (fewer than 4, or a non-finite point), "options.*";
// kFailedPrecondition naming "points" when they do not determine a sphere (all on one plane or
// line) or when outlier rejection leaves fewer than 4.
StatusOr<SphereFit> fitSphere(std::span<const Eigen::Vector3d> points,
                              const SphereFitOptions& options = {});

// The algebraic (Kasa) fit alone (step 1). Errors as fitSphere.
StatusOr<SphereFit> fitSphereAlgebraic(std::span<const Eigen::Vector3d> points);

}  // namespace adit::tracking
