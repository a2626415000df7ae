// LED deblending (led_tracking.hpp, DeblendOptions): merged LEDs far from a tracker split into
// their components by a k-PSF fit, exact answers on synthetic pixel-integrated Gaussian spots
// with read noise; single LEDs never split.
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <cmath>
#include <cstdio>
#include <random>
#include <vector>

#include "adit/tracking/led_tracking.hpp"

namespace adit::tracking {
namespace {

struct Spot {
  Eigen::Vector2d c;
  double energy_dn;
};

double phi(double x) { return 0.5 * std::erfc(-x / std::sqrt(2.0)); }

// 8-bit image: background + pixel-integrated Gaussian spots of width sigma (the simulator's LED
// model) + Gaussian read noise, rounded and clamped like a camera.
cv::Mat render(const std::vector<Spot>& spots, double sigma, double noise_dn, std::mt19937& rng,
               int w = 96, int h = 72, double background_dn = 3) {
  std::vector<double> img(static_cast<std::size_t>(w * h), background_dn);
  for (const Spot& s : spots)
    for (int v = 0; v < h; ++v)
      for (int u = 0; u < w; ++u) {
        const double gx = phi((u + 0.5 - s.c.x()) / sigma) - phi((u - 0.5 - s.c.x()) / sigma);
        const double gy = phi((v + 0.5 - s.c.y()) / sigma) - phi((v - 0.5 - s.c.y()) / sigma);
        img[static_cast<std::size_t>(v * w + u)] += s.energy_dn * gx * gy;
      }
  std::normal_distribution<double> n(0, noise_dn);
  cv::Mat out(h, w, CV_8UC1);
  for (int v = 0; v < h; ++v)
    for (int u = 0; u < w; ++u)
      out.at<std::uint8_t>(v, u) = static_cast<std::uint8_t>(
          std::clamp(std::lround(img[static_cast<std::size_t>(v * w + u)] + n(rng)), 0L, 255L));
  return out;
}

LedTrackingOptions deblendOn() {
  LedTrackingOptions o;
  o.deblend.enabled = true;
  return o;
}

// Two and three LEDs 1.5-4 px apart (merged at the detection threshold into one elongated blob,
// which detectBlobs' elongation limit rejects) come out as their own centres.
TEST(LedDeblend, MergedPairsAndTriplesSplitToTheirCentres) {
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> U(0, 1);
  const double sigma = 0.9;  // the simulator's 0.8 px PSF with a 5 mm LED 10-16 m away
  double worst = 0, sum2 = 0, sigma_sum2 = 0;
  int n = 0, cases = 0;
  for (int k = 2; k <= 3; ++k) {
    for (double sep : {1.5, 2.0, 2.5, 3.0, 4.0}) {
      for (int rep = 0; rep < 8; ++rep) {
        const double a = 2 * M_PI * U(rng);
        const Eigen::Vector2d dir(std::cos(a), std::sin(a));
        const Eigen::Vector2d perp(-dir.y(), dir.x());
        const Eigen::Vector2d c0(48 + U(rng), 36 + U(rng));
        std::vector<Spot> spots;
        // Pairs on a line; triples on a bent line (an arc of LEDs seen end-on), 600-900 DN each.
        for (int j = 0; j < k; ++j) {
          const double t = j - 0.5 * (k - 1);
          spots.push_back({c0 + t * sep * dir + (k == 3 && j == 1 ? 0.4 * sep : 0.0) * perp,
                           600 + 300 * U(rng)});
        }
        const cv::Mat img = render(spots, sigma, 1.0, rng);
        auto plain = detectLedCentres(img, LedTrackingOptions{});
        auto split = detectLedCentres(img, deblendOn());
        ASSERT_TRUE(plain.isOk() && split.isOk());
        ++cases;
        EXPECT_EQ(split->centres.size(), static_cast<std::size_t>(k))
            << k << " LEDs " << sep << " px apart, rep " << rep;
        if (split->centres.size() != static_cast<std::size_t>(k)) continue;
        for (const LedCentre& c : split->centres) {
          double best = 1e9;
          for (const Spot& s : spots) best = std::min(best, (c.px - s.c).norm());
          worst = std::max(worst, best);
          sum2 += best * best;
          ++n;
          if (c.split) sigma_sum2 += c.sigma_px * c.sigma_px;
        }
        // Without deblending the merged blob gives no centre near these LEDs, or fewer.
        EXPECT_LE(plain->centres.size(), static_cast<std::size_t>(k));
      }
    }
  }
  const double rms = std::sqrt(sum2 / n);
  std::printf("deblended: %d centres in %d cases, rms %.4f px, worst %.4f px, fit sigma rms %.4f\n",
              n, cases, rms, worst, std::sqrt(sigma_sum2 / n));
  EXPECT_LT(rms, 0.05);
  EXPECT_LT(worst, 0.15);
}

// A bright (not saturated), well separated pair: centres within 0.05 px each, and the fit's own
// centre sigma (min_centroid_sigma_px 0) honest: the errors' chi-square per axis about 1.
TEST(LedDeblend, SplitCentresAreExactWithinTheirSigma) {
  std::mt19937 rng(11);
  std::uniform_real_distribution<double> U(0, 1);
  LedTrackingOptions o = deblendOn();
  o.min_centroid_sigma_px = 0;
  int n = 0;
  double sum2 = 0, chi2 = 0;
  for (int rep = 0; rep < 60; ++rep) {
    const double sep = 2.0 + 2.0 * U(rng);
    const Eigen::Vector2d c0(48 + U(rng), 36 + U(rng));
    const std::vector<Spot> spots = {{c0, 1000}, {c0 + Eigen::Vector2d(sep, 0.5 * U(rng)), 800}};
    const cv::Mat img = render(spots, 0.85, 1.0, rng);
    auto split = detectLedCentres(img, o);
    ASSERT_TRUE(split.isOk());
    ASSERT_EQ(split->centres.size(), 2u) << "sep " << sep;
    for (const LedCentre& c : split->centres) {
      double best = 1e9;
      for (const Spot& s : spots) best = std::min(best, (c.px - s.c).norm());
      EXPECT_LT(best, 0.05) << "sep " << sep;
      EXPECT_TRUE(c.split);
      ASSERT_GT(c.sigma_px, 0);
      sum2 += best * best;
      chi2 += best * best / (c.sigma_px * c.sigma_px);
      ++n;
    }
  }
  const double per_axis = chi2 / (2.0 * n);
  std::printf("split pair: rms %.4f px, chi-square per axis %.2f\n", std::sqrt(sum2 / n), per_axis);
  EXPECT_LT(std::sqrt(sum2 / n), 0.03);
  EXPECT_GT(per_axis, 0.4);
  EXPECT_LT(per_axis, 2.5);
}

// Two bright LEDs 0.6-0.9 px apart: clearly not one LED, but too close to split; the blob gives
// no centre (its centroid would lie between them) instead of a wrong one.
TEST(LedDeblend, UnresolvablePairsGiveNoCentre) {
  std::mt19937 rng(17);
  std::uniform_real_distribution<double> U(0, 1);
  int dropped = 0;
  for (int rep = 0; rep < 20; ++rep) {
    const double sep = 0.6 + 0.3 * U(rng);
    const double a = 2 * M_PI * U(rng);
    const Eigen::Vector2d c0(48 + U(rng), 36 + U(rng));
    const std::vector<Spot> spots = {{c0, 900},
                                     {c0 + sep * Eigen::Vector2d(std::cos(a), std::sin(a)), 900}};
    const cv::Mat img = render(spots, 0.95, 1.0, rng);
    // Their elongation (about 1.1) is below the default shape test: fit every blob.
    LedTrackingOptions o = deblendOn();
    o.deblend.min_elongation = 1.0;
    auto r = detectLedCentres(img, o);
    ASSERT_TRUE(r.isOk());
    EXPECT_EQ(r->split_blobs, 0u);
    dropped += static_cast<int>(r->unresolved_blobs);
    // Never a centre from a split of such a pair.
    for (const LedCentre& c : r->centres) EXPECT_FALSE(c.split);
  }
  std::printf("unresolvable pairs: %d of 20 dropped\n", dropped);
  // The closest (0.6 px, 0.6 sigma) are not always told from one LED by the BIC margin.
  EXPECT_GE(dropped, 10);
}

// Saturated merged LEDs (near the tracker: a flat top, a disc image) are left alone by default,
// and split with split_saturated.
TEST(LedDeblend, SaturatedBlobsAreSplitOnlyWhenAsked) {
  std::mt19937 rng(13);
  const Eigen::Vector2d c0(48.3, 36.6);
  const std::vector<Spot> spots = {{c0, 4000}, {c0 + Eigen::Vector2d(3.0, 0.4), 4000}};
  const cv::Mat img = render(spots, 0.9, 1.0, rng);
  LedTrackingOptions o = deblendOn();
  auto kept = detectLedCentres(img, o);
  ASSERT_TRUE(kept.isOk());
  EXPECT_EQ(kept->split_blobs, 0u);
  o.deblend.split_saturated = true;
  auto split = detectLedCentres(img, o);
  ASSERT_TRUE(split.isOk());
  EXPECT_EQ(split->split_blobs, 1u);
  ASSERT_EQ(split->centres.size(), 2u);
  for (const LedCentre& c : split->centres) {
    double best = 1e9;
    for (const Spot& s : spots) best = std::min(best, (c.px - s.c).norm());
    EXPECT_LT(best, 0.1);
  }
}

// Single LEDs, faint (peak about 15 DN, twice the threshold) to saturated, round to slightly wide:
// never split, and their centres are exactly what they are without deblending.
TEST(LedDeblend, SingleLedsAreNeverSplit) {
  std::mt19937 rng(3);
  std::uniform_real_distribution<double> U(0, 1);
  const LedTrackingOptions off;
  const LedTrackingOptions on = deblendOn();
  int blobs = 0, splits = 0, tried = 0;
  for (int rep = 0; rep < 400; ++rep) {
    const double sigma = 0.8 + 0.5 * U(rng);
    const double energy =
        std::exp(std::log(200.0) + (std::log(20000.0) - std::log(200.0)) * U(rng));
    const std::vector<Spot> spots = {{Eigen::Vector2d(30 + 30 * U(rng), 20 + 30 * U(rng)), energy}};
    const cv::Mat img = render(spots, sigma, 1.0, rng);
    auto a = detectLedCentres(img, off);
    auto b = detectLedCentres(img, on);
    ASSERT_TRUE(a.isOk() && b.isOk());
    blobs += static_cast<int>(b->centres.size());
    splits += static_cast<int>(b->split_blobs + b->unresolved_blobs);
    // The blobs that the shape test sends to the fit (any elongation above 1.2 by noise).
    auto d = detectBlobs(img, BlobOptions{});
    ASSERT_TRUE(d.isOk());
    for (const Blob& bl : d->blobs) {
      if (bl.elongation <= on.deblend.min_elongation) continue;
      ++tried;
      auto fit = deblendBlob(img, bl, *d, on.deblend);
      ASSERT_TRUE(fit.isOk()) << fit.status().toString();
      EXPECT_EQ(fit->components.size(), 1u) << "energy " << energy << " sigma " << sigma;
      EXPECT_FALSE(fit->unresolved) << "energy " << energy << " sigma " << sigma;
    }
    ASSERT_EQ(a->centres.size(), b->centres.size());
    for (std::size_t i = 0; i < a->centres.size(); ++i)
      EXPECT_EQ(a->centres[i].px, b->centres[i].px);
  }
  std::printf("single LEDs: %d blobs, %d fitted directly, %d split\n", blobs, tried, splits);
  EXPECT_EQ(splits, 0);
  // A few of the faintest come out more elongated than blobs.max_elongation by noise and are
  // rejected with and without deblending alike (the centres are compared one by one above).
  EXPECT_LE(blobs, 400);
  EXPECT_GE(blobs, 390);
}

// The fit itself on forced fits: every blob tried, including round singles (the shape test
// bypassed by a zero threshold), gives no false split.
TEST(LedDeblend, ForcedFitsOfSingleLedsPickOneComponent) {
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> U(0, 1);
  DeblendOptions o;
  o.enabled = true;
  int tried = 0, split = 0;
  for (int rep = 0; rep < 300; ++rep) {
    const double energy = 200 + 3000 * U(rng);
    const std::vector<Spot> spots = {{Eigen::Vector2d(40 + 10 * U(rng), 30 + 10 * U(rng)), energy}};
    const cv::Mat img = render(spots, 0.8 + 0.4 * U(rng), 1.0, rng);
    auto d = detectBlobs(img, BlobOptions{});
    ASSERT_TRUE(d.isOk());
    for (const Blob& b : d->blobs) {
      auto fit = deblendBlob(img, b, *d, o);
      ASSERT_TRUE(fit.isOk());
      ++tried;
      split += fit->components.size() > 1 || fit->unresolved ? 1 : 0;
      EXPECT_NEAR(fit->components[0].centre_px.x(), spots[0].c.x(), 0.1);
      EXPECT_NEAR(fit->components[0].centre_px.y(), spots[0].c.y(), 0.1);
    }
  }
  EXPECT_EQ(tried, 300);
  EXPECT_EQ(split, 0);
}

// ----- The chi-square test of the one-PSF fit (DeblendOptions::chi2_test) -----

LedTrackingOptions chi2On(double z = DeblendOptions{}.chi2_z) {
  LedTrackingOptions o = deblendOn();
  o.deblend.chi2_test = true;
  o.deblend.noise_dn = 1.0;  // the renderer's read noise (its quantisation the test adds)
  o.deblend.chi2_z = z;
  return o;
}

// Single LEDs, faint to bright (peak 10-250 DN), 0.8-1.2 px wide: the one-PSF fit fails its test
// at the rate its level says (z 1.645: 5 %), and at the default level (z 3.5: 2.3e-4) none of
// 600 does. The image's own noise estimate (1.4826 MAD = 1.48 DN for these integer pixels)
// would make the test blind: no false merge at the 5 % level at all.
TEST(LedDeblendChi2, SingleLedsFailAtTheTestsLevel) {
  std::mt19937 rng(21);
  std::uniform_real_distribution<double> U(0, 1);
  const LedTrackingOptions loose = chi2On(1.645), strict = chi2On();
  LedTrackingOptions mad = loose;
  mad.deblend.noise_dn = 0;
  int n = 0, fail_loose = 0, fail_strict = 0, fail_mad = 0;
  for (int rep = 0; rep < 600; ++rep) {
    const double sigma = 0.8 + 0.4 * U(rng);
    const double energy = std::exp(std::log(200.0) + (std::log(3000.0) - std::log(200.0)) * U(rng));
    const std::vector<Spot> spots = {{Eigen::Vector2d(40 + 10 * U(rng), 30 + 10 * U(rng)), energy}};
    const cv::Mat img = render(spots, sigma, 1.0, rng);
    auto d = detectBlobs(img, BlobOptions{});
    ASSERT_TRUE(d.isOk());
    ASSERT_LE(d->blobs.size(), 1u);
    if (d->blobs.empty()) continue;  // the faintest, widest may stay below the threshold
    const Blob& b = d->blobs[0];
    auto a = deblendBlob(img, b, *d, loose.deblend);
    auto s = deblendBlob(img, b, *d, strict.deblend);
    auto m = deblendBlob(img, b, *d, mad.deblend);
    ASSERT_TRUE(a.isOk() && s.isOk() && m.isOk());
    ASSERT_EQ(a->chi2.size(), a->chi2_bound.size());
    ++n;
    fail_loose += a->merged ? 1 : 0;
    fail_strict += s->merged ? 1 : 0;
    fail_mad += m->merged ? 1 : 0;
    // A single that fails at 5 % is still never split: at most dropped (it fits one LED).
    EXPECT_EQ(a->components.size(), 1u);
  }
  std::printf(
      "single LEDs: one-PSF test failed %d (5 %% level), %d (z 3.5), %d (MAD noise) of %d\n",
      fail_loose, fail_strict, fail_mad, n);
  // 5 % of 600 = 30, binomial sigma 5.3.
  EXPECT_GE(fail_loose, 14);
  EXPECT_LE(fail_loose, 46);
  EXPECT_LE(fail_strict, 1);
  EXPECT_EQ(fail_mad, 0);
}

// Two LEDs of one body 0.5 / 1.0 / 1.5 / 3 px apart, 300-600 DN each and 0.9 px wide (the
// scanner's LEDs 8 m from a 5 MP tracker): from 1 px on the one-PSF fit fails its test every
// time, and the blob either splits into two centres or gives none; never one centre between the
// two LEDs. 3 px apart it always splits. The split centres are unbiased (the mean of their errors
// along the pair's axis, in units of their own sigma, within 3 / sqrt(n) of 0) and their sigma
// is honest (chi-square per axis near 1).
TEST(LedDeblendChi2, MergedPairsAreSplitOrDroppedNeverAveraged) {
  std::mt19937 rng(23);
  std::uniform_real_distribution<double> U(0, 1);
  LedTrackingOptions o = chi2On();
  o.min_centroid_sigma_px = 0;
  for (double sep : {0.5, 1.0, 1.5, 3.0}) {
    int merged = 0, split = 0, dropped = 0, single = 0, n = 0;
    double sum_norm = 0, sum_norm2 = 0, sum2 = 0;
    const int reps = 60;
    for (int rep = 0; rep < reps; ++rep) {
      const double a = 2 * M_PI * U(rng);
      const Eigen::Vector2d dir(std::cos(a), std::sin(a));
      const Eigen::Vector2d c0(48 + U(rng), 36 + U(rng));
      const std::vector<Spot> spots = {{c0 - 0.5 * sep * dir, 300 + 300 * U(rng)},
                                       {c0 + 0.5 * sep * dir, 300 + 300 * U(rng)}};
      const cv::Mat img = render(spots, 0.9, 1.0, rng);
      auto r = detectLedCentres(img, o);
      ASSERT_TRUE(r.isOk());
      ASSERT_EQ(r->tested_blobs, 1u) << sep;
      merged += static_cast<int>(r->merged_blobs);
      if (r->split_blobs == 1) {
        ++split;
        ASSERT_EQ(r->centres.size(), 2u);
        for (const LedCentre& c : r->centres) {
          const Spot& s =
              (c.px - spots[0].c).norm() < (c.px - spots[1].c).norm() ? spots[0] : spots[1];
          const Spot& other = &s == &spots[0] ? spots[1] : spots[0];
          const Eigen::Vector2d out = (s.c - other.c).normalized();
          const Eigen::Vector2d e = c.px - s.c;
          sum_norm += e.dot(out) / c.sigma_px;
          sum_norm2 += e.squaredNorm() / (c.sigma_px * c.sigma_px);
          sum2 += e.squaredNorm();
          ++n;
        }
      } else if (r->unresolved_blobs == 1) {
        ++dropped;
        EXPECT_TRUE(r->centres.empty());
      } else {
        ++single;
      }
    }
    std::printf(
        "pairs %.1f px apart: %d of %d failed the one-PSF test, %d split, %d dropped, %d "
        "one centre; split centres rms %.4f px, mean outward error %.2f sigma, chi2 per "
        "axis %.2f\n",
        sep, merged, reps, split, dropped, single, n ? std::sqrt(sum2 / n) : 0.0,
        n ? sum_norm / n : 0.0, n ? sum_norm2 / (2.0 * n) : 0.0);
    if (sep >= 1.0) {
      EXPECT_EQ(merged, reps) << sep;
      EXPECT_EQ(single, 0) << sep;
    }
    if (sep >= 3.0) {
      EXPECT_EQ(split, reps);
    }
    if (n >= 20) {
      EXPECT_LT(std::abs(sum_norm / n), 3.0 / std::sqrt(n)) << sep;
      EXPECT_GT(sum_norm2 / (2.0 * n), 0.5) << sep;
      EXPECT_LT(sum_norm2 / (2.0 * n), 2.0) << sep;
    }
  }
}

TEST(LedDeblend, BadOptionsAreNamed) {
  LedTrackingOptions o = deblendOn();
  o.deblend.max_components = 0;
  auto r = detectLedCentres(cv::Mat(10, 10, CV_8UC1, cv::Scalar(0)), o);
  ASSERT_FALSE(r.isOk());
  EXPECT_EQ(r.status().field(), "deblend.max_components");
  o = deblendOn();
  o.deblend.min_fraction = 0.6;
  EXPECT_EQ(o.validate().field(), "deblend.min_fraction");
  o = deblendOn();
  o.deblend.noise_dn = -1;
  EXPECT_EQ(o.validate().field(), "deblend.noise_dn");
  o = deblendOn();
  o.deblend.model_error = 1.5;
  EXPECT_EQ(o.validate().field(), "deblend.model_error");
  o = deblendOn();
  o.deblend.min_separation_sigmas = -1;
  EXPECT_EQ(o.validate().field(), "deblend.min_separation_sigmas");
}

}  // namespace
}  // namespace adit::tracking
