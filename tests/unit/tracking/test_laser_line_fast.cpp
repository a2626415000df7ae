// The line_speed step's fast paths against the paths they replace, with the same answers:
//  - the windowed extraction (with its row prefetches and the shortened second-peak scan)
//    against the full-row reference on random images of widths around the vector and group
//    sizes, backgrounds from 0 to 250, no / one / two stripes and flares;
//  - triangulateStripe's four-lane triangulation (closed-form Jacobian) against the scalar
//    triangulateOne (the kCentralDifference Jacobian runs it per point): the same outcomes,
//    points and reprojection errors, with rejections by depth and by reprojection.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <opencv2/core.hpp>
#include <random>
#include <string>
#include <vector>

#include "adit/tracking/calibration.hpp"
#include "adit/tracking/laser_line.hpp"
#include "curved_stripe.hpp"
#include "scanner_rig.hpp"

namespace adit::tracking {
namespace {

// Rows with a stripe (or none, or two), a background from 0 to 250 (0: the count against
// "> -1"), noise, and now and then a saturated flare.
cv::Mat randomImage(std::mt19937& rng, int width, int rows) {
  cv::Mat im(rows, width, CV_8UC1);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  std::normal_distribution<double> n(0.0, 1.0);
  const double bg = u(rng) < 0.2 ? 0.0 : 250.0 * u(rng) * u(rng);
  const double sigma = 0.5 + 3 * u(rng);
  for (int r = 0; r < rows; ++r) {
    const int stripes = u(rng) < 0.1 ? 0 : (u(rng) < 0.1 ? 2 : 1);
    std::vector<double> c(static_cast<std::size_t>(stripes)), a(c.size());
    for (std::size_t s = 0; s < c.size(); ++s) {
      c[s] = (width - 1) * u(rng);
      a[s] = 5 + 200 * u(rng);
    }
    const bool flare = u(rng) < 0.05;
    for (int x = 0; x < width; ++x) {
      double v = bg + sigma * n(rng);
      for (std::size_t s = 0; s < c.size(); ++s)
        v += a[s] * std::exp(-0.5 * (x - c[s]) * (x - c[s]) / (2.1 * 2.1));
      if (flare && std::abs(x - width / 2) < 8) v = 255;
      im.at<std::uint8_t>(r, x) = static_cast<std::uint8_t>(std::clamp(std::round(v), 0.0, 255.0));
    }
  }
  return im;
}

TEST(LaserLineFast, WindowedEqualsFullRowOnRandomImagesOfEveryWidthClass) {
  std::mt19937 rng(11);
  int compared = 0;
  for (int width :
       {3, 20, 31, 33, 63, 64, 65, 127, 128, 129, 191, 255, 256, 257, 640, 1000, 2592}) {
    for (int rep = 0; rep < 3; ++rep) {
      const cv::Mat im = randomImage(rng, width, 48);
      LineExtractionOptions windowed, full;
      full.windowed = false;
      auto a = extractLaserLine(im, windowed);
      auto f = extractLaserLine(im, full);
      ASSERT_TRUE(a.isOk() && f.isOk());
      EXPECT_EQ(a->rejected, f->rejected) << "width " << width;
      ASSERT_EQ(a->points.size(), f->points.size()) << "width " << width;
      for (std::size_t i = 0; i < f->points.size(); ++i) {
        const LinePoint &p = a->points[i], &q = f->points[i];
        EXPECT_EQ(p.row, q.row);
        EXPECT_NEAR(p.col_px, q.col_px, 1e-9) << "width " << width << " row " << p.row;
        EXPECT_EQ(p.background_dn, q.background_dn);
        EXPECT_EQ(p.peak_dn, q.peak_dn);
        EXPECT_NEAR(p.width_px, q.width_px, 1e-12);
        EXPECT_NEAR(p.sigma_px, q.sigma_px, 1e-12);
      }
      compared += static_cast<int>(a->points.size());
      if (::testing::Test::HasFailure()) return;
    }
  }
  EXPECT_GT(compared, 1000);
}

// The four-lane path (closed-form Jacobian, the default) and the scalar one (the central
// differences run triangulateOne per point) on stripes paired through the rectification of a
// slightly rotated rig (the paired rays then miss each other by up to a few tenths of a pixel:
// rejections under the tighter reprojection limits), with a depth limit through the surface
// (depth rejections), and point counts that are not multiples of four.
TEST(LaserStereoBatch, SameOutcomesAndPointsAsTheScalarPath) {
  const StereoRig rig = test::scannerRig();
  StereoRig rotated = rig;
  rotated.T_L_R.linear() =
      rig.T_L_R.linear() * Eigen::AngleAxisd(0.01 * M_PI / 180, Eigen::Vector3d::UnitZ());
  RectificationOptions ro;
  ro.alpha = 1;
  auto rect = computeRectification(rotated, ro);
  ASSERT_TRUE(rect.isOk()) << rect.status().toString();
  std::size_t rejected_reprojection = 0, rejected_depth = 0, points = 0;
  for (int samples : {2001, 4002, 5003, 9007}) {
    const auto sigma = [](double r) { return 0.04 + 0.01 * std::abs(std::sin(r)); };
    const LineExtractionResult left =
        test::curvedStripeCentres(rig.left, Eigen::Isometry3d::Identity(), 0.12, samples, sigma);
    const LineExtractionResult right =
        test::curvedStripeCentres(rig.right, rig.T_L_R.inverse(), 0.12, samples, sigma);
    for (const auto& [min_depth, max_px] : std::vector<std::pair<double, double>>{{1e-3, 0.5},
                                                                                  {0.35, 0.5},
                                                                                  {0.36, 0.5},
                                                                                  {1e-3, 0.08},
                                                                                  {1e-3, 0.07},
                                                                                  {1e-3, 0.06},
                                                                                  {0.36, 0.07}}) {
      TriangulationOptions lanes;
      lanes.min_depth_m = min_depth;
      lanes.max_reprojection_px = max_px;
      TriangulationOptions scalar = lanes;
      scalar.jacobian = TriangulationOptions::Jacobian::kCentralDifference;
      TriangulationResult a, b;
      ASSERT_TRUE(triangulateStripe(rig, *rect, left, right, lanes, a).isOk());
      ASSERT_TRUE(triangulateStripe(rig, *rect, left, right, scalar, b).isOk());
      EXPECT_EQ(a.unpaired, b.unpaired);
      EXPECT_EQ(a.rejected_reprojection, b.rejected_reprojection);
      EXPECT_EQ(a.rejected_depth, b.rejected_depth);
      ASSERT_EQ(a.points.size(), b.points.size());
      for (std::size_t k = 0; k < a.points.size(); ++k) {
        const StripePoint3 &p = a.points[k], &q = b.points[k];
        EXPECT_EQ(p.index, q.index);
        EXPECT_LT((p.p_L - q.p_L).norm(), 1e-12);
        EXPECT_NEAR(p.reprojection_left_px, q.reprojection_left_px, 1e-9);
        EXPECT_NEAR(p.reprojection_right_px, q.reprojection_right_px, 1e-9);
        // The Jacobians differ by the central differences' O(h^2) (a relative 1e-8).
        EXPECT_LT((p.cov_L - q.cov_L).norm(), 1e-6 * q.cov_L.norm());
      }
      rejected_reprojection += a.rejected_reprojection;
      rejected_depth += a.rejected_depth;
      points += a.points.size();
    }
  }
  EXPECT_GT(points, 5000u);
  std::printf("points %zu, rejected by reprojection %zu, by depth %zu\n", points,
              rejected_reprojection, rejected_depth);
  EXPECT_GT(rejected_reprojection, 500u);
  EXPECT_GT(rejected_depth, 500u);
}

}  // namespace
}  // namespace adit::tracking
