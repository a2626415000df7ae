// adit's camera calibration code path, over OpenCV's calib3d: chessboard corners with sub-pixel
// refinement, single-camera calibration (cv::calibrateCamera), stereo calibration
// (cv::stereoCalibrate) and rectification (cv::stereoRectify). Results are adit's own models
// (CameraModel, StereoRig) plus the RMS reprojection error, so the dataset format, the simulator
// and the live cameras all speak the same types.
//
// Frames: the board frame B has its origin at the first inner corner, x along a row of inner
// corners, y down the columns, z into the board; object points are (c * square_m, r * square_m,
// 0). Units: metres for the board (square_m), pixels for image points.
// Thread safety: all functions are reentrant (no shared state).
#pragma once

#include <Eigen/Geometry>
#include <filesystem>
#include <opencv2/core/mat.hpp>
#include <opencv2/core/types.hpp>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/camera.hpp"

namespace adit::tracking {

// A chessboard calibration target, counted in *inner* corners (OpenCV's patternSize).
struct ChessboardPattern {
  int cols = 9;             // inner corners per row
  int rows = 6;             // inner corners per column
  double square_m = 0.025;  // edge of one square

  Status validate() const;
  // The cols*rows board points in B, row-major (OpenCV's corner order).
  std::vector<cv::Point3f> objectPoints() const;
};

struct CornerDetectionOptions {
  bool adaptive_threshold = true;  // cv::CALIB_CB_ADAPTIVE_THRESH
  bool normalize_image = true;     // cv::CALIB_CB_NORMALIZE_IMAGE
  bool fast_check = false;         // cv::CALIB_CB_FAST_CHECK: quick reject of board-less images
  // cv::cornerSubPix: half window (the search window is 2*n+1) and the stop rule.
  int subpix_half_window_px = 11;
  int subpix_max_iterations = 30;
  double subpix_epsilon_px = 0.01;
};

struct ChessboardDetection {
  bool found = false;
  std::vector<cv::Point2f> corners_px;  // cols*rows refined corners when found, else empty
};

// Finds the inner corners of `pattern` in a CV_8UC1 / CV_8UC3 / CV_16UC1 image (16-bit is
// scaled to 8-bit for detection, refinement runs on the 8-bit image). A board that is not seen
// is not an error (found = false); an empty or unsupported image is kInvalidArgument ("image").
StatusOr<ChessboardDetection> detectChessboard(const cv::Mat& image,
                                               const ChessboardPattern& pattern,
                                               const CornerDetectionOptions& options = {});

// Constraints on the intrinsics during calibration (each maps to a cv::CALIB_* flag).
struct IntrinsicsConstraints {
  bool fix_aspect_ratio = false;     // fx = fy (CALIB_FIX_ASPECT_RATIO with a unit-ratio guess)
  bool zero_tangential = false;      // p1 = p2 = 0 (CALIB_ZERO_TANGENT_DIST)
  bool fix_k3 = false;               // k3 = 0 (CALIB_FIX_K3 with a zero guess)
  bool fix_principal_point = false;  // cx, cy at the image centre (CALIB_FIX_PRINCIPAL_POINT)
};

struct CalibrationOptions {
  IntrinsicsConstraints constraints;
  int max_iterations = 100;  // Levenberg-Marquardt stop rule (TermCriteria COUNT + EPS)
  double epsilon = 1e-6;
};

// Corners of one view of the board, in OpenCV order (as detectChessboard returns them).
using BoardView = std::vector<cv::Point2f>;

struct CameraCalibrationResult {
  CameraModel model;
  double rms_px = 0;                     // RMS reprojection error over all corners
  std::vector<double> per_view_rms_px;   // one per input view
  std::vector<Eigen::Isometry3d> T_C_B;  // board pose per view
};

// Calibrates one camera from >= 3 views of `pattern`. `name` becomes model.name. Errors:
// kInvalidArgument naming "views" (too few, wrong corner count), "image_size" or the pattern.
StatusOr<CameraCalibrationResult> calibrateCamera(const std::vector<BoardView>& views,
                                                  const ChessboardPattern& pattern,
                                                  cv::Size image_size, const std::string& name,
                                                  const CalibrationOptions& options = {});

struct StereoCalibrationOptions {
  CalibrationOptions intrinsics;   // constraints for both cameras
  bool same_focal_length = false;  // one focal length for both cameras (CALIB_SAME_FOCAL_LENGTH)
  // true: calibrate each camera alone, then hold those intrinsics fixed (CALIB_FIX_INTRINSIC)
  // and estimate only T_L_R. false: the single-camera results are the initial guess and
  // cv::stereoCalibrate refines intrinsics and extrinsics jointly (CALIB_USE_INTRINSIC_GUESS),
  // which is what OpenCV's stereo_calib sample does.
  bool fix_intrinsics = false;
};

struct StereoCalibrationResult {
  StereoRig rig;           // rig.left / rig.right are the final intrinsics; T_L_R right -> left
  double rms_px = 0;       // stereo RMS reprojection error (both cameras, all corners)
  double left_rms_px = 0;  // single-camera RMS of the initial per-camera calibrations
  double right_rms_px = 0;
  Eigen::Matrix3d E = Eigen::Matrix3d::Zero();  // essential / fundamental, OpenCV convention
  Eigen::Matrix3d F = Eigen::Matrix3d::Zero();  // (x_R^T F x_L = 0)
  std::size_t views_used = 0;
};

// Calibrates a stereo rig from views seen by both cameras (left_views[i] and right_views[i] are
// the same instant). rig.name = rig_name, camera names left_name / right_name.
StatusOr<StereoCalibrationResult> calibrateStereo(const std::vector<BoardView>& left_views,
                                                  const std::vector<BoardView>& right_views,
                                                  const ChessboardPattern& pattern,
                                                  cv::Size image_size, const std::string& rig_name,
                                                  const std::string& left_name,
                                                  const std::string& right_name,
                                                  const StereoCalibrationOptions& options = {});

// Convenience over files: loads each pair (grey), detects the board in both, keeps the pairs
// found in both (reported in `used_pairs`), and runs calibrateStereo. All images must share
// one size. Errors name the file that cannot be read or has a different size.
struct StereoImageCalibration {
  StereoCalibrationResult result;
  std::vector<std::size_t> used_pairs;  // indices into the input lists
};
StatusOr<StereoImageCalibration> calibrateStereoFromImages(
    const std::vector<std::filesystem::path>& left_images,
    const std::vector<std::filesystem::path>& right_images, const ChessboardPattern& pattern,
    const std::string& rig_name, const std::string& left_name, const std::string& right_name,
    const StereoCalibrationOptions& options = {}, const CornerDetectionOptions& corners = {});

// The single-camera analogue; `used_images` are the indices where the board was found.
struct CameraImageCalibration {
  CameraCalibrationResult result;
  std::vector<std::size_t> used_images;
};
StatusOr<CameraImageCalibration> calibrateCameraFromImages(
    const std::vector<std::filesystem::path>& images, const ChessboardPattern& pattern,
    const std::string& name, const CalibrationOptions& options = {},
    const CornerDetectionOptions& corners = {});

// Rectification of a rig as cv::stereoRectify computes it (Bouguet's method). R1 rotates the
// left camera frame into the rectified left frame, P1 projects rectified-left points to
// rectified pixels; likewise R2/P2 for the right camera; Q reprojects (u, v, disparity, 1) to
// homogeneous 3D points in the rectified left frame. Units follow T_L_R (metres).
struct StereoRectification {
  int width_px = 0;  // size of the rectified images (= the cameras' size)
  int height_px = 0;
  double alpha = 0;  // the free-scaling parameter it was computed with (-1 = OpenCV default)
  Eigen::Matrix3d R1 = Eigen::Matrix3d::Identity();
  Eigen::Matrix3d R2 = Eigen::Matrix3d::Identity();
  Eigen::Matrix<double, 3, 4> P1 = Eigen::Matrix<double, 3, 4>::Zero();
  Eigen::Matrix<double, 3, 4> P2 = Eigen::Matrix<double, 3, 4>::Zero();
  Eigen::Matrix4d Q = Eigen::Matrix4d::Zero();

  // "R1", "P2", ... when a matrix is not finite or the size is not positive.
  Status validate() const;
};

struct RectificationOptions {
  double alpha = 0;            // 0: only valid pixels; 1: all source pixels kept; -1: OpenCV's
  bool zero_disparity = true;  // cv::CALIB_ZERO_DISPARITY: principal points share a column
};

// Errors: the rig's own validate() status; both cameras must have one size ("right.width_px").
StatusOr<StereoRectification> computeRectification(const StereoRig& rig,
                                                   const RectificationOptions& options = {});

// Per-camera remap tables (CV_32FC1 x and y) for cv::remap into the rectified images.
struct RectificationMaps {
  cv::Mat left_x, left_y, right_x, right_y;
};
StatusOr<RectificationMaps> computeRectificationMaps(const StereoRig& rig,
                                                     const StereoRectification& rectification);

}  // namespace adit::tracking
