// Absolute orientation (the rigid transform between two sets of corresponding 3D points) by
// Horn's closed-form unit-quaternion method, RANSAC over 3-point minimal subsets, the
// first-order pose covariance C_d = M+ C_y M+^T and its accumulation through chained poses.
// Sources: 002_520b8a1c6b683a35.txt Sec. IV "Pose estimation" (absolute orientation of the new
// camera pose from corresponding 3D stereo points, RANSAC over subsets of three features; pose
// covariance, Eq. (4)-(5); accumulation through chained reference poses, Eq. (6)-(7)) and
// 000_ffe26f2a8e264b69.txt (rigid transforms between the scanner and tracker frames from
// corresponding LED marker positions). The solver is Horn's "Closed-form solution of absolute
// orientation using unit quaternions" (JOSA A 4(4), 1987); 002 refers to absolute orientation
// through its reference [11], which is not in the stored text.
//
// Pose perturbation convention (shared by poseCovariance and composePoseCovariance, and the
// one of mapping::Keyframe::covariance): a 6-vector (x, y, z, rx, ry, rz) where, for a
// transform T_A_B = (R, t) mapping frame-B points into frame A,
//   t' = t + (x, y, z)            translation perturbation, metres, in frame A
//   R' = Exp((rx, ry, rz)) R      rotation perturbation, radians, small-angle, in frame A
// (a left perturbation: the rotation axis is expressed in the frame the transform maps into,
// i.e. the world frame for a T_W_S). Covariances are in m^2 / m rad / rad^2.
// Thread safety: free functions, reentrant.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstdint>
#include <vector>

#include "adit/mapping/status.hpp"

namespace adit::tracking {

using PoseCovariance6d = Eigen::Matrix<double, 6, 6>;
using PointList3d = std::vector<Eigen::Vector3d>;
using PointCovList3d = std::vector<Eigen::Matrix3d>;

struct AbsoluteOrientationResult {
  Eigen::Isometry3d T_A_B = Eigen::Isometry3d::Identity();  // a_i ~ T_A_B * b_i
  double rms_m = 0;  // sqrt(mean |a_i - T_A_B b_i|^2), unweighted, over all points given
};

// Collinearity test used for every point set: with s1 >= s2 >= s3 the singular values of the
// centred (weighted) points, the set is degenerate when s2 <= kDegenerateRatio * s1 (the
// rotation about the line through the points is then unobservable). 1e-6 because s2 comes
// from the scatter's eigenvalue s2^2, which carries an absolute error of ~1e-16 s1^2.
inline constexpr double kDegenerateRatio = 1e-6;

// Horn's closed-form solution (unit quaternion = eigenvector of the largest eigenvalue of the
// 4x4 matrix N built from the cross-covariance of the centred points) minimising
// sum_i w_i |a_i - (R b_i + t)|^2. `weights` empty = all 1; otherwise one finite w_i >= 0 per
// point with a positive sum. Errors (kInvalidArgument) name "points_a", "points_b" or
// "weights": fewer than 3 points, size mismatch, non-finite values, a collinear set.
StatusOr<AbsoluteOrientationResult> absoluteOrientation(const PointList3d& points_a,
                                                        const PointList3d& points_b,
                                                        const std::vector<double>& weights = {});

struct RansacOptions {
  // Inlier test without covariances: |a_i - T b_i| <= inlier_threshold_m.
  double inlier_threshold_m = 0.05;
  // With covariances (cov_a and cov_b both empty or both one per point): the Mahalanobis test
  // r_i^T (C_a,i + R C_b,i R^T)^-1 r_i <= mahalanobis_threshold_sq (chi-square, 3 dof;
  // 7.815 = 95 %), replacing the metric threshold.
  PointCovList3d cov_a;
  PointCovList3d cov_b;
  double mahalanobis_threshold_sq = 7.815;
  // Adaptive iteration count k = log(1 - confidence) / log(1 - w^3) with w the best inlier
  // ratio so far, clamped to [min_iterations, max_iterations].
  double confidence = 0.999;
  int min_iterations = 10;
  int max_iterations = 2000;
  std::uint64_t seed = 1;  // the minimal subsets are drawn from std::mt19937_64(seed)
  // Refinement: Horn on all inliers, re-test, repeat until the inlier set is stable (at most
  // this many times).
  int refine_iterations = 5;

  // Names the bad field.
  Status validate(std::size_t num_points) const;
};

struct RansacResult {
  Eigen::Isometry3d T_A_B = Eigen::Isometry3d::Identity();
  std::vector<bool> inliers;  // one per point
  std::size_t num_inliers = 0;
  double inlier_ratio = 0;  // num_inliers / N; 002 switches the reference view below 0.7
  double rms_m = 0;         // over the inliers
  int iterations = 0;       // minimal subsets drawn
};

// RANSAC absolute orientation (002 Sec. IV): hypotheses from random 3-point subsets
// (collinear subsets are skipped), the largest consensus set wins, then refinement on the
// inliers. Deterministic for a given seed. Errors name "points_a", "points_b" or the option
// field; when no subset reaches 3 inliers the result is an error (kInvalidArgument, field
// "points_b") rather than a meaningless pose.
StatusOr<RansacResult> ransacAbsoluteOrientation(const PointList3d& points_a,
                                                 const PointList3d& points_b,
                                                 const RansacOptions& options = {});

// First-order covariance of the pose estimated by absoluteOrientation (002 Eq. (4)-(5)):
// residuals r_i = a_i - (R b_i + t); with the perturbation above, d r_i / d pose =
// M_i = [-I, [R b_i]x] (3x6). Stacking, C_d = M+ C_y M+^T with M+ = (M^T W M)^-1 M^T W (the
// weighted pseudo-inverse; W = I without weights, which is 002's M+) and C_y = blockdiag(C_a,i +
// R C_b,i R^T) (both points' noise, b's rotated into frame A). Per-point errors are taken as
// independent (002 notes this underestimates C_d for spatially correlated errors).
// cov_a / cov_b: one per point, or empty for zero. Errors name "points_b", "cov_a", "cov_b",
// "weights", "T_A_B".
StatusOr<PoseCovariance6d> poseCovariance(const Eigen::Isometry3d& T_A_B,
                                          const PointList3d& points_b, const PointCovList3d& cov_a,
                                          const PointCovList3d& cov_b,
                                          const std::vector<double>& weights = {});

// The a posteriori variance factor sigma_0^2 of a pose fitted to n point pairs (beyond 002,
// which takes C_y directly as the sample covariance of the matched features' residuals, Sect.
// IV-B; here the stereo model's anisotropic C_y keeps its shape and the residuals give its
// scale): with chi2 = sum_i r_i^T C_y,i^-1 r_i over the inliers at the fitted pose,
// E[chi2] = sigma_0^2 (3 n - 6) when the points' true noise is sigma_0^2 C_y,i. When the
// inliers were selected by the per-point gate r_i^T C_y,i^-1 r_i <= gate (chi-square, 3 dof),
// the gate truncates the sum: each term's mean is then sigma_0^2 3 F5(g) / F3(g) with
// g = gate / sigma_0^2 and F_k the chi-square CDF with k dof (2.63 instead of 3 at the 95 %
// gate), and sigma_0^2 is the solution of that equation (fixed-point iteration; gate = +inf:
// no truncation, chi2 / (3 n - 6)). Multiplying the Eq. (5) covariance by it gives the
// covariance the residuals support (a posteriori covariance of least squares). 0 when n < 3
// or chi2 is not finite; the result is capped where the truncated mean cannot reach the data
// (residuals bunched at the gate: the model is unusable there, the cap is 1e3 x chi2/dof).
double aPosterioriVarianceFactor(double residual_chi2, std::size_t num_points,
                                 double gate_chi2 = 1e300);

// Covariance of T_1 * T_2 (002 Eq. (6)-(7)): C = J_1 C_1 J_1^T + J_2 C_2 J_2^T with, in the
// perturbation convention above, J_1 = [[I, -[R_1 t_2]x], [0, I]] and J_2 = Ad(R_1) =
// blockdiag(R_1, R_1). Independent errors of the two poses are assumed.
PoseCovariance6d composePoseCovariance(const Eigen::Isometry3d& T_1, const PoseCovariance6d& C_1,
                                       const Eigen::Isometry3d& T_2, const PoseCovariance6d& C_2);

// The 6-vector (translation, rotation vector) with T_pert = (Exp(rot) R, t + trans): the
// exact map of the perturbation convention, and its inverse relative to a reference pose.
Eigen::Isometry3d perturbPose(const Eigen::Isometry3d& T, const Eigen::Matrix<double, 6, 1>& xi);
Eigen::Matrix<double, 6, 1> poseDifference(const Eigen::Isometry3d& T_pert,
                                           const Eigen::Isometry3d& T);

}  // namespace adit::tracking
