// tunnel_drift: simulated survey runs through the Edgar mine (002_520b8a1c6b683a35.txt Sect. V:
// two stereo rigs on a mine vehicle, about 7 frames/s, runs at 0.3, 0.4 and 0.5 m/s driven out
// and back), tracked by adit's stereo visual odometry from the rendered images alone
// (bench/run tunnel_drift).
//
// Per run: the simulator writes a dataset (cached under --cache, keyed by its configuration)
// with its default image noise and calibration error (the tracker gets the perturbed
// "calibrated" rigs of the manifest); the run is read back through the survey source and
// tracked; ground truth is used only for the start pose (a survey starts on a known point) and
// for scoring. Figures per run:
//   drift_pct               final position error / true distance travelled * 100 (002: 8, 4, 7 %)
//   predicted_sigma_m       the tracker's accumulated 1-sigma position (002 Eq. 7) at the end,
//   actual_error_m          against the true final position error; sigma_factor =
//                           max(pred / actual, actual / pred) (target: within a factor 2)
//   map_rms_m               the tracker's fused map (its volume, meshed) vs the ground-truth mesh
//                           after ICP registration (registration.hpp, 002 Sect. V-A); also
//                           map_rms_unregistered_m
//   map_completion_5cm      share of the ground-truth surface the rigs saw (true poses, scene ray
//                           casting) that lies within 5 cm of the registered fused map
//   outbound_return_offset_m  outbound model vs return model (each fused here from the tracked
//                           frames' depth), return registered to outbound by ICP: mean
//                           displacement of the return model (002 Fig. 7: about 0.25 m)
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <map>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "adit/mapping/compare.hpp"
#include "adit/mapping/integrators.hpp"
#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/mesh_io.hpp"
#include "adit/mapping/mesher.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/features.hpp"
#include "adit/tracking/map_evaluation.hpp"
#include "adit/tracking/registration.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "adit/tracking/sources/survey.hpp"
#include "adit/tracking/visual_odometry.hpp"
#include "report.hpp"

namespace {

namespace fs = std::filesystem;
using namespace adit;
using namespace adit::tracking;
using Clock = std::chrono::steady_clock;
using bench::seconds;

struct Options {
  fs::path data = "/work/shared/data";
  fs::path cache;
  fs::path keep;
  std::string scene = "edgar";
  std::vector<double> speeds = {0.3, 0.4, 0.5};
  std::int64_t frames = -1;  // time steps; -1 = the whole out-and-back
  double length_m = 0;       // > 0: stop once this far (true path) -- outbound only if short
  // The vehicle turns round after this much of the scene's route (sim route_length_m): 25 m
  // out and 25 m back = the 50 m per run, with a return leg; <= 0 = the whole route.
  double route_m = 25;
  int width = 1280, height = 1024;
  double fps = 7.0;
  std::uint64_t seed = 1;
  int progress_every = 20;        // a progress line every N frame sets
  int downsample = -1;            // dense disparity resolution divisor; < 0 = the tracker's default
  double max_fused_sigma_m = -1;  // < 0: the tracker's default
  // --dump K DIR: frame set K's rectified left images, disparity and features per rig as PNGs.
  std::int64_t dump_frame = -1;
  fs::path dump_dir;
};

// What the tracker saw in one frame set, as images (--dump): per rig the rectified left image
// with the detected features drawn, and the disparity (measured pixels, brighter = nearer).
void dumpFrameSet(const StereoFrameSet& set, const VisualOdometryConfig& config,
                  const fs::path& dir, std::size_t k) {
  std::error_code ec;
  fs::create_directories(dir, ec);
  for (std::size_t r = 0; r < config.rigs.size(); ++r) {
    auto rect = StereoRectifier::create(config.rigs[r].rig);
    if (!rect) return;
    cv::Mat left, right;
    if (!rect->rectify(set.left[r], set.right[r], &left, &right)) return;
    auto stereo = stereoOptionsForDepthRange(config.stereo, rect->geometry(), config.min_depth_m,
                                             config.max_depth_m);
    if (!stereo) return;
    auto disparity = computeDisparity(left, right, *stereo);
    if (!disparity) return;
    FeatureOptions fo = config.features;
    fo.max_depth_m = config.max_depth_m;
    auto features = detectFeatures(left, *disparity, rect->geometry(), config.noise, fo,
                                   static_cast<std::uint32_t>(r), &right);
    cv::Mat shown;
    cv::cvtColor(left, shown, cv::COLOR_GRAY2BGR);
    if (features) {
      for (const auto& f : features->features) {
        cv::circle(shown, cv::Point(static_cast<int>(f.px.x()), static_cast<int>(f.px.y())), 3,
                   cv::Scalar(0, 0, 255), 1);
      }
    }
    cv::Mat disparity_8u(left.size(), CV_8UC1, cv::Scalar(0));
    const double scale = 255.0 / std::max(1, stereo->max_disparity_px);
    for (int y = 0; y < left.rows; ++y) {
      for (int x = 0; x < left.cols; ++x) {
        const float d = disparity->disparity_px.at<float>(y, x);
        if (disparity->flags.at<std::uint8_t>(y, x) == kDisparityMeasured && std::isfinite(d)) {
          disparity_8u.at<std::uint8_t>(y, x) =
              cv::saturate_cast<std::uint8_t>(std::max(1.0, d * scale));
        }
      }
    }
    const std::string stem = "frame" + std::to_string(k) + "_rig" + std::to_string(r);
    cv::imwrite((dir / (stem + "_features.png")).string(), shown);
    cv::imwrite((dir / (stem + "_disparity.png")).string(), disparity_8u);
    std::fprintf(
        stderr,
        "  dump %s: horopter [%d, %d] px, %.0f %% of pixels measured, %zu features -> "
        "%s\n",
        stem.c_str(), stereo->min_disparity_px, stereo->max_disparity_px,
        100.0 * static_cast<double>(disparity->measured) / static_cast<double>(left.total()),
        features ? features->features.size() : std::size_t{0}, dir.c_str());
  }
}

std::string speedTag(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.1fmps", v);
  return buf;
}

// The dataset of one run: simulated once, then reused (the directory name is the key; a run
// is complete only when the marker file exists, so an interrupted simulation is redone).
StatusOr<fs::path> simulatedDataset(const Options& o, double speed, std::int64_t max_frames) {
  char key[256];
  std::snprintf(key, sizeof key,
                "%s_vehicle_out-and-back_r%.1f_v%.3f_fps%.2f_%dx%d_f%lld_seed%llu_render%d",
                o.scene.c_str(), o.route_m, speed, o.fps, o.width, o.height,
                static_cast<long long>(max_frames), static_cast<unsigned long long>(o.seed),
                sim::kRenderVersion);
  const fs::path dir = o.cache / key;
  if (fs::exists(dir / "complete")) {
    std::fprintf(stderr, "tunnel_drift: cached dataset %s\n", dir.c_str());
    return dir;
  }
  std::error_code ec;
  fs::remove_all(dir, ec);
  fs::create_directories(o.cache, ec);
  sim::SimulationConfig c;
  c.scene = o.scene;
  c.rig = "vehicle";
  c.motion = "out-and-back";
  c.out_dir = dir;
  c.data_dir = o.data;
  c.seed = o.seed;
  c.max_frames = max_frames;
  c.speed_m_per_s = speed;
  c.route_length_m = o.route_m;
  c.frame_rate_hz = o.fps;
  c.vehicle.width_px = o.width;
  c.vehicle.height_px = o.height;  // calibration error and noise: the simulator's defaults
  std::fprintf(stderr, "tunnel_drift: simulating %s (%s, %.2f m/s)\n", dir.c_str(), o.scene.c_str(),
               speed);
  const Status s = sim::runSimulation(c, [](const sim::SimulationProgress& p) {
    if (p.step % 50 == 0 || p.step == p.steps)
      std::fprintf(stderr, "  rendered %zu/%zu (%.0f s)\n", p.step, p.steps, p.seconds);
  });
  if (!s) return s;
  std::FILE* f = std::fopen((dir / "complete").c_str(), "w");
  if (f) std::fclose(f);
  return dir;
}

// Depth of one tracked frame into a volume (fuseRigDepth, as LocalTrackingMap::fuse does), at
// the tracked pose, or at the true one when T_W_B_true is given (the map the same depth would
// give with perfect tracking: separates the stereo depth's share of the map error from the
// drift's).
Status fuseInto(mapping::TsdfVolume& volume, const TrackedFrame& frame, double max_depth_m,
                const Eigen::Isometry3d* T_W_B_true = nullptr) {
  for (const RigDepth& d : frame.depth) {
    const Eigen::Isometry3d T_W_Cr =
        T_W_B_true ? Eigen::Isometry3d(*T_W_B_true * frame.T_W_B.inverse() * d.T_W_Cr) : d.T_W_Cr;
    if (Status s = fuseRigDepth(volume, d, frame.view, max_depth_m, &T_W_Cr); !s) return s;
  }
  return Status::ok();
}

std::vector<Eigen::Vector3f> surfacePoints(const mapping::TriangleMesh& mesh, double per_m2) {
  mapping::MeshSampling s;
  s.samples_per_m2 = per_m2;
  auto pts = mapping::sampleMeshSurface(mesh, s);
  std::vector<Eigen::Vector3f> out;
  if (!pts) return out;
  for (const auto& p : *pts) out.push_back(p.cast<float>());
  return out;
}

mapping::VolumeConfig volumeConfig() {
  mapping::VolumeConfig v;
  v.voxel_size_m = 0.0625;  // 002 Sect. III: 6.25 cm voxels
  v.truncation_m = 0.25;
  return v;
}

std::string metadataValue(const DatasetManifest& m, const std::string& key) {
  for (const auto& [k, v] : m.metadata)
    if (k == key) return v;
  return "?";
}

int runOne(const Options& o, double speed, bench::Report& report) {
  const std::string tag = speedTag(speed);
  std::int64_t max_frames = o.frames;
  if (o.length_m > 0) {
    const auto steps = static_cast<std::int64_t>(std::ceil(o.length_m / speed * o.fps)) + 1;
    max_frames = max_frames < 0 ? steps : std::min(max_frames, steps);
  }
  auto dir = simulatedDataset(o, speed, max_frames);
  if (!dir) {
    std::fprintf(stderr, "tunnel_drift: simulation failed: %s\n", dir.status().toString().c_str());
    return 1;
  }
  auto reader = DatasetReader::open(*dir);
  if (!reader) {
    std::fprintf(stderr, "tunnel_drift: %s\n", reader.status().toString().c_str());
    return 1;
  }
  const DatasetManifest& m = reader->manifest();
  bench::note("run %s: scene %s, route %s m one way, %.2f m/s, %.1f frames/s, %dx%d", tag.c_str(),
              metadataValue(m, "sim.scene").c_str(), metadataValue(m, "sim.route_length_m").c_str(),
              speed, o.fps, o.width, o.height);
  bench::note(
      "  simulator defaults: read noise %s DN (light %s DN at 1 m); calibration error sigmas: "
      "focal %s (relative), principal point %s px, k1 %s, k2 %s, rig rotation %s deg, rig "
      "translation %s m",
      metadataValue(m, "sim.read_noise_dn").c_str(), metadataValue(m, "sim.light_dn_at_1m").c_str(),
      metadataValue(m, "sim.calibration_error.focal_rel_sigma").c_str(),
      metadataValue(m, "sim.calibration_error.principal_px_sigma").c_str(),
      metadataValue(m, "sim.calibration_error.k1_sigma").c_str(),
      metadataValue(m, "sim.calibration_error.k2_sigma").c_str(),
      metadataValue(m, "sim.calibration_error.rig_rotation_deg_sigma").c_str(),
      metadataValue(m, "sim.calibration_error.rig_translation_m_sigma").c_str());

  auto body = surveyBodyFromManifest(m);
  if (!body) {
    std::fprintf(stderr, "tunnel_drift: %s\n", body.status().toString().c_str());
    return 1;
  }
  std::map<std::int64_t, Eigen::Isometry3d> truth;
  for (const GroundTruthPose& p : surveyGroundTruth(*reader, *body)) truth[p.stamp_ns] = p.T_W_S;
  auto source = SurveyFrameSource::create(&*reader, *body);
  if (!source) {
    std::fprintf(stderr, "tunnel_drift: %s\n", source.status().toString().c_str());
    return 1;
  }
  if (truth.empty() || source->size() == 0) {
    std::fprintf(stderr, "tunnel_drift: the dataset has no frames or no ground truth\n");
    return 1;
  }

  VisualOdometryConfig config;
  config.rigs = body->rigs;
  config.run = "tunnel_drift_" + tag;
  config.T_W_B_start = truth.begin()->second;  // the survey's known start point
  // The horopter comes from each rig's geometry and [min_depth_m, max_depth_m] (defaults).
  config.stereo.fill_holes = false;  // holes are not measurements
  if (o.downsample > 0) config.stereo.downsample = o.downsample;
  if (o.max_fused_sigma_m > 0) config.max_fused_sigma_m = o.max_fused_sigma_m;
  mapping::TsdfVolume volume(volumeConfig());
  mapping::KeyframeStore keyframes;
  LocalTrackingMap map(&volume, &keyframes, config.max_depth_m);
  auto vo = VisualOdometry::create(config, &map);
  if (!vo) {
    std::fprintf(stderr, "tunnel_drift: %s\n", vo.status().toString().c_str());
    return 1;
  }

  mapping::TsdfVolume outbound(volumeConfig()), inbound(volumeConfig()), at_truth(volumeConfig());
  std::size_t outbound_frames = 0, return_frames = 0;
  std::vector<EvaluationView> views;
  double true_distance_m = 0;
  std::optional<Eigen::Isometry3d> previous_truth;
  double turn_error_m = 0, turn_distance_m = 0;
  bool came_back = false;
  Eigen::Isometry3d final_truth = config.T_W_B_start, final_estimate = config.T_W_B_start;
  const auto t0 = Clock::now();
  std::size_t k = 0;
  for (;; ++k) {
    auto next = source->next();
    if (!next) {
      std::fprintf(stderr, "tunnel_drift: %s\n", next.status().toString().c_str());
      return 1;
    }
    if (!next->has_value()) break;
    const StereoFrameSet& set = **next;
    const auto it = truth.find(set.stamp_ns);
    if (it == truth.end()) {
      std::fprintf(stderr, "tunnel_drift: no ground truth at stamp %lld\n",
                   static_cast<long long>(set.stamp_ns));
      return 1;
    }
    const Eigen::Isometry3d& T_W_B_true = it->second;
    if (static_cast<std::int64_t>(k) == o.dump_frame) dumpFrameSet(set, config, o.dump_dir, k);
    auto tracked = (*vo)->process(set);
    if (!tracked) {
      std::fprintf(stderr, "tunnel_drift: frame %zu: %s\n", k, tracked.status().toString().c_str());
      return 1;
    }
    (*vo)->setGroundTruth(T_W_B_true);
    // Outbound while the vehicle moves along its own +x, return while it reverses.
    bool returning = false;
    if (previous_truth) {
      const Eigen::Vector3d step = T_W_B_true.translation() - previous_truth->translation();
      true_distance_m += step.norm();
      returning = step.dot(T_W_B_true.linear().col(0)) < 0;
    }
    previous_truth = T_W_B_true;
    final_truth = T_W_B_true;
    came_back = came_back || returning;
    if (!returning) {  // the last outbound frame: the turn-around (002 scores drift there)
      turn_error_m = (tracked->T_W_B.translation() - T_W_B_true.translation()).norm();
      turn_distance_m = true_distance_m;
    }
    final_estimate = tracked->T_W_B;
    if (tracked->state != TrackingState::kLost) {
      Status s = fuseInto(returning ? inbound : outbound, *tracked, config.max_depth_m);
      if (s) s = fuseInto(at_truth, *tracked, config.max_depth_m, &T_W_B_true);
      if (!s) {
        std::fprintf(stderr, "tunnel_drift: fusing frame %zu: %s\n", k, s.toString().c_str());
        return 1;
      }
      ++(returning ? return_frames : outbound_frames);
      // The view as it truly was: the rectified camera's mount in B, at the true body pose.
      for (const RigDepth& d : tracked->depth) {
        EvaluationView v;
        v.intrinsics = d.intrinsics;
        v.T_W_C = T_W_B_true * tracked->T_W_B.inverse() * d.T_W_Cr;
        views.push_back(v);
      }
    }
    if (k % static_cast<std::size_t>(o.progress_every) == 0) {
      const double err = (tracked->T_W_B.translation() - T_W_B_true.translation()).norm();
      std::fprintf(stderr,
                   "  %s frame %zu/%zu %s%s ref %u detected %zu predicted %zu correlated %zu "
                   "matched %zu inliers %zu window %.1f px err %.3f m sigma %.3f m (%.1f "
                   "frames/s)\n",
                   tag.c_str(), k, source->size(), trackingStateName(tracked->state),
                   returning ? " (return)" : "", tracked->reference, tracked->features_detected,
                   tracked->features_predicted, tracked->features_correlated,
                   tracked->features_matched, tracked->inliers, tracked->mean_search_window_px, err,
                   (*vo)->drift().sigma_position_m,
                   static_cast<double>(k + 1) / seconds(t0, Clock::now()));
    }
  }
  const double track_s = seconds(t0, Clock::now());
  const DriftStatistics& d = (*vo)->drift();
  const double actual_error_m = (final_estimate.translation() - final_truth.translation()).norm();
  const double drift_pct = true_distance_m > 0 ? 100.0 * actual_error_m / true_distance_m : 0;
  const double predicted = d.sigma_position_m;
  const double factor = predicted > 0 && actual_error_m > 0
                            ? std::max(predicted / actual_error_m, actual_error_m / predicted)
                            : INFINITY;
  bench::note(
      "  tracked %zu frame sets in %.0f s (%.2f sets/s): %zu tracked, %zu lost, %zu "
      "reference switches, mean inlier ratio %.3f; true distance %.2f m",
      k, track_s, static_cast<double>(k) / track_s, d.tracked, d.lost, d.reference_switches,
      d.mean_inlier_ratio, true_distance_m);

  report.info("distance_m_" + tag, true_distance_m, 2);
  report.atMost("drift_pct_" + tag, drift_pct, 1.0, 3);
  if (came_back && turn_distance_m > 0)  // out and back: errors may cancel at the end
    report.atMost("drift_pct_at_turn_" + tag, 100.0 * turn_error_m / turn_distance_m, 1.0, 3);
  // A run's figures mean little when it was not tracked (a lost tracker coasting back to the
  // start can end near it).
  report.atLeast("tracked_share_" + tag,
                 static_cast<double>(d.tracked) / static_cast<double>(std::max<std::size_t>(1, k)),
                 0.95, 3);
  report.info("predicted_sigma_m_" + tag, predicted, 4);
  report.info("actual_error_m_" + tag, actual_error_m, 4);
  report.atMost("sigma_factor_" + tag, factor, 2.0, 2);
  report.info("lost_frames_" + tag, static_cast<double>(d.lost), 0);
  if (d.error_pct_of_distance)  // the tracker's own figure (over its estimated path length)
    report.info("tracker_reported_error_pct_" + tag, *d.error_pct_of_distance, 3);

  // The ground truth: the scene's meshes (what the simulator rendered).
  auto named = sim::makeNamedScene(o.scene, o.data);
  if (!named) {
    std::fprintf(stderr, "tunnel_drift: %s\n", named.status().toString().c_str());
    return 1;
  }
  auto scene = sim::Scene::create(named->description);
  if (!scene) {
    std::fprintf(stderr, "tunnel_drift: %s\n", scene.status().toString().c_str());
    return 1;
  }
  const mapping::TriangleMesh gt = sceneMesh(named->description);
  const mapping::TriangleMesh fused = mapping::extractMesh(volume);
  MapEvaluationConfig eval;
  eval.max_depth_m = config.max_depth_m;
  // Thinning along the run's direction (a whole run has no single sensor pose).
  Eigen::Vector3d axis = final_truth.translation() - config.T_W_B_start.translation();
  if (axis.norm() < 1.0) axis = config.T_W_B_start.linear().col(0);
  eval.registration.thinning.depth_axis_M = axis.normalized();
  eval.registration.thinning.up_axis_M = Eigen::Vector3d::UnitZ();
  const auto te = Clock::now();
  if (fused.empty()) {
    std::fprintf(stderr, "tunnel_drift: the fused map is empty\n");
    return 1;
  }
  auto accuracy = evaluateMapAccuracy(fused, gt, eval);
  StatusOr<MapCompletion> completion = Status(StatusCode::kInternal, "not run");
  StatusOr<MapCompletion> completion_raw = completion;
  if (accuracy) {
    completion =
        evaluateMapCompletion(fused, accuracy->registration.T_R_M, gt, **scene, views, eval);
    completion_raw =
        evaluateMapCompletion(fused, Eigen::Isometry3d::Identity(), gt, **scene, views, eval);
  }
  if (!accuracy || !completion || !completion_raw) {
    // A scene without a ground-truth mesh near the map (analytic primitives only), or no
    // views: the map is not scored; the other figures stand.
    bench::note(
        "  map not scored: %s",
        (!accuracy ? accuracy.status() : (!completion ? completion : completion_raw).status())
            .toString()
            .c_str());
  } else {
    bench::note(
        "  map: %zu vertices; ICP %s, %zu of %zu samples used (%zu clipped), moving it "
        "%.3f m on average; %zu / %zu fused samples beyond %.2f m of the ground truth; %zu of "
        "%zu ground-truth samples seen (%.0f s)",
        fused.vertexCount(), accuracy->registration.converged ? "converged" : "NOT converged",
        accuracy->registration.icp_points, accuracy->registration.input_points,
        accuracy->registration.clipped_points, accuracy->registration.mean_displacement_m,
        accuracy->outliers_registered, accuracy->fused_samples, eval.outlier_distance_m,
        completion->seen_samples, completion->ground_truth_samples, seconds(te, Clock::now()));
    report.atMost("map_rms_m_" + tag, accuracy->rms_registered_m, 0.02, 4);
    report.info("map_median_m_" + tag, accuracy->median_registered_m, 4);
    report.info("map_rms_unregistered_m_" + tag, accuracy->rms_unregistered_m, 4);
    report.info("map_outlier_share_" + tag,
                static_cast<double>(accuracy->outliers_registered) /
                    static_cast<double>(std::max<std::size_t>(1, accuracy->fused_samples)),
                4);
    report.atLeast("map_completion_5cm_" + tag, completion->completion, 0.9, 4);
    report.info("map_completion_5cm_unregistered_" + tag, completion_raw->completion, 4);
  }
  // The same depth fused at the true poses (diagnostic: the stereo depth's share).
  const mapping::TriangleMesh truth_mesh = mapping::extractMesh(at_truth);
  if (!truth_mesh.empty()) {
    auto a = evaluateMapAccuracy(truth_mesh, gt, eval);
    auto c =
        evaluateMapCompletion(truth_mesh, Eigen::Isometry3d::Identity(), gt, **scene, views, eval);
    if (a && c) {
      report.info("map_rms_true_poses_unregistered_m_" + tag, a->rms_unregistered_m, 4);
      report.info("map_median_true_poses_unregistered_m_" + tag, a->median_unregistered_m, 4);
      report.info("map_completion_5cm_true_poses_" + tag, c->completion, 4);
    }
  }

  // Outbound vs return (002 Fig. 7): the two models fused separately, return registered to
  // outbound.
  const mapping::TriangleMesh out_mesh = mapping::extractMesh(outbound);
  const mapping::TriangleMesh ret_mesh = mapping::extractMesh(inbound);
  if (return_frames < 10 || out_mesh.empty() || ret_mesh.empty()) {
    bench::note(
        "  outbound/return: %zu outbound and %zu return frames fused: %s; no "
        "outbound_return_offset_m",
        outbound_frames, return_frames,
        came_back ? "too few tracked frames on one leg"
                  : "the run does not come back (shortened by --frames / --length-m)");
  } else {
    RegistrationConfig rc = eval.registration;
    auto r = registerPointCloud(surfacePoints(ret_mesh, 400), surfacePoints(out_mesh, 400), rc);
    if (!r) {
      bench::note("  outbound/return registration failed: %s", r.status().toString().c_str());
    } else {
      bench::note(
          "  outbound/return: %zu / %zu frames, ICP %s on %zu points, rms %.4f -> %.4f m, "
          "mean displacement %.3f m",
          outbound_frames, return_frames, r->converged ? "converged" : "NOT converged",
          r->icp_points, r->rms_before_m, r->rms_after_m, r->mean_displacement_m);
      report.info("outbound_return_offset_m_" + tag, r->mean_displacement_m, 4);
      report.info("outbound_return_rms_after_m_" + tag, r->rms_after_m, 4);
    }
  }
  if (!o.keep.empty()) {
    std::error_code ec;
    fs::create_directories(o.keep, ec);
    (void)mapping::writeMesh(fused, (o.keep / ("fused_" + tag + ".ply")).string(),
                             mapping::MeshFormat::kPly);
    if (!out_mesh.empty())
      (void)mapping::writeMesh(out_mesh, (o.keep / ("outbound_" + tag + ".ply")).string(),
                               mapping::MeshFormat::kPly);
    if (!ret_mesh.empty())
      (void)mapping::writeMesh(ret_mesh, (o.keep / ("return_" + tag + ".ply")).string(),
                               mapping::MeshFormat::kPly);
  }
  return 0;
}

std::vector<double> parseList(const char* s) {
  std::vector<double> out;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) out.push_back(std::atof(item.c_str()));
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  Options o;
  for (int i = 1; i < argc; ++i) {
    const auto arg = [&](const char* name) {
      return std::strcmp(argv[i], name) == 0 && i + 1 < argc;
    };
    if (arg("--data"))
      o.data = argv[++i];
    else if (arg("--cache"))
      o.cache = argv[++i];
    else if (arg("--keep"))
      o.keep = argv[++i];
    else if (arg("--scene"))
      o.scene = argv[++i];
    else if (arg("--speeds"))
      o.speeds = parseList(argv[++i]);
    else if (arg("--frames"))
      o.frames = std::atoll(argv[++i]);
    else if (arg("--length-m"))
      o.length_m = std::atof(argv[++i]);
    else if (arg("--route-m"))
      o.route_m = std::atof(argv[++i]);
    else if (arg("--width"))
      o.width = std::atoi(argv[++i]);
    else if (arg("--height"))
      o.height = std::atoi(argv[++i]);
    else if (std::strcmp(argv[i], "--dump") == 0 && i + 2 < argc) {
      o.dump_frame = std::atoll(argv[++i]);
      o.dump_dir = argv[++i];
    } else if (arg("--max-fused-sigma"))
      o.max_fused_sigma_m = std::atof(argv[++i]);
    else if (arg("--downsample"))
      o.downsample = std::atoi(argv[++i]);
    else if (arg("--progress-every"))
      o.progress_every = std::max(1, std::atoi(argv[++i]));
    else if (arg("--seed"))
      o.seed = std::strtoull(argv[++i], nullptr, 10);
    else {
      std::fprintf(
          stderr,
          "usage: tunnel_drift_bench [--data DIR] [--cache DIR] [--keep DIR] [--scene "
          "NAME] [--speeds 0.3,0.4,0.5] [--frames N] [--length-m L] [--route-m M] [--width W] "
          "[--height H] [--seed S] [--progress-every N] [--dump K DIR] [--downsample 1|2|4] "
          "[--max-fused-sigma M]\n");
      return 2;
    }
  }
  if (o.speeds.empty() || o.width < 64 || o.height < 64) {
    std::fprintf(stderr, "tunnel_drift: bad --speeds / --width / --height\n");
    return 2;
  }
  if (o.cache.empty()) o.cache = fs::temp_directory_path() / "adit_tunnel_drift_cache";
  bench::Report report;
  int rc = 0;
  for (double v : o.speeds) rc |= runOne(o, v, report);
  report.print();
  return rc;
}
