// LED marker detection and identification (issue 4, methods 3 and 4).
//
//  - detectBlobs: bright LED blobs in a dark tracker image (000_ffe26f2a8e264b69.txt, Sect. 2.1.1:
//    stopped-down lenses make the scene dark and the LEDs the only bright spots). Threshold above
//    a robust background, 8-connected components, area/shape limits, sub-pixel
//    intensity-weighted centroid of the background-subtracted intensities.
//  - matchMarkerGraph: the graph matching of 000, Sect. 2.2, Algorithm 1: both marker sets as
//    complete graphs (pairwise distance matrices); observed vertex h and reference vertex i
//    agree when the distances of row h find equal distances (within sigma = 1 mm) in row i. The
//    paper puts a KD tree on each reference row; a row is a set of scalars, so a KD tree on it
//    reduces to a sorted array with binary search, which is what we use. Unlike the paper's
//    step 9 (sum of |differences|, which an occluded or spurious marker inflates) we count the
//    agreeing distances, and then verify: the accepted correspondence set must have every
//    pairwise distance within tolerance, so it stays correct with half the markers occluded
//    and with spurious points.
//  - DistanceLibrary: 004_eb51918cca1b8cdd.txt, Sect. 4.1: a reference marker map (many markers)
//    stored as the sorted list of all its pairwise distances with their marker pairs; an observed
//    subset is found by looking its distances up in the list and growing a consistent
//    correspondence set from each hit.
//
// Units: pixels (OpenCV convention, (0, 0) = centre of the top-left pixel), DN for intensities,
// metres for 3-D points. Thread safety: reentrant; DistanceLibrary is immutable after build.
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstddef>
#include <opencv2/core/mat.hpp>
#include <vector>

#include "adit/mapping/status.hpp"

namespace adit::tracking {

// ----- Blob detection -----

// Why a connected component above the threshold is not a blob. Checked in this order.
enum class BlobRejectReason : int {
  kTooSmall = 0,  // fewer than min_area_px pixels above the threshold (noise speckle, hot pixel)
  kTooLarge,      // more than max_area_px pixels (a reflection or a lit surface, not an LED)
  kAtBorder,      // touches the image border: the blob is cut and its centroid biased
  kElongated,     // sqrt(lambda_max / lambda_min) of the weighted second moments > max_elongation
                  // (two merged LEDs, a streak, a specular edge)
  kCount
};
const char* blobRejectReasonName(BlobRejectReason reason);

struct BlobOptions {
  // Threshold = background + max(min_above_background_dn, threshold_sigma * noise). Background
  // is the image median and noise 1.4826 * MAD of the image (LEDs cover few pixels, so both
  // ignore them), noise floored at the quantisation noise 1/sqrt(12) DN.
  double threshold_sigma = 8.0;
  double min_above_background_dn = 8.0;
  int min_area_px = 3;
  int max_area_px = 2500;
  double max_elongation = 2.5;
  // The centroid window: the component's bounding box grown by this many pixels, so the blob
  // tails below the threshold are included (a thresholded centroid is biased towards the
  // pixel grid). Pixels of other components are left out.
  int window_margin_px = 3;
  double saturation_level = 0;  // DN; 0 = full scale of the type (255 / 65535)
  Status validate() const;      // names the bad field
};

struct Blob {
  Eigen::Vector2d centre_px = Eigen::Vector2d::Zero();  // weighted centroid, background removed
  double sum_dn = 0;       // background-subtracted energy in the window
  double peak_dn = 0;      // raw peak
  int area_px = 0;         // pixels above the threshold
  bool saturated = false;  // some pixel at the saturation level: the centroid is still usable
                           // (symmetric clipping) but the energy is not
  double sigma_px = 0;     // sqrt of the mean of the two weighted second central moments
  double elongation = 1;   // sqrt(lambda_max / lambda_min) of those moments
};

struct BlobDetection {
  std::vector<Blob> blobs;  // in raster order of their first pixel
  std::array<std::size_t, static_cast<std::size_t>(BlobRejectReason::kCount)> rejected{};
  double background_dn = 0;
  double noise_dn = 0;
  double threshold_dn = 0;
  std::size_t rejectedCount(BlobRejectReason r) const {
    return rejected[static_cast<std::size_t>(r)];
  }
};

// CV_8UC1 or CV_16UC1. Errors: "image" (empty / unsupported type), option fields.
StatusOr<BlobDetection> detectBlobs(const cv::Mat& image, const BlobOptions& options = {});

// ----- Marker graph matching (000, Algorithm 1) -----

struct GraphMatchOptions {
  double tolerance_m = 1e-3;  // sigma of 000, Algorithm 1 ("set to 1 mm in our method")
  int min_matches = 3;        // fewer consistent correspondences than this is kNotFound
  Status validate() const;    // names the bad field
};

struct MarkerMatch {
  // Per observed point: the reference index, or -1 (occluded elsewhere / spurious point).
  std::vector<int> reference_index;
  int matched = 0;                  // correspondences in the verified set
  double max_distance_error_m = 0;  // worst |d_obs - d_ref| over the matched pairs
};

// Errors: "options.*", "observed_points" / "reference_points" (fewer than 3 or non-finite),
// kNotFound (field "observed_points") when no consistent set of min_matches exists.
StatusOr<MarkerMatch> matchMarkerGraph(const std::vector<Eigen::Vector3d>& observed_points,
                                       const std::vector<Eigen::Vector3d>& reference_points,
                                       const GraphMatchOptions& options = {});

// ----- Distance library (004, Sect. 4.1) -----

class DistanceLibrary {
 public:
  struct Entry {
    double distance_m = 0;
    int a = 0, b = 0;  // map marker indices, a < b
  };
  // Only distances <= max_distance_m are stored (004 keeps d_ij <= 300 mm, the working range of
  // the stereo head: no two observed markers are farther apart); 0 = all. Errors: "map_points"
  // (fewer than 3 or non-finite), "max_distance_m" (negative or non-finite).
  static StatusOr<DistanceLibrary> build(const std::vector<Eigen::Vector3d>& map_points,
                                         double max_distance_m = 0);

  // The observed markers' map indices. Same errors and result as matchMarkerGraph.
  StatusOr<MarkerMatch> locate(const std::vector<Eigen::Vector3d>& observed_points,
                               const GraphMatchOptions& options = {}) const;

  const std::vector<Entry>& entries() const { return entries_; }  // ascending distance
  const std::vector<Eigen::Vector3d>& mapPoints() const { return map_; }

 private:
  std::vector<Entry> entries_;
  std::vector<Eigen::Vector3d> map_;
};

}  // namespace adit::tracking
