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
#include <array>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <span>
#include <vector>

#include "adit/mapping/mesh.hpp"
#include "adit/mapping/status.hpp"
#include "adit/mapping/tsdf_volume.hpp"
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

// ----- Diagnosis (bench tunnel_drift --diagnose-map) ---------------------------------------
// Why seen ground truth is missing from a map and what a map's samples 5-30 cm off the ground
// truth are. The caller says, per view and pixel, what the stereo depth had there.

// What the depth pipeline had at one pixel of a view, the best stage the pixel reached.
enum class DepthPixelCode : std::uint8_t {
  kNoMatch = 0,     // the matcher gave no disparity (uniqueness, speckle, texture, border)
  kLrRejected = 1,  // a one-way match that failed the left-right check
  kEroded = 2,      // measured at the matching resolution, dropped bringing it to full size
  kGated = 3,       // measured, but not fused (range / noise gate)
  kFused = 4,       // fused
};
inline constexpr int kDepthPixelCodes = 5;
const char* depthPixelCodeName(DepthPixelCode code);

// Per pixel (row-major, the view's intrinsics' size): the code and the depth that stage had
// (NaN for kNoMatch). Depth along the camera's z, metres.
struct DepthCoverageImage {
  int width_px = 0, height_px = 0;
  std::vector<std::uint8_t> code;
  std::vector<float> depth_m;
};

struct CompletionDiagnosis {
  std::size_t seen_samples = 0, completed_samples = 0, missed_samples = 0;
  // Missed samples by the best stage any view's depth reached at their pixel while within the
  // threshold of the sample (3-D distance of the pixel's point). kFused: the depth was fused
  // there and the map lost it (split below); kNoMatch here: no view had depth within the
  // threshold at all, split by what the views had (wrong depth / nothing).
  std::array<std::size_t, kDepthPixelCodes> missed_hit_by_stage{};
  std::size_t missed_wrong_depth = 0;  // some depth at the pixel, none within the threshold
  std::size_t missed_no_depth = 0;     // no stage had any depth at the pixel in any view
  // kFused hits lost in the map: a corner voxel of the sample's cube unobserved (not meshed),
  // the fused distance at the sample beyond the threshold (averaged away by other depth), or
  // the distance within it but the mesh farther (meshing).
  std::size_t fused_lost_unobserved = 0, fused_lost_displaced = 0, fused_lost_meshing = 0;
  // By the nearest depth at which any view saw the sample (bins [0, 2), [2, 3.5), [3.5, 5),
  // [5, 7), [7, max]): seen and missed samples.
  static constexpr std::array<double, 4> kDepthBinEdges_m = {2.0, 3.5, 5.0, 7.0};
  std::array<std::size_t, 5> seen_by_nearest_depth{}, missed_by_nearest_depth{};
  // Missed samples seen only at incidence angles beyond 75 degrees.
  std::size_t missed_grazing_only = 0;
  // Missed, no depth within the threshold, and every view that saw the sample beyond the
  // gate's depth (max_fused_depth_m): far range only.
  std::size_t missed_far_only = 0;
};

struct AccuracyDiagnosis {
  std::size_t samples = 0, within_5cm = 0, between_5_30cm = 0, beyond_30cm = 0;
  double rms_m = 0;  // over samples within 30 cm, as MapAccuracy's
  // Share of the mean square (within 30 cm) from the 5-30 cm samples.
  double between_share_of_mean_square = 0;
  // The 5-30 cm samples by the depth of the nearest view that recorded them (view bank) and saw
  // them (the same bins as CompletionDiagnosis), with their sum of squared distances.
  std::array<std::size_t, 5> between_by_depth{};
  std::array<double, 5> between_sq_by_depth{};
  // Along that view's ray: the sample lies in front of the true surface (nearer the camera:
  // foreground fattening, or a match on a nearer surface), behind it, or no view found.
  std::size_t in_front = 0, behind = 0, no_view = 0;
  // ... and the true depth changes by more than 20 % within +-3 px of its pixel (a depth edge).
  std::size_t at_depth_edge = 0;
  // Samples within 5 cm and 5-30 cm by the same depth bins (for rates).
  std::array<std::size_t, 5> within_by_depth{};
};

// Completion diagnosis of `fused_W` (in W, unregistered: the map fused at the true poses) from
// `volume` (the same map's volume), over the ground truth the views saw (the completion's
// definition). `coverage[i]` and `view_ids[i]` belong to views[i]. Missed samples are tested
// against at most `max_views_per_sample` seeing views. `max_fused_depth_m` is the gate's depth.
StatusOr<CompletionDiagnosis> diagnoseMapCompletion(
    const mapping::TriangleMesh& fused_W, const mapping::TsdfVolume& volume,
    const mapping::TriangleMesh& ground_truth_W, const sim::Scene& scene,
    std::span<const EvaluationView> views, std::span<const DepthCoverageImage> coverage,
    double max_fused_depth_m, const MapEvaluationConfig& config = {},
    int max_views_per_sample = 400);

StatusOr<AccuracyDiagnosis> diagnoseMapAccuracy(const mapping::TriangleMesh& fused_W,
                                                const mapping::TsdfVolume& volume,
                                                const mapping::TriangleMesh& ground_truth_W,
                                                const sim::Scene& scene,
                                                std::span<const EvaluationView> views,
                                                std::span<const mapping::ViewId> view_ids,
                                                const MapEvaluationConfig& config = {});

}  // namespace adit::tracking
