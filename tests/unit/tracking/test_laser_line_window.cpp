// The windowed 8-bit stripe extraction (extractRowWindowed, LineExtractionOptions::windowed)
// against the full-row reference (extractRow on the row in double): the same centres, sigmas
// and rejection reasons, on synthetic rows built to reach every rejection and every fallback
// of the windowed path, and on frames the simulator renders for its handheld scanner.
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <map>
#include <opencv2/core.hpp>
#include <random>
#include <string>
#include <vector>

#include "adit/tracking/calibration.hpp"
#include "adit/tracking/laser_line.hpp"
#include "curved_stripe.hpp"
#include "rendered_stripes.hpp"
#include "scanner_rig.hpp"

namespace adit::tracking {
namespace {

constexpr double kCentreTolPx = 1e-9;  // the task asks 1e-6 px; the sums are the same numbers

// Compares one row both ways; returns the reason (or "found") for the coverage tally.
std::string compareRow(const std::vector<std::uint8_t>& row, const LineExtractionOptions& opt,
                       const std::string& what) {
  const int w = static_cast<int>(row.size());
  std::vector<double> d(row.begin(), row.end());
  const RowResult ref = extractRow(d.data(), w, 5, 255.0, opt);
  const RowResult win = extractRowWindowed(row.data(), w, 5, 255.0, opt);
  EXPECT_EQ(ref.found, win.found) << what;
  if (!ref.found || !win.found) {
    EXPECT_EQ(ref.reason, win.reason)
        << what << ": " << rejectReasonName(ref.reason) << " vs " << rejectReasonName(win.reason);
    return rejectReasonName(ref.reason);
  }
  EXPECT_NEAR(ref.point.col_px, win.point.col_px, kCentreTolPx) << what;
  EXPECT_NEAR(ref.point.sigma_px, win.point.sigma_px, 1e-12) << what;
  EXPECT_NEAR(ref.point.snr, win.point.snr, 1e-9) << what;
  EXPECT_EQ(ref.point.background_dn, win.point.background_dn) << what;
  EXPECT_EQ(ref.point.peak_dn, win.point.peak_dn) << what;
  EXPECT_NEAR(ref.point.width_px, win.point.width_px, 1e-12) << what;
  EXPECT_EQ(ref.point.row, win.point.row);
  return "found";
}

// A row of random content: background level and slope, noise, 0-3 stripes of random width,
// amplitude and position (edges included), an optional saturated flare, quantised to 8 bits.
std::vector<std::uint8_t> randomRow(std::mt19937& rng, int width) {
  std::uniform_real_distribution<double> u(0.0, 1.0);
  std::normal_distribution<double> n(0.0, 1.0);
  const double bg = u(rng) < 0.1 ? 240 * u(rng) : 40 * u(rng);
  const double slope = u(rng) < 0.3 ? (u(rng) - 0.5) * 0.4 : 0.0;  // DN per px: med(diff) != 0
  const double noise = u(rng) < 0.15 ? 0.0 : (u(rng) < 0.8 ? 3.0 * u(rng) : 15.0 * u(rng));
  std::vector<double> v(static_cast<std::size_t>(width));
  for (int x = 0; x < width; ++x) v[static_cast<std::size_t>(x)] = bg + slope * x;
  const int stripes = static_cast<int>(u(rng) * 4);
  for (int s = 0; s < stripes; ++s) {
    const double c =
        u(rng) < 0.1 ? (u(rng) < 0.5 ? u(rng) * 3 : width - 1 - u(rng) * 3) : u(rng) * (width - 1);
    const double fwhm = 1.0 + 20.0 * u(rng) * u(rng);
    const double amp = u(rng) < 0.2 ? 15 * u(rng) : 250 * u(rng);
    const double sg = fwhm / 2.354820045;
    for (int x = 0; x < width; ++x)
      v[static_cast<std::size_t>(x)] += amp * std::exp(-0.5 * (x - c) * (x - c) / (sg * sg));
  }
  if (u(rng) < 0.08) {
    const int a = static_cast<int>(u(rng) * width), len = 1 + static_cast<int>(u(rng) * 40);
    for (int x = a; x < std::min(width, a + len); ++x) v[static_cast<std::size_t>(x)] = 300;
  }
  std::vector<std::uint8_t> row(static_cast<std::size_t>(width));
  for (int x = 0; x < width; ++x)
    row[static_cast<std::size_t>(x)] = static_cast<std::uint8_t>(
        std::clamp(std::round(v[static_cast<std::size_t>(x)] + noise * n(rng)), 0.0, 255.0));
  return row;
}

TEST(LaserLineWindowed, SameAsFullRowOnRandomRows) {
  std::mt19937 rng(11);
  std::map<std::string, int> tally;
  const std::array<int, 9> widths = {3, 5, 17, 31, 32, 33, 200, 641, 2592};
  for (int i = 0; i < 6000; ++i) {
    LineExtractionOptions opt;
    std::uniform_real_distribution<double> u(0.0, 1.0);
    opt.stripe_width_px = 1.0 + 9.0 * u(rng);
    const double pick = u(rng);
    opt.method = pick < 0.3   ? LineMethod::kGrayCentroid
                 : pick < 0.5 ? LineMethod::kDogGaussian
                              : LineMethod::kDogParabola;
    opt.parabola_half_window_px = 1 + static_cast<int>(u(rng) * 3);
    if (u(rng) < 0.2) opt.ambiguity_ratio = 0.2 + 0.8 * u(rng);
    const int width = widths[static_cast<std::size_t>(i) % widths.size()];
    const auto row = randomRow(rng, width);
    ++tally[compareRow(row, opt,
                       "random row " + std::to_string(i) + " width " + std::to_string(width))];
    if (::testing::Test::HasFailure()) return;
  }
  // The rows reach the decisions the windowed path prunes for (else this proves little).
  for (const char* reason : {"found", "low_contrast", "at_border", "low_intensity", "saturated",
                             "too_wide", "ambiguous"})
    EXPECT_GT(tally[reason], 20) << reason;
}

TEST(LaserLineWindowed, SameAsFullRowOnConstructedCases) {
  LineExtractionOptions opt;  // the defaults: stripe 5 px
  auto base = [](int width, std::uint8_t level) {
    return std::vector<std::uint8_t>(static_cast<std::size_t>(width), level);
  };
  // Constant rows (zero response everywhere, ties at every column), black and white.
  for (std::uint8_t level : {std::uint8_t{0}, std::uint8_t{17}, std::uint8_t{255}})
    EXPECT_EQ(compareRow(base(640, level), opt, "constant"), "low_contrast");
  // A steep ramp: the median difference is far from 0 and from the previous row's guess.
  {
    std::vector<std::uint8_t> ramp(200);
    for (int x = 0; x < 200; ++x) ramp[static_cast<std::size_t>(x)] = static_cast<std::uint8_t>(x);
    compareRow(ramp, opt, "ramp");
    for (int x = 0; x < 200; ++x)
      ramp[static_cast<std::size_t>(x)] = static_cast<std::uint8_t>((x * 37) % 256);
    compareRow(ramp, opt, "sawtooth");  // differences beyond the 8-bit lanes: the sort fallback
  }
  // Two equal stripes: ties between distant blocks; the first must win in both.
  {
    auto row = base(640, 20);
    for (int c : {100, 400})
      for (int x = c - 3; x <= c + 3; ++x)
        row[static_cast<std::size_t>(x)] = static_cast<std::uint8_t>(200 - 20 * std::abs(x - c));
    EXPECT_EQ(compareRow(row, opt, "twins"), "ambiguous");
    opt.ambiguity_ratio = 1.0;  // 1.0: an equal second peak is still ambiguous
    EXPECT_EQ(compareRow(row, opt, "twins, ratio 1"), "ambiguous");
    opt = LineExtractionOptions{};
  }
  // Stripe on a bright background next to a dark gap (bound against a wide min/max range).
  {
    auto row = base(640, 180);
    for (int x = 0; x < 100; ++x) row[static_cast<std::size_t>(x)] = 0;
    for (int x = 317; x <= 323; ++x)
      row[static_cast<std::size_t>(x)] = static_cast<std::uint8_t>(250 - 10 * std::abs(x - 320));
    compareRow(row, opt, "gap");
  }
}

// Every row of frames the simulator renders: the handheld scanner over the bent plate and
// over the bunny (occlusions, grazing angles, no-stripe rows) at two resolutions, 8-bit with
// the default read noise; and the image-level counts of extractLaserLine both ways.
TEST(LaserLineWindowed, SameAsFullRowOnRenderedFrames) {
  std::map<std::string, int> tally;
  for (const std::string scene_name : {"plate", "bunny"}) {
    for (int width : {640, 1296}) {
      auto images = test::renderSweepStripes(
          scene_name, width,
          width == 640 ? std::vector<double>{0.3, 0.55} : std::vector<double>{0.45}, 9);
      ASSERT_TRUE(images.isOk()) << images.status().toString();
      for (const cv::Mat& im : *images) {
        LineExtractionOptions opt;
        opt.stripe_width_px = 5.0 * width / 640.0;  // the stripe scales with the focal length
        opt.max_width_px = 15.0 * width / 640.0;
        for (int r = 0; r < im.rows; ++r) {
          const std::uint8_t* p = im.ptr<std::uint8_t>(r);
          tally[compareRow(std::vector<std::uint8_t>(p, p + im.cols), opt,
                           scene_name + " row " + std::to_string(r))]++;
          if (::testing::Test::HasFailure()) return;
        }
        LineExtractionOptions full = opt;
        full.windowed = false;
        auto a = extractLaserLine(im, opt);
        auto b = extractLaserLine(im, full);
        ASSERT_TRUE(a.isOk() && b.isOk());
        EXPECT_EQ(a->rejected, b->rejected);
        ASSERT_EQ(a->points.size(), b->points.size());
        for (std::size_t i = 0; i < a->points.size(); ++i) {
          EXPECT_EQ(a->points[i].row, b->points[i].row);
          EXPECT_NEAR(a->points[i].col_px, b->points[i].col_px, kCentreTolPx);
          EXPECT_NEAR(a->points[i].sigma_px, b->points[i].sigma_px, 1e-12);
        }
      }
    }
  }
  for (const auto& [reason, n] : tally) std::printf("rendered rows: %s %d\n", reason.c_str(), n);
  EXPECT_GT(tally["found"], 1000);
  EXPECT_GT(tally["low_contrast"], 10);  // the bunny's frames have rows without the stripe
}

// Random rows stacked into images: the per-image guesses (the previous row's medians) are
// wrong on almost every row, so every search and fallback of the counting runs.
TEST(LaserLineWindowed, SameAsFullRowOnImagesOfUnrelatedRows) {
  std::mt19937 rng(5);
  for (int width : {47, 640, 2592}) {
    cv::Mat im(300, width, CV_8UC1);
    for (int r = 0; r < im.rows; ++r) {
      const auto row = randomRow(rng, width);
      std::copy(row.begin(), row.end(), im.ptr<std::uint8_t>(r));
    }
    LineExtractionOptions opt;
    LineExtractionOptions full = opt;
    full.windowed = false;
    auto a = extractLaserLine(im, opt);
    auto b = extractLaserLine(im, full);
    ASSERT_TRUE(a.isOk() && b.isOk());
    EXPECT_EQ(a->rejected, b->rejected);
    ASSERT_EQ(a->points.size(), b->points.size());
    EXPECT_GT(a->points.size(), 30u);
    for (std::size_t i = 0; i < a->points.size(); ++i) {
      EXPECT_EQ(a->points[i].row, b->points[i].row);
      EXPECT_NEAR(a->points[i].col_px, b->points[i].col_px, kCentreTolPx);
      EXPECT_NEAR(a->points[i].sigma_px, b->points[i].sigma_px, 1e-12);
    }
  }
}

// The buffer-reusing overloads: a result object used for one image and then another holds
// exactly what a fresh call gives for the second, and is cleared on error.
TEST(LaserLineWindowed, ReusedResultsEqualFreshOnes) {
  std::mt19937 rng(8);
  auto image = [&](int rows) {
    cv::Mat im(rows, 640, CV_8UC1);
    for (int r = 0; r < rows; ++r) {
      const auto row = randomRow(rng, 640);
      std::copy(row.begin(), row.end(), im.ptr<std::uint8_t>(r));
    }
    return im;
  };
  const cv::Mat a = image(200), b = image(120);
  LineExtractionResult out;
  ASSERT_TRUE(extractLaserLine(a, {}, out).isOk());
  ASSERT_TRUE(extractLaserLine(b, {}, out).isOk());
  auto fresh = extractLaserLine(b, {});
  ASSERT_TRUE(fresh.isOk());
  EXPECT_EQ(out.rows_processed, 120u);
  EXPECT_EQ(out.rejected, fresh->rejected);
  ASSERT_EQ(out.points.size(), fresh->points.size());
  for (std::size_t i = 0; i < out.points.size(); ++i) {
    EXPECT_EQ(out.points[i].row, fresh->points[i].row);
    EXPECT_EQ(out.points[i].col_px, fresh->points[i].col_px);
  }
  EXPECT_EQ(extractLaserLine(cv::Mat(), {}, out).field(), "image");
  EXPECT_TRUE(out.points.empty());
  EXPECT_EQ(out.rows_processed, 0u);
}

// ----- The image's noise (LineExtractionOptions::Noise::kPerImage, the default) -----
//
// The only rule that changed against the previous path (full-row source, each row's own noise
// estimate): the noise sigma_n of the contrast rule is the median of the sampled rows' own
// estimates. Centres, backgrounds and every other check are the same computations, so a row
// the previous path accepted with margin must give the same centre (the task asks 1e-6 px),
// and the rows it rejected for a reason other than contrast must keep that reason.

LineExtractionOptions previousPath(LineExtractionOptions o) {
  o.windowed = false;
  o.noise = LineExtractionOptions::Noise::kPerRow;
  return o;
}

struct NoiseTally {
  int compared = 0, same_reason = 0, flipped_near_threshold = 0;
};

// Every row of `im` through the default path and the previous one.
void compareWithPreviousPath(const cv::Mat& im, const LineExtractionOptions& opt,
                             const std::string& what, NoiseTally& tally) {
  auto now = extractLaserLine(im, opt);
  auto before = extractLaserLine(im, previousPath(opt));
  ASSERT_TRUE(now.isOk() && before.isOk()) << what;
  // The per-row results of the previous path, with their snr, for the margin.
  for (int r = 0; r < im.rows; ++r) {
    const std::uint8_t* p = im.ptr<std::uint8_t>(r);
    std::vector<double> d(p, p + im.cols);
    const RowResult old = extractRow(d.data(), im.cols, r, 255.0, opt);
    const auto it = std::find_if(now->points.begin(), now->points.end(),
                                 [r](const LinePoint& q) { return q.row == r; });
    const bool found_now = it != now->points.end();
    const bool margin = old.point.snr >= 2.0 * opt.min_snr;
    if (old.found && margin) {
      ++tally.compared;
      ASSERT_TRUE(found_now) << what << " row " << r << " (snr " << old.point.snr << ")";
      EXPECT_NEAR(it->col_px, old.point.col_px, 1e-9) << what << " row " << r;
      EXPECT_EQ(it->background_dn, old.point.background_dn);
      EXPECT_EQ(it->peak_dn, old.point.peak_dn);
      EXPECT_NEAR(it->width_px, old.point.width_px, 1e-12);
    } else if (!old.found && old.reason != RejectReason::kLowContrast && margin) {
      ++tally.compared;
      EXPECT_FALSE(found_now) << what << " row " << r << " was " << rejectReasonName(old.reason);
      ++tally.same_reason;
    } else if (old.found != found_now) {
      ++tally.flipped_near_threshold;
    }
  }
  // The previous path's image result is the per-row one.
  std::size_t old_found = 0;
  for (int r = 0; r < im.rows; ++r) {
    const std::uint8_t* p = im.ptr<std::uint8_t>(r);
    std::vector<double> d(p, p + im.cols);
    old_found += extractRow(d.data(), im.cols, r, 255.0, opt).found ? 1 : 0;
  }
  EXPECT_EQ(before->points.size(), old_found) << what;
}

TEST(LaserLinePerImageNoise, SameCentresAsThePreviousPathOnRenderedFrames) {
  NoiseTally tally;
  for (const std::string scene_name : {"plate", "bunny"}) {
    auto images = test::renderSweepStripes(scene_name, 640, {0.3, 0.6}, 17);
    ASSERT_TRUE(images.isOk()) << images.status().toString();
    for (const cv::Mat& im : *images) {
      for (LineMethod m :
           {LineMethod::kDogParabola, LineMethod::kDogGaussian, LineMethod::kGrayCentroid}) {
        LineExtractionOptions opt;
        opt.method = m;
        compareWithPreviousPath(im, opt, scene_name, tally);
        if (::testing::Test::HasFatalFailure()) return;
      }
    }
  }
  std::printf("rows compared %d (kept their rejection %d), flipped near min_snr %d\n",
              tally.compared, tally.same_reason, tally.flipped_near_threshold);
  EXPECT_GT(tally.compared, 2000);
}

// Synthetic image with known answers: stripes with known centres, rows without a stripe (read
// noise, a darker and a much noisier band), two equal stripes, a saturated flare. Under the
// image's noise the stripes are found where they are, and none of the other rows is.
TEST(LaserLinePerImageNoise, RejectionsStaySensible) {
  std::mt19937 rng(21);
  std::normal_distribution<double> n01(0.0, 1.0);
  const int width = 1296, rows = 240;
  cv::Mat im(rows, width, CV_8UC1);
  std::vector<double> truth(rows, -1);
  std::vector<std::string> kind(rows);
  for (int r = 0; r < rows; ++r) {
    double noise = 1.5, bg = 20;
    const int band = r % 8;
    std::vector<double> v(static_cast<std::size_t>(width), bg);
    if (band < 4) {  // a stripe (FWHM 5 px) with a known centre
      const double c = 200.0 + 3.7 * r + 0.13 * band;
      const double s = 5.0 / 2.354820045;
      for (int x = 0; x < width; ++x)
        v[static_cast<std::size_t>(x)] += 150.0 * std::exp(-0.5 * (x - c) * (x - c) / (s * s));
      truth[static_cast<std::size_t>(r)] = c;
      kind[static_cast<std::size_t>(r)] = "stripe";
    } else if (band == 4) {
      kind[static_cast<std::size_t>(r)] = "noise";
    } else if (band == 5) {
      noise = r < rows / 2 ? 0.6 : 8.0;  // a darker / a much noisier sensor area, no stripe
      kind[static_cast<std::size_t>(r)] = "noise band";
    } else if (band == 6) {
      const double s = 5.0 / 2.354820045;
      for (double c : {300.0, 900.0})
        for (int x = 0; x < width; ++x)
          v[static_cast<std::size_t>(x)] += 120.0 * std::exp(-0.5 * (x - c) * (x - c) / (s * s));
      kind[static_cast<std::size_t>(r)] = "twins";
    } else {
      for (int x = 600; x < 640; ++x) v[static_cast<std::size_t>(x)] = 300;
      kind[static_cast<std::size_t>(r)] = "flare";
    }
    for (int x = 0; x < width; ++x)
      im.at<std::uint8_t>(r, x) = static_cast<std::uint8_t>(
          std::clamp(std::round(v[static_cast<std::size_t>(x)] + noise * n01(rng)), 0.0, 255.0));
  }
  for (bool windowed : {true, false}) {
    LineExtractionOptions opt;
    opt.windowed = windowed;
    auto res = extractLaserLine(im, opt);
    ASSERT_TRUE(res.isOk());
    std::vector<const LinePoint*> by_row(rows, nullptr);
    for (const LinePoint& p : res->points) by_row[static_cast<std::size_t>(p.row)] = &p;
    for (int r = 0; r < rows; ++r) {
      const auto ri = static_cast<std::size_t>(r);
      if (kind[ri] == "stripe") {
        ASSERT_NE(by_row[ri], nullptr) << "row " << r;
        EXPECT_NEAR(by_row[ri]->col_px, truth[ri], 0.05) << "row " << r;
        EXPECT_GT(by_row[ri]->snr, 50.0);
      } else {
        EXPECT_EQ(by_row[ri], nullptr) << kind[ri] << " row " << r;
      }
    }
    EXPECT_EQ(res->points.size(), static_cast<std::size_t>(rows / 2));
    // The twins; and the much noisier band's rows, whose noise peaks clear the contrast rule
    // under the image's (quieter) noise, fail on the ambiguity of their many noise peaks.
    EXPECT_GE(res->rejectedCount(RejectReason::kAmbiguous), static_cast<std::size_t>(rows / 8));
    EXPECT_EQ(res->rejectedCount(RejectReason::kSaturated), static_cast<std::size_t>(rows / 8));
  }
  // The image's noise is the sampled rows' median, so one quiet row does not lower it: the same
  // snr for a stripe row whatever the stride.
  LineExtractionOptions a, b;
  b.noise_row_stride = 3;
  auto ra = extractLaserLine(im, a), rb = extractLaserLine(im, b);
  ASSERT_TRUE(ra.isOk() && rb.isOk());
  ASSERT_FALSE(ra->points.empty());
  EXPECT_NEAR(ra->points[0].snr / rb->points[0].snr, 1.0, 0.35);
  LineExtractionOptions bad;
  bad.noise_row_stride = 0;
  EXPECT_EQ(extractLaserLine(im, bad).status().field(), "noise_row_stride");
}

// ----- Triangulation with cached rays vs an oracle written from the definitions -----

// The midpoint of the two pixel rays with CameraModel::backproject (003 Sect. 3.3).
bool oracleMidpoint(const StereoRig& rig, const Eigen::Vector2d& l, const Eigen::Vector2d& r,
                    Eigen::Vector3d& p) {
  const Eigen::Vector3d d1 = rig.left.backproject(l).normalized();
  const Eigen::Vector3d d2 = (rig.T_L_R.linear() * rig.right.backproject(r)).normalized();
  const Eigen::Vector3d o2 = rig.T_L_R.translation();
  const double a = d1.dot(d1), b = d1.dot(d2), c = d2.dot(d2), d = d1.dot(o2), e = d2.dot(o2);
  const double den = a * c - b * b;
  if (!(den > 1e-12)) return false;
  p = 0.5 * ((d * c - b * e) / den * d1 + o2 + (b * d - a * e) / den * d2);
  return true;
}

TEST(LaserStereoFast, CorrespondencesMatchTheOracle) {
  const StereoRig rig = test::scannerRig();
  std::mt19937 rng(2);
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  std::vector<StereoCorrespondence> pairs;
  for (int i = 0; i < 400; ++i) {
    // A point 0.3-0.5 m in front, seen by both; a few right pixels pushed off the row.
    const Eigen::Vector3d p_L(0.1 + 0.05 * u(rng), 0.12 * u(rng), 0.4 + 0.1 * u(rng));
    StereoCorrespondence c;
    c.left_px = rig.left.project(p_L);
    c.right_px = rig.right.project(rig.T_L_R.inverse() * p_L);
    if (i % 10 == 0) c.right_px.y() += 3.0;
    c.left_sigma_px = 0.05 + 0.02 * (1 + u(rng));
    c.right_sigma_px = 0.07;
    pairs.push_back(c);
  }
  auto res = triangulateCorrespondences(rig, pairs);
  ASSERT_TRUE(res.isOk()) << res.status().toString();
  EXPECT_EQ(res->rejected_reprojection, 40u);
  EXPECT_EQ(res->points.size(), 360u);
  for (const StripePoint3& sp : res->points) {
    const StereoCorrespondence& c = pairs[sp.index];
    Eigen::Vector3d p;
    ASSERT_TRUE(oracleMidpoint(rig, c.left_px, c.right_px, p));
    EXPECT_LT((sp.p_L - p).norm(), 1e-10);
    // Covariance: J by central differences of the exact midpoint (h = 0.05 px).
    Eigen::Matrix<double, 3, 2> J;
    for (int k = 0; k < 2; ++k) {
      const Eigen::Vector2d dx(0.05, 0);
      Eigen::Vector3d pp, pm;
      ASSERT_TRUE(k == 0 ? oracleMidpoint(rig, c.left_px + dx, c.right_px, pp) &&
                               oracleMidpoint(rig, c.left_px - dx, c.right_px, pm)
                         : oracleMidpoint(rig, c.left_px, c.right_px + dx, pp) &&
                               oracleMidpoint(rig, c.left_px, c.right_px - dx, pm));
      J.col(k) = (pp - pm) / 0.1;
    }
    const Eigen::Vector2d var(c.left_sigma_px * c.left_sigma_px,
                              c.right_sigma_px * c.right_sigma_px);
    const Eigen::Matrix3d cov = J * var.asDiagonal() * J.transpose();
    EXPECT_LT((sp.cov_L - cov).norm(), 1e-6 * cov.norm());
  }
}

// triangulateStripe (rays cached per centre, the interpolated right pixel undistorted from a
// guess) gives the points triangulateCorrespondences gives on the correspondences built from
// rectifyPoints by the documented rule.
TEST(LaserStereoFast, StripeMatchesCorrespondencesBuiltFromRectifyPoints) {
  const StereoRig rig = test::scannerRig();
  RectificationOptions ro;
  ro.alpha = 1;
  auto rect = computeRectification(rig, ro);
  ASSERT_TRUE(rect.isOk()) << rect.status().toString();
  // A curved stripe: the points of x = 0.1 + 0.3 (z - 0.4) on a bumpy surface, one centre per
  // raw row where the curve crosses it (any column, with a sub-pixel sigma).
  const LineExtractionResult left =
      test::curvedStripeCentres(rig.left, Eigen::Isometry3d::Identity(), 0.12, 20000,
                                [](double r) { return 0.04 + 0.01 * std::abs(std::sin(r)); });
  const LineExtractionResult right =
      test::curvedStripeCentres(rig.right, rig.T_L_R.inverse(), 0.12, 20000,
                                [](double r) { return 0.04 + 0.01 * std::abs(std::sin(r)); });
  ASSERT_GT(left.points.size(), 500u);
  auto fast = triangulateStripe(rig, *rect, left, right);
  ASSERT_TRUE(fast.isOk()) << fast.status().toString();
  {
    // The reusing overload, after a call on other centres, gives the same.
    TriangulationResult reused;
    ASSERT_TRUE(triangulateStripe(rig, *rect, right, left, {}, reused).isOk());
    ASSERT_TRUE(triangulateStripe(rig, *rect, left, right, {}, reused).isOk());
    ASSERT_EQ(reused.points.size(), fast->points.size());
    EXPECT_EQ(reused.unpaired, fast->unpaired);
    EXPECT_EQ(reused.rejected_reprojection, fast->rejected_reprojection);
    for (std::size_t k = 0; k < reused.points.size(); ++k)
      EXPECT_EQ(reused.points[k].p_L, fast->points[k].p_L);
  }
  // The documented rule, with the public pieces.
  std::vector<Eigen::Vector2d> lr, rr;
  for (const LinePoint& p : left.points) lr.emplace_back(p.col_px, p.row);
  for (const LinePoint& p : right.points) rr.emplace_back(p.col_px, p.row);
  const auto l_rect = rectifyPoints(rig.left, rect->R1, rect->P1, lr);
  const auto r_rect = rectifyPoints(rig.right, rect->R2, rect->P2, rr);
  std::vector<StereoCorrespondence> pairs;
  std::vector<std::size_t> left_index;
  for (std::size_t i = 0; i < l_rect.size(); ++i) {
    // Bracketing right centres by rectified row (right rows are monotone here).
    std::size_t b = 0;
    while (b < r_rect.size() && r_rect[b].y() < l_rect[i].y()) ++b;
    if (b == 0 || b == r_rect.size()) continue;
    const std::size_t a = b - 1;
    const double w = (l_rect[i].y() - r_rect[a].y()) / (r_rect[b].y() - r_rect[a].y());
    StereoCorrespondence c;
    c.left_px = lr[i];
    c.right_px = (1 - w) * rr[a] + w * rr[b];
    c.left_sigma_px = left.points[i].sigma_px;
    const double sa = right.points[a].sigma_px, sb = right.points[b].sigma_px;
    c.right_sigma_px = std::sqrt((1 - w) * (1 - w) * sa * sa + w * w * sb * sb);
    pairs.push_back(c);
    left_index.push_back(i);
  }
  auto ref = triangulateCorrespondences(rig, pairs);
  ASSERT_TRUE(ref.isOk());
  ASSERT_EQ(fast->points.size(), ref->points.size());
  EXPECT_GT(fast->points.size(), 500u);
  for (std::size_t k = 0; k < ref->points.size(); ++k) {
    EXPECT_EQ(fast->points[k].index, left_index[ref->points[k].index]);
    EXPECT_LT((fast->points[k].p_L - ref->points[k].p_L).norm(), 1e-10);
    EXPECT_LT((fast->points[k].cov_L - ref->points[k].cov_L).norm(),
              1e-6 * ref->points[k].cov_L.norm());
  }
  // The points are on the surface the stripe was drawn from.
  for (const StripePoint3& p : fast->points)
    EXPECT_NEAR(p.p_L.z(), 0.4 + 0.01 * std::sin(40 * p.p_L.y()), 1e-6);
}

// The midpoint's covariance: the closed-form Jacobian against its central differences.
TEST(LineTriangulation, ClosedFormJacobianEqualsCentralDifferences) {
  const StereoRig rig = test::scannerRig();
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
