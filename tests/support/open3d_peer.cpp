// The project's only translation unit that includes Open3D (see open3d_peer.hpp).
#include "support/open3d_peer.hpp"

#include <omp.h>

#include <open3d/camera/PinholeCameraIntrinsic.h>
#include <open3d/geometry/Image.h>
#include <open3d/geometry/RGBDImage.h>
#include <open3d/geometry/TriangleMesh.h>
#include <open3d/io/ImageIO.h>
#include <open3d/pipelines/integration/ScalableTSDFVolume.h>
#include <open3d/pipelines/integration/UniformTSDFVolume.h>
#include <open3d/utility/Logging.h>
#include <cstring>
#include <iomanip>
#include <sstream>

#include "adit/tracking/sources/rgbd_sequence.hpp"

namespace adit::test {

namespace {

namespace integration = open3d::pipelines::integration;

open3d::camera::PinholeCameraIntrinsic toOpen3d(const mapping::PinholeIntrinsics& K) {
  return open3d::camera::PinholeCameraIntrinsic(K.width_px, K.height_px, K.fx_px, K.fy_px, K.cx_px,
                                                K.cy_px);
}

mapping::TriangleMesh fromOpen3d(const open3d::geometry::TriangleMesh& in) {
  mapping::TriangleMesh out;
  out.vertices_W.reserve(in.vertices_.size());
  for (const Eigen::Vector3d& v : in.vertices_) out.vertices_W.push_back(v.cast<float>());
  out.triangles.reserve(in.triangles_.size());
  for (const Eigen::Vector3i& t : in.triangles_) {
    out.triangles.push_back({static_cast<std::uint32_t>(t.x()), static_cast<std::uint32_t>(t.y()),
                             static_cast<std::uint32_t>(t.z())});
  }
  return out;
}

void quietOpen3d() {
  static const bool done = [] {
    open3d::utility::SetVerbosityLevel(open3d::utility::VerbosityLevel::Error);
    return true;
  }();
  (void)done;
}

}  // namespace

void setOpen3dThreads(int threads) { omp_set_num_threads(threads); }

// ---------------------------------------------------------------------------------------------

struct Open3dDepthFrame::Impl {
  open3d::geometry::RGBDImage rgbd;
};

Open3dDepthFrame::Open3dDepthFrame(const mapping::DepthImageView& depth, double max_depth_m)
    : impl_(std::make_unique<Impl>()) {
  open3d::geometry::Image& image = impl_->rgbd.depth_;
  image.Prepare(depth.width_px, depth.height_px, /*num_of_channels=*/1, /*bytes_per_channel=*/4);
  auto* out = reinterpret_cast<float*>(image.data_.data());
  const std::size_t n =
      static_cast<std::size_t>(depth.width_px) * static_cast<std::size_t>(depth.height_px);
  const double inv_scale = 1.0 / depth.raw_per_m;
  for (std::size_t i = 0; i < n; ++i) {
    // As Image::ConvertDepthToFloatImage: raw / scale, zero beyond depth_trunc.
    double d = depth.depth_raw ? static_cast<double>(depth.depth_raw[i]) * inv_scale
                               : static_cast<double>(depth.depth_m[i]);
    if (!(d > 0) || d > max_depth_m) d = 0;
    out[i] = static_cast<float>(d);
  }
}

Open3dDepthFrame::~Open3dDepthFrame() = default;

// ---------------------------------------------------------------------------------------------

struct Open3dScalableTsdf::Impl {
  Impl(double voxel_size_m, double truncation_m)
      : volume(voxel_size_m, truncation_m, integration::TSDFVolumeColorType::NoColor) {}
  integration::ScalableTSDFVolume volume;
};

Open3dScalableTsdf::Open3dScalableTsdf(double voxel_size_m, double truncation_m)
    : impl_(std::make_unique<Impl>(voxel_size_m, truncation_m)) {
  quietOpen3d();
}

Open3dScalableTsdf::~Open3dScalableTsdf() = default;

void Open3dScalableTsdf::integrate(const Open3dDepthFrame& frame,
                                   const mapping::PinholeIntrinsics& intrinsics,
                                   const Eigen::Isometry3d& T_W_C) {
  impl_->volume.Integrate(frame.impl().rgbd, toOpen3d(intrinsics), T_W_C.inverse().matrix());
}

mapping::TriangleMesh Open3dScalableTsdf::extractMesh() {
  return fromOpen3d(*impl_->volume.ExtractTriangleMesh());
}

std::size_t Open3dScalableTsdf::extractMeshVertexCount() {
  return impl_->volume.ExtractTriangleMesh()->vertices_.size();
}

std::size_t Open3dScalableTsdf::unitCount() const { return impl_->volume.volume_units_.size(); }

// ---------------------------------------------------------------------------------------------

mapping::TriangleMesh Open3dUniformResult::cropToVolume(const mapping::TriangleMesh& mesh) const {
  const double half = voxel_size_m / 2;
  const Eigen::Vector3f lo = (origin_W + Eigen::Vector3d::Constant(half)).cast<float>();
  const Eigen::Vector3f hi = (origin_W + Eigen::Vector3d::Constant(length_m - half)).cast<float>();
  auto inside = [&](const Eigen::Vector3f& v) {
    return (v.array() >= lo.array()).all() && (v.array() <= hi.array()).all();
  };
  mapping::TriangleMesh out;
  std::vector<std::uint32_t> remap(mesh.vertices_W.size(), ~0u);
  for (const auto& t : mesh.triangles) {
    if (!inside(mesh.vertices_W[t[0]]) || !inside(mesh.vertices_W[t[1]]) ||
        !inside(mesh.vertices_W[t[2]]))
      continue;
    std::array<std::uint32_t, 3> kept{};
    for (std::size_t c = 0; c < 3; ++c) {
      const std::uint32_t v = t[c];
      if (remap[v] == ~0u) {
        remap[v] = static_cast<std::uint32_t>(out.vertices_W.size());
        out.vertices_W.push_back(mesh.vertices_W[v]);
      }
      kept[c] = remap[v];
    }
    out.triangles.push_back(kept);
  }
  return out;
}

StatusOr<Open3dUniformResult> runOpen3dUniformRealData(const std::filesystem::path& dir,
                                                       const Open3dUniformSettings& settings) {
  quietOpen3d();
  auto log = tracking::readRedwoodLogMatrices(dir / settings.pose_log);
  if (!log) return log.status();
  const open3d::camera::PinholeCameraIntrinsic intrinsic(
      open3d::camera::PinholeCameraIntrinsicParameters::PrimeSenseDefault);
  integration::UniformTSDFVolume volume(settings.length_m, settings.resolution,
                                        settings.sdf_trunc_m,
                                        settings.color ? integration::TSDFVolumeColorType::RGB8
                                                       : integration::TSDFVolumeColorType::NoColor,
                                        settings.origin_W);
  Open3dUniformResult result;
  for (std::size_t i = 0; i < log->size(); ++i) {
    std::ostringstream color_name, depth_name;
    color_name << "color/" << std::setfill('0') << std::setw(5) << i << ".jpg";
    depth_name << "depth/" << std::setfill('0') << std::setw(5) << i << ".png";
    open3d::geometry::Image color, depth;
    if (!open3d::io::ReadImage((dir / color_name.str()).string(), color) || color.IsEmpty())
      return Status(StatusCode::kNotFound, "Open3D cannot read " + color_name.str(),
                    color_name.str());
    if (!open3d::io::ReadImage((dir / depth_name.str()).string(), depth) || depth.IsEmpty())
      return Status(StatusCode::kNotFound, "Open3D cannot read " + depth_name.str(),
                    depth_name.str());
    if (i == 0 && depth.bytes_per_channel_ == 2) {
      result.frame0_depth_raw.resize(static_cast<std::size_t>(depth.width_) *
                                     static_cast<std::size_t>(depth.height_));
      std::memcpy(result.frame0_depth_raw.data(), depth.data_.data(),
                  result.frame0_depth_raw.size() * sizeof(std::uint16_t));
    }
    const auto rgbd = open3d::geometry::RGBDImage::CreateFromColorAndDepth(
        color, depth, settings.depth_scale, settings.depth_trunc_m,
        /*convert_rgb_to_intensity=*/false);
    const Eigen::Matrix4d extrinsic = (*log)[i].inverse();
    volume.Integrate(*rgbd, intrinsic, extrinsic);
  }
  result.mesh = fromOpen3d(*volume.ExtractTriangleMesh());
  result.voxel_size_m = volume.voxel_length_;
  result.origin_W = volume.origin_;
  result.length_m = volume.length_;
  return result;
}

}  // namespace adit::test
