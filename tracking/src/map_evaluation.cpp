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

StatusOr<MapAccuracy> evaluateMapAccuracy(const mapping::TriangleMesh& fused_W,
                                          const mapping::TriangleMesh& ground_truth_W,
                                          const MapEvaluationConfig& config) {
  if (Status s = config.validate(); !s) return s;
  if (fused_W.empty()) return Status::invalidArgument("fused", "has no triangles");
  // Fused surface samples (the model of the registration and of the RMS).
  mapping::MeshSampling fused_sampling;
  fused_sampling.samples_per_m2 = config.fused_samples_per_m2;
  fused_sampling.seed = config.seed;
  StatusOr<std::vector<Eigen::Vector3d>> fused_samples =
      mapping::sampleMeshSurface(fused_W, fused_sampling);
  if (!fused_samples) return prefixed(fused_samples.status(), "fused");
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
  const mapping::TriangleMesh gt = cropMesh(ground_truth_W, viewRegion(views, config.max_depth_m));
  if (gt.empty())
    return Status::invalidArgument("ground_truth", "has no triangle in the views' region");
  mapping::MeshSampling sampling;
  sampling.samples_per_m2 = config.ground_truth_samples_per_m2;
  sampling.seed = config.seed;
  StatusOr<std::vector<Eigen::Vector3d>> samples = mapping::sampleMeshSurface(gt, sampling);
  if (!samples) return prefixed(samples.status(), "ground_truth");

  // Seen: in some view's frustum and depth range, and not occluded in the scene.
  std::vector<Eigen::Isometry3d> T_C_W(views.size());
  for (std::size_t v = 0; v < views.size(); ++v) T_C_W[v] = views[v].T_W_C.inverse();
  std::vector<std::uint8_t> seen(samples->size(), 0);
  tbb::parallel_for(
      tbb::blocked_range<std::size_t>(0, samples->size(), 256),
      [&](const tbb::blocked_range<std::size_t>& range) {
        for (std::size_t i = range.begin(); i != range.end(); ++i) {
          const Eigen::Vector3d& s = (*samples)[i];
          int rays = 0;
          for (std::size_t v = 0; v < views.size() && rays < config.max_rays_per_sample; ++v) {
            const Eigen::Vector3d p = T_C_W[v] * s;
            if (p.z() < config.min_depth_m || p.z() > config.max_depth_m) continue;
            const mapping::PinholeIntrinsics& k = views[v].intrinsics;
            const double u = k.fx_px * p.x() / p.z() + k.cx_px;
            const double w = k.fy_px * p.y() / p.z() + k.cy_px;
            if (u < 0 || w < 0 || u >= k.width_px || w >= k.height_px) continue;
            ++rays;
            const Eigen::Vector3d origin = views[v].T_W_C.translation();
            const Eigen::Vector3d ray = s - origin;
            const double dist = ray.norm();
            const sim::SceneHit hit =
                scene.intersect(origin, ray / dist, dist + config.occlusion_tolerance_m);
            if (hit.geometry < 0 || hit.t >= dist - config.occlusion_tolerance_m) {
              seen[i] = 1;
              break;
            }
          }
        }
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

}  // namespace adit::tracking
