// The simulated survey vehicle of 002_520b8a1c6b683a35.txt: two stereo rigs with a combined
// horizontal field of view of about 70 degrees on a Load-Haul-Dump vehicle, about 7 frames/s,
// runs at 0.3 / 0.4 / 0.5 m/s, out through a tunnel and (runs 2 and 3) reversing back.
//
// Vehicle frame V: origin on the ground between the wheels, x forward, y left, z up. Camera
// frames follow camera.hpp (z forward, x right, y down).
#pragma once

#include <Eigen/Geometry>
#include <cstdint>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/camera.hpp"

namespace adit::tracking::sim {

struct VehicleRigConfig {
  int width_px = 1280, height_px = 1024;
  double hfov_deg = 40.0;  // per camera
  // Each rig is yawed outwards by this much: 2 x 15 + 40 = 70 degrees combined (002, Sect. I).
  double rig_yaw_deg = 15.0;
  double baseline_m = 0.30;
  double camera_height_m = 1.8;   // above the ground
  double camera_forward_m = 1.0;  // ahead of V's origin
  double rig_separation_m = 0.6;  // between the two rigs' left cameras, across the vehicle
  double pitch_down_deg = 8.0;    // looking slightly at the floor ahead
  Distortion distortion{-0.06, 0.01, 0.0, 0.0, 0.0};
};

struct VehicleRig {
  std::vector<StereoRig> rigs;           // "stereo_l" (yawed left), "stereo_r"
  std::vector<Eigen::Isometry3d> T_V_L;  // each rig's left camera in V
};

VehicleRig makeVehicleRig(const VehicleRigConfig& config = {});

struct MotionConfig {
  double speed_m_per_s = 0.4;        // 002, Sect. V: runs at about 0.3, 0.4 and 0.5 m/s
  double frame_rate_hz = 7.0;        // 002: "the frame rate averages only 7 frames/second"
  bool reverse_back = true;          // out-and-back: reverse to the start (camera still facing out)
  double heading_lookahead_m = 1.5;  // heading from the path chord over +-lookahead (smooth turns)
  std::int64_t start_stamp_ns = 1'000'000'000;
};

struct VehicleTrajectory {
  std::vector<std::int64_t> stamp_ns;
  std::vector<Eigen::Isometry3d> T_W_V;
  double path_length_m = 0;  // one way
};

// Constant-speed motion along a ground-level polyline (at least two distinct points). The
// vehicle keeps x along the smoothed path tangent and z as close to world up as that allows.
// kInvalidArgument naming "route", "speed_m_per_s" or "frame_rate_hz".
StatusOr<VehicleTrajectory> makeOutAndBack(const std::vector<Eigen::Vector3d>& route_W,
                                           const MotionConfig& config = {});

}  // namespace adit::tracking::sim
