#include "adit/tracking/tracker_calibration.hpp"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <array>
#include <cmath>
#include <sstream>
#include <utility>

namespace adit::tracking {

namespace {

constexpr int kN = kRigParameterCount;
using SharedVector = Eigen::Matrix<double, kN, 1>;
using Vector6 = Eigen::Matrix<double, 6, 1>;
using Matrix6 = Eigen::Matrix<double, 6, 6>;
using Residual = Eigen::Matrix<double, 4, 1>;

Eigen::Matrix3d expSo3(const Eigen::Vector3d& w) {
  const double a = w.norm();
  if (a < 1e-300) return Eigen::Matrix3d::Identity();
  return Eigen::AngleAxisd(a, w / a).toRotationMatrix();
}

// The rig after applying a shared increment `d` (RigParameter order) to `base`.
StereoRig applyShared(const StereoRig& base, const SharedVector& d) {
  StereoRig r = base;
  const auto cam = [&](CameraModel& c, int o) {
    c.fx_px *= 1.0 + d(o);
    c.fy_px *= 1.0 + d(o);
    c.cx_px += d(o + 1);
    c.cy_px += d(o + 2);
    c.distortion.k1 += d(o + 3);
    c.distortion.k2 += d(o + 4);
  };
  cam(r.left, static_cast<int>(RigParameter::kLeftFocalScale));
  cam(r.right, static_cast<int>(RigParameter::kRightFocalScale));
  const Eigen::Vector3d w = d.segment<3>(static_cast<int>(RigParameter::kRotationX));
  r.T_L_R.linear() = expSo3(w) * base.T_L_R.linear();
  r.T_L_R.translation() =
      base.T_L_R.translation() + d.segment<3>(static_cast<int>(RigParameter::kTranslationX));
  return r;
}

// A body pose after a pose increment (rotation first, left-multiplied; translation added).
Eigen::Isometry3d applyPose(const Eigen::Isometry3d& T, const Vector6& d) {
  Eigen::Isometry3d out = T;
  out.linear() = expSo3(d.head<3>()) * T.linear();
  out.translation() = T.translation() + d.tail<3>();
  return out;
}

// Reprojection residual (predicted - observed) of one LED in both raw images.
Residual residual(const StereoRig& rig, const Eigen::Isometry3d& T_L_B, const Eigen::Vector3d& b,
                  const BodyLedImage& obs) {
  const Eigen::Vector3d p_L = T_L_B * b;
  const Eigen::Vector3d p_R = rig.T_L_R.inverse() * p_L;
  Residual r;
  r.head<2>() = rig.left.project(p_L) - obs.left_px;
  r.tail<2>() = rig.right.project(p_R) - obs.right_px;
  return r;
}

// Finite-difference steps per parameter (central differences): small against the parameters'
// scales, large against double rounding of pixel coordinates near 1e3.
constexpr std::array<double, kN> kSharedStep = {1e-7, 1e-4, 1e-4, 1e-7, 1e-7, 1e-7, 1e-4, 1e-4,
                                                1e-7, 1e-7, 1e-8, 1e-8, 1e-8, 1e-7, 1e-7, 1e-7};
constexpr double kPoseRotStep = 1e-8, kPoseTransStep = 1e-7;

struct Obs {
  std::size_t frame = 0;
  int led = 0;
  BodyLedImage px;
  bool left_inlier = true, right_inlier = true;
};

struct Problem {
  const std::vector<Eigen::Vector3d>* body = nullptr;
  std::vector<Obs> obs;
  std::size_t frames = 0;
};

// Residual with outliers zeroed (a dropped camera contributes nothing).
Residual maskedResidual(const StereoRig& rig, const Eigen::Isometry3d& T, const Problem& p,
                        const Obs& o) {
  Residual r = residual(rig, T, (*p.body)[static_cast<std::size_t>(o.led)], o.px);
  if (!o.left_inlier) r.head<2>().setZero();
  if (!o.right_inlier) r.tail<2>().setZero();
  return r;
}

double cost(const StereoRig& rig, const std::vector<Eigen::Isometry3d>& poses, const Problem& p) {
  double c = 0;
  for (const Obs& o : p.obs) c += maskedResidual(rig, poses[o.frame], p, o).squaredNorm();
  return c;
}

std::size_t residualCount(const Problem& p) {
  std::size_t m = 0;
  for (const Obs& o : p.obs) m += 2 * (o.left_inlier ? 1 : 0) + 2 * (o.right_inlier ? 1 : 0);
  return m;
}

// The normal equations: per-frame pose blocks A_f, couplings B_f (6 x kN), gradients g_f; the
// shared block H and gradient g. All shared columns are built; the caller selects the active ones.
struct Normal {
  std::vector<Matrix6> A;
  std::vector<Eigen::Matrix<double, 6, kN>> B;
  std::vector<Vector6> ga;
  Eigen::Matrix<double, kN, kN> H = Eigen::Matrix<double, kN, kN>::Zero();
  SharedVector g = SharedVector::Zero();
};

Normal buildNormal(const StereoRig& rig, const std::vector<Eigen::Isometry3d>& poses,
                   const Problem& p, bool with_shared) {
  Normal n;
  n.A.assign(p.frames, Matrix6::Zero());
  n.B.assign(p.frames, Eigen::Matrix<double, 6, kN>::Zero());
  n.ga.assign(p.frames, Vector6::Zero());
  for (const Obs& o : p.obs) {
    const Eigen::Isometry3d& T = poses[o.frame];
    const Residual r = maskedResidual(rig, T, p, o);
    Eigen::Matrix<double, 4, 6> Jp;
    for (int k = 0; k < 6; ++k) {
      Vector6 d = Vector6::Zero();
      const double h = k < 3 ? kPoseRotStep : kPoseTransStep;
      d(k) = h;
      const Residual rp = maskedResidual(rig, applyPose(T, d), p, o);
      d(k) = -h;
      const Residual rm = maskedResidual(rig, applyPose(T, d), p, o);
      Jp.col(k) = (rp - rm) / (2 * h);
    }
    n.A[o.frame] += Jp.transpose() * Jp;
    n.ga[o.frame] += Jp.transpose() * r;
    if (!with_shared) continue;
    Eigen::Matrix<double, 4, kN> Js;
    for (int k = 0; k < kN; ++k) {
      SharedVector d = SharedVector::Zero();
      const double h = kSharedStep[static_cast<std::size_t>(k)];
      d(k) = h;
      const Residual rp = maskedResidual(applyShared(rig, d), T, p, o);
      d(k) = -h;
      const Residual rm = maskedResidual(applyShared(rig, d), T, p, o);
      Js.col(k) = (rp - rm) / (2 * h);
    }
    n.B[o.frame] += Jp.transpose() * Js;
    n.H += Js.transpose() * Js;
    n.g += Js.transpose() * r;
  }
  return n;
}

// Reduced normal matrix of the active shared parameters (poses eliminated, no damping).
Eigen::MatrixXd reducedMatrix(const Normal& n, const std::vector<int>& active) {
  const int m = static_cast<int>(active.size());
  Eigen::MatrixXd S(m, m);
  for (int i = 0; i < m; ++i)
    for (int j = 0; j < m; ++j)
      S(i, j) = n.H(active[static_cast<std::size_t>(i)], active[static_cast<std::size_t>(j)]);
  for (std::size_t f = 0; f < n.A.size(); ++f) {
    Eigen::MatrixXd Bf(6, m);
    for (int j = 0; j < m; ++j) Bf.col(j) = n.B[f].col(active[static_cast<std::size_t>(j)]);
    const Eigen::LDLT<Matrix6> ldlt(n.A[f]);
    S -= Bf.transpose() * ldlt.solve(Bf);
  }
  return 0.5 * (S + S.transpose());
}

// A fixable parameter is fixed for an unobservable direction when its share (component of the
// unit eigenvector) is at least this: 0.3^2 = 9 % of the direction.
constexpr double kMinFixShare = 0.3;

bool fixable(int k) {
  const auto p = static_cast<RigParameter>(k);
  return p == RigParameter::kLeftCx || p == RigParameter::kLeftCy || p == RigParameter::kLeftK1 ||
         p == RigParameter::kLeftK2 || p == RigParameter::kRightCx || p == RigParameter::kRightCy ||
         p == RigParameter::kRightK1 || p == RigParameter::kRightK2;
}

// One LM step over poses (and the active shared parameters). Returns the increments.
bool solveStep(const Normal& n, const std::vector<int>& active, double lambda,
               std::vector<Vector6>& dpose, SharedVector& dshared) {
  const int m = static_cast<int>(active.size());
  const std::size_t F = n.A.size();
  std::vector<Eigen::LDLT<Matrix6>> Ainv(F);
  for (std::size_t f = 0; f < F; ++f) {
    Matrix6 A = n.A[f];
    A.diagonal() += lambda * n.A[f].diagonal().cwiseMax(1e-12);
    Ainv[f].compute(A);
    if (Ainv[f].info() != Eigen::Success) return false;
  }
  dshared.setZero();
  Eigen::VectorXd ds = Eigen::VectorXd::Zero(m);
  if (m > 0) {
    Eigen::MatrixXd S(m, m);
    Eigen::VectorXd rhs(m);
    for (int i = 0; i < m; ++i) {
      rhs(i) = n.g(active[static_cast<std::size_t>(i)]);
      for (int j = 0; j < m; ++j)
        S(i, j) = n.H(active[static_cast<std::size_t>(i)], active[static_cast<std::size_t>(j)]);
    }
    for (int i = 0; i < m; ++i) S(i, i) += lambda * std::max(S(i, i), 1e-12);
    for (std::size_t f = 0; f < F; ++f) {
      Eigen::MatrixXd Bf(6, m);
      for (int j = 0; j < m; ++j) Bf.col(j) = n.B[f].col(active[static_cast<std::size_t>(j)]);
      const Eigen::MatrixXd AiB = Ainv[f].solve(Bf);
      S -= Bf.transpose() * AiB;
      rhs -= AiB.transpose() * n.ga[f];
    }
    const Eigen::LDLT<Eigen::MatrixXd> ldlt(0.5 * (S + S.transpose()));
    if (ldlt.info() != Eigen::Success) return false;
    ds = -ldlt.solve(rhs);
    if (!ds.allFinite()) return false;
    for (int i = 0; i < m; ++i) dshared(active[static_cast<std::size_t>(i)]) = ds(i);
  }
  dpose.resize(F);
  for (std::size_t f = 0; f < F; ++f) {
    Vector6 rhs = n.ga[f];
    if (m > 0) rhs += n.B[f] * dshared;
    dpose[f] = -Ainv[f].solve(rhs);
    if (!dpose[f].allFinite()) return false;
  }
  return true;
}

// Levenberg-Marquardt on the poses and the active shared parameters; rig and poses updated in
// place. Returns the iterations done.
int levenbergMarquardt(StereoRig& rig, std::vector<Eigen::Isometry3d>& poses, const Problem& p,
                       const std::vector<int>& active, const TrackerCalibrationOptions& o) {
  double lambda = o.initial_lambda;
  double c = cost(rig, poses, p);
  int it = 0;
  for (; it < o.max_iterations; ++it) {
    const Normal n = buildNormal(rig, poses, p, !active.empty());
    bool improved = false;
    for (int tries = 0; tries < 12 && !improved; ++tries) {
      std::vector<Vector6> dpose;
      SharedVector dshared;
      if (solveStep(n, active, lambda, dpose, dshared)) {
        const StereoRig rig2 = applyShared(rig, dshared);
        std::vector<Eigen::Isometry3d> poses2(poses.size());
        for (std::size_t f = 0; f < poses.size(); ++f) poses2[f] = applyPose(poses[f], dpose[f]);
        const double c2 = cost(rig2, poses2, p);
        if (c2 < c) {
          const double rel = (c - c2) / std::max(c, 1e-300);
          rig = rig2;
          poses = std::move(poses2);
          c = c2;
          lambda = std::max(lambda * 0.3, 1e-12);
          improved = true;
          if (rel < o.cost_tolerance) return it + 1;
          continue;
        }
      }
      lambda *= 10;
    }
    if (!improved) break;  // no step lowers the cost: converged to rounding
  }
  return it;
}

}  // namespace

Eigen::VectorXd rigParameterDifference(const StereoRig& from, const StereoRig& to) {
  Eigen::VectorXd v = Eigen::VectorXd::Zero(kRigParameterCount);
  const auto camera = [&](const CameraModel& a, const CameraModel& b, RigParameter first) {
    const int o = static_cast<int>(first);
    v(o) = b.fx_px / a.fx_px - 1.0;
    v(o + 1) = b.cx_px - a.cx_px;
    v(o + 2) = b.cy_px - a.cy_px;
    v(o + 3) = b.distortion.k1 - a.distortion.k1;
    v(o + 4) = b.distortion.k2 - a.distortion.k2;
  };
  camera(from.left, to.left, RigParameter::kLeftFocalScale);
  camera(from.right, to.right, RigParameter::kRightFocalScale);
  const Eigen::AngleAxisd dR(to.T_L_R.linear() * from.T_L_R.linear().transpose());
  v.segment<3>(static_cast<int>(RigParameter::kRotationX)) = dR.angle() * dR.axis();
  v.segment<3>(static_cast<int>(RigParameter::kTranslationX)) =
      to.T_L_R.translation() - from.T_L_R.translation();
  return v;
}

const char* rigParameterName(RigParameter p) {
  switch (p) {
    case RigParameter::kLeftFocalScale:
      return "left.focal_scale";
    case RigParameter::kLeftCx:
      return "left.cx_px";
    case RigParameter::kLeftCy:
      return "left.cy_px";
    case RigParameter::kLeftK1:
      return "left.k1";
    case RigParameter::kLeftK2:
      return "left.k2";
    case RigParameter::kRightFocalScale:
      return "right.focal_scale";
    case RigParameter::kRightCx:
      return "right.cx_px";
    case RigParameter::kRightCy:
      return "right.cy_px";
    case RigParameter::kRightK1:
      return "right.k1";
    case RigParameter::kRightK2:
      return "right.k2";
    case RigParameter::kRotationX:
      return "T_L_R.rotation_x";
    case RigParameter::kRotationY:
      return "T_L_R.rotation_y";
    case RigParameter::kRotationZ:
      return "T_L_R.rotation_z";
    case RigParameter::kTranslationX:
      return "T_L_R.translation_x";
    case RigParameter::kTranslationY:
      return "T_L_R.translation_y";
    case RigParameter::kTranslationZ:
      return "T_L_R.translation_z";
    case RigParameter::kCount:
      break;
  }
  return "unknown";
}

Status TrackerCalibrationOptions::validate() const {
  if (min_frames < 1) return Status::invalidArgument("options.min_frames", "must be at least 1");
  if (min_leds_per_frame < 3)
    return Status::invalidArgument("options.min_leds_per_frame", "must be at least 3");
  if (max_iterations < 1)
    return Status::invalidArgument("options.max_iterations", "must be at least 1");
  if (!(initial_lambda > 0) || !std::isfinite(initial_lambda))
    return Status::invalidArgument("options.initial_lambda", "must be positive");
  if (!(cost_tolerance >= 0) || !std::isfinite(cost_tolerance))
    return Status::invalidArgument("options.cost_tolerance", "must be >= 0");
  if (!(min_eigenvalue > 0) || !(min_eigenvalue < 1))
    return Status::invalidArgument("options.min_eigenvalue", "must be in (0, 1)");
  if (!(max_focal_scale_sigma > 0))
    return Status::invalidArgument("options.max_focal_scale_sigma", "must be positive");
  if (!(max_baseline_sigma_m > 0))
    return Status::invalidArgument("options.max_baseline_sigma_m", "must be positive");
  if (!(outlier_gate_sigma > 0) || !std::isfinite(outlier_gate_sigma))
    return Status::invalidArgument("options.outlier_gate_sigma", "must be positive");
  if (outlier_rounds < 0) return Status::invalidArgument("options.outlier_rounds", "must be >= 0");
  return Status::ok();
}

StatusOr<TrackerCalibrationResult> calibrateTrackerWithBody(
    const StereoRig& rig, const std::vector<Eigen::Vector3d>& body_B,
    const std::vector<BodyCalibrationFrame>& frames, const TrackerCalibrationOptions& options) {
  if (auto s = options.validate(); !s) return s;
  if (auto s = rig.validate(); !s) return Status::invalidArgument("rig", s.toString());
  if (body_B.size() < 4) return Status::invalidArgument("body_B", "needs at least 4 LEDs");
  for (const auto& b : body_B) {
    if (!b.allFinite()) return Status::invalidArgument("body_B", "not finite");
  }
  Problem p;
  p.body = &body_B;
  std::vector<Eigen::Isometry3d> poses;
  std::vector<std::size_t> used_frames;  // per pose: its index in `frames`
  for (std::size_t f = 0; f < frames.size(); ++f) {
    const BodyCalibrationFrame& fr = frames[f];
    for (std::size_t j = 0; j < fr.leds.size(); ++j) {
      const BodyLedImage& l = fr.leds[j];
      const std::string field = "frames[" + std::to_string(f) + "].leds[" + std::to_string(j) + "]";
      if (l.led < 0 || static_cast<std::size_t>(l.led) >= body_B.size())
        return Status::invalidArgument(field, "LED index out of range");
      if (!l.left_px.allFinite() || !l.right_px.allFinite())
        return Status::invalidArgument(field, "pixel not finite");
    }
    if (!fr.T_T_B_guess.matrix().allFinite())
      return Status::invalidArgument("frames[" + std::to_string(f) + "].T_T_B_guess", "not finite");
    if (static_cast<int>(fr.leds.size()) < options.min_leds_per_frame) continue;
    for (const BodyLedImage& l : fr.leds) p.obs.push_back({poses.size(), l.led, l, true, true});
    poses.push_back(fr.T_T_B_guess);
    used_frames.push_back(f);
  }
  p.frames = poses.size();
  if (static_cast<int>(p.frames) < options.min_frames) {
    return Status(StatusCode::kFailedPrecondition,
                  "only " + std::to_string(p.frames) + " frames with at least " +
                      std::to_string(options.min_leds_per_frame) + " LEDs (need " +
                      std::to_string(options.min_frames) + ")",
                  "frames");
  }

  TrackerCalibrationResult out;
  out.frames = p.frames;
  // 1. The input rig: refine the body poses alone (the "before" residual).
  StereoRig cur = rig;
  levenbergMarquardt(cur, poses, p, {}, options);
  const auto rmsOf = [&](const StereoRig& r) {
    const std::size_t m = residualCount(p);
    return m > 0 ? std::sqrt(cost(r, poses, p) / static_cast<double>(m)) : 0.0;
  };
  // Outliers of the input model are not judged yet: its residuals are dominated by the very
  // calibration error being estimated.
  out.rms_before_px = rmsOf(cur);

  // 2. Observability: the scaled reduced normal matrix of the candidate parameters.
  std::vector<int> active;
  for (int k = 0; k < kN; ++k) {
    const auto pk = static_cast<RigParameter>(k);
    if (!options.estimate_k2 && (pk == RigParameter::kLeftK2 || pk == RigParameter::kRightK2))
      continue;
    active.push_back(k);
  }
  {
    const Normal n = buildNormal(cur, poses, p, true);
    for (;;) {
      const Eigen::MatrixXd S = reducedMatrix(n, active);
      // Scaled by the information each parameter has with everything else known (the diagonal
      // of H before the poses are eliminated), so a parameter that trades against the body's
      // poses (the focal scale against the distance) shows as weak too.
      Eigen::VectorXd d(static_cast<Eigen::Index>(active.size()));
      for (std::size_t i = 0; i < active.size(); ++i)
        d(static_cast<Eigen::Index>(i)) =
            1.0 / std::sqrt(std::max(n.H(active[i], active[i]), 1e-300));
      const Eigen::MatrixXd Sn = d.asDiagonal() * S * d.asDiagonal();
      const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(Sn);
      out.smallest_eigenvalue = es.eigenvalues()(0);
      if (es.eigenvalues()(0) >= options.min_eigenvalue) break;
      const Eigen::VectorXd v = es.eigenvectors().col(0);
      // The fixable parameter with the largest share in the weakest direction; fixing it
      // removes the direction when its share is substantial (a principal point traded against
      // the rig rotation: the rotation then absorbs the principal point's error, which changes
      // the triangulation only to second order). Otherwise the direction is one of the
      // parameters that must be estimated (focal scales, baseline): refuse.
      Eigen::Index worst = -1;
      double worst_share = kMinFixShare;
      for (Eigen::Index i = 0; i < v.size(); ++i) {
        if (fixable(active[static_cast<std::size_t>(i)]) && std::abs(v(i)) >= worst_share) {
          worst = i;
          worst_share = std::abs(v(i));
        }
      }
      if (worst < 0) {
        // Name every parameter with a real share in the unobservable direction.
        std::ostringstream msg;
        msg << "the frames do not condition the tracker's calibration: unobservable combination"
            << " of";
        for (Eigen::Index i = 0; i < v.size(); ++i) {
          if (std::abs(v(i)) >= 0.2)
            msg << " "
                << rigParameterName(static_cast<RigParameter>(active[static_cast<std::size_t>(i)]));
        }
        msg << " (eigenvalue " << es.eigenvalues()(0) << " of the scaled reduced normal matrix < "
            << options.min_eigenvalue << "); move the body through several depths and orientations";
        if (!out.fixed_unobservable.empty()) {
          msg << " (already fixed:";
          for (RigParameter f : out.fixed_unobservable) msg << " " << rigParameterName(f);
          msg << ")";
        }
        return Status(StatusCode::kFailedPrecondition, msg.str(), "frames");
      }
      const int k = active[static_cast<std::size_t>(worst)];
      out.fixed_unobservable.push_back(static_cast<RigParameter>(k));
      active.erase(active.begin() + worst);
    }
  }

  // 3. The bundle adjustment, with outlier rounds.
  for (int round = 0;; ++round) {
    out.iterations += levenbergMarquardt(cur, poses, p, active, options);
    const std::size_t m = residualCount(p);
    const std::size_t n_par = 6 * p.frames + active.size();
    if (m <= n_par) {
      return Status(StatusCode::kFailedPrecondition,
                    "fewer residuals than parameters after dropping outliers", "frames");
    }
    out.sigma0_px = std::sqrt(cost(cur, poses, p) / static_cast<double>(m - n_par));
    if (round >= options.outlier_rounds) break;
    const double gate = options.outlier_gate_sigma * out.sigma0_px;
    std::size_t dropped = 0;
    for (Obs& o : p.obs) {
      const Residual r =
          residual(cur, poses[o.frame], body_B[static_cast<std::size_t>(o.led)], o.px);
      if (o.left_inlier && r.head<2>().norm() > gate) {
        o.left_inlier = false;
        ++dropped;
      }
      if (o.right_inlier && r.tail<2>().norm() > gate) {
        o.right_inlier = false;
        ++dropped;
      }
    }
    out.outliers += dropped;
    if (dropped == 0) break;
  }
  out.rms_after_px = rmsOf(cur);
  out.observations = residualCount(p) / 2;

  // 4. Covariance at the solution.
  const Normal n = buildNormal(cur, poses, p, true);
  const Eigen::MatrixXd S = reducedMatrix(n, active);
  const Eigen::LDLT<Eigen::MatrixXd> ldlt(S);
  if (ldlt.info() != Eigen::Success) {
    return Status(StatusCode::kFailedPrecondition, "reduced normal matrix not positive definite",
                  "frames");
  }
  out.covariance =
      out.sigma0_px * out.sigma0_px * ldlt.solve(Eigen::MatrixXd::Identity(S.rows(), S.cols()));
  out.estimated.assign(kN, false);
  out.sigma = Eigen::VectorXd::Zero(kN);
  for (std::size_t i = 0; i < active.size(); ++i) {
    out.estimated[static_cast<std::size_t>(active[i])] = true;
    out.estimated_index.push_back(static_cast<RigParameter>(active[i]));
    out.sigma(active[i]) = std::sqrt(
        std::max(0.0, out.covariance(static_cast<Eigen::Index>(i), static_cast<Eigen::Index>(i))));
  }
  // 5. Precision: the focal scales and the baseline's length (what the depth scale comes from)
  // must beat the calibration they replace. The translation across the baseline barely changes
  // the triangulation and is not required.
  {
    std::vector<std::pair<std::string, double>> checks;
    for (RigParameter rp : {RigParameter::kLeftFocalScale, RigParameter::kRightFocalScale}) {
      checks.emplace_back(rigParameterName(rp), out.sigma(static_cast<int>(rp)));
    }
    const Eigen::Vector3d u = cur.T_L_R.translation().normalized();
    Eigen::Matrix3d cov_t = Eigen::Matrix3d::Zero();
    for (int a = 0; a < 3; ++a) {
      for (int b = 0; b < 3; ++b) {
        const auto ia = std::find(active.begin(), active.end(),
                                  static_cast<int>(RigParameter::kTranslationX) + a);
        const auto ib = std::find(active.begin(), active.end(),
                                  static_cast<int>(RigParameter::kTranslationX) + b);
        if (ia == active.end() || ib == active.end()) continue;
        cov_t(a, b) = out.covariance(ia - active.begin(), ib - active.begin());
      }
    }
    checks.emplace_back("baseline length", std::sqrt(std::max(0.0, u.dot(cov_t * u))));
    for (std::size_t i = 0; i < checks.size(); ++i) {
      const double limit = i < 2 ? options.max_focal_scale_sigma : options.max_baseline_sigma_m;
      if (!(checks[i].second <= limit)) {
        std::ostringstream msg;
        msg << "the frames do not condition the tracker's calibration: " << checks[i].first
            << " sigma " << checks[i].second << " > " << limit
            << "; move the body through several depths and orientations";
        return Status(StatusCode::kFailedPrecondition, msg.str(), "frames");
      }
    }
  }
  out.correction = rigParameterDifference(rig, cur);
  out.rig = cur;
  out.T_T_B.assign(frames.size(), Eigen::Isometry3d::Identity());
  out.frame_used.assign(frames.size(), false);
  for (std::size_t i = 0; i < poses.size(); ++i) {
    out.T_T_B[used_frames[i]] = poses[i];
    out.frame_used[used_frames[i]] = true;
  }
  return out;
}

Eigen::Vector2d unrectifyPoint(const CameraModel& camera, const Eigen::Matrix3d& R_rect,
                               const Eigen::Matrix<double, 3, 4>& P_rect,
                               const Eigen::Vector2d& rect_px) {
  const Eigen::Matrix3d KR = P_rect.leftCols<3>() * R_rect;
  const Eigen::Vector3d ray = KR.inverse() * Eigen::Vector3d(rect_px.x(), rect_px.y(), 1.0);
  return camera.project(ray / ray.z());
}

StatusOr<BodyCalibrationFrame> bodyCalibrationFrame(const LedStereoTracker& tracker,
                                                    const LedFrame& frame,
                                                    const std::vector<Eigen::Vector3d>& body_B,
                                                    const BodyFitOptions& fit_options) {
  auto fit = fitBody(frame.leds, body_B, {}, fit_options);
  if (!fit) {
    if (fit.status().code() == StatusCode::kNotFound)
      return Status(StatusCode::kNotFound, "body not found in the frame", "frame");
    return fit.status();
  }
  const StereoRig& rig = tracker.rig();
  const StereoRectification& rect = tracker.rectification();
  BodyCalibrationFrame out;
  out.T_T_B_guess = fit->T_T_B.T;
  for (std::size_t i = 0; i < frame.leds.size(); ++i) {
    const int led = fit->body_index[i];
    if (led < 0) continue;
    BodyLedImage im;
    im.led = led;
    im.left_px = unrectifyPoint(rig.left, rect.R1, rect.P1, frame.leds[i].left_rect_px);
    im.right_px = unrectifyPoint(rig.right, rect.R2, rect.P2, frame.leds[i].right_rect_px);
    out.leds.push_back(im);
  }
  return out;
}

}  // namespace adit::tracking
