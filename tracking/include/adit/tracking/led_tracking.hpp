// LED markers seen by one stereo tracker: blobs per frame -> tracks over time -> trajectory
// descriptors -> left/right matching -> triangulated LEDs with covariance (issue 4, method 3).
//
// 000_ffe26f2a8e264b69.txt, Sect. 2.1.1: the tracker lenses are stopped down, so LEDs are
// featureless bright points and cannot be matched across the stereo pair by appearance. Each
// LED is tracked over time in each camera; in rectified images the same LED has the same row
// in both views at every instant, so the sequence of rectified y-coordinates over a time window,
// D(T) = (y(1), ..., y(T0)), is a descriptor that identifies an LED across the views even when
// several LEDs share a row at one instant. After matching, the LED is triangulated.
//
// Pipeline per stereo frame (LedStereoTracker::process):
//  1. detectBlobs (markers.hpp) on the raw images; the centres optionally refined by the
//     Gaussian-weighted centroid (gaussian_centroid_iterations), merged LEDs optionally split by
//     a k-PSF fit (deblend, see DeblendOptions; detectLedCentres), optionally told from single
//     LEDs by a chi-square test of each blob's one-PSF fit (DeblendOptions::chi2_test: merged
//     blobs that do not split cleanly are dropped), and rectified point by point
//     (rectifyPoints, laser_line.hpp) instead of remapping whole images.
//  2. Per camera, blobs are associated with tracks in rectified pixels. The paper uses KLT; the
//     detected centroids are already sub-pixel and an LED is a blob, not a texture patch, so we
//     associate the centroids directly: a track with a velocity claims the nearest blob within
//     gate_px of its constant-velocity prediction; the remaining tracks (new ones, or those that
//     accelerated) are associated by a common image shift voted among them (the LEDs of one body
//     move together, so a vote of all new tracks resolves jumps larger than the LED spacing,
//     which nearest-neighbour association gets wrong; skipped beyond 64 x 64 track-blob pairs,
//     where its quadratic cost would stall the frame); what is left is only taken when the
//     nearest blob is within gate_px. Unclaimed blobs start tracks; a track missing more than
//     max_missed_frames frames ends.
//  3. Left/right matching by descriptor distance: candidates are right tracks on the same
//     rectified row now (|y_l - y_r| <= row_tolerance_px) with a disparity in range; the cost is
//     the RMS of y_l - y_r over the frames of the last window_frames in which both tracks were
//     seen. A pair is accepted when it is the best for both tracks, its cost is at most
//     max_descriptor_rms_px, and every competing candidate of either track costs at least
//     ambiguity_gap_px more (LEDs that move in parallel on one row stay unmatched: no descriptor
//     can tell them apart). Accepted pairs are kept while both tracks live and stay consistent.
//     The rows are compared after removing the residual row offset of the two rectified views
//     (calibration error; estimated online from isolated pairs, and locally where it varies over
//     the image, see LedTrackingOptions).
//  4. Triangulation on the rectified geometry, Z = f b / d (StereoGeometry), rotated back into
//     the tracker frame T (the left camera's frame, as in the dataset format) by R1^T; the 3x3
//     covariance is first order from the two centroid sigmas (x_l, x_r independent, row from
//     their mean).
//
// Centroid sigma of a blob (used for the covariance): the Cramer-Rao bound of a Gaussian spot's
// centre, sigma_c = sqrt(8 pi) s^2 n / E (s = the blob's width sigma_px, n = the image noise in
// DN, E = the background-subtracted blob energy), floored at min_centroid_sigma_px (pixel
// response and rectification model errors the bound does not see).
//
// Units: rectified pixels for tracks and descriptors, metres in frame T, nanoseconds for stamps.
// Thread safety: LedStereoTracker is stateful and not thread-safe; use one per tracker.
#pragma once

#include <Eigen/Core>
#include <cstddef>
#include <cstdint>
#include <deque>
#include <opencv2/core/mat.hpp>
#include <utility>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/calibration.hpp"
#include "adit/tracking/camera.hpp"
#include "adit/tracking/markers.hpp"
#include "adit/tracking/stereo_depth.hpp"

namespace adit::tracking {

// LED deblending: a blob whose shape says "more than one LED" (elongated, or wider than the
// image's single LEDs) is fitted with k = 1 .. max_components pixel-integrated Gaussian PSFs
// (one shared width, per component energy and centre; Levenberg-Marquardt on the pixels of its
// connected component plus a margin, the background at the image median, saturated pixels left
// out) and split when k components explain it better than k - 1 by a BIC-like margin. Far away
// the LEDs of one body come within a few pixels of each other and their blobs merge at the
// detection threshold (two LEDs 4 px apart at 8 m from a 5 MP tracker are one elongated
// component, which detectBlobs rejects); their centres are still measurable from the shape.
struct DeblendOptions {
  bool enabled = false;
  int max_components = 3;
  // Blobs tried: elongation (detectBlobs' second-moment ratio) above min_elongation, or sigma_px
  // above sigma_factor times the median sigma_px of the image's round blobs. Others are left
  // alone (their centre stays the centroid's), so single LEDs are never touched.
  double min_elongation = 1.2;
  double sigma_factor = 1.3;
  int max_area_px = 400;  // larger components (reflections) are not fitted
  // Saturated blobs are not fitted by default: their profile's top is cut off and, close to the
  // tracker, the LED's disc image (several pixels wide) is not a Gaussian, so split centres of
  // near LEDs come out biased (longrange bench: E_t at 3 m 0.11 -> 0.22 mm with them split).
  bool split_saturated = false;
  // Also the centre of every unsplit, unsaturated blob from the one-PSF fit (maximum likelihood
  // for a Gaussian spot in white noise) instead of the centroid; needs enabled.
  bool psf_centroid = false;
  // k components replace k - 1 when the chi-square drops by more than min_delta_chi2 + 3 ln N
  // (N fitted pixels; BIC for the 3 parameters a component adds), the drop divided by the larger
  // model's reduced chi-square when that exceeds 1 (model and noise errors), every component
  // holds at least min_fraction of the blob's energy and every two are min_separation_px apart.
  double min_delta_chi2 = 25.0;
  double min_fraction = 0.1;
  double min_separation_px = 1.0;
  int iterations = 40;
  // --- The chi-square test per blob (off by default; needs enabled). Replaces the shape trigger
  // and the BIC-like margin above: every blob (saturated ones only with split_saturated, none
  // larger than max_area_px) is fitted with one PSF, and its chi-square, the sum over the fitted
  // pixels of r_i^2 / var_i, var_i = noise^2 + 1/12 (quantisation) + gain_dn * m_i +
  // (model_error * m_i)^2 (m_i the model's value), is compared with the chi-square quantile of
  // N - 4 degrees of freedom at the one-sided normal level chi2_z (Wilson-Hilferty). Within it:
  // one LED (its centre as without the test). Above it: more than one LED (or no LED's image),
  // and k = 2 .. max_components PSFs are fitted; the first k whose chi-square is within its own
  // bound (N - 1 - 3 k dof), whose components are valid as above (min_fraction, min_separation_px)
  // and every two of which are at least min_separation_sigmas of the fit's own sigma of their
  // separation apart, gives the components; else the blob is dropped (no centre: BlobDeblend::
  // unresolved). Why: the shape trigger misses two LEDs 0.7-1.2 px apart (elongation about 1.15),
  // whose one-PSF centre lies between them, and the flicker of a blob between "split" and
  // "single" from frame to frame left the temporal filter averaging the two (bench longrange,
  // 8 m: 0.77 -> 2.37 mm with the filter); the residual of the one-PSF fit tells a merged blob
  // from a single LED at the noise the sensor really has.
  bool chi2_test = false;
  // Read noise (1-sigma, DN) of the sensor, as its noise calibration (dark frames) gives it;
  // 0: the image's own estimate (BlobDetection::noise_dn, 1.4826 MAD: coarse on integer images,
  // 1.48 DN for a true 1 DN, which makes the test blind).
  double noise_dn = 0;
  double gain_dn = 0;      // shot noise: variance per DN of signal (DN per electron); 0: none
  double model_error = 0;  // PSF model error, 1-sigma, as a fraction of the model's value
  double chi2_z = 3.5;     // 2.3e-4 false merges per single LED
  double min_separation_sigmas = 5.0;
  Status validate() const;  // names the bad field
};

// One fitted PSF of deblendBlob.
struct PsfComponent {
  Eigen::Vector2d centre_px = Eigen::Vector2d::Zero();  // raw image pixels
  double energy_dn = 0;                                 // background-subtracted
  double centre_sigma_px = 0;  // from the fit's covariance (sqrt of the mean of the x, y variances)
};

struct BlobDeblend {
  std::vector<PsfComponent> components;  // the chosen model (size 1: not split)
  double psf_sigma_px = 0;               // the fitted Gaussian width of the chosen model
  std::vector<double> chi2;              // per k = 1, 2, ... tried (noise = detection.noise_dn)
  int pixels = 0;                        // N
  // Two components explain the blob better by the margin but lie closer than min_separation_px:
  // more than one LED whose centres cannot be told apart (components then holds the one-PSF fit;
  // detectLedCentres drops such blobs). With chi2_test: the one-PSF fit failed its test and no
  // split passed.
  bool unresolved = false;
  // chi2_test: the bound per k tried (parallel to chi2), and whether the one-PSF fit failed it.
  std::vector<double> chi2_bound;
  bool merged = false;
};

// Fits `blob` (from detectBlobs on `image` with `detection`'s background, noise and threshold) as
// in DeblendOptions. Errors: "image" (empty or unsupported type), option fields; kNotFound
// (field "blob") when its window holds fewer pixels than a one-component fit needs.
StatusOr<BlobDeblend> deblendBlob(const cv::Mat& image, const Blob& blob,
                                  const BlobDetection& detection, const DeblendOptions& options);

// Temporal filtering of the triangulated LEDs (off by default; TemporalFilterOptions::enabled).
// 000_ffe26f2a8e264b69.txt (Sect. 2.1) triangulates every frame on its own. Far from a tracker
// that leaves the per-frame centroid noise in every point: at 8 m from a 5 MP tracker with a
// 0.5 m baseline 0.02 px of disparity (near the centroids' Cramer-Rao bound) is 0.9 mm of depth
// per LED, and it dominates the tracking error E_t there (bench longrange). The LEDs ride on a
// hand-held body whose motion is smooth over seconds (15 frames/s), so each matched pair's
// triangulated point is the value at the newest frame of a causal polynomial fit over its last
// window_frames points (degree 2: constant acceleration), weighted by the points' covariances;
// its covariance is the fit's.
//
// Why the triangulated point and not the two image centres on their own: the rectified centres
// are the point's homogeneous coordinates divided by its depth (x = f X / Z), and 1/Z is far
// from a low-order polynomial over a window of seconds when the body moves along the line of
// sight (at 8 m and 0.55 m/s the disparity's third derivative is about 0.9 px/s^3: a quadratic
// over 2 s misses the newest disparity by about 0.06 px, three times the noise it removes),
// while (X, Y, Z) moves as the hand does. A lag of the whole body (translation, rotation) does
// not change the distances between its LEDs to first order, which E_t and the pose fit see.
//
// Jumps: once the fit holds degree + 2 points, a point whose chi-square distance to the fit's
// prediction (its covariance plus the
// prediction's, both scaled by the window's own reduced chi-square once min_scale_frames are in
// it: the stated centroid sigmas are floored at min_centroid_sigma_px, several times the real
// noise far away) exceeds gate_chi2 restarts the fit from that point (a merge, a wrong pair, a
// centre that jumped); so does a new partner (a new pair starts from the common samples the two
// tracks still hold), and a window whose points scatter about their fit more than their
// covariances allow (reduced chi-square above max_reduced_chi2: two LEDs sharing a track, a
// centre drifting with a merge; the stated sigmas are floored, so one LED on a smooth path stays
// far below 1): that frame's point is output alone. The fit's covariance is not inflated by the
// scatter: a biased point with a large covariance would pass the chain's gates. A centre that
// turns from a single blob's into a split blob's (DeblendOptions) or back does not restart the
// fit: far away blobs flicker between the two from frame to frame, and restarting at every
// change left nothing to filter (bench longrange, 14 m: 0.84 -> 0.81 mm; kept: 0.51 mm); fitting
// the two states apart was worse too (0.76 mm).
struct TemporalFilterOptions {
  bool enabled = false;
  int window_frames = 30;   // 2 s at 15 frames/s
  int degree = 2;           // 0 .. 3; fewer points than degree + 1: the degree they allow
  double gate_chi2 = 25.0;  // chi-square, 3 dof: 1.5e-5 false restarts per point
  int min_scale_frames = 8;
  double min_scale = 0.01;  // lower bound of the reduced chi-square that scales the gate
  double max_reduced_chi2 = 4.0;
  // Restart the fit when the pair's state changes between "both centres from single blobs" and
  // "a centre from a split blob" (off; tried with DeblendOptions::chi2_test, which drops the
  // merged blobs that flickered between a biased one-PSF centre and a split, so that a dropped
  // blob is a gap to the filter: a track missing a frame adds no point). Not kept on: with the
  // test the single and split centres are both unbiased, and restarting at each change leaves
  // less to filter (bench longrange, first 250 steps: E_t at 4 m 0.25 -> 0.51 mm, 8 m 0.67 ->
  // 0.77 mm, mean 0.30 -> 0.32 mm).
  bool restart_on_split_change = false;
  Status validate() const;  // names the bad field
};

struct LedTrackingOptions {
  // Blob detection; elongation limited harder than detectBlobs' default, since two LEDs merged
  // into one blob (far away, or seen edge-on) give a point between them that fits no LED.
  BlobOptions blobs = [] {
    BlobOptions b;
    b.max_elongation = 1.6;
    return b;
  }();
  // Blob centres refined by the Gaussian-weighted centroid iterated this many times (see
  // gaussianWeightedCentroid in led_tracking.cpp: near the Cramer-Rao bound where detectBlobs'
  // flat window centroid is dominated by the noise of its window); 0: detectBlobs' centre.
  // Off by default: it pays for faint, far LEDs (bench longrange: E_t at 8 m 3.46 -> 0.58 mm)
  // but costs bright, near ones (bench ballbar, trackers at 1.2-3.2 m: field calibration rms
  // 0.012 -> 0.016 px, the chain's rotation error max 0.016 -> 0.035 deg, centre distance max
  // 0.18 -> 0.23 mm); a per-blob switch on the blob's signal was tried (Cramer-Rao sigma >= 0.002
  // px) and did not separate the two. Turn it on where the LEDs are several metres away.
  int gaussian_centroid_iterations = 0;
  // Merged LEDs split into their components (off by default; see DeblendOptions). When on,
  // detectBlobs runs without its elongation limit and a blob more elongated than
  // blobs.max_elongation is kept only if it splits.
  DeblendOptions deblend;
  // Matched pairs' points filtered over time (off by default; see TemporalFilterOptions).
  TemporalFilterOptions temporal;
  // --- Tracks (per camera, rectified pixels).
  // A track with a velocity claims the nearest blob within this of its prediction.
  double gate_px = 4.0;
  // Shift vote for the other tracks: hypotheses are blob - track displacements up to this long;
  // a track agrees with a hypothesis when a blob lies within shift_agreement_px of its
  // position + shift. A hypothesis needs min_shift_support agreeing tracks.
  double max_jump_px = 40.0;
  double shift_agreement_px = 1.5;
  int min_shift_support = 2;
  int max_missed_frames = 2;
  // --- Descriptors and matching.
  int window_frames = 10;  // T0 of 000, Sect. 2.1.1
  double row_tolerance_px = 1.0;
  double max_descriptor_rms_px = 0.25;
  double ambiguity_gap_px = 0.25;
  bool keep_matches = true;  // false: every pair is re-matched from its descriptor every frame
  bool report_candidates = false;  // fill LedFrame::candidates
  // Residual row offset y_l - y_r of the rectified views (calibration error). Bootstrapped from
  // the densest cluster of y_l - y_r over all candidate pairs within +-(max_row_offset_px +
  // row_tolerance_px) (at least row_offset_min_samples in it; the offset may exceed
  // row_tolerance_px), then followed as the running median over the last row_offset_samples
  // isolated pairs (a left and a right track that are each other's only row candidate), clamped
  // to +-max_row_offset_px; until it is known only isolated pairs are matched. 0 samples: no
  // estimation (offset 0).
  int row_offset_samples = 200;
  int row_offset_min_samples = 5;
  double max_row_offset_px = 2.0;
  // The residual row offset is not one number: a focal length, a principal point or a distortion
  // coefficient of one camera off by its calibration error shifts the right rows by an amount that
  // varies over the image (about 0.5 px more at the edge of a 5 MP view than at its centre with
  // the simulator's default errors, where the scanner sits 2 m from tracker 1), more than
  // max_descriptor_rms_px, so one global offset leaves the LEDs away from the centre unmatched.
  // Once the global offset is known, every left/right pair seen in a frame with y_l - y_r within
  // +-local_row_offset_range_px of it and a depth in range is kept (its left position and y_l -
  // y_r) for local_row_offset_frames frames; a left track's offset is the median of the densest
  // +-0.2 px cluster of the kept samples within local_row_offset_radius_frac x the image width of
  // it (the correct pairs of all LEDs nearby pile up there, each wrong pair spreads on its own),
  // when that cluster holds row_offset_min_samples and is kBootstrapDensity times denser than a
  // uniform spread; else the global offset. 0 radius: the global offset everywhere.
  double local_row_offset_radius_frac = 0.08;
  double local_row_offset_range_px = 1.0;
  int local_row_offset_frames = 60;
  // --- Triangulation.
  double min_depth_m = 0.2;
  double max_depth_m = 100.0;
  // Floor of the centroid sigma: covers what the Cramer-Rao bound does not see (calibration and
  // rectification model errors of a tenth of a pixel), so chi-square gates downstream are not
  // tripped by model error.
  double min_centroid_sigma_px = 0.1;
  Status validate() const;  // names the bad field
};

// One blob in rectified pixels with its centroid sigma (input of processBlobs).
struct RectifiedBlob {
  Eigen::Vector2d px = Eigen::Vector2d::Zero();
  double sigma_px = 0.05;
  bool split = false;  // a component of a deblended blob (its sigma from the fit)
};

struct LedObservation {
  Eigen::Vector3d p_T = Eigen::Vector3d::Zero();    // tracker frame (left camera), metres
  Eigen::Matrix3d cov_T = Eigen::Matrix3d::Zero();  // m^2
  std::uint64_t left_track = 0;                     // track ids (unique per camera and tracker)
  std::uint64_t right_track = 0;
  Eigen::Vector2d left_rect_px = Eigen::Vector2d::Zero();
  Eigen::Vector2d right_rect_px = Eigen::Vector2d::Zero();
  int descriptor_frames = 0;        // frames the accepted descriptor distance was computed over
  double descriptor_rms_px = 0;     // RMS of y_l - y_r over them
  std::uint64_t matched_since = 0;  // frame index at which the pair was accepted
  bool from_split = false;          // either centre came from a deblended blob
  // Points the temporal filter combined into p_T (0: filter off; 1: this frame's alone), and
  // with the filter on, this frame's own triangulation (the unfiltered p_T and cov_T).
  int filtered_frames = 0;
  Eigen::Vector3d raw_p_T = Eigen::Vector3d::Zero();
  Eigen::Matrix3d raw_cov_T = Eigen::Matrix3d::Zero();
};

struct LedFrame {
  std::int64_t stamp_ns = 0;
  std::uint64_t frame_index = 0;  // 0, 1, ... per process call
  std::vector<LedObservation> leds;
  std::size_t left_blobs = 0, right_blobs = 0;
  std::size_t left_tracks = 0, right_tracks = 0;  // live tracks after this frame
  std::size_t ambiguous = 0;       // left tracks with candidates none of which is unambiguous
  std::size_t rejected_depth = 0;  // accepted pairs whose depth was outside the range
  // Ambiguous pairs (with LedTrackingOptions::report_candidates): every left/right pair of
  // unmatched tracks seen now that is row-consistent and whose descriptor distance is within
  // max_descriptor_rms_px, triangulated; a track may be in several. Not LEDs: a caller that knows
  // where the LEDs should be (TrackerChain's predicted pose) can tell which pairing is right.
  std::vector<LedObservation> candidates;
  std::size_t split_blobs = 0;       // blobs (both images) split by deblending into ...
  std::size_t split_components = 0;  // ... this many components
  std::size_t filter_resets = 0;     // temporal filters restarted by their gate this frame
  // DeblendOptions (both images): blobs dropped as more than one LED that did not split, and with
  // chi2_test the blobs whose one-PSF fit failed the test (split or dropped).
  std::size_t dropped_blobs = 0, merged_blobs = 0;
};

// Step 1 of the pipeline on one raw image: detectBlobs, then per blob its centre (detectBlobs',
// or the Gaussian-weighted centroid) and centroid sigma, or, with options.deblend on, the
// components of a blob that splits (and no centre for an unresolved one). Raw (distorted) pixels.
// Errors: detectBlobs'.
struct LedCentre {
  Eigen::Vector2d px = Eigen::Vector2d::Zero();
  double sigma_px = 0;
  bool split = false;
};
struct LedCentres {
  std::vector<LedCentre> centres;
  std::size_t split_blobs = 0, split_components = 0;
  std::size_t unresolved_blobs = 0;  // dropped: BlobDeblend::unresolved
  // DeblendOptions::chi2_test: blobs fitted, and those whose one-PSF fit failed the test (split
  // or dropped).
  std::size_t tested_blobs = 0, merged_blobs = 0;
};
StatusOr<LedCentres> detectLedCentres(const cv::Mat& image, const LedTrackingOptions& options);

class LedStereoTracker {
 public:
  // Rectification computed with computeRectification(rig, alpha 0, zero disparity), or given
  // (e.g. the dataset's stored one). Errors: the rig's / rectification's validate() status,
  // option fields.
  static StatusOr<LedStereoTracker> create(const StereoRig& rig,
                                           const LedTrackingOptions& options = {});
  static StatusOr<LedStereoTracker> create(const StereoRig& rig,
                                           const StereoRectification& rectification,
                                           const LedTrackingOptions& options = {});

  // One stereo frame (raw images of the rig's size, CV_8UC1 or CV_16UC1). Stamps must increase.
  // Errors: "left" / "right" (detectBlobs), "stamp_ns" (not increasing).
  StatusOr<LedFrame> process(std::int64_t stamp_ns, const cv::Mat& left, const cv::Mat& right);
  // Steps 2-4 on blobs already detected and rectified (tests, other detectors). Errors:
  // "stamp_ns", "left_blobs[i]" / "right_blobs[i]" (non-finite or negative sigma).
  StatusOr<LedFrame> processBlobs(std::int64_t stamp_ns, const std::vector<RectifiedBlob>& left,
                                  const std::vector<RectifiedBlob>& right);

  // Forgets tracks and matches (not the frame counter).
  void reset();

  const StereoRig& rig() const { return rig_; }
  const StereoRectification& rectification() const { return rect_; }
  const StereoGeometry& geometry() const { return geometry_; }
  const LedTrackingOptions& options() const { return options_; }
  // The current estimate of the residual row offset y_l - y_r (rectified pixels).
  double rowOffsetPx() const { return row_offset_px_; }

  // Rectified pixel of a point in T in the left (right = false) or right rectified image.
  Eigen::Vector2d projectRectified(const Eigen::Vector3d& p_T, bool right) const;

  struct Sample {
    std::uint64_t frame = 0;
    Eigen::Vector2d px = Eigen::Vector2d::Zero();
    double sigma_px = 0;
    bool split = false;
  };
  struct Track {
    std::uint64_t id = 0;
    std::deque<Sample> samples;                             // oldest first, at most window_frames
    Eigen::Vector2d velocity_px = Eigen::Vector2d::Zero();  // per frame
    bool has_velocity = false;
    int missed = 0;
    std::uint64_t partner = 0;  // matched track of the other camera (0 = none)
    std::uint64_t matched_since = 0;
    // Temporal filter of the pair (left tracks only; TemporalFilterOptions): its points in T,
    // oldest first, the partner they belong to and the last fit's reduced chi-square.
    struct FilterSample {
      std::uint64_t frame = 0;
      Eigen::Vector3d p_T = Eigen::Vector3d::Zero();
      Eigen::Matrix3d cov_T = Eigen::Matrix3d::Identity();
      bool split = false;  // either centre from a split blob
    };
    std::deque<FilterSample> filter;
    std::uint64_t filter_partner = 0;
    double filter_scale = 1;
    bool seenAt(std::uint64_t frame) const {
      return !samples.empty() && samples.back().frame == frame;
    }
  };
  const std::vector<Track>& leftTracks() const { return left_; }
  const std::vector<Track>& rightTracks() const { return right_; }

 private:
  LedStereoTracker() = default;
  void associate(std::vector<Track>& tracks, const std::vector<RectifiedBlob>& blobs,
                 std::uint64_t frame, std::uint64_t& next_id);
  // RMS of y_l - y_r over the common frames of the window; frames = their count (0: none).
  double descriptorRms(const Track& l, const Track& r, int& frames) const;
  bool pairConsistent(const Track& l, const Track& r) const;
  // The row offset for left track l this frame (local estimate, else the global one).
  double offsetFor(const Track& l) const;
  void updateLocalOffsets(std::uint64_t frame);
  // TemporalFilterOptions: adds this frame's point of the pair (l, r) to l's filter and replaces
  // o's point and covariance by the filtered ones; returns true when the gate restarted it.
  bool filterPair(Track& l, const Track& r, std::uint64_t frame, LedObservation& o) const;

  StereoRig rig_;
  StereoRectification rect_;
  StereoGeometry geometry_;
  LedTrackingOptions options_;
  std::vector<Track> left_, right_;
  std::uint64_t next_left_id_ = 1, next_right_id_ = 1;
  std::uint64_t frame_ = 0;
  double row_offset_px_ = 0;
  bool row_offset_known_ = false;
  std::deque<double> row_offset_samples_;
  struct OffsetSample {
    Eigen::Vector2d left_px;
    double dy;
    std::uint64_t frame;
  };
  std::deque<OffsetSample> local_samples_;
  std::vector<std::pair<std::uint64_t, double>> local_offset_;  // left track id -> offset
  std::deque<double>
      bootstrap_samples_;  // y_l - y_r of every candidate pair until the offset is known
  bool have_stamp_ = false;
  std::int64_t last_stamp_ns_ = 0;
  std::size_t split_blobs_ = 0, split_components_ = 0;  // of the current process() call
  std::size_t dropped_blobs_ = 0, merged_blobs_ = 0;
};

// The triangulation of step 4 alone: rectified left/right pixels (same row up to noise) and
// their centroid sigmas -> point and covariance in T. Returns false when the disparity is not
// positive. Exposed for tests.
bool triangulateRectifiedLed(const StereoGeometry& g, const Eigen::Matrix3d& R1,
                             const Eigen::Vector2d& left_px, const Eigen::Vector2d& right_px,
                             double left_sigma_px, double right_sigma_px, Eigen::Vector3d& p_T,
                             Eigen::Matrix3d& cov_T);

// The temporal filter's fit (TemporalFilterOptions): the weighted least-squares polynomial of
// degree min(degree, samples - 1) through the points (weights: their inverse covariances),
// evaluated at `frame`. fit.p_T, fit.cov_T (the fit's, not scaled), fit.reduced_chi2 (chi-square
// of the points per degree of freedom; 1 when there is none). false: no sample, or a singular
// system. Exposed for tests.
struct LedTrajectoryFit {
  Eigen::Vector3d p_T = Eigen::Vector3d::Zero();
  Eigen::Matrix3d cov_T = Eigen::Matrix3d::Zero();
  double reduced_chi2 = 1;
  int dof = 0;
};
bool fitLedTrajectory(const std::deque<LedStereoTracker::Track::FilterSample>& samples,
                      std::uint64_t frame, int degree, LedTrajectoryFit& fit);

// Centroid sigma of a detected blob (see the header comment); floor applied.
double blobCentroidSigmaPx(const Blob& blob, double noise_dn, double floor_px);

}  // namespace adit::tracking
