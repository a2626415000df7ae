// vo_speed: throughput of adit's stereo visual odometry -- rectification, stereo depth, feature
// matching against the reference view, RANSAC pose, fusion into the map -- per stereo pair at
// 640x480 on the machine's two cores, with stock OpenCV SGBM alone on the same rectified pairs
// as the peer from the same run (bench/run vo_speed).
//
// Input: the two-rig vehicle of 002_520b8a1c6b683a35.txt driving into the simulated Edgar mine
// at 0.4 m/s, 7 frames/s, rendered in-process before timing (simulator-default noise; the
// tracker gets the true calibration, as speed does not depend on it).
// Figures: frames_per_s = frame sets per second = the rate each rig's stream is kept up with
// (target 15; 002 ran at 7); pairs_per_s = stereo pairs per second (both rigs);
// opencv_sgbm_pairs_per_s = cv::StereoSGBM (MODE_SGBM, the tracker's horopter, block 5, P1/P2 =
// 8/32 b^2, uniqueness 10, speckle 100/32) compute() per rectified pair, serially.
// A/B switches for the tracker's dense matching (defaults: StereoMatchingOptions' own):
// --matcher sgbm|sad, --sgbm-mode 5path|3way|8path|hh4, --lr-source mirrored|sgbm,
// --probe-range / --narrow-right / --lazy-right-refine on|off (StereoMatchingOptions'
// probe_search_range, lr_narrow_right_search, lr_refine_where_decisive);
// --no-peer skips the peer (for perf record of the tracker alone).
#include <tbb/global_control.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <filesystem>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <thread>
#include <vector>

#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/sources/sim/renderer.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "adit/tracking/sources/sim/vehicle.hpp"
#include "adit/tracking/stereo_depth.hpp"
#include "adit/tracking/visual_odometry.hpp"
#include "report.hpp"
#include "stereo_flags.hpp"

namespace {

namespace fs = std::filesystem;
using namespace adit;
using namespace adit::tracking;
using Clock = std::chrono::steady_clock;
using bench::cpuSeconds;
using bench::loadAverage;
using bench::seconds;

// Process CPU time (all threads), seconds.
}  // namespace

int main(int argc, char** argv) {
  fs::path data = "/work/shared/data";
  std::string scene_name = "edgar";
  int frames = 60, warmup = 5, width = 640, height = 480;
  bool peer = true;
  // Switches of computeDisparity's speed-ups (defaults: StereoMatchingOptions' own).
  int probe = -1, narrow_right = -1, lazy_right = -1;
  const auto onOff = [](const char* v) { return std::strcmp(v, "on") == 0 ? 1 : 0; };
  // Stereo variants for A/B runs in one binary (defaults: StereoMatchingOptions' own).
  const char* lr_source = nullptr;
  const char* sgbm_mode = nullptr;
  const char* matcher = nullptr;
  for (int i = 1; i < argc; ++i) {
    const auto arg = [&](const char* name) {
      return std::strcmp(argv[i], name) == 0 && i + 1 < argc;
    };
    if (arg("--data"))
      data = argv[++i];
    else if (arg("--scene"))
      scene_name = argv[++i];
    else if (arg("--frames"))
      frames = std::atoi(argv[++i]);
    else if (arg("--warmup"))
      warmup = std::atoi(argv[++i]);
    else if (arg("--width"))
      width = std::atoi(argv[++i]);
    else if (arg("--height"))
      height = std::atoi(argv[++i]);
    else if (arg("--lr-source"))
      lr_source = argv[++i];
    else if (arg("--sgbm-mode"))
      sgbm_mode = argv[++i];
    else if (arg("--matcher"))
      matcher = argv[++i];
    else if (arg("--probe-range"))
      probe = onOff(argv[++i]);
    else if (arg("--narrow-right"))
      narrow_right = onOff(argv[++i]);
    else if (arg("--lazy-right-refine"))
      lazy_right = onOff(argv[++i]);
    else if (std::strcmp(argv[i], "--no-peer") == 0)
      peer = false;  // for profiling the tracker alone (perf record)
    else {
      std::fprintf(stderr,
                   "usage: vo_speed_bench [--data DIR] [--scene NAME] [--frames N] [--warmup N] "
                   "[--width W] [--height H] [--no-peer] [--lr-source mirrored|sgbm] "
                   "[--sgbm-mode 5path|3way|8path|hh4] [--matcher sgbm|sad] [--probe-range on|off] "
                   "[--narrow-right on|off] [--lazy-right-refine on|off]\n");
      return 2;
    }
  }
  if (frames < 1 || warmup < 1 || width < 64 || height < 64) {
    std::fprintf(stderr, "vo_speed: bad --frames / --warmup / --width / --height\n");
    return 2;
  }
  const unsigned cores = std::max(1u, std::thread::hardware_concurrency());
  tbb::global_control threads(tbb::global_control::max_allowed_parallelism, cores);

  auto named = sim::makeNamedScene(scene_name, data);
  if (!named) {
    std::fprintf(stderr, "vo_speed: %s\n", named.status().toString().c_str());
    return 1;
  }
  auto scene = sim::Scene::create(named->description);
  if (!scene) {
    std::fprintf(stderr, "vo_speed: %s\n", scene.status().toString().c_str());
    return 1;
  }
  sim::RenderConfig render = named->render;
  render.want_depth = false;
  const sim::Renderer renderer(*scene, render);
  sim::VehicleRigConfig rig_config;
  rig_config.width_px = width;
  rig_config.height_px = height;
  const sim::VehicleRig vehicle = sim::makeVehicleRig(rig_config);
  sim::MotionConfig motion;  // 0.4 m/s, 7 frames/s
  motion.reverse_back = false;
  auto trajectory = sim::makeOutAndBack(named->route_W, motion);
  if (!trajectory) {
    std::fprintf(stderr, "vo_speed: %s\n", trajectory.status().toString().c_str());
    return 1;
  }
  const int total = std::min<int>(warmup + frames, static_cast<int>(trajectory->T_W_V.size()));
  std::fprintf(stderr, "vo_speed: rendering %d frame sets (%dx%d, 2 rigs)\n", total, width, height);
  std::vector<StereoFrameSet> sets;
  for (int k = 0; k < total; ++k) {
    StereoFrameSet set;
    const auto ku = static_cast<std::size_t>(k);
    set.stamp_ns = trajectory->stamp_ns[ku];
    for (std::size_t r = 0; r < vehicle.rigs.size(); ++r) {
      auto images = renderer.renderStereo(vehicle.rigs[r], trajectory->T_W_V[ku] * vehicle.T_V_L[r],
                                          1000 * ku + r);
      if (!images) {
        std::fprintf(stderr, "vo_speed: %s\n", images.status().toString().c_str());
        return 1;
      }
      set.left.push_back(images->first.image);
      set.right.push_back(images->second.image);
    }
    sets.push_back(std::move(set));
  }

  VisualOdometryConfig config;
  for (std::size_t r = 0; r < vehicle.rigs.size(); ++r)
    config.rigs.push_back({vehicle.rigs[r], vehicle.T_V_L[r]});
  config.T_W_B_start = trajectory->T_W_V.front();
  config.stereo.fill_holes = false;  // the horopter: from each rig's geometry (defaults)
  if (lr_source != nullptr) {
    if (std::strcmp(lr_source, "mirrored") == 0)
      config.stereo.lr_source = LeftRightSource::kMirroredPair;
    else if (std::strcmp(lr_source, "sgbm") == 0)
      config.stereo.lr_source = LeftRightSource::kSemiGlobalCosts;
    else {
      std::fprintf(stderr, "vo_speed: --lr-source must be mirrored or sgbm\n");
      return 2;
    }
  }
  if (matcher != nullptr) {
    if (std::strcmp(matcher, "sgbm") == 0)
      config.stereo.matcher = StereoMatcherKind::kSemiGlobal;
    else if (std::strcmp(matcher, "sad") == 0)
      config.stereo.matcher = StereoMatcherKind::kBlockSad;
    else {
      std::fprintf(stderr, "vo_speed: --matcher must be sgbm or sad\n");
      return 2;
    }
  }
  if (sgbm_mode != nullptr) {
    const auto mode = bench::sgbmModeFromName(sgbm_mode);
    if (!mode) {
      std::fprintf(stderr, "vo_speed: --sgbm-mode must be 5path, 3way, 8path or hh4\n");
      return 2;
    }
    config.stereo.sgbm_mode = *mode;
  }
  if (probe >= 0) config.stereo.probe_search_range = probe == 1;
  if (narrow_right >= 0) config.stereo.lr_narrow_right_search = narrow_right == 1;
  if (lazy_right >= 0) config.stereo.lr_refine_where_decisive = lazy_right == 1;
  mapping::VolumeConfig vc;
  vc.voxel_size_m = 0.0625;  // 002 Sect. III
  vc.truncation_m = 0.25;
  mapping::TsdfVolume volume(vc);
  mapping::KeyframeStore keyframes;
  LocalTrackingMap map(&volume, &keyframes, config.max_depth_m);
  auto vo = VisualOdometry::create(config, &map);
  if (!vo) {
    std::fprintf(stderr, "vo_speed: %s\n", vo.status().toString().c_str());
    return 1;
  }
  Clock::time_point t_start;
  double cpu_start = 0;
  const double load_start = loadAverage();
  std::size_t lost = 0;
  for (int k = 0; k < total; ++k) {
    if (k == warmup) {
      t_start = Clock::now();
      cpu_start = cpuSeconds();
    }
    auto tracked = (*vo)->process(sets[static_cast<std::size_t>(k)]);
    if (!tracked) {
      std::fprintf(stderr, "vo_speed: frame %d: %s\n", k, tracked.status().toString().c_str());
      return 1;
    }
    if (k >= warmup && tracked->state == TrackingState::kLost) ++lost;
  }
  const double vo_s = seconds(t_start, Clock::now());
  const double vo_cpu_s = cpuSeconds() - cpu_start;
  const int timed = total - warmup;

  // The peer: stock OpenCV SGBM on the same rectified pairs (rectification not timed).
  std::vector<StereoRectifier> rectifiers;
  for (const auto& rig : vehicle.rigs) {
    auto r = StereoRectifier::create(rig);
    if (!r) {
      std::fprintf(stderr, "vo_speed: %s\n", r.status().toString().c_str());
      return 1;
    }
    rectifiers.push_back(std::move(*r));
  }
  std::vector<std::pair<cv::Mat, cv::Mat>> pairs;
  for (int k = warmup; k < total; ++k)
    for (std::size_t r = 0; r < rectifiers.size(); ++r) {
      cv::Mat l, rr;
      const StereoFrameSet& set = sets[static_cast<std::size_t>(k)];
      if (Status s = rectifiers[r].rectify(set.left[r], set.right[r], &l, &rr); !s) {
        std::fprintf(stderr, "vo_speed: %s\n", s.toString().c_str());
        return 1;
      }
      pairs.emplace_back(l, rr);
    }
  // The peer searches the same horopter as the tracker (rig 0's, from the depth range).
  auto horopter = stereoOptionsForDepthRange(config.stereo, rectifiers.front().geometry(),
                                             config.min_depth_m, config.max_depth_m);
  if (!horopter) {
    std::fprintf(stderr, "vo_speed: %s\n", horopter.status().toString().c_str());
    return 1;
  }
  const int num_disparities =
      (horopter->max_disparity_px - horopter->min_disparity_px + 1 + 15) / 16 * 16;
  constexpr int kBlock = 5;
  cv::Ptr<cv::StereoSGBM> sgbm = cv::StereoSGBM::create(
      horopter->min_disparity_px, num_disparities, kBlock, 8 * kBlock * kBlock,
      32 * kBlock * kBlock, 1, 63, 10, 100, 32, cv::StereoSGBM::MODE_SGBM);
  cv::Mat d16;
  double peer_s = 0;
  if (peer) {
    sgbm->compute(pairs.front().first, pairs.front().second, d16);  // warm-up
    const auto t_peer = Clock::now();
    for (const auto& [l, r] : pairs) sgbm->compute(l, r, d16);
    peer_s = seconds(t_peer, Clock::now());
  }
  const double load_end = loadAverage();

  bench::note(
      "vo_speed: %d timed frame sets (after %d warm-up), %zu rigs, %dx%d, %u threads; "
      "%zu lost; %zu keyframes; horopter [%d, %d] px (depths %.1f-%.0f m)",
      timed, warmup, vehicle.rigs.size(), width, height, cores, lost, keyframes.size(),
      horopter->min_disparity_px, horopter->max_disparity_px, config.min_depth_m,
      config.max_depth_m);
  bench::Report report;
  const double fps = timed / vo_s;
  report.atLeast("frames_per_s", fps, 15.0, 2);
  report.info("pairs_per_s", fps * static_cast<double>(vehicle.rigs.size()), 2);
  report.info("ms_per_frame_set", 1000.0 * vo_s / timed, 1);
  report.info("cpu_ms_per_frame_set", 1000.0 * vo_cpu_s / timed, 1);
  if (peer) {
    report.info("opencv_sgbm_pairs_per_s", static_cast<double>(pairs.size()) / peer_s, 2);
    report.info("vo_pairs_per_s_over_opencv_sgbm",
                fps * static_cast<double>(vehicle.rigs.size()) /
                    (static_cast<double>(pairs.size()) / peer_s),
                3);
  }
  report.info("load_average_start", load_start, 2);
  report.info("load_average_end", load_end, 2);
  report.print();
  return 0;
}
