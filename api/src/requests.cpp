#include "adit/api/requests.hpp"

#include <algorithm>
#include <cmath>
#include <unordered_set>

#include "adit/mapping/validation.hpp"
#include "internal.hpp"

namespace adit::api {
namespace internal {

Status withFieldPrefix(const Status& s, const std::string& prefix) {
  if (s.isOk()) return s;
  return Status(s.code(), s.message(), prefix + s.field());
}

mapping::WeightModel toWeightModel(const WeightOptions& w) {
  mapping::WeightModel m;
  m.kind = w.kind == WeightOptions::Kind::kStereo ? mapping::WeightModel::Kind::kStereoNoise
                                                  : mapping::WeightModel::Kind::kConstant;
  m.constant_weight = w.constant_weight;
  m.focal_px = w.focal_px;
  m.baseline_m = w.baseline_m;
  m.sigma_disparity_px = w.sigma_disparity_px;
  m.sigma_ref_m = w.sigma_ref_m;
  m.drop_off = w.drop_off;
  m.drop_off_start_m = w.drop_off_start_m;
  return m;
}

mapping::VolumeConfig toVolumeConfig(const MapConfig& c) {
  mapping::VolumeConfig v;
  v.voxel_size_m = c.voxel_size_m;
  v.truncation_m = c.truncation_m;
  v.max_weight = c.max_weight;
  v.track_moments = c.track_moments;
  return v;
}

mapping::MesherConfig toMesherConfig(const MapConfig& c) {
  mapping::MesherConfig m;
  m.min_weight = c.mesh_min_weight;
  if (c.mesh_max_sigma_m > 0) {
    const double ratio = c.weights.sigma_ref_m / c.mesh_max_sigma_m;
    m.min_weight = std::max(m.min_weight, static_cast<float>(ratio * ratio));
  }
  return m;
}

std::size_t measurementBytes(const Measurement& m) {
  if (m.kind == Measurement::Kind::kPoints)
    return m.points.points_S.size() * 12 + m.points.sigma_m.size() * 4;
  return m.depth.depth_m.size() * 4 + m.depth.depth_raw.size() * 2;
}

}  // namespace internal

namespace {

bool finite(double v) { return std::isfinite(v); }

std::string at(const std::string& base, std::size_t i) {
  return base + "[" + std::to_string(i) + "]";
}

Status validatePoints(const PointsData& p, const std::string& f, const Limits& limits) {
  if (p.points_S.empty()) return Status::invalidArgument(f + ".points_S", "is empty");
  if (p.points_S.size() > limits.max_points_per_measurement)
    return Status(StatusCode::kResourceExhausted,
                  "has " + std::to_string(p.points_S.size()) + " points, more than the limit of " +
                      std::to_string(limits.max_points_per_measurement),
                  f + ".points_S");
  for (std::size_t i = 0; i < p.points_S.size(); ++i) {
    if (!p.points_S[i].allFinite())
      return Status::invalidArgument(at(f + ".points_S", i), "contains NaN or infinite values");
  }
  if (!p.origin_S.allFinite())
    return Status::invalidArgument(f + ".origin_S", "contains NaN or infinite values");
  if (!p.sigma_m.empty() && p.sigma_m.size() != 1 && p.sigma_m.size() != p.points_S.size())
    return Status::invalidArgument(f + ".sigma_m", "must be empty, one value, or one per point (" +
                                                       std::to_string(p.points_S.size()) +
                                                       "), not " +
                                                       std::to_string(p.sigma_m.size()));
  for (std::size_t i = 0; i < p.sigma_m.size(); ++i) {
    if (!(p.sigma_m[i] > 0) || !std::isfinite(p.sigma_m[i]))
      return Status::invalidArgument(at(f + ".sigma_m", i), "must be positive and finite");
  }
  return Status::ok();
}

Status validateDepth(const DepthData& d, const std::string& f, const Limits& limits) {
  if (d.width_px <= 0) return Status::invalidArgument(f + ".width_px", "must be positive");
  if (d.height_px <= 0) return Status::invalidArgument(f + ".height_px", "must be positive");
  const auto pixels = static_cast<std::size_t>(d.width_px) * static_cast<std::size_t>(d.height_px);
  if (pixels > limits.max_depth_pixels)
    return Status(StatusCode::kResourceExhausted,
                  "has " + std::to_string(pixels) + " pixels, more than the limit of " +
                      std::to_string(limits.max_depth_pixels),
                  f + ".width_px");
  const auto& k = d.intrinsics;
  if (k.width_px != d.width_px)
    return Status::invalidArgument(f + ".intrinsics.width_px",
                                   "is " + std::to_string(k.width_px) + " but the image is " +
                                       std::to_string(d.width_px) + " pixels wide");
  if (k.height_px != d.height_px)
    return Status::invalidArgument(f + ".intrinsics.height_px",
                                   "is " + std::to_string(k.height_px) + " but the image is " +
                                       std::to_string(d.height_px) + " pixels high");
  if (!(k.fx_px > 0) || !finite(k.fx_px))
    return Status::invalidArgument(f + ".intrinsics.fx_px", "must be positive and finite");
  if (!(k.fy_px > 0) || !finite(k.fy_px))
    return Status::invalidArgument(f + ".intrinsics.fy_px", "must be positive and finite");
  if (!finite(k.cx_px)) return Status::invalidArgument(f + ".intrinsics.cx_px", "must be finite");
  if (!finite(k.cy_px)) return Status::invalidArgument(f + ".intrinsics.cy_px", "must be finite");
  const bool has_m = !d.depth_m.empty();
  const bool has_raw = !d.depth_raw.empty();
  if (has_m == has_raw)
    return Status::invalidArgument(f + ".depth_m",
                                   has_m ? "depth_m and depth_raw are both set; set one"
                                         : "neither depth_m nor depth_raw is set");
  if (has_m && d.depth_m.size() != pixels)
    return Status::invalidArgument(f + ".depth_m", "has " + std::to_string(d.depth_m.size()) +
                                                       " values, width_px * height_px is " +
                                                       std::to_string(pixels));
  if (has_raw && d.depth_raw.size() != pixels)
    return Status::invalidArgument(f + ".depth_raw", "has " + std::to_string(d.depth_raw.size()) +
                                                         " values, width_px * height_px is " +
                                                         std::to_string(pixels));
  if (has_raw && (!(d.raw_per_m > 0) || !finite(d.raw_per_m)))
    return Status::invalidArgument(f + ".raw_per_m", "must be positive and finite");
  if (!(d.min_depth_m >= 0) || !finite(d.min_depth_m))
    return Status::invalidArgument(f + ".min_depth_m", "must be finite and >= 0");
  if (!(d.max_depth_m > d.min_depth_m) || !finite(d.max_depth_m))
    return Status::invalidArgument(f + ".max_depth_m", "must be finite and > min_depth_m");
  return Status::ok();
}

}  // namespace

Status validateName(std::string_view name, const std::string& field) {
  if (name.empty()) return Status::invalidArgument(field, "is empty");
  if (name.size() > kMaxNameLength)
    return Status::invalidArgument(field, "is longer than 64 characters");
  for (char c : name) {
    const bool ok = (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') ||
                    c == '_' || c == '.' || c == '-';
    if (!ok) return Status::invalidArgument(field, "may contain only [A-Za-z0-9_.-]");
  }
  if (name == "." || name == "..") return Status::invalidArgument(field, "may not be . or ..");
  return Status::ok();
}

const char* sourceKindName(SourceKind kind) {
  switch (kind) {
    case SourceKind::kPushed:
      return "pushed";
    case SourceKind::kReplay:
      return "replay";
    case SourceKind::kSimulator:
      return "simulator";
    case SourceKind::kAravis:
      return "aravis";
  }
  return "pushed";
}

StatusOr<SourceKind> parseSourceKind(std::string_view name, const std::string& field) {
  for (SourceKind k :
       {SourceKind::kPushed, SourceKind::kReplay, SourceKind::kSimulator, SourceKind::kAravis}) {
    if (name == sourceKindName(k)) return k;
  }
  return Status::invalidArgument(field, "must be pushed, replay, simulator or aravis");
}

Status CreateMapRequest::validate() const {
  if (Status s = validateName(name, "name"); !s) return s;
  const mapping::VolumeConfig volume = internal::toVolumeConfig(config);
  if (Status s = volume.validate(); !s) return internal::withFieldPrefix(s, "config.");
  // WeightModel names its fields "weights.<field>".
  if (Status s = internal::toWeightModel(config.weights).validate(); !s)
    return internal::withFieldPrefix(s, "config.");
  if (!(config.lateral_kernel_voxels > 0) || !(config.lateral_kernel_voxels <= 2))
    return Status::invalidArgument("config.lateral_kernel_voxels", "must be in (0, 2]");
  if (!(config.mesh_min_weight >= 0) || !std::isfinite(config.mesh_min_weight))
    return Status::invalidArgument("config.mesh_min_weight", "must be finite and >= 0");
  if (!(config.mesh_max_sigma_m >= 0) || !std::isfinite(config.mesh_max_sigma_m))
    return Status::invalidArgument("config.mesh_max_sigma_m", "must be finite and >= 0");
  if (config.mesh_max_sigma_m > 0 && config.weights.kind != WeightOptions::Kind::kStereo)
    return Status::invalidArgument(
        "config.mesh_max_sigma_m",
        "needs stereo weights (weights.kind stereo): constant weights carry no depth sigma");
  return Status::ok();
}

Status MapRequest::validate() const { return validateName(map, "map"); }

const char* sourceStateName(SourceProgress::State state) {
  switch (state) {
    case SourceProgress::State::kNone:
      return "none";
    case SourceProgress::State::kStarting:
      return "starting";
    case SourceProgress::State::kRunning:
      return "running";
    case SourceProgress::State::kFinished:
      return "finished";
    case SourceProgress::State::kStopped:
      return "stopped";
    case SourceProgress::State::kFailed:
      return "failed";
    case SourceProgress::State::kInterrupted:
      return "interrupted";
  }
  return "none";
}

namespace {

Status validateSourceConfig(SourceKind kind, const SourceConfig& c) {
  const auto in = [](double v, double lo, double hi) {
    return std::isfinite(v) && v > lo && v <= hi;
  };
  if (kind == SourceKind::kAravis) {
    if (c.cameras.empty())
      return Status::invalidArgument("source.cameras",
                                     "needs one {\"left\", \"right\"} entry per rig");
    for (std::size_t i = 0; i < c.cameras.size(); ++i) {
      const std::string f = "source.cameras[" + std::to_string(i) + "]";
      if (c.cameras[i].left.empty())
        return Status::invalidArgument(f + ".left", "is empty (an address or a device id)");
      if (c.cameras[i].right.empty())
        return Status::invalidArgument(f + ".right", "is empty (an address or a device id)");
      if (c.cameras[i].left == c.cameras[i].right)
        return Status::invalidArgument(f + ".right", "is the same camera as left");
      for (const std::string* n : {&c.cameras[i].left_name, &c.cameras[i].right_name}) {
        if (n->empty()) continue;
        if (Status s =
                validateName(*n, f + (n == &c.cameras[i].left_name ? ".left_name" : ".right_name"));
            !s)
          return s;
      }
    }
    if (c.trigger != "free-run" && c.trigger != "software" && c.trigger != "hardware")
      return Status::invalidArgument("source.trigger",
                                     "must be \"free-run\", \"software\" or \"hardware\"");
    if (!(c.pairing_tolerance_ms >= 0) || !std::isfinite(c.pairing_tolerance_ms))
      return Status::invalidArgument("source.pairing_tolerance_ms", "must be finite and >= 0");
    if (!in(c.frame_rate_hz, 0, 100))
      return Status::invalidArgument("source.frame_rate_hz", "must be in (0, 100]");
    for (std::size_t i = 0; i < c.sensors.size(); ++i)
      if (c.sensors[i].empty())
        return Status::invalidArgument("source.sensors[" + std::to_string(i) + "]", "is empty");
  }
  if (kind == SourceKind::kSimulator) {
    if (c.scene.empty()) return Status::invalidArgument("source.scene", "is empty");
    if (c.motion != "out-and-back" && c.motion != "out")
      return Status::invalidArgument("source.motion", "must be \"out-and-back\" or \"out\"");
    if (!in(c.speed_m_per_s, 0, 5))
      return Status::invalidArgument("source.speed_m_per_s", "must be in (0, 5]");
    if (!in(c.frame_rate_hz, 0, 100))
      return Status::invalidArgument("source.frame_rate_hz", "must be in (0, 100]");
    if (c.width_px < 64 || c.width_px > 4096)
      return Status::invalidArgument("source.width_px", "must be in [64, 4096]");
    if (c.height_px < 64 || c.height_px > 4096)
      return Status::invalidArgument("source.height_px", "must be in [64, 4096]");
  }
  if (kind == SourceKind::kReplay) {
    if (c.dataset.empty())
      return Status::invalidArgument("source.dataset", "is required for a replay source");
    for (std::size_t i = 0; i < c.sensors.size(); ++i)
      if (c.sensors[i].empty())
        return Status::invalidArgument("source.sensors[" + std::to_string(i) + "]", "is empty");
  }
  if (c.max_frames < -1 || c.max_frames == 0)
    return Status::invalidArgument("source.max_frames", "must be -1 (all) or >= 1");
  if (c.max_disparity_px != 0 && (c.max_disparity_px < 16 || c.max_disparity_px > 1024))
    return Status::invalidArgument("source.max_disparity_px",
                                   "must be 0 (default) or in [16, 1024]");
  if (!in(c.max_depth_m, 0, 100))
    return Status::invalidArgument("source.max_depth_m", "must be in (0, 100]");
  return Status::ok();
}

Status validateMatrix6(const Matrix6d& c, const std::string& f) {
  if (!c.allFinite()) return Status::invalidArgument(f, "contains NaN or infinite values");
  // The keyframe store's rule (mapping/src/keyframes.cpp), so an accepted covariance is
  // always accepted there too.
  const double scale = std::max(1.0, c.cwiseAbs().maxCoeff());
  if ((c - c.transpose()).cwiseAbs().maxCoeff() > 1e-9 * scale)
    return Status::invalidArgument(f, "is not symmetric");
  for (int d = 0; d < 6; ++d) {
    if (c(d, d) < 0) return Status::invalidArgument(f, "has a negative variance");
  }
  return Status::ok();
}

}  // namespace

Status CreateRunRequest::validate() const {
  if (Status s = validateName(map, "map"); !s) return s;
  if (Status s = validateName(name, "name"); !s) return s;
  if (source != SourceKind::kPushed) {
    if (Status s = validateSourceConfig(source, source_config); !s) return s;
  }
  if (rig) {
    if (Status s = rig->validate(); !s) return internal::withFieldPrefix(s, "rig.");
  }
  if (source == SourceKind::kAravis && source_config.calibration.empty()) {
    if (!rig)
      return Status::invalidArgument("source.calibration",
                                     "is required (a dataset directory or a calibration file) "
                                     "unless the run has a rig");
    if (source_config.cameras.size() != 1)
      return Status::invalidArgument("source.cameras",
                                     "has " + std::to_string(source_config.cameras.size()) +
                                         " rigs but the run's rig calibrates one");
  }
  return Status::ok();
}

Status RunRequest::validate() const {
  if (Status s = validateName(map, "map"); !s) return s;
  return validateName(run, "run");
}

Status IngestRequest::validate(const Limits& limits) const {
  if (Status s = validateName(map, "map"); !s) return s;
  if (Status s = validateName(run, "run"); !s) return s;
  if (measurements.empty()) return Status::invalidArgument("measurements", "batch is empty");
  if (measurements.size() > limits.max_measurements_per_batch)
    return Status(StatusCode::kResourceExhausted,
                  "batch has " + std::to_string(measurements.size()) +
                      " measurements, more than the limit of " +
                      std::to_string(limits.max_measurements_per_batch),
                  "measurements");
  std::size_t bytes = 0;
  std::unordered_set<ViewId> views;
  for (std::size_t i = 0; i < measurements.size(); ++i) {
    const Measurement& m = measurements[i];
    const std::string f = at("measurements", i);
    if (!m.T_W_S.allFinite())
      return Status::invalidArgument(f + ".T_W_S", "contains NaN or infinite values");
    Eigen::Isometry3d T;
    T.matrix() = m.T_W_S;
    if (Status s = mapping::validateRigidTransform(T, f + ".T_W_S"); !s) return s;
    if (m.covariance) {
      if (!m.covariance->allFinite())
        return Status::invalidArgument(f + ".covariance", "contains NaN or infinite values");
      // The keyframe store's rule (mapping/src/keyframes.cpp), so an accepted covariance is
      // always accepted there too.
      const double scale = std::max(1.0, m.covariance->cwiseAbs().maxCoeff());
      if ((*m.covariance - m.covariance->transpose()).cwiseAbs().maxCoeff() > 1e-9 * scale)
        return Status::invalidArgument(f + ".covariance", "is not symmetric");
      for (int d = 0; d < 6; ++d) {
        if ((*m.covariance)(d, d) < 0)
          return Status::invalidArgument(f + ".covariance", "has a negative variance");
      }
    }
    if (m.stamp_ns < 0) return Status::invalidArgument(f + ".stamp_ns", "must be >= 0");
    const bool shares_keyframe = keyframe && m.view_id == keyframe->id;
    if (m.view_id != mapping::kNoView && !shares_keyframe && !views.insert(m.view_id).second)
      return Status::invalidArgument(
          f + ".view_id", "view " + std::to_string(m.view_id) + " is used twice in the batch");
    if (m.kind == Measurement::Kind::kPoints) {
      if (Status s = validatePoints(m.points, f + ".points", limits); !s) return s;
    } else {
      if (Status s = validateDepth(m.depth, f + ".depth", limits); !s) return s;
    }
    bytes += internal::measurementBytes(m);
  }
  if (bytes > limits.max_batch_bytes)
    return Status(StatusCode::kResourceExhausted,
                  "batch carries " + std::to_string(bytes) + " bytes, more than the limit of " +
                      std::to_string(limits.max_batch_bytes),
                  "measurements");
  if (pose) {
    Eigen::Isometry3d T;
    T.matrix() = pose->T_W_B;
    if (!pose->T_W_B.allFinite())
      return Status::invalidArgument("pose.T_W_B", "contains NaN or infinite values");
    if (Status s = mapping::validateRigidTransform(T, "pose.T_W_B"); !s) return s;
    if (pose->covariance) {
      if (Status s = validateMatrix6(*pose->covariance, "pose.covariance"); !s) return s;
    }
    if (pose->stamp_ns < 0) return Status::invalidArgument("pose.stamp_ns", "must be >= 0");
    if (!(pose->inlier_ratio >= 0 && pose->inlier_ratio <= 1))
      return Status::invalidArgument("pose.inlier_ratio", "must be in [0, 1]");
    if (pose->position_error_m &&
        !(std::isfinite(*pose->position_error_m) && *pose->position_error_m >= 0))
      return Status::invalidArgument("pose.position_error_m", "must be finite and >= 0");
  }
  if (keyframe) {
    if (keyframe->id == mapping::kNoView)
      return Status::invalidArgument("keyframe.id", "must be non-zero");
    if (views.count(keyframe->id))
      return Status::invalidArgument("keyframe.id", "is also a measurement's own view id");
    if (Status s = keyframe->validate(); !s) return internal::withFieldPrefix(s, "keyframe.");
  }
  return Status::ok();
}

Status WaitFusedRequest::validate() const {
  if (Status s = validateName(map, "map"); !s) return s;
  if (timeout_ms < 0) return Status::invalidArgument("timeout_ms", "must be >= 0");
  return Status::ok();
}

Status MeshRequest::validate() const {
  if (Status s = validateName(map, "map"); !s) return s;
  if (bbox) {
    if (!bbox->min_W.allFinite() || !bbox->max_W.allFinite())
      return Status::invalidArgument("bbox", "contains NaN or infinite values");
    if ((bbox->min_W.array() > bbox->max_W.array()).any())
      return Status::invalidArgument("bbox", "min_W must be <= max_W in every axis");
  }
  if (quantised && !since)
    return Status::invalidArgument(
        "format", "the quantised block encoding (qmesh) is for deltas: give since");
  return Status::ok();
}

Status ViewsAtRequest::validate() const {
  if (Status s = validateName(map, "map"); !s) return s;
  if (!p_W.allFinite()) return Status::invalidArgument("p_W", "contains NaN or infinite values");
  return Status::ok();
}

Status CompareRequest::validate() const {
  if (Status s = validateName(map, "map"); !s) return s;
  if (!run.empty()) {
    if (Status s = validateName(run, "run"); !s) return s;
  }
  const bool has_mesh = !reference.empty();
  const bool has_path = !reference_ply_path.empty();
  if (has_mesh == has_path)
    return Status::invalidArgument("reference", has_mesh ? "give a mesh or a PLY path, not both"
                                                         : "give a reference mesh or a PLY path");
  if (has_mesh) {
    if (Status s = mapping::validateMesh(reference); !s)
      return Status::invalidArgument("reference", s.message());
  }
  if (Status s = sampling.validate(); !s) return internal::withFieldPrefix(s, "sampling.");
  if (Status s = options.validate(); !s) return internal::withFieldPrefix(s, "options.");
  return Status::ok();
}

}  // namespace adit::api
