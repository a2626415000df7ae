// `adit replay DIR`: replays a recorded dataset (tracking/sources/replay.hpp) and prints every
// frame (camera, frame id, stamp) and a summary; progress goes to stderr.
#pragma once

#include <CLI/CLI.hpp>

namespace adit::cli {

// Adds `replay`. When it runs it sets `exit_code`: 0 on success, 1 when a frame cannot be read,
// 2 when the dataset does not open or an option is wrong.
void addReplayCommand(CLI::App& app, int& exit_code);

}  // namespace adit::cli
