#include "adit/mapping/tsdf_volume.hpp"

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <bit>
#include <cmath>
#include <stdexcept>

#include "volume_impl.hpp"

namespace adit::mapping {

namespace {

// OpenVDB's registry is process-global; initialising it more than once is harmless.
void initOpenVdbOnce() {
  static const bool done = [] {
    openvdb::initialize();
    return true;
  }();
  (void)done;
}

bool finitePositive(double v) { return std::isfinite(v) && v > 0; }

}  // namespace

Status VolumeConfig::validate() const {
  if (!finitePositive(voxel_size_m))
    return Status::invalidArgument("voxel_size_m", "must be a positive finite number");
  if (voxel_size_m < 1e-5)
    return Status::invalidArgument("voxel_size_m", "must be at least 0.01 mm");
  if (!finitePositive(truncation_m))
    return Status::invalidArgument("truncation_m", "must be a positive finite number");
  if (truncation_m < voxel_size_m)
    return Status::invalidArgument("truncation_m",
                                   "must be at least voxel_size_m (the band must contain a voxel)");
  if (truncation_m > 64 * voxel_size_m)
    return Status::invalidArgument("truncation_m", "must be at most 64 voxels");
  if (!(max_weight > 0) || std::isnan(max_weight))
    return Status::invalidArgument("max_weight", "must be positive");
  return Status::ok();
}

LeafSide& TsdfVolume::Impl::attachSide(DistanceLeaf& leaf) {
  std::uint32_t index;
  if (!free_sides.empty()) {
    index = free_sides.back();
    free_sides.pop_back();
    sides[index].reset();
  } else {
    index = static_cast<std::uint32_t>(sides.size());
    sides.emplace_back();
  }
  leaf.setTransientData(index + 1);
  return sides[index];
}

void TsdfVolume::Impl::removeLeaf(const openvdb::Coord& origin) {
  auto& tree = distance->tree();
  if (const DistanceLeaf* leaf = tree.probeConstLeaf(origin)) {
    if (leaf->transientData() != 0) free_sides.push_back(leaf->transientData() - 1);
  }
  // Replacing the leaf by an inactive background tile deletes it.
  tree.addTile(/*level=*/1, origin, distance->background(), /*active=*/false);
}

std::uint16_t paletteFindBit(const LeafSide& side, ViewId view) {
  for (int s = 0; s < TsdfVolume::kViewSlots; ++s)
    if (side.palette[static_cast<std::size_t>(s)] == view)
      return static_cast<std::uint16_t>(1u << s);
  return 0;
}

std::uint16_t paletteSlotBit(LeafSide& side, ViewId view) {
  if (view == kNoView) return 0;
  if (const std::uint16_t bit = paletteFindBit(side, view)) return bit;
  for (int s = 0; s < TsdfVolume::kViewSlots; ++s) {
    if (side.palette[static_cast<std::size_t>(s)] == kNoView) {
      side.palette[static_cast<std::size_t>(s)] = view;
      return static_cast<std::uint16_t>(1u << s);
    }
  }
  // Full: evict the least referenced slot (ties: the oldest view id). See volume_impl.hpp.
  std::array<int, TsdfVolume::kViewSlots> refs{};
  for (const std::uint16_t mask : side.view_mask)
    for (int s = 0; s < TsdfVolume::kViewSlots; ++s)
      refs[static_cast<std::size_t>(s)] += (mask >> s) & 1;
  int victim = 0;
  for (int s = 1; s < TsdfVolume::kViewSlots; ++s) {
    const auto si = static_cast<std::size_t>(s), vi = static_cast<std::size_t>(victim);
    if (refs[si] < refs[vi] || (refs[si] == refs[vi] && side.palette[si] < side.palette[vi]))
      victim = s;
  }
  const auto bit = static_cast<std::uint16_t>(1u << victim);
  for (std::uint16_t& mask : side.view_mask) mask = static_cast<std::uint16_t>(mask & ~bit);
  side.palette[static_cast<std::size_t>(victim)] = view;
  return bit;
}

StatusOr<std::unique_ptr<TsdfVolume>> TsdfVolume::create(const VolumeConfig& config) {
  if (Status s = config.validate(); !s) return s;
  return std::make_unique<TsdfVolume>(config);
}

TsdfVolume::TsdfVolume(const VolumeConfig& config)
    : config_(config), impl_(std::make_unique<Impl>()) {
  if (Status s = config.validate(); !s) throw std::invalid_argument(s.toString());
  initOpenVdbOnce();
  impl_->distance = DistanceGrid::create(static_cast<float>(config.truncation_m));
  impl_->distance->setTransform(
      openvdb::math::Transform::createLinearTransform(config.voxel_size_m));
  impl_->distance->setGridClass(openvdb::GRID_LEVEL_SET);
  impl_->distance->setName("distance");
}

TsdfVolume::TsdfVolume(const TsdfVolume& other)
    : config_(other.config_), impl_(std::make_unique<Impl>()) {
  impl_->distance = other.impl_->distance->deepCopy();  // leaves keep their transient index
  impl_->sides = other.impl_->sides;
  impl_->free_sides = other.impl_->free_sides;
}

TsdfVolume::~TsdfVolume() = default;

VoxelIndex TsdfVolume::voxelIndexOf(const Eigen::Vector3d& p_W) const {
  const Eigen::Vector3d q = p_W / config_.voxel_size_m;
  return {static_cast<int>(std::lround(q.x())), static_cast<int>(std::lround(q.y())),
          static_cast<int>(std::lround(q.z()))};
}

Eigen::Vector3d TsdfVolume::voxelCenter(const VoxelIndex& ijk) const {
  return ijk.cast<double>() * config_.voxel_size_m;
}

BlockIndex TsdfVolume::blockOf(const VoxelIndex& ijk) {
  return {ijk.x() & ~(kLeafDim - 1), ijk.y() & ~(kLeafDim - 1), ijk.z() & ~(kLeafDim - 1)};
}

std::optional<VoxelState> TsdfVolume::voxel(const VoxelIndex& ijk) const {
  const openvdb::Coord c(ijk.x(), ijk.y(), ijk.z());
  const DistanceLeaf* leaf = impl_->distance->tree().probeConstLeaf(c);
  if (!leaf) return std::nullopt;
  const auto offset = DistanceLeaf::coordToOffset(c);
  if (!leaf->isValueOn(offset)) return std::nullopt;
  return VoxelState{leaf->getValue(offset), impl_->side(*leaf).weight[offset]};
}

std::optional<double> TsdfVolume::sampleDistance(const Eigen::Vector3d& p_W,
                                                 float min_weight) const {
  const openvdb::tree::ValueAccessor<const DistanceTree> acc(impl_->distance->tree());
  FieldSample sample;
  if (!sampleField(acc, *impl_, config_.voxel_size_m, min_weight, p_W, sample)) return std::nullopt;
  return sample.distance_m;
}

bool sampleField(const openvdb::tree::ValueAccessor<const DistanceTree>& acc,
                 const TsdfVolume::Impl& impl, double voxel_size, float min_weight,
                 const Eigen::Vector3d& p_W, FieldSample& out) {
  const Eigen::Vector3d q = p_W / voxel_size;
  const Eigen::Vector3d f = q.array().floor();
  const Eigen::Vector3d t = q - f;
  // Outside the index range of the tree the point cannot be observed.
  if (!(f.cwiseAbs().maxCoeff() < 1e9)) return false;
  const Eigen::Vector3i base = f.cast<int>();
  std::array<double, 8> d{};
  for (int corner = 0; corner < 8; ++corner) {
    const openvdb::Coord c(base.x() + ((corner >> 2) & 1), base.y() + ((corner >> 1) & 1),
                           base.z() + (corner & 1));
    const DistanceLeaf* leaf = acc.probeConstLeaf(c);
    if (!leaf) return false;
    const openvdb::Index offset = DistanceLeaf::coordToOffset(c);
    if (!leaf->isValueOn(offset)) return false;
    const float w = impl.side(*leaf).weight[offset];
    if (!(w > 0) || w < min_weight) return false;
    d[static_cast<std::size_t>(corner)] = leaf->getValue(offset);
  }
  auto at = [&](int x, int y, int z) {
    return d[static_cast<std::size_t>((x << 2) | (y << 1) | z)];
  };
  // Interpolate along z, then y, then x; derivatives of the same polynomial.
  const double c00 = at(0, 0, 0) + t.z() * (at(0, 0, 1) - at(0, 0, 0));
  const double c01 = at(0, 1, 0) + t.z() * (at(0, 1, 1) - at(0, 1, 0));
  const double c10 = at(1, 0, 0) + t.z() * (at(1, 0, 1) - at(1, 0, 0));
  const double c11 = at(1, 1, 0) + t.z() * (at(1, 1, 1) - at(1, 1, 0));
  const double c0 = c00 + t.y() * (c01 - c00);
  const double c1 = c10 + t.y() * (c11 - c10);
  out.distance_m = c0 + t.x() * (c1 - c0);
  const double gx = c1 - c0;
  const double gy = (1 - t.x()) * (c01 - c00) + t.x() * (c11 - c10);
  auto dz = [&](int x, int y) { return at(x, y, 1) - at(x, y, 0); };
  const double gz = (1 - t.x()) * ((1 - t.y()) * dz(0, 0) + t.y() * dz(0, 1)) +
                    t.x() * ((1 - t.y()) * dz(1, 0) + t.y() * dz(1, 1));
  out.gradient = Eigen::Vector3d(gx, gy, gz) / voxel_size;
  return true;
}

std::vector<ViewId> TsdfVolume::viewsAt(const VoxelIndex& ijk) const {
  std::vector<ViewId> views;
  const openvdb::Coord c(ijk.x(), ijk.y(), ijk.z());
  const DistanceLeaf* leaf = impl_->distance->tree().probeConstLeaf(c);
  if (!leaf) return views;
  const auto offset = DistanceLeaf::coordToOffset(c);
  if (!leaf->isValueOn(offset)) return views;
  const LeafSide& side = impl_->side(*leaf);
  const std::uint16_t mask = side.view_mask[offset];
  for (int s = 0; s < kViewSlots; ++s)
    if ((mask >> s) & 1) views.push_back(side.palette[static_cast<std::size_t>(s)]);
  std::sort(views.begin(), views.end());
  return views;
}

std::optional<VoxelPlane> TsdfVolume::planeAt(const VoxelIndex& ijk) const {
  const openvdb::Coord c(ijk.x(), ijk.y(), ijk.z());
  const DistanceLeaf* leaf = impl_->distance->tree().probeConstLeaf(c);
  if (!leaf) return std::nullopt;
  const auto offset = static_cast<std::uint16_t>(DistanceLeaf::coordToOffset(c));
  const auto& moments = impl_->side(*leaf).moments;
  const auto it =
      std::lower_bound(moments.begin(), moments.end(), offset,
                       [](const VoxelMoments& m, std::uint16_t o) { return m.offset < o; });
  if (it == moments.end() || it->offset != offset || it->weight <= 0) return std::nullopt;
  // Plane from the weighted scatter matrix of the points (002 Sect. III: the voxel's points
  // give a plane whose smallest-eigenvalue direction is the normal).
  const double w = it->weight;
  const Eigen::Vector3d mean(it->sum[0] / w, it->sum[1] / w, it->sum[2] / w);
  Eigen::Matrix3d scatter;
  scatter << it->sum_sq[0], it->sum_sq[1], it->sum_sq[2], it->sum_sq[1], it->sum_sq[3],
      it->sum_sq[4], it->sum_sq[2], it->sum_sq[4], it->sum_sq[5];
  const Eigen::Matrix3d cov = scatter / w - mean * mean.transpose();
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(cov);
  const Eigen::Vector3d ev = eig.eigenvalues().cwiseMax(0.0);  // ascending
  VoxelPlane plane;
  plane.centroid_W = voxelCenter(ijk) + mean;
  plane.normal_W = eig.eigenvectors().col(0).normalized();
  plane.eigenvalues_m2 = Eigen::Vector3d(ev(2), ev(1), ev(0));
  plane.rms_to_plane_m = std::sqrt(ev(0));
  plane.planarity = ev(1) > 0 ? 1.0 - ev(0) / ev(1) : 0.0;
  plane.weight = w;
  return plane;
}

std::size_t TsdfVolume::observedVoxelCount() const {
  return static_cast<std::size_t>(impl_->distance->tree().activeVoxelCount());
}

std::size_t TsdfVolume::blockCount() const { return impl_->distance->tree().leafCount(); }

std::vector<BlockIndex> TsdfVolume::blocks() const {
  std::vector<BlockIndex> out;
  out.reserve(blockCount());
  for (auto it = impl_->distance->tree().cbeginLeaf(); it; ++it)
    out.push_back(toBlockIndex(it->origin()));
  std::sort(out.begin(), out.end());
  return out;
}

MemoryUsage TsdfVolume::memoryUsage() const {
  MemoryUsage m;
  m.tree_bytes = static_cast<std::size_t>(impl_->distance->tree().memUsage());
  const std::size_t leaves = blockCount();
  m.weight_bytes = leaves * sizeof(LeafSide::weight);
  m.view_bank_bytes = leaves * (sizeof(LeafSide::view_mask) + sizeof(LeafSide::palette));
  for (auto it = impl_->distance->tree().cbeginLeaf(); it; ++it)
    m.moment_bytes += impl_->side(*it).moments.capacity() * sizeof(VoxelMoments) +
                      sizeof(std::vector<VoxelMoments>);
  return m;
}

void TsdfVolume::forEachObservedVoxel(
    const std::function<void(const VoxelIndex&, const VoxelState&)>& f) const {
  for (auto leaf = impl_->distance->tree().cbeginLeaf(); leaf; ++leaf) {
    const LeafSide& side = impl_->side(*leaf);
    for (auto v = leaf->cbeginValueOn(); v; ++v) {
      const openvdb::Coord c = v.getCoord();
      f(VoxelIndex(c.x(), c.y(), c.z()), VoxelState{*v, side.weight[v.pos()]});
    }
  }
}

}  // namespace adit::mapping
