// The metrology rigs of 000_ffe26f2a8e264b69.txt (Sect. 2, 3): a handheld line scanner (a stereo
// pair and an infrared line projector between them, with 12 infrared LEDs) tracked by stereo
// trackers placed one after another along a line, the second one carrying 12 LEDs too.
//
// Rendering:
//   * Laser stripe (LineScannerRenderer): the light plane x_P = 0 of a projector frame P lights
//     the scene with a Gaussian profile across the plane (FWHM growing with range, Sect. 3: the
//     scanner cameras are stopped down behind 850 nm filters, so the scene texture is strongly
//     attenuated). A pixel is lit only where its surface point is seen by the camera (the pixel's
//     own ray) and by the projector (a shadow ray to P's origin) and lies in the fan. Read noise
//     and 8-bit quantisation as in renderer.hpp.
//   * LEDs (LedRenderer): small emissive discs imaged as pixel-integrated Gaussian blobs
//     (variance = PSF^2 + (disc image radius / 2)^2), energy falling as 1/r^2, saturating at 255
//     when bright; an LED is drawn only when the segment camera -> LED is free of scene geometry.
//
// Frames: S is the scanner (origin at the projector, z towards the object, x along the stereo
// baseline, the laser plane is x_S = 0); a tracker's frame is its left camera's frame.
#pragma once

#include <Eigen/Geometry>
#include <cstdint>
#include <memory>
#include <opencv2/core/mat.hpp>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/camera.hpp"
#include "adit/tracking/sources/sim/renderer.hpp"
#include "adit/tracking/sources/sim/scene.hpp"

namespace adit::tracking::sim {

// --- The IR line projector ------------------------------------------------------------------

struct LaserConfig {
  // Fan of the line (about P's z axis, in P's y-z plane); the paper's scanner FOV is about 45 deg.
  double fan_half_angle_rad = 0.45;
  // Thickness of the light sheet (FWHM across the plane): waist and far-field divergence, added
  // in quadrature: fwhm(r) = sqrt(waist^2 + (divergence * r)^2). With the default scanner (772
  // px focal length) this gives about 4.5-5 px FWHM in the image at the 0.4 m working distance.
  double waist_fwhm_m = 1.5e-3;
  double divergence_fwhm_rad = 5e-3;
  // Peak DN on an albedo-1 surface facing the projector at reference_range_m (exposure 1); the
  // line's power spreads over the fan (1/r) and over the sheet thickness (1/fwhm).
  double peak_dn = 200;
  double reference_range_m = 0.4;
  double max_range_m = 5.0;
};

struct LaserProjector {
  std::string name = "laser";
  Eigen::Isometry3d T_W_P = Eigen::Isometry3d::Identity();  // light plane x_P = 0, fan about +z_P
  LaserConfig config;

  // The plane n . x = d in W (n = x axis of P).
  Eigen::Vector3d normal_W() const { return T_W_P.linear().col(0); }
  double d_W() const { return normal_W().dot(T_W_P.translation()); }
  double fwhmAt(double range_m) const;
};

struct StripeRenderConfig {
  double exposure = 1.0;
  // Fraction of the scene's light_dn_at_1m that reaches the stopped-down, IR-filtered camera
  // (0: a black background). 5e-4 of the default 10000 DN light leaves an albedo-0.5 surface at
  // 0.4 m at about 15 DN: dark, the stripe an order of magnitude brighter.
  double background_gain = 5e-4;
  double scene_light_dn_at_1m = 10000;
  double ambient_dn = 1.0;
  double read_noise_dn = 1.5;
};

// Where the laser line is exactly: a surface point on the plane, lit, seen by the camera, and
// the distorted pixel it projects to (for each image row v, the sub-pixel column u).
struct StripePoint {
  double u_px = 0, v_px = 0;
  Eigen::Vector3d p_W = Eigen::Vector3d::Zero();
};

struct StripeRender {
  cv::Mat image;      // CV_8UC1: background + stripe + read noise, quantised
  cv::Mat stripe_dn;  // CV_32FC1: the laser's contribution alone, before noise and quantisation
  std::vector<StripePoint> centres;  // the exact stripe centre, one or more per row, row order
};

class LineScannerRenderer {
 public:
  LineScannerRenderer(std::shared_ptr<const Scene> scene, StripeRenderConfig config = {});

  // Thread-safe. kInvalidArgument for an unusable camera or pose.
  StatusOr<StripeRender> render(const CameraModel& camera, const Eigen::Isometry3d& T_W_C,
                                const LaserProjector& projector, std::uint64_t seed) const;

  // The exact centres alone: for each row, the columns where the pixel ray's surface point
  // crosses the plane (found between pixel centres, refined by bisection on the continuous
  // column to 1e-6 px), kept where lit and visible.
  std::vector<StripePoint> stripeCentres(const CameraModel& camera, const Eigen::Isometry3d& T_W_C,
                                         const LaserProjector& projector) const;

  const StripeRenderConfig& config() const { return config_; }

 private:
  // Laser DN at a camera-visible surface point (0 when shadowed, outside the fan or too far).
  double laserDn(const Eigen::Vector3d& p_W, const Eigen::Vector3d& normal_W, int geometry,
                 const LaserProjector& projector) const;
  bool lit(const Eigen::Vector3d& p_W, const Eigen::Vector3d& normal_W,
           const LaserProjector& projector) const;

  std::shared_ptr<const Scene> scene_;
  StripeRenderConfig config_;
  std::unique_ptr<Renderer> background_;
};

// --- LED markers ------------------------------------------------------------------------------

struct LedConfig {
  double diameter_m = 0.005;
  // Blob energy (sum of DN over the blob) of an LED at 1 m, exposure 1; 1/r^2 beyond. The
  // default keeps an LED 16 m away at about 30 DN peak and saturates it closer than about 3 m.
  double energy_dn_at_1m = 30000;
  double psf_sigma_px = 0.8;
  double exposure = 1.0;
  // Stopped-down tracker lenses: the scene is very dark (000_ffe26f2a8e264b69.txt, Sect. 2.1.1).
  double background_gain = 0.002;
  double scene_light_dn_at_1m = 10000;
  double ambient_dn = 1.0;
  double read_noise_dn = 1.0;
};

struct LedRender {
  cv::Mat image;              // CV_8UC1
  cv::Mat blob_dn;            // CV_32FC1: the LEDs alone, before noise, saturation and quantisation
  std::vector<char> visible;  // per LED: in front, in the image and not occluded
  std::vector<Eigen::Vector2d> px;  // per LED: projected centre (distorted pixel)
};

class LedRenderer {
 public:
  LedRenderer(std::shared_ptr<const Scene> scene, LedConfig config = {});
  // Thread-safe. kInvalidArgument for an unusable camera or pose.
  StatusOr<LedRender> render(const CameraModel& camera, const Eigen::Isometry3d& T_W_C,
                             const std::vector<Eigen::Vector3d>& leds_W, std::uint64_t seed) const;
  // Is the segment from the camera centre to the LED free of scene geometry?
  bool ledVisible(const Eigen::Vector3d& camera_W, const Eigen::Vector3d& led_W) const;
  const LedConfig& config() const { return config_; }

 private:
  std::shared_ptr<const Scene> scene_;
  LedConfig config_;
  std::unique_ptr<Renderer> background_;
};

// --- Marker layouts (000_ffe26f2a8e264b69.txt, Sect. 3: every pairwise distance different, not
// all LEDs in one plane, so the graph matching of Sect. 2.2 is unambiguous) -------------------

struct MarkerLayoutConfig {
  int count = 12;
  Eigen::Vector3d centre_m = Eigen::Vector3d::Zero();  // of the box, in the body frame
  Eigen::Vector3d half_extent_m = Eigen::Vector3d(0.15, 0.08, 0.04);
  double min_distance_m = 0.04;        // LEDs keep this far apart (blobs stay separate)
  double min_distance_gap_m = 1.5e-3;  // any two of the count*(count-1)/2 distances differ by this
  double min_plane_rms_m = 0.01;       // RMS distance of the LEDs from their best-fit plane
  int candidates_per_marker = 20000;
  int restarts = 50;
};

struct MarkerLayoutStats {
  double min_distance_m = 0;
  double min_distance_gap_m = 0;  // smallest difference between two sorted pairwise distances
  double plane_rms_m = 0;
};
MarkerLayoutStats markerLayoutStats(const std::vector<Eigen::Vector3d>& markers);

// Seeded greedy placement with every constraint checked. kInvalidArgument for a bad config,
// kNotFound (field "marker_layout") when no layout satisfies the constraints.
StatusOr<std::vector<Eigen::Vector3d>> makeMarkerLayout(const MarkerLayoutConfig& config,
                                                        std::uint64_t seed);

// --- Rigs ---------------------------------------------------------------------------------------

struct HandheldScannerConfig {
  int width_px = 640, height_px = 480;
  double fov_deg = 45;  // horizontal; the paper's scanner: about 45 deg
  double baseline_m = 0.2;
  double working_distance_m = 0.4;  // the cameras converge on the laser plane at this range
  LaserConfig laser;
  // In S; the default box sits behind the projector (z_S <= 0, facing away from the object).
  MarkerLayoutConfig leds = [] {
    MarkerLayoutConfig m;
    m.centre_m = Eigen::Vector3d(0, 0, -0.05);
    return m;
  }();
};

struct HandheldScanner {
  StereoRig rig;            // "scanner_stereo": scanner_left, scanner_right
  Eigen::Isometry3d T_S_L;  // left camera in S
  LaserConfig laser;        // projector at S's origin, P = S
  std::vector<Eigen::Vector3d> leds_S;
  // The light plane in the left camera's frame: n . x = d.
  Eigen::Vector3d plane_normal_L = Eigen::Vector3d::UnitX();
  double plane_d_m = 0;
};
StatusOr<HandheldScanner> makeHandheldScanner(const HandheldScannerConfig& config,
                                              std::uint64_t seed);

struct StereoTrackerConfig {
  int width_px = 640, height_px = 480;
  double fov_deg = 50;  // 000_ffe26f2a8e264b69.txt, Sect. 3
  double baseline_m = 0.5;
};
// A tracker's frame is its left camera's; the right camera sits at +baseline along x, parallel.
StereoRig makeStereoTracker(const std::string& name, const StereoTrackerConfig& config);

// --- Motions ------------------------------------------------------------------------------------

struct ScannerMotionConfig {
  double frame_rate_hz = 15;  // 000_ffe26f2a8e264b69.txt, Sect. 3
  double speed_m_per_s = -1;  // < 0: sweep 0.1, long range 0.5, pass: line spacing x frame rate
  double working_distance_m = 0.4;
  double sweep_length_m = 0.6;      // handheld sweep, centred on the scene origin along x
  double long_range_start_m = 2.0;  // long range: scanner from 2 m to 16 m from tracker 1
  double long_range_length_m = 14.0;
  // "pass": one straight pass at constant speed over pass_length_m centred on the scene origin,
  // one line every pass_line_spacing_m (000_ffe26f2a8e264b69.txt, Sect. 3.4: a 6 m long area,
  // one line every 5 mm, 1,200 lines); trackers placed as for "longrange" (tracker 1
  // long_range_start_m before the start, tracker 2 tracker_spacing_m down the line).
  double pass_length_m = 6.0;
  double pass_line_spacing_m = 0.005;
  double tracker_spacing_m = 6.0;  // tracker 2 down the line from tracker 1
  double tracker_height_m = 1.2;
  double wobble_deg = 4.0;  // hand wobble amplitude (roll and pitch)
  double wobble_lateral_m = 0.02;
  // "calibration": the trackers' field calibration (tracker_calibration.hpp): the scanner, its
  // LEDs a known marker body, carried once from calibration_near_m to calibration_far_m in front
  // of tracker 1 (placed as for "sweep"), through the middle of the stereo overlap
  // (calibration_centre_x_m along tracker 1's x), from one side of its view to the other (a swing
  // of +-0.3 (d - 0.9 m): the overlap is narrow near the tracker) and up and down (+-0.15 d),
  // turned by up to calibration_tilt_deg about each of its axes, over calibration_duration_s.
  // Slow enough for the LED tracks (about 20 px per frame at the whole-chain tests' tracker
  // resolution, accelerations of a few pixels per frame squared at most).
  double calibration_centre_x_m = 0.25;  // half the default tracker baseline
  double calibration_near_m = 1.2;
  double calibration_far_m = 3.2;
  double calibration_tilt_deg = 35.0;
  double calibration_duration_s = 4.0;
};

struct ScannerMotion {
  std::vector<Eigen::Isometry3d> T_W_S;
  std::vector<std::int64_t> stamp_ns;
  Eigen::Isometry3d T_W_T1 = Eigen::Isometry3d::Identity();
  Eigen::Isometry3d T_W_T2 = Eigen::Isometry3d::Identity();
  double path_length_m = 0;
};
// "sweep": back and forth once over the scene origin along x (cosine-eased, with hand wobble);
// "calibration": see calibration_near_m (tracker 1 as for "sweep" with the same config);
// "longrange": from long_range_start_m to start + length from tracker 1 along +x, over the scene
// origin half way; "pass": see pass_length_m. The scanner looks down (z_S = -z_W) and keeps the
// working distance above a smoothed profile of the surface (rays cast down). kInvalidArgument
// naming "motion".
StatusOr<ScannerMotion> makeScannerMotion(const Scene& scene, const std::string& motion,
                                          const ScannerMotionConfig& config);

// --- The whole handheld run (rig "handheld" of runSimulation) ---------------------------------

struct HandheldSimConfig {
  HandheldScannerConfig scanner;
  StereoTrackerConfig tracker;
  ScannerMotionConfig motion;
  StripeRenderConfig stripe;
  LedConfig led;
  // Tracker 2's LEDs, in its frame (its left camera: x right, y down, z forward): around and
  // above the cameras, facing back to tracker 1.
  MarkerLayoutConfig tracker2_leds = [] {
    MarkerLayoutConfig m;
    m.centre_m = Eigen::Vector3d(0.25, -0.12, 0.0);
    m.half_extent_m = Eigen::Vector3d(0.35, 0.1, 0.08);
    return m;
  }();
  // Which images are rendered and written (a tracker calibration run, motion "calibration",
  // needs only tracker 1's LED images); the poses and the manifest are written in full.
  bool render_scanner_frames = true;
  bool render_tracker2_frames = true;
  // Errors of the "calibrated" laser plane in the manifest (the true one is ground truth).
  double laser_plane_rotation_deg_sigma = 0.01;
  double laser_plane_offset_m_sigma = 5e-5;
};

}  // namespace adit::tracking::sim
