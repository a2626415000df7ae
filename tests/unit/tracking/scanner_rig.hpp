// The 5 MP laser-scanner stereo rig the laser-line tests triangulate with: two 2592 x 1944
// cameras 0.2 m apart, verged by 28 degrees, with slightly different focal lengths and, by
// default, strong distortion (k1 = -0.11 with tangential terms) so the point rectification does
// real work.
#pragma once

#include <Eigen/Geometry>
#include <cmath>
#include <string>

#include "adit/tracking/calibration.hpp"

namespace adit::tracking::test {

inline constexpr Distortion kStrongScannerDistortion{-0.11, 0.04, 0.0008, -0.0005, 0.002};

inline CameraModel scannerCamera(const std::string& name, double fx, const Distortion& d) {
  CameraModel c;
  c.name = name;
  c.width_px = 2592;
  c.height_px = 1944;
  c.fx_px = fx;
  c.fy_px = fx * 1.002;
  c.cx_px = 1290.5;
  c.cy_px = 975.0;
  c.distortion = d;
  return c;
}

inline StereoRig scannerRig(const Distortion& d = kStrongScannerDistortion) {
  StereoRig r;
  r.name = "scanner";
  r.left = scannerCamera("left", 3100, d);
  r.right = scannerCamera("right", 3120, d);
  r.T_L_R = Eigen::Isometry3d::Identity();
  r.T_L_R.linear() = (Eigen::AngleAxisd(-28 * M_PI / 180, Eigen::Vector3d::UnitY()) *
                      Eigen::AngleAxisd(0.3 * M_PI / 180, Eigen::Vector3d::UnitX()))
                         .toRotationMatrix();
  r.T_L_R.translation() = Eigen::Vector3d(0.2, 0.001, 0.05);
  return r;
}

}  // namespace adit::tracking::test
