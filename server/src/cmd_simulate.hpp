// `adit simulate SCENE RIG MOTION --out DIR`: renders a simulated survey run with the Embree
// simulator (tracking/sources/sim/simulator.hpp) and writes it in the dataset format:
// calibrated (perturbed) parameters in the manifest, the true ones and the true poses as ground
// truth, the scene mesh as a reference. Deterministic for a seed; progress goes to stderr.
#pragma once

#include <CLI/CLI.hpp>

namespace adit::cli {

// Adds `simulate`. When it runs it sets `exit_code`: 0 on success, 1 when rendering or writing
// fails, 2 for a bad argument (unknown scene / rig / motion, existing output directory).
void addSimulateCommand(CLI::App& app, int& exit_code);

}  // namespace adit::cli
