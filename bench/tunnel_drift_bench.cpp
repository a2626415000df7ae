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
#include <functional>
#include <map>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include <Eigen/Geometry>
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
#include "adit/tracking/survey_calibration.hpp"
#include "adit/tracking/visual_odometry.hpp"
#include "report.hpp"
#include "stereo_flags.hpp"

namespace {

namespace fs = std::filesystem;
using namespace adit;
using namespace adit::tracking;
using Clock = std::chrono::steady_clock;
constexpr double kPi = 3.14159265358979323846;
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
  int progress_every = 20;  // a progress line every N frame sets
  int downsample = -1;      // dense disparity resolution divisor; < 0 = the tracker's default
  std::optional<SgbmMode> sgbm_mode;  // --sgbm-mode 5path|3way|8path|hh4; none = the default
  double max_fused_sigma_m = -1;      // < 0: the tracker's default
  // --full-res-far M: VisualOdometryConfig::full_resolution_far_depth_m (< 0: the default).
  double full_resolution_far_depth_m = -1;
  // --dump K DIR: frame set K's rectified left images, disparity and features per rig as PNGs.
  std::int64_t dump_frame = -1;
  fs::path dump_dir;
  // --stop-after N: track only the first N frame sets of the (cached, full) dataset; unlike
  // --frames it does not change the dataset key, so nothing is re-rendered.
  std::int64_t stop_after = -1;
  // --trace FILE: one CSV line per frame set, the error decomposed in the true body frame, the
  // reference and its link error (diagnosis of where drift arises).
  fs::path trace;
  // --true-calibration: track with the simulator's true rigs instead of the manifest's
  // perturbed ones (how much of the drift the calibration error alone explains).
  bool true_calibration = false;
  // --offset-calibration on|off: VisualOdometryConfig::estimate_disparity_offset (default: the
  // config's); --offset-apply-sigma S: disparity_offset_apply_sigma_px.
  std::optional<bool> offset_calibration;
  double offset_apply_sigma_px = -1;
  // --self-calibrate N: bundle-adjust both rigs' intrinsics and relative poses from the first N
  // frame sets' images (survey_calibration.hpp), then track the whole run with the refined
  // rigs (0 = off).
  std::int64_t self_calibrate = 0;
  int self_calibrate_track_frames = -1;  // --self-calibrate-track-frames N: max_track_frames
  // --self-calibrate-lr translation|affine: SurveyTrackOptions::left_right.model;
  // --self-calibrate-lr-check PX: max_left_right_px; --self-calibrate-lr-sigma PX:
  // max_left_right_sigma_px; --self-calibrate-diagnose: every stereo observation scored against
  // the truth (the true rigs and poses, the scene ray-cast from the left pixel).
  std::optional<LeftRightModel> self_calibrate_lr;
  double self_calibrate_lr_check_px = -1;
  double self_calibrate_lr_sigma_px = -1;
  bool self_calibrate_diagnose = false;
  // --self-calibrate-compare-models: also adjust the same tracks with the other two models and
  // print each one's rig errors after (CalibrationEffect); the run goes on with --self-calibrate-
  // model's rigs.
  bool self_calibrate_compare_models = false;
  // --self-calibrate-temporal translation|affine: SurveyTrackOptions::temporal_model.
  std::optional<TemporalModel> self_calibrate_temporal;
  // --self-calibrate-model full|intrinsics|disparity: SurveyCalibrationOptions::model.
  SurveyCalibrationModel self_calibrate_model = SurveyCalibrationModel::kFull;
  double self_calibrate_max_depth_m = -1;  // --self-calibrate-max-depth M: max_depth_m
  // --self-calibrate-mounts on|off: SurveyCalibrationOptions::estimate_mounts (default on).
  bool self_calibrate_mounts = true;
  double reanchor_m = -1;  // --reanchor-m M: VisualOdometryConfig::reanchor_distance_m (0 = off)
  // --diagnose-map: why seen ground truth is missing from the true-pose map and what its 5-30
  // cm samples are (map_evaluation.hpp, diagnoseMapCompletion / diagnoseMapAccuracy); keeps a
  // coverage image per view (5 bytes per pixel): for runs cut short by --stop-after.
  bool diagnose_map = false;
  double mesh_min_weight = -1;  // --mesh-min-weight W (>= 0): the map's MesherConfig::min_weight
  std::vector<double> mesh_weight_sweep;  // --mesh-weight-sweep W1,W2,...: extra meshings
};

// Rotation vector (axis * angle) of a rotation matrix.
Eigen::Vector3d rotationVector(const Eigen::Matrix3d& R) {
  const Eigen::AngleAxisd aa(R);
  return aa.angle() * aa.axis();
}

// The calibration error's own effect on a rig's 3-D points (no image noise, no matching): points
// of the true left camera's view at depths 1-8 m are projected by the TRUE models (the pixels
// the simulator renders) and triangulated with the CALIBRATED ones (what the tracker does, up to
// the rectifying rotation), both in the body frame. A similarity fitted to the pairs gives the
// scale error (a baseline, focal or disparity-offset error scales every displacement alike, and
// no odometry can remove it) and the rotation; the rest is a depth-dependent distortion.
struct CalibrationEffect {
  double scale_minus_1 = 0;
  double rotation_deg = 0;
  double residual_rms_m = 0;
  double depth_error_rel_2m = 0, depth_error_rel_5m = 0;  // (Z' - Z) / Z on the optical axis
  // The disparity offset delta that the calibrated rig's depth lacks (VisualOdometryConfig::
  // estimate_disparity_offset: Z = f b / (d + doffs + delta)): (Z' - Z) / Z = delta Z' / (f b)
  // plus a constant scale, so delta = f b x the slope of a line fitted to the relative depth
  // error against depth (f b of the calibrated rig's rectification): over the whole grid of
  // view points at 1-8 m (what a single offset per rig best explains; the distortion and
  // principal point errors make the error vary across the image too), and on the optical axis
  // alone. NaN when the rectification fails.
  double disparity_offset_px = std::nan("");
  double disparity_offset_axial_px = std::nan("");
};

CalibrationEffect calibrationEffect(const StereoRig& truth, const StereoRig& calibrated,
                                    const Eigen::Isometry3d& T_B_L) {
  std::vector<Eigen::Vector3d> x, y;
  const auto pointAt = [&](const StereoRig& rig, const Eigen::Vector3d& p_L) {
    const Eigen::Vector2d uL = truth.left.project(p_L);
    const Eigen::Vector2d uR = truth.right.project(truth.T_L_R.inverse() * p_L);
    return triangulateRawMidpoint(rig, uL, uR).value_or(Eigen::Vector3d::Constant(std::nan("")));
  };
  std::vector<std::pair<double, double>> depth_errors;  // (Z, (Z' - Z) / Z) in L
  for (double depth : {1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0}) {
    for (int iy = 1; iy < 8; ++iy) {
      for (int ix = 1; ix < 8; ++ix) {
        const Eigen::Vector2d px(truth.left.width_px * ix / 8.0, truth.left.height_px * iy / 8.0);
        const Eigen::Vector3d p_L = truth.left.backproject(px) * depth;
        const Eigen::Vector2d uR = truth.right.project(truth.T_L_R.inverse() * p_L);
        if (uR.x() < 0 || uR.x() >= truth.right.width_px) continue;
        x.push_back(T_B_L * p_L);
        const Eigen::Vector3d q_L = pointAt(calibrated, p_L);
        y.push_back(T_B_L * q_L);
        depth_errors.emplace_back(p_L.z(), (q_L.z() - p_L.z()) / p_L.z());
      }
    }
  }
  CalibrationEffect out;
  const auto n = static_cast<Eigen::Index>(x.size());
  Eigen::MatrixXd X(3, n), Y(3, n);
  for (Eigen::Index i = 0; i < n; ++i) {
    X.col(i) = x[static_cast<std::size_t>(i)];
    Y.col(i) = y[static_cast<std::size_t>(i)];
  }
  const Eigen::MatrixXd S = Eigen::umeyama(X, Y, true);
  const Eigen::Matrix3d sR = S.topLeftCorner<3, 3>();
  const double scale = std::cbrt(sR.determinant());
  out.scale_minus_1 = scale - 1.0;
  out.rotation_deg = Eigen::AngleAxisd(Eigen::Matrix3d(sR / scale)).angle() * 180.0 / M_PI;
  double ss = 0;
  for (Eigen::Index i = 0; i < n; ++i) {
    const Eigen::Vector3d r = (sR * X.col(i) + S.topRightCorner<3, 1>()) - Y.col(i);
    ss += r.squaredNorm();
  }
  out.residual_rms_m = std::sqrt(ss / static_cast<double>(std::max<Eigen::Index>(1, n)));
  const auto axial = [&](double z) {
    const Eigen::Vector3d p_L =
        truth.left.backproject(Eigen::Vector2d(truth.left.cx_px, truth.left.cy_px)) * z;
    return (pointAt(calibrated, p_L).z() - p_L.z()) / p_L.z();
  };
  out.depth_error_rel_2m = axial(2.0);
  out.depth_error_rel_5m = axial(5.0);
  if (auto rect = StereoRectifier::create(calibrated)) {
    const double fb = rect->geometry().fx_px * rect->geometry().baseline_m;
    const auto slope = [](const std::vector<std::pair<double, double>>& ze) {
      double sz = 0, se = 0, szz = 0, sze = 0, m = 0;
      for (const auto& [z, e] : ze) {
        sz += z;
        se += e;
        szz += z * z;
        sze += z * e;
        m += 1;
      }
      return (m * sze - sz * se) / (m * szz - sz * sz);
    };
    out.disparity_offset_px = fb * slope(depth_errors);
    std::vector<std::pair<double, double>> on_axis;
    for (double z = 1.0; z <= 8.0; z += 0.5) on_axis.emplace_back(z, axial(z));
    out.disparity_offset_axial_px = fb * slope(on_axis);
  }
  return out;
}

// What the trace remembers of a fused view: frame index, leg, true and estimated body pose.
struct ViewRecord {
  std::size_t k = 0;
  bool returning = false;
  double true_distance_m = 0;
  Eigen::Isometry3d T_W_B_true = Eigen::Isometry3d::Identity();
  Eigen::Isometry3d T_W_B_est = Eigen::Isometry3d::Identity();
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

// --diagnose-map: per rig, what the tracker's stereo pipeline had at every pixel, rebuilt from
// the frame set with the tracker's own options (rectification, horopter, the low-resolution
// one-way and checked maps, the full-size map) and the depth the tracker fused.
struct CoverageBuilder {
  std::vector<StereoRectifier> rectifiers;
  std::vector<StereoMatchingOptions> full, low;
  int factor = 1;

  static StatusOr<CoverageBuilder> create(const VisualOdometryConfig& config) {
    CoverageBuilder b;
    b.factor = std::max(1, config.stereo.downsample);
    for (const BodyRig& r : config.rigs) {
      auto rect = StereoRectifier::create(r.rig);
      if (!rect) return rect.status();
      auto o = stereoOptionsForDepthRange(config.stereo, rect->geometry(), config.min_depth_m,
                                          config.max_depth_m);
      if (!o) return o.status();
      StereoMatchingOptions low = *o;  // as stereo_depth.cpp's downsampledDisparity
      low.downsample = 1;
      low.min_disparity_px = o->min_disparity_px / b.factor;
      low.max_disparity_px =
          std::max(low.min_disparity_px + 1, (o->max_disparity_px + b.factor - 1) / b.factor);
      low.speckle_window_px = o->speckle_window_px / (b.factor * b.factor);
      b.rectifiers.push_back(std::move(*rect));
      b.full.push_back(*o);
      b.low.push_back(low);
    }
    return b;
  }

  StatusOr<DepthCoverageImage> build(const StereoFrameSet& set, const RigDepth& fused) const {
    const std::size_t r = fused.rig;
    cv::Mat left, right;
    if (Status s = rectifiers[r].rectify(set.left[r], set.right[r], &left, &right); !s) return s;
    const StereoGeometry& g = rectifiers[r].geometry();
    auto final_full = computeDisparity(left, right, full[r]);
    if (!final_full) return final_full.status();
    cv::Mat l = left, rr = right;
    for (int k = factor; k > 1; k /= 2) {
      cv::Mat l2, r2;
      cv::pyrDown(l, l2);
      cv::pyrDown(rr, r2);
      l = l2;
      rr = r2;
    }
    auto one_way = computeLeftDisparity(l, rr, low[r]);
    if (!one_way) return one_way.status();
    auto checked = computeDisparity(l, rr, low[r]);
    if (!checked) return checked.status();
    DepthCoverageImage c;
    c.width_px = left.cols;
    c.height_px = left.rows;
    c.code.assign(left.total(), static_cast<std::uint8_t>(DepthPixelCode::kNoMatch));
    c.depth_m.assign(left.total(), std::numeric_limits<float>::quiet_NaN());
    const double fb = g.fx_px * g.baseline_m;
    const auto depthOf = [&](double d) {
      return d + g.doffs_px > 0 ? static_cast<float>(fb / (d + g.doffs_px))
                                : std::numeric_limits<float>::quiet_NaN();
    };
    for (int v = 0; v < left.rows; ++v) {
      const int ny = std::min(l.rows - 1, (2 * v + factor) / (2 * factor));
      for (int u = 0; u < left.cols; ++u) {
        const std::size_t i = static_cast<std::size_t>(v) * static_cast<std::size_t>(left.cols) +
                              static_cast<std::size_t>(u);
        const int nx = std::min(l.cols - 1, (2 * u + factor) / (2 * factor));
        // The fused depth: the coarse map's or the far band's full-resolution one (disjoint).
        float zf = fused.depth_m.ptr<float>(v)[u];
        if (!std::isfinite(zf) && !fused.depth_full_resolution_m.empty())
          zf = fused.depth_full_resolution_m.ptr<float>(v)[u];
        DepthPixelCode code = DepthPixelCode::kNoMatch;
        float z = std::numeric_limits<float>::quiet_NaN();
        if (std::isfinite(zf)) {
          code = DepthPixelCode::kFused;
          z = zf;
        } else if (final_full->flags.ptr<std::uint8_t>(v)[u] == kDisparityMeasured) {
          code = DepthPixelCode::kGated;
          z = depthOf(final_full->disparity_px.ptr<float>(v)[u]);
        } else if (checked->flags.ptr<std::uint8_t>(ny)[nx] == kDisparityMeasured) {
          code = DepthPixelCode::kEroded;
          z = depthOf(static_cast<double>(factor) * checked->disparity_px.ptr<float>(ny)[nx]);
        } else if (std::isfinite(one_way->ptr<float>(ny)[nx])) {
          code = DepthPixelCode::kLrRejected;
          z = depthOf(static_cast<double>(factor) * one_way->ptr<float>(ny)[nx]);
        }
        c.code[i] = static_cast<std::uint8_t>(code);
        c.depth_m[i] = z;
      }
    }
    return c;
  }
};

// --diagnose-map on the true-pose map (the depth and the fusion, not the drift).
void printMapDiagnosis(const mapping::TriangleMesh& mesh, const mapping::TsdfVolume& volume,
                       const mapping::TriangleMesh& gt, const sim::Scene& scene,
                       const std::vector<EvaluationView>& views,
                       const std::vector<mapping::ViewId>& view_ids,
                       const std::vector<DepthCoverageImage>& coverage,
                       const VisualOdometryConfig& config, const MapEvaluationConfig& eval,
                       const std::string& tag, bench::Report& report) {
  // The fusion gate's depth (rig 0; the rigs are alike).
  double gate_m = config.max_depth_m;
  if (!config.rigs.empty()) {
    if (auto rect = StereoRectifier::create(config.rigs[0].rig)) {
      const StereoGeometry& g = rect->geometry();
      const double sd = config.noise.sigma_disparity_px * config.stereo.downsample;
      gate_m = std::min(gate_m, std::sqrt(config.max_fused_sigma_m * g.fx_px * g.baseline_m / sd));
    }
  }
  const char* bins = "[0,2) [2,3.5) [3.5,5) [5,7) [7,10] m";
  auto c = diagnoseMapCompletion(mesh, volume, gt, scene, views, coverage, gate_m, eval);
  if (!c) {
    bench::note("  diagnose-map: completion: %s", c.status().toString().c_str());
  } else {
    const double seen = static_cast<double>(std::max<std::size_t>(1, c->seen_samples));
    const auto share = [&](std::size_t n) { return static_cast<double>(n) / seen; };
    bench::note(
        "  diagnose-map (true-pose map; shares of the %zu seen samples): completed %.3f, "
        "missed %.3f; gate depth %.2f m",
        c->seen_samples, share(c->completed_samples), share(c->missed_samples), gate_m);
    bench::note(
        "    missed, depth within 5 cm at the stage: fused %.3f (unobserved corner %.3f, "
        "TSDF displaced %.3f, meshing %.3f), gated %.3f, eroded %.3f, lr_rejected %.3f",
        share(c->missed_hit_by_stage[4]), share(c->fused_lost_unobserved),
        share(c->fused_lost_displaced), share(c->fused_lost_meshing),
        share(c->missed_hit_by_stage[3]), share(c->missed_hit_by_stage[2]),
        share(c->missed_hit_by_stage[1]));
    bench::note(
        "    missed, no depth within 5 cm in any view: wrong depth %.3f, no depth %.3f "
        "(far only %.3f); grazing only (> 75 deg) %.3f",
        share(c->missed_wrong_depth), share(c->missed_no_depth), share(c->missed_far_only),
        share(c->missed_grazing_only));
    std::string row_seen, row_missed;
    for (std::size_t b = 0; b < c->seen_by_nearest_depth.size(); ++b) {
      char buf[64];
      std::snprintf(buf, sizeof buf, " %.3f", share(c->seen_by_nearest_depth[b]));
      row_seen += buf;
      std::snprintf(buf, sizeof buf, " %.3f", share(c->missed_by_nearest_depth[b]));
      row_missed += buf;
    }
    bench::note("    by nearest viewing depth %s: seen%s, missed%s", bins, row_seen.c_str(),
                row_missed.c_str());
    report.info("diag_missed_fused_" + tag, share(c->missed_hit_by_stage[4]), 4);
    report.info("diag_missed_gated_" + tag, share(c->missed_hit_by_stage[3]), 4);
    report.info("diag_missed_eroded_" + tag, share(c->missed_hit_by_stage[2]), 4);
    report.info("diag_missed_lr_rejected_" + tag, share(c->missed_hit_by_stage[1]), 4);
    report.info("diag_missed_wrong_depth_" + tag, share(c->missed_wrong_depth), 4);
    report.info("diag_missed_no_depth_" + tag, share(c->missed_no_depth), 4);
  }
  auto a = diagnoseMapAccuracy(mesh, volume, gt, scene, views, view_ids, eval);
  if (!a) {
    bench::note("  diagnose-map: accuracy: %s", a.status().toString().c_str());
  } else {
    const double n = static_cast<double>(std::max<std::size_t>(1, a->samples));
    bench::note(
        "  diagnose-map accuracy (true-pose map, %zu samples): within 5 cm %.3f, 5-30 cm "
        "%.3f (%.0f %% of the mean square), beyond %.3f; rms %.4f m",
        a->samples, static_cast<double>(a->within_5cm) / n,
        static_cast<double>(a->between_5_30cm) / n, 100 * a->between_share_of_mean_square,
        static_cast<double>(a->beyond_30cm) / n, a->rms_m);
    const double nb = static_cast<double>(std::max<std::size_t>(1, a->between_5_30cm));
    bench::note(
        "    5-30 cm samples: in front of the true surface %.3f, behind %.3f, no view "
        "%.3f; at a depth edge %.3f",
        static_cast<double>(a->in_front) / nb, static_cast<double>(a->behind) / nb,
        static_cast<double>(a->no_view) / nb, static_cast<double>(a->at_depth_edge) / nb);
    std::string row;
    for (std::size_t b = 0; b < a->between_by_depth.size(); ++b) {
      char buf[96];
      std::snprintf(
          buf, sizeof buf, " %zu/%zu (rms %.3f)", a->between_by_depth[b],
          a->between_by_depth[b] + a->within_by_depth[b],
          a->between_by_depth[b] > 0
              ? std::sqrt(a->between_sq_by_depth[b] / static_cast<double>(a->between_by_depth[b]))
              : 0.0);
      row += buf;
    }
    bench::note("    5-30 cm / all by nearest recording view's depth %s:%s", bins, row.c_str());
  }
}

std::string metadataValue(const DatasetManifest& m, const std::string& key) {
  for (const auto& [k, v] : m.metadata)
    if (k == key) return v;
  return "?";
}

// The scene the simulator rendered (ground truth, for scoring only), its error printed.
struct TruthScene {
  sim::SceneDescription description;
  std::shared_ptr<const sim::Scene> scene;
};
std::optional<TruthScene> loadTruthScene(const Options& o) {
  auto named = sim::makeNamedScene(o.scene, o.data);
  if (!named) {
    std::fprintf(stderr, "tunnel_drift: %s\n", named.status().toString().c_str());
    return std::nullopt;
  }
  auto scene = sim::Scene::create(named->description);
  if (!scene) {
    std::fprintf(stderr, "tunnel_drift: %s\n", scene.status().toString().c_str());
    return std::nullopt;
  }
  return TruthScene{std::move(named->description), std::move(*scene)};
}

// The vehicle's true poses by time stamp (ground truth, for scoring only).
std::map<std::int64_t, Eigen::Isometry3d> truthPoses(const DatasetReader& reader,
                                                     const SurveyBody& body) {
  std::map<std::int64_t, Eigen::Isometry3d> truth;
  for (const GroundTruthPose& p : surveyGroundTruth(reader, body)) truth[p.stamp_ns] = p.T_W_S;
  return truth;
}

// The rigs the simulator rendered with (sim::makeVehicleRig at the dataset's size: ground
// truth, for scoring and --true-calibration only).
sim::VehicleRig truthRigs(const Options& o) {
  sim::VehicleRigConfig vc;
  vc.width_px = o.width;
  vc.height_px = o.height;
  return sim::makeVehicleRig(vc);
}

// --self-calibrate-diagnose: each stereo observation's right pixel against the truth's (the
// left raw pixel's ray from the TRUE left camera at the TRUE pose, ray-cast into the scene,
// the hit projected into the TRUE right camera), by the surface's slant. The left pixel is
// where the front end put the feature, so only the left-right match is scored. Disparity error
// = -(right x error) (raw pixels, close to rectified ones for these rigs); a positive error
// makes the depth short.
int diagnoseLeftRight(const Options& o, const DatasetReader& reader, const SurveyBody& body,
                      const std::vector<std::int64_t>& stamps,
                      const std::vector<SurveyTrack>& tracks, const std::string& tag,
                      bench::Report& report) {
  const std::optional<TruthScene> truth_scene = loadTruthScene(o);
  if (!truth_scene) return 1;
  const sim::Scene* scene = truth_scene->scene.get();
  const std::map<std::int64_t, Eigen::Isometry3d> truth = truthPoses(reader, body);
  const sim::VehicleRig tr = truthRigs(o);
  struct Bin {
    double sum = 0, sq = 0;
    std::vector<double> e;
  };
  const std::vector<double> inc_edges = {0, 45, 60, 70, 80, 90.01};
  const std::vector<double> z_edges = {0, 2, 3.5, 5, 7, 100};
  const std::vector<double> g_edges = {0, 0.05, 0.1, 0.2, 0.3, 10};  // |(a, b)| px/px
  std::vector<std::vector<Bin>> by_inc(tr.rigs.size(), std::vector<Bin>(inc_edges.size() - 1)),
      by_z(tr.rigs.size(), std::vector<Bin>(z_edges.size() - 1)),
      by_g(tr.rigs.size(), std::vector<Bin>(g_edges.size() - 1));
  std::vector<Bin> all(tr.rigs.size());
  // Least squares e = e0 + k_a a + k_b b + k_d d per rig (what the error follows).
  std::vector<Eigen::Matrix4d> AtA(tr.rigs.size(), Eigen::Matrix4d::Zero());
  std::vector<Eigen::Vector4d> Atb(tr.rigs.size(), Eigen::Vector4d::Zero());
  struct Scored {
    std::size_t rig;
    double e;
    float lr, sigma, slope, resid;
  };
  std::vector<Scored> scored;
  int gross_printed = 0;
  std::size_t occluded = 0, missed = 0;
  const auto bin = [](const std::vector<double>& edges, double v) {
    for (std::size_t b = 0; b + 1 < edges.size(); ++b)
      if (v >= edges[b] && v < edges[b + 1]) return static_cast<int>(b);
    return -1;
  };
  const auto add = [](Bin& b, double e) {
    b.sum += e;
    b.sq += e * e;
    b.e.push_back(e);
  };
  for (const SurveyTrack& t : tracks) {
    if (t.rig >= tr.rigs.size()) continue;
    const StereoRig& rig = tr.rigs[t.rig];
    const double baseline = rig.T_L_R.translation().norm();
    for (const SurveyObservation& ob : t.observations) {
      if (ob.frame >= stamps.size()) continue;
      const auto it = truth.find(stamps[ob.frame]);
      if (it == truth.end()) continue;
      const Eigen::Isometry3d T_W_L = it->second * tr.T_V_L[t.rig];
      const Eigen::Vector3d ray_L = rig.left.backproject(ob.left_px);
      const Eigen::Vector3d dir_W = T_W_L.linear() * ray_L;
      const sim::SceneHit hit = scene->intersect(T_W_L.translation(), dir_W);
      if (hit.geometry < 0) {
        ++missed;
        continue;
      }
      const Eigen::Vector3d X_W = T_W_L.translation() + hit.t * dir_W;
      const Eigen::Vector3d p_L = T_W_L.inverse() * X_W;
      const Eigen::Vector3d o_R_W = T_W_L * rig.T_L_R.translation();
      const Eigen::Vector3d to_X = X_W - o_R_W;
      const sim::SceneHit hr = scene->intersect(o_R_W, to_X);
      if (hr.geometry >= 0 && hr.t < 1 - 0.01 / to_X.norm()) {
        ++occluded;
        continue;
      }
      const Eigen::Vector2d uR = rig.right.project(rig.T_L_R.inverse() * p_L);
      const double e = -(ob.right_px.x() - uR.x());
      const Eigen::Vector3d n_L = T_W_L.linear().transpose() * hit.normal_W;
      const double c = n_L.dot(p_L);
      const double a = baseline * n_L.x() / c, b = baseline * n_L.y() / c;
      const double incidence =
          std::acos(std::min(1.0, std::abs(n_L.dot(p_L.normalized())))) * 180 / kPi;
      const double d = rig.left.fx_px * baseline / p_L.z();
      const std::size_t r = t.rig;
      add(all[r], e);
      if (int k = bin(inc_edges, incidence); k >= 0) add(by_inc[r][static_cast<std::size_t>(k)], e);
      if (int k = bin(z_edges, p_L.z()); k >= 0) add(by_z[r][static_cast<std::size_t>(k)], e);
      if (int k = bin(g_edges, std::hypot(a, b)); k >= 0)
        add(by_g[r][static_cast<std::size_t>(k)], e);
      const Eigen::Vector4d row(1, a, b, d);
      AtA[r] += row * row.transpose();
      Atb[r] += row * e;
      if (std::abs(e) > 1 && gross_printed < 24) {
        ++gross_printed;
        const std::size_t gross_in_track = t.observations.size();
        // What the measured right pixel sees (its ray from the true right camera), the depth
        // range under the left template (15 x 15 px: occlusion boundary?), the row error.
        const Eigen::Isometry3d T_W_R = T_W_L * rig.T_L_R;
        const Eigen::Vector3d dR_W = T_W_R.linear() * rig.right.backproject(ob.right_px);
        const sim::SceneHit hm = scene->intersect(T_W_R.translation(), dR_W);
        double z_right = -1, dist_m = -1;
        if (hm.geometry >= 0) {
          const Eigen::Vector3d Y_W = T_W_R.translation() + hm.t * dR_W;
          z_right = (T_W_L.inverse() * Y_W).z();
          dist_m = (Y_W - X_W).norm();
        }
        double z_min = 1e9, z_max = 0;
        for (int dy = -7; dy <= 7; dy += 7)
          for (int dx = -7; dx <= 7; dx += 7) {
            const Eigen::Vector3d dp =
                T_W_L.linear() * rig.left.backproject(ob.left_px + Eigen::Vector2d(dx, dy));
            const sim::SceneHit hp = scene->intersect(T_W_L.translation(), dp);
            if (hp.geometry < 0) continue;
            const double zp = (T_W_L.inverse() * (T_W_L.translation() + hp.t * dp)).z();
            z_min = std::min(z_min, zp);
            z_max = std::max(z_max, zp);
          }
        bench::note(
            "    gross: rig %zu frame %zu left (%.1f, %.1f) e %+.2f px (row %+.2f), z %.2f m, "
            "incidence %.0f deg, a %+.3f b %+.3f, lr %.3f sigma %.3f slope %.3f resid %.3f, "
            "track of %zu; right pixel sees z %.2f m (%.2f m from the point, geometry %d vs "
            "%d), template depths %.2f-%.2f m",
            r, ob.frame, ob.left_px.x(), ob.left_px.y(), e, ob.right_px.y() - uR.y(), p_L.z(),
            incidence, a, b, ob.left_right_px, ob.sigma_x_px,
            std::max(std::abs(ob.slope_x), std::abs(ob.slope_y)), ob.residual_rel, gross_in_track,
            z_right, dist_m, hm.geometry, hit.geometry, z_min, z_max);
      }
      scored.push_back({r, e, ob.left_right_px, ob.sigma_x_px,
                        std::max(std::abs(ob.slope_x), std::abs(ob.slope_y)), ob.residual_rel});
    }
  }
  const auto stats = [](const Bin& b) {
    char buf[96];
    if (b.e.empty()) return std::string(" -");
    std::vector<double> v = b.e;
    std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2), v.end());
    const double n = static_cast<double>(b.e.size());
    std::snprintf(buf, sizeof buf, " %zu: %+.3f/%+.3f/%.3f", b.e.size(), b.sum / n, v[v.size() / 2],
                  std::sqrt(b.sq / n));
    return std::string(buf);
  };
  bench::note(
      "  left-right diagnosis (disparity error px, measured - true; n: mean/median/rms); %zu "
      "occluded in the right camera, %zu rays without a hit",
      occluded, missed);
  for (std::size_t r = 0; r < tr.rigs.size(); ++r) {
    std::string inc, z, g;
    for (const Bin& b : by_inc[r]) inc += stats(b);
    for (const Bin& b : by_z[r]) z += stats(b);
    for (const Bin& b : by_g[r]) g += stats(b);
    const Eigen::Vector4d k = AtA[r].ldlt().solve(Atb[r]);
    bench::note("    rig %zu all%s", r, stats(all[r]).c_str());
    bench::note("    rig %zu by incidence [0,45,60,70,80,90] deg:%s", r, inc.c_str());
    bench::note("    rig %zu by depth [0,2,3.5,5,7,inf) m:%s", r, z.c_str());
    bench::note("    rig %zu by disparity gradient |(a,b)| [0,.05,.1,.2,.3,inf):%s", r, g.c_str());
    bench::note(
        "    rig %zu fit e = e0 + ka a + kb b + kd d: e0 %+.4f px, ka %+.3f, kb %+.3f, kd "
        "%+.5f (per px of disparity)",
        r, k(0), k(1), k(2), k(3));
    const std::string suffix = "_rig" + std::to_string(r) + "_" + tag;
    const double n = static_cast<double>(std::max<std::size_t>(1, all[r].e.size()));
    report.info("selfcal_lr_error_mean_px" + suffix, all[r].sum / n, 4);
    report.info("selfcal_lr_error_rms_px" + suffix, std::sqrt(all[r].sq / n), 4);
    report.info("selfcal_lr_observations" + suffix, static_cast<double>(all[r].e.size()), 0);
  }
  // What each of the match's own figures would keep (the others as run), per rig: kept n, mean,
  // median, rms of the errors within 1 px, share beyond 1 px (gross).
  const auto gate = [&](const char* name, const std::vector<double>& limits,
                        const std::function<float(const Scored&)>& f) {
    for (std::size_t r = 0; r < tr.rigs.size(); ++r) {
      std::string row;
      for (double lim : limits) {
        std::vector<double> v;
        std::size_t gross = 0;
        double sum = 0, sq = 0;
        for (const Scored& x : scored) {
          if (x.rig != r || f(x) > lim) continue;
          if (std::abs(x.e) > 1) {
            ++gross;
            continue;
          }
          v.push_back(x.e);
          sum += x.e;
          sq += x.e * x.e;
        }
        char buf[128];
        if (v.empty()) {
          std::snprintf(buf, sizeof buf, " <=%g: -", lim);
        } else {
          std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2),
                           v.end());
          const double n = static_cast<double>(v.size());
          std::snprintf(buf, sizeof buf, " <=%g: %zu %+.3f/%+.3f/%.3f gross %.3f", lim, v.size(),
                        sum / n, v[v.size() / 2], std::sqrt(sq / n),
                        static_cast<double>(gross) / static_cast<double>(v.size() + gross));
        }
        row += buf;
      }
      bench::note("    rig %zu gate %s:%s", r, name, row.c_str());
    }
  };
  gate("left_right_px", {0.03, 0.05, 0.08, 0.15, 0.3, 1e9}, [](const Scored& x) { return x.lr; });
  gate("sigma_x_px", {0.01, 0.02, 0.04, 0.08, 1e9}, [](const Scored& x) { return x.sigma; });
  gate("slope", {0.05, 0.1, 0.15, 0.2, 0.3, 1e9}, [](const Scored& x) { return x.slope; });
  gate("residual_rel", {0.1, 0.2, 0.3, 0.5, 1e9}, [](const Scored& x) { return x.resid; });
  return 0;
}

// --self-calibrate-diagnose, the temporal half: each track's left pixel in every frame against
// the truth's. The track's first stereo observation's left ray (TRUE left camera, TRUE pose) is
// ray-cast into the scene; that point, projected into the true left camera at every later
// frame's true pose, is where the track should be (occluded frames skipped). Error = measured -
// true (raw px), split along the true image motion since the first observation (the flow) and
// across it; `flow scale` = the least-squares factor eps of e_along = eps |flow| (a track that
// lags its feature by eps makes the temporal parallax, hence the depth from motion, (1 - eps)
// times the true one: what the adjustment would take for a depth scale error).
int diagnoseTracks(const Options& o, const DatasetReader& reader, const SurveyBody& body,
                   const std::vector<std::int64_t>& stamps, const std::vector<SurveyTrack>& tracks,
                   const std::string& tag, bench::Report& report) {
  const std::optional<TruthScene> truth_scene = loadTruthScene(o);
  if (!truth_scene) return 1;
  const sim::Scene* scene = truth_scene->scene.get();
  const std::map<std::int64_t, Eigen::Isometry3d> truth = truthPoses(reader, body);
  const sim::VehicleRig tr = truthRigs(o);
  struct Acc {
    std::size_t n = 0;
    double along = 0, across = 0, sq = 0, flow_e = 0, flow_sq = 0;
    void add(double a, double c, double f) {
      ++n;
      along += a;
      across += c;
      sq += a * a + c * c;
      flow_e += a * f;
      flow_sq += f * f;
    }
    std::string str() const {
      if (n == 0) return " -";
      char buf[112];
      const double k = static_cast<double>(n);
      std::snprintf(buf, sizeof buf, " %zu: %+.3f/%+.3f/%.3f eps %+.4f", n, along / k, across / k,
                    std::sqrt(sq / k), flow_sq > 0 ? flow_e / flow_sq : 0.0);
      return buf;
    }
  };
  constexpr int kAges = 9;  // 1..8, 9+
  const std::vector<double> z_edges = {0, 2, 3.5, 5, 7, 100};
  const std::vector<double> loom_edges = {0, 0.005, 0.01, 0.02, 0.04, 1e9};  // |z0/zk - 1| / age
  std::vector<std::vector<Acc>> by_age(tr.rigs.size(), std::vector<Acc>(kAges)),
      by_z(tr.rigs.size(), std::vector<Acc>(z_edges.size() - 1)),
      by_loom(tr.rigs.size(), std::vector<Acc>(loom_edges.size() - 1));
  std::vector<Acc> all(tr.rigs.size());
  std::vector<std::size_t> gross(tr.rigs.size(), 0), first_missed(tr.rigs.size(), 0);
  const auto bin = [](const std::vector<double>& edges, double v) {
    for (std::size_t b = 0; b + 1 < edges.size(); ++b)
      if (v >= edges[b] && v < edges[b + 1]) return static_cast<int>(b);
    return -1;
  };
  for (const SurveyTrack& t : tracks) {
    if (t.rig >= tr.rigs.size() || t.observations.size() < 2) continue;
    const std::size_t r = t.rig;
    const CameraModel& cam = tr.rigs[r].left;
    const SurveyObservation& first = t.observations.front();
    if (first.frame >= stamps.size()) continue;
    const auto it0 = truth.find(stamps[first.frame]);
    if (it0 == truth.end()) continue;
    const Eigen::Isometry3d T0 = it0->second * tr.T_V_L[r];
    const Eigen::Vector3d dir0 = T0.linear() * cam.backproject(first.left_px);
    const sim::SceneHit h0 = scene->intersect(T0.translation(), dir0);
    if (h0.geometry < 0) {
      ++first_missed[r];
      continue;
    }
    const Eigen::Vector3d X_W = T0.translation() + h0.t * dir0;
    const double z0 = (T0.inverse() * X_W).z();
    const Eigen::Vector2d u0 = cam.project(T0.inverse() * X_W);
    for (std::size_t k = 1; k < t.observations.size(); ++k) {
      const SurveyObservation& ob = t.observations[k];
      if (ob.frame >= stamps.size()) continue;
      const auto it = truth.find(stamps[ob.frame]);
      if (it == truth.end()) continue;
      const Eigen::Isometry3d T = it->second * tr.T_V_L[r];
      const Eigen::Vector3d to_X = X_W - T.translation();
      const sim::SceneHit h = scene->intersect(T.translation(), to_X);
      if (h.geometry >= 0 && h.t < 1 - 0.01 / to_X.norm()) continue;  // occluded now
      const Eigen::Vector3d p_L = T.inverse() * X_W;
      if (!(p_L.z() > 0.1)) continue;
      const Eigen::Vector2d u = cam.project(p_L);
      const Eigen::Vector2d e = ob.left_px - u;
      const Eigen::Vector2d flow = u - u0;
      const double f = flow.norm();
      const Eigen::Vector2d dir = f > 1e-6 ? Eigen::Vector2d(flow / f) : Eigen::Vector2d::UnitX();
      const double along = e.dot(dir), across = dir.x() * e.y() - dir.y() * e.x();
      if (e.norm() > 2) {
        ++gross[r];
        continue;
      }
      const int age = static_cast<int>(std::min<std::size_t>(ob.frame - first.frame, kAges)) - 1;
      const double loom = std::abs(z0 / p_L.z() - 1) / static_cast<double>(ob.frame - first.frame);
      all[r].add(along, across, f);
      if (age >= 0) by_age[r][static_cast<std::size_t>(age)].add(along, across, f);
      if (int b = bin(z_edges, p_L.z()); b >= 0)
        by_z[r][static_cast<std::size_t>(b)].add(along, across, f);
      if (int b = bin(loom_edges, loom); b >= 0)
        by_loom[r][static_cast<std::size_t>(b)].add(along, across, f);
    }
  }
  bench::note(
      "  temporal-track diagnosis (left px error vs the track's first observation's true "
      "point; n: mean along the flow / mean across / rms, eps = flow scale error; |e| > 2 px "
      "counted as gross)");
  for (std::size_t r = 0; r < tr.rigs.size(); ++r) {
    std::string age, z, loom;
    for (const Acc& a : by_age[r]) age += a.str();
    for (const Acc& a : by_z[r]) z += a.str();
    for (const Acc& a : by_loom[r]) loom += a.str();
    bench::note("    rig %zu all%s; gross %zu; first ray missed %zu", r, all[r].str().c_str(),
                gross[r], first_missed[r]);
    bench::note("    rig %zu by age 1..8,9+ frames:%s", r, age.c_str());
    bench::note("    rig %zu by depth [0,2,3.5,5,7,inf) m:%s", r, z.c_str());
    bench::note("    rig %zu by looming |z0/z - 1| per frame [0,.005,.01,.02,.04,inf):%s", r,
                loom.c_str());
    const std::string suffix = "_rig" + std::to_string(r) + "_" + tag;
    const double n = static_cast<double>(std::max<std::size_t>(1, all[r].n));
    report.info("selfcal_track_error_rms_px" + suffix, std::sqrt(all[r].sq / n), 4);
    report.info("selfcal_track_flow_scale" + suffix,
                all[r].flow_sq > 0 ? all[r].flow_e / all[r].flow_sq : 0.0, 5);
  }
  return 0;
}

// --self-calibrate N: the rigs refined from the first N frame sets (images only; the truth only
// scores the result), printed as the calibration error's effect before and after.
int selfCalibrate(const Options& o, const fs::path& dir, const std::string& tag, SurveyBody* body,
                  bench::Report& report) {
  const auto t0 = Clock::now();
  auto reader = DatasetReader::open(dir);
  if (!reader) {
    std::fprintf(stderr, "tunnel_drift: %s\n", reader.status().toString().c_str());
    return 1;
  }
  auto source = SurveyFrameSource::create(&*reader, *body);
  if (!source) {
    std::fprintf(stderr, "tunnel_drift: %s\n", source.status().toString().c_str());
    return 1;
  }
  SurveyTrackOptions track_options;
  if (o.self_calibrate_track_frames > 0)
    track_options.max_track_frames = o.self_calibrate_track_frames;
  if (o.self_calibrate_lr) track_options.left_right.model = *o.self_calibrate_lr;
  if (o.self_calibrate_temporal) track_options.temporal_model = *o.self_calibrate_temporal;
  if (o.self_calibrate_lr_check_px > 0)
    track_options.max_left_right_px = o.self_calibrate_lr_check_px;
  if (o.self_calibrate_max_depth_m > 0) track_options.max_depth_m = o.self_calibrate_max_depth_m;
  if (o.self_calibrate_lr_sigma_px >= 0)
    track_options.max_left_right_sigma_px = o.self_calibrate_lr_sigma_px;
  bench::note(
      "  self-calibration front end: left-right %s, check %.3f px, sigma gate %.3f px; frame to "
      "frame %s",
      track_options.left_right.model == LeftRightModel::kAffine ? "affine" : "translation",
      track_options.max_left_right_px, track_options.max_left_right_sigma_px,
      track_options.temporal_model == TemporalModel::kAnchorAffine
          ? "Lucas-Kanade + affine against the anchor patch"
          : "Lucas-Kanade (translation)");
  std::vector<std::int64_t> stamps;
  auto builder = SurveyTrackBuilder::create(body->rigs, track_options);
  if (!builder) {
    std::fprintf(stderr, "tunnel_drift: %s\n", builder.status().toString().c_str());
    return 1;
  }
  for (std::int64_t k = 0; k < o.self_calibrate; ++k) {
    auto next = source->next();
    if (!next) {
      std::fprintf(stderr, "tunnel_drift: %s\n", next.status().toString().c_str());
      return 1;
    }
    if (!next->has_value()) break;
    stamps.push_back((**next).stamp_ns);
    if (Status st = builder->add(**next); !st) {
      std::fprintf(stderr, "tunnel_drift: self-calibration: %s\n", st.toString().c_str());
      return 1;
    }
    if (o.progress_every > 0 && k % o.progress_every == 0) {
      std::string line;
      for (const auto& c : builder->lastCounts()) {
        char buf[160];
        std::snprintf(buf, sizeof buf, " %zu/%zu/%zu/%zu (%zu/%zu/%zu; temporal %zu)", c.tracked,
                      c.started, c.candidates, c.stereo, c.refine_failed, c.check_failed,
                      c.other_failed, c.temporal_failed);
        line += buf;
      }
      std::fprintf(stderr,
                   "self-calibration frame %lld: tracked/new/candidates/stereo (refused: "
                   "refinement/check/other) per rig%s\n",
                   static_cast<long long>(k), line.c_str());
    }
  }
  const std::vector<SurveyTrack> tracks = builder->tracks();
  const double t_tracks = seconds(t0, Clock::now());
  if (o.self_calibrate_diagnose)
    if (int rc = diagnoseLeftRight(o, *reader, *body, stamps, tracks, tag, report); rc != 0)
      return rc;
  if (o.self_calibrate_diagnose)
    if (int rc = diagnoseTracks(o, *reader, *body, stamps, tracks, tag, report); rc != 0) return rc;
  SurveyCalibrationOptions calibration_options;
  calibration_options.estimate_mounts = o.self_calibrate_mounts;
  calibration_options.model = o.self_calibrate_model;
  bench::note(
      "  self-calibration back end: model %s, mounts %s",
      o.self_calibrate_model == SurveyCalibrationModel::kFull ? "full"
      : o.self_calibrate_model == SurveyCalibrationModel::kIntrinsics
          ? "intrinsics (focal scales, principal points)"
          : "disparity (one focal scale + the right cx per rig)",
      calibration_options.estimate_mounts && o.self_calibrate_model == SurveyCalibrationModel::kFull
          ? "estimated"
          : "held at the input");
  if (o.self_calibrate_compare_models) {
    const sim::VehicleRig truth_rigs = truthRigs(o);
    for (SurveyCalibrationModel m :
         {SurveyCalibrationModel::kFull, SurveyCalibrationModel::kIntrinsics,
          SurveyCalibrationModel::kDisparity}) {
      SurveyCalibrationOptions co = calibration_options;
      co.model = m;
      const char* name = m == SurveyCalibrationModel::kFull         ? "full"
                         : m == SurveyCalibrationModel::kIntrinsics ? "intrinsics"
                                                                    : "disparity";
      const auto t_m = Clock::now();
      auto rm = calibrateSurveyRigs(body->rigs, tracks, co);
      if (!rm) {
        bench::note("  model %s: refused: %s", name, rm.status().toString().c_str());
        continue;
      }
      std::string line;
      for (std::size_t r = 0; r < body->rigs.size() && r < truth_rigs.rigs.size(); ++r) {
        const CalibrationEffect e =
            calibrationEffect(truth_rigs.rigs[r], rm->rigs[r].rig, truth_rigs.T_V_L[r]);
        char buf[200];
        std::snprintf(buf, sizeof buf,
                      "; rig %zu scale %+.5f, depth error at 2 / 5 m %+.4f / %+.4f %%, disparity "
                      "offset %+.3f px, residual %.4f m",
                      r, e.scale_minus_1, 100 * e.depth_error_rel_2m, 100 * e.depth_error_rel_5m,
                      e.disparity_offset_px, e.residual_rms_m);
        line += buf;
        report.info(
            std::string("selfcal_model_") + name + "_scale_rig" + std::to_string(r) + "_" + tag,
            e.scale_minus_1, 5);
      }
      bench::note("  model %s: %zu estimated, rms %.3f -> %.3f px, %.1f s%s", name,
                  rm->estimated_index.size(), rm->rms_before_px, rm->rms_after_px,
                  seconds(t_m, Clock::now()), line.c_str());
    }
  }
  auto res = calibrateSurveyRigs(body->rigs, tracks, calibration_options);
  if (!res) {
    std::fprintf(stderr, "tunnel_drift: self-calibration refused: %s\n",
                 res.status().toString().c_str());
    return 1;
  }
  bench::note(
      "  self-calibration from %zu frame sets (%zu left out, %zu segments; %.2f m travelled): "
      "%zu tracks, %zu "
      "points, %zu "
      "observations, %zu outliers; reprojection rms %.3f -> %.3f px (sigma0 %.3f), %d "
      "iterations, smallest scaled eigenvalue %.2e; %.1f s tracks + %.1f s adjustment",
      builder->frames(), res->frames_left_out, res->segments, res->travel_m, tracks.size(),
      res->points, res->observations, res->outliers, res->rms_before_px, res->rms_after_px,
      res->sigma0_px, res->iterations, res->smallest_eigenvalue, t_tracks,
      seconds(t0, Clock::now()) - t_tracks);
  std::string fixed;
  for (const std::string& f : res->fixed_unobservable) fixed += " " + f;
  bench::note("  fixed as unobservable:%s", fixed.empty() ? " none" : fixed.c_str());
  std::string held;
  for (const std::string& f : res->prior_dominated) held += " " + f;
  bench::note("  held by the prior (data barely moved them):%s",
              held.empty() ? " none" : held.c_str());
  const sim::VehicleRig truth_rigs = truthRigs(o);
  for (std::size_t r = 0; r < body->rigs.size() && r < truth_rigs.rigs.size(); ++r) {
    const Eigen::VectorXd true_corr = rigParameterDifference(body->rigs[r].rig, truth_rigs.rigs[r]);
    for (int k = 0; k < kSurveyRigParameters; ++k) {
      const int idx = static_cast<int>(r) * kSurveyRigParameters + k;
      const auto i = static_cast<Eigen::Index>(idx);
      const bool est = res->estimated[static_cast<std::size_t>(idx)];
      if (!est) continue;
      if (k < kRigParameterCount)
        bench::note("    %-28s %+.3e +- %.1e (truth %+.3e)", surveyParameterName(idx).c_str(),
                    res->correction(i), res->sigma(i), true_corr(k));
      else
        bench::note("    %-28s %+.3e +- %.1e", surveyParameterName(idx).c_str(), res->correction(i),
                    res->sigma(i));
    }
    const CalibrationEffect before =
        calibrationEffect(truth_rigs.rigs[r], body->rigs[r].rig, truth_rigs.T_V_L[r]);
    const CalibrationEffect after =
        calibrationEffect(truth_rigs.rigs[r], res->rigs[r].rig, truth_rigs.T_V_L[r]);
    bench::note(
        "  rig %zu before -> after self-calibration: scale %+.5f -> %+.5f, depth error on the "
        "axis at 2 m %+.4f -> %+.4f %%, at 5 m %+.4f -> %+.4f %%, disparity offset %+.3f -> "
        "%+.3f px, residual %.4f -> %.4f m rms",
        r, before.scale_minus_1, after.scale_minus_1, 100 * before.depth_error_rel_2m,
        100 * after.depth_error_rel_2m, 100 * before.depth_error_rel_5m,
        100 * after.depth_error_rel_5m, before.disparity_offset_px, after.disparity_offset_px,
        before.residual_rms_m, after.residual_rms_m);
    const std::string suffix = "_rig" + std::to_string(r) + "_" + tag;
    report.info("selfcal_scale_before" + suffix, before.scale_minus_1, 5);
    report.info("selfcal_scale_after" + suffix, after.scale_minus_1, 5);
    report.info("selfcal_disparity_offset_before_px" + suffix, before.disparity_offset_px, 3);
    report.info("selfcal_disparity_offset_after_px" + suffix, after.disparity_offset_px, 3);
  }
  report.info("selfcal_rms_after_px_" + tag, res->rms_after_px, 3);
  report.info("selfcal_frames_used_" + tag,
              static_cast<double>(builder->frames() - res->frames_left_out), 0);
  report.info("selfcal_points_" + tag, static_cast<double>(res->points), 0);
  for (std::size_t r = 0; r < body->rigs.size(); ++r) body->rigs[r] = res->rigs[r];
  return 0;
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
  if (o.true_calibration) {
    // The rigs the simulator rendered with (sim::makeVehicleRig at the dataset's size); the
    // mounts T_V_L are the manifest's already (the simulator perturbs only the rigs).
    const sim::VehicleRig truth_rigs = truthRigs(o);
    if (truth_rigs.rigs.size() != body->rigs.size()) {
      std::fprintf(stderr, "tunnel_drift: --true-calibration: rig count differs\n");
      return 1;
    }
    for (std::size_t r = 0; r < body->rigs.size(); ++r) {
      body->rigs[r].rig = truth_rigs.rigs[r];
      body->rigs[r].T_B_L = truth_rigs.T_V_L[r];
    }
    bench::note("  --true-calibration: tracking with the simulator's true rigs");
  }
  std::vector<double> true_offset_px;  // per rig, the calibration error's (0 with the truth)
  {
    const sim::VehicleRig truth_rigs = truthRigs(o);
    for (std::size_t r = 0; r < std::min(truth_rigs.rigs.size(), body->rigs.size()); ++r) {
      const CalibrationEffect ce =
          calibrationEffect(truth_rigs.rigs[r], body->rigs[r].rig, truth_rigs.T_V_L[r]);
      true_offset_px.push_back(ce.disparity_offset_px);
      bench::note(
          "  calibration error alone, rig %zu: scale %+.5f, rotation %.4f deg, residual %.4f m "
          "rms; depth error on the axis %+.4f %% at 2 m, %+.4f %% at 5 m; disparity offset "
          "%+.3f px over the view (%+.3f px on the axis)",
          r, ce.scale_minus_1, ce.rotation_deg, ce.residual_rms_m, 100 * ce.depth_error_rel_2m,
          100 * ce.depth_error_rel_5m, ce.disparity_offset_px, ce.disparity_offset_axial_px);
    }
  }
  if (o.self_calibrate > 0) {
    if (int rc = selfCalibrate(o, *dir, tag, &*body, report); rc != 0) return rc;
  }
  const std::map<std::int64_t, Eigen::Isometry3d> truth = truthPoses(*reader, *body);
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
  if (o.sgbm_mode) config.stereo.sgbm_mode = *o.sgbm_mode;
  if (o.max_fused_sigma_m > 0) config.max_fused_sigma_m = o.max_fused_sigma_m;
  if (o.full_resolution_far_depth_m >= 0)
    config.full_resolution_far_depth_m = o.full_resolution_far_depth_m;
  bench::note("  full-resolution far band from %.2f m (0 = off)",
              config.full_resolution_far_depth_m);
  if (o.reanchor_m >= 0) config.reanchor_distance_m = o.reanchor_m;
  if (o.offset_calibration) config.estimate_disparity_offset = *o.offset_calibration;
  if (o.offset_apply_sigma_px >= 0)
    config.disparity_offset_apply_sigma_px = o.offset_apply_sigma_px;
  bench::note("  disparity-offset self-calibration %s (applied below %.3f px 1-sigma)",
              config.estimate_disparity_offset ? "on" : "off",
              config.disparity_offset_apply_sigma_px);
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
  std::vector<mapping::ViewId> view_ids;     // per view (a frame's rigs share one)
  std::vector<DepthCoverageImage> coverage;  // per view, --diagnose-map only
  std::optional<CoverageBuilder> coverage_builder;
  if (o.diagnose_map) {
    auto b = CoverageBuilder::create(config);
    if (!b) {
      std::fprintf(stderr, "tunnel_drift: %s\n", b.status().toString().c_str());
      return 1;
    }
    coverage_builder = std::move(*b);
  }
  double true_distance_m = 0;
  std::optional<Eigen::Isometry3d> previous_truth;
  double turn_error_m = 0, turn_distance_m = 0, turn_sigma_m = 0;
  // The same 1-sigma from the a priori chain (TrackedFrame::a_priori_chain_covariance plus the
  // scale term: the reported figure before VisualOdometryConfig::a_posteriori_variance).
  double turn_sigma_prior_m = 0, sigma_prior_m = 0;
  bool came_back = false;
  Eigen::Isometry3d final_truth = config.T_W_B_start, final_estimate = config.T_W_B_start;
  std::FILE* trace = nullptr;
  if (!o.trace.empty()) {
    // One file per run: with several speeds, FILE_<speed tag>.
    const fs::path path = o.speeds.size() > 1 ? fs::path(o.trace.string() + "_" + tag) : o.trace;
    trace = std::fopen(path.c_str(), "w");
    if (!trace) {
      std::fprintf(stderr, "tunnel_drift: cannot write %s\n", path.c_str());
      return 1;
    }
    // Errors (estimate - truth) in the TRUE body frame: x along-track, y lateral (left), z
    // up; rotation error R_true^T R_est as a rotation vector (roll x, pitch y, yaw z), deg.
    // link_*: the registration's own error, (T_W_Br^-1 T_W_B) estimated vs true, in Br.
    std::fprintf(trace,
                 "k,returning,state,view,ref,switched,matched,inliers,ratio,inl_rig0,inl_rig1,"
                 "window_px,true_dist_m,err_x,err_y,err_z,err_m,roll_deg,pitch_deg,yaw_deg,"
                 "sigma_m,ref_k,ref_returning,ref_gap_m,link_x,link_y,link_z,link_rot_deg,"
                 "ref_err_m,link_nees_t,link_nees_r,link_nees_6,link_sigma_t_m,variance_factor,"
                 "chain_sx,chain_sy,chain_sz,scale_sx,scale_sy,scale_sz,chain_nees_t,"
                 "chain_roll_deg,chain_pitch_deg,chain_yaw_deg,sigma_prior_m,link_nees_t_post,"
                 "offset0_px,offset0_sigma_px,offset0_applied_px,offset1_px,offset1_sigma_px,"
                 "offset1_applied_px\n");
  }
  std::map<mapping::ViewId, ViewRecord> view_records;
  const auto t0 = Clock::now();
  std::size_t k = 0;
  for (;; ++k) {
    if (o.stop_after >= 0 && static_cast<std::int64_t>(k) >= o.stop_after) break;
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
    sigma_prior_m = std::sqrt(std::max(
        0.0, (tracked->a_priori_chain_covariance + tracked->covariance - tracked->chain_covariance)
                 .topLeftCorner<3, 3>()
                 .trace()));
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
      turn_sigma_m = (*vo)->drift().sigma_position_m;
      turn_sigma_prior_m = sigma_prior_m;
    }
    final_estimate = tracked->T_W_B;
    if (tracked->state != TrackingState::kLost)
      view_records[tracked->view] = {k, returning, true_distance_m, T_W_B_true, tracked->T_W_B};
    if (trace) {
      const Eigen::Matrix3d R_true = T_W_B_true.linear();
      const Eigen::Vector3d e =
          R_true.transpose() * (tracked->T_W_B.translation() - T_W_B_true.translation());
      const Eigen::Vector3d rot =
          rotationVector(R_true.transpose() * tracked->T_W_B.linear()) * 180.0 / M_PI;
      const auto inl = [&](std::size_t r) {
        return r < tracked->inliers_per_rig.size() ? tracked->inliers_per_rig[r] : std::size_t{0};
      };
      std::fprintf(trace,
                   "%zu,%d,%s,%u,%u,%d,%zu,%zu,%.4f,%zu,%zu,%.2f,%.4f,%.5f,%.5f,%.5f,%.5f,"
                   "%.5f,%.5f,%.5f,%.5f",
                   k, returning ? 1 : 0, trackingStateName(tracked->state), tracked->view,
                   tracked->reference, tracked->reference_switched ? 1 : 0,
                   tracked->features_matched, tracked->inliers, tracked->inlier_ratio, inl(0),
                   inl(1), tracked->mean_search_window_px, true_distance_m, e.x(), e.y(), e.z(),
                   e.norm(), rot.x(), rot.y(), rot.z(), (*vo)->drift().sigma_position_m);
      const auto ref = view_records.find(tracked->reference);
      double nees_post = std::nan("");
      if (tracked->state == TrackingState::kTracked && ref != view_records.end()) {
        const ViewRecord& rv = ref->second;
        const Eigen::Isometry3d link_est = rv.T_W_B_est.inverse() * tracked->T_W_B;
        const Eigen::Isometry3d link_true = rv.T_W_B_true.inverse() * T_W_B_true;
        const Eigen::Vector3d dl = link_est.translation() - link_true.translation();
        const double dr =
            rotationVector(link_true.linear().transpose() * link_est.linear()).norm() * 180.0 /
            M_PI;
        std::fprintf(trace, ",%zu,%d,%.4f,%.5f,%.5f,%.5f,%.5f,%.5f", rv.k, rv.returning ? 1 : 0,
                     (T_W_B_true.translation() - rv.T_W_B_true.translation()).norm(), dl.x(),
                     dl.y(), dl.z(), dr,
                     (rv.T_W_B_est.translation() - rv.T_W_B_true.translation()).norm());
        // The link error against the registration's own covariance (002 Eq. (5)), in the
        // absoluteOrientation convention (left perturbation in Br): normalised errors
        // e^T C^-1 e, about 3 / 3 / 6 on average when the covariance is right.
        Eigen::Matrix<double, 6, 1> el;
        el.head<3>() = dl;
        el.tail<3>() = rotationVector(link_est.linear() * link_true.linear().transpose());
        const Eigen::Matrix<double, 6, 6>& Cl = tracked->link_covariance;
        const double nt = dl.dot(Cl.topLeftCorner<3, 3>().ldlt().solve(dl));
        const double nr = el.tail<3>().dot(Cl.bottomRightCorner<3, 3>().ldlt().solve(el.tail<3>()));
        const double n6 = el.dot(Cl.ldlt().solve(el));
        // Against the reported link: sigma_0^2 C plus the scale term on the link's translation.
        const Eigen::Vector3d tl = link_est.translation();
        const Eigen::Matrix3d Cp =
            tracked->variance_factor * Cl.topLeftCorner<3, 3>() +
            tracked->scale_sigma * tracked->scale_sigma * tl * tl.transpose();
        nees_post = dl.dot(Cp.ldlt().solve(dl));
        std::fprintf(trace, ",%.4f,%.4f,%.4f,%.6f,%.4f", nt, nr, n6,
                     std::sqrt(std::max(0.0, Cl.topLeftCorner<3, 3>().trace())),
                     tracked->variance_factor);
      } else {
        std::fprintf(trace, ",,,,,,,,,,,,,");
      }
      // The chain (002 Eq. (7)) and the scale term per axis of the true body frame, and the
      // error's normalised size against the chain alone.
      const Eigen::Matrix3d Cc =
          R_true.transpose() * tracked->chain_covariance.topLeftCorner<3, 3>() * R_true;
      const Eigen::Vector3d dp =
          R_true.transpose() * (tracked->T_W_B.translation() - config.T_W_B_start.translation());
      const Eigen::Vector3d ss = tracked->scale_sigma * dp.cwiseAbs();
      const Eigen::Matrix3d Cr =
          R_true.transpose() * tracked->chain_covariance.bottomRightCorner<3, 3>() * R_true;
      const double nc = Cc.trace() > 0 ? e.dot(Cc.ldlt().solve(e)) : 0.0;
      std::fprintf(trace, ",%.5f,%.5f,%.5f,%.5f,%.5f,%.5f,%.4f,%.4f,%.4f,%.4f,%.5f,%.4f",
                   std::sqrt(Cc(0, 0)), std::sqrt(Cc(1, 1)), std::sqrt(Cc(2, 2)), ss.x(), ss.y(),
                   ss.z(), nc, std::sqrt(Cr(0, 0)) * 180.0 / M_PI,
                   std::sqrt(Cr(1, 1)) * 180.0 / M_PI, std::sqrt(Cr(2, 2)) * 180.0 / M_PI,
                   sigma_prior_m, nees_post);
      // The disparity-offset self-calibration per rig (empty when off).
      const DriftStatistics& ds = (*vo)->drift();
      for (std::size_t r = 0; r < 2; ++r) {
        if (r < ds.disparity_offset_px.size()) {
          std::fprintf(trace, ",%.4f,%.4f,%.4f", ds.disparity_offset_px[r],
                       ds.disparity_offset_sigma_px[r], ds.disparity_offset_applied_px[r]);
        } else {
          std::fprintf(trace, ",,,");
        }
      }
      std::fprintf(trace, "\n");
    }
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
        view_ids.push_back(tracked->view);
        if (coverage_builder) {
          auto c = coverage_builder->build(set, d);
          if (!c) {
            std::fprintf(stderr, "tunnel_drift: coverage: %s\n", c.status().toString().c_str());
            return 1;
          }
          coverage.push_back(std::move(*c));
        }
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
  if (trace) std::fclose(trace);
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
  if (came_back && turn_distance_m > 0) {  // out and back: errors may cancel at the end
    report.atMost("drift_pct_at_turn_" + tag, 100.0 * turn_error_m / turn_distance_m, 1.0, 3);
    // The predicted 1-sigma against the error at the turn too: at the end of a run whose return
    // leg re-anchors to its outbound views the error is that of the first views (millimetres),
    // and the factor there says little about the covariance of the chain.
    report.info("predicted_sigma_at_turn_m_" + tag, turn_sigma_m, 4);
    if (turn_sigma_m > 0 && turn_error_m > 0)
      report.info("sigma_factor_at_turn_" + tag,
                  std::max(turn_sigma_m / turn_error_m, turn_error_m / turn_sigma_m), 2);
    // The a priori chain's figure (before the a posteriori variance factor), same poses.
    report.info("predicted_sigma_a_priori_at_turn_m_" + tag, turn_sigma_prior_m, 4);
    if (turn_sigma_prior_m > 0 && turn_error_m > 0)
      report.info("sigma_factor_a_priori_at_turn_" + tag,
                  std::max(turn_sigma_prior_m / turn_error_m, turn_error_m / turn_sigma_prior_m),
                  2);
  }
  // A run's figures mean little when it was not tracked (a lost tracker coasting back to the
  // start can end near it).
  report.atLeast("tracked_share_" + tag,
                 static_cast<double>(d.tracked) / static_cast<double>(std::max<std::size_t>(1, k)),
                 0.95, 3);
  report.info("predicted_sigma_m_" + tag, predicted, 4);
  report.info("actual_error_m_" + tag, actual_error_m, 4);
  report.atMost("sigma_factor_" + tag, factor, 2.0, 2);
  report.info("predicted_sigma_a_priori_m_" + tag, sigma_prior_m, 4);
  if (sigma_prior_m > 0 && actual_error_m > 0)
    report.info("sigma_factor_a_priori_" + tag,
                std::max(sigma_prior_m / actual_error_m, actual_error_m / sigma_prior_m), 2);
  report.info("lost_frames_" + tag, static_cast<double>(d.lost), 0);
  // The self-calibrated disparity offsets (VisualOdometryConfig::estimate_disparity_offset)
  // next to the calibration error's own (CalibrationEffect::disparity_offset_px).
  for (std::size_t r = 0; r < d.disparity_offset_px.size(); ++r) {
    const std::string rig = "rig" + std::to_string(r) + "_" + tag;
    const double truth_px = r < true_offset_px.size() ? true_offset_px[r] : std::nan("");
    bench::note(
        "  disparity offset rig %zu: estimated %+.3f +- %.3f px (applied %+.3f, %zu "
        "observations), calibration error's %+.3f px",
        r, d.disparity_offset_px[r], d.disparity_offset_sigma_px[r],
        d.disparity_offset_applied_px[r], d.disparity_offset_observations, truth_px);
    report.info("disparity_offset_px_" + rig, d.disparity_offset_px[r], 3);
    report.info("disparity_offset_sigma_px_" + rig, d.disparity_offset_sigma_px[r], 3);
    report.info("disparity_offset_true_px_" + rig, truth_px, 3);
  }
  if (d.error_pct_of_distance)  // the tracker's own figure (over its estimated path length)
    report.info("tracker_reported_error_pct_" + tag, *d.error_pct_of_distance, 3);

  // The ground truth: the scene's meshes (what the simulator rendered).
  const std::optional<TruthScene> truth_scene = loadTruthScene(o);
  if (!truth_scene) return 1;
  const sim::Scene* scene = truth_scene->scene.get();
  const mapping::TriangleMesh gt = sceneMesh(truth_scene->description);
  // The map's mesh as the tracker's fusion defines it (fusedMapMesherConfig: surfaces whose
  // fused 1-sigma is at most map_max_sigma_m); --mesh-min-weight W overrides the weight.
  auto mesher_or = fusedMapMesherConfig(config.map_max_sigma_m);
  if (!mesher_or) {
    std::fprintf(stderr, "tunnel_drift: %s\n", mesher_or.status().toString().c_str());
    return 1;
  }
  mapping::MesherConfig mesher = *mesher_or;
  if (o.mesh_min_weight >= 0) mesher.min_weight = static_cast<float>(o.mesh_min_weight);
  bench::note("  map meshed at min weight %.3f (fused 1-sigma <= %.4f m)", mesher.min_weight,
              mesher.min_weight > 0 ? 0.01 / std::sqrt(mesher.min_weight) : INFINITY);
  const mapping::TriangleMesh fused = mapping::extractMesh(volume, mesher);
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
        evaluateMapCompletion(fused, accuracy->registration.T_R_M, gt, *scene, views, eval);
    completion_raw =
        evaluateMapCompletion(fused, Eigen::Isometry3d::Identity(), gt, *scene, views, eval);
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
  const mapping::TriangleMesh truth_mesh = mapping::extractMesh(at_truth, mesher);
  if (!truth_mesh.empty()) {
    auto a = evaluateMapAccuracy(truth_mesh, gt, eval);
    auto c =
        evaluateMapCompletion(truth_mesh, Eigen::Isometry3d::Identity(), gt, *scene, views, eval);
    if (a && c) {
      report.info("map_rms_true_poses_unregistered_m_" + tag, a->rms_unregistered_m, 4);
      report.info("map_median_true_poses_unregistered_m_" + tag, a->median_unregistered_m, 4);
      report.info("map_completion_5cm_true_poses_" + tag, c->completion, 4);
    }
    if (o.diagnose_map)
      printMapDiagnosis(truth_mesh, at_truth, gt, *scene, views, view_ids, coverage, config, eval,
                        tag, report);
  }
  // --mesh-weight-sweep: the same volumes meshed at other minimum weights (the trade-off
  // between completion and RMS without re-tracking), scored exactly as above.
  for (double w : o.mesh_weight_sweep) {
    mapping::MesherConfig mc = mesher;
    mc.min_weight = static_cast<float>(w);
    const mapping::TriangleMesh m = mapping::extractMesh(volume, mc);
    const mapping::TriangleMesh mt = mapping::extractMesh(at_truth, mc);
    if (m.empty() || mt.empty()) continue;
    auto a = evaluateMapAccuracy(m, gt, eval);
    auto at = evaluateMapAccuracy(mt, gt, eval);
    if (!a || !at) continue;
    auto c = evaluateMapCompletion(m, a->registration.T_R_M, gt, *scene, views, eval);
    auto ct = evaluateMapCompletion(mt, Eigen::Isometry3d::Identity(), gt, *scene, views, eval);
    if (!c || !ct) continue;
    bench::note(
        "  mesh min weight %.3f: map rms %.4f (median %.4f, outliers %.4f), completion "
        "%.4f; true poses rms %.4f, completion %.4f",
        w, a->rms_registered_m, a->median_registered_m,
        static_cast<double>(a->outliers_registered) /
            static_cast<double>(std::max<std::size_t>(1, a->fused_samples)),
        c->completion, at->rms_unregistered_m, ct->completion);
  }

  // Outbound vs return (002 Fig. 7): the two models fused separately, return registered to
  // outbound.
  const mapping::TriangleMesh out_mesh = mapping::extractMesh(outbound, mesher);
  const mapping::TriangleMesh ret_mesh = mapping::extractMesh(inbound, mesher);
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
    else if (arg("--full-res-far"))
      o.full_resolution_far_depth_m = std::atof(argv[++i]);
    else if (arg("--downsample"))
      o.downsample = std::atoi(argv[++i]);
    else if (arg("--sgbm-mode") && bench::sgbmModeFromName(argv[i + 1]))
      o.sgbm_mode = bench::sgbmModeFromName(argv[++i]);
    else if (arg("--progress-every"))
      o.progress_every = std::max(1, std::atoi(argv[++i]));
    else if (arg("--stop-after"))
      o.stop_after = std::atoll(argv[++i]);
    else if (arg("--reanchor-m"))
      o.reanchor_m = std::atof(argv[++i]);
    else if (arg("--trace"))
      o.trace = argv[++i];
    else if (std::strcmp(argv[i], "--true-calibration") == 0)
      o.true_calibration = true;
    else if (arg("--offset-calibration"))
      o.offset_calibration = std::strcmp(argv[++i], "off") != 0;
    else if (arg("--offset-apply-sigma"))
      o.offset_apply_sigma_px = std::atof(argv[++i]);
    else if (std::strcmp(argv[i], "--diagnose-map") == 0)
      o.diagnose_map = true;
    else if (arg("--mesh-min-weight"))
      o.mesh_min_weight = std::atof(argv[++i]);
    else if (arg("--mesh-weight-sweep"))
      o.mesh_weight_sweep = parseList(argv[++i]);
    else if (arg("--self-calibrate-track-frames"))
      o.self_calibrate_track_frames = std::atoi(argv[++i]);
    else if (arg("--self-calibrate"))
      o.self_calibrate = std::strtoll(argv[++i], nullptr, 10);
    else if (arg("--self-calibrate-lr")) {
      ++i;
      o.self_calibrate_lr = std::strcmp(argv[i], "translation") == 0 ? LeftRightModel::kTranslation
                                                                     : LeftRightModel::kAffine;
    } else if (arg("--self-calibrate-lr-check"))
      o.self_calibrate_lr_check_px = std::atof(argv[++i]);
    else if (arg("--self-calibrate-lr-sigma"))
      o.self_calibrate_lr_sigma_px = std::atof(argv[++i]);
    else if (arg("--self-calibrate-mounts"))
      o.self_calibrate_mounts = std::strcmp(argv[++i], "off") != 0;
    else if (arg("--self-calibrate-max-depth"))
      o.self_calibrate_max_depth_m = std::atof(argv[++i]);
    else if (arg("--self-calibrate-temporal")) {
      ++i;
      o.self_calibrate_temporal = std::strcmp(argv[i], "translation") == 0
                                      ? TemporalModel::kTranslation
                                      : TemporalModel::kAnchorAffine;
    } else if (arg("--self-calibrate-model")) {
      ++i;
      o.self_calibrate_model =
          std::strcmp(argv[i], "intrinsics") == 0  ? SurveyCalibrationModel::kIntrinsics
          : std::strcmp(argv[i], "disparity") == 0 ? SurveyCalibrationModel::kDisparity
                                                   : SurveyCalibrationModel::kFull;
    } else if (std::strcmp(argv[i], "--self-calibrate-compare-models") == 0) {
      o.self_calibrate_compare_models = true;
    } else if (std::strcmp(argv[i], "--self-calibrate-diagnose") == 0)
      o.self_calibrate_diagnose = true;
    else if (arg("--seed"))
      o.seed = std::strtoull(argv[++i], nullptr, 10);
    else {
      std::fprintf(
          stderr,
          "usage: tunnel_drift_bench [--data DIR] [--cache DIR] [--keep DIR] [--scene "
          "NAME] [--speeds 0.3,0.4,0.5] [--frames N] [--length-m L] [--route-m M] [--width W] "
          "[--height H] [--seed S] [--progress-every N] [--dump K DIR] [--downsample 1|2|4] "
          "[--sgbm-mode 5path|3way|8path|hh4] "
          "[--max-fused-sigma M] [--full-res-far M] [--stop-after N] [--trace FILE.csv] "
          "[--true-calibration] "
          "[--offset-calibration on|off] [--offset-apply-sigma S] "
          "[--reanchor-m M] [--diagnose-map] [--mesh-min-weight W] "
          "[--mesh-weight-sweep W1,W2,...] [--self-calibrate N] [--self-calibrate-track-frames "
          "N] [--self-calibrate-lr translation|affine] [--self-calibrate-lr-check PX] "
          "[--self-calibrate-lr-sigma PX] [--self-calibrate-max-depth M] "
          "[--self-calibrate-mounts on|off] "
          "[--self-calibrate-temporal translation|affine] "
          "[--self-calibrate-model full|intrinsics|disparity] [--self-calibrate-compare-models] "
          "[--self-calibrate-diagnose]\n");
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
