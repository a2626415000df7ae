// Map accuracy and completion against a ground-truth mesh (002_520b8a1c6b683a35.txt Sect. V-A);
// see map_evaluation.hpp.
#include "adit/tracking/map_evaluation.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <string>

#include "adit/mapping/compare.hpp"

namespace adit::tracking {
namespace {

Status checkPositiveFinite(double v, const char* field) {
  if (!std::isfinite(v) || v <= 0) return Status::invalidArgument(field, "must be positive");
  return Status::ok();
}

mapping::TriangleMesh transformedMesh(const mapping::TriangleMesh& mesh,
                                      const Eigen::Isometry3d& T) {
  mapping::TriangleMesh out;
  out.triangles = mesh.triangles;
  out.vertices_W.reserve(mesh.vertices_W.size());
  for (const Eigen::Vector3f& v : mesh.vertices_W)
    out.vertices_W.push_back((T * v.cast<double>()).cast<float>());
  return out;
}

Status prefixed(const Status& s, const std::string& prefix) {
  return Status(s.code(), s.message(), s.field().empty() ? prefix : prefix + "." + s.field());
}

std::vector<Eigen::Vector3f> toFloat(const std::vector<Eigen::Vector3d>& points) {
  std::vector<Eigen::Vector3f> out;
  out.reserve(points.size());
  for (const Eigen::Vector3d& p : points) out.push_back(p.cast<float>());
  return out;
}

}  // namespace

Status MapEvaluationConfig::validate() const {
  if (Status s = checkPositiveFinite(ground_truth_samples_per_m2, "ground_truth_samples_per_m2");
      !s)
    return s;
  if (Status s = checkPositiveFinite(fused_samples_per_m2, "fused_samples_per_m2"); !s) return s;
  if (Status s = checkPositiveFinite(completion_threshold_m, "completion_threshold_m"); !s)
    return s;
  if (Status s = checkPositiveFinite(outlier_distance_m, "outlier_distance_m"); !s) return s;
  if (!std::isfinite(min_depth_m) || min_depth_m < 0)
    return Status::invalidArgument("min_depth_m", "must be finite and >= 0");
  if (!std::isfinite(max_depth_m) || max_depth_m <= min_depth_m)
    return Status::invalidArgument("max_depth_m", "must be finite and > min_depth_m");
  if (!std::isfinite(occlusion_tolerance_m) || occlusion_tolerance_m < 0)
    return Status::invalidArgument("occlusion_tolerance_m", "must be finite and >= 0");
  if (max_rays_per_sample < 1)
    return Status::invalidArgument("max_rays_per_sample", "must be at least 1");
  if (Status s = registration.validate(); !s) return prefixed(s, "registration");
  return Status::ok();
}

mapping::TriangleMesh sceneMesh(const sim::SceneDescription& scene) {
  mapping::TriangleMesh out;
  for (const sim::TriangleMesh& mesh : scene.meshes) {
    const auto base = static_cast<std::uint32_t>(out.vertices_W.size());
    out.vertices_W.insert(out.vertices_W.end(), mesh.vertices_W.begin(), mesh.vertices_W.end());
    for (const Eigen::Vector3i& t : mesh.triangles)
      out.triangles.push_back({base + static_cast<std::uint32_t>(t.x()),
                               base + static_cast<std::uint32_t>(t.y()),
                               base + static_cast<std::uint32_t>(t.z())});
  }
  return out;
}

mapping::TriangleMesh cropMesh(const mapping::TriangleMesh& mesh, const Eigen::AlignedBox3d& box) {
  mapping::TriangleMesh out;
  if (box.isEmpty()) return out;
  constexpr std::uint32_t kUnset = std::numeric_limits<std::uint32_t>::max();
  std::vector<std::uint32_t> remap(mesh.vertices_W.size(), kUnset);
  for (const auto& t : mesh.triangles) {
    if (t[0] >= mesh.vertices_W.size() || t[1] >= mesh.vertices_W.size() ||
        t[2] >= mesh.vertices_W.size())
      continue;  // malformed triangles are not the region's
    Eigen::AlignedBox3d tb;
    for (std::uint32_t v : t) tb.extend(mesh.vertices_W[v].cast<double>());
    if (!tb.intersects(box)) continue;
    std::array<std::uint32_t, 3> nt{};
    for (int k = 0; k < 3; ++k) {
      std::uint32_t& r = remap[t[static_cast<std::size_t>(k)]];
      if (r == kUnset) {
        r = static_cast<std::uint32_t>(out.vertices_W.size());
        out.vertices_W.push_back(mesh.vertices_W[t[static_cast<std::size_t>(k)]]);
      }
      nt[static_cast<std::size_t>(k)] = r;
    }
    out.triangles.push_back(nt);
  }
  return out;
}

Eigen::AlignedBox3d viewRegion(std::span<const EvaluationView> views, double margin_m) {
  Eigen::AlignedBox3d box;
  for (const EvaluationView& v : views) box.extend(v.T_W_C.translation());
  if (!box.isEmpty()) {
    box.min().array() -= margin_m;
    box.max().array() += margin_m;
  }
  return box;
}

namespace {

// Camera coordinates and pixel of s in view v when inside its frustum and depth range.
bool projectIntoView(const EvaluationView& view, const Eigen::Isometry3d& T_C_W,
                     const Eigen::Vector3d& s_W, const MapEvaluationConfig& config,
                     Eigen::Vector3d* p_C, double* u, double* w) {
  *p_C = T_C_W * s_W;
  if (p_C->z() < config.min_depth_m || p_C->z() > config.max_depth_m) return false;
  const mapping::PinholeIntrinsics& k = view.intrinsics;
  *u = k.fx_px * p_C->x() / p_C->z() + k.cx_px;
  *w = k.fy_px * p_C->y() / p_C->z() + k.cy_px;
  return *u >= 0 && *w >= 0 && *u < k.width_px && *w < k.height_px;
}

bool unoccluded(const sim::Scene& scene, const Eigen::Vector3d& origin, const Eigen::Vector3d& s,
                double tolerance_m) {
  const Eigen::Vector3d ray = s - origin;
  const double dist = ray.norm();
  const sim::SceneHit hit = scene.intersect(origin, ray / dist, dist + tolerance_m);
  return hit.geometry < 0 || hit.t >= dist - tolerance_m;
}

// The fused map's surface samples (the model of the registration and of the RMS; the samples
// the accuracy diagnosis classifies).
StatusOr<std::vector<Eigen::Vector3d>> fusedSamples(const mapping::TriangleMesh& fused_W,
                                                    const MapEvaluationConfig& config) {
  if (fused_W.empty()) return Status::invalidArgument("fused", "has no triangles");
  mapping::MeshSampling sampling;
  sampling.samples_per_m2 = config.fused_samples_per_m2;
  sampling.seed = config.seed;
  StatusOr<std::vector<Eigen::Vector3d>> samples = mapping::sampleMeshSurface(fused_W, sampling);
  if (!samples) return prefixed(samples.status(), "fused");
  return samples;
}

// The completion's inputs checked, the ground truth cropped to the views' region and its
// samples: the same for evaluateMapCompletion and diagnoseMapCompletion.
struct CompletionSamples {
  mapping::TriangleMesh ground_truth;
  std::vector<Eigen::Vector3d> samples;
  std::vector<Eigen::Isometry3d> T_C_W;  // per view
};
StatusOr<CompletionSamples> completionSamples(const mapping::TriangleMesh& fused_W,
                                              const mapping::TriangleMesh& ground_truth_W,
                                              std::span<const EvaluationView> views,
                                              const MapEvaluationConfig& config) {
  if (Status s = config.validate(); !s) return s;
  if (views.empty()) return Status::invalidArgument("views", "no views given");
  for (std::size_t i = 0; i < views.size(); ++i) {
    const mapping::PinholeIntrinsics& k = views[i].intrinsics;
    if (k.width_px <= 0 || k.height_px <= 0 || !(k.fx_px > 0) || !(k.fy_px > 0) ||
        !std::isfinite(k.cx_px) || !std::isfinite(k.cy_px) || !views[i].T_W_C.matrix().allFinite())
      return Status::invalidArgument("views[" + std::to_string(i) + "]",
                                     "intrinsics or pose invalid");
  }
  if (fused_W.empty()) return Status::invalidArgument("fused", "has no triangles");
  CompletionSamples out;
  out.ground_truth = cropMesh(ground_truth_W, viewRegion(views, config.max_depth_m));
  if (out.ground_truth.empty())
    return Status::invalidArgument("ground_truth", "has no triangle in the views' region");
  mapping::MeshSampling sampling;
  sampling.samples_per_m2 = config.ground_truth_samples_per_m2;
  sampling.seed = config.seed;
  StatusOr<std::vector<Eigen::Vector3d>> samples =
      mapping::sampleMeshSurface(out.ground_truth, sampling);
  if (!samples) return prefixed(samples.status(), "ground_truth");
  out.samples = std::move(*samples);
  out.T_C_W.resize(views.size());
  for (std::size_t v = 0; v < views.size(); ++v) out.T_C_W[v] = views[v].T_W_C.inverse();
  return out;
}

// Seen: inside one of the first max_rays_per_sample views whose frustum and depth range hold it,
// and not occluded in the scene from that view.
bool seenByViews(const sim::Scene& scene, std::span<const EvaluationView> views,
                 std::span<const Eigen::Isometry3d> T_C_W, const Eigen::Vector3d& s_W,
                 const MapEvaluationConfig& config) {
  int rays = 0;
  for (std::size_t v = 0; v < views.size() && rays < config.max_rays_per_sample; ++v) {
    Eigen::Vector3d p;
    double u, w;
    if (!projectIntoView(views[v], T_C_W[v], s_W, config, &p, &u, &w)) continue;
    ++rays;
    if (unoccluded(scene, views[v].T_W_C.translation(), s_W, config.occlusion_tolerance_m))
      return true;
  }
  return false;
}

}  // namespace

StatusOr<MapAccuracy> evaluateMapAccuracy(const mapping::TriangleMesh& fused_W,
                                          const mapping::TriangleMesh& ground_truth_W,
                                          const MapEvaluationConfig& config) {
  if (Status s = config.validate(); !s) return s;
  StatusOr<std::vector<Eigen::Vector3d>> fused_samples = fusedSamples(fused_W, config);
  if (!fused_samples) return fused_samples.status();
  // The ground truth near the fused map (under the initial alignment), sampled as the
  // registration's reference; the exact mesh for the distances.
  Eigen::AlignedBox3d box;
  for (const Eigen::Vector3d& p : *fused_samples) box.extend(config.registration.T_R_M_initial * p);
  box.min().array() -= config.outlier_distance_m + config.registration.clip_distance_m;
  box.max().array() += config.outlier_distance_m + config.registration.clip_distance_m;
  const mapping::TriangleMesh gt = cropMesh(ground_truth_W, box);
  if (gt.empty())
    return Status::invalidArgument("ground_truth", "has no triangle near the fused map");
  StatusOr<mapping::SurfaceDistanceIndex> index = mapping::SurfaceDistanceIndex::build(gt);
  if (!index) return prefixed(index.status(), "ground_truth");
  mapping::MeshSampling gt_sampling;
  gt_sampling.samples_per_m2 = config.ground_truth_samples_per_m2;
  gt_sampling.seed = config.seed + 1;
  StatusOr<std::vector<Eigen::Vector3d>> gt_samples = mapping::sampleMeshSurface(gt, gt_sampling);
  if (!gt_samples) return prefixed(gt_samples.status(), "ground_truth");

  MapAccuracy out;
  out.fused_samples = fused_samples->size();
  const std::vector<Eigen::Vector3f> model = toFloat(*fused_samples);
  const std::vector<Eigen::Vector3f> reference = toFloat(*gt_samples);
  StatusOr<RegistrationResult> reg = registerPointCloud(model, reference, config.registration);
  if (!reg) return reg.status();
  out.registration = *reg;

  mapping::DistanceOptions options;
  options.max_distance_m = config.outlier_distance_m;
  for (int registered = 0; registered < 2; ++registered) {
    const Eigen::Isometry3d T = registered ? reg->T_R_M : config.registration.T_R_M_initial;
    std::vector<Eigen::Vector3d> points(fused_samples->size());
    for (std::size_t i = 0; i < points.size(); ++i) points[i] = T * (*fused_samples)[i];
    StatusOr<mapping::DistanceResult> d = mapping::pointsToSurfaceDistance(*index, points, options);
    if (!d) return d.status();
    const double rms = d->stats.matched_count > 0 ? d->stats.rms_m : 0.0;
    (registered ? out.rms_registered_m : out.rms_unregistered_m) = rms;
    (registered ? out.outliers_registered : out.outliers_unregistered) = d->stats.unmatched_count;
    (registered ? out.median_registered_m : out.median_unregistered_m) =
        d->stats.matched_count > 0 ? d->stats.p50_abs_m : 0.0;
  }
  return out;
}

StatusOr<MapCompletion> evaluateMapCompletion(const mapping::TriangleMesh& fused_W,
                                              const Eigen::Isometry3d& T_W_fused,
                                              const mapping::TriangleMesh& ground_truth_W,
                                              const sim::Scene& scene,
                                              std::span<const EvaluationView> views,
                                              const MapEvaluationConfig& config) {
  StatusOr<CompletionSamples> cs = completionSamples(fused_W, ground_truth_W, views, config);
  if (!cs) return cs.status();
  const std::vector<Eigen::Vector3d>* samples = &cs->samples;
  std::vector<std::uint8_t> seen(samples->size(), 0);
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, samples->size(), 256),
                    [&](const tbb::blocked_range<std::size_t>& range) {
                      for (std::size_t i = range.begin(); i != range.end(); ++i)
                        seen[i] = seenByViews(scene, views, cs->T_C_W, (*samples)[i], config);
                    });
  std::vector<Eigen::Vector3d> seen_points;
  for (std::size_t i = 0; i < samples->size(); ++i)
    if (seen[i]) seen_points.push_back((*samples)[i]);

  MapCompletion out;
  out.ground_truth_samples = samples->size();
  out.seen_samples = seen_points.size();
  if (seen_points.empty()) return out;
  StatusOr<mapping::SurfaceDistanceIndex> index =
      mapping::SurfaceDistanceIndex::build(transformedMesh(fused_W, T_W_fused));
  if (!index) return prefixed(index.status(), "fused");
  mapping::DistanceOptions options;
  options.max_distance_m = config.completion_threshold_m;
  options.thresholds_m = {config.completion_threshold_m};
  StatusOr<mapping::DistanceResult> d =
      mapping::pointsToSurfaceDistance(*index, seen_points, options);
  if (!d) return d.status();
  out.completed_samples = d->stats.within[0].count;
  out.completion =
      static_cast<double>(out.completed_samples) / static_cast<double>(out.seen_samples);
  return out;
}

// ----- Diagnosis ------------------------------------------------------------------------------

const char* depthPixelCodeName(DepthPixelCode code) {
  switch (code) {
    case DepthPixelCode::kNoMatch:
      return "no_match";
    case DepthPixelCode::kLrRejected:
      return "lr_rejected";
    case DepthPixelCode::kEroded:
      return "eroded";
    case DepthPixelCode::kGated:
      return "gated";
    case DepthPixelCode::kFused:
      return "fused";
  }
  return "?";
}

namespace {

std::size_t depthBin(double z) {
  std::size_t b = 0;
  while (b < CompletionDiagnosis::kDepthBinEdges_m.size() &&
         z >= CompletionDiagnosis::kDepthBinEdges_m[b])
    ++b;
  return b;
}

Eigen::Vector3d triangleNormal(const mapping::TriangleMesh& mesh, std::uint32_t t) {
  const auto& tri = mesh.triangles[t];
  const Eigen::Vector3d a = mesh.vertices_W[tri[0]].cast<double>();
  const Eigen::Vector3d b = mesh.vertices_W[tri[1]].cast<double>();
  const Eigen::Vector3d c = mesh.vertices_W[tri[2]].cast<double>();
  const Eigen::Vector3d n = (b - a).cross(c - a);
  return n.norm() > 0 ? Eigen::Vector3d(n.normalized()) : Eigen::Vector3d::UnitZ();
}

}  // namespace

StatusOr<CompletionDiagnosis> diagnoseMapCompletion(
    const mapping::TriangleMesh& fused_W, const mapping::TsdfVolume& volume,
    const mapping::TriangleMesh& ground_truth_W, const sim::Scene& scene,
    std::span<const EvaluationView> views, std::span<const DepthCoverageImage> coverage,
    double max_fused_depth_m, const MapEvaluationConfig& config, int max_views_per_sample) {
  // The completion's region and samples (as evaluateMapCompletion).
  StatusOr<CompletionSamples> cs = completionSamples(fused_W, ground_truth_W, views, config);
  if (!cs) return cs.status();
  if (coverage.size() != views.size())
    return Status::invalidArgument("coverage", "needs one image per view");
  for (std::size_t i = 0; i < views.size(); ++i) {
    const auto& k = views[i].intrinsics;
    const std::size_t n = static_cast<std::size_t>(std::max(0, k.width_px)) *
                          static_cast<std::size_t>(std::max(0, k.height_px));
    if (coverage[i].width_px != k.width_px || coverage[i].height_px != k.height_px ||
        coverage[i].code.size() != n || coverage[i].depth_m.size() != n)
      return Status::invalidArgument("coverage[" + std::to_string(i) + "]",
                                     "size differs from the view's intrinsics");
  }
  const mapping::TriangleMesh& gt = cs->ground_truth;
  const std::vector<Eigen::Vector3d>* samples = &cs->samples;
  const std::vector<Eigen::Isometry3d>& T_C_W = cs->T_C_W;
  StatusOr<mapping::SurfaceDistanceIndex> gt_index = mapping::SurfaceDistanceIndex::build(gt);
  if (!gt_index) return prefixed(gt_index.status(), "ground_truth");
  StatusOr<mapping::SurfaceDistanceIndex> map_index = mapping::SurfaceDistanceIndex::build(fused_W);
  if (!map_index) return prefixed(map_index.status(), "fused");

  const double thr = config.completion_threshold_m;
  const double cos_grazing = std::cos(75.0 * M_PI / 180.0);

  // Per sample: 0 = not seen (as evaluateMapCompletion: within its first max_rays_per_sample
  // frustum views), else a record.
  struct Record {
    bool seen = false, completed = false;
    int best_stage = -1;  // best DepthPixelCode with depth within thr
    bool any_depth = false, grazing_only = true, far_only = true;
    double nearest_m = std::numeric_limits<double>::infinity();
    int lost = 0;  // 1 unobserved, 2 displaced, 3 meshing
  };
  std::vector<Record> rec(samples->size());
  tbb::parallel_for(
      tbb::blocked_range<std::size_t>(0, samples->size(), 64),
      [&](const tbb::blocked_range<std::size_t>& range) {
        for (std::size_t i = range.begin(); i != range.end(); ++i) {
          const Eigen::Vector3d& s = (*samples)[i];
          Record& r = rec[i];
          r.seen = seenByViews(scene, views, T_C_W, s, config);  // as the completion counts it
          if (!r.seen) continue;
          const auto m = map_index->closest(s, thr);
          r.completed = m.has_value();
          const auto g = gt_index->closest(s, 0.01);
          const Eigen::Vector3d n = g ? triangleNormal(gt, g->triangle) : Eigen::Vector3d::Zero();
          int tested = 0;
          for (std::size_t v = 0; v < views.size() && tested < max_views_per_sample; ++v) {
            Eigen::Vector3d p;
            double u, w;
            if (!projectIntoView(views[v], T_C_W[v], s, config, &p, &u, &w)) continue;
            if (!unoccluded(scene, views[v].T_W_C.translation(), s, config.occlusion_tolerance_m))
              continue;
            ++tested;
            r.nearest_m = std::min(r.nearest_m, p.z());
            if (r.completed) continue;  // only the nearest depth is needed for those
            const Eigen::Vector3d ray = (s - views[v].T_W_C.translation()).normalized();
            if (std::abs(ray.dot(n)) >= cos_grazing) r.grazing_only = false;
            if (p.z() <= max_fused_depth_m) r.far_only = false;
            const DepthCoverageImage& c = coverage[v];
            const int ui = std::min(c.width_px - 1, static_cast<int>(u));
            const int wi = std::min(c.height_px - 1, static_cast<int>(w));
            const std::size_t px =
                static_cast<std::size_t>(wi) * static_cast<std::size_t>(c.width_px) +
                static_cast<std::size_t>(ui);
            const float z = c.depth_m[px];
            if (!std::isfinite(z)) continue;
            r.any_depth = true;
            // The pixel's point at its depth (pixel centre) against the sample.
            const mapping::PinholeIntrinsics& k = views[v].intrinsics;
            const Eigen::Vector3d q((ui + 0.5 - k.cx_px) / k.fx_px * z,
                                    (wi + 0.5 - k.cy_px) / k.fy_px * z, z);
            if ((q - p).norm() <= thr) r.best_stage = std::max(r.best_stage, int{c.code[px]});
          }
          if (!r.completed && r.best_stage == static_cast<int>(DepthPixelCode::kFused)) {
            const std::optional<double> d = volume.sampleDistance(s);
            r.lost = !d ? 1 : (std::abs(*d) > thr ? 2 : 3);
          }
        }
      });
  CompletionDiagnosis out;
  for (const Record& r : rec) {
    if (!r.seen) continue;
    ++out.seen_samples;
    const std::size_t b = depthBin(r.nearest_m);
    ++out.seen_by_nearest_depth[b];
    if (r.completed) {
      ++out.completed_samples;
      continue;
    }
    ++out.missed_samples;
    ++out.missed_by_nearest_depth[b];
    if (r.grazing_only) ++out.missed_grazing_only;
    if (r.best_stage >= 0) {
      ++out.missed_hit_by_stage[static_cast<std::size_t>(r.best_stage)];
    } else {
      ++(r.any_depth ? out.missed_wrong_depth : out.missed_no_depth);
      if (r.far_only) ++out.missed_far_only;
    }
    if (r.lost == 1) ++out.fused_lost_unobserved;
    if (r.lost == 2) ++out.fused_lost_displaced;
    if (r.lost == 3) ++out.fused_lost_meshing;
  }
  return out;
}

StatusOr<AccuracyDiagnosis> diagnoseMapAccuracy(const mapping::TriangleMesh& fused_W,
                                                const mapping::TsdfVolume& volume,
                                                const mapping::TriangleMesh& ground_truth_W,
                                                const sim::Scene& scene,
                                                std::span<const EvaluationView> views,
                                                std::span<const mapping::ViewId> view_ids,
                                                const MapEvaluationConfig& config) {
  if (Status s = config.validate(); !s) return s;
  if (view_ids.size() != views.size())
    return Status::invalidArgument("view_ids", "needs one id per view");
  StatusOr<std::vector<Eigen::Vector3d>> samples = fusedSamples(fused_W, config);
  if (!samples) return samples.status();
  Eigen::AlignedBox3d box;
  for (const Eigen::Vector3d& p : *samples) box.extend(p);
  box.min().array() -= config.outlier_distance_m;
  box.max().array() += config.outlier_distance_m;
  const mapping::TriangleMesh gt = cropMesh(ground_truth_W, box);
  if (gt.empty()) return Status::invalidArgument("ground_truth", "has no triangle near the map");
  StatusOr<mapping::SurfaceDistanceIndex> index = mapping::SurfaceDistanceIndex::build(gt);
  if (!index) return prefixed(index.status(), "ground_truth");
  // Views by id (a frame's rigs share one).
  std::vector<std::pair<mapping::ViewId, std::size_t>> by_id;
  for (std::size_t v = 0; v < views.size(); ++v) by_id.emplace_back(view_ids[v], v);
  std::sort(by_id.begin(), by_id.end());
  std::vector<Eigen::Isometry3d> T_C_W(views.size());
  for (std::size_t v = 0; v < views.size(); ++v) T_C_W[v] = views[v].T_W_C.inverse();

  struct Record {
    double d = -1;  // |distance|, < 0 beyond the outlier distance
    std::size_t bin = 4;
    int side = 0;  // 1 in front, 2 behind, 0 no view
    bool edge = false;
  };
  std::vector<Record> rec(samples->size());
  tbb::parallel_for(
      tbb::blocked_range<std::size_t>(0, samples->size(), 64),
      [&](const tbb::blocked_range<std::size_t>& range) {
        for (std::size_t i = range.begin(); i != range.end(); ++i) {
          const Eigen::Vector3d& s = (*samples)[i];
          Record& r = rec[i];
          const auto hit = index->closest(s, config.outlier_distance_m);
          if (!hit) continue;
          r.d = std::abs(hit->signed_distance_m);
          // The nearest view that recorded the sample's voxel and has it in its frustum.
          double best_z = std::numeric_limits<double>::infinity();
          std::size_t best_v = views.size();
          for (mapping::ViewId id : volume.viewsAtPoint(s)) {
            auto it =
                std::lower_bound(by_id.begin(), by_id.end(), std::make_pair(id, std::size_t{0}));
            for (; it != by_id.end() && it->first == id; ++it) {
              Eigen::Vector3d p;
              double u, w;
              if (!projectIntoView(views[it->second], T_C_W[it->second], s, config, &p, &u, &w))
                continue;
              if (p.z() < best_z) {
                best_z = p.z();
                best_v = it->second;
              }
            }
          }
          if (best_v == views.size()) continue;
          r.bin = depthBin(best_z);
          if (r.d <= 0.05) continue;
          const Eigen::Vector3d o = views[best_v].T_W_C.translation();
          const Eigen::Vector3d ray = s - o;
          const double dist = ray.norm();
          const sim::SceneHit h = scene.intersect(o, ray / dist, 1e3);
          r.side = h.geometry < 0 || h.t > dist ? 1 : 2;
          // Depth edge: the true depth along rays +-3 px off in u and v.
          const mapping::PinholeIntrinsics& k = views[best_v].intrinsics;
          const Eigen::Vector3d p_C = T_C_W[best_v] * s;
          const double u0 = k.fx_px * p_C.x() / p_C.z() + k.cx_px;
          const double w0 = k.fy_px * p_C.y() / p_C.z() + k.cy_px;
          double zmin = std::numeric_limits<double>::infinity(), zmax = 0;
          for (int du = -3; du <= 3; du += 3)
            for (int dw = -3; dw <= 3; dw += 3) {
              const Eigen::Vector3d dir_C((u0 + du - k.cx_px) / k.fx_px,
                                          (w0 + dw - k.cy_px) / k.fy_px, 1.0);
              const Eigen::Vector3d dir_W = views[best_v].T_W_C.linear() * dir_C.normalized();
              const sim::SceneHit e = scene.intersect(o, dir_W, 1e3);
              const double t = e.geometry < 0 ? 1e3 : e.t;
              zmin = std::min(zmin, t);
              zmax = std::max(zmax, t);
            }
          r.edge = zmax > 1.2 * zmin;
        }
      });
  AccuracyDiagnosis out;
  double sq = 0, sq_between = 0;
  for (const Record& r : rec) {
    ++out.samples;
    if (r.d < 0) {
      ++out.beyond_30cm;
      continue;
    }
    sq += r.d * r.d;
    if (r.d <= 0.05) {
      ++out.within_5cm;
      ++out.within_by_depth[r.bin];
      continue;
    }
    ++out.between_5_30cm;
    sq_between += r.d * r.d;
    ++out.between_by_depth[r.bin];
    out.between_sq_by_depth[r.bin] += r.d * r.d;
    if (r.side == 0) ++out.no_view;
    if (r.side == 1) ++out.in_front;
    if (r.side == 2) ++out.behind;
    if (r.edge) ++out.at_depth_edge;
  }
  const std::size_t n = out.within_5cm + out.between_5_30cm;
  out.rms_m = n > 0 ? std::sqrt(sq / static_cast<double>(n)) : 0.0;
  out.between_share_of_mean_square = sq > 0 ? sq_between / sq : 0.0;
  return out;
}

}  // namespace adit::tracking
