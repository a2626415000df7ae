// Renders a CameraModel at a pose T_W_C in a sim::Scene: per-pixel depth (z in C, metres), the
// surface point in W and an 8-bit intensity image lit by a light on the camera.
//
// Image model (per pixel, one ray per sub-sample through the *distorted* pixel grid: the ray of
// a pixel comes from CameraModel::backproject, so the image is the distorted image):
//   DN = exposure * light_dn_at_1m * albedo * |cos(incidence)| / r^2 + ambient_dn   (Lambertian,
//        point light at the camera centre or a given point, 1/r^2 falloff, r = distance from the
//        light in metres)
//   + N(0, read_noise_dn), then clamped to [0, 255] and rounded (8-bit quantisation).
// The read noise is a counter-based hash of (seed, camera, pixel), so a render is a pure
// function of (scene, camera, pose, config, seed), independent of thread scheduling.
// Noise textures are band-limited per pixel (octaves finer than two pixel footprints are
// dropped), which avoids aliasing far away and costs less there.
// Speed (bench/run simulator): about 80 ms of CPU per 1280x1024 frame in the Edgar mine
// (rtcIntersect16 over 16-pixel row packets, TBB over rows, 8-wide vector noise).
#pragma once

#include <cstdint>
#include <memory>
#include <mutex>
#include <opencv2/core/mat.hpp>
#include <random>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/camera.hpp"
#include "adit/tracking/sources/sim/scene.hpp"

namespace adit::tracking::sim {

struct RenderConfig {
  double light_dn_at_1m = 10000;  // DN of an albedo-1 surface facing the light at 1 m
  double exposure = 1.0;          // relative exposure time x gain
  double ambient_dn = 2.0;
  double read_noise_dn = 1.5;  // Gaussian sigma, DN (0: no noise)
  int supersampling = 1;       // n x n sub-pixel rays, box-filtered (antialiased edges)
  bool want_depth = true;      // CV_32FC1 z in C (metres), 0 where nothing was hit
  bool want_points = false;    // CV_32FC3 hit point in W, NaN where nothing was hit
  double max_range_m = 1e4;
};

struct RenderOutput {
  cv::Mat image;     // CV_8UC1
  cv::Mat depth_m;   // CV_32FC1 or empty; of the centre sub-sample (pixel centre when n is odd)
  cv::Mat points_W;  // CV_32FC3 or empty
};

class Renderer {
 public:
  explicit Renderer(std::shared_ptr<const Scene> scene, RenderConfig config = {});

  // Thread-safe (ray tables are cached per camera under a lock). seed selects the read noise.
  // light_W: the point light's position in W; nullptr = at the camera centre. kInvalidArgument
  // when the camera model, the pose or the light is unusable (naming it).
  StatusOr<RenderOutput> render(const CameraModel& camera, const Eigen::Isometry3d& T_W_C,
                                std::uint64_t seed, const Eigen::Vector3d* light_W = nullptr) const;
  // Both cameras of a rig, the left at T_W_L, the right at T_W_L * T_L_R (noise seeds differ),
  // lit by ONE light midway between the two camera centres, as a rig's lamp lights both views
  // alike. (A light on each camera would light the same surface point differently in the two
  // images: with a 0.3 m baseline and a wall 1 m away, 1 / r^2 differs by up to 1.7x between
  // them, which no stereo matcher's cost tolerates.)
  StatusOr<std::pair<RenderOutput, RenderOutput>> renderStereo(const StereoRig& rig,
                                                               const Eigen::Isometry3d& T_W_L,
                                                               std::uint64_t seed) const;

  const RenderConfig& config() const { return config_; }
  // Not while another thread renders with this renderer.
  void setConfig(const RenderConfig& config) { config_ = config; }
  const Scene& scene() const { return *scene_; }

 private:
  struct RayTable;
  std::shared_ptr<const RayTable> rayTable(const CameraModel& camera, int supersampling) const;

  std::shared_ptr<const Scene> scene_;
  RenderConfig config_;
  mutable std::mutex mutex_;
  mutable std::vector<std::shared_ptr<const RayTable>> tables_;
};

// --- Auto exposure ---------------------------------------------------------------------------
// The exposure control of a machine-vision camera, run per stereo rig (both cameras take the
// same exposure, as a rig's master/slave exposure sync does, so the stereo matcher sees equal
// gains). With the light on the vehicle, brightness falls with 1 / r^2: a fixed exposure either
// burns out a wall 1 m away (no texture, no disparity, no features) or leaves it dark, and the
// rock a drive's walls show changes from metre to metre. Real cameras therefore meter every
// frame. The rule here is a percentile meter: the `percentile` quantile of the previous frame's
// left image is driven to `target_dn`, by at most a factor `max_step` per frame (a real camera
// settles over a few frames; a burnt-out percentile says only "too bright", hence the cap), and
// exposure stays in [min_exposure, max_exposure].
struct AutoExposureConfig {
  bool enabled = true;
  double percentile = 0.98;  // of the pixels of the left image
  double target_dn = 220;    // what that quantile should read (8-bit)
  double max_step = 4;       // largest change factor per frame (> 1)
  double min_exposure = 1.0 / 256, max_exposure = 16;
  Status validate() const;  // names the bad field
};

class AutoExposure {
 public:
  explicit AutoExposure(AutoExposureConfig config = {}, double initial_exposure = 1.0);
  double exposure() const { return exposure_; }
  // Meters `image` (CV_8UC1, taken at exposure()) and sets the exposure for the next frame.
  // Returns true when the exposure changed by less than 5 % (settled).
  bool update(const cv::Mat& image);

 private:
  AutoExposureConfig config_;
  double exposure_;
};

// Renders a rig at the meter's exposure (everything else from `base`) and meters the left
// image for the next frame; *settled (may be null) as AutoExposure::update. Sets the
// renderer's config, so not while another thread renders with it.
StatusOr<std::pair<RenderOutput, RenderOutput>> renderStereoMetered(
    Renderer& renderer, const RenderConfig& base, AutoExposure& exposure, const StereoRig& rig,
    const Eigen::Isometry3d& T_W_L, std::uint64_t seed, bool* settled = nullptr);

// Meters on one pose until the exposure settles (at most max_renders pairs): a crew starts the
// cameras before driving off.
Status settleExposure(Renderer& renderer, const RenderConfig& base, AutoExposure& exposure,
                      const StereoRig& rig, const Eigen::Isometry3d& T_W_L, std::uint64_t seed,
                      int max_renders = 12);

// --- Calibration error injection ----------------------------------------------------------
// The simulator renders with the true models and hands out perturbed ("calibrated") ones, as a
// real calibration would. Default 1-sigma magnitudes are those of a good chessboard calibration
// (002_520b8a1c6b683a35.txt reports 0.2 px on calibration targets).
struct CalibrationErrorConfig {
  double focal_rel_sigma = 5e-4;    // fx, fy scaled by (1 + N(0, s)), one draw for both
  double principal_px_sigma = 0.3;  // cx, cy each + N(0, s)
  double k1_sigma = 2e-3, k2_sigma = 1e-3;
  double rig_rotation_deg_sigma = 0.01;   // T_L_R rotation: axis-angle, each axis N(0, s)
  double rig_translation_m_sigma = 2e-4;  // T_L_R translation, each axis N(0, s)
};
CameraModel perturbCamera(const CameraModel& truth, const CalibrationErrorConfig& config,
                          std::mt19937_64& rng);
StereoRig perturbRig(const StereoRig& truth, const CalibrationErrorConfig& config,
                     std::mt19937_64& rng);

}  // namespace adit::tracking::sim
