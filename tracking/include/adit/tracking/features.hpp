// Feature generation and temporal matching by 2-D correlation for the stereo visual odometry
// (002_520b8a1c6b683a35.txt, Sect. IV-A: "Temporal feature matching (2D correlation) is used to
// match features between the new image and the selected reference image"; "We use the computed
// stereo depth in the new and reference images to project the image feature locations into 3D
// camera coordinates for each image").
//
// Generation: Shi-Tomasi corners (minimum eigenvalue of the gradient structure tensor) on the
// rectified left image, bucketed on a grid so the features cover the whole view (a tunnel's
// walls, floor and roof all constrain the pose), kept only where the disparity is measured
// (never filled). Per feature: its pixel, its 3-D point and 3x3 covariance in the rectified left
// camera Cr (stereoPointCovariance), the local surface normal from the frame's own depth, and
// an intensity patch around it.
//
// Matching: each reference feature's pixel in the new image is predicted from the predicted
// relative pose; the search window radius is k sigma of the projected uncertainty (the 6x6
// relative-pose covariance and the reference point's covariance through the projection
// Jacobian), clamped to [min, max] pixels. Zero-mean normalised cross-correlation over the
// window, a sub-pixel peak by a parabola per axis, a minimum score and a uniqueness test (the
// best score must beat the best score away from the peak by a margin). The new frame's 3-D point
// comes from its own disparity at the match (bilinear over four measured neighbours).
//
// Beyond the paper (002 correlates the untransformed reference patch): the reference patch is
// warped into the new view by the affine part of the homography that the predicted relative pose
// induces on the point's local plane (the plane through the feature point with the normal
// estimated from the reference frame's depth; fronto-parallel to the viewing ray when the
// neighbourhood has no depth). Frames register to the OLDEST overlapping view, so a tunnel
// feature may be seen at half its reference distance (twice the scale) and the floor and walls,
// seen at grazing angles, shear strongly; an unwarped patch correlates worse there and puts the
// match off (test_features: median 0.46 px unwarped vs 0.05 px warped at a 1.4x scale change),
// and where it stops correlating the reference dies early and adds a link (and its error) to
// the pose chain.
//
// Frames: Cr the rectified left camera of a rig (x right, y down, z forward), B the body.
// Thread safety: free functions, reentrant.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstdint>
#include <opencv2/core/mat.hpp>
#include <optional>
#include <span>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/absolute_orientation.hpp"
#include "adit/tracking/stereo_depth.hpp"

namespace adit::tracking {

struct FeatureOptions {
  // Grid bucketing: at most features_per_cell corners in each of grid_cols x grid_rows cells.
  int grid_cols = 8;
  int grid_rows = 6;
  int features_per_cell = 5;
  int min_distance_px = 8;  // between accepted corners of one cell
  int eigen_block_px = 5;   // structure tensor window (cv::cornerMinEigenVal blockSize)
  // A corner's minimum eigenvalue must be at least this share of the image's largest ...
  double quality_level = 0.005;
  // ... and at least this absolute value (cornerMinEigenVal's units for 8-bit images: the
  // Sobel-3 response squared and averaged, / 255^2 scaled, see features.cpp); rejects flat
  // noise in untextured regions.
  double min_eigenvalue = 1e-4;
  int patch_radius_px = 8;  // stored patch: (2 r + 1)^2 bytes, r in [3, 15]
  double max_depth_m = 10.0;
  double min_depth_m = 0.3;
  int normal_step_px = 4;  // depth neighbours used for the local normal
  // Sub-pixel disparity of each feature by refineDisparityAt over a (2 r + 1)^2 window when
  // the right image is given (0 = use the dense map's value). The pose rests on these few
  // hundred points, so they get a better estimate than the dense map needs.
  int refine_disparity_radius_px = 4;
  // Only corners on smooth measured depth: the disparity must be measured at +-k
  // normal_step_px along both image axes for k = 1..smooth_depth_steps, with a second
  // difference within max_disparity_curvature_px there (0 steps = off). A corner next to a
  // hole or a depth edge (a rib of rock against the dark drive behind it, the edge of a
  // pillar) is often not a point of one surface, and its disparity comes from whichever side
  // the block matcher preferred; those points are wrong by centimetres in the same way in
  // consecutive frames, so RANSAC keeps them as a consensus and every registration is biased.
  // On the Edgar mine (issue 5, 640x512) they biased each one-frame registration by 1-2.5 cm
  // and 0.1-0.4 degrees: 10.5 % of distance after 3 m; with the check 2.0 % (tests/integration/
  // test_tunnel_vo.cpp, TunnelVoExperiment). The price is fewer features: where the disparity
  // map is mostly holes (Edgar after about 3 m) too few corners qualify and frames are lost.
  int smooth_depth_steps = 2;
  double max_disparity_curvature_px = 1.0;

  Status validate() const;
};

struct Feature {
  Eigen::Vector2f px = Eigen::Vector2f::Zero();         // in the rectified left image
  Eigen::Vector3f p_Cr = Eigen::Vector3f::Zero();       // m
  Eigen::Matrix3f cov_Cr = Eigen::Matrix3f::Zero();     // m^2, symmetric
  Eigen::Vector3f normal_Cr = Eigen::Vector3f::Zero();  // unit, towards the camera
};

// The features of one rig's image.
struct RigFeatures {
  std::uint32_t rig = 0;
  int patch_radius_px = 8;
  StereoGeometry geometry;  // of the rectified images the features come from
  int width_px = 0, height_px = 0;
  std::vector<Feature> features;
  std::vector<std::uint8_t> patches;  // features.size() x (2 r + 1)^2, row-major per patch

  int patchSide() const { return 2 * patch_radius_px + 1; }
  const std::uint8_t* patch(std::size_t i) const {
    return patches.data() + i * static_cast<std::size_t>(patchSide() * patchSide());
  }
};

// All rigs of one frame set: the keyframe payload.
struct FrameFeatures {
  std::vector<RigFeatures> rigs;
};

// Corners of a rectified left image (CV_8UC1) with a measured disparity (flags ==
// kDisparityMeasured). `right` (the rectified right image, optional) enables the per-feature
// disparity refinement. Errors (kInvalidArgument) name "image", "right", "disparity" or the
// option.
StatusOr<RigFeatures> detectFeatures(const cv::Mat& image, const DisparityResult& disparity,
                                     const StereoGeometry& geometry, const StereoNoise& noise,
                                     const FeatureOptions& options = {}, std::uint32_t rig = 0,
                                     const cv::Mat* right = nullptr);

// Sub-pixel disparity at a (sub-pixel) left position px of a rectified CV_8UC1 pair: Gauss-
// Newton on the zero-mean SSD between the left window around px and the right window around
// (px.x - d, px.y), both interpolated bilinearly, starting from d0. nullopt when the window
// leaves an image, the texture is too weak or the result moves more than max_step_px from d0.
std::optional<double> refineDisparityAt(const cv::Mat& left, const cv::Mat& right,
                                        const Eigen::Vector2d& px, double d0, int radius_px = 4,
                                        double max_step_px = 1.0);

// Versioned, checksummed bytes (little-endian; magic "ADFT", version, payload, FNV-1a 64).
std::vector<std::uint8_t> serializeFeatures(const FrameFeatures& features);
// kDataLoss (field "payload") for a wrong magic, unknown version, truncation, a checksum
// mismatch or inconsistent sizes; never reads out of bounds.
StatusOr<FrameFeatures> deserializeFeatures(std::span<const std::uint8_t> bytes);

struct MatchOptions {
  int template_radius_px = 5;  // correlated template: (2 r + 1)^2, r < the stored patch radius
  double window_sigmas = 3.0;  // search radius = k sigma of the predicted pixel
  double min_window_px = 3.0;
  double max_window_px = 40.0;
  double min_score = 0.8;           // zero-mean NCC of the best position
  double uniqueness_margin = 0.05;  // best - (best other local maximum) must be at least this
  int uniqueness_exclusion_px = 2;  // other maxima count beyond this Chebyshev distance
  int lk_iterations = 5;        // Lucas-Kanade sub-pixel refinement after the parabola (0 = off)
  bool warp = true;             // affine warp of the reference patch (see above)
  double max_warp_scale = 1.6;  // skip features whose warp stretches more (or less, 1/x)
  double sigma_pixel_px = 0.5;  // added to the window (the new detection's own noise)
  double max_depth_m = 10.0;
  double max_disparity_step_px = 1.0;  // the four interpolated disparities must agree this well
  int refine_disparity_radius_px = 4;  // refineDisparityAt at the match (needs the right image)

  Status validate() const;
};

// One rig's current rectified images' data, the target of matching.
struct MatchTarget {
  std::uint32_t rig = 0;
  const cv::Mat* image = nullptr;  // rectified left, CV_8UC1
  const cv::Mat* right = nullptr;  // rectified right (optional: disparity refinement)
  // Optional: `image` as CV_32FC1 (the correlation's type), so repeated matching against one
  // frame converts it once; converted here when absent.
  const cv::Mat* image_f32 = nullptr;
  const DisparityResult* disparity = nullptr;  // of that image
  StereoGeometry geometry;
  Eigen::Isometry3d T_B_Cr = Eigen::Isometry3d::Identity();
};

struct FeatureMatch {
  std::uint32_t ref_rig = 0, new_rig = 0;
  std::size_t ref_index = 0;  // into the reference RigFeatures
  Eigen::Vector2d predicted_px = Eigen::Vector2d::Zero();
  Eigen::Vector2d px = Eigen::Vector2d::Zero();  // the match in the new image
  double window_px = 0;
  double score = 0;
  Eigen::Vector3d p_ref_B = Eigen::Vector3d::Zero();  // reference point in the reference body
  Eigen::Matrix3d cov_ref_B = Eigen::Matrix3d::Zero();
  Eigen::Vector3d p_new_B = Eigen::Vector3d::Zero();  // new point in the new body frame
  Eigen::Matrix3d cov_new_B = Eigen::Matrix3d::Zero();
};

struct MatchStatistics {
  std::size_t predicted_inside = 0;  // reference features predicted inside some new image
  std::size_t correlated = 0;        // passed score and uniqueness
  std::size_t with_depth = 0;        // and have a measured disparity in the new frame
  double mean_window_px = 0;
};

// Matches the reference features (in the reference body Br, rigs placed by ref_T_B_Cr, one per
// reference rig) into the new images. T_Br_B: the predicted pose of the new body in the
// reference body, with covariance C_Br_B (absoluteOrientation convention, in Br). A reference
// feature is matched in the new rig where it projects farthest from the border (at most once).
// Errors name "reference", "targets", "ref_T_B_Cr" or the option. The features are correlated
// in parallel (TBB, the caller's arena); the matches come in the reference's order whatever the
// scheduling.
StatusOr<std::vector<FeatureMatch>> matchFeatures(
    const FrameFeatures& reference, std::span<const Eigen::Isometry3d> ref_T_B_Cr,
    std::span<const MatchTarget> targets, const Eigen::Isometry3d& T_Br_B,
    const PoseCovariance6d& C_Br_B, const StereoNoise& noise, const MatchOptions& options = {},
    MatchStatistics* statistics = nullptr);

// The correlation primitive on its own (for tests and diagnostics): the best zero-mean NCC
// position of `templ` (CV_8UC1 or CV_32FC1, odd square) in `image` with its centre within
// `radius_px` (Chebyshev) of `centre_px`; sub-pixel by a parabola per axis, then Lucas-Kanade
// (translation, with gain and offset) when options.lk_iterations > 0. nullopt when the
// window leaves the image, the score is below min_score or the peak is not unique.
struct CorrelationPeak {
  Eigen::Vector2d px = Eigen::Vector2d::Zero();
  double score = 0;
  double second_score = -1;
};
std::optional<CorrelationPeak> correlate(const cv::Mat& image, const cv::Mat& templ,
                                         const Eigen::Vector2d& centre_px, int radius_px,
                                         const MatchOptions& options = {});

}  // namespace adit::tracking
