// Scoring a fused map against the ground-truth mesh of a (simulated) scene, as
// 002_520b8a1c6b683a35.txt Sect. V-A scores its stereo models against a laser ground truth:
//   * accuracy (map RMS): the fused surface is registered to the ground truth by ICP
//     (registration.hpp: clipping, depth-binned thinning), then the RMS of the exact
//     point-to-mesh distance of the fused surface's samples to the ground-truth mesh; the
//     figure without registration is reported as well (what the tracker alone achieved);
//   * completion: the share of the ground-truth surface within a threshold (5 cm) of the fused
//     surface, over the part the rigs saw. A ground-truth sample counts as seen when it lies in
//     some view's frustum (rectified left camera, TRUE pose) within [min_depth, max_depth] and
//     the scene's ray from the camera centre reaches it unoccluded.
// This is scoring, not tracking: it uses true poses and the simulator's scene, never the
// tracker's estimates except through the fused mesh it is given.
//
// Frames: W the world (the scene's and the ground truth's frame; the tracker's estimates are in
// W too when the run starts from its true pose). Units: metres.
// Thread safety: free functions, reentrant (ray casting and distances run on TBB).
#pragma once

#include <Eigen/Geometry>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <span>
#include <vector>

#include "adit/mapping/mesh.hpp"
#include "adit/mapping/status.hpp"
#include "adit/mapping/types.hpp"
#include "adit/tracking/registration.hpp"
#include "adit/tracking/sources/sim/scene.hpp"

namespace adit::tracking {

// A camera view of the run for scoring: pinhole intrinsics (the rectified left camera) and its
// true pose.
struct EvaluationView {
  mapping::PinholeIntrinsics intrinsics;
  Eigen::Isometry3d T_W_C = Eigen::Isometry3d::Identity();
};

struct MapEvaluationConfig {
  // Ground-truth surface samples per m^2 (400: a 5 cm spacing, the completion threshold).
  double ground_truth_samples_per_m2 = 400;
  // Fused-surface samples per m^2 for the accuracy figure.
  double fused_samples_per_m2 = 400;
  double completion_threshold_m = 0.05;
  // Fused samples farther than this from the ground truth (after registration, or before it for
  // the unregistered figure) are outliers: left out of the RMS and counted.
  double outlier_distance_m = 0.3;
  // Views: depth range that counts as seen, and the slack of the occlusion test (the scene's
  // first hit along the ray must be no nearer than the sample minus this).
  double min_depth_m = 0.3;
  double max_depth_m = 10.0;
  double occlusion_tolerance_m = 0.02;
  // At most this many ray casts per sample (over the views whose frustum contains it, in view
  // order); a sample none of them sees counts as unseen.
  int max_rays_per_sample = 32;
  // Ground truth is cropped to the views' positions' bounding box grown by max_depth_m.
  RegistrationConfig registration;  // fused surface (model) -> ground truth (reference)
  std::uint64_t seed = 1;

  Status validate() const;
};

struct MapAccuracy {
  RegistrationResult registration;  // fused -> ground truth; T_R_M maps the fused map into W
  std::size_t fused_samples = 0;
  // RMS of the point-to-mesh distance of the fused samples that are not outliers.
  double rms_registered_m = 0;
  double rms_unregistered_m = 0;
  std::size_t outliers_registered = 0;
  std::size_t outliers_unregistered = 0;
  // Medians of |distance| over the same samples (robust to the far, noisy part of a map).
  double median_registered_m = 0;
  double median_unregistered_m = 0;
};

struct MapCompletion {
  std::size_t ground_truth_samples = 0;  // in the cropped region
  std::size_t seen_samples = 0;          // seen by some view
  std::size_t completed_samples = 0;     // seen and within the threshold of the fused surface
  double completion = 0;                 // completed / seen (0 when nothing was seen)
};

// The triangle meshes of a scene as one mapping mesh (analytic primitives are left out).
mapping::TriangleMesh sceneMesh(const sim::SceneDescription& scene);

// The part of `mesh` whose triangles touch `box` (vertices renumbered).
mapping::TriangleMesh cropMesh(const mapping::TriangleMesh& mesh, const Eigen::AlignedBox3d& box);

// The views' camera positions' bounding box grown by `margin_m`; empty box for no views.
Eigen::AlignedBox3d viewRegion(std::span<const EvaluationView> views, double margin_m);

// Registers `fused_W` to `ground_truth_W` (sampled) and measures the fused surface's distance
// to it. config.registration.T_R_M_initial is the initial alignment (identity: the map is
// already in W). Errors: invalid config; empty or malformed meshes ("fused", "ground_truth");
// those of registerPointCloud.
StatusOr<MapAccuracy> evaluateMapAccuracy(const mapping::TriangleMesh& fused_W,
                                          const mapping::TriangleMesh& ground_truth_W,
                                          const MapEvaluationConfig& config = {});

// Completion of `fused_W` mapped by T_W_fused (the registration's T_R_M, or identity for the
// unregistered figure) over the ground truth `ground_truth_W` that the views saw in `scene`.
// Errors: invalid config; no views ("views"); empty ground truth in the region
// ("ground_truth"); a malformed fused mesh ("fused").
StatusOr<MapCompletion> evaluateMapCompletion(const mapping::TriangleMesh& fused_W,
                                              const Eigen::Isometry3d& T_W_fused,
                                              const mapping::TriangleMesh& ground_truth_W,
                                              const sim::Scene& scene,
                                              std::span<const EvaluationView> views,
                                              const MapEvaluationConfig& config = {});

}  // namespace adit::tracking
