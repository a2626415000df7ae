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

LeafSide& TsdfVolume::Impl::attachSide(VoxelLeaf& leaf) {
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
  auto& t = tree();
  if (const VoxelLeaf* leaf = t.probeConstLeaf(origin)) {
    if (leaf->transientData() != 0) {
      sides[leaf->transientData() - 1].reset();  // frees its storage now
      free_sides.push_back(leaf->transientData() - 1);
    }
  }
  // Replacing the leaf by an inactive tile deletes it.
  t.addTile(/*level=*/1, origin, false, /*active=*/false);
}

std::uint16_t paletteFindBit(const std::array<ViewId, TsdfVolume::kViewSlots>& palette,
                             ViewId view) {
  for (int s = 0; s < TsdfVolume::kViewSlots; ++s)
    if (palette[static_cast<std::size_t>(s)] == view) return static_cast<std::uint16_t>(1u << s);
  return 0;
}

std::uint16_t paletteSlotBit(LeafSide& side, ViewId view) {
  auto& palette = side.palette;
  if (view == kNoView) return 0;
  if (const std::uint16_t bit = paletteFindBit(palette, view)) return bit;
  for (int s = 0; s < TsdfVolume::kViewSlots; ++s) {
    if (palette[static_cast<std::size_t>(s)] == kNoView) {
      palette[static_cast<std::size_t>(s)] = view;
      side.slot_refs[static_cast<std::size_t>(s)] = 0;
      return static_cast<std::uint16_t>(1u << s);
    }
  }
  // Full: evict the least referenced slot (ties: the oldest view id). See volume_impl.hpp.
  int victim = 0;
  for (int s = 1; s < TsdfVolume::kViewSlots; ++s) {
    const auto si = static_cast<std::size_t>(s), vi = static_cast<std::size_t>(victim);
    const auto& refs = side.slot_refs;
    if (refs[si] < refs[vi] || (refs[si] == refs[vi] && palette[si] < palette[vi])) victim = s;
  }
  const auto bit = static_cast<std::uint16_t>(1u << victim);
  const auto keep = static_cast<std::uint16_t>(~bit);
  std::uint16_t* masks = side.voxels.viewMask();
  for (std::uint32_t i = 0; i < side.voxels.size(); ++i)
    masks[i] = static_cast<std::uint16_t>(masks[i] & keep);
  palette[static_cast<std::size_t>(victim)] = view;
  side.slot_refs[static_cast<std::size_t>(victim)] = 0;
  return bit;
}

void recountSlotRefs(LeafSide& side) {
  side.slot_refs.fill(0);
  const std::uint16_t* masks = side.voxels.viewMask();
  for (std::uint32_t i = 0; i < side.voxels.size(); ++i)
    for (std::uint32_t m = masks[i]; m; m &= m - 1)
      ++side.slot_refs[static_cast<std::size_t>(std::countr_zero(m))];
}

StatusOr<std::unique_ptr<TsdfVolume>> TsdfVolume::create(const VolumeConfig& config) {
  if (Status s = config.validate(); !s) return s;
  return std::make_unique<TsdfVolume>(config);
}

TsdfVolume::TsdfVolume(const VolumeConfig& config)
    : config_(config), impl_(std::make_unique<Impl>()) {
  if (Status s = config.validate(); !s) throw std::invalid_argument(s.toString());
  initOpenVdbOnce();
  impl_->grid = VoxelGrid::create(false);
  impl_->grid->setTransform(openvdb::math::Transform::createLinearTransform(config.voxel_size_m));
  impl_->grid->setName("voxels");
  impl_->background_distance = static_cast<float>(config.truncation_m);
}

TsdfVolume::TsdfVolume(const TsdfVolume& other)
    : config_(other.config_), impl_(std::make_unique<Impl>()) {
  impl_->grid = other.impl_->grid->deepCopy();  // leaves keep their transient index
  impl_->background_distance = other.impl_->background_distance;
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
  const VoxelLeaf* leaf = impl_->tree().probeConstLeaf(c);
  if (!leaf) return std::nullopt;
  const auto offset = VoxelLeaf::coordToOffset(c);
  if (!leaf->isValueOn(offset)) return std::nullopt;
  const CompactVoxels& v = impl_->side(*leaf).voxels;
  const std::uint32_t k = activeRank(leaf->getValueMask(), offset);
  return VoxelState{v.distance()[k], v.weight()[k]};
}

std::optional<double> TsdfVolume::sampleDistance(const Eigen::Vector3d& p_W,
                                                 float min_weight) const {
  const ConstVoxelAccessor acc(impl_->tree());
  FieldSample sample;
  if (!sampleField(acc, *impl_, config_.voxel_size_m, min_weight, p_W, sample)) return std::nullopt;
  return sample.distance_m;
}

bool sampleField(const ConstVoxelAccessor& acc, const TsdfVolume::Impl& impl, double voxel_size,
                 float min_weight, const Eigen::Vector3d& p_W, FieldSample& out) {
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
    const VoxelLeaf* leaf = acc.probeConstLeaf(c);
    if (!leaf) return false;
    const openvdb::Index offset = VoxelLeaf::coordToOffset(c);
    if (!leaf->isValueOn(offset)) return false;
    const CompactVoxels& v = impl.side(*leaf).voxels;
    const std::uint32_t k = activeRank(leaf->getValueMask(), offset);
    const float w = v.weight()[k];
    if (!(w > 0) || w < min_weight) return false;
    d[static_cast<std::size_t>(corner)] = v.distance()[k];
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
  const VoxelLeaf* leaf = impl_->tree().probeConstLeaf(c);
  if (!leaf) return views;
  const auto offset = VoxelLeaf::coordToOffset(c);
  if (!leaf->isValueOn(offset)) return views;
  const LeafSide& side = impl_->side(*leaf);
  const std::uint16_t mask = side.voxels.viewMask()[activeRank(leaf->getValueMask(), offset)];
  for (int s = 0; s < kViewSlots; ++s)
    if ((mask >> s) & 1) views.push_back(side.palette[static_cast<std::size_t>(s)]);
  std::sort(views.begin(), views.end());
  return views;
}

std::optional<VoxelPlane> TsdfVolume::planeAt(const VoxelIndex& ijk) const {
  const openvdb::Coord c(ijk.x(), ijk.y(), ijk.z());
  const VoxelLeaf* leaf = impl_->tree().probeConstLeaf(c);
  if (!leaf) return std::nullopt;
  const auto offset = static_cast<std::uint16_t>(VoxelLeaf::coordToOffset(c));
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
  return static_cast<std::size_t>(impl_->tree().activeVoxelCount());
}

std::size_t TsdfVolume::blockCount() const { return impl_->tree().leafCount(); }

std::vector<BlockIndex> TsdfVolume::blocks() const {
  std::vector<BlockIndex> out;
  out.reserve(blockCount());
  for (auto it = impl_->tree().cbeginLeaf(); it; ++it) out.push_back(toBlockIndex(it->origin()));
  std::sort(out.begin(), out.end());
  return out;
}

MemoryUsage TsdfVolume::memoryUsage() const {
  MemoryUsage m;
  // Topology tree, plus per leaf its side block's fixed part and the observed voxels'
  // distances (the distance is what the tree stood for); weights and view masks separately.
  m.tree_bytes = static_cast<std::size_t>(impl_->tree().memUsage());
  // The allocator's per-block overhead (glibc: an 8-byte header, 16-byte granules).
  constexpr std::size_t kMallocOverhead = 16;
  for (auto it = impl_->tree().cbeginLeaf(); it; ++it) {
    const LeafSide& side = impl_->side(*it);
    const std::size_t cap = side.voxels.heapBytes() / CompactVoxels::kBytesPerVoxel;
    m.tree_bytes += sizeof(CompactVoxels) + (cap ? kMallocOverhead : 0) + cap * sizeof(float);
    m.weight_bytes += cap * sizeof(float);
    m.view_bank_bytes +=
        cap * sizeof(std::uint16_t) + sizeof(LeafSide::palette) + sizeof(LeafSide::slot_refs);
    m.moment_bytes +=
        side.moments.capacity() * sizeof(VoxelMoments) + sizeof(std::vector<VoxelMoments>);
  }
  return m;
}

void TsdfVolume::forEachObservedVoxel(
    const std::function<void(const VoxelIndex&, const VoxelState&)>& f) const {
  for (auto leaf = impl_->tree().cbeginLeaf(); leaf; ++leaf) {
    const CompactVoxels& voxels = impl_->side(*leaf).voxels;
    std::uint32_t k = 0;
    for (auto v = leaf->cbeginValueOn(); v; ++v, ++k) {
      const openvdb::Coord c = v.getCoord();
      f(VoxelIndex(c.x(), c.y(), c.z()), VoxelState{voxels.distance()[k], voxels.weight()[k]});
    }
  }
}

}  // namespace adit::mapping
