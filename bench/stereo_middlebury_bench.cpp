// stereo_middlebury: adit's computeDisparity against stock OpenCV SGBM on the Middlebury 2006
// Aloe pair (full size, 1282x1110) in one process (bench/run stereo_middlebury).
//
// Ground truth aloeGT.png holds full-size disparities in pixels (8-bit, 0 = unknown); it has
// the images' size, so no scaling applies. Scored pixels: ground truth known and visible in the
// right image (u - d >= 0). bad_pixel_rate_1px = share of scored pixels whose estimate is
// missing or off by more than 1 px; density = share with an estimate.
//
// The peer is OpenCV's stereo_match sample configuration (block 5, 224 disparities,
// uniqueness 10, speckle window 100 / range 32, disp12MaxDiff 1, P1/P2 = 8/32 cn b^2). adit
// uses the same search range and block with its own LR check and background fill; no
// parameter is fitted to the ground truth.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <string>

#include "adit/tracking/stereo_depth.hpp"

namespace {

namespace fs = std::filesystem;
using adit::tracking::computeDisparity;
using adit::tracking::DisparityResult;
using adit::tracking::StereoMatcherKind;
using adit::tracking::StereoMatchingOptions;

constexpr int kNumDisparities = 224;
constexpr int kBlock = 5;

struct Score {
  double bad_rate = 0;  // missing or |error| > 1 px, over scored pixels
  double density = 0;   // share of scored pixels with an estimate
  double bad_among_estimated = 0;
  std::size_t scored = 0;
};

// `estimate` CV_32FC1, NaN = no estimate; `use` optional CV_8UC1 mask of pixels that count as
// estimated (empty: every finite pixel).
Score score(const cv::Mat& estimate, const cv::Mat& gt, const cv::Mat& use = {}) {
  std::size_t scored = 0, estimated = 0, bad = 0, bad_est = 0;
  for (int v = 0; v < gt.rows; ++v)
    for (int u = 0; u < gt.cols; ++u) {
      const int d = gt.at<std::uint8_t>(v, u);
      if (d == 0 || u - d < 0) continue;
      ++scored;
      const float e = estimate.at<float>(v, u);
      const bool has = std::isfinite(e) && (use.empty() || use.at<std::uint8_t>(v, u) != 0);
      if (!has) {
        ++bad;
        continue;
      }
      ++estimated;
      if (std::abs(e - static_cast<float>(d)) > 1.0f) {
        ++bad;
        ++bad_est;
      }
    }
  Score s;
  s.scored = scored;
  s.bad_rate = scored ? static_cast<double>(bad) / static_cast<double>(scored) : 0;
  s.density = scored ? static_cast<double>(estimated) / static_cast<double>(scored) : 0;
  s.bad_among_estimated =
      estimated ? static_cast<double>(bad_est) / static_cast<double>(estimated) : 0;
  return s;
}

double seconds(std::chrono::steady_clock::time_point a, std::chrono::steady_clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

}  // namespace

int main(int argc, char** argv) {
  fs::path data = "/work/shared/data";
  bool with_sad = false;
  int refine_iterations = StereoMatchingOptions{}.subpixel_refine_iterations;
  for (int i = 1; i < argc; ++i) {
    if (std::strcmp(argv[i], "--data") == 0 && i + 1 < argc)
      data = argv[++i];
    else if (std::strcmp(argv[i], "--sad") == 0)
      with_sad = true;
    else if (std::strcmp(argv[i], "--refine-iterations") == 0 && i + 1 < argc)
      refine_iterations = std::atoi(argv[++i]);
    else {
      std::fprintf(stderr,
                   "usage: stereo_middlebury_bench [--data DIR] [--sad] [--refine-iterations N]\n");
      return 2;
    }
  }
  const fs::path dir = data / "stereo_middlebury_aloe";
  const cv::Mat left = cv::imread((dir / "aloeL.jpg").string(), cv::IMREAD_COLOR);
  const cv::Mat right = cv::imread((dir / "aloeR.jpg").string(), cv::IMREAD_COLOR);
  const cv::Mat gt = cv::imread((dir / "aloeGT.png").string(), cv::IMREAD_GRAYSCALE);
  if (left.empty() || right.empty() || gt.empty()) {
    std::fprintf(stderr, "stereo_middlebury: cannot read aloeL.jpg/aloeR.jpg/aloeGT.png in %s\n",
                 dir.c_str());
    return 1;
  }
  if (gt.size() != left.size() || right.size() != left.size()) {
    std::fprintf(stderr, "stereo_middlebury: image and ground-truth sizes differ\n");
    return 1;
  }
  double gt_min = 0, gt_max = 0;
  cv::minMaxLoc(gt, &gt_min, &gt_max, nullptr, nullptr, gt > 0);
  std::printf("images: %dx%d, ground truth disparities %.0f..%.0f px (full size, unscaled)\n",
              left.cols, left.rows, gt_min, gt_max);

  // The peer: stock OpenCV SGBM as in OpenCV's stereo_match sample.
  const int cn = left.channels();
  cv::Ptr<cv::StereoSGBM> peer = cv::StereoSGBM::create(
      0, kNumDisparities, kBlock, 8 * cn * kBlock * kBlock, 32 * cn * kBlock * kBlock, 1, 63, 10,
      100, 32, cv::StereoSGBM::MODE_SGBM);
  auto t0 = std::chrono::steady_clock::now();
  cv::Mat d16;
  peer->compute(left, right, d16);
  auto t1 = std::chrono::steady_clock::now();
  const double opencv_s = seconds(t0, t1);
  cv::Mat opencv_disp(d16.size(), CV_32FC1);
  for (int v = 0; v < d16.rows; ++v)
    for (int u = 0; u < d16.cols; ++u) {
      const std::int16_t x = d16.at<std::int16_t>(v, u);
      opencv_disp.at<float>(v, u) = x < 0 ? NAN : static_cast<float>(x) / 16.0f;
    }

  StereoMatchingOptions o;
  o.matcher = StereoMatcherKind::kSemiGlobal;
  o.min_disparity_px = 0;
  o.max_disparity_px = kNumDisparities - 1;
  o.block_size_px = kBlock;
  o.uniqueness_ratio_percent = 10;
  o.subpixel_refine_iterations = refine_iterations;
  t0 = std::chrono::steady_clock::now();
  auto adit = computeDisparity(left, right, o);
  t1 = std::chrono::steady_clock::now();
  if (!adit.isOk()) {
    std::fprintf(stderr, "stereo_middlebury: %s\n", adit.status().toString().c_str());
    return 1;
  }
  const double adit_s = seconds(t0, t1);
  const Score a = score(adit->disparity_px, gt);
  const cv::Mat measured_mask = adit->flags == adit::tracking::kDisparityMeasured;
  const Score am = score(adit->disparity_px, gt, measured_mask);
  const Score p = score(opencv_disp, gt);

  if (with_sad) {
    StereoMatchingOptions so = o;
    so.matcher = StereoMatcherKind::kBlockSad;
    so.block_size_px = 9;  // SAD has no smoothness term: a larger window
    t0 = std::chrono::steady_clock::now();
    auto sad = computeDisparity(left, right, so);
    t1 = std::chrono::steady_clock::now();
    if (sad.isOk()) {
      const Score s = score(sad->disparity_px, gt);
      std::printf(
          "sad_bad_pixel_rate_1px: %.4f\nsad_density: %.4f\nsad_bad_among_estimated: %.4f\n"
          "sad_seconds: %.2f\n",
          s.bad_rate, s.density, s.bad_among_estimated, seconds(t0, t1));
    }
  }

  std::printf("scored_pixels: %zu\n", a.scored);
  std::printf("opencv_sgbm_bad_pixel_rate_1px: %.4f\n", p.bad_rate);
  std::printf("opencv_sgbm_density: %.4f\n", p.density);
  std::printf("opencv_sgbm_bad_among_estimated: %.4f\n", p.bad_among_estimated);
  std::printf("opencv_sgbm_seconds: %.3f\n", opencv_s);
  std::printf("adit_measured_only_bad_pixel_rate_1px: %.4f\n", am.bad_rate);
  std::printf("adit_measured_only_density: %.4f\n", am.density);
  std::printf("adit_measured_only_bad_among_estimated: %.4f\n", am.bad_among_estimated);
  std::printf("adit_seconds: %.3f\n", adit_s);
  std::printf("adit_bad_among_estimated: %.4f\n", a.bad_among_estimated);
  std::printf("adit_density: %.4f\n", a.density);
  std::printf("time_ratio_adit_over_opencv: %.2f\n", adit_s / opencv_s);
  std::printf("adit_bad_pixel_rate_1px: %.4f\n", a.bad_rate);
  return 0;
}
