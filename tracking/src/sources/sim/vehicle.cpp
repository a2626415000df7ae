#include "adit/tracking/sources/sim/vehicle.hpp"

#include <algorithm>
#include <cmath>

namespace adit::tracking::sim {

namespace {

constexpr double kDeg = M_PI / 180.0;

CameraModel cameraModel(const std::string& name, const VehicleRigConfig& c) {
  CameraModel m;
  m.name = name;
  m.width_px = c.width_px;
  m.height_px = c.height_px;
  m.fx_px = m.fy_px = 0.5 * c.width_px / std::tan(0.5 * c.hfov_deg * kDeg);
  m.cx_px = 0.5 * (c.width_px - 1);
  m.cy_px = 0.5 * (c.height_px - 1);
  m.distortion = c.distortion;
  return m;
}

}  // namespace

VehicleRig makeVehicleRig(const VehicleRigConfig& c) {
  VehicleRig v;
  // A forward-looking camera: C z = V x, C x = -V y, C y = -V z.
  Eigen::Matrix3d R_V_C0;
  R_V_C0.col(0) = -Eigen::Vector3d::UnitY();
  R_V_C0.col(1) = -Eigen::Vector3d::UnitZ();
  R_V_C0.col(2) = Eigen::Vector3d::UnitX();
  const Eigen::Matrix3d pitch =
      Eigen::AngleAxisd(c.pitch_down_deg * kDeg, Eigen::Vector3d::UnitY()).toRotationMatrix();
  for (int side = 0; side < 2; ++side) {
    const double sign = side == 0 ? 1.0 : -1.0;  // left rig yawed towards +y
    const std::string name = side == 0 ? "stereo_l" : "stereo_r";
    StereoRig rig;
    rig.name = name;
    rig.left = cameraModel(name + "_left", c);
    rig.right = cameraModel(name + "_right", c);
    rig.T_L_R = Eigen::Isometry3d::Identity();
    rig.T_L_R.translation() = Eigen::Vector3d(c.baseline_m, 0, 0);
    const Eigen::Matrix3d yaw =
        Eigen::AngleAxisd(sign * c.rig_yaw_deg * kDeg, Eigen::Vector3d::UnitZ()).toRotationMatrix();
    Eigen::Isometry3d T_V_L = Eigen::Isometry3d::Identity();
    T_V_L.linear() = yaw * pitch * R_V_C0;
    // The two rigs sit side by side; each rig's pair is centred on its mount point.
    const Eigen::Vector3d mount(c.camera_forward_m, sign * 0.5 * c.rig_separation_m,
                                c.camera_height_m);
    T_V_L.translation() = mount - T_V_L.linear() * Eigen::Vector3d(0.5 * c.baseline_m, 0, 0);
    v.rigs.push_back(rig);
    v.T_V_L.push_back(T_V_L);
  }
  return v;
}

StatusOr<VehicleTrajectory> makeOutAndBack(const std::vector<Eigen::Vector3d>& route_W,
                                           const MotionConfig& c) {
  if (!(c.speed_m_per_s > 0) || !std::isfinite(c.speed_m_per_s)) {
    return Status::invalidArgument("speed_m_per_s", "must be positive");
  }
  if (!(c.frame_rate_hz > 0) || !std::isfinite(c.frame_rate_hz)) {
    return Status::invalidArgument("frame_rate_hz", "must be positive");
  }
  std::vector<Eigen::Vector3d> pts;
  for (const auto& p : route_W) {
    if (!p.allFinite()) return Status::invalidArgument("route", "points must be finite");
    if (pts.empty() || (p - pts.back()).norm() > 1e-6) pts.push_back(p);
  }
  if (pts.size() < 2) return Status::invalidArgument("route", "needs two distinct points");
  std::vector<double> s(pts.size(), 0.0);
  for (std::size_t i = 1; i < pts.size(); ++i) s[i] = s[i - 1] + (pts[i] - pts[i - 1]).norm();
  const double length = s.back();
  auto at = [&](double q) -> Eigen::Vector3d {
    q = std::clamp(q, 0.0, length);
    const auto it = std::upper_bound(s.begin(), s.end(), q);
    const std::size_t i = std::min<std::size_t>(
        static_cast<std::size_t>(std::max<std::ptrdiff_t>(it - s.begin(), 1)) - 1, pts.size() - 2);
    const double seg = s[i + 1] - s[i];
    const double a = seg > 0 ? (q - s[i]) / seg : 0.0;
    return pts[i] + a * (pts[i + 1] - pts[i]);
  };
  auto pose = [&](double q) {
    const double la = std::min(c.heading_lookahead_m, 0.5 * length);
    Eigen::Vector3d fwd = at(q + la) - at(q - la);
    if (fwd.norm() < 1e-9) fwd = pts[1] - pts[0];
    fwd.normalize();
    Eigen::Vector3d left = Eigen::Vector3d::UnitZ().cross(fwd);
    if (left.norm() < 1e-6) left = Eigen::Vector3d::UnitY();
    left.normalize();
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.linear().col(0) = fwd;
    T.linear().col(1) = left;
    T.linear().col(2) = fwd.cross(left);
    T.translation() = at(q);
    return T;
  };
  VehicleTrajectory traj;
  traj.path_length_m = length;
  const double step = c.speed_m_per_s / c.frame_rate_hz;
  const auto n_out = static_cast<std::int64_t>(std::floor(length / step));
  const std::int64_t n_total = c.reverse_back ? 2 * n_out + 1 : n_out + 1;
  const double dt_ns = 1e9 / c.frame_rate_hz;
  for (std::int64_t k = 0; k < n_total; ++k) {
    const double q =
        k <= n_out ? static_cast<double>(k) * step : static_cast<double>(2 * n_out - k) * step;
    traj.T_W_V.push_back(pose(q));
    traj.stamp_ns.push_back(
        c.start_stamp_ns + static_cast<std::int64_t>(std::llround(static_cast<double>(k) * dt_ns)));
  }
  return traj;
}

}  // namespace adit::tracking::sim
