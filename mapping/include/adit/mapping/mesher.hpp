// Marching-cubes meshing of a TsdfVolume: a full, parallel extraction and an incremental mesher
// that re-meshes only what a set of changed leaf blocks can affect and versions its blocks so
// clients can fetch what changed since the version they hold.
//
// What is meshed. Cube c (c in voxel indices) has the eight voxels c + {0,1}^3 as corners and
// is meshed only when all eight are observed with weight >= MesherConfig::min_weight (any
// positive weight by default). A vertex sits on every cube edge whose two voxels differ in sign
// (distance < 0 is inside; 0 counts as outside), at the linear zero crossing. Vertices are named
// by their EdgeKey, so the meshes of different blocks weld exactly. The case table is generated
// from first principles (mapping/src/marching_cubes.hpp) and resolves ambiguous faces by one
// rule that neighbouring cubes share: a mesh is closed wherever the observed band is.
// Triangles are counter-clockwise seen from outside (the +distance side); world frame W, metres.
//
// Blocks. Block B (a leaf, origin a multiple of 8) owns the 512 cubes whose min corner is one
// of its voxels; the cubes on its +x/+y/+z faces read voxels of the neighbour leaves. Each
// block's cubes fall into 8 parts by the mask m of neighbours they read (bit a set when the
// cube's local coordinate along axis a is 7). When leaf N changes, block N - d is re-meshed,
// for every d in {0,1}^3, in exactly the parts whose mask contains d: 729 cubes for an isolated
// changed leaf (1.42 blocks), 1.0 block per leaf inside a changed region.
//
// Normals (compute_normals). The TSDF gradient by central differences, one-sided where a
// neighbour is not observed or lies outside what the cube's part may read (so a block's mesh
// depends only on the leaves its parts read, which keeps incremental results exact), linearly
// interpolated along the edge like the vertex and normalised. A vertex on a block seam gets a
// one-sided gradient from each block; the welded meshes (extractMesh, IncrementalMesher::mesh)
// average the copies, which recovers the central difference there. Where the gradient vanishes
// the normal is the edge direction from the inside voxel to the outside one.
//
// Tiles. Active OpenVDB tiles carry no weights and are treated as unobserved; the integrators
// never create them.
#pragma once

#include <compare>
#include <cstdint>
#include <memory>
#include <vector>

#include "adit/mapping/mesh.hpp"
#include "adit/mapping/status.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/mapping/types.hpp"

namespace adit::mapping {

struct MesherConfig {
  // A cube is meshed when all its corner voxels have at least this weight (0: any observed).
  float min_weight = 0;
  bool compute_normals = true;

  Status validate() const;
};

// Names a mesh vertex: the cube edge from voxel (x, y, z) to (x, y, z) + e_axis.
struct EdgeKey {
  std::int32_t x = 0, y = 0, z = 0;  // voxel index of the edge's lower end
  std::uint8_t axis = 0;             // 0 = x, 1 = y, 2 = z
  friend bool operator==(const EdgeKey&, const EdgeKey&) = default;
  friend auto operator<=>(const EdgeKey&, const EdgeKey&) = default;
};

// The whole mesh of `volume`, welded (each vertex once), meshed in parallel on TBB. Welding
// needs no global hash table: a vertex on a block seam can only be in the (at most four) blocks
// around its edge, which are looked up directly.
// A reader of the volume: must not run concurrently with a writer of it (tsdf_volume.hpp).
// Throws std::invalid_argument for an invalid config; validate untrusted configs first.
TriangleMesh extractMesh(const TsdfVolume& volume, const MesherConfig& config = {});

// Keeps the mesh of a volume up to date from the ChangedBlocks that its integrators return.
//
// Versions: every update() that re-meshes something returns a new version (1, 2, ...); each
// block carries the version of the update that last re-meshed it. A client holding version v
// asks changesSince(v) and gets every block re-meshed after v that has a mesh now (to replace
// its copy of the block) and every block that had a mesh at v or later and has none now (to
// drop). changesSince(0) is the whole mesh. Blocks without triangles are not stored; a removed
// block is remembered (a map entry) so that clients of any age learn of the removal.
//
// The mesher must see every change of the volume from the volume's creation, in order; when it
// starts on a volume that already has data (a loaded snapshot) or a change set was lost, call
// rebuild().
//
// Threading: update() and rebuild() read the volume and write the mesher. They must not run
// concurrently with a writer of the volume; calls to them are serialised by an internal mutex.
// They mesh without holding the lock that readers take and install the result under it for a
// few microseconds per block, so version(), changesSince(), mesh(), blockCount() and
// lastUpdateStats() may run at any time from any thread, concurrently with each other and with
// update(); each sees the mesher either before or after an update, never halfway.
class IncrementalMesher {
 public:
  struct BlockMesh {
    BlockIndex block;
    std::uint64_t version = 0;
    TriangleMesh mesh;               // welded within the block, not across blocks
    std::vector<EdgeKey> edge_keys;  // one per vertex: weld blocks by these
  };
  struct Delta {
    std::uint64_t version = 0;        // the mesher's version this delta brings a client to
    std::vector<BlockMesh> changed;   // sorted by block
    std::vector<BlockIndex> removed;  // sorted
  };
  // What the last update() did, for tests and metrics.
  struct UpdateStats {
    std::size_t changed_blocks = 0;  // distinct blocks in the change set
    std::size_t blocks_meshed = 0;   // existing leaves whose parts were re-meshed
    std::size_t cubes_meshed = 0;    // cubes in those parts (skipped or not)
    double seconds = 0;
  };

  // Validates the config; the way to make a mesher from untrusted input.
  static StatusOr<std::unique_ptr<IncrementalMesher>> create(const MesherConfig& config);
  // Throws std::invalid_argument for an invalid config (a programming error).
  explicit IncrementalMesher(const MesherConfig& config = {});
  IncrementalMesher(const IncrementalMesher&) = delete;
  IncrementalMesher& operator=(const IncrementalMesher&) = delete;
  ~IncrementalMesher();

  const MesherConfig& config() const { return config_; }

  // Re-meshes what `changed` (leaf origins, as integrators return them; any order, duplicates
  // allowed) can affect. Returns the new version; the version stays when no block that has or
  // had a mesh was re-meshed (e.g. `changed` is empty).
  std::uint64_t update(const TsdfVolume& volume, const ChangedBlocks& changed);
  // Re-meshes every leaf of `volume` and drops blocks it no longer has.
  std::uint64_t rebuild(const TsdfVolume& volume);

  std::uint64_t version() const;
  Delta changesSince(std::uint64_t since) const;
  // The welded union of all blocks: the mesh extractMesh gives for the volume (same vertices,
  // normals and triangles; their order may differ).
  TriangleMesh mesh() const;
  std::size_t blockCount() const;
  UpdateStats lastUpdateStats() const;

  struct State;  // defined in mapping/src/mesher.cpp

 private:
  std::uint64_t remesh(const TsdfVolume& volume, const ChangedBlocks& changed, bool everything);

  MesherConfig config_;
  std::unique_ptr<State> state_;
};

}  // namespace adit::mapping
