#include "adit/mapping/mesher.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <mutex>
#include <shared_mutex>
#include <stdexcept>
#include <unordered_map>
#include <unordered_set>

#include "marching_cubes.hpp"
#include "volume_impl.hpp"

namespace adit::mapping {

namespace {

// ---------------------------------------------------------------------------------------------
// Block footprint: the voxels a block's cubes read, B's own 8^3 plus the +1 layer of its
// +x/+y/+z neighbours, gathered into a local 9^3 array once per block (one leaf probe per
// neighbour) so the cube loop never touches the tree.

constexpr int kDim = TsdfVolume::kLeafDim;  // 8
constexpr int kSpan = kDim + 1;             // 9
constexpr int kSpanVoxels = kSpan * kSpan * kSpan;
constexpr int kEdgeSlots =
    3 * kSpanVoxels;  // local edge slot: axis * 729 + span index of lower end
constexpr int kParts = 8;
constexpr int kAllParts = 0xff;
// Below this many cubes an update meshes on the calling thread.
constexpr std::size_t kSerialCubes = 8 * 512;
constexpr std::array<int, 3> kStride = {kSpan * kSpan, kSpan, 1};

constexpr std::uint8_t kObserved = 1;  // active voxel (weight > 0)
constexpr std::uint8_t kValid = 2;     // observed with weight >= min_weight: may be a cube corner
constexpr std::uint8_t kInside = 4;    // distance < 0

constexpr int spanIndex(int x, int y, int z) { return (x * kSpan + y) * kSpan + z; }

struct Footprint {
  std::array<float, kSpanVoxels> dist;
  std::array<std::uint8_t, kSpanVoxels> flags;
};

// Offsets (span index) of the 8 corners of a cube from its min corner, in mc corner order.
constexpr std::array<int, 8> kCornerSpan = [] {
  std::array<int, 8> o{};
  for (int c = 0; c < 8; ++c) {
    const auto p = mc::cornerOffset(c);
    o[static_cast<std::size_t>(c)] = spanIndex(p[0], p[1], p[2]);
  }
  return o;
}();

// Local edge slot of edge e of the cube at span index `base` is base + kEdgeSlotDelta[e].
constexpr std::array<int, 12> kEdgeSlotDelta = [] {
  std::array<int, 12> d{};
  for (int e = 0; e < 12; ++e) {
    const auto l = mc::edgeLower(e);
    d[static_cast<std::size_t>(e)] = mc::edgeAxis(e) * kSpanVoxels + spanIndex(l[0], l[1], l[2]);
  }
  return d;
}();

struct SlotCoord {
  int axis, x, y, z;
};
constexpr SlotCoord decodeSlot(std::uint32_t slot) {
  const int s = static_cast<int>(slot);
  const int axis = s / kSpanVoxels;
  const int r = s - axis * kSpanVoxels;
  return {axis, r / (kSpan * kSpan), (r / kSpan) % kSpan, r % kSpan};
}

// A seam slot is an edge that cubes of other blocks can share: one of its coordinates across
// the axis is on the block's boundary plane 0 or 8.
const std::array<bool, kEdgeSlots>& seamSlots() {
  static const std::array<bool, kEdgeSlots> table = [] {
    std::array<bool, kEdgeSlots> t{};
    for (int s = 0; s < kEdgeSlots; ++s) {
      const SlotCoord c = decodeSlot(static_cast<std::uint32_t>(s));
      const int xyz[3] = {c.x, c.y, c.z};
      bool seam = false;
      for (int a = 0; a < 3; ++a)
        if (a != c.axis && (xyz[a] == 0 || xyz[a] == kDim)) seam = true;
      t[static_cast<std::size_t>(s)] = seam;
    }
    return t;
  }();
  return table;
}

// Gathers the footprint voxels of the block at `origin`; along axis a only span coordinates
// >= lo[a] are read (lower coordinates are not needed by the parts being meshed and are left
// unobserved). Returns false when no two valid voxels differ in sign (nothing to mesh).
bool gatherFootprint(const TsdfVolume::Impl& impl, ConstVoxelAccessor& acc,
                     const openvdb::Coord& origin, const std::array<int, 3>& lo, float min_weight,
                     Footprint& fp) {
  fp.flags.fill(0);
  bool any_in = false, any_out = false;
  for (int n = 0; n < 8; ++n) {
    const int dx = n & 1, dy = (n >> 1) & 1, dz = (n >> 2) & 1;
    const VoxelLeaf* leaf = acc.probeConstLeaf(origin.offsetBy(dx * kDim, dy * kDim, dz * kDim));
    if (!leaf || leaf->transientData() == 0) continue;
    const CompactVoxels& voxels = impl.side(*leaf).voxels;
    const float* dist = voxels.distance();
    const float* weight = voxels.weight();
    const auto& mask = leaf->getValueMask();
    const int x0 = dx ? kDim : lo[0], x1 = dx ? kDim : kDim - 1;
    const int y0 = dy ? kDim : lo[1], y1 = dy ? kDim : kDim - 1;
    const int z0 = dz ? kDim : lo[2], z1 = dz ? kDim : kDim - 1;
    for (int x = x0; x <= x1; ++x) {
      for (int y = y0; y <= y1; ++y) {
        const int row = ((x & 7) << 6) | ((y & 7) << 3);
        int si = spanIndex(x, y, z0);
        // Index of the row's first active voxel at z >= z0 in the compact store; it advances
        // with every active voxel (offset order is the store's order).
        std::uint32_t k = activeRank(mask, static_cast<std::uint32_t>(row | (z0 & 7)));
        for (int z = z0; z <= z1; ++z, ++si) {
          const int off = row | (z & 7);
          if (!mask.isOn(static_cast<openvdb::Index32>(off))) continue;
          const float w = weight[k];
          const float d = dist[k];
          ++k;
          std::uint8_t f = kObserved;
          if (d < 0) f |= kInside;
          if (w > 0 && w >= min_weight) {
            f |= kValid;
            if (d < 0)
              any_in = true;
            else
              any_out = true;
          }
          fp.dist[static_cast<std::size_t>(si)] = d;
          fp.flags[static_cast<std::size_t>(si)] = f;
        }
      }
    }
  }
  return any_in && any_out;
}

// ---------------------------------------------------------------------------------------------
// Cube meshing.

struct MeshVertex {
  Eigen::Vector3f position_W;
  Eigen::Vector3f normal_W;  // zero when normals are off
  std::uint32_t slot;        // local edge slot in the block
};
using Triangle = std::array<std::uint32_t, 3>;

struct PartMesh {
  std::vector<MeshVertex> vertices;
  std::vector<Triangle> triangles;  // indices into vertices
  void clear() {
    vertices.clear();
    triangles.clear();
  }
};

// Dense map from local edge slot to vertex index; cleared in O(1) by bumping a stamp.
class SlotTable {
 public:
  void clear() {
    if (++stamp_ == 0) {
      stamps_.fill(0);
      stamp_ = 1;
    }
  }
  bool find(std::uint32_t slot, std::uint32_t& index) const {
    if (stamps_[slot] != stamp_) return false;
    index = index_[slot];
    return true;
  }
  void set(std::uint32_t slot, std::uint32_t index) {
    stamps_[slot] = stamp_;
    index_[slot] = index;
  }

 private:
  std::array<std::uint32_t, kEdgeSlots> stamps_{};
  std::array<std::uint32_t, kEdgeSlots> index_{};
  std::uint32_t stamp_ = 0;
};

// Per-thread scratch. Meshing functions never call into TBB, so a task cannot be interleaved
// with another task on the same thread while it uses these.
struct Scratch {
  Footprint footprint;
  SlotTable slots;
  PartMesh part;
};
Scratch& scratch() {
  thread_local Scratch s;
  return s;
}

struct MeshParams {
  openvdb::Coord origin;  // block origin (voxel index)
  double voxel_size_m = 0;
  bool normals = true;
};

// Gradient component along axis a at span voxel `si` whose coordinate along a is v. Differences
// stay within span coordinates [0, 7] for v <= 7 and [7, 8] for v == 8: a cube that does not
// read the +a neighbour must not depend on it through its normals either.
inline float gradientComponent(const Footprint& fp, int si, int v, int a) {
  const int lo_lim = v <= kDim - 1 ? 0 : kDim - 1;
  const int hi_lim = v <= kDim - 1 ? kDim - 1 : kDim;
  const int s = kStride[static_cast<std::size_t>(a)];
  const bool has_lo = v - 1 >= lo_lim && (fp.flags[static_cast<std::size_t>(si - s)] & kObserved);
  const bool has_hi = v + 1 <= hi_lim && (fp.flags[static_cast<std::size_t>(si + s)] & kObserved);
  const float d = fp.dist[static_cast<std::size_t>(si)];
  if (has_lo && has_hi)
    return 0.5f *
           (fp.dist[static_cast<std::size_t>(si + s)] - fp.dist[static_cast<std::size_t>(si - s)]);
  if (has_hi) return fp.dist[static_cast<std::size_t>(si + s)] - d;
  if (has_lo) return d - fp.dist[static_cast<std::size_t>(si - s)];
  return 0.0f;
}

inline Eigen::Vector3f gradientAt(const Footprint& fp, int x, int y, int z) {
  const int si = spanIndex(x, y, z);
  return {gradientComponent(fp, si, x, 0), gradientComponent(fp, si, y, 1),
          gradientComponent(fp, si, z, 2)};
}

MeshVertex makeVertex(const Footprint& fp, const MeshParams& mp, std::uint32_t slot) {
  const SlotCoord c = decodeSlot(slot);
  const int i0 = spanIndex(c.x, c.y, c.z);
  const int i1 = i0 + kStride[static_cast<std::size_t>(c.axis)];
  const float d0 = fp.dist[static_cast<std::size_t>(i0)];
  const float d1 = fp.dist[static_cast<std::size_t>(i1)];
  // The two ends differ in sign (one < 0 <= the other), so d0 - d1 != 0 and t is in [0, 1].
  const float t = d0 / (d0 - d1);
  // Computed from the edge's lower end in double so that every block that meets this edge
  // produces the bit-identical position, far from the origin too.
  double p[3] = {static_cast<double>(mp.origin.x() + c.x), static_cast<double>(mp.origin.y() + c.y),
                 static_cast<double>(mp.origin.z() + c.z)};
  p[c.axis] += static_cast<double>(t);
  MeshVertex v;
  v.position_W = Eigen::Vector3f(static_cast<float>(p[0] * mp.voxel_size_m),
                                 static_cast<float>(p[1] * mp.voxel_size_m),
                                 static_cast<float>(p[2] * mp.voxel_size_m));
  v.slot = slot;
  v.normal_W.setZero();
  if (mp.normals) {
    const Eigen::Vector3f g0 = gradientAt(fp, c.x, c.y, c.z);
    const Eigen::Vector3f g1 =
        gradientAt(fp, c.x + (c.axis == 0), c.y + (c.axis == 1), c.z + (c.axis == 2));
    Eigen::Vector3f n = (1.0f - t) * g0 + t * g1;
    const float len = n.norm();
    if (len > 1e-20f && std::isfinite(len)) {
      v.normal_W = n / len;
    } else {
      v.normal_W[c.axis] = d1 > d0 ? 1.0f : -1.0f;
    }
  }
  return v;
}

// Meshes the cubes with min corner in [c0, c1] (span coordinates, inclusive) into `out`,
// appending; vertices are shared within this call only.
void meshCubes(const Footprint& fp, const MeshParams& mp, const std::array<int, 3>& c0,
               const std::array<int, 3>& c1, PartMesh& out, SlotTable& slots) {
  slots.clear();
  const mc::Table& table = mc::table();
  const std::uint8_t* flags = fp.flags.data();
  for (int x = c0[0]; x <= c1[0]; ++x) {
    for (int y = c0[1]; y <= c1[1]; ++y) {
      int base = spanIndex(x, y, c0[2]);
      for (int z = c0[2]; z <= c1[2]; ++z, ++base) {
        const std::uint8_t* f = flags + base;
        const std::uint8_t f0 = f[kCornerSpan[0]], f1 = f[kCornerSpan[1]], f2 = f[kCornerSpan[2]],
                           f3 = f[kCornerSpan[3]], f4 = f[kCornerSpan[4]], f5 = f[kCornerSpan[5]],
                           f6 = f[kCornerSpan[6]], f7 = f[kCornerSpan[7]];
        const unsigned all = f0 & f1 & f2 & f3 & f4 & f5 & f6 & f7;
        const unsigned any = f0 | f1 | f2 | f3 | f4 | f5 | f6 | f7;
        // Skip early: no sign change, or a corner not valid.
        if (!(any & kInside) || (all & kInside) || !(all & kValid)) continue;
        const unsigned cube_case = ((f0 & kInside) >> 2) | ((f1 & kInside) >> 1) | (f2 & kInside) |
                                   ((f3 & kInside) << 1) | ((f4 & kInside) << 2) |
                                   ((f5 & kInside) << 3) | ((f6 & kInside) << 4) |
                                   ((f7 & kInside) << 5);
        const mc::CubeCase& cc = table.cases[cube_case];
        for (int t = 0; t < cc.triangle_count; ++t) {
          Triangle tri;
          for (int k = 0; k < 3; ++k) {
            const int e = cc.triangles[static_cast<std::size_t>(t)][static_cast<std::size_t>(k)];
            const auto slot =
                static_cast<std::uint32_t>(base + kEdgeSlotDelta[static_cast<std::size_t>(e)]);
            std::uint32_t index;
            if (!slots.find(slot, index)) {
              index = static_cast<std::uint32_t>(out.vertices.size());
              out.vertices.push_back(makeVertex(fp, mp, slot));
              slots.set(slot, index);
            }
            tri[static_cast<std::size_t>(k)] = index;
          }
          out.triangles.push_back(tri);
        }
      }
    }
  }
}

// Cube range of part m along each axis: [7, 7] when bit a is set, else [0, 6].
void partRange(int m, std::array<int, 3>& c0, std::array<int, 3>& c1) {
  for (int a = 0; a < 3; ++a) {
    const bool reads_next = (m >> a) & 1;
    c0[static_cast<std::size_t>(a)] = reads_next ? kDim - 1 : 0;
    c1[static_cast<std::size_t>(a)] = reads_next ? kDim - 1 : kDim - 2;
  }
}

std::size_t partCubes(int m) {
  std::size_t n = 1;
  for (int a = 0; a < 3; ++a) n *= ((m >> a) & 1) ? 1 : kDim - 1;
  return n;
}

// Lowest span coordinate the parts in `parts` read: a part that does not read the +a neighbour
// reads [0, 7] along a; one that does reads [7, 8] and [6, 7] for its normals.
std::array<int, 3> footprintLow(int parts) {
  std::array<int, 3> lo{kDim - 2, kDim - 2, kDim - 2};
  for (int m = 0; m < kParts; ++m) {
    if (!((parts >> m) & 1)) continue;
    for (int a = 0; a < 3; ++a)
      if (!((m >> a) & 1)) lo[static_cast<std::size_t>(a)] = 0;
  }
  return lo;
}

// ---------------------------------------------------------------------------------------------
// Welding.

// The mesh of one block with each edge's vertex once.
struct BlockGeometry {
  openvdb::Coord origin;
  std::vector<MeshVertex> vertices;
  std::vector<Triangle> triangles;
};

// The blocks whose cubes share the edge of a seam slot, as offsets (in blocks, each -1, 0 or
// +1) from the slot's block, in lexicographic order (= BlockIndex order). The cubes around an
// edge along axis a have min corners at the edge's lower end minus 0 or 1 across the axis.
struct SeamCandidates {
  int count = 0;
  std::array<std::array<int, 3>, 4> offset{};
};
SeamCandidates seamCandidates(const SlotCoord& c) {
  const int xyz[3] = {c.x, c.y, c.z};
  int values[3][2], n_values[3];
  for (int a = 0; a < 3; ++a) {
    if (a == c.axis) {
      values[a][0] = 0;
      n_values[a] = 1;
      continue;
    }
    const int lo = (xyz[a] - 1) >> 3, hi = xyz[a] >> 3;  // floor division by 8
    values[a][0] = lo;
    values[a][1] = hi;
    n_values[a] = lo == hi ? 1 : 2;
  }
  SeamCandidates out;
  for (int i = 0; i < n_values[0]; ++i)
    for (int j = 0; j < n_values[1]; ++j)
      for (int k = 0; k < n_values[2]; ++k)
        out.offset[static_cast<std::size_t>(out.count++)] = {values[0][i], values[1][j],
                                                             values[2][k]};
  return out;
}

constexpr int neighbourSlot(const std::array<int, 3>& o) {
  return (o[0] + 1) * 9 + (o[1] + 1) * 3 + (o[2] + 1);
}

// Welds block meshes (each already welded within itself; sorted by block) into one mesh, in
// parallel and without a global hash table. A seam vertex can be in up to four blocks (the
// blocks of the cubes around its edge); its owner is the first of them, in block order, that
// has it. The owner numbers it and gives it the normalised sum of all copies' normals, summed
// in block order, so the result does not depend on scheduling. Vertex order: each block's
// owned vertices in the block's order, blocks in order.
TriangleMesh weldBlocks(const std::vector<const BlockGeometry*>& blocks, bool normals) {
  TriangleMesh mesh;
  const std::size_t nb = blocks.size();
  if (nb == 0) return mesh;
  const auto& seam = seamSlots();
  std::vector<BlockIndex> index(nb);
  for (std::size_t b = 0; b < nb; ++b) index[b] = toBlockIndex(blocks[b]->origin);

  // Pass 0: offsets; per block its seam vertices sorted by slot (slot << 32 | local index) and
  // its 26 neighbours' positions in `blocks` (-1 when absent).
  std::vector<std::size_t> vertex_begin(nb + 1, 0), triangle_begin(nb + 1, 0),
      seam_begin(nb + 1, 0);
  std::vector<std::size_t> seam_count(nb, 0);
  tbb::parallel_for(std::size_t{0}, nb, [&](std::size_t b) {
    std::size_t n = 0;
    for (const MeshVertex& v : blocks[b]->vertices) n += seam[v.slot] ? 1 : 0;
    seam_count[b] = n;
  });
  for (std::size_t b = 0; b < nb; ++b) {
    vertex_begin[b + 1] = vertex_begin[b] + blocks[b]->vertices.size();
    triangle_begin[b + 1] = triangle_begin[b] + blocks[b]->triangles.size();
    seam_begin[b + 1] = seam_begin[b] + seam_count[b];
  }
  constexpr std::uint32_t kForeign = 1u << 31;  // global_of entry: flat index of the owner's copy
  if (vertex_begin[nb] >= kForeign) throw std::length_error("mesh too large to weld");
  std::vector<std::uint64_t> seam_entries(seam_begin[nb]);
  std::vector<std::int32_t> neighbours(27 * nb);
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, nb, 16),
                    [&](const tbb::blocked_range<std::size_t>& range) {
                      for (std::size_t b = range.begin(); b != range.end(); ++b) {
                        const BlockGeometry& g = *blocks[b];
                        std::uint64_t* out = seam_entries.data() + seam_begin[b];
                        for (std::size_t i = 0; i < g.vertices.size(); ++i)
                          if (seam[g.vertices[i].slot])
                            *out++ = (std::uint64_t{g.vertices[i].slot} << 32) | i;
                        std::sort(seam_entries.data() + seam_begin[b], out);
                        for (int n = 0; n < 27; ++n) {
                          const BlockIndex k{index[b].x + (n / 9 - 1) * kDim,
                                             index[b].y + ((n / 3) % 3 - 1) * kDim,
                                             index[b].z + (n % 3 - 1) * kDim};
                          const auto it = std::lower_bound(index.begin(), index.end(), k);
                          neighbours[27 * b + static_cast<std::size_t>(n)] =
                              (it != index.end() && *it == k)
                                  ? static_cast<std::int32_t>(it - index.begin())
                                  : -1;
                        }
                      }
                    });
  // Local index of `slot` in block b's seam list, or -1.
  auto findSeam = [&](std::size_t b, std::uint32_t slot) -> std::int64_t {
    const std::uint64_t* lo = seam_entries.data() + seam_begin[b];
    const std::uint64_t* hi = seam_entries.data() + seam_begin[b + 1];
    const std::uint64_t key = std::uint64_t{slot} << 32;
    const std::uint64_t* it = std::lower_bound(lo, hi, key);
    if (it == hi || (*it >> 32) != slot) return -1;
    return static_cast<std::int64_t>(*it & 0xffffffffu);
  };
  // Calls f(block, local index) for every copy of block b's seam vertex `slot`, in block order.
  auto forEachCopy = [&](std::size_t b, std::uint32_t slot, std::uint32_t own_local, auto&& f) {
    const SlotCoord c = decodeSlot(slot);
    const SeamCandidates cand = seamCandidates(c);
    for (int k = 0; k < cand.count; ++k) {
      const auto& o = cand.offset[static_cast<std::size_t>(k)];
      if (o[0] == 0 && o[1] == 0 && o[2] == 0) {
        if (!f(b, own_local)) return;
        continue;
      }
      const std::int32_t nbr = neighbours[27 * b + static_cast<std::size_t>(neighbourSlot(o))];
      if (nbr < 0) continue;
      const int x = c.x - o[0] * kDim, y = c.y - o[1] * kDim, z = c.z - o[2] * kDim;
      const auto other_slot = static_cast<std::uint32_t>(c.axis * kSpanVoxels + spanIndex(x, y, z));
      const std::int64_t local = findSeam(static_cast<std::size_t>(nbr), other_slot);
      if (local >= 0 && !f(static_cast<std::size_t>(nbr), static_cast<std::uint32_t>(local)))
        return;
    }
  };

  // Pass 1: owners. global_of holds, for a copy owned elsewhere, kForeign | the owner copy's
  // flat index.
  std::vector<std::uint32_t> global_of(vertex_begin[nb]);
  std::vector<std::size_t> owned_count(nb, 0), owned_begin(nb + 1, 0);
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, nb, 16),
                    [&](const tbb::blocked_range<std::size_t>& range) {
                      for (std::size_t b = range.begin(); b != range.end(); ++b) {
                        const BlockGeometry& g = *blocks[b];
                        std::size_t owned = 0;
                        for (std::size_t i = 0; i < g.vertices.size(); ++i) {
                          const std::uint32_t slot = g.vertices[i].slot;
                          std::size_t owner_flat = vertex_begin[b] + i;
                          if (seam[slot]) {
                            forEachCopy(b, slot, static_cast<std::uint32_t>(i),
                                        [&](std::size_t ob, std::uint32_t local) {
                                          owner_flat = vertex_begin[ob] + local;
                                          return false;  // the first copy is the owner
                                        });
                          }
                          if (owner_flat == vertex_begin[b] + i) {
                            ++owned;
                            global_of[owner_flat] = 0;
                          } else {
                            global_of[vertex_begin[b] + i] =
                                kForeign | static_cast<std::uint32_t>(owner_flat);
                          }
                        }
                        owned_count[b] = owned;
                      }
                    });
  for (std::size_t b = 0; b < nb; ++b) owned_begin[b + 1] = owned_begin[b] + owned_count[b];
  const std::size_t n_vertices = owned_begin[nb];

  // Pass 2: owners number their vertices and write them.
  mesh.vertices_W.resize(n_vertices);
  if (normals) mesh.normals_W.resize(n_vertices);
  mesh.triangles.resize(triangle_begin[nb]);
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, nb, 16),
                    [&](const tbb::blocked_range<std::size_t>& range) {
                      for (std::size_t b = range.begin(); b != range.end(); ++b) {
                        const BlockGeometry& g = *blocks[b];
                        std::size_t next = owned_begin[b];
                        for (std::size_t i = 0; i < g.vertices.size(); ++i) {
                          std::uint32_t& entry = global_of[vertex_begin[b] + i];
                          if (entry & kForeign) continue;
                          entry = static_cast<std::uint32_t>(next);
                          const MeshVertex& v = g.vertices[i];
                          mesh.vertices_W[next] = v.position_W;
                          if (normals) {
                            if (seam[v.slot]) {
                              Eigen::Vector3f sum = Eigen::Vector3f::Zero();
                              forEachCopy(b, v.slot, static_cast<std::uint32_t>(i),
                                          [&](std::size_t ob, std::uint32_t local) {
                                            sum += blocks[ob]->vertices[local].normal_W;
                                            return true;
                                          });
                              const float len = sum.norm();
                              // Opposite copies cancel only at degenerate spots; keep this copy's
                              // normal there.
                              mesh.normals_W[next] =
                                  len > 1e-20f ? Eigen::Vector3f(sum / len) : v.normal_W;
                            } else {
                              mesh.normals_W[next] = v.normal_W;
                            }
                          }
                          ++next;
                        }
                      }
                    });

  // Pass 3: copies owned elsewhere take their owner's number; triangles.
  tbb::parallel_for(
      tbb::blocked_range<std::size_t>(0, nb, 16),
      [&](const tbb::blocked_range<std::size_t>& range) {
        for (std::size_t b = range.begin(); b != range.end(); ++b) {
          const BlockGeometry& g = *blocks[b];
          const std::size_t vb = vertex_begin[b];
          for (std::size_t i = 0; i < g.vertices.size(); ++i) {
            std::uint32_t& entry = global_of[vb + i];
            if (entry & kForeign) entry = global_of[entry & ~kForeign];  // an owned entry: final
          }
          Triangle* out = mesh.triangles.data() + triangle_begin[b];
          for (const Triangle& t : g.triangles)
            *out++ = {global_of[vb + t[0]], global_of[vb + t[1]], global_of[vb + t[2]]};
        }
      });
  return mesh;
}

// Copies a scratch part into exactly sized storage.
void copyInto(const PartMesh& from, BlockGeometry& to) {
  to.vertices.assign(from.vertices.begin(), from.vertices.end());
  to.triangles.assign(from.triangles.begin(), from.triangles.end());
}

std::vector<const VoxelLeaf*> sortedLeaves(const VoxelTree& tree) {
  std::vector<const VoxelLeaf*> leaves;
  leaves.reserve(tree.leafCount());
  for (auto it = tree.cbeginLeaf(); it; ++it) leaves.push_back(it.getLeaf());
  std::sort(leaves.begin(), leaves.end(), [](const VoxelLeaf* a, const VoxelLeaf* b) {
    return toBlockIndex(a->origin()) < toBlockIndex(b->origin());
  });
  return leaves;
}

void requireValid(const MesherConfig& config) {
  if (Status s = config.validate(); !s) throw std::invalid_argument(s.toString());
}

}  // namespace

Status MesherConfig::validate() const {
  if (!std::isfinite(min_weight) || min_weight < 0)
    return Status::invalidArgument("min_weight", "must be a finite number >= 0");
  return Status::ok();
}

TriangleMesh extractMesh(const TsdfVolume& volume, const MesherConfig& config) {
  requireValid(config);
  const TsdfVolume::Impl& impl = volume.impl();
  const VoxelTree& tree = impl.tree();
  const std::vector<const VoxelLeaf*> leaves = sortedLeaves(tree);
  std::vector<BlockGeometry> geometry(leaves.size());
  const double vs = volume.voxelSize();
  tbb::parallel_for(
      tbb::blocked_range<std::size_t>(0, leaves.size(), 16),
      [&](const tbb::blocked_range<std::size_t>& range) {
        ConstVoxelAccessor acc(tree);
        Scratch& s = scratch();
        for (std::size_t i = range.begin(); i != range.end(); ++i) {
          const openvdb::Coord origin = leaves[i]->origin();
          geometry[i].origin = origin;
          if (!gatherFootprint(impl, acc, origin, {0, 0, 0}, config.min_weight, s.footprint))
            continue;
          s.part.clear();
          const MeshParams mp{origin, vs, config.compute_normals};
          meshCubes(s.footprint, mp, {0, 0, 0}, {kDim - 1, kDim - 1, kDim - 1}, s.part, s.slots);
          copyInto(s.part, geometry[i]);
        }
      });
  std::vector<const BlockGeometry*> blocks;
  blocks.reserve(geometry.size());
  for (const BlockGeometry& g : geometry)
    if (!g.triangles.empty()) blocks.push_back(&g);
  return weldBlocks(blocks, config.compute_normals);
}

// =============================================================================================
// IncrementalMesher

namespace {

// A block's mesh as its 8 parts, concatenated; a vertex shared by two parts is stored in both.
struct StoredBlock {
  std::vector<MeshVertex> vertices;
  std::vector<Triangle> triangles;  // indices into vertices
  std::array<std::uint32_t, kParts + 1> vertex_begin{};
  std::array<std::uint32_t, kParts + 1> triangle_begin{};
  std::uint64_t version = 0;
  bool empty() const { return triangles.empty(); }
};

// Welds a stored block's parts: each edge's vertex once.
void weldParts(const StoredBlock& block, const openvdb::Coord& origin, SlotTable& slots,
               BlockGeometry& out) {
  out.origin = origin;
  out.vertices.clear();
  out.triangles.clear();
  out.vertices.reserve(block.vertices.size());
  out.triangles.reserve(block.triangles.size());
  slots.clear();
  thread_local std::vector<std::uint32_t> remap;
  remap.resize(block.vertices.size());
  for (std::size_t i = 0; i < block.vertices.size(); ++i) {
    const MeshVertex& v = block.vertices[i];
    std::uint32_t index;
    if (!slots.find(v.slot, index)) {
      index = static_cast<std::uint32_t>(out.vertices.size());
      out.vertices.push_back(v);
      slots.set(v.slot, index);
    }
    remap[i] = index;
  }
  for (const Triangle& t : block.triangles)
    out.triangles.push_back({remap[t[0]], remap[t[1]], remap[t[2]]});
}

// The parts of a block that read the neighbour at offset d (bits x, y, z): every m with m ⊇ d.
constexpr int partsReading(int d) {
  int parts = 0;
  for (int m = 0; m < kParts; ++m)
    if ((m & d) == d) parts |= 1 << m;
  return parts;
}

struct Target {
  BlockIndex block;
  int parts = 0;
};

struct TargetResult {
  bool touched = false;  // the stored state of this block changes (replace or remove)
  StoredBlock block;     // the new state; empty = no mesh
  std::size_t cubes = 0;
  bool meshed = false;
};

}  // namespace

struct IncrementalMesher::State {
  std::mutex update_mutex;          // serialises update() / rebuild()
  mutable std::shared_mutex mutex;  // readers shared; installing an update exclusive
  std::uint64_t version = 0;
  std::unordered_map<BlockIndex, StoredBlock, BlockIndexHash> blocks;
  std::unordered_map<BlockIndex, std::uint64_t, BlockIndexHash>
      removed;  // block -> version of removal
  UpdateStats stats;
};

StatusOr<std::unique_ptr<IncrementalMesher>> IncrementalMesher::create(const MesherConfig& config) {
  if (Status s = config.validate(); !s) return s;
  return std::make_unique<IncrementalMesher>(config);
}

IncrementalMesher::IncrementalMesher(const MesherConfig& config)
    : config_(config), state_(std::make_unique<State>()) {
  requireValid(config);
}

IncrementalMesher::~IncrementalMesher() = default;

std::uint64_t IncrementalMesher::update(const TsdfVolume& volume, const ChangedBlocks& changed) {
  return remesh(volume, changed, /*everything=*/false);
}

std::uint64_t IncrementalMesher::rebuild(const TsdfVolume& volume) {
  return remesh(volume, {}, /*everything=*/true);
}

std::uint64_t IncrementalMesher::remesh(const TsdfVolume& volume, const ChangedBlocks& changed,
                                        bool everything) {
  std::lock_guard writer(state_->update_mutex);
  const auto start = std::chrono::steady_clock::now();
  State& st = *state_;
  const TsdfVolume::Impl& impl = volume.impl();
  const VoxelTree& tree = impl.tree();

  // 1. Targets: block N - d re-meshes the parts that read N, for every changed N and d.
  std::unordered_map<BlockIndex, int, BlockIndexHash> parts_of;
  std::size_t n_changed = 0;
  if (everything) {
    for (auto it = tree.cbeginLeaf(); it; ++it) parts_of[toBlockIndex(it->origin())] = kAllParts;
    // Only this thread writes `blocks`, so reading it without the shared lock is safe here.
    for (const auto& [b, stored] : st.blocks) parts_of[b] = kAllParts;
    n_changed = parts_of.size();
  } else {
    std::unordered_set<BlockIndex, BlockIndexHash> distinct(changed.begin(), changed.end());
    n_changed = distinct.size();
    parts_of.reserve(distinct.size() * 2);
    for (const BlockIndex& n : distinct) {
      for (int d = 0; d < 8; ++d) {
        const BlockIndex t{n.x - (d & 1) * kDim, n.y - ((d >> 1) & 1) * kDim,
                           n.z - ((d >> 2) & 1) * kDim};
        parts_of[t] |= partsReading(d);
      }
    }
  }
  if (parts_of.empty()) {
    std::unique_lock lock(st.mutex);
    st.stats = UpdateStats{};
    return st.version;
  }
  std::vector<Target> targets;
  targets.reserve(parts_of.size());
  for (const auto& [b, parts] : parts_of) targets.push_back({b, parts});
  std::sort(targets.begin(), targets.end(),
            [](const Target& a, const Target& b) { return a.block < b.block; });

  // 2. Mesh in parallel. Each task reads the volume and the stored blocks (nobody else writes
  // them) and writes only its own result.
  std::vector<TargetResult> results(targets.size());
  const double vs = volume.voxelSize();
  const MeshParams base_params{openvdb::Coord(), vs, config_.compute_normals};
  auto meshTarget = [&](std::size_t i, ConstVoxelAccessor& acc, Scratch& s) {
    const Target& target = targets[i];
    TargetResult& r = results[i];
    const auto old_it = st.blocks.find(target.block);
    const StoredBlock* old = old_it == st.blocks.end() ? nullptr : &old_it->second;
    const openvdb::Coord origin = toCoord(target.block);
    const VoxelLeaf* leaf = acc.probeConstLeaf(origin);
    if (!leaf) {
      // No voxels, no cubes: the block has no mesh any more.
      r.touched = old != nullptr;
      return;
    }
    r.meshed = true;
    r.touched = true;
    const bool any = gatherFootprint(impl, acc, origin, footprintLow(target.parts),
                                     config_.min_weight, s.footprint);
    MeshParams mp = base_params;
    mp.origin = origin;
    StoredBlock& out = r.block;
    for (int m = 0; m < kParts; ++m) {
      out.vertex_begin[static_cast<std::size_t>(m)] =
          static_cast<std::uint32_t>(out.vertices.size());
      out.triangle_begin[static_cast<std::size_t>(m)] =
          static_cast<std::uint32_t>(out.triangles.size());
      if ((target.parts >> m) & 1) {
        r.cubes += partCubes(m);
        if (!any) continue;  // (the loop over parts)
        s.part.clear();
        std::array<int, 3> c0, c1;
        partRange(m, c0, c1);
        meshCubes(s.footprint, mp, c0, c1, s.part, s.slots);
        const auto offset = static_cast<std::uint32_t>(out.vertices.size());
        out.vertices.insert(out.vertices.end(), s.part.vertices.begin(), s.part.vertices.end());
        for (const Triangle& t : s.part.triangles)
          out.triangles.push_back({t[0] + offset, t[1] + offset, t[2] + offset});
      } else if (old) {
        const auto mi = static_cast<std::size_t>(m);
        const std::uint32_t vb = old->vertex_begin[mi], ve = old->vertex_begin[mi + 1];
        const std::uint32_t tb = old->triangle_begin[mi], te = old->triangle_begin[mi + 1];
        const auto offset = static_cast<std::uint32_t>(out.vertices.size());
        out.vertices.insert(out.vertices.end(), old->vertices.begin() + vb,
                            old->vertices.begin() + ve);
        for (std::uint32_t t = tb; t < te; ++t) {
          const Triangle& tri = old->triangles[t];
          out.triangles.push_back(
              {tri[0] - vb + offset, tri[1] - vb + offset, tri[2] - vb + offset});
        }
      }
    }
    out.vertex_begin[kParts] = static_cast<std::uint32_t>(out.vertices.size());
    out.triangle_begin[kParts] = static_cast<std::uint32_t>(out.triangles.size());
    if (out.empty() && !old) r.touched = false;  // had no mesh, still has none
  };
  std::size_t cube_estimate = 0;
  for (const Target& t : targets)
    for (int m = 0; m < kParts; ++m) cube_estimate += ((t.parts >> m) & 1) ? partCubes(m) : 0;
  if (cube_estimate <= kSerialCubes) {
    // A few blocks: waking worker threads would cost more than it saves.
    ConstVoxelAccessor acc(tree);
    for (std::size_t i = 0; i < targets.size(); ++i) meshTarget(i, acc, scratch());
  } else {
    tbb::parallel_for(tbb::blocked_range<std::size_t>(0, targets.size(), 4),
                      [&](const tbb::blocked_range<std::size_t>& range) {
                        ConstVoxelAccessor acc(tree);
                        Scratch& s = scratch();
                        for (std::size_t i = range.begin(); i != range.end(); ++i)
                          meshTarget(i, acc, s);
                      });
  }

  // 3. Install under the exclusive lock: readers see all of this update or none of it.
  UpdateStats stats;
  stats.changed_blocks = n_changed;
  for (const TargetResult& r : results) {
    stats.blocks_meshed += r.meshed ? 1 : 0;
    stats.cubes_meshed += r.cubes;
  }
  std::unique_lock lock(st.mutex);
  const std::uint64_t v = st.version + 1;
  bool any_touched = false;
  for (std::size_t i = 0; i < targets.size(); ++i) {
    TargetResult& r = results[i];
    if (!r.touched) continue;
    any_touched = true;
    const BlockIndex& b = targets[i].block;
    if (r.block.empty()) {
      st.blocks.erase(b);
      st.removed[b] = v;
    } else {
      r.block.version = v;
      st.blocks.insert_or_assign(b, std::move(r.block));
      st.removed.erase(b);
    }
  }
  // Re-meshing without effect still counts as an update when leaves were meshed, so that
  // changesSince() reports every block re-meshed after a version.
  if (any_touched) st.version = v;
  stats.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  st.stats = stats;
  return st.version;
}

std::uint64_t IncrementalMesher::version() const {
  std::shared_lock lock(state_->mutex);
  return state_->version;
}

std::size_t IncrementalMesher::blockCount() const {
  std::shared_lock lock(state_->mutex);
  return state_->blocks.size();
}

IncrementalMesher::UpdateStats IncrementalMesher::lastUpdateStats() const {
  std::shared_lock lock(state_->mutex);
  return state_->stats;
}

IncrementalMesher::Delta IncrementalMesher::changesSince(std::uint64_t since) const {
  std::shared_lock lock(state_->mutex);
  const State& st = *state_;
  Delta delta;
  delta.version = st.version;
  std::vector<std::pair<BlockIndex, const StoredBlock*>> picked;
  for (const auto& [b, stored] : st.blocks)
    if (stored.version > since) picked.emplace_back(b, &stored);
  std::sort(picked.begin(), picked.end(),
            [](const auto& a, const auto& b) { return a.first < b.first; });
  for (const auto& [b, v] : st.removed)
    if (v > since) delta.removed.push_back(b);
  std::sort(delta.removed.begin(), delta.removed.end());

  delta.changed.resize(picked.size());
  const bool normals = config_.compute_normals;
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, picked.size(), 8),
                    [&](const tbb::blocked_range<std::size_t>& range) {
                      Scratch& s = scratch();
                      BlockGeometry g;
                      for (std::size_t i = range.begin(); i != range.end(); ++i) {
                        const auto& [b, stored] = picked[i];
                        weldParts(*stored, toCoord(b), s.slots, g);
                        BlockMesh& out = delta.changed[i];
                        out.block = b;
                        out.version = stored->version;
                        out.mesh.vertices_W.resize(g.vertices.size());
                        if (normals) out.mesh.normals_W.resize(g.vertices.size());
                        out.edge_keys.resize(g.vertices.size());
                        for (std::size_t k = 0; k < g.vertices.size(); ++k) {
                          const MeshVertex& v = g.vertices[k];
                          out.mesh.vertices_W[k] = v.position_W;
                          if (normals) out.mesh.normals_W[k] = v.normal_W;
                          const SlotCoord c = decodeSlot(v.slot);
                          out.edge_keys[k] = EdgeKey{b.x + c.x, b.y + c.y, b.z + c.z,
                                                     static_cast<std::uint8_t>(c.axis)};
                        }
                        out.mesh.triangles = std::move(g.triangles);
                        g.triangles = {};
                      }
                    });
  return delta;
}

TriangleMesh IncrementalMesher::mesh() const {
  std::shared_lock lock(state_->mutex);
  const State& st = *state_;
  std::vector<std::pair<BlockIndex, const StoredBlock*>> sorted;
  sorted.reserve(st.blocks.size());
  for (const auto& [b, stored] : st.blocks) sorted.emplace_back(b, &stored);
  std::sort(sorted.begin(), sorted.end(),
            [](const auto& a, const auto& b) { return a.first < b.first; });
  std::vector<BlockGeometry> geometry(sorted.size());
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, sorted.size(), 8),
                    [&](const tbb::blocked_range<std::size_t>& range) {
                      Scratch& s = scratch();
                      for (std::size_t i = range.begin(); i != range.end(); ++i)
                        weldParts(*sorted[i].second, toCoord(sorted[i].first), s.slots,
                                  geometry[i]);
                    });
  std::vector<const BlockGeometry*> blocks;
  blocks.reserve(geometry.size());
  for (const BlockGeometry& g : geometry) blocks.push_back(&g);
  return weldBlocks(blocks, config_.compute_normals);
}

}  // namespace adit::mapping
