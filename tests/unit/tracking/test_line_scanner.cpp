// The line path's fast kernels against the implementations they replaced, on the same input:
// the closed-form Jacobian of the midpoint against its central differences (the covariance).
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <cmath>
#include <cstdint>
#include <map>
#include <random>
#include <tuple>
#include <vector>

#include "adit/tracking/calibration.hpp"
#include "adit/tracking/camera.hpp"
#include "adit/tracking/laser_line.hpp"

namespace adit::tracking {
namespace {

// ----- The midpoint's covariance: closed-form Jacobian vs central differences -----

CameraModel distortedCamera(const std::string& name, double fx) {
  CameraModel c;
  c.name = name;
  c.width_px = 2592;
  c.height_px = 1944;
  c.fx_px = fx;
  c.fy_px = fx * 1.002;
  c.cx_px = 1290.5;
  c.cy_px = 975.0;
  c.distortion = {-0.11, 0.04, 0.0008, -0.0005, 0.002};
  return c;
}

TEST(LineTriangulation, ClosedFormJacobianEqualsCentralDifferences) {
  StereoRig rig;
  rig.name = "scanner";
  rig.left = distortedCamera("left", 3100);
  rig.right = distortedCamera("right", 3120);
  rig.T_L_R.linear() = (Eigen::AngleAxisd(-28 * M_PI / 180, Eigen::Vector3d::UnitY()) *
                        Eigen::AngleAxisd(0.3 * M_PI / 180, Eigen::Vector3d::UnitX()))
                           .toRotationMatrix();
  rig.T_L_R.translation() = Eigen::Vector3d(0.2, 0.001, 0.05);
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  std::vector<StereoCorrespondence> pairs;
  for (int i = 0; i < 500; ++i) {
    const Eigen::Vector3d p_L(0.1 + 0.08 * u(rng), 0.15 * u(rng), 0.25 + 0.2 * (1 + u(rng)));
    StereoCorrespondence c;
    c.left_px = rig.left.project(p_L);
    // Off the exact correspondence by up to 0.2 px (skew rays, as measured centres are).
    c.right_px =
        rig.right.project(rig.T_L_R.inverse() * p_L) + Eigen::Vector2d(0.2 * u(rng), 0.2 * u(rng));
    c.left_sigma_px = 0.03 + 0.02 * (1 + u(rng));
    c.right_sigma_px = 0.05;
    pairs.push_back(c);
  }
  TriangulationOptions closed, central;
  central.jacobian = TriangulationOptions::Jacobian::kCentralDifference;
  auto a = triangulateCorrespondences(rig, pairs, closed);
  auto b = triangulateCorrespondences(rig, pairs, central);
  ASSERT_TRUE(a.isOk() && b.isOk());
  ASSERT_EQ(a->points.size(), b->points.size());
  ASSERT_GT(a->points.size(), 450u);
  double worst = 0;
  for (std::size_t k = 0; k < a->points.size(); ++k) {
    // The point is not touched; the covariance equal to O(h^2) of the differences.
    EXPECT_EQ(a->points[k].p_L, b->points[k].p_L);
    const double rel = (a->points[k].cov_L - b->points[k].cov_L).norm() / b->points[k].cov_L.norm();
    worst = std::max(worst, rel);
    EXPECT_LT(rel, 1e-6) << k;
    EXPECT_LT((a->points[k].cov_L - a->points[k].cov_L.transpose()).norm(), 1e-30);
  }
  // The closed form is not a copy of the differences: they differ by the O(h^2) term.
  EXPECT_GT(worst, 0.0);
  TriangulationOptions bad;
  bad.jacobian = static_cast<TriangulationOptions::Jacobian>(7);
  EXPECT_EQ(bad.validate().field(), "jacobian");
}

}  // namespace
}  // namespace adit::tracking
