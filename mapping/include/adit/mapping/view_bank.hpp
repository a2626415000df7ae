// View-bank queries (002_520b8a1c6b683a35.txt Sect. IV-A): which views saw the surface that a
// camera at a given pose should see, and which of them is closest in pose -- the reference
// view for data association.
//
// All functions are readers of the volume (see tsdf_volume.hpp for the threading rule).
#pragma once

#include <optional>
#include <span>

#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/tsdf_volume.hpp"

namespace adit::mapping {

struct VisibleViewsQuery {
  Eigen::Isometry3d T_W_C = Eigen::Isometry3d::Identity();  // camera: x right, y down, z forward
  PinholeIntrinsics intrinsics;
  double min_range_m = 0.1;
  double max_range_m = 20.0;  // along the optical axis
  // A voxel is a surface voxel when |distance| <= surface_band_voxels * voxel size and its
  // weight is at least min_weight.
  double surface_band_voxels = 1.0;
  float min_weight = 1.0f;
  // Hide surface voxels behind nearer surface (z-buffer at 1/occlusion_cell_px resolution,
  // with a tolerance of two voxels).
  bool occlusion = true;
  int occlusion_cell_px = 4;

  Status validate() const;
};

struct ViewVotes {
  ViewId view = kNoView;
  std::size_t voxels = 0;  // visible surface voxels that recorded the view
};

// Views recorded in the visible surface voxels, most voxels first (ties: smaller id).
StatusOr<std::vector<ViewVotes>> visibleViews(const TsdfVolume& volume,
                                              const VisibleViewsQuery& query);

// Among `candidates`, the keyframe whose pose is closest to T_W_query (poseDistance).
// nullopt when no candidate is in the store.
std::optional<ViewId> closestView(const KeyframeStore& store, std::span<const ViewId> candidates,
                                  const Eigen::Isometry3d& T_W_query,
                                  double rotation_weight_m_per_rad = 0.5);

}  // namespace adit::mapping
