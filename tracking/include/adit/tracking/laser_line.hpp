// Laser-stripe extraction per image row and stereo triangulation of the stripe centres.
//
// Extraction (one centre per row, on the raw, distorted image):
//  - kDogParabola: the row is filtered with the 1-D difference of Gaussians of
//    000_ffe26f2a8e264b69.txt, Eq. (7) (sigma_1 about the stripe width, sigma_2 about half of it),
//    the strongest peak of the response is the initial centre and a parabola fitted to the
//    response around it gives the sub-pixel centre (000, Sect. 2.2.1). We use Eq. (7) with the
//    sign flipped (narrow minus wide Gaussian) so a bright stripe is a maximum; the kernel sums
//    to zero, so a constant background gives no response.
//  - kGrayCentroid: the gray-weight centroid of 004_eb51918cca1b8cdd.txt, Sect. 3.2, over a
//    window around the DoG peak, of the background-subtracted intensities.
// Rows without one clear stripe are rejected with a reason (never guessed); see RejectReason.
//
// Detecting on raw rows and rectifying only the detected points (rectifyPoints) is much cheaper
// than remapping whole images (bench/run line_speed: cv::remap of the two images alone costs
// more than ten times the whole path). For 8-bit images the rows are searched by the windowed
// path (LineExtractionOptions::windowed, extractRowWindowed): the same answers as the full-row
// DoG, computed only where they can matter, in about one pass over each row's bytes when the
// noise is the image's (LineExtractionOptions::noise, the default). triangulateStripe pairs
// left/right centres on the same rectified row and triangulates them with the reprojection-error
// check of 003_7c45f54f13022bde.txt, Sect. 3.3.
//
// Units: pixels (OpenCV convention, (0, 0) = centre of the top-left pixel), intensities in the
// image's digital numbers (DN), metres for 3-D points (as T_L_R). Thread safety: reentrant.
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <opencv2/core/mat.hpp>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/calibration.hpp"
#include "adit/tracking/camera.hpp"

namespace adit::tracking {

// kDogParabola: 000_ffe26f2a8e264b69.txt, Sect. 2.2.1 (parabola through the DoG response).
// kGrayCentroid: 004_eb51918cca1b8cdd.txt, Sect. 3.2.
// kDogGaussian: the DoG finds and vets the stripe as for kDogParabola; the centre is the vertex
// of the parabola through the logarithms of the three background-subtracted raw samples around
// the brightest one (Gaussian peak interpolation). Why: on a curved surface the stripe's image
// profile is skewed (the column-to-plane-distance mapping bends), and both the DoG's smoothing
// and a parabola over a skewed peak move the centre towards the heavier tail, while the raw
// profile's maximum stays on the laser plane. Rendered stripes on a 20 mm sphere (plane through
// its centre, 640 px scanner): DoG+parabola 0.02-0.03 px off in opposite directions in the two
// images (a 0.04-0.05 mm depth bias), three-point Gaussian 0.004 px. Falls back to the
// parabola where the three samples are not all below saturation and above the background.
// kDogRawPeak: the DoG parabola's centre (its low noise) plus a robust straight line fitted along
// the stripe, over the row and up to raw_peak_half_rows contiguous neighbours on each side, to
// (raw-profile peak - DoG centre) per row, the raw peak being the maximum of a weighted
// least-squares cubic through the logarithms of the five background-subtracted raw samples
// around the brightest (LinePoint::raw_offset_px). Why: the simulator renders the stripe as
// the laser's Lambertian irradiance E on the surface, point-sampled at each pixel's ray, so
// both cameras' raw profiles peak where E peaks along the (nearly epipolar) row: one surface
// point, off the sheet's centre plane on a curved surface but on the surface, so it
// triangulates without bias; a DoG peak or a parabola over the skewed profile does not (each
// camera foreshortens the profile differently). The raw peak needs an estimator that follows
// the skew (the cubic term) and so is noisier (about 2.6x the parabola per row); the bias it
// corrects varies slowly along the stripe, so a fit over neighbouring rows keeps the
// correction's noise small.
// Ball bar sphere 1 (r = 20.03 mm) rendered at 0.4 m, the sheet 0-16 mm off its centre, 8-bit,
// true rig (tests/unit/tracking/test_laser_line_sphere.cpp): mean distance of the triangulated
// points from the sphere at 0-20 / 20-40 / 40-60 / 60-80 deg from the top -0.043 / -0.070 /
// -0.139 / -0.090 mm with kDogParabola, -0.016 / -0.019 / -0.028 / -0.049 with kDogGaussian,
// -0.006 / -0.001 / -0.021 / -0.023 with this; per-row noise at 1.5 DN read noise (1.4826 MAD)
// 0.017, 0.039 and 0.020 px. Not the default: 3.2-3.5x kDogParabola's extraction time per image
// (the five logarithms and 4x4 solve per row, the window fits per point; not optimised yet).
// extractRow / extractRowWindowed (one row) return the parabola's centre with raw_offset_px;
// extractLaserLine applies the along-stripe correction.
enum class LineMethod { kDogParabola, kGrayCentroid, kDogGaussian, kDogRawPeak };

// Why a row has no stripe centre. The checks run in this order; the first failing one counts.
enum class RejectReason : int {
  kLowContrast =
      0,          // DoG peak response < min_snr * the row's response noise (pure noise, dark row)
  kAtBorder,      // the peak is on the first/last column: no fit possible
  kLowIntensity,  // raw peak above the row background (median) < min_peak_above_background
  kSaturated,     // more than max_saturated_px saturated pixels around the peak (flare)
  kTooWide,       // full width at half maximum > max_width_px (or no half-level crossing)
  kAmbiguous,     // a second DoG peak >= ambiguity_ratio * the strongest (two stripes)
  kBadFit,        // the parabola is not a maximum or its vertex is > 1 px from the peak
  kCount
};
const char* rejectReasonName(RejectReason reason);

struct LineExtractionOptions {
  LineMethod method = LineMethod::kDogParabola;
  // Expected stripe width (about the FWHM of the cross-section): sigma_1 of Eq. (7) (000) is
  // this, sigma_2 is half of it.
  double stripe_width_px = 5.0;
  // Contrast rule. The row's noise sigma_n is estimated robustly as 1.4826 * MAD of the first
  // differences / sqrt(2) (the stripe occupies few pixels, so the median ignores it), floored at
  // the quantisation noise 1/sqrt(12) DN; the DoG response noise is sigma_n * ||kernel||_2.
  // extractLaserLine takes sigma_n per image by default (see `noise` below).
  double min_snr = 8.0;                     // pure noise peaks at ~4-4.5 sigma on 640 columns
  double min_peak_above_background = 10.0;  // DN; background = median of the row
  double max_width_px = 15.0;               // FWHM limit
  double saturation_level = 0;              // DN; 0 = full scale of the type (255 / 65535)
  double max_saturated_px = 5.0;            // saturated pixels allowed within the peak window
  double ambiguity_ratio = 0.5;             // second peak (outside the kernel support) / first
  // Sub-pixel fit: least-squares parabola over 2k+1 response samples around the peak (k >= 1).
  int parabola_half_window_px = 1;
  // kDogRawPeak: neighbouring rows each side whose raw-peak offsets enter a row's line fit (the
  // run stops at a missing row or where the centre jumps by more than 2 px); a row whose
  // window holds fewer than 5 usable offsets keeps the parabola's centre.
  int raw_peak_half_rows = 12;
  // Centroid window half-width; 0 = 1.2 * stripe_width_px. Iterated on the centroid with
  // fractional pixel weights at the window edges, so the truncation stays symmetric.
  double centroid_half_window_px = 0;
  // Rows to process: [row_begin, row_end); row_end = 0 means the image height.
  int row_begin = 0;
  int row_end = 0;
  // 8-bit images: find the stripe's neighbourhood with a cheap pre-scan and compute the DoG only
  // where a response could decide the peak or the ambiguity check (extractRowWindowed). Same
  // centres, sigmas and rejections as the full-row path (false), which is the reference.
  bool windowed = true;
  // The DoG's arithmetic (both sources, so they still agree bit for bit): kFloat (default;
  // eight columns per vector, four partial sums per column: about half the cost of the window's
  // responses, bench/run line_speed) or kDouble (the previous kernel, kept as its reference in
  // the tests and the bench's previous_kernels_ms_per_pair). The responses' float rounding is
  // below 1e-3 DN; centres move by about 1e-6 px (tested to 1e-3 px). The parabola fit and
  // every rule stay in double. CV_16UC1 images always use kDouble.
  enum class DogArithmetic { kFloat, kDouble };
  DogArithmetic dog_arithmetic = DogArithmetic::kFloat;
  // Where extractLaserLine takes the noise sigma_n of the contrast rule (and of sigma_px) from:
  // kPerImage (default): the median over every noise_row_stride-th processed row (at least 16
  // rows, or all) of each row's estimate above. The read and shot noise are properties of the
  // sensor and the exposure, not of one row, and the median of ~120 rows is steadier than any
  // one row's MAD; it also spares the per-row pass over the first differences, the largest
  // cost per byte of the extraction (bench/run line_speed). Centres and every other rule are
  // unchanged; only the rows whose snr is near min_snr can flip. kPerRow: each row's own
  // estimate (what extractRow / extractRowWindowed always use, having one row).
  enum class Noise { kPerImage, kPerRow };
  Noise noise = Noise::kPerImage;
  int noise_row_stride = 16;

  Status validate() const;  // names the bad field
};

struct LinePoint {
  int row = 0;         // raw image row
  double col_px = 0;   // sub-pixel centre (raw image column)
  double peak_dn = 0;  // raw peak intensity (DN)
  double background_dn = 0;
  double response = 0;  // DoG response at the integer peak
  double width_px = 0;  // FWHM of the raw profile above background
  double snr = 0;       // response / response noise
  // Standard deviation of col_px from the noise sigma_n: parabola: sigma_b / (2 |c|) with b, c the
  // fitted slope and curvature (neighbouring-sample correlation ignored); centroid:
  // sigma_n * sqrt(sum (x_i - x0)^2) / sum w_i. kDogRawPeak: the parabola's combined with the
  // correction's standard error (the line's intercept, residual sigma 1.4826 MAD).
  double sigma_px = 0;
  // kDogRawPeak only: this row's raw-profile peak minus the parabola's centre (NaN: the
  // five-sample fit was not usable). extractLaserLine's correction leaves it as it was.
  double raw_offset_px = std::numeric_limits<double>::quiet_NaN();
};

struct LineExtractionResult {
  std::vector<LinePoint> points;  // ascending rows
  std::array<std::size_t, static_cast<std::size_t>(RejectReason::kCount)> rejected{};
  std::size_t rows_processed = 0;
  std::size_t rejectedCount(RejectReason r) const { return rejected[static_cast<std::size_t>(r)]; }
};

// One row (any length >= 3) of intensities; `row_index` is copied into the point. Returns the
// point or the reason it has none. Options must be valid (extractLaserLine checks them).
struct RowResult {
  bool found = false;
  RejectReason reason = RejectReason::kLowContrast;
  LinePoint point;
};
RowResult extractRow(const double* row, int width, int row_index, double saturation_level,
                     const LineExtractionOptions& options);

// The same for an 8-bit row, computing only what can change the answer: exact rank selection
// by counting for the medians (background, noise), DoG responses only in column blocks whose
// bound (positive taps x brightest pixel - negative taps x darkest pixel under the kernel)
// reaches the level in question. Identical results to extractRow on the row converted to
// double (tested to 1e-9 px on rendered frames and synthetic rows).
RowResult extractRowWindowed(const std::uint8_t* row, int width, int row_index,
                             double saturation_level, const LineExtractionOptions& options);

// CV_8UC1 or CV_16UC1 image. Errors: "image" (empty / unsupported type), option fields.
StatusOr<LineExtractionResult> extractLaserLine(const cv::Mat& image,
                                                const LineExtractionOptions& options = {});
// The same into `out`, reusing its storage (a caller that keeps `out` allocates nothing per
// image); `out` is cleared first, also on error.
Status extractLaserLine(const cv::Mat& image, const LineExtractionOptions& options,
                        LineExtractionResult& out);

// Raw (distorted) pixels of `camera` -> rectified pixels: undistort, rotate by R_rect (R1 or R2
// of StereoRectification), project with the 3x3 part of P_rect (P1 or P2).
std::vector<Eigen::Vector2d> rectifyPoints(const CameraModel& camera, const Eigen::Matrix3d& R_rect,
                                           const Eigen::Matrix<double, 3, 4>& P_rect,
                                           const std::vector<Eigen::Vector2d>& raw_px);

// ----- Stereo triangulation -----

struct StereoCorrespondence {
  Eigen::Vector2d left_px;     // raw left pixel
  Eigen::Vector2d right_px;    // raw right pixel
  double left_sigma_px = 0.1;  // std of the centres along the row (x)
  double right_sigma_px = 0.1;
};

struct TriangulationOptions {
  double max_row_gap_px = 2.0;       // right points bracketing a left row may be this far apart
  double max_reprojection_px = 0.5;  // 003, Sect. 3.3: drop points beyond this in either image
  double min_depth_m = 1e-3;         // points must be in front of both cameras
  // The covariance's Jacobian d p / d(x_l, x_r) on the rays linearised at the two pixels:
  // kClosedForm (default; the differentiated normal equations of the midpoint) or
  // kCentralDifference (+-0.05 px, the previous path, four more midpoints; kept as the closed
  // form's reference in the tests). The two agree to O(h^2), a relative 1e-8 on the scanner.
  enum class Jacobian { kClosedForm, kCentralDifference };
  Jacobian jacobian = Jacobian::kClosedForm;
  // The undistortion of each centre (Gauss-Newton on the distortion to 1e-12): kNewtonStep
  // (default) stops after a step below 1e-7 (normalised), whose remaining error is then below
  // 5e-14; kConfirmed (the previous path, the reference in the tests) evaluates the distortion
  // once more to confirm. One distortion evaluation instead of two per centre; the points agree
  // to 1e-10 m.
  enum class Undistortion { kNewtonStep, kConfirmed };
  Undistortion undistortion = Undistortion::kNewtonStep;
  Status validate() const;
};

struct StripePoint3 {
  Eigen::Vector3d p_L = Eigen::Vector3d::Zero();    // left camera frame
  Eigen::Matrix3d cov_L = Eigen::Matrix3d::Zero();  // from the centre sigmas (first order)
  double reprojection_left_px = 0;
  double reprojection_right_px = 0;
  std::size_t index = 0;  // into the correspondences (or the left points for triangulateStripe)
};

struct TriangulationResult {
  std::vector<StripePoint3> points;
  std::size_t unpaired = 0;               // left centres with no right centre on their row
  std::size_t rejected_reprojection = 0;  // 003, Sect. 3.3
  std::size_t rejected_depth = 0;         // behind a camera or rays (nearly) parallel
};

// Least-squares intersection (midpoint) of the two pixel rays, then the reprojection check in
// both raw images (with distortion); covariance J diag(sl^2, sr^2) J^T with J = d p / d(x_l, x_r)
// of the midpoint on the rays linearised at the two pixels (closed form by default, see
// TriangulationOptions::jacobian; each pixel is undistorted once, with an analytic Jacobian of
// the distortion). Errors: the rig's validate() status, option fields.
StatusOr<TriangulationResult> triangulateCorrespondences(
    const StereoRig& rig, const std::vector<StereoCorrespondence>& pairs,
    const TriangulationOptions& options = {});

// Rectifies both point sets, and for each left centre interpolates the right stripe (linearly
// between the two right centres whose rectified rows bracket the left's rectified row, at most
// max_row_gap_px apart) to build the correspondence, then triangulateCorrespondences. The raw
// right pixel of a pair is the same interpolation of the raw right centres. Note: a wrong
// column along the epipolar line cannot be detected by a two-view reprojection check; only
// row-inconsistent pairs are. Each centre is undistorted once (from the previous row's ray) and
// its ray reused for the rectification and the triangulation; the interpolated right pixel is
// undistorted from the interpolated rays. Same points (1e-10 m) as triangulateCorrespondences on
// the correspondences built with rectifyPoints. With the closed-form Jacobian the midpoints,
// reprojection checks and covariances run four correspondences at a time in 256-bit lanes: the
// scalar path's outcomes, its points to about 1e-15 m (only the fused multiply-adds differ).
// Errors: rig/rectification validate() status, option fields.
StatusOr<TriangulationResult> triangulateStripe(const StereoRig& rig,
                                                const StereoRectification& rectification,
                                                const LineExtractionResult& left,
                                                const LineExtractionResult& right,
                                                const TriangulationOptions& options = {});
// The same into `out`, reusing its storage; `out` is cleared first, also on error. The
// temporaries are per-thread buffers (reentrant).
Status triangulateStripe(const StereoRig& rig, const StereoRectification& rectification,
                         const LineExtractionResult& left, const LineExtractionResult& right,
                         const TriangulationOptions& options, TriangulationResult& out);

}  // namespace adit::tracking
