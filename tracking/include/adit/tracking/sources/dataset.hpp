// adit's recorded-dataset format: a directory a survey crew can hand over (docs/dataset.md is
// the full specification). Layout:
//
//   manifest.yml                 cv::FileStorage YAML: format_version, cameras (intrinsics,
//                                distortion, bit depth), rigs (T_L_R, rectification), laser
//                                planes, marker bodies, sensors, ground-truth references,
//                                free-form metadata
//   frames/<camera>/index.csv    "frame_id,stamp_ns,file" per frame; stamps strictly increase
//   frames/<camera>/NNNNNNNN.png 8- or 16-bit grey PNG, NNNNNNNN = 0-based write order
//   ground_truth/poses.csv       optional: "body,stamp_ns,T00,...,T23": the top 3x4 of T_W_S,
//                                row-major; per body stamps strictly increase
//
// Values are written with 17 significant digits, so everything reads back bit-exactly.
// The in-memory model is plain structs; DatasetWriter writes one, DatasetReader reads and
// validates one. Neither throws nor aborts: every failure is a Status whose field() names the
// file (relative to the dataset directory) and the field or line, e.g.
//   "manifest.yml: cameras[1].fx_px" / "must be positive"
//   "frames/left/index.csv line 7: stamp_ns" / "not increasing"
// Status codes: kNotFound (a directory or file is missing), kInvalidArgument (a value is wrong
// or inconsistent), kDataLoss (a file is truncated or not what it claims to be),
// kFailedPrecondition (unsupported format_version, writing after close), kAlreadyExists
// (creating over a non-empty directory).
#pragma once

#include <Eigen/Geometry>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/calibration.hpp"
#include "adit/tracking/camera.hpp"
#include "adit/tracking/sources/frame.hpp"

namespace adit::tracking {

// The format version this code writes; the reader accepts exactly the versions listed in
// docs/dataset.md (today: 1).
inline constexpr int kDatasetFormatVersion = 1;

// One camera of the dataset: its calibrated model (model.name is the camera's name, also its
// directory under frames/) and the pixel format of its frames.
struct CameraCalibration {
  CameraModel model;
  int bit_depth = 8;  // 8 (CV_8UC1 frames) or 16 (CV_16UC1 frames)
};

// Two cameras of the manifest on one mount. Rectification is always present after reading: the
// writer stores the one given or computes it with computeRectification(alpha = 0) and stores it.
struct StereoRigCalibration {
  std::string name;         // unique among rigs, [A-Za-z0-9_.-]{1,64}
  std::string left_camera;  // names in DatasetManifest::cameras
  std::string right_camera;
  Eigen::Isometry3d T_L_R = Eigen::Isometry3d::Identity();  // right camera -> left camera, m
  std::optional<StereoRectification> rectification;
};

// A laser light plane n . x = d in the frame of camera `camera` (x in metres, |n| = 1, d in m;
// the plane of a line scanner's laser, 004_eb51918cca1b8cdd.txt, Eq. (7)).
struct LaserPlane {
  std::string name;
  std::string camera;
  Eigen::Vector3d normal_C = Eigen::Vector3d::UnitZ();
  double d_m = 0;
};

// LED markers rigidly attached to a body (a scanner or a tracker), positions in the body frame
// B in metres (12 per body in practice; 000_ffe26f2a8e264b69.txt, Sect. on LED calibration).
struct MarkerBody {
  std::string name;
  std::vector<Eigen::Vector3d> markers_B;
  double marker_diameter_m = 0;  // 0 = unknown
};

enum class SensorKind {
  kStereoTracker,  // "stereo_tracker": a stereo rig that tracks LED markers
  kLineScanner,    // "line_scanner": stereo rig + laser plane(s) (+ LED body)
  kStereoDepth,    // "stereo_depth": a stereo rig producing depth maps
  kCamera,         // "camera": anything else
};
const char* sensorKindName(SensorKind kind);
std::optional<SensorKind> parseSensorKind(std::string_view name);

// A physical device. Its frame S is what ground-truth poses T_W_S refer to. Every reference is by
// name and must resolve in the manifest.
struct SensorDescription {
  std::string name;  // unique among sensors *and* rigs (ground-truth bodies share one namespace)
  SensorKind kind = SensorKind::kCamera;
  std::string rig;                        // "" = none
  std::vector<std::string> cameras;       // cameras not in a rig (may be empty)
  std::vector<std::string> laser_planes;  // names in DatasetManifest::laser_planes
  std::string marker_body;                // "" = none
  // The rig's left camera frame L in S, and the marker body frame B in S (identity = same).
  Eigen::Isometry3d T_S_L = Eigen::Isometry3d::Identity();
  Eigen::Isometry3d T_S_B = Eigen::Isometry3d::Identity();
};

// A ground-truth pose of a body (a sensor or a rig name): T_W_S maps body points to world.
struct GroundTruthPose {
  std::string body;
  std::int64_t stamp_ns = 0;
  Eigen::Isometry3d T_W_S = Eigen::Isometry3d::Identity();
};

// A surveyed point in the world frame W.
struct ControlPoint {
  std::string id;
  Eigen::Vector3d p_W = Eigen::Vector3d::Zero();
  double sigma_m = 0;  // 1-sigma survey uncertainty; 0 = unknown
};

// A scene mesh the dataset was recorded in (or simulated from). `path` is relative to the
// dataset directory (or absolute); vertices * metres_per_unit are metres in the mesh frame M.
struct SceneMeshReference {
  std::string path;
  double metres_per_unit = 1.0;
  Eigen::Isometry3d T_W_M = Eigen::Isometry3d::Identity();
};

// What is known to be true, where known. Simulators also put the *true* calibration here when
// the manifest's cameras / rigs / planes carry perturbed ("calibrated") values.
struct GroundTruthInfo {
  std::vector<ControlPoint> control_points;
  std::optional<SceneMeshReference> scene_mesh;
  std::vector<CameraCalibration> true_cameras;  // same names as the manifest's cameras
  std::vector<StereoRigCalibration> true_rigs;  // same names as the manifest's rigs
  std::vector<LaserPlane> true_laser_planes;    // same names as the manifest's planes
};

struct DatasetManifest {
  int format_version = kDatasetFormatVersion;
  std::string name;
  std::string description;
  std::vector<CameraCalibration> cameras;  // manifest order = replay tie-break order
  std::vector<StereoRigCalibration> rigs;
  std::vector<LaserPlane> laser_planes;
  std::vector<MarkerBody> marker_bodies;
  std::vector<SensorDescription> sensors;
  GroundTruthInfo ground_truth;
  // Free-form (key, value) strings, kept in order: simulator seed, noise settings, recording
  // host, operator... Keys are non-empty; values any text.
  std::vector<std::pair<std::string, std::string>> metadata;

  // Checks every value and every cross reference; the Status field names "manifest.yml: <path>"
  // (e.g. "manifest.yml: rigs[0].right_camera").
  Status validate() const;

  // Lookups by name; nullptr / -1 when absent.
  const CameraCalibration* findCamera(std::string_view name) const;
  int cameraIndex(std::string_view name) const;
  const StereoRigCalibration* findRig(std::string_view name) const;
  const LaserPlane* findLaserPlane(std::string_view name) const;
  const MarkerBody* findMarkerBody(std::string_view name) const;
  const SensorDescription* findSensor(std::string_view name) const;
  // The rig as a StereoRig (camera models resolved). kNotFound naming the rig if absent.
  StatusOr<StereoRig> stereoRig(std::string_view rig_name) const;
};

// One line of a camera's index.csv.
struct FrameRecord {
  std::uint64_t frame_id = 0;
  std::int64_t stamp_ns = 0;
  std::string file;  // PNG path relative to the dataset directory ("frames/left/00000003.png")
};

struct DatasetWriterOptions {
  // fsync every PNG right after writing it (safe against power loss at the cost of one sync per
  // frame). When false, close() and flush() sync the PNGs written since the last sync before they
  // publish the index that references them.
  bool fsync_each_frame = false;
  int png_compression = 1;  // cv::IMWRITE_PNG_COMPRESSION, 0..9 (1: fast, still lossless)
};

// Writes a dataset. create() validates the manifest, makes the directory tree and writes
// manifest.yml (atomically: temp file + fsync + rename). writeFrame() writes one PNG;
// flush() / close() publish the per-camera index.csv files and ground_truth/poses.csv
// atomically, so a reader never sees an index naming a PNG that is not complete on disk.
// A crash before the first flush()/close() leaves a dataset whose indexes are missing.
// Thread safety: all member functions may be called from several threads (one camera thread
// each, say); PNG encoding runs outside the writer's lock.
class DatasetWriter {
 public:
  // `dir` must not exist or be an empty directory (else kAlreadyExists).
  static StatusOr<std::unique_ptr<DatasetWriter>> create(const std::filesystem::path& dir,
                                                         const DatasetManifest& manifest,
                                                         const DatasetWriterOptions& options = {});
  ~DatasetWriter();  // calls close() if it was not called; errors are lost then
  DatasetWriter(const DatasetWriter&) = delete;
  DatasetWriter& operator=(const DatasetWriter&) = delete;

  // The frame's camera must be in the manifest, its image CV_8UC1 / CV_16UC1 matching the
  // camera's bit_depth and of the model's size, and its stamp_ns greater than the previous one of
  // that camera. kInvalidArgument naming "frame.camera" / "frame.image" / "frame.stamp_ns".
  Status writeFrame(const Frame& frame);
  // The body must name a sensor or a rig; stamps per body strictly increase; T_W_S rigid.
  Status writeGroundTruthPose(const GroundTruthPose& pose);

  // Publishes everything written so far (indexes and poses), atomically per file.
  Status flush();
  // flush() and then refuse further writes (kFailedPrecondition). Idempotent.
  Status close();

  const DatasetManifest& manifest() const { return manifest_; }
  const std::filesystem::path& directory() const { return dir_; }
  std::size_t framesWritten(std::string_view camera) const;

 private:
  struct CameraState;
  DatasetWriter(std::filesystem::path dir, DatasetManifest manifest, DatasetWriterOptions options);
  Status flushLocked();

  std::filesystem::path dir_;
  DatasetManifest manifest_;
  DatasetWriterOptions options_;
  mutable std::mutex mutex_;
  std::vector<std::unique_ptr<CameraState>> cameras_;  // manifest order
  std::vector<GroundTruthPose> poses_;
  std::vector<std::pair<std::string, std::int64_t>> last_pose_stamp_;  // per body
  bool closed_ = false;
};

struct DatasetOpenOptions {
  // Check every PNG's header (exists, PNG signature, grey, size, bit depth) at open. Reading only
  // the first 26 bytes (signature + IHDR) keeps this cheap; the pixels are decoded by readFrame().
  bool check_frame_files = true;
};

// Reads and validates a dataset. open() checks the manifest (values, cross references, version),
// every index (syntax, increasing stamps), every referenced PNG header (option) and the
// ground-truth poses; any failure is returned, nothing is half-open.
// Thread safety: const member functions may be called concurrently.
class DatasetReader {
 public:
  static StatusOr<DatasetReader> open(const std::filesystem::path& dir,
                                      const DatasetOpenOptions& options = {});

  const std::filesystem::path& directory() const { return dir_; }
  const DatasetManifest& manifest() const { return manifest_; }

  // Index entries of camera `camera_index` (manifest order), in stamp order.
  const std::vector<FrameRecord>& frames(std::size_t camera_index) const {
    return frames_[camera_index];
  }
  // nullptr for an unknown camera.
  const std::vector<FrameRecord>* frames(std::string_view camera) const;
  std::size_t totalFrameCount() const;

  // Decodes frame k of a camera. kOutOfRange for a bad index; kDataLoss if the PNG cannot be
  // decoded or no longer matches the manifest.
  StatusOr<Frame> readFrame(std::size_t camera_index, std::size_t k) const;
  StatusOr<Frame> readFrame(std::string_view camera, std::size_t k) const;

  // All ground-truth poses in file order (grouped per body as written, stamps increasing per body).
  const std::vector<GroundTruthPose>& groundTruthPoses() const { return poses_; }
  // The poses of one body, in stamp order.
  std::vector<GroundTruthPose> groundTruthPoses(std::string_view body) const;

 private:
  DatasetReader() = default;
  std::filesystem::path dir_;
  DatasetManifest manifest_;
  std::vector<std::vector<FrameRecord>> frames_;  // manifest camera order
  std::vector<GroundTruthPose> poses_;
};

// A stand-alone calibration file (what `adit calibrate` writes): the `cameras:` and `rigs:`
// sections of a manifest, same schema, plus the RMS errors. A manifest can be assembled from
// it. `rms_px` entries are (name, rms) pairs, free-form.
struct CalibrationFile {
  std::vector<CameraCalibration> cameras;
  std::vector<StereoRigCalibration> rigs;
  std::vector<std::pair<std::string, double>> rms_px;
  std::vector<std::pair<std::string, std::string>> metadata;
};
Status writeCalibrationFile(const std::filesystem::path& path, const CalibrationFile& file);
// Validation as for a manifest's cameras / rigs; fields are named "<file name>: cameras[0]...".
StatusOr<CalibrationFile> readCalibrationFile(const std::filesystem::path& path);

}  // namespace adit::tracking
