// `adit record`: records live GigE Vision / USB3 Vision cameras (Aravis) into adit's dataset
// format (tracking/sources/dataset.hpp), with progress on stdout.
#pragma once

#include <CLI/CLI.hpp>

namespace adit::cli {

// Adds `record`. When it runs it sets `exit_code`: 0 on success, 1 when a camera was lost for
// too long or writing failed, 2 for bad options (an unsupported setting, an existing --out).
void addRecordCommand(CLI::App& app, int& exit_code);

}  // namespace adit::cli
