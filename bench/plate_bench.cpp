// plate_bench: the bent-plate experiment of 000_ffe26f2a8e264b69.txt, Sect. 3.1 and 3.3, through
// the whole chain. The simulator's handheld rig, scene "plate" (6.5 m of arc x 1.6 m, 8 m bend
// radius), motion "pass": one straight pass over the plate, one laser line every 5 mm (1,200
// lines over 6 m, Sect. 3.4), tracker 2 3.5 m from tracker 1 (Sect. 3.1). Per step: the raw
// tracker frames -> LedStereoTracker -> TrackerChain (scanner pose in tracker 1's frame, hand-over
// to tracker 2) and the raw scanner frames -> LineScanner (the posed line) -> integrateLine into a
// TSDF. Figures:
//  - plate_rms_mm: the fused surface (marching-cubes vertices) against the true cylinder;
//  - marker_distance_error_mm (Sect. 3.3): two circular retroreflective targets on the plate,
//    imaged by the scanner's cameras when it passes over them (rendered with the laser off by the
//    simulator's LED renderer: a bright disc), their centres triangulated by the scanner rig and
//    moved into tracker 1's frame through the chain's pose of that step; the distance between the
//    two against the true one.
// The simulator runs with its default noise and calibration-error settings (printed). Ground
// truth places tracker 1 in the world for scoring only (the fused map lives in tracker 1's frame,
// as in the paper; the plate and the targets are known in the simulator's world frame).
//   plate_bench --data DIR [--dataset DIR (reuse a rendered run)] [--keep] [--seed N]
//               [--lines N (lines over the 6 m pass; default 1200)] [--tracker-px WxH]
//               [--voxel-mm V] [--verbose]
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <limits>
#include <string>
#include <vector>

#include "adit/mapping/integrators.hpp"
#include "adit/mapping/mesher.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/laser_line.hpp"
#include "adit/tracking/led_tracking.hpp"
#include "adit/tracking/line_scanner.hpp"
#include "adit/tracking/markers.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/sim/artefacts.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "adit/tracking/stereo_depth.hpp"
#include "adit/tracking/tracker_chain.hpp"
#include "report.hpp"
#include "sim_dataset.hpp"

namespace {

using namespace adit;
using namespace adit::tracking;
using Clock = std::chrono::steady_clock;
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

// The pass of 000 Sect. 3.4: a 6 m long area, one line every 5 mm.
constexpr double kPassLengthM = 6.0;
// 000 Sect. 3.1: tau_2 about 3.5 m from tau_1 for the plate experiments.
constexpr double kTrackerSpacingM = 3.5;
// The targets (000 Sect. 3.3: two circular retroreflective markers): 10 mm discs on the plate at
// these arc positions, a little off the pass's centre line, 1 mm proud of the surface.
constexpr double kTargetArcM[2] = {-2.5, 2.5};
constexpr double kTargetYM = 0.05;
constexpr double kTargetDiameterM = 0.01;
constexpr double kTargetLiftM = 1e-3;
// A target is measured in the frames where the scanner is within this of it along the pass.
constexpr double kTargetWindowM = 0.05;

// Signed distance of p (W) from the bent plate's surface (the cylinder of BentPlateConfig:
// axis through (0, 0, R) along y), positive above it (towards the axis).
double plateDistance(const sim::BentPlateConfig& c, const Eigen::Vector3d& p) {
  const double r = std::hypot(p.x(), p.z() - c.bend_radius_m);
  return c.bend_radius_m - r;
}
bool onPlate(const sim::BentPlateConfig& c, const Eigen::Vector3d& p, double margin_m) {
  const double angle = std::atan2(p.x(), c.bend_radius_m - p.z());
  return std::abs(angle * c.bend_radius_m) <= 0.5 * c.arc_length_m - margin_m &&
         std::abs(p.y()) <= 0.5 * c.width_m - margin_m;
}
Eigen::Vector3d targetW(const sim::BentPlateConfig& c, int i) {
  const double th = kTargetArcM[i] / c.bend_radius_m;
  const double R = c.bend_radius_m - kTargetLiftM;  // towards the axis = above the surface
  return {R * std::sin(th), kTargetYM, c.bend_radius_m - R * std::cos(th)};
}

const CameraModel* trueCamera(const DatasetManifest& m, const std::string& name) {
  for (const auto& c : m.ground_truth.true_cameras)
    if (c.model.name == name) return &c.model;
  return nullptr;
}
const StereoRigCalibration* trueRig(const DatasetManifest& m, const std::string& name) {
  for (const auto& r : m.ground_truth.true_rigs)
    if (r.name == name) return &r;
  return nullptr;
}

struct TargetSum {
  Eigen::Vector3d sum_T1 = Eigen::Vector3d::Zero();
  int n = 0;
  int missed = 0;  // frames in the window without exactly one blob per image or without a pose
};

}  // namespace

int main(int argc, char** argv) {
  std::string data = "../shared/data", dataset_dir;
  bool keep = false, verbose = false;
  std::uint64_t seed = 1;
  int lines = 1200;
  double voxel_mm = 4.0;
  // Half the paper's 5-megapixel trackers (000, Sect. 3) per axis: 1,200 steps of four 5 MP
  // tracker images take hours to render on one core; --tracker-px 2592x1944 for the paper's.
  int tracker_w = 1296, tracker_h = 972;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--keep")
      keep = true;
    else if (a == "--verbose")
      verbose = true;
    else if (i + 1 < argc && a == "--data")
      data = argv[++i];
    else if (i + 1 < argc && a == "--dataset")
      dataset_dir = argv[++i];
    else if (i + 1 < argc && a == "--seed")
      seed = std::stoull(argv[++i]);
    else if (i + 1 < argc && a == "--lines")
      lines = std::stoi(argv[++i]);
    else if (i + 1 < argc && a == "--voxel-mm")
      voxel_mm = std::stod(argv[++i]);
    else if (i + 1 < argc && a == "--tracker-px") {
      if (std::sscanf(argv[++i], "%dx%d", &tracker_w, &tracker_h) != 2) {
        std::fprintf(stderr, "plate_bench: --tracker-px WxH\n");
        return 2;
      }
    } else {
      std::fprintf(stderr, "plate_bench: unknown argument %s\n", a.c_str());
      return 2;
    }
  }
  if (lines < 10 || !(voxel_mm > 0)) {
    std::fprintf(stderr, "plate_bench: --lines must be >= 10 and --voxel-mm positive\n");
    return 2;
  }
  sim::SimulationConfig sc;
  sc.scene = "plate";
  sc.rig = "handheld";
  sc.motion = "pass";
  sc.data_dir = data;
  sc.seed = seed;
  sc.handheld.tracker.width_px = tracker_w;
  sc.handheld.tracker.height_px = tracker_h;
  sc.handheld.motion.pass_length_m = kPassLengthM;
  sc.handheld.motion.pass_line_spacing_m = kPassLengthM / lines;
  sc.handheld.motion.tracker_spacing_m = kTrackerSpacingM;
  if (dataset_dir.empty())
    bench::note("plate: %d lines, trackers %dx%d", lines, tracker_w, tracker_h);
  const auto progress = [&](const sim::SimulationProgress& p) {
    if (p.step % 100 == 0 || p.step == p.steps)
      bench::note("  rendered %zu/%zu steps in %.0f s", p.step, p.steps, p.seconds);
  };
  auto ds = bench::openOrRenderDataset("plate", dataset_dir, sc, progress);
  if (!ds) {
    std::fprintf(stderr, "plate_bench: %s\n", ds.status().toString().c_str());
    return 1;
  }
  DatasetReader* reader = &ds->reader;
  const bool rendered = ds->rendered;
  dataset_dir = ds->dir;
  const DatasetManifest& m = reader->manifest();
  bench::noteHandheldSimSettings(sc);

  const MarkerBody* scanner_leds = m.findMarkerBody("scanner_leds");
  const MarkerBody* t2_leds = m.findMarkerBody("tracker2_leds");
  const SensorDescription* scanner = m.findSensor("scanner");
  auto rig1 = m.stereoRig("tracker1_stereo");
  auto rig2 = m.stereoRig("tracker2_stereo");
  auto srig = m.stereoRig("scanner_stereo");
  const CameraModel* true_sl = trueCamera(m, "scanner_left");
  const CameraModel* true_sr = trueCamera(m, "scanner_right");
  const StereoRigCalibration* true_srig = trueRig(m, "scanner_stereo");
  if (!scanner_leds || !t2_leds || !scanner || !rig1 || !rig2 || !srig || !true_sl || !true_sr ||
      !true_srig) {
    std::fprintf(stderr, "plate_bench: dataset lacks the handheld rig's bodies, rigs or truth\n");
    return 1;
  }
  auto led1 = LedStereoTracker::create(*rig1, *m.findRig("tracker1_stereo")->rectification);
  auto led2 = LedStereoTracker::create(*rig2, *m.findRig("tracker2_stereo")->rectification);
  auto chain = TrackerChain::create(scanner_leds->markers_B, {t2_leds->markers_B});
  auto line_scanner = LineScanner::create(*srig, scanner->T_S_L);
  if (!led1 || !led2 || !chain || !line_scanner) {
    std::fprintf(stderr, "plate_bench: %s\n",
                 (!led1    ? led1.status()
                  : !led2  ? led2.status()
                  : !chain ? chain.status()
                           : line_scanner.status())
                     .toString()
                     .c_str());
    return 1;
  }
  // The targets' triangulation: the scanner rig's calibrated rectification.
  auto srect = computeRectification(*srig);
  if (!srect) {
    std::fprintf(stderr, "plate_bench: %s\n", srect.status().toString().c_str());
    return 1;
  }
  auto sgeom = stereoGeometryFromRectification(*srect);
  if (!sgeom) {
    std::fprintf(stderr, "plate_bench: %s\n", sgeom.status().toString().c_str());
    return 1;
  }
  // The target renderer: the simulator's scene and its LED renderer (a bright disc lit by the
  // scanner, seen through its stopped-down, IR-filtered cameras; unsaturated at 0.4 m).
  const sim::BentPlateConfig plate;
  auto named = sim::makeNamedScene("plate", data);
  if (!named) {
    std::fprintf(stderr, "plate_bench: %s\n", named.status().toString().c_str());
    return 1;
  }
  auto scene = sim::Scene::create(named->description);
  if (!scene) {
    std::fprintf(stderr, "plate_bench: %s\n", scene.status().toString().c_str());
    return 1;
  }
  sim::LedConfig target_config;
  target_config.diameter_m = kTargetDiameterM;
  target_config.energy_dn_at_1m = 2000;
  target_config.background_gain = sc.handheld.stripe.background_gain;
  target_config.scene_light_dn_at_1m = named->render.light_dn_at_1m;
  target_config.read_noise_dn = sc.handheld.stripe.read_noise_dn;
  const sim::LedRenderer target_renderer(*scene, target_config);
  const Eigen::Vector3d targets_W[2] = {targetW(plate, 0), targetW(plate, 1)};

  mapping::VolumeConfig vc;
  vc.voxel_size_m = 1e-3 * voxel_mm;
  vc.truncation_m = 3 * vc.voxel_size_m;
  vc.track_moments = false;
  auto volume = mapping::TsdfVolume::create(vc);
  if (!volume) {
    std::fprintf(stderr, "plate_bench: %s\n", volume.status().toString().c_str());
    return 1;
  }
  mapping::PointIntegrationOptions iopt;
  // Lines 5 mm apart: a ray updates the voxels within the half diagonal so every voxel between
  // two lines is observed (integrators.hpp, lateral_kernel_voxels).
  iopt.lateral_kernel_voxels = 0.87;

  const std::vector<GroundTruthPose> gt_S = reader->groundTruthPoses("scanner");
  const std::vector<GroundTruthPose> gt_T1 = reader->groundTruthPoses("tracker1");
  const std::vector<GroundTruthPose> gt_L = reader->groundTruthPoses("scanner_stereo");
  const std::size_t steps = reader->frames("tracker1_left")->size();
  if (gt_S.size() != steps || gt_T1.size() != steps || gt_L.size() != steps) {
    std::fprintf(stderr, "plate_bench: ground truth and frames differ in length\n");
    return 1;
  }
  std::size_t valid = 0, invalid = 0, fused_lines = 0, points = 0, handover_step = 0;
  bool handed_over = false;
  double raw_sum2 = 0, pose_err_sum = 0, pose_err_max = 0;
  std::size_t raw_n = 0;
  TargetSum targets[2];
  double led_s = 0, line_s = 0, fuse_s = 0;
  const auto t_run = Clock::now();
  for (std::size_t k = 0; k < steps; ++k) {
    auto l1 = reader->readFrame("tracker1_left", k), r1 = reader->readFrame("tracker1_right", k);
    auto l2 = reader->readFrame("tracker2_left", k), r2 = reader->readFrame("tracker2_right", k);
    auto sl = reader->readFrame("scanner_left", k), sr = reader->readFrame("scanner_right", k);
    if (!l1 || !r1 || !l2 || !r2 || !sl || !sr) {
      std::fprintf(stderr, "plate_bench: cannot read frame %zu\n", k);
      return 1;
    }
    const auto ta = Clock::now();
    auto f1 = led1->process(l1->stamp_ns, l1->image, r1->image);
    auto f2 = led2->process(l2->stamp_ns, l2->image, r2->image);
    if (!f1 || !f2) {
      std::fprintf(stderr, "plate_bench: %s\n",
                   (!f1 ? f1.status() : f2.status()).toString().c_str());
      return 1;
    }
    auto p = chain->update(l1->stamp_ns, {&*f1, &*f2});
    if (!p) {
      std::fprintf(stderr, "plate_bench: %s\n", p.status().toString().c_str());
      return 1;
    }
    const auto tb = Clock::now();
    led_s += std::chrono::duration<double>(tb - ta).count();
    if (p->handed_over) {
      handed_over = true;
      handover_step = k;
    }
    const Eigen::Isometry3d T_W_T1 = gt_T1[k].T_W_S;  // scoring frame only
    const Eigen::Isometry3d T_T1_S_true = T_W_T1.inverse() * gt_S[k].T_W_S;
    if (!p->valid) {
      ++invalid;
    } else {
      ++valid;
      const double e = (p->T_T1_S.T.translation() - T_T1_S_true.translation()).norm();
      pose_err_sum += e;
      pose_err_max = std::max(pose_err_max, e);
    }
    // The targets in this frame (laser off), measured through the chain's pose.
    for (int i = 0; i < 2; ++i) {
      const Eigen::Vector3d t_S_true = gt_S[k].T_W_S.inverse() * targets_W[i];
      if (std::abs(t_S_true.x()) > kTargetWindowM) continue;
      const Eigen::Isometry3d& T_W_L = gt_L[k].T_W_S;
      auto il = target_renderer.render(*true_sl, T_W_L, {targets_W[i]}, 977 * k + 1);
      auto ir =
          target_renderer.render(*true_sr, T_W_L * true_srig->T_L_R, {targets_W[i]}, 977 * k + 2);
      if (!il || !ir) {
        std::fprintf(stderr, "plate_bench: target render: %s\n",
                     (!il ? il.status() : ir.status()).toString().c_str());
        return 1;
      }
      auto bl = detectBlobs(il->image), br = detectBlobs(ir->image);
      if (!bl || !br || bl->blobs.size() != 1 || br->blobs.size() != 1 || !p->valid) {
        ++targets[i].missed;
        continue;
      }
      const auto xl = rectifyPoints(srig->left, srect->R1, srect->P1, {bl->blobs[0].centre_px});
      const auto xr = rectifyPoints(srig->right, srect->R2, srect->P2, {br->blobs[0].centre_px});
      Eigen::Vector3d p_L;
      Eigen::Matrix3d cov_L;
      if (!xl[0].allFinite() || !xr[0].allFinite() ||
          !triangulateRectifiedLed(*sgeom, srect->R1, xl[0], xr[0], 0.05, 0.05, p_L, cov_L)) {
        ++targets[i].missed;
        continue;
      }
      targets[i].sum_T1 += p->T_T1_S.T * (scanner->T_S_L * p_L);
      ++targets[i].n;
    }
    if (!p->valid) continue;
    // The line, posed by the chain (Eq. 8), fused in W = tracker 1 placed by the truth.
    PoseEstimate T_W_S;
    T_W_S.T = T_W_T1 * p->T_T1_S.T;
    T_W_S.cov = p->T_T1_S.cov;
    auto line = line_scanner->process(sl->stamp_ns, sl->image, sr->image, T_W_S,
                                      static_cast<mapping::ViewId>(k + 1));
    if (!line) {
      std::fprintf(stderr, "plate_bench: line %zu: %s\n", k, line.status().toString().c_str());
      return 1;
    }
    const auto tc = Clock::now();
    line_s += std::chrono::duration<double>(tc - tb).count();
    for (const Eigen::Vector3f& q : line->points_S) {
      const Eigen::Vector3d q_W = line->T_W_S * q.cast<double>();
      if (!onPlate(plate, q_W, 0.0)) continue;
      const double d = plateDistance(plate, q_W);
      raw_sum2 += d * d;
      ++raw_n;
    }
    points += line->points_S.size();
    auto changed = integrateLine(**volume, *line, iopt);
    if (!changed) {
      std::fprintf(stderr, "plate_bench: fuse %zu: %s\n", k, changed.status().toString().c_str());
      return 1;
    }
    ++fused_lines;
    fuse_s += std::chrono::duration<double>(Clock::now() - tc).count();
    if (verbose || k % 100 == 0 || p->handed_over) {
      bench::note(
          "step %4zu: x %.3f m, t1 %zu leds, t2 %zu leds, working %zu, %zu line points, pose err "
          "%.2f mm%s",
          k, gt_S[k].T_W_S.translation().x(), f1->leds.size(), f2->leds.size(), p->working_tracker,
          line->points_S.size(),
          1e3 * (p->T_T1_S.T.translation() - T_T1_S_true.translation()).norm(),
          p->handed_over ? "  <- hand-over" : "");
    }
  }
  // The link tracker 1 -> tracker 2 (Eq. 4-6) against the truth.
  double link_err_mm = kNaN, link_rot_deg = kNaN;
  if (auto P = chain->trackerPose(1); P.isOk()) {
    const std::vector<GroundTruthPose> gt_T2 = reader->groundTruthPoses("tracker2");
    if (!gt_T2.empty()) {
      const Eigen::Isometry3d T_T1_T2 = gt_T1.front().T_W_S.inverse() * gt_T2.front().T_W_S;
      link_err_mm = 1e3 * (P->T.translation() - T_T1_T2.translation()).norm();
      link_rot_deg =
          Eigen::AngleAxisd(P->T.linear() * T_T1_T2.linear().transpose()).angle() * 180 / M_PI;
    }
  }
  const double wall = std::chrono::duration<double>(Clock::now() - t_run).count();
  bench::note(
      "processed %zu steps in %.1f s (LED tracking + chain %.2f ms/step, line %.2f ms, fusion "
      "%.2f ms per fused line)",
      steps, wall, 1e3 * led_s / static_cast<double>(steps),
      fused_lines ? 1e3 * line_s / static_cast<double>(fused_lines) : 0.0,
      fused_lines ? 1e3 * fuse_s / static_cast<double>(fused_lines) : 0.0);

  // The fused surface against the true plate.
  const mapping::TriangleMesh mesh = mapping::extractMesh(**volume);
  double sum2 = 0, max_abs = 0;
  std::size_t n = 0, over_1mm = 0;
  for (const Eigen::Vector3f& v : mesh.vertices_W) {
    const Eigen::Vector3d q = v.cast<double>();
    if (!onPlate(plate, q, 0.01)) continue;
    const double d = plateDistance(plate, q);
    sum2 += d * d;
    max_abs = std::max(max_abs, std::abs(d));
    if (std::abs(d) > 1e-3) ++over_1mm;
    ++n;
  }
  const double plate_rms_mm = n ? 1e3 * std::sqrt(sum2 / static_cast<double>(n)) : kNaN;
  bench::note("fused mesh: %zu vertices (%zu on the plate), %zu triangles", mesh.vertexCount(), n,
              mesh.triangleCount());

  // The targets: measured positions (tracker 1's frame) and their distance.
  Eigen::Vector3d meas[2];
  double target_err_mm[2] = {kNaN, kNaN};
  for (int i = 0; i < 2; ++i) {
    meas[i] = targets[i].n ? Eigen::Vector3d(targets[i].sum_T1 / targets[i].n)
                           : Eigen::Vector3d::Constant(kNaN);
    // Tracker 1 does not move: its first true pose places the measurement in W for scoring.
    const Eigen::Vector3d t_T1_true = gt_T1.front().T_W_S.inverse() * targets_W[i];
    target_err_mm[i] = 1e3 * (meas[i] - t_T1_true).norm();
    bench::note(
        "target %d (arc %.1f m, %.2f m from tracker 1): %d frames measured, %d missed, position "
        "error %.2f mm",
        i + 1, kTargetArcM[i], t_T1_true.norm(), targets[i].n, targets[i].missed, target_err_mm[i]);
  }
  const double true_dist = (targets_W[1] - targets_W[0]).norm();
  const double meas_dist = (meas[1] - meas[0]).norm();
  const double dist_err_mm = 1e3 * std::abs(meas_dist - true_dist);
  if (rendered && !keep) std::filesystem::remove_all(dataset_dir);
  if (rendered && keep) bench::note("dataset kept: %s", dataset_dir.c_str());

  bench::Report report;
  report.info("plate_rms_mm", std::isfinite(plate_rms_mm) ? plate_rms_mm : 1e9);
  report.info("marker_distance_error_mm", std::isfinite(dist_err_mm) ? dist_err_mm : 1e9);
  report.info("marker_distance_true_m", true_dist, 4);
  report.info("marker_distance_measured_m", std::isfinite(meas_dist) ? meas_dist : 1e9, 4);
  report.info("marker1_position_error_mm", target_err_mm[0]);
  report.info("marker2_position_error_mm", target_err_mm[1]);
  report.info("plate_max_abs_mm", 1e3 * max_abs);
  report.info("plate_vertices_over_1mm_pct",
              n ? 100.0 * static_cast<double>(over_1mm) / static_cast<double>(n) : 0.0, 2);
  report.info("line_points_rms_mm",
              raw_n ? 1e3 * std::sqrt(raw_sum2 / static_cast<double>(raw_n)) : 1e9);
  report.info("lines", static_cast<double>(steps), 0);
  report.info("lines_fused", static_cast<double>(fused_lines), 0);
  report.info("line_points", static_cast<double>(points), 0);
  report.info("steps_without_pose", static_cast<double>(invalid), 0);
  report.info("handover_step", handed_over ? static_cast<double>(handover_step) : -1.0, 0);
  report.info("pose_error_mm_mean", valid ? 1e3 * pose_err_sum / static_cast<double>(valid) : 1e9);
  report.info("pose_error_mm_max", 1e3 * pose_err_max);
  report.info("tracking_error_mm_mean",
              chain->trackingError().has_reference ? 1e3 * chain->trackingError().mean_m : kNaN);
  report.info("link_T1_T2_error_mm", link_err_mm);
  report.info("link_T1_T2_rotation_error_deg", link_rot_deg, 4);
  report.print();
  return 0;
}
