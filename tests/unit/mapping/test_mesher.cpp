// Marching-cubes table (generated), block meshing with seams, the incremental mesher and its
// versions, min-weight filtering and watertightness, on analytic scenes.
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <map>
#include <random>
#include <set>
#include <thread>

#include "../mapping/src/marching_cubes.hpp"  // library-internal: the table under test
#include "adit/mapping/integrators.hpp"
#include "adit/mapping/mesher.hpp"
#include "support/scenes.hpp"

namespace adit::mapping {
namespace {

// ---------------------------------------------------------------------------------------------
// Helpers.

using Position = std::array<float, 3>;
using PositionTriangle = std::array<Position, 3>;

Position toArray(const Eigen::Vector3f& v) { return {v.x(), v.y(), v.z()}; }

// A triangle as its three positions, rotated (orientation kept) so the smallest comes first.
PositionTriangle canonical(PositionTriangle t) {
  const auto it = std::min_element(t.begin(), t.end());
  std::rotate(t.begin(), it, t.end());
  return t;
}

std::vector<PositionTriangle> sortedTriangles(const TriangleMesh& mesh) {
  std::vector<PositionTriangle> out;
  out.reserve(mesh.triangles.size());
  for (const auto& t : mesh.triangles)
    out.push_back(canonical({toArray(mesh.vertices_W[t[0]]), toArray(mesh.vertices_W[t[1]]),
                             toArray(mesh.vertices_W[t[2]])}));
  std::sort(out.begin(), out.end());
  return out;
}

std::vector<PositionTriangle> sortedTriangles(
    const std::vector<IncrementalMesher::BlockMesh>& blocks) {
  std::vector<PositionTriangle> out;
  for (const auto& b : blocks) {
    const auto t = sortedTriangles(b.mesh);
    out.insert(out.end(), t.begin(), t.end());
  }
  std::sort(out.begin(), out.end());
  return out;
}

// Vertex position -> normal, for comparing normals of two welded meshes.
std::map<Position, Position> normalsByPosition(const TriangleMesh& mesh) {
  std::map<Position, Position> out;
  for (std::size_t i = 0; i < mesh.vertices_W.size(); ++i)
    out.emplace(toArray(mesh.vertices_W[i]), toArray(mesh.normals_W[i]));
  return out;
}

struct Topology {
  bool closed = false;          // every directed edge once, and its reverse once
  std::size_t bad_edges = 0;    // undirected edges not shared by exactly two triangles
  std::size_t misoriented = 0;  // directed edges used twice
  long euler = 0;               // V - E + F over referenced vertices
  double signed_volume = 0;     // divergence theorem; > 0 when normals point outwards
};

Topology topology(const TriangleMesh& mesh) {
  Topology t;
  std::map<std::pair<std::uint32_t, std::uint32_t>, int> directed;
  std::set<std::uint32_t> used;
  for (const auto& tri : mesh.triangles) {
    for (int k = 0; k < 3; ++k) {
      ++directed[{tri[static_cast<std::size_t>(k)], tri[static_cast<std::size_t>((k + 1) % 3)]}];
      used.insert(tri[static_cast<std::size_t>(k)]);
    }
    const Eigen::Vector3d a = mesh.vertices_W[tri[0]].cast<double>(),
                          b = mesh.vertices_W[tri[1]].cast<double>(),
                          c = mesh.vertices_W[tri[2]].cast<double>();
    t.signed_volume += a.dot(b.cross(c)) / 6.0;
  }
  std::size_t undirected = 0;
  for (const auto& [e, n] : directed) {
    if (n > 1) t.misoriented += static_cast<std::size_t>(n - 1);
    const auto rev = directed.find({e.second, e.first});
    const int m = rev == directed.end() ? 0 : rev->second;
    if (e.first < e.second || rev == directed.end()) ++undirected;
    if (n + m != 2 && (e.first < e.second || rev == directed.end())) ++t.bad_edges;
  }
  t.closed = t.bad_edges == 0 && t.misoriented == 0;
  t.euler = static_cast<long>(used.size()) - static_cast<long>(undirected) +
            static_cast<long>(mesh.triangles.size());
  return t;
}

// ---------------------------------------------------------------------------------------------
// The marching-cubes table.

int edgeIdOf(int axis, const std::array<int, 3>& lower) {
  for (int e = 0; e < mc::kEdges; ++e)
    if (mc::edgeAxis(e) == axis && mc::edgeLower(e) == lower) return e;
  return -1;
}

bool edgeCrossed(int cube_case, int e) {
  std::array<int, 3> lo = mc::edgeLower(e), hi = lo;
  hi[static_cast<std::size_t>(mc::edgeAxis(e))] = 1;
  auto corner = [](const std::array<int, 3>& p) { return p[0] | (p[1] << 1) | (p[2] << 2); };
  return ((cube_case >> corner(lo)) & 1) != ((cube_case >> corner(hi)) & 1);
}

bool edgesShareFace(int e1, int e2) {
  const auto l1 = mc::edgeLower(e1), l2 = mc::edgeLower(e2);
  for (int b = 0; b < 3; ++b)
    if (b != mc::edgeAxis(e1) && b != mc::edgeAxis(e2) &&
        l1[static_cast<std::size_t>(b)] == l2[static_cast<std::size_t>(b)])
      return true;
  return false;
}

Eigen::Vector3d edgeMid(int e) {
  const auto l = mc::edgeLower(e);
  Eigen::Vector3d m(l[0], l[1], l[2]);
  m[mc::edgeAxis(e)] += 0.5;
  return m;
}

TEST(MarchingCubesTable, GeneratorInvariantsHold) {
  const mc::Table& t = mc::table();
  EXPECT_TRUE(t.consistent);
  EXPECT_EQ(t.cases[0].triangle_count, 0);
  EXPECT_EQ(t.cases[255].triangle_count, 0);
  int max_tris = 0;
  for (const auto& c : t.cases) max_tris = std::max<int>(max_tris, c.triangle_count);
  EXPECT_LE(max_tris, mc::kMaxTriangles);
  EXPECT_GE(max_tris, 4);
}

// Per case: the vertices are exactly the crossed edges, the triangles form a surface patch whose
// boundary is closed loops of segments that each lie in one cube face, consistently oriented.
TEST(MarchingCubesTable, EveryCaseIsClosedLoopsOnFaces) {
  const mc::Table& t = mc::table();
  for (int c = 0; c < mc::kCases; ++c) {
    SCOPED_TRACE("case " + std::to_string(c));
    const mc::CubeCase& cc = t.cases[static_cast<std::size_t>(c)];
    std::set<int> used;
    std::map<std::pair<int, int>, int> directed;
    for (int i = 0; i < cc.triangle_count; ++i) {
      const auto& tri = cc.triangles[static_cast<std::size_t>(i)];
      EXPECT_TRUE(tri[0] != tri[1] && tri[1] != tri[2] && tri[0] != tri[2]);
      for (int k = 0; k < 3; ++k) {
        used.insert(tri[static_cast<std::size_t>(k)]);
        ++directed[{tri[static_cast<std::size_t>(k)], tri[static_cast<std::size_t>((k + 1) % 3)]}];
      }
    }
    std::set<int> crossed;
    for (int e = 0; e < mc::kEdges; ++e)
      if (edgeCrossed(c, e)) crossed.insert(e);
    EXPECT_EQ(used, crossed);
    // Boundary: directed edges without their reverse. Interior edges appear once each way.
    std::map<int, int> out_deg, in_deg;
    for (const auto& [e, n] : directed) {
      EXPECT_EQ(n, 1) << "directed edge used twice";
      if (directed.count({e.second, e.first})) continue;
      EXPECT_TRUE(edgesShareFace(e.first, e.second)) << e.first << "->" << e.second;
      ++out_deg[e.first];
      ++in_deg[e.second];
    }
    for (int e : crossed) {
      EXPECT_EQ(out_deg[e], 1) << "edge " << e;
      EXPECT_EQ(in_deg[e], 1) << "edge " << e;
    }
  }
}

TEST(MarchingCubesTable, ComplementIsSameTrianglesReversed) {
  const mc::Table& t = mc::table();
  auto triangles = [&](int c, bool reverse) {
    std::set<std::array<int, 3>> out;
    const mc::CubeCase& cc = t.cases[static_cast<std::size_t>(c)];
    for (int i = 0; i < cc.triangle_count; ++i) {
      const auto& tri = cc.triangles[static_cast<std::size_t>(i)];
      std::array<int, 3> v = {tri[0], tri[1], tri[2]};
      if (reverse) std::swap(v[1], v[2]);
      std::rotate(v.begin(), std::min_element(v.begin(), v.end()), v.end());
      out.insert(v);
    }
    return out;
  };
  for (int c = 0; c < mc::kCases; ++c) {
    EXPECT_EQ(triangles(c, false), triangles(255 - c, true)) << "case " << c;
    // Same edge set too (a weaker statement, for completeness).
    std::set<int> a, b;
    for (const auto& tri : triangles(c, false)) a.insert(tri.begin(), tri.end());
    for (const auto& tri : triangles(255 - c, false)) b.insert(tri.begin(), tri.end());
    EXPECT_EQ(a, b);
  }
}

// A single inside corner: one triangle whose normal points away from that corner.
TEST(MarchingCubesTable, SingleCornerTrianglesFaceOutwards) {
  for (int corner = 0; corner < 8; ++corner) {
    const mc::CubeCase& cc = mc::table().cases[static_cast<std::size_t>(1 << corner)];
    ASSERT_EQ(cc.triangle_count, 1);
    const auto& tri = cc.triangles[0];
    const Eigen::Vector3d a = edgeMid(tri[0]), b = edgeMid(tri[1]), c = edgeMid(tri[2]);
    const auto o = mc::cornerOffset(corner);
    const Eigen::Vector3d centroid = (a + b + c) / 3.0;
    EXPECT_GT((b - a).cross(c - a).dot(centroid - Eigen::Vector3d(o[0], o[1], o[2])), 0)
        << "corner " << corner;
  }
}

// Two cubes sharing a face, in every pair of cases that agree on that face: every segment in
// the face is used by exactly two triangles (one per cube, opposite directions) or by none.
TEST(MarchingCubesTable, FaceNeighboursAgree) {
  const mc::Table& t = mc::table();
  auto corner = [](const std::array<int, 3>& p) { return p[0] | (p[1] << 1) | (p[2] << 2); };
  for (int a = 0; a < 3; ++a) {
    // Face corners in A (side 1) and B (side 0) with the same position.
    std::vector<std::pair<int, int>> shared;
    for (int c = 0; c < 8; ++c) {
      auto p = mc::cornerOffset(c);
      if (p[static_cast<std::size_t>(a)] != 1) continue;
      auto q = p;
      q[static_cast<std::size_t>(a)] = 0;
      shared.emplace_back(c, corner(q));
    }
    // Edge of A on face (a,1) -> the same edge in B.
    auto toB = [&](int e) {
      auto l = mc::edgeLower(e);
      l[static_cast<std::size_t>(a)] = 0;
      return edgeIdOf(mc::edgeAxis(e), l);
    };
    auto onFace = [&](int e, int side) {
      return mc::edgeAxis(e) != a && mc::edgeLower(e)[static_cast<std::size_t>(a)] == side;
    };
    for (int ca = 0; ca < 256; ++ca) {
      for (int cb = 0; cb < 256; ++cb) {
        bool agree = true;
        for (const auto& [ia, ib] : shared) agree = agree && (((ca >> ia) & 1) == ((cb >> ib) & 1));
        if (!agree) continue;
        std::map<std::pair<int, int>, int> count;  // directed segment in B's edge ids
        const mc::CubeCase& A = t.cases[static_cast<std::size_t>(ca)];
        for (int i = 0; i < A.triangle_count; ++i)
          for (int k = 0; k < 3; ++k) {
            const int e0 = A.triangles[static_cast<std::size_t>(i)][static_cast<std::size_t>(k)];
            const int e1 =
                A.triangles[static_cast<std::size_t>(i)][static_cast<std::size_t>((k + 1) % 3)];
            if (onFace(e0, 1) && onFace(e1, 1)) ++count[{toB(e0), toB(e1)}];
          }
        const mc::CubeCase& B = t.cases[static_cast<std::size_t>(cb)];
        for (int i = 0; i < B.triangle_count; ++i)
          for (int k = 0; k < 3; ++k) {
            const int e0 = B.triangles[static_cast<std::size_t>(i)][static_cast<std::size_t>(k)];
            const int e1 =
                B.triangles[static_cast<std::size_t>(i)][static_cast<std::size_t>((k + 1) % 3)];
            if (onFace(e0, 0) && onFace(e1, 0)) ++count[{e0, e1}];
          }
        for (const auto& [e, n] : count) {
          const auto rev = count.find({e.second, e.first});
          const int m = rev == count.end() ? 0 : rev->second;
          ASSERT_EQ(n, 1) << "axis " << a << " cases " << ca << "/" << cb;
          ASSERT_EQ(m, 1) << "axis " << a << " cases " << ca << "/" << cb;
        }
      }
    }
  }
}

TEST(MarchingCubesTable, DenseSphereIsClosedWithEulerTwo) {
  const int n = 26;
  const Eigen::Vector3f centre(12.3f, 12.7f, 11.9f);
  for (const float radius : {2.3f, 5.1f, 9.7f}) {
    std::vector<float> values(static_cast<std::size_t>(n * n * n));
    for (int x = 0; x < n; ++x)
      for (int y = 0; y < n; ++y)
        for (int z = 0; z < n; ++z)
          values[static_cast<std::size_t>((x * n + y) * n + z)] =
              (Eigen::Vector3f(static_cast<float>(x), static_cast<float>(y),
                               static_cast<float>(z)) -
               centre)
                  .norm() -
              radius;
    const TriangleMesh mesh = mc::marchDenseGrid(values, n, n, n, 1.0f);
    const Topology t = topology(mesh);
    SCOPED_TRACE("radius " + std::to_string(radius));
    EXPECT_TRUE(t.closed) << t.bad_edges << " bad edges, " << t.misoriented << " misoriented";
    EXPECT_EQ(t.euler, 2);
    const double volume = 4.0 / 3.0 * M_PI * radius * radius * radius;
    // The mesh is nearly inscribed: it loses a shell of about 0.1 voxel.
    EXPECT_NEAR(t.signed_volume, volume, 0.3 / radius * volume);
    EXPECT_LT(t.signed_volume, volume);
  }
}

// Random signs exercise every case, ambiguous faces included; a positive border closes the
// surface. The checkerboard is nothing but ambiguous faces.
TEST(MarchingCubesTable, RandomAndCheckerboardGridsAreClosed) {
  const int n = 14;
  for (unsigned seed = 0; seed < 6; ++seed) {
    std::mt19937 rng(seed);
    std::uniform_real_distribution<float> uni(-1.0f, 1.0f);
    std::vector<float> values(static_cast<std::size_t>(n * n * n));
    for (int x = 0; x < n; ++x)
      for (int y = 0; y < n; ++y)
        for (int z = 0; z < n; ++z) {
          const bool border = x == 0 || y == 0 || z == 0 || x == n - 1 || y == n - 1 || z == n - 1;
          float v = uni(rng);
          if (seed == 5) v = ((x + y + z) % 2) ? 0.5f : -0.5f;
          values[static_cast<std::size_t>((x * n + y) * n + z)] = border ? 1.0f : v;
        }
    const TriangleMesh mesh = mc::marchDenseGrid(values, n, n, n, 1.0f);
    const Topology t = topology(mesh);
    SCOPED_TRACE("seed " + std::to_string(seed));
    EXPECT_GT(mesh.triangleCount(), 100u);
    EXPECT_TRUE(t.closed) << t.bad_edges << " bad edges, " << t.misoriented << " misoriented";
    EXPECT_GT(t.signed_volume, 0);
  }
}

// ---------------------------------------------------------------------------------------------
// Scenes.

VolumeConfig sphereVolumeConfig() {
  VolumeConfig cfg;
  cfg.voxel_size_m = 0.05;
  cfg.truncation_m = 0.15;
  return cfg;
}

const test::SphereShape& sphere() {
  static const test::SphereShape s(Eigen::Vector3d(0.01, -0.02, 0.03), 0.8);
  return s;
}

// 14 viewpoints around a centre: the 6 axis directions and the 8 diagonals.
std::vector<Eigen::Vector3d> surroundingOrigins(const Eigen::Vector3d& centre, double distance) {
  std::vector<Eigen::Vector3d> out;
  for (int a = 0; a < 3; ++a)
    for (int s : {-1, 1}) {
      Eigen::Vector3d d = Eigen::Vector3d::Zero();
      d[a] = s;
      out.push_back(centre + distance * d);
    }
  for (int sx : {-1, 1})
    for (int sy : {-1, 1})
      for (int sz : {-1, 1})
        out.push_back(centre + distance * Eigen::Vector3d(sx, sy, sz).normalized());
  return out;
}

struct Scan {
  Eigen::Vector3d origin_W;
  std::vector<Eigen::Vector3f> points_W;
  ViewId view = kNoView;
};

std::vector<Scan> sphereScans(int points_per_scan, unsigned seed) {
  std::vector<Scan> scans;
  const Eigen::Vector3d centre(0.01, -0.02, 0.03);
  ViewId view = 1;
  for (const auto& o : surroundingOrigins(centre, 2.5)) {
    Scan s;
    s.origin_W = o;
    s.points_W = test::scanPoints(sphere(), o, centre - o, 0.4, points_per_scan, seed++, 6.0);
    s.view = view++;
    scans.push_back(std::move(s));
  }
  return scans;
}

ChangedBlocks integrate(TsdfVolume& volume, const Scan& scan, bool deintegrate = false) {
  PointIntegrationOptions opt;
  opt.view_id = scan.view;
  opt.deintegrate = deintegrate;
  auto changed =
      integratePoints(volume, Eigen::Isometry3d::Identity(), scan.origin_W, scan.points_W, opt);
  EXPECT_TRUE(changed.isOk()) << changed.status().toString();
  return changed.isOk() ? *changed : ChangedBlocks{};
}

PinholeIntrinsics smallCamera() { return test::centredCamera(160, 120, 130); }

struct Frame {
  Eigen::Isometry3d T_W_C;
  std::vector<float> depth;
  ViewId view = kNoView;
};

std::vector<Frame> sphereFrames() {
  std::vector<Frame> frames;
  const Eigen::Vector3d centre(0.01, -0.02, 0.03);
  ViewId view = 100;
  for (const auto& o : surroundingOrigins(centre, 2.5)) {
    Frame f;
    f.T_W_C = test::lookAt(o, centre);
    f.depth = test::renderDepth(sphere(), smallCamera(), f.T_W_C);
    f.view = view++;
    frames.push_back(std::move(f));
  }
  return frames;
}

ChangedBlocks integrate(TsdfVolume& volume, const Frame& frame, bool deintegrate = false,
                        bool drop_off = true) {
  DepthImageView img;
  img.depth_m = frame.depth.data();
  img.width_px = smallCamera().width_px;
  img.height_px = smallCamera().height_px;
  DepthIntegrationOptions opt;
  opt.view_id = frame.view;
  opt.deintegrate = deintegrate;
  opt.weights.drop_off = drop_off;
  opt.bilinear = false;
  auto changed = integrateDepth(volume, img, smallCamera(), frame.T_W_C, opt);
  EXPECT_TRUE(changed.isOk()) << changed.status().toString();
  return changed.isOk() ? *changed : ChangedBlocks{};
}

// ---------------------------------------------------------------------------------------------
// Meshing a volume.

TEST(Mesher, ConfigValidation) {
  MesherConfig bad;
  bad.min_weight = -1;
  EXPECT_EQ(bad.validate().field(), "min_weight");
  bad.min_weight = std::nanf("");
  EXPECT_FALSE(bad.validate().isOk());
  EXPECT_FALSE(IncrementalMesher::create(bad).isOk());
  EXPECT_THROW(IncrementalMesher{bad}, std::invalid_argument);
  EXPECT_TRUE(MesherConfig{}.validate().isOk());
  EXPECT_TRUE(IncrementalMesher::create(MesherConfig{}).isOk());
}

TEST(Mesher, EmptyVolumeGivesEmptyMesh) {
  TsdfVolume volume(sphereVolumeConfig());
  EXPECT_TRUE(extractMesh(volume).empty());
  IncrementalMesher mesher;
  EXPECT_EQ(mesher.update(volume, {}), 0u);
  EXPECT_EQ(mesher.update(volume, {BlockIndex{0, 0, 0}}), 0u);  // nothing had or has a mesh
  EXPECT_TRUE(mesher.mesh().empty());
  EXPECT_EQ(mesher.blockCount(), 0u);
}

// (e) A sphere scanned from all around is a closed 2-manifold of genus 0, with outward normals,
// as points and as depth images; its vertices lie on the true surface.
TEST(Mesher, ScannedSphereIsWatertight) {
  for (const bool depth : {false, true}) {
    SCOPED_TRACE(depth ? "depth images" : "point scans");
    TsdfVolume volume(sphereVolumeConfig());
    if (depth) {
      for (const Frame& f : sphereFrames()) integrate(volume, f);
    } else {
      for (const Scan& s : sphereScans(40000, 3)) integrate(volume, s);
    }
    const TriangleMesh mesh = extractMesh(volume);
    ASSERT_GT(mesh.triangleCount(), 2000u);
    const Topology t = topology(mesh);
    EXPECT_TRUE(t.closed) << t.bad_edges << " bad edges, " << t.misoriented << " misoriented";
    EXPECT_EQ(t.euler, 2);
    const double r = 0.8;
    EXPECT_NEAR(t.signed_volume, 4.0 / 3.0 * M_PI * r * r * r, 0.03 * 4.0 / 3.0 * M_PI * r * r * r);
    double max_err = 0;
    for (const auto& v : mesh.vertices_W)
      max_err = std::max(max_err, std::abs(sphere().sdf(v.cast<double>())));
    EXPECT_LT(max_err, 0.5 * volume.voxelSize());
    ASSERT_EQ(mesh.normals_W.size(), mesh.vertices_W.size());
    double min_dot = 1;
    for (std::size_t i = 0; i < mesh.vertices_W.size(); ++i) {
      const Eigen::Vector3d radial =
          (mesh.vertices_W[i].cast<double>() - Eigen::Vector3d(0.01, -0.02, 0.03)).normalized();
      EXPECT_NEAR(mesh.normals_W[i].norm(), 1.0f, 1e-4f);
      min_dot = std::min(min_dot, radial.dot(mesh.normals_W[i].cast<double>()));
    }
    EXPECT_GT(min_dot, 0.8);
  }
}

// (a) Any sequence of integrations and de-integrations, in random order: the union of the
// incremental blocks is the full re-mesh, triangle for triangle, and so is mesh(), normals too.
TEST(Mesher, IncrementalEqualsFullRemesh) {
  TsdfVolume volume(sphereVolumeConfig());
  const std::vector<Scan> scans = sphereScans(15000, 11);
  const std::vector<Frame> frames = sphereFrames();
  IncrementalMesher mesher;
  std::mt19937 rng(5);
  std::vector<int> in_volume;  // measurement ids integrated and not yet de-integrated
  const int n_meas = static_cast<int>(scans.size() + frames.size());
  auto apply = [&](int id, bool deint) {
    if (id < static_cast<int>(scans.size()))
      return integrate(volume, scans[static_cast<std::size_t>(id)], deint);
    return integrate(volume, frames[static_cast<std::size_t>(id) - scans.size()], deint);
  };
  auto check = [&](const std::string& what) {
    SCOPED_TRACE(what);
    const TriangleMesh full = extractMesh(volume);
    const IncrementalMesher::Delta all = mesher.changesSince(0);
    ASSERT_EQ(all.changed.size(), mesher.blockCount());
    EXPECT_EQ(sortedTriangles(all.changed), sortedTriangles(full));
    const TriangleMesh welded = mesher.mesh();
    EXPECT_EQ(welded.vertexCount(), full.vertexCount());
    EXPECT_EQ(sortedTriangles(welded), sortedTriangles(full));
    EXPECT_EQ(normalsByPosition(welded), normalsByPosition(full));
    // Welding: one vertex per distinct edge key over all blocks.
    std::set<EdgeKey> keys;
    for (const auto& b : all.changed) keys.insert(b.edge_keys.begin(), b.edge_keys.end());
    EXPECT_EQ(keys.size(), full.vertexCount());
  };
  for (int step = 0; step < 16; ++step) {
    const bool deint = !in_volume.empty() && (step % 3 == 2);
    int id;
    if (deint) {
      const std::size_t k =
          std::uniform_int_distribution<std::size_t>(0, in_volume.size() - 1)(rng);
      id = in_volume[k];
      in_volume.erase(in_volume.begin() + static_cast<std::ptrdiff_t>(k));
    } else {
      id = std::uniform_int_distribution<int>(0, n_meas - 1)(rng);
      in_volume.push_back(id);
    }
    const ChangedBlocks changed = apply(id, deint);
    mesher.update(volume, changed);
    check("step " + std::to_string(step) + (deint ? " de-integrate " : " integrate ") +
          std::to_string(id));
  }
  // Take everything out again: the mesh disappears block by block.
  while (!in_volume.empty()) {
    mesher.update(volume, apply(in_volume.back(), true));
    in_volume.pop_back();
  }
  check("all de-integrated");
  EXPECT_LT(extractMesh(volume).triangleCount(), 50u);  // only float residue may remain
}

// (b) changesSince(v) returns exactly the blocks re-meshed after v that have a mesh, with the
// version of their last re-meshing, and exactly the blocks that had a mesh at v or later and
// have none now.
TEST(Mesher, ChangesSinceIsExact) {
  TsdfVolume volume(sphereVolumeConfig());
  const std::vector<Scan> scans = sphereScans(12000, 21);
  IncrementalMesher mesher;
  auto presentNow = [&] {
    IncrementalMesher fresh;  // an independent path: a full rebuild
    fresh.rebuild(volume);
    std::set<BlockIndex> out;
    for (const auto& b : fresh.changesSince(0).changed) out.insert(b.block);
    return out;
  };
  std::vector<std::uint64_t> versions = {0};
  std::vector<std::set<BlockIndex>> present = {{}};
  std::vector<std::set<BlockIndex>> targets = {{}};
  auto step = [&](const ChangedBlocks& changed) {
    const std::uint64_t v = mesher.update(volume, changed);
    EXPECT_GE(v, versions.back());
    EXPECT_EQ(v, mesher.version());
    std::set<BlockIndex> t;
    for (const BlockIndex& n : changed)
      for (int d = 0; d < 8; ++d)
        t.insert({n.x - (d & 1) * 8, n.y - ((d >> 1) & 1) * 8, n.z - ((d >> 2) & 1) * 8});
    versions.push_back(v);
    present.push_back(presentNow());
    targets.push_back(std::move(t));
  };
  for (std::size_t i = 0; i < scans.size(); ++i) step(integrate(volume, scans[i]));
  for (std::size_t i = 0; i < scans.size(); i += 2)
    step(integrate(volume, scans[i], /*deintegrate=*/true));
  step({});  // no change: same version
  EXPECT_EQ(versions.back(), versions[versions.size() - 2]);

  const std::set<BlockIndex>& now = present.back();
  for (std::size_t j = 0; j < versions.size(); ++j) {
    SCOPED_TRACE("since step " + std::to_string(j) + " version " + std::to_string(versions[j]));
    const IncrementalMesher::Delta delta = mesher.changesSince(versions[j]);
    EXPECT_EQ(delta.version, versions.back());
    std::map<BlockIndex, std::uint64_t> expected_version;  // block -> version of last re-mesh
    for (std::size_t k = 1; k < versions.size(); ++k)
      if (versions[k] > versions[j])
        for (const BlockIndex& b : targets[k])
          if (now.count(b)) expected_version[b] = versions[k];
    std::map<BlockIndex, std::uint64_t> got;
    for (const auto& b : delta.changed) {
      EXPECT_GT(b.version, versions[j]);
      got[b.block] = b.version;
    }
    EXPECT_EQ(got, expected_version);
    std::set<BlockIndex> expected_removed;
    for (std::size_t k = j; k < present.size(); ++k)
      for (const BlockIndex& b : present[k])
        if (!now.count(b)) expected_removed.insert(b);
    EXPECT_EQ(std::set<BlockIndex>(delta.removed.begin(), delta.removed.end()), expected_removed);
    EXPECT_TRUE(std::is_sorted(delta.removed.begin(), delta.removed.end()));
  }
  EXPECT_TRUE(mesher.changesSince(versions.back()).changed.empty());
  EXPECT_TRUE(mesher.changesSince(versions.back()).removed.empty());
}

// (c) With min_weight, exactly the cubes whose eight corners all have that weight are meshed:
// the triangle count matches a brute-force count over the volume's cubes, the triangles are a
// subset of the unfiltered ones, and every vertex's edge has both ends above the threshold.
TEST(Mesher, MinWeightDropsLowWeightCubes) {
  TsdfVolume volume(sphereVolumeConfig());
  // Depth frames without drop-off: every voxel a frame updates gains weight exactly 1.
  for (const Frame& f : sphereFrames()) integrate(volume, f, false, /*drop_off=*/false);
  const auto all = sortedTriangles(extractMesh(volume));
  std::size_t previous = all.size() + 1;
  for (const float min_weight : {0.0f, 2.0f, 3.0f, 5.0f}) {
    SCOPED_TRACE("min_weight " + std::to_string(min_weight));
    MesherConfig cfg;
    cfg.min_weight = min_weight;
    // Oracle: every cube with min corner at an observed voxel, all corners heavy enough.
    std::size_t expected = 0;
    volume.forEachObservedVoxel([&](const VoxelIndex& ijk, const VoxelState&) {
      int cube_case = 0;
      for (int c = 0; c < 8; ++c) {
        const auto o = mc::cornerOffset(c);
        const auto s = volume.voxel(ijk + VoxelIndex(o[0], o[1], o[2]));
        if (!s || s->weight < min_weight || !(s->weight > 0)) return;
        if (s->distance_m < 0) cube_case |= 1 << c;
      }
      expected += mc::table().cases[static_cast<std::size_t>(cube_case)].triangle_count;
    });
    const TriangleMesh mesh = extractMesh(volume, cfg);
    EXPECT_EQ(mesh.triangleCount(), expected);
    EXPECT_LT(mesh.triangleCount(), previous);
    EXPECT_GT(mesh.triangleCount(), 0u);
    previous = mesh.triangleCount();
    const auto tris = sortedTriangles(mesh);
    EXPECT_TRUE(std::includes(all.begin(), all.end(), tris.begin(), tris.end()));

    IncrementalMesher mesher(cfg);
    mesher.rebuild(volume);
    const auto delta = mesher.changesSince(0);
    EXPECT_EQ(sortedTriangles(delta.changed), tris);
    for (const auto& b : delta.changed)
      for (const EdgeKey& k : b.edge_keys) {
        VoxelIndex lo(k.x, k.y, k.z), hi = lo;
        hi[k.axis] += 1;
        ASSERT_TRUE(volume.voxel(lo) && volume.voxel(hi));
        EXPECT_GE(volume.voxel(lo)->weight, min_weight);
        EXPECT_GE(volume.voxel(hi)->weight, min_weight);
      }
  }
}

// Block meshes: vertices lie on their edges, triangles are inside the block's cubes.
TEST(Mesher, BlockMeshesNameTheirEdges) {
  TsdfVolume volume(sphereVolumeConfig());
  for (const Scan& s : sphereScans(10000, 31)) integrate(volume, s);
  IncrementalMesher mesher;
  mesher.rebuild(volume);
  const double vs = volume.voxelSize();
  for (const auto& b : mesher.changesSince(0).changed) {
    ASSERT_EQ(b.edge_keys.size(), b.mesh.vertexCount());
    ASSERT_EQ(b.mesh.normals_W.size(), b.mesh.vertexCount());
    std::set<EdgeKey> unique(b.edge_keys.begin(), b.edge_keys.end());
    EXPECT_EQ(unique.size(), b.edge_keys.size());  // welded within the block
    for (std::size_t i = 0; i < b.edge_keys.size(); ++i) {
      const EdgeKey& k = b.edge_keys[i];
      // Owned cubes' edges: lower end in [origin, origin + 8] on every axis.
      EXPECT_GE(k.x, b.block.x);
      EXPECT_LE(k.x, b.block.x + 8);
      const Eigen::Vector3d p = b.mesh.vertices_W[i].cast<double>() / vs;
      const Eigen::Vector3d lo(k.x, k.y, k.z);
      for (int a = 0; a < 3; ++a) {
        if (a == k.axis) {
          EXPECT_GE(p[a], lo[a] - 1e-4);
          EXPECT_LE(p[a], lo[a] + 1 + 1e-4);
        } else {
          EXPECT_NEAR(p[a], lo[a], 1e-4);
        }
      }
    }
  }
}

// The incremental cost: an isolated changed leaf re-meshes 729 cubes (the leaf and the parts of
// its 7 lower neighbours that read it); when every leaf changed, each is meshed exactly once.
TEST(Mesher, RemeshedCubesPerChangedLeaf) {
  TsdfVolume volume(sphereVolumeConfig());
  for (const Frame& f : sphereFrames()) integrate(volume, f);
  IncrementalMesher mesher;
  const std::vector<BlockIndex> blocks = volume.blocks();
  mesher.update(volume, blocks);
  EXPECT_EQ(mesher.lastUpdateStats().cubes_meshed, 512 * blocks.size());
  EXPECT_EQ(mesher.lastUpdateStats().blocks_meshed, blocks.size());
  const std::set<BlockIndex> existing(blocks.begin(), blocks.end());
  int checked = 0;
  for (const BlockIndex& n : blocks) {
    bool all_lower = true;
    for (int d = 1; d < 8; ++d)
      all_lower = all_lower && existing.count({n.x - (d & 1) * 8, n.y - ((d >> 1) & 1) * 8,
                                               n.z - ((d >> 2) & 1) * 8});
    if (!all_lower) continue;
    const TriangleMesh before = mesher.mesh();
    mesher.update(volume, {n});
    EXPECT_EQ(mesher.lastUpdateStats().cubes_meshed, 729u);
    EXPECT_EQ(mesher.lastUpdateStats().blocks_meshed, 8u);
    EXPECT_EQ(sortedTriangles(mesher.mesh()), sortedTriangles(before));  // nothing changed
    if (++checked == 5) break;
  }
  EXPECT_GT(checked, 0);
}

TEST(Mesher, NormalsCanBeTurnedOff) {
  TsdfVolume volume(sphereVolumeConfig());
  for (const Frame& f : sphereFrames()) integrate(volume, f);
  MesherConfig cfg;
  cfg.compute_normals = false;
  const TriangleMesh a = extractMesh(volume, cfg);
  EXPECT_TRUE(a.normals_W.empty());
  EXPECT_FALSE(a.empty());
  IncrementalMesher mesher(cfg);
  mesher.rebuild(volume);
  EXPECT_TRUE(mesher.mesh().normals_W.empty());
  EXPECT_EQ(sortedTriangles(mesher.mesh()), sortedTriangles(a));
  for (const auto& b : mesher.changesSince(0).changed) EXPECT_TRUE(b.mesh.normals_W.empty());
}

// Readers may run while update() meshes (see mesher.hpp): each sees a whole version. Run under
// ThreadSanitizer by .ci/tsan. TBB is held to one thread here: Debian's libtbb is not built with
// ThreadSanitizer, which then cannot see the hand-over of work to TBB's workers and reports it;
// the concurrency under test is this test's reader thread against update().
TEST(MesherThreading, ReadersRunConcurrentlyWithUpdates) {
  tbb::global_control one_thread(tbb::global_control::max_allowed_parallelism, 1);
  TsdfVolume volume(sphereVolumeConfig());
  const std::vector<Frame> frames = sphereFrames();
  std::vector<ChangedBlocks> changes;
  for (const Frame& f : frames) changes.push_back(integrate(volume, f));
  IncrementalMesher mesher;
  std::atomic<bool> done{false};
  std::atomic<std::size_t> reads{0};
  std::thread reader([&] {
    std::uint64_t last = 0;
    while (!done) {
      const auto d = mesher.changesSince(0);
      EXPECT_GE(d.version, last);  // versions never go back
      last = d.version;
      for (const auto& b : d.changed) EXPECT_LE(b.version, d.version);
      const TriangleMesh m = mesher.mesh();
      for (const auto& t : m.triangles)
        for (std::uint32_t i : t) ASSERT_LT(i, m.vertexCount());
      ++reads;
    }
  });
  while (reads == 0) std::this_thread::yield();  // the reader is running
  const std::size_t reads_before = reads;
  for (int round = 0; round < 200 && (round < 3 || reads < reads_before + 5); ++round)
    for (const auto& c : changes) mesher.update(volume, c);
  done = true;
  reader.join();
  EXPECT_GE(reads.load(), reads_before + 5);
  EXPECT_EQ(sortedTriangles(mesher.mesh()), sortedTriangles(extractMesh(volume)));
}

// Timing (not run by default: --gtest_also_run_disabled_tests). Prints full-mesh time per leaf
// against incremental time per changed leaf, isolated and for a whole depth frame.
TEST(MesherTiming, DISABLED_IncrementalVersusFull) {
  VolumeConfig cfg;
  cfg.voxel_size_m = 0.02;
  cfg.truncation_m = 0.06;
  TsdfVolume volume(cfg);
  const test::SphereShape big(Eigen::Vector3d(0, 0, 0), 2.0);
  PinholeIntrinsics K;
  K.width_px = 640;
  K.height_px = 480;
  K.fx_px = K.fy_px = 525;
  K.cx_px = 319.5;
  K.cy_px = 239.5;
  std::vector<ChangedBlocks> frames;
  for (const auto& o : surroundingOrigins(Eigen::Vector3d::Zero(), 5.0)) {
    const Eigen::Isometry3d T = test::lookAt(o, Eigen::Vector3d::Zero());
    const auto depth = test::renderDepth(big, K, T);
    DepthImageView img;
    img.depth_m = depth.data();
    img.width_px = K.width_px;
    img.height_px = K.height_px;
    DepthIntegrationOptions opt;
    frames.push_back(*integrateDepth(volume, img, K, T, opt));
  }
  using Clock = std::chrono::steady_clock;
  auto seconds = [](Clock::time_point a) {
    return std::chrono::duration<double>(Clock::now() - a).count();
  };
  extractMesh(volume);  // warm-up
  double full = 1e9;
  std::size_t tris = 0;
  for (int r = 0; r < 5; ++r) {
    const auto t0 = Clock::now();
    tris = extractMesh(volume).triangleCount();
    full = std::min(full, seconds(t0));
  }
  const double leaves = static_cast<double>(volume.blockCount());
  IncrementalMesher mesher;
  mesher.rebuild(volume);
  // Isolated leaves: one per update.
  const auto blocks = volume.blocks();
  const auto t1 = Clock::now();
  std::size_t n_iso = 0;
  for (std::size_t i = 0; i < blocks.size(); i += 7, ++n_iso) mesher.update(volume, {blocks[i]});
  const double iso = seconds(t1) / static_cast<double>(n_iso);
  // Whole frames as their integrator reported them.
  double frame_time = 0, frame_leaves = 0;
  for (const auto& c : frames) {
    const auto t2 = Clock::now();
    mesher.update(volume, c);
    frame_time += seconds(t2);
    frame_leaves += static_cast<double>(c.size());
  }
  const double per_leaf_full = full / leaves;
  std::printf(
      "leaves %.0f triangles %zu: full %.2f ms (%.2f us/leaf); isolated %.2f us/leaf (ratio %.2f); "
      "frames %.2f us/leaf (ratio %.2f)\n",
      leaves, tris, full * 1e3, per_leaf_full * 1e6, iso * 1e6, iso / per_leaf_full,
      frame_time / frame_leaves * 1e6, frame_time / frame_leaves / per_leaf_full);
}

}  // namespace
}  // namespace adit::mapping
