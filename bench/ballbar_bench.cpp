// ballbar_bench: the ball-bar accuracy test of 004_eb51918cca1b8cdd.txt, Sect. 5.2, through the
// whole chain of issue 4. The simulator's scene "ballbar" (two spheres, r = 20.030 mm and
// 20.057 mm, centres 198.513 mm apart, on a 500 mm x 400 mm white plate) with the bar at ten
// positions and orientations on its plate (Sect. 5.2.1); each placement is a handheld pass of the
// line scanner over the bar, tracked by the two stereo trackers (the rig "handheld", motion
// "sweep"), run through LED tracking, the tracker chain and the LineScanner with the dataset's
// perturbed calibration only (tests/support/handheld_chain.hpp), fused into a TsdfVolume at
// 0.5 mm voxels. Spheres are fitted to the TSDF's zero crossings near each ball (between
// neighbouring observed voxels whose distances change sign, interpolated linearly: the surface
// points of the fused field, also where single lines do not overlap enough to be meshed) with
// sphere_fit.hpp (algebraic, then geometric Gauss-Newton; gross outliers beyond --outlier-mm
// dropped); the ground truth picks the region (as an operator picks the ball) and scores the
// fits. Every placement is measured with the same instrument (seed: the same LED layout and
// the same perturbed calibration), as 004 measures the bar ten times with one calibrated system.
// Figures: radius_error_max_mm (target +-0.03), distance_error_max_mm (+-0.04),
// fit_residual_max_mm (+-0.2; the largest |distance| of a used point from its fitted sphere,
// Sect. 5.2.2), and per-placement lines before them. The simulator's noise and calibration-error
// settings are its defaults (printed), not tuned.
// Tracker 1 is first calibrated in the field (unless --no-field-calibration)
// (tracker_calibration.hpp) from one extra dataset (motion "calibration": the scanner's LED body
// turned through tracker 1's volume, only tracker 1's frames rendered; same seed, so the same
// instrument), and every placement's chain uses the corrected rig. One calibration serves all
// placements: the rig's intrinsics and T_L_R do not depend on where the tracker stands, and the
// simulator puts tracker 1 at the same place for every placement (its orientation follows the
// scene's height at the path's middle, which differs by a fraction of a degree between placements;
// printed).
//   ballbar_bench --data DIR [--placements N (1..10)] [--frames N] [--length-m L]
//                 [--seed N] [--voxel-mm V] [--outlier-mm D] [--keep] [--cache DIR]
//                 [--true-scanner-calibration (diagnostics: not the figures)] [--centroid]
//                 [--gaussian] [--raw-peak] [--no-field-calibration]
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <numbers>
#include <optional>
#include <string>
#include <vector>

#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/sim/artefacts.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "adit/tracking/sphere_fit.hpp"
#include "report.hpp"
#include "sim_dataset.hpp"
#include "support/handheld_chain.hpp"

namespace {

using namespace adit;
using namespace adit::tracking;
using Clock = std::chrono::steady_clock;

struct Placement {
  double x_m, y_m, yaw_deg;
};
// Ten placements of the bar's midpoint and direction on the plate, all within the reach of one
// pass of the scanner along x (the line covers about +-0.12 m across the pass at the working
// distance, and the pass runs over x in +-length/2).
constexpr Placement kPlacements[10] = {
    {0.0, 0.0, 0.0},       {0.02, 0.03, 10.0}, {-0.02, -0.03, 20.0}, {0.025, -0.02, 30.0},
    {-0.025, 0.02, 40.0},  {0.03, 0.0, 50.0},  {0.0, 0.0, 60.0},     {0.02, 0.01, -20.0},
    {-0.02, -0.01, -40.0}, {0.0, 0.005, -55.0}};

// The zero crossings of the fused field: for each observed voxel and its +x, +y, +z neighbour,
// observed too, with distances of opposite sign (both inside the truncation band), the point
// where the linear interpolation between their centres is zero.
std::vector<Eigen::Vector3d> zeroCrossings(const mapping::TsdfVolume& volume) {
  std::vector<Eigen::Vector3d> out;
  const double band = 0.999 * volume.config().truncation_m;
  volume.forEachObservedVoxel([&](const mapping::VoxelIndex& ijk, const mapping::VoxelState& v) {
    if (std::abs(v.distance_m) >= band) return;
    for (int axis = 0; axis < 3; ++axis) {
      mapping::VoxelIndex n = ijk;
      n[axis] += 1;
      const auto w = volume.voxel(n);
      if (!w || std::abs(w->distance_m) >= band) continue;
      if ((v.distance_m < 0) == (w->distance_m < 0)) continue;
      const double t = v.distance_m / (v.distance_m - w->distance_m);
      const Eigen::Vector3d a = volume.voxelCenter(ijk), b = volume.voxelCenter(n);
      out.push_back(a + t * (b - a));
    }
  });
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  std::string data = "../shared/data";
  int placements = 10;
  std::int64_t frames = 100;
  double length_m = 0.3, voxel_mm = 0.5, outlier_mm = 0.5;
  std::uint64_t seed = 2;  // the rig of bunny_chain_test
  bool keep = false;
  std::string cache;  // keep and reuse rendered datasets here
  // Diagnostics: the scanner's true calibration instead of the manifest's (not the figures).
  bool true_scanner_calibration = false;
  bool field_calibration = true;  // tracker 1 calibrated in the field first (header comment)
  // --centroid: 004's gray-weight centroid instead of the DoG parabola; --gaussian: the DoG's
  // detection with Gaussian peak interpolation on the raw profile (LineMethod::kDogGaussian);
  // --raw-peak: the DoG parabola corrected along the stripe towards the raw profile's peak
  // (LineMethod::kDogRawPeak).
  LineScannerOptions line_options;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--keep")
      keep = true;
    else if (a == "--centroid")
      line_options.extraction.method = LineMethod::kGrayCentroid;
    else if (a == "--gaussian")
      line_options.extraction.method = LineMethod::kDogGaussian;
    else if (a == "--raw-peak")
      line_options.extraction.method = LineMethod::kDogRawPeak;
    else if (a == "--no-field-calibration")
      field_calibration = false;
    else if (a == "--true-scanner-calibration")
      true_scanner_calibration = true;
    else if (i + 1 < argc && a == "--cache")
      cache = argv[++i];
    else if (i + 1 < argc && a == "--data")
      data = argv[++i];
    else if (i + 1 < argc && a == "--placements")
      placements = std::clamp(std::stoi(argv[++i]), 1, 10);
    else if (i + 1 < argc && a == "--frames")
      frames = std::stoll(argv[++i]);
    else if (i + 1 < argc && a == "--length-m")
      length_m = std::stod(argv[++i]);
    else if (i + 1 < argc && a == "--seed")
      seed = std::stoull(argv[++i]);
    else if (i + 1 < argc && a == "--voxel-mm")
      voxel_mm = std::stod(argv[++i]);
    else if (i + 1 < argc && a == "--outlier-mm")
      outlier_mm = std::stod(argv[++i]);
    else {
      std::fprintf(stderr, "ballbar_bench: unknown argument %s\n", a.c_str());
      return 2;
    }
  }
  if (frames < 20 || length_m <= 0 || voxel_mm <= 0 || outlier_mm <= 0) {
    std::fprintf(stderr,
                 "ballbar_bench: --frames >= 20, --length-m, --voxel-mm, --outlier-mm > 0\n");
    return 2;
  }
  const auto t_start = Clock::now();
  if (true_scanner_calibration) {
    bench::note("DIAGNOSTIC RUN: the scanner's true calibration, not the figures of the bench");
  }
  // The placements' settings (each then sets its own placement, motion and frames).
  bench::noteHandheldSimSettings(test::handheldChainSimConfig("ballbar", "", data));

  // A placement's simulator settings (the calibration dataset's too: same seed, same sweep, so
  // the same instrument and the same tracker placement rule).
  const auto simConfig = [&](const std::filesystem::path& dir, const Placement& pl) {
    sim::SimulationConfig c = test::handheldChainSimConfig("ballbar", dir, data);
    c.seed = seed;
    c.ballbar.bar_x_m = pl.x_m;
    c.ballbar.bar_y_m = pl.y_m;
    c.ballbar.bar_yaw_rad = pl.yaw_deg * std::numbers::pi / 180;
    // One steady pass over the bar (no hand wobble): the outbound half of the sweep.
    c.handheld.motion.sweep_length_m = length_m;
    c.handheld.motion.speed_m_per_s =
        2 * length_m / (2.0 * static_cast<double>(frames) / c.handheld.motion.frame_rate_hz);
    c.handheld.motion.wobble_deg = 0;
    c.max_frames = frames;
    return c;
  };
  // With --cache, each dataset is kept under a name of its settings and reused.
  const auto datasetDir = [&](const std::string& key) {
    return cache.empty() ? std::filesystem::temp_directory_path() /
                               ("adit-ballbar-" + std::to_string(::getpid()) + "-" + key)
                         : std::filesystem::path(cache) / key;
  };
  const auto render = [&](const sim::SimulationConfig& c) -> Status {
    const std::filesystem::path& dir = c.out_dir;
    if (!cache.empty() && DatasetReader::open(dir).isOk()) return Status::ok();
    std::error_code ec;
    std::filesystem::remove_all(dir, ec);  // a run cut short
    if (!cache.empty()) std::filesystem::create_directories(dir.parent_path(), ec);
    return sim::runSimulation(c);
  };
  const auto dropDataset = [&](const std::filesystem::path& dir) {
    if (!keep && cache.empty()) {
      std::error_code ec;
      std::filesystem::remove_all(dir, ec);
    }
  };

  // Tracker 1 calibrated once from the scanner's LED body (the header).
  std::optional<test::Tracker1Calibration> cal;
  if (field_calibration) {
    const auto t0 = Clock::now();
    const std::filesystem::path dir = datasetDir("calibration-seed" + std::to_string(seed));
    sim::SimulationConfig c = simConfig(dir, kPlacements[0]);
    c.motion = "calibration";
    c.max_frames = -1;
    c.handheld.render_scanner_frames = false;  // only tracker 1's LED images are needed
    c.handheld.render_tracker2_frames = false;
    if (Status s = render(c); !s) {
      std::fprintf(stderr, "ballbar_bench: calibration dataset: %s\n", s.toString().c_str());
      return 1;
    }
    auto calibrated = test::calibrateTracker1(dir);
    dropDataset(dir);
    if (!calibrated) {
      std::fprintf(stderr, "ballbar_bench: tracker 1 field calibration: %s\n",
                   calibrated.status().toString().c_str());
      return 1;
    }
    cal = std::move(*calibrated);
    const TrackerCalibrationResult& r = cal->result;
    bench::note(
        "tracker 1 field calibration: body found in %zu/%zu frames, %zu used, %zu LED images "
        "(%zu outliers), reprojection rms %.3f -> %.3f px, sigma0 %.3f px, smallest scaled "
        "eigenvalue %.2e, %d iterations, %.1f s",
        cal->body_frames, cal->steps, r.frames, r.observations, r.outliers, r.rms_before_px,
        r.rms_after_px, r.sigma0_px, r.smallest_eigenvalue, r.iterations,
        bench::seconds(t0, Clock::now()));
    std::string fixed;
    for (int k = 0; k < kRigParameterCount; ++k) {
      if (!r.estimated[static_cast<std::size_t>(k)]) {
        fixed +=
            std::string(fixed.empty() ? "" : ", ") + rigParameterName(static_cast<RigParameter>(k));
      }
    }
    bench::note("  fixed parameters: %s", fixed.empty() ? "none" : fixed.c_str());
    // Per parameter: the correction with its sigma, and (diagnostics, the truth) the manifest's
    // error and what is left after the calibration (focal scale relative, px, -, rad, m).
    const Eigen::VectorXd manifest_err = rigParameterDifference(cal->true_rig, cal->manifest_rig);
    const Eigen::VectorXd calibrated_err = rigParameterDifference(cal->true_rig, r.rig);
    for (int k = 0; k < kRigParameterCount; ++k) {
      bench::note(
          "  %-16s correction %+.3e  sigma %.1e%s  (truth: manifest error %+.3e, after %+.3e)",
          rigParameterName(static_cast<RigParameter>(k)), r.correction(k), r.sigma(k),
          r.estimated[static_cast<std::size_t>(k)] ? "" : " (fixed)", manifest_err(k),
          calibrated_err(k));
    }
  }

  double radius_err_max = 0, distance_err_max = 0, residual_max = 0;
  double radius_err_signed_sum = 0, distance_err_signed_sum = 0;
  double pose_err_max = 0;
  int fitted_placements = 0, failed = 0;
  std::optional<Eigen::Isometry3d> first_T_W_T1;  // tracker 1 at the first placement
  double tracker_shift_max_m = 0, tracker_turn_max_rad = 0;
  for (int p = 0; p < placements; ++p) {
    const Placement& pl = kPlacements[p];
    const std::string key = "placement" + std::to_string(p + 1) + "-seed" + std::to_string(seed) +
                            "-frames" + std::to_string(frames) + "-length" +
                            std::to_string(static_cast<int>(std::lround(length_m * 1e4)));
    const std::filesystem::path dir = datasetDir(key);
    const sim::SimulationConfig c = simConfig(dir, pl);
    const auto t0 = Clock::now();
    if (Status s = render(c); !s) {
      std::fprintf(stderr, "ballbar_bench: placement %d: %s\n", p + 1, s.toString().c_str());
      return 1;
    }
    const double render_s = bench::seconds(t0, Clock::now());
    if (cal) {
      // The calibration must be of this placement's instrument: the same perturbed tracker 1.
      auto reader = DatasetReader::open(dir);
      auto rig = reader ? reader->manifest().stereoRig("tracker1_stereo")
                        : StatusOr<StereoRig>(reader.status());
      if (!rig || rig->left.fx_px != cal->manifest_rig.left.fx_px ||
          rig->right.fx_px != cal->manifest_rig.right.fx_px ||
          rig->left.cx_px != cal->manifest_rig.left.cx_px ||
          rig->right.cx_px != cal->manifest_rig.right.cx_px ||
          !rig->T_L_R.isApprox(cal->manifest_rig.T_L_R, 0)) {
        std::fprintf(stderr,
                     "ballbar_bench: placement %d: tracker 1's manifest rig differs from the "
                     "calibration dataset's (%s)\n",
                     p + 1, rig ? "another instrument" : rig.status().toString().c_str());
        return 1;
      }
    }
    auto run = test::runHandheldChain(dir, line_options, true_scanner_calibration,
                                      cal ? &cal->result.rig : nullptr);
    dropDataset(dir);
    if (!run) {
      std::fprintf(stderr, "ballbar_bench: placement %d: %s\n", p + 1,
                   run.status().toString().c_str());
      return 1;
    }
    for (double e : run->position_error_m) pose_err_max = std::max(pose_err_max, e);
    if (!first_T_W_T1) first_T_W_T1 = run->true_T_W_T1;
    tracker_shift_max_m = std::max(
        tracker_shift_max_m, (run->true_T_W_T1.translation() - first_T_W_T1->translation()).norm());
    tracker_turn_max_rad = std::max(
        tracker_turn_max_rad,
        Eigen::AngleAxisd(run->true_T_W_T1.linear() * first_T_W_T1->linear().transpose()).angle());
    mapping::VolumeConfig vc;
    vc.voxel_size_m = 1e-3 * voxel_mm;
    vc.truncation_m = 4 * vc.voxel_size_m;
    vc.track_moments = false;
    mapping::TsdfVolume volume(vc);
    if (Status s = test::fuseHandheldLines(volume, *run, test::handheldIntegrationOptions()); !s) {
      std::fprintf(stderr, "ballbar_bench: fusion: %s\n", s.toString().c_str());
      return 1;
    }
    const std::vector<Eigen::Vector3d> surface = zeroCrossings(volume);
    // Diagnostics (information, not the figures): the raw line points posed by the chain and by
    // the true scanner poses, and the zero crossings of the lines fused with the true poses --
    // what the fusion, the chain's poses and the scanner's own calibration each contribute.
    std::vector<Eigen::Vector3d> raw_chain, raw_true;
    test::HandheldChainResult true_posed = *run;
    for (std::size_t i = 0; i < run->lines.size(); ++i) {
      const LineMeasurement& l = run->lines[i];
      for (const Eigen::Vector3f& q : l.points_S) {
        raw_chain.push_back(run->true_T_W_T1 * l.T_W_S * q.cast<double>());
        raw_true.push_back(run->true_T_W_S[i] * q.cast<double>());
      }
      true_posed.lines[i].T_W_S = run->true_T_W_T1.inverse() * run->true_T_W_S[i];
    }
    mapping::TsdfVolume volume_true(vc);
    if (Status s =
            test::fuseHandheldLines(volume_true, true_posed, test::handheldIntegrationOptions());
        !s) {
      std::fprintf(stderr, "ballbar_bench: fusion: %s\n", s.toString().c_str());
      return 1;
    }
    const std::vector<Eigen::Vector3d> surface_true = zeroCrossings(volume_true);
    // The truth of this placement (the same scene the simulator built).
    const sim::SceneDescription truth = sim::makeBallBarScene(c.ballbar);
    std::vector<SphereFit> fits;
    std::vector<Eigen::Vector3d> centres_true_poses;  // diagnostic: fused with the true poses
    for (const sim::SphereTruth& s : truth.truth.spheres) {
      // The ball's region: within r + 4 mm of its true centre (the chain's poses are off by a
      // few mm), above its lowest 3 mm (the foot, hidden from above, where the plate meets it).
      const auto region = [&](const std::vector<Eigen::Vector3d>& all) {
        std::vector<Eigen::Vector3d> pts;
        for (const Eigen::Vector3d& q : all) {
          if ((q - s.centre_W).norm() < s.radius_m + 4e-3 && q.z() > 3e-3) pts.push_back(q);
        }
        return pts;
      };
      SphereFitOptions fo;
      fo.outlier_sigma_factor = 5;
      fo.min_outlier_threshold_m = 1e-3 * outlier_mm;
      for (const auto& [what, all] : {std::pair<const char*, const std::vector<Eigen::Vector3d>*>{
                                          "raw points, chain poses", &raw_chain},
                                      {"raw points, true poses", &raw_true},
                                      {"fused, true poses", &surface_true}}) {
        const std::vector<Eigen::Vector3d> pts = region(*all);
        auto f = fitSphere(pts, fo);
        if (!f) continue;
        if (all == &surface_true) centres_true_poses.push_back(f->centre);
        bench::note(
            "  (diagnostic, %s: %zu points, radius error %+.4f mm, centre offset %.3f mm, rms "
            "%.4f mm, max |e| %.4f mm)",
            what, pts.size(), 1e3 * (f->radius_m - s.radius_m),
            1e3 * (f->centre - s.centre_W).norm(), 1e3 * f->rms_m, 1e3 * f->maxAbsResidual());
      }
      {
        // Raw points with the true poses against the TRUE sphere, by polar angle from the top:
        // where on the ball the scanner's points deviate.
        double sum[5] = {0, 0, 0, 0, 0};
        int cnt[5] = {0, 0, 0, 0, 0};
        for (const Eigen::Vector3d& q : region(raw_true)) {
          const Eigen::Vector3d v = q - s.centre_W;
          const double e = v.norm() - s.radius_m;
          if (std::abs(e) > 1e-3 * outlier_mm) continue;
          const double polar =
              std::acos(std::clamp(v.z() / v.norm(), -1.0, 1.0)) * 180 / std::numbers::pi;
          const int b = std::min(4, static_cast<int>(polar / 20));
          sum[b] += e;
          ++cnt[b];
        }
        bench::note(
            "  (diagnostic, raw points with true poses vs the true sphere, mean signed distance "
            "by polar angle 0-20/20-40/40-60/60-80/80+ deg: %+.3f (%d) %+.3f (%d) %+.3f (%d) "
            "%+.3f (%d) %+.3f (%d) mm)",
            cnt[0] ? 1e3 * sum[0] / cnt[0] : 0.0, cnt[0], cnt[1] ? 1e3 * sum[1] / cnt[1] : 0.0,
            cnt[1], cnt[2] ? 1e3 * sum[2] / cnt[2] : 0.0, cnt[2],
            cnt[3] ? 1e3 * sum[3] / cnt[3] : 0.0, cnt[3], cnt[4] ? 1e3 * sum[4] / cnt[4] : 0.0,
            cnt[4]);
      }
      const std::vector<Eigen::Vector3d> pts = region(surface);
      auto fit = fitSphere(pts, fo);
      if (!fit) {
        bench::note("placement %d %s: no fit (%zu points): %s", p + 1, s.name.c_str(), pts.size(),
                    fit.status().toString().c_str());
        break;
      }
      const double radius_err = fit->radius_m - s.radius_m;
      bench::note(
          "placement %d %s: %zu points (%zu used), radius %.4f mm (error %+.4f mm), centre "
          "offset %.3f mm, residual rms %.4f mm, max +%.4f / -%.4f mm",
          p + 1, s.name.c_str(), pts.size(), fit->used, 1e3 * fit->radius_m, 1e3 * radius_err,
          1e3 * (fit->centre - s.centre_W).norm(), 1e3 * fit->rms_m, 1e3 * fit->max_outside_m,
          1e3 * fit->max_inside_m);
      radius_err_max = std::max(radius_err_max, std::abs(radius_err));
      radius_err_signed_sum += radius_err;
      residual_max = std::max(residual_max, fit->maxAbsResidual());
      fits.push_back(std::move(*fit));
    }
    if (fits.size() != 2) {
      ++failed;
      continue;
    }
    if (centres_true_poses.size() == 2) {
      bench::note("  (diagnostic, fused with the true poses: centre distance error %+.4f mm)",
                  1e3 * ((centres_true_poses[1] - centres_true_poses[0]).norm() -
                         truth.truth.sphere_centre_distance_m));
    }
    const double d = (fits[1].centre - fits[0].centre).norm();
    const double d_err = d - truth.truth.sphere_centre_distance_m;
    distance_err_max = std::max(distance_err_max, std::abs(d_err));
    distance_err_signed_sum += d_err;
    ++fitted_placements;
    std::vector<double> pe = run->position_error_m;
    std::sort(pe.begin(), pe.end());
    double rot_max = 0;
    for (double r : run->rotation_error_rad) rot_max = std::max(rot_max, r);
    bench::note(
        "placement %d (bar at %.3f, %.3f m, %.0f deg): %zu/%zu poses, pose error median %.3f mm "
        "(min %.3f, max %.3f mm, rotation max %.4f deg); %zu line points, %zu zero crossings; "
        "centre distance %.4f mm (error %+.4f mm); rendered in %.1f s",
        p + 1, pl.x_m, pl.y_m, pl.yaw_deg, run->valid, run->steps,
        pe.empty() ? 0.0 : 1e3 * pe[pe.size() / 2], pe.empty() ? 0.0 : 1e3 * pe.front(),
        pe.empty() ? 0.0 : 1e3 * pe.back(), rot_max * 180 / std::numbers::pi, run->line_points,
        surface.size(), 1e3 * d, 1e3 * d_err, render_s);
  }
  bench::note(
      "tracker 1 across the placements (truth): position within %.3f mm, orientation within "
      "%.3f deg of the first placement's",
      1e3 * tracker_shift_max_m, tracker_turn_max_rad * 180 / std::numbers::pi);
  bench::note("total %.1f s", bench::seconds(t_start, Clock::now()));
  bench::Report report;
  const bool all = failed == 0 && fitted_placements == placements;
  report.atMost("radius_error_max_mm", all ? 1e3 * radius_err_max : 1e9, 0.03, 4);
  report.atMost("distance_error_max_mm", all ? 1e3 * distance_err_max : 1e9, 0.04, 4);
  report.atMost("fit_residual_max_mm", all ? 1e3 * residual_max : 1e9, 0.2, 4);
  report.info("radius_error_mean_mm",
              fitted_placements > 0 ? 1e3 * radius_err_signed_sum / (2.0 * fitted_placements) : 0,
              4);
  report.info("distance_error_mean_mm",
              fitted_placements > 0 ? 1e3 * distance_err_signed_sum / fitted_placements : 0, 4);
  report.info("placements", placements, 0);
  report.info("placements_failed", failed, 0);
  report.info("pose_error_max_mm", 1e3 * pose_err_max);
  report.info("field_calibration", field_calibration ? 1 : 0, 0);
  if (cal) report.info("tracker1_calibration_rms_after_px", cal->result.rms_after_px, 3);
  report.info("voxel_mm", voxel_mm, 2);
  report.print();
  return 0;
}
