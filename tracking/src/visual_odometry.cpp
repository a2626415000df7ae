// Stereo visual odometry with view-bank data association (002_520b8a1c6b683a35.txt, Sect. IV;
// see visual_odometry.hpp for the pipeline, features.hpp for the matching).
//
// Per frame set: rectify + disparity + features per rig (TBB, one task per rig); predict the
// body pose by constant velocity; match the reference keyframe's features (search windows
// from the predicted relative covariance); RANSAC absolute orientation over all rigs'
// correspondences in B; covariance C_d (002 Eq. (5)); chain it through the reference pose
// (002 Eq. (6)-(7)); hand depth and keyframe to the map.
//
// Covariance bookkeeping (no double counting): a frame k registered to reference r has
//   C_W_Bk = compose(T_W_Br, C_W_Br, T_Br_Bk, C_Br_Bk)           (002 Eq. (7))
// with C_W_Br the reference keyframe's stored covariance and C_Br_Bk the registration's own
// covariance (Eq. (5)); frames that share a reference do not chain through each other, so the
// covariance grows only with the number of reference switches, as the error does.
// Two such chains are kept: one over the links' a priori Eq. (5) covariances (search windows,
// motion model, re-anchoring) and the reported one over their a posteriori covariances
// (sigma_0^2 C_Br_Bk, VisualOdometryConfig::a_posteriori_variance), to which the calibration
// scale term is added.
#include "adit/tracking/visual_odometry.hpp"

#include <tbb/parallel_for.h>

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <limits>
#include <map>
#include <opencv2/core.hpp>
#include <string>
#include <unordered_map>

#include "adit/mapping/integrators.hpp"

namespace adit::tracking {

namespace {

using Vector6d = Eigen::Matrix<double, 6, 1>;

Eigen::Matrix3d skew(const Eigen::Vector3d& v) {
  Eigen::Matrix3d m;
  m << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return m;
}

PoseCovariance6d symmetrised(const PoseCovariance6d& c) { return 0.5 * (c + c.transpose()); }

// The nearest positive semi-definite matrix (negative eigenvalues clipped).
PoseCovariance6d clampPsd(const PoseCovariance6d& c) {
  Eigen::SelfAdjointEigenSolver<PoseCovariance6d> es(symmetrised(c));
  const Vector6d ev = es.eigenvalues().cwiseMax(0.0);
  return es.eigenvectors() * ev.asDiagonal() * es.eigenvectors().transpose();
}

// Adjoint of a rotation in the perturbation convention: a perturbation xi of T_A_B (in A)
// expressed in frame C = blockdiag(R_C_A, R_C_A) xi.
PoseCovariance6d rotateCovariance(const Eigen::Matrix3d& R_C_A, const PoseCovariance6d& c) {
  PoseCovariance6d Ad = PoseCovariance6d::Zero();
  Ad.topLeftCorner<3, 3>() = R_C_A;
  Ad.bottomRightCorner<3, 3>() = R_C_A;
  return Ad * c * Ad.transpose();
}

// T scaled along its own twist (constant-velocity extrapolation over a different dt): the
// rotation angle and the translation are scaled by s (exact for screw-free straight motion,
// first order otherwise).
Eigen::Isometry3d scaleMotion(const Eigen::Isometry3d& T, double s) {
  const Eigen::AngleAxisd aa(Eigen::Matrix3d(T.linear()));
  Eigen::Isometry3d out = Eigen::Isometry3d::Identity();
  out.linear() = Eigen::AngleAxisd(aa.angle() * s, aa.axis()).toRotationMatrix();
  out.translation() = T.translation() * s;
  return out;
}

bool finitePose(const Eigen::Isometry3d& T) { return T.matrix().allFinite(); }

}  // namespace

const char* trackingStateName(TrackingState state) {
  switch (state) {
    case TrackingState::kInitialised:
      return "initialised";
    case TrackingState::kTracked:
      return "tracked";
    case TrackingState::kLost:
      return "lost";
  }
  return "unknown";
}

Status VisualOdometryConfig::validate() const {
  if (rigs.empty()) return Status::invalidArgument("rigs", "at least one rig is required");
  for (std::size_t k = 0; k < rigs.size(); ++k) {
    const std::string f = "rigs[" + std::to_string(k) + "]";
    if (auto s = rigs[k].rig.validate(); !s) {
      return Status::invalidArgument(f + ".rig." + s.field(), s.message());
    }
    if (!finitePose(rigs[k].T_B_L)) return Status::invalidArgument(f + ".T_B_L", "not finite");
    const Eigen::Matrix3d R = rigs[k].T_B_L.linear();
    if (!(R.transpose() * R).isApprox(Eigen::Matrix3d::Identity(), 1e-6) || R.determinant() < 0) {
      return Status::invalidArgument(f + ".T_B_L", "rotation is not orthonormal");
    }
  }
  if (first_view_id == mapping::kNoView) {
    return Status::invalidArgument("first_view_id", "0 is kNoView");
  }
  if (!finitePose(T_W_B_start)) return Status::invalidArgument("T_W_B_start", "not finite");
  if (auto s = stereo.validate(); !s)
    return Status::invalidArgument("stereo." + s.field(), s.message());
  if (!(noise.sigma_disparity_px > 0)) {
    return Status::invalidArgument("noise.sigma_disparity_px", "must be positive");
  }
  if (!(noise.sigma_pixel_px >= 0)) {
    return Status::invalidArgument("noise.sigma_pixel_px", "must be >= 0");
  }
  if (!(max_depth_m > 0)) return Status::invalidArgument("max_depth_m", "must be positive");
  if (!(max_fused_sigma_m > 0)) {
    return Status::invalidArgument("max_fused_sigma_m", "must be positive");
  }
  if (!(map_max_sigma_m > 0) || !std::isfinite(map_max_sigma_m)) {
    return Status::invalidArgument("map_max_sigma_m", "must be positive and finite");
  }
  if (!(full_resolution_far_depth_m >= 0) || !std::isfinite(full_resolution_far_depth_m)) {
    return Status::invalidArgument("full_resolution_far_depth_m", "must be >= 0 and finite");
  }
  if (horopter_from_depth_range && !(min_depth_m > 0 && min_depth_m < max_depth_m)) {
    return Status::invalidArgument("min_depth_m", "must be in (0, max_depth_m)");
  }
  if (!(reference_min_inlier_ratio > 0 && reference_min_inlier_ratio <= 1)) {
    return Status::invalidArgument("reference_min_inlier_ratio", "in (0, 1]");
  }
  if (!(min_inlier_ratio > 0 && min_inlier_ratio <= reference_min_inlier_ratio)) {
    return Status::invalidArgument("min_inlier_ratio", "in (0, reference_min_inlier_ratio]");
  }
  if (min_inliers < 3) return Status::invalidArgument("min_inliers", "must be >= 3");
  if (reference_min_inliers < min_inliers) {
    return Status::invalidArgument("reference_min_inliers", "must be >= min_inliers");
  }
  if (auto s = ransac.validate(3); !s)
    return Status::invalidArgument("ransac." + s.field(), s.message());
  if (!(process_noise_translation_m2_per_s >= 0)) {
    return Status::invalidArgument("process_noise_translation_m2_per_s", "must be >= 0");
  }
  if (!(process_noise_rotation_rad2_per_s >= 0)) {
    return Status::invalidArgument("process_noise_rotation_rad2_per_s", "must be >= 0");
  }
  FeatureOptions fo = features;
  fo.max_depth_m = max_depth_m;
  if (auto s = fo.validate(); !s)
    return Status::invalidArgument("features." + s.field(), s.message());
  if (auto s = matching.validate(); !s) {
    return Status::invalidArgument("matching." + s.field(), s.message());
  }
  if (matching.template_radius_px >= features.patch_radius_px) {
    return Status::invalidArgument("matching.template_radius_px",
                                   "must be smaller than features.patch_radius_px");
  }
  if (!(reference_query_min_weight >= 0)) {
    return Status::invalidArgument("reference_query_min_weight", "must be >= 0");
  }
  if (!(unknown_motion_sigma_m > 0)) {
    return Status::invalidArgument("unknown_motion_sigma_m", "must be positive");
  }
  if (!(unknown_motion_sigma_rad > 0)) {
    return Status::invalidArgument("unknown_motion_sigma_rad", "must be positive");
  }
  if (!(reanchor_distance_m >= 0)) {
    return Status::invalidArgument("reanchor_distance_m", "must be >= 0");
  }
  if (!(reanchor_covariance_ratio > 0 && reanchor_covariance_ratio <= 1)) {
    return Status::invalidArgument("reanchor_covariance_ratio", "in (0, 1]");
  }
  if (!(sigma_disparity_offset_px >= 0)) {
    return Status::invalidArgument("sigma_disparity_offset_px", "must be >= 0");
  }
  if (!(sigma_stereo_yaw_rad >= 0)) {
    return Status::invalidArgument("sigma_stereo_yaw_rad", "must be >= 0");
  }
  if (!(disparity_offset_apply_sigma_px >= 0) || !std::isfinite(disparity_offset_apply_sigma_px)) {
    return Status::invalidArgument("disparity_offset_apply_sigma_px", "must be >= 0 and finite");
  }
  if (!(disparity_offset_min_sigma_px >= 0) || !std::isfinite(disparity_offset_min_sigma_px)) {
    return Status::invalidArgument("disparity_offset_min_sigma_px", "must be >= 0 and finite");
  }
  if (!(disparity_offset_max_step_px > 0) || !std::isfinite(disparity_offset_max_step_px)) {
    return Status::invalidArgument("disparity_offset_max_step_px", "must be positive and finite");
  }
  if (!up_W.allFinite() || up_W.norm() < 1e-9) {
    return Status::invalidArgument("up_W", "must be a finite non-zero vector");
  }
  return Status::ok();
}

// ----- LocalTrackingMap -------------------------------------------------------------------

LocalTrackingMap::LocalTrackingMap(mapping::TsdfVolume* volume, mapping::KeyframeStore* keyframes,
                                   double max_depth_m)
    : volume_(volume), keyframes_(keyframes), max_depth_m_(max_depth_m) {}

StatusOr<std::vector<mapping::ViewVotes>> LocalTrackingMap::visibleViews(
    const mapping::VisibleViewsQuery& query) {
  return mapping::visibleViews(*volume_, query);
}

std::optional<mapping::Keyframe> LocalTrackingMap::keyframe(mapping::ViewId id) {
  return keyframes_->get(id);
}

Status fuseRigDepth(mapping::TsdfVolume& volume, const RigDepth& d, mapping::ViewId view,
                    double max_depth_m, const Eigen::Isometry3d* T_W_Cr) {
  if (d.depth_m.empty()) return Status::ok();
  if (d.depth_m.type() != CV_32FC1 || !d.depth_m.isContinuous()) {
    return Status::invalidArgument("depth_m", "must be a continuous CV_32FC1 image");
  }
  mapping::DepthImageView image;
  image.depth_m = d.depth_m.ptr<float>();
  image.width_px = d.depth_m.cols;
  image.height_px = d.depth_m.rows;
  mapping::DepthIntegrationOptions o;
  o.view_id = view;
  o.max_depth_m = max_depth_m;
  // 002 Sect. III: measurements weighted by their stereo depth noise.
  o.weights.kind = mapping::WeightModel::Kind::kStereoNoise;
  o.weights.focal_px = d.focal_px;
  o.weights.baseline_m = d.baseline_m;
  o.weights.sigma_disparity_px = d.sigma_disparity_px;
  const Eigen::Isometry3d& pose = T_W_Cr ? *T_W_Cr : d.T_W_Cr;
  auto changed = mapping::integrateDepth(volume, image, d.intrinsics, pose, o);
  if (!changed) return changed.status();
  if (d.depth_full_resolution_m.empty()) return Status::ok();
  // The far band's full-resolution pixels: disjoint from depth_m's, so one more projective pass
  // with their own noise is the per-pixel weight of a single pass (each voxel reads one pixel).
  if (d.depth_full_resolution_m.type() != CV_32FC1 || !d.depth_full_resolution_m.isContinuous() ||
      d.depth_full_resolution_m.size() != d.depth_m.size()) {
    return Status::invalidArgument("depth_full_resolution_m",
                                   "must be a continuous CV_32FC1 image of depth_m's size");
  }
  image.depth_m = d.depth_full_resolution_m.ptr<float>();
  o.weights.sigma_disparity_px = d.sigma_disparity_full_resolution_px;
  changed = mapping::integrateDepth(volume, image, d.intrinsics, pose, o);
  return changed ? Status::ok() : changed.status();
}

StatusOr<mapping::MesherConfig> fusedMapMesherConfig(double max_sigma_m) {
  if (!(max_sigma_m > 0) || !std::isfinite(max_sigma_m)) {
    return Status::invalidArgument("max_sigma_m", "must be positive and finite");
  }
  mapping::MesherConfig c;
  // fuseRigDepth leaves the weight model's reference sigma at its default.
  const double sigma_ref_m = mapping::WeightModel{}.sigma_ref_m;
  c.min_weight = static_cast<float>((sigma_ref_m / max_sigma_m) * (sigma_ref_m / max_sigma_m));
  return c;
}

Status LocalTrackingMap::fuse(const TrackedFrame& frame) {
  if (frame.state == TrackingState::kLost) {
    return Status(StatusCode::kFailedPrecondition, "lost frames are not fused", "state");
  }
  for (std::size_t k = 0; k < frame.depth.size(); ++k) {
    Status s = fuseRigDepth(*volume_, frame.depth[k], frame.view, max_depth_m_);
    if (!s) {
      return Status(s.code(), s.message(), "depth[" + std::to_string(k) + "]." + s.field());
    }
  }
  if (frame.keyframe) return keyframes_->add(*frame.keyframe);
  return Status::ok();
}

// ----- Reference selection ----------------------------------------------------------------

StatusOr<std::optional<mapping::ViewId>> selectReferenceView(
    TrackingMap& map, const std::vector<mapping::VisibleViewsQuery>& queries,
    const Eigen::Isometry3d& T_W_B_predicted, const ReferenceSelectionOptions& options,
    const std::vector<mapping::ViewId>& exclude) {
  // 002 Sect. IV-A: "Recorded in each occupied voxel is the list of views which have contributed
  // to the voxel's occupancy count; the contributing view with pose closest to the current pose
  // is the best candidate for use as a reference." Votes of all rigs are summed (the body's
  // combined field of view).
  std::map<mapping::ViewId, std::size_t> votes;
  for (const auto& q : queries) {
    auto v = map.visibleViews(q);
    if (!v) return v.status();
    for (const auto& vv : *v) votes[vv.view] += vv.voxels;
  }
  std::optional<mapping::ViewId> best;
  double best_distance = 0;
  for (const auto& [id, n] : votes) {
    if (n < options.min_votes || id == mapping::kNoView) continue;
    if (std::find(exclude.begin(), exclude.end(), id) != exclude.end()) continue;
    const auto kf = map.keyframe(id);
    if (!kf) continue;
    const double d =
        mapping::poseDistance(kf->T_W_S, T_W_B_predicted, options.rotation_weight_m_per_rad);
    if (!best || d < best_distance) {  // ascending ids: ties keep the older view
      best = id;
      best_distance = d;
    }
  }
  return best;
}

// ----- Mahalanobis pose refinement ----------------------------------------------------------

namespace {
// sum_i r_i^T C_y,i^-1 r_i over the inliers at T_A_B, r_i = a_i - T b_i and C_y,i = C_a,i +
// R C_b,i R^T (chi-square with 3 n - 6 dof when the covariances are right); points whose C_y is
// singular are left out.
double inlierResidualChi2(const PointList3d& points_a, const PointList3d& points_b,
                          const PointCovList3d& cov_a, const PointCovList3d& cov_b,
                          const Eigen::Isometry3d& T, const std::vector<bool>& inliers) {
  double chi2 = 0;
  for (std::size_t i = 0; i < points_a.size(); ++i) {
    if (!inliers[i]) continue;
    const Eigen::Vector3d r = points_a[i] - T * points_b[i];
    const Eigen::Matrix3d Cy = cov_a[i] + T.linear() * cov_b[i] * T.linear().transpose();
    const double d2 = r.dot(Cy.ldlt().solve(r));
    if (std::isfinite(d2)) chi2 += d2;
  }
  return chi2;
}
}  // namespace

StatusOr<PoseRefinement> refinePoseMahalanobis(
    const PointList3d& points_a, const PointList3d& points_b, const PointCovList3d& cov_a,
    const PointCovList3d& cov_b, const Eigen::Isometry3d& T_init, std::vector<bool> inliers,
    double mahalanobis_threshold_sq, int rounds) {
  const std::size_t n = points_a.size();
  if (points_b.size() != n)
    return Status::invalidArgument("points_b", "size differs from points_a");
  if (cov_a.size() != n) return Status::invalidArgument("cov_a", "one per point");
  if (cov_b.size() != n) return Status::invalidArgument("cov_b", "one per point");
  if (inliers.empty()) inliers.assign(n, true);
  if (inliers.size() != n) return Status::invalidArgument("inliers", "one per point (or empty)");
  if (!finitePose(T_init)) return Status::invalidArgument("T_init", "not finite");
  if (!(mahalanobis_threshold_sq > 0)) {
    return Status::invalidArgument("mahalanobis_threshold_sq", "must be positive");
  }
  // Residuals r_i = a_i - (R b_i + t) with M_i = d r_i / d xi = [-I, [R b_i]x] for the left
  // perturbation of absolute_orientation.hpp; weights C_y,i^-1 = (C_a,i + R C_b,i R^T)^-1.
  const auto normal = [&](const Eigen::Isometry3d& T, const std::vector<bool>& use, Vector6d* g,
                          std::size_t* used) {
    PoseCovariance6d H = PoseCovariance6d::Zero();
    if (g) g->setZero();
    *used = 0;
    for (std::size_t i = 0; i < n; ++i) {
      if (!use[i]) continue;
      const Eigen::Vector3d Rb = T.linear() * points_b[i];
      const Eigen::Vector3d r = points_a[i] - (Rb + T.translation());
      const Eigen::Matrix3d Cy = cov_a[i] + T.linear() * cov_b[i] * T.linear().transpose();
      const Eigen::Matrix3d W = Cy.inverse();
      if (!W.allFinite()) continue;
      Eigen::Matrix<double, 3, 6> M;
      M.leftCols<3>() = -Eigen::Matrix3d::Identity();
      M.rightCols<3>() = skew(Rb);
      H += M.transpose() * W * M;
      if (g) *g += M.transpose() * W * r;
      ++*used;
    }
    return H;
  };
  Eigen::Isometry3d T = T_init;
  std::size_t used = 0;
  for (int round = 0; round < std::max(1, rounds); ++round) {
    for (int it = 0; it < 10; ++it) {
      Vector6d g;
      const PoseCovariance6d H = normal(T, inliers, &g, &used);
      if (used < 3) return Status::invalidArgument("inliers", "fewer than 3 usable points");
      const Vector6d xi = -H.ldlt().solve(g);
      if (!xi.allFinite()) return Status::invalidArgument("points_b", "degenerate point set");
      T = perturbPose(T, xi);
      if (xi.norm() < 1e-12) break;
    }
    // Re-test every point with the refined pose (chi-square, 3 dof).
    std::vector<bool> next(n, false);
    for (std::size_t i = 0; i < n; ++i) {
      const Eigen::Vector3d r = points_a[i] - T * points_b[i];
      const Eigen::Matrix3d Cy = cov_a[i] + T.linear() * cov_b[i] * T.linear().transpose();
      next[i] = r.dot(Cy.ldlt().solve(r)) <= mahalanobis_threshold_sq;
    }
    if (std::count(next.begin(), next.end(), true) < 3 || next == inliers) break;
    inliers = std::move(next);
  }
  PoseRefinement out;
  const PoseCovariance6d H = normal(T, inliers, nullptr, &used);
  if (used < 3) return Status::invalidArgument("inliers", "fewer than 3 usable points");
  // C_d = H^-1: 002 Eq. (5) with the weighted pseudo-inverse M+ = H^-1 M^T C_y^-1, since
  // M+ C_y M+^T = H^-1 (M^T C_y^-1 M) H^-1 = H^-1.
  out.covariance = symmetrised(H.inverse());
  if (!out.covariance.allFinite())
    return Status::invalidArgument("points_b", "degenerate point set");
  out.T_A_B = T;
  out.num_inliers = static_cast<std::size_t>(std::count(inliers.begin(), inliers.end(), true));
  out.residual_chi2 = inlierResidualChi2(points_a, points_b, cov_a, cov_b, T, inliers);
  out.inliers = std::move(inliers);
  return out;
}

// ----- Disparity-offset self-calibration ----------------------------------------------------

void applyDisparityOffset(const Eigen::Isometry3d& T_B_Cr, double fb_px_m, double delta_px,
                          Eigen::Vector3d* p_B, Eigen::Matrix3d* cov_B) {
  if (delta_px == 0 || !(fb_px_m > 0)) return;
  // d + doffs = f b / Z, so Z' = f b / (f b / Z + delta) = Z / (1 + delta Z / (f b)); the
  // whole ray scales alike (X = (x - cx) Z / f). In B: p' = s p + (1 - s) t_B_Cr.
  const double z = (T_B_Cr.inverse() * *p_B).z();
  const double den = 1.0 + delta_px * z / fb_px_m;
  if (!(den > 0)) return;  // beyond infinity: left as it is (the horopter never gets there)
  const double s = 1.0 / den;
  *p_B = s * *p_B + (1.0 - s) * T_B_Cr.translation();
  if (cov_B) *cov_B *= s * s;
}

StatusOr<DisparityOffsetObservation> disparityOffsetObservation(
    const PointList3d& points_a, const PointList3d& points_b, const PointCovList3d& cov_a,
    const PointCovList3d& cov_b, const std::vector<std::uint32_t>& rig_a,
    const std::vector<std::uint32_t>& rig_b, const std::vector<Eigen::Isometry3d>& T_B_Cr,
    const std::vector<double>& fb_px_m, const Eigen::Isometry3d& T_A_B,
    const std::vector<bool>& inliers) {
  const std::size_t n = points_a.size();
  if (points_b.size() != n)
    return Status::invalidArgument("points_b", "size differs from points_a");
  if (cov_a.size() != n) return Status::invalidArgument("cov_a", "one per point");
  if (cov_b.size() != n) return Status::invalidArgument("cov_b", "one per point");
  if (rig_a.size() != n) return Status::invalidArgument("rig_a", "one per point");
  if (rig_b.size() != n) return Status::invalidArgument("rig_b", "one per point");
  if (!inliers.empty() && inliers.size() != n) {
    return Status::invalidArgument("inliers", "one per point (or empty)");
  }
  if (T_B_Cr.empty()) return Status::invalidArgument("T_B_Cr", "at least one rig");
  if (fb_px_m.size() != T_B_Cr.size()) return Status::invalidArgument("fb_px_m", "one per rig");
  for (double fb : fb_px_m) {
    if (!(fb > 0)) return Status::invalidArgument("fb_px_m", "must be positive");
  }
  if (!finitePose(T_A_B)) return Status::invalidArgument("T_A_B", "not finite");
  const auto R = static_cast<Eigen::Index>(T_B_Cr.size());
  for (std::size_t i = 0; i < n; ++i) {
    if (rig_a[i] >= T_B_Cr.size()) return Status::invalidArgument("rig_a", "rig out of range");
    if (rig_b[i] >= T_B_Cr.size()) return Status::invalidArgument("rig_b", "rig out of range");
  }
  // r_i = a_i - (R b_i + t); d r / d xi = M_i = [-I, [R b_i]x] (refinePoseMahalanobis); a
  // point of rig k at Cr depth z moves by d p / d delta = -(p - t_B_Cr) z / (f b) (first order
  // of applyDisparityOffset, exact at the linearisation point), so d r / d delta_a = that of
  // a_i and d r / d delta_b = -R (that of b_i).
  PoseCovariance6d Hxx = PoseCovariance6d::Zero();
  Eigen::MatrixXd Hxd = Eigen::MatrixXd::Zero(6, R);
  Eigen::MatrixXd Hdd = Eigen::MatrixXd::Zero(R, R);
  Vector6d gx = Vector6d::Zero();
  Eigen::VectorXd gd = Eigen::VectorXd::Zero(R);
  const Eigen::Matrix3d& Rot = T_A_B.linear();
  std::size_t used = 0;
  for (std::size_t i = 0; i < n; ++i) {
    if (!inliers.empty() && !inliers[i]) continue;
    const Eigen::Vector3d Rb = Rot * points_b[i];
    const Eigen::Vector3d r = points_a[i] - (Rb + T_A_B.translation());
    const Eigen::Matrix3d W = (cov_a[i] + Rot * cov_b[i] * Rot.transpose()).inverse();
    if (!W.allFinite() || !r.allFinite()) continue;
    Eigen::Matrix<double, 3, 6> M;
    M.leftCols<3>() = -Eigen::Matrix3d::Identity();
    M.rightCols<3>() = skew(Rb);
    // The two offset columns (rig a's and rig b's; they add when both are one rig), kept in
    // fixed-size vectors and scattered by hand.
    const std::size_t ra = rig_a[i], rb = rig_b[i];
    const Eigen::Isometry3d& Ta = T_B_Cr[ra];
    const Eigen::Isometry3d& Tb = T_B_Cr[rb];
    const Eigen::Vector3d da =
        -(points_a[i] - Ta.translation()) * ((Ta.inverse() * points_a[i]).z() / fb_px_m[ra]);
    const Eigen::Vector3d db =
        Rot * (points_b[i] - Tb.translation()) * ((Tb.inverse() * points_b[i]).z() / fb_px_m[rb]);
    const Eigen::Vector3d Wda = W * da, Wdb = W * db;
    const Vector6d MWda = M.transpose() * Wda, MWdb = M.transpose() * Wdb;
    const auto ia = static_cast<Eigen::Index>(ra), ib = static_cast<Eigen::Index>(rb);
    for (Eigen::Index j = 0; j < 6; ++j) {
      Hxd(j, ia) += MWda(j);
      Hxd(j, ib) += MWdb(j);
    }
    Hdd(ia, ia) += da.dot(Wda);
    Hdd(ib, ib) += db.dot(Wdb);
    Hdd(ia, ib) += da.dot(Wdb);
    Hdd(ib, ia) += db.dot(Wda);
    Hxx += M.transpose() * W * M;
    gx += M.transpose() * W * r;
    gd(ia) += Wda.dot(r);
    gd(ib) += Wdb.dot(r);
    ++used;
  }
  if (used < 3) return Status::invalidArgument("inliers", "fewer than 3 usable points");
  const Eigen::LDLT<PoseCovariance6d> ldlt(Hxx);
  if (ldlt.info() != Eigen::Success)
    return Status::invalidArgument("points_b", "degenerate point set");
  const Eigen::MatrixXd HxxInvHxd = ldlt.solve(Hxd);
  const Vector6d HxxInvGx = ldlt.solve(gx);
  DisparityOffsetObservation out;
  out.information = Hdd - Hxd.transpose() * HxxInvHxd;
  out.information = 0.5 * (out.information + out.information.transpose());
  out.gradient = gd - Hxd.transpose() * HxxInvGx;
  if (!out.information.allFinite() || !out.gradient.allFinite())
    return Status::invalidArgument("points_b", "degenerate point set");
  return out;
}

DisparityOffsetFilter::DisparityOffsetFilter(const std::vector<double>& prior_sigma_px) {
  const auto R = static_cast<Eigen::Index>(prior_sigma_px.size());
  information_ = Eigen::MatrixXd::Zero(R, R);
  eta_ = Eigen::VectorXd::Zero(R);
  for (Eigen::Index r = 0; r < R; ++r) {
    const double s = prior_sigma_px[static_cast<std::size_t>(r)];
    // A zero prior sigma pins the offset at 0 (a huge information); an infinite one is flat.
    information_(r, r) = s > 0 ? 1.0 / (s * s) : 1e12;
  }
  pending_information_ = Eigen::MatrixXd::Zero(R, R);
  pending_eta_ = Eigen::VectorXd::Zero(R);
}

void DisparityOffsetFilter::observe(std::uint64_t key,
                                    const DisparityOffsetObservation& observation,
                                    const Eigen::VectorXd& linearisation_px) {
  const Eigen::Index R = information_.rows();
  if (observation.information.rows() != R || observation.information.cols() != R ||
      observation.gradient.size() != R || linearisation_px.size() != R)
    return;
  if (have_pending_ && key != pending_key_) {
    information_ += pending_information_;
    eta_ += pending_eta_;
    ++committed_;
  }
  // The observation of the offsets: z = lin - I^-1 g with information I, i.e. I z = I lin - g.
  pending_information_ = observation.information;
  pending_eta_ = observation.information * linearisation_px - observation.gradient;
  pending_key_ = key;
  have_pending_ = true;
}

Eigen::VectorXd DisparityOffsetFilter::estimate() const {
  if (information_.rows() == 0) return Eigen::VectorXd();
  const Eigen::MatrixXd I =
      have_pending_ ? Eigen::MatrixXd(information_ + pending_information_) : information_;
  const Eigen::VectorXd e = have_pending_ ? Eigen::VectorXd(eta_ + pending_eta_) : eta_;
  return I.ldlt().solve(e);
}

Eigen::MatrixXd DisparityOffsetFilter::covariance() const {
  const Eigen::Index R = information_.rows();
  if (R == 0) return Eigen::MatrixXd();
  const Eigen::MatrixXd I =
      have_pending_ ? Eigen::MatrixXd(information_ + pending_information_) : information_;
  return I.ldlt().solve(Eigen::MatrixXd::Identity(R, R));
}

// ----- The tracker ------------------------------------------------------------------------

namespace {

struct RigState {
  StereoRectifier rectifier;
  Eigen::Isometry3d T_B_Cr = Eigen::Isometry3d::Identity();
  StereoGeometry geometry;
  mapping::PinholeIntrinsics intrinsics;
  cv::Mat left_rect, right_rect;  // reused between frames
  cv::Mat left_f32;               // left_rect as float, for the correlation (reused)
  StereoMatchingOptions stereo;   // config.stereo with this rig's horopter
  // config.full_resolution_far_depth_m's band for this rig; nullopt when off.
  std::optional<FarBandOptions> far_band;
};

struct RigFrame {
  DisparityResult disparity;
  RigFeatures features;
  cv::Mat depth_m;
  cv::Mat depth_full_resolution_m;  // empty unless the rig has a far band
  Status status;
};

// The id under which the last lost frame serves as a reference: it is never fused, so it has
// no view id in the map (see VisualOdometryImpl::coast_).
constexpr mapping::ViewId kCoastedView = std::numeric_limits<mapping::ViewId>::max();

struct Registration {
  bool ok = false;
  mapping::ViewId reference = mapping::kNoView;
  Eigen::Isometry3d T_W_Br = Eigen::Isometry3d::Identity();
  PoseCovariance6d C_W_Br = PoseCovariance6d::Zero();
  Eigen::Isometry3d T_Br_B = Eigen::Isometry3d::Identity();
  PoseCovariance6d C_Br_B = PoseCovariance6d::Zero();
  std::size_t matched = 0, inliers = 0;
  double ratio = 0;
  double scale_variance = 0;  // from the calibration's disparity offset (see the config)
  // The registration's a posteriori variance factor sigma_0^2 (1 when not estimated) and the
  // reference's reported chain covariance (see VisualOdometryConfig::a_posteriori_variance).
  double variance_factor = 1;
  PoseCovariance6d C_W_Br_reported = PoseCovariance6d::Zero();
  MatchStatistics stats;
  std::vector<std::size_t> inliers_per_rig;
  // What it says about the rigs' disparity offsets (config estimate_disparity_offset), with
  // the offsets its points were computed with.
  std::optional<DisparityOffsetObservation> offset_observation;
  Eigen::VectorXd offset_linearisation;
};

class VisualOdometryImpl final : public VisualOdometry {
 public:
  VisualOdometryImpl(VisualOdometryConfig config, TrackingMap* map, std::vector<RigState> rigs)
      : config_(std::move(config)), map_(map), rigs_(std::move(rigs)) {
    config_.features.max_depth_m = config_.max_depth_m;
    config_.matching.max_depth_m = config_.max_depth_m;
    next_view_ = config_.first_view_id;
    up_W_ = config_.up_W.normalized();
    for (const RigState& rs : rigs_) T_B_Cr_.push_back(rs.T_B_Cr);
    // The offsets' prior: the calibration's 1-sigma per rig (principal points and the rig's
    // yaw, see the config).
    for (const RigState& rs : rigs_) {
      const double f_sigma_yaw = rs.geometry.fx_px * config_.sigma_stereo_yaw_rad;
      offset_prior_sigma_.push_back(
          std::sqrt(config_.sigma_disparity_offset_px * config_.sigma_disparity_offset_px +
                    f_sigma_yaw * f_sigma_yaw));
      fb_.push_back(rs.geometry.fx_px * rs.geometry.baseline_m);
    }
    offset_applied_.assign(rigs_.size(), 0.0);
    offset_active_.assign(rigs_.size(), false);
    if (config_.estimate_disparity_offset) {
      offset_filter_ = DisparityOffsetFilter(offset_prior_sigma_);
      drift_.disparity_offset_px.assign(rigs_.size(), 0.0);
      drift_.disparity_offset_sigma_px = offset_prior_sigma_;
      drift_.disparity_offset_applied_px.assign(rigs_.size(), 0.0);
    }
  }

  StatusOr<TrackedFrame> process(const StereoFrameSet& frames) override;
  const DriftStatistics& drift() const override { return drift_; }
  void setGroundTruth(const Eigen::Isometry3d& T_W_B_true) override;

 private:
  Status checkInput(const StereoFrameSet& frames) const;
  StatusOr<std::vector<RigFrame>> perRig(const StereoFrameSet& frames);
  // Matches `reference`'s features and estimates T_Br_B; `ok` false when it fails the
  // acceptance rules (the counts are filled in regardless).
  Registration registerTo(mapping::ViewId reference, const std::vector<RigFrame>& rig_frames,
                          const Eigen::Isometry3d& T_W_B_pred, const PoseCovariance6d& C_W_B_pred,
                          const Eigen::Isometry3d& T_step, const PoseCovariance6d& C_step);
  const FrameFeatures* referenceFeatures(mapping::ViewId id, mapping::Keyframe* keyframe);

  VisualOdometryConfig config_;
  TrackingMap* map_;
  std::vector<RigState> rigs_;
  std::vector<Eigen::Isometry3d> T_B_Cr_;

  // Tracker state.
  bool started_ = false;
  std::int64_t last_stamp_ns_ = 0;
  std::uint64_t frame_index_ = 0;
  mapping::ViewId next_view_ = 1;
  mapping::ViewId last_view_ = mapping::kNoView;  // the most recent fused view
  Eigen::Isometry3d T_W_B_ = Eigen::Isometry3d::Identity();
  PoseCovariance6d C_W_B_ = PoseCovariance6d::Zero();
  // Constant-velocity model: the last measured step T_Bprev_B over last_dt_s_, its
  // uncertainty, and an innovation-based estimate of how far the model is off (adaptive).
  bool have_velocity_ = false;
  Eigen::Isometry3d step_ = Eigen::Isometry3d::Identity();
  double step_dt_s_ = 0;
  PoseCovariance6d C_velocity_ = PoseCovariance6d::Zero();
  // The same from the registration's a posteriori covariance: what a lost frame's prediction
  // adds to the reported chain (the coasted poses' share of the reported covariance).
  PoseCovariance6d C_velocity_reported_ = PoseCovariance6d::Zero();
  PoseCovariance6d C_innovation_ = PoseCovariance6d::Zero();
  // Current reference: its id and the last frame's pose relative to it.
  mapping::ViewId reference_ = mapping::kNoView;
  bool switch_reference_ = false;
  Eigen::Isometry3d T_Br_Blast_ = Eigen::Isometry3d::Identity();
  PoseCovariance6d C_Br_Blast_ = PoseCovariance6d::Zero();
  // The chain covariance (002 Eq. (7), without the scale term) of this run's views, over the
  // links' a priori Eq. (5) covariances: what the search windows, the motion model and
  // re-anchoring use. reported_chain_ is the same chain over the links' a posteriori
  // covariances (config a_posteriori_variance), what TrackedFrame::covariance reports;
  // C_W_B_reported_ / coast_reported_ the last frame's and the coasted frame's.
  std::unordered_map<mapping::ViewId, PoseCovariance6d> chain_covariance_;
  std::unordered_map<mapping::ViewId, PoseCovariance6d> reported_chain_;
  PoseCovariance6d C_W_B_reported_ = PoseCovariance6d::Zero();
  PoseCovariance6d coast_reported_ = PoseCovariance6d::Zero();
  // This run's fused views (id, body pose, translation trace of the chain covariance), in
  // order: the cheap test whether re-anchoring (config reanchor_distance_m) can find anything
  // before the view bank is asked.
  struct RunView {
    mapping::ViewId id = mapping::kNoView;
    Eigen::Isometry3d T_W_B = Eigen::Isometry3d::Identity();
    double trace = 0;
  };
  std::vector<RunView> run_views_;
  // The view bank's candidate for re-anchoring (see the config), nullopt when none.
  StatusOr<std::optional<mapping::ViewId>> reanchorCandidate(
      const std::vector<mapping::VisibleViewsQuery>& queries, const Eigen::Isometry3d& T_W_B_pred);
  double chainTrace(mapping::ViewId id) const {
    const auto it = chain_covariance_.find(id);
    return it == chain_covariance_.end() ? std::numeric_limits<double>::infinity()
                                         : it->second.topLeftCorner<3, 3>().trace();
  }
  double scale_variance_sum_ = 0;
  std::size_t scale_variance_n_ = 0;
  // Disparity-offset self-calibration (config estimate_disparity_offset): per rig the prior
  // 1-sigma, f b, the offset applied to depth, whether the estimate is applied (its sigma
  // reached the threshold once), and the filter.
  std::vector<double> offset_prior_sigma_;
  std::vector<double> fb_;
  std::vector<double> offset_applied_;
  std::vector<bool> offset_active_;
  DisparityOffsetFilter offset_filter_;
  // The 1-sigma of rig r's remaining offset error: the prior's until the estimate is applied,
  // then the estimate's own and its distance from the applied offset.
  double offsetSigma(std::size_t r) const {
    if (!config_.estimate_disparity_offset || !offset_active_[r]) return offset_prior_sigma_[r];
    const Eigen::VectorXd e = offset_filter_.estimate();
    const Eigen::MatrixXd P = offset_filter_.covariance();
    const auto i = static_cast<Eigen::Index>(r);
    const double gap = e(i) - offset_applied_[r];
    const double sigma = std::sqrt(std::max(0.0, P(i, i)) + gap * gap);
    // Never below the floor the runs support, never above the prior (see the config).
    return std::min(offset_prior_sigma_[r], std::max(sigma, config_.disparity_offset_min_sigma_px));
  }
  // Cache of the deserialised reference features.
  mapping::ViewId cached_id_ = mapping::kNoView;
  mapping::Keyframe cached_keyframe_;
  FrameFeatures cached_features_;
  // The last lost frame, kept in memory as a reference of last resort (kCoastedView): its
  // features at the pose the motion model gave it, with that prediction's grown covariance.
  // Without it a lost frame adds nothing to match against, every later frame is predicted
  // further from the last fused view, and tracking never comes back. Not fused: its pose is
  // not measured. Cleared when a frame is tracked.
  bool have_coast_ = false;
  mapping::Keyframe coast_keyframe_;
  FrameFeatures coast_features_;

  DriftStatistics drift_;
  Eigen::Vector3d up_W_ = Eigen::Vector3d::UnitZ();
  double inlier_ratio_sum_ = 0;
  std::optional<Eigen::Vector3d> last_true_position_;
  double true_distance_m_ = 0;
};

Status VisualOdometryImpl::checkInput(const StereoFrameSet& frames) const {
  if (frames.left.size() != rigs_.size()) {
    return Status::invalidArgument(
        "left", "one image per rig expected (" + std::to_string(rigs_.size()) + ")");
  }
  if (frames.right.size() != rigs_.size()) {
    return Status::invalidArgument(
        "right", "one image per rig expected (" + std::to_string(rigs_.size()) + ")");
  }
  for (std::size_t k = 0; k < rigs_.size(); ++k) {
    const StereoRig& rig = config_.rigs[k].rig;
    for (const auto& [side, img, cam] : {std::tuple{"left", &frames.left[k], &rig.left},
                                         std::tuple{"right", &frames.right[k], &rig.right}}) {
      if (img->empty() || img->type() != CV_8UC1 || img->cols != cam->width_px ||
          img->rows != cam->height_px) {
        return Status::invalidArgument(std::string(side) + "[" + std::to_string(k) + "]",
                                       "must be CV_8UC1 of " + std::to_string(cam->width_px) + "x" +
                                           std::to_string(cam->height_px));
      }
    }
  }
  if (started_ && frames.stamp_ns <= last_stamp_ns_) {
    return Status::invalidArgument("stamp_ns", "must increase");
  }
  return Status::ok();
}

StatusOr<std::vector<RigFrame>> VisualOdometryImpl::perRig(const StereoFrameSet& frames) {
  std::vector<RigFrame> out(rigs_.size());
  // One task per rig: rectification (precomputed maps), disparity, features, depth.
  tbb::parallel_for(std::size_t{0}, rigs_.size(), [&](std::size_t k) {
    RigState& rs = rigs_[k];
    RigFrame& rf = out[k];
    if (auto s =
            rs.rectifier.rectify(frames.left[k], frames.right[k], &rs.left_rect, &rs.right_rect);
        !s) {
      rf.status = s;
      return;
    }
    auto disp = computeDisparity(rs.left_rect, rs.right_rect, rs.stereo);
    if (!disp) {
      rf.status = disp.status();
      return;
    }
    rf.disparity = std::move(*disp);
    rs.left_rect.convertTo(rs.left_f32, CV_32F);
    auto feats = detectFeatures(rs.left_rect, rf.disparity, rs.geometry, config_.noise,
                                config_.features, static_cast<std::uint32_t>(k), &rs.right_rect);
    if (!feats) {
      rf.status = feats.status();
      return;
    }
    rf.features = std::move(*feats);
    // The far band at full resolution (config full_resolution_far_depth_m): for the map only,
    // so the features above keep the coarse map.
    std::optional<DisparityResult> far;
    if (rs.far_band) {
      auto fd = computeFarBandDisparity(rs.left_rect, rs.right_rect, rf.disparity, rs.stereo,
                                        *rs.far_band);
      if (!fd) {
        rf.status = fd.status();
        return;
      }
      far = std::move(*fd);
    }
    // Depth of the measured pixels only (filled disparities are not measurements).
    const StereoGeometry& g = rs.geometry;
    const cv::Size size = rf.disparity.disparity_px.size();
    rf.depth_m.create(size, CV_32FC1);
    if (far) rf.depth_full_resolution_m.create(size, CV_32FC1);
    const float fb = static_cast<float>(g.fx_px * g.baseline_m);
    // The disparity offset as calibrated plus the self-calibrated correction (see the config).
    const float doffs = static_cast<float>(g.doffs_px + offset_applied_[k]);
    // Fused depth: up to max_depth_m and only where the dense map's 1-sigma depth noise,
    // z^2 s_d / (f b), stays within max_fused_sigma_m (s_d at the map's own resolution).
    const auto maxDepth = [&](double sigma_d) {
      return static_cast<float>(
          std::min(config_.max_depth_m,
                   std::sqrt(config_.max_fused_sigma_m * g.fx_px * g.baseline_m / sigma_d)));
    };
    const float max_depth = maxDepth(config_.noise.sigma_disparity_px * config_.stereo.downsample);
    const float max_depth_full = maxDepth(config_.noise.sigma_disparity_px);
    constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();
    for (int y = 0; y < size.height; ++y) {
      const float* d = rf.disparity.disparity_px.ptr<float>(y);
      const std::uint8_t* f = rf.disparity.flags.ptr<std::uint8_t>(y);
      const float* d_far = far ? far->disparity_px.ptr<float>(y) : nullptr;
      const std::uint8_t* f_far = far ? far->flags.ptr<std::uint8_t>(y) : nullptr;
      float* z = rf.depth_m.ptr<float>(y);
      float* z_far = far ? rf.depth_full_resolution_m.ptr<float>(y) : nullptr;
      for (int x = 0; x < size.width; ++x) {
        z[x] = kNaN;
        if (z_far != nullptr) {
          z_far[x] = kNaN;
          if (f_far[x] == kDisparityMeasured) {
            // The full-resolution value replaces the coarse one (never both: one measurement).
            if (d_far[x] + doffs > 0) {
              const float depth = fb / (d_far[x] + doffs);
              if (depth <= max_depth_full) z_far[x] = depth;
            }
            continue;
          }
        }
        if (f[x] == kDisparityMeasured && d[x] + doffs > 0) {
          const float depth = fb / (d[x] + doffs);
          if (depth <= max_depth) z[x] = depth;
        }
      }
    }
  });
  for (std::size_t k = 0; k < out.size(); ++k) {
    if (!out[k].status) {
      return Status(out[k].status.code(),
                    "rig " + std::to_string(k) + ": " + out[k].status.message(),
                    out[k].status.field());
    }
  }
  return out;
}

StatusOr<std::optional<mapping::ViewId>> VisualOdometryImpl::reanchorCandidate(
    const std::vector<mapping::VisibleViewsQuery>& queries, const Eigen::Isometry3d& T_W_B_pred) {
  const double w = config_.reference_selection.rotation_weight_m_per_rad;
  const double limit = config_.reanchor_covariance_ratio * chainTrace(reference_);
  // A reference of another run (a server map) has no chain covariance here: left alone.
  if (!std::isfinite(limit)) return std::optional<mapping::ViewId>{};
  // In memory first: is any view of this run near enough and less uncertain?
  bool any = false;
  for (const RunView& v : run_views_) {
    if (v.trace < limit &&
        mapping::poseDistance(v.T_W_B, T_W_B_pred, w) <= config_.reanchor_distance_m) {
      any = true;
      break;
    }
  }
  if (!any) return std::optional<mapping::ViewId>{};
  // 002 Sect. IV-A: the views recorded in the surface voxels the predicted cameras should see.
  std::map<mapping::ViewId, std::size_t> votes;
  for (const auto& q : queries) {
    auto v = map_->visibleViews(q);
    if (!v) return v.status();
    for (const auto& vv : *v) votes[vv.view] += vv.voxels;
  }
  std::optional<mapping::ViewId> best;
  double best_trace = limit;
  for (const auto& [id, n] : votes) {  // ascending ids: ties keep the older view
    if (n < config_.reference_selection.min_votes || id == mapping::kNoView || id == reference_)
      continue;
    const double t = chainTrace(id);
    if (!(t < best_trace)) continue;
    const auto kf = map_->keyframe(id);
    if (!kf || mapping::poseDistance(kf->T_W_S, T_W_B_pred, w) > config_.reanchor_distance_m)
      continue;
    best = id;
    best_trace = t;
  }
  return best;
}

const FrameFeatures* VisualOdometryImpl::referenceFeatures(mapping::ViewId id,
                                                           mapping::Keyframe* keyframe) {
  if (id == kCoastedView) {
    if (!have_coast_) return nullptr;
    *keyframe = coast_keyframe_;
    return &coast_features_;
  }
  if (id != cached_id_) {
    auto kf = map_->keyframe(id);
    if (!kf || !kf->payload) return nullptr;
    auto feats = deserializeFeatures(*kf->payload);
    if (!feats) return nullptr;  // a corrupt keyframe cannot be a reference
    cached_id_ = id;
    cached_keyframe_ = std::move(*kf);
    cached_features_ = std::move(*feats);
  }
  *keyframe = cached_keyframe_;
  return &cached_features_;
}

Registration VisualOdometryImpl::registerTo(mapping::ViewId reference,
                                            const std::vector<RigFrame>& rig_frames,
                                            const Eigen::Isometry3d& T_W_B_pred,
                                            const PoseCovariance6d& C_W_B_pred,
                                            const Eigen::Isometry3d& T_step,
                                            const PoseCovariance6d& C_step) {
  Registration reg;
  reg.reference = reference;
  mapping::Keyframe kf;
  const FrameFeatures* ref = referenceFeatures(reference, &kf);
  if (ref == nullptr) return reg;
  reg.T_W_Br = kf.T_W_S;
  const auto chain = chain_covariance_.find(reference);
  reg.C_W_Br = chain != chain_covariance_.end() ? chain->second : kf.covariance;
  const auto reported = reported_chain_.find(reference);
  reg.C_W_Br_reported = reference == kCoastedView           ? coast_reported_
                        : reported != reported_chain_.end() ? reported->second
                                                            : kf.covariance;
  const Eigen::Isometry3d T_Br_B_pred = kf.T_W_S.inverse() * T_W_B_pred;

  // The predicted pose relative to the reference and its covariance (in Br).
  PoseCovariance6d C_pred;
  if (reference == reference_ && !switch_reference_) {
    // Same reference as the last frame: chain the last relative pose with the motion step.
    C_pred = composePoseCovariance(T_Br_Blast_, C_Br_Blast_, T_step, C_step);
  } else if (reference == last_view_) {
    C_pred = C_step;
  } else {
    // Another view: invert 002 Eq. (7), C_W_B = J1 C_W_Br J1^T + Ad C_Br_B Ad^T, for C_Br_B
    // (clipped to PSD), with the step's covariance as a floor.
    const Eigen::Matrix3d R_W_Br = kf.T_W_S.linear();
    PoseCovariance6d J1 = PoseCovariance6d::Identity();
    J1.topRightCorner<3, 3>() = -skew(R_W_Br * T_Br_B_pred.translation());
    const PoseCovariance6d rest = clampPsd(C_W_B_pred - J1 * reg.C_W_Br * J1.transpose());
    C_pred = rotateCovariance(R_W_Br.transpose(), rest) + C_step;
  }

  std::vector<MatchTarget> targets(rigs_.size());
  for (std::size_t k = 0; k < rigs_.size(); ++k) {
    targets[k].rig = static_cast<std::uint32_t>(k);
    targets[k].image = &rigs_[k].left_rect;
    targets[k].right = &rigs_[k].right_rect;
    targets[k].image_f32 = &rigs_[k].left_f32;
    targets[k].disparity = &rig_frames[k].disparity;
    targets[k].geometry = rigs_[k].geometry;
    targets[k].T_B_Cr = rigs_[k].T_B_Cr;
  }
  MatchStatistics stats;
  auto matches = matchFeatures(*ref, T_B_Cr_, targets, T_Br_B_pred, C_pred, config_.noise,
                               config_.matching, &stats);
  if (!matches) return reg;
  // The self-calibrated disparity offsets (see the config): the reference's stored points and
  // the new frame's are raw (offset 0 relative to the calibration), both corrected alike here.
  if (config_.estimate_disparity_offset) {
    for (FeatureMatch& m : *matches) {
      if (m.ref_rig < rigs_.size()) {
        applyDisparityOffset(T_B_Cr_[m.ref_rig], fb_[m.ref_rig], offset_applied_[m.ref_rig],
                             &m.p_ref_B, &m.cov_ref_B);
      }
      if (m.new_rig < rigs_.size()) {
        applyDisparityOffset(T_B_Cr_[m.new_rig], fb_[m.new_rig], offset_applied_[m.new_rig],
                             &m.p_new_B, &m.cov_new_B);
      }
    }
  }
  reg.stats = stats;
  reg.matched = matches->size();
  if (matches->size() < std::max<std::size_t>(config_.min_inliers, 3)) return reg;

  // 002 Sect. IV-B: RANSAC over 3-point subsets with Horn's quaternion method; Mahalanobis
  // inlier test with both points' stereo covariances.
  PointList3d a, b;
  RansacOptions ro = config_.ransac;
  ro.cov_a.clear();
  ro.cov_b.clear();
  for (const FeatureMatch& m : *matches) {
    a.push_back(m.p_ref_B);
    b.push_back(m.p_new_B);
    ro.cov_a.push_back(m.cov_ref_B);
    ro.cov_b.push_back(m.cov_new_B);
  }
  ro.seed = config_.ransac.seed + frame_index_;
  auto rr = ransacAbsoluteOrientation(a, b, ro);
  if (!rr) return reg;
  Eigen::Isometry3d T = rr->T_A_B;
  std::vector<bool> inl = rr->inliers;

  PoseCovariance6d C;
  double residual_chi2 = 0;
  if (config_.mahalanobis_refinement) {
    auto refined =
        refinePoseMahalanobis(a, b, ro.cov_a, ro.cov_b, T, inl, ro.mahalanobis_threshold_sq);
    if (!refined) return reg;
    T = refined->T_A_B;
    inl = refined->inliers;
    C = refined->covariance;
    residual_chi2 = refined->residual_chi2;
  } else if (config_.a_posteriori_variance) {
    residual_chi2 = inlierResidualChi2(a, b, ro.cov_a, ro.cov_b, T, inl);
  }
  const std::size_t n_inliers = static_cast<std::size_t>(std::count(inl.begin(), inl.end(), true));
  reg.inliers = n_inliers;
  reg.ratio = static_cast<double>(n_inliers) / static_cast<double>(a.size());
  if (n_inliers < config_.min_inliers || reg.ratio < config_.min_inlier_ratio) return reg;
  if (!config_.mahalanobis_refinement) {
    PointList3d bi;
    PointCovList3d ca, cb;
    for (std::size_t i = 0; i < a.size(); ++i) {
      if (!inl[i]) continue;
      bi.push_back(b[i]);
      ca.push_back(ro.cov_a[i]);
      cb.push_back(ro.cov_b[i]);
    }
    auto pc = poseCovariance(T, bi, ca, cb);  // 002 Eq. (5)
    if (!pc) return reg;
    C = *pc;
  }
  if (!C.allFinite() || !T.matrix().allFinite()) return reg;
  // A posteriori variance factor of this registration (see the config): the inliers' squared
  // Mahalanobis residuals over 3 n - 6, corrected for the inlier gate's truncation.
  if (config_.a_posteriori_variance) {
    const double f =
        aPosterioriVarianceFactor(residual_chi2, n_inliers, ro.mahalanobis_threshold_sq);
    // Exact (noise-free) points give 0: the a priori covariance stays (never a zero link).
    if (f > 0 && std::isfinite(f)) reg.variance_factor = f;
  }
  // Scale uncertainty from the rigs' disparity offset errors: dZ/Z = offset / (d + doffs)
  // = offset z / (f b) for a point at depth z; per rig the mean over its inliers, weighted by
  // the rig's share of the inliers (independent offsets of the rigs).
  {
    std::vector<double> sum(rigs_.size(), 0.0);
    std::vector<std::size_t> count(rigs_.size(), 0);
    for (std::size_t i = 0; i < matches->size(); ++i) {
      if (!inl[i]) continue;
      const FeatureMatch& m = (*matches)[i];
      const RigState& rs = rigs_[m.new_rig];
      const double z = (rs.T_B_Cr.inverse() * m.p_new_B).z();
      sum[m.new_rig] += z / (rs.geometry.fx_px * rs.geometry.baseline_m);
      ++count[m.new_rig];
    }
    reg.inliers_per_rig = count;
    double var = 0;
    for (std::size_t r = 0; r < rigs_.size(); ++r) {
      if (count[r] == 0) continue;
      const double w = static_cast<double>(count[r]) / static_cast<double>(n_inliers);
      // The prior's 1-sigma, or the self-calibration's residual one where it is applied.
      const double sigma_offset = offsetSigma(r);
      const double rel = sigma_offset * sum[r] / static_cast<double>(count[r]);
      var += w * w * rel * rel;
    }
    reg.scale_variance = var;
  }
  // What this registration says about the offsets (pose marginalised), at the offsets applied.
  if (config_.estimate_disparity_offset) {
    std::vector<std::uint32_t> rig_a, rig_b;
    bool rigs_known = true;
    for (const FeatureMatch& m : *matches) {
      rig_a.push_back(m.ref_rig);
      rig_b.push_back(m.new_rig);
      rigs_known = rigs_known && m.ref_rig < rigs_.size() && m.new_rig < rigs_.size();
    }
    if (rigs_known) {
      auto obs =
          disparityOffsetObservation(a, b, ro.cov_a, ro.cov_b, rig_a, rig_b, T_B_Cr_, fb_, T, inl);
      if (obs) {
        reg.offset_observation = std::move(*obs);
        reg.offset_linearisation = Eigen::Map<const Eigen::VectorXd>(
            offset_applied_.data(), static_cast<Eigen::Index>(offset_applied_.size()));
      }
    }
  }
  reg.T_Br_B = T;
  reg.C_Br_B = symmetrised(C);
  reg.ok = true;
  return reg;
}

StatusOr<TrackedFrame> VisualOdometryImpl::process(const StereoFrameSet& frames) {
  if (auto s = checkInput(frames); !s) return s;
  auto rig_frames_or = perRig(frames);
  if (!rig_frames_or) return rig_frames_or.status();
  std::vector<RigFrame>& rig_frames = *rig_frames_or;

  TrackedFrame out;
  out.stamp_ns = frames.stamp_ns;

  // Motion model (constant velocity).
  const double dt = started_ ? 1e-9 * static_cast<double>(frames.stamp_ns - last_stamp_ns_) : 0;
  Eigen::Isometry3d T_step = Eigen::Isometry3d::Identity();
  PoseCovariance6d C_step = PoseCovariance6d::Zero();
  if (started_) {
    if (have_velocity_ && step_dt_s_ > 0) {
      const double s = dt / step_dt_s_;
      T_step = scaleMotion(step_, s);
      C_step = s * s * C_velocity_ + C_innovation_;
    } else {
      C_step.topLeftCorner<3, 3>() =
          std::pow(config_.unknown_motion_sigma_m, 2) * Eigen::Matrix3d::Identity();
      C_step.bottomRightCorner<3, 3>() =
          std::pow(config_.unknown_motion_sigma_rad, 2) * Eigen::Matrix3d::Identity();
    }
    C_step.topLeftCorner<3, 3>() +=
        config_.process_noise_translation_m2_per_s * dt * Eigen::Matrix3d::Identity();
    C_step.bottomRightCorner<3, 3>() +=
        config_.process_noise_rotation_rad2_per_s * dt * Eigen::Matrix3d::Identity();
  }
  // The reported chain's step covariance: the velocity's share from the a posteriori link.
  PoseCovariance6d C_step_reported = C_step;
  if (started_ && have_velocity_ && step_dt_s_ > 0) {
    const double s = dt / step_dt_s_;
    C_step_reported += s * s * (C_velocity_reported_ - C_velocity_);
  }
  const Eigen::Isometry3d T_W_B_pred = started_ ? T_W_B_ * T_step : config_.T_W_B_start;
  const PoseCovariance6d C_W_B_pred =
      started_ ? symmetrised(composePoseCovariance(T_W_B_, C_W_B_, T_step, C_step))
               : PoseCovariance6d::Zero();

  Registration reg;
  bool switched = false;
  if (started_) {
    std::vector<mapping::ViewId> tried;
    const auto attempt = [&](mapping::ViewId id) {
      tried.push_back(id);
      return registerTo(id, rig_frames, T_W_B_pred, C_W_B_pred, T_step, C_step);
    };
    const auto good = [&](const Registration& r) {
      return r.ok && r.ratio >= config_.reference_min_inlier_ratio &&
             r.inliers >= config_.reference_min_inliers;
    };
    Registration best;
    const auto keepBest = [&](const Registration& r) {
      if (r.ok && (!best.ok || r.inliers > best.inliers)) best = r;
    };
    std::vector<mapping::VisibleViewsQuery> queries;
    for (const RigState& rs : rigs_) {
      mapping::VisibleViewsQuery q;
      q.T_W_C = T_W_B_pred * rs.T_B_Cr;
      q.intrinsics = rs.intrinsics;
      q.max_range_m = config_.max_depth_m;
      q.min_weight = config_.reference_query_min_weight;
      queries.push_back(q);
    }
    // 0. Re-anchoring to an older view of the same place (see the config).
    if (config_.reanchor_distance_m > 0 && reference_ != mapping::kNoView &&
        reference_ != kCoastedView && !switch_reference_ && !have_coast_) {
      // The reference's pose: from this run's views (ascending ids), else from the map.
      std::optional<Eigen::Isometry3d> T_W_Bref;
      const auto it =
          std::lower_bound(run_views_.begin(), run_views_.end(), reference_,
                           [](const RunView& v, mapping::ViewId id) { return v.id < id; });
      if (it != run_views_.end() && it->id == reference_) {
        T_W_Bref = it->T_W_B;
      } else if (auto kf = map_->keyframe(reference_)) {
        T_W_Bref = kf->T_W_S;
      }
      if (T_W_Bref && mapping::poseDistance(*T_W_Bref, T_W_B_pred,
                                            config_.reference_selection.rotation_weight_m_per_rad) >
                          config_.reanchor_distance_m) {
        auto candidate = reanchorCandidate(queries, T_W_B_pred);
        if (!candidate) return candidate.status();
        if (*candidate) {
          Registration r = attempt(**candidate);
          if (good(r)) {
            reg = r;
            switched = true;
          } else {
            keepBest(r);
          }
        }
      }
    }
    // 1. The current reference, kept while its inlier ratio stays >= 0.7 (002 Sect. V).
    if (!reg.ok && reference_ != mapping::kNoView && !switch_reference_) {
      Registration r = attempt(reference_);
      if (good(r)) {
        reg = r;
      } else {
        keepBest(r);
      }
    }
    // 2. A new reference through the view bank (002 Sect. IV-A), then the most recent view.
    if (!reg.ok) {
      auto chosen =
          selectReferenceView(*map_, queries, T_W_B_pred, config_.reference_selection, tried);
      if (!chosen) return chosen.status();
      if (*chosen) {
        Registration r = attempt(**chosen);
        if (good(r)) {
          reg = r;
        } else {
          keepBest(r);
        }
      }
      if (!reg.ok && last_view_ != mapping::kNoView &&
          std::find(tried.begin(), tried.end(), last_view_) == tried.end()) {
        Registration r = attempt(last_view_);
        if (good(r)) {
          reg = r;
        } else {
          keepBest(r);
        }
      }
      // 3. The last lost frame, if the previous frame was lost (see coast_).
      if (!reg.ok && have_coast_) {
        Registration r = attempt(kCoastedView);
        if (good(r)) {
          reg = r;
        } else {
          keepBest(r);
        }
      }
      // 4. Nothing good: the best acceptable registration (>= min_inliers, ratio >=
      // min_inlier_ratio); its reference is given up next frame.
      if (!reg.ok) reg = best;
      if (reg.ok && reg.reference != reference_) switched = true;
    }
  }

  // Compose the state of this frame.
  Eigen::Isometry3d T_W_B;
  PoseCovariance6d C_W_B;
  PoseCovariance6d C_W_B_reported = PoseCovariance6d::Zero();
  if (!started_) {
    out.state = TrackingState::kInitialised;
    T_W_B = config_.T_W_B_start;
    C_W_B = PoseCovariance6d::Zero();
  } else if (reg.ok) {
    out.state = TrackingState::kTracked;
    T_W_B = reg.T_W_Br * reg.T_Br_B;
    // 002 Eq. (6)-(7): the reference's accumulated covariance and this registration's.
    C_W_B = symmetrised(composePoseCovariance(reg.T_W_Br, reg.C_W_Br, reg.T_Br_B, reg.C_Br_B));
    C_W_B_reported = symmetrised(composePoseCovariance(reg.T_W_Br, reg.C_W_Br_reported, reg.T_Br_B,
                                                       reg.variance_factor * reg.C_Br_B));
    out.reference = reg.reference == kCoastedView ? mapping::kNoView : reg.reference;
    out.reference_switched = switched;
    out.features_matched = reg.matched;
    out.inliers = reg.inliers;
    out.inlier_ratio = reg.ratio;
    out.features_predicted = reg.stats.predicted_inside;
    out.features_correlated = reg.stats.correlated;
    out.mean_search_window_px = reg.stats.mean_window_px;
    out.inliers_per_rig = reg.inliers_per_rig;
    out.link_covariance = reg.C_Br_B;
    out.variance_factor = reg.variance_factor;
  } else {
    out.state = TrackingState::kLost;
    T_W_B = T_W_B_pred;
    C_W_B = C_W_B_pred;
    C_W_B_reported =
        symmetrised(composePoseCovariance(T_W_B_, C_W_B_reported_, T_step, C_step_reported));
    out.features_matched = reg.matched;
    out.inliers = reg.inliers;
    out.inlier_ratio = reg.ratio;
  }
  out.T_W_B = T_W_B;
  // The reported covariance: the chain's plus the calibration scale term (see the config).
  double scale_variance =
      scale_variance_n_ > 0 ? scale_variance_sum_ / static_cast<double>(scale_variance_n_) : 0.0;
  if (out.state == TrackingState::kTracked && scale_variance_n_ == 0) {
    scale_variance = reg.scale_variance;
  }
  const Eigen::Vector3d dp = T_W_B.translation() - config_.T_W_B_start.translation();
  out.covariance = C_W_B_reported;
  out.covariance.topLeftCorner<3, 3>() += scale_variance * dp * dp.transpose();
  out.chain_covariance = C_W_B_reported;
  out.a_priori_chain_covariance = C_W_B;
  out.scale_sigma = std::sqrt(std::max(0.0, scale_variance));
  for (const RigFrame& rf : rig_frames) out.features_detected += rf.features.features.size();

  if (out.state != TrackingState::kLost) {
    out.view = next_view_;
    FrameFeatures ff;
    for (std::size_t k = 0; k < rigs_.size(); ++k) {
      RigDepth d;
      d.rig = k;
      d.depth_m = rig_frames[k].depth_m;
      d.intrinsics = rigs_[k].intrinsics;
      d.T_W_Cr = T_W_B * rigs_[k].T_B_Cr;
      d.focal_px = rigs_[k].geometry.fx_px;
      d.baseline_m = rigs_[k].geometry.baseline_m;
      // The dense map's disparity noise: the matcher's at its own resolution.
      d.sigma_disparity_px = config_.noise.sigma_disparity_px * config_.stereo.downsample;
      d.depth_full_resolution_m = rig_frames[k].depth_full_resolution_m;
      d.sigma_disparity_full_resolution_px = config_.noise.sigma_disparity_px;
      out.depth.push_back(std::move(d));
      ff.rigs.push_back(std::move(rig_frames[k].features));
    }
    mapping::Keyframe kf;
    kf.id = out.view;
    kf.run = config_.run;
    kf.sensor = config_.sensor;
    kf.T_W_S = T_W_B;
    kf.covariance = out.covariance;
    kf.stamp_ns = frames.stamp_ns;
    kf.payload = std::make_shared<const std::vector<std::uint8_t>>(serializeFeatures(ff));
    out.keyframe = std::move(kf);
    if (auto s = map_->fuse(out); !s) return s;
  }

  // Commit the state (only now: a rejected frame set leaves it unchanged).
  ++frame_index_;
  if (out.state != TrackingState::kLost) {
    ++next_view_;
    last_view_ = out.view;
  }
  if (started_) {
    const Eigen::Isometry3d step = T_W_B_.inverse() * T_W_B;
    if (out.state == TrackingState::kTracked) {
      if (have_velocity_) {
        // How far the constant-velocity prediction was off (in the previous body frame);
        // an exponential average keeps the windows wide after a jolt and lets them shrink
        // again while motion is smooth.
        const Vector6d innovation = poseDifference(step, T_step);
        C_innovation_ = 0.7 * C_innovation_ + 0.3 * innovation * innovation.transpose();
      }
      // The step's own uncertainty: two registrations' worth (conservative; their errors are
      // partly shared through the reference).
      const Eigen::Matrix3d R_Blast_Br = T_Br_Blast_.linear().transpose();
      C_velocity_ =
          2.0 *
          rotateCovariance(reg.reference == reference_ ? R_Blast_Br : Eigen::Matrix3d::Identity(),
                           reg.C_Br_B);
      C_velocity_reported_ = reg.variance_factor * C_velocity_;
      step_ = step;
      step_dt_s_ = dt;
      have_velocity_ = true;
    }
    drift_.distance_m += (T_W_B.translation() - T_W_B_.translation()).norm();
  }
  if (out.state == TrackingState::kTracked) {
    if (switched) ++drift_.reference_switches;
    reference_ = reg.reference;
    T_Br_Blast_ = reg.T_Br_B;
    C_Br_Blast_ = reg.C_Br_B;
    // Keep the reference next frame only if it was good enough this frame.
    switch_reference_ = !(reg.ratio >= config_.reference_min_inlier_ratio &&
                          reg.inliers >= config_.reference_min_inliers);
    // A coasted frame is not in the map: from here on, register to views of the map again
    // (this frame is one now).
    if (reg.reference == kCoastedView) switch_reference_ = true;
    have_coast_ = false;
    ++drift_.tracked;
    drift_.last_inlier_ratio = reg.ratio;
    inlier_ratio_sum_ += reg.ratio;
    drift_.mean_inlier_ratio = inlier_ratio_sum_ / static_cast<double>(drift_.tracked);
  } else if (out.state == TrackingState::kInitialised) {
    reference_ = out.view;
    T_Br_Blast_ = Eigen::Isometry3d::Identity();
    C_Br_Blast_ = PoseCovariance6d::Zero();
    switch_reference_ = false;
  } else {
    ++drift_.lost;
    coast_keyframe_ = mapping::Keyframe{};
    coast_keyframe_.id = kCoastedView;
    coast_keyframe_.T_W_S = T_W_B;
    coast_keyframe_.covariance = C_W_B;
    coast_reported_ = C_W_B_reported;
    coast_features_.rigs.clear();
    for (RigFrame& rf : rig_frames) coast_features_.rigs.push_back(std::move(rf.features));
    have_coast_ = true;
    // Lost: the relative pose to the reference is carried by the prediction.
    C_Br_Blast_ = symmetrised(composePoseCovariance(T_Br_Blast_, C_Br_Blast_, T_step, C_step));
    T_Br_Blast_ = T_Br_Blast_ * T_step;
  }
  ++drift_.frames;
  T_W_B_ = T_W_B;
  C_W_B_ = C_W_B;
  last_stamp_ns_ = frames.stamp_ns;
  started_ = true;
  C_W_B_reported_ = C_W_B_reported;
  if (out.state != TrackingState::kLost) {
    chain_covariance_[out.view] = C_W_B;
    reported_chain_[out.view] = C_W_B_reported;
    run_views_.push_back({out.view, T_W_B, C_W_B.topLeftCorner<3, 3>().trace()});
  }
  if (out.state == TrackingState::kTracked) {
    scale_variance_sum_ += reg.scale_variance;
    ++scale_variance_n_;
  }
  // Disparity-offset self-calibration: this registration's observation (keyed by its
  // reference), then the applied offsets move towards a well-determined estimate.
  if (config_.estimate_disparity_offset) {
    if (out.state == TrackingState::kTracked && reg.offset_observation) {
      offset_filter_.observe(reg.reference, *reg.offset_observation, reg.offset_linearisation);
    }
    const Eigen::VectorXd e = offset_filter_.estimate();
    const Eigen::MatrixXd P = offset_filter_.covariance();
    for (std::size_t r = 0; r < rigs_.size(); ++r) {
      const auto i = static_cast<Eigen::Index>(r);
      const double sigma = std::sqrt(std::max(0.0, P(i, i)));
      if (sigma <= config_.disparity_offset_apply_sigma_px) offset_active_[r] = true;
      if (offset_active_[r]) {
        const double step =
            std::clamp(e(i) - offset_applied_[r], -config_.disparity_offset_max_step_px,
                       config_.disparity_offset_max_step_px);
        offset_applied_[r] += step;
      }
      drift_.disparity_offset_px[r] = e(i);
      drift_.disparity_offset_sigma_px[r] = sigma;
      drift_.disparity_offset_applied_px[r] = offset_applied_[r];
    }
    drift_.disparity_offset_observations = offset_filter_.observations();
  }
  drift_.sigma_position_m = std::sqrt(std::max(0.0, out.covariance.topLeftCorner<3, 3>().trace()));
  const double var_heading = up_W_.dot(out.covariance.bottomRightCorner<3, 3>() * up_W_);
  drift_.sigma_heading_deg = std::sqrt(std::max(0.0, var_heading)) * 180.0 / M_PI;
  drift_.position_error_m.reset();
  drift_.error_pct_of_distance.reset();
  return out;
}

void VisualOdometryImpl::setGroundTruth(const Eigen::Isometry3d& T_W_B_true) {
  const Eigen::Vector3d p = T_W_B_true.translation();
  if (last_true_position_) true_distance_m_ += (p - *last_true_position_).norm();
  last_true_position_ = p;
  const double err = (T_W_B_.translation() - p).norm();
  drift_.position_error_m = err;
  const double dist = true_distance_m_ > 0 ? true_distance_m_ : drift_.distance_m;
  if (dist > 0) drift_.error_pct_of_distance = 100.0 * err / dist;
}

}  // namespace

StatusOr<StereoMatchingOptions> stereoOptionsForDepthRange(const StereoMatchingOptions& base,
                                                           const StereoGeometry& geometry,
                                                           double min_depth_m, double max_depth_m) {
  if (!(min_depth_m > 0 && min_depth_m < max_depth_m)) {
    return Status::invalidArgument("min_depth_m", "must be in (0, max_depth_m)");
  }
  StereoMatchingOptions o = base;
  const double fb = geometry.fx_px * geometry.baseline_m;
  o.min_disparity_px =
      std::max(0, static_cast<int>(std::floor(fb / max_depth_m - geometry.doffs_px)) - 1);
  o.max_disparity_px = std::max(o.min_disparity_px + 15,
                                static_cast<int>(std::ceil(fb / min_depth_m - geometry.doffs_px)));
  if (auto s = o.validate(); !s) {
    return Status::invalidArgument(s.field(), "horopter [" + std::to_string(o.min_disparity_px) +
                                                  ", " + std::to_string(o.max_disparity_px) +
                                                  "] px: " + s.message());
  }
  return o;
}

StatusOr<std::unique_ptr<VisualOdometry>> VisualOdometry::create(const VisualOdometryConfig& config,
                                                                 TrackingMap* map) {
  if (auto s = config.validate(); !s) return s;
  if (map == nullptr) return Status::invalidArgument("map", "must not be null");
  std::vector<RigState> rigs;
  std::vector<Eigen::Isometry3d> T_B_Cr;
  for (std::size_t k = 0; k < config.rigs.size(); ++k) {
    auto rect = StereoRectifier::create(config.rigs[k].rig);
    if (!rect) {
      return Status(rect.status().code(), rect.status().message(),
                    "rigs[" + std::to_string(k) + "].rig." + rect.status().field());
    }
    RigState rs{std::move(*rect), {}, {}, {}, {}, {}, {}, config.stereo, std::nullopt};
    rs.geometry = rs.rectifier.geometry();
    if (config.horopter_from_depth_range) {
      auto horopter = stereoOptionsForDepthRange(config.stereo, rs.geometry, config.min_depth_m,
                                                 config.max_depth_m);
      if (!horopter) {
        return Status::invalidArgument(
            "min_depth_m", "rig " + std::to_string(k) + ": " + horopter.status().message());
      }
      rs.stereo = *horopter;
    }
    if (config.full_resolution_far_depth_m > 0 && config.stereo.downsample > 1) {
      // The far band: disparities of depths from full_resolution_far_depth_m out (floor: a
      // pixel just nearer than the threshold stays coarse).
      FarBandOptions band;
      band.max_disparity_px = static_cast<int>(std::floor(
          rs.geometry.fx_px * rs.geometry.baseline_m / config.full_resolution_far_depth_m -
          rs.geometry.doffs_px));
      if (band.max_disparity_px > rs.stereo.min_disparity_px) rs.far_band = band;
    }
    // OpenCV's R1 takes points of the unrectified left camera L into the rectified Cr.
    Eigen::Isometry3d T_L_Cr = Eigen::Isometry3d::Identity();
    T_L_Cr.linear() = rs.rectifier.rectification().R1.transpose();
    rs.T_B_Cr = config.rigs[k].T_B_L * T_L_Cr;
    rs.intrinsics.width_px = rs.rectifier.rectification().width_px;
    rs.intrinsics.height_px = rs.rectifier.rectification().height_px;
    rs.intrinsics.fx_px = rs.geometry.fx_px;
    rs.intrinsics.fy_px = rs.geometry.fy_px;
    rs.intrinsics.cx_px = rs.geometry.cx_px;
    rs.intrinsics.cy_px = rs.geometry.cy_px;
    T_B_Cr.push_back(rs.T_B_Cr);
    rigs.push_back(std::move(rs));
  }
  auto vo = std::make_unique<VisualOdometryImpl>(config, map, std::move(rigs));
  return std::unique_ptr<VisualOdometry>(std::move(vo));
}

}  // namespace adit::tracking
