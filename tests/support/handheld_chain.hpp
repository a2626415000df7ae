// The whole metrology chain of issue 4 on a simulated handheld dataset, for the integration
// tests and benches that score it (bunny_chain_test, ballbar_bench): rendered tracker frames ->
// LED tracking (led_tracking.hpp) -> TrackerChain scanner pose T_T1_S (000_ffe26f2a8e264b69.txt,
// Eq. 8), rendered scanner frames -> LineScanner (stripe extraction + triangulation) -> posed
// lines, fused into a TsdfVolume with integratePoints. Only the dataset's manifest (the
// perturbed "calibrated" rigs, the marker bodies, T_S_L) goes into the chain; the ground-truth
// poses are kept beside the results for scoring and for moving the chain's frame (tracker 1)
// into the simulator's world frame W.
#pragma once

#include <Eigen/Geometry>
#include <cstddef>
#include <filesystem>
#include <string>
#include <vector>

#include "adit/mapping/integrators.hpp"
#include "adit/mapping/status.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/camera.hpp"
#include "adit/tracking/line_scanner.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "adit/tracking/tracker_calibration.hpp"

namespace adit::test {

// The simulator settings the whole-chain tests share (test_handheld_chain.cpp found them):
// trackers at half the paper's 5-megapixel resolution (000, Sect. 3) so a run renders in
// seconds, and the scanner's LEDs spread a little wider than the simulator's default box so
// they stay apart in those images at the sweep's 2.5 m. Noise and calibration errors stay the
// simulator's defaults.
tracking::sim::SimulationConfig handheldChainSimConfig(const std::string& scene,
                                                       const std::filesystem::path& out_dir,
                                                       const std::filesystem::path& data_dir);

struct HandheldChainResult {
  std::size_t steps = 0;        // time steps in the dataset
  std::size_t valid = 0;        // steps with a chain pose
  std::size_t first_valid = 0;  // the first of them
  // One per valid step: the line in S, its T_W_S set to the chain's T_T1_S (the chain's world
  // is tracker 1's frame) with the chain's covariance.
  std::vector<tracking::LineMeasurement> lines;
  std::vector<Eigen::Isometry3d> true_T_W_S;  // per line: the scanner's true pose in W
  Eigen::Isometry3d true_T_W_T1 = Eigen::Isometry3d::Identity();
  // Per line: |t_chain - t_true| and the rotation angle of T_T1_S against the truth.
  std::vector<double> position_error_m, rotation_error_rad;
  std::size_t line_points = 0;
  // Per step (diagnostics): LEDs triangulated by tracker 1, its ambiguous left tracks, the
  // scanner's LEDs the working tracker identified (0 when the pose is invalid).
  std::vector<std::size_t> leds_t1, ambiguous_t1;
  std::vector<int> scanner_leds_identified;
};

// Runs the chain over every step of a rendered handheld dataset (rig "handheld"). Errors: the
// dataset's (open, frames), a missing body / rig / sensor ("scanner_leds", ...), the chain's.
// true_scanner_calibration (diagnostics only): the LineScanner gets the scanner's true cameras
// and rig from the ground truth instead of the manifest's perturbed ones.
// tracker1_rig (default none: the manifest's): tracker 1's rig as corrected by a field
// calibration (calibrateTracker1); its rectification is then recomputed from it.
StatusOr<HandheldChainResult> runHandheldChain(const std::filesystem::path& dataset_dir,
                                               const tracking::LineScannerOptions& options = {},
                                               bool true_scanner_calibration = false,
                                               const tracking::StereoRig* tracker1_rig = nullptr);

// The field self-calibration of tracker 1 (tracker_calibration.hpp) from a rendered handheld
// dataset with motion "calibration" (the scanner's LEDs moved through tracker 1's view; only
// tracker 1's LED images are read): LED tracking on the manifest's rig and rectification, the
// scanner's body found by fitBody in every frame, its LEDs' raw pixels into
// calibrateTrackerWithBody. Also the true rig (ground truth) for scoring. Errors: the dataset's,
// a missing body / rig ("scanner_leds", "tracker1_stereo"), the calibration's.
struct Tracker1Calibration {
  tracking::TrackerCalibrationResult result;
  tracking::StereoRig manifest_rig;  // what the chain uses without the calibration
  tracking::StereoRig true_rig;      // ground truth, for scoring only
  std::size_t steps = 0;             // frames in the dataset
  std::size_t body_frames = 0;       // frames in which the body was found
  // Per frame (diagnostics): LEDs tracker 1 triangulated, and the body's LEDs identified (0:
  // body not found).
  std::vector<std::size_t> leds, body_leds;
};
StatusOr<Tracker1Calibration> calibrateTracker1(
    const std::filesystem::path& calibration_dataset_dir,
    const tracking::TrackerCalibrationOptions& options = {});

// Fuses every line of `result` into `volume` in W: T_W_S = true T_W_T1 * the chain's T_T1_S
// (tracker 1's placement in W is the only ground truth used). Returns the first error.
Status fuseHandheldLines(mapping::TsdfVolume& volume, const HandheldChainResult& result,
                         const mapping::PointIntegrationOptions& options);

// Scanner-side point integration settings for sub-millimetre voxels: the weight reference
// sigma at the scanner's noise (so per-point sigmas give weights near 1 and the volume's cap
// keeps its meaning), and the lateral kernel that leaves no voxel between neighbouring rows
// and lines unobserved (integrators.hpp, lateral_kernel_voxels).
mapping::PointIntegrationOptions handheldIntegrationOptions();

}  // namespace adit::test
