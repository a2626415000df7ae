// Synthetic tunnel point scans: a spinning multi-beam range sensor advancing along a curving
// tunnel, as a stand-in for a survey run in a mine (002_520b8a1c6b683a35.txt) when benches
// and tests need many large scans with a known surface.
//
// Geometry (world frame W, metres, z up): the tunnel's centre line is the horizontal curve
// c(x) = (x, A sin(2 pi x / lambda), 0). Its free space is the set of points within
// `radius_m` of the centre line and above the floor plane z = -floor_below_m (a horseshoe
// cross-section). The sensor sits on the centre line, x axis along the tangent, z up, and
// advances `step_m` of arc length per scan. Each scan casts beams x azimuth_steps rays; a
// ray that meets the surface within max_range_m returns the hit with Gaussian range noise.
#pragma once

#include <Eigen/Geometry>
#include <cstdint>
#include <vector>

namespace adit::test {

struct TunnelConfig {
  int scan_count = 200;
  double step_m = 0.5;          // arc length the sensor advances per scan
  double radius_m = 3.0;        // wall and roof radius around the centre line
  double floor_below_m = 1.5;   // floor plane below the centre line
  double amplitude_m = 8.0;     // centre line y = A sin(2 pi x / lambda)
  double wavelength_m = 160.0;  // (curvature radius >= lambda^2 / (4 pi^2 A) = 81 m)
  int beams = 64;               // elevation channels, evenly from min to max elevation
  double min_elevation_deg = -22.5;
  double max_elevation_deg = 22.5;
  int azimuth_steps = 1000;  // per revolution
  double min_range_m = 0.5;
  double max_range_m = 30.0;
  double range_noise_m = 0.01;  // 1-sigma, along the ray
  std::uint32_t seed = 1;
};

struct TunnelScan {
  Eigen::Isometry3d T_W_S = Eigen::Isometry3d::Identity();  // sensor pose
  std::vector<Eigen::Vector3f> points_S;                    // hits in the sensor frame
};

class TunnelModel {
 public:
  explicit TunnelModel(const TunnelConfig& config);

  const TunnelConfig& config() const { return config_; }
  // Pose of the sensor for scan k (arc length k * step_m from the start).
  Eigen::Isometry3d sensorPose(int k) const;
  // Signed distance to the tunnel surface, negative in free space (a lower bound of the
  // true distance away from the floor/wall edges; exact near the surface elsewhere).
  double freeSpaceSdf(const Eigen::Vector3d& p_W) const;
  // Renders scan k (deterministic: the noise depends on seed and k only).
  TunnelScan scan(int k) const;

 private:
  // Squared horizontal distance from q_W to the centre line; `hint` is a sample index near
  // the closest one, updated to it.
  double lateralDistanceSq(const Eigen::Vector2d& q_W, std::size_t& hint) const;
  double freeSpaceSdf(const Eigen::Vector3d& p_W, std::size_t& hint) const;

  TunnelConfig config_;
  std::vector<Eigen::Vector2d> centre_;  // dense samples of the centre line
  std::vector<double> arc_m_;            // arc length at each sample
  std::size_t start_index_ = 0;          // sample where scan 0 is taken
};

// All scans of the run, rendered in parallel.
std::vector<TunnelScan> makeTunnelScans(const TunnelConfig& config);

}  // namespace adit::test
