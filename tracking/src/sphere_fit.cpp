#include "adit/tracking/sphere_fit.hpp"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>

namespace adit::tracking {

namespace {

Status checkPoints(std::span<const Eigen::Vector3d> points) {
  if (points.size() < 4) return Status::invalidArgument("points", "a sphere needs at least 4");
  for (const Eigen::Vector3d& p : points) {
    if (!p.allFinite()) return Status::invalidArgument("points", "non-finite point");
  }
  return Status::ok();
}

Status degenerate(const char* why) {
  return Status(StatusCode::kFailedPrecondition, why, "points");
}

// Residual statistics of the used points.
void summarise(std::span<const Eigen::Vector3d> points, SphereFit& fit) {
  double sum2 = 0;
  fit.used = 0;
  fit.max_outside_m = fit.max_inside_m = 0;
  for (std::size_t i = 0; i < points.size(); ++i) {
    if (!fit.inlier[i]) continue;
    const double e = (points[i] - fit.centre).norm() - fit.radius_m;
    sum2 += e * e;
    ++fit.used;
    fit.max_outside_m = std::max(fit.max_outside_m, e);
    fit.max_inside_m = std::max(fit.max_inside_m, -e);
  }
  fit.rms_m = fit.used > 0 ? std::sqrt(sum2 / static_cast<double>(fit.used)) : 0.0;
}

StatusOr<SphereFit> algebraic(std::span<const Eigen::Vector3d> points,
                              const std::vector<char>& use) {
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  std::size_t n = 0;
  for (std::size_t i = 0; i < points.size(); ++i) {
    if (!use[i]) continue;
    mean += points[i];
    ++n;
  }
  if (n < 4) return degenerate("fewer than 4 points left");
  mean /= static_cast<double>(n);
  // Normal equations of [2 q^T, 1] (c', k) = |q|^2 with q = p - mean, c' = c - mean,
  // k = r^2 - |c'|^2; the scale is about the sphere's size, so they stay well conditioned.
  Eigen::Matrix4d A = Eigen::Matrix4d::Zero();
  Eigen::Vector4d b = Eigen::Vector4d::Zero();
  double scale2 = 0;
  for (std::size_t i = 0; i < points.size(); ++i) {
    if (!use[i]) continue;
    const Eigen::Vector3d q = points[i] - mean;
    const Eigen::Vector4d row(2 * q.x(), 2 * q.y(), 2 * q.z(), 1.0);
    A += row * row.transpose();
    b += row * q.squaredNorm();
    scale2 += q.squaredNorm();
  }
  scale2 /= static_cast<double>(n);
  if (!(scale2 > 0)) return degenerate("all points coincide");
  // Coplanar or collinear points leave the normal equations (nearly) singular: compare the
  // smallest eigenvalue with the spread after scaling the unknowns to unit size.
  const Eigen::Vector4d s(std::sqrt(scale2), std::sqrt(scale2), std::sqrt(scale2), scale2);
  const Eigen::Matrix4d As = s.asDiagonal() * A * s.asDiagonal();
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix4d> eig(As);
  if (eig.eigenvalues()(0) < 1e-9 * eig.eigenvalues()(3)) {
    return degenerate("the points do not determine a sphere (coplanar or collinear)");
  }
  const Eigen::Vector4d x = A.ldlt().solve(b);
  SphereFit fit;
  fit.centre = mean + x.head<3>();
  const double r2 = x(3) + x.head<3>().squaredNorm();
  if (!(r2 > 0) || !std::isfinite(r2)) return degenerate("no real sphere fits the points");
  fit.radius_m = std::sqrt(r2);
  fit.inlier = use;
  return fit;
}

// Gauss-Newton on e_i = |p_i - c| - r over the used points; Jacobian d e_i / d(c, r) =
// (-(p_i - c)^T / |p_i - c|, -1).
void gaussNewton(std::span<const Eigen::Vector3d> points, const SphereFitOptions& options,
                 SphereFit& fit) {
  for (int it = 0; it < options.max_iterations; ++it) {
    Eigen::Matrix4d H = Eigen::Matrix4d::Zero();
    Eigen::Vector4d g = Eigen::Vector4d::Zero();
    for (std::size_t i = 0; i < points.size(); ++i) {
      if (!fit.inlier[i]) continue;
      const Eigen::Vector3d d = points[i] - fit.centre;
      const double len = d.norm();
      if (!(len > 0)) continue;
      Eigen::Vector4d J;
      J.head<3>() = -d / len;
      J(3) = -1;
      const double e = len - fit.radius_m;
      H += J * J.transpose();
      g += J * e;
    }
    const Eigen::Vector4d step = -H.ldlt().solve(g);
    if (!step.allFinite()) break;
    fit.centre += step.head<3>();
    fit.radius_m += step(3);
    ++fit.iterations;
    if (step.norm() < options.convergence_m) break;
  }
}

}  // namespace

Status SphereFitOptions::validate() const {
  if (max_iterations < 1) return Status::invalidArgument("max_iterations", "must be >= 1");
  if (!(convergence_m >= 0)) return Status::invalidArgument("convergence_m", "must be >= 0");
  if (!(outlier_sigma_factor >= 0) || !std::isfinite(outlier_sigma_factor)) {
    return Status::invalidArgument("outlier_sigma_factor", "must be finite and >= 0");
  }
  if (!(min_outlier_threshold_m >= 0) || !std::isfinite(min_outlier_threshold_m)) {
    return Status::invalidArgument("min_outlier_threshold_m", "must be finite and >= 0");
  }
  if (outlier_rounds < 0) return Status::invalidArgument("outlier_rounds", "must be >= 0");
  return Status::ok();
}

StatusOr<SphereFit> fitSphereAlgebraic(std::span<const Eigen::Vector3d> points) {
  if (Status s = checkPoints(points); !s) return s;
  auto fit = algebraic(points, std::vector<char>(points.size(), 1));
  if (!fit) return fit.status();
  summarise(points, *fit);
  return fit;
}

StatusOr<SphereFit> fitSphere(std::span<const Eigen::Vector3d> points,
                              const SphereFitOptions& options) {
  if (Status s = checkPoints(points); !s) return s;
  if (Status s = options.validate(); !s) {
    return Status::invalidArgument("options." + s.field(), s.message());
  }
  auto start = algebraic(points, std::vector<char>(points.size(), 1));
  if (!start) return start.status();
  SphereFit fit = std::move(*start);
  gaussNewton(points, options, fit);
  // Inliers of the current fit: |e_i| within the threshold from the robust scale of all points'
  // residuals (outliers of an earlier round may return).
  const auto inliers = [&](std::vector<char>& use) {
    std::vector<double> abs_e(points.size());
    for (std::size_t i = 0; i < points.size(); ++i) {
      abs_e[i] = std::abs((points[i] - fit.centre).norm() - fit.radius_m);
    }
    std::vector<double> sorted = abs_e;
    std::nth_element(sorted.begin(), sorted.begin() + static_cast<long>(sorted.size() / 2),
                     sorted.end());
    const double sigma = 1.4826 * sorted[sorted.size() / 2];
    const double threshold =
        std::max(options.outlier_sigma_factor * sigma, options.min_outlier_threshold_m);
    use.assign(points.size(), 0);
    std::size_t n = 0;
    for (std::size_t i = 0; i < points.size(); ++i) {
      use[i] = abs_e[i] <= threshold ? 1 : 0;
      n += static_cast<std::size_t>(use[i]);
    }
    return n;
  };
  if (options.outlier_sigma_factor > 0) {
    std::vector<char> use;
    for (int round = 0; round < options.outlier_rounds; ++round) {
      if (inliers(use) < 4) return degenerate("outlier rejection leaves fewer than 4 points");
      if (use == fit.inlier) break;
      fit.inlier = use;
      gaussNewton(points, options, fit);
    }
    // The points reported as used are the inliers of the final fit, so the residual figures
    // never include a point the rule rejects (the last refit may have moved the sphere).
    if (inliers(use) < 4) return degenerate("outlier rejection leaves fewer than 4 points");
    fit.inlier = std::move(use);
  }
  summarise(points, fit);
  return fit;
}

}  // namespace adit::tracking
