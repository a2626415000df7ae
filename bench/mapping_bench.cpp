// mapping_bench: adit's mapping library against its peer, Open3D 0.16, in one process, on the
// same inputs, with the machine's cores given to both (adit: TBB, Open3D: OpenMP). What each
// figure measures is in bench/README.md; `bench/run mapping` builds and runs this.
//
// Figures come last, one "name: value" line each, with their target where there is one.
// Timings use std::chrono::steady_clock; every timed phase is run once as a warm-up (its
// cold time is printed as information) and then `--reps` times, and the median is reported.
// adit and Open3D repetitions alternate so that machine noise hits both alike.
#include <tbb/global_control.h>

#include <algorithm>
#include <chrono>
#include <cstdarg>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "adit/mapping/compare.hpp"
#include "adit/mapping/integrators.hpp"
#include "adit/mapping/mesher.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/sources/rgbd_sequence.hpp"
#include "report.hpp"
#include "support/open3d_peer.hpp"
#include "support/tunnel_scans.hpp"

namespace adit::bench {
namespace {

using Clock = std::chrono::steady_clock;
using mapping::TsdfVolume;

constexpr int kThreads = 2;  // the machine's cores, given to both libraries

double secondsSince(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

// Process CPU time (all threads), to tell a busy machine from a slow program.
double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

[[noreturn]] void fail(const std::string& what) {
  std::fprintf(stderr, "mapping_bench: %s\n", what.c_str());
  std::exit(1);
}

template <class T>
T orDie(StatusOr<T> r, const char* what) {
  if (!r) fail(std::string(what) + ": " + r.status().toString());
  return std::move(r).value();
}

// ---------------------------------------------------------------------------------------------
// Options.

struct Options {
  std::filesystem::path data_dir = std::filesystem::path(ADIT_REPO_ROOT) / ".." / "shared" / "data";
  int reps = 3;
  int depth_integrations = 100;
  int tunnel_scans = 200;
  bool quick = false;
  bool depth = true, tunnel = true, mesh = true;
};

void usage() {
  std::printf(
      "usage: mapping_bench [--data DIR] [--reps N] [--quick] [--only depth,tunnel,mesh]\n"
      "  --data DIR   shared data folder (default: <repo>/../shared/data)\n"
      "  --reps N     timed repetitions after the warm-up (median reported; default 3)\n"
      "  --quick      smoke run: 20 depth integrations, 40 tunnel scans, 1 repetition\n"
      "  --only LIST  sections to run (default all)\n");
}

Options parseOptions(int argc, char** argv) {
  Options o;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) fail(a + " needs a value");
      return argv[++i];
    };
    if (a == "--data") {
      o.data_dir = value();
    } else if (a == "--reps") {
      o.reps = std::max(1, std::atoi(value().c_str()));
    } else if (a == "--quick") {
      o.quick = true;
    } else if (a == "--only") {
      const std::string list = value();
      o.depth = list.find("depth") != std::string::npos;
      o.tunnel = list.find("tunnel") != std::string::npos;
      o.mesh = list.find("mesh") != std::string::npos;
    } else if (a == "-h" || a == "--help") {
      usage();
      std::exit(0);
    } else {
      usage();
      fail("unknown argument " + a);
    }
  }
  if (o.quick) {
    o.reps = 1;
    o.depth_integrations = 20;
    o.tunnel_scans = 40;
  }
  return o;
}

// ---------------------------------------------------------------------------------------------
// Redwood depth integration: adit integrateDepth vs Open3D ScalableTSDFVolume::Integrate.

constexpr double kRedwoodTruncationM = 0.04;
constexpr double kRedwoodMaxDepthM = 4.0;

mapping::DepthIntegrationOptions redwoodDepthOptions() {
  mapping::DepthIntegrationOptions options;
  options.max_depth_m = kRedwoodMaxDepthM;
  return options;  // everything else: adit's defaults (bilinear, drop-off, no carving)
}

struct DepthMaps {
  std::unique_ptr<TsdfVolume> adit;
  std::unique_ptr<test::Open3dScalableTsdf> open3d;
};

struct DepthTimes {
  double adit_ms_per_frame = 0;
  double open3d_ms_per_frame = 0;
  double open3d_1thread_ms_per_frame = 0;
  double adit_cpu_ms_per_frame = 0;
  double open3d_cpu_ms_per_frame = 0;
};

// Frames 0..4 looped to `integrations` integrations; each integration is a new view.
DepthTimes benchDepth(const tracking::RgbdSequence& seq,
                      const std::vector<std::unique_ptr<test::Open3dDepthFrame>>& o3d_frames,
                      double voxel_m, const Options& opt, DepthMaps* keep) {
  const int n = opt.depth_integrations;
  const std::size_t frames = seq.frames.size();
  auto runAdit = [&](double& cpu_s) {
    mapping::VolumeConfig config;
    config.voxel_size_m = voxel_m;
    config.truncation_m = kRedwoodTruncationM;
    auto volume = std::make_unique<TsdfVolume>(config);
    mapping::DepthIntegrationOptions options = redwoodDepthOptions();
    const double c0 = cpuSeconds();
    const auto t0 = Clock::now();
    for (int i = 0; i < n; ++i) {
      const std::size_t k = static_cast<std::size_t>(i) % frames;
      options.view_id = static_cast<mapping::ViewId>(i + 1);
      orDie(mapping::integrateDepth(*volume, seq.depthView(k), seq.intrinsics, seq.frames[k].T_W_C,
                                    options),
            "integrateDepth");
    }
    const double s = secondsSince(t0);
    cpu_s = cpuSeconds() - c0;
    return std::pair(s, std::move(volume));
  };
  auto runOpen3d = [&](double& cpu_s) {
    auto peer = std::make_unique<test::Open3dScalableTsdf>(voxel_m, kRedwoodTruncationM);
    const double c0 = cpuSeconds();
    const auto t0 = Clock::now();
    for (int i = 0; i < n; ++i) {
      const std::size_t k = static_cast<std::size_t>(i) % frames;
      peer->integrate(*o3d_frames[k], seq.intrinsics, seq.frames[k].T_W_C);
    }
    const double s = secondsSince(t0);
    cpu_s = cpuSeconds() - c0;
    return std::pair(s, std::move(peer));
  };

  std::vector<double> adit_s, o3d_s, adit_cpu, o3d_cpu;
  const double ms = 1000.0 / n;
  for (int rep = 0; rep <= opt.reps; ++rep) {
    double ca = 0, cb = 0;
    auto [a, volume] = runAdit(ca);
    auto [b, peer] = runOpen3d(cb);
    note(
        "  depth %.0f mm rep %d%s: adit %.2f ms/frame (cpu %.2f, %zu leaves), "
        "Open3D %.2f ms/frame (cpu %.2f, %zu units)",
        voxel_m * 1000, rep, rep == 0 ? " (warm-up, cold)" : "", a * ms, ca * ms,
        volume->blockCount(), b * ms, cb * ms, peer->unitCount());
    if (rep > 0) {
      adit_s.push_back(a);
      o3d_s.push_back(b);
      adit_cpu.push_back(ca);
      o3d_cpu.push_back(cb);
    }
    if (keep && rep == opt.reps) {
      keep->adit = std::move(volume);
      keep->open3d = std::move(peer);
    }
  }
  // Open3D on one thread, once (information: on a loaded machine its per-unit OpenMP
  // regions can make two threads slower than one).
  test::setOpen3dThreads(1);
  double c1 = 0;
  const double one = runOpen3d(c1).first;
  test::setOpen3dThreads(kThreads);
  note("  depth %.0f mm: Open3D on 1 thread %.2f ms/frame", voxel_m * 1000, one * ms);

  DepthTimes t;
  t.adit_ms_per_frame = median(adit_s) * ms;
  t.open3d_ms_per_frame = median(o3d_s) * ms;
  t.open3d_1thread_ms_per_frame = one * ms;
  t.adit_cpu_ms_per_frame = median(adit_cpu) * ms;
  t.open3d_cpu_ms_per_frame = median(o3d_cpu) * ms;
  return t;
}

// ---------------------------------------------------------------------------------------------
// Mesh figures on the Redwood maps.

void benchFullMesh(DepthMaps& maps, const Options& opt, Report& report) {
  std::vector<double> adit_s, o3d_s;
  std::size_t adit_vertices = 0, o3d_vertices = 0;
  for (int rep = 0; rep <= opt.reps; ++rep) {
    auto t0 = Clock::now();
    const mapping::TriangleMesh mesh = mapping::extractMesh(*maps.adit);
    const double a = secondsSince(t0);
    t0 = Clock::now();
    o3d_vertices = maps.open3d->extractMeshVertexCount();
    const double b = secondsSince(t0);
    adit_vertices = mesh.vertexCount();
    note("  full mesh rep %d%s: adit %.1f ms (%zu vertices), Open3D %.1f ms (%zu vertices)", rep,
         rep == 0 ? " (warm-up)" : "", a * 1000, adit_vertices, b * 1000, o3d_vertices);
    if (rep > 0) {
      adit_s.push_back(a);
      o3d_s.push_back(b);
    }
  }
  report.info("full_mesh_ms_adit_4mm", median(adit_s) * 1000, 1);
  report.info("full_mesh_ms_open3d_4mm", median(o3d_s) * 1000, 1);
  report.info("full_mesh_vertices_adit_4mm", static_cast<double>(adit_vertices), 0);
  report.info("full_mesh_vertices_open3d_4mm", static_cast<double>(o3d_vertices), 0);
  report.atLeast("full_mesh_speedup_vs_open3d", median(o3d_s) / median(adit_s), 2.0, 2);
}

// Open3D's own test setting (UniformTSDFVolume, 4 m / 100 voxels, sdf_trunc 0.04 m, the five
// frames once each) against adit at the same voxel size and truncation, with space carving
// (Open3D updates every voxel in front of the surface). The headline compares with Open3D run
// with its origin at -voxel/2, where its voxel centres are adit's; against the published grid
// (origin 0, offset by half a voxel) the one-voxel band at grazing angles aliases differently
// in the two grids, which the mean picks up (see tests/unit/mapping/test_redwood_open3d.cpp).
void benchMeshDistance(const tracking::RgbdSequence& seq, const Options& opt, Report& report) {
  const std::filesystem::path dir = opt.data_dir / "rgbd_redwood";
  const test::Open3dUniformResult published =
      orDie(test::runOpen3dUniformRealData(dir), "Open3D RealData");
  test::Open3dUniformSettings settings;
  settings.origin_W = Eigen::Vector3d::Constant(-published.voxel_size_m / 2);
  const test::Open3dUniformResult aligned =
      orDie(test::runOpen3dUniformRealData(dir, settings), "Open3D RealData, aligned grid");

  mapping::VolumeConfig config;
  config.voxel_size_m = published.voxel_size_m;
  config.truncation_m = kRedwoodTruncationM;
  TsdfVolume volume(config);
  mapping::DepthIntegrationOptions options = redwoodDepthOptions();
  options.weights.drop_off = false;
  options.space_carving = true;
  for (std::size_t k = 0; k < seq.frames.size(); ++k) {
    options.view_id = static_cast<mapping::ViewId>(k + 1);
    orDie(mapping::integrateDepth(volume, seq.depthView(k), seq.intrinsics, seq.frames[k].T_W_C,
                                  options),
          "integrateDepth");
  }
  const mapping::TriangleMesh full = mapping::extractMesh(volume);
  const double voxel_mm = published.voxel_size_m * 1000;

  const mapping::TriangleMesh adit = aligned.cropToVolume(full);
  const auto d = orDie(mapping::symmetricMeshDistance(adit, aligned.mesh), "symmetricMeshDistance");
  note(
      "  mesh distance (aligned grid): adit->Open3D %.2f mm, Open3D->adit %.2f mm, Hausdorff %.1f "
      "mm",
      d.a_to_b.mean_abs_m * 1000, d.b_to_a.mean_abs_m * 1000, d.hausdorff_m * 1000);
  report.atMost("mesh_distance_to_open3d_mm", d.mean_abs_m * 1000, 0.25 * voxel_mm, 2);
  report.info("mesh_vertices_adit_40mm", static_cast<double>(adit.vertexCount()), 0);
  report.info("mesh_vertices_open3d_40mm", static_cast<double>(aligned.mesh.vertexCount()), 0);

  const mapping::TriangleMesh adit_pub = published.cropToVolume(full);
  const auto p =
      orDie(mapping::symmetricMeshDistance(adit_pub, published.mesh), "symmetricMeshDistance");
  note(
      "  mesh distance (published grid): adit->Open3D mean %.2f / median %.2f mm, "
      "Open3D->adit mean %.2f / median %.2f mm",
      p.a_to_b.mean_abs_m * 1000, p.a_to_b.p50_abs_m * 1000, p.b_to_a.mean_abs_m * 1000,
      p.b_to_a.p50_abs_m * 1000);
  report.info("mesh_distance_to_open3d_published_grid_mm", p.mean_abs_m * 1000, 2);
  report.info("mesh_median_distance_to_open3d_published_grid_mm",
              0.5 * (p.a_to_b.p50_abs_m + p.b_to_a.p50_abs_m) * 1000, 2);
  report.info("mesh_vertices_adit_40mm_published_crop", static_cast<double>(adit_pub.vertexCount()),
              0);
  report.info("mesh_vertices_open3d_40mm_published",
              static_cast<double>(published.mesh.vertexCount()), 0);
}

// ---------------------------------------------------------------------------------------------
// Tunnel point scans: adit integratePoints.

mapping::VolumeConfig tunnelVolumeConfig() {
  mapping::VolumeConfig config;
  config.voxel_size_m = 0.05;
  config.truncation_m = 0.15;
  return config;
}

mapping::PointIntegrationOptions tunnelOptions(int k) {
  mapping::PointIntegrationOptions options;
  options.view_id = static_cast<mapping::ViewId>(k + 1);
  options.space_carving = false;
  return options;
}

void benchTunnel(const Options& opt, Report& report) {
  test::TunnelConfig tunnel;
  tunnel.scan_count = opt.tunnel_scans;
  auto t0 = Clock::now();
  const std::vector<test::TunnelScan> scans = test::makeTunnelScans(tunnel);
  std::size_t total_points = 0;
  for (const auto& s : scans) total_points += s.points_S.size();
  note("  tunnel: %zu scans, %.0f points per scan on average, generated in %.1f s", scans.size(),
       static_cast<double>(total_points) / static_cast<double>(scans.size()), secondsSince(t0));

  const Eigen::Vector3d origin_S = Eigen::Vector3d::Zero();
  std::vector<double> run_s, cpu_s;
  std::size_t changed_leaves = 0;
  std::unique_ptr<TsdfVolume> last;
  const double n_scans = static_cast<double>(scans.size());
  for (int rep = 0; rep <= opt.reps; ++rep) {
    auto volume = std::make_unique<TsdfVolume>(tunnelVolumeConfig());
    changed_leaves = 0;
    const double c0 = cpuSeconds();
    t0 = Clock::now();
    for (std::size_t k = 0; k < scans.size(); ++k) {
      changed_leaves +=
          orDie(mapping::integratePoints(*volume, scans[k].T_W_S, origin_S, scans[k].points_S,
                                         tunnelOptions(static_cast<int>(k))),
                "integratePoints")
              .size();
    }
    const double s = secondsSince(t0);
    const double c = cpuSeconds() - c0;
    note("  tunnel rep %d%s: %.1f ms per scan (cpu %.1f), %.2f M points/s, %zu leaves", rep,
         rep == 0 ? " (warm-up, cold)" : "", s * 1000 / n_scans, c * 1000 / n_scans,
         static_cast<double>(total_points) / s / 1e6, volume->blockCount());
    if (rep > 0) {
      run_s.push_back(s);
      cpu_s.push_back(c);
    }
    last = std::move(volume);
  }
  report.info("tunnel_points_per_scan", static_cast<double>(total_points) / n_scans, 0);
  report.info("tunnel_changed_leaves_per_scan", static_cast<double>(changed_leaves) / n_scans, 0);
  report.info("tunnel_ms_per_scan", median(run_s) * 1000 / n_scans, 2);
  report.info("tunnel_cpu_ms_per_scan", median(cpu_s) * 1000 / n_scans, 2);
  report.atLeast("points_per_s_tunnel", static_cast<double>(total_points) / median(run_s), 8e6, 0);

  const mapping::MemoryUsage mem = last->memoryUsage();
  const double voxels = static_cast<double>(last->observedVoxelCount());
  const double leaves = static_cast<double>(last->blockCount());
  report.info("tunnel_observed_voxels", voxels, 0);
  report.info("tunnel_leaves", leaves, 0);
  report.info("tunnel_leaf_fill", voxels / (leaves * TsdfVolume::kLeafVoxels), 3);
  report.info("bytes_per_active_voxel_tree", static_cast<double>(mem.tree_bytes) / voxels, 2);
  report.info("bytes_per_active_voxel_weights", static_cast<double>(mem.weight_bytes) / voxels, 2);
  report.info("bytes_per_active_voxel_view_banks",
              static_cast<double>(mem.view_bank_bytes) / voxels, 2);
  report.info("bytes_per_active_voxel_moments", static_cast<double>(mem.moment_bytes) / voxels, 2);
  report.atMost(
      "bytes_per_active_voxel",
      static_cast<double>(mem.tree_bytes + mem.weight_bytes + mem.view_bank_bytes) / voxels, 16.0,
      2);
  report.info("bytes_per_active_voxel_with_moments", static_cast<double>(mem.totalBytes()) / voxels,
              2);

  // Incremental meshing: per changed leaf, against a full extraction of the final map.
  TsdfVolume volume(tunnelVolumeConfig());
  mapping::IncrementalMesher mesher;
  std::vector<double> per_leaf_s;
  // The frames after the 100th (after the first half in a --quick run): the map is large and
  // the mesher's blocks exist, as in a long survey run.
  const std::size_t first_measured = scans.size() > 100 ? 100 : scans.size() / 2;
  for (std::size_t k = 0; k < scans.size(); ++k) {
    const mapping::ChangedBlocks changed =
        orDie(mapping::integratePoints(volume, scans[k].T_W_S, origin_S, scans[k].points_S,
                                       tunnelOptions(static_cast<int>(k))),
              "integratePoints");
    t0 = Clock::now();
    mesher.update(volume, changed);
    const double s = secondsSince(t0);
    if (k >= first_measured && !changed.empty())
      per_leaf_s.push_back(s / static_cast<double>(changed.size()));
  }
  std::vector<double> full_s;
  for (int rep = 0; rep <= opt.reps; ++rep) {
    t0 = Clock::now();
    const mapping::TriangleMesh mesh = mapping::extractMesh(volume);
    if (rep > 0) full_s.push_back(secondsSince(t0));
  }
  const double full_per_leaf = median(full_s) / static_cast<double>(volume.blockCount());
  report.info("incremental_us_per_changed_leaf", median(per_leaf_s) * 1e6, 2);
  report.info("full_mesh_us_per_leaf_tunnel", full_per_leaf * 1e6, 2);
  report.atMost("incremental_overhead_per_leaf", median(per_leaf_s) / full_per_leaf, 1.5, 2);
}

int run(int argc, char** argv) {
  const Options opt = parseOptions(argc, argv);
  tbb::global_control threads(tbb::global_control::max_allowed_parallelism, kThreads);
  test::setOpen3dThreads(kThreads);
  Report report;
  const double load_start = loadAverage();
  note("load average at start: %.2f on %d cores", load_start, kThreads);

  if (opt.depth || opt.mesh) {
    const tracking::RgbdSequence seq =
        orDie(tracking::loadRgbdSequence(opt.data_dir / "rgbd_redwood"), "loading rgbd_redwood");
    std::vector<std::unique_ptr<test::Open3dDepthFrame>> o3d_frames;
    for (std::size_t k = 0; k < seq.frames.size(); ++k)
      o3d_frames.push_back(
          std::make_unique<test::Open3dDepthFrame>(seq.depthView(k), kRedwoodMaxDepthM));
    note("redwood: %zu frames looped to %d integrations, truncation %.2f m, cut-off %.1f m",
         seq.frames.size(), opt.depth_integrations, kRedwoodTruncationM, kRedwoodMaxDepthM);

    DepthMaps maps_4mm;
    const DepthTimes t10 = benchDepth(seq, o3d_frames, 0.010, opt, nullptr);
    const DepthTimes t4 = benchDepth(seq, o3d_frames, 0.004, opt, &maps_4mm);
    for (const auto& [t, size] : {std::pair(t10, "10mm"), std::pair(t4, "4mm")}) {
      const std::string mm = size;
      report.info("depth_ms_per_frame_adit_" + mm, t.adit_ms_per_frame, 2);
      report.info("depth_ms_per_frame_open3d_" + mm, t.open3d_ms_per_frame, 2);
      report.info("depth_cpu_ms_per_frame_adit_" + mm, t.adit_cpu_ms_per_frame, 2);
      report.info("depth_cpu_ms_per_frame_open3d_" + mm, t.open3d_cpu_ms_per_frame, 2);
      report.info("depth_ms_per_frame_open3d_1thread_" + mm, t.open3d_1thread_ms_per_frame, 2);
      report.info(
          "depth_speedup_vs_open3d_best_" + mm,
          std::min(t.open3d_ms_per_frame, t.open3d_1thread_ms_per_frame) / t.adit_ms_per_frame, 2);
      report.atLeast("depth_speedup_vs_open3d_" + mm, t.open3d_ms_per_frame / t.adit_ms_per_frame,
                     2.0, 2);
    }

    if (opt.mesh) {
      benchFullMesh(maps_4mm, opt, report);
      benchMeshDistance(seq, opt, report);
    }
  }
  if (opt.tunnel) benchTunnel(opt, report);
  report.info("load_average_start", load_start, 2);
  report.info("load_average_end", loadAverage(), 2);
  report.print();
  return 0;
}

}  // namespace
}  // namespace adit::bench

int main(int argc, char** argv) { return adit::bench::run(argc, argv); }
