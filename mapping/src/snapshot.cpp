#include "adit/mapping/snapshot.hpp"

#include <openvdb/io/File.h>

#include <filesystem>

#include "file_util.hpp"
#include "volume_impl.hpp"

namespace adit::mapping {

namespace {

constexpr int kFormatVersion = 1;

using Int32Grid = openvdb::Int32Grid;
using Int64Grid = openvdb::Int64Grid;
using Vec3SGrid = openvdb::Vec3SGrid;

template <class GridT>
typename GridT::Ptr makeGrid(const char* name, const openvdb::math::Transform::Ptr& xform,
                             typename GridT::ValueType background) {
  auto g = GridT::create(background);
  g->setName(name);
  g->setTransform(xform->copy());
  return g;
}

template <class GridT>
typename GridT::Ptr findGrid(const openvdb::GridPtrVecPtr& grids, const std::string& name) {
  for (const auto& g : *grids)
    if (g->getName() == name) return openvdb::gridPtrCast<GridT>(g);
  return nullptr;
}

// Palette slot s of the leaf at `origin` is stored inside that leaf, at (0, s / 8, s % 8).
openvdb::Coord paletteCoord(const openvdb::Coord& origin, int s) {
  return origin.offsetBy(0, s / 8, s % 8);
}

}  // namespace

std::string keyframesPathFor(const std::string& vdb_path) {
  std::filesystem::path p(vdb_path);
  p.replace_extension(".keyframes");
  return p.string();
}

Status writeSnapshot(const TsdfVolume& volume, const KeyframeStore* keyframes,
                     const std::string& vdb_path, const SnapshotMetadata& metadata) {
  const auto& impl = volume.impl();
  const auto xform = impl.grid->transformPtr();
  // The distance becomes a standard level-set FloatGrid (unobserved voxels of a leaf read
  // +truncation, inactive), the side data grids of the same topology.
  auto distance = makeGrid<openvdb::FloatGrid>("distance", xform, impl.background());
  distance->setGridClass(openvdb::GRID_LEVEL_SET);
  auto weight = makeGrid<openvdb::FloatGrid>("weight", xform, 0.0f);
  auto view_mask = makeGrid<Int32Grid>("view_mask", xform, 0);
  auto palette = makeGrid<Int64Grid>("view_palette", xform, 0);
  auto m_weight = makeGrid<openvdb::FloatGrid>("moment_weight", xform, 0.0f);
  auto m_sum = makeGrid<Vec3SGrid>("moment_sum", xform, openvdb::Vec3s(0.0f));
  auto m_sq_a = makeGrid<Vec3SGrid>("moment_sq_a", xform, openvdb::Vec3s(0.0f));
  auto m_sq_b = makeGrid<Vec3SGrid>("moment_sq_b", xform, openvdb::Vec3s(0.0f));
  {
    openvdb::tree::ValueAccessor<openvdb::FloatTree> da(distance->tree());
    auto wa = weight->getAccessor();
    auto ma = view_mask->getAccessor();
    auto pa = palette->getAccessor();
    auto mwa = m_weight->getAccessor();
    auto msa = m_sum->getAccessor();
    auto mqa = m_sq_a->getAccessor();
    auto mqb = m_sq_b->getAccessor();
    for (auto leaf = impl.tree().cbeginLeaf(); leaf; ++leaf) {
      const LeafSide& side = impl.side(*leaf);
      const CompactVoxels& voxels = side.voxels;
      openvdb::FloatTree::LeafNodeType* dleaf = da.touchLeaf(leaf->origin());
      std::uint32_t k = 0;
      for (auto it = leaf->cbeginValueOn(); it; ++it, ++k) {
        const openvdb::Coord c = it.getCoord();
        dleaf->setValueOn(it.pos(), voxels.distance()[k]);
        wa.setValue(c, voxels.weight()[k]);
        ma.setValue(c, static_cast<std::int32_t>(voxels.viewMask()[k]));
      }
      const openvdb::Coord o = leaf->origin();
      for (int s = 0; s < TsdfVolume::kViewSlots; ++s)
        if (side.palette[static_cast<std::size_t>(s)] != kNoView)
          pa.setValue(paletteCoord(o, s),
                      static_cast<std::int64_t>(side.palette[static_cast<std::size_t>(s)]));
      for (const VoxelMoments& m : side.moments) {
        const openvdb::Coord c = VoxelLeaf::offsetToLocalCoord(m.offset) + o;
        mwa.setValue(c, m.weight);
        msa.setValue(c, openvdb::Vec3s(m.sum[0], m.sum[1], m.sum[2]));
        mqa.setValue(c, openvdb::Vec3s(m.sum_sq[0], m.sum_sq[1], m.sum_sq[2]));
        mqb.setValue(c, openvdb::Vec3s(m.sum_sq[3], m.sum_sq[4], m.sum_sq[5]));
      }
    }
  }
  openvdb::GridPtrVec grids = {distance, weight, view_mask, palette,
                               m_weight, m_sum,  m_sq_a,    m_sq_b};
  for (auto& g : grids) g->setSaveFloatAsHalf(false);

  openvdb::MetaMap meta;
  const auto& cfg = volume.config();
  meta.insertMeta("adit_format", openvdb::Int32Metadata(kFormatVersion));
  meta.insertMeta("voxel_size_m", openvdb::DoubleMetadata(cfg.voxel_size_m));
  meta.insertMeta("truncation_m", openvdb::DoubleMetadata(cfg.truncation_m));
  meta.insertMeta("max_weight", openvdb::FloatMetadata(cfg.max_weight));
  meta.insertMeta("track_moments", openvdb::BoolMetadata(cfg.track_moments));
  for (const auto& [k, v] : metadata) meta.insertMeta("user." + k, openvdb::StringMetadata(v));

  const std::string tmp = (std::filesystem::path(vdb_path) += ".tmp").string();
  try {
    openvdb::io::File file(tmp);
    file.write(grids, meta);
    file.close();
  } catch (const std::exception& e) {
    return {StatusCode::kInternal, std::string("cannot write snapshot: ") + e.what(), vdb_path};
  }
  if (Status s = commitTempFile(tmp, vdb_path); !s) return s;
  if (keyframes) return keyframes->write(keyframesPathFor(vdb_path));
  return Status::ok();
}

StatusOr<Snapshot> readSnapshot(const std::string& vdb_path) {
  if (!std::filesystem::exists(vdb_path))
    return Status(StatusCode::kNotFound, "no such snapshot file", vdb_path);
  TsdfVolume probe_init(VolumeConfig{});  // makes sure OpenVDB's grid types are registered
  (void)probe_init;
  openvdb::GridPtrVecPtr grids;
  openvdb::MetaMap::Ptr meta;
  try {
    openvdb::io::File file(vdb_path);
    file.open();
    grids = file.getGrids();
    meta = file.getMetadata();
    file.close();
  } catch (const std::exception& e) {
    return Status(StatusCode::kDataLoss, std::string("cannot read .vdb file: ") + e.what(),
                  vdb_path);
  }
  auto bad = [&](const std::string& what, const std::string& field) {
    return Status(StatusCode::kInvalidArgument, "not an adit map snapshot: " + what, field);
  };
  const auto format = meta->getMetadata<openvdb::Int32Metadata>("adit_format");
  if (!format) return bad("no adit_format metadata", "adit_format");
  if (format->value() != kFormatVersion)
    return bad("unsupported adit_format " + std::to_string(format->value()), "adit_format");
  VolumeConfig cfg;
  const auto vs = meta->getMetadata<openvdb::DoubleMetadata>("voxel_size_m");
  const auto tr = meta->getMetadata<openvdb::DoubleMetadata>("truncation_m");
  const auto mw = meta->getMetadata<openvdb::FloatMetadata>("max_weight");
  const auto tm = meta->getMetadata<openvdb::BoolMetadata>("track_moments");
  if (!vs || !tr || !mw || !tm) return bad("missing volume metadata", "voxel_size_m");
  cfg.voxel_size_m = vs->value();
  cfg.truncation_m = tr->value();
  cfg.max_weight = mw->value();
  cfg.track_moments = tm->value();
  if (Status s = cfg.validate(); !s) return bad(s.message(), s.field());

  auto distance = findGrid<openvdb::FloatGrid>(grids, "distance");
  auto weight = findGrid<openvdb::FloatGrid>(grids, "weight");
  auto view_mask = findGrid<Int32Grid>(grids, "view_mask");
  auto palette = findGrid<Int64Grid>(grids, "view_palette");
  auto m_weight = findGrid<openvdb::FloatGrid>(grids, "moment_weight");
  auto m_sum = findGrid<Vec3SGrid>(grids, "moment_sum");
  auto m_sq_a = findGrid<Vec3SGrid>(grids, "moment_sq_a");
  auto m_sq_b = findGrid<Vec3SGrid>(grids, "moment_sq_b");
  for (const auto& [grid, name] :
       std::initializer_list<std::pair<bool, const char*>>{{bool(distance), "distance"},
                                                           {bool(weight), "weight"},
                                                           {bool(view_mask), "view_mask"},
                                                           {bool(palette), "view_palette"},
                                                           {bool(m_weight), "moment_weight"},
                                                           {bool(m_sum), "moment_sum"},
                                                           {bool(m_sq_a), "moment_sq_a"},
                                                           {bool(m_sq_b), "moment_sq_b"}})
    if (!grid) return bad(std::string("grid '") + name + "' missing or of the wrong type", name);

  Snapshot snap;
  snap.volume = std::make_unique<TsdfVolume>(cfg);
  auto& impl = snap.volume->impl();
  impl.grid->setTransform(distance->transformPtr()->copy());
  auto wa = weight->getConstAccessor();
  auto ma = view_mask->getConstAccessor();
  auto pa = palette->getConstAccessor();
  auto mwa = m_weight->getConstAccessor();
  auto msa = m_sum->getConstAccessor();
  auto mqa = m_sq_a->getConstAccessor();
  auto mqb = m_sq_b->getConstAccessor();
  VoxelAccessor va(impl.tree());
  for (auto dleaf = distance->tree().cbeginLeaf(); dleaf; ++dleaf) {
    const openvdb::Coord o = dleaf->origin();
    VoxelLeaf* leaf = va.touchLeaf(o);
    leaf->setValueMask(dleaf->getValueMask());
    LeafSide& side = impl.attachSide(*leaf);
    CompactVoxels& voxels = side.voxels;
    voxels.resizeDiscard(static_cast<std::uint32_t>(dleaf->onVoxelCount()));
    std::uint32_t k = 0;
    for (auto it = dleaf->cbeginValueOn(); it; ++it, ++k) {
      const openvdb::Coord c = it.getCoord();
      voxels.distance()[k] = *it;
      voxels.weight()[k] = wa.getValue(c);
      voxels.viewMask()[k] = static_cast<std::uint16_t>(ma.getValue(c));
    }
    for (int s = 0; s < TsdfVolume::kViewSlots; ++s)
      side.palette[static_cast<std::size_t>(s)] =
          static_cast<ViewId>(pa.getValue(paletteCoord(o, s)));
    recountSlotRefs(side);
    if (const auto* mleaf = m_weight->tree().probeConstLeaf(o)) {
      for (auto it = mleaf->cbeginValueOn(); it; ++it) {
        const openvdb::Coord c = it.getCoord();
        VoxelMoments m;
        m.offset = static_cast<std::uint16_t>(it.pos());
        m.weight = *it;
        const openvdb::Vec3s s = msa.getValue(c), a = mqa.getValue(c), b = mqb.getValue(c);
        m.sum = {s[0], s[1], s[2]};
        m.sum_sq = {a[0], a[1], a[2], b[0], b[1], b[2]};
        side.moments.push_back(m);  // value-on iteration is in offset order
      }
    }
  }
  for (auto it = meta->beginMeta(); it != meta->endMeta(); ++it)
    if (it->first.rfind("user.", 0) == 0) snap.metadata[it->first.substr(5)] = it->second->str();
  const std::string kf_path = keyframesPathFor(vdb_path);
  if (std::filesystem::exists(kf_path)) {
    auto kf = KeyframeStore::read(kf_path);
    if (!kf) return kf.status();
    snap.keyframes = std::move(kf.value());
  }
  return snap;
}

}  // namespace adit::mapping
