// Comparison primitive: signed distances from points or meshes to a fused surface, with
// statistics. Used to compare survey runs (outbound vs reverse run, 002 Sect. V) and to score
// maps against a ground truth (002: ICP to a ground-truth scan, RMS 2 cm; completion and
// accuracy ratios at a threshold).
//
// Two surfaces can be measured against:
//   * a TriangleMesh, through a SurfaceDistanceIndex (a BVH over the triangles answering exact
//     closest-point queries). Exact up to double rounding; the sign comes from angle-weighted
//     pseudonormals, so it is correct near edges and vertices of closed, consistently oriented
//     meshes (see SurfaceDistanceIndex).
//   * a TsdfVolume directly (pointsToTsdfDistance): trilinear interpolation of the fused
//     distance, one Newton step along the gradient. Fast and needs no mesh, but it only knows
//     distances inside the truncation band; everything else is "unmatched".
//
// Conventions: everything is in the world frame W, in metres. A signed distance is positive on
// the outside (the +sdf side, towards the sensors; triangles are counter-clockwise seen from
// there, mesh.hpp) and negative inside / behind the surface.
//
// Points that cannot be measured are counted, never dropped silently:
//   * invalid   -- the input point is NaN or infinite (organised scanner clouds carry them);
//                  excluded from every statistic and ratio, counted in `invalid_count`;
//   * unmatched -- no surface within `max_distance_m` (or, for the TSDF, outside the observed
//                  band); counted in `unmatched_count` and counted as *not within* every
//                  threshold, so a completion ratio is not inflated by missing surface.
// Malformed meshes (non-finite vertices, out-of-range indices) and empty inputs are errors.
//
// Determinism: all results are independent of the thread count (queries are independent, each
// writes its own slot; statistics are reduced serially in input order).
// Threading: the functions are reentrant; a SurfaceDistanceIndex is immutable after build()
// and may be queried from any number of threads. pointsToTsdfDistance is a reader of the
// volume (tsdf_volume.hpp): it may run concurrently with other readers, not with a writer.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <limits>
#include <memory>
#include <optional>
#include <span>
#include <vector>

#include "adit/mapping/mesh.hpp"
#include "adit/mapping/status.hpp"

namespace adit::mapping {

class TsdfVolume;

// ---------------------------------------------------------------------------------------------
// Closest point on one triangle.

// The Voronoi region of a triangle that contains the query's closest point (Ericson,
// "Real-Time Collision Detection", Sect. 5.1.5). The feature decides which pseudonormal gives
// the sign.
enum class TriangleRegion : std::uint8_t {
  kFace,
  kEdgeAB,
  kEdgeBC,
  kEdgeCA,
  kVertexA,
  kVertexB,
  kVertexC,
};

struct TriangleClosestPoint {
  Eigen::Vector3d point = Eigen::Vector3d::Zero();
  // point = u a + v b + w c, u + v + w = 1, all >= 0.
  Eigen::Vector3d barycentric = Eigen::Vector3d(1, 0, 0);
  TriangleRegion region = TriangleRegion::kVertexA;
};

// Exact closest point of p on triangle (a, b, c) by Ericson's region method. Degenerate
// (zero-area) triangles are handled as the union of their edges.
TriangleClosestPoint closestPointOnTriangle(const Eigen::Vector3d& p, const Eigen::Vector3d& a,
                                            const Eigen::Vector3d& b, const Eigen::Vector3d& c);

// ---------------------------------------------------------------------------------------------
// Mesh surface index.

struct SurfaceHit {
  double signed_distance_m = 0;
  Eigen::Vector3d closest_W = Eigen::Vector3d::Zero();
  std::uint32_t triangle = 0;  // index into the mesh's `triangles`
  TriangleRegion region = TriangleRegion::kFace;
};

// A bounding-volume hierarchy over a mesh's triangles for exact closest-point queries.
//
// Build: triangles with zero area (|AB x AC| <= 1e-12 max_edge^2) are left out -- they have no
// normal and, in a mesh, their edges are covered by their neighbours; they are counted in
// degenerateTriangleCount(). Vertices are welded by exact position before the adjacency is
// built, so a triangle soup (STL, per-block meshes with duplicated seam vertices) gets the same
// pseudonormals as the welded mesh. The mesh's `normals_W` are ignored: interpolated vertex
// normals do not give a correct inside/outside test.
//
// Sign (Baerentzen & Aanaes, "Signed distance computation using the angle weighted
// pseudonormal", IEEE TVCG 11(3), 2005): the sign of (p - c) . n, where c is the closest
// point and n the pseudonormal of the feature c lies on -- the face normal for a face, the
// sum of the incident faces' unit normals for an edge, the angle-weighted sum of the incident
// faces' unit normals for a vertex. For a closed, consistently oriented, manifold mesh this
// is the exact inside/outside test, also at edges and vertices, where the closest triangle's
// face normal alone is wrong. On an open surface (a fused map) it gives the side of the
// nearest part of the surface, which is what a signed deviation means there. Where a
// pseudonormal vanishes (two faces folded onto each other) the face normal is used.
//
// Memory: about 110 bytes per triangle, plus about 150 more while building. Build and
// queries use TBB. Measured on 2 shared cores, 2 M triangles: build 4-5 s; a query costs
// ~2 us when the point is within a few triangle sizes of the surface, growing to tens of us
// 30 triangle sizes away (the search ball then overlaps many leaf boxes): set
// DistanceOptions::max_distance_m to bound the cost of outliers.
// Immutable after build; cheap to copy (shared).
class SurfaceDistanceIndex {
 public:
  // Errors: empty mesh, no triangle with non-zero area, non-finite vertex, vertex index out
  // of range, 2^32 - 1 or more triangles. `field` names mesh.triangles / mesh.vertices_W.
  static StatusOr<SurfaceDistanceIndex> build(const TriangleMesh& mesh);

  // The closest surface point within max_distance_m (inclusive; +infinity searches the
  // whole mesh), or nullopt when there is none or p_W is not finite. Ties between triangles
  // at equal distance go to the smallest triangle index.
  std::optional<SurfaceHit> closest(
      const Eigen::Vector3d& p_W,
      double max_distance_m = std::numeric_limits<double>::infinity()) const;

  std::size_t triangleCount() const;            // indexed (non-degenerate) triangles
  std::size_t degenerateTriangleCount() const;  // left out at build
  Eigen::Vector3d boundsMin() const;
  Eigen::Vector3d boundsMax() const;

  struct Data;  // defined in compare.cpp

 private:
  friend struct SurfaceIndexAccess;  // the free functions in compare.cpp
  explicit SurfaceDistanceIndex(std::shared_ptr<const Data> data) : data_(std::move(data)) {}
  std::shared_ptr<const Data> data_;
};

// ---------------------------------------------------------------------------------------------
// Statistics.

struct ThresholdShare {
  double threshold_m = 0;
  std::size_t count = 0;  // matched points with |d| <= threshold_m
  // count / (matched_count + unmatched_count): unmatched points count as not within, so for
  // ground truth -> map this is the completion ratio, for map -> ground truth the accuracy
  // (precision) ratio. 0 when there are no valid points.
  double share = 0;
};

// Statistics of signed distances. Means, RMS, std, min, max and percentiles are over the
// matched points only (an unmatched distance is unknown); NaN when matched_count == 0.
struct DistanceStatistics {
  std::size_t matched_count = 0;    // points with a distance
  std::size_t unmatched_count = 0;  // valid points without a surface within reach
  std::size_t invalid_count = 0;    // non-finite input points
  double mean_signed_m = 0;
  double mean_abs_m = 0;
  double rms_m = 0;  // sqrt(mean(d^2))
  double std_m = 0;  // population standard deviation of the signed distances
  double min_signed_m = 0;
  double max_signed_m = 0;
  double max_abs_m = 0;
  // Percentiles of |d|: linear interpolation between order statistics, h = (n - 1) p
  // (Hyndman & Fan type 7, NumPy's default).
  double p50_abs_m = 0;
  double p90_abs_m = 0;
  double p95_abs_m = 0;
  double p99_abs_m = 0;
  std::vector<ThresholdShare> within;  // one per requested threshold, in request order

  std::size_t validCount() const { return matched_count + unmatched_count; }
};

// Statistics of the finite signed distances of the matched points (any order), plus the
// counts of unmatched and invalid points. Errors: a non-finite distance ("signed_distances_m"),
// a negative or non-finite threshold ("thresholds_m").
StatusOr<DistanceStatistics> summarizeDistances(std::span<const double> signed_distances_m,
                                                std::size_t unmatched_count,
                                                std::size_t invalid_count,
                                                std::span<const double> thresholds_m = {});

// ---------------------------------------------------------------------------------------------
// Points and meshes to a mesh surface.

struct DistanceOptions {
  // Points farther from the surface are unmatched. +infinity (the default) measures every
  // point exactly; a finite value gates outliers and bounds query time.
  double max_distance_m = std::numeric_limits<double>::infinity();
  // Thresholds for ThresholdShare, e.g. {0.05} for the completion ratio at 5 cm. Each must
  // be <= max_distance_m: beyond it an unmatched point might be within, the share unknown.
  std::vector<double> thresholds_m;
  bool keep_per_point = false;  // fill DistanceResult::signed_distances_m

  Status validate() const;
};

struct DistanceResult {
  DistanceStatistics stats;
  // With keep_per_point: one per input point (or sample), NaN for unmatched and invalid.
  std::vector<double> signed_distances_m;
};

// Signed distance of every point to the surface.
StatusOr<DistanceResult> pointsToSurfaceDistance(const SurfaceDistanceIndex& surface,
                                                 std::span<const Eigen::Vector3d> points_W,
                                                 const DistanceOptions& options = {});
StatusOr<DistanceResult> pointsToSurfaceDistance(const SurfaceDistanceIndex& surface,
                                                 std::span<const Eigen::Vector3f> points_W,
                                                 const DistanceOptions& options = {});

// How a mesh is turned into points to measure.
struct MeshSampling {
  enum class Kind {
    kAreaUniform,  // random points, uniform over the area: statistics are per unit area
    kVertices,     // the mesh vertices: cheap, but weighted by the tessellation density
  };
  Kind kind = Kind::kAreaUniform;
  // Expected samples per square metre (kAreaUniform). The default, one per 4 cm^2 (about a
  // 2 cm spacing), is finer than the voxels a map is fused with.
  double samples_per_m2 = 2500;
  std::uint64_t seed = 1;  // same mesh, density and seed -> same samples, any thread count
  std::size_t max_samples = 50'000'000;  // more is an error (RESOURCE_EXHAUSTED), not a cap

  Status validate() const;
};

// Points on a mesh. Area-uniform: triangle t gets floor(A_t rho) samples plus one more with
// probability frac(A_t rho) (stratified per triangle, so the total follows the area closely),
// each uniform in the triangle; all randomness comes from a counter-based hash of
// (seed, triangle, sample), so the result does not depend on threading. Errors: invalid mesh,
// invalid sampling, no samples (mesh area times density below one), too many samples.
StatusOr<std::vector<Eigen::Vector3d>> sampleMeshSurface(const TriangleMesh& mesh,
                                                         const MeshSampling& sampling);

// Distances of a sampled mesh to a surface (e.g. a fused map against a ground-truth mesh).
// Errors of the sampled mesh name "from.<field>".
StatusOr<DistanceResult> meshToSurfaceDistance(const TriangleMesh& from,
                                               const SurfaceDistanceIndex& to,
                                               const MeshSampling& sampling = {},
                                               const DistanceOptions& options = {});

struct SymmetricDistance {
  DistanceStatistics a_to_b;  // samples of A measured against B
  DistanceStatistics b_to_a;
  // (a_to_b.mean_abs_m + b_to_a.mean_abs_m) / 2, the symmetric mean surface distance.
  double mean_abs_m = 0;
  // max(a_to_b.max_abs_m, b_to_a.max_abs_m) over the samples: the Hausdorff distance up to
  // the sampling resolution. Only a lower bound when `complete` is false.
  double hausdorff_m = 0;
  // No sample of either side was unmatched. When false, the means cover the matched
  // samples only; see the one-sided unmatched counts.
  bool complete = true;
};

// Symmetric mean surface distance between meshes A and B, both sampled with `sampling`
// (the same seed for both). Per-point values are not kept. Errors name "a.<field>" or
// "b.<field>".
StatusOr<SymmetricDistance> symmetricMeshDistance(const TriangleMesh& a, const TriangleMesh& b,
                                                  const MeshSampling& sampling = {},
                                                  const DistanceOptions& options = {});

// ---------------------------------------------------------------------------------------------
// Points to the fused surface of a TSDF volume (no mesh).

struct TsdfDistanceOptions {
  // Voxels below this weight count as unobserved (as in TsdfVolume::sampleDistance).
  float min_weight = 0;
  // Newton steps towards the zero level set along the interpolated gradient g:
  //   p_{k+1} = p_k - D(p_k) g(p_k) / |g(p_k)|^2,   d = sign(D(p_0)) |p_0 - p_n|.
  // Integrated point and depth measurements store the distance along the viewing ray, which
  // exceeds the Euclidean distance by 1 / cos(incidence), so the raw value D (0 steps) is
  // biased. One step divides by |g| (that factor, as far as the cell's gradient estimates it);
  // the second lands on the fused zero crossing itself, so the result no longer depends on
  // the field's slope, only on where the fused surface is (what a mesh would show). Iteration
  // stops early where the field is unobserved or |g| < 0.5 (flat, saturated or thin parts);
  // such points keep the steps taken so far and are counted in unrefined_count.
  int newton_steps = 2;  // 0 .. 8
  // Points with |d| above this are unmatched. 0 means the volume's truncation_m; larger than
  // truncation_m is an error, since beyond the band distances are unknown.
  double max_distance_m = 0;
  std::vector<double> thresholds_m;  // each <= the effective max_distance_m
  bool keep_per_point = false;

  Status validate() const;  // checks that do not need the volume
};

struct TsdfDistanceResult {
  DistanceStatistics stats;
  std::vector<double> signed_distances_m;  // with keep_per_point; NaN = unmatched / invalid
  std::size_t unrefined_count = 0;         // matched points that got fewer than newton_steps steps
};

// Signed distance of each point to the zero level set of the fused distance field.
//
// D(p) is the trilinear interpolation of the eight voxels around p, as in
// TsdfVolume::sampleDistance, its gradient that of the same trilinear polynomial. A point is
// matched only when all eight voxels are observed (weight > 0 and >= min_weight), the raw
// |D(p)| is below truncation_m (a value at the band's edge is saturated: the surface is at
// least that far) and the final |d| <= max_distance_m.
//
// Accuracy limit: the field only exists inside the truncation band, so a point more than
// about truncation_m - voxel_size from the surface is unmatched, and so is a point in
// unobserved space -- the two cannot be told apart. Inside the band the result is the
// distance to the fused zero crossing along the gradient line, so its error is that of the
// fused surface (sensor noise, weighting, the integrator's discretisation; 1/40 voxel on a
// noise-free plane in the tests) plus, on curved surfaces, the deviation of the gradient line
// from the true normal (second order in curvature times distance). Where the bands of two
// nearby surfaces (thin walls) overlap, the field and so the result are biased; so it is
// behind the surface near the rim of an observed patch, where the band holds distances along
// the rays that hit the rim rather than to the (unobserved) surface straight ahead -- up to
// about one voxel too long in the tests. Use a mesh and SurfaceDistanceIndex for exact
// distances and for points far from the surface.
//
// Errors: empty points, invalid options, thresholds or max_distance_m beyond the band.
StatusOr<TsdfDistanceResult> pointsToTsdfDistance(const TsdfVolume& volume,
                                                  std::span<const Eigen::Vector3d> points_W,
                                                  const TsdfDistanceOptions& options = {});
StatusOr<TsdfDistanceResult> pointsToTsdfDistance(const TsdfVolume& volume,
                                                  std::span<const Eigen::Vector3f> points_W,
                                                  const TsdfDistanceOptions& options = {});

}  // namespace adit::mapping
