// Online disparity-offset self-calibration of the visual odometry (VisualOdometryConfig::
// estimate_disparity_offset; disparityOffsetObservation, DisparityOffsetFilter,
// applyDisparityOffset in adit/tracking/visual_odometry.hpp): a synthetic two-rig registration
// scene (a tunnel's walls, floor and roof around a body whose rigs look forward and backward)
// whose stereo points are generated from pixels and disparities with a known injected offset
// per rig (Z = f b / (d + delta)) and pixel / disparity noise. Over a few registrations the
// estimator recovers the offsets within their sigma, stays near zero without an offset, and the
// poses registered with the estimate applied are better than without. And the whole tracker on
// the rendered corridor of test_visual_odometry.cpp, told a right principal point 0.8 px off:
// the estimate finds the offset, is applied and the trajectory improves.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <opencv2/core.hpp>
#include <random>
#include <vector>

#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/visual_odometry.hpp"
#include "corridor_scene.hpp"

namespace adit::tracking {
namespace {

constexpr double kFocalPx = 873.0;  // the Edgar rigs at 640x512
constexpr double kBaselineM = 0.3;
constexpr double kFb = kFocalPx * kBaselineM;
constexpr double kSigmaPixelPx = 0.3;
constexpr double kSigmaDisparityPx = 0.1;

// Body B: x forward, y left, z up. Rig 0 looks forward, rig 1 backward (rectified left cameras
// Cr: x right, y down, z along the view).
std::vector<Eigen::Isometry3d> rigMounts() {
  Eigen::Isometry3d fwd = Eigen::Isometry3d::Identity();
  fwd.linear().col(0) = -Eigen::Vector3d::UnitY();
  fwd.linear().col(1) = -Eigen::Vector3d::UnitZ();
  fwd.linear().col(2) = Eigen::Vector3d::UnitX();
  fwd.translation() = Eigen::Vector3d(0.5, 0.15, 0.2);
  Eigen::Isometry3d back = Eigen::Isometry3d::Identity();
  back.linear().col(0) = Eigen::Vector3d::UnitY();
  back.linear().col(1) = -Eigen::Vector3d::UnitZ();
  back.linear().col(2) = -Eigen::Vector3d::UnitX();
  back.translation() = Eigen::Vector3d(-0.5, -0.15, 0.2);
  return {fwd, back};
}

// Points on the walls (y = +-2), floor (z = -1.5) and roof (z = 1.5) of a straight tunnel.
std::vector<Eigen::Vector3d> tunnelPoints(std::mt19937_64& rng, int n) {
  std::uniform_real_distribution<double> ux(-12, 12), uy(-2, 2), uz(-1.5, 1.5);
  std::uniform_int_distribution<int> side(0, 3);
  std::vector<Eigen::Vector3d> out;
  for (int i = 0; i < n; ++i) {
    switch (side(rng)) {
      case 0:
        out.emplace_back(ux(rng), 2.0, uz(rng));
        break;
      case 1:
        out.emplace_back(ux(rng), -2.0, uz(rng));
        break;
      case 2:
        out.emplace_back(ux(rng), uy(rng), -1.5);
        break;
      default:
        out.emplace_back(ux(rng), uy(rng), 1.5);
        break;
    }
  }
  return out;
}

struct Measured {
  Eigen::Vector3d p_B;
  Eigen::Matrix3d cov_B;
  std::uint32_t rig = 0;
};

// A world point as rig `rig` of a body at T_W_B measures it: its true pixel and disparity plus
// noise, minus the injected offset (the matcher's d misses delta: Z = f b / (d + delta)), then
// triangulated with offset 0, as the tracker's raw features are. nullopt when no rig sees it
// at 1-8 m inside +-35 degrees.
std::optional<Measured> measure(const Eigen::Vector3d& p_W, const Eigen::Isometry3d& T_W_B,
                                const std::vector<Eigen::Isometry3d>& mounts,
                                const std::vector<double>& delta_px, std::mt19937_64& rng) {
  std::normal_distribution<double> n01(0, 1);
  for (std::uint32_t r = 0; r < mounts.size(); ++r) {
    const Eigen::Vector3d p = (T_W_B * mounts[r]).inverse() * p_W;
    if (p.z() < 1.0 || p.z() > 8.0 || std::abs(p.x()) > 0.7 * p.z() ||
        std::abs(p.y()) > 0.55 * p.z())
      continue;
    const double u = kFocalPx * p.x() / p.z() + kSigmaPixelPx * n01(rng);
    const double v = kFocalPx * p.y() / p.z() + kSigmaPixelPx * n01(rng);
    const double d = kFb / p.z() - delta_px[r] + kSigmaDisparityPx * n01(rng);
    const double z = kFb / d;
    const Eigen::Vector3d q(u * z / kFocalPx, v * z / kFocalPx, z);
    // First-order covariance of (u, v, d) -> q.
    Eigen::Matrix3d J;
    J << z / kFocalPx, 0, -q.x() / d, 0, z / kFocalPx, -q.y() / d, 0, 0, -z / d;
    const Eigen::Vector3d s2(kSigmaPixelPx * kSigmaPixelPx, kSigmaPixelPx * kSigmaPixelPx,
                             kSigmaDisparityPx * kSigmaDisparityPx);
    const Eigen::Matrix3d C = J * s2.asDiagonal() * J.transpose();
    Measured m;
    m.p_B = mounts[r] * q;
    m.cov_B = mounts[r].linear() * C * mounts[r].linear().transpose();
    m.rig = r;
    return m;
  }
  return std::nullopt;
}

// One registration: the reference body at T_W_Br, the new one a step ahead.
struct Registration {
  std::vector<Measured> a, b;  // reference (in Br) and new (in B) points, matched by index
  Eigen::Isometry3d T_Br_B_true = Eigen::Isometry3d::Identity();
};

std::vector<Registration> makeRegistrations(const std::vector<double>& delta_px, std::uint64_t seed,
                                            int count) {
  std::mt19937_64 rng(seed);
  const auto mounts = rigMounts();
  std::vector<Registration> out;
  for (int k = 0; k < count; ++k) {
    const auto points = tunnelPoints(rng, 700);
    Eigen::Isometry3d T_W_Br = Eigen::Isometry3d::Identity();
    T_W_Br.translation() = Eigen::Vector3d(0.0, 0.2 * std::sin(k), 0.0);
    Registration reg;
    reg.T_Br_B_true.linear() =
        Eigen::AngleAxisd(0.03 * std::cos(k), Eigen::Vector3d::UnitZ()).toRotationMatrix();
    reg.T_Br_B_true.translation() = Eigen::Vector3d(0.6 + 0.05 * k, 0.02, 0.01);
    const Eigen::Isometry3d T_W_B = T_W_Br * reg.T_Br_B_true;
    for (const Eigen::Vector3d& p : points) {
      auto ma = measure(p, T_W_Br, mounts, delta_px, rng);
      auto mb = measure(p, T_W_B, mounts, delta_px, rng);
      if (!ma || !mb) continue;
      reg.a.push_back(*ma);
      reg.b.push_back(*mb);
    }
    out.push_back(std::move(reg));
  }
  return out;
}

struct Solved {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  DisparityOffsetObservation observation;
};

// The tracker's steps for one registration: both point sets corrected by the applied offsets,
// the Mahalanobis refinement, the offsets' observation at that pose.
Solved solve(const Registration& reg, const Eigen::VectorXd& applied_px) {
  const auto mounts = rigMounts();
  const std::vector<double> fb(mounts.size(), kFb);
  PointList3d a, b;
  PointCovList3d ca, cb;
  std::vector<std::uint32_t> ra, rb;
  for (std::size_t i = 0; i < reg.a.size(); ++i) {
    Eigen::Vector3d pa = reg.a[i].p_B, pb = reg.b[i].p_B;
    Eigen::Matrix3d Ca = reg.a[i].cov_B, Cb = reg.b[i].cov_B;
    applyDisparityOffset(mounts[reg.a[i].rig], kFb, applied_px(reg.a[i].rig), &pa, &Ca);
    applyDisparityOffset(mounts[reg.b[i].rig], kFb, applied_px(reg.b[i].rig), &pb, &Cb);
    a.push_back(pa);
    b.push_back(pb);
    ca.push_back(Ca);
    cb.push_back(Cb);
    ra.push_back(reg.a[i].rig);
    rb.push_back(reg.b[i].rig);
  }
  Solved out;
  auto refined = refinePoseMahalanobis(a, b, ca, cb, reg.T_Br_B_true, {}, 1e9, 1);
  EXPECT_TRUE(refined.isOk()) << refined.status().toString();
  if (!refined) return out;
  out.T = refined->T_A_B;
  auto obs = disparityOffsetObservation(a, b, ca, cb, ra, rb, mounts, fb, out.T);
  EXPECT_TRUE(obs.isOk()) << obs.status().toString();
  if (obs) out.observation = *obs;
  return out;
}

// Runs the filter over the registrations the way the tracker does (each registration its own
// reference, so every observation is committed), linearised at `applied_px` throughout.
DisparityOffsetFilter estimate(const std::vector<Registration>& regs,
                               const Eigen::VectorXd& applied_px) {
  DisparityOffsetFilter filter({0.45, 0.45});
  std::uint64_t key = 1;
  for (const Registration& reg : regs) {
    const Solved s = solve(reg, applied_px);
    filter.observe(key++, s.observation, applied_px);
  }
  return filter;
}

// ----- The whole tracker on a rendered corridor (the scene of test_visual_odometry.cpp) --------

using namespace corridor;  // corridor_scene.hpp

// The corridor rig as the tracker is told it: the right camera's principal point column off by
// shift_px, i.e. every rectified disparity too large by shift_px (delta = -shift_px).
VisualOdometryConfig offsetCorridorConfig(double shift_px, bool estimate) {
  VisualOdometryConfig c;
  c.rigs = {corridorRig()};
  c.rigs[0].rig.right.cx_px += shift_px;
  c.T_W_B_start = bodyPose(0);
  c.stereo.max_disparity_px = 63;
  c.stereo.fill_holes = false;
  c.stereo.downsample = 1;
  c.estimate_disparity_offset = estimate;
  // Noise-free renderings against the tracker's 0.25 px disparity noise model: the sigma is
  // conservative, so this short run applies the estimate from 0.25 px on, and faster.
  c.disparity_offset_apply_sigma_px = 0.25;
  c.disparity_offset_max_step_px = 0.05;
  return c;
}

struct CorridorRun {
  double offset_px = 0, sigma_px = 0, applied_px = 0;
  double final_error_m = 0;
  std::size_t tracked = 0;
};

// The corridor's frame sets, rendered once for all runs (the rendering is the slow part).
const std::vector<StereoFrameSet>& corridorFrames(int frames) {
  static std::vector<StereoFrameSet> cache;
  const Corridor scene;
  const BodyRig truth = corridorRig();
  for (int k = static_cast<int>(cache.size()); k < frames; ++k) {
    cache.push_back(renderSet(scene, truth, bodyPose(k), (k + 1) * 100'000'000));
  }
  return cache;
}

CorridorRun trackCorridor(const VisualOdometryConfig& config, int frames) {
  const std::vector<StereoFrameSet>& sets = corridorFrames(frames);
  mapping::VolumeConfig v;
  v.voxel_size_m = 0.1;
  v.truncation_m = 0.3;
  mapping::TsdfVolume volume(v);
  mapping::KeyframeStore keyframes;
  LocalTrackingMap map(&volume, &keyframes, config.max_depth_m);
  auto vo = VisualOdometry::create(config, &map);
  EXPECT_TRUE(vo.isOk()) << vo.status().toString();
  CorridorRun out;
  if (!vo) return out;
  for (int k = 0; k < frames; ++k) {
    auto f = (*vo)->process(sets[static_cast<std::size_t>(k)]);
    EXPECT_TRUE(f.isOk()) << f.status().toString();
    if (!f) return out;
    (*vo)->setGroundTruth(bodyPose(k));
  }
  const DriftStatistics& d = (*vo)->drift();
  out.tracked = d.tracked;
  out.final_error_m = d.position_error_m.value_or(1e9);
  if (!d.disparity_offset_px.empty()) {
    out.offset_px = d.disparity_offset_px[0];
    out.sigma_px = d.disparity_offset_sigma_px[0];
    out.applied_px = d.disparity_offset_applied_px[0];
  }
  return out;
}

constexpr int kCorridorFrames = 30;

TEST(VisualOdometryDisparityOffset, EstimatesAWrongPrincipalPointOnARenderedCorridor) {
  // Exact calibration: the estimate stays at 0 within its sigma.
  const CorridorRun exact = trackCorridor(offsetCorridorConfig(0.0, true), kCorridorFrames);
  EXPECT_EQ(exact.tracked, static_cast<std::size_t>(kCorridorFrames - 1));
  EXPECT_LT(exact.sigma_px, 0.25);
  EXPECT_LT(std::abs(exact.offset_px), std::max(3 * exact.sigma_px, 0.05)) << exact.sigma_px;
  // The right principal point 0.8 px off: delta = -0.8 px, recovered within 3 sigma, applied,
  // and the trajectory better than without the estimate.
  const CorridorRun off = trackCorridor(offsetCorridorConfig(0.8, false), kCorridorFrames);
  const CorridorRun est = trackCorridor(offsetCorridorConfig(0.8, true), kCorridorFrames);
  EXPECT_EQ(est.tracked, static_cast<std::size_t>(kCorridorFrames - 1));
  EXPECT_LT(est.sigma_px, 0.25);
  EXPECT_NEAR(est.offset_px, -0.8, std::max(3 * est.sigma_px, 0.05)) << est.sigma_px;
  EXPECT_LT(est.applied_px, -0.2);  // applied, moving towards the estimate
  EXPECT_LT(est.final_error_m, off.final_error_m)
      << "with " << est.final_error_m << " without " << off.final_error_m;
  std::printf(
      "corridor: exact %+.3f +- %.3f; offset -0.8: %+.3f +- %.3f applied %+.3f, error %.4f "
      "vs %.4f m without\n",
      exact.offset_px, exact.sigma_px, est.offset_px, est.sigma_px, est.applied_px,
      est.final_error_m, off.final_error_m);
}

TEST(DisparityOffset, ApplyScalesTheRayAsTheDisparityModelSays) {
  const auto mounts = rigMounts();
  // A point 4 m ahead of rig 0: with delta = +0.5 px its depth is f b / (f b / 4 + 0.5).
  const Eigen::Vector3d q(0.3, -0.2, 4.0);
  Eigen::Vector3d p = mounts[0] * q;
  Eigen::Matrix3d C = Eigen::Matrix3d::Identity();
  applyDisparityOffset(mounts[0], kFb, 0.5, &p, &C);
  const Eigen::Vector3d q2 = mounts[0].inverse() * p;
  const double z = kFb / (kFb / 4.0 + 0.5);
  EXPECT_NEAR(q2.z(), z, 1e-12);
  EXPECT_NEAR(q2.x(), 0.3 * z / 4.0, 1e-12);
  EXPECT_NEAR(q2.y(), -0.2 * z / 4.0, 1e-12);
  EXPECT_NEAR(C(0, 0), (z / 4.0) * (z / 4.0), 1e-12);
  // Offset 0 leaves it alone; applying -delta after +delta gets back (exact inverse in 1/Z).
  applyDisparityOffset(mounts[0], kFb, -0.5, &p, nullptr);
  EXPECT_TRUE((mounts[0].inverse() * p).isApprox(q, 1e-12));
}

TEST(DisparityOffset, NoiseFreeGaussNewtonStepRecoversTheOffsets) {
  // Without noise the marginal Gauss-Newton step from 0 is the offsets up to the
  // linearisation (delta z / (f b) <= 1.5 % here), and at the true offsets the gradient is 0.
  const std::vector<double> delta = {0.5, -0.3};
  std::mt19937_64 rng(11);
  const auto mounts = rigMounts();
  const std::vector<double> zero = {0.0, 0.0};
  const auto points = tunnelPoints(rng, 500);
  Eigen::Isometry3d T_Br_B = Eigen::Isometry3d::Identity();
  T_Br_B.translation() = Eigen::Vector3d(0.8, 0.03, 0.0);
  PointList3d a, b;
  PointCovList3d ca, cb;
  std::vector<std::uint32_t> ra, rb;
  for (const Eigen::Vector3d& p_W : points) {
    // Noise-free measurement with the offset (the same as measure() without noise).
    const auto take = [&](const Eigen::Isometry3d& T_W_B) -> std::optional<Measured> {
      for (std::uint32_t r = 0; r < 2; ++r) {
        const Eigen::Vector3d q = (T_W_B * mounts[r]).inverse() * p_W;
        if (q.z() < 1.0 || q.z() > 8.0 || std::abs(q.x()) > 0.7 * q.z()) continue;
        const double z = kFb / (kFb / q.z() - delta[r]);
        Measured m;
        m.p_B = mounts[r] * (q * (z / q.z()));
        const double s = 0.002 + 0.002 * z * z;
        m.cov_B = Eigen::Vector3d(0.002 * z, 0.002 * z, s).cwiseAbs2().asDiagonal();
        m.cov_B = mounts[r].linear() * m.cov_B * mounts[r].linear().transpose();
        m.rig = r;
        return m;
      }
      return std::nullopt;
    };
    auto ma = take(Eigen::Isometry3d::Identity());
    auto mb = take(T_Br_B);
    if (!ma || !mb) continue;
    a.push_back(ma->p_B);
    b.push_back(mb->p_B);
    ca.push_back(ma->cov_B);
    cb.push_back(mb->cov_B);
    ra.push_back(ma->rig);
    rb.push_back(mb->rig);
  }
  ASSERT_GT(a.size(), 100u);
  const std::vector<double> fb = {kFb, kFb};
  // At the true offsets: the corrected points are exact, the gradient vanishes.
  {
    PointList3d a2 = a, b2 = b;
    for (std::size_t i = 0; i < a.size(); ++i) {
      applyDisparityOffset(mounts[ra[i]], kFb, delta[ra[i]], &a2[i], nullptr);
      applyDisparityOffset(mounts[rb[i]], kFb, delta[rb[i]], &b2[i], nullptr);
    }
    auto obs = disparityOffsetObservation(a2, b2, ca, cb, ra, rb, mounts, fb, T_Br_B);
    ASSERT_TRUE(obs.isOk()) << obs.status().toString();
    EXPECT_LT(obs->gradient.norm(), 1e-6 * obs->information.norm());
  }
  // From 0, at the refined pose: one step.
  auto refined = refinePoseMahalanobis(a, b, ca, cb, T_Br_B, {}, 1e9, 1);
  ASSERT_TRUE(refined.isOk());
  auto obs = disparityOffsetObservation(a, b, ca, cb, ra, rb, mounts, fb, refined->T_A_B);
  ASSERT_TRUE(obs.isOk()) << obs.status().toString();
  const Eigen::VectorXd step = -obs->information.ldlt().solve(obs->gradient);
  EXPECT_NEAR(step(0), delta[0], 0.03 * std::abs(delta[0]));
  EXPECT_NEAR(step(1), delta[1], 0.03 * std::abs(delta[1]));
}

TEST(DisparityOffset, InjectedOffsetsAreRecoveredWithinTheirSigma) {
  const std::vector<double> delta = {0.5, -0.3};
  const auto regs = makeRegistrations(delta, 21, 8);
  // First pass linearised at 0, a second at the first pass's estimate (as the tracker's
  // applied offset follows its estimate).
  DisparityOffsetFilter first = estimate(regs, Eigen::Vector2d::Zero());
  const Eigen::VectorXd e1 = first.estimate();
  DisparityOffsetFilter second = estimate(regs, e1);
  const Eigen::VectorXd e = second.estimate();
  const Eigen::MatrixXd P = second.covariance();
  EXPECT_EQ(second.observations(), regs.size());
  for (int r = 0; r < 2; ++r) {
    const double sigma = std::sqrt(P(r, r));
    EXPECT_LT(sigma, 0.1) << r;  // well determined: applied by the tracker's default rule
    EXPECT_GT(sigma, 0.0) << r;
    EXPECT_NEAR(e(r), delta[static_cast<std::size_t>(r)], 3 * sigma) << r << " sigma " << sigma;
  }
}

TEST(DisparityOffset, ZeroOffsetStaysNearZero) {
  const auto regs = makeRegistrations({0.0, 0.0}, 22, 8);
  DisparityOffsetFilter filter = estimate(regs, Eigen::Vector2d::Zero());
  const Eigen::VectorXd e = filter.estimate();
  const Eigen::MatrixXd P = filter.covariance();
  for (int r = 0; r < 2; ++r) {
    EXPECT_LT(std::sqrt(P(r, r)), 0.1) << r;
    EXPECT_LT(std::abs(e(r)), 3 * std::sqrt(P(r, r))) << r;
  }
}

TEST(DisparityOffset, PosesImproveWithTheEstimateApplied) {
  const std::vector<double> delta = {0.6, -0.4};
  const auto regs = makeRegistrations(delta, 23, 8);
  const Eigen::VectorXd e = estimate(regs, Eigen::Vector2d::Zero()).estimate();
  // Fresh registrations of the same rigs (the estimate is not fitted to them).
  const auto test = makeRegistrations(delta, 24, 8);
  double err_raw = 0, err_corrected = 0;
  for (const Registration& reg : test) {
    const Solved raw = solve(reg, Eigen::Vector2d::Zero());
    const Solved corrected = solve(reg, e);
    err_raw += (raw.T.translation() - reg.T_Br_B_true.translation()).squaredNorm();
    err_corrected += (corrected.T.translation() - reg.T_Br_B_true.translation()).squaredNorm();
  }
  EXPECT_LT(err_corrected, 0.5 * err_raw)
      << "rms raw " << std::sqrt(err_raw / 8) << " corrected " << std::sqrt(err_corrected / 8);
}

TEST(DisparityOffsetFilter, ARepeatedReferenceReplacesItsObservation) {
  DisparityOffsetObservation o;
  o.information = Eigen::Matrix2d::Identity() * 100.0;
  o.gradient = Eigen::Vector2d(-10.0, 20.0);  // says (0.1, -0.2) from a linearisation at 0
  DisparityOffsetFilter f({0.45, 0.45});
  f.observe(7, o, Eigen::Vector2d::Zero());
  const double sigma_one = std::sqrt(f.covariance()(0, 0));
  f.observe(7, o, Eigen::Vector2d::Zero());  // same reference: replaces, no new information
  EXPECT_EQ(f.observations(), 1u);
  EXPECT_DOUBLE_EQ(std::sqrt(f.covariance()(0, 0)), sigma_one);
  f.observe(8, o, Eigen::Vector2d::Zero());  // another reference: both count
  EXPECT_EQ(f.observations(), 2u);
  EXPECT_LT(std::sqrt(f.covariance()(0, 0)), sigma_one);
  const double prior_info = 1.0 / (0.45 * 0.45);
  EXPECT_NEAR(f.estimate()(0), 200.0 * 0.1 / (200.0 + prior_info), 1e-12);
  EXPECT_NEAR(f.estimate()(1), -200.0 * 0.2 / (200.0 + prior_info), 1e-12);
  // A mis-sized observation is ignored.
  DisparityOffsetObservation bad;
  bad.information = Eigen::Matrix3d::Identity();
  bad.gradient = Eigen::Vector3d::Zero();
  f.observe(9, bad, Eigen::Vector3d::Zero());
  EXPECT_EQ(f.observations(), 2u);
}

TEST(DisparityOffset, ObservationNamesBadInput) {
  const auto mounts = rigMounts();
  const std::vector<double> fb = {kFb, kFb};
  PointList3d a(5, Eigen::Vector3d(2, 0, 0)), b(5, Eigen::Vector3d(2, 0, 0));
  PointCovList3d c(5, Eigen::Matrix3d::Identity());
  std::vector<std::uint32_t> r(5, 0);
  const Eigen::Isometry3d I = Eigen::Isometry3d::Identity();
  EXPECT_EQ(
      disparityOffsetObservation(a, PointList3d(4), c, c, r, r, mounts, fb, I).status().field(),
      "points_b");
  EXPECT_EQ(
      disparityOffsetObservation(a, b, c, c, std::vector<std::uint32_t>(4, 0), r, mounts, fb, I)
          .status()
          .field(),
      "rig_a");
  EXPECT_EQ(
      disparityOffsetObservation(a, b, c, c, r, std::vector<std::uint32_t>(5, 2), mounts, fb, I)
          .status()
          .field(),
      "rig_b");
  EXPECT_EQ(disparityOffsetObservation(a, b, c, c, r, r, mounts, {kFb}, I).status().field(),
            "fb_px_m");
  EXPECT_EQ(disparityOffsetObservation(a, b, c, c, r, r, {}, {}, I).status().field(), "T_B_Cr");
}

TEST(DisparityOffset, ConfigFieldsAreValidated) {
  VisualOdometryConfig c;
  c.rigs.resize(1);
  c.rigs[0].rig.name = "rig";
  c.rigs[0].rig.left.name = "left";
  c.rigs[0].rig.right.name = "right";
  c.rigs[0].rig.left.width_px = c.rigs[0].rig.right.width_px = 640;
  c.rigs[0].rig.left.height_px = c.rigs[0].rig.right.height_px = 512;
  c.rigs[0].rig.left.fx_px = c.rigs[0].rig.right.fx_px = 873;
  c.rigs[0].rig.left.fy_px = c.rigs[0].rig.right.fy_px = 873;
  c.rigs[0].rig.left.cx_px = c.rigs[0].rig.right.cx_px = 320;
  c.rigs[0].rig.left.cy_px = c.rigs[0].rig.right.cy_px = 256;
  c.rigs[0].rig.T_L_R.translation() = Eigen::Vector3d(0.3, 0, 0);
  ASSERT_TRUE(c.validate().isOk()) << c.validate().toString();
  c.disparity_offset_max_step_px = 0;
  EXPECT_EQ(c.validate().field(), "disparity_offset_max_step_px");
  c.disparity_offset_max_step_px = 0.005;
  c.disparity_offset_apply_sigma_px = -1;
  EXPECT_EQ(c.validate().field(), "disparity_offset_apply_sigma_px");
  c.disparity_offset_apply_sigma_px = 0.1;
  c.disparity_offset_min_sigma_px = -0.1;
  EXPECT_EQ(c.validate().field(), "disparity_offset_min_sigma_px");
  // Off by default (bench/README.md, tunnel_drift: it does not help every Edgar run).
  EXPECT_FALSE(VisualOdometryConfig{}.estimate_disparity_offset);
}

}  // namespace
}  // namespace adit::tracking
