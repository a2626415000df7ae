// Issue 5 integration test: a short simulated tunnel segment (10 m of scene "tunnel", the
// two-rig vehicle of 002_520b8a1c6b683a35.txt at 0.5 m/s and 7 frames/s, simulator-default
// image noise and calibration error) tracked by the stereo visual odometry from the rendered
// images alone. The tracker gets the perturbed ("calibrated") rigs and the start pose; the true
// poses are used only for scoring. The final position must be within 0.2 m of the truth.
//
// Images are rendered in-process at 640x512 (the simulator's 40 degree hfov) so the test stays
// well under a minute on one core.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <map>
#include <random>

#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/sources/sim/renderer.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "adit/tracking/sources/sim/vehicle.hpp"
#include "adit/tracking/visual_odometry.hpp"

namespace adit::tracking {
namespace {

constexpr double kSegmentLength_m = 10.0;
constexpr double kMaxFinalError_m = 0.2;
// 002's fastest run (run 3, 0.5 m/s at 7 frames/s): 140 frame sets for 10 m keep the test short.
constexpr double kSpeed_m_per_s = 0.5;

struct SegmentResult {
  std::size_t frames = 0, switches = 0;
  double true_distance_m = 0;
  double max_error_m = 0;
  DriftStatistics drift;
  std::size_t keyframes = 0;
};

// Renders the vehicle's two rigs along the tunnel route and tracks them, `length_m` of travel.
// With out_and_back, the route is cut to length_m / 2 and driven out and reversed back (the
// cameras keep facing out, 002 Sect. V-C).
SegmentResult runTunnelSegment(double length_m,
                               const std::function<void(VisualOdometryConfig&)>& tweak,
                               bool verbose, bool out_and_back = false,
                               const char* scene_name = "tunnel",
                               double speed_m_per_s = kSpeed_m_per_s, bool cut_route = true) {
  SegmentResult res;
  auto named = sim::makeNamedScene(scene_name, ADIT_SHARED_DATA_DIR);
  EXPECT_TRUE(named.isOk()) << named.status().toString();
  if (!named) return res;
  auto scene = sim::Scene::create(named->description);
  EXPECT_TRUE(scene.isOk()) << scene.status().toString();
  if (!scene) return res;
  sim::RenderConfig render = named->render;  // the scene's default noise and lighting
  render.want_depth = false;
  const sim::Renderer renderer(*scene, render);

  sim::VehicleRigConfig vehicle_config;
  vehicle_config.width_px = 640;
  vehicle_config.height_px = 512;                    // same 40 degree hfov as the default 1280x1024
  if (verbose && std::getenv("ADIT_VO_FULL_RES")) {  // the simulator's default size
    vehicle_config.width_px = 1280;
    vehicle_config.height_px = 1024;
  }
  const sim::VehicleRig vehicle = sim::makeVehicleRig(vehicle_config);
  sim::MotionConfig motion;  // 7 frames/s
  motion.speed_m_per_s = speed_m_per_s;
  motion.reverse_back = out_and_back;
  std::vector<Eigen::Vector3d> route = named->route_W;
  if (out_and_back && cut_route) {
    double along = 0;
    for (std::size_t i = 1; i < route.size(); ++i) {
      along += (route[i] - route[i - 1]).norm();
      if (along > 0.5 * length_m) {
        route.resize(i + 1);
        break;
      }
    }
  }
  auto trajectory = sim::makeOutAndBack(route, motion);
  EXPECT_TRUE(trajectory.isOk()) << trajectory.status().toString();
  if (!trajectory) return res;

  // The "calibrated" rigs the tracker gets: the truth perturbed by the simulator's default
  // calibration error (sim::CalibrationErrorConfig).
  std::mt19937_64 rng(5);
  VisualOdometryConfig config;
  for (std::size_t r = 0; r < vehicle.rigs.size(); ++r) {
    config.rigs.push_back(
        {sim::perturbRig(vehicle.rigs[r], sim::CalibrationErrorConfig{}, rng), vehicle.T_V_L[r]});
  }
  config.T_W_B_start = trajectory->T_W_V.front();  // the survey origin
  config.stereo.max_disparity_px = 127;
  config.stereo.fill_holes = false;
  // Dense disparity serves fusion and starts the features' own sub-pixel refinement
  // (features.hpp), so the cheap variant: no dense refinement, no LR check.
  config.stereo.subpixel_refine_iterations = 0;
  config.stereo.left_right_check = false;
  if (tweak) tweak(config);

  mapping::VolumeConfig volume_config;
  volume_config.voxel_size_m = 0.0625;  // 002 Sect. III
  volume_config.truncation_m = 0.25;
  mapping::TsdfVolume volume(volume_config);
  mapping::KeyframeStore keyframes;
  LocalTrackingMap map(&volume, &keyframes, config.max_depth_m);
  auto vo = VisualOdometry::create(config, &map);
  EXPECT_TRUE(vo.isOk()) << vo.status().toString();
  if (!vo) return res;

  for (std::size_t k = 0; k < trajectory->T_W_V.size() && res.true_distance_m < length_m; ++k) {
    const Eigen::Isometry3d& T_W_V = trajectory->T_W_V[k];
    if (k > 0) {
      res.true_distance_m += (T_W_V.translation() - trajectory->T_W_V[k - 1].translation()).norm();
    }
    StereoFrameSet set;
    set.stamp_ns = trajectory->stamp_ns[k];
    for (std::size_t r = 0; r < vehicle.rigs.size(); ++r) {
      auto images = renderer.renderStereo(vehicle.rigs[r], T_W_V * vehicle.T_V_L[r], 1000 * k + r);
      EXPECT_TRUE(images.isOk()) << images.status().toString();
      if (!images) return res;
      set.left.push_back(images->first.image);
      set.right.push_back(images->second.image);
    }
    auto tracked = (*vo)->process(set);
    EXPECT_TRUE(tracked.isOk()) << tracked.status().toString();
    if (!tracked) return res;
    (*vo)->setGroundTruth(T_W_V);  // scoring only
    ++res.frames;
    if (tracked->reference_switched) ++res.switches;
    const double err = (tracked->T_W_B.translation() - T_W_V.translation()).norm();
    res.max_error_m = std::max(res.max_error_m, err);
    if (verbose) {
      std::printf(
          "frame %3zu %-11s view %3u ref %3u%s det %3zu pred %3zu corr %3zu matched %3zu inl %3zu "
          "ratio "
          "%.2f win %4.1f err %.3f sigma %.3f\n",
          k, trackingStateName(tracked->state), tracked->view, tracked->reference,
          tracked->reference_switched ? "*" : " ", tracked->features_detected,
          tracked->features_predicted, tracked->features_correlated, tracked->features_matched,
          tracked->inliers, tracked->inlier_ratio, tracked->mean_search_window_px, err,
          std::sqrt(tracked->covariance.topLeftCorner<3, 3>().trace()));
      static std::map<mapping::ViewId, std::pair<Eigen::Isometry3d, Eigen::Isometry3d>> poses;
      if (tracked->view != mapping::kNoView) poses[tracked->view] = {T_W_V, tracked->T_W_B};
      if (tracked->state == TrackingState::kTracked && poses.count(tracked->reference)) {
        const auto& [ref_true, ref_est] = poses[tracked->reference];
        const Eigen::Isometry3d rel_true = ref_true.inverse() * T_W_V;
        const Eigen::Isometry3d rel_est = ref_est.inverse() * tracked->T_W_B;
        const Eigen::Vector3d dt = rel_est.translation() - rel_true.translation();
        const double dr =
            Eigen::AngleAxisd(rel_true.linear().transpose() * rel_est.linear()).angle();
        std::printf("   rel |t| %.3f err %+.4f %+.4f %+.4f rot err %.3f deg\n",
                    rel_true.translation().norm(), dt.x(), dt.y(), dt.z(), dr * 180 / M_PI);
      }
      if (k > 0) {
        const Eigen::Vector3d e_V = T_W_V.inverse() * tracked->T_W_B.translation();
        const Eigen::Isometry3d true_step = trajectory->T_W_V[k - 1].inverse() * T_W_V;
        const double yaw_deg = Eigen::AngleAxisd(true_step.linear()).angle() * 180.0 / M_PI;
        std::printf("   err_V %+.3f %+.3f %+.3f true step %.3f m %.2f deg\n", e_V.x(), e_V.y(),
                    e_V.z(), true_step.translation().norm(), yaw_deg);
      }
    }
  }
  res.drift = (*vo)->drift();
  res.keyframes = keyframes.size();
  return res;
}

TEST(TunnelVo, TenMetresOfTunnelTrackedFromImagesEndWithinTwentyCentimetres) {
  const SegmentResult r = runTunnelSegment(kSegmentLength_m, {}, false);
  const DriftStatistics& d = r.drift;
  ASSERT_TRUE(d.position_error_m.has_value());
  std::printf("tunnel_vo frames: %zu\n", r.frames);
  std::printf("tunnel_vo distance_true_m: %.3f\n", r.true_distance_m);
  std::printf("tunnel_vo distance_estimated_m: %.3f\n", d.distance_m);
  std::printf("tunnel_vo final_error_m: %.4f\n", *d.position_error_m);
  std::printf("tunnel_vo max_error_m: %.4f\n", r.max_error_m);
  std::printf("tunnel_vo drift_pct: %.3f\n", d.error_pct_of_distance.value_or(-1));
  std::printf("tunnel_vo predicted_sigma_m: %.4f\n", d.sigma_position_m);
  std::printf("tunnel_vo sigma_heading_deg: %.4f\n", d.sigma_heading_deg);
  std::printf("tunnel_vo reference_switches: %zu\n", d.reference_switches);
  std::printf("tunnel_vo mean_inlier_ratio: %.3f\n", d.mean_inlier_ratio);
  std::printf("tunnel_vo tracked: %zu lost: %zu keyframes: %zu\n", d.tracked, d.lost, r.keyframes);

  EXPECT_GE(r.true_distance_m, kSegmentLength_m);
  EXPECT_EQ(d.frames, r.frames);
  EXPECT_EQ(d.lost, 0u);
  EXPECT_EQ(r.keyframes, r.frames);  // every tracked frame is a view of the map
  EXPECT_LT(*d.position_error_m, kMaxFinalError_m);
  EXPECT_EQ(d.reference_switches, r.switches);
  EXPECT_GE(d.mean_inlier_ratio, 0.7);
  // Frames register to older views, not each to its predecessor (002 Sect. IV-A).
  EXPECT_GT(d.reference_switches, 0u);
  EXPECT_LT(d.reference_switches, r.frames / 2);
}

// Development aid (not run by CTest): ADIT_VO_METRES metres with per-frame output.
// ADIT_VO_SCENE (e.g. "edgar"): that scene's whole route out and back at 0.4 m/s, as the server
// runs it (issue 5); ADIT_VO_SMOOTH_STEPS: FeatureOptions::smooth_depth_steps (0 = off);
// ADIT_VO_FULL_RES: 1280x1024 images (and 256 disparities) instead of 640x512.
TEST(TunnelVoExperiment, DISABLED_Verbose) {
  const char* m = std::getenv("ADIT_VO_METRES");
  const char* scene = std::getenv("ADIT_VO_SCENE");
  const bool named_route = scene != nullptr;
  const auto tweak = [](VisualOdometryConfig& c) {
    if (const char* v = std::getenv("ADIT_VO_SMOOTH_STEPS")) {
      c.features.smooth_depth_steps = std::atoi(v);
    }
    if (std::getenv("ADIT_VO_FULL_RES")) c.stereo.max_disparity_px = 255;  // 1280 px: 2.1 m
  };
  const SegmentResult r = runTunnelSegment(
      m ? std::atof(m) : 3.0, tweak, true, named_route || std::getenv("ADIT_VO_OUT_AND_BACK"),
      named_route ? scene : "tunnel", named_route ? 0.4 : kSpeed_m_per_s, !named_route);
  std::printf("final %.4f m, drift %.3f %%, sigma %.4f m, switches %zu, ratio %.3f\n",
              r.drift.position_error_m.value_or(-1), r.drift.error_pct_of_distance.value_or(-1),
              r.drift.sigma_position_m, r.drift.reference_switches, r.drift.mean_inlier_ratio);
}
}  // namespace
}  // namespace adit::tracking
