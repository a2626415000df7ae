// redwood_odometry: the visual odometry's feature matching (2-D correlation, features.hpp) and
// RANSAC absolute orientation (002_520b8a1c6b683a35.txt Sect. IV) between consecutive real
// RGB-D frames of shared/data/rgbd_redwood, with the sensor's depth in place of stereo depth,
// against the ground-truth trajectory.log (bench/run redwood_odometry).
//
// The sensor depth enters the feature code as the disparity of a virtual rectified stereo pair
// (d = f b / Z with a nominal baseline b; Z = f b / d gives the depth back exactly), so the same
// detectFeatures / matchFeatures calls the tracker makes run unchanged. The prediction for each
// pair is "no motion" with a prior covariance for a hand-held camera between frames (sigma
// 5 cm and 3 degrees per axis), which sizes the correlation search windows; the relative pose
// is RANSAC over 3-point subsets with a metric inlier test, refined on the inliers.
// Figures: relative_translation_error_mm and relative_rotation_error_deg (mean and max over the
// consecutive pairs) against T_Ci_Cj = T_W_Ci^-1 T_W_Cj of trajectory.log; target 10 mm and
// 0.5 degree.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <numbers>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>
#include <string>
#include <vector>

#include "adit/tracking/absolute_orientation.hpp"
#include "adit/tracking/features.hpp"
#include "adit/tracking/sources/rgbd_sequence.hpp"
#include "adit/tracking/stereo_depth.hpp"
#include "report.hpp"

namespace {

namespace fs = std::filesystem;
using namespace adit;
using namespace adit::tracking;

constexpr double kVirtualBaseline_m = 0.1;  // any positive value: it cancels in Z = f b / d
// Depth noise of the sensor (a structured-light camera: about 1.5 mm at 1 m, growing with
// Z^2) as the virtual pair's disparity noise: sigma_d = sigma_z f b / Z^2.
constexpr double kSigmaZAt1m_m = 0.0015;

double radToDeg(double r) { return r * 180.0 / std::numbers::pi; }

// Colour file of each frame, from rgbd.match ("depth/NNNNN.png color/NNNNN.jpg" per line).
std::vector<std::string> colourFiles(const fs::path& dir) {
  std::vector<std::string> out;
  std::ifstream in(dir / "rgbd.match");
  std::string line;
  while (std::getline(in, line)) {
    std::istringstream ss(line);
    std::string depth, colour;
    if (ss >> depth >> colour) out.push_back(colour);
  }
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  fs::path data = "/work/shared/data";
  double inlier_threshold_m = 0.02;
  for (int i = 1; i < argc; ++i) {
    if (std::strcmp(argv[i], "--data") == 0 && i + 1 < argc)
      data = argv[++i];
    else if (std::strcmp(argv[i], "--inlier-m") == 0 && i + 1 < argc)
      inlier_threshold_m = std::atof(argv[++i]);
    else {
      std::fprintf(stderr, "usage: redwood_odometry_bench [--data DIR] [--inlier-m M]\n");
      return 2;
    }
  }
  const fs::path dir = data / "rgbd_redwood";
  RgbdLoadOptions load;
  load.pose_log = "trajectory.log";  // the ground truth
  auto seq = loadRgbdSequence(dir, load);
  if (!seq) {
    std::fprintf(stderr, "redwood_odometry: %s\n", seq.status().toString().c_str());
    return 1;
  }
  const std::vector<std::string> colour = colourFiles(dir);
  if (colour.size() != seq->frames.size() || seq->frames.size() < 2) {
    std::fprintf(stderr, "redwood_odometry: rgbd.match lists %zu colour files for %zu frames\n",
                 colour.size(), seq->frames.size());
    return 1;
  }
  const mapping::PinholeIntrinsics& K = seq->intrinsics;
  StereoGeometry geometry;
  geometry.fx_px = K.fx_px;
  geometry.fy_px = K.fy_px;
  geometry.cx_px = K.cx_px;
  geometry.cy_px = K.cy_px;
  geometry.baseline_m = kVirtualBaseline_m;
  StereoNoise noise;
  noise.sigma_disparity_px = kSigmaZAt1m_m * K.fx_px * kVirtualBaseline_m;  // at Z = 1 m

  // Per frame: grey image and the virtual disparity of its depth.
  std::vector<cv::Mat> grey;
  std::vector<DisparityResult> disparity;
  for (std::size_t k = 0; k < seq->frames.size(); ++k) {
    const cv::Mat bgr = cv::imread((dir / colour[k]).string(), cv::IMREAD_COLOR);
    if (bgr.empty() || bgr.cols != K.width_px || bgr.rows != K.height_px) {
      std::fprintf(stderr, "redwood_odometry: cannot read %s at %dx%d\n", colour[k].c_str(),
                   K.width_px, K.height_px);
      return 1;
    }
    cv::Mat g;
    cv::cvtColor(bgr, g, cv::COLOR_BGR2GRAY);
    grey.push_back(g);
    DisparityResult d;
    d.disparity_px = cv::Mat(K.height_px, K.width_px, CV_32FC1, cv::Scalar(NAN));
    d.flags = cv::Mat(K.height_px, K.width_px, CV_8UC1, cv::Scalar(kDisparityNone));
    const std::vector<std::uint16_t>& raw = seq->frames[k].depth_raw;
    for (int v = 0; v < K.height_px; ++v)
      for (int u = 0; u < K.width_px; ++u) {
        const std::uint16_t z_raw = raw[static_cast<std::size_t>(v * K.width_px + u)];
        if (z_raw == 0) continue;
        const double z = z_raw / seq->raw_per_m;
        d.disparity_px.at<float>(v, u) = static_cast<float>(K.fx_px * kVirtualBaseline_m / z);
        d.flags.at<std::uint8_t>(v, u) = kDisparityMeasured;
        ++d.measured;
      }
    disparity.push_back(std::move(d));
  }

  PoseCovariance6d prior = PoseCovariance6d::Zero();
  const double sigma_t = 0.05, sigma_r = 3.0 * std::numbers::pi / 180.0;
  prior.topLeftCorner<3, 3>() = Eigen::Matrix3d::Identity() * sigma_t * sigma_t;
  prior.bottomRightCorner<3, 3>() = Eigen::Matrix3d::Identity() * sigma_r * sigma_r;
  const std::vector<Eigen::Isometry3d> ref_T_B_Cr = {Eigen::Isometry3d::Identity()};

  bench::Report report;
  std::vector<double> t_err_mm, r_err_deg;
  for (std::size_t i = 0; i + 1 < seq->frames.size(); ++i) {
    const std::size_t j = i + 1;
    auto features = detectFeatures(grey[i], disparity[i], geometry, noise, FeatureOptions{});
    if (!features) {
      std::fprintf(stderr, "redwood_odometry: frame %zu: %s\n", i,
                   features.status().toString().c_str());
      return 1;
    }
    FrameFeatures reference;
    reference.rigs.push_back(std::move(*features));
    MatchTarget target;
    target.image = &grey[j];
    target.disparity = &disparity[j];
    target.geometry = geometry;
    const std::vector<MatchTarget> targets = {target};
    MatchStatistics stats;
    auto matches = matchFeatures(reference, ref_T_B_Cr, targets, Eigen::Isometry3d::Identity(),
                                 prior, noise, MatchOptions{}, &stats);
    if (!matches) {
      std::fprintf(stderr, "redwood_odometry: pair %zu-%zu: %s\n", i, j,
                   matches.status().toString().c_str());
      return 1;
    }
    PointList3d a, b;
    for (const FeatureMatch& m : *matches) {
      a.push_back(m.p_ref_B);
      b.push_back(m.p_new_B);
    }
    const Eigen::Isometry3d truth = seq->frames[i].T_W_C.inverse() * seq->frames[j].T_W_C;
    RansacOptions ro;
    ro.inlier_threshold_m = inlier_threshold_m;
    auto pose = a.size() >= 3 ? ransacAbsoluteOrientation(a, b, ro)
                              : StatusOr<RansacResult>(Status::invalidArgument(
                                    "matches", "fewer than 3 matches with depth"));
    if (!pose) {
      bench::note("pair %zu-%zu: %zu features, %zu matches: no pose (%s)", i, j,
                  reference.rigs[0].features.size(), a.size(), pose.status().toString().c_str());
      t_err_mm.push_back(INFINITY);
      r_err_deg.push_back(INFINITY);
      continue;
    }
    const Eigen::Isometry3d& T = pose->T_A_B;  // frame j into frame i
    const double et = 1000.0 * (T.translation() - truth.translation()).norm();
    const double er = radToDeg(Eigen::AngleAxisd(T.linear().transpose() * truth.linear()).angle());
    t_err_mm.push_back(et);
    r_err_deg.push_back(er);
    bench::note(
        "pair %zu-%zu: true motion %.1f mm, %.2f deg; %zu features, %zu correlated, %zu "
        "with depth, %zu inliers (%.2f), rms %.1f mm; error %.2f mm, %.3f deg",
        i, j, 1000.0 * truth.translation().norm(),
        radToDeg(Eigen::AngleAxisd(truth.linear()).angle()), reference.rigs[0].features.size(),
        stats.correlated, a.size(), pose->num_inliers, pose->inlier_ratio, 1000.0 * pose->rms_m, et,
        er);
  }
  const auto mean = [](const std::vector<double>& v) {
    double s = 0;
    for (double x : v) s += x;
    return s / static_cast<double>(v.size());
  };
  const auto max = [](const std::vector<double>& v) {
    return *std::max_element(v.begin(), v.end());
  };
  report.info("pairs", static_cast<double>(t_err_mm.size()), 0);
  report.atMost("relative_translation_error_mm_mean", mean(t_err_mm), 10.0, 2);
  report.atMost("relative_translation_error_mm_max", max(t_err_mm), 10.0, 2);
  report.atMost("relative_rotation_error_deg_mean", mean(r_err_deg), 0.5, 3);
  report.atMost("relative_rotation_error_deg_max", max(r_err_deg), 0.5, 3);
  report.print();
  return 0;
}
