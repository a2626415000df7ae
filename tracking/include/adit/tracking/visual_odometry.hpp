// Stereo visual odometry with view-bank data association (002_520b8a1c6b683a35.txt, Sect. IV):
// one or more calibrated stereo rigs on one rigid body B (a mine vehicle: S = V in the dataset)
// are tracked frame by frame from their images alone.
//
// Per frame set (one raw stereo pair per rig, same trigger):
//   1. rectify, compute disparity (stereo_depth.hpp), keep the measured pixels;
//   2. predict the body pose from the motion model (constant velocity, with its uncertainty);
//   3. pick the reference view through the map (TrackingMap): the views recorded in the surface
//      voxels the predicted pose should see, and among them the one with the closest pose (002
//      Sect. IV-A); the current reference is kept while its RANSAC inlier ratio stays at or above
//      `reference_min_inlier_ratio` (0.7, 002 Sect. V), so frames register to the oldest view
//      that still overlaps enough and error does not accumulate frame by frame;
//   4. match the reference keyframe's features in the new images by 2-D correlation in search
//      windows sized from the propagated pose uncertainty (features.hpp);
//   5. RANSAC absolute orientation over 3-point subsets of the 3-D correspondences (both frames'
//      stereo depth, all rigs together in B), refinement on all inliers, covariance C_d (Eq. 5),
//      accumulated through the chain of reference poses (Eq. 6-7);
//   6. hand the frame to the map: depth of every rig with its view id, weighted by its stereo
//      noise, and a keyframe (pose, covariance, the features later frames match against).
//
// Frames: W world, B body (the rig mount; the vehicle frame V of the simulator), L a rig's left
// camera, Cr its rectified left camera (depth images and feature points live in Cr).
// Thread safety: a VisualOdometry is used by one thread; it calls its TrackingMap from that
// thread only. Internally it may use TBB (the rigs' disparities are computed in parallel).
#pragma once

#include <Eigen/Geometry>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/mesher.hpp"
#include "adit/mapping/status.hpp"
#include "adit/mapping/types.hpp"
#include "adit/mapping/view_bank.hpp"
#include "adit/tracking/absolute_orientation.hpp"
#include "adit/tracking/camera.hpp"
#include "adit/tracking/features.hpp"
#include "adit/tracking/stereo_depth.hpp"

namespace adit::tracking {

// One rig of the body: its calibration and where its left camera sits in B.
struct BodyRig {
  StereoRig rig;
  Eigen::Isometry3d T_B_L = Eigen::Isometry3d::Identity();
};

// One raw (distorted, unrectified) stereo pair per rig, in the order of
// VisualOdometryConfig::rigs, all from one trigger. 8-bit images (CV_8UC1); 16-bit frames are
// scaled down by the caller.
struct StereoFrameSet {
  std::int64_t stamp_ns = 0;
  std::vector<cv::Mat> left;
  std::vector<cv::Mat> right;
};

// What the map receives for one rig of a tracked frame: a depth image in the rectified left
// camera Cr with its pinhole intrinsics and pose.
struct RigDepth {
  std::size_t rig = 0;
  cv::Mat depth_m;  // CV_32FC1, NaN = no measurement
  mapping::PinholeIntrinsics intrinsics;
  Eigen::Isometry3d T_W_Cr = Eigen::Isometry3d::Identity();
  // Stereo noise model of this rig (for the mapping library's kStereoNoise weight).
  double focal_px = 0, baseline_m = 0, sigma_disparity_px = 0;
  // The far band's full-resolution depth (VisualOdometryConfig::full_resolution_far_depth_m),
  // same camera, pixels disjoint from depth_m's, with its own (smaller) disparity noise; empty
  // when off.
  cv::Mat depth_full_resolution_m;
  double sigma_disparity_full_resolution_px = 0;
};

enum class TrackingState {
  kInitialised,  // first frame: the pose is the configured start pose
  kTracked,      // registered to a reference view
  kLost,         // not enough inliers: pose from the motion model only, not fused; the
                 // frame's features stay in memory as the next frame's reference of last
                 // resort (after the map's views), so tracking can come back
};
const char* trackingStateName(TrackingState state);

struct TrackedFrame {
  std::int64_t stamp_ns = 0;
  TrackingState state = TrackingState::kInitialised;
  mapping::ViewId view = mapping::kNoView;       // this frame's view id (0 when kLost)
  mapping::ViewId reference = mapping::kNoView;  // the view it was registered to (0: the
                                                 // previous, lost frame)
  bool reference_switched = false;               // a new reference view was chosen this frame
  Eigen::Isometry3d T_W_B = Eigen::Isometry3d::Identity();
  PoseCovariance6d covariance = PoseCovariance6d::Zero();  // accumulated, absoluteOrientation
                                                           // convention, in W
  std::size_t features_matched = 0;  // correlation matches with depth in both frames
  std::size_t inliers = 0;           // RANSAC inliers among them
  double inlier_ratio = 0;
  // Diagnostics of the accepted registration (additions): features detected in this frame
  // (all rigs), reference features predicted inside a new image, those that passed the
  // correlation tests, and the mean search-window radius.
  std::size_t features_detected = 0;
  std::size_t features_predicted = 0;
  std::size_t features_correlated = 0;
  double mean_search_window_px = 0;
  // RANSAC inliers per rig of the new frame (index = rig; empty when nothing was registered).
  std::vector<std::size_t> inliers_per_rig;
  // Covariance diagnostics (additions): the accepted registration's a priori covariance C_Br_B
  // (002 Eq. (5), absoluteOrientation convention, in the reference's body frame Br; kTracked
  // only, else zero) and its a posteriori variance factor sigma_0^2 (1 when not estimated, 0
  // when not tracked; the link enters the reported chain as sigma_0^2 C_Br_B, see
  // VisualOdometryConfig::a_posteriori_variance); the reported chain covariance of Eq. (7)
  // without the calibration scale term (covariance = chain_covariance + s^2 dp dp^T) and the
  // scale term's relative 1-sigma s; and the a priori chain (over the links' C_Br_B, what the
  // search windows use; the reported covariance before a_posteriori_variance).
  PoseCovariance6d link_covariance = PoseCovariance6d::Zero();
  double variance_factor = 0;
  PoseCovariance6d chain_covariance = PoseCovariance6d::Zero();
  double scale_sigma = 0;
  PoseCovariance6d a_priori_chain_covariance = PoseCovariance6d::Zero();
  std::vector<RigDepth> depth;  // one per rig (empty when kLost)
  // The keyframe the map should store under `view` (payload = features, see features.hpp).
  std::optional<mapping::Keyframe> keyframe;
};

// Drift statistics of a run, updated with every frame (issue 5, method 7).
struct DriftStatistics {
  std::size_t frames = 0, tracked = 0, lost = 0;
  double distance_m = 0;         // path length of the estimated trajectory
  double sigma_position_m = 0;   // sqrt(trace) of the accumulated translation covariance
  double sigma_heading_deg = 0;  // 1-sigma of the rotation about the world up axis
  std::size_t reference_switches = 0;
  double last_inlier_ratio = 0;
  double mean_inlier_ratio = 0;  // over tracked frames
  // With ground truth (setGroundTruth / control points): the current position error and it as
  // a percentage of distance travelled. Never used by the tracker, only for scoring.
  std::optional<double> position_error_m;
  std::optional<double> error_pct_of_distance;
  // Online disparity-offset self-calibration (VisualOdometryConfig::estimate_disparity_offset;
  // empty when off), per rig: the estimate of delta_r (Z = f b / (d + doffs + delta_r), px),
  // its 1-sigma (the prior's until registrations inform it), the offset applied to the depth
  // (registration and fusion) and the registrations that went into the estimate.
  std::vector<double> disparity_offset_px;
  std::vector<double> disparity_offset_sigma_px;
  std::vector<double> disparity_offset_applied_px;
  std::size_t disparity_offset_observations = 0;
};

// What the tracker needs from the map it builds: the view-bank query, the keyframes, and
// somewhere to put tracked frames. LocalTrackingMap implements it over a TsdfVolume and a
// KeyframeStore; the server implements it over a map of its MapService (through the WAL).
class TrackingMap {
 public:
  virtual ~TrackingMap() = default;
  virtual StatusOr<std::vector<mapping::ViewVotes>> visibleViews(
      const mapping::VisibleViewsQuery& query) = 0;
  virtual std::optional<mapping::Keyframe> keyframe(mapping::ViewId id) = 0;
  // Fuses the frame's depth (with its view id) and stores its keyframe. Called for
  // kInitialised and kTracked frames.
  virtual Status fuse(const TrackedFrame& frame) = 0;
};

// A TrackingMap over a volume and a keyframe store the caller owns (both must outlive it).
class LocalTrackingMap : public TrackingMap {
 public:
  LocalTrackingMap(mapping::TsdfVolume* volume, mapping::KeyframeStore* keyframes,
                   double max_depth_m = 10.0);
  StatusOr<std::vector<mapping::ViewVotes>> visibleViews(
      const mapping::VisibleViewsQuery& query) override;
  std::optional<mapping::Keyframe> keyframe(mapping::ViewId id) override;
  Status fuse(const TrackedFrame& frame) override;

 private:
  mapping::TsdfVolume* volume_;
  mapping::KeyframeStore* keyframes_;
  double max_depth_m_;
};

// Reference-view choice (002 Sect. IV-A): the views recorded in the surface voxels that the
// predicted rectified cameras should see (one query per rig, votes summed over the rigs), those
// with at least min_votes voxels, and among them the keyframe whose pose (T_W_B, see
// TrackedFrame::keyframe) is closest to the predicted body pose (mapping::poseDistance).
struct ReferenceSelectionOptions {
  std::size_t min_votes = 20;
  double rotation_weight_m_per_rad = 0.5;
};

// The reference view for a frame predicted at T_W_B_predicted; `queries` holds one query per
// rig (its predicted rectified camera). Views in `exclude` are skipped, and so are views the
// map has no keyframe for. nullopt when no view qualifies. Errors: those of the map's query.
StatusOr<std::optional<mapping::ViewId>> selectReferenceView(
    TrackingMap& map, const std::vector<mapping::VisibleViewsQuery>& queries,
    const Eigen::Isometry3d& T_W_B_predicted, const ReferenceSelectionOptions& options = {},
    const std::vector<mapping::ViewId>& exclude = {});

// Maximum-likelihood refinement of an absolute-orientation pose (a_i ~ T_A_B b_i) for
// anisotropic point noise: Gauss-Newton on sum_i r_i^T (C_a,i + R C_b,i R^T)^-1 r_i over the
// inliers, then a chi-square re-test of every point (threshold, 3 dof) and again, at most
// `rounds` times. covariance = H^-1 with H = sum_i M_i^T C_y,i^-1 M_i, which is 002 Eq. (5),
// C_d = M+ C_y M+^T, with the weighted pseudo-inverse M+ = H^-1 M^T C_y^-1 (absoluteOrientation
// convention). Stereo points are far more uncertain in depth than across, so this weights
// each point's components as its noise deserves where Horn's method (002 [13]) weighs all
// alike. `inliers` empty = all. Errors name "points_b", "cov_a", "cov_b", "inliers", "T_init".
struct PoseRefinement {
  Eigen::Isometry3d T_A_B = Eigen::Isometry3d::Identity();
  PoseCovariance6d covariance = PoseCovariance6d::Zero();
  std::vector<bool> inliers;
  std::size_t num_inliers = 0;
  // sum_i r_i^T C_y,i^-1 r_i over the final inliers at T_A_B (chi-square with 3 n - 6 dof when
  // the point covariances are right, before the gate truncates it).
  double residual_chi2 = 0;
};
StatusOr<PoseRefinement> refinePoseMahalanobis(
    const PointList3d& points_a, const PointList3d& points_b, const PointCovList3d& cov_a,
    const PointCovList3d& cov_b, const Eigen::Isometry3d& T_init, std::vector<bool> inliers = {},
    double mahalanobis_threshold_sq = 7.815, int rounds = 3);

// ----- Disparity-offset self-calibration (VisualOdometryConfig::estimate_disparity_offset) --

// A rig point p_B (body frame; the rig's rectified left camera at T_B_Cr, f b = fb_px_m)
// computed with offset 0 recomputed for offset delta_px: Z' = f b / (f b / Z + delta), i.e.
// p_Cr' = p_Cr / (1 + delta z / (f b)); the covariance scales by the square of that factor.
void applyDisparityOffset(const Eigen::Isometry3d& T_B_Cr, double fb_px_m, double delta_px,
                          Eigen::Vector3d* p_B, Eigen::Matrix3d* cov_B);

// What one registration a_i ~ T_A_B b_i says about the rigs' offsets: the Gauss-Newton system
// of sum_i r_i^T C_y,i^-1 r_i in (pose, offsets), evaluated at T_A_B and at the offsets the
// points were computed with, with the pose marginalised by the Schur complement. `rig_a` /
// `rig_b`: the rig of each point (index into T_B_Cr / fb_px_m); `inliers` empty = all.
// information = H_dd - H_dx H_xx^-1 H_xd, gradient = g_d - H_dx H_xx^-1 g_x (so the offsets'
// Gauss-Newton step from the linearisation point is -information^-1 gradient). Errors name the
// inconsistent input ("rig_a", "T_B_Cr", ...).
struct DisparityOffsetObservation {
  Eigen::MatrixXd information;
  Eigen::VectorXd gradient;
};
StatusOr<DisparityOffsetObservation> disparityOffsetObservation(
    const PointList3d& points_a, const PointList3d& points_b, const PointCovList3d& cov_a,
    const PointCovList3d& cov_b, const std::vector<std::uint32_t>& rig_a,
    const std::vector<std::uint32_t>& rig_b, const std::vector<Eigen::Isometry3d>& T_B_Cr,
    const std::vector<double>& fb_px_m, const Eigen::Isometry3d& T_A_B,
    const std::vector<bool>& inliers = {});

// Information filter over the rigs' offsets: prior N(0, diag(prior_sigma_px^2)); each
// observation adds its information and its information-weighted value (linearised at the
// offsets its points were computed with: information x linearisation - gradient). An
// observation with the same key as the pending one replaces it (registrations to one
// reference share that reference's point errors, so only the latest, the longest baseline,
// counts); a new key commits the pending one. Not thread-safe.
class DisparityOffsetFilter {
 public:
  explicit DisparityOffsetFilter(const std::vector<double>& prior_sigma_px = {});
  void observe(std::uint64_t key, const DisparityOffsetObservation& observation,
               const Eigen::VectorXd& linearisation_px);
  Eigen::VectorXd estimate() const;
  Eigen::MatrixXd covariance() const;
  std::size_t observations() const { return committed_ + (have_pending_ ? 1 : 0); }
  std::size_t rigs() const { return static_cast<std::size_t>(information_.rows()); }

 private:
  Eigen::MatrixXd information_;
  Eigen::VectorXd eta_;
  bool have_pending_ = false;
  std::uint64_t pending_key_ = 0;
  Eigen::MatrixXd pending_information_;
  Eigen::VectorXd pending_eta_;
  std::size_t committed_ = 0;
};

// One rig's depth of a tracked frame into a volume, as LocalTrackingMap::fuse does it: the
// frame's view id, depths up to max_depth_m, weighted by the rig's stereo depth noise (002
// Sect. III); depth_full_resolution_m, when present, the same way with its own noise. T_W_Cr, when
// given, replaces depth.T_W_Cr (e.g. the true pose, for scoring). kInvalidArgument naming "depth_m"
// unless it is a continuous CV_32FC1 image (an empty one fuses nothing); the errors of
// mapping::integrateDepth.
Status fuseRigDepth(mapping::TsdfVolume& volume, const RigDepth& depth, mapping::ViewId view,
                    double max_depth_m, const Eigen::Isometry3d* T_W_Cr = nullptr);

// The meshing that goes with this fusion (VisualOdometryConfig::map_max_sigma_m): a cube is
// meshed only where each corner's accumulated kStereoNoise weight, sum_i (sigma_ref /
// sigma_z,i)^2 (fuseRigDepth, mapping::WeightModel), is at least (sigma_ref / max_sigma_m)^2,
// i.e. where the inverse-variance average of the depths fused there has a 1-sigma of at most
// max_sigma_m if their errors are independent. The gate acts on the fused estimate, not on a
// single measurement: a surface seen once from 8 m (sigma_z about 12 cm at half resolution) is
// not shown, the same surface seen from 8 m by 40 frames, or once from 2 m, is. kInvalidArgument
// naming "max_sigma_m" unless positive and finite.
StatusOr<mapping::MesherConfig> fusedMapMesherConfig(double max_sigma_m);

struct VisualOdometryConfig {
  std::vector<BodyRig> rigs;  // at least one; estimated jointly as one rigid body
  std::string run = "run";    // recorded in keyframes
  std::string sensor = "vehicle";
  mapping::ViewId first_view_id = 1;  // views are numbered consecutively from here
  Eigen::Isometry3d T_W_B_start = Eigen::Isometry3d::Identity();  // the survey's origin
  // Dense disparity at half resolution by default (stereo.downsample = 2): about 4x faster,
  // and the pose rests on the features' full-resolution disparities (refineDisparityAt) anyway.
  // Edgar, 0.4 m/s, 100 frame sets: drift 0.74 % at 1.4-2.0 frame sets/s, against 0.46 % at
  // 0.42 frame sets/s at full resolution (bench/README.md, tunnel_drift).
  StereoMatchingOptions stereo = [] {
    StereoMatchingOptions o;
    o.downsample = 2;
    return o;
  }();
  StereoNoise noise;
  double max_depth_m = 10.0;  // features and fused depth beyond are dropped
  // The horopter of 001_5f9b9d9eea81568f.txt, per rig from its geometry: disparities
  // [f b / max_depth_m - 1, f b / min_depth_m] are searched, replacing
  // stereo.min/max_disparity_px (which stay in force when horopter_from_depth_range is false).
  // A fixed 128-disparity range sees nothing nearer than f b / 127: 2.1 m for the simulator's
  // 0.3 m rigs at 640 px and 4.2 m at 1280 px, most of a 3-5 m mine drive's walls.
  bool horopter_from_depth_range = true;
  double min_depth_m = 0.8;
  // Depth is fused into the map only where its 1-sigma, z^2 s_d / (f b) with s_d the dense
  // map's disparity noise (noise.sigma_disparity_px x stereo.downsample), is at most this. 002
  // (Sect. III) weights measurements by their noise and does not gate them; so does the default
  // here: 0.5 m lies beyond max_depth_m for the Edgar rigs (f 873 px, b 0.3 m at 640 px: 16 m),
  // and what a single far measurement scatters is kept out of the map's surface by
  // map_max_sigma_m instead, a gate on the fused estimate. Measured (bench/README.md,
  // tunnel_drift, the full 50 m run at 0.4 m/s): the former 0.05 m gate (z <= 5.1 m) kept 0.605
  // of the seen surface within 5 cm at 3.0 cm RMS; no gate and map_max_sigma_m 0.0141 keep 0.650
  // at 2.7 cm. The drift is unchanged (the view-bank query counts only surface voxels of
  // weight >= reference_query_min_weight, which single far measurements do not reach).
  double max_fused_sigma_m = 0.5;
  // The map's surface is meshed only where the inverse-variance average of the fused depths
  // has a 1-sigma of at most this (fusedMapMesherConfig: mesher min_weight (0.01 / 0.0141)^2 =
  // 0.5): beyond 002, which meshes every voxel's points. Surfaces seen only from far, or by few
  // frames, stay out until enough of them agree. Larger values trade RMS for completion (the
  // same run: 0.02 -> 0.70 at 3.1 cm, 0.0316 -> 0.75 at 3.8 cm; bench/README.md, tunnel_drift).
  double map_max_sigma_m = 0.0141;
  // With stereo.downsample > 1: the pixels whose dense depth is at least this far are
  // re-matched at full resolution over the far end of the horopter only
  // (computeFarBandDisparity; the band [f b / max_depth_m - 1, f b / this] px) and, where the two
  // agree, fused with the full-resolution disparity noise (noise.sigma_disparity_px instead of
  // downsample times it: 4x the kStereoNoise weight), so far surfaces seen by fewer frames reach
  // map_max_sigma_m. The features and the pose keep the coarse map. 0 = off. Measured
  // (bench/README.md, tunnel_drift, 0.4 m/s, the first 100 frame sets, same tracking): 4 m
  // gives completion 0.313 -> 0.365 at map RMS 1.58 -> 1.59 cm for 30 % more tracker time;
  // 5 m 0.348 at 1.62 cm (+19 %); 7 m 0.319 at 1.59 cm (+8 %). Off by default: vo_speed has no
  // margin for the cost, and it is not yet measured on a full run.
  double full_resolution_far_depth_m = 0;
  double reference_min_inlier_ratio = 0.7;  // 002 Sect. V: switch the reference below this
  std::size_t min_inliers = 12;             // fewer: the frame is kLost
  RansacOptions ransac;
  // Motion model (constant velocity): the predicted relative pose's covariance grows by this
  // much per second (acceleration noise), per translation axis (m^2/s) and rotation axis
  // (rad^2/s); search windows shrink while motion is smooth. Defaults: 3.8 mm and 0.03 degree
  // (1-sigma) per step at 7 frames/s, a vehicle's smooth motion; an exponential average of the
  // model's observed innovations is added on top, so the windows widen after a jolt.
  double process_noise_translation_m2_per_s = 1e-4;
  double process_noise_rotation_rad2_per_s = 2e-6;

  // --- Additions to the lead's interface (all with defaults) ---
  FeatureOptions features;  // max_depth_m is taken from max_depth_m above
  MatchOptions matching;    // max_depth_m is taken from max_depth_m above
  ReferenceSelectionOptions reference_selection;
  // A reference is also given up when its inliers fall below this (few features left in view).
  std::size_t reference_min_inliers = 40;
  // A registration whose inlier ratio is below this is not accepted at all (002 Sect. V
  // assumes an inlier ratio above 50 %).
  double min_inlier_ratio = 0.5;
  // Surface voxels for the view-bank query need at least this weight (the kStereoNoise weight
  // of one measurement at a few metres is well below 1).
  float reference_query_min_weight = 0.05f;
  // Motion model at the start and after a lost frame: 1-sigma of the unknown step per axis.
  double unknown_motion_sigma_m = 0.15;
  double unknown_motion_sigma_rad = 0.05;
  // Refine the RANSAC pose by Gauss-Newton on the inliers' full 3x3 Mahalanobis residuals (the
  // maximum-likelihood pose for anisotropic stereo noise; 002 uses the unweighted Horn pose).
  bool mahalanobis_refinement = true;
  // 1-sigma of each rig's disparity offset error from calibration (the difference of the
  // errors of the two rectified principal points' columns; the simulator's default
  // calibration error, 0.3 px per principal point coordinate, gives sqrt(2) x 0.3 = 0.42 px).
  // It biases every depth of a rig alike (dZ / Z = offset / (d + doffs)), so it scales the
  // estimated translation: an error shared by all frames that 002 Eq. (5), with independent
  // point errors, leaves out. It is reported as a scale uncertainty s (from the inliers'
  // disparities, rigs weighted by their inlier shares, averaged over the run) applied to the
  // displacement since the start, TrackedFrame::covariance += s^2 dp dp^T (translation block);
  // the chain of Eq. (7) itself stays free of it so it is not counted once per link.
  double sigma_disparity_offset_px = 0.42;
  // 1-sigma of the calibration error of the rotation between a rig's two cameras about their
  // vertical axis: it shifts every disparity by f theta, so each rig's offset 1-sigma is
  // sqrt(sigma_disparity_offset_px^2 + (f sigma_stereo_yaw_rad)^2) (the simulator's 0.01 degree
  // per axis of T_L_R: 0.15 px at f = 880 px, 640x512; 0.42 -> 0.45 px). 0 = left out.
  double sigma_stereo_yaw_rad = 1.7453292519943295e-4;  // 0.01 degree
  // A posteriori covariance of each registration: its Eq. (5) covariance H^-1 times the
  // registration's variance factor sigma_0^2 (aPosterioriVarianceFactor: the inliers' squared
  // Mahalanobis residuals over 3 n - 6, corrected for the inlier gate). 002 Sect. IV-B takes
  // C_y as the sample covariance of the matched features' residuals; the stereo model
  // (noise.sigma_disparity_px 0.25, sigma_pixel_px 0.5) keeps C_y's anisotropic shape and the
  // residuals give its scale. On the Edgar runs sigma_0^2 is about 0.25 (the features'
  // refined disparities are better than the model's 0.25 px), so H^-1 alone made the chain 3x
  // too wide at the turn (bench/README.md, tunnel_drift). A lost frame's prediction enters the
  // reported chain with the velocity uncertainty of the a posteriori link (2 sigma_0^2 C_Br_B
  // instead of 2 C_Br_B; the innovation and process terms as they are). Only the REPORTED
  // covariance (TrackedFrame::covariance, keyframes, DriftStatistics) uses it: the search
  // windows, the motion model and re-anchoring keep the a priori chain, so the poses do not
  // change.
  bool a_posteriori_variance = true;
  // World up axis, for DriftStatistics::sigma_heading_deg (the simulator's W is z up).
  Eigen::Vector3d up_W = Eigen::Vector3d::UnitZ();
  // Re-anchoring to older views of the same place (beyond 002, which keeps a reference while
  // its inlier ratio is >= 0.7): once the predicted pose is farther than this from the current
  // reference (mapping::poseDistance with reference_selection.rotation_weight_m_per_rad), the
  // view bank's views within this distance of the predicted pose whose accumulated covariance
  // (002 Eq. (7)) is below reanchor_covariance_ratio x the reference's are candidates, and the
  // frame registers to the one with the smallest (an older view; kept only if the registration
  // is good, else the current reference goes on). Driving forward, the nearby views are younger
  // than the reference and this never fires; on a return leg (the Edgar runs reverse back past
  // their outbound views) the reference would otherwise recede while its features shrink,
  // one rig's inliers drop to none and the registration rests on 50-110 points of one wall
  // seen by the other, with an inlier ratio still above 0.9: those links put 0.05-0.25 m and
  // 0.5-1.4 degrees into the chain (bench tunnel_drift --trace, 0.4 m/s, frames 535-552).
  // Registered to the outbound views, the return leg inherits the outbound leg's error at that
  // place instead of adding its own. 0 = off.
  double reanchor_distance_m = 0.3;
  double reanchor_covariance_ratio = 0.9;
  // Online self-calibration of each rig's disparity offset delta_r (beyond 002, which takes
  // the calibration as given: its C_y has independent point errors only, so a bias shared by
  // all of a rig's depths is neither estimated nor in its covariance). A wrong offset scales
  // depth by 1 / (1 + delta z / (f b)): a depth-DEPENDENT scale, so a frame and its reference,
  // which see the same features at different depths, disagree in a way no rigid motion
  // explains, and the two rigidly joined rigs see different depths at once. Each accepted
  // registration's Mahalanobis system is augmented with the rigs' offsets (the points of both
  // frames depend on them), the pose is marginalised (Schur complement) and the offsets'
  // information is accumulated over registrations (DisparityOffsetFilter; one observation per
  // reference view, its latest registration, since registrations to one reference share its
  // points' errors). Prior: 0 with sigma_disparity_offset_px and sigma_stereo_yaw_rad above.
  // Once a rig's 1-sigma is at most disparity_offset_apply_sigma_px, its applied offset moves
  // towards the estimate by at most disparity_offset_max_step_px per frame set (never a jump)
  // and enters the depth of later frames (registration: the reference keyframe's stored raw
  // points and the new frame's, corrected alike; fusion into the map); the calibration scale
  // term of the reported covariance then uses the estimate's residual uncertainty,
  // sqrt(sigma^2 + (estimate - applied)^2), clamped to [disparity_offset_min_sigma_px, the
  // prior's], instead of the prior. Keyframe features stay raw
  // (the calibration's own depth), so every registration corrects both sides with one offset.
  // Measured (bench/README.md, tunnel_drift, 2026-12-13 evening): on the Edgar runs the
  // estimate is NOT the calibration error's offset (seed 1, 0.4 / 0.5 m/s: rig 0 -0.06 / -0.07
  // +- 0.03 px against -0.36, rig 1 +0.27 / +0.21 +- 0.03 against -0.04; with the true rigs
  // rig 1 still gets +0.18 +- 0.08 after 300 frame sets), so something in the matched points
  // that the offset model absorbs is not an offset, and the filter's sigma is an order of
  // magnitude too small. Applied, it moved drift at the turn 0.88 -> 0.81 % at 0.4 m/s but
  // 0.62 -> 0.78 % at 0.5 m/s (map RMS 2.68 -> 2.57 / 2.65 -> 2.53 cm). Hence off by default,
  // and the scale term's residual 1-sigma is floored at disparity_offset_min_sigma_px (the
  // largest estimate error measured there, 0.31 px), not shrunk to the filter's. The estimator
  // itself is right where the offset is the only error (tests/unit/tracking/
  // test_vo_disparity_offset.cpp: synthetic registrations and a rendered corridor).
  bool estimate_disparity_offset = false;
  double disparity_offset_apply_sigma_px = 0.1;
  double disparity_offset_max_step_px = 0.005;
  double disparity_offset_min_sigma_px = 0.31;

  // Names the bad field ("rigs[1].rig.left.fx_px", "reference_min_inlier_ratio", ...).
  Status validate() const;
};

// The matching options with the horopter of a rig whose depths lie in [min_depth_m,
// max_depth_m] (see VisualOdometryConfig::horopter_from_depth_range). kInvalidArgument naming
// "min_depth_m" or the matching field the range cannot satisfy.
StatusOr<StereoMatchingOptions> stereoOptionsForDepthRange(const StereoMatchingOptions& base,
                                                           const StereoGeometry& geometry,
                                                           double min_depth_m, double max_depth_m);

class VisualOdometry {
 public:
  static StatusOr<std::unique_ptr<VisualOdometry>> create(const VisualOdometryConfig& config,
                                                          TrackingMap* map);
  virtual ~VisualOdometry() = default;

  // Tracks one frame set and hands it to the map. Errors (kInvalidArgument) name the bad
  // input ("left[1]": wrong size or type, "stamp_ns": not increasing); the tracker's state is
  // unchanged by a rejected frame set. A frame that cannot be registered is not an error: it
  // comes back kLost.
  virtual StatusOr<TrackedFrame> process(const StereoFrameSet& frames) = 0;

  virtual const DriftStatistics& drift() const = 0;
  // Scoring only: the true body pose of the frame just processed, so drift() can report the
  // measured error (never read by the tracker itself).
  virtual void setGroundTruth(const Eigen::Isometry3d& T_W_B_true) = 0;
};

}  // namespace adit::tracking
