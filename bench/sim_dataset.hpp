// The dataset an evaluation program runs on: the one named on its command line, or one the
// simulator renders now into a fresh temporary directory; its simulator settings printed as
// progress lines (bench/README.md: the figures state their noise and calibration settings).
#pragma once

#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <functional>
#include <string>

#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "report.hpp"

namespace adit::bench {

struct SimDataset {
  tracking::DatasetReader reader;
  std::string dir;
  bool rendered = false;  // made by this run (the caller removes it unless asked to keep it)
};

// Opens `dataset_dir`, or, when it is empty, renders `sc` into <tmp>/adit-<name>-<pid> first
// (sc.out_dir is set here). Prints the manifest's description and "sim." settings.
inline StatusOr<SimDataset> openOrRenderDataset(
    const std::string& name, std::string dataset_dir, tracking::sim::SimulationConfig& sc,
    const std::function<void(const tracking::sim::SimulationProgress&)>& progress = {}) {
  bool rendered = false;
  if (dataset_dir.empty()) {
    dataset_dir = (std::filesystem::temp_directory_path() /
                   ("adit-" + name + "-" + std::to_string(::getpid())))
                      .string();
    sc.out_dir = dataset_dir;
    note("rendering %s (scene %s, motion %s, seed %llu) ...", dataset_dir.c_str(), sc.scene.c_str(),
         sc.motion.c_str(), static_cast<unsigned long long>(sc.seed));
    const auto t0 = std::chrono::steady_clock::now();
    if (Status s = tracking::sim::runSimulation(sc, progress); !s) return s;
    rendered = true;
    note("rendered in %.1f s",
         std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  auto reader = tracking::DatasetReader::open(dataset_dir);
  if (!reader) return reader.status();
  const tracking::DatasetManifest& m = reader->manifest();
  note("dataset %s: %s", dataset_dir.c_str(), m.description.c_str());
  for (const auto& [k, v] : m.metadata) {
    if (k.rfind("sim.", 0) == 0 && k != "sim.ground_truth") note("  %s = %s", k.c_str(), v.c_str());
  }
  return SimDataset{std::move(reader).value(), dataset_dir, rendered};
}

// The handheld rig's noise and calibration-error settings of `sc` (the simulator's defaults
// unless a bench says otherwise), as progress lines: the figures state them.
inline void noteHandheldSimSettings(const tracking::sim::SimulationConfig& sc) {
  const tracking::sim::CalibrationErrorConfig& ce = sc.calibration_error;
  const tracking::sim::HandheldSimConfig& hh = sc.handheld;
  note(
      "  calibration error (1-sigma): focal_rel %g, principal_px %g, k1 %g, k2 %g, "
      "rig_rotation_deg %g, rig_translation_m %g; laser plane rotation_deg %g, offset_m %g",
      ce.focal_rel_sigma, ce.principal_px_sigma, ce.k1_sigma, ce.k2_sigma,
      ce.rig_rotation_deg_sigma, ce.rig_translation_m_sigma, hh.laser_plane_rotation_deg_sigma,
      hh.laser_plane_offset_m_sigma);
  note(
      "  noise: LED energy %g DN at 1 m, PSF %g px, read noise %g DN, diameter %g m; stripe "
      "read noise %g DN, background gain %g; laser waist %g m FWHM, divergence %g rad, peak %g "
      "DN; scanner LED box half extents %g x %g x %g m, min spacing %g m",
      hh.led.energy_dn_at_1m, hh.led.psf_sigma_px, hh.led.read_noise_dn, hh.led.diameter_m,
      hh.stripe.read_noise_dn, hh.stripe.background_gain, hh.scanner.laser.waist_fwhm_m,
      hh.scanner.laser.divergence_fwhm_rad, hh.scanner.laser.peak_dn,
      hh.scanner.leds.half_extent_m.x(), hh.scanner.leds.half_extent_m.y(),
      hh.scanner.leds.half_extent_m.z(), hh.scanner.leds.min_distance_m);
}

}  // namespace adit::bench
