// `adit calibrate --images DIR --out FILE`: chessboard calibration of one camera or a stereo rig
// through adit's calibration code path (tracking/calibration.hpp); writes a calibration file
// (tracking/sources/dataset.hpp, writeCalibrationFile) and prints the RMS reprojection error.
#pragma once

#include <CLI/CLI.hpp>

namespace adit::cli {

// Adds `calibrate`. Sets `exit_code`: 0 on success, 1 when calibration fails (too few boards
// found, diverged) or the file cannot be written, 2 for bad options or unreadable images.
void addCalibrateCommand(CLI::App& app, int& exit_code);

}  // namespace adit::cli
