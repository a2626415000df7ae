// MapService: adit's transport-free facade. The server (REST, gRPC) converts its wire messages
// to the structs of requests.hpp, calls one method, and maps the Status with its one table
// (server/src/aditd/status_map.hpp).
//
// Storage layout (ServiceConfig::storage_dir, default defaultStorageDir()):
//   <dir>/maps/<map>/map.meta                  map config and runs (atomic temp+fsync+rename)
//   <dir>/maps/<map>/wal/<first seq>.wal       write-ahead log segments (binary records)
//   <dir>/maps/<map>/snapshots/<seq>/          map.vdb, map.keyframes, [run-<run>.vdb,]
//                                              state.bin (written last)
//   <dir>/trash/                               maps being deleted (emptied at start)
//
// Durability. ingest() validates the batch, assigns the map's next sequence number, appends
// one WAL record (header: magic, payload length, seq, CRC-32 of length+seq+payload; payload: a
// compact little-endian serialisation of the batch) and fdatasync()s the segment before it
// returns the seq: an acknowledged batch survives a crash. New files and directories are
// followed by an fsync of their directory. Snapshots are written into a new directory whose
// state.bin (with its checksum) is written last; start-up loads the newest complete snapshot,
// replays the WAL records after its seq, and truncates a torn tail (a partial last record or a
// bad checksum) instead of failing. The WAL is rotated at every snapshot; segments whose
// records are all in the newest snapshot are deleted.
//
// Threading. All methods may be called from any thread concurrently.
//   * One writer per map: a dedicated executor thread applies the map's batches in seq order
//     (integrate, update the incremental mesher, publish). ingest() returns after the WAL
//     fsync, fusion lags behind; waitFused() waits for it.
//   * Backpressure: when a map has ServiceConfig::max_queue_batches batches acked but not fused,
//     ingest() returns kResourceExhausted at once (nothing is written; retry later).
//   * Mesh queries never wait for ingest: the writer publishes an immutable mesh snapshot
//     (blocks + version) by a shared_ptr swap (under a mutex held only for the pointer copy);
//     mesh() reads the published snapshot, so every response is one consistent version.
//     Meshing is coalesced: one re-mesh and publication covers every batch fused since the
//     previous one, at most every ServiceConfig::mesh_interval_ms (sooner when the executor is
//     idle and someone waits in waitFused()). MapInfo::fused_seq counts batches in the volume,
//     MapInfo::meshed_seq those in the published mesh; waitFused() waits for the latter.
//   * Queries that read the volume itself (viewsAt, the voxel counts in getMap / metrics) take
//     the map's reader lock, which the writer holds only while integrating one batch.
//   * Trajectories, drift and run counters are updated at ack time (before fusion).
//   * takeSnapshot() runs on the map's executor (after the batches queued before it).
#pragma once

#include <chrono>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "adit/api/requests.hpp"
#include "adit/mapping/status.hpp"

namespace adit::api {

// $XDG_DATA_HOME/adit when XDG_DATA_HOME is set and non-empty, else "./adit-data".
std::string defaultStorageDir();

struct ServiceConfig {
  std::string storage_dir;  // empty: defaultStorageDir(); created if missing
  // Where simulator sources find their scenes (the shared data directory with mines/...) when
  // a run's source.data_dir is empty.
  std::string scenes_dir;
  Limits limits;
  // Batches acked but not yet fused per map; beyond it ingest() is kResourceExhausted.
  std::size_t max_queue_batches = 256;
  // Automatic snapshots (taken by the map's executor): after this many fused batches or WAL
  // bytes since the last snapshot; 0 disables that trigger.
  std::uint64_t snapshot_every_batches = 1000;
  std::uint64_t snapshot_every_wal_bytes = 512ull << 20;
  // Snapshots kept per map (>= 1); older ones are deleted after a new one is complete.
  std::size_t keep_snapshots = 2;
  // WAL segments are rotated (a new file) when they exceed this size, and at every snapshot.
  std::uint64_t wal_segment_bytes = 64ull << 20;
  // Meshing is coalesced: the executor re-meshes the blocks changed by all batches fused since
  // the last publication and publishes one new mesh version at most this often (sooner when
  // it is idle and a waitFused() caller waits). 0: after every batch.
  std::uint32_t mesh_interval_ms = 1000;
  // Mesh deltas (MeshRequest::since) leave out a re-meshed block whose surface stayed within
  // this many voxels of the block's copy last sent in a delta (vertices on the same cube edge
  // moved at most that much, every other vertex lies that close to the other copy's triangles,
  // both ways): a client applying every delta then holds each block within this tolerance of
  // the published mesh, and the blocks it gets are the ones whose surface really changed. Full
  // meshes (no `since`) are always exact. 0: every re-meshed block is in the next delta (exact
  // deltas). Default a quarter voxel (5 mm at 2 cm voxels, 1.6 cm at 6.25 cm): marching cubes
  // on the TSDF resolves about a voxel, and a surface seen by jittering poses moves by a few
  // millimetres per second for a long time (bench/README.md, server_load).
  double mesh_delta_tolerance_voxels = 0.25;
  // fdatasync the WAL before acknowledging. Only benchmarks of the fusion path turn it off; with
  // false a crash may lose acknowledged batches.
  bool sync_wal = true;

  // Fields "max_queue_batches", "keep_snapshots", "wal_segment_bytes",
  // "mesh_delta_tolerance_voxels".
  Status validate() const;
};

// What start-up found (for logs and tests).
struct RecoveryReport {
  struct MapRecovery {
    std::string map;
    std::optional<std::uint64_t> snapshot_seq;  // loaded snapshot, if any
    std::uint64_t replayed_batches = 0;         // WAL records applied after the snapshot
    std::uint64_t skipped_records = 0;          // records already in the snapshot
    std::uint64_t truncated_bytes = 0;          // torn tail cut off
    std::uint64_t acked_seq = 0;                // after recovery
    std::vector<std::string> warnings;          // torn tails, unreadable old snapshots
  };
  std::vector<MapRecovery> maps;
  double seconds = 0;
};

class MapService {
 public:
  // Opens (creating if needed) the storage directory and recovers every map in it: loads the
  // newest snapshot, replays the WAL after it (fusing synchronously, so on return every
  // recovered batch is fused and meshed), and starts one executor per map. Errors: an invalid
  // config (kInvalidArgument), a directory that cannot be created or written (kUnavailable),
  // a map whose metadata or WAL is unreadable beyond a torn tail (kDataLoss naming the file).
  static StatusOr<std::unique_ptr<MapService>> open(const ServiceConfig& config);

  // Fuses what is queued, stops the executors and closes the files. Nothing acked is lost
  // either way: unfused batches are in the WAL.
  ~MapService();
  MapService(const MapService&) = delete;
  MapService& operator=(const MapService&) = delete;

  const ServiceConfig& config() const;
  const std::string& storageDir() const;
  const RecoveryReport& recoveryReport() const;

  // --- maps -------------------------------------------------------------------------------
  // kAlreadyExists when the name is taken.
  StatusOr<MapInfo> createMap(const CreateMapRequest& request);
  StatusOr<MapInfo> getMap(const MapRequest& request) const;
  std::vector<MapInfo> listMaps() const;  // sorted by name
  // Removes the map, its runs, WAL and snapshots (waits for its executor to stop).
  Status deleteMap(const MapRequest& request);

  // --- runs -------------------------------------------------------------------------------
  // kNotFound for an unknown map; kAlreadyExists when the run exists. A server-side source
  // (kReplay, kSimulator) is checked (kInvalidArgument naming "source.<field>": a dataset that
  // does not open, an unknown scene) and started on its own thread: it tracks its frames
  // against this map and ingests them like a client (survey_source.hpp); GET run reports its
  // progress, drift the tracker's figures. It stops at its end, with deleteMap, stopRun or the
  // service's destruction (SIGTERM). One still running when the service stopped (SIGTERM or
  // a crash) is resumed by open(): simulator and replay sources from their last acknowledged
  // frame set, with the tracker re-seeded from its pose and keyframe (survey_source.hpp
  // "Resuming"; SourceProgress::resumes counts it); a kAravis run is marked "interrupted" (live
  // frames of the gap are gone). Finished, failed and stopRun-stopped sources stay ended.
  StatusOr<RunInfo> createRun(const CreateRunRequest& request);
  // Stops a run's server-side source (at once when it has none or it ended) and returns the
  // run.
  StatusOr<RunInfo> stopRun(const RunRequest& request);
  StatusOr<RunInfo> getRun(const RunRequest& request) const;
  StatusOr<std::vector<RunInfo>> listRuns(const MapRequest& request) const;  // sorted by name

  // --- ingest -----------------------------------------------------------------------------
  // Validates (request.validate(config().limits)), checks map, run ("map", "run": kNotFound)
  // and view ids (kAlreadyExists naming "measurements[i].view_id"), appends to the WAL,
  // fsyncs, queues the batch for fusion and returns the acked seq. kResourceExhausted when the
  // map's queue is full; kUnavailable when the WAL cannot be written (nothing acked).
  StatusOr<IngestResponse> ingest(const IngestRequest& request);
  // The same, taking the measurements over instead of copying them (large depth images).
  StatusOr<IngestResponse> ingest(IngestRequest&& request);
  // OK once the map has fused every batch <= seq and published the mesh with it (so a mesh()
  // call after it sees the batch; at once when it has); kUnavailable with
  // "timed out" after the timeout; kOutOfRange when seq > the map's acked_seq; kNotFound.
  Status waitFused(const WaitFusedRequest& request) const;
  Status waitFused(const std::string& map, std::uint64_t seq,
                   std::chrono::milliseconds timeout) const;

  // --- queries ----------------------------------------------------------------------------
  // From the published mesh (never waits for ingest); see MeshRequest / MeshResponse.
  StatusOr<MeshResponse> mesh(const MeshRequest& request) const;
  // The published mesh version (MeshResponse::version) alone: cheap, for transports that
  // cache encoded responses per version. kNotFound for an unknown map.
  StatusOr<std::uint64_t> meshVersion(const MapRequest& request) const;
  StatusOr<TrajectoryResponse> trajectory(const RunRequest& request) const;
  StatusOr<DriftResponse> drift(const RunRequest& request) const;
  StatusOr<ViewsAtResponse> viewsAt(const ViewsAtRequest& request) const;
  // Compares the published mesh (or, with `run`, the run's own mesh) with a reference.
  // kFailedPrecondition when there is no mesh yet, or a run is named in a map created without
  // MapConfig::per_run_meshes. A run's mesh is extracted under the map's reader lock.
  StatusOr<CompareResponse> compare(const CompareRequest& request) const;

  // --- snapshots --------------------------------------------------------------------------
  // Takes a snapshot now (after the batches queued before the call are fused) and returns it.
  StatusOr<SnapshotInfo> takeSnapshot(const MapRequest& request);
  // The newest snapshot on disk; kNotFound when the map has none.
  StatusOr<SnapshotInfo> lastSnapshot(const MapRequest& request) const;

  // --- metrics ----------------------------------------------------------------------------
  ServiceMetrics metrics() const;

  struct Impl;  // defined in api/src/map_service.cpp

 private:
  explicit MapService(std::unique_ptr<Impl> impl);
  void resumeSources();
  StatusOr<IngestResponse> ingestValidated(IngestRequest&& request);
  std::unique_ptr<Impl> impl_;
};

}  // namespace adit::api
