// The simulator as a whole: named scenes (with a drivable route and suited lighting), the
// vehicle rig, motion, calibration error injection, and a run that writes the dataset format
// (sources/dataset.hpp): perturbed "calibrated" cameras and rigs in the manifest, the true ones
// and the true poses as ground truth, the scene mesh as a reference.
//
// Designed to grow: further sensors (the laser line projector, LED markers and their stereo
// trackers) become more SensorDescriptions and more renders per time step in runSimulation.
#pragma once

#include <cstdint>
#include <filesystem>
#include <functional>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/sources/sim/artefacts.hpp"
#include "adit/tracking/sources/sim/renderer.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/sources/sim/scene.hpp"
#include "adit/tracking/sources/sim/vehicle.hpp"

namespace adit::tracking::sim {

// Bumped whenever one configuration starts to render different images (caches of rendered
// datasets key on it). 2: one light per stereo rig, per-rig auto exposure.
inline constexpr int kRenderVersion = 2;

struct SimulatorScene {
  SceneDescription description;
  std::vector<Eigen::Vector3d> route_W;  // ground level, for the vehicle
  RenderConfig render;
};

// Scene names: "edgar" (edgar_mine.dae, a route through a drive, an intersection and back),
// "edgar-section" (edgar_section_03.dae, centimetre units), "tunnel" (procedural, route into
// the muck bay), "ballbar", "plate", "bunny" (meshes/stanford-bunny.obj scaled to 150 mm tall,
// on a floor), "hall" (a bare 40 m x 10 m floor: the long-range tracking experiment of
// 000_ffe26f2a8e264b69.txt, Sect. 3.2, nothing between the trackers and the scanner), or a path
// to a mesh file (.dae/.obj/.ply; route found
// between the floor cell with most clearance and the farthest cell reachable from it).
// `data_dir` holds mines/ (the shared data directory). kNotFound for an unknown name or a
// missing file; kNotFound naming "route" when no drivable route is found. `ballbar` configures
// the scene "ballbar" (the bar's placement on its plate); other scenes ignore it.
StatusOr<SimulatorScene> makeNamedScene(const std::string& name,
                                        const std::filesystem::path& data_dir,
                                        const BallBarConfig& ballbar = {});

struct SimulationConfig {
  std::string scene = "tunnel";
  // "vehicle" (motions "out-and-back", "out") or "handheld" (the line scanner with two stereo
  // trackers of 000_ffe26f2a8e264b69.txt; motions "sweep", "longrange"; see scanner.hpp).
  std::string rig = "vehicle";
  std::string motion = "out-and-back";
  std::filesystem::path out_dir;
  std::filesystem::path data_dir;
  std::uint64_t seed = 1;
  std::int64_t max_frames = -1;  // time steps; -1 = the whole motion
  double speed_m_per_s = 0.4;
  // Vehicle runs: drive only the first route_length_m of the scene's route (out-and-back then
  // turns there); <= 0 = the whole route.
  double route_length_m = -1;
  double frame_rate_hz = 7.0;
  VehicleRigConfig vehicle;
  CalibrationErrorConfig calibration_error;
  double read_noise_dn = -1;  // < 0: the scene's default
  // Vehicle runs: each rig meters its own exposure (renderer.hpp); enabled = false keeps the
  // scene's fixed exposure.
  AutoExposureConfig auto_exposure;
  HandheldSimConfig handheld;  // rig "handheld" (speed and frame rate: handheld.motion)
  BallBarConfig ballbar;       // scene "ballbar" (the bar's placement on the plate)
};

struct SimulationProgress {
  std::size_t step = 0, steps = 0;  // time steps done / total
  double seconds = 0;               // since the start of rendering
};

// Runs the whole simulation and writes the dataset to config.out_dir (which must not exist or
// be empty). Deterministic for a seed: same config, same bytes in every image. `progress` (may
// be empty) is called after every time step. Errors: those of makeNamedScene, DatasetWriter
// and the renderer; kInvalidArgument naming "rig" / "motion" for unknown names.
Status runSimulation(const SimulationConfig& config,
                     const std::function<void(const SimulationProgress&)>& progress = {});

// The rig "handheld" part of runSimulation (scanner_sim.cpp). Dataset: cameras scanner_left /
// scanner_right (rig scanner_stereo), tracker1_* and tracker2_* (rigs tracker1_stereo,
// tracker2_stereo); laser plane scanner_laser (in scanner_left); marker bodies scanner_leds
// (in S) and tracker2_leds (in tracker 2's frame); sensors scanner (line_scanner), tracker1,
// tracker2 (stereo_tracker); poses.csv: T_W_S of the three sensors and T_W_L of the three rigs
// per time step; control points: tracker 2's LEDs in W; ground_truth/leds_W.csv: every LED in W
// per time step ("body,stamp_ns,led,x_m,y_m,z_m").
Status runHandheldSimulation(const SimulationConfig& config,
                             const std::function<void(const SimulationProgress&)>& progress);

}  // namespace adit::tracking::sim
