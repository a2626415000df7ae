// LED tracks, trajectory descriptors and stereo matching of one tracker
// (000_ffe26f2a8e264b69.txt, Sect. 2.1.1): exact answers on synthetic rectified blobs moving on
// known paths, and rendered LEDs (the simulator's LedRenderer) through the whole pipeline.
#include "adit/tracking/led_tracking.hpp"

#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <cmath>
#include <map>
#include <random>

#include "adit/tracking/sources/sim/artefacts.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/sources/sim/scene.hpp"

namespace adit::tracking {
namespace {

// A tracker whose right camera is slightly rotated and whose cameras are distorted, so the
// rectification (R1 != I) matters.
StereoRig testRig() {
  StereoRig rig = sim::makeStereoTracker("t", {});
  rig.left.distortion.k1 = -0.05;
  rig.right.distortion.k1 = -0.04;
  rig.T_L_R.linear() =
      Eigen::AngleAxisd(0.01, Eigen::Vector3d(0.2, 1.0, 0.1).normalized()).toRotationMatrix();
  return rig;
}

LedStereoTracker makeTracker(const LedTrackingOptions& options = {}) {
  auto t = LedStereoTracker::create(testRig(), options);
  EXPECT_TRUE(t.isOk()) << t.status().toString();
  return std::move(t).value();
}

struct Synth {
  std::vector<RectifiedBlob> left, right;
};

// Rectified blobs of points in T (exact projections), right rows shifted by row_offset.
Synth project(const LedStereoTracker& t, const std::vector<Eigen::Vector3d>& pts,
              double row_offset = 0) {
  Synth s;
  for (const Eigen::Vector3d& p : pts) {
    s.left.push_back({t.projectRectified(p, false), 0.05});
    Eigen::Vector2d r = t.projectRectified(p, true);
    r.y() -= row_offset;
    s.right.push_back({r, 0.05});
  }
  return s;
}

// The observation nearest to p (nullptr if none within tol).
const LedObservation* nearest(const LedFrame& f, const Eigen::Vector3d& p, double tol) {
  const LedObservation* best = nullptr;
  double bd = tol;
  for (const LedObservation& o : f.leds) {
    const double d = (o.p_T - p).norm();
    if (d <= bd) {
      bd = d;
      best = &o;
    }
  }
  return best;
}

TEST(LedTriangulation, ExactPointAndFirstOrderCovariance) {
  LedStereoTracker t = makeTracker();
  const Eigen::Vector3d p(0.31, -0.22, 4.5);
  const Eigen::Vector2d l = t.projectRectified(p, false), r = t.projectRectified(p, true);
  EXPECT_NEAR(l.y(), r.y(), 1e-9);  // same rectified row
  Eigen::Vector3d q;
  Eigen::Matrix3d C;
  ASSERT_TRUE(triangulateRectifiedLed(t.geometry(), t.rectification().R1, l, r, 0.1, 0.1, q, C));
  EXPECT_LT((q - p).norm(), 1e-9);
  // Monte Carlo over the pixel noise agrees with the first-order covariance.
  std::mt19937_64 rng(5);
  std::normal_distribution<double> N(0.0, 0.1);
  Eigen::Matrix3d mc = Eigen::Matrix3d::Zero();
  const int n = 20000;
  for (int i = 0; i < n; ++i) {
    Eigen::Vector2d ln = l, rn = r;
    ln.x() += N(rng);
    rn.x() += N(rng);
    const double dy = N(rng);
    ln.y() += dy;  // the row of the pair
    rn.y() += dy;
    Eigen::Vector3d s;
    Eigen::Matrix3d unused;
    ASSERT_TRUE(
        triangulateRectifiedLed(t.geometry(), t.rectification().R1, ln, rn, 0.1, 0.1, s, unused));
    mc += (s - p) * (s - p).transpose();
  }
  mc /= n;
  // The model's row noise is that of the mean of two rows (0.1 / sqrt(2)); the simulation draws
  // one row with 0.1, so compare the depth (dominant) and lateral x terms, which do not depend
  // on the row.
  const Eigen::Matrix3d R1 = t.rectification().R1;
  const Eigen::Matrix3d mc_rect = R1 * mc * R1.transpose(), C_rect = R1 * C * R1.transpose();
  EXPECT_NEAR(mc_rect(2, 2) / C_rect(2, 2), 1.0, 0.05);
  EXPECT_NEAR(mc_rect(0, 0) / C_rect(0, 0), 1.0, 0.05);
  EXPECT_NEAR(mc_rect(0, 2) / C_rect(0, 2), 1.0, 0.08);
  // Negative disparity: no point.
  EXPECT_FALSE(triangulateRectifiedLed(t.geometry(), t.rectification().R1, r, l, 0.1, 0.1, q, C));
}

// LEDs moving on known straight paths: every LED is matched, triangulated exactly, and keeps
// its track id.
TEST(LedTracking, LedsOnKnownPathsAreTriangulatedExactlyWithStableTracks) {
  LedStereoTracker t = makeTracker();
  const std::vector<Eigen::Vector3d> start = {
      {-0.3, 0.10, 3.0}, {0.0, 0.05, 3.1}, {0.25, -0.1, 2.9}, {0.1, 0.2, 3.2}, {-0.15, -0.2, 3.05}};
  const Eigen::Vector3d velocity(0.012, -0.004, 0.03);  // m per frame
  std::map<std::size_t, std::uint64_t> track_of_led;
  for (int k = 0; k < 30; ++k) {
    std::vector<Eigen::Vector3d> pts;
    for (const auto& p : start) pts.push_back(p + k * velocity);
    const Synth s = project(t, pts);
    auto f = t.processBlobs(1000 + k, s.left, s.right);
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    EXPECT_EQ(f->frame_index, static_cast<std::uint64_t>(k));
    ASSERT_EQ(f->leds.size(), pts.size()) << "frame " << k;
    EXPECT_EQ(f->ambiguous, 0u);
    for (std::size_t i = 0; i < pts.size(); ++i) {
      const LedObservation* o = nearest(*f, pts[i], 1e-6);
      ASSERT_NE(o, nullptr) << "frame " << k << " led " << i;
      EXPECT_LT((o->p_T - pts[i]).norm(), 1e-9);
      if (k == 0) track_of_led[i] = o->left_track;
      EXPECT_EQ(o->left_track, track_of_led[i]) << "frame " << k << " led " << i;
      EXPECT_GT(o->cov_T(2, 2), 0.0);
    }
  }
}

// Blobs given directly in rectified pixels: LED i at left (x, y), right (x - d, y - offset).
struct RectLed {
  double x, y, d;
};
Synth rectBlobs(const std::vector<RectLed>& leds, double row_offset = 0) {
  Synth s;
  for (const RectLed& l : leds) {
    s.left.push_back({Eigen::Vector2d(l.x, l.y), 0.05});
    s.right.push_back({Eigen::Vector2d(l.x - l.d, l.y - row_offset), 0.05});
  }
  return s;
}
// The observation whose left blob is at x (nullptr if none); its disparity tells the pairing.
const LedObservation* byLeftX(const LedFrame& f, double x) {
  for (const LedObservation& o : f.leds)
    if (std::abs(o.left_rect_px.x() - x) < 1e-9) return &o;
  return nullptr;
}

// Two LEDs whose rows cross: at the crossing frame both sit on one rectified row and only their
// trajectories (the y-sequences before) tell which right blob belongs to which left blob.
TEST(LedTracking, SameRowLedsAreResolvedByTheirTrajectories) {
  LedTrackingOptions opt;
  opt.keep_matches = false;  // match every frame from the descriptors alone
  opt.row_tolerance_px = 2.0;
  opt.row_offset_samples = 0;
  LedStereoTracker t = makeTracker(opt);
  LedTrackingOptions opt1 = opt;
  opt1.window_frames = 1;  // a descriptor of the current row only
  LedStereoTracker t1 = makeTracker(opt1);
  // A moves down, B up; they meet on row 106 at frame 3 (disparities 80 and 60 px, so a wrong
  // pair would show a wrong disparity).
  for (int k = 0; k <= 3; ++k) {
    const std::vector<RectLed> leds = {{200.0 + k, 100.0 + 2 * k, 80.0},
                                       {300.0 - k, 112.0 - 2 * k, 60.0}};
    const Synth s = rectBlobs(leds);
    auto f = t.processBlobs(k, s.left, s.right);
    auto f1 = t1.processBlobs(k, s.left, s.right);
    ASSERT_TRUE(f.isOk() && f1.isOk());
    if (k < 3) continue;
    // With trajectories: both LEDs matched to their own partner.
    ASSERT_EQ(f->leds.size(), 2u);
    EXPECT_EQ(f->ambiguous, 0u);
    for (const RectLed& l : leds) {
      const LedObservation* o = byLeftX(*f, l.x);
      ASSERT_NE(o, nullptr);
      EXPECT_NEAR(o->left_rect_px.x() - o->right_rect_px.x(), l.d, 1e-9);
      EXPECT_EQ(o->descriptor_frames, 4);
      const Eigen::Vector3d p_rect = t.rectification().R1 * o->p_T;
      EXPECT_NEAR(p_rect.z(), t.geometry().fx_px * t.geometry().baseline_m / l.d, 1e-9);
    }
    // Without: ambiguous, and nothing wrong is produced.
    EXPECT_EQ(f1->leds.size(), 0u);
    EXPECT_EQ(f1->ambiguous, 2u);
  }
}

// Moves p along its y (small Newton steps) until its rectified left row is anchor's.
void moveOntoRectifiedRowOf(const LedStereoTracker& t, const Eigen::Vector3d& anchor,
                            Eigen::Vector3d& p) {
  const Eigen::Vector2d a = t.projectRectified(anchor, false);
  Eigen::Vector2d b = t.projectRectified(p, false);
  for (int it = 0; it < 5; ++it) {
    const double h = 1e-6;
    Eigen::Vector3d ph = p;
    ph.y() += h;
    const double dydY = (t.projectRectified(ph, false).y() - b.y()) / h;
    p.y() -= (b.y() - a.y()) / dydY;
    b = t.projectRectified(p, false);
  }
}

// LEDs that move in parallel on one row can never be told apart: no output, no wrong point.
TEST(LedTracking, ParallelSameRowLedsStayUnmatched) {
  LedTrackingOptions opt;
  opt.row_offset_samples = 0;
  LedStereoTracker t = makeTracker(opt);
  for (int k = 0; k < 12; ++k) {
    // Same depth and row, 0.2 m apart along x: identical y-sequences.
    const std::vector<Eigen::Vector3d> pts = {{-0.1 + 0.01 * k, 0.05 + 0.005 * k, 3.0},
                                              {0.1 + 0.01 * k, 0.05 + 0.005 * k, 3.0},
                                              {0.0, -0.3, 2.5}};  // a third, alone on its row
    // The rectification's R1 tilts rows slightly; place the pair exactly on one rectified row.
    std::vector<Eigen::Vector3d> q = pts;
    moveOntoRectifiedRowOf(t, q[0], q[1]);
    const Synth s = project(t, q);
    auto f = t.processBlobs(k, s.left, s.right);
    ASSERT_TRUE(f.isOk());
    ASSERT_EQ(f->leds.size(), 1u) << "frame " << k;
    EXPECT_LT((f->leds[0].p_T - q[2]).norm(), 1e-9);
    EXPECT_EQ(f->ambiguous, 2u);
  }
}

// The same ambiguous pair with report_candidates: both true pairings are among the candidates
// (with the wrong ones, which triangulate elsewhere); the LEDs themselves stay unmatched.
TEST(LedTracking, ParallelSameRowLedsAreReportedAsCandidates) {
  LedTrackingOptions opt;
  opt.row_offset_samples = 0;
  opt.report_candidates = true;
  LedStereoTracker t = makeTracker(opt);
  for (int k = 0; k < 12; ++k) {
    std::vector<Eigen::Vector3d> q = {{-0.1 + 0.01 * k, 0.05 + 0.005 * k, 3.0},
                                      {0.1 + 0.01 * k, 0.05 + 0.005 * k, 3.0}};
    moveOntoRectifiedRowOf(t, q[0], q[1]);
    const Synth s = project(t, q);
    auto f = t.processBlobs(k, s.left, s.right);
    ASSERT_TRUE(f.isOk());
    EXPECT_TRUE(f->leds.empty());
    ASSERT_GE(f->candidates.size(), 2u);
    ASSERT_LE(f->candidates.size(), 4u);
    for (const Eigen::Vector3d& p : q) {
      int exact = 0;
      for (const LedObservation& c : f->candidates) exact += (c.p_T - p).norm() < 1e-9 ? 1 : 0;
      EXPECT_EQ(exact, 1) << "frame " << k;
    }
    for (const LedObservation& c : f->candidates) {
      const bool right = (c.p_T - q[0]).norm() < 1e-9 || (c.p_T - q[1]).norm() < 1e-9;
      if (!right) {
        EXPECT_GT((c.p_T - q[0]).norm(), 0.1);
        EXPECT_GT((c.p_T - q[1]).norm(), 0.1);
      }
    }
  }
}

// Jumps larger than the LED spacing (a fast body entering the view): the shift vote keeps every
// track on its LED where nearest-blob association would swap them.
TEST(LedTracking, LargeCommonJumpsKeepTracksOnTheirLeds) {
  LedStereoTracker t = makeTracker();
  // Six LEDs on a line in the image, 14 px apart, moving 18 px per frame to the right.
  const double f = t.geometry().fx_px, z = 2.0;
  std::vector<Eigen::Vector3d> base;
  for (int i = 0; i < 6; ++i) base.push_back({(-150.0 + 14.0 * i) * z / f, 0.02 * i, z});
  std::map<std::size_t, std::uint64_t> track_of;
  for (int k = 0; k < 10; ++k) {
    std::vector<Eigen::Vector3d> pts;
    for (const auto& p : base) pts.push_back(p + Eigen::Vector3d(18.0 * k * z / f, 0, 0));
    const Synth s = project(t, pts);
    auto fr = t.processBlobs(k, s.left, s.right);
    ASSERT_TRUE(fr.isOk());
    ASSERT_EQ(fr->left_tracks, 6u) << "frame " << k;  // no track lost, none started anew
    for (std::size_t i = 0; i < pts.size(); ++i) {
      const LedObservation* o = nearest(*fr, pts[i], 1e-6);
      ASSERT_NE(o, nullptr) << "frame " << k << " led " << i;
      if (k == 0) track_of[i] = o->left_track;
      EXPECT_EQ(o->left_track, track_of[i]);
    }
  }
}

// A residual row offset between the views (calibration error) larger than the row gap of two
// LEDs would swap them; it is estimated from the isolated pairs and removed.
TEST(LedTracking, ResidualRowOffsetIsEstimatedAndRemoved) {
  const double offset = 0.45;
  // Four LEDs alone on their rows, and two stationary ones whose rows differ by 0.3 px.
  const std::vector<RectLed> leds = {{100, 60, 70},   {200, 140, 90},   {300, 220, 50},
                                     {400, 380, 110}, {250, 300.0, 80}, {270, 300.3, 60}};
  LedStereoTracker t = makeTracker();
  for (int k = 0; k < 20; ++k) {
    const Synth s = rectBlobs(leds, offset);
    auto f = t.processBlobs(k, s.left, s.right);
    ASSERT_TRUE(f.isOk());
    if (k < 19) continue;
    EXPECT_NEAR(t.rowOffsetPx(), offset, 1e-9);
    ASSERT_EQ(f->leds.size(), leds.size());
    for (const RectLed& l : leds) {
      const LedObservation* o = byLeftX(*f, l.x);
      ASSERT_NE(o, nullptr);
      EXPECT_NEAR(o->left_rect_px.x() - o->right_rect_px.x(), l.d, 1e-9);
    }
  }
  // The control: without the estimate the pair is swapped (or left ambiguous).
  LedTrackingOptions no;
  no.row_offset_samples = 0;
  LedStereoTracker u = makeTracker(no);
  for (int k = 0; k < 20; ++k) {
    const Synth s = rectBlobs(leds, offset);
    auto f = u.processBlobs(k, s.left, s.right);
    ASSERT_TRUE(f.isOk());
    if (k < 19) continue;
    int right_pairs = 0;
    for (const RectLed& l : {leds[4], leds[5]}) {
      const LedObservation* o = byLeftX(*f, l.x);
      if (o && std::abs(o->left_rect_px.x() - o->right_rect_px.x() - l.d) < 1e-9) ++right_pairs;
    }
    EXPECT_LT(right_pairs, 2);
  }
}

// A residual row offset larger than row_tolerance_px (tracker 2 of `bench/run longrange` has
// -1.0 to -1.2 px from its calibration errors): no correct pair is within the tolerance at
// offset 0, while a wrong one is (LED 1's right blob lies 0.2 px from LED 0's left row). The
// offset must come from the densest cluster of row differences, not from the isolated pairs
// of the unknown offset, which are the wrong ones here.
TEST(LedTracking, RowOffsetBeyondTheToleranceIsBootstrappedFromTheDensestCluster) {
  const double offset = 1.2;
  const std::vector<RectLed> leds = {{100, 60, 70},   {220, 58.8, 90}, {300, 220, 50},
                                     {400, 380, 110}, {150, 300, 80},  {500, 450, 60}};
  ASSERT_GT(offset, LedTrackingOptions{}.row_tolerance_px);
  ASSERT_LT(offset, LedTrackingOptions{}.max_row_offset_px);
  const auto correctPairs = [&](LedStereoTracker& t, double& offset_out) {
    int correct = 0;
    for (int k = 0; k < 20; ++k) {
      const Synth s = rectBlobs(leds, offset);
      auto f = t.processBlobs(k, s.left, s.right);
      EXPECT_TRUE(f.isOk());
      if (!f.isOk() || k < 19) continue;
      for (const RectLed& l : leds) {
        const LedObservation* o = byLeftX(*f, l.x);
        if (o && std::abs(o->left_rect_px.x() - o->right_rect_px.x() - l.d) < 1e-9) ++correct;
      }
    }
    offset_out = t.rowOffsetPx();
    return correct;
  };
  LedStereoTracker t = makeTracker();
  double estimated = 0;
  EXPECT_EQ(correctPairs(t, estimated), static_cast<int>(leds.size()));
  EXPECT_NEAR(estimated, offset, 1e-9);
  // The control: without the estimate no pair is within the tolerance but the wrong one.
  LedTrackingOptions no;
  no.row_offset_samples = 0;
  LedStereoTracker u = makeTracker(no);
  EXPECT_EQ(correctPairs(u, estimated), 0);
}

// Rendered LEDs (blob detection on raw, distorted images, rectified centroids) at 2-3 m.
TEST(LedTracking, RenderedLedsAreTriangulatedToAMillimetreRms) {
  StereoRig rig = testRig();
  auto scene = sim::Scene::create(sim::makePlaneScene({0, 0, 30}, {0, 0, -1}));
  ASSERT_TRUE(scene.isOk());
  sim::LedConfig lc;
  lc.energy_dn_at_1m = 8000;  // not saturated at 2 m
  const sim::LedRenderer renderer(*scene, lc);
  auto t = LedStereoTracker::create(rig);
  ASSERT_TRUE(t.isOk());
  // The tracker frame is W here (T_W_T = identity).
  const std::vector<Eigen::Vector3d> leds = {{-0.12, 0.05, 2.4},
                                             {0.10, -0.08, 2.5},
                                             {0.02, 0.12, 2.45},
                                             {0.15, 0.10, 2.6},
                                             {-0.05, -0.11, 2.35}};
  double worst = 0, sum2 = 0;
  std::size_t seen = 0;
  for (int k = 0; k < 8; ++k) {
    std::vector<Eigen::Vector3d> pts;
    for (const auto& p : leds) pts.push_back(p + Eigen::Vector3d(0.01 * k, 0.004 * k, -0.02 * k));
    auto l = renderer.render(rig.left, Eigen::Isometry3d::Identity(), pts, 10 + k);
    auto r = renderer.render(rig.right, rig.T_L_R, pts, 100 + k);
    ASSERT_TRUE(l.isOk() && r.isOk());
    auto f = t->process(k * 66'666'667, l->image, r->image);
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    EXPECT_EQ(f->left_blobs, pts.size());
    for (const auto& p : pts) {
      const LedObservation* o = nearest(*f, p, 0.01);
      if (o == nullptr) continue;
      ++seen;
      worst = std::max(worst, (o->p_T - p).norm());
      sum2 += (o->p_T - p).squaredNorm();
      // The error is within a few of its own sigmas.
      const Eigen::Vector3d e = o->p_T - p;
      EXPECT_LT(e.dot(o->cov_T.ldlt().solve(e)), 25.0);
    }
    EXPECT_EQ(f->leds.size(), pts.size());
  }
  EXPECT_EQ(seen, 8 * leds.size());
  // Mostly depth error: sigma_z = Z^2 sigma_d / (f b) is about 0.5 mm at 2.5 m for 0.03 px.
  EXPECT_LT(std::sqrt(sum2 / static_cast<double>(seen)), 1e-3);
  EXPECT_LT(worst, 2.5e-3);
}

// The residual row offset varies over the image (calibration errors of focal length, principal
// point and distortion): 0.45 px on the left, 0.95 px on the right. Two LEDs on the right whose
// rows differ by 0.45 px are paired the wrong way round by the global offset and the right way by
// the local one.
TEST(LedTracking, RowOffsetIsEstimatedLocally) {
  struct Led {
    double x, y, d, offset;
  };
  const std::vector<Led> leds = {
      {60, 60, 70, 0.45},     {100, 140, 90, 0.45},   {140, 220, 50, 0.45}, {180, 380, 110, 0.45},
      {220, 100, 60, 0.45},   {260, 420, 80, 0.45},   {540, 340, 70, 0.95}, {600, 260, 50, 0.95},
      {560, 300.0, 80, 0.95}, {580, 300.45, 60, 0.95}};
  const auto blobs = [&] {
    Synth s;
    for (const Led& l : leds) {
      s.left.push_back({Eigen::Vector2d(l.x, l.y), 0.05});
      s.right.push_back({Eigen::Vector2d(l.x - l.d, l.y - l.offset), 0.05});
    }
    return s;
  };
  for (int local = 0; local < 2; ++local) {
    LedTrackingOptions o;
    if (!local) o.local_row_offset_radius_frac = 0;
    LedStereoTracker t = makeTracker(o);
    int correct = 0;
    for (int k = 0; k < 30; ++k) {
      const Synth s = blobs();
      auto f = t.processBlobs(k, s.left, s.right);
      ASSERT_TRUE(f.isOk());
      if (k < 29) continue;
      EXPECT_NEAR(t.rowOffsetPx(), 0.45, 1e-9);
      for (const Led& l : {leds[8], leds[9]}) {
        const LedObservation* ob = byLeftX(*f, l.x);
        if (ob && std::abs(ob->left_rect_px.x() - ob->right_rect_px.x() - l.d) < 1e-9) ++correct;
      }
    }
    if (local)
      EXPECT_EQ(correct, 2);
    else
      EXPECT_LT(correct, 2);
  }
}

// Far away (an LED's energy a few hundred DN) the Gaussian-weighted centroid is several times
// more precise than the flat window centroid of detectBlobs, and so is the triangulated depth.
TEST(LedTracking, GaussianCentroidsTriangulateFarLedsBetter) {
  StereoRig rig = testRig();
  auto scene = sim::Scene::create(sim::makePlaneScene({0, 0, 30}, {0, 0, -1}));
  ASSERT_TRUE(scene.isOk());
  sim::LedConfig lc;
  lc.energy_dn_at_1m = 2500;  // about 400 DN at 2.5 m
  const sim::LedRenderer renderer(*scene, lc);
  const std::vector<Eigen::Vector3d> leds = {{-0.12, 0.05, 2.4},
                                             {0.10, -0.08, 2.5},
                                             {0.02, 0.12, 2.45},
                                             {0.15, 0.10, 2.6},
                                             {-0.05, -0.11, 2.35}};
  double rms[2] = {0, 0};
  for (int gaussian = 0; gaussian < 2; ++gaussian) {
    LedTrackingOptions o;
    o.gaussian_centroid_iterations = gaussian ? 10 : 0;
    auto t = LedStereoTracker::create(rig, o);
    ASSERT_TRUE(t.isOk());
    double sum2 = 0;
    std::size_t seen = 0;
    for (int k = 0; k < 12; ++k) {
      std::vector<Eigen::Vector3d> pts;
      for (const auto& p : leds) pts.push_back(p + Eigen::Vector3d(0.01 * k, 0.004 * k, 0.0));
      auto l = renderer.render(rig.left, Eigen::Isometry3d::Identity(), pts, 10 + k);
      auto r = renderer.render(rig.right, rig.T_L_R, pts, 100 + k);
      ASSERT_TRUE(l.isOk() && r.isOk());
      auto f = t->process(k * 66'666'667, l->image, r->image);
      ASSERT_TRUE(f.isOk()) << f.status().toString();
      for (const auto& p : pts) {
        const LedObservation* ob = nearest(*f, p, 0.02);
        if (ob == nullptr) continue;
        ++seen;
        sum2 += (ob->p_T - p).squaredNorm();
      }
    }
    ASSERT_GT(seen, 30u);
    rms[gaussian] = std::sqrt(sum2 / static_cast<double>(seen));
  }
  std::printf("triangulation RMS: flat window %.3f mm, Gaussian-weighted %.3f mm\n", 1e3 * rms[0],
              1e3 * rms[1]);
  EXPECT_LT(rms[1], 0.6 * rms[0]);
}

TEST(LedTracking, BadInputIsNamed) {
  LedTrackingOptions bad;
  bad.window_frames = 0;
  auto t = LedStereoTracker::create(testRig(), bad);
  ASSERT_FALSE(t.isOk());
  EXPECT_EQ(t.status().field(), "window_frames");
  bad = {};
  bad.blobs.min_area_px = 0;
  t = LedStereoTracker::create(testRig(), bad);
  ASSERT_FALSE(t.isOk());
  EXPECT_EQ(t.status().field(), "blobs.min_area_px");

  LedStereoTracker u = makeTracker();
  ASSERT_TRUE(u.processBlobs(10, {}, {}).isOk());
  auto again = u.processBlobs(10, {}, {});
  ASSERT_FALSE(again.isOk());
  EXPECT_EQ(again.status().field(), "stamp_ns");
  auto nan = u.processBlobs(11, {{Eigen::Vector2d(NAN, 1), 0.1}}, {});
  ASSERT_FALSE(nan.isOk());
  EXPECT_EQ(nan.status().field(), "left_blobs[0]");
  auto small = u.process(12, cv::Mat(10, 10, CV_8UC1, cv::Scalar(0)), cv::Mat());
  ASSERT_FALSE(small.isOk());
  EXPECT_EQ(small.status().field(), "left");
}

}  // namespace
}  // namespace adit::tracking
