// Stereo visual odometry (adit/tracking/visual_odometry.hpp, 002 Sect. IV-V): view-bank
// reference selection on a canned and on a real synthetic map, the Mahalanobis pose refinement
// and its covariance (002 Eq. (5)) against Monte Carlo, config and input validation, and
// tracking a rig through an analytic textured corridor (tracked, lost on a blank frame and
// recovered, a corrupt reference keyframe handled without error).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <map>
#include <opencv2/core.hpp>
#include <random>

#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/visual_odometry.hpp"
#include "corridor_scene.hpp"

namespace adit::tracking {
namespace {

TEST(TrackingState, HasNames) {
  EXPECT_STREQ(trackingStateName(TrackingState::kInitialised), "initialised");
  EXPECT_STREQ(trackingStateName(TrackingState::kTracked), "tracked");
  EXPECT_STREQ(trackingStateName(TrackingState::kLost), "lost");
}

// ----- selectReferenceView on a canned map ------------------------------------------------

class CannedMap : public TrackingMap {
 public:
  std::vector<std::vector<mapping::ViewVotes>> votes_per_query;  // answered in turn
  std::map<mapping::ViewId, mapping::Keyframe> frames;
  std::size_t queries = 0;

  StatusOr<std::vector<mapping::ViewVotes>> visibleViews(
      const mapping::VisibleViewsQuery&) override {
    const std::size_t k = queries++;
    return k < votes_per_query.size() ? votes_per_query[k] : std::vector<mapping::ViewVotes>{};
  }
  std::optional<mapping::Keyframe> keyframe(mapping::ViewId id) override {
    const auto it = frames.find(id);
    if (it == frames.end()) return std::nullopt;
    return it->second;
  }
  Status fuse(const TrackedFrame&) override { return Status::ok(); }

  void add(mapping::ViewId id, double x_m, double yaw_rad = 0) {
    mapping::Keyframe kf;
    kf.id = id;
    kf.T_W_S.translation() = Eigen::Vector3d(x_m, 0, 0);
    kf.T_W_S.linear() = Eigen::AngleAxisd(yaw_rad, Eigen::Vector3d::UnitZ()).toRotationMatrix();
    frames[id] = kf;
  }
};

Eigen::Isometry3d atX(double x_m) {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.translation().x() = x_m;
  return T;
}

TEST(SelectReferenceView, TakesTheClosestPoseAmongViewsWithEnoughVotes) {
  CannedMap map;
  map.add(1, 0.0);
  map.add(2, 1.0);
  map.add(3, 2.0);
  map.add(4, 2.2);
  map.add(5, 1.9, 2.0);  // close in position, turned away by 115 degrees
  // Two rigs: votes are summed over the queries. View 4 is closest but has 5 + 10 < 20 votes;
  // view 6 has votes but no keyframe; view 5 is near but turned.
  map.votes_per_query = {{{1, 500}, {2, 300}, {3, 40}, {4, 5}, {6, 900}, {5, 50}},
                         {{3, 10}, {4, 10}}};
  const std::vector<mapping::VisibleViewsQuery> two(2);
  auto best = selectReferenceView(map, two, atX(2.15));
  ASSERT_TRUE(best.isOk());
  ASSERT_TRUE(best->has_value());
  EXPECT_EQ(**best, 3u);
  EXPECT_EQ(map.queries, 2u);
  // Excluding 3: the next closest qualifying pose is view 2 (view 5's turn costs 1.0 m).
  map.queries = 0;
  best = selectReferenceView(map, two, atX(2.15), {}, {3});
  ASSERT_TRUE(best.isOk() && best->has_value());
  EXPECT_EQ(**best, 2u);
  // A lower vote threshold admits view 4.
  map.queries = 0;
  ReferenceSelectionOptions loose;
  loose.min_votes = 15;
  best = selectReferenceView(map, two, atX(2.15), loose);
  ASSERT_TRUE(best.isOk() && best->has_value());
  EXPECT_EQ(**best, 4u);
  // Nothing visible: no reference.
  map.queries = 0;
  map.votes_per_query = {};
  best = selectReferenceView(map, two, atX(2.15));
  ASSERT_TRUE(best.isOk());
  EXPECT_FALSE(best->has_value());
}

// ----- Mahalanobis refinement and its covariance against Monte Carlo ----------------------

// Stereo-like points 2-8 m ahead with depth-elongated covariances: C for a, cb_scale C for b.
void stereoLikePoints(std::mt19937_64& rng, int n, double cb_scale, PointList3d& b,
                      PointCovList3d& ca, PointCovList3d& cb) {
  std::uniform_real_distribution<double> u(-1, 1);
  for (int i = 0; i < n; ++i) {
    const Eigen::Vector3d p(2 * u(rng), u(rng), 5 + 3 * u(rng));
    b.push_back(p);
    const Eigen::Vector3d dir = p.normalized();
    const double sz = 0.002 * p.z() * p.z(), sx = 0.002;
    const Eigen::Matrix3d C =
        sx * sx * Eigen::Matrix3d::Identity() + (sz * sz - sx * sx) * dir * dir.transpose();
    ca.push_back(C);
    cb.push_back(cb_scale * C);
  }
}

TEST(RefinePoseMahalanobis, CovarianceMatchesMonteCarlo) {
  std::mt19937_64 rng(3);
  std::normal_distribution<double> n01(0, 1);
  const int n = 40;
  PointList3d b;
  PointCovList3d ca, cb;
  stereoLikePoints(rng, n, 0.5, b, ca, cb);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = Eigen::AngleAxisd(0.1, Eigen::Vector3d(0.2, 1, 0.1).normalized()).toRotationMatrix();
  T.translation() = Eigen::Vector3d(0.3, -0.1, 0.8);
  const auto sample = [&](const Eigen::Matrix3d& C) {
    const Eigen::Matrix3d L = C.llt().matrixL();
    return Eigen::Vector3d(L * Eigen::Vector3d(n01(rng), n01(rng), n01(rng)));
  };
  // Both point sets with their noise drawn from their covariances.
  const auto noisyPoints = [&] {
    std::pair<PointList3d, PointList3d> ab;
    for (std::size_t i = 0; i < b.size(); ++i) {
      ab.first.push_back(T * b[i] + sample(ca[i]));
      ab.second.push_back(b[i] + sample(cb[i]));
    }
    return ab;
  };
  const int trials = 1500;
  PoseCovariance6d mc = PoseCovariance6d::Zero();
  PoseCovariance6d predicted = PoseCovariance6d::Zero();
  for (int t = 0; t < trials; ++t) {
    const auto [a_noisy, b_noisy] = noisyPoints();
    // Start from the unweighted Horn solution, as after RANSAC.
    auto horn = absoluteOrientation(a_noisy, b_noisy);
    ASSERT_TRUE(horn.isOk());
    auto r = refinePoseMahalanobis(a_noisy, b_noisy, ca, cb, horn->T_A_B, {}, 1e9, 1);
    ASSERT_TRUE(r.isOk()) << r.status().toString();
    const Eigen::Matrix<double, 6, 1> e = poseDifference(r->T_A_B, T);
    mc += e * e.transpose();
    predicted += r->covariance;
  }
  mc /= trials;
  predicted /= trials;
  for (int k = 0; k < 6; ++k) {
    const double ratio = mc(k, k) / predicted(k, k);
    EXPECT_GT(ratio, 0.85) << k;
    EXPECT_LT(ratio, 1.18) << k;  // 1500 trials: the variance estimate is good to ~7 %
  }
  // And the ML estimate beats the unweighted one (the point of the refinement).
  PoseCovariance6d horn_mc = PoseCovariance6d::Zero();
  for (int t = 0; t < 300; ++t) {
    const auto [a_noisy, b_noisy] = noisyPoints();
    auto horn = absoluteOrientation(a_noisy, b_noisy);
    ASSERT_TRUE(horn.isOk());
    const Eigen::Matrix<double, 6, 1> e = poseDifference(horn->T_A_B, T);
    horn_mc += e * e.transpose() / 300.0;
  }
  const double ml_var = mc.topLeftCorner<3, 3>().trace();
  const double horn_var = horn_mc.topLeftCorner<3, 3>().trace();
  EXPECT_LT(ml_var, horn_var);
}

// The a posteriori covariance (VisualOdometryConfig::a_posteriori_variance): the same
// stereo-like points, their TRUE noise k times the model's covariances (k = 0.25: the model's
// sigmas twice the truth, as the Edgar runs' feature disparities; k = 2: the model too small).
// Over noise realisations the mean normalised pose error e^T C^-1 e (6 dof) must be about 6:
// with C = H^-1 alone (002 Eq. (5) with the model's C_y) it is 6 k, so the a priori covariance
// fails for k != 1; with C = sigma_0^2 H^-1 (the inliers' residuals, gate-corrected) it holds
// for every k, gate included (95 %, 3 dof, as the tracker's).
TEST(VisualOdometryCovariance, APosterioriIsCalibratedWhateverTheNoiseScale) {
  std::mt19937_64 rng(5);
  std::normal_distribution<double> n01(0, 1);
  const int n = 60;
  PointList3d b;
  PointCovList3d ca, cb;
  stereoLikePoints(rng, n, 0.7, b, ca, cb);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() =
      Eigen::AngleAxisd(0.05, Eigen::Vector3d(0.1, 1, 0.2).normalized()).toRotationMatrix();
  T.translation() = Eigen::Vector3d(0.1, 0.0, 0.6);
  const auto sample = [&](const Eigen::Matrix3d& C) {
    const Eigen::Matrix3d L = C.llt().matrixL();
    return Eigen::Vector3d(L * Eigen::Vector3d(n01(rng), n01(rng), n01(rng)));
  };
  const int trials = 800;
  struct Case {
    double k, gate;
  };
  // The tracker's 95 % gate where the model is right or too large; no gate where it is too
  // small (there the gate drops good points and the gated pose error outgrows even k H^-1:
  // 14.5 instead of 12 at k = 2 in this set-up, which no variance factor repairs).
  for (const Case c : {Case{0.25, 7.815}, Case{0.5, 7.815}, Case{1.0, 7.815}, Case{2.0, 1e9}}) {
    const double k = c.k;
    double nees_prior = 0, nees_post = 0, factor = 0;
    for (int t = 0; t < trials; ++t) {
      PointList3d a_noisy, b_noisy;
      for (int i = 0; i < n; ++i) {
        a_noisy.push_back(T * b[static_cast<std::size_t>(i)] +
                          sample(k * ca[static_cast<std::size_t>(i)]));
        b_noisy.push_back(b[static_cast<std::size_t>(i)] +
                          sample(k * cb[static_cast<std::size_t>(i)]));
      }
      auto horn = absoluteOrientation(a_noisy, b_noisy);
      ASSERT_TRUE(horn.isOk());
      auto r = refinePoseMahalanobis(a_noisy, b_noisy, ca, cb, horn->T_A_B, {}, c.gate);
      ASSERT_TRUE(r.isOk()) << r.status().toString();
      const double f = aPosterioriVarianceFactor(r->residual_chi2, r->num_inliers, c.gate);
      ASSERT_GT(f, 0);
      const Eigen::Matrix<double, 6, 1> e = poseDifference(r->T_A_B, T);
      const double q = e.dot(r->covariance.ldlt().solve(e));
      nees_prior += q / trials;
      nees_post += q / f / trials;
      factor += f / trials;
    }
    // 800 trials: the mean of a 6-dof chi-square is good to about +-0.25 (2 sigma); the gate
    // itself adds about 8 % at k = 1 (6.5: good points dropped, the selection's own error).
    EXPECT_NEAR(nees_post, 6.0, 0.75) << k;
    EXPECT_NEAR(factor, k, 0.05 * k) << k;
    EXPECT_NEAR(nees_prior, 6.0 * k, 0.75 * std::max(k, 1.0)) << k;
    if (k != 1.0) {
      EXPECT_GT(std::abs(nees_prior - 6.0), 2.5) << k;  // the a priori covariance fails
    }
  }
}

TEST(RefinePoseMahalanobis, RejectsOutliersAndNamesBadInput) {
  std::mt19937_64 rng(4);
  std::uniform_real_distribution<double> u(-1, 1);
  PointList3d a, b;
  PointCovList3d c;
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.translation() = Eigen::Vector3d(0.1, 0.2, 0.3);
  for (int i = 0; i < 30; ++i) {
    b.push_back(Eigen::Vector3d(u(rng), u(rng), 4 + u(rng)));
    a.push_back(T * b.back());
    c.push_back(9e-6 * Eigen::Matrix3d::Identity());  // 3 mm
  }
  // An outlier that the first solve (all points in) absorbs only partly; the chi-square
  // re-test then drops it and the second solve is exact.
  a[3] += Eigen::Vector3d(0.02, 0, 0);
  auto r = refinePoseMahalanobis(a, b, c, c, Eigen::Isometry3d::Identity());
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_FALSE(r->inliers[3]);
  EXPECT_EQ(r->num_inliers, 29u);
  EXPECT_LT((r->T_A_B.translation() - T.translation()).norm(), 1e-6);
  EXPECT_EQ(refinePoseMahalanobis(a, {}, c, c, T).status().field(), "points_b");
  EXPECT_EQ(refinePoseMahalanobis(a, b, {}, c, T).status().field(), "cov_a");
  EXPECT_EQ(refinePoseMahalanobis(a, b, c, c, T, {true}).status().field(), "inliers");
}

// ----- An analytic textured corridor -------------------------------------------------------

using namespace corridor;  // corridor_scene.hpp

VisualOdometryConfig corridorConfig() {
  VisualOdometryConfig c;
  c.rigs = {corridorRig()};
  c.T_W_B_start = bodyPose(0);
  c.stereo.max_disparity_px = 63;
  c.stereo.fill_holes = false;
  // Full-resolution dense matching: at half resolution this small rig (f = 260 px, b = 0.25 m)
  // had its depth gated at 2.5 m by the former max_fused_sigma_m of 0.05 m, too little of the
  // corridor for the view-bank queries below; the tests were set up at full resolution then.
  c.stereo.downsample = 1;
  c.sigma_disparity_offset_px = 0;  // exact calibration here
  c.sigma_stereo_yaw_rad = 0;
  return c;
}

mapping::VolumeConfig volumeConfig() {
  mapping::VolumeConfig v;
  v.voxel_size_m = 0.1;
  v.truncation_m = 0.3;
  return v;
}

constexpr std::int64_t kPeriod_ns = 100'000'000;

TEST(VisualOdometry, TracksACorridorAndChoosesReferencesThroughTheViewBank) {
  const Corridor scene;
  const VisualOdometryConfig config = corridorConfig();
  mapping::TsdfVolume volume(volumeConfig());
  mapping::KeyframeStore keyframes;
  LocalTrackingMap map(&volume, &keyframes, config.max_depth_m);
  auto vo = VisualOdometry::create(config, &map);
  ASSERT_TRUE(vo.isOk()) << vo.status().toString();
  const int frames = 14;
  for (int k = 0; k < frames; ++k) {
    auto f = (*vo)->process(renderSet(scene, config.rigs[0], bodyPose(k), (k + 1) * kPeriod_ns));
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    (*vo)->setGroundTruth(bodyPose(k));
    EXPECT_EQ(f->state, k == 0 ? TrackingState::kInitialised : TrackingState::kTracked) << k;
    EXPECT_EQ(f->view, config.first_view_id + static_cast<mapping::ViewId>(k));
    ASSERT_TRUE(f->keyframe.has_value());
    EXPECT_EQ(f->keyframe->id, f->view);
    ASSERT_EQ(f->depth.size(), 1u);
    const double err = (f->T_W_B.translation() - bodyPose(k).translation()).norm();
    EXPECT_LT(err, 0.01) << k;
    if (k > 0) {
      EXPECT_GE(f->inlier_ratio, 0.7) << k;
      EXPECT_GE(f->inliers, config.min_inliers);
      // The covariance is positive definite and grows away from the start.
      EXPECT_GT(f->covariance.llt().matrixL().toDenseMatrix().diagonal().minCoeff(), 0) << k;
    }
    if (k == 1) {
      EXPECT_EQ(f->reference, config.first_view_id);
    }
  }
  const DriftStatistics& d = (*vo)->drift();
  EXPECT_EQ(d.frames, static_cast<std::size_t>(frames));
  EXPECT_EQ(d.tracked, static_cast<std::size_t>(frames - 1));
  EXPECT_EQ(d.lost, 0u);
  EXPECT_NEAR(d.distance_m, 0.05 * (frames - 1), 0.03);
  ASSERT_TRUE(d.position_error_m.has_value());
  EXPECT_LT(*d.position_error_m, 0.01);
  EXPECT_GT(d.sigma_position_m, 0);
  EXPECT_EQ(keyframes.size(), static_cast<std::size_t>(frames));

  // The map now answers reference queries (002 Sect. IV-A): from frame 6's pose the closest
  // view is frame 6's own; without it, a neighbour; looking back down the corridor at nothing
  // that was fused, none.
  const BodyRig& br = config.rigs[0];
  auto rect = StereoRectifier::create(br.rig);
  ASSERT_TRUE(rect.isOk());
  Eigen::Isometry3d T_L_Cr = Eigen::Isometry3d::Identity();
  T_L_Cr.linear() = rect->rectification().R1.transpose();
  const auto query = [&](const Eigen::Isometry3d& T_W_B) {
    mapping::VisibleViewsQuery q;
    q.T_W_C = T_W_B * br.T_B_L * T_L_Cr;
    q.intrinsics = {320,
                    240,
                    rect->geometry().fx_px,
                    rect->geometry().fy_px,
                    rect->geometry().cx_px,
                    rect->geometry().cy_px};
    q.max_range_m = 10;
    q.min_weight = config.reference_query_min_weight;
    return std::vector<mapping::VisibleViewsQuery>{q};
  };
  const mapping::ViewId v6 = config.first_view_id + 6;
  const Eigen::Isometry3d T6 = keyframes.get(v6)->T_W_S;
  auto ref = selectReferenceView(map, query(T6), T6);
  ASSERT_TRUE(ref.isOk() && ref->has_value());
  EXPECT_EQ(**ref, v6);
  ref = selectReferenceView(map, query(T6), T6, {}, {v6});
  ASSERT_TRUE(ref.isOk() && ref->has_value());
  EXPECT_TRUE(**ref == v6 - 1 || **ref == v6 + 1) << **ref;
  Eigen::Isometry3d back = T6;
  back.linear() =
      T6.linear() * Eigen::AngleAxisd(M_PI, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  back.translation().x() -= 1.0;  // behind the start, looking at the unseen end of the corridor
  ref = selectReferenceView(map, query(back), back);
  ASSERT_TRUE(ref.isOk());
  EXPECT_FALSE(ref->has_value());
}

TEST(VisualOdometry, ABlankFrameIsLostNotFusedAndTrackingResumes) {
  const Corridor scene;
  const VisualOdometryConfig config = corridorConfig();
  mapping::TsdfVolume volume(volumeConfig());
  mapping::KeyframeStore keyframes;
  LocalTrackingMap map(&volume, &keyframes, config.max_depth_m);
  auto vo = VisualOdometry::create(config, &map);
  ASSERT_TRUE(vo.isOk());
  for (int k = 0; k < 6; ++k) {
    StereoFrameSet set = renderSet(scene, config.rigs[0], bodyPose(k), (k + 1) * kPeriod_ns);
    if (k == 3) {  // the light failed
      set.left[0].setTo(0);
      set.right[0].setTo(0);
    }
    auto f = (*vo)->process(set);
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    if (k == 3) {
      EXPECT_EQ(f->state, TrackingState::kLost);
      EXPECT_EQ(f->view, mapping::kNoView);
      EXPECT_TRUE(f->depth.empty());
      EXPECT_FALSE(f->keyframe.has_value());
      // The motion model carries the pose.
      EXPECT_LT((f->T_W_B.translation() - bodyPose(3).translation()).norm(), 0.02);
    } else if (k > 0) {
      EXPECT_EQ(f->state, TrackingState::kTracked) << k;
      EXPECT_LT((f->T_W_B.translation() - bodyPose(k).translation()).norm(), 0.01) << k;
    }
  }
  EXPECT_EQ((*vo)->drift().lost, 1u);
  EXPECT_EQ(keyframes.size(), 5u);
}

// Out and back along the corridor (the Edgar runs reverse back with the cameras facing out):
// 8 cm per frame out for kOut frames along bodyPose's weave, then reversing along it 3 cm to
// the left.
constexpr int kOut = 16;
constexpr double kOutStep_m = 0.08;
Eigen::Isometry3d outAndBackPose(int k) {
  const double s = kOutStep_m * (k <= kOut ? k : 2 * kOut - k);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.translation() = Eigen::Vector3d(s, 0.1 * std::sin(3 * s) + (k <= kOut ? 0.0 : 0.03), 0);
  T.linear() =
      Eigen::AngleAxisd(0.02 * std::sin(4 * s), Eigen::Vector3d::UnitZ()).toRotationMatrix();
  return T;
}

struct OutAndBackRun {
  std::vector<TrackedFrame> frames;
  std::map<mapping::ViewId, int> frame_of_view;
};

OutAndBackRun runOutAndBack(const VisualOdometryConfig& config) {
  const Corridor scene;
  OutAndBackRun run;
  mapping::TsdfVolume volume(volumeConfig());
  mapping::KeyframeStore keyframes;
  LocalTrackingMap map(&volume, &keyframes, config.max_depth_m);
  auto vo = VisualOdometry::create(config, &map);
  EXPECT_TRUE(vo.isOk()) << vo.status().toString();
  if (!vo) return run;
  for (int k = 0; k <= 2 * kOut; ++k) {
    auto f =
        (*vo)->process(renderSet(scene, config.rigs[0], outAndBackPose(k), (k + 1) * kPeriod_ns));
    EXPECT_TRUE(f.isOk()) << f.status().toString();
    if (!f) return run;
    if (f->view != mapping::kNoView) run.frame_of_view[f->view] = k;
    run.frames.push_back(std::move(*f));
  }
  return run;
}

// The reported covariance's bookkeeping (002 Eq. (7) over a posteriori links): with
// a_posteriori_variance the poses are those without it (the search windows keep the a priori
// chain), every tracked frame's reported chain is its reference's reported covariance (the
// reference keyframe's) composed with sigma_0^2 x its link covariance, and the a priori chain
// is what the covariance was without it. With calibration terms set, covariance = chain +
// s^2 dp dp^T.
TEST(VisualOdometry, ReportsTheAPosterioriChainWithoutChangingThePoses) {
  const Corridor scene;
  const int frames = 8;
  std::vector<TrackedFrame> runs[2];
  for (int on = 0; on < 2; ++on) {
    VisualOdometryConfig config = corridorConfig();
    config.a_posteriori_variance = on == 1;
    config.sigma_disparity_offset_px = 0.42;
    mapping::TsdfVolume volume(volumeConfig());
    mapping::KeyframeStore keyframes;
    LocalTrackingMap map(&volume, &keyframes, config.max_depth_m);
    auto vo = VisualOdometry::create(config, &map);
    ASSERT_TRUE(vo.isOk()) << vo.status().toString();
    for (int k = 0; k < frames; ++k) {
      auto f = (*vo)->process(renderSet(scene, config.rigs[0], bodyPose(k), (k + 1) * kPeriod_ns));
      ASSERT_TRUE(f.isOk()) << f.status().toString();
      ASSERT_NE(f->state, TrackingState::kLost) << k;
      const Eigen::Vector3d dp = f->T_W_B.translation() - config.T_W_B_start.translation();
      const PoseCovariance6d scale = [&] {
        PoseCovariance6d c = PoseCovariance6d::Zero();
        c.topLeftCorner<3, 3>() = f->scale_sigma * f->scale_sigma * dp * dp.transpose();
        return c;
      }();
      EXPECT_LT((f->covariance - f->chain_covariance - scale).norm(),
                1e-12 * (1 + f->covariance.norm()))
          << k;
      if (k > 0) {
        EXPECT_GT(f->scale_sigma, 0) << k;
        const auto ref = keyframes.get(f->reference);
        ASSERT_TRUE(ref.has_value()) << k;
        // The reference keyframe holds its reported covariance, chain + its scale term.
        const Eigen::Isometry3d T_Br_B = ref->T_W_S.inverse() * f->T_W_B;
        const auto& prev = runs[on][static_cast<std::size_t>(f->reference - config.first_view_id)];
        EXPECT_LT((ref->covariance - prev.covariance).norm(), 1e-15) << k;
        const PoseCovariance6d expected = composePoseCovariance(
            ref->T_W_S, prev.chain_covariance, T_Br_B, f->variance_factor * f->link_covariance);
        EXPECT_LT((f->chain_covariance - expected).norm(), 1e-9 * expected.norm()) << k;
        if (on == 1) {
          EXPECT_GT(f->variance_factor, 0) << k;
          EXPECT_NE(f->variance_factor, 1.0) << k;
        } else {
          EXPECT_EQ(f->variance_factor, 1.0) << k;
          EXPECT_EQ(f->chain_covariance, f->a_priori_chain_covariance) << k;
        }
      }
      runs[on].push_back(*f);
    }
  }
  for (int k = 0; k < frames; ++k) {
    const auto K = static_cast<std::size_t>(k);
    EXPECT_EQ(runs[0][K].T_W_B.matrix(), runs[1][K].T_W_B.matrix()) << k;
    EXPECT_EQ(runs[0][K].reference, runs[1][K].reference) << k;
    EXPECT_EQ(runs[0][K].a_priori_chain_covariance, runs[1][K].a_priori_chain_covariance) << k;
    EXPECT_EQ(runs[0][K].a_priori_chain_covariance, runs[0][K].chain_covariance) << k;
  }
}

TEST(VisualOdometry, ReversingPastItsOutboundViewsReanchorsToThem) {
  VisualOdometryConfig config = corridorConfig();
  // Keep each reference as long as it overlaps (002's rule), so the out leg has few links and
  // the return leg starts far from the views of the places it passes.
  const OutAndBackRun run = runOutAndBack(config);
  ASSERT_EQ(run.frames.size(), static_cast<std::size_t>(2 * kOut + 1));
  std::size_t reanchored = 0;
  for (int k = kOut + 1; k <= 2 * kOut; ++k) {
    const TrackedFrame& f = run.frames[static_cast<std::size_t>(k)];
    ASSERT_EQ(f.state, TrackingState::kTracked) << k;
    const auto ref = run.frame_of_view.find(f.reference);
    ASSERT_NE(ref, run.frame_of_view.end()) << k;
    // Never registered to a view farther than the re-anchoring distance plus one step away
    // (true poses) ...
    const double gap =
        (outAndBackPose(ref->second).translation() - outAndBackPose(k).translation()).norm();
    EXPECT_LE(gap, config.reanchor_distance_m + kOutStep_m + 0.05)
        << k << " ref frame " << ref->second;
    // ... and, once the reference has receded, to a view of the out leg.
    if (f.reference_switched && ref->second <= kOut) ++reanchored;
    EXPECT_LT((f.T_W_B.translation() - outAndBackPose(k).translation()).norm(), 0.01) << k;
  }
  EXPECT_GE(reanchored, 3u);
  // Back at the start, registered to the out leg's first views: the error is theirs.
  const TrackedFrame& last = run.frames.back();
  EXPECT_LE(run.frame_of_view.at(last.reference), 5);
  EXPECT_LT((last.T_W_B.translation() - outAndBackPose(2 * kOut).translation()).norm(), 0.005);

  // Without re-anchoring (002's rule alone), the return leg keeps registering to a receding
  // reference.
  const double reanchor_m = config.reanchor_distance_m;
  config.reanchor_distance_m = 0;
  const OutAndBackRun plain = runOutAndBack(config);
  ASSERT_EQ(plain.frames.size(), run.frames.size());
  double max_gap_m = 0;
  for (int k = kOut + 1; k <= 2 * kOut; ++k) {
    const auto ref = plain.frame_of_view.find(plain.frames[static_cast<std::size_t>(k)].reference);
    ASSERT_NE(ref, plain.frame_of_view.end()) << k;
    max_gap_m = std::max(
        max_gap_m,
        (outAndBackPose(ref->second).translation() - outAndBackPose(k).translation()).norm());
  }
  EXPECT_GT(max_gap_m, reanchor_m + kOutStep_m + 0.05);
}

// A map whose keyframes come back with corrupted payloads (a damaged store).
class CorruptingMap : public TrackingMap {
 public:
  explicit CorruptingMap(TrackingMap* inner) : inner_(inner) {}
  StatusOr<std::vector<mapping::ViewVotes>> visibleViews(
      const mapping::VisibleViewsQuery& q) override {
    return inner_->visibleViews(q);
  }
  std::optional<mapping::Keyframe> keyframe(mapping::ViewId id) override {
    auto kf = inner_->keyframe(id);
    if (kf && kf->payload) {
      auto bytes = *kf->payload;
      bytes[bytes.size() / 2] ^= 0x5a;
      kf->payload = std::make_shared<const std::vector<std::uint8_t>>(std::move(bytes));
    }
    return kf;
  }
  Status fuse(const TrackedFrame& f) override { return inner_->fuse(f); }

 private:
  TrackingMap* inner_;
};

TEST(VisualOdometry, ACorruptReferenceKeyframeIsNotUsedAndNotAnError) {
  const Corridor scene;
  const VisualOdometryConfig config = corridorConfig();
  mapping::TsdfVolume volume(volumeConfig());
  mapping::KeyframeStore keyframes;
  LocalTrackingMap local(&volume, &keyframes, config.max_depth_m);
  CorruptingMap map(&local);
  auto vo = VisualOdometry::create(config, &map);
  ASSERT_TRUE(vo.isOk());
  for (int k = 0; k < 2; ++k) {
    auto f = (*vo)->process(renderSet(scene, config.rigs[0], bodyPose(k), (k + 1) * kPeriod_ns));
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    EXPECT_EQ(f->state, k == 0 ? TrackingState::kInitialised : TrackingState::kLost);
  }
}

// With every map keyframe unreadable, frame 1 is lost; frame 2 registers to frame 1's features
// kept in memory (reference 0: not a view of the map) at frame 1's predicted pose, so tracking
// comes back instead of staying lost.
TEST(VisualOdometry, AfterALostFrameTrackingComesBackThroughIt) {
  const Corridor scene;
  const VisualOdometryConfig config = corridorConfig();
  mapping::TsdfVolume volume(volumeConfig());
  mapping::KeyframeStore keyframes;
  LocalTrackingMap local(&volume, &keyframes, config.max_depth_m);
  CorruptingMap map(&local);
  auto vo = VisualOdometry::create(config, &map);
  ASSERT_TRUE(vo.isOk());
  std::vector<TrackedFrame> out;
  for (int k = 0; k < 3; ++k) {
    auto f = (*vo)->process(renderSet(scene, config.rigs[0], bodyPose(k), (k + 1) * kPeriod_ns));
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    out.push_back(std::move(*f));
  }
  EXPECT_EQ(out[1].state, TrackingState::kLost);
  ASSERT_EQ(out[2].state, TrackingState::kTracked);
  EXPECT_EQ(out[2].reference, mapping::kNoView);
  EXPECT_TRUE(out[2].reference_switched);
  EXPECT_NE(out[2].view, mapping::kNoView);
  // Relative to frame 1's predicted pose, frame 2's step is measured: its error is frame 1's.
  const Eigen::Vector3d e1 = out[1].T_W_B.translation() - bodyPose(1).translation();
  const Eigen::Vector3d e2 = out[2].T_W_B.translation() - bodyPose(2).translation();
  EXPECT_LT((e2 - e1).norm(), 0.01);
  // The lost frame's grown uncertainty carries over.
  const double var1 = out[1].covariance.topLeftCorner<3, 3>().trace();
  const double var2 = out[2].covariance.topLeftCorner<3, 3>().trace();
  EXPECT_GE(var2, var1);
  EXPECT_EQ((*vo)->drift().lost, 1u);
  EXPECT_EQ(keyframes.size(), 2u);  // frames 0 and 2; the lost frame is never fused
}

// The true depth (z in the camera) of pixel (u, v) of a pinhole camera at T_W_C in the corridor.
double corridorDepth(const mapping::PinholeIntrinsics& k, const Eigen::Isometry3d& T_W_C, int u,
                     int v) {
  const Eigen::Vector3d o = T_W_C.translation();
  const Eigen::Vector3d d =
      T_W_C.linear() * Eigen::Vector3d((u - k.cx_px) / k.fx_px, (v - k.cy_px) / k.fy_px, 1);
  double best = std::numeric_limits<double>::infinity();
  for (const auto& [axis, at] : {std::pair{2, 0.0}, std::pair{2, 3.0}, std::pair{1, 2.0},
                                 std::pair{1, -2.0}, std::pair{0, 40.0}}) {
    if (std::abs(d[axis]) < 1e-12) continue;
    const double t = (at - o[axis]) / d[axis];
    if (t > 0) best = std::min(best, t);
  }
  return best;  // the ray's direction has z = 1 in C, so t is the depth
}

TEST(VisualOdometry, FarBandIsFusedAtFullResolutionWithItsOwnNoise) {
  // Half-resolution dense matching with the far band (beyond 3 m) re-matched at full
  // resolution: the far pixels come in depth_full_resolution_m (disjoint from depth_m, all of
  // them far, with the full-resolution disparity noise) and are closer to the true corridor
  // than the half-resolution depth of the same pixels without the band.
  const Corridor scene;
  VisualOdometryConfig config = corridorConfig();
  config.stereo.downsample = 2;
  const StereoFrameSet set = renderSet(scene, config.rigs[0], bodyPose(0), kPeriod_ns);
  const auto firstFrame = [&](const VisualOdometryConfig& c) {
    mapping::TsdfVolume volume(volumeConfig());
    mapping::KeyframeStore keyframes;
    LocalTrackingMap map(&volume, &keyframes, c.max_depth_m);
    auto vo = VisualOdometry::create(c, &map);
    EXPECT_TRUE(vo.isOk()) << vo.status().toString();
    auto f = (*vo)->process(set);
    EXPECT_TRUE(f.isOk()) << f.status().toString();
    return *f;
  };
  const TrackedFrame coarse = firstFrame(config);
  ASSERT_EQ(coarse.depth.size(), 1u);
  EXPECT_TRUE(coarse.depth[0].depth_full_resolution_m.empty());
  VisualOdometryConfig with_band = config;
  with_band.full_resolution_far_depth_m = 3.0;
  const TrackedFrame fine = firstFrame(with_band);
  ASSERT_EQ(fine.depth.size(), 1u);
  const RigDepth& d = fine.depth[0];
  ASSERT_EQ(d.depth_full_resolution_m.size(), d.depth_m.size());
  EXPECT_DOUBLE_EQ(d.sigma_disparity_full_resolution_px, config.noise.sigma_disparity_px);
  EXPECT_DOUBLE_EQ(d.sigma_disparity_px, 2 * config.noise.sigma_disparity_px);
  int far_pixels = 0, both = 0, near_ones = 0;
  double fine_sq = 0, coarse_sq = 0;
  for (int v = 0; v < d.depth_m.rows; ++v)
    for (int u = 0; u < d.depth_m.cols; ++u) {
      const float zf = d.depth_full_resolution_m.at<float>(v, u);
      if (!std::isfinite(zf)) continue;
      ++far_pixels;
      if (std::isfinite(d.depth_m.at<float>(v, u))) ++both;
      // The band is chosen on the coarse depth (>= 3 m); the full-resolution value agrees within
      // 1 px (about 0.15 m at 3 m for f b = 65 px m).
      if (zf < 2.8f) ++near_ones;
      const float zc = coarse.depth[0].depth_m.at<float>(v, u);
      const double truth = corridorDepth(d.intrinsics, d.T_W_Cr, u, v);
      const double ef = (zf - truth) / (truth * truth), ec = (zc - truth) / (truth * truth);
      fine_sq += ef * ef;
      coarse_sq += std::isfinite(zc) ? ec * ec : 0;
    }
  std::printf("far band: %d pixels, rms depth error / z^2 %.5f (coarse %.5f) 1/m\n", far_pixels,
              std::sqrt(fine_sq / std::max(far_pixels, 1)),
              std::sqrt(coarse_sq / std::max(far_pixels, 1)));
  EXPECT_GT(far_pixels, 2000);
  EXPECT_EQ(both, 0);
  EXPECT_EQ(near_ones, 0);
  EXPECT_LT(fine_sq, 0.5 * coarse_sq);
  // The same frame's pose: the band is for the map only.
  EXPECT_TRUE(fine.T_W_B.isApprox(coarse.T_W_B, 1e-12));

  VisualOdometryConfig bad = config;
  bad.full_resolution_far_depth_m = -1;
  EXPECT_EQ(bad.validate().field(), "full_resolution_far_depth_m");
}

TEST(VisualOdometry, ValidatesConfigAndInputAndKeepsItsStateOnRejection) {
  VisualOdometryConfig c = corridorConfig();
  EXPECT_TRUE(c.validate().isOk());
  VisualOdometryConfig bad = c;
  bad.rigs.clear();
  EXPECT_EQ(bad.validate().field(), "rigs");
  bad = c;
  bad.rigs[0].rig.left.fx_px = -1;
  EXPECT_EQ(bad.validate().field(), "rigs[0].rig.left.fx_px");
  bad = c;
  bad.reference_min_inlier_ratio = 1.5;
  EXPECT_EQ(bad.validate().field(), "reference_min_inlier_ratio");
  bad = c;
  bad.min_inliers = 2;
  EXPECT_EQ(bad.validate().field(), "min_inliers");
  bad = c;
  bad.matching.template_radius_px = 9;
  EXPECT_EQ(bad.validate().field(), "matching.template_radius_px");
  bad = c;
  bad.reanchor_distance_m = -0.1;
  EXPECT_EQ(bad.validate().field(), "reanchor_distance_m");
  bad = c;
  bad.reanchor_covariance_ratio = 1.5;
  EXPECT_EQ(bad.validate().field(), "reanchor_covariance_ratio");
  bad = c;
  bad.first_view_id = mapping::kNoView;
  EXPECT_EQ(bad.validate().field(), "first_view_id");

  mapping::TsdfVolume volume(volumeConfig());
  mapping::KeyframeStore keyframes;
  LocalTrackingMap map(&volume, &keyframes);
  EXPECT_EQ(VisualOdometry::create(c, nullptr).status().field(), "map");
  EXPECT_EQ(VisualOdometry::create(bad, &map).status().field(), "first_view_id");
  auto vo = VisualOdometry::create(c, &map);
  ASSERT_TRUE(vo.isOk());
  const Corridor scene;
  const StereoFrameSet good = renderSet(scene, c.rigs[0], bodyPose(0), kPeriod_ns);
  StereoFrameSet s = good;
  s.left.push_back(s.left[0]);
  EXPECT_EQ((*vo)->process(s).status().field(), "left");
  s = good;
  s.right.clear();
  EXPECT_EQ((*vo)->process(s).status().field(), "right");
  s = good;
  s.left[0] = cv::Mat(100, 100, CV_8UC1, cv::Scalar(0));
  EXPECT_EQ((*vo)->process(s).status().field(), "left[0]");
  s = good;
  s.right[0] = cv::Mat(240, 320, CV_16UC1, cv::Scalar(0));
  EXPECT_EQ((*vo)->process(s).status().field(), "right[0]");
  EXPECT_EQ((*vo)->drift().frames, 0u);
  ASSERT_TRUE((*vo)->process(good).isOk());
  EXPECT_EQ((*vo)->process(good).status().field(), "stamp_ns");  // not increasing
  EXPECT_EQ((*vo)->drift().frames, 1u);
  EXPECT_EQ(keyframes.size(), 1u);
}

}  // namespace
}  // namespace adit::tracking
