// RGB-D sequences in the Redwood / Open3D layout (e.g. ../shared/data/rgbd_redwood):
//   depth/NNNNN.png          16-bit depth; raw / raw_per_m = metres; 0 = no measurement
//   rgbd.match               "depth/NNNNN.png color/NNNNN.jpg" per line; line k is frame k
//   odometry.log             Redwood log: per frame a line "i j k" and a 4x4 matrix T_W_C
//   trajectory.log           same format (ground truth)
//   camera_primesense.json   Open3D PinholeCameraIntrinsic: width, height, intrinsic_matrix
//                            (3x3, column-major)
// The log matrices map camera coordinates to world coordinates (T_W_C); Open3D's integration
// takes their inverse as its extrinsic.
#pragma once

#include <filesystem>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/mapping/types.hpp"

namespace adit::tracking {

struct RgbdFrame {
  std::filesystem::path depth_path;
  std::vector<std::uint16_t> depth_raw;  // width * height, row-major
  Eigen::Isometry3d T_W_C = Eigen::Isometry3d::Identity();
};

struct RgbdSequence {
  mapping::PinholeIntrinsics intrinsics;
  double raw_per_m = 1000.0;
  std::vector<RgbdFrame> frames;

  // Borrows frame k's depth for mapping::integrateDepth.
  mapping::DepthImageView depthView(std::size_t k) const;
};

struct RgbdLoadOptions {
  std::string pose_log = "odometry.log";
  std::string intrinsics_file = "camera_primesense.json";
  double raw_per_m = 1000.0;
};

// Loads every frame listed in rgbd.match with its pose. Errors (kNotFound, kDataLoss,
// kInvalidArgument) name the file and, where it applies, the line.
StatusOr<RgbdSequence> loadRgbdSequence(const std::filesystem::path& dir,
                                        const RgbdLoadOptions& options = {});

// Reads all 4x4 matrices of a Redwood .log file as written.
StatusOr<std::vector<Eigen::Matrix4d>> readRedwoodLogMatrices(const std::filesystem::path& path);
// The same as rigid transforms, rotations re-orthonormalised (the files carry 6 significant
// digits, which pose validation to 1e-5 may reject).
StatusOr<std::vector<Eigen::Isometry3d>> readRedwoodLog(const std::filesystem::path& path);

}  // namespace adit::tracking
