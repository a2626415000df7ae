// Absolute orientation, RANSAC and pose covariance; see absolute_orientation.hpp.
#include "adit/tracking/absolute_orientation.hpp"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/LU>
#include <algorithm>
#include <cmath>
#include <random>
#include <string>

namespace adit::tracking {
namespace {

Eigen::Matrix3d skew(const Eigen::Vector3d& v) {
  Eigen::Matrix3d s;
  s << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return s;
}

Status checkPoints(const PointList3d& pts, const char* field) {
  if (pts.size() < 3) {
    return Status::invalidArgument(field,
                                   "needs at least 3 points, got " + std::to_string(pts.size()));
  }
  for (std::size_t i = 0; i < pts.size(); ++i) {
    if (!pts[i].allFinite()) {
      return Status::invalidArgument(field, "point " + std::to_string(i) + " is not finite");
    }
  }
  return Status::ok();
}

Status checkWeights(const std::vector<double>& weights, std::size_t n) {
  if (weights.empty()) return Status::ok();
  if (weights.size() != n) {
    return Status::invalidArgument("weights", "has " + std::to_string(weights.size()) +
                                                  " entries for " + std::to_string(n) + " points");
  }
  double sum = 0;
  for (std::size_t i = 0; i < n; ++i) {
    if (!std::isfinite(weights[i]) || weights[i] < 0) {
      return Status::invalidArgument("weights",
                                     "weight " + std::to_string(i) + " is negative or not finite");
    }
    sum += weights[i];
  }
  if (!(sum > 0)) return Status::invalidArgument("weights", "weights sum to zero");
  return Status::ok();
}

Status checkCovs(const PointCovList3d& covs, std::size_t n, const char* field) {
  if (covs.empty()) return Status::ok();
  if (covs.size() != n) {
    return Status::invalidArgument(field, "has " + std::to_string(covs.size()) + " matrices for " +
                                              std::to_string(n) + " points");
  }
  for (std::size_t i = 0; i < n; ++i) {
    if (!covs[i].allFinite() || (covs[i] - covs[i].transpose()).cwiseAbs().maxCoeff() >
                                    1e-9 * (1.0 + covs[i].cwiseAbs().maxCoeff())) {
      return Status::invalidArgument(
          field, "covariance " + std::to_string(i) + " is not finite or not symmetric");
    }
  }
  return Status::ok();
}

double weightAt(const std::vector<double>& w, std::size_t i) { return w.empty() ? 1.0 : w[i]; }

// Weighted centroid and the collinearity test of the header (kDegenerateRatio).
bool collinear(const PointList3d& pts, const std::vector<double>& w, const Eigen::Vector3d& c) {
  Eigen::Matrix3d scatter = Eigen::Matrix3d::Zero();
  for (std::size_t i = 0; i < pts.size(); ++i) {
    const Eigen::Vector3d d = pts[i] - c;
    scatter += weightAt(w, i) * d * d.transpose();
  }
  // Eigenvalues of the scatter are the squared singular values of the centred points.
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es(scatter, Eigen::EigenvaluesOnly);
  const double l1 = es.eigenvalues()(2), l2 = es.eigenvalues()(1);
  return !(l1 > 0) || std::sqrt(std::max(l2, 0.0)) <= kDegenerateRatio * std::sqrt(l1);
}

Eigen::Vector3d centroid(const PointList3d& pts, const std::vector<double>& w) {
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  double sw = 0;
  for (std::size_t i = 0; i < pts.size(); ++i) {
    c += weightAt(w, i) * pts[i];
    sw += weightAt(w, i);
  }
  return c / sw;
}

// Horn's method without input checks. Returns false for a degenerate set.
bool hornUnchecked(const PointList3d& a, const PointList3d& b, const std::vector<double>& w,
                   Eigen::Isometry3d* T_A_B) {
  const Eigen::Vector3d ca = centroid(a, w), cb = centroid(b, w);
  if (collinear(a, w, ca) || collinear(b, w, cb)) return false;
  // Cross-covariance S = sum w_i b'_i a'_i^T (Horn's M with the "left" set b and the "right"
  // set a, since R maps b onto a).
  Eigen::Matrix3d S = Eigen::Matrix3d::Zero();
  for (std::size_t i = 0; i < a.size(); ++i) {
    S += weightAt(w, i) * (b[i] - cb) * (a[i] - ca).transpose();
  }
  const double Sxx = S(0, 0), Sxy = S(0, 1), Sxz = S(0, 2);
  const double Syx = S(1, 0), Syy = S(1, 1), Syz = S(1, 2);
  const double Szx = S(2, 0), Szy = S(2, 1), Szz = S(2, 2);
  Eigen::Matrix4d N;
  N << Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx,  //
      Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz,   //
      Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy,  //
      Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz;
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix4d> es(N);
  if (es.info() != Eigen::Success) return false;
  const Eigen::Vector4d q = es.eigenvectors().col(3);  // largest eigenvalue (sorted ascending)
  const Eigen::Quaterniond quat(q(0), q(1), q(2), q(3));
  const Eigen::Matrix3d R = quat.normalized().toRotationMatrix();
  T_A_B->setIdentity();
  T_A_B->linear() = R;
  T_A_B->translation() = ca - R * cb;
  return true;
}

double rmsOf(const PointList3d& a, const PointList3d& b, const Eigen::Isometry3d& T,
             const std::vector<bool>* mask) {
  double s = 0;
  std::size_t n = 0;
  for (std::size_t i = 0; i < a.size(); ++i) {
    if (mask && !(*mask)[i]) continue;
    s += (a[i] - T * b[i]).squaredNorm();
    ++n;
  }
  return n ? std::sqrt(s / static_cast<double>(n)) : 0.0;
}

}  // namespace

StatusOr<AbsoluteOrientationResult> absoluteOrientation(const PointList3d& points_a,
                                                        const PointList3d& points_b,
                                                        const std::vector<double>& weights) {
  if (Status s = checkPoints(points_a, "points_a"); !s) return s;
  if (Status s = checkPoints(points_b, "points_b"); !s) return s;
  if (points_a.size() != points_b.size()) {
    return Status::invalidArgument("points_b", "has " + std::to_string(points_b.size()) +
                                                   " points, points_a has " +
                                                   std::to_string(points_a.size()));
  }
  if (Status s = checkWeights(weights, points_a.size()); !s) return s;
  const Eigen::Vector3d ca = centroid(points_a, weights), cb = centroid(points_b, weights);
  if (collinear(points_a, weights, ca)) {
    return Status::invalidArgument("points_a", "points are collinear (degenerate)");
  }
  if (collinear(points_b, weights, cb)) {
    return Status::invalidArgument("points_b", "points are collinear (degenerate)");
  }
  AbsoluteOrientationResult r;
  if (!hornUnchecked(points_a, points_b, weights, &r.T_A_B)) {
    return Status::invalidArgument("points_b", "eigen-decomposition failed");
  }
  r.rms_m = rmsOf(points_a, points_b, r.T_A_B, nullptr);
  return r;
}

Status RansacOptions::validate(std::size_t num_points) const {
  if (!(inlier_threshold_m > 0) || !std::isfinite(inlier_threshold_m)) {
    return Status::invalidArgument("inlier_threshold_m", "must be positive and finite");
  }
  if (!(mahalanobis_threshold_sq > 0) || !std::isfinite(mahalanobis_threshold_sq)) {
    return Status::invalidArgument("mahalanobis_threshold_sq", "must be positive and finite");
  }
  if (!(confidence > 0 && confidence < 1)) {
    return Status::invalidArgument("confidence", "must be in (0, 1)");
  }
  if (min_iterations < 1) return Status::invalidArgument("min_iterations", "must be >= 1");
  if (max_iterations < min_iterations) {
    return Status::invalidArgument("max_iterations", "must be >= min_iterations");
  }
  if (refine_iterations < 0) return Status::invalidArgument("refine_iterations", "must be >= 0");
  if (cov_a.empty() != cov_b.empty()) {
    return Status::invalidArgument(cov_a.empty() ? "cov_a" : "cov_b",
                                   "cov_a and cov_b must both be given or both be empty");
  }
  if (Status s = checkCovs(cov_a, num_points, "cov_a"); !s) return s;
  if (Status s = checkCovs(cov_b, num_points, "cov_b"); !s) return s;
  return Status::ok();
}

StatusOr<RansacResult> ransacAbsoluteOrientation(const PointList3d& points_a,
                                                 const PointList3d& points_b,
                                                 const RansacOptions& options) {
  if (Status s = checkPoints(points_a, "points_a"); !s) return s;
  if (Status s = checkPoints(points_b, "points_b"); !s) return s;
  const std::size_t n = points_a.size();
  if (points_b.size() != n) {
    return Status::invalidArgument("points_b", "has " + std::to_string(points_b.size()) +
                                                   " points, points_a has " + std::to_string(n));
  }
  if (Status s = options.validate(n); !s) return s;
  const bool mahalanobis = !options.cov_a.empty();

  // Inlier test of one point under a hypothesis.
  auto isInlier = [&](const Eigen::Isometry3d& T, std::size_t i) {
    const Eigen::Vector3d r = points_a[i] - T * points_b[i];
    if (!mahalanobis) return r.norm() <= options.inlier_threshold_m;
    const Eigen::Matrix3d& R = T.linear();
    const Eigen::Matrix3d C = options.cov_a[i] + R * options.cov_b[i] * R.transpose();
    Eigen::LDLT<Eigen::Matrix3d> ldlt(C);
    if (ldlt.info() != Eigen::Success || !ldlt.isPositive()) return false;
    const double d2 = r.dot(ldlt.solve(r));
    return std::isfinite(d2) && d2 <= options.mahalanobis_threshold_sq;
  };
  auto consensus = [&](const Eigen::Isometry3d& T, std::vector<bool>* mask) {
    std::size_t count = 0;
    for (std::size_t i = 0; i < n; ++i) {
      const bool in = isInlier(T, i);
      (*mask)[i] = in;
      count += in ? 1 : 0;
    }
    return count;
  };

  std::mt19937_64 rng(options.seed);
  std::uniform_int_distribution<std::size_t> pick(0, n - 1);
  std::vector<bool> best_mask(n, false), mask(n, false);
  std::size_t best_count = 0;
  Eigen::Isometry3d best_T = Eigen::Isometry3d::Identity();
  PointList3d sa(3), sb(3);
  int needed = options.max_iterations;
  int it = 0;
  const std::vector<double> no_weights;
  for (; it < std::max(options.min_iterations, std::min(needed, options.max_iterations)); ++it) {
    // Three distinct indices.
    std::size_t idx[3];
    idx[0] = pick(rng);
    do {
      idx[1] = pick(rng);
    } while (idx[1] == idx[0]);
    do {
      idx[2] = pick(rng);
    } while (idx[2] == idx[0] || idx[2] == idx[1]);
    for (int k = 0; k < 3; ++k) {
      sa[static_cast<std::size_t>(k)] = points_a[idx[k]];
      sb[static_cast<std::size_t>(k)] = points_b[idx[k]];
    }
    Eigen::Isometry3d T;
    if (!hornUnchecked(sa, sb, no_weights, &T)) continue;  // collinear subset
    const std::size_t count = consensus(T, &mask);
    if (count > best_count) {
      best_count = count;
      best_T = T;
      best_mask = mask;
      // Adaptive count (standard RANSAC stopping rule): k = log(1-p) / log(1-w^3).
      const double w = static_cast<double>(count) / static_cast<double>(n);
      const double w3 = w * w * w;
      if (w3 >= 1.0) {
        needed = 0;
      } else {
        const double k = std::log(1.0 - options.confidence) / std::log(1.0 - w3);
        needed = k >= static_cast<double>(options.max_iterations) ? options.max_iterations
                                                                  : static_cast<int>(std::ceil(k));
      }
    }
  }
  if (best_count < 3) {
    return Status::invalidArgument("points_b",
                                   "no 3-point hypothesis reached 3 inliers (all collinear or "
                                   "no consistent subset)");
  }

  // Refinement on all inliers, re-test, until the inlier set is stable.
  for (int r = 0; r < options.refine_iterations; ++r) {
    PointList3d ia, ib;
    for (std::size_t i = 0; i < n; ++i) {
      if (best_mask[i]) {
        ia.push_back(points_a[i]);
        ib.push_back(points_b[i]);
      }
    }
    Eigen::Isometry3d T;
    if (!hornUnchecked(ia, ib, no_weights, &T)) break;
    const std::size_t count = consensus(T, &mask);
    best_T = T;
    if (mask == best_mask || count < 3) break;
    best_mask = mask;
    best_count = count;
  }

  RansacResult res;
  res.T_A_B = best_T;
  res.inliers = best_mask;
  res.num_inliers = best_count;
  res.inlier_ratio = static_cast<double>(best_count) / static_cast<double>(n);
  res.rms_m = rmsOf(points_a, points_b, best_T, &best_mask);
  res.iterations = it;
  return res;
}

StatusOr<PoseCovariance6d> poseCovariance(const Eigen::Isometry3d& T_A_B,
                                          const PointList3d& points_b, const PointCovList3d& cov_a,
                                          const PointCovList3d& cov_b,
                                          const std::vector<double>& weights) {
  if (!T_A_B.matrix().allFinite() ||
      (T_A_B.linear() * T_A_B.linear().transpose() - Eigen::Matrix3d::Identity())
              .cwiseAbs()
              .maxCoeff() > 1e-6) {
    return Status::invalidArgument("T_A_B", "is not finite or its rotation is not orthonormal");
  }
  if (Status s = checkPoints(points_b, "points_b"); !s) return s;
  const std::size_t n = points_b.size();
  if (Status s = checkCovs(cov_a, n, "cov_a"); !s) return s;
  if (Status s = checkCovs(cov_b, n, "cov_b"); !s) return s;
  if (Status s = checkWeights(weights, n); !s) return s;
  const Eigen::Matrix3d R = T_A_B.linear();
  // 002 Eq. (5) with the block structure exploited: M^T W M = sum w_i M_i^T M_i and
  // M^T W C_y W M = sum w_i^2 M_i^T C_y,i M_i, so C_d = H^-1 (sum ...) H^-1.
  Eigen::Matrix<double, 6, 6> H = Eigen::Matrix<double, 6, 6>::Zero();
  Eigen::Matrix<double, 6, 6> G = Eigen::Matrix<double, 6, 6>::Zero();
  for (std::size_t i = 0; i < n; ++i) {
    Eigen::Matrix<double, 3, 6> M;
    M.leftCols<3>() = -Eigen::Matrix3d::Identity();
    M.rightCols<3>() = skew(R * points_b[i]);  // d(-Exp(dθ) R b)/dθ = [R b]x
    Eigen::Matrix3d Cy = Eigen::Matrix3d::Zero();
    if (!cov_a.empty()) Cy += cov_a[i];
    if (!cov_b.empty()) Cy += R * cov_b[i] * R.transpose();
    const double w = weightAt(weights, i);
    H += w * M.transpose() * M;
    G += w * w * M.transpose() * Cy * M;
  }
  Eigen::FullPivLU<Eigen::Matrix<double, 6, 6>> lu(H);
  if (lu.rank() < 6) {
    return Status::invalidArgument("points_b", "pose is unobservable (collinear points)");
  }
  const Eigen::Matrix<double, 6, 6> Hinv = lu.inverse();
  PoseCovariance6d C = Hinv * G * Hinv.transpose();
  return PoseCovariance6d(0.5 * (C + C.transpose()));
}

namespace {
// Chi-square CDFs with 3 and 5 degrees of freedom (closed forms for odd dof).
double chi2Cdf3(double x) {
  if (!(x > 0)) return 0.0;
  if (x > 200) return 1.0;  // 1 - 1e-42: and (x/2)^1.5 exp(-x/2) below stays finite
  return std::erf(std::sqrt(0.5 * x)) - std::sqrt(2.0 * x / M_PI) * std::exp(-0.5 * x);
}
double chi2Cdf5(double x) {
  if (!(x > 0)) return 0.0;
  if (x > 200) return 1.0;
  // P(chi2_{k+2} <= x) = P(chi2_k <= x) - (x/2)^(k/2) exp(-x/2) / Gamma(k/2 + 1), k = 3.
  return chi2Cdf3(x) - std::pow(0.5 * x, 1.5) * std::exp(-0.5 * x) / std::tgamma(2.5);
}
}  // namespace

double aPosterioriVarianceFactor(double residual_chi2, std::size_t num_points, double gate_chi2) {
  if (num_points < 3 || !std::isfinite(residual_chi2) || residual_chi2 < 0) return 0.0;
  const double m = residual_chi2 / static_cast<double>(3 * num_points - 6);
  if (!(m > 0) || !(gate_chi2 > 0) || !std::isfinite(gate_chi2)) return m;
  // m = k rho(g / k) with rho(x) = F5(x) / F3(x), the truncated chi-square's mean over 3;
  // k -> m / rho(g / k) increases monotonically to the root from k = m.
  const double cap = 1e3 * m;
  double k = m;
  for (int it = 0; it < 100; ++it) {
    const double x = gate_chi2 / k;
    const double f3 = chi2Cdf3(x);
    if (!(f3 > 1e-300)) return cap;
    const double next = std::min(cap, m * f3 / chi2Cdf5(x));
    if (!std::isfinite(next)) return cap;
    if (std::abs(next - k) <= 1e-10 * k) return next;
    k = next;
  }
  return k;
}

PoseCovariance6d composePoseCovariance(const Eigen::Isometry3d& T_1, const PoseCovariance6d& C_1,
                                       const Eigen::Isometry3d& T_2, const PoseCovariance6d& C_2) {
  // T_1' T_2' = (Exp(θ1) R1 Exp(θ2) R2, Exp(θ1) R1 (t2 + δt2) + t1 + δt1); to first order the
  // rotation error is θ1 + R1 θ2 and the translation error δt1 - [R1 t2]x θ1 + R1 δt2.
  const Eigen::Matrix3d R1 = T_1.linear();
  Eigen::Matrix<double, 6, 6> J1 = Eigen::Matrix<double, 6, 6>::Identity();
  J1.block<3, 3>(0, 3) = -skew(R1 * T_2.translation());
  Eigen::Matrix<double, 6, 6> J2 = Eigen::Matrix<double, 6, 6>::Zero();
  J2.block<3, 3>(0, 0) = R1;
  J2.block<3, 3>(3, 3) = R1;
  const PoseCovariance6d C = J1 * C_1 * J1.transpose() + J2 * C_2 * J2.transpose();
  return 0.5 * (C + C.transpose());
}

Eigen::Isometry3d perturbPose(const Eigen::Isometry3d& T, const Eigen::Matrix<double, 6, 1>& xi) {
  const Eigen::Vector3d w = xi.tail<3>();
  const double angle = w.norm();
  const Eigen::Matrix3d dR = angle > 0 ? Eigen::AngleAxisd(angle, w / angle).toRotationMatrix()
                                       : Eigen::Matrix3d::Identity();
  Eigen::Isometry3d out = Eigen::Isometry3d::Identity();
  out.linear() = dR * T.linear();
  out.translation() = T.translation() + xi.head<3>();
  return out;
}

Eigen::Matrix<double, 6, 1> poseDifference(const Eigen::Isometry3d& T_pert,
                                           const Eigen::Isometry3d& T) {
  Eigen::Matrix<double, 6, 1> xi;
  xi.head<3>() = T_pert.translation() - T.translation();
  const Eigen::AngleAxisd aa(Eigen::Matrix3d(T_pert.linear() * T.linear().transpose()));
  xi.tail<3>() = aa.angle() * aa.axis();
  return xi;
}

}  // namespace adit::tracking
