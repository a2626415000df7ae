// Camera and stereo rig models shared by the sources (dataset, simulator, live cameras),
// calibration and the tracking core. Pixel coordinates follow OpenCV: (0, 0) is the centre of
// the top-left pixel, x to the right, y down; camera frame C has z forward, x right, y down.
#pragma once

#include <Eigen/Geometry>
#include <string>

#include "adit/mapping/status.hpp"

namespace adit::tracking {

// Radial-tangential (Brown-Conrady) distortion in OpenCV's order (k1, k2, p1, p2, k3).
struct Distortion {
  double k1 = 0, k2 = 0, p1 = 0, p2 = 0, k3 = 0;
  bool isZero() const { return k1 == 0 && k2 == 0 && p1 == 0 && p2 == 0 && k3 == 0; }
};

struct CameraModel {
  std::string name;  // unique within a dataset, [A-Za-z0-9_.-]{1,64}
  int width_px = 0;
  int height_px = 0;
  double fx_px = 0, fy_px = 0, cx_px = 0, cy_px = 0;
  Distortion distortion;

  // Names the bad field ("width_px", "fx_px", ...) when the model is unusable.
  Status validate() const;
  // Distorted pixel of a point in the camera frame (z > 0 is the caller's duty).
  Eigen::Vector2d project(const Eigen::Vector3d& p_C) const;
  // Applies the distortion to normalised coordinates (x/z, y/z).
  Eigen::Vector2d distortNormalised(const Eigen::Vector2d& xy) const;
  // Inverse of distortNormalised by fixed-point iteration (as cv::undistortPoints does).
  Eigen::Vector2d undistortNormalised(const Eigen::Vector2d& xy_distorted) const;
  // Unit-z ray (x, y, 1) in C through a distorted pixel.
  Eigen::Vector3d backproject(const Eigen::Vector2d& px) const;
};

// Two cameras on one rigid mount. T_L_R maps points in the right camera's frame to the left's.
struct StereoRig {
  std::string name;
  CameraModel left;
  CameraModel right;
  Eigen::Isometry3d T_L_R = Eigen::Isometry3d::Identity();

  Status validate() const;
  double baselineM() const { return T_L_R.translation().norm(); }
};

}  // namespace adit::tracking
