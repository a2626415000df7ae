// line_speed: the laser-line path per 5-megapixel stereo pair on ONE core (issue 4,
// bench/run line_speed): stripe extraction on the raw rows of both images (DoG + strongest peak
// + parabola, 000_ffe26f2a8e264b69.txt Sect. 2.2.1), rectification of the detected centres only
// and stereo triangulation with the reprojection check (003 Sect. 3.3), the scanner pose from
// the tracker's LED observations (000 Eq. 8, Horn's absolute orientation) and the line into the
// map (Eq. 9, done by mapping::integratePoints with T_W_S) -- LineScanner::process +
// integrateLine.
//
// Input: the simulator's handheld scanner (rig "handheld") at 2592x1944 over a scene ("plate"
// by default) along its "sweep" motion, simulator-default noise (read noise 1.5 DN, 8-bit). The
// laser sheet's waist and divergence are scaled by 640 / width so the stripe keeps the
// simulator's 4.5-5 px FWHM of its 640-px default camera (the default LineExtractionOptions);
// the scanner's cameras get a mild radial distortion (k1 = -0.05) so the point rectification
// does real undistortion work. Pairs are rendered once and cached as PNG under --cache.
//
// Serial: tbb::global_control(max_allowed_parallelism = 1) and cv::setNumThreads(1) for the
// whole run; times are the thread's CPU time (CLOCK_THREAD_CPUTIME_ID: on a shared machine wall
// time counts other processes' slices; wall_ms_per_line_pair is printed too). Figures:
// ms_per_line_pair (warm, median of the repeats' per-pair means; target <= 1.5 ms, the paper's 1.5
// ms to align a line), memory_read_ms_per_pair (one AVX2 summing pass over every byte of both
// images, in the same order: the physical floor), ratio_to_memory_read (target <= 3),
// opencv_remap_ms_per_pair (cv::remap of both images with precomputed fixed-point maps: what a
// rectify-first pipeline pays before it has even looked for the stripe), the cold first pass and a
// per-stage breakdown. previous_kernels_ms_per_pair: the same warm pipeline, alternately with the
// current one in every repeat, with the kernel this bench's last change replaced: the TSDF band
// per leaf and slice (PointIntegrationOptions::Kernel::kSlices) instead of the ray walk (kAuto
// picks kRayWalk on one core); integrate_ms_per_pair and integrate_previous_kernel_ms_per_pair
// time the integration alone, both kernels on every pair of the breakdown passes, in
// alternating order. --profile N runs only N warm pipeline passes (for perf);
// --profile-integrate N only N passes of the pairs' lines (measured once) into the volume.
#include <tbb/global_control.h>

#if defined(__AVX2__)
#include <immintrin.h>
#endif

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <filesystem>
#include <opencv2/core.hpp>
#include <opencv2/core/utility.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>
#include <string>
#include <vector>

#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/absolute_orientation.hpp"
#include "adit/tracking/calibration.hpp"
#include "adit/tracking/laser_line.hpp"
#include "adit/tracking/line_scanner.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "report.hpp"

namespace {

namespace fs = std::filesystem;
using namespace adit;
using namespace adit::tracking;
using Clock = std::chrono::steady_clock;
using bench::seconds;

// Sum of every byte of the image (the memory-read floor: one streaming pass).
std::uint64_t sumBytes(const cv::Mat& image) {
  std::uint64_t total = 0;
  for (int r = 0; r < image.rows; ++r) {
    const std::uint8_t* p = image.ptr<std::uint8_t>(r);
    const auto n = static_cast<std::size_t>(image.cols);
    std::size_t i = 0;
#if defined(__AVX2__)
    __m256i acc = _mm256_setzero_si256();
    const __m256i zero = _mm256_setzero_si256();
    for (; i + 32 <= n; i += 32) {
      const __m256i v = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(p + i));
      acc = _mm256_add_epi64(acc, _mm256_sad_epu8(v, zero));
    }
    alignas(32) std::uint64_t lanes[4];
    _mm256_store_si256(reinterpret_cast<__m256i*>(lanes), acc);
    total += lanes[0] + lanes[1] + lanes[2] + lanes[3];
#endif
    for (; i < n; ++i) total += p[i];
  }
  return total;
}

// CPU seconds of the calling thread: the machine is shared, and wall time counts the other
// processes' slices too (the run is serial, so this is the time the path costs).
double threadSeconds() {
  timespec ts{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

struct Pair {
  cv::Mat left, right;
  std::int64_t stamp_ns = 0;
  Eigen::Isometry3d T_W_S = Eigen::Isometry3d::Identity();
  std::vector<Eigen::Vector3d> leds_T1;  // the scanner's LEDs as tracker 1 measures them
};

int fail(const std::string& what) {
  std::fprintf(stderr, "line_speed: %s\n", what.c_str());
  return 1;
}

}  // namespace

int main(int argc, char** argv) {
  fs::path data = "/work/shared/data";
  fs::path cache;
  std::string scene_name = "plate";
  int pairs_n = 6, repeats = 15, width = 2592, height = 1944;
  int profile_passes = 0;     // --profile N: only N warm pipeline passes (for perf), no figures
  int profile_integrate = 0;  // --profile-integrate N: only N passes of the lines' integration
  double voxel_mm = 0.5;
  for (int i = 1; i < argc; ++i) {
    const auto arg = [&](const char* name) {
      return std::strcmp(argv[i], name) == 0 && i + 1 < argc;
    };
    if (arg("--data"))
      data = argv[++i];
    else if (arg("--cache"))
      cache = argv[++i];
    else if (arg("--scene"))
      scene_name = argv[++i];
    else if (arg("--pairs"))
      pairs_n = std::atoi(argv[++i]);
    else if (arg("--repeats"))
      repeats = std::atoi(argv[++i]);
    else if (arg("--width"))
      width = std::atoi(argv[++i]);
    else if (arg("--height"))
      height = std::atoi(argv[++i]);
    else if (arg("--voxel-mm"))
      voxel_mm = std::atof(argv[++i]);
    else if (arg("--profile"))
      profile_passes = std::atoi(argv[++i]);
    else if (arg("--profile-integrate"))
      profile_integrate = std::atoi(argv[++i]);
    else {
      std::fprintf(stderr,
                   "usage: line_speed_bench [--data DIR] [--cache DIR] [--scene NAME] [--pairs N] "
                   "[--repeats N] [--width W] [--height H] [--voxel-mm V] [--profile N] "
                   "[--profile-integrate N]\n");
      return 2;
    }
  }
  if (pairs_n < 1 || repeats < 1 || width < 64 || height < 64 || !(voxel_mm > 0))
    return fail("bad --pairs / --repeats / --width / --height / --voxel-mm");
  tbb::global_control serial(tbb::global_control::max_allowed_parallelism, 1);
  cv::setNumThreads(1);

  // --- The scanner, the scene, the motion.
  sim::HandheldSimConfig hc;
  hc.scanner.width_px = width;
  hc.scanner.height_px = height;
  const double scale = 640.0 / width;
  hc.scanner.laser.waist_fwhm_m *= scale;
  hc.scanner.laser.divergence_fwhm_rad *= scale;
  auto scanner = sim::makeHandheldScanner(hc.scanner, 0x5CA9);
  if (!scanner) return fail(scanner.status().toString());
  for (CameraModel* cam : {&scanner->rig.left, &scanner->rig.right}) cam->distortion.k1 = -0.05;
  auto named = sim::makeNamedScene(scene_name, data);
  if (!named) return fail(named.status().toString());
  auto scene = sim::Scene::create(named->description);
  if (!scene) return fail(scene.status().toString());
  auto motion = sim::makeScannerMotion(**scene, "sweep", hc.motion);
  if (!motion) return fail(motion.status().toString());
  sim::StripeRenderConfig sc = hc.stripe;
  sc.scene_light_dn_at_1m = named->render.light_dn_at_1m;
  const sim::LineScannerRenderer renderer(*scene, sc);

  // --- Render (or load) the pairs.
  if (cache.empty()) cache = fs::temp_directory_path() / "adit_line_speed_cache";
  std::error_code ec;
  fs::create_directories(cache, ec);
  std::vector<Pair> pairs;
  std::mt19937_64 rng(7);
  std::normal_distribution<double> led_noise(0.0, 5e-5);  // 0.05 mm per LED coordinate
  const std::size_t steps = motion->T_W_S.size();
  double render_s = 0;
  int rendered = 0;
  for (int k = 0; k < pairs_n; ++k) {
    Pair p;
    // Spread over the middle of the sweep (the ends turn around over the same spot).
    const std::size_t step = std::min(
        steps - 1, static_cast<std::size_t>((0.1 + 0.8 * (k + 0.5) / pairs_n) * double(steps)));
    p.T_W_S = motion->T_W_S[step];
    p.stamp_ns = motion->stamp_ns[step];
    const std::string stem = "line_speed_" + scene_name + "_" + std::to_string(width) + "x" +
                             std::to_string(height) + "_" + std::to_string(pairs_n) + "_" +
                             std::to_string(k);
    const fs::path lp = cache / (stem + "_left.png"), rp = cache / (stem + "_right.png");
    if (fs::exists(lp) && fs::exists(rp)) {
      p.left = cv::imread(lp.string(), cv::IMREAD_UNCHANGED);
      p.right = cv::imread(rp.string(), cv::IMREAD_UNCHANGED);
    }
    if (p.left.empty() || p.right.empty() || p.left.type() != CV_8UC1 || p.left.cols != width ||
        p.left.rows != height) {
      const auto t0 = Clock::now();
      sim::LaserProjector projector;
      projector.T_W_P = p.T_W_S;
      projector.config = scanner->laser;
      const Eigen::Isometry3d T_W_L = p.T_W_S * scanner->T_S_L;
      auto l = renderer.render(scanner->rig.left, T_W_L, projector, 1000 + 2 * std::uint64_t(k));
      auto r = renderer.render(scanner->rig.right, T_W_L * scanner->rig.T_L_R, projector,
                               1001 + 2 * std::uint64_t(k));
      if (!l) return fail(l.status().toString());
      if (!r) return fail(r.status().toString());
      p.left = l->image;
      p.right = r->image;
      cv::imwrite(lp.string(), p.left);
      cv::imwrite(rp.string(), p.right);
      render_s += seconds(t0, Clock::now());
      ++rendered;
    }
    // Tracker 1 sees the LEDs with 0.05 mm noise (the LED chain's input to Eq. 8).
    const Eigen::Isometry3d T_T1_S = motion->T_W_T1.inverse() * p.T_W_S;
    for (const Eigen::Vector3d& led : scanner->leds_S)
      p.leds_T1.push_back(T_T1_S * led +
                          Eigen::Vector3d(led_noise(rng), led_noise(rng), led_noise(rng)));
    pairs.push_back(std::move(p));
  }
  bench::note(
      "line_speed: %d pairs %dx%d 8-bit, scene %s (%d rendered in %.1f s, the rest from %s)",
      pairs_n, width, height, scene_name.c_str(), rendered, render_s, cache.string().c_str());

  // --- The pipeline objects.
  auto line_scanner = LineScanner::create(scanner->rig, scanner->T_S_L);
  if (!line_scanner) return fail(line_scanner.status().toString());
  // The previous kernel, run alternately with the current one in the warm passes (same load):
  // the TSDF band walked per leaf and slice (PointIntegrationOptions::Kernel::kSlices) instead
  // of once per ray across its leaves (kRayWalk, which the default kAuto picks on one core).
  mapping::PointIntegrationOptions current_integration, previous_integration;
  previous_integration.kernel = mapping::PointIntegrationOptions::Kernel::kSlices;
  mapping::VolumeConfig vc;
  vc.voxel_size_m = voxel_mm * 1e-3;
  vc.truncation_m = 4 * vc.voxel_size_m;
  auto volume = mapping::TsdfVolume::create(vc);
  if (!volume) return fail(volume.status().toString());
  const PointCovList3d led_cov(scanner->leds_S.size(), 2.5e-9 * Eigen::Matrix3d::Identity());
  const PointCovList3d led_cov_S(scanner->leds_S.size(), Eigen::Matrix3d::Zero());

  std::size_t points_total = 0, centres_total = 0, rows_total = 0;
  // One line pair, the timed unit: Eq. 8, process (extraction, rectification of the centres,
  // triangulation), integrateLine (Eq. 9 + TSDF).
  auto onePairWith = [&](const LineScanner& ls, const Pair& p, mapping::ViewId view,
                         const mapping::PointIntegrationOptions& integration) -> Status {
    auto ao = absoluteOrientation(p.leds_T1, scanner->leds_S);
    if (!ao) return ao.status();
    PoseEstimate pose;
    pose.T = motion->T_W_T1 * ao->T_A_B;
    auto cov = poseCovariance(ao->T_A_B, scanner->leds_S, led_cov, led_cov_S);
    if (!cov) return cov.status();
    pose.cov = *cov;
    auto m = ls.process(p.stamp_ns, p.left, p.right, pose, view);
    if (!m) return m.status();
    points_total += m->points_S.size();
    centres_total += m->left_centres + m->right_centres;
    rows_total += 2 * static_cast<std::size_t>(p.left.rows);
    auto changed = integrateLine(**volume, *m, integration);
    if (!changed) return changed.status();
    return Status::ok();
  };
  auto onePair = [&](const Pair& p, mapping::ViewId view) {
    return onePairWith(*line_scanner, p, view, current_integration);
  };

  // Cold pass: first touch of the volume's leaves and of every buffer.
  const double t_cold = threadSeconds();
  for (std::size_t k = 0; k < pairs.size(); ++k)
    if (Status s = onePair(pairs[k], static_cast<mapping::ViewId>(k + 1)); !s)
      return fail(s.toString());
  const double cold_ms = 1e3 * (threadSeconds() - t_cold) / double(pairs.size());
  const double points_per_pair = double(points_total) / double(pairs.size());
  const double centres_per_image = double(centres_total) / double(2 * pairs.size());
  const double rows_found = double(centres_total) / double(rows_total);
  if (profile_passes > 0) {
    // For `perf record`: the warm pipeline alone, nothing else after the setup.
    for (int rep = 0; rep < profile_passes; ++rep)
      for (std::size_t k = 0; k < pairs.size(); ++k)
        if (Status s = onePair(pairs[k], static_cast<mapping::ViewId>(k + 1)); !s)
          return fail(s.toString());
    std::printf("profile: %d passes of %zu pairs\n", profile_passes, pairs.size());
    return 0;
  }
  if (profile_integrate > 0) {
    // For `perf record` of the integration alone: the pairs' lines (measured once) integrated
    // N times each into the warm volume, nothing else after the setup.
    std::vector<LineMeasurement> lines;
    for (std::size_t k = 0; k < pairs.size(); ++k) {
      const Pair& p = pairs[k];
      auto ao = absoluteOrientation(p.leds_T1, scanner->leds_S);
      if (!ao) return fail(ao.status().toString());
      PoseEstimate pose;
      pose.T = motion->T_W_T1 * ao->T_A_B;
      auto m = line_scanner->process(p.stamp_ns, p.left, p.right, pose,
                                     static_cast<mapping::ViewId>(k + 1));
      if (!m) return fail(m.status().toString());
      lines.push_back(std::move(*m));
    }
    const double t0 = threadSeconds();
    for (int rep = 0; rep < profile_integrate; ++rep)
      for (const LineMeasurement& line : lines)
        if (auto changed = integrateLine(**volume, line, current_integration); !changed)
          return fail(changed.status().toString());
    std::printf("profile-integrate: %d passes of %zu lines, %.4f ms per line\n", profile_integrate,
                lines.size(),
                1e3 * (threadSeconds() - t0) / (profile_integrate * double(lines.size())));
    return 0;
  }

  // Warm passes, interleaved with the memory-read floor and the remap peer so all three see the
  // same machine load.
  auto rect = computeRectification(scanner->rig, [] {
    RectificationOptions o;
    o.alpha = 1;
    return o;
  }());
  if (!rect) return fail(rect.status().toString());
  auto maps = computeRectificationMaps(scanner->rig, *rect);
  if (!maps) return fail(maps.status().toString());
  cv::Mat lm1, lm2, rm1, rm2;
  cv::convertMaps(maps->left_x, maps->left_y, lm1, lm2, CV_16SC2);
  cv::convertMaps(maps->right_x, maps->right_y, rm1, rm2, CV_16SC2);
  cv::Mat lr, rr;
  std::vector<double> pipeline_ms, read_ms, remap_ms, wall_ms, previous_ms;
  std::uint64_t checksum = 0;
  const double np = double(pairs.size());
  for (int rep = 0; rep < repeats; ++rep) {
    const auto w0 = Clock::now();
    double t0 = threadSeconds();
    for (std::size_t k = 0; k < pairs.size(); ++k)
      if (Status s = onePair(pairs[k], static_cast<mapping::ViewId>(k + 1)); !s)
        return fail(s.toString());
    pipeline_ms.push_back(1e3 * (threadSeconds() - t0) / np);
    wall_ms.push_back(1e3 * seconds(w0, Clock::now()) / np);
    t0 = threadSeconds();
    for (std::size_t k = 0; k < pairs.size(); ++k)
      if (Status s = onePairWith(*line_scanner, pairs[k], static_cast<mapping::ViewId>(k + 1),
                                 previous_integration);
          !s)
        return fail(s.toString());
    previous_ms.push_back(1e3 * (threadSeconds() - t0) / np);
    t0 = threadSeconds();
    for (const Pair& p : pairs) checksum += sumBytes(p.left) + sumBytes(p.right);
    read_ms.push_back(1e3 * (threadSeconds() - t0) / np);
    t0 = threadSeconds();
    for (const Pair& p : pairs) {
      cv::remap(p.left, lr, lm1, lm2, cv::INTER_LINEAR);
      cv::remap(p.right, rr, rm1, rm2, cv::INTER_LINEAR);
    }
    remap_ms.push_back(1e3 * (threadSeconds() - t0) / np);
  }

  // Breakdown (separate passes over the same pairs): extraction of both images, rectification +
  // triangulation, Eq. 8, integration.
  double extract_s = 0, tri_s = 0, align_s = 0, integrate_s = 0, integrate_previous_s = 0;
  const LineScannerOptions opts;
  LineExtractionResult bd_left, bd_right;
  TriangulationResult bd_tri;
  for (int rep = 0; rep < std::max(1, repeats / 3); ++rep) {
    for (std::size_t k = 0; k < pairs.size(); ++k) {
      const Pair& p = pairs[k];
      const double t0 = threadSeconds();
      auto ao = absoluteOrientation(p.leds_T1, scanner->leds_S);
      auto cov = poseCovariance(ao->T_A_B, scanner->leds_S, led_cov, led_cov_S);
      const double t1 = threadSeconds();
      align_s += t1 - t0;
      // The buffer-reusing overloads, as LineScanner::process uses them.
      const Status sl = extractLaserLine(p.left, opts.extraction, bd_left);
      const Status sr = extractLaserLine(p.right, opts.extraction, bd_right);
      const double t2 = threadSeconds();
      extract_s += t2 - t1;
      if (!sl || !sr || !cov) return fail("breakdown: extraction failed");
      const Status st =
          triangulateStripe(scanner->rig, *rect, bd_left, bd_right, opts.triangulation, bd_tri);
      tri_s += threadSeconds() - t2;
      if (!st) return fail(st.toString());
      PoseEstimate pose;
      pose.T = motion->T_W_T1 * ao->T_A_B;
      pose.cov = *cov;
      auto m = line_scanner->process(p.stamp_ns, p.left, p.right, pose, 1);
      if (!m) return fail(m.status().toString());
      // Both integration kernels on every pair, in alternating order (same load).
      for (int pass = 0; pass < 2; ++pass) {
        const bool previous = ((k + static_cast<std::size_t>(pass)) % 2) == 1;
        const double t4 = threadSeconds();
        auto changed =
            integrateLine(**volume, *m, previous ? previous_integration : current_integration);
        (previous ? integrate_previous_s : integrate_s) += threadSeconds() - t4;
        if (!changed) return fail(changed.status().toString());
      }
    }
  }
  const double bd_n = double(std::max(1, repeats / 3)) * double(pairs.size());

  const double ms = median(pipeline_ms), read = median(read_ms), remap = median(remap_ms);
  const double wall = median(wall_ms);
  bench::note(
      "line_speed: one core; %.0f 3-D points per pair, %.0f stripe centres per image (%.1f %% of "
      "rows), voxel %.2f mm, %d warm repeats of %zu pairs (median), load %.2f, checksum %llu",
      points_per_pair, centres_per_image, 100 * rows_found, voxel_mm, repeats, pairs.size(),
      bench::loadAverage(), static_cast<unsigned long long>(checksum % 1000));
  bench::note(
      "line_speed: breakdown ms per pair: extraction (both images) %.3f, rectify + "
      "triangulate %.3f, Eq. 8 pose %.4f, integrate (Eq. 9 + TSDF) %.3f (previous kernel, "
      "kSlices, alternately: %.3f)",
      1e3 * extract_s / bd_n, 1e3 * tri_s / bd_n, 1e3 * align_s / bd_n, 1e3 * integrate_s / bd_n,
      1e3 * integrate_previous_s / bd_n);
  bench::Report report;
  report.atMost("ms_per_line_pair", ms, 1.5);
  report.atMost("ratio_to_memory_read", ms / read, 3.0, 2);
  report.info("memory_read_ms_per_pair", read);
  report.info("previous_kernels_ms_per_pair", median(previous_ms));
  report.info("integrate_ms_per_pair", 1e3 * integrate_s / bd_n);
  report.info("integrate_previous_kernel_ms_per_pair", 1e3 * integrate_previous_s / bd_n);
  report.info("opencv_remap_ms_per_pair", remap);
  report.info("remap_over_line_pair", remap / ms, 2);
  report.info("cold_ms_per_line_pair", cold_ms);
  report.info("wall_ms_per_line_pair", wall);
  report.info("points_per_pair", points_per_pair, 0);
  report.print();
  return 0;
}
