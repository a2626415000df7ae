#include "proto_codec.hpp"

#include <cstring>
#include <regex>

namespace adit::server {

namespace v1 = adit::v1;

namespace {

Status fixedLength(int got, int want, const std::string& field) {
  if (got != want) {
    return Status::invalidArgument(
        field, "must have " + std::to_string(want) + " values, got " + std::to_string(got));
  }
  return Status::ok();
}

Status measurementFromProto(const v1::Measurement& m, const std::string& p, api::Measurement& out) {
  out.view_id = m.view_id();
  out.stamp_ns = m.stamp_ns();
  if (Status s = fixedLength(m.t_w_s_size(), 16, p + "T_W_S"); !s) return s;
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) out.T_W_S(r, c) = m.t_w_s(r * 4 + c);
  }
  if (m.covariance_size() > 0) {
    if (Status s = fixedLength(m.covariance_size(), 36, p + "covariance"); !s) return s;
    api::Matrix6d C;
    for (int r = 0; r < 6; ++r) {
      for (int c = 0; c < 6; ++c) C(r, c) = m.covariance(r * 6 + c);
    }
    out.covariance = C;
  }
  switch (m.kind_case()) {
    case v1::Measurement::kPoints: {
      out.kind = api::Measurement::Kind::kPoints;
      const auto& pts = m.points();
      if (pts.points_s_size() % 3 != 0) {
        return Status::invalidArgument(p + "points.points_S",
                                       "must hold x y z triples (a multiple of 3 values)");
      }
      out.points.points_S.resize(static_cast<std::size_t>(pts.points_s_size() / 3));
      for (std::size_t i = 0; i < out.points.points_S.size(); ++i) {
        const int k = static_cast<int>(3 * i);
        out.points.points_S[i] = {pts.points_s(k), pts.points_s(k + 1), pts.points_s(k + 2)};
      }
      if (pts.origin_s_size() > 0) {
        if (Status s = fixedLength(pts.origin_s_size(), 3, p + "points.origin_S"); !s) return s;
        out.points.origin_S = {pts.origin_s(0), pts.origin_s(1), pts.origin_s(2)};
      }
      out.points.sigma_m.assign(pts.sigma_m().begin(), pts.sigma_m().end());
      return Status::ok();
    }
    case v1::Measurement::kDepth: {
      out.kind = api::Measurement::Kind::kDepth;
      const auto& d = m.depth();
      auto& o = out.depth;
      o.width_px = d.width();
      o.height_px = d.height();
      o.intrinsics = {d.width(), d.height(), d.fx(), d.fy(), d.cx(), d.cy()};
      if (d.depth_scale() != 0) o.raw_per_m = d.depth_scale();
      if (d.min_depth_m() != 0 || d.max_depth_m() != 0) {
        o.min_depth_m = d.min_depth_m();
        o.max_depth_m = d.max_depth_m();
      }
      const std::size_t pixels =
          d.width() > 0 && d.height() > 0
              ? static_cast<std::size_t>(d.width()) * static_cast<std::size_t>(d.height())
              : 0;
      if (d.depth_case() == v1::DepthMeasurement::kDepthF32) {
        if (d.depth_f32().size() != pixels * 4) {
          return Status::invalidArgument(p + "depth.depth_f32",
                                         "must hold width*height float32 values");
        }
        o.depth_m.resize(pixels);
        std::memcpy(o.depth_m.data(), d.depth_f32().data(), pixels * 4);
      } else if (d.depth_case() == v1::DepthMeasurement::kDepthU16) {
        if (d.depth_u16().size() != pixels * 2) {
          return Status::invalidArgument(p + "depth.depth_u16",
                                         "must hold width*height uint16 values");
        }
        o.depth_raw.resize(pixels);
        std::memcpy(o.depth_raw.data(), d.depth_u16().data(), pixels * 2);
      } else {
        return Status::invalidArgument(p + "depth.depth_f32",
                                       "one of depth_f32 and depth_u16 is required");
      }
      return Status::ok();
    }
    case v1::Measurement::KIND_NOT_SET:
      break;
  }
  return Status::invalidArgument(p + "points", "one of points and depth is required");
}

void matrixToProto(const Eigen::Matrix4d& T, google::protobuf::RepeatedField<double>* out) {
  out->Reserve(16);
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) out->Add(T(r, c));
  }
}
void matrixToProto(const api::Matrix6d& C, google::protobuf::RepeatedField<double>* out) {
  out->Reserve(36);
  for (int r = 0; r < 6; ++r) {
    for (int c = 0; c < 6; ++c) out->Add(C(r, c));
  }
}

}  // namespace

std::string protoFieldName(const std::string& f) {
  static const std::vector<std::pair<std::regex, std::string>> kRules = {
      {std::regex(R"(\.depth\.depth_m$)"), ".depth.depth_f32"},
      {std::regex(R"(\.depth\.depth_raw$)"), ".depth.depth_u16"},
      {std::regex(R"(\.depth\.width_px$)"), ".depth.width"},
      {std::regex(R"(\.depth\.height_px$)"), ".depth.height"},
      {std::regex(R"(\.depth\.raw_per_m$)"), ".depth.depth_scale"},
      {std::regex(R"(\.depth\.intrinsics$)"), ".depth.fx"},
  };
  for (const auto& [re, rep] : kRules) {
    if (std::regex_search(f, re)) return std::regex_replace(f, re, rep);
  }
  return f;
}

StatusOr<api::IngestRequest> ingestFromProto(const v1::IngestRequest& msg) {
  api::IngestRequest r;
  r.map = msg.map();
  r.run = msg.run();
  r.measurements.resize(static_cast<std::size_t>(msg.measurements_size()));
  for (int i = 0; i < msg.measurements_size(); ++i) {
    Status s = measurementFromProto(msg.measurements(i), "measurements[" + std::to_string(i) + "].",
                                    r.measurements[static_cast<std::size_t>(i)]);
    if (!s) return s;
  }
  return r;
}

StatusOr<api::CreateMapRequest> createMapFromProto(const v1::CreateMapRequest& msg) {
  api::CreateMapRequest r;
  r.name = msg.name();
  auto& c = r.config;
  const auto& m = msg.config();
  if (m.has_voxel_size_m()) c.voxel_size_m = m.voxel_size_m();
  if (m.has_truncation_m()) c.truncation_m = m.truncation_m();
  if (m.has_max_weight()) c.max_weight = m.max_weight();
  if (m.has_track_moments()) c.track_moments = m.track_moments();
  if (m.has_space_carving()) c.space_carving = m.space_carving();
  if (m.has_lateral_kernel_voxels()) c.lateral_kernel_voxels = m.lateral_kernel_voxels();
  if (m.has_mesh_min_weight()) c.mesh_min_weight = m.mesh_min_weight();
  if (m.has_mesh_max_sigma_m()) c.mesh_max_sigma_m = m.mesh_max_sigma_m();
  if (m.has_per_run_meshes()) c.per_run_meshes = m.per_run_meshes();
  if (m.has_weights()) {
    const auto& w = m.weights();
    auto& o = c.weights;
    switch (w.kind()) {
      case v1::WeightOptions::KIND_CONSTANT:
        o.kind = api::WeightOptions::Kind::kConstant;
        break;
      case v1::WeightOptions::KIND_STEREO:
        o.kind = api::WeightOptions::Kind::kStereo;
        break;
      default:
        return Status::invalidArgument("config.weights.kind", "unknown weight kind");
    }
    if (w.has_constant_weight()) o.constant_weight = w.constant_weight();
    if (w.has_sigma_disparity_px()) o.sigma_disparity_px = w.sigma_disparity_px();
    if (w.has_focal_px()) o.focal_px = w.focal_px();
    if (w.has_baseline_m()) o.baseline_m = w.baseline_m();
    if (w.has_sigma_ref_m()) o.sigma_ref_m = w.sigma_ref_m();
    if (w.has_drop_off()) o.drop_off = w.drop_off();
    if (w.has_drop_off_start_m()) o.drop_off_start_m = w.drop_off_start_m();
  }
  return r;
}

StatusOr<api::CreateRunRequest> createRunFromProto(const v1::CreateRunRequest& msg) {
  api::CreateRunRequest r;
  r.map = msg.map();
  r.name = msg.name();
  if (!msg.source().empty()) {
    auto k = api::parseSourceKind(msg.source(), "source");
    if (!k) return k.status();
    r.source = *k;
  }
  if (msg.has_source_config()) {
    const v1::SourceConfig& c = msg.source_config();
    auto k = api::parseSourceKind(c.kind(), "source.kind");
    if (!k) return k.status();
    r.source = *k;
    api::SourceConfig& o = r.source_config;
    if (c.has_scene()) o.scene = c.scene();
    if (c.has_motion()) o.motion = c.motion();
    if (c.has_speed_m_per_s()) o.speed_m_per_s = c.speed_m_per_s();
    if (c.has_frame_rate_hz()) o.frame_rate_hz = c.frame_rate_hz();
    if (c.has_width_px()) o.width_px = c.width_px();
    if (c.has_height_px()) o.height_px = c.height_px();
    if (c.has_seed()) o.seed = c.seed();
    if (c.has_data_dir()) o.data_dir = c.data_dir();
    if (c.has_dataset()) o.dataset = c.dataset();
    for (const auto& n : c.sensors()) o.sensors.push_back(n);
    if (c.has_max_frames()) o.max_frames = c.max_frames();
    if (c.has_real_time()) o.real_time = c.real_time();
    if (c.has_max_disparity_px()) o.max_disparity_px = c.max_disparity_px();
    if (c.has_max_depth_m()) o.max_depth_m = c.max_depth_m();
    for (const auto& cam : c.cameras())
      o.cameras.push_back({cam.left(), cam.right(), cam.left_name(), cam.right_name()});
    if (c.has_calibration()) o.calibration = c.calibration();
    if (c.has_trigger()) o.trigger = c.trigger();
    if (c.has_pairing_tolerance_ms()) o.pairing_tolerance_ms = c.pairing_tolerance_ms();
  }
  return r;
}

StatusOr<mapping::MeshFormat> meshFormatFromProto(int format) {
  switch (format) {
    case v1::MESH_FORMAT_PLY:
      return mapping::MeshFormat::kPly;
    case v1::MESH_FORMAT_OBJ:
      return mapping::MeshFormat::kObj;
    case v1::MESH_FORMAT_GLB:
      return mapping::MeshFormat::kGlb;
    default:
      return Status::invalidArgument("format", "unknown mesh format");
  }
}

v1::MeshFormat meshFormatToProto(mapping::MeshFormat format) {
  switch (format) {
    case mapping::MeshFormat::kObj:
      return v1::MESH_FORMAT_OBJ;
    case mapping::MeshFormat::kGlb:
      return v1::MESH_FORMAT_GLB;
    case mapping::MeshFormat::kPly:
      break;
  }
  return v1::MESH_FORMAT_PLY;
}

StatusOr<api::MeshRequest> meshRequestFromProto(const v1::GetMeshRequest& msg) {
  api::MeshRequest r;
  r.map = msg.map();
  if (msg.format() == v1::MESH_FORMAT_QMESH) {
    r.quantised = true;  // deltas only (MeshRequest::validate names "format" otherwise)
  } else {
    auto f = meshFormatFromProto(msg.format());
    if (!f) return f.status();
    r.format = *f;
  }
  if (msg.has_since()) r.since = msg.since();
  if (msg.has_bbox()) {
    const auto& b = msg.bbox();
    r.bbox = api::BoundingBox{{b.min_x(), b.min_y(), b.min_z()}, {b.max_x(), b.max_y(), b.max_z()}};
  }
  return r;
}

StatusOr<api::CompareRequest> compareFromProto(const v1::CompareRequest& msg) {
  api::CompareRequest r;
  r.map = msg.map();
  r.run = msg.run();
  r.reference_ply_path = msg.reference_ply_path();
  if (msg.sampling() == "vertices") {
    r.sampling.kind = mapping::MeshSampling::Kind::kVertices;
  } else if (!msg.sampling().empty() && msg.sampling() != "area") {
    return Status::invalidArgument("sampling", "must be \"area\" or \"vertices\"");
  }
  if (msg.has_samples_per_m2()) r.sampling.samples_per_m2 = msg.samples_per_m2();
  if (msg.has_seed()) r.sampling.seed = msg.seed();
  if (msg.has_max_distance_m()) r.options.max_distance_m = msg.max_distance_m();
  r.options.thresholds_m.assign(msg.thresholds_m().begin(), msg.thresholds_m().end());
  return r;
}

void toProto(const api::MapInfo& in, v1::MapInfo* out) {
  out->set_name(in.name);
  auto* c = out->mutable_config();
  c->set_voxel_size_m(in.config.voxel_size_m);
  c->set_truncation_m(in.config.truncation_m);
  c->set_max_weight(in.config.max_weight);
  c->set_track_moments(in.config.track_moments);
  c->set_space_carving(in.config.space_carving);
  c->set_lateral_kernel_voxels(in.config.lateral_kernel_voxels);
  c->set_mesh_min_weight(in.config.mesh_min_weight);
  c->set_mesh_max_sigma_m(in.config.mesh_max_sigma_m);
  c->set_per_run_meshes(in.config.per_run_meshes);
  const auto& w = in.config.weights;
  auto* pw = c->mutable_weights();
  pw->set_kind(w.kind == api::WeightOptions::Kind::kStereo ? v1::WeightOptions::KIND_STEREO
                                                           : v1::WeightOptions::KIND_CONSTANT);
  pw->set_constant_weight(w.constant_weight);
  pw->set_sigma_disparity_px(w.sigma_disparity_px);
  pw->set_focal_px(w.focal_px);
  pw->set_baseline_m(w.baseline_m);
  pw->set_sigma_ref_m(w.sigma_ref_m);
  pw->set_drop_off(w.drop_off);
  pw->set_drop_off_start_m(w.drop_off_start_m);
  out->set_created_ns(in.created_ns);
  for (const auto& r : in.runs) out->add_runs(r);
  out->set_acked_seq(in.acked_seq);
  out->set_fused_seq(in.fused_seq);
  out->set_acked_measurements(in.acked_measurements);
  out->set_fused_measurements(in.fused_measurements);
  out->set_queue_depth(in.queue_depth);
  out->set_mesh_version(in.mesh_version);
  out->set_mesh_blocks(in.mesh_blocks);
  out->set_voxel_count(in.voxel_count);
  out->set_block_count(in.block_count);
  out->set_memory_bytes(in.memory_bytes);
  out->set_wal_bytes(in.wal_bytes);
  out->set_snapshot_count(in.snapshot_count);
  if (in.last_snapshot_seq) out->set_last_snapshot_seq(*in.last_snapshot_seq);
  out->set_fusion_errors(in.fusion_errors);
  out->set_last_fusion_error(in.last_fusion_error);
}

void toProto(const api::RunInfo& in, v1::RunInfo* out) {
  out->set_map(in.map);
  out->set_name(in.name);
  out->set_source(api::sourceKindName(in.source));
  out->set_created_ns(in.created_ns);
  out->set_acked_batches(in.acked_batches);
  out->set_acked_measurements(in.acked_measurements);
  out->set_acked_seq(in.acked_seq);
  out->set_fused_batches(in.fused_batches);
  out->set_fused_measurements(in.fused_measurements);
  out->set_fused_seq(in.fused_seq);
  out->set_source_uri(in.source_uri);
  if (in.source != api::SourceKind::kPushed) {
    const api::SourceConfig& c = in.source_config;
    auto* o = out->mutable_source_config();
    o->set_kind(api::sourceKindName(in.source));
    o->set_scene(c.scene);
    o->set_motion(c.motion);
    o->set_speed_m_per_s(c.speed_m_per_s);
    o->set_frame_rate_hz(c.frame_rate_hz);
    o->set_width_px(c.width_px);
    o->set_height_px(c.height_px);
    o->set_seed(c.seed);
    o->set_data_dir(c.data_dir);
    o->set_dataset(c.dataset);
    for (const auto& n : c.sensors) o->add_sensors(n);
    o->set_max_frames(c.max_frames);
    o->set_real_time(c.real_time);
    o->set_max_disparity_px(c.max_disparity_px);
    o->set_max_depth_m(c.max_depth_m);
    for (const auto& cam : c.cameras) {
      auto* pc = o->add_cameras();
      pc->set_left(cam.left);
      pc->set_right(cam.right);
      pc->set_left_name(cam.left_name);
      pc->set_right_name(cam.right_name);
    }
    o->set_calibration(c.calibration);
    o->set_trigger(c.trigger);
    o->set_pairing_tolerance_ms(c.pairing_tolerance_ms);
    toProto(in.progress, out->mutable_progress());
  }
}

void toProto(const api::SourceProgress& in, v1::SourceProgress* out) {
  out->set_state(api::sourceStateName(in.state));
  out->set_resumes(in.resumes);
  out->set_frames_total(in.frames_total);
  out->set_frames_processed(in.frames_processed);
  out->set_frames_tracked(in.frames_tracked);
  out->set_frames_lost(in.frames_lost);
  out->set_seconds(in.seconds);
  out->set_frames_per_s(in.frames_per_s);
  out->set_error(in.error);
}

void toProto(const api::BlockIndex& in, v1::BlockIndex* out) {
  out->set_x(in.x);
  out->set_y(in.y);
  out->set_z(in.z);
}

void toProto(const api::MeshBlock& in, v1::MeshBlock* out) {
  toProto(in.block, out->mutable_block());
  out->set_version(in.version);
  out->set_data(in.bytes);
  out->set_vertex_count(in.vertex_count);
  out->set_triangle_count(in.triangle_count);
}

void toProto(const api::MeshResponse& in, v1::MeshResponse* out) {
  out->set_version(in.version);
  out->set_format(in.quantised ? v1::MESH_FORMAT_QMESH : meshFormatToProto(in.format));
  out->set_mime_type(in.mime_type);
  out->set_data(in.bytes);
  out->set_delta(in.delta);
  out->set_reset(in.reset);
  for (const auto& b : in.changed) toProto(b, out->add_changed());
  for (const auto& b : in.removed) toProto(b, out->add_removed());
  out->set_vertex_count(in.vertex_count);
  out->set_triangle_count(in.triangle_count);
}

void toProto(const api::TrajectoryResponse& in, v1::Trajectory* out) {
  out->set_map(in.map);
  out->set_run(in.run);
  for (const auto& p : in.poses) {
    auto* o = out->add_poses();
    o->set_seq(p.seq);
    o->set_index(p.index);
    o->set_stamp_ns(p.stamp_ns);
    o->set_view_id(p.view_id);
    matrixToProto(p.T_W_S, o->mutable_t_w_s());
    if (p.covariance) matrixToProto(*p.covariance, o->mutable_covariance());
    if (p.tracking) {
      auto* t = o->mutable_tracking();
      t->set_reference(p.tracking->reference);
      t->set_reference_switched(p.tracking->reference_switched);
      t->set_inlier_ratio(p.tracking->inlier_ratio);
      if (p.tracking->position_error_m) t->set_position_error_m(*p.tracking->position_error_m);
    }
  }
}

void toProto(const api::DriftResponse& in, v1::DriftReport* out) {
  out->set_map(in.map);
  out->set_run(in.run);
  out->set_measurements(in.measurements);
  out->set_distance_travelled_m(in.distance_travelled_m);
  out->set_duration_ns(in.duration_ns);
  if (in.sigma_position_m) out->set_sigma_position_m(*in.sigma_position_m);
  if (in.sigma_heading_rad) out->set_sigma_heading_rad(*in.sigma_heading_rad);
  if (in.max_sigma_position_m) out->set_max_sigma_position_m(*in.max_sigma_position_m);
  if (in.sigma_position_percent) out->set_sigma_position_percent(*in.sigma_position_percent);
  if (in.reference_switches) out->set_reference_switches(*in.reference_switches);
  if (in.mean_inlier_ratio) out->set_mean_inlier_ratio(*in.mean_inlier_ratio);
  if (in.measured_error_m) out->set_measured_error_m(*in.measured_error_m);
  if (in.measured_error_percent) out->set_measured_error_percent(*in.measured_error_percent);
  if (in.last_inlier_ratio) out->set_last_inlier_ratio(*in.last_inlier_ratio);
  for (const auto& p : in.points) {
    auto* o = out->add_points();
    o->set_stamp_ns(p.stamp_ns);
    o->set_distance_m(p.distance_m);
    o->set_sigma_position_m(p.sigma_position_m);
    if (p.error_m) o->set_error_m(*p.error_m);
  }
  toProto(in.progress, out->mutable_progress());
}

void toProto(const api::ViewsAtResponse& in, v1::ViewsResponse* out) {
  out->add_voxel(in.voxel.x());
  out->add_voxel(in.voxel.y());
  out->add_voxel(in.voxel.z());
  for (const auto& v : in.views) {
    auto* o = out->add_views();
    o->set_view_id(v.view_id);
    o->set_run(v.run);
    o->set_stamp_ns(v.stamp_ns);
    matrixToProto(v.T_W_S, o->mutable_t_w_s());
    matrixToProto(v.covariance, o->mutable_covariance());
  }
}

void toProto(const api::SnapshotInfo& in, v1::SnapshotInfo* out) {
  out->set_map(in.map);
  out->set_seq(in.seq);
  out->set_created_ns(in.created_ns);
  out->set_directory(in.directory);
  out->set_bytes(in.bytes);
  out->set_seconds(in.seconds);
}

namespace {
void statsToProto(const mapping::DistanceStatistics& s, v1::DistanceStatistics* o) {
  o->set_matched_count(s.matched_count);
  o->set_unmatched_count(s.unmatched_count);
  o->set_invalid_count(s.invalid_count);
  o->set_mean_signed_m(s.mean_signed_m);
  o->set_mean_abs_m(s.mean_abs_m);
  o->set_rms_m(s.rms_m);
  o->set_std_m(s.std_m);
  o->set_min_signed_m(s.min_signed_m);
  o->set_max_signed_m(s.max_signed_m);
  o->set_max_abs_m(s.max_abs_m);
  o->set_p50_abs_m(s.p50_abs_m);
  o->set_p90_abs_m(s.p90_abs_m);
  o->set_p95_abs_m(s.p95_abs_m);
  o->set_p99_abs_m(s.p99_abs_m);
  for (const auto& t : s.within) {
    auto* w = o->add_within();
    w->set_threshold_m(t.threshold_m);
    w->set_count(t.count);
    w->set_share(t.share);
  }
}
}  // namespace

void toProto(const api::CompareResponse& in, v1::CompareResponse* out) {
  out->set_mesh_version(in.mesh_version);
  out->set_map_triangles(in.map_triangles);
  out->set_reference_triangles(in.reference_triangles);
  statsToProto(in.distance.a_to_b, out->mutable_map_to_reference());
  statsToProto(in.distance.b_to_a, out->mutable_reference_to_map());
  out->set_mean_abs_m(in.distance.mean_abs_m);
  out->set_hausdorff_m(in.distance.hausdorff_m);
  out->set_complete(in.distance.complete);
}

}  // namespace adit::server
