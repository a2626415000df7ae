// The tracker chain of 000_ffe26f2a8e264b69.txt: a line scanner carrying LEDs, tracked by stereo
// trackers placed one after another, each tracker k >= 2 carrying LEDs seen by tracker k - 1
// (issue 4, method 5 and 6).
//
//  - calibrateLedsWithBoard (Sect. 2.1.2, Eq. 1-3): a calibration board seen by the scanner and by
//    a tracker gives T_TS = T_TW T_SW^-1 (Eq. 2), and the LEDs triangulated by the tracker map
//    into the scanner frame (Eq. 3). Written in our frame names: T_S_T = T_S_W * T_T_W^-1, then
//    leds_S = T_S_T * leds_T (the paper's Eq. 3 writes T_TS where the map from T into S, its
//    inverse, is meant). Several board views are averaged.
//  - fitBody: a marker body's pose in a tracker frame from the tracker's LED observations. LEDs
//    are identified by the graph matching of Algorithm 1 (matchMarkerGraph) when no identities
//    are known, otherwise the known identities (carried by the LED tracks from frame to frame:
//    000 Sect. 2.2.2 combines KLT tracks and graph matching) are used and unknown observations are
//    identified by prediction from the pose (and, in TrackerChain, from the scanner's last poses
//    when the tracks carry too few identities: TrackerChainOptions::predict_max_gap_s). The pose
//    minimises sum r_i^T C_i^-1 r_i over the identified LEDs (C_i = the triangulation covariance
//    plus the body's calibration sigma): the closed-form Horn solution (absoluteOrientation) starts
//    Gauss-Newton steps, since a tracker's depth errors are far larger than its lateral ones and a
//    scalar weight cannot express that. Identified LEDs whose residual fails a chi-square gate are
//    dropped. The covariance is the first-order (M^T C^-1 M)^-1 (002_520b8a1c6b683a35.txt Eq. 5
//    with W = C^-1).
//  - TrackerChain: the links Gamma_{tau_k tau_k-1} (Eq. 4-5) from tracker k - 1's observations
//    of tracker k's LEDs, averaged per LED track over frames (the trackers stand still,
//    000 Sect. 3.2), the chain P_k = Gamma_{tau_2 tau_1} ... Gamma_{tau_k tau_k-1} (Eq. 6) with
//    composed covariances (002 Eq. 6-7); per time step the scanner pose in the working tracker
//    and in the first tracker's frame (Eq. 8); automatic hand-over (Sect. 2.2.2): tracker k + 1
//    becomes the working tracker once the scanner has emerged in its view (it identifies at
//    least handover_min_leds of the scanner's LEDs in handover_frames consecutive frames), or at
//    once when the working tracker loses the scanner and the next one sees it; the link to the
//    new working tracker is frozen then, so the poses stay on one chain; and the tracking error
//    E_t (Sect. 3.2): the mean |d_ij(t0) - d_ij(t)| over the edges of the scanner's marker graph
//    between the working tracker's triangulated LEDs at the reference time t0 (the first step at
//    which all the scanner's LEDs, or tracking_error_min_leds of them, are identified) and now,
//    as a running drift statistic.
//  - alignPoints (Eq. 9): scanner points into the first tracker's frame.
//
// Frames: T_k is tracker k's frame (its left camera), tracker 0 = the paper's tau_1 and the chain's
// reference frame; S the scanner's; B a marker body's. Trackers are 0-based here (k = 0 .. n-1).
// Units: metres, nanoseconds; covariances as in absolute_orientation.hpp (left perturbation,
// translation first). Thread safety: TrackerChain is stateful and not thread-safe.
#pragma once

#include <Eigen/Geometry>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <map>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/absolute_orientation.hpp"
#include "adit/tracking/led_tracking.hpp"
#include "adit/tracking/markers.hpp"

namespace adit::tracking {

// A rigid transform with its 6x6 covariance.
struct PoseEstimate {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  PoseCovariance6d cov = PoseCovariance6d::Zero();
};

// ----- LED calibration with a board (000, Sect. 2.1.2) -----

struct BoardLedView {
  Eigen::Isometry3d T_T_W = Eigen::Isometry3d::Identity();  // board (W) in the tracker
  Eigen::Isometry3d T_S_W = Eigen::Isometry3d::Identity();  // board (W) in the scanner
  std::vector<Eigen::Vector3d> leds_T;                      // the LEDs the tracker triangulated
};

// View 0 fixes the LEDs and their order; an LED of a later view joins the nearest LED of the
// running estimate within max_association_m (else it is ignored). Errors: "views" (empty, or
// view 0 without LEDs), "views[i].leds_T" (non-finite), "max_association_m".
StatusOr<std::vector<Eigen::Vector3d>> calibrateLedsWithBoard(
    const std::vector<BoardLedView>& views, double max_association_m = 0.01);

// ----- A marker body's pose in one tracker -----

struct BodyFitOptions {
  // Algorithm 1's threshold (1 mm) is the floor; the tolerance grows with the observed points'
  // noise: graph_sigma_factor * sqrt(2) * the largest point's sigma (sqrt of the largest
  // covariance eigenvalue), at most max_graph_tolerance_m.
  GraphMatchOptions graph;
  double graph_sigma_factor = 4.0;
  double max_graph_tolerance_m = 0.02;
  double gate_chi2 = 16.27;    // chi-square, 3 dof, 99.9 %
  double body_sigma_m = 5e-5;  // isotropic calibration sigma of the body's LED positions
  int min_leds = 4;
  int gauss_newton_iterations = 5;
  Status validate() const;  // names the bad field
};

struct BodyFit {
  PoseEstimate T_T_B;           // body points -> tracker frame
  std::vector<int> body_index;  // per observation: the body LED it is, or -1
  int used = 0;                 // identified LEDs in the final fit
  double rms_m = 0;             // of |p_T - T_T_B b| over them
  double max_chi2 = 0;          // largest r^T C^-1 r among them
  bool graph_matched = false;   // identities came from matchMarkerGraph this time
};

// `known_index`: per observation a body LED index or -1 (empty = none known). With fewer than
// min_leds usable known identities the LEDs are identified by graph matching. Errors:
// kInvalidArgument naming "body_B" (fewer than 3 LEDs), "known_index" (wrong size, index out of
// range or repeated), "options.*"; kNotFound (field "observed") when the body is not found or
// fewer than min_leds LEDs remain.
StatusOr<BodyFit> fitBody(const std::vector<LedObservation>& observed,
                          const std::vector<Eigen::Vector3d>& body_B,
                          const std::vector<int>& known_index, const BodyFitOptions& options = {});

// ----- The chain -----

struct TrackerChainOptions {
  BodyFitOptions fit;
  int handover_min_leds = 6;
  int handover_frames = 3;
  // A link is estimated from tracks of tracker k - 1 averaged over at least this many frames,
  // whose scatter is consistent with their covariance (trace of the sample covariance at most
  // stationary_factor times the trace of the mean covariance, plus (0.1 mm)^2).
  int link_min_frames = 10;
  // E_t's reference time t0 is the first step at which the working tracker identifies at least
  // this many of the scanner's LEDs (0 = all of them, as 000 Sect. 3.2 assumes); its edges are
  // the H edges among those.
  int tracking_error_min_leds = 0;
  double stationary_factor = 9.0;
  // Re-identification by prediction. When the live tracks of a tracker carry fewer than
  // fit.min_leds of the scanner's identities (tracks ended: LEDs merged into one blob for a few
  // frames, or hidden), the scanner's LEDs are predicted from its last pose in that tracker
  // (constant velocity from the two last poses) if that pose is at most predict_max_gap_s old,
  // and an unidentified observation takes the identity of the one predicted LED whose chi-square
  // distance (observation covariance plus predict_sigma_m^2 I for the motion since) is within
  // fit.gate_chi2 -- none when two are. Why not Algorithm 1 of 000 there: its threshold (1 mm)
  // and the body's distance gaps (1.5 mm in the simulator) are far below a far tracker's
  // triangulation noise (sigma_z = Z^2 sigma_d / (f b): about 20 mm at 14 m for a 5 MP tracker
  // with a 0.5 m baseline), so graph matching of a far body finds nothing or the wrong
  // identities, while the prediction is as good as the last pose. 0 s: off.
  double predict_max_gap_s = 1.0;
  double predict_sigma_m = 0.005;
  // Ambiguous stereo pairs resolved by the predicted pose (needs LedTrackingOptions::
  // report_candidates; off by default). LEDs on one rectified row that move in parallel have the
  // same trajectory descriptor, so LedStereoTracker cannot tell which left track pairs with which
  // right one (far away most of the scanner's LEDs do). Each such pairing triangulates to a
  // different point (a wrong pairing shifts the disparity by the pair's x difference); with the
  // scanner's pose predicted as above, a candidate pair is taken as the body LED it lands on when
  // it is within fit.gate_chi2 of exactly one unidentified predicted LED, and no other pairing of
  // its left or of its right track and no other candidate for that LED is.
  bool predict_candidates = false;
  // ... only while the tracker's LEDs identify fewer than this many of the scanner's (a fallback:
  // a candidate whose left blob is two LEDs on one ray in that view is a biased point, so a
  // tracker that sees the scanner well does better without them).
  int predict_candidates_below = 6;
  Status validate() const;  // names the bad field
};

struct TrackingErrorStats {
  bool has_reference = false;
  std::int64_t reference_stamp_ns = 0;
  int reference_edges = 0;  // H of 000 Sect. 3.2 at t0
  std::size_t samples = 0;  // steps at which E_t was computed
  double last_m = std::numeric_limits<double>::quiet_NaN();
  double mean_m = 0;
  double max_m = 0;
};

struct ScannerPoseEstimate {
  std::int64_t stamp_ns = 0;
  bool valid = false;  // false: the working tracker does not see enough of the scanner's LEDs
  std::size_t working_tracker = 0;
  bool handed_over = false;  // the working tracker changed at this step
  PoseEstimate T_T1_S;       // Eq. 8: the scanner in the first tracker's frame, through P_k
  PoseEstimate T_Tw_S;       // the scanner in the working tracker's frame
  int leds_used = 0;
  double rms_m = 0;
  // E_t at this step (NaN before the reference or with fewer than 2 common LEDs) and its edges.
  double tracking_error_m = std::numeric_limits<double>::quiet_NaN();
  int tracking_error_edges = 0;
  // At a hand-over step: |t(via the old tracker) - t(via the new one)| in the first frame.
  double handover_jump_m = std::numeric_limits<double>::quiet_NaN();
  std::vector<int> identified;  // per tracker: the scanner's LEDs it identified (0: none)
};

class TrackerChain {
 public:
  // scanner_leds_S: the scanner's marker body. tracker_leds_B[k - 1]: tracker k's LEDs in its
  // own frame, for k = 1 .. n - 1 (so n = tracker_leds_B.size() + 1 trackers). Errors name
  // "scanner_leds_S" / "tracker_leds_B[i]" (fewer than 3 or non-finite) and option fields.
  static StatusOr<TrackerChain> create(std::vector<Eigen::Vector3d> scanner_leds_S,
                                       std::vector<std::vector<Eigen::Vector3d>> tracker_leds_B,
                                       const TrackerChainOptions& options = {});

  std::size_t trackerCount() const { return links_.size() + 1; }

  // Tracker k - 1's LED frame towards link k (k = 1 .. n - 1): its tracks are accumulated, all
  // but those in `exclude_tracks` (left track ids, e.g. the scanner's). Errors: "k".
  Status addLinkObservation(std::size_t k, const LedFrame& frame,
                            const std::vector<std::uint64_t>& exclude_tracks = {});
  // Gamma of Eq. 4: T_{k-1}_k (tracker k in tracker k - 1) with covariance, from the accumulated
  // tracks (cached once frozen). Errors: "k"; kNotFound while tracker k's LEDs are not found.
  StatusOr<PoseEstimate> estimateLink(std::size_t k);
  // P_k = T_T1_Tk (Eq. 6) from the links' current estimates. Errors as estimateLink.
  StatusOr<PoseEstimate> trackerPose(std::size_t k);
  bool linkFrozen(std::size_t k) const {
    return k >= 1 && k <= links_.size() && links_[k - 1].frozen;
  }

  // One time step. frames[k]: tracker k's LED frame at stamp_ns, or nullptr; frames.size() must
  // be trackerCount(). Unfrozen links accumulate the frames of the tracker before them (with
  // the scanner's tracks excluded). Errors: "frames" (size), "stamp_ns" (not increasing).
  StatusOr<ScannerPoseEstimate> update(std::int64_t stamp_ns,
                                       const std::vector<const LedFrame*>& frames);

  std::size_t workingTracker() const { return working_; }
  const TrackingErrorStats& trackingError() const { return error_; }
  const std::vector<Eigen::Vector3d>& scannerLeds() const { return scanner_leds_S_; }

 private:
  struct TrackAccumulator {
    std::size_t n = 0;
    Eigen::Vector3d sum = Eigen::Vector3d::Zero();
    Eigen::Matrix3d sum_outer = Eigen::Matrix3d::Zero();
    Eigen::Matrix3d sum_cov = Eigen::Matrix3d::Zero();
  };
  struct Link {
    std::vector<Eigen::Vector3d> leds_B;
    std::map<std::uint64_t, TrackAccumulator> tracks;  // by tracker k-1's left track id
    std::map<std::uint64_t, int> identity;             // track id -> LED of tracker k
    bool frozen = false;
    bool have_estimate = false;
    PoseEstimate estimate;
  };
  TrackerChain() = default;
  // Fills `known` (and `seen`, per body LED) from the scanner's predicted pose in tracker k (see
  // TrackerChainOptions::predict_max_gap_s).
  void identifyByPrediction(std::size_t k, std::int64_t stamp_ns,
                            const std::vector<LedObservation>& leds, std::vector<int>& known,
                            std::vector<char>& seen) const;
  // The scanner's pose in tracker k predicted at stamp_ns (false: none recent enough).
  bool predictPose(std::size_t k, std::int64_t stamp_ns, Eigen::Isometry3d& T_T_S) const;
  // TrackerChainOptions::predict_candidates: appends the resolved candidates to leds / known.
  void resolveCandidates(std::size_t k, std::int64_t stamp_ns,
                         const std::vector<LedObservation>& candidates,
                         std::vector<LedObservation>& leds, std::vector<int>& known,
                         std::vector<char>& seen) const;

  std::vector<Eigen::Vector3d> scanner_leds_S_;
  std::vector<Link> links_;
  TrackerChainOptions options_;
  std::vector<std::map<std::uint64_t, int>> scanner_identity_;  // per tracker: track -> LED
  std::vector<int> emerged_frames_;                             // per tracker
  // Per tracker: the scanner's last two poses (for the re-identification by prediction).
  struct LastPose {
    int count = 0;  // poses held (0, 1 or 2)
    std::int64_t stamp_ns = 0, prev_stamp_ns = 0;
    Eigen::Isometry3d T_T_S = Eigen::Isometry3d::Identity();
    Eigen::Isometry3d prev_T_T_S = Eigen::Isometry3d::Identity();
  };
  std::vector<LastPose> last_pose_;
  std::size_t working_ = 0;
  bool have_stamp_ = false;
  std::int64_t last_stamp_ns_ = 0;
  TrackingErrorStats error_;
  std::vector<double> reference_d_;  // n_s x n_s reference distances (NaN = not seen at t0)
};

// Eq. 9: X^{tau_1} = P_k Gamma_{s tau_k} X^s.
std::vector<Eigen::Vector3d> alignPoints(const Eigen::Isometry3d& T_T1_S,
                                         const std::vector<Eigen::Vector3d>& points_S);

}  // namespace adit::tracking
