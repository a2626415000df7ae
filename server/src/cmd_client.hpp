// `adit` client commands against a running aditd over REST (docs/api.md): maps, ingest, mesh,
// drift, snapshot. Only transport: the server validates; errors are its JSON errors, printed.
#pragma once

#include <CLI/CLI.hpp>

namespace adit::cli {

// Adds `maps`, `ingest`, `mesh`, `drift` and `snapshot` to the tool. Each sets the exit code
// through `exit_code` when it runs: 0 on success, 1 when the server answered with an error or
// could not be reached, 2 for bad local input (a missing file).
void addClientCommands(CLI::App& app, int& exit_code);

}  // namespace adit::cli
