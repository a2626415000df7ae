// Field self-calibration of an LED stereo tracker from a known marker body (issue 4; the scanner's
// LEDs, whose coordinates in S the marker calibration gives, 000_ffe26f2a8e264b69.txt Sect. 2.1.2).
//
// 000 calibrates each tracker's cameras beforehand with Zhang's method (Sect. 3, ref. [30]) and
// then trusts that calibration for the whole run. A relative focal error of 5e-4 and a rig
// rotation error of 0.01 deg -- a good chessboard calibration -- already give a depth error of
// about 1e-3 relative at 2.5 m with a 0.5 m baseline, millimetres on the scanner's pose, which
// dominates every accuracy figure downstream. Metrology trackers (laser trackers' and optical
// CMMs' field checks, the scale-bar bundle adjustment of photogrammetry) therefore refine the
// cameras in the field with a calibrated object moved through the working volume. Here the
// object is the scanner's own marker body: its LED coordinates are known in S (their pairwise
// distances fix the scale, which image coordinates alone cannot), and the tracker sees it at many
// poses anyway.
//
// The model (a bundle adjustment with the object's geometry fixed, Zhang's formulation with a 3-D
// target instead of a plane): per frame f the body pose T_L_B(f) (6 parameters); shared, per
// camera, the focal scale s (fx and fy both times 1 + s: one draw for both, as a calibration's
// error mostly is), the principal point (cx, cy), radial k1 and (optionally) k2; and the right
// camera's pose relative to the left one, T_L_R (rotation, translation). Gauge: the left camera's
// frame is the tracker frame T, so it has no parameters; the body's known size fixes the scale.
// The residuals are the reprojection errors of every identified LED in the raw (distorted)
// images of both cameras; they are minimised by Levenberg-Marquardt (Marquardt's diagonal
// damping) on the normal equations with the per-frame pose blocks eliminated by the Schur
// complement (the structure of every bundle adjustment: block-diagonal pose part, a dense
// shared part).
//
// Observability. Several parameters are only told apart by the perspective of the body over many
// poses: with the body at one depth the focal scale trades against that depth, the principal
// point against the body's rotation and k1 / k2 against each other and the focal length. Before
// solving, the reduced normal matrix S of the shared parameters (the poses eliminated) is scaled
// by diag(H)^-1/2 on both sides, H the normal matrix before the elimination: the scaled
// eigenvalues lie in (0, 1] and say how much of the parameters' information survives their
// trade-off with the poses and with each other (1 - a squared multiple correlation; unit
// free). It is decomposed: while its smallest eigenvalue is below min_eigenvalue, the weakest
// direction is unobservable; the fixable parameter (principal point, k1, k2) with the largest share
// in it (at least 0.3 of the unit eigenvector) is fixed at its input value and the analysis
// repeated (a principal point traded against the rig's rotation: the rotation then absorbs it). If
// an unobservable direction has no such fixable parameter (focal scales, baseline), the calibration
// is refused (kFailedPrecondition naming the parameters; e.g. the body seen at one pose). After
// the solution it is also refused when a focal scale or the baseline is determined worse than
// max_focal_scale_sigma / max_baseline_sigma_m (the baseline's length) (e.g. the body moved at one
// depth only).
//
// What no body of unknown pose can tell: the left camera's principal point is, to first order, a
// rotation of the tracker frame itself (the body poses absorb it), so it is usually among the
// fixed parameters, and the calibrated tracker frame stays rotated by (its error) / f against the
// true left camera (0.22 px at f = 1390 px is 1.6e-4 rad, 0.4 mm sideways at 2.6 m). Only a
// reference outside the tracker (control points) fixes that; distances measured in the tracker
// frame do not see it.
//
// The covariance of the estimated shared parameters is sigma0^2 S^-1 (S: reduced normal matrix at
// the solution, sigma0^2: the a-posteriori variance of unit weight, SSE / (m - n)), first order
// as 002_520b8a1c6b683a35.txt Eq. 5. Observations whose reprojection error exceeds
// outlier_gate_sigma * sigma0 are dropped and the problem re-solved.
//
// Units: pixels (raw image, OpenCV convention), metres, radians; the focal scale is relative.
// Thread safety: reentrant.
#pragma once

#include <Eigen/Geometry>
#include <cstddef>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/calibration.hpp"
#include "adit/tracking/camera.hpp"
#include "adit/tracking/led_tracking.hpp"
#include "adit/tracking/tracker_chain.hpp"

namespace adit::tracking {

// The shared parameters, in the order of TrackerCalibrationResult's vectors.
enum class RigParameter : int {
  kLeftFocalScale = 0,
  kLeftCx,
  kLeftCy,
  kLeftK1,
  kLeftK2,
  kRightFocalScale,
  kRightCx,
  kRightCy,
  kRightK1,
  kRightK2,
  kRotationX,  // T_L_R's rotation, left-multiplied: R = Exp(w) R0, w in L (rad)
  kRotationY,
  kRotationZ,
  kTranslationX,  // T_L_R's translation in L (m)
  kTranslationY,
  kTranslationZ,
  kCount
};
inline constexpr int kRigParameterCount = static_cast<int>(RigParameter::kCount);
const char* rigParameterName(RigParameter p);
// The change, in RigParameter order, that takes rig `from` to rig `to` (focal scale
// to.fx / from.fx - 1, pixels, dimensionless, the rotation vector of R_to R_from^T in L, metres):
// TrackerCalibrationResult::correction is rigParameterDifference(input rig, result rig).
Eigen::VectorXd rigParameterDifference(const StereoRig& from, const StereoRig& to);

// One identified LED of the body in one stereo frame: raw (distorted) pixels in both images.
struct BodyLedImage {
  int led = -1;  // index into the body's LEDs
  Eigen::Vector2d left_px = Eigen::Vector2d::Zero();
  Eigen::Vector2d right_px = Eigen::Vector2d::Zero();
};

struct BodyCalibrationFrame {
  // Start of the body's pose in the tracker frame (e.g. fitBody's T_T_B on the uncalibrated rig).
  Eigen::Isometry3d T_T_B_guess = Eigen::Isometry3d::Identity();
  std::vector<BodyLedImage> leds;
};

struct TrackerCalibrationOptions {
  bool estimate_k2 = true;  // the simulator perturbs k2 too: 1e-3 is 0.15 px in the corners
  int min_frames = 3;
  int min_leds_per_frame = 4;
  int max_iterations = 30;
  double initial_lambda = 1e-4;  // Marquardt damping, relative to the normal matrix's diagonal
  // Converged when the relative decrease of the cost is below this.
  double cost_tolerance = 1e-10;
  // The reduced normal matrix scaled by each parameter's information with everything else known
  // (the header comment): an eigenvalue below this is an unobservable direction. An eigenvalue
  // e leaves sqrt(1 / e) times the sigma the parameters would have with the poses known.
  // Measured with the whole-chain tests' tracker and scanner body (test_tracker_calibration.cpp):
  // one pose 4e-8, the body translated at one depth without turning 7e-6, 40 poses over
  // 1-3.5 m with turns 3e-5 to 7e-5.
  double min_eigenvalue = 3e-6;
  // Precision a calibration must reach to be returned (else kFailedPrecondition naming the
  // parameter): the field calibration must not be worse than a good chessboard calibration
  // (relative focal error 5e-4, baseline 0.2 mm; 002_520b8a1c6b683a35.txt reports 0.2 px on
  // calibration targets). 1-sigma of the a-posteriori covariance; the baseline's is that of its
  // length (along T_L_R's translation).
  double max_focal_scale_sigma = 5e-4;
  double max_baseline_sigma_m = 2e-4;
  // Reprojection outliers: |r| > outlier_gate_sigma * sigma0 (per LED and camera, 2-D).
  double outlier_gate_sigma = 5.0;
  int outlier_rounds = 2;
  Status validate() const;  // names the bad field
};

struct TrackerCalibrationResult {
  StereoRig rig;  // the corrected rig (the input rig's names and sizes)
  // Per RigParameter: estimated (true) or fixed at the input value (false), and the correction
  // (final - input: focal scale fx/fx0 - 1, px, dimensionless, rad, m).
  std::vector<bool> estimated;
  Eigen::VectorXd correction;
  // Covariance of the estimated parameters' corrections (rows/columns in RigParameter order,
  // fixed parameters left out: see estimated_index) and the 1-sigma per parameter (0 if fixed).
  Eigen::MatrixXd covariance;
  std::vector<RigParameter> estimated_index;
  Eigen::VectorXd sigma;
  std::vector<RigParameter> fixed_unobservable;  // fixed by the observability analysis
  double smallest_eigenvalue = 0;  // of the scaled reduced normal matrix, after fixing
  // Per input frame: the body's pose, and whether the frame was used (frames with fewer than
  // min_leds_per_frame LEDs are not; their pose is the identity).
  std::vector<Eigen::Isometry3d> T_T_B;
  std::vector<bool> frame_used;
  std::size_t frames = 0;        // frames used
  std::size_t observations = 0;  // LED images (one LED in one camera) used
  std::size_t outliers = 0;      // LED images dropped by the gate
  // RMS of the reprojection residual per image coordinate: with the input rig (the body poses
  // refined alone) and after the calibration; sigma0 = sqrt(SSE / (m - n)).
  double rms_before_px = 0;
  double rms_after_px = 0;
  double sigma0_px = 0;
  int iterations = 0;
};

// Errors: kInvalidArgument naming "rig" (its validate()), "body_B" (fewer than 4 LEDs or not
// finite), "frames[i].leds[j]" (LED index out of range, non-finite pixel), "options.*";
// kFailedPrecondition naming "frames" when fewer than min_frames usable frames are given or the
// frames do not condition the parameters (the message names the unobservable ones).
StatusOr<TrackerCalibrationResult> calibrateTrackerWithBody(
    const StereoRig& rig, const std::vector<Eigen::Vector3d>& body_B,
    const std::vector<BodyCalibrationFrame>& frames, const TrackerCalibrationOptions& options = {});

// A rectified pixel (of rectifyPoints' R_rect, P_rect) back to the raw (distorted) pixel of
// `camera`: raw = project((K_rect R_rect)^-1 (u, v, 1)), the exact inverse of rectifyPoints.
Eigen::Vector2d unrectifyPoint(const CameraModel& camera, const Eigen::Matrix3d& R_rect,
                               const Eigen::Matrix<double, 3, 4>& P_rect,
                               const Eigen::Vector2d& rect_px);

// One frame of the LED tracker turned into a calibration frame: the body found by fitBody (graph
// matching, no known identities), its identified LEDs' rectified pixels mapped back to raw ones
// through the tracker's rectification. kNotFound (field "frame") when the body is not found in
// it; fitBody's errors otherwise.
StatusOr<BodyCalibrationFrame> bodyCalibrationFrame(const LedStereoTracker& tracker,
                                                    const LedFrame& frame,
                                                    const std::vector<Eigen::Vector3d>& body_B,
                                                    const BodyFitOptions& fit = {});

}  // namespace adit::tracking
