// Posed laser lines from the scanner's raw frames; see line_scanner.hpp.
#include "adit/tracking/line_scanner.hpp"

#include <cmath>

namespace adit::tracking {

Status LineScannerOptions::validate() const {
  if (Status s = extraction.validate(); !s)
    return Status::invalidArgument("extraction." + s.field(), s.message());
  if (Status s = triangulation.validate(); !s)
    return Status::invalidArgument("triangulation." + s.field(), s.message());
  return Status::ok();
}

StatusOr<LineScanner> LineScanner::create(const StereoRig& rig,
                                          const StereoRectification& rectification,
                                          const Eigen::Isometry3d& T_S_L,
                                          const LineScannerOptions& options) {
  if (Status s = rig.validate(); !s) return s;
  if (Status s = rectification.validate(); !s) return s;
  if (Status s = options.validate(); !s) return s;
  const Eigen::Matrix3d R = T_S_L.linear();
  if (!T_S_L.matrix().allFinite() ||
      !(R.transpose() * R).isApprox(Eigen::Matrix3d::Identity(), 1e-9) || R.determinant() < 0)
    return Status::invalidArgument("T_S_L", "must be a finite rigid transform");
  LineScanner s;
  s.rig_ = rig;
  s.rect_ = rectification;
  s.T_S_L_ = T_S_L;
  s.options_ = options;
  return s;
}

StatusOr<LineScanner> LineScanner::create(const StereoRig& rig, const Eigen::Isometry3d& T_S_L,
                                          const LineScannerOptions& options) {
  if (Status s = rig.validate(); !s) return s;
  RectificationOptions ro;
  ro.alpha = 1;
  StatusOr<StereoRectification> rect = computeRectification(rig, ro);
  if (!rect) return rect.status();
  return create(rig, *rect, T_S_L, options);
}

StatusOr<LineMeasurement> LineScanner::process(std::int64_t stamp_ns, const cv::Mat& left,
                                               const cv::Mat& right, const PoseEstimate& T_W_S,
                                               mapping::ViewId view_id) const {
  if (!T_W_S.T.matrix().allFinite() || !T_W_S.cov.allFinite())
    return Status::invalidArgument("T_W_S", "pose and covariance must be finite");
  // Per-thread results reused across frames: buffers of this size allocated and freed per
  // frame cost page faults (about 0.4 GB/s on first touch; see DESIGN.md) that exceed the
  // triangulation itself. process() stays reentrant.
  thread_local LineExtractionResult l_buf, r_buf;
  thread_local TriangulationResult tri_buf;
  LineExtractionResult* l = &l_buf;
  LineExtractionResult* r = &r_buf;
  TriangulationResult* tri = &tri_buf;
  if (Status s = extractLaserLine(left, options_.extraction, *l); !s)
    return Status(s.code(), s.message(), "left");
  if (Status s = extractLaserLine(right, options_.extraction, *r); !s)
    return Status(s.code(), s.message(), "right");
  if (Status s = triangulateStripe(rig_, rect_, *l, *r, options_.triangulation, *tri); !s) return s;
  LineMeasurement m;
  m.stamp_ns = stamp_ns;
  m.view_id = view_id;
  m.T_W_S = T_W_S.T;
  m.covariance = T_W_S.cov;
  m.origin_S = T_S_L_.translation();
  m.left_centres = l->points.size();
  m.right_centres = r->points.size();
  m.rejected = tri->unpaired + tri->rejected_reprojection + tri->rejected_depth;
  m.points_S.reserve(tri->points.size());
  m.sigma_m.reserve(tri->points.size());
  for (const StripePoint3& p : tri->points) {
    // Along the ray from the left camera centre (the origin of L).
    const Eigen::Vector3d ray = p.p_L.normalized();
    const double var = ray.dot(p.cov_L * ray);
    m.points_S.push_back((T_S_L_ * p.p_L).cast<float>());
    m.sigma_m.push_back(static_cast<float>(std::sqrt(std::max(var, 0.0))));
  }
  return m;
}

StatusOr<mapping::ChangedBlocks> integrateLine(mapping::TsdfVolume& volume,
                                               const LineMeasurement& line,
                                               mapping::PointIntegrationOptions options) {
  if (line.sigma_m.size() != line.points_S.size())
    return Status::invalidArgument("line.sigma_m", "one sigma per point");
  options.view_id = line.view_id;
  options.sigma_m = line.sigma_m;
  return mapping::integratePoints(volume, line.T_W_S, line.origin_S, line.points_S, options);
}

}  // namespace adit::tracking
