// Posed laser lines from the scanner's raw stereo frames (issue 4: the output of the metrology
// half of the tracking core).
//
// Per stereo frame: the stripe centre per raw row in both images (extractLaserLine: DoG +
// parabola, 000_ffe26f2a8e264b69.txt Sect. 2.2.1, or the gray centroid of
// 004_eb51918cca1b8cdd.txt), paired on rectified rows and triangulated with the reprojection
// check of 003_7c45f54f13022bde.txt (triangulateStripe), then moved from the left camera frame L
// into the scanner frame S (T_S_L of the dataset's sensor description). The line's pose is the
// scanner pose the tracker chain gives for the same stamp, T_T1_S (Eq. 8 of 000); Eq. (9), the
// alignment of the line's points into the first tracker's frame, is left to the integrator
// (mapping::integratePoints takes points in S and T_W_S), so the points are stored once, in S.
//
// Per-point sigma: the 1-sigma of the triangulated point along the ray from the left camera
// centre (the direction the ray-casting integrator updates), from the point's first-order
// covariance.
//
// Units: metres, nanoseconds. Thread safety: LineScanner is immutable after create(); process()
// is reentrant.
#pragma once

#include <Eigen/Geometry>
#include <cstdint>
#include <opencv2/core/mat.hpp>
#include <vector>

#include "adit/mapping/integrators.hpp"
#include "adit/mapping/status.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/calibration.hpp"
#include "adit/tracking/camera.hpp"
#include "adit/tracking/laser_line.hpp"
#include "adit/tracking/tracker_chain.hpp"

namespace adit::tracking {

struct LineScannerOptions {
  LineExtractionOptions extraction;
  TriangulationOptions triangulation;
  Status validate() const;  // names the bad field ("extraction.*", "triangulation.*")
};

// A posed line measurement: the points of one laser line in S with their sigmas, the scanner
// pose with its covariance, the view id the map records, the stamp.
struct LineMeasurement {
  std::int64_t stamp_ns = 0;
  mapping::ViewId view_id = mapping::kNoView;
  std::vector<Eigen::Vector3f> points_S;
  std::vector<float> sigma_m;                          // one per point, along the ray from origin_S
  Eigen::Vector3d origin_S = Eigen::Vector3d::Zero();  // the left camera centre in S
  Eigen::Isometry3d T_W_S = Eigen::Isometry3d::Identity();
  PoseCovariance6d covariance = PoseCovariance6d::Zero();
  std::size_t left_centres = 0, right_centres = 0;  // stripe centres found per image
  std::size_t rejected = 0;  // centres without a valid 3-D point (unpaired, reprojection, depth)
};

class LineScanner {
 public:
  // rig: the scanner's stereo pair; T_S_L: its left camera in S. Errors: rig / rectification
  // validate() status, "T_S_L" (not rigid), option fields.
  static StatusOr<LineScanner> create(const StereoRig& rig,
                                      const StereoRectification& rectification,
                                      const Eigen::Isometry3d& T_S_L,
                                      const LineScannerOptions& options = {});
  // With the rig's rectification at alpha = 1 (every source pixel kept). A scanner head's
  // cameras converge on the laser plane (14 degrees each for the simulator's), and alpha = 0
  // then zooms the rectified images so far that consecutive raw rows land more than
  // triangulation.max_row_gap_px apart and no stripe centre pairs.
  static StatusOr<LineScanner> create(const StereoRig& rig, const Eigen::Isometry3d& T_S_L,
                                      const LineScannerOptions& options = {});

  // Raw left/right images (CV_8UC1 / CV_16UC1 of the rig's size) and the scanner pose for the
  // stamp. Errors: "left" / "right" (extraction), "T_W_S" (not finite).
  StatusOr<LineMeasurement> process(std::int64_t stamp_ns, const cv::Mat& left,
                                    const cv::Mat& right, const PoseEstimate& T_W_S,
                                    mapping::ViewId view_id) const;

  const StereoRig& rig() const { return rig_; }
  const Eigen::Isometry3d& T_S_L() const { return T_S_L_; }

 private:
  LineScanner() = default;
  StereoRig rig_;
  StereoRectification rect_;
  Eigen::Isometry3d T_S_L_ = Eigen::Isometry3d::Identity();
  LineScannerOptions options_;
};

// Fuses a line into the volume: integratePoints with the line's pose, origin, points and
// per-point sigmas (options.view_id and options.sigma_m are set from the measurement).
StatusOr<mapping::ChangedBlocks> integrateLine(mapping::TsdfVolume& volume,
                                               const LineMeasurement& line,
                                               mapping::PointIntegrationOptions options = {});

}  // namespace adit::tracking
