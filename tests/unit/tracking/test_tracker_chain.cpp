// The tracker chain of 000_ffe26f2a8e264b69.txt: LED board calibration (Eq. 1-3), body fits
// with occlusions and outliers, the chain P_k (Eq. 4-6), the hand-over (Sect. 2.2.2) and the
// tracking error E_t (Sect. 3.2), on synthetic LED observations with known truth.
#include "adit/tracking/tracker_chain.hpp"

#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <random>

#include "adit/tracking/line_scanner.hpp"
#include "adit/tracking/sources/sim/artefacts.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/sources/sim/scene.hpp"

namespace adit::tracking {
namespace {

std::vector<Eigen::Vector3d> layout(std::uint64_t seed) {
  auto l = sim::makeMarkerLayout({}, seed);
  EXPECT_TRUE(l.isOk()) << l.status().toString();
  return *l;
}

Eigen::Isometry3d pose(const Eigen::Vector3d& t, const Eigen::Vector3d& aa) {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  if (aa.norm() > 0) T.linear() = Eigen::AngleAxisd(aa.norm(), aa.normalized()).toRotationMatrix();
  T.translation() = t;
  return T;
}

// A stereo tracker's noise: lateral sigma grows with the range, depth sigma with its square.
struct Noise {
  double lateral_per_m = 2e-5;
  double depth_per_m2 = 6e-5;
};

// Observations of body LEDs (T_T_B * body) in tracker frame T; track ids id0 + LED index;
// `skip` LEDs are occluded.
std::vector<LedObservation> observe(const Eigen::Isometry3d& T_T_B,
                                    const std::vector<Eigen::Vector3d>& body, std::uint64_t id0,
                                    const Noise& noise, std::mt19937_64* rng,
                                    const std::vector<int>& skip = {}) {
  std::normal_distribution<double> N(0.0, 1.0);
  std::vector<LedObservation> out;
  for (std::size_t i = 0; i < body.size(); ++i) {
    if (std::find(skip.begin(), skip.end(), static_cast<int>(i)) != skip.end()) continue;
    LedObservation o;
    const Eigen::Vector3d p = T_T_B * body[i];
    const double z = p.norm();
    const Eigen::Vector3d s(noise.lateral_per_m * z, noise.lateral_per_m * z,
                            noise.depth_per_m2 * z * z);
    // Depth along the viewing ray ~ T's z for these geometries.
    o.cov_T = s.cwiseProduct(s).asDiagonal();
    o.p_T = p;
    if (rng != nullptr) o.p_T += Eigen::Vector3d(s.x() * N(*rng), s.y() * N(*rng), s.z() * N(*rng));
    o.left_track = id0 + i;
    o.right_track = id0 + i;
    out.push_back(o);
  }
  return out;
}

TEST(LedBoardCalibration, RecoversTheLedsExactly) {
  const std::vector<Eigen::Vector3d> leds_S = layout(3);
  std::vector<BoardLedView> views;
  for (int v = 0; v < 3; ++v) {
    BoardLedView view;
    view.T_T_W = pose({0.1 * v, -0.2, 2.0 + 0.3 * v}, {0.1, -0.2 * v, 0.05});
    view.T_S_W = pose({0.05, 0.02 * v, 0.5}, {0.02 * v, 0.3, -0.1});
    const Eigen::Isometry3d T_T_S = view.T_T_W * view.T_S_W.inverse();  // Eq. (2)
    for (const auto& p : leds_S) view.leds_T.push_back(T_T_S * p);
    if (v == 2) std::reverse(view.leds_T.begin(), view.leds_T.end());  // any order after view 0
    views.push_back(view);
  }
  auto cal = calibrateLedsWithBoard(views);
  ASSERT_TRUE(cal.isOk()) << cal.status().toString();
  ASSERT_EQ(cal->size(), leds_S.size());
  for (std::size_t i = 0; i < leds_S.size(); ++i) EXPECT_LT(((*cal)[i] - leds_S[i]).norm(), 1e-12);
  EXPECT_EQ(calibrateLedsWithBoard({}).status().field(), "views");
  EXPECT_EQ(calibrateLedsWithBoard(views, -1).status().field(), "max_association_m");
}

// Half the LEDs occluded and spurious points among the observations: graph matching finds the
// body, every visible LED is identified, the spurious points are not.
TEST(BodyFit, HalfOccludedWithOutliersIdentifiesEveryVisibleLed) {
  const std::vector<Eigen::Vector3d> body = layout(7);
  std::mt19937_64 rng(11);
  const Eigen::Isometry3d T = pose({0.3, -0.1, 2.5}, {0.2, -0.4, 0.3});
  const Noise noise;
  std::vector<LedObservation> obs = observe(T, body, 1, noise, &rng, {0, 2, 5, 7, 9, 11});
  std::vector<int> truth;
  for (int i : {1, 3, 4, 6, 8, 10}) truth.push_back(i);
  for (const Eigen::Vector3d& junk :
       {Eigen::Vector3d(0.5, 0.1, 2.7), Eigen::Vector3d(0.2, -0.3, 2.2),
        Eigen::Vector3d(0.31, -0.05, 2.45)}) {
    LedObservation o;
    o.p_T = junk;
    o.cov_T = obs[0].cov_T;
    o.left_track = 99;
    obs.push_back(o);
    truth.push_back(-1);
  }
  auto fit = fitBody(obs, body, {});
  ASSERT_TRUE(fit.isOk()) << fit.status().toString();
  EXPECT_TRUE(fit->graph_matched);
  EXPECT_EQ(fit->body_index, truth);
  EXPECT_EQ(fit->used, 6);
  EXPECT_LT((fit->T_T_B.T.translation() - T.translation()).norm(), 1e-3);
  EXPECT_LT(poseDifference(fit->T_T_B.T, T).tail<3>().norm(), 2e-3);
  // Too few LEDs: not found, named.
  const std::vector<LedObservation> three(obs.begin(), obs.begin() + 3);
  auto none = fitBody(three, body, {});
  ASSERT_FALSE(none.isOk());
  EXPECT_EQ(none.status().code(), StatusCode::kNotFound);
  EXPECT_EQ(none.status().field(), "observed");
}

// A wrong identity carried over from a track (two LEDs swapped) is gated out and the LEDs are
// re-identified by the pose.
TEST(BodyFit, SwappedIdentitiesAreCorrected) {
  const std::vector<Eigen::Vector3d> body = layout(7);
  std::mt19937_64 rng(3);
  const Eigen::Isometry3d T = pose({-0.2, 0.1, 3.0}, {0.1, 0.5, -0.2});
  const std::vector<LedObservation> obs = observe(T, body, 1, {}, &rng);
  std::vector<int> known(obs.size());
  for (std::size_t i = 0; i < known.size(); ++i) known[i] = static_cast<int>(i);
  std::swap(known[2], known[9]);
  auto fit = fitBody(obs, body, known);
  ASSERT_TRUE(fit.isOk()) << fit.status().toString();
  EXPECT_FALSE(fit->graph_matched);
  for (std::size_t i = 0; i < obs.size(); ++i) EXPECT_EQ(fit->body_index[i], static_cast<int>(i));
  // Bad identities are named.
  std::vector<int> twice(obs.size(), 0);
  EXPECT_EQ(fitBody(obs, body, twice).status().field(), "known_index");
  EXPECT_EQ(fitBody(obs, body, {1, 2}).status().field(), "known_index");
}

// The pose covariance matches the scatter of the estimates (Monte Carlo, anisotropic noise).
TEST(BodyFit, CovarianceIsConsistentWithTheScatter) {
  const std::vector<Eigen::Vector3d> body = layout(5);
  const Eigen::Isometry3d T = pose({0.4, 0.2, 6.0}, {0.3, 0.2, 0.1});
  std::vector<int> known(body.size());
  for (std::size_t i = 0; i < known.size(); ++i) known[i] = static_cast<int>(i);
  BodyFitOptions opt;
  opt.body_sigma_m = 0;
  std::mt19937_64 rng(21);
  double nees = 0;
  const int trials = 400;
  for (int k = 0; k < trials; ++k) {
    auto fit = fitBody(observe(T, body, 1, {}, &rng), body, known, opt);
    ASSERT_TRUE(fit.isOk());
    const Eigen::Matrix<double, 6, 1> e = poseDifference(fit->T_T_B.T, T);
    nees += e.dot(fit->T_T_B.cov.ldlt().solve(e));
  }
  nees /= trials;
  EXPECT_NEAR(nees, 6.0, 0.8);  // chi-square with 6 dof
}

// Tracker 0 at the origin, tracker 1 6 m ahead (its LEDs seen by tracker 0); the scanner moves
// from 2 m to 12 m. Tracker 1 takes over when the scanner emerges in its view; the poses stay
// continuous across the hand-over and beat tracker 0 alone at the far end.
TEST(TrackerChain, HandOverIsAutomaticAndContinuous) {
  const std::vector<Eigen::Vector3d> scanner = layout(7);
  const std::vector<Eigen::Vector3d> t1_leds = layout(9);
  const Eigen::Isometry3d T_0_1 = pose({0.8, 0.3, 6.0}, {0.01, -0.05, 0.02});
  TrackerChainOptions opt;
  auto two = TrackerChain::create(scanner, {t1_leds}, opt);
  auto one = TrackerChain::create(scanner, {}, opt);
  ASSERT_TRUE(two.isOk() && one.isOk());
  EXPECT_EQ(two->trackerCount(), 2u);
  std::mt19937_64 rng(17);
  std::uniform_int_distribution<int> pick(0, 11);
  // Placement (000, Sect. 2.1.3): tracker 0 watches the standing tracker 1 before the run.
  const int placement = 300;
  for (int k = 0; k < placement; ++k) {
    LedFrame f0, f1;
    f0.leds = observe(T_0_1, t1_leds, 101, {}, &rng);
    auto p = two->update(k - placement, {&f0, &f1});
    ASSERT_TRUE(p.isOk());
    EXPECT_FALSE(p->valid);
  }
  const int steps = 201;
  int first_seen_by_1 = -1, handover = -1;
  double far_err_two = 0, far_err_one = 0, far_et_two = 0, far_et_one = 0;
  int far = 0;
  for (int k = 0; k < steps; ++k) {
    const double z = 2.0 + 10.0 * k / (steps - 1);
    const Eigen::Isometry3d T_0_S =
        pose({0.1 * std::sin(0.05 * k), 0.2, z}, {0.05 * std::sin(0.1 * k), 0.1, 0.02});
    // Tracker 0: the scanner with two LEDs occluded, tracker 1's LEDs, one spurious point.
    LedFrame f0;
    // (all visible at k = 0: the reference time t0 of E_t)
    f0.leds = observe(T_0_S, scanner, 1, {}, &rng,
                      k == 0 ? std::vector<int>{} : std::vector<int>{pick(rng), pick(rng)});
    const auto t1 = observe(T_0_1, t1_leds, 101, {}, &rng);
    f0.leds.insert(f0.leds.end(), t1.begin(), t1.end());
    LedObservation junk;
    junk.p_T = Eigen::Vector3d(-1.0, 0.5, 4.0 + 0.01 * k);
    junk.cov_T = 1e-6 * Eigen::Matrix3d::Identity();
    junk.left_track = 999;
    f0.leds.push_back(junk);
    // Tracker 1 sees the scanner once it is 1.5 m in front of it.
    const Eigen::Isometry3d T_1_S = T_0_1.inverse() * T_0_S;
    LedFrame f1;
    if (T_1_S.translation().z() > 1.5) {
      f1.leds = observe(T_1_S, scanner, 201, {}, &rng, {pick(rng)});
      if (first_seen_by_1 < 0) first_seen_by_1 = k;
    }
    auto p2 = two->update(k, {&f0, &f1});
    auto p1 = one->update(k, {&f0});
    ASSERT_TRUE(p2.isOk() && p1.isOk()) << p2.status().toString();
    ASSERT_TRUE(p2->valid && p1->valid) << "step " << k;
    const double e2 = (p2->T_T1_S.T.translation() - T_0_S.translation()).norm();
    const double e1 = (p1->T_T1_S.T.translation() - T_0_S.translation()).norm();
    // Within the reported uncertainty.
    const Eigen::Vector3d d2 = p2->T_T1_S.T.translation() - T_0_S.translation();
    EXPECT_LT(d2.dot(p2->T_T1_S.cov.topLeftCorner<3, 3>().ldlt().solve(d2)), 30.0) << "step " << k;
    if (p2->handed_over) {
      EXPECT_EQ(handover, -1);
      handover = k;
      EXPECT_EQ(p2->working_tracker, 1u);
      // Continuity: both trackers agree at the hand-over to within their uncertainty.
      ASSERT_TRUE(std::isfinite(p2->handover_jump_m));
      EXPECT_LT(p2->handover_jump_m, 0.01);
    }
    EXPECT_EQ(p2->working_tracker, handover >= 0 && k >= handover ? 1u : 0u);
    EXPECT_TRUE(std::isfinite(p2->tracking_error_m) || k == 0);
    if (k >= steps - 20) {
      far_err_two += e2;
      far_err_one += e1;
      far_et_two += p2->tracking_error_m;
      far_et_one += p1->tracking_error_m;
      ++far;
    }
  }
  // The hand-over comes handover_frames after the scanner emerged (every frame shows >= 11).
  ASSERT_GE(first_seen_by_1, 0);
  EXPECT_EQ(handover, first_seen_by_1 + opt.handover_frames - 1);
  EXPECT_TRUE(two->linkFrozen(1));
  // The link estimate (Eq. 4) is close to the truth.
  auto link = two->estimateLink(1);
  ASSERT_TRUE(link.isOk());
  EXPECT_LT((link->T.translation() - T_0_1.translation()).norm(), 2e-3);
  // At 10-12 m from tracker 0 (4-6 m from tracker 1) the chain is better than tracker 0 alone
  // (the link's rotation error, times the 4-6 m lever arm, eats part of the gain) and the
  // tracking error, which sees only the working tracker's triangulation, is far smaller.
  EXPECT_LT(far_err_two, far_err_one);
  EXPECT_LT(far_et_two, 0.5 * far_et_one);
  EXPECT_GT(two->trackingError().samples, 150u);
}

// E_t (000, Sect. 3.2) is exactly the mean absolute change of the edge lengths against t0.
TEST(TrackerChain, TrackingErrorIsTheMeanEdgeLengthChange) {
  const std::vector<Eigen::Vector3d> scanner = layout(7);
  auto chain = TrackerChain::create(scanner, {});
  ASSERT_TRUE(chain.isOk());
  const Eigen::Isometry3d T = pose({0.1, 0.2, 3.0}, {0.1, 0.2, 0.3});
  Noise big;  // sigmas of about a millimetre, so a 0.8 mm displacement passes the gate
  big.lateral_per_m = 3e-4;
  big.depth_per_m2 = 1e-4;
  LedFrame f;
  f.leds = observe(T, scanner, 1, big, nullptr);
  auto p0 = chain->update(0, {&f});
  ASSERT_TRUE(p0.isOk() && p0->valid);
  EXPECT_TRUE(chain->trackingError().has_reference);
  EXPECT_EQ(chain->trackingError().reference_edges, 66);
  // Moved, noiseless: every edge keeps its length.
  f.leds = observe(pose({0.5, 0.0, 4.0}, {0.3, 0.1, 0.0}), scanner, 1, big, nullptr);
  auto p1 = chain->update(1, {&f});
  ASSERT_TRUE(p1.isOk() && p1->valid);
  EXPECT_NEAR(p1->tracking_error_m, 0.0, 1e-12);
  EXPECT_EQ(p1->tracking_error_edges, 66);
  // One LED displaced by 0.8 mm, another occluded.
  f.leds = observe(T, scanner, 1, big, nullptr, {5});
  f.leds[0].p_T += Eigen::Vector3d(0.5e-3, -0.4e-3, 0.5e-3);
  auto p2 = chain->update(2, {&f});
  ASSERT_TRUE(p2.isOk() && p2->valid);
  EXPECT_EQ(p2->leds_used, 11);
  double sum = 0;
  int edges = 0;
  std::vector<Eigen::Vector3d> now;
  for (std::size_t i = 0; i < scanner.size(); ++i) now.push_back(T * scanner[i]);
  now[0] = f.leds[0].p_T;
  for (std::size_t i = 0; i < scanner.size(); ++i) {
    for (std::size_t j = i + 1; j < scanner.size(); ++j) {
      if (i == 5 || j == 5) continue;
      sum += std::abs((scanner[i] - scanner[j]).norm() - (now[i] - now[j]).norm());
      ++edges;
    }
  }
  EXPECT_EQ(p2->tracking_error_edges, 55);
  EXPECT_NEAR(p2->tracking_error_m, sum / edges, 1e-12);
  EXPECT_GT(p2->tracking_error_m, 1e-5);
  EXPECT_EQ(chain->trackingError().samples, 2u);
  EXPECT_NEAR(chain->trackingError().mean_m, 0.5 * sum / edges, 1e-12);
}

// Far away every LED track ends at once (the LEDs merged for a frame) and half the LEDs stay
// hidden: the new tracks take their identities from the scanner's pose predicted from the last
// two, where graph matching of the far, noisy body (depth sigma about 20 mm at 14 m) cannot.
TEST(TrackerChain, FarScannerIsReidentifiedByPrediction) {
  const std::vector<Eigen::Vector3d> scanner = layout(7);
  Noise far;  // a 5 MP tracker with a 0.5 m baseline and 0.1 px centroids
  far.lateral_per_m = 3.6e-5;
  far.depth_per_m2 = 1e-4;
  const auto T_at = [](int k) {
    // 0.5 m/s away from the tracker at 15 frames/s, with a slow turn.
    return pose({0.2, 0.3, 2.0 + 0.5 * k / 15.0}, {0.05 * std::sin(0.02 * k), 0.1, 1.5});
  };
  for (int predict = 0; predict < 2; ++predict) {
    TrackerChainOptions opt;
    opt.predict_max_gap_s = predict ? 1.0 : 0.0;
    auto chain = TrackerChain::create(scanner, {}, opt);
    ASSERT_TRUE(chain.isOk());
    std::mt19937_64 rng(5);
    LedFrame f;
    const int last = 360;  // 14 m
    for (int k = 0; k < last; ++k) {
      f.leds = observe(T_at(k), scanner, 1, far, &rng);
      auto p = chain->update(static_cast<std::int64_t>(k) * 66'666'667, {&f});
      ASSERT_TRUE(p.isOk() && p->valid) << k;
    }
    f.leds = observe(T_at(last), scanner, 1000, far, &rng, {0, 2, 4, 6, 8, 10});
    auto p = chain->update(static_cast<std::int64_t>(last) * 66'666'667, {&f});
    ASSERT_TRUE(p.isOk());
    const double err =
        p->valid ? (p->T_Tw_S.T.translation() - T_at(last).translation()).norm() : 1e9;
    if (predict) {
      ASSERT_TRUE(p->valid);
      EXPECT_EQ(p->leds_used, 6);
      EXPECT_LT(err, 0.03);
      EXPECT_TRUE(std::isfinite(p->tracking_error_m));
      EXPECT_LT(p->tracking_error_m, 0.03);
    } else {
      EXPECT_FALSE(p->valid && p->leds_used == 6 && err < 0.03) << "graph matching found it";
    }
  }
}

// Far away half the scanner's LEDs sit in same-row pairs that LedStereoTracker cannot pair
// (identical trajectory descriptors): it reports the four pairings of each as candidates, two of
// them wrong (the left LED of one with the right LED of the other: the disparity is off by their
// x difference, the point tens of centimetres away along the ray). With predict_candidates the
// chain takes exactly the right pairings as the LEDs the predicted pose puts there (by default
// only while fewer than predict_candidates_below LEDs are identified otherwise).
TEST(TrackerChain, AmbiguousPairsAreResolvedByThePredictedPose) {
  const std::vector<Eigen::Vector3d> scanner = layout(7);
  Noise far;
  far.lateral_per_m = 3.6e-5;
  far.depth_per_m2 = 1e-4;
  const auto T_at = [](int k) {
    return pose({0.2, 0.3, 10.0 + 0.5 * k / 15.0}, {0.05 * std::sin(0.02 * k), 0.1, 1.5});
  };
  // A rectified stereo pair: f = 2780 px, b = 0.5 m, T = the left camera.
  const double f_px = 2780, b_m = 0.5;
  const auto wrongPairing = [&](const Eigen::Vector3d& pl, const Eigen::Vector3d& pr) {
    const double xl = f_px * pl.x() / pl.z(), yl = f_px * pl.y() / pl.z();
    const double xr = f_px * (pr.x() - b_m) / pr.z();
    const double z = f_px * b_m / (xl - xr);
    return Eigen::Vector3d(xl * z / f_px, yl * z / f_px, z);
  };
  // LEDs on one row differ in x (else they would be one blob): pair the hidden six so that the
  // smallest image x difference within a pair is largest.
  std::vector<std::pair<int, int>> pairs;
  {
    const auto x_px = [&](int i) {
      const Eigen::Vector3d p = T_at(30) * scanner[static_cast<std::size_t>(i)];
      return f_px * p.x() / p.z();
    };
    std::vector<int> h = {1, 3, 5, 7, 9, 11};
    double best = -1;
    std::sort(h.begin(), h.end());
    do {
      const double m =
          std::min({std::abs(x_px(h[0]) - x_px(h[1])), std::abs(x_px(h[2]) - x_px(h[3])),
                    std::abs(x_px(h[4]) - x_px(h[5]))});
      if (m > best) {
        best = m;
        pairs = {{h[0], h[1]}, {h[2], h[3]}, {h[4], h[5]}};
      }
    } while (std::next_permutation(h.begin(), h.end()));
    ASSERT_GT(best, 3.0);
  }
  // on: 0 off; 1 on (for any number of identified LEDs); 2 on as the fallback it is by default
  // (predict_candidates_below 6): not used, six LEDs are identified without it.
  for (int on = 0; on < 3; ++on) {
    TrackerChainOptions opt;
    opt.predict_candidates = on != 0;
    if (on == 1) opt.predict_candidates_below = 13;
    auto chain = TrackerChain::create(scanner, {}, opt);
    ASSERT_TRUE(chain.isOk());
    std::mt19937_64 rng(9);
    LedFrame f;
    for (int k = 0; k < 30; ++k) {
      f.leds = observe(T_at(k), scanner, 1, far, &rng);
      auto p = chain->update(static_cast<std::int64_t>(k) * 66'666'667, {&f});
      ASSERT_TRUE(p.isOk() && p->valid) << k;
    }
    for (int k = 30; k < 40; ++k) {
      // The paired LEDs' tracks are new ones (ids from 1000), as after a merge.
      const Eigen::Isometry3d T = T_at(k);
      f.leds = observe(T, scanner, 1, far, &rng, {1, 3, 5, 7, 9, 11});
      const std::vector<LedObservation> all = observe(T, scanner, 1000, far, &rng);
      f.candidates.clear();
      for (const auto& [a, b] : pairs) {
        for (int la : {a, b})
          for (int rb : {a, b}) {
            LedObservation c = all[static_cast<std::size_t>(la)];
            c.left_track = 1000 + static_cast<std::uint64_t>(la);
            c.right_track = 1000 + static_cast<std::uint64_t>(rb);
            if (la != rb) {
              c.p_T = wrongPairing(T * scanner[static_cast<std::size_t>(la)],
                                   T * scanner[static_cast<std::size_t>(rb)]);
              ASSERT_GT((c.p_T - T * scanner[static_cast<std::size_t>(la)]).norm(), 0.05);
            }
            f.candidates.push_back(c);
          }
      }
      auto p = chain->update(static_cast<std::int64_t>(k) * 66'666'667, {&f});
      ASSERT_TRUE(p.isOk() && p->valid) << k;
      EXPECT_EQ(p->leds_used, on == 1 ? 12 : 6) << k;
      EXPECT_LT((p->T_Tw_S.T.translation() - T.translation()).norm(), 0.02);
      EXPECT_LT(p->tracking_error_m, 0.01);
    }
  }
}

// With tracking_error_min_leds, t0 may come while some LEDs are hidden; H counts their edges.
TEST(TrackerChain, TrackingErrorReferenceWithHiddenLeds) {
  const std::vector<Eigen::Vector3d> scanner = layout(7);
  TrackerChainOptions opt;
  opt.tracking_error_min_leds = 8;
  auto chain = TrackerChain::create(scanner, {}, opt);
  ASSERT_TRUE(chain.isOk());
  LedFrame f;
  f.leds = observe(pose({0.1, 0.2, 3.0}, {0.1, 0.2, 0.3}), scanner, 1, {}, nullptr, {3, 8});
  ASSERT_TRUE(chain->update(0, {&f}).isOk());
  EXPECT_TRUE(chain->trackingError().has_reference);
  EXPECT_EQ(chain->trackingError().reference_edges, 45);  // 10 LEDs
  // Later the hidden LEDs show up: their edges have no reference and do not count.
  f.leds = observe(pose({0.2, 0.1, 3.5}, {0.1, 0.25, 0.3}), scanner, 1, {}, nullptr);
  auto p = chain->update(1, {&f});
  ASSERT_TRUE(p.isOk() && p->valid);
  EXPECT_EQ(p->leds_used, 12);
  EXPECT_EQ(p->tracking_error_edges, 45);
  EXPECT_NEAR(p->tracking_error_m, 0.0, 1e-12);
}

TEST(TrackerChain, BadInputIsNamed) {
  const std::vector<Eigen::Vector3d> scanner = layout(7);
  EXPECT_EQ(TrackerChain::create({scanner[0], scanner[1]}, {}).status().field(), "scanner_leds_S");
  EXPECT_EQ(TrackerChain::create(scanner, {{scanner[0]}}).status().field(), "tracker_leds_B[0]");
  TrackerChainOptions bad;
  bad.handover_frames = 0;
  EXPECT_EQ(TrackerChain::create(scanner, {}, bad).status().field(), "handover_frames");
  bad = {};
  bad.fit.min_leds = 2;
  EXPECT_EQ(TrackerChain::create(scanner, {}, bad).status().field(), "fit.min_leds");
  auto chain = TrackerChain::create(scanner, {scanner});
  ASSERT_TRUE(chain.isOk());
  LedFrame f;
  EXPECT_EQ(chain->update(0, {&f}).status().field(), "frames");
  ASSERT_TRUE(chain->update(1, {&f, nullptr}).isOk());
  EXPECT_EQ(chain->update(1, {&f, nullptr}).status().field(), "stamp_ns");
  EXPECT_EQ(chain->estimateLink(2).status().field(), "k");
  EXPECT_EQ(chain->estimateLink(1).status().code(), StatusCode::kNotFound);
  // Nothing seen: a step without a pose, not an error.
  auto p = chain->update(2, {&f, nullptr});
  ASSERT_TRUE(p.isOk());
  EXPECT_FALSE(p->valid);
}

}  // namespace
}  // namespace adit::tracking

namespace adit::tracking {
namespace {

// A rendered laser line (the simulator's handheld scanner over a floor) becomes a posed line
// measurement: points in S on the laser plane x_S = 0 and, posed, on the floor; then fused.
TEST(LineScanner, RenderedLineIsPosedOnTheFloorAndFused) {
  auto scanner = sim::makeHandheldScanner({}, 1);
  ASSERT_TRUE(scanner.isOk()) << scanner.status().toString();
  auto scene = sim::Scene::create(sim::makePlaneScene({0, 0, 0}, {0, 0, 1}));
  ASSERT_TRUE(scene.isOk());
  const sim::LineScannerRenderer renderer(*scene);
  Eigen::Isometry3d T_W_S = Eigen::Isometry3d::Identity();
  T_W_S.linear() = Eigen::Vector3d(1, -1, -1).asDiagonal();  // looking down
  T_W_S.linear() =
      T_W_S.linear() *
      Eigen::AngleAxisd(0.1, Eigen::Vector3d(1, 0.3, 0).normalized()).toRotationMatrix();
  T_W_S.translation() = Eigen::Vector3d(0.05, -0.02, 0.4);
  sim::LaserProjector projector;
  projector.T_W_P = T_W_S;
  projector.config = scanner->laser;
  const Eigen::Isometry3d T_W_L = T_W_S * scanner->T_S_L;
  auto l = renderer.render(scanner->rig.left, T_W_L, projector, 1);
  auto r = renderer.render(scanner->rig.right, T_W_L * scanner->rig.T_L_R, projector, 2);
  ASSERT_TRUE(l.isOk() && r.isOk());
  auto rect = computeRectification(scanner->rig);
  ASSERT_TRUE(rect.isOk());
  auto ls = LineScanner::create(scanner->rig, scanner->T_S_L);
  ASSERT_TRUE(ls.isOk()) << ls.status().toString();
  PoseEstimate pose;
  pose.T = T_W_S;
  pose.cov = 1e-8 * PoseCovariance6d::Identity();
  auto m = ls->process(123, l->image, r->image, pose, 7);
  ASSERT_TRUE(m.isOk()) << m.status().toString();
  EXPECT_EQ(m->stamp_ns, 123);
  EXPECT_EQ(m->view_id, 7u);
  EXPECT_GT(m->points_S.size(), 300u)
      << "centres " << m->left_centres << " / " << m->right_centres << ", rejected " << m->rejected;
  ASSERT_EQ(m->sigma_m.size(), m->points_S.size());
  double worst_plane = 0, worst_floor = 0;
  for (std::size_t i = 0; i < m->points_S.size(); ++i) {
    const Eigen::Vector3d p_S = m->points_S[i].cast<double>();
    worst_plane = std::max(worst_plane, std::abs(p_S.x()));            // laser plane x_S = 0
    worst_floor = std::max(worst_floor, std::abs((T_W_S * p_S).z()));  // Eq. (9): on the floor
    EXPECT_GT(m->sigma_m[i], 0.0f);
    EXPECT_LT(m->sigma_m[i], 1e-3f);
  }
  EXPECT_LT(worst_plane, 3e-4);
  EXPECT_LT(worst_floor, 3e-4);
  const std::vector<Eigen::Vector3d> aligned = alignPoints(T_W_S, {m->points_S[0].cast<double>()});
  EXPECT_LT((aligned[0] - T_W_S * m->points_S[0].cast<double>()).norm(), 1e-12);

  mapping::VolumeConfig vc;
  vc.voxel_size_m = 1e-3;
  vc.truncation_m = 4e-3;
  auto volume = mapping::TsdfVolume::create(vc);
  ASSERT_TRUE(volume.isOk());
  auto changed = integrateLine(**volume, *m);
  ASSERT_TRUE(changed.isOk()) << changed.status().toString();
  EXPECT_FALSE(changed->empty());
  // Bad input is named.
  PoseEstimate bad = pose;
  bad.T.translation().x() = NAN;
  EXPECT_EQ(ls->process(1, l->image, r->image, bad, 7).status().field(), "T_W_S");
  EXPECT_EQ(ls->process(1, cv::Mat(), r->image, pose, 7).status().field(), "left");
  EXPECT_EQ(LineScanner::create(scanner->rig, *rect, Eigen::Isometry3d(Eigen::Matrix4d::Zero()))
                .status()
                .field(),
            "T_S_L");
}

}  // namespace
}  // namespace adit::tracking
