// The comparison primitive against exact answers: closest points on a triangle against dense
// sampling, signed distances to a cube (exact box SDF) and an icosphere, hand-computed
// statistics, the BVH against brute force over all triangles, the symmetric distance of
// shifted copies, and the TSDF variant on an integrated plane.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <map>
#include <random>
#include <set>

#include "adit/mapping/compare.hpp"
#include "adit/mapping/integrators.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "support/scenes.hpp"

namespace adit::mapping {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
// Rounding of a distance computed in double from float vertices near unit size.
constexpr double kExactTol = 1e-6;

// ---------------------------------------------------------------------------------------------
// Mesh builders (counter-clockwise seen from outside).

// Axis-aligned cube [-h, h]^3, each face an n x n grid of quads, vertices shared.
TriangleMesh makeCube(double h, int n) {
  TriangleMesh mesh;
  std::map<std::array<int, 3>, std::uint32_t> index;  // lattice coordinates -> vertex
  auto vertex = [&](const std::array<int, 3>& l) {
    const auto [it, fresh] =
        index.try_emplace(l, static_cast<std::uint32_t>(mesh.vertices_W.size()));
    if (fresh) {
      mesh.vertices_W.emplace_back(static_cast<float>(h * (2.0 * l[0] / n - 1)),
                                   static_cast<float>(h * (2.0 * l[1] / n - 1)),
                                   static_cast<float>(h * (2.0 * l[2] / n - 1)));
    }
    return it->second;
  };
  for (int axis = 0; axis < 3; ++axis) {
    for (int side = 0; side < 2; ++side) {
      const int u_axis = (axis + 1) % 3, v_axis = (axis + 2) % 3;
      for (int i = 0; i < n; ++i) {
        for (int j = 0; j < n; ++j) {
          std::array<std::uint32_t, 4> q;
          for (int c = 0; c < 4; ++c) {
            std::array<int, 3> l{};
            l[static_cast<std::size_t>(axis)] = side * n;
            l[static_cast<std::size_t>(u_axis)] = i + ((c == 1 || c == 2) ? 1 : 0);
            l[static_cast<std::size_t>(v_axis)] = j + ((c >= 2) ? 1 : 0);
            q[static_cast<std::size_t>(c)] = vertex(l);
          }
          // (u, v, axis) is right-handed, so u -> v is counter-clockwise seen from +axis.
          if (side == 1) {
            mesh.triangles.push_back({q[0], q[1], q[2]});
            mesh.triangles.push_back({q[0], q[2], q[3]});
          } else {
            mesh.triangles.push_back({q[0], q[2], q[1]});
            mesh.triangles.push_back({q[0], q[3], q[2]});
          }
        }
      }
    }
  }
  return mesh;
}

// Every triangle gets its own three vertices (an STL-like soup).
TriangleMesh toSoup(const TriangleMesh& mesh) {
  TriangleMesh soup;
  for (const auto& t : mesh.triangles) {
    const auto base = static_cast<std::uint32_t>(soup.vertices_W.size());
    for (const std::uint32_t v : t) soup.vertices_W.push_back(mesh.vertices_W[v]);
    soup.triangles.push_back({base, base + 1, base + 2});
  }
  return soup;
}

TriangleMesh makeIcosphere(double radius, int subdivisions) {
  const double phi = (1 + std::sqrt(5.0)) / 2;
  std::vector<Eigen::Vector3d> v = {{-1, phi, 0}, {1, phi, 0}, {-1, -phi, 0}, {1, -phi, 0},
                                    {0, -1, phi}, {0, 1, phi}, {0, -1, -phi}, {0, 1, -phi},
                                    {phi, 0, -1}, {phi, 0, 1}, {-phi, 0, -1}, {-phi, 0, 1}};
  for (auto& p : v) p.normalize();
  std::vector<std::array<std::uint32_t, 3>> f = {
      {0, 11, 5},  {0, 5, 1},  {0, 1, 7},  {0, 7, 10}, {0, 10, 11}, {1, 5, 9}, {5, 11, 4},
      {11, 10, 2}, {10, 7, 6}, {7, 1, 8},  {3, 9, 4},  {3, 4, 2},   {3, 2, 6}, {3, 6, 8},
      {3, 8, 9},   {4, 9, 5},  {2, 4, 11}, {6, 2, 10}, {8, 6, 7},   {9, 8, 1}};
  for (int s = 0; s < subdivisions; ++s) {
    std::map<std::pair<std::uint32_t, std::uint32_t>, std::uint32_t> mid;
    auto midpoint = [&](std::uint32_t a, std::uint32_t b) {
      const auto key = std::minmax(a, b);
      const auto [it, fresh] = mid.try_emplace(key, static_cast<std::uint32_t>(v.size()));
      if (fresh) v.push_back((v[a] + v[b]).normalized());
      return it->second;
    };
    std::vector<std::array<std::uint32_t, 3>> g;
    for (const auto& t : f) {
      const std::uint32_t a = midpoint(t[0], t[1]), b = midpoint(t[1], t[2]),
                          c = midpoint(t[2], t[0]);
      g.push_back({t[0], a, c});
      g.push_back({t[1], b, a});
      g.push_back({t[2], c, b});
      g.push_back({a, b, c});
    }
    f = std::move(g);
  }
  TriangleMesh mesh;
  for (const auto& p : v) mesh.vertices_W.push_back((p * radius).cast<float>());
  mesh.triangles = f;
  return mesh;
}

// Grid over [x0, x0 + size] x [y0, y0 + size] at height z(x, y), normal towards +z.
template <class Height>
TriangleMesh makeHeightField(double x0, double y0, double size, int n, Height&& z) {
  TriangleMesh mesh;
  for (int j = 0; j <= n; ++j)
    for (int i = 0; i <= n; ++i) {
      const double x = x0 + size * i / n, y = y0 + size * j / n;
      mesh.vertices_W.emplace_back(static_cast<float>(x), static_cast<float>(y),
                                   static_cast<float>(z(x, y)));
    }
  auto id = [&](int i, int j) { return static_cast<std::uint32_t>(j * (n + 1) + i); };
  for (int j = 0; j < n; ++j)
    for (int i = 0; i < n; ++i) {
      mesh.triangles.push_back({id(i, j), id(i + 1, j), id(i + 1, j + 1)});
      mesh.triangles.push_back({id(i, j), id(i + 1, j + 1), id(i, j + 1)});
    }
  return mesh;
}

double boxSdf(const Eigen::Vector3d& p, double h) {
  const Eigen::Vector3d q = p.cwiseAbs() - Eigen::Vector3d::Constant(h);
  return q.cwiseMax(0.0).norm() + std::min(q.maxCoeff(), 0.0);
}

bool isVertexRegion(TriangleRegion r) {
  return r == TriangleRegion::kVertexA || r == TriangleRegion::kVertexB ||
         r == TriangleRegion::kVertexC;
}

SurfaceDistanceIndex buildIndex(const TriangleMesh& mesh) {
  auto index = SurfaceDistanceIndex::build(mesh);
  EXPECT_TRUE(index.isOk()) << index.status().toString();
  return std::move(index).value();
}

// ---------------------------------------------------------------------------------------------
// Closest point on a triangle.

// Minimum distance from p to a dense barycentric lattice on the triangle (the oracle).
double denseTriangleDistance(const Eigen::Vector3d& p, const Eigen::Vector3d& a,
                             const Eigen::Vector3d& b, const Eigen::Vector3d& c, int n) {
  double best = std::numeric_limits<double>::infinity();
  for (int i = 0; i <= n; ++i)
    for (int j = 0; i + j <= n; ++j) {
      const double v = static_cast<double>(i) / n, w = static_cast<double>(j) / n;
      best = std::min(best, (p - (a + v * (b - a) + w * (c - a))).norm());
    }
  return best;
}

TEST(CompareTriangleTest, ClosestPointInAllSevenRegionsMatchesDenseSampling) {
  const Eigen::Vector3d a(0.1, -0.2, 0.05), b(1.3, 0.1, -0.1), c(0.4, 0.9, 0.3);
  const Eigen::Vector3d n = (b - a).cross(c - a).normalized();
  const Eigen::Vector3d centroid = (a + b + c) / 3;
  // Away from a feature, in the triangle's plane.
  auto outward = [&](const Eigen::Vector3d& p) { return (p - centroid).normalized(); };
  auto edgeOut = [&](const Eigen::Vector3d& p0, const Eigen::Vector3d& p1) {
    const Eigen::Vector3d e = (p1 - p0).normalized();
    Eigen::Vector3d out = e.cross(n);  // in plane, perpendicular to the edge
    if (out.dot(centroid - p0) > 0) out = -out;
    return out;
  };
  struct Case {
    Eigen::Vector3d p;
    TriangleRegion region;
  };
  const std::vector<Case> cases = {
      {centroid + 0.4 * n, TriangleRegion::kFace},
      {centroid - 0.7 * n, TriangleRegion::kFace},
      {0.5 * (a + b) + 0.3 * edgeOut(a, b) + 0.2 * n, TriangleRegion::kEdgeAB},
      {0.5 * (b + c) + 0.3 * edgeOut(b, c) - 0.1 * n, TriangleRegion::kEdgeBC},
      {0.5 * (c + a) + 0.3 * edgeOut(c, a) + 0.5 * n, TriangleRegion::kEdgeCA},
      {a + 0.4 * outward(a) + 0.2 * n, TriangleRegion::kVertexA},
      {b + 0.4 * outward(b) - 0.3 * n, TriangleRegion::kVertexB},
      {c + 0.4 * outward(c) + 0.1 * n, TriangleRegion::kVertexC},
  };
  constexpr int kLattice = 300;
  const double lattice_step = std::max({(b - a).norm(), (c - a).norm()}) / kLattice;
  std::set<TriangleRegion> seen;
  for (const Case& k : cases) {
    const TriangleClosestPoint cp = closestPointOnTriangle(k.p, a, b, c);
    EXPECT_EQ(cp.region, k.region);
    seen.insert(cp.region);
    const double exact = (k.p - cp.point).norm();
    const double dense = denseTriangleDistance(k.p, a, b, c, kLattice);
    // The lattice is a subset of the triangle: never closer; and at most one step farther.
    EXPECT_GE(dense, exact - 1e-12);
    EXPECT_LE(dense, exact + lattice_step);
    const Eigen::Vector3d& u = cp.barycentric;
    EXPECT_NEAR(u.sum(), 1.0, 1e-12);
    EXPECT_GE(u.minCoeff(), 0.0);
    EXPECT_LT((u[0] * a + u[1] * b + u[2] * c - cp.point).norm(), 1e-12);
  }
  EXPECT_EQ(seen.size(), 7u);

  // Random queries around the triangle, every one against the oracle.
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> box(-1.0, 2.0);
  for (int q = 0; q < 300; ++q) {
    const Eigen::Vector3d p(box(rng), box(rng), box(rng) - 0.5);
    const TriangleClosestPoint cp = closestPointOnTriangle(p, a, b, c);
    const double exact = (p - cp.point).norm();
    const double dense = denseTriangleDistance(p, a, b, c, 120);
    EXPECT_GE(dense, exact - 1e-12);
    EXPECT_LE(dense, exact + 2.5 * lattice_step);
  }
}

TEST(CompareTriangleTest, DegenerateTriangleIsItsEdges) {
  const Eigen::Vector3d a(0, 0, 0), b(2, 0, 0), c(1, 0, 0);  // collinear
  const TriangleClosestPoint cp = closestPointOnTriangle(Eigen::Vector3d(0.5, 1, 0), a, b, c);
  EXPECT_TRUE(cp.point.isApprox(Eigen::Vector3d(0.5, 0, 0)));
  EXPECT_TRUE(cp.barycentric.allFinite());
  const TriangleClosestPoint end = closestPointOnTriangle(Eigen::Vector3d(3, 1, 0), a, b, c);
  EXPECT_TRUE(end.point.isApprox(b));
  EXPECT_EQ(end.region, TriangleRegion::kVertexB);
  const Eigen::Vector3d p(0.2, 0.3, 0.4);
  const TriangleClosestPoint point = closestPointOnTriangle(p, a, a, a);
  EXPECT_TRUE(point.point.isApprox(a));
}

// ---------------------------------------------------------------------------------------------
// Signed distances to closed meshes.

TEST(CompareSignedDistanceTest, CubeMatchesExactBoxDistanceAtFacesEdgesAndCorners) {
  constexpr double kHalf = 0.5;
  const TriangleMesh cube = makeCube(kHalf, 2);
  const SurfaceDistanceIndex index = buildIndex(cube);
  EXPECT_EQ(index.triangleCount(), 6u * 2 * 2 * 2);
  EXPECT_EQ(index.degenerateTriangleCount(), 0u);

  std::vector<Eigen::Vector3d> points;
  std::mt19937 rng(3);
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  for (int k = 0; k < 1500; ++k) points.emplace_back(u(rng), u(rng), u(rng));
  // Where a face-normal sign goes wrong: just outside and inside edges and corners, and on the
  // diagonals through the mesh vertices of the face grids.
  for (const double e : {1e-3, 0.05, 0.3}) {
    for (const double s : {1.0, -1.0}) {
      points.emplace_back(s * (kHalf + e), kHalf + e, kHalf + e);
      points.emplace_back(kHalf + e, s * (kHalf + e), 0.1);
      points.emplace_back(s * (kHalf - e), kHalf - e, -(kHalf - e));
      points.emplace_back(kHalf - e, s * (kHalf - e), 0.0);
      points.emplace_back(kHalf + e, 0.0, 0.0);  // over a face-grid vertex
      points.emplace_back(kHalf - e, 0.0, s * kHalf * 0.5);
    }
  }
  for (const Eigen::Vector3d& p : points) {
    const auto hit = index.closest(p);
    ASSERT_TRUE(hit.has_value());
    EXPECT_NEAR(hit->signed_distance_m, boxSdf(p, kHalf), kExactTol) << p.transpose();
  }

  // A triangle soup of the same cube gives the same answers (vertices are welded).
  const SurfaceDistanceIndex soup = buildIndex(toSoup(cube));
  for (const Eigen::Vector3d& p : points)
    EXPECT_NEAR(soup.closest(p)->signed_distance_m, boxSdf(p, kHalf), kExactTol) << p.transpose();

  // Reversed orientation: inside and outside swap, also at the (now concave) edges.
  TriangleMesh flipped = cube;
  for (auto& t : flipped.triangles) std::swap(t[1], t[2]);
  const SurfaceDistanceIndex inverted = buildIndex(flipped);
  for (const Eigen::Vector3d& p : points)
    EXPECT_NEAR(inverted.closest(p)->signed_distance_m, -boxSdf(p, kHalf), kExactTol)
        << p.transpose();
}

// A regular tetrahedron: its edges are sharp (dihedral 70.5 deg, face normals 109.5 deg apart),
// so outside an edge or a vertex the closest face's own normal often gives the wrong sign --
// the case the pseudonormals exist for.
TEST(CompareSignedDistanceTest, SharpTetrahedronSignIsExactNearEdgesAndVertices) {
  const std::vector<Eigen::Vector3d> v = {
      {0.5, 0.5, 0.5}, {0.5, -0.5, -0.5}, {-0.5, 0.5, -0.5}, {-0.5, -0.5, 0.5}};
  TriangleMesh tetra;
  for (const auto& p : v) tetra.vertices_W.push_back(p.cast<float>());
  for (const auto& f :
       std::vector<std::array<std::uint32_t, 3>>{{0, 1, 2}, {0, 1, 3}, {0, 2, 3}, {1, 2, 3}}) {
    const Eigen::Vector3d n = (v[f[1]] - v[f[0]]).cross(v[f[2]] - v[f[0]]);
    // Counter-clockwise from outside: the normal points away from the centre (the origin).
    tetra.triangles.push_back(n.dot(v[f[0]]) > 0 ? f
                                                 : std::array<std::uint32_t, 3>{f[0], f[2], f[1]});
  }
  // Oracle: unsigned distance by brute force, sign by the convex inside test.
  auto oracle = [&](const Eigen::Vector3d& p) {
    double d = std::numeric_limits<double>::infinity();
    bool inside = true;
    for (const auto& t : tetra.triangles) {
      const Eigen::Vector3d a = v[t[0]], b = v[t[1]], c = v[t[2]];
      d = std::min(d, (p - closestPointOnTriangle(p, a, b, c).point).norm());
      inside = inside && (b - a).cross(c - a).dot(p - a) < 0;
    }
    return inside ? -d : d;
  };
  std::vector<Eigen::Vector3d> points;
  std::mt19937 rng(13);
  std::uniform_real_distribution<double> u(-1.0, 1.0), small(-0.08, 0.08);
  for (int k = 0; k < 500; ++k) points.emplace_back(u(rng), u(rng), u(rng));
  for (int k = 0; k < 500; ++k) {
    const std::size_t i = static_cast<std::size_t>(k) % 4,
                      j = (i + 1 + static_cast<std::size_t>(k / 4) % 3) % 4;
    const Eigen::Vector3d feature = (k % 2) ? v[i] : (v[i] + v[j]) / 2;  // vertex or edge midpoint
    points.push_back(feature + Eigen::Vector3d(small(rng), small(rng), small(rng)));
  }
  TriangleMesh flipped = tetra;
  for (auto& t : flipped.triangles) std::swap(t[1], t[2]);
  const SurfaceDistanceIndex index = buildIndex(tetra);
  const SurfaceDistanceIndex inverted = buildIndex(flipped);
  const SurfaceDistanceIndex soup = buildIndex(toSoup(tetra));  // needs the vertex welding
  int outside_near_feature = 0;
  for (const Eigen::Vector3d& p : points) {
    const double truth = oracle(p);
    EXPECT_NEAR(index.closest(p)->signed_distance_m, truth, kExactTol) << p.transpose();
    EXPECT_NEAR(inverted.closest(p)->signed_distance_m, -truth, kExactTol) << p.transpose();
    EXPECT_NEAR(soup.closest(p)->signed_distance_m, truth, kExactTol) << p.transpose();
    if (truth > 0 && index.closest(p)->region != TriangleRegion::kFace) ++outside_near_feature;
  }
  EXPECT_GT(outside_near_feature, 200);
}

TEST(CompareSignedDistanceTest, IcosphereMatchesAnalyticSphere) {
  constexpr double kRadius = 1.0;
  const TriangleMesh sphere = makeIcosphere(kRadius, 3);  // 1280 triangles, inscribed
  const SurfaceDistanceIndex index = buildIndex(sphere);
  // The inscribed mesh lies at most its sagitta inside the sphere (edges ~4.7 deg of arc).
  constexpr double kSagitta = 0.006;
  std::mt19937 rng(11);
  std::uniform_real_distribution<double> u(-1.6, 1.6);
  int checked_inside = 0, checked_outside = 0;
  for (int k = 0; k < 2000; ++k) {
    const Eigen::Vector3d p(u(rng), u(rng), u(rng));
    const double analytic = p.norm() - kRadius;
    const auto hit = index.closest(p);
    ASSERT_TRUE(hit.has_value());
    // The mesh is inside the sphere: the mesh distance exceeds the sphere's by [0, sagitta].
    EXPECT_GE(hit->signed_distance_m, analytic - kExactTol);
    EXPECT_LE(hit->signed_distance_m, analytic + kSagitta);
    if (std::abs(analytic) > 2 * kSagitta) {
      EXPECT_EQ(hit->signed_distance_m < 0, analytic < 0) << p.transpose();
      (analytic < 0 ? checked_inside : checked_outside)++;
    }
  }
  EXPECT_GT(checked_inside, 100);
  EXPECT_GT(checked_outside, 100);
  // Outside, on the rays through the mesh vertices, the closest point is the vertex (every
  // other vertex w has (w - v) . v <= 0): exact distances in vertex regions.
  for (std::size_t v = 0; v < sphere.vertices_W.size(); v += 37) {
    const Eigen::Vector3d dir = sphere.vertices_W[v].cast<double>().normalized();
    for (const double r : {1.001, 1.01, 1.5}) {
      const auto hit = index.closest(dir * r);
      EXPECT_TRUE(isVertexRegion(hit->region));
      EXPECT_NEAR(hit->signed_distance_m, r - sphere.vertices_W[v].cast<double>().norm(),
                  kExactTol);
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Statistics.

TEST(CompareStatisticsTest, HandComputedValues) {
  // d = {1, -2, 3, -4, 5} cm, plus 3 unmatched and 1 invalid point.
  const std::vector<double> d = {0.01, -0.02, 0.03, -0.04, 0.05};
  const std::vector<double> thresholds = {0.025, 0.05};
  const auto st = summarizeDistances(d, 3, 1, thresholds);
  ASSERT_TRUE(st.isOk()) << st.status().toString();
  EXPECT_EQ(st->matched_count, 5u);
  EXPECT_EQ(st->unmatched_count, 3u);
  EXPECT_EQ(st->invalid_count, 1u);
  EXPECT_EQ(st->validCount(), 8u);
  constexpr double kTol = 1e-15;
  EXPECT_NEAR(st->mean_signed_m, 0.006, kTol);                  // 3 cm / 5
  EXPECT_NEAR(st->mean_abs_m, 0.03, kTol);                      // 15 cm / 5
  EXPECT_NEAR(st->rms_m, 0.01 * std::sqrt(11.0), kTol);         // (1+4+9+16+25)/5 = 11
  EXPECT_NEAR(st->std_m, 0.01 * std::sqrt(11.0 - 0.36), kTol);  // 11 - 0.6^2
  EXPECT_DOUBLE_EQ(st->min_signed_m, -0.04);
  EXPECT_DOUBLE_EQ(st->max_signed_m, 0.05);
  EXPECT_DOUBLE_EQ(st->max_abs_m, 0.05);
  // |d| sorted = 1, 2, 3, 4, 5 cm; h = 4 p.
  EXPECT_NEAR(st->p50_abs_m, 0.03, kTol);    // h = 2
  EXPECT_NEAR(st->p90_abs_m, 0.046, kTol);   // h = 3.6: 4 + 0.6
  EXPECT_NEAR(st->p95_abs_m, 0.048, kTol);   // h = 3.8
  EXPECT_NEAR(st->p99_abs_m, 0.0496, kTol);  // h = 3.96
  ASSERT_EQ(st->within.size(), 2u);
  EXPECT_EQ(st->within[0].count, 2u);                // 1 and 2 cm
  EXPECT_DOUBLE_EQ(st->within[0].share, 2.0 / 8.0);  // unmatched count as not within
  EXPECT_EQ(st->within[1].count, 5u);                // inclusive
  EXPECT_DOUBLE_EQ(st->within[1].share, 5.0 / 8.0);

  // One value: every percentile is that value.
  const auto one = summarizeDistances(std::vector<double>{-0.2}, 0, 0);
  ASSERT_TRUE(one.isOk());
  EXPECT_DOUBLE_EQ(one->p50_abs_m, 0.2);
  EXPECT_DOUBLE_EQ(one->p99_abs_m, 0.2);
  EXPECT_DOUBLE_EQ(one->std_m, 0.0);

  // No matched point: counts and shares, NaN statistics.
  const auto none = summarizeDistances({}, 4, 0, thresholds);
  ASSERT_TRUE(none.isOk());
  EXPECT_EQ(none->matched_count, 0u);
  EXPECT_TRUE(std::isnan(none->mean_abs_m));
  EXPECT_TRUE(std::isnan(none->p50_abs_m));
  EXPECT_DOUBLE_EQ(none->within[0].share, 0.0);

  // A large common offset does not destroy the standard deviation (two-pass).
  std::vector<double> offset(1000);
  for (std::size_t i = 0; i < offset.size(); ++i) offset[i] = 1000.0 + ((i % 2) ? 1e-3 : -1e-3);
  const auto off = summarizeDistances(offset, 0, 0);
  EXPECT_NEAR(off->std_m, 1e-3, 1e-9);

  const auto bad = summarizeDistances(std::vector<double>{0.1, kNaN}, 0, 0);
  EXPECT_EQ(bad.status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(bad.status().field(), "signed_distances_m");
  const auto bad_threshold = summarizeDistances(d, 0, 0, std::vector<double>{-0.1});
  EXPECT_EQ(bad_threshold.status().field(), "thresholds_m");
}

// ---------------------------------------------------------------------------------------------
// Index against brute force.

TEST(SurfaceDistanceIndexTest, MatchesBruteForceOverAllTrianglesOnRandomQueries) {
  // A bumpy height field plus a soup of random triangles of very different sizes.
  TriangleMesh mesh = makeHeightField(
      -1, -1, 2, 24, [](double x, double y) { return 0.2 * std::sin(3 * x) * std::cos(2 * y); });
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> u(-1.2, 1.2);
  std::uniform_real_distribution<double> size(0.001, 0.6);
  for (int t = 0; t < 300; ++t) {
    const Eigen::Vector3d c(u(rng), u(rng), u(rng));
    const double s = size(rng);
    const auto base = static_cast<std::uint32_t>(mesh.vertices_W.size());
    for (int k = 0; k < 3; ++k)
      mesh.vertices_W.push_back((c + s * Eigen::Vector3d(u(rng), u(rng), u(rng))).cast<float>());
    mesh.triangles.push_back({base, base + 1, base + 2});
  }
  const SurfaceDistanceIndex index = buildIndex(mesh);
  ASSERT_EQ(index.triangleCount() + index.degenerateTriangleCount(), mesh.triangleCount());

  auto corner = [&](std::uint32_t v) { return mesh.vertices_W[v].cast<double>(); };
  std::uniform_real_distribution<double> q(-2.0, 2.0);
  for (const double max_distance : {std::numeric_limits<double>::infinity(), 0.15}) {
    for (int k = 0; k < 1500; ++k) {
      const Eigen::Vector3d p(q(rng), q(rng), q(rng));
      double best_d2 = std::numeric_limits<double>::infinity();
      std::uint32_t best_t = 0;
      Eigen::Vector3d best_point = Eigen::Vector3d::Zero();
      for (std::size_t t = 0; t < mesh.triangles.size(); ++t) {
        const auto& tri = mesh.triangles[t];
        const auto cp = closestPointOnTriangle(p, corner(tri[0]), corner(tri[1]), corner(tri[2]));
        const double d2 = (p - cp.point).squaredNorm();
        if (d2 < best_d2) {
          best_d2 = d2;
          best_t = static_cast<std::uint32_t>(t);
          best_point = cp.point;
        }
      }
      const auto hit = index.closest(p, max_distance);
      const bool within = std::sqrt(best_d2) <= max_distance;
      ASSERT_EQ(hit.has_value(), within) << p.transpose();
      if (!hit) continue;
      EXPECT_NEAR(std::abs(hit->signed_distance_m), std::sqrt(best_d2), 1e-12);
      EXPECT_EQ(hit->triangle, best_t);
      EXPECT_LT((hit->closest_W - best_point).norm(), 1e-12);
    }
  }
}

TEST(SurfaceDistanceIndexTest, BuildRejectsMalformedMeshes) {
  TriangleMesh empty;
  EXPECT_EQ(SurfaceDistanceIndex::build(empty).status().field(), "mesh.triangles");

  TriangleMesh bad_index = makeCube(1, 1);
  bad_index.triangles[3][1] = 1000;
  const auto s1 = SurfaceDistanceIndex::build(bad_index);
  EXPECT_EQ(s1.status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(s1.status().field(), "mesh.triangles");

  TriangleMesh nan_vertex = makeCube(1, 1);
  nan_vertex.vertices_W[2].y() = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ(SurfaceDistanceIndex::build(nan_vertex).status().field(), "mesh.vertices_W");

  TriangleMesh flat;
  flat.vertices_W = {{0, 0, 0}, {1, 0, 0}, {2, 0, 0}};
  flat.triangles = {{0, 1, 2}, {0, 0, 1}};
  EXPECT_EQ(SurfaceDistanceIndex::build(flat).status().field(), "mesh.triangles");

  // Degenerate triangles among good ones are left out and counted.
  TriangleMesh mixed = makeCube(1, 1);
  mixed.triangles.push_back({0, 0, 1});
  const SurfaceDistanceIndex index = buildIndex(mixed);
  EXPECT_EQ(index.degenerateTriangleCount(), 1u);
  EXPECT_EQ(index.triangleCount(), 12u);
  EXPECT_TRUE(index.boundsMin().isApprox(Eigen::Vector3d::Constant(-1)));
  EXPECT_TRUE(index.boundsMax().isApprox(Eigen::Vector3d::Constant(1)));
}

// ---------------------------------------------------------------------------------------------
// Points and meshes to a surface.

TEST(SurfaceDistanceTest, PointsCountUnmatchedAndInvalidAndKeepPerPointValues) {
  const SurfaceDistanceIndex plane =
      buildIndex(makeHeightField(0, 0, 1, 4, [](double, double) { return 0.0; }));
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const std::vector<Eigen::Vector3f> points = {{0.5f, 0.5f, 0.02f},
                                               {0.2f, 0.7f, -0.01f},
                                               {0.5f, 0.5f, 0.5f},
                                               {nan, 0, 0},
                                               {0.3f, 0.3f, 0.04f}};
  DistanceOptions options;
  options.max_distance_m = 0.1;
  options.thresholds_m = {0.03};
  options.keep_per_point = true;
  const auto r = pointsToSurfaceDistance(plane, std::span<const Eigen::Vector3f>(points), options);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_EQ(r->stats.matched_count, 3u);
  EXPECT_EQ(r->stats.unmatched_count, 1u);
  EXPECT_EQ(r->stats.invalid_count, 1u);
  ASSERT_EQ(r->signed_distances_m.size(), points.size());
  EXPECT_NEAR(r->signed_distances_m[0], 0.02, 1e-7);
  EXPECT_NEAR(r->signed_distances_m[1], -0.01, 1e-7);
  EXPECT_TRUE(std::isnan(r->signed_distances_m[2]));
  EXPECT_TRUE(std::isnan(r->signed_distances_m[3]));
  EXPECT_NEAR(r->stats.mean_signed_m, (0.02 - 0.01 + 0.04) / 3, 1e-7);
  EXPECT_EQ(r->stats.within[0].count, 2u);
  EXPECT_DOUBLE_EQ(r->stats.within[0].share, 2.0 / 4.0);

  // Errors name the field.
  EXPECT_EQ(pointsToSurfaceDistance(plane, std::span<const Eigen::Vector3f>()).status().field(),
            "points_W");
  DistanceOptions beyond = options;
  beyond.thresholds_m = {0.2};
  EXPECT_EQ(pointsToSurfaceDistance(plane, std::span<const Eigen::Vector3f>(points), beyond)
                .status()
                .field(),
            "thresholds_m");
  DistanceOptions zero = options;
  zero.max_distance_m = 0;
  EXPECT_EQ(pointsToSurfaceDistance(plane, std::span<const Eigen::Vector3f>(points), zero)
                .status()
                .field(),
            "max_distance_m");
}

TEST(SurfaceDistanceTest, AreaSamplingIsDeterministicAndUniform) {
  // Two triangles of area 0.5 and 0.125 m^2.
  TriangleMesh mesh;
  mesh.vertices_W = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {2, 0, 0}, {2.5f, 0, 0}, {2, 0.5f, 0}};
  mesh.triangles = {{0, 1, 2}, {3, 4, 5}};
  MeshSampling sampling;
  sampling.samples_per_m2 = 40000;
  sampling.seed = 42;
  const auto s1 = sampleMeshSurface(mesh, sampling);
  const auto s2 = sampleMeshSurface(mesh, sampling);
  ASSERT_TRUE(s1.isOk()) << s1.status().toString();
  ASSERT_EQ(s1->size(), s2->size());
  EXPECT_TRUE(*s1 == *s2);
  EXPECT_NEAR(static_cast<double>(s1->size()), 0.625 * 40000, 2.0);  // stratified per triangle
  std::size_t in_small = 0, lower_left = 0;
  for (const auto& p : *s1) {
    if (p.x() >= 2) ++in_small;
    EXPECT_LT(std::abs(p.z()), 1e-12);
    // Inside their triangle.
    if (p.x() < 2) {
      EXPECT_GE(p.x(), -1e-12);
      EXPECT_GE(p.y(), -1e-12);
      EXPECT_LE(p.x() + p.y(), 1 + 1e-12);
      if (p.x() + p.y() < 0.5) ++lower_left;  // a quarter of the big triangle's area
    }
  }
  EXPECT_NEAR(static_cast<double>(in_small), 0.125 * 40000, 1.0);
  EXPECT_NEAR(static_cast<double>(lower_left) / (0.5 * 40000), 0.25, 0.015);
  sampling.seed = 43;
  EXPECT_FALSE(*sampleMeshSurface(mesh, sampling) == *s1);

  sampling.samples_per_m2 = 1e-3;
  EXPECT_EQ(sampleMeshSurface(mesh, sampling).status().field(), "samples_per_m2");
  sampling.samples_per_m2 = 1e12;
  EXPECT_EQ(sampleMeshSurface(mesh, sampling).status().code(), StatusCode::kResourceExhausted);
  sampling.kind = MeshSampling::Kind::kVertices;
  EXPECT_EQ(sampleMeshSurface(mesh, sampling)->size(), 6u);
}

TEST(SymmetricMeshDistanceTest, SelfIsZeroAndShiftedCopyIsTheShift) {
  const TriangleMesh a = makeHeightField(0, 0, 1, 10, [](double, double) { return 0.0; });
  const auto self = symmetricMeshDistance(a, a);
  ASSERT_TRUE(self.isOk()) << self.status().toString();
  EXPECT_LT(self->mean_abs_m, 1e-12);
  EXPECT_LT(self->hausdorff_m, 1e-12);
  EXPECT_TRUE(self->complete);
  EXPECT_GT(self->a_to_b.matched_count, 2000u);

  constexpr double kShift = 0.03;
  TriangleMesh b = a;
  for (auto& v : b.vertices_W) v.z() += static_cast<float>(kShift);
  const double shift = static_cast<double>(static_cast<float>(kShift));  // as stored
  const auto d = symmetricMeshDistance(a, b);
  ASSERT_TRUE(d.isOk()) << d.status().toString();
  EXPECT_NEAR(d->mean_abs_m, shift, 1e-9);
  EXPECT_NEAR(d->hausdorff_m, shift, 1e-9);
  EXPECT_NEAR(d->a_to_b.mean_signed_m, -shift, 1e-9);  // A lies below B, behind its normal
  EXPECT_NEAR(d->b_to_a.mean_signed_m, shift, 1e-9);
  EXPECT_NEAR(d->a_to_b.std_m, 0.0, 1e-9);
  EXPECT_NEAR(d->b_to_a.p99_abs_m, shift, 1e-9);

  // A shifted closed mesh: sampled by vertices with a gate, both directions see the shift.
  const TriangleMesh cube = makeCube(0.5, 4);
  TriangleMesh moved = cube;
  for (auto& v : moved.vertices_W) v.x() += 0.01f;
  MeshSampling vertices;
  vertices.kind = MeshSampling::Kind::kVertices;
  DistanceOptions gate;
  gate.max_distance_m = 0.005;  // the moved side faces are 0 away, the x faces 1 cm
  gate.thresholds_m = {0.001};
  const auto c = symmetricMeshDistance(cube, moved, vertices, gate);
  ASSERT_TRUE(c.isOk());
  EXPECT_FALSE(c->complete);
  EXPECT_GT(c->a_to_b.unmatched_count, 0u);

  // Errors say which mesh.
  TriangleMesh broken = a;
  broken.triangles[0][0] = 99999;
  EXPECT_EQ(symmetricMeshDistance(a, broken).status().field(), "b.triangles");
  EXPECT_EQ(symmetricMeshDistance(broken, a).status().field(), "a.triangles");
}

TEST(SurfaceDistanceTest, MeshToSurfaceOnSphereFollowsRadiusDifference) {
  // Area samples of a sphere of radius 1.1 against one of radius 1.0: ~ +0.1 everywhere.
  const SurfaceDistanceIndex inner = buildIndex(makeIcosphere(1.0, 3));
  MeshSampling sampling;
  sampling.samples_per_m2 = 200;
  DistanceOptions options;
  options.thresholds_m = {0.11};
  const auto r = meshToSurfaceDistance(makeIcosphere(1.1, 3), inner, sampling, options);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_GT(r->stats.matched_count, 2000u);
  EXPECT_GT(r->stats.min_signed_m, 0.09);
  EXPECT_LT(r->stats.max_signed_m, 0.11);
  EXPECT_DOUBLE_EQ(r->stats.within[0].share, 1.0);
}

// ---------------------------------------------------------------------------------------------
// The TSDF variant.

TEST(TsdfDistanceTest, IntegratedPlaneGivesAnalyticDistanceInsideTheBand) {
  VolumeConfig config;
  config.voxel_size_m = 0.02;
  config.truncation_m = 0.08;
  config.track_moments = false;
  TsdfVolume volume(config);
  // A sensor 1 m above the plane z = 0 scans a 1 m x 1 m patch (incidence up to ~35 deg).
  const Eigen::Isometry3d T_W_S(Eigen::Translation3d(0, 0, 1));
  std::vector<Eigen::Vector3f> scan_S;
  for (int i = -100; i <= 100; ++i)
    for (int j = -100; j <= 100; ++j)
      scan_S.emplace_back(static_cast<float>(i * 0.005), static_cast<float>(j * 0.005), -1.0f);
  PointIntegrationOptions integration;
  integration.weights.drop_off = false;
  ASSERT_TRUE(integratePoints(volume, T_W_S, Eigen::Vector3d::Zero(), scan_S, integration).isOk());

  std::vector<Eigen::Vector3d> queries;
  std::mt19937 rng(9);
  std::uniform_real_distribution<double> xy(-0.3, 0.3), z(-0.05, 0.05);
  for (int k = 0; k < 3000; ++k) queries.emplace_back(xy(rng), xy(rng), z(rng));
  // Named tolerances. Raw (0 steps): the distance along the rays, up to 1 / cos(35 deg) too
  // long. One step: divided by the cell's gradient norm, which the fused field estimates to a
  // few per cent. Two steps: on the fused zero crossing, which for a noise-free plane is exact
  // up to the integrator's discretisation (measured: 0.14 mm max, 0.08 mm RMS).
  constexpr double kMinRawErrorM = 0.002;
  constexpr double kOneStepTolM = 0.0015;
  constexpr double kTwoStepTolM = 0.0005;  // 1/40 voxel
  std::array<double, 3> max_error{};
  std::array<std::size_t, 3> unrefined{};
  std::vector<double> raw;
  for (int steps = 0; steps <= 2; ++steps) {
    TsdfDistanceOptions options;
    options.keep_per_point = true;
    options.newton_steps = steps;
    const auto r = pointsToTsdfDistance(volume, queries, options);
    ASSERT_TRUE(r.isOk()) << r.status().toString();
    EXPECT_EQ(r->stats.matched_count, queries.size());
    unrefined[static_cast<std::size_t>(steps)] = r->unrefined_count;
    for (std::size_t k = 0; k < queries.size(); ++k) {
      const double e = std::abs(r->signed_distances_m[k] - queries[k].z());
      max_error[static_cast<std::size_t>(steps)] =
          std::max(max_error[static_cast<std::size_t>(steps)], e);
    }
    if (steps == 0) raw = r->signed_distances_m;
  }
  EXPECT_GT(max_error[0], kMinRawErrorM);
  EXPECT_LT(max_error[1], kOneStepTolM);
  EXPECT_LT(max_error[2], kTwoStepTolM);
  EXPECT_EQ(unrefined[1] + unrefined[2], 0u);
  RecordProperty("max_error_raw_um", static_cast<int>(max_error[0] * 1e6));
  RecordProperty("max_error_two_steps_um", static_cast<int>(max_error[2] * 1e6));
  // The raw value is TsdfVolume::sampleDistance.
  for (std::size_t k = 0; k < queries.size(); k += 7) {
    const auto reference = volume.sampleDistance(queries[k]);
    ASSERT_TRUE(reference.has_value());
    EXPECT_NEAR(raw[k], *reference, 1e-9);
  }

  // Outside the band, in unobserved space and NaN: counted, not measured.
  const std::vector<Eigen::Vector3d> others = {
      {0, 0, 0.3}, {0, 0, -0.3}, {5, 5, 0}, {kNaN, 0, 0}, {0.1, 0.1, 0.01}};
  TsdfDistanceOptions options;
  options.thresholds_m = {0.02};
  const auto r = pointsToTsdfDistance(volume, others, options);
  ASSERT_TRUE(r.isOk());
  EXPECT_EQ(r->stats.matched_count, 1u);
  EXPECT_EQ(r->stats.unmatched_count, 3u);
  EXPECT_EQ(r->stats.invalid_count, 1u);
  EXPECT_DOUBLE_EQ(r->stats.within[0].share, 0.25);

  TsdfDistanceOptions too_far;
  too_far.max_distance_m = 0.5;
  EXPECT_EQ(pointsToTsdfDistance(volume, others, too_far).status().field(), "max_distance_m");
  TsdfDistanceOptions threshold_beyond;
  threshold_beyond.thresholds_m = {0.1};
  EXPECT_EQ(pointsToTsdfDistance(volume, others, threshold_beyond).status().field(),
            "thresholds_m");
  EXPECT_EQ(pointsToTsdfDistance(volume, std::span<const Eigen::Vector3d>()).status().field(),
            "points_W");
  TsdfDistanceOptions bad_steps;
  bad_steps.newton_steps = -1;
  EXPECT_EQ(pointsToTsdfDistance(volume, others, bad_steps).status().field(), "newton_steps");
}

TEST(TsdfDistanceTest, IntegratedSphereCapFollowsRadialDistance) {
  VolumeConfig config;
  config.voxel_size_m = 0.02;
  config.truncation_m = 0.08;
  config.track_moments = false;
  TsdfVolume volume(config);
  // A sensor 1.5 m from the centre of a 0.5 m sphere scans the cap facing it.
  const test::SphereShape sphere(Eigen::Vector3d::Zero(), 0.5);
  const Eigen::Vector3d origin_W(0, 0, 1.5);
  std::vector<Eigen::Vector3f> scan_S;
  for (int i = -150; i <= 150; ++i)
    for (int j = -150; j <= 150; ++j) {
      const Eigen::Vector3d dir = Eigen::Vector3d(i * 0.0012, j * 0.0012, -1).normalized();
      if (const auto t = sphere.intersect(origin_W, dir))
        scan_S.push_back((dir * *t).cast<float>());
    }
  PointIntegrationOptions integration;
  integration.weights.drop_off = false;
  const Eigen::Isometry3d T_W_S{Eigen::Translation3d(origin_W)};
  ASSERT_TRUE(integratePoints(volume, T_W_S, Eigen::Vector3d::Zero(), scan_S, integration).isOk());

  // Query points within 20 deg of the pole, inside the band. The scan covers the cap to
  // ~24 deg; behind the surface beyond it the band holds distances along rays that hit the
  // rim, and the result overestimates by up to 1.7 cm (the documented accuracy limit).
  std::vector<Eigen::Vector3d> queries;
  std::vector<double> truth;
  std::mt19937 rng(21);
  std::uniform_real_distribution<double> polar(0, 0.35), azimuth(0, 6.283), offset(-0.05, 0.05);
  for (int k = 0; k < 2000; ++k) {
    const double th = polar(rng), ph = azimuth(rng), d = offset(rng);
    queries.push_back((0.5 + d) * Eigen::Vector3d(std::sin(th) * std::cos(ph),
                                                  std::sin(th) * std::sin(ph), std::cos(th)));
    truth.push_back(d);
  }
  TsdfDistanceOptions options;
  options.keep_per_point = true;
  const auto r = pointsToTsdfDistance(volume, queries, options);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_GT(r->stats.matched_count, queries.size() * 95 / 100);
  double max_error = 0, sum_sq = 0;
  std::size_t n = 0;
  for (std::size_t k = 0; k < queries.size(); ++k) {
    if (std::isnan(r->signed_distances_m[k])) continue;
    const double e = std::abs(r->signed_distances_m[k] - truth[k]);
    max_error = std::max(max_error, e);
    sum_sq += e * e;
    ++n;
  }
  // Named tolerances (measured: 0.74 mm max, 0.31 mm RMS; the curvature radius is 25 voxels).
  constexpr double kMaxErrorM = 0.0015;
  constexpr double kRmsErrorM = 0.0006;
  EXPECT_LT(max_error, kMaxErrorM);
  EXPECT_LT(std::sqrt(sum_sq / static_cast<double>(n)), kRmsErrorM);
  EXPECT_EQ(r->unrefined_count, 0u);
  RecordProperty("max_error_um", static_cast<int>(max_error * 1e6));
}

}  // namespace
}  // namespace adit::mapping
