// Open3D 0.16 (the peer) behind a light header: tests and benches run Open3D's TSDF volumes
// side by side with adit without including Open3D's headers, which are slow to compile.
// open3d_peer.cpp is the only translation unit of the project that includes them.
//
// Open3D's conventions, which differ from adit's and matter when comparing results:
//   * extrinsic = T_C_W (world to camera); this wrapper takes T_W_C like adit and inverts it;
//   * voxel (i, j, k) of a UniformTSDFVolume with origin o is centred at
//     o + (i + 0.5, j + 0.5, k + 0.5) * voxel_length (adit: (i, j, k) * voxel_size), and the
//     volume covers [o, o + length)^3 only;
//   * the signed distance is measured along the pixel's ray, (d - z) * |K^-1 (u, v, 1)|,
//     every voxel in front of the surface is updated (tsdf clamped to +1: implicit space
//     carving), the pixel is the nearest one, weights are 1 per frame.
//
// ABI: our code is built for x86-64-v3 (cmake/AditTarget.cmake), Debian's libOpen3D for the
// x86-64 baseline, and Eigen's fixed-size vectorisable types (Matrix4d, Isometry3d) are 32-byte
// aligned with AVX but 16-byte aligned without. Passing them to Open3D by reference is safe
// (32-byte alignment satisfies 16); Open3D classes that *contain* such members would not have
// the same layout on both sides, so this wrapper uses none of them (only Image, RGBDImage,
// PinholeCameraIntrinsic, the TSDF volumes and TriangleMesh).
#pragma once

#include <Eigen/Geometry>
#include <filesystem>
#include <memory>

#include "adit/mapping/mesh.hpp"
#include "adit/mapping/status.hpp"
#include "adit/mapping/types.hpp"

namespace adit::test {

// Sets the OpenMP thread count that Open3D uses (process-wide).
void setOpen3dThreads(int threads);

// A depth image converted into Open3D's RGBDImage (float metres, depths beyond
// max_depth_m zeroed, as RGBDImage::CreateFromColorAndDepth does), without colour.
class Open3dDepthFrame {
 public:
  Open3dDepthFrame(const mapping::DepthImageView& depth, double max_depth_m);
  ~Open3dDepthFrame();
  Open3dDepthFrame(const Open3dDepthFrame&) = delete;
  Open3dDepthFrame& operator=(const Open3dDepthFrame&) = delete;

  struct Impl;
  const Impl& impl() const { return *impl_; }

 private:
  std::unique_ptr<Impl> impl_;
};

// open3d::pipelines::integration::ScalableTSDFVolume without colour (16^3 voxel units,
// depth sampling stride 4: Open3D's defaults).
class Open3dScalableTsdf {
 public:
  Open3dScalableTsdf(double voxel_size_m, double truncation_m);
  ~Open3dScalableTsdf();
  Open3dScalableTsdf(const Open3dScalableTsdf&) = delete;
  Open3dScalableTsdf& operator=(const Open3dScalableTsdf&) = delete;

  void integrate(const Open3dDepthFrame& frame, const mapping::PinholeIntrinsics& intrinsics,
                 const Eigen::Isometry3d& T_W_C);
  // ExtractTriangleMesh, converted to adit's mesh type (the conversion is not Open3D's
  // work; a bench times extractMeshVertexCount).
  mapping::TriangleMesh extractMesh();
  // ExtractTriangleMesh only; returns the vertex count (for timing).
  std::size_t extractMeshVertexCount();
  std::size_t unitCount() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// Open3D's test "UniformTSDFVolume.RealData" step by step: images read with Open3D's own io,
// RGBDImage::CreateFromColorAndDepth(color, depth, depth_scale, depth_trunc, false),
// UniformTSDFVolume(length, resolution, sdf_trunc, RGB8) at origin 0, extrinsic = inverse
// of each log matrix, ExtractTriangleMesh.
struct Open3dUniformSettings {
  double length_m = 4.0;
  int resolution = 100;
  double sdf_trunc_m = 0.04;
  double depth_scale = 1000.0;
  double depth_trunc_m = 4.0;
  std::string pose_log = "odometry.log";
  // Corner of the volume. Open3D's test uses 0; -voxel/2 puts Open3D's voxel centres on
  // adit's ((i, j, k) * voxel), so both sample the same points.
  Eigen::Vector3d origin_W = Eigen::Vector3d::Zero();
  bool color = true;  // RGB8 as in Open3D's test (colour does not change the geometry)
};

struct Open3dUniformResult {
  mapping::TriangleMesh mesh;
  double voxel_size_m = 0;
  Eigen::Vector3d origin_W = Eigen::Vector3d::Zero();  // corner of the volume
  double length_m = 0;
  // Depth of frame 0 as Open3D decoded it (uint16 raw), to cross-check adit's loader.
  std::vector<std::uint16_t> frame0_depth_raw;

  // The triangles of `mesh` whose three vertices lie where this volume can place a vertex:
  // between its first and last voxel centres, [origin + vl/2, origin + length - vl/2]^3.
  // Unused vertices are dropped; normals are not kept.
  mapping::TriangleMesh cropToVolume(const mapping::TriangleMesh& mesh) const;
};

StatusOr<Open3dUniformResult> runOpen3dUniformRealData(const std::filesystem::path& redwood_dir,
                                                       const Open3dUniformSettings& settings = {});

}  // namespace adit::test
