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
#include "adit/tracking/sources/sim/renderer.hpp"
#include "adit/tracking/sources/sim/scene.hpp"
#include "adit/tracking/sources/sim/vehicle.hpp"

namespace adit::tracking::sim {

struct SimulatorScene {
  SceneDescription description;
  std::vector<Eigen::Vector3d> route_W;  // ground level, for the vehicle
  RenderConfig render;
};

// Scene names: "edgar" (edgar_mine.dae, a route through a drive, an intersection and back),
// "edgar-section" (edgar_section_03.dae, centimetre units), "tunnel" (procedural, route into
// the muck bay), "ballbar", "plate", or a path to a mesh file (.dae/.obj/.ply; route found
// between the floor cell with most clearance and the farthest cell reachable from it).
// `data_dir` holds mines/ (the shared data directory). kNotFound for an unknown name or a
// missing file; kNotFound naming "route" when no drivable route is found.
StatusOr<SimulatorScene> makeNamedScene(const std::string& name,
                                        const std::filesystem::path& data_dir);

struct SimulationConfig {
  std::string scene = "tunnel";
  std::string rig = "vehicle";          // the only rig so far
  std::string motion = "out-and-back";  // or "out" (no reversing)
  std::filesystem::path out_dir;
  std::filesystem::path data_dir;
  std::uint64_t seed = 1;
  std::int64_t max_frames = -1;  // time steps; -1 = the whole motion
  double speed_m_per_s = 0.4;
  double frame_rate_hz = 7.0;
  VehicleRigConfig vehicle;
  CalibrationErrorConfig calibration_error;
  double read_noise_dn = -1;  // < 0: the scene's default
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

}  // namespace adit::tracking::sim
