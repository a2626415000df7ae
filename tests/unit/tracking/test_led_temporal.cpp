// Temporal filtering of the triangulated LEDs (led_tracking.hpp, TemporalFilterOptions): the fit
// itself on exact polynomials, and LedStereoTracker on synthetic rectified blobs with known
// paths and noise (a smooth path, a jump, a stationary LED).
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <cmath>
#include <random>
#include <vector>

#include "adit/tracking/led_tracking.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"

namespace adit::tracking {
namespace {

using FilterSample = LedStereoTracker::Track::FilterSample;

LedStereoTracker makeTracker(bool temporal, int window = 30, int degree = 2) {
  StereoRig rig = sim::makeStereoTracker("t", {2592, 1944, 50, 0.5});
  LedTrackingOptions o;
  o.row_offset_samples = 0;  // the rows are exact here
  o.temporal.enabled = temporal;
  o.temporal.window_frames = window;
  o.temporal.degree = degree;
  auto t = LedStereoTracker::create(rig, o);
  EXPECT_TRUE(t.isOk()) << t.status().toString();
  return std::move(t).value();
}

// Noisy rectified blobs of the points (each coordinate of each image with sigma_px, independent,
// as triangulateRectifiedLed's covariance assumes).
void noisyBlobs(const LedStereoTracker& t, const std::vector<Eigen::Vector3d>& pts, double sigma_px,
                std::mt19937_64& rng, std::vector<RectifiedBlob>& left,
                std::vector<RectifiedBlob>& right) {
  std::normal_distribution<double> n(0.0, sigma_px);
  left.clear();
  right.clear();
  for (const Eigen::Vector3d& p : pts) {
    Eigen::Vector2d l = t.projectRectified(p, false), r = t.projectRectified(p, true);
    l += Eigen::Vector2d(n(rng), n(rng));
    r += Eigen::Vector2d(n(rng), n(rng));
    left.push_back({l, sigma_px});
    right.push_back({r, sigma_px});
  }
}

const LedObservation* nearest(const LedFrame& f, const Eigen::Vector3d& p, double tol) {
  const LedObservation* best = nullptr;
  for (const LedObservation& o : f.leds)
    if ((o.p_T - p).norm() <= tol &&
        (best == nullptr || (o.p_T - p).norm() < (best->p_T - p).norm()))
      best = &o;
  return best;
}

std::deque<FilterSample> polynomialSamples(int n, std::uint64_t first, const Eigen::Vector3d& c0,
                                           const Eigen::Vector3d& c1, const Eigen::Vector3d& c2) {
  std::deque<FilterSample> s;
  for (int i = 0; i < n; ++i) {
    const double t = i;
    FilterSample f;
    f.frame = first + static_cast<std::uint64_t>(i);
    f.p_T = c0 + t * c1 + t * t * c2;
    f.cov_T = Eigen::Vector3d(1e-6, 2e-6, 4e-5).asDiagonal();
    s.push_back(f);
  }
  return s;
}

TEST(LedTemporalFit, ReproducesPolynomialsOfItsDegreeExactly) {
  const Eigen::Vector3d c0(0.3, -0.2, 8.0), c1(0.01, 0.002, 0.03), c2(1e-4, -2e-5, 3e-4);
  const auto s = polynomialSamples(20, 100, c0, c1, c2);
  LedTrajectoryFit fit;
  // Degree 2 at the newest frame (119) and extrapolated one frame ahead.
  ASSERT_TRUE(fitLedTrajectory(s, 119, 2, fit));
  EXPECT_LT((fit.p_T - (c0 + 19.0 * c1 + 361.0 * c2)).norm(), 1e-9);
  EXPECT_NEAR(fit.reduced_chi2, 0.0, 1e-9);
  EXPECT_EQ(fit.dof, 3 * 20 - 9);
  ASSERT_TRUE(fitLedTrajectory(s, 120, 2, fit));
  EXPECT_LT((fit.p_T - (c0 + 20.0 * c1 + 400.0 * c2)).norm(), 1e-9);
  // Degree 1 on a straight path; degree 1 on the curved one misses by the curvature.
  const auto line = polynomialSamples(20, 0, c0, c1, Eigen::Vector3d::Zero());
  ASSERT_TRUE(fitLedTrajectory(line, 19, 1, fit));
  EXPECT_LT((fit.p_T - (c0 + 19.0 * c1)).norm(), 1e-9);
  ASSERT_TRUE(fitLedTrajectory(s, 119, 1, fit));
  // Least-squares line through t^2 on t = 0 .. 19, at t = 19: 361 - (19 * 19 - 57) = 57.
  EXPECT_NEAR((fit.p_T - (c0 + 19.0 * c1 + 361.0 * c2)).z(), -57.0 * c2.z(), 1e-9);
  EXPECT_GT(fit.reduced_chi2, 1.0);
  // Fewer points than the degree needs: the degree they allow (one point: itself).
  const auto one = polynomialSamples(1, 5, c0, c1, c2);
  ASSERT_TRUE(fitLedTrajectory(one, 5, 2, fit));
  EXPECT_LT((fit.p_T - c0).norm(), 1e-12);
  EXPECT_NEAR(fit.cov_T(2, 2), 4e-5, 1e-15);
  EXPECT_EQ(fit.dof, 0);
  // Equal covariances, degree 0: the mean, its covariance C / n.
  ASSERT_TRUE(fitLedTrajectory(line, 19, 0, fit));
  EXPECT_LT((fit.p_T - (c0 + 9.5 * c1)).norm(), 1e-9);
  EXPECT_NEAR(fit.cov_T(2, 2), 4e-5 / 20, 1e-15);
  EXPECT_FALSE(fitLedTrajectory({}, 0, 2, fit));
}

TEST(LedTemporalFit, OptionsAreValidated) {
  LedTrackingOptions o;
  o.temporal.window_frames = 0;
  EXPECT_EQ(o.validate().field(), "temporal.window_frames");
  o = {};
  o.temporal.degree = 4;
  EXPECT_EQ(o.validate().field(), "temporal.degree");
  o = {};
  o.temporal.gate_chi2 = 0;
  EXPECT_EQ(o.validate().field(), "temporal.gate_chi2");
  EXPECT_FALSE(LedTrackingOptions{}.temporal.enabled);  // off by default
}

// Three LEDs on a rigid body 8 m away moving along the line of sight (0.5 m/s at 15 frames/s,
// accelerating) and turning slowly, 0.03 px of centroid noise: the filtered points' error is well
// below the per-frame triangulation's, without a lag (the mean error stays small against the
// noise), and the filter's covariance tells its error.
TEST(LedTemporal, SmoothPathWithNoiseFilteredErrorWellBelowRaw) {
  LedStereoTracker raw = makeTracker(false), filt = makeTracker(true);
  const std::vector<Eigen::Vector3d> body = {{0, 0, 0}, {0.15, 0.02, 0.1}, {-0.1, 0.12, -0.15}};
  std::mt19937_64 rng(11);
  const double sigma = 0.03;
  double se_raw = 0, se_filt = 0, var_stated = 0;
  Eigen::Vector3d bias = Eigen::Vector3d::Zero();
  int n = 0;
  for (int k = 0; k < 150; ++k) {
    const double t = k / 15.0;
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.linear() = Eigen::AngleAxisd(0.07 * std::sin(0.6 * t), Eigen::Vector3d::UnitX()) *
                 Eigen::AngleAxisd(0.05 * std::sin(0.9 * t + 0.3), Eigen::Vector3d::UnitY())
                     .toRotationMatrix();
    T.translation() =
        Eigen::Vector3d(0.4 + 0.02 * std::sin(0.5 * t), 0.1, 8.0 + 0.4 * t + 0.02 * t * t);
    std::vector<Eigen::Vector3d> pts;
    for (const auto& b : body) pts.push_back(T * b);
    std::vector<RectifiedBlob> l, r;
    noisyBlobs(raw, pts, sigma, rng, l, r);
    auto fr = raw.processBlobs(k, l, r);
    auto ff = filt.processBlobs(k, l, r);
    ASSERT_TRUE(fr.isOk() && ff.isOk());
    ASSERT_EQ(fr->leds.size(), 3u) << k;
    ASSERT_EQ(ff->leds.size(), 3u) << k;
    EXPECT_EQ(ff->filter_resets, 0u) << k;
    for (const Eigen::Vector3d& p : pts) {
      const LedObservation* a = nearest(*fr, p, 0.05);
      const LedObservation* b = nearest(*ff, p, 0.05);
      ASSERT_TRUE(a != nullptr && b != nullptr) << k;
      EXPECT_EQ(a->filtered_frames, 0);
      EXPECT_EQ(b->filtered_frames, std::min(k + 1, 30));
      // The frame's own triangulation is kept beside the filtered point.
      EXPECT_LT((b->raw_p_T - a->p_T).norm(), 1e-12);
      EXPECT_LT((b->raw_cov_T - a->cov_T).norm(), 1e-15);
      if (k < 30) continue;  // a full window
      se_raw += (a->p_T - p).squaredNorm();
      se_filt += (b->p_T - p).squaredNorm();
      bias += b->p_T - p;
      var_stated += b->cov_T.trace();
      ++n;
    }
  }
  const double rms_raw = std::sqrt(se_raw / n), rms_filt = std::sqrt(se_filt / n);
  // Theory for a quadratic over 30 equal points, at the newest: sqrt(0.263) = 0.51 of the raw.
  EXPECT_LT(rms_filt, 0.6 * rms_raw) << rms_filt << " vs " << rms_raw;
  EXPECT_GT(rms_filt, 0.35 * rms_raw) << rms_filt << " vs " << rms_raw;
  // No lag: the mean error is a small part of the noise.
  EXPECT_LT((bias / n).norm(), 0.2 * rms_filt) << (bias / n).transpose();
  // The stated covariance agrees with the error (the blobs' sigma is the true one here).
  EXPECT_NEAR(std::sqrt(var_stated / n) / rms_filt, 1.0, 0.25);
}

// A centre that jumps (here the left blob moves 0.8 px at frame 40 and stays: a neighbour merged
// into it) restarts the filter: at the jump the point is that frame's own triangulation, and
// afterwards the filter follows the new position instead of averaging it with the old. A centre
// that turns into a split blob's without moving does not restart it (far away blobs flicker
// between the two states from frame to frame).
TEST(LedTemporal, AJumpRestartsTheFilterASplitAloneDoesNot) {
  LedStereoTracker raw = makeTracker(false), filt = makeTracker(true);
  const Eigen::Vector3d p(0.2, -0.1, 6.0);
  std::mt19937_64 rng(3);
  for (int k = 0; k < 80; ++k) {
    std::vector<RectifiedBlob> l, r;
    noisyBlobs(raw, {p}, 0.02, rng, l, r);
    if (k >= 40) l[0].px.x() += 0.8;
    if (k >= 60) l[0].split = true;
    auto fr = raw.processBlobs(k, l, r);
    auto ff = filt.processBlobs(k, l, r);
    ASSERT_TRUE(fr.isOk() && ff.isOk());
    ASSERT_EQ(fr->leds.size(), 1u);
    ASSERT_EQ(ff->leds.size(), 1u);
    const LedObservation& a = fr->leds[0];
    const LedObservation& b = ff->leds[0];
    EXPECT_EQ(a.left_track, b.left_track);  // one track throughout
    EXPECT_EQ(ff->filter_resets, k == 40 ? 1u : 0u) << k;
    if (k == 40) {
      EXPECT_EQ(b.filtered_frames, 1) << k;
      EXPECT_LT((b.p_T - a.p_T).norm(), 1e-12) << k;
      EXPECT_LT((b.cov_T - a.cov_T).norm(), 1e-15) << k;
    } else if (k > 40) {
      EXPECT_EQ(b.filtered_frames, std::min(k - 39, 30)) << k;
      EXPECT_TRUE(b.from_split == (k >= 60)) << k;
    } else {
      EXPECT_EQ(b.filtered_frames, std::min(k + 1, 30)) << k;
    }
    if (k == 59) {
      // 19 frames after the jump the filter sits at the new position: the jump moved the depth
      // by far more than the filtered point's distance from this frame's.
      const Eigen::Vector3d jumped = a.p_T;
      EXPECT_LT((b.p_T - jumped).norm(), 0.2 * (jumped - p).norm());
    }
  }
}

// With restart_on_split_change (for DeblendOptions::chi2_test) a centre that turns from a single
// blob's into a split blob's restarts the fit, so a split centre is never averaged with single
// ones, and so does the turn back; frames in which the LED's blob was dropped (no blob: a gap)
// do not restart it.
TEST(LedTemporal, ASplitChangeRestartsTheFilterWhenAskedAGapDoesNot) {
  LedStereoTracker raw = makeTracker(false);
  LedTrackingOptions o = makeTracker(true).options();
  o.temporal.restart_on_split_change = true;
  auto made = LedStereoTracker::create(raw.rig(), o);
  ASSERT_TRUE(made.isOk());
  LedStereoTracker filt = std::move(made).value();
  const Eigen::Vector3d p(0.2, -0.1, 6.0);
  std::mt19937_64 rng(9);
  int since = 0;  // the frame of the last restart
  for (int k = 0; k < 90; ++k) {
    std::vector<RectifiedBlob> l, r;
    noisyBlobs(raw, {p}, 0.02, rng, l, r);
    const bool split = k >= 40 && k < 70;
    l[0].split = split;
    const bool gap = k == 20 || k == 50;  // the blob dropped in both images
    if (gap) {
      l.clear();
      r.clear();
    }
    auto fr = raw.processBlobs(k, l, r);
    auto ff = filt.processBlobs(k, l, r);
    ASSERT_TRUE(fr.isOk() && ff.isOk());
    if (gap) {
      EXPECT_TRUE(ff->leds.empty()) << k;
      continue;
    }
    ASSERT_EQ(ff->leds.size(), 1u) << k;
    ASSERT_EQ(fr->leds.size(), 1u) << k;
    const bool restart = k == 40 || k == 70;
    EXPECT_EQ(ff->filter_resets, restart ? 1u : 0u) << k;
    // The window holds the points of the last 30 frames since the restart (a gap is a frame
    // without one).
    if (restart) since = k;
    int expected = 0;
    for (int j = std::max(since, k - 29); j <= k; ++j) expected += j == 20 || j == 50 ? 0 : 1;
    EXPECT_EQ(ff->leds[0].filtered_frames, expected) << k;
    EXPECT_EQ(ff->leds[0].from_split, split) << k;
    if (restart) {
      EXPECT_LT((ff->leds[0].p_T - fr->leds[0].p_T).norm(), 1e-12) << k;
    }
  }
}

// Points that scatter about their fit far more than their covariances say (here the centres' noise
// is three times the stated sigma: the track is not one LED on a smooth path as far as the fit can
// tell) are not filtered: each frame's own point, whose covariance the chain's gates can trust.
TEST(LedTemporal, AWindowScatteringMoreThanItsCovarianceIsNotFiltered) {
  LedStereoTracker raw = makeTracker(false), filt = makeTracker(true);
  LedTrackingOptions lenient = filt.options();
  lenient.temporal.max_reduced_chi2 = 1e9;
  lenient.temporal.gate_chi2 = 1e9;
  auto made = LedStereoTracker::create(filt.rig(), lenient);
  ASSERT_TRUE(made.isOk());
  LedStereoTracker all = std::move(made).value();
  const Eigen::Vector3d p(0.1, 0.05, 5.0);
  std::mt19937_64 rng(5);
  std::normal_distribution<double> n(0.0, 0.09);
  int unfiltered = 0;
  for (int k = 0; k < 60; ++k) {
    std::vector<RectifiedBlob> l = {{raw.projectRectified(p, false), 0.03}};
    std::vector<RectifiedBlob> r = {{raw.projectRectified(p, true), 0.03}};
    l[0].px += Eigen::Vector2d(n(rng), n(rng));
    r[0].px += Eigen::Vector2d(n(rng), n(rng));
    auto fr = raw.processBlobs(k, l, r);
    auto ff = filt.processBlobs(k, l, r);
    auto fa = all.processBlobs(k, l, r);
    ASSERT_TRUE(fr.isOk() && ff.isOk() && fa.isOk());
    ASSERT_EQ(ff->leds.size(), 1u);
    ASSERT_EQ(fa->leds.size(), 1u);
    if (k < 20) continue;
    EXPECT_EQ(fa->leds[0].filtered_frames, std::min(k + 1, 30));  // without the test: filtered
    if (ff->leds[0].filtered_frames == 1) {
      ++unfiltered;
      EXPECT_LT((ff->leds[0].p_T - fr->leds[0].p_T).norm(), 1e-12);
    }
  }
  // Of 40 (after a restart the first few points have too few degrees of freedom to tell).
  EXPECT_GE(unfiltered, 10);
}

// A stationary LED: the filter converges. Degree 0 over a long window is the running mean
// (error and covariance shrink as 1 / sqrt(n)); the default constant-acceleration fit stays
// unbiased and well below the raw error.
TEST(LedTemporal, AStationaryLedConverges) {
  LedStereoTracker raw = makeTracker(false), mean = makeTracker(true, 400, 0),
                   quad = makeTracker(true);
  const Eigen::Vector3d p(-0.3, 0.2, 7.0);
  std::mt19937_64 rng(7);
  double se_raw = 0, se_quad = 0;
  double var0 = 0, last_mean_err = 0;
  for (int k = 0; k < 300; ++k) {
    std::vector<RectifiedBlob> l, r;
    noisyBlobs(raw, {p}, 0.03, rng, l, r);
    auto fr = raw.processBlobs(k, l, r);
    auto fm = mean.processBlobs(k, l, r);
    auto fq = quad.processBlobs(k, l, r);
    ASSERT_TRUE(fr.isOk() && fm.isOk() && fq.isOk());
    ASSERT_EQ(fr->leds.size(), 1u);
    ASSERT_EQ(fm->leds.size(), 1u);
    ASSERT_EQ(fq->leds.size(), 1u);
    if (k == 0) var0 = fr->leds[0].cov_T.trace();
    EXPECT_EQ(fm->leds[0].filtered_frames, k + 1);
    // The covariance of the mean of n nearly equal points: C / n (inflated by the points' reduced
    // chi-square where it exceeds 1).
    const double ratio = fm->leds[0].cov_T.trace() * (k + 1) / var0;
    EXPECT_GT(ratio, 0.95) << k;
    EXPECT_LT(ratio, k < 20 ? 2.0 : 1.3) << k;
    last_mean_err = (fm->leds[0].p_T - p).norm();
    if (k >= 30) {
      se_raw += (fr->leds[0].p_T - p).squaredNorm();
      se_quad += (fq->leds[0].p_T - p).squaredNorm();
    }
  }
  const double raw_rms = std::sqrt(se_raw / 270);
  // After 300 frames the mean is within 3 sigma of the truth, sigma = raw / sqrt(300).
  EXPECT_LT(last_mean_err, 3.0 * raw_rms / std::sqrt(300.0));
  EXPECT_LT(std::sqrt(se_quad / 270), 0.6 * raw_rms);
}

}  // namespace
}  // namespace adit::tracking
