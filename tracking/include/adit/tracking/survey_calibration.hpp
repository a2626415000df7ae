// Field self-calibration of a survey vehicle's stereo rigs by bundle adjustment over the first
// metres of a run (issue 5; beyond 002_520b8a1c6b683a35.txt, which takes the calibration as
// given: its point covariance C_y (Eq. 5) has independent errors, so an error shared by all of a
// rig's depths is neither estimated nor in its pose covariance).
//
// Why: a chessboard-grade calibration error (per camera focal 5e-4 relative, principal point
// 0.3 px, k1 2e-3, k2 1e-3; rig rotation 0.01 deg, translation 0.2 mm) shifts a rig's
// disparities by a few tenths of a pixel and bends them across the image; on the simulated Edgar
// runs it scales rig 0's depth by -1.3 % (4 cm at 3 m) and roughly doubles the drift at the turn.
// A single disparity offset per rig is the wrong model (bench/README.md, tunnel_drift). What a
// survey team does instead: drive a few metres, then bundle-adjust the rigs' intrinsics and
// relative poses from the features seen in many frames. The scene is rigid, so a feature seen
// from several distances tells the depth-dependent errors (the disparity offset, the focal
// scales) from the vehicle's motion; features crossing the image tell the distortion; the
// baselines' length (trusted, as measured) fixes the scale, which images alone cannot.
//
// Two stages:
//  1. SurveyTrackBuilder (front end): per rig, the raw pair is rectified with the calibrated rig
//     (only a resampling: a rectified pixel maps back to exactly one raw pixel,
//     unrectifyPoint), band-passed (the vehicle's lamp moves with the cameras, so its smooth
//     fall-off is not on the rock; the auto exposure changes the gain) and normalised, then
//     Shi-Tomasi corners on the rectified left image are tracked frame to frame by pyramidal
//     Lucas-Kanade (forward-backward checked; kAnchorAffine: each position then refined
//     against the track's first patch by an affine warp) for at most max_track_frames frames,
//     and matched into the rectified right image by zero-mean NCC along the row over the
//     horopter (uniqueness-tested), refined to sub-pixel by an affine Gauss-Newton patch match
//     (matchLeftRight, LeftRightModel::kAffine; kTranslation: OpenCV's Lucas-Kanade) and
//     right-to-left checked on the same model. Every observation
//     is stored in RAW pixel coordinates of both cameras, since the parameters being estimated
//     change the rectification.
//     The left-right matches limit the calibration: on walls seen at grazing angles the two
//     cameras see differently foreshortened patches, and a translation-only match there carries
//     a depth-dependent disparity error that the adjustment would take for calibration. On the
//     simulator's Edgar images, adjusted from the TRUE rigs (bench/README.md, tunnel_drift,
//     2026-12-13 late evening), the right-to-left check at 0.3 px let rig 0's depth scale move
//     to -1.45 % and rig 1's to -0.86 %; at 0.08 px (the default) -0.59 % and -0.05 %, with
//     fewer observations. Scored against the truth (the bench's --self-calibrate-diagnose,
//     2026-12-14, 0.4 m/s, rig 1): the translation-only matches' error rms grows with the
//     incidence (0.17 / 0.35 / 0.43 / 0.48 px at 0-45 / 45-60 / 60-70 / 70-80 degrees), the
//     affine ones' is 0.10 / 0.14 / 0.20 / 0.31 px; neither has a mean bias above 0.03 px
//     below 70 degrees (the foreshortening error is per feature, of either sign: the
//     gradient-energy centroid's offset from the patch centre); the right-to-left check
//     then mostly keeps gross mismatches out (beyond 1 px: 0.8 % of rig 1's matches, 5.7 % of
//     rig 0's, without the check).
//     The temporal tracks limited it next (the same diagnosis, 2026-12-14, each track's left
//     pixel against its first observation's ray-cast point in the true later frames, 0.4 m/s,
//     250 frame sets): translation-only Lucas-Kanade's error rms grew with the track's age (rig
//     1: 0.14 / 0.24 / 0.33 / 0.41 / 0.48 / 0.53 / 0.55 px at 1-7 frames) and led the image
//     motion by 0.3-0.45 % at 3.5-7 m (none below 2 m) -- a depth-dependent parallax error the
//     adjustment took for a disparity offset (-0.15 px, -0.45 / -0.54 % scale from the TRUE
//     rigs); it also let tracks slide onto a near occluder's texture (rig 0's 33-67 px
//     left-right "mismatches": a left pixel on the far floor whose template, 2.5-7.5 m deep,
//     the near rock dominated). TemporalModel::kAnchorAffine (the default) refines every
//     position against the track's first patch (refineAffinePatch): rms 0.18-0.23 px at every
//     age, no lead, those gross matches gone; from the true rigs -0.15 / -0.05 %.
//  2. calibrateSurveyRigs (back end): a sparse bundle adjustment. Unknowns: per frame the
//     vehicle pose T_W_B (frame 0 fixed: W = B at frame 0; with allow_segments each further
//     chained segment has its own W and fixed first frame), per track its point X_W (3-D,
//     eliminated by the Schur complement per point: 3x3 blocks), and the shared parameters: per
//     rig the 16 of tracker_calibration.hpp's RigParameter (per camera focal scale, cx, cy, k1,
//     k2; the right camera's pose T_L_R, rotation left-multiplied in L, translation added) and,
//     for rigs after the first, the rig's mount T_B_L on the vehicle (rotation left-multiplied
//     in B, translation added in B). Rig 0's mount is the body's definition (gauge) and is never
//     estimated. Residuals: the reprojection errors in every raw image, Huber-weighted
//     (huber_k_sigma x pixel_sigma_px), then outlier rounds (gate x sigma0) and a re-solve.
//     Levenberg-Marquardt (Marquardt's diagonal damping), the reduced system over poses and
//     shared parameters solved densely (LDLT).
//
// Observability (as tracker_calibration.hpp): the reduced normal matrix of the shared parameters
// with points AND poses eliminated, scaled by diag(H)^-1/2 on both sides (H before any
// elimination), has eigenvalues in (0, 1]: how much of each parameter's information survives its
// trade-off with the poses, the points and the other parameters. While the smallest is below
// min_eigenvalue, the parameter without a prior (SurveyCalibrationPrior) with the largest share
// (at least 0.3) of that eigenvector is fixed at its input value and the analysis repeated;
// result.fixed_unobservable names them. Weak directions whose parameters all have a prior are
// left to the prior (result.prior_dominated names the parameters the data barely moved).
// Expected without a prior: rig 0's left principal point is, to first order, a rotation of the
// whole body frame (the poses, the other cameras and rig 1's mount absorb it); a right camera's
// cx trades against its rotation about the vertical axis (both shift the disparities); on a
// straight drive rig 1's mount is barely observed (test_survey_calibration.cpp: rig 0's left
// cx, rig 0's right cy, rig 1's mount rotation y and translation y, z are fixed). With the
// prior the k2s come out prior-dominated. The calibrated body frame stays rotated by (rig 0
// left principal point error) / f against the true one -- distances and depths do not see it.
// The right camera's translation is parameterised in the baseline's basis (baselineBasis in
// the .cpp: along the input baseline, never estimated: the scale reference; then two
// perpendicular directions -- for a baseline along L's x, L's y and z), so `sigma` /
// `covariance` of kTranslationY / Z are in that basis while `correction` is in L.
//
// Refused (kFailedPrecondition, field named): fewer than min_frames frames with observations
// ("frames"; frames that cannot be chained to a previous usable frame by shared tracks, and
// have too few points to start a segment, are left out first and counted in frames_left_out), fewer
// than min_points usable tracks ("tracks"), a vehicle that travelled less than min_travel_m (pure
// rotation or standing still: every point keeps its depth, so the depth scale errors are not
// observed; "frames"), and a solution that did not converge in max_iterations
// ("options.max_iterations", the message names the last relative cost decrease).
//
// Covariance of the estimated corrections: sigma0^2 S^-1 (S: the reduced normal matrix of the
// estimated shared parameters at the solution, poses and points eliminated; sigma0^2 = the
// a-posteriori variance of unit weight, weighted SSE / (m - n)), first order as 002 Eq. 5; with
// the prior S includes its information (pixel_sigma_px / prior sigma)^2 per parameter (the
// prior enters the cost in the residuals' units), so it is the MAP estimate's covariance.
//
// Frames: W = the body at frame 0; B the vehicle body (the VO's B); L, R a rig's raw left and
// right cameras. Units: raw pixels (OpenCV convention), metres, radians; focal scale relative.
// Thread safety: SurveyTrackBuilder is single-threaded per instance; calibrateSurveyRigs is
// reentrant.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstddef>
#include <memory>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/tracker_calibration.hpp"
#include "adit/tracking/visual_odometry.hpp"

namespace adit::tracking {

// ---- Left-right patch refinement (the front end's sub-pixel disparity) ----------------------
// In a rectified pair a plane's disparity is exactly affine in the left image: 1 / Z = n . x~ / c
// (x~ = ((x - cx) / f, (y - cy) / f, 1), the plane n . X = c), so d = f b / Z = d0 + a (x - x0) +
// b (y - y0) with a = b_m n_x / c, b = b_m n_y / c. A wall seen at a grazing angle gives |a| of
// 0.1-0.3 (its right image is foreshortened by 1 - a), a floor b of 0.1-0.2. A translation-only
// patch match (Lucas-Kanade, NCC) then measures the disparity at the patch's gradient-energy
// centroid, not at its centre: an error a dx + b dy per feature that the right-to-left check
// sees only in part. kAffine estimates the warp x_R = x_c + (1 + s_x) u + s_y v, y_R = y_c + v
// (u, v: the template's offsets from its centre; the rectified rows stay rows) with a gain and
// an offset of the brightness, so the measured centre is the patch centre's for any plane.
enum class LeftRightModel { kTranslation, kAffine };

struct LeftRightRefineOptions {
  LeftRightModel model = LeftRightModel::kAffine;
  int radius_px = 7;  // template (2 r + 1)^2
  int max_iterations = 30;
  double step_tolerance_px = 1e-4;  // converged when the centre (and r x the slopes) move less
  double max_slope = 0.6;           // |s_x|, |s_y| beyond this: refused (not a surface)
  double max_shift_px = 3.0;        // the centre may move this far from the guess
};

struct LeftRightRefinement {
  Eigen::Vector2d dst_px = Eigen::Vector2d::Zero();  // where the source patch's centre lands
  double slope_x = 0, slope_y = 0;                   // s_x, s_y (0 for kTranslation)
  double gain = 1, offset = 0;
  // 1-sigma of dst_px.x(): the Gauss-Newton covariance scaled by the residuals' variance.
  double sigma_x_px = 0;
  double rms = 0;           // residual rms (image units)
  double template_std = 0;  // the source patch's standard deviation (image units)
  int iterations = 0;
};

// Gauss-Newton refinement of the source patch around src_px (bilinear template) into dst,
// started at dst_guess_px with slopes (slope_x0, slope_y0). Images CV_32FC1. nullopt when it
// leaves the image, diverges beyond the options' bounds or the system is singular.
std::optional<LeftRightRefinement> refineStereoPatch(const cv::Mat& src, const cv::Mat& dst,
                                                     const Eigen::Vector2d& src_px,
                                                     const Eigen::Vector2d& dst_guess_px,
                                                     const LeftRightRefineOptions& options = {},
                                                     double slope_x0 = 0, double slope_y0 = 0);

struct LeftRightMatch {
  Eigen::Vector2d right_px = Eigen::Vector2d::Zero();  // rectified right, of the left centre
  double disparity_px = 0;                             // left x - right x
  double slope_x = 0, slope_y = 0;                     // the forward warp's
  double sigma_x_px = 0;                               // forward refinement's 1-sigma
  // |the backward refinement's landing point - left_px|: the right-to-left check, on the same
  // model (backward from the forward's centre with the inverse warp's slopes).
  double left_right_px = 0;
  double residual_rel = 0;  // forward residual rms / the left patch's standard deviation
};

// Forward (left -> right) and backward (right -> left) refinement of one feature in a rectified
// pair (CV_32FC1 images).
std::optional<LeftRightMatch> matchLeftRight(const cv::Mat& left, const cv::Mat& right,
                                             const Eigen::Vector2d& left_px,
                                             const Eigen::Vector2d& right_guess_px,
                                             const LeftRightRefineOptions& options = {});

// ---- Frame-to-frame patch refinement (the front end's temporal tracks) ---------------------
// As the vehicle drives on, a feature's patch grows (looming: scale z_0 / z_k between its first
// frame and frame k) and shears; frame-to-frame translation-only Lucas-Kanade measures the
// motion of the patch's gradient-energy centroid, so each step moves the tracked point by
// (centroid offset) x (scale change) and the error adds up along the track. kAnchorAffine
// refines every Lucas-Kanade position against the track's FIRST patch (its anchor) with a full
// affine warp x = c + A (u, v) and a brightness gain and offset (Shi & Tomasi's affine
// feature model): the measured centre is then the anchor patch centre's image for any
// planar patch, whatever the scale change, and nothing accumulates.
struct AffinePatchOptions {
  int radius_px = 7;  // template (2 r + 1)^2
  int max_iterations = 30;
  double step_tolerance_px = 1e-3;  // converged when the centre (and r x A's entries) move less
  double max_deformation = 0.5;     // |A - I| entries beyond this: refused
  double max_shift_px = 3.0;        // the centre may move this far from the guess
};

struct AffinePatchRefinement {
  Eigen::Vector2d dst_px = Eigen::Vector2d::Zero();  // where the source patch's centre lands
  Eigen::Matrix2d A = Eigen::Matrix2d::Identity();   // d dst / d src around the centre
  double gain = 1, offset = 0;
  double sigma_px = 0;      // larger 1-sigma of dst_px's coordinates (Gauss-Newton x residuals)
  double rms = 0;           // residual rms (image units)
  double template_std = 0;  // the source patch's standard deviation (image units)
  int iterations = 0;
};

// Gauss-Newton refinement of the source patch around src_px (bilinear template) into dst, from
// dst_guess_px with the warp A0. Images CV_32FC1. nullopt when it leaves the image, diverges
// beyond the options' bounds or the system is singular.
std::optional<AffinePatchRefinement> refineAffinePatch(
    const cv::Mat& src, const cv::Mat& dst, const Eigen::Vector2d& src_px,
    const Eigen::Vector2d& dst_guess_px, const Eigen::Matrix2d& A0 = Eigen::Matrix2d::Identity(),
    const AffinePatchOptions& options = {});

enum class TemporalModel { kTranslation, kAnchorAffine };

// One stereo observation of a tracked feature: raw (distorted) pixels of both cameras.
struct SurveyObservation {
  std::size_t frame = 0;  // index of the frame set (0-based, in add() order)
  Eigen::Vector2d left_px = Eigen::Vector2d::Zero();
  Eigen::Vector2d right_px = Eigen::Vector2d::Zero();
  // The left-right match's own figures (LeftRightMatch; kTranslation: the check only), for
  // diagnosis.
  float left_right_px = 0, sigma_x_px = 0, slope_x = 0, slope_y = 0, residual_rel = 0;
};

// One scene point seen by one rig over several frames.
struct SurveyTrack {
  std::size_t rig = 0;
  std::vector<SurveyObservation> observations;  // increasing frame
};

struct SurveyTrackOptions {
  int max_features_per_rig = 400;  // live tracks per rig; new corners top up to this
  int min_distance_px = 12;        // between corners (rectified pixels)
  double quality_level = 0.01;     // cv::goodFeaturesToTrack
  int border_px = 16;              // corners and tracks stay this far inside the image
  // Gaussian blur of both rectified images before everything (the images are first normalised
  // to one mean and contrast per rig and frame: the rigs' auto exposure changes the gain, and
  // Lucas-Kanade assumes constant brightness); it keeps the amplified read noise of dark walls
  // from making corners.
  double blur_sigma_px = 1.0;
  double highpass_sigma_px = 6.0;  // minus this blur (the lamp's fall-off); 0 = off
  int klt_window_px = 31;          // pyramidal Lucas-Kanade window edge (odd)
  int klt_levels = 4;
  double max_forward_backward_px = 1.0;  // frame-to-frame track check (rectified px)
  // A track is cut after this many frames: frame-to-frame Lucas-Kanade drifts along long tracks
  // (reprojection rms at the true rigs on Edgar 0.38 px at 60 frames, 0.27 px at 8).
  int max_track_frames = 8;
  // kTranslation: the Lucas-Kanade positions as they are; kAnchorAffine: each refined against
  // the track's first patch (refineAffinePatch with `temporal`), the track cut when the
  // refinement fails, lands more than max_temporal_shift_px from Lucas-Kanade or leaves a
  // residual above max_temporal_residual_rel x the template's standard deviation.
  TemporalModel temporal_model = TemporalModel::kAnchorAffine;
  AffinePatchOptions temporal{};
  double max_temporal_shift_px = 1.0;
  double max_temporal_residual_rel = 0.6;
  // Left-right matching in the rectified pair: NCC template (2 r + 1)^2 along the row (+-
  // row_search_px rows: the calibration error leaves a small vertical disparity), disparities
  // from the depth range [min_depth_m, max_depth_m].
  int template_radius_px = 5;
  int row_search_px = 2;
  double min_score = 0.85;
  double uniqueness_margin = 0.03;  // best NCC minus the best beyond 2 px
  // Lucas-Kanade right -> left must come back this close: the test that keeps foreshortened
  // (biased) matches out, see the header (0.3 px: a -1.45 % depth scale from the true rigs).
  double max_left_right_px = 0.08;
  // kTranslation: OpenCV's pyramidal Lucas-Kanade on the 8-bit band-passed pair (window 2 r + 5)
  // as before; kAffine: matchLeftRight on the float band-passed pair (left_right.radius_px).
  LeftRightRefineOptions left_right{};
  // With kAffine: a match whose forward 1-sigma (sigma_x_px) exceeds this is dropped; 0 = off.
  double max_left_right_sigma_px = 0;
  double min_depth_m = 0.8;
  double max_depth_m = 10.0;
  std::size_t min_track_frames = 3;  // tracks with fewer stereo observations are not returned
  Status validate() const;           // names the bad field
};

// Feature tracks from the raw frame sets of a run, as the VO gets them (8-bit images).
class SurveyTrackBuilder {
 public:
  // Errors: the rigs' validate() ("rigs[i].rig..."), no rigs ("rigs"), options ("options.*").
  static StatusOr<SurveyTrackBuilder> create(const std::vector<BodyRig>& rigs,
                                             const SurveyTrackOptions& options = {});
  SurveyTrackBuilder(SurveyTrackBuilder&&) noexcept;
  SurveyTrackBuilder& operator=(SurveyTrackBuilder&&) noexcept;
  ~SurveyTrackBuilder();

  // Errors (kInvalidArgument) name "frame.left" / "frame.right" (count, size or type).
  Status add(const StereoFrameSet& frame);
  std::size_t frames() const;
  // Per rig, the last add()'s counts: tracks continued by Lucas-Kanade, new corners, NCC
  // candidates in the right image, stereo observations recorded.
  struct RigCounts {
    std::size_t tracked = 0, started = 0, candidates = 0, stereo = 0;
    // Candidates refused: the sub-pixel refinement failed (or its sigma gate), the
    // right-to-left check, the other tests (shift from the NCC guess, row, disparity range).
    std::size_t refine_failed = 0, check_failed = 0, other_failed = 0;
    std::size_t temporal_failed = 0;  // tracks cut by the kAnchorAffine refinement
  };
  const std::vector<RigCounts>& lastCounts() const;
  // The tracks so far (finished and live) with at least min_track_frames observations.
  std::vector<SurveyTrack> tracks() const;

 private:
  struct Impl;
  explicit SurveyTrackBuilder(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

// The input calibration's stated 1-sigma accuracy, a Gaussian prior on the corrections (the
// adjustment is then a maximum a posteriori estimate; 0 = no prior for that parameter). Without
// it, directions the drive only weakly determines (a right camera's cx against its rotation
// about the vertical axis, the distortion against the focal scale on a dark, one-sided view)
// wander far beyond any chessboard calibration's error on real images. Defaults: the
// simulator's calibration error (sim::CalibrationErrorConfig, a good chessboard calibration;
// 002_520b8a1c6b683a35.txt reports 0.2 px on calibration targets); the mounts are measured
// less well (a tape and a level: 0.1 deg, 5 mm).
struct SurveyCalibrationPrior {
  double focal_rel = 5e-4;
  double principal_px = 0.3;
  double k1 = 2e-3, k2 = 1e-3;
  double rig_rotation_rad = 0.01 * 3.14159265358979323846 / 180;
  double rig_translation_m = 2e-4;
  double mount_rotation_rad = 0.1 * 3.14159265358979323846 / 180;
  double mount_translation_m = 5e-3;
};

// Which shared parameters are estimated. kFull: all of the header's (per camera focal scale, cx,
// cy, k1, k2; the right camera's pose; rig r > 0's mount). The reduced models estimate per rig
// only what a calibration error moves the rig's depths by, everything else held at the input
// (mounts included): kIntrinsics the two cameras' focal scales and principal points (6 per
// rig); kDisparity one focal scale shared by both cameras (the depth scale, Z = f b / d) and the
// right camera's cx (a disparity offset), 2 per rig. Fewer parameters cannot trade against each
// other (or against the poses) to explain a front-end error as calibration.
enum class SurveyCalibrationModel { kFull, kIntrinsics, kDisparity };

struct SurveyCalibrationOptions {
  SurveyCalibrationModel model = SurveyCalibrationModel::kFull;
  SurveyCalibrationPrior prior;
  double prior_dominated_ratio = 0.8;  // see SurveyCalibrationResult::prior_dominated
  bool estimate_k2 = true;
  bool estimate_mounts = true;  // rig r > 0's T_B_L
  std::size_t min_frames = 3;
  std::size_t min_points = 30;
  // The vehicle must have moved this far from frame 0 (the initial poses): see the header.
  double min_travel_m = 0.3;
  double pixel_sigma_px = 0.2;  // expected observation noise (Huber scale)
  double huber_k_sigma = 3.0;   // Huber threshold = k sigma
  int max_iterations = 40;
  double initial_lambda = 1e-4;
  double cost_tolerance = 1e-9;  // converged when the relative cost decrease is below this
  // Scaled eigenvalue below which a direction is unobservable (see the header). Measured on the
  // synthetic drive of test_survey_calibration.cpp (4 m, two rigs): rig 0's left principal
  // point about 1e-7 (a gauge), the well-determined parameters 1e-3 or more.
  double min_eigenvalue = 1e-5;
  double outlier_gate_sigma = 4.0;  // per image coordinate pair, |r| > gate sigma0
  int outlier_rounds = 2;
  // Initial frame-to-frame poses: RANSAC absolute orientation of the tracks' points
  // triangulated with the input rigs; inlier distance.
  double initial_inlier_m = 0.05;
  // A frame is chained to the latest of this many previous usable frames that shares enough
  // tracks with it (6, with a RANSAC consensus); a frame that chains to none is left out.
  std::size_t chain_back_frames = 10;
  // A frame that chains to none of them but has at least min_segment_points triangulated
  // observations starts a new segment (allow_segments): its own world and gauge (its pose
  // fixed), the shared parameters common to all segments; a track crossing segments becomes one
  // point per segment. Without it every frame after a gap (a stretch with few left-right
  // matches: 188 of 250 frame sets at 0.5 m/s on Edgar) is left out.
  bool allow_segments = true;
  std::size_t min_segment_points = 30;
  Status validate() const;  // names the bad field
};

// Shared parameter k of the result: rig k / kSurveyRigParameters; within a rig the
// RigParameter order (16), then the mount rotation x, y, z (rad, in B) and translation x, y, z.
inline constexpr int kSurveyMountParameters = 6;
inline constexpr int kSurveyRigParameters = kRigParameterCount + kSurveyMountParameters;
std::string surveyParameterName(int index);  // "rig1.right_cx", "rig1.mount_tx", ...

struct SurveyCalibrationResult {
  std::vector<BodyRig> rigs;  // refined (names and sizes of the input)
  // Per shared parameter: estimated, the correction (refined - input, as rigParameterDifference
  // for the rig part) and its 1-sigma (0 if fixed); covariance over the estimated ones in
  // index order (estimated_index; a parameter tied to another by kDisparity -- the right focal
  // scale to the left -- shares its partner's row and is not listed there).
  std::vector<bool> estimated;
  Eigen::VectorXd correction;
  Eigen::VectorXd sigma;
  Eigen::MatrixXd covariance;
  std::vector<int> estimated_index;
  std::vector<std::string> fixed_unobservable;  // by the observability analysis
  // Estimated parameters the data barely determine: a posteriori sigma above
  // prior_dominated_ratio x the prior's sigma (the estimate is the prior's, i.e. the input).
  std::vector<std::string> prior_dominated;
  double smallest_eigenvalue = 0;  // scaled, after fixing
  // Per frame, W = the body at the first frame of the frame's segment (frame 0 for the first).
  std::vector<Eigen::Isometry3d> T_W_B;
  std::size_t frames = 0, points = 0, observations = 0, outliers = 0;
  std::size_t frames_left_out = 0;  // not chainable (their observations dropped)
  std::size_t segments = 1;         // chained segments (allow_segments)
  double rms_before_px = 0;  // per image coordinate, input rigs (poses and points refined alone)
  double rms_after_px = 0;
  double sigma0_px = 0;
  double travel_m = 0;  // largest distance of a frame from frame 0 (initial poses)
  int iterations = 0;
};

// Errors: see the header comment; kInvalidArgument naming "rigs", "tracks[i]" (rig index out of
// range, frames not increasing, non-finite pixels) or "options.*".
StatusOr<SurveyCalibrationResult> calibrateSurveyRigs(const std::vector<BodyRig>& rigs,
                                                      const std::vector<SurveyTrack>& tracks,
                                                      const SurveyCalibrationOptions& options = {});

// Midpoint triangulation in the left camera frame from raw (distorted) pixels of a rig's two
// cameras; nullopt when the rays are parallel or the point lies behind either camera.
std::optional<Eigen::Vector3d> triangulateRawMidpoint(const StereoRig& rig,
                                                      const Eigen::Vector2d& uL,
                                                      const Eigen::Vector2d& uR);

}  // namespace adit::tracking
