// Field self-calibration of a stereo tracker from a known marker body (tracker_calibration.hpp):
// synthetic projections of the scanner's LED body at many poses through the true rig, the
// calibration started from the simulator's perturbed ("calibrated") rig.
#include "adit/tracking/tracker_calibration.hpp"

#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <cmath>
#include <cstdio>
#include <random>

#include "adit/tracking/calibration.hpp"
#include "adit/tracking/laser_line.hpp"
#include "adit/tracking/sources/sim/renderer.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/stereo_depth.hpp"

namespace adit::tracking {
namespace {

constexpr double kPi = 3.14159265358979323846;

// The whole-chain tests' tracker (1296 x 972, 50 deg, 0.5 m baseline) and scanner LED body.
StereoRig trueTracker() {
  sim::StereoTrackerConfig c;
  c.width_px = 1296;
  c.height_px = 972;
  return sim::makeStereoTracker("tracker1", c);
}

std::vector<Eigen::Vector3d> scannerBody() {
  sim::MarkerLayoutConfig m;
  m.centre_m = Eigen::Vector3d(0, 0, -0.05);
  m.half_extent_m = Eigen::Vector3d(0.2, 0.12, 0.06);
  m.min_distance_m = 0.07;
  auto l = sim::makeMarkerLayout(m, 2);
  EXPECT_TRUE(l.isOk()) << l.status().toString();
  return l.isOk() ? *l : std::vector<Eigen::Vector3d>{};
}

bool inImage(const CameraModel& c, const Eigen::Vector2d& px) {
  return px.x() > 5 && px.y() > 5 && px.x() < c.width_px - 6 && px.y() < c.height_px - 6;
}

// The body at `count` poses: depths uniform in [z_min, z_max], lateral positions over most of the
// field of view at that depth, rotations about a random axis up to max_angle. Each visible LED
// projected through `truth` with N(0, noise) pixel noise; the guess is the true pose off by a
// few millimetres and a few tenths of a degree (what a body fit on the uncalibrated rig gives).
std::vector<BodyCalibrationFrame> makeFrames(const StereoRig& truth,
                                             const std::vector<Eigen::Vector3d>& body, int count,
                                             double z_min, double z_max, double max_angle_rad,
                                             double lateral_fraction, double noise_px,
                                             std::uint64_t seed,
                                             std::vector<Eigen::Isometry3d>* true_poses = nullptr) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> U(-1.0, 1.0);
  std::normal_distribution<double> N(0.0, 1.0);
  const double tan_x = 0.5 * truth.left.width_px / truth.left.fx_px;
  const double tan_y = 0.5 * truth.left.height_px / truth.left.fy_px;
  std::vector<BodyCalibrationFrame> frames;
  for (int k = 0; k < count; ++k) {
    const double z = z_min + 0.5 * (U(rng) + 1.0) * (z_max - z_min);
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.translation() = Eigen::Vector3d(lateral_fraction * U(rng) * tan_x * z,
                                      lateral_fraction * U(rng) * tan_y * z, z);
    const Eigen::Vector3d axis = Eigen::Vector3d(U(rng), U(rng), U(rng)).normalized();
    T.linear() = Eigen::AngleAxisd(max_angle_rad * U(rng), axis).toRotationMatrix();
    BodyCalibrationFrame f;
    for (std::size_t i = 0; i < body.size(); ++i) {
      const Eigen::Vector3d p_L = T * body[i];
      const Eigen::Vector3d p_R = truth.T_L_R.inverse() * p_L;
      BodyLedImage im;
      im.led = static_cast<int>(i);
      im.left_px = truth.left.project(p_L) + noise_px * Eigen::Vector2d(N(rng), N(rng));
      im.right_px = truth.right.project(p_R) + noise_px * Eigen::Vector2d(N(rng), N(rng));
      if (inImage(truth.left, im.left_px) && inImage(truth.right, im.right_px))
        f.leds.push_back(im);
    }
    const Eigen::Vector3d dw = 0.005 * Eigen::Vector3d(N(rng), N(rng), N(rng));
    f.T_T_B_guess = T;
    f.T_T_B_guess.linear() = Eigen::AngleAxisd(dw.norm(), dw.normalized()) * T.linear();
    f.T_T_B_guess.translation() += 0.005 * Eigen::Vector3d(N(rng), N(rng), N(rng));
    frames.push_back(f);
    if (true_poses) true_poses->push_back(T);
  }
  return frames;
}

// RMS error of points triangulated as the LED tracker does (rectifyPoints, then
// triangulateRectifiedLed on the rig's own rectification) from exact projections through the
// true rig, over a grid of points in the working volume.
double triangulationRmsM(const StereoRig& rig, const StereoRig& truth) {
  auto rect = computeRectification(rig);
  EXPECT_TRUE(rect.isOk());
  if (!rect) return 1e9;
  auto g = stereoGeometryFromRectification(*rect);
  EXPECT_TRUE(g.isOk());
  if (!g) return 1e9;
  double sum = 0;
  int n = 0;
  for (double z = 1.5; z <= 3.51; z += 0.5) {
    for (double xf = -0.6; xf <= 0.61; xf += 0.3) {
      for (double yf = -0.6; yf <= 0.61; yf += 0.3) {
        const Eigen::Vector3d p(xf * 0.45 * z, yf * 0.35 * z, z);
        const Eigen::Vector2d l = truth.left.project(p);
        const Eigen::Vector2d r = truth.right.project(truth.T_L_R.inverse() * p);
        const Eigen::Vector2d lr = rectifyPoints(rig.left, rect->R1, rect->P1, {l})[0];
        const Eigen::Vector2d rr = rectifyPoints(rig.right, rect->R2, rect->P2, {r})[0];
        Eigen::Vector3d q;
        Eigen::Matrix3d cov;
        EXPECT_TRUE(triangulateRectifiedLed(*g, rect->R1, lr, rr, 0.1, 0.1, q, cov));
        sum += (q - p).squaredNorm();
        ++n;
      }
    }
  }
  return std::sqrt(sum / n);
}

TEST(TrackerCalibration, UnrectifyInvertsRectifyPoints) {
  std::mt19937_64 rng(3);
  const StereoRig cal = sim::perturbRig(trueTracker(), {}, rng);
  auto rect = computeRectification(cal);
  ASSERT_TRUE(rect.isOk());
  for (const Eigen::Vector2d& raw : {Eigen::Vector2d(10, 12), Eigen::Vector2d(640, 480),
                                     Eigen::Vector2d(1280, 960), Eigen::Vector2d(100, 900)}) {
    const Eigen::Vector2d r = rectifyPoints(cal.right, rect->R2, rect->P2, {raw})[0];
    EXPECT_LT((unrectifyPoint(cal.right, rect->R2, rect->P2, r) - raw).norm(), 1e-6);
    const Eigen::Vector2d l = rectifyPoints(cal.left, rect->R1, rect->P1, {raw})[0];
    EXPECT_LT((unrectifyPoint(cal.left, rect->R1, rect->P1, l) - raw).norm(), 1e-6);
  }
}

TEST(TrackerCalibration, RecoversThePerturbedRigWithinItsCovariance) {
  const StereoRig truth = trueTracker();
  const std::vector<Eigen::Vector3d> body = scannerBody();
  ASSERT_EQ(body.size(), 12u);
  // Several seeds of the simulator's default calibration error (renderer.hpp): each must be
  // recovered within its stated covariance.
  for (std::uint64_t seed : {1u, 2u, 3u}) {
    std::mt19937_64 rng(seed);
    const StereoRig cal = sim::perturbRig(truth, {}, rng);
    std::vector<Eigen::Isometry3d> true_poses;
    const auto frames =
        makeFrames(truth, body, 60, 1.0, 3.5, 70 * kPi / 180, 0.8, 0.05, 100 + seed, &true_poses);
    auto r = calibrateTrackerWithBody(cal, body, frames);
    ASSERT_TRUE(r.isOk()) << r.status().toString();
    EXPECT_GE(r->frames, 50u);  // a few poses leave the field of view
    EXPECT_TRUE(r->fixed_unobservable.empty());
    EXPECT_EQ(r->estimated_index.size(), static_cast<std::size_t>(kRigParameterCount));
    // The residual drops to the pixel noise (0.05 px per coordinate).
    EXPECT_GT(r->rms_before_px, 0.15);
    EXPECT_LT(r->rms_after_px, 0.06);
    EXPECT_NEAR(r->sigma0_px, 0.05, 0.01);
    // Every parameter within 4 sigma, and the whole vector by its Mahalanobis distance
    // (chi-square with 16 dof: 99.9 % at 39.3).
    const Eigen::VectorXd truth_corr = rigParameterDifference(cal, truth);
    Eigen::VectorXd err(static_cast<Eigen::Index>(r->estimated_index.size()));
    for (std::size_t i = 0; i < r->estimated_index.size(); ++i) {
      const int k = static_cast<int>(r->estimated_index[i]);
      err(static_cast<Eigen::Index>(i)) = r->correction(k) - truth_corr(k);
      EXPECT_LT(std::abs(err(static_cast<Eigen::Index>(i))), 4 * r->sigma(k))
          << rigParameterName(r->estimated_index[i]) << " seed " << seed << ": estimated "
          << r->correction(k) << " true " << truth_corr(k) << " sigma " << r->sigma(k);
    }
    const double chi2 = err.dot(r->covariance.ldlt().solve(err));
    EXPECT_LT(chi2, 39.3) << "seed " << seed;
    // The focal scales and the baseline are what the depth error came from: determined better
    // than the calibration error they replace (5e-4 relative, 0.2 mm per axis). The focal scale
    // is the weakest: only the perspective of the body's depth extent tells it from the body's
    // distance (1.7e-4 here; it falls as 1 / sqrt(poses), and with nearer, more tilted poses).
    EXPECT_LT(r->sigma(static_cast<int>(RigParameter::kLeftFocalScale)), 3e-4);
    EXPECT_LT(r->sigma(static_cast<int>(RigParameter::kRightFocalScale)), 3e-4);
    EXPECT_LT(r->sigma(static_cast<int>(RigParameter::kTranslationX)), 5e-5);
    // The body poses are found too.
    double pose_err = 0;
    for (std::size_t f = 0; f < true_poses.size(); ++f) {
      if (!r->frame_used[f]) continue;
      pose_err =
          std::max(pose_err, (r->T_T_B[f].translation() - true_poses[f].translation()).norm());
    }
    EXPECT_LT(pose_err, 2e-3);
    // Triangulated points in the working volume: the error drops by a large factor.
    const double before = triangulationRmsM(cal, truth);
    const double after = triangulationRmsM(r->rig, truth);
    std::printf(
        "seed %llu: rms %.3f -> %.4f px (sigma0 %.4f), %d iterations, smallest eigenvalue %.3g;"
        " chi2 %.1f; focal scale L %.2e +- %.1e (true %.2e); triangulation rms %.3f -> %.3f mm"
        " (x%.0f)\n",
        static_cast<unsigned long long>(seed), r->rms_before_px, r->rms_after_px, r->sigma0_px,
        r->iterations, r->smallest_eigenvalue, chi2,
        r->correction(static_cast<int>(RigParameter::kLeftFocalScale)),
        r->sigma(static_cast<int>(RigParameter::kLeftFocalScale)),
        truth_corr(static_cast<int>(RigParameter::kLeftFocalScale)), 1e3 * before, 1e3 * after,
        before / after);
    // The remaining error is the focal scale's sigma times the depth (1.7e-4 x 2.5 m = 0.4 mm).
    EXPECT_GT(before / after, 4.0) << "seed " << seed;
    EXPECT_LT(after, 1e-3);
  }
}

TEST(TrackerCalibration, DropsOutliers) {
  const StereoRig truth = trueTracker();
  const std::vector<Eigen::Vector3d> body = scannerBody();
  std::mt19937_64 rng(4);
  const StereoRig cal = sim::perturbRig(truth, {}, rng);
  auto frames = makeFrames(truth, body, 30, 1.5, 3.5, 50 * kPi / 180, 0.8, 0.05, 7);
  // Five LEDs misidentified / merged: a few pixels off in one image.
  for (int i = 0; i < 5; ++i) frames[static_cast<std::size_t>(3 * i)].leds[2].left_px.x() += 3.0;
  auto r = calibrateTrackerWithBody(cal, body, frames);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_EQ(r->outliers, 5u);
  EXPECT_LT(r->rms_after_px, 0.06);
  EXPECT_GT(triangulationRmsM(cal, truth) / triangulationRmsM(r->rig, truth), 5.0);
}

TEST(TrackerCalibration, OnePoseDoesNotConditionTheRig) {
  const StereoRig truth = trueTracker();
  const std::vector<Eigen::Vector3d> body = scannerBody();
  std::mt19937_64 rng(5);
  const StereoRig cal = sim::perturbRig(truth, {}, rng);
  const auto frames = makeFrames(truth, body, 1, 2.5, 2.5, 0.3, 0.2, 0.05, 11);
  // The default minimum of frames refuses at once.
  auto r = calibrateTrackerWithBody(cal, body, frames);
  ASSERT_FALSE(r.isOk());
  EXPECT_EQ(r.status().code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(r.status().field(), "frames");
  // Allowed one frame, the observability analysis refuses and names what is unobservable.
  TrackerCalibrationOptions o;
  o.min_frames = 1;
  r = calibrateTrackerWithBody(cal, body, frames, o);
  ASSERT_FALSE(r.isOk());
  EXPECT_EQ(r.status().code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(r.status().field(), "frames");
  EXPECT_NE(r.status().message().find("do not condition"), std::string::npos)
      << r.status().toString();
  std::printf("one pose: %s\n", r.status().toString().c_str());
  // The same pose repeated (a body held still) is no better.
  std::vector<BodyCalibrationFrame> still(10, frames[0]);
  r = calibrateTrackerWithBody(cal, body, still);
  ASSERT_FALSE(r.isOk());
  EXPECT_EQ(r.status().code(), StatusCode::kFailedPrecondition);
}

TEST(TrackerCalibration, OneDepthFixesWhatItCannotSee) {
  // The body translated across the field at one depth without turning: the analysis either
  // fixes the parameters it cannot condition (naming them) or refuses; it never returns an
  // estimate whose covariance is meaningless.
  const StereoRig truth = trueTracker();
  const std::vector<Eigen::Vector3d> body = scannerBody();
  std::mt19937_64 rng(6);
  const StereoRig cal = sim::perturbRig(truth, {}, rng);
  const auto frames = makeFrames(truth, body, 20, 2.5, 2.5, 0.0, 0.8, 0.05, 13);
  auto r = calibrateTrackerWithBody(cal, body, frames);
  if (r.isOk()) {
    std::printf("one depth: %zu fixed:", r->fixed_unobservable.size());
    for (RigParameter p : r->fixed_unobservable) std::printf(" %s", rigParameterName(p));
    std::printf("; smallest eigenvalue %.3g\n", r->smallest_eigenvalue);
    EXPECT_GE(r->smallest_eigenvalue, TrackerCalibrationOptions{}.min_eigenvalue);
    EXPECT_LE(r->sigma(static_cast<int>(RigParameter::kLeftFocalScale)), 5e-4);
    const Eigen::VectorXd truth_corr = rigParameterDifference(cal, truth);
    for (RigParameter p : r->estimated_index) {
      const int k = static_cast<int>(p);
      EXPECT_LT(std::abs(r->correction(k) - truth_corr(k)), 5 * r->sigma(k)) << rigParameterName(p);
    }
  } else {
    std::printf("one depth: %s\n", r.status().toString().c_str());
    EXPECT_EQ(r.status().code(), StatusCode::kFailedPrecondition);
  }
}

TEST(TrackerCalibration, RejectsBadInput) {
  const StereoRig truth = trueTracker();
  const std::vector<Eigen::Vector3d> body = scannerBody();
  auto frames = makeFrames(truth, body, 5, 1.5, 3.5, 0.5, 0.8, 0.05, 17);
  frames[1].leds[0].led = 99;
  auto r = calibrateTrackerWithBody(truth, body, frames);
  ASSERT_FALSE(r.isOk());
  EXPECT_EQ(r.status().field(), "frames[1].leds[0]");
  r = calibrateTrackerWithBody(truth, {body[0], body[1]}, frames);
  ASSERT_FALSE(r.isOk());
  EXPECT_EQ(r.status().field(), "body_B");
  TrackerCalibrationOptions o;
  o.min_eigenvalue = 0;
  frames[1].leds[0].led = 0;
  r = calibrateTrackerWithBody(truth, body, frames, o);
  ASSERT_FALSE(r.isOk());
  EXPECT_EQ(r.status().field(), "options.min_eigenvalue");
}

}  // namespace
}  // namespace adit::tracking
