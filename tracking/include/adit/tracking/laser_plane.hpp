// Single-camera laser-plane model (004_eb51918cca1b8cdd.txt, Sect. 3.2, Eq. (7)-(9)) and its
// calibration from stripe images of a flat plate.
//
// The laser plane in the camera frame C is {p : n . p + d = 0}, |n| = 1. A 2-D frame o_L x_L
// y_L in the plane gives M3 = [R3 T3] (004, Eq. (8)): p_C = R3 (x_L, y_L)^T + T3. The plane is
// seen through the pinhole K (after the lens distortion is removed), so undistorted pixels and
// plane coordinates are related by the homography M2 = K M3 (004, Eq. (7), normalised to
// M2(2,2) = 1): rho (u, v, 1)^T = M2 (x_L, y_L, 1)^T. A stripe pixel is triangulated either by
// ray-plane intersection or through M2^-1 and M3 (Eq. (9) is the inverse direction).
//
// Calibration: for each view of a flat plate with known pose T_C_P (plate plane z_P = 0; e.g.
// from a chessboard on the plate with estimatePlatePose), the stripe pixels' rays are
// intersected with the plate plane; the points of all views (>= 2 distinct plate poses, so
// the points do not all lie on one line) are fitted with a plane by least squares (SVD of the
// centred points). 004 triangulates the plate points with its stereo pair instead; the plane fit
// and the frame construction (x_L along the first view's stripe, y_L = n x x_L, origin on it)
// follow 004.
//
// Units: metres, pixels (raw = distorted unless named _undistorted). Thread safety: reentrant.
#pragma once

#include <Eigen/Geometry>
#include <opencv2/core/types.hpp>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/calibration.hpp"
#include "adit/tracking/camera.hpp"

namespace adit::tracking {

struct LaserPlane {
  Eigen::Vector3d n_C = Eigen::Vector3d::UnitX();  // unit normal in the camera frame
  double d_m = 0;                                  // n . p + d = 0

  Status validate() const;  // "n_C" (not unit / finite), "d_m"
  double signedDistanceM(const Eigen::Vector3d& p_C) const { return n_C.dot(p_C) + d_m; }
};

// The plane's 2-D frame of 004, Eq. (8): columns of R3 are x_L and y_L in C, T3 = o_L in C.
struct LaserPlaneFrame {
  Eigen::Matrix<double, 3, 2> R3 = Eigen::Matrix<double, 3, 2>::Zero();
  Eigen::Vector3d T3 = Eigen::Vector3d::Zero();
  Eigen::Vector3d toCamera(const Eigen::Vector2d& xy_L) const { return R3 * xy_L + T3; }
};

// A frame on `plane`: origin = the foot of the perpendicular from the camera centre, x_L = the
// plane direction closest to the camera's x axis (or y when x is (nearly) normal to the plane).
LaserPlaneFrame defaultPlaneFrame(const LaserPlane& plane);

// 004, Eq. (7): M2 = K M3 (plane coordinates -> undistorted pixels), normalised to M2(2,2) = 1.
// Errors: the camera's validate() status; kFailedPrecondition "plane" when the plane passes
// through the camera centre (the homography is singular).
StatusOr<Eigen::Matrix3d> planeToImageHomography(const CameraModel& camera,
                                                 const LaserPlaneFrame& frame);

// Stripe pixel (raw, distorted) -> 3-D point in C by ray-plane intersection. Errors:
// kOutOfRange "px" when the ray is parallel to the plane or meets it behind the camera.
StatusOr<Eigen::Vector3d> triangulateOnPlane(const CameraModel& camera, const LaserPlane& plane,
                                             const Eigen::Vector2d& px);

// The same through the homography: undistort, (x_L, y_L) = M2^-1 (u, v, 1) (Eq. (7) inverted),
// p_C = M3 (x_L, y_L, 1) (Eq. (8)).
Eigen::Vector3d triangulateWithHomography(const CameraModel& camera, const Eigen::Matrix3d& M2,
                                          const LaserPlaneFrame& frame, const Eigen::Vector2d& px);

struct PlateView {
  Eigen::Isometry3d T_C_P = Eigen::Isometry3d::Identity();  // plate frame, plate plane z_P = 0
  std::vector<Eigen::Vector2d> stripe_px;                   // raw stripe centres on the plate
};

struct LaserPlaneCalibration {
  LaserPlane plane;
  LaserPlaneFrame frame;  // 004's construction: x_L along view 0's stripe, origin on it
  Eigen::Matrix3d M2 = Eigen::Matrix3d::Identity();  // 004, Eq. (7)
  double rms_m = 0;                                  // RMS point-to-plane distance of all points
  std::vector<double> per_view_rms_m;
  std::size_t points_used = 0;
};

struct LaserPlaneCalibrationOptions {
  std::size_t min_points_per_view = 5;
  // The second singular value of the centred points over the first; below this the points are
  // (nearly) collinear -- e.g. one plate pose given twice -- and the plane is not determined.
  double min_spread_ratio = 1e-3;
  Status validate() const;
};

// Errors: camera validate(); "views" (fewer than 2, or the points do not span a plane);
// "views[i].stripe_px" (too few points, not finite, rays parallel to or behind the plate);
// "views[i].T_C_P" (not a rigid transform).
StatusOr<LaserPlaneCalibration> calibrateLaserPlane(
    const CameraModel& camera, const std::vector<PlateView>& views,
    const LaserPlaneCalibrationOptions& options = {});

// Plate pose from the chessboard corners on it (cv::solvePnP, iterative): T_C_P with the
// plate frame = the board frame B of calibration.hpp (z_B = 0 on the board). Errors: "corners"
// (count does not match the pattern), the pattern's validate(), the camera's validate().
StatusOr<Eigen::Isometry3d> estimatePlatePose(const CameraModel& camera,
                                              const ChessboardPattern& pattern,
                                              const std::vector<cv::Point2f>& corners);

}  // namespace adit::tracking
