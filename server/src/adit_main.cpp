// `adit`: the command-line tool. Client commands against a running aditd (cmd_client), the
// sources' offline commands (simulate, record, replay, calibrate) and fuse-rgbd, which fuses an
// RGB-D sequence in-process and writes the mesh (no server needed).
#include <CLI/CLI.hpp>
#include <chrono>
#include <cstdio>
#include <filesystem>

#include "adit/mapping/integrators.hpp"
#include "adit/mapping/mesh_io.hpp"
#include "adit/mapping/mesher.hpp"
#include "adit/mapping/snapshot.hpp"
#include "adit/tracking/sources/rgbd_sequence.hpp"
#include "cmd_calibrate.hpp"
#include "cmd_client.hpp"
#include "cmd_record.hpp"
#include "cmd_replay.hpp"
#include "cmd_simulate.hpp"

namespace {

using Clock = std::chrono::steady_clock;

double secondsSince(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

struct FuseArgs {
  std::string dataset;
  std::string out = "out/redwood.ply";
  std::string pose_log = "odometry.log";
  double voxel_size_m = 0.01;
  double truncation_m = 0.04;
  double max_depth_m = 4.0;
  double raw_per_m = 1000.0;
  float min_weight = 0;
  std::string snapshot;
};

int fuseRgbd(const FuseArgs& a) {
  using namespace adit;
  const auto t0 = Clock::now();
  auto seq =
      tracking::loadRgbdSequence(a.dataset, {a.pose_log, "camera_primesense.json", a.raw_per_m});
  if (!seq) {
    std::fprintf(stderr, "adit: %s\n", seq.status().toString().c_str());
    return 2;
  }
  mapping::VolumeConfig cfg;
  cfg.voxel_size_m = a.voxel_size_m;
  cfg.truncation_m = a.truncation_m;
  auto volume = mapping::TsdfVolume::create(cfg);
  if (!volume) {
    std::fprintf(stderr, "adit: %s\n", volume.status().toString().c_str());
    return 2;
  }
  auto format =
      mapping::parseMeshFormat(std::filesystem::path(a.out).extension().string().substr(1));
  if (!format) {
    std::fprintf(stderr, "adit: --out: %s\n", format.status().toString().c_str());
    return 2;
  }
  std::printf("adit: fusing %zu frames from %s (voxel %.4g m, truncation %.4g m)\n",
              seq->frames.size(), a.dataset.c_str(), a.voxel_size_m, a.truncation_m);
  for (std::size_t k = 0; k < seq->frames.size(); ++k) {
    mapping::DepthIntegrationOptions opt;
    opt.view_id = static_cast<mapping::ViewId>(k + 1);
    opt.max_depth_m = a.max_depth_m;
    auto changed = mapping::integrateDepth(**volume, seq->depthView(k), seq->intrinsics,
                                           seq->frames[k].T_W_C, opt);
    if (!changed) {
      std::fprintf(stderr, "adit: frame %zu: %s\n", k, changed.status().toString().c_str());
      return 1;
    }
    std::printf("  frame %zu/%zu: %zu blocks changed, %zu voxels observed\n", k + 1,
                seq->frames.size(), changed->size(), (*volume)->observedVoxelCount());
  }
  mapping::MesherConfig mesher;
  mesher.min_weight = a.min_weight;
  const mapping::TriangleMesh mesh = mapping::extractMesh(**volume, mesher);
  std::filesystem::create_directories(std::filesystem::absolute(a.out).parent_path());
  if (auto s = mapping::writeMesh(mesh, a.out, *format); !s) {
    std::fprintf(stderr, "adit: %s\n", s.toString().c_str());
    return 1;
  }
  if (!a.snapshot.empty()) {
    if (auto s = mapping::writeSnapshot(**volume, nullptr, a.snapshot); !s) {
      std::fprintf(stderr, "adit: %s\n", s.toString().c_str());
      return 1;
    }
    std::printf("adit: wrote snapshot %s\n", std::filesystem::absolute(a.snapshot).c_str());
  }
  std::printf("adit: wrote %s (%zu vertices, %zu triangles) in %.2f s\n",
              std::filesystem::absolute(a.out).c_str(), mesh.vertexCount(), mesh.triangleCount(),
              secondsSince(t0));
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"adit: volumetric mapping (command-line tool)"};
  app.require_subcommand(1);
  FuseArgs fuse;
  auto* cmd =
      app.add_subcommand("fuse-rgbd", "Fuse an RGB-D sequence (Redwood layout) and write its mesh");
  cmd->add_option("dataset", fuse.dataset,
                  "Dataset directory (depth/, rgbd.match, *.log, camera json)")
      ->required()
      ->check(CLI::ExistingDirectory);
  cmd->add_option("--out", fuse.out, "Mesh file; format from the extension: .ply, .obj, .glb")
      ->capture_default_str();
  cmd->add_option("--poses", fuse.pose_log, "Pose log inside the dataset")->capture_default_str();
  cmd->add_option("--voxel-size", fuse.voxel_size_m, "Voxel size (m)")->capture_default_str();
  cmd->add_option("--truncation", fuse.truncation_m, "Truncation distance (m)")
      ->capture_default_str();
  cmd->add_option("--max-depth", fuse.max_depth_m, "Ignore depths beyond this (m)")
      ->capture_default_str();
  cmd->add_option("--depth-scale", fuse.raw_per_m, "Raw depth units per metre")
      ->capture_default_str();
  cmd->add_option("--min-weight", fuse.min_weight, "Mesh only cubes whose voxels have this weight")
      ->capture_default_str();
  cmd->add_option("--snapshot", fuse.snapshot, "Also write the volume as a .vdb snapshot here");
  int exit_code = 0;
  adit::cli::addClientCommands(app, exit_code);
  adit::cli::addRecordCommand(app, exit_code);
  adit::cli::addReplayCommand(app, exit_code);
  adit::cli::addCalibrateCommand(app, exit_code);
  adit::cli::addSimulateCommand(app, exit_code);
  CLI11_PARSE(app, argc, argv);
  if (cmd->parsed()) return fuseRgbd(fuse);
  return exit_code;
}
