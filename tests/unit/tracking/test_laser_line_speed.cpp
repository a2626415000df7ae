// The faster kernels of the laser-line path (bench/run line_speed) against the kernels they
// replaced, which stay selectable as their references:
//  - the DoG in float (LineExtractionOptions::DogArithmetic::kFloat) vs double: sub-pixel
//    centres within 1e-3 px, the same rows found, on synthetic and rendered stripes; the
//    windowed and full-row sources still agree bit for bit in both arithmetics;
//  - the undistortion that stops after a small Newton step
//    (TriangulationOptions::Undistortion::kNewtonStep) vs the confirmed one: the same points
//    over the whole image (borders included) for a strongly distorted rig, the simulator's
//    scanner and the bench's k1 = -0.05, both for correspondences and for stripes.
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
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "curved_stripe.hpp"
#include "rendered_stripes.hpp"
#include "scanner_rig.hpp"

namespace adit::tracking {
namespace {

constexpr double kFloatCentreTolPx = 1e-3;  // the task's bound for the float DoG

// An 8-bit image with one Gaussian stripe per row (random sub-pixel centre, FWHM 4.5-5 px,
// amplitude 30-200 DN over a 10-40 DN background), read noise, every 7th row without a
// stripe. Returns the true centres (NaN for the empty rows).
cv::Mat stripeImage(int width, int rows, std::uint32_t seed, std::vector<double>& truth) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  std::normal_distribution<double> n(0.0, 1.5);
  cv::Mat im(rows, width, CV_8UC1);
  truth.assign(static_cast<std::size_t>(rows), std::nan(""));
  const double bg = 10 + 30 * u(rng);
  for (int r = 0; r < rows; ++r) {
    const bool stripe = r % 7 != 3;
    const double c = 20 + (width - 40) * u(rng);
    const double fwhm = 4.5 + 0.5 * u(rng);
    const double s = fwhm / 2.3548;
    const double amp = 30 + 170 * u(rng);
    if (stripe) truth[static_cast<std::size_t>(r)] = c;
    auto* p = im.ptr<std::uint8_t>(r);
    for (int x = 0; x < width; ++x) {
      double v = bg + n(rng);
      if (stripe) v += amp * std::exp(-0.5 * (x - c) * (x - c) / (s * s));
      p[x] = static_cast<std::uint8_t>(std::clamp(std::lround(v), 0L, 255L));
    }
  }
  return im;
}

// Float vs double on one image: the same rows found and rejected (up to `flips` rows whose
// contrast is within float rounding of a threshold), centres within kFloatCentreTolPx.
// Returns the largest centre difference.
double compareArithmetics(const cv::Mat& im, LineExtractionOptions opt, std::size_t flips,
                          const std::string& what) {
  opt.dog_arithmetic = LineExtractionOptions::DogArithmetic::kFloat;
  auto f = extractLaserLine(im, opt);
  opt.dog_arithmetic = LineExtractionOptions::DogArithmetic::kDouble;
  auto d = extractLaserLine(im, opt);
  EXPECT_TRUE(f.isOk() && d.isOk()) << what;
  if (!f.isOk() || !d.isOk()) return 1e9;
  double worst = 0;
  std::size_t i = 0, k = 0, unmatched = 0;
  while (i < f->points.size() && k < d->points.size()) {
    const LinePoint& a = f->points[i];
    const LinePoint& b = d->points[k];
    if (a.row != b.row) {
      ++unmatched;
      if (a.row < b.row)
        ++i;
      else
        ++k;
      continue;
    }
    worst = std::max(worst, std::abs(a.col_px - b.col_px));
    EXPECT_LE(std::abs(a.col_px - b.col_px), kFloatCentreTolPx) << what << " row " << a.row;
    EXPECT_NEAR(a.sigma_px, b.sigma_px, 1e-4 * b.sigma_px + 1e-9) << what << " row " << a.row;
    EXPECT_NEAR(a.snr, b.snr, 1e-4 * b.snr) << what << " row " << a.row;
    EXPECT_EQ(a.peak_dn, b.peak_dn);
    EXPECT_EQ(a.background_dn, b.background_dn);
    ++i;
    ++k;
  }
  unmatched += (f->points.size() - i) + (d->points.size() - k);
  EXPECT_LE(unmatched, flips) << what;
  EXPECT_GT(f->points.size(), 0u) << what;
  return worst;
}

TEST(LaserLineFloatDog, CentresWithinAThousandthOfAPixelOfTheDoubleKernel) {
  double worst = 0;
  for (int width : {640, 2592}) {
    std::vector<double> truth;
    const cv::Mat im = stripeImage(width, 300, 11u + static_cast<std::uint32_t>(width), truth);
    const double w = compareArithmetics(im, {}, 0, "synthetic " + std::to_string(width));
    worst = std::max(worst, w);
    // Accuracy against the truth is unchanged: the same mean error to 1e-5 px.
    LineExtractionOptions fo, dop;
    dop.dog_arithmetic = LineExtractionOptions::DogArithmetic::kDouble;
    auto f = extractLaserLine(im, fo), d = extractLaserLine(im, dop);
    ASSERT_TRUE(f.isOk() && d.isOk());
    ASSERT_GT(f->points.size(), 200u);
    const auto meanError = [&](const LineExtractionResult& res) {
      double sum = 0;
      for (const LinePoint& p : res.points)
        sum += std::abs(p.col_px - truth[static_cast<std::size_t>(p.row)]);
      return sum / static_cast<double>(res.points.size());
    };
    EXPECT_LT(meanError(*f), 0.05);
    EXPECT_NEAR(meanError(*f), meanError(*d), 1e-5);
    // The full-row reference in both arithmetics too.
    LineExtractionOptions full;
    full.windowed = false;
    worst = std::max(worst, compareArithmetics(im, full, 0, "full row " + std::to_string(width)));
  }
  // Rendered frames of the simulator's scanner (plate and bunny: rows without stripe, curved
  // profiles); near-threshold rows may flip.
  for (const std::string scene_name : {"plate", "bunny"}) {
    auto images = test::renderSweepStripes(scene_name, 640, {0.3, 0.55}, 9);
    ASSERT_TRUE(images.isOk()) << images.status().toString();
    for (const cv::Mat& im : *images)
      worst = std::max(worst, compareArithmetics(im, {}, 2, scene_name));
  }
  std::printf("float vs double DoG: largest centre difference %.2e px\n", worst);
  EXPECT_LE(worst, kFloatCentreTolPx);
}

// The double kernel stays a working reference: windowed and full-row agree bit for bit in it
// (the default float kernel is covered by LaserLineWindowed.*).
TEST(LaserLineFloatDog, DoubleKernelWindowedEqualsFullRow) {
  std::vector<double> truth;
  const cv::Mat im = stripeImage(1296, 200, 5, truth);
  LineExtractionOptions win, full;
  win.dog_arithmetic = full.dog_arithmetic = LineExtractionOptions::DogArithmetic::kDouble;
  full.windowed = false;
  auto a = extractLaserLine(im, win), b = extractLaserLine(im, full);
  ASSERT_TRUE(a.isOk() && b.isOk());
  EXPECT_EQ(a->rejected, b->rejected);
  ASSERT_EQ(a->points.size(), b->points.size());
  ASSERT_GT(a->points.size(), 150u);
  for (std::size_t i = 0; i < a->points.size(); ++i) {
    EXPECT_EQ(a->points[i].row, b->points[i].row);
    EXPECT_EQ(a->points[i].col_px, b->points[i].col_px);
    EXPECT_EQ(a->points[i].sigma_px, b->points[i].sigma_px);
  }
  LineExtractionOptions bad;
  bad.dog_arithmetic = static_cast<LineExtractionOptions::DogArithmetic>(5);
  EXPECT_EQ(bad.validate().field(), "dog_arithmetic");
}

// ----- Undistortion: a small Newton step ends the iteration -----

// The rigs: strong distortion (k1 = -0.11 with tangential terms), the bench's k1 = -0.05 and
// the simulator's scanner with its own default calibration (at 2592 x 1944).
std::vector<std::pair<std::string, StereoRig>> rigs() {
  std::vector<std::pair<std::string, StereoRig>> out;
  out.emplace_back("strong", test::scannerRig());
  out.emplace_back("k1=-0.05", test::scannerRig({-0.05, 0, 0, 0, 0}));
  sim::HandheldScannerConfig hc;
  hc.width_px = 2592;
  hc.height_px = 1944;
  auto scanner = sim::makeHandheldScanner(hc, 0x5CA9);
  if (scanner.isOk()) {
    out.emplace_back("simulator", scanner->rig);
    StereoRig bench = scanner->rig;
    bench.left.distortion.k1 = bench.right.distortion.k1 = -0.05;
    out.emplace_back("simulator k1=-0.05", bench);
  }
  return out;
}

// Correspondences from a grid over the whole left image (every 16 px, the borders included):
// the pixel's ray at 0.35-0.45 m, projected into the right camera (outside its image or not).
std::vector<StereoCorrespondence> gridPairs(const StereoRig& rig) {
  std::vector<StereoCorrespondence> pairs;
  const Eigen::Isometry3d T_R_L = rig.T_L_R.inverse();
  for (int v = 0; v <= rig.left.height_px; v += 16)
    for (int u = 0; u <= rig.left.width_px; u += 16) {
      const Eigen::Vector2d px(std::min(u, rig.left.width_px - 1) + 0.25,
                               std::min(v, rig.left.height_px - 1) + 0.5);
      const Eigen::Vector3d ray = rig.left.backproject(px);
      const double depth = 0.35 + 0.1 * std::sin(0.01 * u + 0.02 * v);
      StereoCorrespondence c;
      c.left_px = px;
      c.right_px = rig.right.project(T_R_L * (depth * ray));
      c.left_sigma_px = 0.05;
      c.right_sigma_px = 0.06;
      if (c.right_px.allFinite()) pairs.push_back(c);
    }
  return pairs;
}

TEST(LineTriangulationNewtonStep, SamePointsAsTheConfirmedUndistortionOverTheWholeImage) {
  TriangulationOptions newton, confirmed;
  confirmed.undistortion = TriangulationOptions::Undistortion::kConfirmed;
  for (const auto& [name, rig] : rigs()) {
    const std::vector<StereoCorrespondence> pairs = gridPairs(rig);
    ASSERT_GT(pairs.size(), 10000u) << name;
    auto a = triangulateCorrespondences(rig, pairs, newton);
    auto b = triangulateCorrespondences(rig, pairs, confirmed);
    ASSERT_TRUE(a.isOk() && b.isOk()) << name;
    ASSERT_EQ(a->points.size(), b->points.size()) << name;
    EXPECT_EQ(a->rejected_reprojection, b->rejected_reprojection) << name;
    EXPECT_GT(a->points.size(), pairs.size() / 2) << name;
    double worst_m = 0, worst_px = 0;
    for (std::size_t k = 0; k < a->points.size(); ++k) {
      const StripePoint3& p = a->points[k];
      const StripePoint3& q = b->points[k];
      ASSERT_EQ(p.index, q.index);
      worst_m = std::max(worst_m, (p.p_L - q.p_L).norm());
      worst_px = std::max(worst_px, std::abs(p.reprojection_left_px - q.reprojection_left_px));
      EXPECT_LT((p.cov_L - q.cov_L).norm(), 1e-6 * q.cov_L.norm()) << name << " " << k;
      // And against CameraModel::backproject's exact ray: the point is on the left pixel's
      // ray at the depth it was built at.
      const Eigen::Vector3d dir = rig.left.backproject(pairs[p.index].left_px).normalized();
      EXPECT_LT((p.p_L - p.p_L.dot(dir) * dir).norm(), 1e-10) << name << " " << k;
    }
    EXPECT_LT(worst_m, 1e-10) << name;
    EXPECT_LT(worst_px, 1e-6) << name;
    std::printf("%s: %zu points, largest difference %.1e m\n", name.c_str(), a->points.size(),
                worst_m);
  }
  TriangulationOptions bad;
  bad.undistortion = static_cast<TriangulationOptions::Undistortion>(3);
  EXPECT_EQ(bad.validate().field(), "undistortion");
}

// The stripe path (centres undistorted from the previous row's ray, the interpolated right
// pixels from the interpolated rays): the same points in both modes.
TEST(LineTriangulationNewtonStep, StripeGivesTheSamePointsInBothModes) {
  for (const auto& [name, rig] : rigs()) {
    RectificationOptions ro;
    ro.alpha = 1;
    auto rect = computeRectification(rig, ro);
    ASSERT_TRUE(rect.isOk()) << rect.status().toString();
    // A curved stripe over the image's height: x = 0.1 + 0.3 (z - 0.4) on a bumpy surface,
    // one centre per raw row.
    const LineExtractionResult left = test::curvedStripeCentres(
        rig.left, Eigen::Isometry3d::Identity(), 0.2, 40000, [](double) { return 0.04; });
    const LineExtractionResult right = test::curvedStripeCentres(
        rig.right, rig.T_L_R.inverse(), 0.2, 40000, [](double) { return 0.04; });
    TriangulationOptions newton, confirmed;
    confirmed.undistortion = TriangulationOptions::Undistortion::kConfirmed;
    auto a = triangulateStripe(rig, *rect, left, right, newton);
    auto b = triangulateStripe(rig, *rect, left, right, confirmed);
    ASSERT_TRUE(a.isOk() && b.isOk()) << name;
    ASSERT_EQ(a->points.size(), b->points.size()) << name;
    EXPECT_EQ(a->unpaired, b->unpaired);
    EXPECT_GT(a->points.size(), 300u) << name;
    for (std::size_t k = 0; k < a->points.size(); ++k) {
      EXPECT_EQ(a->points[k].index, b->points[k].index);
      EXPECT_LT((a->points[k].p_L - b->points[k].p_L).norm(), 1e-10) << name << " " << k;
      EXPECT_LT((a->points[k].cov_L - b->points[k].cov_L).norm(), 1e-6 * b->points[k].cov_L.norm());
      EXPECT_NEAR(a->points[k].p_L.z(), 0.4 + 0.01 * std::sin(40 * a->points[k].p_L.y()), 1e-6);
    }
  }
}

}  // namespace
}  // namespace adit::tracking
