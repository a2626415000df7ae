// Laser-stripe extraction (000 Eq. (7) DoG + parabola; 004 Sect. 3.2 gray-weight centroid),
// stereo triangulation with the reprojection check (003 Sect. 3.3) and the single-camera
// laser-plane model and calibration (004 Eq. (7)-(9)), on synthetic data with exact answers.
#include <gtest/gtest.h>

#include <string>

#include <algorithm>
#include <cmath>
#include <functional>
#include <opencv2/core.hpp>
#include <random>
#include <vector>

#include "adit/tracking/calibration.hpp"
#include "adit/tracking/camera.hpp"
#include "adit/tracking/laser_line.hpp"
#include "adit/tracking/laser_plane.hpp"

namespace adit::tracking {
namespace {

constexpr double kFwhmPerSigma = 2.354820045;

// A Gaussian stripe profile (point-sampled) on a constant background with read noise,
// optionally quantised and clipped to 8 bits.
std::vector<double> stripeRow(int width, double centre, double fwhm, double amp, double bg,
                              double noise, std::mt19937& rng, bool quantise = true) {
  std::normal_distribution<double> n(0.0, 1.0);
  const double s = fwhm / kFwhmPerSigma;
  std::vector<double> row(static_cast<std::size_t>(width));
  for (int x = 0; x < width; ++x) {
    double v = bg + amp * std::exp(-0.5 * (x - centre) * (x - centre) / (s * s));
    if (noise > 0) v += noise * n(rng);
    if (quantise) v = std::clamp(std::round(v), 0.0, 255.0);
    row[static_cast<std::size_t>(x)] = v;
  }
  return row;
}

RowResult runRow(const std::vector<double>& row, const LineExtractionOptions& opt) {
  return extractRow(row.data(), static_cast<int>(row.size()), 0, 255.0, opt);
}

const char* methodName(LineMethod m) {
  return m == LineMethod::kDogParabola   ? "DoG+parabola"
         : m == LineMethod::kDogGaussian ? "DoG+Gaussian"
                                         : "centroid";
}

LineExtractionOptions options(LineMethod m) {
  LineExtractionOptions o;
  o.method = m;
  o.stripe_width_px = 5.0;
  return o;
}

TEST(LaserLine, SubPixelCentreNoiseFree) {
  std::mt19937 rng(1);
  for (LineMethod m :
       {LineMethod::kDogParabola, LineMethod::kGrayCentroid, LineMethod::kDogGaussian}) {
    double max_err = 0;
    for (double fwhm : {4.0, 5.0, 6.0}) {
      for (int i = 0; i <= 20; ++i) {
        const double centre = 300.0 + 0.05 * i;
        const auto row = stripeRow(640, centre, fwhm, 180, 12, 0, rng);
        const RowResult r = runRow(row, options(m));
        ASSERT_TRUE(r.found) << rejectReasonName(r.reason);
        max_err = std::max(max_err, std::abs(r.point.col_px - centre));
        EXPECT_NEAR(r.point.width_px, fwhm, 0.35);
        // The raw peak is the brightest sample: the profile at the nearest pixel.
        EXPECT_EQ(r.point.peak_dn, *std::max_element(row.begin(), row.end()));
        EXPECT_EQ(r.point.background_dn, 12);
      }
    }
    RecordProperty(std::string(methodName(m)) + "_max_err_px", std::to_string(max_err));
    std::printf("noise-free max error (%s): %.4f px\n", methodName(m), max_err);
    EXPECT_LT(max_err, 0.05);
  }
}

TEST(LaserLine, WiderParabolaWindowStaysUnbiased) {
  std::mt19937 rng(1);
  auto opt = options(LineMethod::kDogParabola);
  opt.parabola_half_window_px = 2;
  double max_err = 0;
  for (int i = 0; i <= 20; ++i) {
    const double centre = 300.0 + 0.05 * i;
    const auto row = stripeRow(640, centre, 5.0, 180, 12, 0, rng);
    const RowResult r = runRow(row, opt);
    ASSERT_TRUE(r.found) << rejectReasonName(r.reason);
    max_err = std::max(max_err, std::abs(r.point.col_px - centre));
  }
  std::printf("noise-free max error (DoG+parabola, 5 samples): %.4f px\n", max_err);
  EXPECT_LT(max_err, 0.05);
}

TEST(LaserLine, SubPixelCentreWithReadNoise) {
  // Read noise 2 DN on a 150 DN stripe (FWHM 5 px), 8-bit: documented tolerance RMS < 0.06 px,
  // |bias| < 0.02 px, and the reported sigma within a factor 2 of the measured RMS.
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> frac(0.0, 1.0);
  for (LineMethod m :
       {LineMethod::kDogParabola, LineMethod::kGrayCentroid, LineMethod::kDogGaussian}) {
    double sum = 0, sum2 = 0, sum_sigma = 0;
    const int n = 400;
    for (int i = 0; i < n; ++i) {
      const double centre = 200.0 + 200.0 * frac(rng);
      const auto row = stripeRow(640, centre, 5.0, 150, 15, 2.0, rng);
      const RowResult r = runRow(row, options(m));
      ASSERT_TRUE(r.found) << rejectReasonName(r.reason);
      const double e = r.point.col_px - centre;
      sum += e;
      sum2 += e * e;
      sum_sigma += r.point.sigma_px;
    }
    const double bias = sum / n, rms = std::sqrt(sum2 / n), mean_sigma = sum_sigma / n;
    std::printf("noise 2 DN (%s): bias %.4f px, rms %.4f px, mean reported sigma %.4f px\n",
                methodName(m), bias, rms, mean_sigma);
    EXPECT_LT(std::abs(bias), 0.02);
    // kDogGaussian interpolates three raw samples without the DoG's smoothing: about 2.8x the
    // parabola's noise by construction (its documented tolerance), for far less skew bias below.
    EXPECT_LT(rms, m == LineMethod::kDogGaussian ? 0.08 : 0.06);
    EXPECT_GT(mean_sigma, 0.5 * rms);
    EXPECT_LT(mean_sigma, 2.0 * rms);
  }
}

// A stripe on a curved surface: the image column maps to the distance from the laser plane
// non-linearly, s = d + k d^2 (d = column - centre), so the profile G(s) is skewed while its
// maximum stays at the centre. The DoG's smoothing and the parabola move the estimate towards
// the heavier tail; Gaussian interpolation of the raw samples stays close (LineMethod).
TEST(LaserLine, SkewedProfileOfACurvedSurfaceBiasesTheParabolaNotTheGaussian) {
  const double sigma = 5.0 / kFwhmPerSigma;
  for (double k : {0.02, 0.04}) {
    double bias_parabola = 0, bias_gauss = 0;
    int n = 0;
    for (int i = 0; i <= 10; ++i) {
      const double centre = 300.0 + 0.1 * i;
      std::vector<double> row(640);
      for (int x = 0; x < 640; ++x) {
        const double d = x - centre;
        // Beyond the mapping's turning point the surface leaves the sheet: background only.
        const double s = 1 + 2 * k * d > 0.2 ? d + k * d * d : 1e3;
        row[static_cast<std::size_t>(x)] =
            std::round(12 + 180 * std::exp(-0.5 * s * s / (sigma * sigma)));
      }
      const RowResult p = runRow(row, options(LineMethod::kDogParabola));
      const RowResult g = runRow(row, options(LineMethod::kDogGaussian));
      ASSERT_TRUE(p.found && g.found);
      bias_parabola += p.point.col_px - centre;
      bias_gauss += g.point.col_px - centre;
      ++n;
    }
    bias_parabola /= n;
    bias_gauss /= n;
    std::printf("skew %.2f / px: mean error DoG+parabola %+.4f px, DoG+Gaussian %+.4f px\n", k,
                bias_parabola, bias_gauss);
    EXPECT_LT(std::abs(bias_gauss), 0.03);
    EXPECT_LT(std::abs(bias_gauss), 0.25 * std::abs(bias_parabola));
  }
}

TEST(LaserLine, RowsWithoutStripeAreRejectedWithTheReason) {
  std::mt19937 rng(3);
  std::normal_distribution<double> noise(0.0, 2.0);
  const auto opt = options(LineMethod::kDogParabola);
  // Pure read noise: 50 rows, all low contrast.
  for (int i = 0; i < 50; ++i) {
    std::vector<double> row(640);
    for (double& v : row) v = std::clamp(std::round(20 + noise(rng)), 0.0, 255.0);
    const RowResult r = runRow(row, opt);
    EXPECT_FALSE(r.found);
    EXPECT_EQ(r.reason, RejectReason::kLowContrast) << rejectReasonName(r.reason);
  }
  // Saturated flare: 40 px at full scale with soft edges.
  {
    auto row = stripeRow(640, 100, 5, 0, 20, 2.0, rng);
    for (int x = 300; x < 340; ++x) row[static_cast<std::size_t>(x)] = 255;
    const RowResult r = runRow(row, opt);
    EXPECT_FALSE(r.found);
    EXPECT_EQ(r.reason, RejectReason::kSaturated) << rejectReasonName(r.reason);
  }
  // Two weak peaks of equal height.
  {
    auto row = stripeRow(640, 200, 5, 30, 20, 2.0, rng);
    const auto other = stripeRow(640, 420, 5, 30, 0, 0, rng, false);
    for (std::size_t x = 0; x < row.size(); ++x) row[x] = std::round(row[x] + other[x]);
    const RowResult r = runRow(row, opt);
    EXPECT_FALSE(r.found);
    EXPECT_EQ(r.reason, RejectReason::kAmbiguous) << rejectReasonName(r.reason);
    // ...while a clearly dominant stripe next to a weak one is accepted.
    auto row2 = stripeRow(640, 200, 5, 150, 20, 2.0, rng);
    for (std::size_t x = 0; x < row2.size(); ++x) row2[x] = std::round(row2[x] + other[x]);
    const RowResult r2 = runRow(row2, opt);
    ASSERT_TRUE(r2.found) << rejectReasonName(r2.reason);
    EXPECT_NEAR(r2.point.col_px, 200, 0.1);
  }
  // A broad, unsaturated glow (FWHM 30 px) is too wide.
  {
    const auto row = stripeRow(640, 320, 30, 120, 20, 2.0, rng);
    const RowResult r = runRow(row, opt);
    EXPECT_FALSE(r.found);
    EXPECT_EQ(r.reason, RejectReason::kTooWide) << rejectReasonName(r.reason);
  }
  // A faint stripe, statistically visible but only 6 DN above background: low intensity.
  {
    const auto row = stripeRow(640, 320, 5, 6, 20, 0.3, rng);
    const RowResult r = runRow(row, opt);
    EXPECT_FALSE(r.found);
    EXPECT_EQ(r.reason, RejectReason::kLowIntensity) << rejectReasonName(r.reason);
  }
}

TEST(LaserLine, ImageCountsAndSixteenBit) {
  std::mt19937 rng(5);
  cv::Mat img8(40, 320, CV_8UC1), img16(40, 320, CV_16UC1);
  std::normal_distribution<double> noise(0.0, 2.0);
  for (int r = 0; r < 40; ++r) {
    const double centre = 100.0 + 0.37 * r;
    std::vector<double> row = r < 30 ? stripeRow(320, centre, 5, 160, 10, 2.0, rng)
                                     : stripeRow(320, 0, 5, 0, 10, 2.0, rng);
    for (int c = 0; c < 320; ++c) {
      img8.at<std::uint8_t>(r, c) = static_cast<std::uint8_t>(row[static_cast<std::size_t>(c)]);
      img16.at<std::uint16_t>(r, c) =
          static_cast<std::uint16_t>(std::lround(row[static_cast<std::size_t>(c)] * 200.0));
    }
  }
  auto res8 = extractLaserLine(img8);
  ASSERT_TRUE(res8) << res8.status().toString();
  EXPECT_EQ(res8->rows_processed, 40u);
  ASSERT_EQ(res8->points.size(), 30u);
  EXPECT_EQ(res8->rejectedCount(RejectReason::kLowContrast), 10u);
  LineExtractionOptions o16;
  o16.min_peak_above_background = 2000;
  auto res16 = extractLaserLine(img16, o16);
  ASSERT_TRUE(res16) << res16.status().toString();
  ASSERT_EQ(res16->points.size(), 30u);
  // 16-bit images are filtered in double: scale-invariant to 1e-9 against the 8-bit image in
  // double, and to float's rounding against the default (float) 8-bit kernel.
  LineExtractionOptions o8d;
  o8d.dog_arithmetic = LineExtractionOptions::DogArithmetic::kDouble;
  auto res8d = extractLaserLine(img8, o8d);
  ASSERT_TRUE(res8d) << res8d.status().toString();
  ASSERT_EQ(res8d->points.size(), 30u);
  for (std::size_t i = 0; i < 30; ++i) {
    EXPECT_EQ(res8->points[i].row, static_cast<int>(i));
    EXPECT_NEAR(res8->points[i].col_px, 100.0 + 0.37 * static_cast<double>(i), 0.15);
    EXPECT_NEAR(res16->points[i].col_px, res8d->points[i].col_px, 1e-9);
    EXPECT_NEAR(res16->points[i].col_px, res8->points[i].col_px, 1e-5);
  }
}

TEST(LaserLine, BadInputsNameTheField) {
  auto empty = extractLaserLine(cv::Mat());
  ASSERT_FALSE(empty);
  EXPECT_EQ(empty.status().field(), "image");
  auto f32 = extractLaserLine(cv::Mat::zeros(10, 10, CV_32FC1));
  ASSERT_FALSE(f32);
  EXPECT_EQ(f32.status().field(), "image");
  LineExtractionOptions o;
  o.stripe_width_px = 0;
  auto bad = extractLaserLine(cv::Mat::zeros(10, 10, CV_8UC1), o);
  ASSERT_FALSE(bad);
  EXPECT_EQ(bad.status().field(), "stripe_width_px");
  o = {};
  o.row_end = 11;
  auto rows = extractLaserLine(cv::Mat::zeros(10, 10, CV_8UC1), o);
  ASSERT_FALSE(rows);
  EXPECT_EQ(rows.status().field(), "row_end");
  o = {};
  o.ambiguity_ratio = 1.5;
  EXPECT_EQ(o.validate().field(), "ambiguity_ratio");
  TriangulationOptions t;
  t.max_reprojection_px = -1;
  EXPECT_EQ(t.validate().field(), "max_reprojection_px");
}

// ----- Stereo -----

CameraModel camera(const std::string& name, double k1, double k2, double p1) {
  CameraModel c;
  c.name = name;
  c.width_px = 640;
  c.height_px = 480;
  c.fx_px = 600;
  c.fy_px = 602;
  c.cx_px = 321.5;
  c.cy_px = 238.0;
  c.distortion = {k1, k2, p1, -0.0005, 0};
  return c;
}

StereoRig rig() {
  StereoRig r;
  r.name = "laser_rig";
  r.left = camera("left", -0.12, 0.03, 0.001);
  r.right = camera("right", -0.10, 0.02, -0.0008);
  r.right.fx_px = 605;
  r.T_L_R = Eigen::Isometry3d::Identity();
  r.T_L_R.linear() = (Eigen::AngleAxisd(-1.5 * M_PI / 180, Eigen::Vector3d::UnitY()) *
                      Eigen::AngleAxisd(0.4 * M_PI / 180, Eigen::Vector3d::UnitX()))
                         .toRotationMatrix();
  r.T_L_R.translation() = Eigen::Vector3d(0.12, 0.002, -0.001);
  return r;
}

// The laser plane x = 0.03 + 0.1 z meets the wall z = 1.2 + 0.1 y (left frame) in a line,
// parametrised by y.
Eigen::Vector3d stripePoint(double y) {
  const double z = 1.2 + 0.1 * y;
  return {0.03 + 0.1 * z, y, z};
}
double lineDistance(const Eigen::Vector3d& p) {
  const Eigen::Vector3d a = stripePoint(0), b = stripePoint(1);
  const Eigen::Vector3d u = (b - a).normalized();
  return ((p - a) - (p - a).dot(u) * u).norm();
}

// Raw column where the projected 3-D curve `point(t)` (t in [lo, hi], in the camera frame)
// crosses raw row v: bisection on t for the projected row (the curve is monotone in rows here).
bool curveColumn(const CameraModel& cam, const std::function<Eigen::Vector3d(double)>& point,
                 double lo, double hi, double v, double& u) {
  auto rowOf = [&](double t) { return cam.project(point(t)).y(); };
  if (rowOf(lo) > v || rowOf(hi) < v) return false;
  for (int i = 0; i < 80; ++i) {
    const double mid = 0.5 * (lo + hi);
    (rowOf(mid) < v ? lo : hi) = mid;
  }
  u = cam.project(point(0.5 * (lo + hi))).x();
  return true;
}

// Renders the curve as a Gaussian stripe (FWHM 5 px, 170 DN on 14 DN, read noise, 8 bits).
cv::Mat renderCurve(const CameraModel& cam, const std::function<Eigen::Vector3d(double)>& point,
                    double lo, double hi, double noise, std::mt19937& rng) {
  cv::Mat img(cam.height_px, cam.width_px, CV_8UC1);
  for (int v = 0; v < cam.height_px; ++v) {
    double u = -1000;
    const bool on = curveColumn(cam, point, lo, hi, v, u);
    const auto row = stripeRow(cam.width_px, u, 5.0, on ? 170 : 0, 14, noise, rng);
    for (int c = 0; c < cam.width_px; ++c)
      img.at<std::uint8_t>(v, c) = static_cast<std::uint8_t>(row[static_cast<std::size_t>(c)]);
  }
  return img;
}

cv::Mat renderStripe(const CameraModel& cam, const Eigen::Isometry3d& T_C_L, double noise,
                     std::mt19937& rng) {
  return renderCurve(
      cam, [&](double y) { return Eigen::Vector3d(T_C_L * stripePoint(y)); }, -0.9, 0.9, noise,
      rng);
}

TEST(LaserStereo, TriangulatesASyntheticStripeOnAKnownPlane) {
  const StereoRig r = rig();
  auto rect = computeRectification(r);
  ASSERT_TRUE(rect) << rect.status().toString();
  for (double noise : {0.0, 2.0}) {
    std::mt19937 rng(11);
    const cv::Mat left = renderStripe(r.left, Eigen::Isometry3d::Identity(), noise, rng);
    const cv::Mat right = renderStripe(r.right, r.T_L_R.inverse(), noise, rng);
    auto ll = extractLaserLine(left);
    auto rl = extractLaserLine(right);
    ASSERT_TRUE(ll && rl);
    ASSERT_GT(ll->points.size(), 400u);
    ASSERT_GT(rl->points.size(), 400u);
    auto tri = triangulateStripe(r, *rect, *ll, *rl);
    ASSERT_TRUE(tri) << tri.status().toString();
    EXPECT_GT(tri->points.size(), 400u);
    EXPECT_EQ(tri->rejected_reprojection, 0u);
    double max_d = 0, sum2 = 0, sum_sigma_z = 0;
    for (const StripePoint3& p : tri->points) {
      const double d = lineDistance(p.p_L);
      max_d = std::max(max_d, d);
      sum2 += d * d;
      sum_sigma_z += std::sqrt(p.cov_L(2, 2));
    }
    const double n = static_cast<double>(tri->points.size());
    std::printf(
        "stereo stripe, noise %.1f DN: %zu points, max %.2f mm, rms %.2f mm from the "
        "true line, mean sigma_z %.2f mm, unpaired %zu\n",
        noise, tri->points.size(), 1e3 * max_d, 1e3 * std::sqrt(sum2 / n), 1e3 * sum_sigma_z / n,
        tri->unpaired);
    // Depth ~1.2 m, f 600 px, baseline 0.12 m: 1 px of disparity is ~20 mm. Tolerances: 1 mm
    // (0.05 px) noise-free, 4 mm with 2 DN read noise.
    EXPECT_LT(max_d, noise == 0 ? 1.0e-3 : 4.0e-3);
    if (noise > 0) {  // the propagated sigma is of the right size
      EXPECT_LT(std::sqrt(sum2 / n), 2.0 * sum_sigma_z / n);
      EXPECT_GT(std::sqrt(sum2 / n), 0.25 * sum_sigma_z / n);
    }
  }
}

TEST(LaserStereo, WrongCorrespondenceIsDroppedByTheReprojectionCheck) {
  const StereoRig r = rig();
  const Eigen::Isometry3d T_R_L = r.T_L_R.inverse();
  std::vector<StereoCorrespondence> pairs;
  for (int i = 0; i < 20; ++i) {
    const Eigen::Vector3d p = stripePoint(-0.3 + 0.03 * i);
    StereoCorrespondence c;
    c.left_px = r.left.project(p);
    c.right_px = r.right.project(T_R_L * p);
    c.left_sigma_px = c.right_sigma_px = 0.05;
    pairs.push_back(c);
  }
  // Injected: the right centre of a point 5 rows further down the stripe.
  StereoCorrespondence bad = pairs[10];
  bad.right_px = r.right.project(T_R_L * stripePoint(-0.3 + 0.03 * 10 + 5.0 * 1.2 / 600));
  pairs.push_back(bad);
  auto tri = triangulateCorrespondences(r, pairs);
  ASSERT_TRUE(tri) << tri.status().toString();
  EXPECT_EQ(tri->rejected_reprojection, 1u);
  ASSERT_EQ(tri->points.size(), 20u);
  for (const StripePoint3& p : tri->points) {
    EXPECT_LT(p.index, 20u);
    EXPECT_LT(lineDistance(p.p_L), 1e-9);
    EXPECT_LT(p.reprojection_left_px, 1e-6);
    // Covariance: depth sigma close to Z^2 / (f B) * sqrt(sl^2 + sr^2).
    const double z = p.p_L.z();
    const double expected = z * z / (600.0 * 0.12) * std::sqrt(2.0) * 0.05;
    EXPECT_NEAR(std::sqrt(p.cov_L(2, 2)), expected, 0.2 * expected);
  }
  StereoRig broken = r;
  broken.left.fx_px = -1;
  auto err = triangulateCorrespondences(broken, pairs);
  ASSERT_FALSE(err);
  EXPECT_EQ(err.status().field(), "left.fx_px");
}

TEST(LaserStereo, RectifyPointsPutsCorrespondingPointsOnOneRow) {
  const StereoRig r = rig();
  auto rect = computeRectification(r);
  ASSERT_TRUE(rect);
  std::vector<Eigen::Vector2d> lp, rp;
  for (int i = 0; i < 10; ++i) {
    const Eigen::Vector3d p(-0.3 + 0.07 * i, -0.2 + 0.05 * i, 1.0 + 0.1 * i);
    lp.push_back(r.left.project(p));
    rp.push_back(r.right.project(r.T_L_R.inverse() * p));
  }
  const auto lr = rectifyPoints(r.left, rect->R1, rect->P1, lp);
  const auto rr = rectifyPoints(r.right, rect->R2, rect->P2, rp);
  for (std::size_t i = 0; i < lr.size(); ++i) EXPECT_NEAR(lr[i].y(), rr[i].y(), 1e-6);
}

// ----- Laser plane (004) -----

LaserPlane truePlane() {
  const Eigen::Vector3d n = Eigen::Vector3d(1.0, 0.05, -0.25).normalized();
  return {n, -n.dot(Eigen::Vector3d(0.08, 0, 0))};  // through (0.08, 0, 0): 8 cm baseline
}

// Stripe pixels of the laser plane on a plate at T_C_P: the plate/laser intersection line.
std::vector<Eigen::Vector2d> plateStripe(const CameraModel& cam, const LaserPlane& laser,
                                         const Eigen::Isometry3d& T_C_P, double noise,
                                         std::mt19937& rng) {
  const Eigen::Vector3d np = T_C_P.linear().col(2);
  const double dp = -np.dot(T_C_P.translation());
  Eigen::Matrix<double, 2, 3> A;
  A.row(0) = np.transpose();
  A.row(1) = laser.n_C.transpose();
  const Eigen::Vector2d b(-dp, -laser.d_m);
  const Eigen::Vector3d p0 = A.transpose() * (A * A.transpose()).inverse() * b;
  const Eigen::Vector3d u = np.cross(laser.n_C).normalized();
  std::normal_distribution<double> nd(0.0, noise);
  std::vector<Eigen::Vector2d> px;
  for (int i = -200; i <= 200; ++i) {
    const Eigen::Vector3d p = p0 + 0.004 * i * u;
    if (p.z() < 0.1) continue;
    Eigen::Vector2d q = cam.project(p);
    if (q.x() < 0 || q.y() < 0 || q.x() > cam.width_px - 1 || q.y() > cam.height_px - 1) continue;
    if (noise > 0) q.x() += nd(rng);
    px.push_back(q);
  }
  return px;
}

// The plate/laser intersection line: a point and the unit direction (u.y() > 0).
std::pair<Eigen::Vector3d, Eigen::Vector3d> plateLine(const LaserPlane& laser,
                                                      const Eigen::Isometry3d& T_C_P) {
  const Eigen::Vector3d np = T_C_P.linear().col(2);
  const double dp = -np.dot(T_C_P.translation());
  Eigen::Matrix<double, 2, 3> A;
  A.row(0) = np.transpose();
  A.row(1) = laser.n_C.transpose();
  const Eigen::Vector2d b(-dp, -laser.d_m);
  const Eigen::Vector3d p0 = A.transpose() * (A * A.transpose()).inverse() * b;
  Eigen::Vector3d u = np.cross(laser.n_C).normalized();
  if (u.y() < 0) u = -u;
  return {p0, u};
}

std::vector<Eigen::Isometry3d> platePoses() {
  std::vector<Eigen::Isometry3d> poses;
  const double angles[][3] = {
      {0, 0, 0.6}, {20, 5, 0.7}, {-25, -10, 0.8}, {10, 25, 0.9}, {-5, -20, 1.0}};
  for (const auto& a : angles) {
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.linear() = (Eigen::AngleAxisd(a[0] * M_PI / 180, Eigen::Vector3d::UnitX()) *
                  Eigen::AngleAxisd(a[1] * M_PI / 180, Eigen::Vector3d::UnitY()))
                     .toRotationMatrix();
    T.translation() = Eigen::Vector3d(0.0, 0.02, a[2]);
    poses.push_back(T);
  }
  return poses;
}

TEST(LaserPlane, CalibrationFromPlateViewsRecoversThePlane) {
  const CameraModel cam = camera("cam", -0.15, 0.04, 0.001);
  const LaserPlane truth = truePlane();
  for (double noise : {0.0, 0.1}) {
    std::mt19937 rng(21);
    std::vector<PlateView> views;
    for (const auto& T : platePoses()) views.push_back({T, plateStripe(cam, truth, T, noise, rng)});
    for (const auto& v : views) ASSERT_GT(v.stripe_px.size(), 50u);
    auto cal = calibrateLaserPlane(cam, views);
    ASSERT_TRUE(cal) << cal.status().toString();
    Eigen::Vector3d n = cal->plane.n_C;
    double d = cal->plane.d_m;
    if (n.dot(truth.n_C) < 0) {
      n = -n;
      d = -d;
    }
    const double angle_deg = std::acos(std::min(1.0, n.dot(truth.n_C))) * 180 / M_PI;
    std::printf("plane calibration, noise %.2f px: normal %.5f deg, offset %.4f mm, rms %.4f mm\n",
                noise, angle_deg, 1e3 * std::abs(d - truth.d_m), 1e3 * cal->rms_m);
    if (noise == 0) {
      EXPECT_LT(angle_deg, 1e-6);
      EXPECT_LT(std::abs(d - truth.d_m), 1e-9);
      EXPECT_LT(cal->rms_m, 1e-9);
    } else {
      EXPECT_LT(angle_deg, 0.1);
      EXPECT_LT(std::abs(d - truth.d_m), 2e-4);
    }
    // 004 Eq. (7)-(9): homography triangulation agrees with ray-plane intersection.
    for (const auto& px : views[2].stripe_px) {
      auto a = triangulateOnPlane(cam, cal->plane, px);
      ASSERT_TRUE(a);
      const Eigen::Vector3d b = triangulateWithHomography(cam, cal->M2, cal->frame, px);
      EXPECT_LT((*a - b).norm(), 1e-9);
      EXPECT_LT(std::abs(cal->plane.signedDistanceM(b)), 1e-9);
    }
    // The frame of 004 Sect. 3.2: orthonormal axes in the plane, origin on it.
    EXPECT_NEAR(cal->frame.R3.col(0).norm(), 1, 1e-12);
    EXPECT_NEAR(cal->frame.R3.col(0).dot(cal->frame.R3.col(1)), 0, 1e-12);
    EXPECT_NEAR(cal->frame.R3.col(0).dot(cal->plane.n_C), 0, 1e-12);
    EXPECT_NEAR(cal->plane.signedDistanceM(cal->frame.T3), 0, 1e-12);
  }
}

TEST(LaserPlane, CalibrationFromRenderedPlateImages) {
  // End to end: stripe images of the plate (read noise 2 DN), extractLaserLine on the raw
  // images, calibrateLaserPlane on the detected centres.
  const CameraModel cam = camera("cam", -0.15, 0.04, 0.001);
  const LaserPlane truth = truePlane();
  std::mt19937 rng(31);
  std::vector<PlateView> views;
  for (const auto& T : platePoses()) {
    const auto [p0, u] = plateLine(truth, T);
    const cv::Mat img = renderCurve(
        cam, [&](double t) { return Eigen::Vector3d(p0 + t * u); }, -0.8, 0.8, 2.0, rng);
    auto line = extractLaserLine(img);
    ASSERT_TRUE(line) << line.status().toString();
    PlateView v{T, {}};
    for (const LinePoint& p : line->points) v.stripe_px.emplace_back(p.col_px, p.row);
    ASSERT_GT(v.stripe_px.size(), 300u);
    views.push_back(v);
  }
  auto cal = calibrateLaserPlane(cam, views);
  ASSERT_TRUE(cal) << cal.status().toString();
  Eigen::Vector3d n = cal->plane.n_C;
  double d = cal->plane.d_m;
  if (n.dot(truth.n_C) < 0) {
    n = -n;
    d = -d;
  }
  const double angle_deg = std::acos(std::min(1.0, n.dot(truth.n_C))) * 180 / M_PI;
  std::printf(
      "plane calibration from images, 2 DN: normal %.5f deg, offset %.4f mm, rms %.4f "
      "mm, %zu points\n",
      angle_deg, 1e3 * std::abs(d - truth.d_m), 1e3 * cal->rms_m, cal->points_used);
  EXPECT_LT(angle_deg, 0.02);
  EXPECT_LT(std::abs(d - truth.d_m), 5e-5);
}

TEST(LaserPlane, TriangulationOnTheTruePlaneIsExact) {
  const CameraModel cam = camera("cam", -0.15, 0.04, 0.001);
  const LaserPlane truth = truePlane();
  const LaserPlaneFrame frame = defaultPlaneFrame(truth);
  auto M2 = planeToImageHomography(cam, frame);
  ASSERT_TRUE(M2) << M2.status().toString();
  std::mt19937 rng(2);
  for (const auto& px : plateStripe(cam, truth, platePoses()[1], 0, rng)) {
    auto p = triangulateOnPlane(cam, truth, px);
    ASSERT_TRUE(p);
    EXPECT_LT((cam.project(*p) - px).norm(), 1e-7);
    EXPECT_LT(std::abs(truth.signedDistanceM(*p)), 1e-12);
    EXPECT_LT((triangulateWithHomography(cam, *M2, frame, px) - *p).norm(), 1e-9);
  }
  // A plane through the camera centre has no homography; a ray parallel to the plane no point.
  LaserPlane through{Eigen::Vector3d::UnitX(), 0};
  auto singular = planeToImageHomography(cam, defaultPlaneFrame(through));
  ASSERT_FALSE(singular);
  EXPECT_EQ(singular.status().field(), "plane");
  auto parallel = triangulateOnPlane(cam, LaserPlane{Eigen::Vector3d::UnitX(), -1.0},
                                     Eigen::Vector2d(cam.cx_px, cam.cy_px));
  ASSERT_FALSE(parallel);
  EXPECT_EQ(parallel.status().field(), "px");
  auto behind = triangulateOnPlane(cam, LaserPlane{Eigen::Vector3d::UnitZ(), 1.0},
                                   Eigen::Vector2d(cam.cx_px, cam.cy_px));
  ASSERT_FALSE(behind);
  EXPECT_EQ(behind.status().field(), "px");
}

TEST(LaserPlane, BadCalibrationInputsNameTheField) {
  const CameraModel cam = camera("cam", -0.15, 0.04, 0.001);
  const LaserPlane truth = truePlane();
  std::mt19937 rng(3);
  const auto poses = platePoses();
  PlateView v0{poses[0], plateStripe(cam, truth, poses[0], 0, rng)};
  PlateView v1{poses[1], plateStripe(cam, truth, poses[1], 0, rng)};
  auto one = calibrateLaserPlane(cam, {v0});
  ASSERT_FALSE(one);
  EXPECT_EQ(one.status().field(), "views");
  auto same = calibrateLaserPlane(cam, {v0, v0});  // one line twice: no plane
  ASSERT_FALSE(same);
  EXPECT_EQ(same.status().field(), "views");
  PlateView few = v1;
  few.stripe_px.resize(2);
  auto f = calibrateLaserPlane(cam, {v0, few});
  ASSERT_FALSE(f);
  EXPECT_EQ(f.status().field(), "views[1].stripe_px");
  PlateView skew = v1;
  skew.T_C_P.linear() *= 1.1;
  auto s = calibrateLaserPlane(cam, {v0, skew});
  ASSERT_FALSE(s);
  EXPECT_EQ(s.status().field(), "views[1].T_C_P");
  CameraModel badcam = cam;
  badcam.width_px = 0;
  auto c = calibrateLaserPlane(badcam, {v0, v1});
  ASSERT_FALSE(c);
  EXPECT_EQ(c.status().field(), "cam.width_px");
  LaserPlane bad{Eigen::Vector3d(1, 1, 0), 0};
  EXPECT_EQ(bad.validate().field(), "n_C");
}

TEST(LaserPlane, PlatePoseFromChessboard) {
  const CameraModel cam = camera("cam", -0.15, 0.04, 0.001);
  ChessboardPattern pattern{9, 6, 0.03};
  const Eigen::Isometry3d T = platePoses()[2];
  Eigen::Isometry3d T_C_B = T;
  T_C_B.translation() += Eigen::Vector3d(-0.12, -0.08, 0);
  std::vector<cv::Point2f> corners;
  for (const auto& o : pattern.objectPoints()) {
    const Eigen::Vector2d q = cam.project(T_C_B * Eigen::Vector3d(o.x, o.y, o.z));
    corners.emplace_back(static_cast<float>(q.x()), static_cast<float>(q.y()));
  }
  auto pose = estimatePlatePose(cam, pattern, corners);
  ASSERT_TRUE(pose) << pose.status().toString();
  EXPECT_LT((pose->translation() - T_C_B.translation()).norm(), 1e-4);
  EXPECT_LT(Eigen::AngleAxisd(pose->linear().transpose() * T_C_B.linear()).angle(), 1e-4);
  corners.pop_back();
  auto bad = estimatePlatePose(cam, pattern, corners);
  ASSERT_FALSE(bad);
  EXPECT_EQ(bad.status().field(), "corners");
}

}  // namespace
}  // namespace adit::tracking
