// longrange_bench: the long-range tracking experiment of 000_ffe26f2a8e264b69.txt, Sect. 3.2.
// The simulator's handheld rig, motion "longrange" on the bare "hall" floor (nothing between the
// trackers and the scanner: "we suppose all LED markers can be seen during the moving process";
// the scanner's stripe images are not rendered): the scanner moves from 2 m to 16 m from
// tracker 1; tracker 2 stands 6 m down the line. The LED chain runs twice on the same frames:
// with both trackers (hand-over by emergence, 000 Sect. 2.2.2) and with tracker 1 alone; the
// tracking error E_t (mean change of the scanner's marker-graph edge lengths against the
// reference time) is reported at the distances of the paper's Fig. 8. The simulator runs with
// its default noise and calibration-error settings (printed). Ground truth is used only to
// score the poses (pose_error_* figures), never fed into the chain.
//   longrange_bench --data DIR [--dataset DIR (reuse a rendered run)] [--keep] [--seed N]
//                   [--scene hall] [--motion longrange] [--frames N] [--tracker-px WxH]
//                   [--et-min-leds N (E_t reference with N LEDs, 0 = all; default 6)]
//                   [--start-m S] [--length-m L] [--window T0] [--max-missed N]
//                   [--no-deblend] [--no-candidates] [--psf-centroid] [--no-temporal]
//                   [--temporal-window N] [--temporal-degree D] [--no-chi2-test]
//                   [--chi2-z Z] [--split-sigmas S] [--split-restart]
//                   [--verbose (a line per step)]
//                   [--diagnose (per step and tracker, with counts against the truth)]
#include <unistd.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <string>
#include <vector>

#include "adit/tracking/led_tracking.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "adit/tracking/tracker_chain.hpp"
#include "report.hpp"
#include "sim_dataset.hpp"

namespace {

using namespace adit;
using namespace adit::tracking;
using Clock = std::chrono::steady_clock;

struct RunResult {
  std::vector<ScannerPoseEstimate> poses;
  std::vector<double> distance_m;  // estimated |t| of T_T1_S (NaN when invalid)
  std::int64_t handover_stamp_ns = -1;
  double handover_jump_m = std::numeric_limits<double>::quiet_NaN();
  double handover_distance_m = std::numeric_limits<double>::quiet_NaN();
  std::size_t invalid = 0;
};

// Mean E_t over the valid steps whose distance from tracker 1 is within +-half of d.
double errorAt(const RunResult& r, double d, double half, int* count) {
  double sum = 0;
  int n = 0;
  for (std::size_t i = 0; i < r.poses.size(); ++i) {
    if (!r.poses[i].valid || !std::isfinite(r.poses[i].tracking_error_m)) continue;
    if (std::abs(r.distance_m[i] - d) > half) continue;
    sum += r.poses[i].tracking_error_m;
    ++n;
  }
  if (count) *count = n;
  return n > 0 ? sum / n : std::numeric_limits<double>::quiet_NaN();
}

// Diagnostics only (--diagnose): the scanner's true LEDs in W per stamp, from the simulator's
// ground_truth/leds_W.csv (never fed into the chain).
std::map<std::int64_t, std::vector<Eigen::Vector3d>> readTrueScannerLeds(
    const std::string& dataset_dir) {
  std::map<std::int64_t, std::vector<Eigen::Vector3d>> out;
  std::ifstream in(std::filesystem::path(dataset_dir) / "ground_truth" / "leds_W.csv");
  std::string line;
  std::getline(in, line);  // header
  while (std::getline(in, line)) {
    std::stringstream ss(line);
    std::string body, stamp, id, x, y, z;
    if (!std::getline(ss, body, ',') || body != "scanner") continue;
    std::getline(ss, stamp, ',');
    std::getline(ss, id, ',');
    std::getline(ss, x, ',');
    std::getline(ss, y, ',');
    std::getline(ss, z, ',');
    out[std::stoll(stamp)].emplace_back(std::stod(x), std::stod(y), std::stod(z));
  }
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  std::string data = "../shared/data", dataset_dir, scene = "hall";
  bool keep = false, verbose = false;
  std::uint64_t seed = 1;
  std::int64_t frames = -1;
  std::string motion = "longrange";
  // E_t's reference t0: the first step with this many of the scanner's LEDs identified (0: all,
  // as 000 Sect. 3.2 assumes). Not all: 2 m from tracker 1 the scanner's saturated LEDs that are
  // 6-7 px apart in a 5 MP image merge into one elongated blob (rejected), so only about 6 of
  // the 12 are ever seen apart there (measured with --diagnose against the truth); t0 = the
  // first step with at least the hand-over's 6, its graph the H edges among them.
  int et_min_leds = 6;
  double start_m = -1, length_m = -1;  // < 0: the simulator's defaults (2 m, 14 m)
  bool diagnose = false, deblend = true, candidates = true, psf_centroid = false;
  bool temporal = true;
  // The chi-square test of each blob's one-PSF fit (led_tracking.hpp, DeblendOptions::chi2_test);
  // the temporal filter's restart on a change between single and split centres is off (tried:
  // worse at 4 m and 8 m, led_tracking.hpp, restart_on_split_change).
  bool chi2_test = true, split_restart = false;
  double chi2_z = DeblendOptions{}.chi2_z;
  double split_sigmas = DeblendOptions{}.min_separation_sigmas;
  int temporal_window = TemporalFilterOptions{}.window_frames;
  int temporal_degree = TemporalFilterOptions{}.degree;
  int window_frames = LedTrackingOptions{}.window_frames;
  int max_missed = LedTrackingOptions{}.max_missed_frames;
  // The paper's trackers: 5-megapixel cameras behind 16 mm lenses, 50 deg FOV (000, Sect. 3).
  int tracker_w = 2592, tracker_h = 1944;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--keep")
      keep = true;
    else if (a == "--verbose")
      verbose = true;
    else if (a == "--no-deblend")
      deblend = false;
    else if (a == "--no-candidates")
      candidates = false;
    else if (a == "--psf-centroid")
      psf_centroid = true;
    else if (a == "--no-temporal")
      temporal = false;
    else if (a == "--no-chi2-test")
      chi2_test = false;
    else if (a == "--split-restart")
      split_restart = true;
    else if (i + 1 < argc && a == "--chi2-z")
      chi2_z = std::stod(argv[++i]);
    else if (i + 1 < argc && a == "--split-sigmas")
      split_sigmas = std::stod(argv[++i]);
    else if (a == "--diagnose")
      diagnose = verbose = true;
    else if (i + 1 < argc && a == "--start-m")
      start_m = std::stod(argv[++i]);
    else if (i + 1 < argc && a == "--length-m")
      length_m = std::stod(argv[++i]);
    else if (i + 1 < argc && a == "--data")
      data = argv[++i];
    else if (i + 1 < argc && a == "--dataset")
      dataset_dir = argv[++i];
    else if (i + 1 < argc && a == "--scene")
      scene = argv[++i];
    else if (i + 1 < argc && a == "--seed")
      seed = std::stoull(argv[++i]);
    else if (i + 1 < argc && a == "--temporal-window")
      temporal_window = std::stoi(argv[++i]);
    else if (i + 1 < argc && a == "--temporal-degree")
      temporal_degree = std::stoi(argv[++i]);
    else if (i + 1 < argc && a == "--window")
      window_frames = std::stoi(argv[++i]);
    else if (i + 1 < argc && a == "--max-missed")
      max_missed = std::stoi(argv[++i]);
    else if (i + 1 < argc && a == "--et-min-leds")
      et_min_leds = std::stoi(argv[++i]);
    else if (i + 1 < argc && a == "--motion")
      motion = argv[++i];
    else if (i + 1 < argc && a == "--frames")
      frames = std::stoll(argv[++i]);
    else if (i + 1 < argc && a == "--tracker-px") {
      if (std::sscanf(argv[++i], "%dx%d", &tracker_w, &tracker_h) != 2) {
        std::fprintf(stderr, "longrange_bench: --tracker-px WxH\n");
        return 2;
      }
    } else {
      std::fprintf(stderr, "longrange_bench: unknown argument %s\n", a.c_str());
      return 2;
    }
  }
  sim::SimulationConfig sc;
  sc.scene = scene;
  sc.rig = "handheld";
  sc.motion = motion;
  sc.data_dir = data;
  sc.seed = seed;
  sc.max_frames = frames;
  // Only the trackers' LED images are used here: the scanner's stripe images are not rendered.
  sc.handheld.render_scanner_frames = false;
  sc.handheld.tracker.width_px = tracker_w;
  sc.handheld.tracker.height_px = tracker_h;
  if (start_m >= 0) sc.handheld.motion.long_range_start_m = start_m;
  if (length_m > 0) sc.handheld.motion.long_range_length_m = length_m;
  auto ds = bench::openOrRenderDataset("longrange", dataset_dir, sc);
  if (!ds) {
    std::fprintf(stderr, "longrange_bench: %s\n", ds.status().toString().c_str());
    return 1;
  }
  DatasetReader* reader = &ds->reader;
  const bool rendered = ds->rendered;
  dataset_dir = ds->dir;
  const DatasetManifest& m = reader->manifest();
  bench::noteHandheldSimSettings(sc);

  const MarkerBody* scanner_leds = m.findMarkerBody("scanner_leds");
  const MarkerBody* t2_leds = m.findMarkerBody("tracker2_leds");
  auto rig1 = m.stereoRig("tracker1_stereo");
  auto rig2 = m.stereoRig("tracker2_stereo");
  if (!scanner_leds || !t2_leds || !rig1 || !rig2) {
    std::fprintf(stderr, "longrange_bench: dataset lacks the handheld rig's bodies or rigs\n");
    return 1;
  }
  const auto* rect1 = m.findRig("tracker1_stereo");
  const auto* rect2 = m.findRig("tracker2_stereo");
  // The rigs are the manifest's "calibrated" ones, with the simulator's default calibration
  // errors. No field calibration (calibrateTrackerWithBody): E_t compares edge lengths, which
  // tracker 2's errors set at 14 m, and no calibration dataset exists in tracker 2's view.
  bench::note("  tracker calibration: the dataset's rigs as calibrated (no field calibration)");
  LedTrackingOptions led_options;
  // The LEDs are 2-16 m away, faint beyond a few metres: the Gaussian-weighted centroid
  // (led_tracking.hpp) is the better estimator there.
  led_options.gaussian_centroid_iterations = 10;
  // Far away the scanner's LEDs come within a few pixels of each other and merge at the
  // detection threshold: split such blobs by a k-PSF fit (led_tracking.hpp, DeblendOptions).
  led_options.deblend.enabled = deblend;
  led_options.deblend.psf_centroid = psf_centroid;
  if (psf_centroid) bench::note("  LED centres of unsplit blobs: one-PSF fit");
  // Each blob's one-PSF fit tested against the sensor's noise (the trackers' read noise as their
  // noise calibration gives it: the dataset's stated sensor setting; the image's own MAD
  // estimate is 1.48 DN for 1 DN on 8-bit pixels): merged blobs split or dropped.
  led_options.deblend.chi2_test = deblend && chi2_test;
  led_options.deblend.chi2_z = chi2_z;
  led_options.deblend.min_separation_sigmas = split_sigmas;
  for (const auto& [key, value] : m.metadata)
    if (key == "sim.led.read_noise_dn") led_options.deblend.noise_dn = std::stod(value);
  if (led_options.deblend.chi2_test)
    bench::note(
        "  LED blobs: one-PSF chi-square test (read noise %.2f DN, z %.2f), merged ones "
        "split (components %.1f sigma apart) or dropped",
        led_options.deblend.noise_dn, led_options.deblend.chi2_z,
        led_options.deblend.min_separation_sigmas);
  led_options.temporal.restart_on_split_change =
      temporal && split_restart && led_options.deblend.chi2_test;
  // The matched LEDs' points filtered over time (led_tracking.hpp, TemporalFilterOptions): the
  // per-frame centroid noise sets E_t far away, and the hand's motion is smooth over seconds.
  led_options.temporal.enabled = temporal;
  led_options.temporal.window_frames = temporal_window;
  led_options.temporal.degree = temporal_degree;
  if (temporal)
    bench::note("  LED points: causal degree-%d fit over the last %d frames (gate chi2 %.2f)",
                led_options.temporal.degree, led_options.temporal.window_frames,
                led_options.temporal.gate_chi2);
  else
    bench::note("  LED points: each frame on its own (--no-temporal)");
  // Ambiguous same-row pairs are reported, and the chain resolves them by the predicted pose.
  led_options.report_candidates = candidates;
  bench::note("  LED deblending: %s", deblend ? "on (k <= 3 PSFs per merged blob)" : "off");
  led_options.window_frames = window_frames;
  led_options.max_missed_frames = max_missed;
  bench::note("  LED tracking: descriptor window T0 %d frames, tracks end after %d missed frames",
              led_options.window_frames, led_options.max_missed_frames);
  auto led1 = LedStereoTracker::create(*rig1, *rect1->rectification, led_options);
  auto led2 = LedStereoTracker::create(*rig2, *rect2->rectification, led_options);
  if (!led1 || !led2) {
    std::fprintf(stderr, "longrange_bench: %s\n",
                 (!led1 ? led1.status() : led2.status()).toString().c_str());
    return 1;
  }
  TrackerChainOptions chain_options;
  chain_options.tracking_error_min_leds = et_min_leds;
  chain_options.predict_candidates = candidates;
  bench::note("  chain: ambiguous stereo pairs resolved by the predicted pose: %s",
              candidates ? "on" : "off");
  bench::note("  chain: E_t reference at the first step with %s of the scanner's LEDs identified",
              et_min_leds > 0 ? std::to_string(et_min_leds).c_str() : "all");
  auto two = TrackerChain::create(scanner_leds->markers_B, {t2_leds->markers_B}, chain_options);
  auto one = TrackerChain::create(scanner_leds->markers_B, {}, chain_options);
  if (!two || !one) {
    std::fprintf(stderr, "longrange_bench: chain: %s\n", two.status().toString().c_str());
    return 1;
  }
  const std::vector<FrameRecord>* idx = reader->frames("tracker1_left");
  const std::size_t steps = idx->size();
  // Ground truth for scoring only.
  const std::vector<GroundTruthPose> gt_S = reader->groundTruthPoses("scanner");
  const std::vector<GroundTruthPose> gt_T1 = reader->groundTruthPoses("tracker1");
  const std::vector<GroundTruthPose> gt_T2 = reader->groundTruthPoses("tracker2");

  const auto true_leds_W = diagnose ? readTrueScannerLeds(dataset_dir)
                                    : std::map<std::int64_t, std::vector<Eigen::Vector3d>>{};
  std::vector<Eigen::Vector3d> t2_leds_W;  // tracker 2's LEDs (control points), diagnostics
  for (const auto& cp : m.ground_truth.control_points)
    if (cp.id.rfind("tracker2_led", 0) == 0) t2_leds_W.push_back(cp.p_W);

  RunResult r2, r1;
  std::size_t t1_leds_total = 0, t2_leds_total = 0;
  std::size_t split_total = 0, merged_total = 0, dropped_total = 0;  // blobs, both trackers
  double max_pose_err2 = 0, max_pose_err1 = 0, sum_pose_err2 = 0, sum_pose_err1 = 0;
  std::size_t n_pose2 = 0, n_pose1 = 0;
  const auto t_run = Clock::now();
  double led_seconds = 0, chain_seconds = 0;
  for (std::size_t k = 0; k < steps; ++k) {
    auto l1 = reader->readFrame("tracker1_left", k), r1f = reader->readFrame("tracker1_right", k);
    auto l2 = reader->readFrame("tracker2_left", k), r2f = reader->readFrame("tracker2_right", k);
    if (!l1 || !r1f || !l2 || !r2f) {
      std::fprintf(stderr, "longrange_bench: cannot read frame %zu\n", k);
      return 1;
    }
    const auto ta = Clock::now();
    auto f1 = led1->process(l1->stamp_ns, l1->image, r1f->image);
    auto f2 = led2->process(l2->stamp_ns, l2->image, r2f->image);
    const auto tb = Clock::now();
    if (!f1 || !f2) {
      std::fprintf(stderr, "longrange_bench: %s\n",
                   (!f1 ? f1.status() : f2.status()).toString().c_str());
      return 1;
    }
    t1_leds_total += f1->leds.size();
    t2_leds_total += f2->leds.size();
    for (const LedFrame* f : {&*f1, &*f2}) {
      split_total += f->split_blobs;
      merged_total += f->merged_blobs;
      dropped_total += f->dropped_blobs;
    }
    auto p2 = two->update(l1->stamp_ns, {&*f1, &*f2});
    auto p1 = one->update(l1->stamp_ns, {&*f1});
    chain_seconds += std::chrono::duration<double>(Clock::now() - tb).count();
    led_seconds += std::chrono::duration<double>(tb - ta).count();
    if (!p2 || !p1) {
      std::fprintf(stderr, "longrange_bench: %s\n",
                   (!p2 ? p2.status() : p1.status()).toString().c_str());
      return 1;
    }
    // Score against the truth: T_T1_S vs T_W_T1^-1 T_W_S.
    const Eigen::Isometry3d T_T1_S_true = gt_T1[k].T_W_S.inverse() * gt_S[k].T_W_S;
    for (int which = 0; which < 2; ++which) {
      RunResult& rr = which == 0 ? r2 : r1;
      const ScannerPoseEstimate& p = which == 0 ? *p2 : *p1;
      rr.poses.push_back(p);
      rr.distance_m.push_back(p.valid ? p.T_T1_S.T.translation().norm()
                                      : std::numeric_limits<double>::quiet_NaN());
      if (!p.valid) {
        ++rr.invalid;
        continue;
      }
      const double e = (p.T_T1_S.T.translation() - T_T1_S_true.translation()).norm();
      (which == 0 ? max_pose_err2 : max_pose_err1) =
          std::max(which == 0 ? max_pose_err2 : max_pose_err1, e);
      (which == 0 ? sum_pose_err2 : sum_pose_err1) += e;
      ++(which == 0 ? n_pose2 : n_pose1);
      if (which == 0 && p.handed_over) {
        rr.handover_stamp_ns = p.stamp_ns;
        rr.handover_jump_m = p.handover_jump_m;
        rr.handover_distance_m = rr.distance_m.back();
      }
    }
    if (diagnose) {
      // Per tracker: blobs, live tracks, matched LEDs, ambiguous left tracks, the estimated row
      // offset, and the row differences y_l - y_r of every left/right track pair seen now whose
      // rows are within 3 px (the calibration's true residual offset shows as their mode).
      for (int t = 0; t < 2; ++t) {
        const LedStereoTracker& lt = t == 0 ? *led1 : *led2;
        const LedFrame& f = t == 0 ? *f1 : *f2;
        std::string dys;
        std::size_t aged = 0;
        for (const auto& l : lt.leftTracks()) {
          if (!l.seenAt(f.frame_index)) continue;
          if (l.samples.size() >= 5) ++aged;
          for (const auto& r : lt.rightTracks()) {
            if (!r.seenAt(f.frame_index)) continue;
            const double dy = l.samples.back().px.y() - r.samples.back().px.y();
            const double dx = l.samples.back().px.x() - r.samples.back().px.x();
            if (std::abs(dy) < 3.0 && dx > 0) {
              char b[32];
              std::snprintf(b, sizeof(b), " %.2f", dy);
              dys += b;
            }
          }
        }
        // Against the truth: the scanner's LEDs that are apart from every other LED by at least
        // 3 px in both images (separable), those triangulated (an observation within 30 mm of the
        // true LED) and the observations near no true LED (wrong pairs).
        int separable = 0, hit = 0, wrong = 0;
        std::string seps;  // per scanner LED: the nearest other LED in either image (px)
        std::string errs;
        const auto it_true = true_leds_W.find(l1->stamp_ns);
        if (it_true != true_leds_W.end()) {
          const Eigen::Isometry3d T_T_W = (t == 0 ? gt_T1[k] : gt_T2[k]).T_W_S.inverse();
          const StereoRig& rig = t == 0 ? *rig1 : *rig2;
          std::vector<Eigen::Vector3d> all_T, scan_T;
          for (const auto& p : it_true->second) scan_T.push_back(T_T_W * p);
          all_T = scan_T;
          if (t == 0)
            for (const auto& p : t2_leds_W) all_T.push_back(T_T_W * p);
          const auto px = [&](const Eigen::Vector3d& p, int cam) {
            return cam == 0 ? rig.left.project(p) : rig.right.project(rig.T_L_R.inverse() * p);
          };
          for (std::size_t i = 0; i < scan_T.size(); ++i) {
            double sep = 1e9;
            for (int cam = 0; cam < 2; ++cam)
              for (std::size_t j = 0; j < all_T.size(); ++j)
                if (j != i) sep = std::min(sep, (px(scan_T[i], cam) - px(all_T[j], cam)).norm());
            separable += sep >= 3.0 ? 1 : 0;
            char b[16];
            std::snprintf(b, sizeof(b), " %.1f", sep);
            seps += b;
            for (const auto& o : f.leds)
              if ((o.p_T - scan_T[i]).norm() < 0.03) {
                ++hit;
                break;
              }
          }
          for (const auto& o : f.leds) {
            double best = 1e9;
            for (const auto& p : all_T) best = std::min(best, (o.p_T - p).norm());
            wrong += best > 0.03 ? 1 : 0;
          }
          // Per scanner LED triangulated: its error against the truth less the mean error of
          // them all (what edge lengths see; the common offset is calibration), mm, '*' = from a
          // split blob.
          std::vector<std::pair<std::size_t, const LedObservation*>> found;
          Eigen::Vector3d mean_err = Eigen::Vector3d::Zero();
          for (std::size_t i = 0; i < scan_T.size(); ++i)
            for (const auto& o : f.leds)
              if ((o.p_T - scan_T[i]).norm() < 0.03) {
                found.emplace_back(i, &o);
                mean_err += o.p_T - scan_T[i];
                break;
              }
          if (!found.empty()) mean_err /= static_cast<double>(found.size());
          for (const auto& [i, o] : found) {
            char b[32];
            std::snprintf(b, sizeof(b), " %zu:%.2f%s", i,
                          1e3 * (o->p_T - scan_T[i] - mean_err).norm(), o->from_split ? "*" : "");
            errs += b;
          }
        }
        std::string rej;  // blob rejections per image (too small, large, border, elongated)
        for (const cv::Mat* img : t == 0 ? std::array<const cv::Mat*, 2>{&l1->image, &r1f->image}
                                         : std::array<const cv::Mat*, 2>{&l2->image, &r2f->image}) {
          auto bd = detectBlobs(*img, lt.options().blobs);
          if (!bd) continue;
          char b[64];
          std::snprintf(b, sizeof(b), " %zu/%zu/%zu/%zu", bd->rejected[0], bd->rejected[1],
                        bd->rejected[2], bd->rejected[3]);
          rej += b;
        }
        bench::note(
            "  diag t%d: rejected%s split %zu->%zu merged %zu dropped %zu blobs %zu/%zu tracks "
            "%zu/%zu (left aged>=5: "
            "%zu) leds %zu "
            "ambiguous %zu "
            "rejected_depth %zu filter resets %zu row_offset %.3f px; truth: scanner separable %d "
            "triangulated %d, "
            "wrong pairs %d; separation px:%s; led err mm:%s; dy:%s",
            t + 1, rej.c_str(), f.split_blobs, f.split_components, f.merged_blobs, f.dropped_blobs,
            f.left_blobs, f.right_blobs, f.left_tracks, f.right_tracks, aged, f.leds.size(),
            f.ambiguous, f.rejected_depth, f.filter_resets, lt.rowOffsetPx(), separable, hit, wrong,
            seps.c_str(), errs.c_str(), dys.c_str());
      }
    }
    if (k % 30 == 0 || p2->handed_over || verbose) {
      bench::note(
          "step %3zu: d %.2f m, t1 %zu leds (id %d), t2 %zu leds (id %d), working %zu, "
          "E_t two %.3f mm one %.3f mm, pose err two %.2f mm one %.2f mm%s",
          k, r2.distance_m.back(), f1->leds.size(), p2->identified[0], f2->leds.size(),
          p2->identified[1], p2->working_tracker, 1e3 * p2->tracking_error_m,
          1e3 * p1->tracking_error_m,
          p2->valid ? 1e3 * (p2->T_T1_S.T.translation() - T_T1_S_true.translation()).norm() : NAN,
          p1->valid ? 1e3 * (p1->T_T1_S.T.translation() - T_T1_S_true.translation()).norm() : NAN,
          p2->handed_over ? "  <- hand-over" : "");
    }
  }
  const double wall = std::chrono::duration<double>(Clock::now() - t_run).count();
  bench::note(
      "processed %zu steps in %.1f s (LED tracking %.2f ms/step for both trackers, chains "
      "%.2f ms/step)",
      steps, wall, 1e3 * led_seconds / static_cast<double>(steps),
      1e3 * chain_seconds / static_cast<double>(steps));
  bench::note(
      "blobs (4 images per step): %zu split, %zu dropped as unresolved; %zu failed the "
      "one-PSF chi-square test",
      split_total, dropped_total, merged_total);
  bench::note("distance  E_t two trackers (mm)  E_t one tracker (mm)");
  for (int d = 2; d <= 16; ++d) {
    int n2 = 0, n1 = 0;
    const double e2 = errorAt(r2, d, 0.25, &n2), e1 = errorAt(r1, d, 0.25, &n1);
    bench::note("  %2d m    %8.3f (%2d steps)      %8.3f (%2d steps)", d, 1e3 * e2, n2, 1e3 * e1,
                n1);
  }
  if (rendered && !keep) std::filesystem::remove_all(dataset_dir);
  if (rendered && keep) bench::note("dataset kept: %s", dataset_dir.c_str());

  int n2 = 0, n1 = 0;
  const double e2 = 1e3 * errorAt(r2, 14.0, 0.25, &n2);
  const double e1 = 1e3 * errorAt(r1, 14.0, 0.25, &n1);
  // A figure without a step to average prints nan (and "MISSED" where it has a target), with a
  // line saying why, instead of a stand-in number that reads like a measurement.
  const auto whyNot = [&](const char* name, const RunResult& r, int n) {
    if (n > 0) return;
    std::size_t valid_near = 0;
    for (std::size_t i = 0; i < r.poses.size(); ++i)
      if (r.poses[i].valid && std::abs(r.distance_m[i] - 14.0) <= 0.25) ++valid_near;
    bench::note(
        "%s: not measurable: no step with a pose and an E_t within 0.25 m of 14 m (%zu valid "
        "poses there, %zu of %zu steps without a pose; the working tracker identifies fewer "
        "than %d of the scanner's LEDs there)",
        name, valid_near, r.invalid, r.poses.size(), chain_options.fit.min_leds);
  };
  whyNot("tracking_error_mm_at_14m_two_trackers", r2, n2);
  whyNot("tracking_error_mm_at_14m_one_tracker", r1, n1);
  if (n2 == 0 || n1 == 0)
    bench::note("two_over_one: not measurable: %s", n1 == 0 && n2 == 0 ? "neither 14 m figure is"
                                                    : n1 == 0
                                                        ? "the one-tracker 14 m figure is not"
                                                        : "the two-tracker 14 m figure is not");
  const double kNan = std::numeric_limits<double>::quiet_NaN();
  bench::Report report;
  report.atMost("tracking_error_mm_at_14m_two_trackers", n2 > 0 ? e2 : kNan, 0.5);
  report.info("tracking_error_mm_at_14m_one_tracker", n1 > 0 ? e1 : kNan);
  report.atMost("two_over_one", n2 > 0 && n1 > 0 ? e2 / e1 : kNan, 0.5);
  report.info("tracking_error_mm_at_16m_two_trackers", 1e3 * errorAt(r2, 16.0, 0.25, nullptr));
  report.info("tracking_error_mm_at_16m_one_tracker", 1e3 * errorAt(r1, 16.0, 0.25, nullptr));
  report.info("tracking_error_mm_mean_two_trackers", 1e3 * two->trackingError().mean_m);
  report.info("tracking_error_mm_mean_one_tracker", 1e3 * one->trackingError().mean_m);
  report.info("handover_distance_m", r2.handover_distance_m, 2);
  report.info("handover_jump_mm", 1e3 * r2.handover_jump_m);
  report.info("pose_error_mm_mean_two_trackers",
              n_pose2 ? 1e3 * sum_pose_err2 / static_cast<double>(n_pose2) : kNan);
  report.info("pose_error_mm_max_two_trackers", n_pose2 ? 1e3 * max_pose_err2 : kNan);
  report.info("pose_error_mm_mean_one_tracker",
              n_pose1 ? 1e3 * sum_pose_err1 / static_cast<double>(n_pose1) : kNan);
  report.info("pose_error_mm_max_one_tracker", n_pose1 ? 1e3 * max_pose_err1 : kNan);
  report.info("invalid_steps_two_trackers", static_cast<double>(r2.invalid), 0);
  report.info("invalid_steps_one_tracker", static_cast<double>(r1.invalid), 0);
  report.print();
  return 0;
}
