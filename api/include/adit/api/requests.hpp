// Request and response structs of the api facade (MapService, map_service.hpp).
//
// Plain structs with named defaults; no transport types. Every request has
// `Status validate() const`, which checks everything that can be checked without the service's
// state and names the offending field exactly as a client wrote it, with indices
// ("measurements[3].T_W_S", "measurements[0].depth.depth_m"). Checks that need the state
// (unknown map or run -> kNotFound, taken names -> kAlreadyExists, view ids already used in the
// map -> kAlreadyExists) are done by the service and name the field the same way.
//
// Units and frames follow DESIGN.md: metres, nanoseconds, pixels; T_W_S maps sensor-frame
// points into the world frame W; covariances are ordered (x, y, z, rx, ry, rz) with translation
// in m^2 and small-angle rotation (world frame) in rad^2, as mapping::Keyframe.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "adit/mapping/compare.hpp"
#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/mesh.hpp"
#include "adit/mapping/mesh_io.hpp"
#include "adit/mapping/status.hpp"
#include "adit/mapping/types.hpp"
#include "adit/tracking/camera.hpp"

namespace adit::api {

using mapping::BlockIndex;
using mapping::Matrix6d;
using mapping::MeshFormat;
using mapping::ViewId;

// ---------------------------------------------------------------------------------------------
// Names and limits.

// Map and run names: [A-Za-z0-9_.-]{1,64}, and not "." or ".." (they name directories).
inline constexpr std::size_t kMaxNameLength = 64;
// OK for a valid name; kInvalidArgument naming `field` otherwise.
Status validateName(std::string_view name, const std::string& field);

// Size limits of one ingest batch (ServiceConfig::limits). A batch beyond them is
// kResourceExhausted naming the field ("measurements" for the count, "measurements[i].points_S"
// for one measurement, "measurements" for the total payload bytes).
struct Limits {
  std::size_t max_measurements_per_batch = 1024;
  std::size_t max_points_per_measurement = 1'000'000;
  std::size_t max_depth_pixels = 4096 * 4096;
  // Sum over the batch of points * 12 B (+ 4 B per sigma) and depth pixels * 4 or 2 B.
  std::size_t max_batch_bytes = 256u << 20;
};

// ---------------------------------------------------------------------------------------------
// Maps.

// How much one measurement counts when fused (maps onto mapping::WeightModel).
struct WeightOptions {
  enum class Kind {
    kConstant,  // every measurement weighs `constant_weight`
    kStereo,    // inverse stereo depth variance, sigma_z = z^2 sigma_d / (f b) (002 Sect. III)
  };
  Kind kind = Kind::kConstant;
  float constant_weight = 1.0f;  // > 0
  // kStereo: sigma_d (px), f (px), b (m); a measurement with sigma_z = sigma_ref_m weighs 1.
  double sigma_disparity_px = 0.3;
  double focal_px = 500;
  double baseline_m = 0.12;
  double sigma_ref_m = 0.01;
  // Linear drop-off of the weight behind the surface, from drop_off_start_m (one voxel when
  // negative) to zero at -truncation_m.
  bool drop_off = true;
  double drop_off_start_m = -1;
};

struct MapConfig {
  double voxel_size_m = 0.05;  // > 0, finite
  double truncation_m = 0.15;  // >= voxel_size_m
  WeightOptions weights;
  // Weight cap of a voxel (old data stays correctable).
  float max_weight = 1000.0f;
  // Per-voxel point moments (planes / planarity queries); costs memory.
  bool track_moments = true;
  // Point / line integration: free-space carving and the lateral kernel radius (voxels, in
  // (0, 2]) of mapping::PointIntegrationOptions.
  bool space_carving = false;
  double lateral_kernel_voxels = 0.5;
  // Meshing: a cube is meshed when its corners have at least this weight (>= 0).
  float mesh_min_weight = 0;
  // Meshing by the fused estimate's 1-sigma (0 = off; needs weights.kind stereo): a cube is
  // meshed only where each corner's weight is at least (weights.sigma_ref_m /
  // mesh_max_sigma_m)^2, i.e. where the inverse-variance average of the depths fused there has a
  // 1-sigma of at most mesh_max_sigma_m if their errors are independent (the stereo weight of a
  // measurement is (sigma_ref / sigma_z)^2). A surface seen once from far is not shown, the same
  // surface seen by many frames, or once from near, is. The larger of this and mesh_min_weight
  // applies. A survey source (simulator, replay, aravis) fusing into such a map weights every
  // depth and gates none (tracking::VisualOdometryConfig::max_fused_sigma_m, map_max_sigma_m);
  // into a map without it, it drops single depths whose sigma_z exceeds 5 cm.
  double mesh_max_sigma_m = 0;
  // Also fuse every run into a volume of its own (no moments), so that a run's mesh can be
  // compared with a reference (CompareRequest::run). Costs a second volume's memory and fusion
  // time; persisted in snapshots as run-<run>.vdb.
  bool per_run_meshes = false;
};

struct CreateMapRequest {
  std::string name;
  MapConfig config;
  // Fields: "name", "config.voxel_size_m", "config.truncation_m", "config.max_weight",
  // "config.weights.<field>", "config.lateral_kernel_voxels", "config.mesh_min_weight",
  // "config.mesh_max_sigma_m".
  Status validate() const;
};

// Selects one map (get, delete, snapshot, list runs).
struct MapRequest {
  std::string map;
  Status validate() const;  // field "map"
};

struct MapInfo {
  std::string name;
  MapConfig config;
  std::int64_t created_ns = 0;    // wall clock (Unix epoch)
  std::vector<std::string> runs;  // sorted
  // Sequence numbers are per map (see IngestResponse).
  std::uint64_t acked_seq = 0;  // last batch durably in the WAL
  std::uint64_t fused_seq = 0;  // last batch fused into the volume (<= acked_seq)
  // Last batch whose effect is in the published mesh (<= fused_seq; meshing is coalesced,
  // ServiceConfig::mesh_interval_ms).
  std::uint64_t meshed_seq = 0;
  std::uint64_t acked_measurements = 0;
  std::uint64_t fused_measurements = 0;
  std::size_t queue_depth = 0;       // batches acked but not yet fused
  std::uint64_t mesh_version = 0;    // of the published mesh (MeshResponse::version)
  std::size_t mesh_blocks = 0;       // blocks with triangles in the published mesh
  std::size_t voxel_count = 0;       // observed voxels
  std::size_t block_count = 0;       // allocated leaf blocks (8^3 voxels)
  std::size_t memory_bytes = 0;      // volume + published mesh + trajectories, estimate
  std::uint64_t wal_bytes = 0;       // WAL segments on disk
  std::uint64_t snapshot_count = 0;  // snapshots taken since the service started
  std::optional<std::uint64_t> last_snapshot_seq;  // seq included in the newest snapshot
  // Batches whose fusion reported an error after they were acked (an integrator rejecting a
  // measurement, a failed automatic snapshot); they stay in the WAL. For logs and alerts.
  std::uint64_t fusion_errors = 0;
  std::string last_fusion_error;
};

// ---------------------------------------------------------------------------------------------
// Runs.

// Where a run's measurements come from: kPushed (clients call ingest), or a server-side source
// that the service runs on its own thread for the run's lifetime (survey_source.hpp): kReplay
// (a recorded survey dataset, docs/dataset.md), kSimulator (the Embree simulator rendering
// the survey vehicle's stereo rigs in-process) or kAravis (live GigE Vision / USB3 Vision
// cameras, one AravisStereoCamera per rig), all tracked by tracking::VisualOdometry against the
// map itself.
enum class SourceKind { kPushed, kReplay, kSimulator, kAravis };
const char* sourceKindName(SourceKind kind);  // "pushed", "replay", "simulator", "aravis"
// Parses the names above; kInvalidArgument naming `field` otherwise.
StatusOr<SourceKind> parseSourceKind(std::string_view name, const std::string& field = "source");

// The two cameras of one rig of a kAravis source (AravisCameraOptions::device / name): an IPv4
// address (opened by unicast, no discovery) or an Aravis device id ("Fake_1": Aravis'
// in-process fake camera, enabled on demand). Names default to "rig<i>_left" / "rig<i>_right".
struct AravisRigCameras {
  std::string left, right;
  std::string left_name, right_name;
};

// Settings of a server-side source (CreateRunRequest::source_config). Fields name themselves
// "source.<field>" in errors.
struct SourceConfig {
  // kSimulator: a scene of tracking::sim::makeNamedScene ("edgar", "edgar-section", "tunnel",
  // ...) or a mesh path, the vehicle driving its route out (and back) at speed_m_per_s,
  // rendering frame_rate_hz frame sets of width_px x height_px per rig. Scenes are read from
  // data_dir (empty: the service's ServiceConfig::data_dir).
  std::string scene = "edgar";
  std::string motion = "out-and-back";  // or "out"
  double speed_m_per_s = 0.4;           // (0, 5]
  double frame_rate_hz = 7.0;           // (0, 100]
  int width_px = 640, height_px = 512;  // [64, 4096]
  std::uint64_t seed = 1;               // noise and calibration error draws
  std::string data_dir;
  // kReplay: a dataset directory (tracking::DatasetReader) and the stereo_depth sensors of
  // its body (empty: all of them).
  std::string dataset;
  std::vector<std::string> sensors;
  // kAravis: one entry per rig (rig i of the calibration); the calibration: a dataset directory
  // (its manifest's stereo_depth sensors, selected by `sensors` as for kReplay, with their
  // mounting on the body) or a calibration file written by `adit calibrate` (its rigs in file
  // order, all mounted at the body origin: use it for a single rig), or empty to take the run's
  // `rig` (CreateRunRequest::rig) as the only rig. Each camera is set to its calibrated image
  // size. trigger: "free-run" (frame_rate_hz is the cameras' AcquisitionFrameRate), "software"
  // (the source triggers both cameras of each rig back to back per frame set) or "hardware"
  // (TriggerSource Line0, rising edge). Pairs form when their stamps differ by at most
  // pairing_tolerance_ms (0: 1 ms for hardware triggers, half the frame period otherwise); a
  // frame set takes one pair per rig, each within the tolerance of rig 0's stamp.
  std::vector<AravisRigCameras> cameras;
  std::string calibration;
  std::string trigger = "free-run";
  double pairing_tolerance_ms = 0;  // >= 0
  // All: stop after this many frame sets (-1: all; a live source runs until stopped); the
  // pacing of frames in real time (false: as fast as tracking allows; ignored by kAravis).
  std::int64_t max_frames = -1;
  bool real_time = false;
  // Tracking (tracking::VisualOdometryConfig): the stereo matcher's largest disparity (0: 127,
  // the simulated vehicle rigs' setting) and the depth beyond which measurements are dropped.
  int max_disparity_px = 0;   // 0 (from the rig geometry and depth range) or [16, 1024]
  double max_depth_m = 10.0;  // (0, 100]
};

struct CreateRunRequest {
  std::string map;
  std::string name;
  SourceKind source = SourceKind::kPushed;
  // Informational (stored and reported): where the data comes from, e.g. the dataset path.
  std::string source_uri;
  // Optional rig calibration, stored with the run (fields "rig.<field>" as StereoRig names them).
  std::optional<tracking::StereoRig> rig;
  SourceConfig source_config;  // server-side sources
  // Fields "map", "name", "rig.*", "source.<field>" (e.g. "source.speed_m_per_s",
  // "source.dataset" when empty for kReplay, "source.cameras", "source.cameras[i].left",
  // "source.trigger", "source.pairing_tolerance_ms" for kAravis).
  Status validate() const;
};

// What a server-side source is doing (RunInfo::source_state).
struct SourceProgress {
  // kInterrupted: the service stopped (SIGTERM or a crash) while the source ran and the source
  // cannot be resumed (live cameras: the frames of the gap are gone; see MapService::open).
  enum class State { kNone, kStarting, kRunning, kFinished, kStopped, kFailed, kInterrupted };
  State state = State::kNone;      // kNone: a pushed run
  std::uint64_t frames_total = 0;  // frame sets the source will produce (0: unknown)
  std::uint64_t frames_processed = 0, frames_tracked = 0, frames_lost = 0;
  double seconds = 0;         // since the source started
  double frames_per_s = 0;    // processed / seconds
  std::string error;          // kFailed / kInterrupted: why (a Status string); a live source
                              // that lost a camera keeps running and names it here
  std::uint64_t resumes = 0;  // times the source was resumed after a restart of the service
};
const char* sourceStateName(SourceProgress::State state);

// Selects one run (get, trajectory, drift).
struct RunRequest {
  std::string map;
  std::string run;
  Status validate() const;  // fields "map", "run"
};

struct RunInfo {
  std::string map;
  std::string name;
  SourceKind source = SourceKind::kPushed;
  std::string source_uri;
  std::optional<tracking::StereoRig> rig;
  std::int64_t created_ns = 0;
  // Per-run counters; the seq values are map sequence numbers of this run's batches.
  std::uint64_t acked_batches = 0;
  std::uint64_t acked_measurements = 0;
  std::uint64_t acked_seq = 0;  // highest seq of this run's acked batches (0: none)
  std::uint64_t fused_batches = 0;
  std::uint64_t fused_measurements = 0;
  std::uint64_t fused_seq = 0;  // highest seq of this run's fused batches (0: none)
  SourceConfig source_config;
  SourceProgress progress;  // server-side sources
};

// ---------------------------------------------------------------------------------------------
// Ingest.

// A laser line or a point set: rays from origin_S through each point (mapping::integratePoints).
struct PointsData {
  std::vector<Eigen::Vector3f> points_S;  // finite; non-empty
  Eigen::Vector3d origin_S = Eigen::Vector3d::Zero();
  // 1-sigma range noise (m): empty (none), one value for all points, or one per point; > 0.
  std::vector<float> sigma_m;
};

// A depth image from a pinhole camera (mapping::integrateDepth). Exactly one of depth_m and
// depth_raw is filled, with width_px * height_px values, row-major; width_px / height_px must
// equal the intrinsics' image size. Zero or non-finite depths are "no measurement".
struct DepthData {
  int width_px = 0;
  int height_px = 0;
  mapping::PinholeIntrinsics intrinsics;  // fx, fy > 0, finite
  std::vector<float> depth_m;             // metres
  std::vector<std::uint16_t> depth_raw;   // raw / raw_per_m = metres
  double raw_per_m = 1000.0;              // > 0 (used with depth_raw)
  double min_depth_m = 0.1;               // 0 <= min < max
  double max_depth_m = 10.0;
};

struct Measurement {
  enum class Kind { kPoints, kDepth };
  Kind kind = Kind::kPoints;
  // Sensor pose (points) or camera pose (depth: x right, y down, z forward). Must be a finite
  // rigid transform (mapping::validateRigidTransform): "measurements[i].T_W_S".
  Eigen::Matrix4d T_W_S = Eigen::Matrix4d::Identity();
  // Absolute pose covariance as tracking accumulates it (002 Eq. 7); finite and symmetric.
  std::optional<Matrix6d> covariance;
  // Keyframe id recorded in the voxels this measurement updates (view bank); 0 = none.
  // A non-zero id may be used once per map (kAlreadyExists otherwise) and becomes a keyframe
  // (pose, covariance, stamp, run) answered by view queries.
  ViewId view_id = mapping::kNoView;
  std::int64_t stamp_ns = 0;  // >= 0
  PointsData points;          // kind == kPoints
  DepthData depth;            // kind == kDepth
};

// The tracked pose of the body that took a batch's measurements (a server-side source's
// tracker, or a client that tracks): with it, the run's trajectory holds this one pose for the
// batch instead of the measurements' sensor poses, and drift adds the tracking figures.
struct TrackedPose {
  std::int64_t stamp_ns = 0;                            // >= 0
  Eigen::Matrix4d T_W_B = Eigen::Matrix4d::Identity();  // rigid, finite
  std::optional<Matrix6d> covariance;                   // accumulated (002 Eq. 7)
  ViewId view_id = mapping::kNoView;                    // the frame's view
  ViewId reference = mapping::kNoView;                  // the view it was registered to
  bool reference_switched = false;
  double inlier_ratio = 0;  // RANSAC inliers / matches, in [0, 1]
  // Against a ground truth (scoring only; a simulator knows it): |t_est - t_true| (m).
  std::optional<double> position_error_m;
};

struct IngestRequest {
  std::string map;
  std::string run;
  std::vector<Measurement> measurements;  // non-empty
  std::optional<TrackedPose> pose;        // fields "pose.T_W_B", "pose.covariance", ...
  // A keyframe with its payload (features for later matching), stored under keyframe->id.
  // Measurements with view_id == keyframe->id share it (the rigs of one frame); then no
  // keyframe is made from them. Fields "keyframe.id", "keyframe.T_W_S", ...
  std::optional<mapping::Keyframe> keyframe;
  // Fields: "map", "run", "measurements" (empty; too many / too many bytes ->
  // kResourceExhausted), "measurements[i].T_W_S", ".covariance", ".stamp_ns", ".view_id"
  // (duplicate within the batch -> kInvalidArgument), ".points.points_S", ".points.origin_S",
  // ".points.sigma_m", ".depth.width_px", ".depth.height_px", ".depth.intrinsics",
  // ".depth.depth_m", ".depth.depth_raw", ".depth.raw_per_m", ".depth.min_depth_m".
  Status validate(const Limits& limits) const;
  Status validate() const { return validate(Limits{}); }
};

struct IngestResponse {
  // Sequence numbers are per MAP: every acknowledged batch of a map gets the next number
  // (1, 2, ...), whatever its run, because the map's WAL and its single writer order all batches
  // of the map. A run's batches therefore have increasing, not consecutive, numbers.
  // Returned only after the batch is in the WAL and fsync'ed: it survives a crash.
  std::uint64_t acked_seq = 0;
  std::size_t measurements = 0;
};

// Waits until map `map` has fused every batch up to `seq` (read-your-writes).
struct WaitFusedRequest {
  std::string map;
  std::uint64_t seq = 0;
  std::int64_t timeout_ms = 10'000;  // >= 0
  Status validate() const;           // fields "map", "timeout_ms"
};

// ---------------------------------------------------------------------------------------------
// Queries.

// Axis-aligned box in W (metres), min <= max componentwise.
struct BoundingBox {
  Eigen::Vector3d min_W = Eigen::Vector3d::Zero();
  Eigen::Vector3d max_W = Eigen::Vector3d::Zero();
};

struct MeshRequest {
  std::string map;
  MeshFormat format = MeshFormat::kPly;
  // Only the part of the mesh in this box: whole blocks whose bounds intersect it.
  std::optional<BoundingBox> bbox;
  // Delta: only the blocks changed after this version (from an earlier MeshResponse::version),
  // each encoded on its own, plus the blocks removed since. 0 = every block.
  std::optional<std::uint64_t> since;
  // Deltas only: each changed block in the compact quantised block encoding ("qmesh",
  // docs/api.md: int16 positions relative to the block origin, int8 normals, uint16/uint32
  // indices; about a third of the GLB bytes) instead of `format`.
  bool quantised = false;
  Status validate() const;  // fields "map", "bbox", "since", "format" (quantised needs since)
};

struct MeshBlock {
  BlockIndex block;           // leaf origin in voxel indices (multiple of 8)
  std::uint64_t version = 0;  // MeshResponse::version of the update that last re-meshed it
  std::string bytes;          // this block's mesh in the requested format
  std::size_t vertex_count = 0;
  std::size_t triangle_count = 0;
};

struct MeshResponse {
  // The published mesh version the response was cut from; versions grow strictly, also across
  // restarts of the service (the high bits are the map instance's start time in seconds since
  // 2024), and stay below 2^53 so JSON clients read them exactly.
  std::uint64_t version = 0;
  MeshFormat format = MeshFormat::kPly;
  bool quantised = false;  // MeshRequest::quantised: `changed` blocks are in the qmesh encoding
  std::string mime_type;
  // Without `since`: the welded mesh of all (bbox-selected) blocks in `bytes`.
  std::string bytes;
  // With `since`: changed blocks and removed blocks (both sorted by block); `bytes` is empty.
  bool delta = false;
  // With `since` from before the service's start (or from a deleted and re-created map): the
  // client must drop every block it holds before applying `changed`.
  bool reset = false;
  std::vector<MeshBlock> changed;
  std::vector<BlockIndex> removed;
  std::size_t vertex_count = 0;  // of `bytes`, or summed over `changed`
  std::size_t triangle_count = 0;
};

// What a tracker reported with a pose (IngestRequest::pose).
struct PoseTracking {
  ViewId reference = mapping::kNoView;
  bool reference_switched = false;
  double inlier_ratio = 0;
  std::optional<double> position_error_m;
};

struct TrajectoryPose {
  std::uint64_t seq = 0;    // batch that carried the measurement
  std::uint32_t index = 0;  // index of the measurement in its batch (0 for a tracked pose)
  std::int64_t stamp_ns = 0;
  Eigen::Matrix4d T_W_S = Eigen::Matrix4d::Identity();  // sensor pose, or the body's T_W_B
  std::optional<Matrix6d> covariance;
  ViewId view_id = mapping::kNoView;
  std::optional<PoseTracking> tracking;  // batches with an IngestRequest::pose
};

// The poses of a run's acknowledged measurements in acknowledgement order (seq, index).
struct TrajectoryResponse {
  std::string map;
  std::string run;
  std::vector<TrajectoryPose> poses;
};

// Drift statistics of a run (DESIGN.md "Drift statistics"; 002 Sect. V).
struct DriftResponse {
  std::string map;
  std::string run;
  std::uint64_t measurements = 0;
  // Sum of |t_i - t_{i-1}| over consecutive poses of the trajectory (m).
  double distance_travelled_m = 0;
  std::int64_t duration_ns = 0;  // last stamp - first stamp
  // From the covariances, when any measurement had one. They are absolute covariances already
  // accumulated along the chain of reference poses (002 Eq. 6-7), so the run's uncertainty is
  // that of its last measurement with a covariance:
  //   sigma_position_m = sqrt(Cxx + Cyy + Czz),  sigma_heading_rad = sqrt(C_rz,rz) (yaw about W z).
  std::optional<double> sigma_position_m;
  std::optional<double> sigma_heading_rad;
  std::optional<double> max_sigma_position_m;  // over the run
  // sigma_position_m / distance_travelled_m * 100 (002 reports drift in % of distance).
  std::optional<double> sigma_position_percent;
  // From tracked poses (IngestRequest::pose, e.g. a server-side source), empty without:
  // reference-view switches and the mean RANSAC inlier ratio (002 Sect. IV-B, V), and the
  // error of the last pose against the ground truth when the source knows it, also as a
  // percentage of distance travelled (002 reports 4-8 %).
  std::optional<std::uint64_t> reference_switches;
  std::optional<double> mean_inlier_ratio;
  std::optional<double> last_inlier_ratio;
  std::optional<double> measured_error_m;
  std::optional<double> measured_error_percent;
  // Per tracked pose (distance travelled so far, predicted 1-sigma position, measured error):
  // the drift plot's points.
  struct Point {
    std::int64_t stamp_ns = 0;
    double distance_m = 0;
    double sigma_position_m = 0;
    std::optional<double> error_m;
  };
  std::vector<Point> points;
  SourceProgress progress;  // of the run's server-side source
};

// The view bank at a world point: the views recorded in the voxel containing p_W.
struct ViewsAtRequest {
  std::string map;
  Eigen::Vector3d p_W = Eigen::Vector3d::Zero();  // finite
  Status validate() const;                        // fields "map", "p_W"
};

struct ViewInfo {
  ViewId view_id = mapping::kNoView;
  std::string run;
  Eigen::Matrix4d T_W_S = Eigen::Matrix4d::Identity();
  Matrix6d covariance = Matrix6d::Zero();  // zero when the measurement had none
  std::int64_t stamp_ns = 0;
};

struct ViewsAtResponse {
  mapping::VoxelIndex voxel = mapping::VoxelIndex::Zero();
  std::vector<ViewInfo> views;  // ascending view id
};

struct SnapshotInfo {
  std::string map;
  std::uint64_t seq = 0;  // last batch included (everything <= seq is in it)
  std::int64_t created_ns = 0;
  std::string directory;  // holds map.vdb, map.keyframes, state.bin
  std::uint64_t bytes = 0;
  double seconds = 0;  // time to write it
};

// Compares the map's current mesh with a reference mesh (mapping::symmetricMeshDistance).
struct CompareRequest {
  std::string map;
  // Empty: the whole map. A run: that run's own mesh, which needs MapConfig::per_run_meshes
  // (kFailedPrecondition naming "run" without it, or when the run has nothing fused yet).
  std::string run;
  // The reference: a mesh in W, or a PLY file (mapping::readPly) when the mesh is empty.
  mapping::TriangleMesh reference;
  std::string reference_ply_path;
  mapping::MeshSampling sampling;    // both meshes are sampled this way
  mapping::DistanceOptions options;  // max distance and thresholds (e.g. {0.05})
  // Fields "map", "run", "reference" (neither or both given), "sampling", "options".
  Status validate() const;
};

struct CompareResponse {
  // The map's published mesh version when the comparison ran (for a run's mesh too, which is
  // extracted from the run's volume on demand).
  std::uint64_t mesh_version = 0;
  std::size_t map_triangles = 0;
  std::size_t reference_triangles = 0;
  // a = the map, b = the reference: a_to_b is accuracy, b_to_a completion.
  mapping::SymmetricDistance distance;
};

// ---------------------------------------------------------------------------------------------
// Metrics (counters since the service started, gauges now), summed over maps.
struct ServiceMetrics {
  std::uint64_t batches_ingested_total = 0;  // acked
  std::uint64_t measurements_ingested_total = 0;
  std::uint64_t batches_fused_total = 0;  // fused by this process, WAL replay included
  std::uint64_t measurements_fused_total = 0;
  std::uint64_t batches_rejected_total = 0;  // validation, not found, backpressure
  std::uint64_t snapshot_count = 0;          // taken since start
  std::size_t maps = 0;
  std::size_t queue_depth = 0;  // batches acked, not yet fused
  std::uint64_t wal_bytes = 0;  // on disk
  std::size_t voxel_count = 0;
  std::size_t memory_bytes = 0;
};

}  // namespace adit::api
