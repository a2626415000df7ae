// Stereo depth: disparity from a rectified pair, depth and 3D points with per-point covariance,
// and rectification of raw pairs from a StereoRig.
//
// Conventions: images are rectified (epipolar lines are rows). A left pixel (u, v) with
// disparity d matches the right pixel (u - d, v); d > 0 for points in front of the rig. The
// right disparity map holds, for a right pixel (u, v), the d whose left match is (u + d, v).
// Points are in the rectified left camera frame Cr (z forward, x right, y down), metres.
// Pipeline of computeDisparity: optional left padding, the matcher (OpenCV SGBM or adit's SAD
// block matcher), Gauss-Newton sub-pixel refinement, speckle filter, the same for the right
// map, left-right check, background fill of the holes (flagged). Stereo from calibrated rigs
// on a mine vehicle, with undefined disparities left as gaps, is the setting of
// 002_520b8a1c6b683a35.txt (Sec. I); the fill here is optional and flagged for that reason.
// Thread safety: free functions are reentrant; a StereoRectifier is immutable after create()
// and may be shared between threads.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <opencv2/core/mat.hpp>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/calibration.hpp"
#include "adit/tracking/camera.hpp"

namespace adit::tracking {

enum class StereoMatcherKind {
  kSemiGlobal,  // OpenCV's cv::StereoSGBM (Hirschmueller's semi-global matching, 5 paths)
  kBlockSad,    // adit's SAD block matcher over the horopter (winner-take-all)
};

enum class SubpixelFit {
  kParabola,     // parabola through the costs at d-1, d, d+1
  kEquiangular,  // two lines of equal slope (exact for the V-shaped SAD curve of a shift)
};

// OpenCV's semi-global matching variants (cv::StereoSGBM modes), same cost and penalties.
// Measured 2026-12-13 (bench/README.md, vo_speed, tunnel_drift): MODE_SGBM_3WAY is about twice
// as fast as MODE_SGBM here, and its maps are no worse (Middlebury Aloe bad-pixel rate 0.127 vs
// 0.136; the Edgar map at the true poses 1.7 vs 2.5 cm RMS), but the visual odometry drifts more
// on them: Edgar at 0.4 m/s, 26 m to the turn, 1.36 % against 0.88 % with MODE_SGBM on the same
// dataset. Drift is what a survey is judged by, so MODE_SGBM stays the default; the
// full-cost-volume modes are 3-6x slower.
enum class SgbmMode {
  kFivePath,   // MODE_SGBM: 5 paths in one pass (Hirschmueller's 8 need two passes)
  kThreeWay,   // MODE_SGBM_3WAY: 4 paths, rows in parallel stripes, SIMD
  kEightPath,  // MODE_HH: all 8 paths over a full W x H x D cost volume
  kHH4,        // MODE_HH4: 4 paths over a full cost volume
};

// Where the right disparity map of the left-right check comes from.
enum class LeftRightSource {
  // A second run of the matcher on the mirrored pair (see computeRightDisparity), refined and
  // speckle-filtered like the left map; both matchers. Twice the matching cost.
  kMirroredPair,
  // kSemiGlobal only: only SGBM's own test against the right map it derives from the same
  // aggregated costs (disp12MaxDiff, whole pixels, tolerance max(1, ceil(lr_max_difference_px)));
  // one matcher run, but a weaker test: it keeps a left pixel wherever that map has no value.
  // Measured: about 40 % less tracker CPU, but 26 % of the Edgar map's samples beyond 0.3 m of
  // the truth (5 % with kMirroredPair) -- not for fused depth. The SAD matcher ignores it and
  // uses kMirroredPair.
  kSemiGlobalCosts,
};

struct StereoMatchingOptions {
  StereoMatcherKind matcher = StereoMatcherKind::kSemiGlobal;
  // The horopter: disparities searched, both ends included. d_min < d_max.
  int min_disparity_px = 0;
  int max_disparity_px = 127;
  int block_size_px = 5;              // odd window edge (SAD window; SGBM's blockSize)
  int uniqueness_ratio_percent = 10;  // best cost must beat every non-neighbour by this margin
  // Sub-pixel disparity: the SAD matcher fits `subpixel_fit` on its cost curve; SGBM always
  // returns its own 1/16 px (parabola) estimate. false rounds to whole pixels.
  bool subpixel = true;
  SubpixelFit subpixel_fit = SubpixelFit::kParabola;
  // Then, when subpixel: Gauss-Newton steps on the window SSD with the right image
  // interpolated along the row (removes the cost fits' bias towards whole pixels); a result
  // more than 0.5 px from the matcher's value is discarded (the matcher's value stays). 0 = off.
  int subpixel_refine_iterations = 3;
  // Left-right consistency: the right disparity map is computed too and a left pixel is
  // rejected when |dL(x) - dR(x - dL(x))| > lr_max_difference_px.
  bool left_right_check = true;
  double lr_max_difference_px = 1.0;
  // Pad both images on the left by d_max so every left column can be searched over the whole
  // horopter (SGBM otherwise leaves the first d_max columns unmatched).
  bool pad_left = true;
  // Fill holes (LR rejects, unmatched, speckles) from the background side (see
  // computeDisparity). Filled pixels carry kDisparityFilled in the flag image.
  bool fill_holes = true;
  // Speckle filter (cv::filterSpeckles) before the LR check: blobs of fewer than
  // speckle_window_px pixels whose disparities differ by at most speckle_range_px are removed.
  // 0 disables.
  int speckle_window_px = 100;
  double speckle_range_px = 2.0;
  // SGBM smoothness penalties per channel and window pixel (OpenCV's stereo_match sample:
  // P1 = 8 cn b^2, P2 = 32 cn b^2).
  int sgbm_p1_per_pixel = 8;
  int sgbm_p2_per_pixel = 32;
  int sgbm_prefilter_cap = 63;
  SgbmMode sgbm_mode = SgbmMode::kFivePath;
  LeftRightSource lr_source = LeftRightSource::kMirroredPair;
  // kMirroredPair in computeDisparity: the right map is searched only over the disparities the
  // left map found, widened by lr_max_difference_px + 2 px, instead of the whole horopter. A
  // tunnel's maps fill a small part of a horopter that reaches 0.8 m (Edgar, 640x480 at half
  // resolution: [12, 55-70] of [12, 165] px), so the right map costs about 2.5x less; the test
  // is the same up to right pixels whose best match lies outside that range (rejected by the
  // full search, here matched inside it or not at all).
  bool lr_narrow_right_search = true;
  // kMirroredPair in computeDisparity: the right map's sub-pixel refinement runs only at the
  // right pixels where it can change the test's outcome (|dL - dR| within the refinement's
  // maximum step of lr_max_difference_px); the outcome is that of refining every right pixel,
  // except that the right map's speckle filter sees the matcher's disparities.
  bool lr_refine_where_decisive = true;
  // computeDisparity: before the match, a probe at half the resolution (SGBM/SAD, speckle
  // filter, no refinement) over the whole horopter finds the largest disparity present, and the
  // match searches only up to twice that plus 16 px. Costs about 1/8 of a match; a tunnel whose
  // nearest surface is far nearer the horopter's far end than its near end (Edgar at 640x480:
  // [12, 55-70] of [12, 165] px at half resolution) is matched about twice as fast. A near
  // object the probe does not resolve (a few probe pixels wide, or removed as a speckle) is
  // then outside the search: its pixels get no or wrong disparities.
  bool probe_search_range = false;
  // Dense matching at 1/downsample of the resolution (1, 2 or 4): both images are reduced by
  // Gaussian pyramid steps (cv::pyrDown), matched over the horopter divided alike (speckle
  // window by downsample^2), and the result is brought back to full size (disparities times
  // downsample, bilinear between measured pixels, exact pixel registration: full-resolution
  // pixel X is low-resolution pixel X / downsample). Matching cost falls by about
  // downsample^3 (pixels and disparities); depth noise rises by about downsample, which callers
  // that need precise points at a few pixels recover there (features.hpp refineDisparityAt).
  int downsample = 1;

  // Names the bad field ("max_disparity_px", "block_size_px", ...).
  Status validate() const;
};

// Per-pixel flags of a disparity map.
enum DisparityFlag : std::uint8_t {
  kDisparityNone = 0,      // no estimate (disparity is NaN)
  kDisparityMeasured = 1,  // matched and, when enabled, passed the LR check
  kDisparityFilled = 2,    // hole filled from neighbours; not a measurement
};

struct DisparityResult {
  cv::Mat disparity_px;  // CV_32FC1, left image; NaN where flags == kDisparityNone
  cv::Mat flags;         // CV_8UC1 DisparityFlag
  std::size_t measured = 0;
  std::size_t filled = 0;
};

// Disparity of the left image of a rectified pair. Holes (no match, speckles, LR rejects,
// matches that fall off the right image) are filled, when fill_holes, along the row with the
// smaller of the nearest measured disparities to the left and right (the background side, as
// Hirschmueller's "Stereo Processing by Semiglobal Matching and Mutual Information" fills
// occlusions); those pixels carry kDisparityFilled. Images: CV_8UC1 or CV_8UC3 (BGR), same
// size, both at least block_size_px on a side. Errors (kInvalidArgument) name "left", "right"
// or the option field. With downsample > 1 the result is the low-resolution one brought to full
// size (see StereoMatchingOptions::downsample), holes and fill included.
StatusOr<DisparityResult> computeDisparity(const cv::Mat& left, const cv::Mat& right,
                                           const StereoMatchingOptions& options = {});

// The far end of the horopter re-matched at full resolution, for a map computed at
// 1/downsample of it (StereoMatchingOptions::downsample > 1). Beyond 002_520b8a1c6b683a35.txt
// (Sect. III), which matches at one resolution: depth noise grows as z^2 sigma_d / (f b), so the
// far surfaces are where half resolution (sigma_d doubled in full-resolution pixels) costs the
// map most, while their disparities are small, so the band -- a horopter H = [d_min, d_max]
// of its own (001_5f9b9d9eea81568f.txt Sect. 2.2, Eq. 9) -- costs few disparities to search.
struct FarBandOptions {
  // The band: disparities (full-resolution px) in [the matching options' min_disparity_px,
  // max_disparity_px]. A pixel the coarse map measured at most this far is re-matched.
  int max_disparity_px = 0;
  // The full-resolution disparity replaces the coarse one only within this of it (px): a
  // gross mismatch of the narrow-band search (e.g. a surface just nearer than the band) is not
  // taken. 1 px is twice the coarse map's 1-sigma at half resolution (0.5 px, StereoNoise).
  double max_difference_px = 1.0;
  // false: the full-resolution match is one-way (the left map, speckle-filtered, refined only
  // at the band's pixels), and the agreement with the coarse map, itself left-right checked,
  // stands in for the check: about half the cost. true: the full left-right check of
  // computeDisparity on the band as well.
  bool left_right_check = false;

  // Names the bad field ("max_disparity_px", "max_difference_px").
  Status validate() const;
};

// Full-resolution disparities of the far band: the pair (full size, as for computeDisparity)
// is matched at full resolution with `options` (its downsample ignored, no hole fill, no probe)
// over [options.min_disparity_px, band.max_disparity_px + margin], inside the bounding box of
// the band's coarse pixels only (a tunnel's far surfaces gather around the vanishing point),
// with the sub-pixel refinement of `options` (and its left-right check when
// band.left_right_check). A pixel is kDisparityMeasured
// in the result where `coarse` (computeDisparity's result for the same pair) measured at most
// band.max_disparity_px and the full-resolution match passed its tests within
// band.max_difference_px of it; every other pixel is kDisparityNone (NaN). Errors
// (kInvalidArgument) name "left", "right", "coarse" or the option field.
StatusOr<DisparityResult> computeFarBandDisparity(const cv::Mat& left, const cv::Mat& right,
                                                  const DisparityResult& coarse,
                                                  const StereoMatchingOptions& options,
                                                  const FarBandOptions& band);

// One-way disparity maps (no LR check, no fill): the left map, and the right map as defined
// above. Invalid pixels are NaN. Exposed for tests and diagnostics.
StatusOr<cv::Mat> computeLeftDisparity(const cv::Mat& left, const cv::Mat& right,
                                       const StereoMatchingOptions& options);
StatusOr<cv::Mat> computeRightDisparity(const cv::Mat& left, const cv::Mat& right,
                                        const StereoMatchingOptions& options);

// The rectified geometry triangulation needs. With cv::CALIB_ZERO_DISPARITY the principal
// points share a column and doffs_px = 0; otherwise doffs_px = cx_right - cx_left (the
// Middlebury convention) and Z = f b / (d + doffs).
struct StereoGeometry {
  double fx_px = 0, fy_px = 0, cx_px = 0, cy_px = 0;  // rectified left camera
  double baseline_m = 0;
  double doffs_px = 0;

  Status validate() const;
};

// From cv::stereoRectify's P1, P2 (P2(0,3) = -fx * baseline).
StatusOr<StereoGeometry> stereoGeometryFromRectification(const StereoRectification& rect);

// Noise model of one measurement: independent Gaussian noise on the disparity and on the
// pixel position (each of u and v) of the left pixel.
struct StereoNoise {
  double sigma_disparity_px = 0.25;
  double sigma_pixel_px = 0.5;
};

// The point of left pixel (u, v) with disparity d: Z = f b / (d + doffs),
// X = (u - cx) Z / fx, Y = (v - cy) Z / fy. The caller ensures d + doffs > 0.
Eigen::Vector3d triangulateStereo(double u_px, double v_px, double d_px, const StereoGeometry& g);

// First-order covariance of triangulateStereo: J diag(s_px^2, s_px^2, s_d^2) J^T with J the
// Jacobian with respect to (u, v, d). Its zz entry is (Z^2 s_d / (f b))^2.
Eigen::Matrix3d stereoPointCovariance(double u_px, double v_px, double d_px,
                                      const StereoGeometry& g, const StereoNoise& noise);

// Depth image (CV_32FC1, metres, NaN where there is no disparity or d + doffs <= 0).
StatusOr<cv::Mat> depthFromDisparity(const cv::Mat& disparity_px, const StereoGeometry& g);

struct StereoPoint {
  Eigen::Vector3d p_Cr = Eigen::Vector3d::Zero();
  Eigen::Matrix3d cov_Cr = Eigen::Matrix3d::Zero();  // m^2
  int u_px = 0, v_px = 0;
  bool filled = false;  // from a filled disparity (only when include_filled)
};

struct PointConversionOptions {
  StereoNoise noise;
  bool include_filled = false;  // true: also convert kDisparityFilled pixels
  double max_depth_m = 1e9;     // points farther than this are dropped
  int stride_px = 1;            // every stride-th pixel in u and v
};

// Points (with covariance) of every measured pixel of a disparity result.
StatusOr<std::vector<StereoPoint>> disparityToPoints(const DisparityResult& disparity,
                                                     const StereoGeometry& g,
                                                     const PointConversionOptions& options = {});

// Rectifies raw pairs of a rig: maps from cv::initUndistortRectifyMap are computed once in
// create() and reused by every rectify() call (cv::remap, bilinear).
class StereoRectifier {
 public:
  static StatusOr<StereoRectifier> create(const StereoRig& rig,
                                          const RectificationOptions& options = {});

  // Images must have the rig's size; any type cv::remap takes. Errors name "left"/"right".
  Status rectify(const cv::Mat& left, const cv::Mat& right, cv::Mat* left_rect,
                 cv::Mat* right_rect) const;

  const StereoRectification& rectification() const { return rect_; }
  const StereoGeometry& geometry() const { return geometry_; }

 private:
  StereoRectification rect_;
  RectificationMaps maps_;
  StereoGeometry geometry_;
};

}  // namespace adit::tracking
