#include "json_codec.hpp"
#include "status_map.hpp"

#include <cmath>
#include <cstring>
#include <limits>
#include <regex>

namespace adit::server {

namespace {

Status typeError(const std::string& field, const char* expected) {
  return Status::invalidArgument(field, std::string("must be ") + expected);
}

// A JSON number, or one of the strings "NaN", "Infinity", "-Infinity".
StatusOr<double> asDouble(const Json& v, const std::string& field) {
  if (v.is_number()) return v.get<double>();
  if (v.is_string()) {
    const auto& s = v.get_ref<const std::string&>();
    if (s == "NaN") return std::numeric_limits<double>::quiet_NaN();
    if (s == "Infinity") return std::numeric_limits<double>::infinity();
    if (s == "-Infinity") return -std::numeric_limits<double>::infinity();
  }
  return typeError(field, "a number");
}

StatusOr<std::int64_t> asInt64(const Json& v, const std::string& field) {
  if (v.is_number_integer()) return v.get<std::int64_t>();
  if (v.is_number_float()) {
    const double d = v.get<double>();
    if (std::floor(d) == d && std::abs(d) < 9.0e18) return static_cast<std::int64_t>(d);
  }
  return typeError(field, "an integer");
}

StatusOr<std::uint64_t> asUint64(const Json& v, const std::string& field) {
  if (v.is_number_unsigned()) return v.get<std::uint64_t>();
  if (v.is_number_integer() && v.get<std::int64_t>() >= 0) {
    return static_cast<std::uint64_t>(v.get<std::int64_t>());
  }
  return typeError(field, "a non-negative integer");
}

StatusOr<int> asInt(const Json& v, const std::string& field) {
  auto i = asInt64(v, field);
  if (!i) return i.status();
  if (*i < std::numeric_limits<int>::min() || *i > std::numeric_limits<int>::max()) {
    return Status::invalidArgument(field, "out of range");
  }
  return static_cast<int>(*i);
}

StatusOr<bool> asBool(const Json& v, const std::string& field) {
  if (v.is_boolean()) return v.get<bool>();
  return typeError(field, "true or false");
}

StatusOr<std::string> asString(const Json& v, const std::string& field) {
  if (v.is_string()) return v.get<std::string>();
  return typeError(field, "a string");
}

// Reads obj[key] into `out` with `conv` when present. `path` prefixes the field name.
template <class T, class Conv>
Status optional(const Json& obj, const char* key, const std::string& prefix, T& out, Conv conv) {
  const auto it = obj.find(key);
  if (it == obj.end() || it->is_null()) return Status::ok();
  auto v = conv(*it, prefix + key);
  if (!v) return v.status();
  out = static_cast<T>(*v);
  return Status::ok();
}

// A fixed-length array of numbers.
Status doubles(const Json& v, const std::string& field, std::size_t n, double* out) {
  if (!v.is_array() || v.size() != n) {
    return Status::invalidArgument(field, "must be an array of " + std::to_string(n) + " numbers");
  }
  for (std::size_t i = 0; i < n; ++i) {
    auto d = asDouble(v[i], field);
    if (!d) {
      return Status::invalidArgument(field, "element " + std::to_string(i) + " must be a number");
    }
    out[i] = *d;
  }
  return Status::ok();
}

Status requireObject(const Json& v, const std::string& field) {
  if (!v.is_object()) return typeError(field.empty() ? "body" : field, "a JSON object");
  return Status::ok();
}

#define ADIT_RETURN_IF_ERROR(expr) \
  do {                             \
    ::adit::Status _s = (expr);    \
    if (!_s.isOk()) return _s;     \
  } while (false)

Status parseWeights(const Json& w, api::WeightOptions& out) {
  const std::string p = "weights.";
  ADIT_RETURN_IF_ERROR(requireObject(w, "weights"));
  if (auto it = w.find("kind"); it != w.end()) {
    auto k = asString(*it, p + "kind");
    if (!k) return k.status();
    if (*k == "constant") {
      out.kind = api::WeightOptions::Kind::kConstant;
    } else if (*k == "stereo") {
      out.kind = api::WeightOptions::Kind::kStereo;
    } else {
      return Status::invalidArgument(p + "kind", "must be \"constant\" or \"stereo\"");
    }
  }
  ADIT_RETURN_IF_ERROR(optional(w, "constant_weight", p, out.constant_weight, asDouble));
  ADIT_RETURN_IF_ERROR(optional(w, "sigma_disparity_px", p, out.sigma_disparity_px, asDouble));
  ADIT_RETURN_IF_ERROR(optional(w, "focal_px", p, out.focal_px, asDouble));
  ADIT_RETURN_IF_ERROR(optional(w, "baseline_m", p, out.baseline_m, asDouble));
  ADIT_RETURN_IF_ERROR(optional(w, "sigma_ref_m", p, out.sigma_ref_m, asDouble));
  ADIT_RETURN_IF_ERROR(optional(w, "drop_off", p, out.drop_off, asBool));
  ADIT_RETURN_IF_ERROR(optional(w, "drop_off_start_m", p, out.drop_off_start_m, asDouble));
  return Status::ok();
}

Status parsePoints(const Json& m, const std::string& p, api::PointsData& out) {
  const auto pts = m.find("points_S");
  if (pts == m.end()) return Status::invalidArgument(p + "points_S", "is required");
  if (!pts->is_array()) return typeError(p + "points_S", "an array of [x, y, z]");
  out.points_S.reserve(pts->size());
  for (std::size_t i = 0; i < pts->size(); ++i) {
    const Json& q = (*pts)[i];
    double xyz[3];
    const std::string f = p + "points_S[" + std::to_string(i) + "]";
    ADIT_RETURN_IF_ERROR(doubles(q, f, 3, xyz));
    out.points_S.emplace_back(static_cast<float>(xyz[0]), static_cast<float>(xyz[1]),
                              static_cast<float>(xyz[2]));
  }
  if (auto it = m.find("origin_S"); it != m.end() && !it->is_null()) {
    ADIT_RETURN_IF_ERROR(doubles(*it, p + "origin_S", 3, out.origin_S.data()));
  }
  if (auto it = m.find("sigma_m"); it != m.end() && !it->is_null()) {
    if (it->is_array()) {
      for (std::size_t i = 0; i < it->size(); ++i) {
        auto s = asDouble((*it)[i], p + "sigma_m");
        if (!s) return s.status();
        out.sigma_m.push_back(static_cast<float>(*s));
      }
    } else {
      auto s = asDouble(*it, p + "sigma_m");
      if (!s) return s.status();
      out.sigma_m.push_back(static_cast<float>(*s));
    }
  }
  return Status::ok();
}

Status parseDepth(const Json& m, const std::string& p, api::DepthData& out) {
  ADIT_RETURN_IF_ERROR(optional(m, "width", p, out.width_px, asInt));
  ADIT_RETURN_IF_ERROR(optional(m, "height", p, out.height_px, asInt));
  ADIT_RETURN_IF_ERROR(optional(m, "fx", p, out.intrinsics.fx_px, asDouble));
  ADIT_RETURN_IF_ERROR(optional(m, "fy", p, out.intrinsics.fy_px, asDouble));
  ADIT_RETURN_IF_ERROR(optional(m, "cx", p, out.intrinsics.cx_px, asDouble));
  ADIT_RETURN_IF_ERROR(optional(m, "cy", p, out.intrinsics.cy_px, asDouble));
  out.intrinsics.width_px = out.width_px;
  out.intrinsics.height_px = out.height_px;
  ADIT_RETURN_IF_ERROR(optional(m, "min_depth_m", p, out.min_depth_m, asDouble));
  ADIT_RETURN_IF_ERROR(optional(m, "max_depth_m", p, out.max_depth_m, asDouble));
  // Encoding: "f32" (default) or "u16"; a depth_scale without an encoding means u16.
  std::string encoding = m.contains("depth_scale") ? "u16" : "f32";
  ADIT_RETURN_IF_ERROR(optional(m, "depth_encoding", p, encoding, asString));
  ADIT_RETURN_IF_ERROR(optional(m, "depth_scale", p, out.raw_per_m, asDouble));
  const auto d = m.find("depth");
  if (d == m.end()) return Status::invalidArgument(p + "depth", "is required (base64)");
  auto text = asString(*d, p + "depth");
  if (!text) return text.status();
  auto bytes = base64Decode(*text, p + "depth");
  if (!bytes) return bytes.status();
  const std::size_t pixels =
      out.width_px > 0 && out.height_px > 0
          ? static_cast<std::size_t>(out.width_px) * static_cast<std::size_t>(out.height_px)
          : 0;
  if (encoding == "f32") {
    if (bytes->size() != pixels * 4) {
      return Status::invalidArgument(p + "depth", "must hold width*height float32 values (" +
                                                      std::to_string(pixels * 4) + " bytes), got " +
                                                      std::to_string(bytes->size()));
    }
    out.depth_m.resize(pixels);
    std::memcpy(out.depth_m.data(), bytes->data(), bytes->size());
  } else if (encoding == "u16") {
    if (bytes->size() != pixels * 2) {
      return Status::invalidArgument(p + "depth", "must hold width*height uint16 values (" +
                                                      std::to_string(pixels * 2) + " bytes), got " +
                                                      std::to_string(bytes->size()));
    }
    out.depth_raw.resize(pixels);
    std::memcpy(out.depth_raw.data(), bytes->data(), bytes->size());
  } else {
    return Status::invalidArgument(p + "depth_encoding", "must be \"f32\" or \"u16\"");
  }
  return Status::ok();
}

Status parseMeasurement(const Json& m, const std::string& p, api::Measurement& out) {
  ADIT_RETURN_IF_ERROR(requireObject(m, p.substr(0, p.size() - 1)));
  std::string kind = "points";
  ADIT_RETURN_IF_ERROR(optional(m, "kind", p, kind, asString));
  if (kind == "points") {
    out.kind = api::Measurement::Kind::kPoints;
  } else if (kind == "depth") {
    out.kind = api::Measurement::Kind::kDepth;
  } else {
    return Status::invalidArgument(p + "kind", "must be \"points\" or \"depth\"");
  }
  ADIT_RETURN_IF_ERROR(optional(m, "view_id", p, out.view_id, asUint64));
  if (m.contains("view_id") && m["view_id"].is_number() &&
      m["view_id"].get<double>() > static_cast<double>(std::numeric_limits<api::ViewId>::max())) {
    return Status::invalidArgument(p + "view_id", "out of range");
  }
  ADIT_RETURN_IF_ERROR(optional(m, "stamp_ns", p, out.stamp_ns, asInt64));
  const auto t = m.find("T_W_S");
  if (t == m.end()) return Status::invalidArgument(p + "T_W_S", "is required (16 numbers)");
  double T[16];
  ADIT_RETURN_IF_ERROR(doubles(*t, p + "T_W_S", 16, T));
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) out.T_W_S(r, c) = T[r * 4 + c];
  }
  if (auto c = m.find("covariance"); c != m.end() && !c->is_null()) {
    double C[36];
    ADIT_RETURN_IF_ERROR(doubles(*c, p + "covariance", 36, C));
    api::Matrix6d cov;
    for (int r = 0; r < 6; ++r) {
      for (int k = 0; k < 6; ++k) cov(r, k) = C[r * 6 + k];
    }
    out.covariance = cov;
  }
  if (out.kind == api::Measurement::Kind::kPoints) return parsePoints(m, p, out.points);
  return parseDepth(m, p, out.depth);
}

}  // namespace

StatusOr<Json> parseJsonBody(const std::string& body) {
  Json j = Json::parse(body, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded()) return Status::invalidArgument("body", "not valid JSON");
  return j;
}

StatusOr<api::CreateMapRequest> createMapFromJson(const Json& body) {
  ADIT_RETURN_IF_ERROR(requireObject(body, "body"));
  api::CreateMapRequest r;
  const auto name = body.find("name");
  if (name == body.end()) return Status::invalidArgument("name", "is required");
  auto s = asString(*name, "name");
  if (!s) return s.status();
  r.name = *s;
  auto& c = r.config;
  ADIT_RETURN_IF_ERROR(optional(body, "voxel_size_m", "", c.voxel_size_m, asDouble));
  ADIT_RETURN_IF_ERROR(optional(body, "truncation_m", "", c.truncation_m, asDouble));
  ADIT_RETURN_IF_ERROR(optional(body, "max_weight", "", c.max_weight, asDouble));
  ADIT_RETURN_IF_ERROR(optional(body, "track_moments", "", c.track_moments, asBool));
  ADIT_RETURN_IF_ERROR(optional(body, "space_carving", "", c.space_carving, asBool));
  ADIT_RETURN_IF_ERROR(
      optional(body, "lateral_kernel_voxels", "", c.lateral_kernel_voxels, asDouble));
  ADIT_RETURN_IF_ERROR(optional(body, "mesh_min_weight", "", c.mesh_min_weight, asDouble));
  ADIT_RETURN_IF_ERROR(optional(body, "mesh_max_sigma_m", "", c.mesh_max_sigma_m, asDouble));
  ADIT_RETURN_IF_ERROR(optional(body, "per_run_meshes", "", c.per_run_meshes, asBool));
  if (auto w = body.find("weights"); w != body.end() && !w->is_null()) {
    ADIT_RETURN_IF_ERROR(parseWeights(*w, c.weights));
  }
  return r;
}

StatusOr<api::CreateRunRequest> createRunFromJson(const std::string& map, const Json& body) {
  ADIT_RETURN_IF_ERROR(requireObject(body, "body"));
  api::CreateRunRequest r;
  r.map = map;
  const auto name = body.find("name");
  if (name == body.end()) return Status::invalidArgument("name", "is required");
  auto s = asString(*name, "name");
  if (!s) return s.status();
  r.name = *s;
  if (auto src = body.find("source"); src != body.end() && !src->is_null()) {
    if (src->is_object()) {
      // {"kind": "simulator", "scene": "edgar", ...}: a server-side source with its settings.
      static const char* kKeys[] = {"kind",
                                    "scene",
                                    "motion",
                                    "speed_m_per_s",
                                    "frame_rate_hz",
                                    "width_px",
                                    "height_px",
                                    "seed",
                                    "data_dir",
                                    "dataset",
                                    "sensors",
                                    "max_frames",
                                    "real_time",
                                    "max_disparity_px",
                                    "max_depth_m",
                                    "cameras",
                                    "calibration",
                                    "trigger",
                                    "pairing_tolerance_ms"};
      for (const auto& [key, value] : src->items()) {
        if (std::find_if(std::begin(kKeys), std::end(kKeys),
                         [&](const char* k) { return key == k; }) == std::end(kKeys))
          return Status::invalidArgument("source." + key, "unknown source setting");
      }
      const auto kind_it = src->find("kind");
      if (kind_it == src->end()) return Status::invalidArgument("source.kind", "is required");
      auto k = asString(*kind_it, "source.kind");
      if (!k) return k.status();
      auto kind = api::parseSourceKind(*k, "source.kind");
      if (!kind) return kind.status();
      r.source = *kind;
      api::SourceConfig& c = r.source_config;
      const std::string p = "source.";
      ADIT_RETURN_IF_ERROR(optional(*src, "scene", p, c.scene, asString));
      ADIT_RETURN_IF_ERROR(optional(*src, "motion", p, c.motion, asString));
      ADIT_RETURN_IF_ERROR(optional(*src, "speed_m_per_s", p, c.speed_m_per_s, asDouble));
      ADIT_RETURN_IF_ERROR(optional(*src, "frame_rate_hz", p, c.frame_rate_hz, asDouble));
      ADIT_RETURN_IF_ERROR(optional(*src, "width_px", p, c.width_px, asInt));
      ADIT_RETURN_IF_ERROR(optional(*src, "height_px", p, c.height_px, asInt));
      ADIT_RETURN_IF_ERROR(optional(*src, "seed", p, c.seed, asUint64));
      ADIT_RETURN_IF_ERROR(optional(*src, "data_dir", p, c.data_dir, asString));
      ADIT_RETURN_IF_ERROR(optional(*src, "dataset", p, c.dataset, asString));
      ADIT_RETURN_IF_ERROR(optional(*src, "max_frames", p, c.max_frames, asInt64));
      ADIT_RETURN_IF_ERROR(optional(*src, "real_time", p, c.real_time, asBool));
      ADIT_RETURN_IF_ERROR(optional(*src, "max_disparity_px", p, c.max_disparity_px, asInt));
      ADIT_RETURN_IF_ERROR(optional(*src, "max_depth_m", p, c.max_depth_m, asDouble));
      ADIT_RETURN_IF_ERROR(optional(*src, "calibration", p, c.calibration, asString));
      ADIT_RETURN_IF_ERROR(optional(*src, "trigger", p, c.trigger, asString));
      ADIT_RETURN_IF_ERROR(
          optional(*src, "pairing_tolerance_ms", p, c.pairing_tolerance_ms, asDouble));
      if (auto cams = src->find("cameras"); cams != src->end() && !cams->is_null()) {
        if (!cams->is_array())
          return typeError("source.cameras", "an array of {\"left\", \"right\"} objects");
        for (std::size_t i = 0; i < cams->size(); ++i) {
          const std::string f = "source.cameras[" + std::to_string(i) + "]";
          const Json& cam = (*cams)[i];
          ADIT_RETURN_IF_ERROR(requireObject(cam, f));
          for (const auto& [key, value] : cam.items()) {
            if (key != "left" && key != "right" && key != "left_name" && key != "right_name")
              return Status::invalidArgument(f + "." + key, "unknown camera setting");
          }
          api::AravisRigCameras rc;
          const std::string fp = f + ".";
          ADIT_RETURN_IF_ERROR(optional(cam, "left", fp, rc.left, asString));
          ADIT_RETURN_IF_ERROR(optional(cam, "right", fp, rc.right, asString));
          ADIT_RETURN_IF_ERROR(optional(cam, "left_name", fp, rc.left_name, asString));
          ADIT_RETURN_IF_ERROR(optional(cam, "right_name", fp, rc.right_name, asString));
          c.cameras.push_back(std::move(rc));
        }
      }
      if (auto sn = src->find("sensors"); sn != src->end() && !sn->is_null()) {
        if (!sn->is_array()) return typeError("source.sensors", "an array of strings");
        for (std::size_t i = 0; i < sn->size(); ++i) {
          auto name = asString((*sn)[i], "source.sensors[" + std::to_string(i) + "]");
          if (!name) return name.status();
          c.sensors.push_back(*name);
        }
      }
    } else {
      auto k = asString(*src, "source");
      if (!k) return k.status();
      auto kind = api::parseSourceKind(*k, "source");
      if (!kind) return kind.status();
      r.source = *kind;
    }
  }
  ADIT_RETURN_IF_ERROR(optional(body, "source_uri", "", r.source_uri, asString));
  if (r.source == api::SourceKind::kReplay && r.source_config.dataset.empty())
    r.source_config.dataset = r.source_uri;  // {"source": "replay", "source_uri": DIR}
  return r;
}

StatusOr<api::IngestRequest> ingestFromJson(const std::string& map, const std::string& run,
                                            const Json& body) {
  ADIT_RETURN_IF_ERROR(requireObject(body, "body"));
  api::IngestRequest r;
  r.map = map;
  r.run = run;
  const auto ms = body.find("measurements");
  if (ms == body.end()) return Status::invalidArgument("measurements", "is required");
  if (!ms->is_array()) return typeError("measurements", "an array");
  r.measurements.resize(ms->size());
  for (std::size_t i = 0; i < ms->size(); ++i) {
    ADIT_RETURN_IF_ERROR(
        parseMeasurement((*ms)[i], "measurements[" + std::to_string(i) + "].", r.measurements[i]));
  }
  return r;
}

namespace {
Json matrixJson(const Eigen::Matrix4d& T) {
  Json a = Json::array();
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) a.push_back(T(r, c));
  }
  return a;
}
Json matrixJson(const api::Matrix6d& C) {
  Json a = Json::array();
  for (int r = 0; r < 6; ++r) {
    for (int c = 0; c < 6; ++c) a.push_back(C(r, c));
  }
  return a;
}
template <class T>
Json opt(const std::optional<T>& v) {
  return v ? Json(*v) : Json(nullptr);
}
Json blockJson(const api::BlockIndex& b) { return Json::array({b.x, b.y, b.z}); }
}  // namespace

Json toJson(const api::MapConfig& c) {
  const auto& w = c.weights;
  return {{"voxel_size_m", c.voxel_size_m},
          {"truncation_m", c.truncation_m},
          {"max_weight", c.max_weight},
          {"track_moments", c.track_moments},
          {"space_carving", c.space_carving},
          {"lateral_kernel_voxels", c.lateral_kernel_voxels},
          {"mesh_min_weight", c.mesh_min_weight},
          {"mesh_max_sigma_m", c.mesh_max_sigma_m},
          {"per_run_meshes", c.per_run_meshes},
          {"weights",
           {{"kind", w.kind == api::WeightOptions::Kind::kStereo ? "stereo" : "constant"},
            {"constant_weight", w.constant_weight},
            {"sigma_disparity_px", w.sigma_disparity_px},
            {"focal_px", w.focal_px},
            {"baseline_m", w.baseline_m},
            {"sigma_ref_m", w.sigma_ref_m},
            {"drop_off", w.drop_off},
            {"drop_off_start_m", w.drop_off_start_m}}}};
}

Json toJson(const api::MapInfo& m) {
  Json j = toJson(m.config);
  j["name"] = m.name;
  j["created_ns"] = m.created_ns;
  j["runs"] = m.runs;
  j["acked_seq"] = m.acked_seq;
  j["fused_seq"] = m.fused_seq;
  j["meshed_seq"] = m.meshed_seq;
  j["acked_measurements"] = m.acked_measurements;
  j["fused_measurements"] = m.fused_measurements;
  j["queue_depth"] = m.queue_depth;
  j["mesh_version"] = m.mesh_version;
  j["mesh_blocks"] = m.mesh_blocks;
  j["voxel_count"] = m.voxel_count;
  j["block_count"] = m.block_count;
  j["memory_bytes"] = m.memory_bytes;
  j["wal_bytes"] = m.wal_bytes;
  j["snapshot_count"] = m.snapshot_count;
  j["last_snapshot_seq"] = opt(m.last_snapshot_seq);
  j["fusion_errors"] = m.fusion_errors;
  j["last_fusion_error"] = m.last_fusion_error;
  return j;
}

Json toJson(const api::SourceProgress& p) {
  return {{"state", api::sourceStateName(p.state)},
          {"frames_total", p.frames_total},
          {"frames_processed", p.frames_processed},
          {"frames_tracked", p.frames_tracked},
          {"frames_lost", p.frames_lost},
          {"seconds", p.seconds},
          {"frames_per_s", p.frames_per_s},
          {"error", p.error},
          {"resumes", p.resumes}};
}

Json toJson(const api::RunInfo& r) {
  Json j = {{"map", r.map},
            {"name", r.name},
            {"source", api::sourceKindName(r.source)},
            {"source_uri", r.source_uri},
            {"created_ns", r.created_ns},
            {"acked_batches", r.acked_batches},
            {"acked_measurements", r.acked_measurements},
            {"acked_seq", r.acked_seq},
            {"fused_batches", r.fused_batches},
            {"fused_measurements", r.fused_measurements},
            {"fused_seq", r.fused_seq}};
  if (r.source != api::SourceKind::kPushed) {
    const api::SourceConfig& c = r.source_config;
    Json cfg = {{"kind", api::sourceKindName(r.source)},
                {"max_frames", c.max_frames},
                {"real_time", c.real_time},
                {"max_disparity_px", c.max_disparity_px},
                {"max_depth_m", c.max_depth_m}};
    if (r.source == api::SourceKind::kSimulator) {
      cfg["scene"] = c.scene;
      cfg["motion"] = c.motion;
      cfg["speed_m_per_s"] = c.speed_m_per_s;
      cfg["frame_rate_hz"] = c.frame_rate_hz;
      cfg["width_px"] = c.width_px;
      cfg["height_px"] = c.height_px;
      cfg["seed"] = c.seed;
      cfg["data_dir"] = c.data_dir;
    } else if (r.source == api::SourceKind::kAravis) {
      Json cams = Json::array();
      for (const auto& cam : c.cameras)
        cams.push_back({{"left", cam.left},
                        {"right", cam.right},
                        {"left_name", cam.left_name},
                        {"right_name", cam.right_name}});
      cfg["cameras"] = std::move(cams);
      cfg["calibration"] = c.calibration;
      cfg["sensors"] = c.sensors;
      cfg["trigger"] = c.trigger;
      cfg["frame_rate_hz"] = c.frame_rate_hz;
      cfg["pairing_tolerance_ms"] = c.pairing_tolerance_ms;
    } else {
      cfg["dataset"] = c.dataset;
      cfg["sensors"] = c.sensors;
    }
    j["source_config"] = std::move(cfg);
    j["progress"] = toJson(r.progress);
  }
  return j;
}

Json toJson(const api::TrajectoryResponse& t) {
  Json poses = Json::array();
  for (const auto& p : t.poses) {
    poses.push_back({{"seq", p.seq},
                     {"index", p.index},
                     {"stamp_ns", p.stamp_ns},
                     {"view_id", p.view_id},
                     {"T_W_S", matrixJson(p.T_W_S)},
                     {"covariance", p.covariance ? matrixJson(*p.covariance) : Json(nullptr)}});
    if (p.tracking) {
      poses.back()["tracking"] = {{"reference", p.tracking->reference},
                                  {"reference_switched", p.tracking->reference_switched},
                                  {"inlier_ratio", p.tracking->inlier_ratio},
                                  {"position_error_m", opt(p.tracking->position_error_m)}};
    }
  }
  return {{"map", t.map}, {"run", t.run}, {"poses", std::move(poses)}};
}

Json toJson(const api::DriftResponse& d) {
  Json points = Json::array();
  for (const auto& p : d.points)
    points.push_back({{"stamp_ns", p.stamp_ns},
                      {"distance_m", p.distance_m},
                      {"sigma_position_m", p.sigma_position_m},
                      {"error_m", opt(p.error_m)}});
  return {{"map", d.map},
          {"run", d.run},
          {"measurements", d.measurements},
          {"distance_travelled_m", d.distance_travelled_m},
          {"duration_ns", d.duration_ns},
          {"sigma_position_m", opt(d.sigma_position_m)},
          {"sigma_heading_rad", opt(d.sigma_heading_rad)},
          {"max_sigma_position_m", opt(d.max_sigma_position_m)},
          {"sigma_position_percent", opt(d.sigma_position_percent)},
          {"reference_switches", opt(d.reference_switches)},
          {"mean_inlier_ratio", opt(d.mean_inlier_ratio)},
          {"last_inlier_ratio", opt(d.last_inlier_ratio)},
          {"measured_error_m", opt(d.measured_error_m)},
          {"measured_error_percent", opt(d.measured_error_percent)},
          {"points", points},
          {"progress", toJson(d.progress)}};
}

Json toJson(const api::ViewsAtResponse& v) {
  Json views = Json::array();
  for (const auto& w : v.views) {
    views.push_back({{"view_id", w.view_id},
                     {"run", w.run},
                     {"stamp_ns", w.stamp_ns},
                     {"T_W_S", matrixJson(w.T_W_S)},
                     {"covariance", matrixJson(w.covariance)}});
  }
  return {{"voxel", Json::array({v.voxel.x(), v.voxel.y(), v.voxel.z()})},
          {"views", std::move(views)}};
}

Json toJson(const api::SnapshotInfo& s) {
  return {{"map", s.map},
          {"seq", s.seq},
          {"created_ns", s.created_ns},
          {"directory", s.directory},
          {"bytes", s.bytes},
          {"seconds", s.seconds}};
}

namespace {
Json statsJson(const mapping::DistanceStatistics& s) {
  Json within = Json::array();
  for (const auto& t : s.within) {
    within.push_back({{"threshold_m", t.threshold_m}, {"count", t.count}, {"share", t.share}});
  }
  return {{"matched_count", s.matched_count},
          {"unmatched_count", s.unmatched_count},
          {"invalid_count", s.invalid_count},
          {"mean_signed_m", s.mean_signed_m},
          {"mean_abs_m", s.mean_abs_m},
          {"rms_m", s.rms_m},
          {"std_m", s.std_m},
          {"min_signed_m", s.min_signed_m},
          {"max_signed_m", s.max_signed_m},
          {"max_abs_m", s.max_abs_m},
          {"p50_abs_m", s.p50_abs_m},
          {"p90_abs_m", s.p90_abs_m},
          {"p95_abs_m", s.p95_abs_m},
          {"p99_abs_m", s.p99_abs_m},
          {"within", std::move(within)}};
}
}  // namespace

Json toJson(const api::CompareResponse& c) {
  return {{"mesh_version", c.mesh_version},
          {"map_triangles", c.map_triangles},
          {"reference_triangles", c.reference_triangles},
          {"map_to_reference", statsJson(c.distance.a_to_b)},
          {"reference_to_map", statsJson(c.distance.b_to_a)},
          {"mean_abs_m", c.distance.mean_abs_m},
          {"hausdorff_m", c.distance.hausdorff_m},
          {"complete", c.distance.complete}};
}

std::string meshDeltaJsonText(const api::MeshResponse& m) {
  // Written by hand rather than through Json::dump: the block data is base64 (nothing to
  // escape) and makes up nearly all of the body, and clients poll deltas several times per
  // fused frame, so a serialiser that escapes character by character costs more than fusion.
  Json removed = Json::array();
  for (const auto& b : m.removed) removed.push_back(blockJson(b));
  const Json head = {{"version", m.version},
                     {"format", m.quantised ? "qmesh" : mapping::meshFormatName(m.format)},
                     {"mime_type", m.mime_type},
                     {"delta", true},
                     {"reset", m.reset},
                     {"vertex_count", m.vertex_count},
                     {"triangle_count", m.triangle_count},
                     {"removed", std::move(removed)}};
  std::string out = head.dump();
  std::size_t data_bytes = 0;
  for (const auto& b : m.changed) data_bytes += (b.bytes.size() + 2) / 3 * 4 + 128;
  out.reserve(out.size() + data_bytes + 16);
  out.pop_back();  // the closing brace; "changed" goes last
  out += ",\"changed\":[";
  bool first = true;
  for (const auto& b : m.changed) {
    if (!first) out += ',';
    first = false;
    out += "{\"block\":";
    out += blockJson(b.block).dump();
    out += ",\"version\":" + std::to_string(b.version);
    out += ",\"vertex_count\":" + std::to_string(b.vertex_count);
    out += ",\"triangle_count\":" + std::to_string(b.triangle_count);
    out += ",\"data\":\"";
    base64Append(out, b.bytes);
    out += "\"}";
  }
  out += "]}";
  return out;
}

std::string restFieldName(const std::string& f) {
  // Map fields are flat in the REST body; measurement fields too (kind selects the payload).
  static const std::vector<std::pair<std::regex, std::string>> kRules = {
      {std::regex(R"(^config\.)"), ""},
      {std::regex(R"(\.points\.)"), "."},
      {std::regex(R"(\.depth\.(depth_m|depth_raw)$)"), ".depth"},
      {std::regex(R"(\.depth\.width_px$)"), ".width"},
      {std::regex(R"(\.depth\.height_px$)"), ".height"},
      {std::regex(R"(\.depth\.raw_per_m$)"), ".depth_scale"},
      {std::regex(R"(\.depth\.intrinsics$)"), ".fx"},
      {std::regex(R"(\.depth\.)"), "."},
  };
  std::string out = f;
  for (const auto& [re, rep] : kRules) {
    std::string next = std::regex_replace(out, re, rep);
    if (next != out) {
      out = std::move(next);
      if (rep != "." && rep != "") break;
    }
  }
  return out;
}

Json errorJson(const Status& s) {
  Json e = {{"code", grpcStatusName(s.code())}, {"message", s.message()}};
  e["field"] = s.field().empty() ? Json(nullptr) : Json(restFieldName(s.field()));
  return {{"error", std::move(e)}};
}

namespace {
constexpr char kB64[] = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
}

void base64Append(std::string& out, std::string_view in) {
  const std::size_t start = out.size();
  out.resize(start + (in.size() + 2) / 3 * 4);
  char* o = out.data() + start;
  const auto byte = [&](std::size_t k) {
    return static_cast<std::uint32_t>(static_cast<unsigned char>(in[k]));
  };
  std::size_t i = 0;
  for (; i + 2 < in.size(); i += 3) {
    const std::uint32_t n = byte(i) << 16 | byte(i + 1) << 8 | byte(i + 2);
    *o++ = kB64[(n >> 18) & 63];
    *o++ = kB64[(n >> 12) & 63];
    *o++ = kB64[(n >> 6) & 63];
    *o++ = kB64[n & 63];
  }
  if (i < in.size()) {
    std::uint32_t n = byte(i) << 16;
    if (i + 1 < in.size()) n |= byte(i + 1) << 8;
    *o++ = kB64[(n >> 18) & 63];
    *o++ = kB64[(n >> 12) & 63];
    *o++ = i + 1 < in.size() ? kB64[(n >> 6) & 63] : '=';
    *o++ = '=';
  }
}

std::string base64Encode(std::string_view in) {
  std::string out;
  base64Append(out, in);
  return out;
}

StatusOr<std::string> base64Decode(std::string_view in, const std::string& field) {
  static const auto kTable = [] {
    std::array<int, 256> t{};
    t.fill(-1);
    for (int i = 0; i < 64; ++i) t[static_cast<unsigned char>(kB64[i])] = i;
    t['-'] = 62;  // URL-safe alphabet too
    t['_'] = 63;
    return t;
  }();
  std::string out;
  out.reserve(in.size() / 4 * 3);
  std::uint32_t acc = 0;
  int bits = 0;
  std::size_t pad = 0;
  for (char ch : in) {
    if (ch == '=') {
      ++pad;
      continue;
    }
    if (ch == '\n' || ch == '\r' || ch == ' ') continue;
    const int v = kTable[static_cast<unsigned char>(ch)];
    if (v < 0 || pad > 0) return Status::invalidArgument(field, "not valid base64");
    acc = (acc << 6) | static_cast<std::uint32_t>(v);
    bits += 6;
    if (bits >= 8) {
      bits -= 8;
      out += static_cast<char>((acc >> bits) & 0xFF);
    }
  }
  if (pad > 2) return Status::invalidArgument(field, "not valid base64");
  return out;
}

}  // namespace adit::server
