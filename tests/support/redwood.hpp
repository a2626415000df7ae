// Loader for the Redwood RGB-D frames in ../shared/data/rgbd_redwood (Open3D's test data
// examples/test_data/RGBD, see shared/data/README.md):
//   depth/NNNNN.png          16-bit depth, raw / 1000 = metres (0 = no measurement)
//   rgbd.match               "depth/NNNNN.png color/NNNNN.jpg" per line: frame k of the
//                            sequence is line k; its pose is block k of the log
//   odometry.log             Redwood log: per frame a metadata line "i j k" and a 4x4 matrix
//   trajectory.log           (same format; a different, ground-truth trajectory)
//   camera_primesense.json   {"width", "height", "intrinsic_matrix": 3x3 column-major}
//
// Pose convention: a log matrix maps camera coordinates to world coordinates, i.e. it is
// T_W_C. Open3D's own test (tests/pipelines/integration/UniformTSDFVolume.cpp) reads the
// matrices as they are and passes their inverse as its "extrinsic" (T_C_W); adit's
// integrateDepth takes T_W_C, so the log matrix is used unchanged.
#pragma once

#include <Eigen/Geometry>
#include <array>
#include <cstdint>
#include <filesystem>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/mapping/types.hpp"

namespace adit::test {

// One block of a Redwood .log file.
struct RedwoodLogEntry {
  std::array<int, 3> metadata{};  // "i j k" as written (for a trajectory: frame, frame, frame+1)
  Eigen::Matrix4d T_W_C = Eigen::Matrix4d::Identity();
};

// Reads every block of a Redwood .log file. Errors name the file and line.
StatusOr<std::vector<RedwoodLogEntry>> readRedwoodLog(const std::filesystem::path& path);

// Reads camera_primesense.json (Open3D's PinholeCameraIntrinsic JSON).
StatusOr<mapping::PinholeIntrinsics> readRedwoodIntrinsics(const std::filesystem::path& path);

struct RedwoodFrame {
  std::filesystem::path depth_path;
  std::filesystem::path color_path;
  std::vector<std::uint16_t> depth_raw;  // width_px * height_px, row-major
  Eigen::Isometry3d T_W_C = Eigen::Isometry3d::Identity();
};

struct RedwoodSequence {
  mapping::PinholeIntrinsics intrinsics;
  double raw_per_m = 1000.0;
  std::vector<RedwoodFrame> frames;

  // A view of frame k's depth for adit's integrateDepth (borrows the frame's buffer).
  mapping::DepthImageView depthView(std::size_t k) const;
};

struct RedwoodLoadOptions {
  std::string pose_log = "odometry.log";  // or "trajectory.log"
  double raw_per_m = 1000.0;              // depth scale of the PNGs
};

// Loads the frames listed in <dir>/rgbd.match with their poses and the intrinsics. Fails
// when the log has fewer blocks than rgbd.match has lines, or a depth PNG is not 16-bit
// single-channel of the intrinsics' size.
StatusOr<RedwoodSequence> loadRedwood(const std::filesystem::path& dir,
                                      const RedwoodLoadOptions& options = {});

// Orthonormalises the rotation of a log matrix (they are written with 6 digits, which
// integrators that validate poses to 1e-5 may reject).
Eigen::Isometry3d toIsometry(const Eigen::Matrix4d& T);

}  // namespace adit::test
