// Self-calibration of the survey vehicle's two stereo rigs by bundle adjustment
// (survey_calibration.hpp): synthetic tunnel points projected through the simulator's TRUE
// vehicle rigs with 0.1 px noise, the calibration started from the simulator's perturbed
// ("calibrated") rigs with its default calibration error draws.
#include "adit/tracking/survey_calibration.hpp"

#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <array>
#include <cmath>
#include <cstdio>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <opencv2/video/tracking.hpp>
#include <random>
#include <tuple>

#include "adit/tracking/sources/sim/renderer.hpp"
#include "adit/tracking/sources/sim/vehicle.hpp"

namespace adit::tracking {
namespace {

constexpr double kPi = 3.14159265358979323846;

std::vector<BodyRig> bodyRigs(const sim::VehicleRig& v) {
  std::vector<BodyRig> out;
  for (std::size_t r = 0; r < v.rigs.size(); ++r) out.push_back({v.rigs[r], v.T_V_L[r]});
  return out;
}

sim::VehicleRig trueVehicle() {
  sim::VehicleRigConfig c;
  c.width_px = 640;
  c.height_px = 512;
  return sim::makeVehicleRig(c);
}

// The simulator's default calibration error (sim::CalibrationErrorConfig{}), one draw per rig.
std::vector<BodyRig> perturbed(const sim::VehicleRig& truth, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::vector<BodyRig> out = bodyRigs(truth);
  for (BodyRig& r : out) r.rig = sim::perturbRig(r.rig, sim::CalibrationErrorConfig{}, rng);
  return out;
}

// RMS relative depth error (Z' - Z) / Z of the true rig's pixels triangulated with `rig` over
// a 7 x 7 grid of the view at 1-8 m (as the tunnel_drift bench's calibrationEffect).
double relativeDepthErrorRms(const StereoRig& truth, const StereoRig& rig) {
  double ss = 0;
  int n = 0;
  for (double depth : {1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0})
    for (int iy = 1; iy < 8; ++iy)
      for (int ix = 1; ix < 8; ++ix) {
        const Eigen::Vector2d px(truth.left.width_px * ix / 8.0, truth.left.height_px * iy / 8.0);
        const Eigen::Vector3d p_L = truth.left.backproject(px) * depth;
        const Eigen::Vector3d p_R = truth.T_L_R.inverse() * p_L;
        const Eigen::Vector2d uR = truth.right.project(p_R);
        if (uR.x() < 0 || uR.x() >= truth.right.width_px) continue;
        const auto q = triangulateRawMidpoint(rig, truth.left.project(p_L), uR);
        if (!q) return std::numeric_limits<double>::infinity();  // fails every bound
        const double e = (q->z() - p_L.z()) / p_L.z();
        ss += e * e;
        ++n;
      }
  return std::sqrt(ss / n);
}

struct Drive {
  std::vector<Eigen::Isometry3d> T_W_V;
};

// A vehicle driving `length_m` along a tunnel (x forward, y left, z up) with gentle yaw, pitch
// and roll and some sway, as a mine vehicle on a rough floor does.
Drive forwardDrive(int frames, double length_m) {
  Drive d;
  for (int f = 0; f < frames; ++f) {
    const double s = static_cast<double>(f) / (frames - 1);
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.translation() = Eigen::Vector3d(length_m * s, 0.15 * std::sin(2 * kPi * s), 0.02 * s);
    const double yaw = 4.0 * kPi / 180 * std::sin(2 * kPi * s);
    const double pitch = 1.5 * kPi / 180 * std::sin(3 * kPi * s);
    const double roll = 1.0 * kPi / 180 * std::cos(2.5 * kPi * s);
    T.linear() = (Eigen::AngleAxisd(yaw, Eigen::Vector3d::UnitZ()) *
                  Eigen::AngleAxisd(pitch, Eigen::Vector3d::UnitY()) *
                  Eigen::AngleAxisd(roll, Eigen::Vector3d::UnitX()))
                     .toRotationMatrix();
    d.T_W_V.push_back(T);
  }
  return d;
}

// Points on the walls, floor and roof of a 4.5 m wide, 3.5 m high tunnel from x = -1 to 16 m.
std::vector<Eigen::Vector3d> tunnelPoints(std::size_t n, std::mt19937_64& rng) {
  std::uniform_real_distribution<double> ux(-1.0, 16.0), uy(-2.25, 2.25), uz(0.0, 3.5),
      side(0.0, 1.0);
  std::vector<Eigen::Vector3d> pts;
  for (std::size_t i = 0; i < n; ++i) {
    const double s = side(rng);
    if (s < 0.35)
      pts.emplace_back(ux(rng), 2.25, uz(rng));
    else if (s < 0.7)
      pts.emplace_back(ux(rng), -2.25, uz(rng));
    else if (s < 0.85)
      pts.emplace_back(ux(rng), uy(rng), 0.0);
    else
      pts.emplace_back(ux(rng), uy(rng), 3.5);
  }
  return pts;
}

// Stereo observations of every point through the TRUE rigs, with Gaussian pixel noise; one
// track per point and rig (frames where both images see it at 0.8-10 m).
std::vector<SurveyTrack> observe(const sim::VehicleRig& truth, const Drive& drive,
                                 const std::vector<Eigen::Vector3d>& pts, double noise_px,
                                 std::mt19937_64& rng) {
  std::normal_distribution<double> n01(0.0, 1.0);
  std::vector<SurveyTrack> tracks;
  const auto inside = [](const CameraModel& c, const Eigen::Vector2d& u) {
    return u.x() >= 5 && u.y() >= 5 && u.x() <= c.width_px - 6 && u.y() <= c.height_px - 6;
  };
  for (std::size_t r = 0; r < truth.rigs.size(); ++r) {
    const StereoRig& rig = truth.rigs[r];
    for (const Eigen::Vector3d& X : pts) {
      SurveyTrack t;
      t.rig = r;
      for (std::size_t f = 0; f < drive.T_W_V.size(); ++f) {
        const Eigen::Vector3d p_L = (drive.T_W_V[f] * truth.T_V_L[r]).inverse() * X;
        if (p_L.z() < 0.8 || p_L.z() > 10) continue;
        const Eigen::Vector3d p_R = rig.T_L_R.inverse() * p_L;
        if (p_R.z() < 0.8) continue;
        Eigen::Vector2d uL = rig.left.project(p_L), uR = rig.right.project(p_R);
        if (!inside(rig.left, uL) || !inside(rig.right, uR)) continue;
        uL += noise_px * Eigen::Vector2d(n01(rng), n01(rng));
        uR += noise_px * Eigen::Vector2d(n01(rng), n01(rng));
        SurveyObservation ob;
        ob.frame = f;
        ob.left_px = uL;
        ob.right_px = uR;
        t.observations.push_back(ob);
      }
      if (t.observations.size() >= 3) tracks.push_back(std::move(t));
    }
  }
  return tracks;
}

// (seed, with the prior): the prior is the simulator's calibration error (the default); without
// it the observability analysis fixes the weak directions instead.
class SurveyCalibrationSeeds : public ::testing::TestWithParam<std::tuple<std::uint64_t, bool>> {};

TEST_P(SurveyCalibrationSeeds, RefinedRigsCutTheDepthErrorAndMatchTheTruthWithinFourSigma) {
  const std::uint64_t seed = std::get<0>(GetParam());
  const bool with_prior = std::get<1>(GetParam());
  const sim::VehicleRig truth = trueVehicle();
  const std::vector<BodyRig> input = perturbed(truth, seed);
  std::mt19937_64 rng(100 + seed);
  const Drive drive = forwardDrive(40, 4.0);
  const std::vector<Eigen::Vector3d> pts = tunnelPoints(2500, rng);
  const std::vector<SurveyTrack> tracks = observe(truth, drive, pts, 0.1, rng);
  SurveyCalibrationOptions options;
  options.pixel_sigma_px = 0.1;
  if (!with_prior) options.prior = SurveyCalibrationPrior{0, 0, 0, 0, 0, 0, 0, 0};
  auto res = calibrateSurveyRigs(input, tracks, options);
  ASSERT_TRUE(res.isOk()) << res.status().toString();
  std::printf(
      "seed %llu: %zu frames, %zu points, %zu observations, %zu outliers, rms %.3f -> "
      "%.3f px, sigma0 %.3f px, %d iterations, smallest eigenvalue %.2e\n",
      static_cast<unsigned long long>(seed), res->frames, res->points, res->observations,
      res->outliers, res->rms_before_px, res->rms_after_px, res->sigma0_px, res->iterations,
      res->smallest_eigenvalue);
  for (const std::string& f : res->fixed_unobservable) std::printf("  fixed: %s\n", f.c_str());
  for (const std::string& f : res->prior_dominated)
    std::printf("  prior-dominated: %s\n", f.c_str());
  // Rig 0's left principal point is a rotation of the body frame (a gauge): without a prior it
  // must be fixed, with one it stays at the prior.
  if (!with_prior) {
    EXPECT_FALSE(res->fixed_unobservable.empty());
  }
  EXPECT_LT(res->rms_after_px, 0.13);
  EXPECT_GT(res->rms_before_px, res->rms_after_px);

  // The depth error of both rigs together must drop at least 3x, each rig's must drop: a draw
  // whose rig is almost right already (seed 2, rig 0: 0.15 %) meets the floor the 0.1 px noise
  // leaves (about 0.03-0.06 %).
  double before_ss = 0, after_ss = 0;
  for (std::size_t r = 0; r < truth.rigs.size(); ++r) {
    const double before = relativeDepthErrorRms(truth.rigs[r], input[r].rig);
    const double after = relativeDepthErrorRms(truth.rigs[r], res->rigs[r].rig);
    std::printf("  rig %zu: relative depth error rms %.5f -> %.5f (x%.1f)\n", r, before, after,
                before / after);
    EXPECT_LT(after, before) << "rig " << r;
    before_ss += before * before;
    after_ss += after * after;
    // Gauge-free parameters (focal scales, distortion, the baseline's length): the estimate
    // within 4 sigma of the truth. (Principal points and rotations trade against the fixed
    // gauge parameters, so their truth is not the estimate's target.)
    const Eigen::VectorXd truth_corr = rigParameterDifference(input[r].rig, truth.rigs[r]);
    for (RigParameter p :
         {RigParameter::kLeftFocalScale, RigParameter::kRightFocalScale, RigParameter::kLeftK1,
          RigParameter::kRightK1, RigParameter::kLeftK2, RigParameter::kRightK2}) {
      const int k = static_cast<int>(r) * kSurveyRigParameters + static_cast<int>(p);
      const auto ki = static_cast<Eigen::Index>(k);
      if (!res->estimated[static_cast<std::size_t>(k)]) continue;
      const double est = res->correction(ki), tru = truth_corr(static_cast<int>(p));
      std::printf("    %-24s est %+.3e true %+.3e sigma %.1e (%.1f sigma)\n",
                  surveyParameterName(k).c_str(), est, tru, res->sigma(ki),
                  (est - tru) / res->sigma(ki));
      EXPECT_LT(std::abs(est - tru), 4 * res->sigma(ki)) << surveyParameterName(k);
      EXPECT_GT(res->sigma(ki), 0) << surveyParameterName(k);
    }
    const double b_true = truth.rigs[r].baselineM(), b_est = res->rigs[r].rig.baselineM();
    EXPECT_NEAR(b_est, b_true, 4 * 2e-4 + 1e-6);  // not estimated more precisely than measured
  }
  EXPECT_LT(3 * std::sqrt(after_ss), std::sqrt(before_ss));
  // The vehicle's poses come out too (W = the body at frame 0).
  const Eigen::Isometry3d T_true = drive.T_W_V.front().inverse() * drive.T_W_V.back();
  EXPECT_LT((res->T_W_B.back().translation() - T_true.translation()).norm(), 0.01);
}

INSTANTIATE_TEST_SUITE_P(SimulatorDefaultErrors, SurveyCalibrationSeeds,
                         ::testing::Values(std::make_tuple(1, true), std::make_tuple(2, true),
                                           std::make_tuple(3, true), std::make_tuple(1, false)));

// The reduced models. kDisparity: the input differs from the truth by exactly what it estimates
// (per rig both focal lengths scaled by 1 + s, the right camera's cx shifted by dc), so the
// answer is exact up to the 0.1 px noise; the right focal scale is tied to the left.
TEST(SurveyCalibration, DisparityModelRecoversOneScaleAndOffsetPerRig) {
  const sim::VehicleRig truth = trueVehicle();
  std::vector<BodyRig> input = bodyRigs(truth);
  const std::array<double, 2> scale = {8e-4, -6e-4}, dcx = {0.3, -0.25};
  for (std::size_t r = 0; r < input.size(); ++r) {
    for (CameraModel* c : {&input[r].rig.left, &input[r].rig.right}) {
      c->fx_px *= 1 + scale[r];
      c->fy_px *= 1 + scale[r];
    }
    input[r].rig.right.cx_px += dcx[r];
  }
  std::mt19937_64 rng(11);
  const Drive drive = forwardDrive(40, 4.0);
  const std::vector<SurveyTrack> tracks = observe(truth, drive, tunnelPoints(2500, rng), 0.1, rng);
  SurveyCalibrationOptions options;
  options.model = SurveyCalibrationModel::kDisparity;
  options.pixel_sigma_px = 0.1;
  options.prior = SurveyCalibrationPrior{0, 0, 0, 0, 0, 0, 0, 0};
  auto res = calibrateSurveyRigs(input, tracks, options);
  ASSERT_TRUE(res.isOk()) << res.status().toString();
  EXPECT_TRUE(res->fixed_unobservable.empty());
  ASSERT_EQ(res->estimated_index.size(), 4u);  // two columns per rig
  EXPECT_EQ(res->covariance.rows(), 4);
  for (std::size_t r = 0; r < input.size(); ++r) {
    const int b = static_cast<int>(r) * kSurveyRigParameters;
    const auto at = [&](RigParameter q) {
      return static_cast<Eigen::Index>(b + static_cast<int>(q));
    };
    const Eigen::VectorXd truth_corr = rigParameterDifference(input[r].rig, truth.rigs[r]);
    for (int k = 0; k < kSurveyRigParameters; ++k) {
      const auto q = static_cast<RigParameter>(k);
      const bool expected = k < kRigParameterCount &&
                            (q == RigParameter::kLeftFocalScale ||
                             q == RigParameter::kRightFocalScale || q == RigParameter::kRightCx);
      EXPECT_EQ(res->estimated[static_cast<std::size_t>(b + k)], expected)
          << surveyParameterName(b + k);
      if (!expected) {
        EXPECT_NEAR(res->correction(b + k), 0.0, 1e-15) << surveyParameterName(b + k);
      }
    }
    const double fl = res->correction(at(RigParameter::kLeftFocalScale));
    const double fr = res->correction(at(RigParameter::kRightFocalScale));
    const double cx = res->correction(at(RigParameter::kRightCx));
    const double sf = res->sigma(at(RigParameter::kLeftFocalScale));
    const double sc = res->sigma(at(RigParameter::kRightCx));
    std::printf(
        "  rig %zu: focal %+.3e (true %+.3e, sigma %.1e), right cx %+.4f (true %+.4f, "
        "sigma %.4f)\n",
        r, fl, truth_corr(static_cast<int>(RigParameter::kLeftFocalScale)), sf, cx,
        truth_corr(static_cast<int>(RigParameter::kRightCx)), sc);
    EXPECT_NEAR(fl, fr, 1e-12);
    EXPECT_EQ(res->sigma(at(RigParameter::kRightFocalScale)), sf);
    EXPECT_GT(sf, 0);
    EXPECT_GT(sc, 0);
    EXPECT_LT(std::abs(fl - truth_corr(static_cast<int>(RigParameter::kLeftFocalScale))), 4 * sf);
    EXPECT_LT(std::abs(cx - truth_corr(static_cast<int>(RigParameter::kRightCx))), 4 * sc);
    const double before = relativeDepthErrorRms(truth.rigs[r], input[r].rig);
    const double after = relativeDepthErrorRms(truth.rigs[r], res->rigs[r].rig);
    std::printf("  rig %zu: relative depth error rms %.5f -> %.5f\n", r, before, after);
    EXPECT_LT(5 * after, before);
  }
}

// kIntrinsics on the simulator's full calibration error (distortion and the rigs' rotations
// too): only focal scales and principal points move, the rest stays at the input, and the depth
// error still drops (it cannot reach the full model's, test above).
TEST(SurveyCalibration, IntrinsicsModelMovesOnlyFocalScalesAndPrincipalPoints) {
  const sim::VehicleRig truth = trueVehicle();
  const std::vector<BodyRig> input = perturbed(truth, 1);
  std::mt19937_64 rng(101);
  const Drive drive = forwardDrive(40, 4.0);
  const std::vector<SurveyTrack> tracks = observe(truth, drive, tunnelPoints(2500, rng), 0.1, rng);
  SurveyCalibrationOptions options;
  options.model = SurveyCalibrationModel::kIntrinsics;
  options.pixel_sigma_px = 0.1;
  auto res = calibrateSurveyRigs(input, tracks, options);
  ASSERT_TRUE(res.isOk()) << res.status().toString();
  double before_ss = 0, after_ss = 0;
  for (std::size_t r = 0; r < input.size(); ++r) {
    const int b = static_cast<int>(r) * kSurveyRigParameters;
    for (int k = 0; k < kSurveyRigParameters; ++k) {
      const auto q = static_cast<RigParameter>(k);
      const bool allowed =
          k < kRigParameterCount &&
          (q == RigParameter::kLeftFocalScale || q == RigParameter::kRightFocalScale ||
           q == RigParameter::kLeftCx || q == RigParameter::kLeftCy ||
           q == RigParameter::kRightCx || q == RigParameter::kRightCy);
      if (!allowed) {
        EXPECT_FALSE(res->estimated[static_cast<std::size_t>(b + k)]) << surveyParameterName(b + k);
        EXPECT_NEAR(res->correction(b + k), 0.0, 1e-15) << surveyParameterName(b + k);
      }
    }
    EXPECT_TRUE(res->rigs[r].T_B_L.isApprox(input[r].T_B_L, 1e-12));
    const double before = relativeDepthErrorRms(truth.rigs[r], input[r].rig);
    const double after = relativeDepthErrorRms(truth.rigs[r], res->rigs[r].rig);
    std::printf("  rig %zu: relative depth error rms %.5f -> %.5f\n", r, before, after);
    before_ss += before * before;
    after_ss += after * after;
  }
  EXPECT_LT(2 * std::sqrt(after_ss), std::sqrt(before_ss));
}

// A stretch without left-right matches cuts every track (frames 20 on are seen only by new
// tracks): the frames after it cannot be chained to frame 0. With allow_segments they form a
// second segment (its own gauge) and still calibrate the rigs; without, they are left out.
TEST(SurveyCalibration, FramesAfterABreakFormASecondSegment) {
  const sim::VehicleRig truth = trueVehicle();
  const std::vector<BodyRig> input = perturbed(truth, 1);
  std::mt19937_64 rng(101);
  const Drive drive = forwardDrive(40, 4.0);
  const std::vector<Eigen::Vector3d> pts = tunnelPoints(2500, rng);
  std::vector<SurveyTrack> tracks;
  for (const SurveyTrack& t : observe(truth, drive, pts, 0.1, rng)) {
    SurveyTrack a, b;
    a.rig = b.rig = t.rig;
    for (const SurveyObservation& ob : t.observations)
      (ob.frame < 20 ? a : b).observations.push_back(ob);
    for (SurveyTrack* x : {&a, &b})
      if (x->observations.size() >= 3) tracks.push_back(*x);
  }
  SurveyCalibrationOptions options;
  options.pixel_sigma_px = 0.1;
  auto seg = calibrateSurveyRigs(input, tracks, options);
  ASSERT_TRUE(seg.isOk()) << seg.status().toString();
  options.allow_segments = false;
  auto one = calibrateSurveyRigs(input, tracks, options);
  ASSERT_TRUE(one.isOk()) << one.status().toString();
  std::printf("segments: %zu, %zu left out, %zu points; one chain: %zu left out, %zu points\n",
              seg->segments, seg->frames_left_out, seg->points, one->frames_left_out, one->points);
  EXPECT_EQ(seg->segments, 2u);
  EXPECT_EQ(seg->frames_left_out, 0u);
  EXPECT_EQ(one->segments, 1u);
  EXPECT_EQ(one->frames_left_out, 20u);
  EXPECT_GT(seg->points, one->points + one->points / 2);
  double before_ss = 0, seg_ss = 0, one_ss = 0;
  for (std::size_t r = 0; r < truth.rigs.size(); ++r) {
    const double before = relativeDepthErrorRms(truth.rigs[r], input[r].rig);
    const double e_seg = relativeDepthErrorRms(truth.rigs[r], seg->rigs[r].rig);
    const double e_one = relativeDepthErrorRms(truth.rigs[r], one->rigs[r].rig);
    std::printf("  rig %zu: relative depth error rms %.5f -> %.5f (one chain %.5f)\n", r, before,
                e_seg, e_one);
    before_ss += before * before;
    seg_ss += e_seg * e_seg;
    one_ss += e_one * e_one;
  }
  EXPECT_LT(3 * std::sqrt(seg_ss), std::sqrt(before_ss));
  EXPECT_LT(std::sqrt(seg_ss), std::sqrt(one_ss) * 1.05);  // more data, not worse
  // The second segment's poses are relative to its first frame (frame 20).
  const Eigen::Isometry3d T_true = drive.T_W_V[20].inverse() * drive.T_W_V.back();
  EXPECT_LT((seg->T_W_B.back().translation() - T_true.translation()).norm(), 0.01);
}

TEST(SurveyCalibration, OneFrameIsRefused) {
  const sim::VehicleRig truth = trueVehicle();
  std::mt19937_64 rng(7);
  const Drive drive = forwardDrive(1, 0.0);
  const auto tracks = observe(truth, drive, tunnelPoints(800, rng), 0.1, rng);
  // observe() keeps tracks of 3+ frames: none with one frame. Add single-frame tracks by hand.
  std::vector<SurveyTrack> single;
  for (const Eigen::Vector3d& X : tunnelPoints(800, rng)) {
    const Eigen::Vector3d p_L = truth.T_V_L[0].inverse() * X;
    if (p_L.z() < 1) continue;
    const Eigen::Vector2d uL = truth.rigs[0].left.project(p_L);
    const Eigen::Vector2d uR = truth.rigs[0].right.project(truth.rigs[0].T_L_R.inverse() * p_L);
    single.push_back({0, {{0, uL, uR}}});
  }
  EXPECT_TRUE(tracks.empty());
  auto res = calibrateSurveyRigs(perturbed(truth, 1), single);
  ASSERT_FALSE(res.isOk());
  EXPECT_EQ(res.status().code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(res.status().field(), "frames");
}

TEST(SurveyCalibration, PureRotationIsRefused) {
  const sim::VehicleRig truth = trueVehicle();
  std::mt19937_64 rng(8);
  Drive drive;
  for (int f = 0; f < 30; ++f) {
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.linear() =
        Eigen::AngleAxisd(10.0 * kPi / 180 * std::sin(f / 29.0 * 2 * kPi), Eigen::Vector3d::UnitZ())
            .toRotationMatrix();
    drive.T_W_V.push_back(T);
  }
  const auto tracks = observe(truth, drive, tunnelPoints(2000, rng), 0.1, rng);
  ASSERT_GT(tracks.size(), 100u);
  auto res = calibrateSurveyRigs(perturbed(truth, 1), tracks);
  ASSERT_FALSE(res.isOk());
  EXPECT_EQ(res.status().code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(res.status().field(), "frames");
  EXPECT_NE(res.status().message().find("travelled"), std::string::npos) << res.status().message();
}

TEST(SurveyCalibration, BadInputNamesTheField) {
  const sim::VehicleRig truth = trueVehicle();
  std::vector<SurveyTrack> tracks(1);
  tracks[0].rig = 5;
  SurveyObservation ob;
  ob.left_px = ob.right_px = Eigen::Vector2d(1, 1);
  tracks[0].observations.push_back(ob);
  auto res = calibrateSurveyRigs(bodyRigs(truth), tracks);
  ASSERT_FALSE(res.isOk());
  EXPECT_EQ(res.status().field(), "tracks[0]");
  SurveyCalibrationOptions o;
  o.pixel_sigma_px = 0;
  res = calibrateSurveyRigs(bodyRigs(truth), {}, o);
  ASSERT_FALSE(res.isOk());
  EXPECT_EQ(res.status().field(), "options.pixel_sigma_px");
}

// ---- Left-right patch refinement on a rendered plane (exact answer) --------------------------

// A plane n . X = c (in the first camera's frame), its texture a sum of sinusoids of the
// plane's own coordinates (wavelengths 4-12 cm: 10-30 px at 2 m fronto-parallel, 5-15 px across
// a wall at 60 degrees), seen by pinhole cameras (f, cx, cy) translated by `origin` (no
// rotation); each pixel the mean of 4 x 4 sub-pixel rays (the sensor's area), then blurred as
// the front end blurs (sigma 1 px).
struct TexturedPlane {
  double f = 500, cx = 160, cy = 120;
  Eigen::Vector3d n, e1, e2;
  double c = 0;
  std::vector<std::array<double, 3>> waves;  // kx, ky, phase

  TexturedPlane(const Eigen::Vector3d& normal, double c_m) : n(normal.normalized()), c(c_m) {
    e1 = n.unitOrthogonal();
    e2 = n.cross(e1);
    std::mt19937_64 rng(7);
    std::uniform_real_distribution<double> ang(0, 2 * kPi), wl(0.04, 0.12), ph(0, 2 * kPi);
    for (int i = 0; i < 24; ++i) {
      const double a = ang(rng), k = 2 * kPi / wl(rng);
      waves.push_back({k * std::cos(a), k * std::sin(a), ph(rng)});
    }
  }
  // The plane point on the ray of pixel (x, y) of the camera at `origin`.
  Eigen::Vector3d hit(double x, double y, const Eigen::Vector3d& origin) const {
    const Eigen::Vector3d r((x - cx) / f, (y - cy) / f, 1.0);
    return origin + (c - n.dot(origin)) / n.dot(r) * r;
  }
  Eigen::Vector2d project(const Eigen::Vector3d& X, const Eigen::Vector3d& origin) const {
    const Eigen::Vector3d p = X - origin;
    return {f * p.x() / p.z() + cx, f * p.y() / p.z() + cy};
  }
  double texture(const Eigen::Vector3d& X) const {
    const double u = X.dot(e1), v = X.dot(e2);
    double t = 0;
    for (const auto& w : waves) t += std::sin(w[0] * u + w[1] * v + w[2]);
    return 128 + 12 * t;
  }
  // s x s sub-pixel rays per pixel.
  cv::Mat render(const Eigen::Vector3d& origin, int s = 4) const {
    cv::Mat img(240, 320, CV_32FC1);
    const double step = 1.0 / s, first = -0.5 + 0.5 * step;
    for (int y = 0; y < img.rows; ++y)
      for (int x = 0; x < img.cols; ++x) {
        double sum = 0;
        for (int sy = 0; sy < s; ++sy)
          for (int sx = 0; sx < s; ++sx)
            sum += texture(hit(x + first + step * sx, y + first + step * sy, origin));
        img.at<float>(y, x) = static_cast<float>(sum / (s * s));
      }
    cv::GaussianBlur(img, img, cv::Size(0, 0), 1.0);
    return img;
  }
};

// A rectified pair (baseline b along x) looking at the plane.
struct PlanePair {
  cv::Mat left, right;  // CV_32FC1
  double f = 500, cx = 160, cy = 120, b = 0.3;
  Eigen::Vector3d n;
  double c = 0;
  double trueDisparity(double x, double y) const {
    const TexturedPlane geometry(n, c);
    const Eigen::Vector3d X = geometry.hit(x, y, Eigen::Vector3d::Zero());
    return x - (f * (X.x() - b) / X.z() + cx);
  }
};

PlanePair renderPlane(const Eigen::Vector3d& normal, double c) {
  const TexturedPlane plane(normal, c);
  PlanePair p;
  p.n = plane.n;
  p.c = c;
  p.left = plane.render(Eigen::Vector3d::Zero());
  p.right = plane.render(Eigen::Vector3d(p.b, 0, 0));
  return p;
}

struct MatchErrors {
  double mean = 0, rms = 0, max_abs = 0;
  double mean_slope_x = 0, mean_slope_y = 0;
  int n = 0;
  std::vector<double> disparity;
};

// Every 8th pixel of the image's inner part, started 0.4 / 0.3 px off the true right point.
MatchErrors matchPlane(const PlanePair& p, LeftRightModel model) {
  LeftRightRefineOptions o;
  o.model = model;
  MatchErrors e;
  for (int y = 40; y <= 200; y += 8)
    for (int x = 100; x <= 280; x += 8) {
      const double d = p.trueDisparity(x, y);
      const auto m = matchLeftRight(p.left, p.right, Eigen::Vector2d(x, y),
                                    Eigen::Vector2d(x - d + 0.4, y + 0.3), o);
      if (!m) {
        e.disparity.push_back(std::numeric_limits<double>::quiet_NaN());
        continue;
      }
      const double err = m->disparity_px - d;
      e.mean += err;
      e.rms += err * err;
      e.max_abs = std::max(e.max_abs, std::abs(err));
      e.mean_slope_x += m->slope_x;
      e.mean_slope_y += m->slope_y;
      e.disparity.push_back(m->disparity_px);
      ++e.n;
    }
  if (e.n > 0) {
    e.mean /= e.n;
    e.rms = std::sqrt(e.rms / e.n);
    e.mean_slope_x /= e.n;
    e.mean_slope_y /= e.n;
  }
  return e;
}

// A wall seen at a grazing angle: normal 60 degrees from the optical axis, which meets it at
// 2 m; its disparity gradient b_m n_x / c is -0.26 px per px (the right image 26 % wider).
// The translation-only error is per feature (the patch's gradient-energy centroid off its
// centre, either sign: measured mean +0.003 px, rms 0.41 px), the affine one 0.016 px rms.
TEST(SurveyLeftRight, AffineRemovesTheForeshorteningErrorOfASlantedWall) {
  const double t = 60 * kPi / 180;
  const PlanePair p = renderPlane(Eigen::Vector3d(std::sin(t), 0, -std::cos(t)), -2 * std::cos(t));
  const double a = p.b * p.n.x() / p.c;  // dd/dx
  const MatchErrors tr = matchPlane(p, LeftRightModel::kTranslation);
  const MatchErrors af = matchPlane(p, LeftRightModel::kAffine);
  std::printf(
      "slanted wall dd/dx %.3f: translation n %d mean %+.4f rms %.4f max %.4f; affine n %d "
      "mean %+.4f rms %.4f max %.4f, slope %.4f\n",
      a, tr.n, tr.mean, tr.rms, tr.max_abs, af.n, af.mean, af.rms, af.max_abs, af.mean_slope_x);
  ASSERT_GT(af.n, 400);
  ASSERT_GT(tr.n, 300);
  EXPECT_LT(std::abs(af.mean), 0.02);
  EXPECT_LT(af.rms, 0.02);
  EXPECT_GT(tr.rms, 3 * af.rms);
  // The warp's slope is the disparity gradient: x_R = x - d, so 1 + s_x = 1 - dd/dx.
  EXPECT_NEAR(af.mean_slope_x, -a, 0.01);
}

// A floor ahead, its normal 60 degrees from the optical axis, which meets it at 2.5 m: the
// disparity grows down the image (dd/dy = 0.21).
TEST(SurveyLeftRight, AffineRemovesTheShearErrorOfAFloor) {
  const double t = 60 * kPi / 180;
  const PlanePair p = renderPlane(Eigen::Vector3d(0, std::sin(t), std::cos(t)), 2.5 * std::cos(t));
  const MatchErrors tr = matchPlane(p, LeftRightModel::kTranslation);
  const MatchErrors af = matchPlane(p, LeftRightModel::kAffine);
  const double b = p.b * p.n.y() / p.c;
  std::printf(
      "floor dd/dy %.3f: translation n %d mean %+.4f rms %.4f max %.4f; affine n %d "
      "mean %+.4f rms %.4f max %.4f, slope %.4f\n",
      b, tr.n, tr.mean, tr.rms, tr.max_abs, af.n, af.mean, af.rms, af.max_abs, af.mean_slope_y);
  ASSERT_GT(af.n, 300);
  EXPECT_LT(std::abs(af.mean), 0.02);
  EXPECT_LT(af.rms, 0.02);
  EXPECT_GT(tr.rms, 3 * af.rms);
  EXPECT_NEAR(af.mean_slope_y, -b, 0.01);
}

// Fronto-parallel: nothing to model; both give the same disparity, both exact.
TEST(SurveyLeftRight, FrontoParallelPlaneGivesTheSameAsTranslation) {
  const PlanePair p = renderPlane(Eigen::Vector3d(0, 0, 1), 2.0);
  const MatchErrors tr = matchPlane(p, LeftRightModel::kTranslation);
  const MatchErrors af = matchPlane(p, LeftRightModel::kAffine);
  std::printf(
      "fronto-parallel: translation n %d mean %+.4f rms %.4f; affine n %d mean %+.4f "
      "rms %.4f\n",
      tr.n, tr.mean, tr.rms, af.n, af.mean, af.rms);
  ASSERT_EQ(tr.disparity.size(), af.disparity.size());
  ASSERT_GT(af.n, 400);
  EXPECT_EQ(tr.n, af.n);
  double max_diff = 0;
  for (std::size_t i = 0; i < tr.disparity.size(); ++i)
    if (std::isfinite(tr.disparity[i]) && std::isfinite(af.disparity[i]))
      max_diff = std::max(max_diff, std::abs(tr.disparity[i] - af.disparity[i]));
  EXPECT_LT(max_diff, 0.01);
  EXPECT_LT(tr.rms, 0.01);
  EXPECT_LT(af.rms, 0.01);
}

// The right-to-left check on the affine model passes the slanted wall's matches that the
// translation model's check refuses at the front end's 0.08 px.
TEST(SurveyLeftRight, AffineCheckKeepsTheSlantedWall) {
  const double t = 60 * kPi / 180;
  const PlanePair p = renderPlane(Eigen::Vector3d(std::sin(t), 0, -std::cos(t)), -2 * std::cos(t));
  int pass_tr = 0, pass_af = 0, n = 0;
  for (int y = 40; y <= 200; y += 8)
    for (int x = 100; x <= 280; x += 8) {
      const double d = p.trueDisparity(x, y);
      for (LeftRightModel model : {LeftRightModel::kTranslation, LeftRightModel::kAffine}) {
        LeftRightRefineOptions o;
        o.model = model;
        const auto m =
            matchLeftRight(p.left, p.right, Eigen::Vector2d(x, y), Eigen::Vector2d(x - d, y), o);
        if (m && m->left_right_px <= 0.08) ++(model == LeftRightModel::kAffine ? pass_af : pass_tr);
      }
      ++n;
    }
  std::printf("slanted wall, right-to-left check 0.08 px: translation %d, affine %d of %d\n",
              pass_tr, pass_af, n);
  EXPECT_GT(pass_af, 0.95 * n);
  EXPECT_GT(pass_af, pass_tr);
}

// ---- Frame-to-frame tracks on a looming wall (exact answer) ----------------------------------

// A camera driving towards a wall (normal 45 degrees from the optical axis, met at 2 m on the
// axis) by 6 cm a frame (0.4 m/s at 7 frames/s), 8 frames: every patch grows by 3-4 % a frame and
// shears. Each point of a grid is tracked as the front end tracks: pyramidal Lucas-Kanade frame
// to frame on 8-bit images (window 31, 4 levels; measured: rms 1.1 px after 7 frames, up to 3
// px) and, for kAnchorAffine, each position refined against the frame-0 patch by
// refineAffinePatch (0.04 px rms: the perspective part of the wall over 15 x 15 px). The truth
// is the frame-0 ray's wall point projected into each frame.
struct TrackErrors {
  double rms = 0, mean_along = 0, max_abs = 0;
  int n = 0;
};

std::array<TrackErrors, 2> trackLoomingWall() {
  const double t = 45 * kPi / 180;
  const TexturedPlane wall(Eigen::Vector3d(std::sin(t), 0, -std::cos(t)), -2 * std::cos(t));
  constexpr int kFrames = 8;
  std::vector<cv::Mat> f32, u8;
  std::vector<Eigen::Vector3d> origin;
  for (int k = 0; k < kFrames; ++k) {
    origin.emplace_back(0, 0, 0.06 * k);
    f32.push_back(wall.render(origin.back(), 2));
    cv::Mat b;
    f32.back().convertTo(b, CV_8U);
    u8.push_back(b);
  }
  std::vector<cv::Point2f> p0;
  for (int y = 60; y <= 180; y += 12)
    for (int x = 90; x <= 230; x += 14)
      p0.emplace_back(static_cast<float>(x), static_cast<float>(y));
  std::array<TrackErrors, 2> out;  // [0] translation, [1] anchor affine
  for (int model = 0; model < 2; ++model) {
    std::vector<cv::Point2f> pts = p0;
    std::vector<Eigen::Matrix2d> A(p0.size(), Eigen::Matrix2d::Identity());
    std::vector<bool> alive(p0.size(), true);
    for (int k = 1; k < kFrames; ++k) {
      std::vector<cv::Point2f> next;
      std::vector<unsigned char> st;
      std::vector<float> err;
      cv::calcOpticalFlowPyrLK(u8[static_cast<std::size_t>(k - 1)], u8[static_cast<std::size_t>(k)],
                               pts, next, st, err, cv::Size(31, 31), 4);
      for (std::size_t i = 0; i < pts.size(); ++i) {
        if (!st[i]) alive[i] = false;
        if (!alive[i]) continue;
        if (model == 1) {
          const auto a = refineAffinePatch(f32[0], f32[static_cast<std::size_t>(k)],
                                           Eigen::Vector2d(p0[i].x, p0[i].y),
                                           Eigen::Vector2d(next[i].x, next[i].y), A[i]);
          if (!a) {
            alive[i] = false;
            continue;
          }
          A[i] = a->A;
          next[i] =
              cv::Point2f(static_cast<float>(a->dst_px.x()), static_cast<float>(a->dst_px.y()));
        }
        pts[i] = next[i];
      }
    }
    TrackErrors& e = out[static_cast<std::size_t>(model)];
    for (std::size_t i = 0; i < p0.size(); ++i) {
      if (!alive[i]) continue;
      const Eigen::Vector3d X = wall.hit(p0[i].x, p0[i].y, origin[0]);
      const Eigen::Vector2d u = wall.project(X, origin[kFrames - 1]);
      const Eigen::Vector2d flow = u - Eigen::Vector2d(p0[i].x, p0[i].y);
      const Eigen::Vector2d d = Eigen::Vector2d(pts[i].x, pts[i].y) - u;
      e.rms += d.squaredNorm();
      e.mean_along += flow.norm() > 1e-9 ? d.dot(flow.normalized()) : 0.0;
      e.max_abs = std::max(e.max_abs, d.norm());
      ++e.n;
    }
    if (e.n > 0) {
      e.rms = std::sqrt(e.rms / e.n);
      e.mean_along /= e.n;
    }
  }
  return out;
}

TEST(SurveyTemporal, AnchorAffineTracksALoomingWallWithoutDrift) {
  const std::array<TrackErrors, 2> e = trackLoomingWall();
  std::printf(
      "looming wall, 7 frames: translation n %d rms %.4f px (mean along the flow %+.4f, max "
      "%.3f); anchor affine n %d rms %.4f (%+.4f, max %.3f)\n",
      e[0].n, e[0].rms, e[0].mean_along, e[0].max_abs, e[1].n, e[1].rms, e[1].mean_along,
      e[1].max_abs);
  ASSERT_GT(e[0].n, 100);
  ASSERT_GT(e[1].n, 100);
  // What is left is the perspective part of a 45-degree wall over 15 x 15 px (not affine).
  EXPECT_LT(e[1].rms, 0.05);
  EXPECT_LT(std::abs(e[1].mean_along), 0.01);
  EXPECT_LT(e[1].max_abs, 0.2);
  EXPECT_GT(e[0].rms, 10 * e[1].rms);
}

// The warp itself: a patch scaled by 1.2 and sheared comes back with that A and the exact centre.
TEST(SurveyTemporal, AffinePatchRecoversAKnownWarp) {
  const TexturedPlane plane(Eigen::Vector3d(0, 0, 1), 2.0);
  const cv::Mat src = plane.render(Eigen::Vector3d::Zero());
  // dst(x) = src(c0 + A^-1 (x - c1)): the src patch at c0 lands at c1 warped by A.
  Eigen::Matrix2d A;
  A << 1.2, 0.05, -0.03, 1.15;
  const Eigen::Vector2d c0(150.3, 118.6), c1(162.8, 111.1);
  const Eigen::Matrix2d Ai = A.inverse();
  cv::Mat mapx(src.size(), CV_32FC1), mapy(src.size(), CV_32FC1);
  for (int y = 0; y < src.rows; ++y)
    for (int x = 0; x < src.cols; ++x) {
      const Eigen::Vector2d q = c0 + Ai * (Eigen::Vector2d(x, y) - c1);
      mapx.at<float>(y, x) = static_cast<float>(q.x());
      mapy.at<float>(y, x) = static_cast<float>(q.y());
    }
  cv::Mat dst;
  cv::remap(src, dst, mapx, mapy, cv::INTER_CUBIC, cv::BORDER_REPLICATE);
  dst = 0.8 * dst + 10.0;  // another exposure
  const auto a = refineAffinePatch(src, dst, c0, c1 + Eigen::Vector2d(0.8, -0.6));
  ASSERT_TRUE(a.has_value());
  std::printf("known warp: centre error %.4f px, A error %.4f, gain %.4f\n",
              (a->dst_px - c1).norm(), (a->A - A).cwiseAbs().maxCoeff(), a->gain);
  EXPECT_LT((a->dst_px - c1).norm(), 0.02);
  EXPECT_LT((a->A - A).cwiseAbs().maxCoeff(), 0.01);
  EXPECT_NEAR(a->gain, 1 / 0.8, 0.04);  // the magnified texture loses a little contrast
  // Too far from the guess, or beyond the deformation bound: refused.
  AffinePatchOptions tight;
  tight.max_deformation = 0.1;
  EXPECT_FALSE(refineAffinePatch(src, dst, c0, c1, Eigen::Matrix2d::Identity(), tight));
  EXPECT_FALSE(refineAffinePatch(src, src, Eigen::Vector2d(3, 3), Eigen::Vector2d(3, 3)));
}

TEST(SurveyLeftRight, BadOptionsNameTheField) {
  SurveyTrackOptions o;
  o.left_right.radius_px = 1;
  EXPECT_EQ(o.validate().field(), "options.left_right.radius_px");
  o = SurveyTrackOptions{};
  o.left_right.max_slope = 1.5;
  EXPECT_EQ(o.validate().field(), "options.left_right.max_slope");
  o = SurveyTrackOptions{};
  o.max_left_right_sigma_px = -1;
  EXPECT_EQ(o.validate().field(), "options.max_left_right_sigma_px");
  o = SurveyTrackOptions{};
  o.temporal.max_deformation = 1.0;
  EXPECT_EQ(o.validate().field(), "options.temporal.max_deformation");
  o = SurveyTrackOptions{};
  o.max_temporal_shift_px = 0;
  EXPECT_EQ(o.validate().field(), "options.max_temporal_shift_px");
  // Wrong image type: refused, not a crash.
  const cv::Mat u8(64, 64, CV_8UC1, cv::Scalar(0));
  EXPECT_FALSE(matchLeftRight(u8, u8, Eigen::Vector2d(32, 32), Eigen::Vector2d(30, 32)));
}

}  // namespace
}  // namespace adit::tracking
