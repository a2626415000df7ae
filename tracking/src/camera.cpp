#include "adit/tracking/camera.hpp"

#include <cmath>

namespace adit::tracking {

namespace {
bool finitePositive(double v) { return std::isfinite(v) && v > 0; }
}  // namespace

Status CameraModel::validate() const {
  const std::string prefix = name.empty() ? std::string() : name + ".";
  if (width_px <= 0) return Status::invalidArgument(prefix + "width_px", "must be positive");
  if (height_px <= 0) return Status::invalidArgument(prefix + "height_px", "must be positive");
  if (!finitePositive(fx_px)) return Status::invalidArgument(prefix + "fx_px", "must be positive");
  if (!finitePositive(fy_px)) return Status::invalidArgument(prefix + "fy_px", "must be positive");
  if (!std::isfinite(cx_px)) return Status::invalidArgument(prefix + "cx_px", "must be finite");
  if (!std::isfinite(cy_px)) return Status::invalidArgument(prefix + "cy_px", "must be finite");
  const Distortion& d = distortion;
  for (double v : {d.k1, d.k2, d.p1, d.p2, d.k3}) {
    if (!std::isfinite(v)) return Status::invalidArgument(prefix + "distortion", "must be finite");
  }
  return Status::ok();
}

Eigen::Vector2d CameraModel::distortNormalised(const Eigen::Vector2d& xy) const {
  const Distortion& d = distortion;
  const double x = xy.x(), y = xy.y();
  const double r2 = x * x + y * y;
  const double radial = 1 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
  return {x * radial + 2 * d.p1 * x * y + d.p2 * (r2 + 2 * x * x),
          y * radial + d.p1 * (r2 + 2 * y * y) + 2 * d.p2 * x * y};
}

Eigen::Vector2d CameraModel::undistortNormalised(const Eigen::Vector2d& xy_distorted) const {
  if (distortion.isZero()) return xy_distorted;
  // Fixed-point iteration x = (x_d - tangential(x)) / radial(x), as cv::undistortPoints; then
  // a few Gauss-Newton steps on distort(x) = x_d so strong distortion converges to 1e-12.
  Eigen::Vector2d xy = xy_distorted;
  for (int i = 0; i < 20; ++i) {
    const Eigen::Vector2d err = distortNormalised(xy) - xy_distorted;
    if (err.squaredNorm() < 1e-24) break;
    const double h = 1e-7;
    Eigen::Matrix2d J;
    J.col(0) = (distortNormalised(xy + Eigen::Vector2d(h, 0)) - distortNormalised(xy)) / h;
    J.col(1) = (distortNormalised(xy + Eigen::Vector2d(0, h)) - distortNormalised(xy)) / h;
    xy -= J.partialPivLu().solve(err);
  }
  return xy;
}

Eigen::Vector2d CameraModel::project(const Eigen::Vector3d& p_C) const {
  const Eigen::Vector2d xy = distortNormalised(p_C.head<2>() / p_C.z());
  return {fx_px * xy.x() + cx_px, fy_px * xy.y() + cy_px};
}

Eigen::Vector3d CameraModel::backproject(const Eigen::Vector2d& px) const {
  const Eigen::Vector2d xy =
      undistortNormalised({(px.x() - cx_px) / fx_px, (px.y() - cy_px) / fy_px});
  return {xy.x(), xy.y(), 1.0};
}

Status StereoRig::validate() const {
  if (auto s = left.validate(); !s) return s;
  if (auto s = right.validate(); !s) return s;
  const Eigen::Matrix3d R = T_L_R.linear();
  if (!R.allFinite() || !T_L_R.translation().allFinite() ||
      (R.transpose() * R - Eigen::Matrix3d::Identity()).norm() > 1e-6 || R.determinant() < 0) {
    return Status::invalidArgument(name.empty() ? "T_L_R" : name + ".T_L_R",
                                   "must be a finite rigid transform");
  }
  if (baselineM() <= 0) {
    return Status::invalidArgument(name.empty() ? "T_L_R" : name + ".T_L_R",
                                   "baseline must be positive");
  }
  return Status::ok();
}

}  // namespace adit::tracking
