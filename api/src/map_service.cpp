#include "adit/api/map_service.hpp"

#include <algorithm>
#include <array>
#include <atomic>
#include <bit>
#include <chrono>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <deque>
#include <filesystem>
#include <future>
#include <map>
#include <mutex>
#include <shared_mutex>
#include <thread>
#include <unordered_map>
#include <unordered_set>
#include <variant>

#include "adit/mapping/compare.hpp"
#include "adit/mapping/integrators.hpp"
#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/mesher.hpp"
#include "adit/mapping/snapshot.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "codec.hpp"
#include "durable_file.hpp"
#include "internal.hpp"
#include "survey_source.hpp"
#include "wal.hpp"

namespace adit::api {

namespace fs = std::filesystem;
using mapping::IncrementalMesher;

std::string defaultStorageDir() {
  const char* xdg = std::getenv("XDG_DATA_HOME");
  if (xdg != nullptr && xdg[0] != '\0') return (fs::path(xdg) / "adit").string();
  return "./adit-data";
}

Status ServiceConfig::validate() const {
  if (max_queue_batches == 0) return Status::invalidArgument("max_queue_batches", "must be >= 1");
  if (keep_snapshots == 0) return Status::invalidArgument("keep_snapshots", "must be >= 1");
  if (wal_segment_bytes < 4096)
    return Status::invalidArgument("wal_segment_bytes", "must be at least 4096");
  if (limits.max_measurements_per_batch == 0)
    return Status::invalidArgument("limits.max_measurements_per_batch", "must be >= 1");
  if (!(mesh_delta_tolerance_voxels >= 0 && mesh_delta_tolerance_voxels <= 1))
    return Status::invalidArgument("mesh_delta_tolerance_voxels", "must be in [0, 1]");
  return Status::ok();
}

namespace {

constexpr std::uint32_t kMapMetaMagic = 0x4D544D41u;    // "AMTM"
constexpr std::uint32_t kSnapStateMagic = 0x54534E41u;  // "ANST"
constexpr const char* kMapMetaFile = "map.meta";
constexpr const char* kStateFile = "state.bin";
constexpr const char* kVdbFile = "map.vdb";

std::int64_t nowNs() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

std::string seqName(std::uint64_t seq) {
  char name[32];
  std::snprintf(name, sizeof name, "%020llu", static_cast<unsigned long long>(seq));
  return name;
}

Status notFoundMap(const std::string& map) {
  return Status(StatusCode::kNotFound, "no map named '" + map + "'", "map");
}
Status notFoundRun(const std::string& map, const std::string& run) {
  return Status(StatusCode::kNotFound, "map '" + map + "' has no run named '" + run + "'", "run");
}

constexpr std::size_t kMeshFormats = 3;  // mapping::MeshFormat: kPly, kObj, kGlb
// Encoding slots of a block: one per mapping::MeshFormat, then the quantised block encoding.
constexpr std::size_t kQuantisedSlot = kMeshFormats;
constexpr std::size_t kEncodings = kMeshFormats + 1;
constexpr const char* kQuantisedMimeType = "application/vnd.adit.qmesh";
std::size_t formatIndex(mapping::MeshFormat f) { return static_cast<std::size_t>(f); }

// Encoded bytes made once, by whichever thread asks first (the writer at publication for the
// quantised delta blocks, else the first reader); the others wait for it and then share it.
// Readers poll at many times the ingest rate (the web viewer, `mesh?since=` clients), so
// encoding per request would cost more than fusion.
class EncodingCache {
 public:
  template <class Encode>
  const std::string& get(std::size_t slot, Encode&& encode) const {
    std::call_once(once_[slot], [&] { bytes_[slot] = encode(); });
    return bytes_[slot];
  }
  template <class Encode>
  const std::string& get(mapping::MeshFormat f, Encode&& encode) const {
    return get(formatIndex(f), std::forward<Encode>(encode));
  }

 private:
  mutable std::array<std::once_flag, kEncodings> once_;
  mutable std::array<std::string, kEncodings> bytes_;
};

template <class T>
void putLittle(std::string& out, T v) {
  static_assert(std::endian::native == std::endian::little, "qmesh is written little-endian");
  const auto at = out.size();
  out.resize(at + sizeof(T));
  std::memcpy(out.data() + at, &v, sizeof(T));
}

// The quantised block encoding "qmesh" v1 (docs/api.md, "Quantised mesh blocks"), little-endian:
//   0  char[4] "AQM1"     4  uint32 vertex count n     8  uint32 triangle count t
//   12 uint32 flags (bit 0: normals follow the positions; bit 1: indices are uint32, else uint16)
//   16 float32 origin_W[3] (metres: the block origin, block index x voxel size)
//   28 float32 scale_m (metres per position unit)
//   32 int16 positions[3n], p_W = origin_W + scale_m * q
//   then int8 normals[3n] (bit 0), n_W ~ q / 127 (renormalise); zero padding to a multiple of 4
//   then indices uint16[3t] or uint32[3t] (bit 1), counter-clockwise seen from outside.
// scale_m is voxel_size / 1024 (a 2 cm voxel: 0.02 mm steps, error at most half of that) unless
// a vertex lies over 32 voxels from the origin (the mesher's never do), then the smallest scale
// that fits. About 9 bytes per vertex + 6 per triangle against the GLB's 24 + 12 and its
// 700-byte glTF header per block: deltas are bytes that every poller receives, and at start-up
// (the map converging: each version re-meshes most blocks) their size is the poll latency.
std::string encodeQuantisedBlock(const mapping::TriangleMesh& mesh, const BlockIndex& block,
                                 double voxel_size_m) {
  const std::size_t n = mesh.vertices_W.size(), t = mesh.triangles.size();
  const bool normals = !mesh.normals_W.empty() && mesh.normals_W.size() == n;
  const bool wide = n > 65535;
  const Eigen::Vector3f origin =
      (Eigen::Vector3d(block.x, block.y, block.z) * voxel_size_m).cast<float>();
  float max_offset = 0;
  for (const auto& v : mesh.vertices_W)
    max_offset = std::max(max_offset, (v - origin).cwiseAbs().maxCoeff());
  float scale = static_cast<float>(voxel_size_m / 1024.0);
  if (max_offset / scale > 32767.0f) scale = max_offset / 32767.0f * (1.0f + 1e-6f);
  std::string out;
  out.reserve(32 + n * (normals ? 9 : 6) + 3 + t * (wide ? 12 : 6));
  out += "AQM1";
  putLittle(out, static_cast<std::uint32_t>(n));
  putLittle(out, static_cast<std::uint32_t>(t));
  putLittle(out, static_cast<std::uint32_t>((normals ? 1u : 0u) | (wide ? 2u : 0u)));
  for (int a = 0; a < 3; ++a) putLittle(out, origin[a]);
  putLittle(out, scale);
  const float inv = 1.0f / scale;
  for (const auto& v : mesh.vertices_W)
    for (int a = 0; a < 3; ++a)
      putLittle(out, static_cast<std::int16_t>(
                         std::clamp(std::lround((v[a] - origin[a]) * inv), -32767L, 32767L)));
  if (normals) {
    for (const auto& nv : mesh.normals_W)
      for (int a = 0; a < 3; ++a)
        putLittle(out,
                  static_cast<std::int8_t>(std::clamp(std::lround(nv[a] * 127.0f), -127L, 127L)));
    while (out.size() % 4 != 0) out += '\0';
  }
  for (const auto& tri : mesh.triangles)
    for (std::uint32_t i : tri) {
      if (wide)
        putLittle(out, i);
      else
        putLittle(out, static_cast<std::uint16_t>(i));
    }
  return out;
}

// One block of the published mesh. Immutable once shared (its cache fills on demand); a block
// re-meshed by a later batch is a new PublishedBlock, so cached bytes never go stale.
struct PublishedBlock {
  std::shared_ptr<const IncrementalMesher::BlockMesh> mesh;
  EncodingCache encoded;
};

// The mesh as published to readers: immutable once shared, apart from the caches of its
// encodings (the welded full mesh per format, for requests without a bounding box).
struct PublishedMesh {
  std::uint64_t mesher_version = 0;
  std::map<BlockIndex, std::shared_ptr<const PublishedBlock>> blocks;
  // What deltas send (ServiceConfig::mesh_delta_tolerance_voxels): per block, the copy last
  // sent in a delta -- the same object as in `blocks` unless the block was re-meshed since
  // within the tolerance. Same keys as `blocks`.
  std::map<BlockIndex, std::shared_ptr<const PublishedBlock>> delta_blocks;
  std::map<BlockIndex, std::uint64_t> removed;  // block -> mesher version of its removal
  EncodingCache full;
  mutable std::once_flag full_counts_once;
  mutable std::size_t full_vertices = 0, full_triangles = 0;
};

struct RunState {
  RunInfo info;  // static part (name, source, rig, created_ns) and counters
  std::vector<TrajectoryPose> trajectory;
  // A server-side source that ended for good (finished, failed, stopped by stopRun, or
  // interrupted beyond resuming): persisted with its final state, so a restart does not resume
  // it. Sources still running when the service stops are resumed at start-up (MapService::open).
  bool source_ended = false;
};

struct BatchTask {
  std::shared_ptr<const internal::Batch> batch;
  std::uint64_t wal_bytes = 0;
};
struct SnapshotTask {
  std::shared_ptr<std::promise<StatusOr<SnapshotInfo>>> done;
};
struct StopTask {};
using Task = std::variant<BatchTask, SnapshotTask, StopTask>;

struct EdgeKeyHash {
  std::size_t operator()(const mapping::EdgeKey& k) const noexcept {
    const auto h = static_cast<std::uint64_t>(static_cast<std::uint32_t>(k.x)) * 73856093ULL ^
                   static_cast<std::uint64_t>(static_cast<std::uint32_t>(k.y)) * 19349669ULL ^
                   static_cast<std::uint64_t>(static_cast<std::uint32_t>(k.z)) * 83492791ULL ^
                   static_cast<std::uint64_t>(k.axis) * 2654435761ULL;
    return static_cast<std::size_t>(h);
  }
};

// Welds per-block meshes by their edge keys (each vertex once; normals of seam copies summed
// and renormalised, as IncrementalMesher::mesh does).
mapping::TriangleMesh weldBlocks(
    const std::vector<std::shared_ptr<const IncrementalMesher::BlockMesh>>& blocks) {
  mapping::TriangleMesh out;
  std::unordered_map<mapping::EdgeKey, std::uint32_t, EdgeKeyHash> index;
  bool normals = !blocks.empty();
  for (const auto& b : blocks)
    normals = normals && b->mesh.normals_W.size() == b->mesh.vertices_W.size();
  std::vector<std::uint32_t> remap;
  for (const auto& b : blocks) {
    const auto& m = b->mesh;
    remap.resize(m.vertices_W.size());
    for (std::size_t v = 0; v < m.vertices_W.size(); ++v) {
      const auto [it, inserted] =
          index.try_emplace(b->edge_keys[v], static_cast<std::uint32_t>(out.vertices_W.size()));
      if (inserted) {
        out.vertices_W.push_back(m.vertices_W[v]);
        if (normals) out.normals_W.push_back(m.normals_W[v]);
      } else if (normals) {
        out.normals_W[it->second] += m.normals_W[v];
      }
      remap[v] = it->second;
    }
    for (const auto& t : m.triangles)
      out.triangles.push_back({remap[t[0]], remap[t[1]], remap[t[2]]});
  }
  for (auto& n : out.normals_W) {
    const float len = n.norm();
    if (len > 0) n /= len;
  }
  return out;
}

// Squared distance from p to triangle (a, b, c) (Ericson, "Real-Time Collision Detection",
// 5.1.5: the closest point by the Voronoi region of p).
float pointTriangleDistance2(const Eigen::Vector3f& p, const Eigen::Vector3f& a,
                             const Eigen::Vector3f& b, const Eigen::Vector3f& c) {
  const Eigen::Vector3f ab = b - a, ac = c - a, ap = p - a;
  const float d1 = ab.dot(ap), d2 = ac.dot(ap);
  if (d1 <= 0 && d2 <= 0) return ap.squaredNorm();
  const Eigen::Vector3f bp = p - b;
  const float d3 = ab.dot(bp), d4 = ac.dot(bp);
  if (d3 >= 0 && d4 <= d3) return bp.squaredNorm();
  const float vc = d1 * d4 - d3 * d2;
  if (vc <= 0 && d1 >= 0 && d3 <= 0) return (p - (a + ab * (d1 / (d1 - d3)))).squaredNorm();
  const Eigen::Vector3f cp = p - c;
  const float d5 = ab.dot(cp), d6 = ac.dot(cp);
  if (d6 >= 0 && d5 <= d6) return cp.squaredNorm();
  const float vb = d5 * d2 - d1 * d6;
  if (vb <= 0 && d2 >= 0 && d6 <= 0) return (p - (a + ac * (d2 / (d2 - d6)))).squaredNorm();
  const float va = d3 * d6 - d5 * d4;
  if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0)
    return (p - (b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))))).squaredNorm();
  const float denom = 1.0f / (va + vb + vc);
  return (p - (a + ab * (vb * denom) + ac * (vc * denom))).squaredNorm();
}

// Every vertex of `from` whose edge key `to` lacks is within sqrt(tol2) of to's surface.
bool unmatchedNearSurface(
    const IncrementalMesher::BlockMesh& from, const IncrementalMesher::BlockMesh& to,
    const std::unordered_map<mapping::EdgeKey, std::uint32_t, EdgeKeyHash>& to_keys, float tol2) {
  const auto& tv = to.mesh.vertices_W;
  for (std::size_t i = 0; i < from.mesh.vertices_W.size(); ++i) {
    if (to_keys.count(from.edge_keys[i])) continue;
    const Eigen::Vector3f& p = from.mesh.vertices_W[i];
    bool near = false;
    for (const auto& t : to.mesh.triangles) {
      if (pointTriangleDistance2(p, tv[t[0]], tv[t[1]], tv[t[2]]) <= tol2) {
        near = true;
        break;
      }
    }
    if (!near) return false;
  }
  return true;
}

// True when the re-meshed block `now` is within tolerance_m of the copy `sent` last sent in a
// delta (ServiceConfig::mesh_delta_tolerance_voxels), both ways: a vertex on the same cube edge
// (edge key) as one of the other copy moved at most tolerance_m; any other vertex (a cube that
// changed its triangles: the surface grew, shrank or re-triangulated) lies within tolerance_m
// of the other copy's triangles. tolerance_m <= 0: never (exact deltas).
bool withinTolerance(const IncrementalMesher::BlockMesh& sent,
                     const IncrementalMesher::BlockMesh& now, float tolerance_m) {
  if (!(tolerance_m > 0)) return false;
  const auto& sm = sent.mesh;
  const auto& nm = now.mesh;
  if (sm.triangles.empty() || nm.triangles.empty())
    return sm.triangles.empty() == nm.triangles.empty();
  if (sent.edge_keys.size() != sm.vertices_W.size() || now.edge_keys.size() != nm.vertices_W.size())
    return false;
  // (Normals are not compared: they follow the surface.)
  const float tol2 = tolerance_m * tolerance_m;
  std::unordered_map<mapping::EdgeKey, std::uint32_t, EdgeKeyHash> sent_keys, now_keys;
  sent_keys.reserve(sent.edge_keys.size());
  now_keys.reserve(now.edge_keys.size());
  for (std::size_t i = 0; i < sent.edge_keys.size(); ++i)
    sent_keys.emplace(sent.edge_keys[i], static_cast<std::uint32_t>(i));
  for (std::size_t i = 0; i < now.edge_keys.size(); ++i) {
    now_keys.emplace(now.edge_keys[i], static_cast<std::uint32_t>(i));
    auto it = sent_keys.find(now.edge_keys[i]);
    if (it != sent_keys.end() &&
        (nm.vertices_W[i] - sm.vertices_W[it->second]).squaredNorm() > tol2)
      return false;
  }
  return unmatchedNearSurface(now, sent, sent_keys, tol2) &&
         unmatchedNearSurface(sent, now, now_keys, tol2);
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// One map: its files, its writer (executor thread) and its published state.
struct MapState {
  std::string name;
  std::string dir;
  MapConfig config;
  std::int64_t created_ns = 0;
  std::uint64_t version_base = 0;  // added to mesher versions (MeshResponse::version)
  const ServiceConfig* service = nullptr;

  // Ack side: WAL appends and seq assignment, in this order of locking:
  // sync_mutex -> ingest_mutex -> state_mutex -> queue_mutex.
  std::mutex ingest_mutex;
  internal::WalWriter wal;
  std::uint64_t acked_seq = 0;  // last seq written to the WAL; guarded by ingest_mutex
  // Group commit (ingestValidated): batches written but not yet fdatasync'ed, ascending seq
  // (guarded by ingest_mutex), and the last seq known durable (guarded by sync_mutex, held by
  // the one thread that syncs).
  std::deque<BatchTask> unsynced;
  std::mutex sync_mutex;
  std::uint64_t durable_seq = 0;
  std::unordered_set<ViewId> used_views;
  ViewId reserved_views_top = 0;  // view ids handed to server-side sources (nextFreeView)
  bool deleted = false;

  // Metadata writes (createRun) are serialised by this.
  std::mutex meta_mutex;

  // Server-side sources of runs (survey_source.hpp), by run; stopped before the map goes.
  std::mutex sources_mutex;
  std::map<std::string, std::unique_ptr<internal::SurveySource>> sources;

  void stopSources() {
    std::map<std::string, std::unique_ptr<internal::SurveySource>> all;
    {
      std::lock_guard lock(sources_mutex);
      all.swap(sources);
    }
    for (auto& [n, src] : all) src->stop();
  }

  // Counters, runs, trajectories.
  mutable std::mutex state_mutex;
  mutable std::condition_variable fused_cv;
  std::map<std::string, RunState> runs;
  std::uint64_t state_acked_seq = 0;
  std::uint64_t fused_seq = 0;
  std::uint64_t meshed_seq = 0;  // last batch whose effect is in the published mesh
  std::uint64_t acked_measurements = 0;
  std::uint64_t fused_measurements = 0;
  std::uint64_t snapshot_count = 0;
  std::uint64_t fusion_errors = 0;
  std::string last_fusion_error;
  std::optional<SnapshotInfo> last_snapshot;
  std::vector<std::uint64_t> kept_snapshots;  // seqs on disk, ascending
  std::atomic<std::uint64_t> wal_bytes{0};

  // Executor queue.
  std::mutex queue_mutex;
  std::condition_variable queue_cv;
  std::deque<Task> queue;
  std::thread executor;

  // Writer-owned; readers of the volume take volume_mutex shared.
  mutable std::shared_mutex volume_mutex;
  std::unique_ptr<mapping::TsdfVolume> volume;
  // MapConfig::per_run_meshes: one volume per run that has fused measurements.
  std::map<std::string, std::unique_ptr<mapping::TsdfVolume>> run_volumes;
  mapping::KeyframeStore keyframes;
  std::unique_ptr<IncrementalMesher> mesher;
  std::uint64_t batches_since_snapshot = 0;
  std::uint64_t wal_bytes_since_snapshot = 0;
  // Fused into the volume, not yet meshed and published (flushPublish): the changed blocks and
  // the last such batch (0: none).
  mapping::ChangedBlocks pending_changed;
  std::uint64_t pending_seq = 0;
  std::chrono::steady_clock::time_point last_publish{};
  int fused_waiters = 0;  // guarded by queue_mutex

  // Published mesh: an immutable snapshot swapped under a mutex that is held only to copy or
  // replace the pointer (libstdc++ 12's std::atomic<shared_ptr> is a spin lock as well, and
  // ThreadSanitizer does not understand it).
  mutable std::mutex published_mutex;
  std::shared_ptr<const PublishedMesh> published = std::make_shared<const PublishedMesh>();

  std::shared_ptr<const PublishedMesh> loadPublished() const {
    std::lock_guard lock(published_mutex);
    return published;
  }
  void storePublished(std::shared_ptr<const PublishedMesh> next) {
    std::lock_guard lock(published_mutex);
    published.swap(next);
    // `next` (the old snapshot) is released outside the lock when the last reader drops it.
  }

  std::string walDir() const { return (fs::path(dir) / "wal").string(); }
  std::string snapshotsDir() const { return (fs::path(dir) / "snapshots").string(); }

  // --- metadata ---
  std::string encodeMeta(const std::map<std::string, RunState>& run_map) const {
    internal::Writer w;
    w.str(name);
    w.i64(created_ns);
    internal::encodeMapConfig(config, w);
    w.u64(run_map.size());
    for (const auto& [run_name, r] : run_map) {
      w.str(run_name);
      w.u8(static_cast<std::uint8_t>(r.info.source));
      w.str(r.info.source_uri);
      internal::encodeRig(r.info.rig, w);
      w.i64(r.info.created_ns);
    }
    // Fields added later follow the runs, so older files still read.
    w.boolean(config.per_run_meshes);
    w.u64(run_map.size());
    for (const auto& [run_name, r] : run_map) {
      const SourceConfig& c = r.info.source_config;
      w.str(run_name);
      w.str(c.scene);
      w.str(c.motion);
      w.f64(c.speed_m_per_s);
      w.f64(c.frame_rate_hz);
      w.pod(static_cast<std::int32_t>(c.width_px));
      w.pod(static_cast<std::int32_t>(c.height_px));
      w.u64(c.seed);
      w.str(c.data_dir);
      w.str(c.dataset);
      w.u64(c.sensors.size());
      for (const auto& n : c.sensors) w.str(n);
      w.i64(c.max_frames);
      w.boolean(c.real_time);
      w.pod(static_cast<std::int32_t>(c.max_disparity_px));
      w.f64(c.max_depth_m);
    }
    // Third block: Aravis settings and the sources' persisted end state.
    w.u64(run_map.size());
    for (const auto& [run_name, r] : run_map) {
      const SourceConfig& c = r.info.source_config;
      w.str(run_name);
      w.u64(c.cameras.size());
      for (const auto& cam : c.cameras) {
        w.str(cam.left);
        w.str(cam.right);
        w.str(cam.left_name);
        w.str(cam.right_name);
      }
      w.str(c.calibration);
      w.str(c.trigger);
      w.f64(c.pairing_tolerance_ms);
      w.u8(r.source_ended ? static_cast<std::uint8_t>(r.info.progress.state) : std::uint8_t{0});
      w.str(r.source_ended ? r.info.progress.error : std::string());
      w.u64(r.info.progress.resumes);
      w.u64(r.source_ended ? r.info.progress.frames_processed : 0);
    }
    // Fourth block: config fields added later.
    w.f64(config.mesh_max_sigma_m);
    return internal::sealFile(kMapMetaMagic, w.bytes());
  }

  // Rewrites map.meta from the current runs (a source's end state changed).
  Status persistMeta() {
    std::lock_guard mlock(meta_mutex);
    std::map<std::string, RunState> copy;
    {
      std::lock_guard lock(state_mutex);
      for (const auto& [n, r] : runs) {
        copy[n].info = r.info;
        copy[n].source_ended = r.source_ended;
      }
    }
    return internal::writeFileAtomic((fs::path(dir) / kMapMetaFile).string(), encodeMeta(copy));
  }

  // --- fusion (writer thread, or recovery before the executor starts) ---
  // Fuses one measurement into `target` (the map's volume or a run's).
  StatusOr<mapping::ChangedBlocks> integrateInto(mapping::TsdfVolume& target,
                                                 const Measurement& m) const {
    const mapping::WeightModel weights = internal::toWeightModel(config.weights);
    Eigen::Isometry3d T;
    T.matrix() = m.T_W_S;
    if (m.kind == Measurement::Kind::kPoints) {
      mapping::PointIntegrationOptions o;
      o.view_id = m.view_id;
      o.weights = weights;
      o.space_carving = config.space_carving;
      o.lateral_kernel_voxels = config.lateral_kernel_voxels;
      std::vector<float> sigmas;
      if (m.points.sigma_m.size() == 1) {
        sigmas.assign(m.points.points_S.size(), m.points.sigma_m[0]);
        o.sigma_m = sigmas;
      } else {
        o.sigma_m = m.points.sigma_m;
      }
      return mapping::integratePoints(target, T, m.points.origin_S, m.points.points_S, o);
    }
    const DepthData& d = m.depth;
    mapping::DepthImageView view;
    if (!d.depth_m.empty()) {
      view.depth_m = d.depth_m.data();
    } else {
      view.depth_raw = d.depth_raw.data();
      view.raw_per_m = d.raw_per_m;
    }
    view.width_px = d.width_px;
    view.height_px = d.height_px;
    mapping::DepthIntegrationOptions o;
    o.view_id = m.view_id;
    o.weights = weights;
    o.min_depth_m = d.min_depth_m;
    o.max_depth_m = d.max_depth_m;
    o.space_carving = config.space_carving;
    return mapping::integrateDepth(target, view, d.intrinsics, T, o);
  }

  mapping::VolumeConfig runVolumeConfig() const {
    mapping::VolumeConfig c = internal::toVolumeConfig(config);
    c.track_moments = false;
    return c;
  }

  Status integrate(const internal::Batch& batch, mapping::ChangedBlocks& changed) {
    std::string sensor;
    {
      std::lock_guard lock(state_mutex);
      auto it = runs.find(batch.run);
      if (it != runs.end() && it->second.info.rig) sensor = it->second.info.rig->name;
    }
    Status first_error;
    const auto note = [&](const Status& s, std::size_t i) {
      if (first_error.isOk())
        first_error = internal::withFieldPrefix(
            s, "seq " + std::to_string(batch.seq) + " measurements[" + std::to_string(i) + "].");
    };
    std::unique_lock vlock(volume_mutex);
    mapping::TsdfVolume* run_volume = nullptr;
    if (config.per_run_meshes) {
      auto& slot = run_volumes[batch.run];
      if (!slot) slot = std::make_unique<mapping::TsdfVolume>(runVolumeConfig());
      run_volume = slot.get();
    }
    for (std::size_t i = 0; i < batch.measurements.size(); ++i) {
      const Measurement& m = batch.measurements[i];
      StatusOr<mapping::ChangedBlocks> r = integrateInto(*volume, m);
      if (!r) {
        note(r.status(), i);
        continue;
      }
      changed.insert(changed.end(), r->begin(), r->end());
      if (run_volume) {
        if (StatusOr<mapping::ChangedBlocks> rr = integrateInto(*run_volume, m); !rr)
          note(rr.status(), i);
      }
      if (m.view_id != mapping::kNoView && !(batch.keyframe && batch.keyframe->id == m.view_id)) {
        mapping::Keyframe kf;
        kf.id = m.view_id;
        kf.run = batch.run;
        kf.sensor = sensor;
        kf.T_W_S.matrix() = m.T_W_S;
        kf.covariance = m.covariance ? *m.covariance : Matrix6d::Zero();
        kf.stamp_ns = m.stamp_ns;
        if (Status s = keyframes.add(std::move(kf)); !s) note(s, i);
      }
    }
    if (batch.keyframe) {
      mapping::Keyframe kf = *batch.keyframe;
      kf.run = batch.run;
      if (kf.sensor.empty()) kf.sensor = sensor;
      if (Status s = keyframes.add(std::move(kf)); !s && first_error.isOk())
        first_error =
            internal::withFieldPrefix(s, "seq " + std::to_string(batch.seq) + " keyframe.");
    }
    return first_error;
  }

  void markFused(const internal::Batch& batch, const Status& fusion) {
    std::lock_guard lock(state_mutex);
    fused_seq = batch.seq;
    fused_measurements += batch.measurements.size();
    auto it = runs.find(batch.run);
    if (it != runs.end()) {
      it->second.info.fused_batches += 1;
      it->second.info.fused_measurements += batch.measurements.size();
      it->second.info.fused_seq = batch.seq;
    }
    if (!fusion) {
      ++fusion_errors;
      last_fusion_error = fusion.toString();
    }
    fused_cv.notify_all();
  }

  // Records an acked batch in the run's trajectory and counters (state_mutex held).
  void recordAcked(const internal::Batch& batch) {
    state_acked_seq = batch.seq;
    acked_measurements += batch.measurements.size();
    auto it = runs.find(batch.run);
    if (it == runs.end()) return;
    RunState& r = it->second;
    r.info.acked_batches += 1;
    r.info.acked_measurements += batch.measurements.size();
    r.info.acked_seq = batch.seq;
    if (batch.pose) {
      // A tracked body pose stands for the batch (its measurements are the rigs' views).
      const TrackedPose& tp = *batch.pose;
      TrajectoryPose p;
      p.seq = batch.seq;
      p.index = 0;
      p.stamp_ns = tp.stamp_ns;
      p.T_W_S = tp.T_W_B;
      p.covariance = tp.covariance;
      p.view_id = tp.view_id;
      p.tracking =
          PoseTracking{tp.reference, tp.reference_switched, tp.inlier_ratio, tp.position_error_m};
      r.trajectory.push_back(p);
      return;
    }
    for (std::size_t i = 0; i < batch.measurements.size(); ++i) {
      const Measurement& m = batch.measurements[i];
      TrajectoryPose p;
      p.seq = batch.seq;
      p.index = static_cast<std::uint32_t>(i);
      p.stamp_ns = m.stamp_ns;
      p.T_W_S = m.T_W_S;
      p.covariance = m.covariance;
      p.view_id = m.view_id;
      r.trajectory.push_back(p);
    }
  }

  void publish() {
    auto current = loadPublished();
    const std::uint64_t v = mesher->version();
    if (v == current->mesher_version) return;
    IncrementalMesher::Delta d = mesher->changesSince(current->mesher_version);
    auto next = std::make_shared<PublishedMesh>();
    next->blocks = current->blocks;  // unchanged blocks keep their cached encodings
    next->delta_blocks = current->delta_blocks;
    next->removed = current->removed;
    next->mesher_version = d.version;
    const float tolerance_m =
        static_cast<float>(service->mesh_delta_tolerance_voxels * config.voxel_size_m);
    for (auto& b : d.changed) {
      next->removed.erase(b.block);
      const BlockIndex key = b.block;
      auto block = std::make_shared<PublishedBlock>();
      block->mesh = std::make_shared<const IncrementalMesher::BlockMesh>(std::move(b));
      auto sent = current->delta_blocks.find(key);
      if (sent == current->delta_blocks.end() ||
          !withinTolerance(*sent->second->mesh, *block->mesh, tolerance_m)) {
        // Deltas send this copy: its quantised bytes (what the web viewer and the pollers ask
        // for) are made here, on the writer, so no reader waits for an encode (a few
        // microseconds per block; the other formats stay on demand).
        block->encoded.get(kQuantisedSlot, [&] {
          return encodeQuantisedBlock(block->mesh->mesh, key, config.voxel_size_m);
        });
        next->delta_blocks[key] = block;
      }
      next->blocks[key] = std::move(block);
    }
    for (const BlockIndex& r : d.removed) {
      next->blocks.erase(r);
      next->delta_blocks.erase(r);
      next->removed[r] = d.version;
    }
    storePublished(std::shared_ptr<const PublishedMesh>(std::move(next)));
  }

  // Fuses one batch into the volume (it counts as fused now: queries of the volume and
  // snapshots see it). Meshing and publication are coalesced (flushPublish): the batch's
  // changed blocks join `pending_changed`.
  void applyBatch(const BatchTask& task) {
    mapping::ChangedBlocks changed;
    Status fusion = integrate(*task.batch, changed);
    pending_changed.insert(pending_changed.end(), changed.begin(), changed.end());
    pending_seq = task.batch->seq;
    markFused(*task.batch, fusion);
    ++batches_since_snapshot;
    wal_bytes_since_snapshot += task.wal_bytes;
  }

  // Re-meshes the blocks changed since the last publication (once, however many batches
  // changed them), publishes the new mesh version and then advances meshed_seq, so
  // waitFused(seq) followed by mesh() always sees batch seq. Versions stay strictly
  // increasing: one mesher update per publication.
  void flushPublish() {
    if (pending_seq == 0) return;
    Status mesh_status;
    try {
      std::sort(pending_changed.begin(), pending_changed.end());
      pending_changed.erase(std::unique(pending_changed.begin(), pending_changed.end()),
                            pending_changed.end());
      // The mesher reads the volume; this thread is its only writer, so no lock is needed
      // (readers of the volume may run concurrently with it).
      mesher->update(*volume, pending_changed);
      publish();
    } catch (const std::exception& e) {
      mesh_status = Status(StatusCode::kInternal, std::string("meshing threw: ") + e.what(), "seq");
    }
    pending_changed.clear();
    {
      std::lock_guard lock(state_mutex);
      meshed_seq = pending_seq;
      if (!mesh_status) {
        ++fusion_errors;
        last_fusion_error = mesh_status.toString();
      }
    }
    fused_cv.notify_all();
    pending_seq = 0;
    last_publish = std::chrono::steady_clock::now();
  }

  bool publishDue() const {
    return std::chrono::steady_clock::now() - last_publish >=
           std::chrono::milliseconds(service->mesh_interval_ms);
  }

  // --- snapshots (writer thread) ---
  StatusOr<SnapshotInfo> snapshot() {
    const auto t0 = std::chrono::steady_clock::now();
    std::uint64_t seq = 0;
    std::map<std::string, std::vector<TrajectoryPose>> trajectories;
    {
      std::lock_guard lock(state_mutex);
      seq = fused_seq;
      if (last_snapshot && last_snapshot->seq == seq) return *last_snapshot;
      for (const auto& [run_name, r] : runs) {
        auto& t = trajectories[run_name];
        for (const auto& p : r.trajectory)
          if (p.seq <= seq) t.push_back(p);
      }
    }
    const std::string snap_dir = (fs::path(snapshotsDir()) / seqName(seq)).string();
    std::error_code ec;
    fs::remove_all(snap_dir, ec);  // an incomplete earlier attempt at the same seq
    if (Status s = internal::createDirectoryDurable(snap_dir); !s) return s;
    const std::string vdb = (fs::path(snap_dir) / kVdbFile).string();
    if (Status s = mapping::writeSnapshot(*volume, &keyframes, vdb,
                                          {{"map", name}, {"seq", std::to_string(seq)}});
        !s)
      return s;
    for (const auto& [run_name, run_volume] : run_volumes) {
      const std::string path = (fs::path(snap_dir) / ("run-" + run_name + ".vdb")).string();
      if (Status s = mapping::writeSnapshot(*run_volume, nullptr, path,
                                            {{"map", name}, {"run", run_name}});
          !s)
        return s;
    }
    internal::Writer w;
    w.u64(seq);
    w.u64(trajectories.size());
    for (const auto& [run_name, t] : trajectories) {
      w.str(run_name);
      w.u64(t.size());
      for (const auto& p : t) {
        w.u64(p.seq);
        w.u32(p.index);
        w.i64(p.stamp_ns);
        internal::encodeMatrix4(p.T_W_S, w);
        w.boolean(p.covariance.has_value());
        if (p.covariance) internal::encodeMatrix6(*p.covariance, w);
        w.u32(p.view_id);
      }
    }
    // Added later (older state files end above): the tracking figures of tracked poses.
    w.u64(trajectories.size());
    for (const auto& [run_name, t] : trajectories) {
      w.str(run_name);
      std::uint64_t n = 0;
      for (const auto& p : t) n += p.tracking ? 1 : 0;
      w.u64(n);
      for (std::size_t i = 0; i < t.size(); ++i) {
        if (!t[i].tracking) continue;
        const PoseTracking& k = *t[i].tracking;
        w.u64(i);
        w.u32(k.reference);
        w.boolean(k.reference_switched);
        w.f64(k.inlier_ratio);
        w.boolean(k.position_error_m.has_value());
        w.f64(k.position_error_m.value_or(0.0));
      }
    }
    // state.bin last: a snapshot directory without a valid one is incomplete.
    if (Status s = internal::writeFileAtomic((fs::path(snap_dir) / kStateFile).string(),
                                             internal::sealFile(kSnapStateMagic, w.bytes()));
        !s)
      return s;
    if (Status s = internal::fsyncDirectory(snapshotsDir()); !s) return s;

    SnapshotInfo info;
    info.map = name;
    info.seq = seq;
    info.created_ns = nowNs();
    info.directory = snap_dir;
    for (const auto& e : fs::directory_iterator(snap_dir, ec))
      if (e.is_regular_file(ec)) info.bytes += static_cast<std::uint64_t>(e.file_size(ec));
    info.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();

    std::vector<std::uint64_t> drop;
    {
      std::lock_guard lock(state_mutex);
      last_snapshot = info;
      ++snapshot_count;
      kept_snapshots.push_back(seq);
      std::sort(kept_snapshots.begin(), kept_snapshots.end());
      while (kept_snapshots.size() > service->keep_snapshots) {
        drop.push_back(kept_snapshots.front());
        kept_snapshots.erase(kept_snapshots.begin());
      }
    }
    for (std::uint64_t old : drop) fs::remove_all(fs::path(snapshotsDir()) / seqName(old), ec);
    batches_since_snapshot = 0;
    wal_bytes_since_snapshot = 0;

    // Rotate the WAL and drop the segments every kept snapshot already contains.
    std::uint64_t oldest_kept = seq;
    {
      std::lock_guard lock(state_mutex);
      oldest_kept = kept_snapshots.front();
    }
    {
      std::lock_guard ilock(ingest_mutex);
      if (!deleted) {
        if (Status s = wal.rotate(acked_seq + 1); !s) return s;
      }
    }
    const auto segments = internal::listWalSegments(walDir());
    for (std::size_t i = 0; i + 1 < segments.size(); ++i) {
      // Segment i holds seqs [first_i, first_{i+1}); deletable when all are <= oldest_kept.
      if (segments[i + 1].first_seq <= oldest_kept + 1) {
        if (fs::remove(segments[i].path, ec)) wal_bytes -= segments[i].bytes;
      }
    }
    return info;
  }

  StatusOr<SnapshotInfo> snapshotNoThrow() {
    try {
      return snapshot();
    } catch (const std::exception& e) {
      return Status(StatusCode::kInternal, std::string("snapshot threw: ") + e.what(), "map");
    }
  }

  // --- executor ---
  // Applies the queued tasks in order. Meshing is coalesced (ServiceConfig::mesh_interval_ms):
  // after a batch the mesh is published when the interval since the last publication is over,
  // or at once when the queue is empty and a waitFused() caller is waiting; an idle executor
  // with unpublished batches publishes at the interval's end. Snapshots and stop publish first.
  void run() {
    for (;;) {
      Task task;
      {
        std::unique_lock lock(queue_mutex);
        bool flush = false;
        while (queue.empty()) {
          if (pending_seq == 0) {
            queue_cv.wait(lock);
            continue;
          }
          if (fused_waiters > 0 || publishDue()) {
            flush = true;
            break;
          }
          queue_cv.wait_until(lock,
                              last_publish + std::chrono::milliseconds(service->mesh_interval_ms));
        }
        if (flush) {
          lock.unlock();
          flushPublish();
          continue;
        }
        task = std::move(queue.front());
        queue.pop_front();
      }
      if (std::holds_alternative<StopTask>(task)) {
        flushPublish();
        return;
      }
      if (auto* snap = std::get_if<SnapshotTask>(&task)) {
        snap->done->set_value(snapshotNoThrow());
        continue;
      }
      const BatchTask& batch = std::get<BatchTask>(task);
      try {
        applyBatch(batch);
      } catch (const std::exception& e) {
        // A broken invariant in fusion: record it, keep the map serving (the batch stays in
        // the WAL and is fused again after a restart).
        pending_seq = batch.batch->seq;
        markFused(*batch.batch,
                  Status(StatusCode::kInternal, std::string("fusion threw: ") + e.what(), "seq"));
      }
      if (publishDue()) flushPublish();
      const bool by_batches = service->snapshot_every_batches > 0 &&
                              batches_since_snapshot >= service->snapshot_every_batches;
      const bool by_bytes = service->snapshot_every_wal_bytes > 0 &&
                            wal_bytes_since_snapshot >= service->snapshot_every_wal_bytes;
      if (by_batches || by_bytes) {
        StatusOr<SnapshotInfo> s = snapshotNoThrow();
        if (!s) {
          std::lock_guard lock(state_mutex);
          ++fusion_errors;
          last_fusion_error = "automatic snapshot failed: " + s.status().toString();
        }
      }
    }
  }

  // waitFused() callers announce themselves so that an idle executor publishes at once.
  void addFusedWaiter(int delta) {
    {
      std::lock_guard lock(queue_mutex);
      fused_waiters += delta;
    }
    if (delta > 0) queue_cv.notify_all();
  }

  void push(Task task) {
    {
      std::lock_guard lock(queue_mutex);
      queue.push_back(std::move(task));
    }
    queue_cv.notify_one();
  }

  void start() {
    executor = std::thread([this] { run(); });
  }

  void stop() {
    if (!executor.joinable()) return;
    push(StopTask{});
    executor.join();
  }

  // --- readers ---
  MapInfo info() const {
    MapInfo out;
    out.name = name;
    out.config = config;
    out.created_ns = created_ns;
    {
      std::lock_guard lock(state_mutex);
      for (const auto& [run_name, r] : runs) out.runs.push_back(run_name);
      out.acked_seq = state_acked_seq;
      out.fused_seq = fused_seq;
      out.meshed_seq = meshed_seq;
      out.acked_measurements = acked_measurements;
      out.fused_measurements = fused_measurements;
      out.queue_depth = static_cast<std::size_t>(state_acked_seq - fused_seq);
      out.snapshot_count = snapshot_count;
      if (last_snapshot) out.last_snapshot_seq = last_snapshot->seq;
      out.fusion_errors = fusion_errors;
      out.last_fusion_error = last_fusion_error;
      for (const auto& [run_name, r] : runs)
        out.memory_bytes += r.trajectory.capacity() * sizeof(TrajectoryPose);
    }
    auto mesh = loadPublished();
    out.mesh_version = version_base + mesh->mesher_version;
    out.mesh_blocks = mesh->blocks.size();
    for (const auto& [b, pb] : mesh->blocks) {
      const auto& m = *pb->mesh;
      out.memory_bytes += m.mesh.vertices_W.size() * 24 + m.mesh.triangles.size() * 12 +
                          m.edge_keys.size() * sizeof(mapping::EdgeKey);
    }
    {
      std::shared_lock vlock(volume_mutex);
      out.voxel_count = volume->observedVoxelCount();
      out.block_count = volume->blockCount();
      out.memory_bytes += volume->memoryUsage().totalBytes();
      for (const auto& [run_name, v] : run_volumes)
        out.memory_bytes += v->memoryUsage().totalBytes();
    }
    out.wal_bytes = wal_bytes.load();
    return out;
  }
};

// ---------------------------------------------------------------------------------------------
// A server-side source's access to its map (survey_source.hpp). The source is stopped before
// the map state and the service go, so the raw pointers stay valid while it runs.
class ServiceSourceSink : public internal::SourceSink {
 public:
  ServiceSourceSink(MapService* service, MapState* st, std::string run)
      : service_(service), st_(st), run_(std::move(run)) {}

  StatusOr<std::vector<mapping::ViewVotes>> visibleViews(
      const mapping::VisibleViewsQuery& query) override {
    // The reader lock: the writer holds it only while integrating one batch.
    std::shared_lock lock(st_->volume_mutex);
    return mapping::visibleViews(*st_->volume, query);
  }
  std::optional<mapping::Keyframe> keyframe(ViewId id) override { return st_->keyframes.get(id); }
  StatusOr<std::uint64_t> ingest(IngestRequest&& request) override {
    request.map = st_->name;
    request.run = run_;
    auto ack = service_->ingest(std::move(request));
    if (!ack) return ack.status();
    return ack->acked_seq;
  }
  Status waitIntegrated(std::uint64_t seq) override {
    std::unique_lock lock(st_->state_mutex);
    if (!st_->fused_cv.wait_for(lock, std::chrono::seconds(120),
                                [&] { return st_->fused_seq >= seq; }))
      return Status(StatusCode::kUnavailable,
                    "timed out waiting for seq " + std::to_string(seq) + " to be fused", "seq");
    return Status::ok();
  }
  // Each source gets a block of kViewBlock ids above every id in use or reserved, so sources
  // running at once in one map never collide (a block lasts 40 hours at 7 frames/s).
  ViewId nextFreeView() override {
    constexpr ViewId kViewBlock = 1u << 20;
    std::lock_guard lock(st_->ingest_mutex);
    ViewId top = st_->reserved_views_top;
    for (ViewId v : st_->used_views) top = std::max(top, v);
    const ViewId first = top + 1;
    st_->reserved_views_top = first + kViewBlock - 1;
    return first;
  }
  // The config is fixed at creation, so no lock is needed.
  double meshMaxSigma() const override { return st_->config.mesh_max_sigma_m; }
  void progress(const SourceProgress& p) override {
    const bool ended = p.state == SourceProgress::State::kFinished ||
                       p.state == SourceProgress::State::kFailed ||
                       p.state == SourceProgress::State::kInterrupted;
    {
      std::lock_guard lock(st_->state_mutex);
      auto it = st_->runs.find(run_);
      if (it == st_->runs.end()) return;
      it->second.info.progress = p;
      if (ended) it->second.source_ended = true;
    }
    // Not resumed after a restart (a failure to persist it only means it would be resumed).
    if (ended) (void)st_->persistMeta();
  }

 private:
  MapService* service_;
  MapState* st_;
  std::string run_;
};

// ---------------------------------------------------------------------------------------------
struct MapService::Impl {
  ServiceConfig config;
  std::string root;
  RecoveryReport report;
  mutable std::shared_mutex maps_mutex;
  std::map<std::string, std::shared_ptr<MapState>> maps;
  std::mutex epoch_mutex;
  std::uint64_t last_epoch_seconds = 0;

  std::atomic<std::uint64_t> batches_ingested{0}, measurements_ingested{0}, batches_rejected{0};

  std::string mapsDir() const { return (fs::path(root) / "maps").string(); }
  std::string trashDir() const { return (fs::path(root) / "trash").string(); }

  // A fresh version base for a map instance: seconds since 2024-01-01 (strictly increasing
  // over instances) shifted left by 21, so versions grow across restarts and re-creations and
  // stay below 2^53 until about 2160: JSON clients (JavaScript's doubles) read them exactly.
  // An instance would have to publish 2^21 versions per second of its age to reach the base
  // of a later instance.
  std::uint64_t nextVersionBase() {
    constexpr std::uint64_t kEpoch2024_s = 1'704'067'200;
    constexpr int kVersionBaseShift = 21;
    std::lock_guard lock(epoch_mutex);
    const auto now_s = static_cast<std::uint64_t>(nowNs() / 1'000'000'000);
    const std::uint64_t since_epoch_s = now_s > kEpoch2024_s ? now_s - kEpoch2024_s : 0;
    last_epoch_seconds = std::max(since_epoch_s, last_epoch_seconds + 1);
    return last_epoch_seconds << kVersionBaseShift;
  }

  std::shared_ptr<MapState> find(const std::string& name) const {
    std::shared_lock lock(maps_mutex);
    auto it = maps.find(name);
    return it == maps.end() ? nullptr : it->second;
  }

  std::shared_ptr<MapState> newState(const std::string& name, const MapConfig& cfg) {
    auto st = std::make_shared<MapState>();
    st->name = name;
    st->dir = (fs::path(mapsDir()) / name).string();
    st->config = cfg;
    st->service = &config;
    st->version_base = nextVersionBase();
    st->volume = std::make_unique<mapping::TsdfVolume>(internal::toVolumeConfig(cfg));
    st->mesher = std::make_unique<IncrementalMesher>(internal::toMesherConfig(cfg));
    return st;
  }

  Status recoverMap(const std::string& dir, RecoveryReport::MapRecovery& rep,
                    std::shared_ptr<MapState>& out);
};

Status MapService::Impl::recoverMap(const std::string& dir, RecoveryReport::MapRecovery& rep,
                                    std::shared_ptr<MapState>& out) {
  const std::string meta_path = (fs::path(dir) / kMapMetaFile).string();
  StatusOr<std::string> raw = internal::readWholeFile(meta_path);
  if (!raw) return raw.status();
  StatusOr<std::string> payload = internal::unsealFile(kMapMetaMagic, *raw, meta_path);
  if (!payload) return payload.status();
  internal::Reader r(*payload);
  const std::string name = r.str();
  const std::int64_t created_ns = r.i64();
  MapConfig cfg = internal::decodeMapConfig(r);
  const std::uint64_t n_runs = r.u64();
  if (r.failed() || name != fs::path(dir).filename().string())
    return Status(StatusCode::kDataLoss, "map metadata is corrupt", meta_path);
  CreateMapRequest check{name, cfg};
  if (Status s = check.validate(); !s)
    return Status(StatusCode::kDataLoss, "map metadata holds an invalid config: " + s.toString(),
                  meta_path);
  std::vector<RunState> run_list;
  for (std::uint64_t i = 0; i < n_runs && !r.failed(); ++i) {
    RunState run;
    run.info.map = name;
    run.info.name = r.str();
    run.info.source = static_cast<SourceKind>(std::min<std::uint8_t>(r.u8(), 3));
    run.info.source_uri = r.str();
    run.info.rig = internal::decodeRig(r);
    run.info.created_ns = r.i64();
    run_list.push_back(std::move(run));
  }
  if (!r.failed() && !r.atEnd()) cfg.per_run_meshes = r.boolean();
  if (!r.failed() && !r.atEnd()) {
    const std::uint64_t n = r.u64();
    for (std::uint64_t i = 0; i < n && !r.failed(); ++i) {
      const std::string run_name = r.str();
      SourceConfig c;
      c.scene = r.str();
      c.motion = r.str();
      c.speed_m_per_s = r.f64();
      c.frame_rate_hz = r.f64();
      c.width_px = r.pod<std::int32_t>();
      c.height_px = r.pod<std::int32_t>();
      c.seed = r.u64();
      c.data_dir = r.str();
      c.dataset = r.str();
      const std::uint64_t ns = r.u64();
      for (std::uint64_t k = 0; k < ns && !r.failed() && k < payload->size(); ++k)
        c.sensors.push_back(r.str());
      c.max_frames = r.i64();
      c.real_time = r.boolean();
      c.max_disparity_px = r.pod<std::int32_t>();
      c.max_depth_m = r.f64();
      for (auto& run : run_list) {
        if (run.info.name == run_name) run.info.source_config = c;
      }
    }
  }
  // Files written before the end state was persisted: their sources count as ended (stopped).
  for (auto& run : run_list) {
    if (run.info.source == SourceKind::kPushed) continue;
    run.source_ended = true;
    run.info.progress.state = SourceProgress::State::kStopped;
    run.info.progress.error = "interrupted by a restart of the service";
  }
  if (!r.failed() && !r.atEnd()) {
    const std::uint64_t n = r.u64();
    for (std::uint64_t i = 0; i < n && !r.failed(); ++i) {
      const std::string run_name = r.str();
      std::vector<AravisRigCameras> cameras;
      const std::uint64_t nc = r.u64();
      for (std::uint64_t k = 0; k < nc && !r.failed() && k < payload->size(); ++k) {
        AravisRigCameras cam;
        cam.left = r.str();
        cam.right = r.str();
        cam.left_name = r.str();
        cam.right_name = r.str();
        cameras.push_back(std::move(cam));
      }
      const std::string calibration = r.str();
      const std::string trigger = r.str();
      const double tolerance_ms = r.f64();
      const std::uint8_t end_state = r.u8();
      const std::string end_error = r.str();
      const std::uint64_t resumes = r.u64();
      const std::uint64_t frames = r.u64();
      for (auto& run : run_list) {
        if (run.info.name != run_name) continue;
        SourceConfig& c = run.info.source_config;
        c.cameras = cameras;
        c.calibration = calibration;
        c.trigger = trigger;
        c.pairing_tolerance_ms = tolerance_ms;
        run.info.progress = SourceProgress{};
        run.info.progress.resumes = resumes;
        run.source_ended = end_state != 0;
        if (run.source_ended) {
          run.info.progress.state = static_cast<SourceProgress::State>(std::min<std::uint8_t>(
              end_state, static_cast<std::uint8_t>(SourceProgress::State::kInterrupted)));
          run.info.progress.error = end_error;
          run.info.progress.frames_processed = frames;
        }
      }
    }
  }
  if (!r.failed() && !r.atEnd()) {
    cfg.mesh_max_sigma_m = r.f64();
    check.config = cfg;
    if (Status s = check.validate(); !s)
      return Status(StatusCode::kDataLoss, "map metadata holds an invalid config: " + s.toString(),
                    meta_path);
  }
  if (r.failed()) return Status(StatusCode::kDataLoss, "map metadata is corrupt", meta_path);
  auto st = newState(name, cfg);
  st->created_ns = created_ns;
  for (auto& run : run_list) st->runs[run.info.name] = std::move(run);
  rep.map = name;
  if (Status s = internal::createDirectoryDurable(st->walDir()); !s) return s;
  if (Status s = internal::createDirectoryDurable(st->snapshotsDir()); !s) return s;

  // Newest complete snapshot.
  std::uint64_t snap_seq = 0;
  std::error_code ec;
  std::vector<std::uint64_t> snaps;
  for (const auto& e : fs::directory_iterator(st->snapshotsDir(), ec)) {
    const std::string n = e.path().filename().string();
    if (n.size() == 20 &&
        std::all_of(n.begin(), n.end(), [](char c) { return c >= '0' && c <= '9'; }))
      snaps.push_back(std::stoull(n));
    else
      fs::remove_all(e.path(), ec);  // temporary files of an interrupted write
  }
  std::sort(snaps.begin(), snaps.end());
  for (auto it = snaps.rbegin(); it != snaps.rend(); ++it) {
    const fs::path sdir = fs::path(st->snapshotsDir()) / seqName(*it);
    const std::string state_path = (sdir / kStateFile).string();
    StatusOr<std::string> sraw = internal::readWholeFile(state_path);
    StatusOr<std::string> sp =
        sraw ? internal::unsealFile(kSnapStateMagic, *sraw, state_path) : sraw.status();
    if (!sp) {
      rep.warnings.push_back("snapshot " + sdir.string() + " is incomplete (" +
                             sp.status().toString() + "); removed");
      fs::remove_all(sdir, ec);
      continue;
    }
    StatusOr<mapping::Snapshot> snap = mapping::readSnapshot((sdir / kVdbFile).string());
    if (!snap) {
      rep.warnings.push_back("snapshot " + sdir.string() +
                             " is unreadable: " + snap.status().toString());
      continue;
    }
    internal::Reader sr(*sp);
    const std::uint64_t seq = sr.u64();
    const std::uint64_t n_traj = sr.u64();
    std::map<std::string, std::vector<TrajectoryPose>> trajectories;
    for (std::uint64_t i = 0; i < n_traj && !sr.failed(); ++i) {
      const std::string run_name = sr.str();
      const std::uint64_t n = sr.u64();
      if (n > sp->size()) break;
      auto& t = trajectories[run_name];
      for (std::uint64_t k = 0; k < n && !sr.failed(); ++k) {
        TrajectoryPose p;
        p.seq = sr.u64();
        p.index = sr.u32();
        p.stamp_ns = sr.i64();
        p.T_W_S = internal::decodeMatrix4(sr);
        if (sr.boolean()) p.covariance = internal::decodeMatrix6(sr);
        p.view_id = sr.u32();
        t.push_back(p);
      }
    }
    if (!sr.failed() && !sr.atEnd()) {
      const std::uint64_t n_runs = sr.u64();
      for (std::uint64_t i = 0; i < n_runs && !sr.failed(); ++i) {
        const std::string run_name = sr.str();
        const std::uint64_t n = sr.u64();
        if (n > sp->size()) break;
        auto& t = trajectories[run_name];
        for (std::uint64_t k = 0; k < n && !sr.failed(); ++k) {
          const std::uint64_t index = sr.u64();
          PoseTracking pt;
          pt.reference = sr.u32();
          pt.reference_switched = sr.boolean();
          pt.inlier_ratio = sr.f64();
          const bool has_error = sr.boolean();
          const double error = sr.f64();
          if (has_error) pt.position_error_m = error;
          if (index < t.size()) t[index].tracking = pt;
        }
      }
    }
    if (sr.failed() || seq != *it) {
      rep.warnings.push_back("snapshot " + sdir.string() + " has a corrupt state file");
      continue;
    }
    if (snap->volume->config().voxel_size_m != cfg.voxel_size_m ||
        snap->volume->config().truncation_m != cfg.truncation_m) {
      rep.warnings.push_back("snapshot " + sdir.string() + " does not match the map config");
      continue;
    }
    std::map<std::string, std::unique_ptr<mapping::TsdfVolume>> run_volumes;
    bool runs_ok = true;
    if (cfg.per_run_meshes) {
      for (const auto& [run_name, run] : st->runs) {
        const fs::path p = sdir / ("run-" + run_name + ".vdb");
        if (!fs::exists(p, ec)) continue;  // no measurements before the snapshot
        StatusOr<mapping::Snapshot> rs = mapping::readSnapshot(p.string());
        if (!rs) {
          rep.warnings.push_back("snapshot " + sdir.string() + ": " + rs.status().toString());
          runs_ok = false;
          break;
        }
        run_volumes[run_name] = std::move(rs->volume);
      }
    }
    if (!runs_ok) continue;
    st->run_volumes = std::move(run_volumes);
    st->volume = std::move(snap->volume);
    st->keyframes = std::move(snap->keyframes);
    for (ViewId id : st->keyframes.ids()) st->used_views.insert(id);
    // Counters of the runs up to the snapshot, from their trajectories.
    for (auto& [run_name, t] : trajectories) {
      auto rit = st->runs.find(run_name);
      if (rit == st->runs.end()) continue;
      RunInfo& info = rit->second.info;
      std::uint64_t last = 0;
      for (const auto& p : t) {
        if (p.seq != last) ++info.acked_batches;
        last = p.seq;
        info.acked_seq = p.seq;
      }
      info.acked_measurements = t.size();
      info.fused_batches = info.acked_batches;
      info.fused_measurements = info.acked_measurements;
      info.fused_seq = info.acked_seq;
      st->acked_measurements += t.size();
      rit->second.trajectory = std::move(t);
    }
    snap_seq = seq;
    rep.snapshot_seq = seq;
    SnapshotInfo info;
    info.map = name;
    info.seq = seq;
    info.directory = sdir.string();
    info.created_ns =
        static_cast<std::int64_t>(std::chrono::duration_cast<std::chrono::nanoseconds>(
                                      fs::last_write_time(sdir / kStateFile, ec).time_since_epoch())
                                      .count());
    for (const auto& e : fs::directory_iterator(sdir, ec))
      if (e.is_regular_file(ec)) info.bytes += static_cast<std::uint64_t>(e.file_size(ec));
    st->last_snapshot = info;
    break;
  }
  for (std::uint64_t s : snaps)
    if (s <= snap_seq && fs::exists(fs::path(st->snapshotsDir()) / seqName(s) / kStateFile, ec))
      st->kept_snapshots.push_back(s);
  st->fused_measurements = st->acked_measurements;
  st->acked_seq = snap_seq;

  // Replay the WAL after the snapshot.
  std::uint64_t last_seq = snap_seq;
  const auto segments = internal::listWalSegments(st->walDir());
  std::uint64_t wal_bytes = 0;
  for (const auto& seg : segments) {
    StatusOr<internal::WalScan> scan = internal::scanWalSegment(
        seg.path, true, [&](std::uint64_t seq, std::string_view rec) -> Status {
          if (seq <= last_seq) {
            ++rep.skipped_records;
            return Status::ok();
          }
          auto batch = std::make_shared<internal::Batch>();
          if (!internal::decodeBatch(rec, *batch))
            return Status(StatusCode::kDataLoss,
                          "WAL record " + std::to_string(seq) +
                              " has a valid checksum but does "
                              "not decode",
                          seg.path);
          batch->seq = seq;
          if (seq != last_seq + 1)
            rep.warnings.push_back("WAL gap: seq " + std::to_string(last_seq + 1) + " to " +
                                   std::to_string(seq - 1) + " missing in " + seg.path);
          {
            std::lock_guard lock(st->state_mutex);
            st->recordAcked(*batch);
          }
          for (const auto& m : batch->measurements)
            if (m.view_id != mapping::kNoView) st->used_views.insert(m.view_id);
          if (batch->keyframe) st->used_views.insert(batch->keyframe->id);
          mapping::ChangedBlocks changed;
          Status fusion = st->integrate(*batch, changed);
          st->markFused(*batch, fusion);
          last_seq = seq;
          ++rep.replayed_batches;
          return Status::ok();
        });
    if (!scan) return scan.status();
    if (scan->truncated_bytes > 0) {
      rep.truncated_bytes += scan->truncated_bytes;
      rep.warnings.push_back("cut a torn tail of " + std::to_string(scan->truncated_bytes) +
                             " bytes off " + seg.path);
    }
    wal_bytes += scan->valid_bytes;
  }
  st->acked_seq = last_seq;
  st->durable_seq = last_seq;
  {
    std::lock_guard lock(st->state_mutex);
    st->state_acked_seq = last_seq;
    st->fused_seq = last_seq;
    st->meshed_seq = last_seq;
  }
  st->wal_bytes = wal_bytes;
  st->batches_since_snapshot = rep.replayed_batches;
  st->mesher->rebuild(*st->volume);
  st->publish();
  if (Status s =
          st->wal.open(st->walDir(), last_seq + 1, config.wal_segment_bytes, config.sync_wal);
      !s)
    return s;
  rep.acked_seq = last_seq;
  out = std::move(st);
  return Status::ok();
}

// ---------------------------------------------------------------------------------------------
MapService::MapService(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

// Server-side sources that were running when the service stopped (SIGTERM or a crash): a
// simulator or replay source resumes after its last acknowledged frame set (survey_source.hpp
// "Resuming"); live cameras cannot (the frames of the gap are gone), so such a run is marked
// kInterrupted. Called once by open(), after recovery (trajectories and keyframes are back).
void MapService::resumeSources() {
  std::vector<std::shared_ptr<MapState>> all;
  {
    std::shared_lock lock(impl_->maps_mutex);
    for (auto& [name, st] : impl_->maps) all.push_back(st);
  }
  for (auto& st : all) {
    struct Pending {
      std::string run;
      SourceKind kind;
      SourceConfig config;
      std::optional<tracking::StereoRig> rig;
      std::optional<internal::ResumePoint> resume;
      std::uint64_t resumes = 0;
    };
    std::vector<Pending> pending;
    {
      std::lock_guard lock(st->state_mutex);
      for (auto& [name, run] : st->runs) {
        if (run.info.source == SourceKind::kPushed || run.source_ended) continue;
        Pending p{name,         run.info.source, run.info.source_config,
                  run.info.rig, std::nullopt,    run.info.progress.resumes + 1};
        std::uint64_t tracked = 0;
        const TrajectoryPose* last = nullptr;
        for (const auto& pose : run.trajectory) {
          if (!pose.tracking) continue;
          ++tracked;
          last = &pose;
        }
        if (last != nullptr) {
          internal::ResumePoint rp;
          rp.stamp_ns = last->stamp_ns;
          rp.T_W_B.matrix() = last->T_W_S;
          rp.covariance = last->covariance.value_or(Matrix6d::Zero());
          rp.frames_done = tracked;
          rp.resumes = p.resumes;
          p.resume = rp;
        }
        pending.push_back(std::move(p));
      }
    }
    for (Pending& p : pending) {
      Status why;
      if (p.kind == SourceKind::kAravis) {
        why = Status(StatusCode::kFailedPrecondition,
                     "interrupted by a restart of the service: a live camera source is not "
                     "resumed (the frames of the gap are gone); create a new run",
                     "source");
      } else {
        auto created = internal::SurveySource::create(
            p.run, p.kind, p.config, impl_->config.scenes_dir,
            std::make_shared<ServiceSourceSink>(this, st.get(), p.run), p.rig, p.resume);
        if (created) {
          {
            std::lock_guard lock(st->state_mutex);
            st->runs[p.run].info.progress.resumes = p.resumes;
          }
          (void)st->persistMeta();  // the resume count
          (*created)->begin();
          std::lock_guard lock(st->sources_mutex);
          st->sources[p.run] = std::move(*created);
          continue;
        }
        why = Status(created.status().code(),
                     "interrupted by a restart of the service and cannot resume: " +
                         created.status().message(),
                     created.status().field());
      }
      {
        std::lock_guard lock(st->state_mutex);
        RunState& run = st->runs[p.run];
        run.info.progress.state = SourceProgress::State::kInterrupted;
        run.info.progress.error = why.toString();
        run.source_ended = true;
      }
      (void)st->persistMeta();
    }
  }
}

MapService::~MapService() {
  // Sources first: they ingest through this service.
  std::vector<std::shared_ptr<MapState>> all;
  {
    std::shared_lock lock(impl_->maps_mutex);
    for (auto& [name, st] : impl_->maps) all.push_back(st);
  }
  for (auto& st : all) st->stopSources();
  std::unique_lock lock(impl_->maps_mutex);
  for (auto& [name, st] : impl_->maps) st->stop();
}

StatusOr<std::unique_ptr<MapService>> MapService::open(const ServiceConfig& config) {
  if (Status s = config.validate(); !s) return s;
  const auto t0 = std::chrono::steady_clock::now();
  auto impl = std::make_unique<Impl>();
  impl->config = config;
  impl->root = config.storage_dir.empty() ? defaultStorageDir() : config.storage_dir;
  if (Status s = internal::createDirectoryDurable(impl->mapsDir()); !s) return s;
  if (Status s = internal::createDirectoryDurable(impl->trashDir()); !s) return s;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(impl->trashDir(), ec)) fs::remove_all(e.path(), ec);

  std::vector<std::string> dirs;
  for (const auto& e : fs::directory_iterator(impl->mapsDir(), ec))
    if (e.is_directory(ec)) dirs.push_back(e.path().string());
  std::sort(dirs.begin(), dirs.end());
  for (const std::string& dir : dirs) {
    if (!fs::exists(fs::path(dir) / kMapMetaFile, ec)) {
      // A map whose creation did not complete (map.meta is written last): discard.
      fs::rename(dir, fs::path(impl->trashDir()) / fs::path(dir).filename(), ec);
      fs::remove_all(fs::path(impl->trashDir()) / fs::path(dir).filename(), ec);
      continue;
    }
    RecoveryReport::MapRecovery rep;
    std::shared_ptr<MapState> st;
    Status recovered;
    try {
      recovered = impl->recoverMap(dir, rep, st);
    } catch (const std::exception& e) {
      recovered = Status(StatusCode::kInternal, std::string("recovery threw: ") + e.what(), dir);
    }
    if (Status s = recovered; !s) {
      for (auto& [n, m] : impl->maps) m->stop();
      return s;
    }
    impl->report.maps.push_back(std::move(rep));
    st->start();
    impl->maps[st->name] = std::move(st);
  }
  impl->report.seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::unique_ptr<MapService> service(new MapService(std::move(impl)));
  service->resumeSources();
  return service;
}

const ServiceConfig& MapService::config() const { return impl_->config; }
const std::string& MapService::storageDir() const { return impl_->root; }
const RecoveryReport& MapService::recoveryReport() const { return impl_->report; }

// --- maps ---
StatusOr<MapInfo> MapService::createMap(const CreateMapRequest& request) {
  if (Status s = request.validate(); !s) return s;
  std::unique_lock lock(impl_->maps_mutex);
  if (impl_->maps.count(request.name))
    return Status(StatusCode::kAlreadyExists, "a map named '" + request.name + "' exists", "name");
  auto st = impl_->newState(request.name, request.config);
  st->created_ns = nowNs();
  std::error_code ec;
  if (fs::exists(st->dir, ec)) fs::remove_all(st->dir, ec);  // leftover of a failed creation
  if (Status s = internal::createDirectoryDurable(st->walDir()); !s) return s;
  if (Status s = internal::createDirectoryDurable(st->snapshotsDir()); !s) return s;
  if (Status s =
          st->wal.open(st->walDir(), 1, impl_->config.wal_segment_bytes, impl_->config.sync_wal);
      !s)
    return s;
  // map.meta last: its presence makes the map exist after a crash.
  if (Status s = internal::writeFileAtomic((fs::path(st->dir) / kMapMetaFile).string(),
                                           st->encodeMeta({}));
      !s) {
    st->wal.close();
    fs::remove_all(st->dir, ec);
    return s;
  }
  st->publish();
  st->start();
  impl_->maps[request.name] = st;
  lock.unlock();
  return st->info();
}

StatusOr<MapInfo> MapService::getMap(const MapRequest& request) const {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  return st->info();
}

std::vector<MapInfo> MapService::listMaps() const {
  std::vector<std::shared_ptr<MapState>> all;
  {
    std::shared_lock lock(impl_->maps_mutex);
    for (const auto& [n, st] : impl_->maps) all.push_back(st);
  }
  std::vector<MapInfo> out;
  for (const auto& st : all) out.push_back(st->info());
  return out;
}

Status MapService::deleteMap(const MapRequest& request) {
  if (Status s = request.validate(); !s) return s;
  std::shared_ptr<MapState> st;
  {
    std::unique_lock lock(impl_->maps_mutex);
    auto it = impl_->maps.find(request.map);
    if (it == impl_->maps.end()) return notFoundMap(request.map);
    st = it->second;
    impl_->maps.erase(it);
  }
  st->stopSources();
  {
    std::lock_guard ilock(st->ingest_mutex);
    st->deleted = true;
    st->wal.close();
  }
  {
    // Drop queued work: the map is going away.
    std::lock_guard qlock(st->queue_mutex);
    for (auto& t : st->queue)
      if (auto* snap = std::get_if<SnapshotTask>(&t))
        snap->done->set_value(notFoundMap(request.map));
    st->queue.clear();
  }
  st->stop();
  std::error_code ec;
  const fs::path trash =
      fs::path(impl_->trashDir()) / (request.map + "." + std::to_string(nowNs()));
  fs::rename(st->dir, trash, ec);
  if (ec)
    return Status(StatusCode::kUnavailable, "cannot move the map to the trash: " + ec.message(),
                  st->dir);
  if (Status s = internal::fsyncDirectory(impl_->mapsDir()); !s) return s;
  fs::remove_all(trash, ec);
  return Status::ok();
}

// --- runs ---
StatusOr<RunInfo> MapService::createRun(const CreateRunRequest& request) {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  std::lock_guard mlock(st->meta_mutex);
  std::map<std::string, RunState> runs;
  {
    std::lock_guard lock(st->state_mutex);
    if (st->runs.count(request.name))
      return Status(StatusCode::kAlreadyExists,
                    "map '" + request.map + "' has a run named '" + request.name + "'", "name");
    for (const auto& [n, r] : st->runs) {  // static parts only
      runs[n].info = r.info;
      runs[n].source_ended = r.source_ended;
    }
  }
  // A server-side source is checked before the run exists (a bad dataset path or scene is
  // the client's error, and leaves nothing behind); its thread starts once the run exists.
  std::unique_ptr<internal::SurveySource> source;
  if (request.source != SourceKind::kPushed) {
    auto created = internal::SurveySource::create(
        request.name, request.source, request.source_config, impl_->config.scenes_dir,
        std::make_shared<ServiceSourceSink>(this, st.get(), request.name), request.rig);
    if (!created) return created.status();
    source = std::move(*created);
  }
  RunState run;
  run.info.map = request.map;
  run.info.name = request.name;
  run.info.source = request.source;
  run.info.source_uri = request.source_uri;
  if (request.source_uri.empty()) {
    if (request.source == SourceKind::kReplay) run.info.source_uri = request.source_config.dataset;
    if (request.source == SourceKind::kSimulator)
      run.info.source_uri = "sim:" + request.source_config.scene;
    if (request.source == SourceKind::kAravis && !request.source_config.cameras.empty())
      run.info.source_uri = "aravis:" + request.source_config.cameras.front().left;
  }
  run.info.source_config = request.source_config;
  run.info.rig = request.rig;
  run.info.created_ns = nowNs();
  if (source) {
    run.info.progress.state = SourceProgress::State::kStarting;
    run.info.progress.frames_total = source->framesTotal();
  }
  runs[request.name].info = run.info;
  if (Status s = internal::writeFileAtomic((fs::path(st->dir) / kMapMetaFile).string(),
                                           st->encodeMeta(runs));
      !s)
    return s;
  {
    std::lock_guard lock(st->state_mutex);
    // The source reported its first progress into a run that did not exist yet.
    st->runs[request.name] = run;
  }
  if (source) {
    source->begin();
    std::lock_guard lock(st->sources_mutex);
    st->sources[request.name] = std::move(source);
  }
  std::lock_guard lock(st->state_mutex);
  return st->runs[request.name].info;
}

StatusOr<RunInfo> MapService::stopRun(const RunRequest& request) {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  {
    std::lock_guard lock(st->state_mutex);
    if (!st->runs.count(request.run)) return notFoundRun(request.map, request.run);
  }
  std::unique_ptr<internal::SurveySource> source;
  {
    std::lock_guard lock(st->sources_mutex);
    auto it = st->sources.find(request.run);
    if (it != st->sources.end()) {
      source = std::move(it->second);
      st->sources.erase(it);
    }
  }
  if (source) {
    source->stop();
    {
      std::lock_guard lock(st->state_mutex);
      st->runs[request.run].source_ended = true;
    }
    if (Status s = st->persistMeta(); !s) return s;
  }
  return getRun(request);
}

StatusOr<RunInfo> MapService::getRun(const RunRequest& request) const {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  std::lock_guard lock(st->state_mutex);
  auto it = st->runs.find(request.run);
  if (it == st->runs.end()) return notFoundRun(request.map, request.run);
  return it->second.info;
}

StatusOr<std::vector<RunInfo>> MapService::listRuns(const MapRequest& request) const {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  std::lock_guard lock(st->state_mutex);
  std::vector<RunInfo> out;
  for (const auto& [n, r] : st->runs) out.push_back(r.info);
  return out;
}

// --- ingest ---
StatusOr<IngestResponse> MapService::ingest(const IngestRequest& request) {
  if (Status s = request.validate(impl_->config.limits); !s) {
    ++impl_->batches_rejected;
    return s;
  }
  IngestRequest copy = request;
  return ingestValidated(std::move(copy));
}

StatusOr<IngestResponse> MapService::ingest(IngestRequest&& request) {
  if (Status s = request.validate(impl_->config.limits); !s) {
    ++impl_->batches_rejected;
    return s;
  }
  return ingestValidated(std::move(request));
}

StatusOr<IngestResponse> MapService::ingestValidated(IngestRequest&& request) {
  auto st = impl_->find(request.map);
  if (!st) {
    ++impl_->batches_rejected;
    return notFoundMap(request.map);
  }
  auto batch = std::make_shared<internal::Batch>();
  batch->run = request.run;
  batch->measurements = std::move(request.measurements);
  batch->pose = std::move(request.pose);
  batch->keyframe = std::move(request.keyframe);
  internal::Writer w;
  internal::encodeBatch(*batch, w);
  const std::string& payload = w.bytes();

  std::unique_lock ilock(st->ingest_mutex);
  if (st->deleted) {
    ++impl_->batches_rejected;
    return notFoundMap(request.map);
  }
  {
    std::lock_guard lock(st->state_mutex);
    if (!st->runs.count(request.run)) {
      ++impl_->batches_rejected;
      return notFoundRun(request.map, request.run);
    }
    if (st->state_acked_seq - st->fused_seq >= impl_->config.max_queue_batches) {
      ++impl_->batches_rejected;
      return Status(StatusCode::kResourceExhausted,
                    "map '" + request.map + "' has " +
                        std::to_string(st->state_acked_seq - st->fused_seq) +
                        " batches waiting to be fused; retry later",
                    "map");
    }
  }
  if (batch->keyframe && st->used_views.count(batch->keyframe->id)) {
    ++impl_->batches_rejected;
    return Status(StatusCode::kAlreadyExists,
                  "view " + std::to_string(batch->keyframe->id) + " already exists in map '" +
                      request.map + "'",
                  "keyframe.id");
  }
  for (std::size_t i = 0; i < batch->measurements.size(); ++i) {
    const ViewId id = batch->measurements[i].view_id;
    if (id != mapping::kNoView && st->used_views.count(id)) {
      ++impl_->batches_rejected;
      return Status(StatusCode::kAlreadyExists,
                    "view " + std::to_string(id) + " already exists in map '" + request.map + "'",
                    "measurements[" + std::to_string(i) + "].view_id");
    }
  }
  const std::uint64_t seq = st->acked_seq + 1;
  if (Status s = st->wal.write(seq, payload); !s) {
    ++impl_->batches_rejected;
    return s;
  }
  st->acked_seq = seq;
  batch->seq = seq;
  for (const auto& m : batch->measurements)
    if (m.view_id != mapping::kNoView) st->used_views.insert(m.view_id);
  if (batch->keyframe) st->used_views.insert(batch->keyframe->id);
  const std::uint64_t record_bytes = internal::kWalHeaderBytes + payload.size();
  st->wal_bytes += record_bytes;
  st->unsynced.push_back(BatchTask{batch, record_bytes});
  ilock.unlock();

  // Group commit: one thread at a time fdatasyncs everything written so far (outside the
  // ingest mutex, so other batches are written meanwhile); the batches it made durable are
  // recorded and queued for fusion in seq order. A batch is acknowledged only once durable.
  {
    std::lock_guard slock(st->sync_mutex);
    if (st->durable_seq < seq) {
      std::uint64_t target = 0;
      StatusOr<int> fd = Status::ok();
      {
        std::lock_guard lock(st->ingest_mutex);
        target = st->acked_seq;
        fd = st->wal.syncHandle();
      }
      Status synced = fd ? internal::syncWalHandle(*fd, st->walDir()) : fd.status();
      std::vector<BatchTask> durable;
      {
        std::lock_guard lock(st->ingest_mutex);
        if (!synced) {
          st->wal.markBroken();
        } else {
          st->durable_seq = target;
          while (!st->unsynced.empty() && st->unsynced.front().batch->seq <= target) {
            durable.push_back(std::move(st->unsynced.front()));
            st->unsynced.pop_front();
          }
        }
      }
      if (!synced) {
        ++impl_->batches_rejected;
        return synced;
      }
      {
        std::lock_guard lock(st->state_mutex);
        for (const BatchTask& t : durable) st->recordAcked(*t.batch);
      }
      for (BatchTask& t : durable) st->push(std::move(t));
    }
  }
  ++impl_->batches_ingested;
  impl_->measurements_ingested += batch->measurements.size();
  IngestResponse out;
  out.acked_seq = seq;
  out.measurements = batch->measurements.size();
  return out;
}

Status MapService::waitFused(const WaitFusedRequest& request) const {
  if (Status s = request.validate(); !s) return s;
  return waitFused(request.map, request.seq, std::chrono::milliseconds(request.timeout_ms));
}

Status MapService::waitFused(const std::string& map, std::uint64_t seq,
                             std::chrono::milliseconds timeout) const {
  if (Status s = validateName(map, "map"); !s) return s;
  auto st = impl_->find(map);
  if (!st) return notFoundMap(map);
  std::unique_lock lock(st->state_mutex);
  if (seq > st->state_acked_seq)
    return Status(StatusCode::kOutOfRange,
                  "seq " + std::to_string(seq) + " is beyond the map's acked_seq " +
                      std::to_string(st->state_acked_seq),
                  "seq");
  if (st->meshed_seq >= seq) return Status::ok();
  // Tell the executor someone waits, so it publishes as soon as it is idle instead of at the
  // end of its meshing interval (lock order: state_mutex is not held while queue_mutex is).
  lock.unlock();
  st->addFusedWaiter(1);
  lock.lock();
  const bool fused = st->fused_cv.wait_for(lock, timeout, [&] { return st->meshed_seq >= seq; });
  lock.unlock();
  st->addFusedWaiter(-1);
  lock.lock();
  if (!fused)
    return Status(StatusCode::kUnavailable,
                  "timed out waiting for seq " + std::to_string(seq) + " to be fused and meshed (" +
                      std::to_string(st->fused_seq) + " fused, " + std::to_string(st->meshed_seq) +
                      " meshed)",
                  "seq");
  return Status::ok();
}

// --- queries ---
StatusOr<MeshResponse> MapService::mesh(const MeshRequest& request) const {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  const auto pub = st->loadPublished();
  const std::uint64_t base = st->version_base;
  MeshResponse out;
  out.version = base + pub->mesher_version;
  out.format = request.format;
  out.mime_type = mapping::meshFormatMimeType(request.format);

  const double vs = st->config.voxel_size_m;
  const auto inBox = [&](const BlockIndex& b) {
    if (!request.bbox) return true;
    const Eigen::Vector3d lo = Eigen::Vector3d(b.x, b.y, b.z) * vs;
    const Eigen::Vector3d hi = lo + Eigen::Vector3d::Constant(mapping::TsdfVolume::kLeafDim * vs);
    return (lo.array() <= request.bbox->max_W.array()).all() &&
           (hi.array() >= request.bbox->min_W.array()).all();
  };

  const auto weld = [&] {
    std::vector<std::shared_ptr<const IncrementalMesher::BlockMesh>> blocks;
    for (const auto& [b, pb] : pub->blocks)
      if (inBox(b)) blocks.push_back(pb->mesh);
    return weldBlocks(blocks);
  };
  if (!request.since && request.bbox) {
    const mapping::TriangleMesh welded = weld();
    out.bytes = mapping::encodeMesh(welded, request.format);
    out.vertex_count = welded.vertexCount();
    out.triangle_count = welded.triangleCount();
    return out;
  }
  if (!request.since) {
    // The whole mesh of this version: welded and encoded once per format, then shared.
    out.bytes = pub->full.get(request.format, [&] {
      const mapping::TriangleMesh welded = weld();
      std::call_once(pub->full_counts_once, [&] {
        pub->full_vertices = welded.vertexCount();
        pub->full_triangles = welded.triangleCount();
      });
      return mapping::encodeMesh(welded, request.format);
    });
    // (The first full request of any format set the counts while welding.)
    out.vertex_count = pub->full_vertices;
    out.triangle_count = pub->full_triangles;
    return out;
  }
  out.delta = true;
  if (request.quantised) {
    out.quantised = true;
    out.mime_type = kQuantisedMimeType;
  }
  std::uint64_t since = *request.since;
  // A version of another instance of the map (before a restart or a re-creation), or one
  // that this instance never published: the client starts over.
  if (since != 0 && (since < base || since > out.version)) {
    out.reset = true;
    since = 0;
  }
  const std::uint64_t since_mesher = since == 0 ? 0 : since - base;
  // The blocks as deltas send them (within ServiceConfig::mesh_delta_tolerance_voxels).
  for (const auto& [b, pb] : pub->delta_blocks) {
    const auto& m = pb->mesh;
    if (m->version <= since_mesher || !inBox(b)) continue;
    MeshBlock mb;
    mb.block = b;
    mb.version = base + m->version;
    mb.bytes =
        request.quantised
            ? pb->encoded.get(kQuantisedSlot, [&] { return encodeQuantisedBlock(m->mesh, b, vs); })
            : pb->encoded.get(request.format,
                              [&] { return mapping::encodeMesh(m->mesh, request.format); });
    mb.vertex_count = m->mesh.vertexCount();
    mb.triangle_count = m->mesh.triangleCount();
    out.vertex_count += mb.vertex_count;
    out.triangle_count += mb.triangle_count;
    out.changed.push_back(std::move(mb));
  }
  if (since != 0) {
    for (const auto& [b, v] : pub->removed)
      if (v > since_mesher && inBox(b)) out.removed.push_back(b);
  }
  return out;
}

StatusOr<std::uint64_t> MapService::meshVersion(const MapRequest& request) const {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  return st->version_base + st->loadPublished()->mesher_version;
}

StatusOr<TrajectoryResponse> MapService::trajectory(const RunRequest& request) const {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  std::lock_guard lock(st->state_mutex);
  auto it = st->runs.find(request.run);
  if (it == st->runs.end()) return notFoundRun(request.map, request.run);
  TrajectoryResponse out;
  out.map = request.map;
  out.run = request.run;
  out.poses = it->second.trajectory;
  return out;
}

StatusOr<DriftResponse> MapService::drift(const RunRequest& request) const {
  StatusOr<TrajectoryResponse> t = trajectory(request);
  if (!t) return t.status();
  DriftResponse out;
  out.map = request.map;
  out.run = request.run;
  if (auto info = getRun(request)) out.progress = info->progress;
  const auto& poses = t->poses;
  out.measurements = poses.size();
  if (!poses.empty()) out.duration_ns = poses.back().stamp_ns - poses.front().stamp_ns;
  std::uint64_t switches = 0, tracked = 0;
  double inlier_sum = 0;
  for (std::size_t i = 0; i < poses.size(); ++i) {
    const auto& p = poses[i];
    if (i > 0)
      out.distance_travelled_m +=
          (p.T_W_S.block<3, 1>(0, 3) - poses[i - 1].T_W_S.block<3, 1>(0, 3)).norm();
    double sp = 0;
    if (p.covariance) {
      const Matrix6d& C = *p.covariance;
      sp = std::sqrt(std::max(0.0, C(0, 0) + C(1, 1) + C(2, 2)));
      out.sigma_position_m = sp;
      out.sigma_heading_rad = std::sqrt(std::max(0.0, C(5, 5)));
      out.max_sigma_position_m = std::max(out.max_sigma_position_m.value_or(0.0), sp);
    }
    if (p.tracking) {
      ++tracked;
      switches += p.tracking->reference_switched ? 1 : 0;
      inlier_sum += p.tracking->inlier_ratio;
      out.last_inlier_ratio = p.tracking->inlier_ratio;
      if (p.tracking->position_error_m) out.measured_error_m = *p.tracking->position_error_m;
      out.points.push_back(
          {p.stamp_ns, out.distance_travelled_m, sp, p.tracking->position_error_m});
    }
  }
  if (out.sigma_position_m && out.distance_travelled_m > 0)
    out.sigma_position_percent = *out.sigma_position_m / out.distance_travelled_m * 100.0;
  if (tracked > 0) {
    out.reference_switches = switches;
    out.mean_inlier_ratio = inlier_sum / static_cast<double>(tracked);
  }
  if (out.measured_error_m && out.distance_travelled_m > 0)
    out.measured_error_percent = *out.measured_error_m / out.distance_travelled_m * 100.0;
  return out;
}

StatusOr<ViewsAtResponse> MapService::viewsAt(const ViewsAtRequest& request) const {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  ViewsAtResponse out;
  std::vector<ViewId> ids;
  {
    std::shared_lock vlock(st->volume_mutex);
    out.voxel = st->volume->voxelIndexOf(request.p_W);
    ids = st->volume->viewsAt(out.voxel);
  }
  for (ViewId id : ids) {
    ViewInfo v;
    v.view_id = id;
    if (auto kf = st->keyframes.get(id)) {
      v.run = kf->run;
      v.T_W_S = kf->T_W_S.matrix();
      v.covariance = kf->covariance;
      v.stamp_ns = kf->stamp_ns;
    }
    out.views.push_back(std::move(v));
  }
  return out;
}

StatusOr<CompareResponse> MapService::compare(const CompareRequest& request) const {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  mapping::TriangleMesh run_mesh;
  if (!request.run.empty()) {
    {
      std::lock_guard lock(st->state_mutex);
      if (!st->runs.count(request.run)) return notFoundRun(request.map, request.run);
    }
    if (!st->config.per_run_meshes)
      return Status(StatusCode::kFailedPrecondition,
                    "map '" + request.map +
                        "' keeps no per-run meshes (create it with config.per_run_meshes)",
                    "run");
    std::shared_lock vlock(st->volume_mutex);
    auto it = st->run_volumes.find(request.run);
    if (it == st->run_volumes.end())
      return Status(StatusCode::kFailedPrecondition,
                    "run '" + request.run + "' has no fused measurements yet", "run");
    run_mesh = mapping::extractMesh(*it->second, internal::toMesherConfig(st->config));
    if (run_mesh.empty())
      return Status(StatusCode::kFailedPrecondition, "run '" + request.run + "' has no mesh yet",
                    "run");
  }
  mapping::TriangleMesh reference = request.reference;
  if (reference.empty()) {
    StatusOr<mapping::TriangleMesh> read = mapping::readPly(request.reference_ply_path);
    if (!read) return internal::withFieldPrefix(read.status(), "reference_ply_path: ");
    reference = std::move(*read);
  }
  const auto pub = st->loadPublished();
  mapping::TriangleMesh map_mesh;
  if (request.run.empty()) {
    std::vector<std::shared_ptr<const IncrementalMesher::BlockMesh>> blocks;
    for (const auto& [b, pb] : pub->blocks) blocks.push_back(pb->mesh);
    map_mesh = weldBlocks(blocks);
  } else {
    map_mesh = std::move(run_mesh);
  }
  if (map_mesh.empty())
    return Status(StatusCode::kFailedPrecondition, "the map has no mesh yet", "map");
  StatusOr<mapping::SymmetricDistance> d =
      mapping::symmetricMeshDistance(map_mesh, reference, request.sampling, request.options);
  if (!d) {
    // a.<field> is the map, b.<field> the reference.
    return d.status();
  }
  CompareResponse out;
  out.mesh_version = st->version_base + pub->mesher_version;
  out.map_triangles = map_mesh.triangleCount();
  out.reference_triangles = reference.triangleCount();
  out.distance = std::move(*d);
  return out;
}

// --- snapshots ---
StatusOr<SnapshotInfo> MapService::takeSnapshot(const MapRequest& request) {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  auto done = std::make_shared<std::promise<StatusOr<SnapshotInfo>>>();
  auto future = done->get_future();
  st->push(SnapshotTask{done});
  return future.get();
}

StatusOr<SnapshotInfo> MapService::lastSnapshot(const MapRequest& request) const {
  if (Status s = request.validate(); !s) return s;
  auto st = impl_->find(request.map);
  if (!st) return notFoundMap(request.map);
  std::lock_guard lock(st->state_mutex);
  if (!st->last_snapshot)
    return Status(StatusCode::kNotFound, "map '" + request.map + "' has no snapshot", "map");
  return *st->last_snapshot;
}

// --- metrics ---
ServiceMetrics MapService::metrics() const {
  ServiceMetrics m;
  m.batches_ingested_total = impl_->batches_ingested.load();
  m.measurements_ingested_total = impl_->measurements_ingested.load();
  m.batches_rejected_total = impl_->batches_rejected.load();
  for (const MapInfo& info : listMaps()) {
    ++m.maps;
    m.queue_depth += info.queue_depth;
    m.wal_bytes += info.wal_bytes;
    m.voxel_count += info.voxel_count;
    m.memory_bytes += info.memory_bytes;
    m.snapshot_count += info.snapshot_count;
  }
  std::shared_lock lock(impl_->maps_mutex);
  for (const auto& [n, st] : impl_->maps) {
    std::lock_guard slock(st->state_mutex);
    m.measurements_fused_total += st->fused_measurements;
    for (const auto& [rn, r] : st->runs) m.batches_fused_total += r.info.fused_batches;
  }
  return m;
}

}  // namespace adit::api
