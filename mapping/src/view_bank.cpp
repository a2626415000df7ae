#include "adit/mapping/view_bank.hpp"
#include "adit/mapping/validation.hpp"

#include <algorithm>
#include <cmath>
#include <unordered_map>

#include "volume_impl.hpp"

namespace adit::mapping {

Status VisibleViewsQuery::validate() const {
  if (Status s = validateRigidTransform(T_W_C, "T_W_C"); !s) return s;
  if (intrinsics.width_px <= 0 || intrinsics.height_px <= 0)
    return Status::invalidArgument("intrinsics.width_px", "image size must be positive");
  if (!(intrinsics.fx_px > 0) || !(intrinsics.fy_px > 0) || !std::isfinite(intrinsics.fx_px) ||
      !std::isfinite(intrinsics.fy_px))
    return Status::invalidArgument("intrinsics.fx_px", "focal lengths must be positive");
  if (!(min_range_m >= 0) || !(max_range_m > min_range_m) || !std::isfinite(max_range_m))
    return Status::invalidArgument("max_range_m", "need 0 <= min_range_m < max_range_m, finite");
  if (!(surface_band_voxels > 0))
    return Status::invalidArgument("surface_band_voxels", "must be positive");
  if (occlusion_cell_px < 1) return Status::invalidArgument("occlusion_cell_px", "must be >= 1");
  return Status::ok();
}

StatusOr<std::vector<ViewVotes>> visibleViews(const TsdfVolume& volume,
                                              const VisibleViewsQuery& q) {
  if (Status s = q.validate(); !s) return s;
  const auto& impl = volume.impl();
  const double vs = volume.voxelSize();
  const float band = static_cast<float>(q.surface_band_voxels * vs);
  const Eigen::Isometry3d T_C_W = q.T_W_C.inverse();
  const PinholeIntrinsics& K = q.intrinsics;
  const double leaf_radius = 0.5 * std::sqrt(3.0) * vs * TsdfVolume::kLeafDim;

  struct Candidate {
    float z;
    int cell;
    std::uint16_t mask;
    const std::array<ViewId, TsdfVolume::kViewSlots>* palette;
  };
  std::vector<Candidate> candidates;
  const int cw = (K.width_px + q.occlusion_cell_px - 1) / q.occlusion_cell_px;
  const int ch = (K.height_px + q.occlusion_cell_px - 1) / q.occlusion_cell_px;
  std::vector<float> zbuf(static_cast<std::size_t>(cw) * static_cast<std::size_t>(ch),
                          std::numeric_limits<float>::infinity());

  for (auto leaf = impl.tree().cbeginLeaf(); leaf; ++leaf) {
    // Cull whole leaves by their bounding sphere against range and image.
    const openvdb::Coord o = leaf->origin();
    const Eigen::Vector3d centre_W =
        (Eigen::Vector3d(o.x(), o.y(), o.z()) + Eigen::Vector3d::Constant(3.5)) * vs;
    const Eigen::Vector3d c_C = T_C_W * centre_W;
    if (c_C.z() + leaf_radius < q.min_range_m || c_C.z() - leaf_radius > q.max_range_m) continue;
    if (c_C.z() > leaf_radius) {
      const double slack_u = K.fx_px * leaf_radius / (c_C.z() - leaf_radius);
      const double slack_v = K.fy_px * leaf_radius / (c_C.z() - leaf_radius);
      const double u = K.fx_px * c_C.x() / c_C.z() + K.cx_px,
                   v = K.fy_px * c_C.y() / c_C.z() + K.cy_px;
      if (u < -slack_u || v < -slack_v || u > K.width_px + slack_u || v > K.height_px + slack_v)
        continue;
    }
    const LeafSide& side = impl.side(*leaf);
    const CompactVoxels& voxels = side.voxels;
    std::uint32_t k = 0;
    for (auto it = leaf->cbeginValueOn(); it; ++it, ++k) {
      if (std::abs(voxels.distance()[k]) > band || voxels.weight()[k] < q.min_weight) continue;
      const openvdb::Coord c = it.getCoord();
      const Eigen::Vector3d p_C = T_C_W * (Eigen::Vector3d(c.x(), c.y(), c.z()) * vs);
      if (p_C.z() < q.min_range_m || p_C.z() > q.max_range_m) continue;
      const double u = K.fx_px * p_C.x() / p_C.z() + K.cx_px,
                   v = K.fy_px * p_C.y() / p_C.z() + K.cy_px;
      if (u < -0.5 || v < -0.5 || u >= K.width_px - 0.5 || v >= K.height_px - 0.5) continue;
      const int ui = static_cast<int>(std::lround(u)), vi = static_cast<int>(std::lround(v));
      const int cell = (vi / q.occlusion_cell_px) * cw + ui / q.occlusion_cell_px;
      const auto z = static_cast<float>(p_C.z());
      float& zb = zbuf[static_cast<std::size_t>(cell)];
      zb = std::min(zb, z);
      candidates.push_back({z, cell, voxels.viewMask()[k], &side.palette});
    }
  }

  const float tolerance = static_cast<float>(2 * vs);
  std::unordered_map<ViewId, std::size_t> votes;
  for (const Candidate& c : candidates) {
    if (q.occlusion && c.z > zbuf[static_cast<std::size_t>(c.cell)] + tolerance) continue;
    for (int s = 0; s < TsdfVolume::kViewSlots; ++s)
      if ((c.mask >> s) & 1) ++votes[(*c.palette)[static_cast<std::size_t>(s)]];
  }
  std::vector<ViewVotes> out;
  out.reserve(votes.size());
  for (const auto& [view, n] : votes) out.push_back({view, n});
  std::sort(out.begin(), out.end(), [](const ViewVotes& a, const ViewVotes& b) {
    return a.voxels != b.voxels ? a.voxels > b.voxels : a.view < b.view;
  });
  return out;
}

std::optional<ViewId> closestView(const KeyframeStore& store, std::span<const ViewId> candidates,
                                  const Eigen::Isometry3d& T_W_query,
                                  double rotation_weight_m_per_rad) {
  std::optional<ViewId> best;
  double best_d = std::numeric_limits<double>::infinity();
  for (const ViewId id : candidates) {
    const auto kf = store.get(id);
    if (!kf) continue;
    const double d = poseDistance(kf->T_W_S, T_W_query, rotation_weight_m_per_rad);
    if (d < best_d || (d == best_d && best && id < *best)) {
      best_d = d;
      best = id;
    }
  }
  return best;
}

}  // namespace adit::mapping
