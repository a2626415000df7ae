// fitSphere (sphere_fit.hpp): exact answers on points of a known sphere, the bias of the
// algebraic fit on a noisy cap that the geometric fit removes, outliers, and bad input.
#include "adit/tracking/sphere_fit.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <numbers>
#include <random>

namespace adit::tracking {
namespace {

// Points on the cap of a sphere within `max_polar_rad` of +z (polar angle from the top), as a
// laser scanner looking down sees a ball resting on a plate.
std::vector<Eigen::Vector3d> capPoints(const Eigen::Vector3d& c, double r, double max_polar_rad,
                                       int n, double noise_m, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> U(0, 1);
  std::normal_distribution<double> N(0, 1);
  std::vector<Eigen::Vector3d> pts;
  const double zmin = std::cos(max_polar_rad);
  for (int i = 0; i < n; ++i) {
    const double z = zmin + (1 - zmin) * U(rng);  // uniform on the cap's area
    const double phi = 2 * std::numbers::pi * U(rng);
    const double s = std::sqrt(1 - z * z);
    const Eigen::Vector3d dir(s * std::cos(phi), s * std::sin(phi), z);
    pts.push_back(c + (r + noise_m * N(rng)) * dir);
  }
  return pts;
}

TEST(SphereFit, ExactPointsGiveTheSphere) {
  const Eigen::Vector3d c(0.1234, -0.5, 0.02003);
  const double r = 0.020030;
  const auto pts = capPoints(c, r, 0.4 * std::numbers::pi, 200, 0.0, 1);
  auto fit = fitSphere(pts);
  ASSERT_TRUE(fit.isOk()) << fit.status().toString();
  EXPECT_LT((fit->centre - c).norm(), 1e-12);
  EXPECT_NEAR(fit->radius_m, r, 1e-12);
  EXPECT_LT(fit->maxAbsResidual(), 1e-12);
  EXPECT_EQ(fit->used, pts.size());
  // The algebraic fit is exact on exact points too.
  auto alg = fitSphereAlgebraic(pts);
  ASSERT_TRUE(alg.isOk());
  EXPECT_LT((alg->centre - c).norm(), 1e-10);
  EXPECT_NEAR(alg->radius_m, r, 1e-10);
}

TEST(SphereFit, FourPointsDetermineTheSphere) {
  const Eigen::Vector3d c(1, 2, 3);
  const std::vector<Eigen::Vector3d> pts = {
      c + Eigen::Vector3d(2, 0, 0), c + Eigen::Vector3d(0, 2, 0), c + Eigen::Vector3d(0, 0, 2),
      c - Eigen::Vector3d(0, 0, 2)};
  auto fit = fitSphere(pts);
  ASSERT_TRUE(fit.isOk()) << fit.status().toString();
  EXPECT_LT((fit->centre - c).norm(), 1e-12);
  EXPECT_NEAR(fit->radius_m, 2.0, 1e-12);
}

TEST(SphereFit, NoisyCapIsUnbiasedAfterTheGeometricFit) {
  // 30 um noise (a laser scanner's) on a 60-degree cap of a 20 mm ball: the algebraic fit's
  // radius is biased by about noise^2 / r over many points, and on a cap its centre trades
  // against the radius; the geometric fit must get both to a few um.
  const Eigen::Vector3d c(0.0, 0.0, 0.020057);
  const double r = 0.020057;
  const double noise = 30e-6;
  const auto pts = capPoints(c, r, std::numbers::pi / 3, 20000, noise, 2);
  auto fit = fitSphere(pts);
  ASSERT_TRUE(fit.isOk());
  EXPECT_NEAR(fit->radius_m, r, 3e-6);
  EXPECT_LT((fit->centre - c).norm(), 4e-6);
  EXPECT_NEAR(fit->rms_m, noise, 2e-6);
  EXPECT_GT(fit->max_outside_m, 3 * noise);  // about 4 sigma over 20000 points
  EXPECT_LT(fit->max_outside_m, 6 * noise);
  EXPECT_GT(fit->max_inside_m, 3 * noise);
  // The residual of the geometric fit is the minimum: the algebraic one's is not smaller.
  auto alg = fitSphereAlgebraic(pts);
  ASSERT_TRUE(alg.isOk());
  EXPECT_GE(alg->rms_m, fit->rms_m - 1e-12);
}

TEST(SphereFit, OutliersAreRejected) {
  const Eigen::Vector3d c(-0.09, 0.03, 0.02);
  const double r = 0.02;
  auto pts = capPoints(c, r, std::numbers::pi / 3, 2000, 20e-6, 3);
  // 5 % outliers: points 0.5-3 mm off the surface (stray stripe points, the plate).
  std::mt19937_64 rng(4);
  std::uniform_real_distribution<double> U(0.5e-3, 3e-3);
  const std::size_t clean = pts.size();
  for (std::size_t i = 0; i < clean; i += 20) {
    const Eigen::Vector3d dir = (pts[i] - c).normalized();
    pts.push_back(pts[i] + ((i / 20) % 2 ? 1.0 : -1.0) * U(rng) * dir);
  }
  // Without rejection the fit is pulled off.
  auto plain = fitSphere(pts);
  ASSERT_TRUE(plain.isOk());
  EXPECT_GT(plain->maxAbsResidual(), 0.4e-3);
  SphereFitOptions o;
  o.outlier_sigma_factor = 5;
  o.min_outlier_threshold_m = 50e-6;
  auto fit = fitSphere(pts, o);
  ASSERT_TRUE(fit.isOk()) << fit.status().toString();
  EXPECT_EQ(fit->used, clean);
  for (std::size_t i = 0; i < pts.size(); ++i) EXPECT_EQ(fit->inlier[i] != 0, i < clean) << i;
  EXPECT_NEAR(fit->radius_m, r, 3e-6);
  EXPECT_LT((fit->centre - c).norm(), 4e-6);
  EXPECT_LT(fit->maxAbsResidual(), 0.15e-3);
}

TEST(SphereFit, BadInputIsAnError) {
  std::vector<Eigen::Vector3d> three = {Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(1, 0, 0),
                                        Eigen::Vector3d(0, 1, 0)};
  auto a = fitSphere(three);
  ASSERT_FALSE(a.isOk());
  EXPECT_EQ(a.status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(a.status().field(), "points");
  std::vector<Eigen::Vector3d> planar;
  for (int i = 0; i < 50; ++i) planar.push_back(Eigen::Vector3d(0.01 * i, 0.003 * (i % 7), 0.5));
  auto b = fitSphere(planar);
  ASSERT_FALSE(b.isOk());
  EXPECT_EQ(b.status().code(), StatusCode::kFailedPrecondition);
  auto nan = capPoints(Eigen::Vector3d::Zero(), 1, 1, 10, 0, 5);
  nan[3].x() = std::nan("");
  auto c = fitSphere(nan);
  ASSERT_FALSE(c.isOk());
  EXPECT_EQ(c.status().field(), "points");
  SphereFitOptions o;
  o.max_iterations = 0;
  auto d = fitSphere(capPoints(Eigen::Vector3d::Zero(), 1, 1, 10, 0, 6), o);
  ASSERT_FALSE(d.isOk());
  EXPECT_EQ(d.status().field(), "options.max_iterations");
}

}  // namespace
}  // namespace adit::tracking
