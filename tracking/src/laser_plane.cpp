#include "adit/tracking/laser_plane.hpp"

#include <Eigen/Dense>
#include <cmath>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <string>

namespace adit::tracking {

namespace {

Eigen::Matrix3d intrinsics(const CameraModel& c) {
  Eigen::Matrix3d K;
  K << c.fx_px, 0, c.cx_px, 0, c.fy_px, c.cy_px, 0, 0, 1;
  return K;
}

bool isRigid(const Eigen::Isometry3d& T) {
  const Eigen::Matrix3d R = T.linear();
  return R.allFinite() && T.translation().allFinite() &&
         (R.transpose() * R - Eigen::Matrix3d::Identity()).norm() < 1e-6 && R.determinant() > 0;
}

}  // namespace

Status LaserPlane::validate() const {
  if (!n_C.allFinite() || std::abs(n_C.norm() - 1.0) > 1e-6)
    return Status::invalidArgument("n_C", "must be a finite unit vector");
  if (!std::isfinite(d_m)) return Status::invalidArgument("d_m", "must be finite");
  return Status::ok();
}

LaserPlaneFrame defaultPlaneFrame(const LaserPlane& plane) {
  LaserPlaneFrame f;
  const Eigen::Vector3d n = plane.n_C.normalized();
  Eigen::Vector3d x = Eigen::Vector3d::UnitX() - n.x() * n;
  if (x.norm() < 1e-3) x = Eigen::Vector3d::UnitY() - n.y() * n;
  x.normalize();
  f.R3.col(0) = x;
  f.R3.col(1) = n.cross(x);
  f.T3 = -plane.d_m * n;  // foot of the perpendicular from the camera centre
  return f;
}

StatusOr<Eigen::Matrix3d> planeToImageHomography(const CameraModel& camera,
                                                 const LaserPlaneFrame& frame) {
  if (Status s = camera.validate(); !s) return s;
  Eigen::Matrix3d M3;  // [R3 T3], 004 Eq. (8)
  M3.leftCols<2>() = frame.R3;
  M3.col(2) = frame.T3;
  Eigen::Matrix3d M2 = intrinsics(camera) * M3;  // 004, Eq. (7)
  if (!M2.allFinite() || std::abs(M2.determinant()) < 1e-12 * std::pow(M2.norm(), 3) ||
      std::abs(M2(2, 2)) < 1e-12)
    return Status(StatusCode::kFailedPrecondition,
                  "the plane passes through (or its origin lies at the depth of) the camera "
                  "centre: no homography",
                  "plane");
  return Eigen::Matrix3d(M2 / M2(2, 2));
}

StatusOr<Eigen::Vector3d> triangulateOnPlane(const CameraModel& camera, const LaserPlane& plane,
                                             const Eigen::Vector2d& px) {
  if (!px.allFinite()) return Status::invalidArgument("px", "must be finite");
  const Eigen::Vector3d ray = camera.backproject(px);
  const double den = plane.n_C.dot(ray);
  if (std::abs(den) < 1e-12)
    return Status(StatusCode::kOutOfRange, "ray parallel to the laser plane", "px");
  const double s = -plane.d_m / den;
  if (!(s > 0)) return Status(StatusCode::kOutOfRange, "plane behind the camera", "px");
  return Eigen::Vector3d(s * ray);
}

Eigen::Vector3d triangulateWithHomography(const CameraModel& camera, const Eigen::Matrix3d& M2,
                                          const LaserPlaneFrame& frame, const Eigen::Vector2d& px) {
  const Eigen::Vector3d ray = camera.backproject(px);  // undistorted normalised (x, y, 1)
  const Eigen::Vector3d uv1 = intrinsics(camera) * ray;
  const Eigen::Vector3d xyL = M2.inverse() * uv1;
  return frame.toCamera(xyL.head<2>() / xyL.z());
}

Status LaserPlaneCalibrationOptions::validate() const {
  if (min_points_per_view < 2)
    return Status::invalidArgument("min_points_per_view", "must be >= 2");
  if (!std::isfinite(min_spread_ratio) || min_spread_ratio <= 0 || min_spread_ratio >= 1)
    return Status::invalidArgument("min_spread_ratio", "must be in (0, 1)");
  return Status::ok();
}

StatusOr<LaserPlaneCalibration> calibrateLaserPlane(const CameraModel& camera,
                                                    const std::vector<PlateView>& views,
                                                    const LaserPlaneCalibrationOptions& options) {
  if (Status s = camera.validate(); !s) return s;
  if (Status s = options.validate(); !s) return s;
  if (views.size() < 2) return Status::invalidArgument("views", "need at least 2 plate poses");
  std::vector<std::vector<Eigen::Vector3d>> per_view(views.size());
  std::size_t total = 0;
  for (std::size_t v = 0; v < views.size(); ++v) {
    const std::string field = "views[" + std::to_string(v) + "]";
    if (!isRigid(views[v].T_C_P))
      return Status::invalidArgument(field + ".T_C_P", "must be a rigid transform");
    if (views[v].stripe_px.size() < options.min_points_per_view)
      return Status::invalidArgument(
          field + ".stripe_px",
          "needs at least " + std::to_string(options.min_points_per_view) + " stripe points");
    // The plate plane in C: normal = z_P, through the plate origin.
    const Eigen::Vector3d n = views[v].T_C_P.linear().col(2);
    const LaserPlane plate{n, -n.dot(views[v].T_C_P.translation())};
    for (const Eigen::Vector2d& px : views[v].stripe_px) {
      auto p = triangulateOnPlane(camera, plate, px);
      if (!p) return Status::invalidArgument(field + ".stripe_px", p.status().message());
      per_view[v].push_back(*p);
    }
    total += per_view[v].size();
  }
  // Least-squares plane: centroid and the smallest right singular vector of the centred points.
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (const auto& pts : per_view)
    for (const auto& p : pts) mean += p;
  mean /= static_cast<double>(total);
  Eigen::MatrixXd A(static_cast<Eigen::Index>(total), 3);
  Eigen::Index row = 0;
  for (const auto& pts : per_view)
    for (const auto& p : pts) A.row(row++) = (p - mean).transpose();
  Eigen::JacobiSVD<Eigen::MatrixXd> svd(A, Eigen::ComputeThinV);
  const Eigen::Vector3d sv = svd.singularValues();
  if (!(sv(0) > 0) || sv(1) < options.min_spread_ratio * sv(0))
    return Status::invalidArgument(
        "views", "the stripe points are (nearly) collinear: use at least 2 distinct plate poses");
  LaserPlaneCalibration out;
  Eigen::Vector3d n = svd.matrixV().col(2).normalized();
  // Sign convention: the camera centre is on the negative side (d <= 0), so repeated
  // calibrations give comparable signs.
  double d = -n.dot(mean);
  if (d > 0) {
    n = -n;
    d = -d;
  }
  out.plane = {n, d};
  out.points_used = total;
  double sum2 = 0;
  for (const auto& pts : per_view) {
    double s2 = 0;
    for (const auto& p : pts) {
      const double e = out.plane.signedDistanceM(p);
      s2 += e * e;
    }
    sum2 += s2;
    out.per_view_rms_m.push_back(std::sqrt(s2 / static_cast<double>(pts.size())));
  }
  out.rms_m = std::sqrt(sum2 / static_cast<double>(total));
  // 004, Sect. 3.2: x_L along the (co-linear) points of the first stripe, projected into the
  // plane; y_L = n x x_L (right-handed); the origin at the first stripe's first point.
  const auto& first = per_view.front();
  Eigen::Vector3d c0 = Eigen::Vector3d::Zero();
  for (const auto& p : first) c0 += p;
  c0 /= static_cast<double>(first.size());
  Eigen::MatrixXd B(static_cast<Eigen::Index>(first.size()), 3);
  for (std::size_t i = 0; i < first.size(); ++i)
    B.row(static_cast<Eigen::Index>(i)) = (first[i] - c0).transpose();
  Eigen::JacobiSVD<Eigen::MatrixXd> line(B, Eigen::ComputeThinV);
  Eigen::Vector3d x = line.matrixV().col(0);
  if (x.dot(first.back() - first.front()) < 0) x = -x;  // from point 1 towards point n
  x = (x - x.dot(n) * n).normalized();
  out.frame.R3.col(0) = x;
  out.frame.R3.col(1) = n.cross(x);
  out.frame.T3 = first.front() - out.plane.signedDistanceM(first.front()) * n;
  auto M2 = planeToImageHomography(camera, out.frame);
  if (!M2) return M2.status();
  out.M2 = *M2;
  return out;
}

StatusOr<Eigen::Isometry3d> estimatePlatePose(const CameraModel& camera,
                                              const ChessboardPattern& pattern,
                                              const std::vector<cv::Point2f>& corners) {
  if (Status s = camera.validate(); !s) return s;
  if (Status s = pattern.validate(); !s) return s;
  const std::vector<cv::Point3f> object = pattern.objectPoints();
  if (corners.size() != object.size())
    return Status::invalidArgument("corners", "expected " + std::to_string(object.size()) +
                                                  " corners, got " +
                                                  std::to_string(corners.size()));
  const cv::Mat K = (cv::Mat_<double>(3, 3) << camera.fx_px, 0, camera.cx_px, 0, camera.fy_px,
                     camera.cy_px, 0, 0, 1);
  const Distortion& dd = camera.distortion;
  const cv::Mat D = (cv::Mat_<double>(5, 1) << dd.k1, dd.k2, dd.p1, dd.p2, dd.k3);
  cv::Mat rvec, tvec;
  try {
    if (!cv::solvePnP(object, corners, K, D, rvec, tvec, false, cv::SOLVEPNP_ITERATIVE))
      return Status(StatusCode::kFailedPrecondition, "cv::solvePnP did not converge", "corners");
  } catch (const cv::Exception& e) {
    return Status::invalidArgument("corners", std::string("cv::solvePnP failed: ") + e.err);
  }
  cv::Mat R;
  cv::Rodrigues(rvec, R);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) T.linear()(r, c) = R.at<double>(r, c);
    T.translation()(r) = tvec.at<double>(r, 0);
  }
  return T;
}

}  // namespace adit::tracking
