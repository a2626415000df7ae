#include "adit/mapping/compare.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_invoke.h>
#include <tbb/parallel_sort.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <array>
#include <cmath>
#include <map>
#include <string>
#include <utility>

#include "volume_impl.hpp"

namespace adit::mapping {

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kInf = std::numeric_limits<double>::infinity();

// Relative area below which a triangle counts as degenerate: |AB x AC| <= kDegenerate *
// max_edge^2, i.e. its smallest height is below ~1e-12 of its longest edge. Such a triangle
// has no usable normal; its Ericson denominators vanish.
constexpr double kDegenerate = 1e-12;
// Triangles per BVH leaf: a few closest-point tests are cheaper than another box level.
constexpr std::size_t kLeafSize = 4;
// Subtrees larger than this are built in parallel.
constexpr std::size_t kParallelBuild = 16384;
// Points per task in parallel queries; fixed so chunking does not depend on the thread count.
constexpr std::size_t kQueryGrain = 512;

// ---------------------------------------------------------------------------------------------
// Geometry helpers.

Eigen::Vector3d toDouble(const Eigen::Vector3f& v) { return v.cast<double>(); }
const Eigen::Vector3d& toDouble(const Eigen::Vector3d& v) { return v; }

bool isDegenerate(const Eigen::Vector3d& a, const Eigen::Vector3d& b, const Eigen::Vector3d& c) {
  const double l2 = std::max({(b - a).squaredNorm(), (c - b).squaredNorm(), (a - c).squaredNorm()});
  const double cross2 = (b - a).cross(c - a).squaredNorm();
  return cross2 <= kDegenerate * kDegenerate * l2 * l2;
}

// Closest point on segment [p0, p1]; t in [0, 1].
double closestOnSegment(const Eigen::Vector3d& p, const Eigen::Vector3d& p0,
                        const Eigen::Vector3d& p1) {
  const Eigen::Vector3d d = p1 - p0;
  const double len2 = d.squaredNorm();
  if (len2 <= 0) return 0;
  return std::clamp((p - p0).dot(d) / len2, 0.0, 1.0);
}

// A degenerate triangle is the union of its three edges.
TriangleClosestPoint closestOnDegenerate(const Eigen::Vector3d& p, const Eigen::Vector3d& a,
                                         const Eigen::Vector3d& b, const Eigen::Vector3d& c) {
  struct Edge {
    const Eigen::Vector3d* p0;
    const Eigen::Vector3d* p1;
    int i0, i1;  // barycentric slots of p0, p1
    TriangleRegion edge, v0, v1;
  };
  const std::array<Edge, 3> edges = {{
      {&a, &b, 0, 1, TriangleRegion::kEdgeAB, TriangleRegion::kVertexA, TriangleRegion::kVertexB},
      {&b, &c, 1, 2, TriangleRegion::kEdgeBC, TriangleRegion::kVertexB, TriangleRegion::kVertexC},
      {&c, &a, 2, 0, TriangleRegion::kEdgeCA, TriangleRegion::kVertexC, TriangleRegion::kVertexA},
  }};
  TriangleClosestPoint best;
  double best_d2 = kInf;
  for (const Edge& e : edges) {
    const double t = closestOnSegment(p, *e.p0, *e.p1);
    const Eigen::Vector3d q = *e.p0 + t * (*e.p1 - *e.p0);
    const double d2 = (p - q).squaredNorm();
    if (d2 < best_d2) {
      best_d2 = d2;
      best.point = q;
      best.barycentric.setZero();
      best.barycentric[e.i0] = 1 - t;
      best.barycentric[e.i1] += t;
      best.region = t <= 0 ? e.v0 : (t >= 1 ? e.v1 : e.edge);
    }
  }
  return best;
}

// Squared distance from p to an axis-aligned box.
double boxDistance2(const Eigen::Vector3d& p, const float* lo, const float* hi) {
  double d2 = 0;
  for (int k = 0; k < 3; ++k) {
    const double l = lo[k], h = hi[k];
    const double e = p[k] < l ? l - p[k] : (p[k] > h ? p[k] - h : 0.0);
    d2 += e * e;
  }
  return d2;
}

// Neumaier's compensated sum: statistics over millions of points keep their last digits.
class CompensatedSum {
 public:
  void add(double x) {
    const double t = sum_ + x;
    if (std::abs(sum_) >= std::abs(x))
      c_ += (sum_ - t) + x;
    else
      c_ += (x - t) + sum_;
    sum_ = t;
  }
  double value() const { return sum_ + c_; }

 private:
  double sum_ = 0;
  double c_ = 0;
};

// Counter-based random numbers (SplitMix64 finaliser): sample k of triangle t depends only on
// (seed, t, k), never on which thread drew it or in what order.
std::uint64_t mix64(std::uint64_t x) {
  x += 0x9E3779B97F4A7C15ULL;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ULL;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBULL;
  return x ^ (x >> 31);
}
double uniform01(std::uint64_t seed, std::uint64_t a, std::uint64_t b) {
  const std::uint64_t h = mix64(mix64(mix64(seed) ^ a) ^ b);
  return static_cast<double>(h >> 11) * 0x1.0p-53;  // [0, 1)
}

Status prefixed(const Status& s, const std::string& prefix) {
  if (s.isOk()) return s;
  return Status(s.code(), s.message(), prefix + s.field());
}

Status validateMesh(const TriangleMesh& mesh, const std::string& prefix, bool need_triangles) {
  if (need_triangles && mesh.triangles.empty())
    return Status::invalidArgument(prefix + "triangles", "is empty");
  if (mesh.vertices_W.empty()) return Status::invalidArgument(prefix + "vertices_W", "is empty");
  if (mesh.vertices_W.size() > std::numeric_limits<std::uint32_t>::max())
    return Status::invalidArgument(prefix + "vertices_W", "more than 2^32 - 1 vertices");
  if (mesh.triangles.size() >= std::numeric_limits<std::uint32_t>::max())
    return Status::invalidArgument(prefix + "triangles", "more than 2^32 - 2 triangles");
  for (std::size_t i = 0; i < mesh.vertices_W.size(); ++i)
    if (!mesh.vertices_W[i].allFinite())
      return Status::invalidArgument(prefix + "vertices_W",
                                     "vertex " + std::to_string(i) + " is not finite");
  const auto nv = static_cast<std::uint32_t>(mesh.vertices_W.size());
  for (std::size_t t = 0; t < mesh.triangles.size(); ++t)
    for (const std::uint32_t v : mesh.triangles[t])
      if (v >= nv)
        return Status::invalidArgument(prefix + "triangles",
                                       "triangle " + std::to_string(t) + " refers to vertex " +
                                           std::to_string(v) + " of " + std::to_string(nv));
  return Status::ok();
}

Status validateThresholds(std::span<const double> thresholds_m, double max_distance_m,
                          const char* max_name) {
  for (const double t : thresholds_m) {
    if (!(t >= 0) || !std::isfinite(t))
      return Status::invalidArgument("thresholds_m", "must be finite and non-negative");
    if (t > max_distance_m)
      return Status::invalidArgument("thresholds_m", std::string("must not exceed ") + max_name +
                                                         " (an unmatched point might be within)");
  }
  return Status::ok();
}

// Linear interpolation between order statistics (Hyndman & Fan type 7).
double percentileOfSorted(const std::vector<double>& sorted, double p) {
  const double h = static_cast<double>(sorted.size() - 1) * p;
  const auto lo = static_cast<std::size_t>(std::floor(h));
  if (lo + 1 >= sorted.size()) return sorted.back();
  return sorted[lo] + (h - static_cast<double>(lo)) * (sorted[lo + 1] - sorted[lo]);
}

// Per-point outcome of a parallel query pass.
enum class PointState : std::uint8_t { kMatched, kUnmatched, kInvalid };

// Gathers the matched distances in input order and summarises them.
StatusOr<DistanceStatistics> summarizeStates(const std::vector<double>& distance_m,
                                             const std::vector<PointState>& state,
                                             std::span<const double> thresholds_m) {
  std::vector<double> matched;
  matched.reserve(distance_m.size());
  std::size_t unmatched = 0, invalid = 0;
  for (std::size_t i = 0; i < state.size(); ++i) {
    switch (state[i]) {
      case PointState::kMatched:
        matched.push_back(distance_m[i]);
        break;
      case PointState::kUnmatched:
        ++unmatched;
        break;
      case PointState::kInvalid:
        ++invalid;
        break;
    }
  }
  return summarizeDistances(matched, unmatched, invalid, thresholds_m);
}

// ---------------------------------------------------------------------------------------------
// BVH layout.

struct BvhNode {
  float lo[3];
  float hi[3];
  std::uint32_t index;  // leaf: first triangle slot; internal: right child (left = this + 1)
  std::uint32_t count;  // leaf: number of triangles (>= 1); internal: 0
};

// Number of nodes of a median-split subtree over n triangles. Known before building, so
// subtrees can be built in parallel into fixed, thread-count independent positions (depth
// first: left child right after its parent, the right child after the whole left subtree).
class NodeCounts {
 public:
  explicit NodeCounts(std::size_t n) { count(n); }
  std::size_t of(std::size_t n) const { return n <= kLeafSize ? 1 : memo_.at(n); }

 private:
  std::size_t count(std::size_t n) {
    if (n <= kLeafSize) return 1;
    if (const auto it = memo_.find(n); it != memo_.end()) return it->second;
    const std::size_t c = 1 + count(n / 2) + count(n - n / 2);
    memo_[n] = c;
    return c;
  }
  std::map<std::size_t, std::size_t> memo_;  // O(log n) distinct sizes
};

using TriangleVertices = std::array<float, 9>;  // a, b, c

}  // namespace

struct SurfaceDistanceIndex::Data {
  std::vector<BvhNode> nodes;
  // Per triangle slot, in BVH leaf order.
  std::vector<TriangleVertices> vertices;
  std::vector<std::uint32_t> triangle_id;               // index in the input mesh
  std::vector<std::array<std::uint32_t, 3>> vertex_id;  // welded vertex of a, b, c
  std::vector<std::array<std::uint32_t, 3>> edge_id;    // edges AB, BC, CA
  // Pseudonormals (unit; zero where the incident normals cancel).
  std::vector<Eigen::Vector3f> vertex_normals;
  std::vector<Eigen::Vector3f> edge_normals;
  std::size_t degenerate = 0;
};

struct SurfaceIndexAccess {
  static const SurfaceDistanceIndex::Data& data(const SurfaceDistanceIndex& index) {
    return *index.data_;
  }
};

namespace {

using Data = SurfaceDistanceIndex::Data;

struct BvhBuilder {
  const std::vector<TriangleVertices>& tri;  // by kept index
  const std::vector<Eigen::Vector3f>& centroid;
  std::vector<std::uint32_t>& perm;
  std::vector<BvhNode>& nodes;
  const NodeCounts& counts;

  void build(std::size_t node, std::size_t b, std::size_t e) {
    BvhNode& out = nodes[node];
    const std::size_t n = e - b;
    if (n <= kLeafSize) {
      for (int k = 0; k < 3; ++k) {
        out.lo[k] = std::numeric_limits<float>::infinity();
        out.hi[k] = -std::numeric_limits<float>::infinity();
      }
      for (std::size_t s = b; s < e; ++s) {
        const TriangleVertices& v = tri[perm[s]];
        for (int corner = 0; corner < 3; ++corner)
          for (int k = 0; k < 3; ++k) {
            const float x = v[static_cast<std::size_t>(3 * corner + k)];
            out.lo[k] = std::min(out.lo[k], x);
            out.hi[k] = std::max(out.hi[k], x);
          }
      }
      out.index = static_cast<std::uint32_t>(b);
      out.count = static_cast<std::uint32_t>(n);
      return;
    }
    // Median split on the longest axis of the centroid bounds: balanced depth whatever the
    // triangle sizes; ties broken by index so the tree is the same on every run.
    Eigen::Vector3f c_lo = centroid[perm[b]], c_hi = c_lo;
    for (std::size_t s = b + 1; s < e; ++s) {
      c_lo = c_lo.cwiseMin(centroid[perm[s]]);
      c_hi = c_hi.cwiseMax(centroid[perm[s]]);
    }
    int axis = 0;
    const Eigen::Vector3f extent = c_hi - c_lo;
    if (extent.y() > extent[axis]) axis = 1;
    if (extent.z() > extent[axis]) axis = 2;
    const std::size_t m = b + n / 2;
    const auto first = perm.begin() + static_cast<std::ptrdiff_t>(b);
    std::nth_element(first, perm.begin() + static_cast<std::ptrdiff_t>(m),
                     perm.begin() + static_cast<std::ptrdiff_t>(e),
                     [&](std::uint32_t x, std::uint32_t y) {
                       const float cx = centroid[x][axis], cy = centroid[y][axis];
                       return cx < cy || (cx == cy && x < y);
                     });
    const std::size_t left = node + 1;
    const std::size_t right = node + 1 + counts.of(m - b);
    if (n > kParallelBuild)
      tbb::parallel_invoke([&] { build(left, b, m); }, [&] { build(right, m, e); });
    else {
      build(left, b, m);
      build(right, m, e);
    }
    for (int k = 0; k < 3; ++k) {
      out.lo[k] = std::min(nodes[left].lo[k], nodes[right].lo[k]);
      out.hi[k] = std::max(nodes[left].hi[k], nodes[right].hi[k]);
    }
    out.index = static_cast<std::uint32_t>(right);
    out.count = 0;
  }
};

Eigen::Vector3d corner(const TriangleVertices& v, int i) {
  const auto o = static_cast<std::size_t>(3 * i);
  return {v[o], v[o + 1], v[o + 2]};
}

struct Candidate {
  double d2 = kInf;
  std::uint32_t slot = 0;
  std::uint32_t id = 0;
  bool found = false;
  TriangleClosestPoint cp;
};

// Nearest triangle within max_d2 (inclusive); ties go to the smallest input triangle index,
// so the answer does not depend on the traversal order.
Candidate findClosest(const Data& data, const Eigen::Vector3d& p, double max_d2) {
  Candidate best;
  best.d2 = max_d2;
  struct Entry {
    std::uint32_t node;
    double d2;
  };
  std::array<Entry, 128> stack;  // depth of a median-split tree over < 2^32 triangles is < 32
  std::size_t top = 0;
  const BvhNode* nodes = data.nodes.data();
  const double root_d2 = boxDistance2(p, nodes[0].lo, nodes[0].hi);
  if (root_d2 <= best.d2) stack[top++] = {0, root_d2};
  while (top > 0) {
    const Entry entry = stack[--top];
    if (entry.d2 > best.d2) continue;  // best improved since it was pushed
    const BvhNode& node = nodes[entry.node];
    if (node.count > 0) {
      for (std::uint32_t s = node.index; s < node.index + node.count; ++s) {
        const TriangleVertices& v = data.vertices[s];
        const TriangleClosestPoint cp =
            closestPointOnTriangle(p, corner(v, 0), corner(v, 1), corner(v, 2));
        const double d2 = (p - cp.point).squaredNorm();
        const std::uint32_t id = data.triangle_id[s];
        if (d2 < best.d2 || (d2 == best.d2 && (!best.found || id < best.id))) {
          best.d2 = d2;
          best.slot = s;
          best.id = id;
          best.found = true;
          best.cp = cp;
        }
      }
      continue;
    }
    const std::uint32_t left = entry.node + 1, right = node.index;
    const double dl = boxDistance2(p, nodes[left].lo, nodes[left].hi);
    const double dr = boxDistance2(p, nodes[right].lo, nodes[right].hi);
    // Push the farther child first so the nearer one is searched first and tightens the bound.
    const bool left_first = dl <= dr;
    const Entry near_entry = left_first ? Entry{left, dl} : Entry{right, dr};
    const Entry far_entry = left_first ? Entry{right, dr} : Entry{left, dl};
    if (far_entry.d2 <= best.d2) stack[top++] = far_entry;
    if (near_entry.d2 <= best.d2) stack[top++] = near_entry;
  }
  return best;
}

// Signed distance of p to the candidate's closest point, sign from the feature's pseudonormal.
double signedDistance(const Data& data, const Eigen::Vector3d& p, const Candidate& c) {
  const TriangleVertices& v = data.vertices[c.slot];
  const Eigen::Vector3d a = corner(v, 0), b = corner(v, 1), cc = corner(v, 2);
  const Eigen::Vector3d face = (b - a).cross(cc - a);
  Eigen::Vector3d n = face;
  switch (c.cp.region) {
    case TriangleRegion::kFace:
      n = face;
      break;
    case TriangleRegion::kEdgeAB:
      n = data.edge_normals[data.edge_id[c.slot][0]].cast<double>();
      break;
    case TriangleRegion::kEdgeBC:
      n = data.edge_normals[data.edge_id[c.slot][1]].cast<double>();
      break;
    case TriangleRegion::kEdgeCA:
      n = data.edge_normals[data.edge_id[c.slot][2]].cast<double>();
      break;
    case TriangleRegion::kVertexA:
      n = data.vertex_normals[data.vertex_id[c.slot][0]].cast<double>();
      break;
    case TriangleRegion::kVertexB:
      n = data.vertex_normals[data.vertex_id[c.slot][1]].cast<double>();
      break;
    case TriangleRegion::kVertexC:
      n = data.vertex_normals[data.vertex_id[c.slot][2]].cast<double>();
      break;
  }
  if (n.squaredNorm() == 0) n = face;  // folded faces: the pseudonormal cancelled out
  const double d = std::sqrt(c.d2);
  return (p - c.cp.point).dot(n) < 0 ? -d : d;
}

// Runs the closest-point query on every point in parallel.
template <class Point>
StatusOr<DistanceResult> queryPoints(const Data& data, std::span<const Point> points_W,
                                     const DistanceOptions& options) {
  const std::size_t n = points_W.size();
  const double max_d2 = options.max_distance_m * options.max_distance_m;
  std::vector<double> dist(n, kNaN);
  std::vector<PointState> state(n, PointState::kUnmatched);
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, n, kQueryGrain),
                    [&](const tbb::blocked_range<std::size_t>& r) {
                      for (std::size_t i = r.begin(); i != r.end(); ++i) {
                        const Eigen::Vector3d p = toDouble(points_W[i]);
                        if (!p.allFinite()) {
                          state[i] = PointState::kInvalid;
                          continue;
                        }
                        const Candidate c = findClosest(data, p, max_d2);
                        if (!c.found) continue;
                        dist[i] = signedDistance(data, p, c);
                        state[i] = PointState::kMatched;
                      }
                    });
  auto stats = summarizeStates(dist, state, options.thresholds_m);
  if (!stats) return stats.status();
  DistanceResult result;
  result.stats = std::move(stats).value();
  if (options.keep_per_point) result.signed_distances_m = std::move(dist);
  return result;
}

}  // namespace

// =============================================================================================
// Closest point on a triangle.

TriangleClosestPoint closestPointOnTriangle(const Eigen::Vector3d& p, const Eigen::Vector3d& a,
                                            const Eigen::Vector3d& b, const Eigen::Vector3d& c) {
  if (isDegenerate(a, b, c)) return closestOnDegenerate(p, a, b, c);
  // Ericson, Real-Time Collision Detection, Sect. 5.1.5: test the vertex, then edge Voronoi
  // regions with dot products of the edges and the query offsets; what is left is the face.
  TriangleClosestPoint r;
  const Eigen::Vector3d ab = b - a, ac = c - a, ap = p - a;
  const double d1 = ab.dot(ap), d2 = ac.dot(ap);
  if (d1 <= 0 && d2 <= 0) {
    r.point = a;
    r.barycentric = {1, 0, 0};
    r.region = TriangleRegion::kVertexA;
    return r;
  }
  const Eigen::Vector3d bp = p - b;
  const double d3 = ab.dot(bp), d4 = ac.dot(bp);
  if (d3 >= 0 && d4 <= d3) {
    r.point = b;
    r.barycentric = {0, 1, 0};
    r.region = TriangleRegion::kVertexB;
    return r;
  }
  const double vc = d1 * d4 - d3 * d2;
  if (vc <= 0 && d1 >= 0 && d3 <= 0) {
    const double v = d1 / (d1 - d3);  // d1 - d3 = |ab|^2 > 0 for a non-degenerate triangle
    r.point = a + v * ab;
    r.barycentric = {1 - v, v, 0};
    r.region = TriangleRegion::kEdgeAB;
    return r;
  }
  const Eigen::Vector3d cp = p - c;
  const double d5 = ab.dot(cp), d6 = ac.dot(cp);
  if (d6 >= 0 && d5 <= d6) {
    r.point = c;
    r.barycentric = {0, 0, 1};
    r.region = TriangleRegion::kVertexC;
    return r;
  }
  const double vb = d5 * d2 - d1 * d6;
  if (vb <= 0 && d2 >= 0 && d6 <= 0) {
    const double w = d2 / (d2 - d6);
    r.point = a + w * ac;
    r.barycentric = {1 - w, 0, w};
    r.region = TriangleRegion::kEdgeCA;
    return r;
  }
  const double va = d3 * d6 - d5 * d4;
  if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0) {
    const double w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
    r.point = b + w * (c - b);
    r.barycentric = {0, 1 - w, w};
    r.region = TriangleRegion::kEdgeBC;
    return r;
  }
  const double denom = 1.0 / (va + vb + vc);
  const double v = vb * denom, w = vc * denom;
  r.point = a + ab * v + ac * w;
  r.barycentric = {1 - v - w, v, w};
  r.region = TriangleRegion::kFace;
  return r;
}

// =============================================================================================
// SurfaceDistanceIndex.

StatusOr<SurfaceDistanceIndex> SurfaceDistanceIndex::build(const TriangleMesh& mesh) {
  if (Status s = validateMesh(mesh, "mesh.", /*need_triangles=*/true); !s) return s;
  auto data = std::make_shared<Data>();
  const std::size_t nt = mesh.triangles.size();
  auto vertex = [&](std::uint32_t i) { return mesh.vertices_W[i].cast<double>(); };

  // Keep the triangles with non-zero area (input order).
  std::vector<std::uint8_t> keep(nt, 0);
  tbb::parallel_for(
      tbb::blocked_range<std::size_t>(0, nt, 4096), [&](const tbb::blocked_range<std::size_t>& r) {
        for (std::size_t t = r.begin(); t != r.end(); ++t) {
          const auto& tri = mesh.triangles[t];
          keep[t] = isDegenerate(vertex(tri[0]), vertex(tri[1]), vertex(tri[2])) ? 0 : 1;
        }
      });
  std::vector<std::uint32_t> kept;
  kept.reserve(nt);
  for (std::size_t t = 0; t < nt; ++t)
    if (keep[t]) kept.push_back(static_cast<std::uint32_t>(t));
  data->degenerate = nt - kept.size();
  if (kept.empty())
    return Status::invalidArgument("mesh.triangles", "has no triangle with non-zero area");
  const std::size_t m = kept.size();

  // Weld vertices by exact position, so that adjacency (and with it the pseudonormals) does
  // not depend on whether the mesh shares its vertices.
  const std::size_t nv = mesh.vertices_W.size();
  std::vector<std::uint32_t> order(nv);
  for (std::size_t i = 0; i < nv; ++i) order[i] = static_cast<std::uint32_t>(i);
  auto less_pos = [&](std::uint32_t x, std::uint32_t y) {
    const Eigen::Vector3f& px = mesh.vertices_W[x];
    const Eigen::Vector3f& py = mesh.vertices_W[y];
    if (px.x() != py.x()) return px.x() < py.x();
    if (px.y() != py.y()) return px.y() < py.y();
    if (px.z() != py.z()) return px.z() < py.z();
    return x < y;
  };
  tbb::parallel_sort(order.begin(), order.end(), less_pos);
  std::vector<std::uint32_t> weld(nv);
  std::uint32_t n_welded = 0;
  for (std::size_t i = 0; i < nv; ++i) {
    if (i > 0 && mesh.vertices_W[order[i]] != mesh.vertices_W[order[i - 1]]) ++n_welded;
    weld[order[i]] = n_welded;
  }
  ++n_welded;

  // Per kept triangle: vertices, centroid, welded ids, unit face normal, corner angles.
  std::vector<TriangleVertices> tri(m);
  std::vector<Eigen::Vector3f> centroid(m);
  std::vector<std::array<std::uint32_t, 3>> wid(m);
  // Float normals and angles: ample for a sign test, and half the first-touch memory.
  std::vector<Eigen::Vector3f> face_normal(m);
  std::vector<Eigen::Vector3f> angles(m);
  tbb::parallel_for(
      tbb::blocked_range<std::size_t>(0, m, 4096), [&](const tbb::blocked_range<std::size_t>& r) {
        for (std::size_t k = r.begin(); k != r.end(); ++k) {
          const auto& t = mesh.triangles[kept[k]];
          std::array<Eigen::Vector3d, 3> p;
          for (std::size_t i = 0; i < 3; ++i) {
            const Eigen::Vector3f& v = mesh.vertices_W[t[i]];
            for (std::size_t j = 0; j < 3; ++j) tri[k][3 * i + j] = v[static_cast<Eigen::Index>(j)];
            p[i] = v.cast<double>();
            wid[k][i] = weld[t[i]];
          }
          centroid[k] = ((p[0] + p[1] + p[2]) / 3.0).cast<float>();
          face_normal[k] = (p[1] - p[0]).cross(p[2] - p[0]).normalized().cast<float>();
          for (std::size_t i = 0; i < 3; ++i) {
            const Eigen::Vector3d e1 = p[(i + 1) % 3] - p[i], e2 = p[(i + 2) % 3] - p[i];
            angles[k][static_cast<Eigen::Index>(i)] =
                static_cast<float>(std::atan2(e1.cross(e2).norm(), e1.dot(e2)));
          }
        }
      });

  // Vertex pseudonormals: angle-weighted sum of the incident unit face normals (serial
  // scatter in triangle order: deterministic, and cheap next to the parallel part above).
  std::vector<Eigen::Vector3d> vn(n_welded, Eigen::Vector3d::Zero());
  for (std::size_t k = 0; k < m; ++k)
    for (std::size_t i = 0; i < 3; ++i)
      vn[wid[k][i]] += static_cast<double>(angles[k][static_cast<Eigen::Index>(i)]) *
                       face_normal[k].cast<double>();
  data->vertex_normals.resize(n_welded);
  for (std::size_t v = 0; v < n_welded; ++v) {
    const double len = vn[v].norm();
    data->vertex_normals[v] =
        len > 0 ? Eigen::Vector3f((vn[v] / len).cast<float>()) : Eigen::Vector3f::Zero();
  }
  vn = {};
  angles = {};

  // Edge pseudonormals: sum of the unit normals of the faces sharing the (welded) edge.
  // Edges are found by sorting (edge key, corner slot) pairs: deterministic, no hash map.
  std::vector<std::pair<std::uint64_t, std::uint32_t>> edges(3 * m);
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, m, 4096),
                    [&](const tbb::blocked_range<std::size_t>& r) {
                      for (std::size_t k = r.begin(); k != r.end(); ++k)
                        for (std::size_t i = 0; i < 3; ++i) {
                          const std::uint64_t v0 = wid[k][i], v1 = wid[k][(i + 1) % 3];
                          edges[3 * k + i] = {(std::min(v0, v1) << 32) | std::max(v0, v1),
                                              static_cast<std::uint32_t>(3 * k + i)};
                        }
                    });
  tbb::parallel_sort(edges.begin(), edges.end());
  std::vector<std::array<std::uint32_t, 3>> eid(m);
  for (std::size_t i = 0; i < edges.size();) {
    std::size_t j = i;
    Eigen::Vector3d sum = Eigen::Vector3d::Zero();
    const auto id = static_cast<std::uint32_t>(data->edge_normals.size());
    for (; j < edges.size() && edges[j].first == edges[i].first; ++j) {
      const std::uint32_t slot = edges[j].second;
      sum += face_normal[slot / 3].cast<double>();
      eid[slot / 3][slot % 3] = id;
    }
    const double len = sum.norm();
    data->edge_normals.push_back(len > 0 ? Eigen::Vector3f((sum / len).cast<float>())
                                         : Eigen::Vector3f::Zero());
    i = j;
  }
  edges = {};
  face_normal = {};

  // BVH over the kept triangles, then store the triangle data in leaf order.
  std::vector<std::uint32_t> perm(m);
  for (std::size_t k = 0; k < m; ++k) perm[k] = static_cast<std::uint32_t>(k);
  const NodeCounts counts(m);
  data->nodes.resize(counts.of(m));
  BvhBuilder{tri, centroid, perm, data->nodes, counts}.build(0, 0, m);
  data->vertices.resize(m);
  data->triangle_id.resize(m);
  data->vertex_id.resize(m);
  data->edge_id.resize(m);
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, m, 4096),
                    [&](const tbb::blocked_range<std::size_t>& r) {
                      for (std::size_t s = r.begin(); s != r.end(); ++s) {
                        const std::uint32_t k = perm[s];
                        data->vertices[s] = tri[k];
                        data->triangle_id[s] = kept[k];
                        data->vertex_id[s] = wid[k];
                        data->edge_id[s] = eid[k];
                      }
                    });
  return SurfaceDistanceIndex(std::move(data));
}

std::optional<SurfaceHit> SurfaceDistanceIndex::closest(const Eigen::Vector3d& p_W,
                                                        double max_distance_m) const {
  if (!p_W.allFinite() || !(max_distance_m >= 0)) return std::nullopt;
  const Candidate c = findClosest(*data_, p_W, max_distance_m * max_distance_m);
  if (!c.found) return std::nullopt;
  SurfaceHit hit;
  hit.signed_distance_m = signedDistance(*data_, p_W, c);
  hit.closest_W = c.cp.point;
  hit.triangle = c.id;
  hit.region = c.cp.region;
  return hit;
}

std::size_t SurfaceDistanceIndex::triangleCount() const { return data_->vertices.size(); }
std::size_t SurfaceDistanceIndex::degenerateTriangleCount() const { return data_->degenerate; }
Eigen::Vector3d SurfaceDistanceIndex::boundsMin() const {
  const BvhNode& root = data_->nodes[0];
  return {root.lo[0], root.lo[1], root.lo[2]};
}
Eigen::Vector3d SurfaceDistanceIndex::boundsMax() const {
  const BvhNode& root = data_->nodes[0];
  return {root.hi[0], root.hi[1], root.hi[2]};
}

// =============================================================================================
// Statistics.

StatusOr<DistanceStatistics> summarizeDistances(std::span<const double> signed_distances_m,
                                                std::size_t unmatched_count,
                                                std::size_t invalid_count,
                                                std::span<const double> thresholds_m) {
  if (Status s = validateThresholds(thresholds_m, kInf, "max_distance_m"); !s) return s;
  for (const double d : signed_distances_m)
    if (!std::isfinite(d))
      return Status::invalidArgument("signed_distances_m", "contains NaN or infinite values");
  DistanceStatistics st;
  const std::size_t n = signed_distances_m.size();
  st.matched_count = n;
  st.unmatched_count = unmatched_count;
  st.invalid_count = invalid_count;
  for (const double t : thresholds_m) st.within.push_back({t, 0, 0.0});
  if (n == 0) {
    for (double* v : {&st.mean_signed_m, &st.mean_abs_m, &st.rms_m, &st.std_m, &st.min_signed_m,
                      &st.max_signed_m, &st.max_abs_m, &st.p50_abs_m, &st.p90_abs_m, &st.p95_abs_m,
                      &st.p99_abs_m})
      *v = kNaN;
    return st;
  }
  CompensatedSum sum, sum_abs, sum_sq;
  st.min_signed_m = kInf;
  st.max_signed_m = -kInf;
  for (const double d : signed_distances_m) {
    sum.add(d);
    sum_abs.add(std::abs(d));
    sum_sq.add(d * d);
    st.min_signed_m = std::min(st.min_signed_m, d);
    st.max_signed_m = std::max(st.max_signed_m, d);
  }
  const double nd = static_cast<double>(n);
  st.mean_signed_m = sum.value() / nd;
  st.mean_abs_m = sum_abs.value() / nd;
  st.rms_m = std::sqrt(sum_sq.value() / nd);
  // Two-pass variance: sum d^2 / n - mean^2 cancels catastrophically for a large offset.
  CompensatedSum sum_dev;
  for (const double d : signed_distances_m)
    sum_dev.add((d - st.mean_signed_m) * (d - st.mean_signed_m));
  st.std_m = std::sqrt(sum_dev.value() / nd);
  st.max_abs_m = std::max(std::abs(st.min_signed_m), std::abs(st.max_signed_m));

  std::vector<double> abs_sorted(n);
  for (std::size_t i = 0; i < n; ++i) abs_sorted[i] = std::abs(signed_distances_m[i]);
  tbb::parallel_sort(abs_sorted.begin(), abs_sorted.end());  // a total order: same result always
  st.p50_abs_m = percentileOfSorted(abs_sorted, 0.50);
  st.p90_abs_m = percentileOfSorted(abs_sorted, 0.90);
  st.p95_abs_m = percentileOfSorted(abs_sorted, 0.95);
  st.p99_abs_m = percentileOfSorted(abs_sorted, 0.99);
  const double valid = static_cast<double>(st.validCount());
  for (ThresholdShare& w : st.within) {
    w.count = static_cast<std::size_t>(
        std::upper_bound(abs_sorted.begin(), abs_sorted.end(), w.threshold_m) - abs_sorted.begin());
    w.share = valid > 0 ? static_cast<double>(w.count) / valid : 0.0;
  }
  return st;
}

// =============================================================================================
// Points and meshes to a mesh surface.

Status DistanceOptions::validate() const {
  if (!(max_distance_m > 0))
    return Status::invalidArgument("max_distance_m", "must be positive (or +infinity)");
  return validateThresholds(thresholds_m, max_distance_m, "max_distance_m");
}

StatusOr<DistanceResult> pointsToSurfaceDistance(const SurfaceDistanceIndex& surface,
                                                 std::span<const Eigen::Vector3d> points_W,
                                                 const DistanceOptions& options) {
  if (Status s = options.validate(); !s) return s;
  if (points_W.empty()) return Status::invalidArgument("points_W", "is empty");
  return queryPoints(SurfaceIndexAccess::data(surface), points_W, options);
}

StatusOr<DistanceResult> pointsToSurfaceDistance(const SurfaceDistanceIndex& surface,
                                                 std::span<const Eigen::Vector3f> points_W,
                                                 const DistanceOptions& options) {
  if (Status s = options.validate(); !s) return s;
  if (points_W.empty()) return Status::invalidArgument("points_W", "is empty");
  return queryPoints(SurfaceIndexAccess::data(surface), points_W, options);
}

Status MeshSampling::validate() const {
  if (kind == Kind::kAreaUniform && (!(samples_per_m2 > 0) || !std::isfinite(samples_per_m2)))
    return Status::invalidArgument("samples_per_m2", "must be positive and finite");
  if (max_samples == 0) return Status::invalidArgument("max_samples", "must be positive");
  return Status::ok();
}

namespace {

StatusOr<std::vector<Eigen::Vector3d>> sampleMesh(const TriangleMesh& mesh,
                                                  const MeshSampling& sampling,
                                                  const std::string& prefix) {
  if (Status s = sampling.validate(); !s) return s;
  const bool area = sampling.kind == MeshSampling::Kind::kAreaUniform;
  if (Status s = validateMesh(mesh, prefix, /*need_triangles=*/area); !s) return s;
  if (!area) {
    if (mesh.vertices_W.size() > sampling.max_samples)
      return Status(StatusCode::kResourceExhausted, "more vertices than max_samples",
                    "max_samples");
    std::vector<Eigen::Vector3d> out(mesh.vertices_W.size());
    for (std::size_t i = 0; i < out.size(); ++i) out[i] = mesh.vertices_W[i].cast<double>();
    return out;
  }
  const std::size_t nt = mesh.triangles.size();
  const std::uint64_t seed = sampling.seed;
  // Stream ids of the hash: one for the count of a triangle, then two per sample.
  constexpr std::uint64_t kCountStream = ~0ULL;
  std::vector<std::size_t> count(nt + 1, 0);
  bool too_many = false;
  for (std::size_t t = 0; t < nt; ++t) {  // serial: also the prefix sum; cheap
    const auto& tri = mesh.triangles[t];
    const Eigen::Vector3d a = mesh.vertices_W[tri[0]].cast<double>();
    const Eigen::Vector3d b = mesh.vertices_W[tri[1]].cast<double>();
    const Eigen::Vector3d c = mesh.vertices_W[tri[2]].cast<double>();
    const double expected = 0.5 * (b - a).cross(c - a).norm() * sampling.samples_per_m2;
    if (expected > static_cast<double>(sampling.max_samples)) {
      too_many = true;
      break;
    }
    const double whole = std::floor(expected);
    auto k = static_cast<std::size_t>(whole);
    if (uniform01(seed, t, kCountStream) < expected - whole) ++k;
    count[t + 1] = count[t] + k;
    if (count[t + 1] > sampling.max_samples) {
      too_many = true;
      break;
    }
  }
  if (too_many)
    return Status(StatusCode::kResourceExhausted,
                  "mesh area times samples_per_m2 exceeds max_samples; lower the density",
                  "samples_per_m2");
  const std::size_t total = count[nt];
  if (total == 0)
    return Status::invalidArgument("samples_per_m2",
                                   "gives no sample on this mesh (area times density below 1)");
  std::vector<Eigen::Vector3d> out(total);
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, nt, 1024),
                    [&](const tbb::blocked_range<std::size_t>& r) {
                      for (std::size_t t = r.begin(); t != r.end(); ++t) {
                        const auto& tri = mesh.triangles[t];
                        const Eigen::Vector3d a = mesh.vertices_W[tri[0]].cast<double>();
                        const Eigen::Vector3d b = mesh.vertices_W[tri[1]].cast<double>();
                        const Eigen::Vector3d c = mesh.vertices_W[tri[2]].cast<double>();
                        for (std::size_t k = 0; k < count[t + 1] - count[t]; ++k) {
                          // Uniform in the triangle: sqrt(r1) makes the density uniform in area
                          // (Osada et al., "Shape distributions", 2002, Eq. 1).
                          const double s1 = std::sqrt(uniform01(seed, t, 2 * k));
                          const double r2 = uniform01(seed, t, 2 * k + 1);
                          out[count[t] + k] = (1 - s1) * a + s1 * (1 - r2) * b + s1 * r2 * c;
                        }
                      }
                    });
  return out;
}

}  // namespace

StatusOr<std::vector<Eigen::Vector3d>> sampleMeshSurface(const TriangleMesh& mesh,
                                                         const MeshSampling& sampling) {
  return sampleMesh(mesh, sampling, "mesh.");
}

StatusOr<DistanceResult> meshToSurfaceDistance(const TriangleMesh& from,
                                               const SurfaceDistanceIndex& to,
                                               const MeshSampling& sampling,
                                               const DistanceOptions& options) {
  if (Status s = options.validate(); !s) return s;
  auto samples = sampleMesh(from, sampling, "from.");
  if (!samples) return samples.status();
  return queryPoints(SurfaceIndexAccess::data(to), std::span<const Eigen::Vector3d>(*samples),
                     options);
}

StatusOr<SymmetricDistance> symmetricMeshDistance(const TriangleMesh& a, const TriangleMesh& b,
                                                  const MeshSampling& sampling,
                                                  const DistanceOptions& options) {
  if (Status s = options.validate(); !s) return s;
  DistanceOptions one_sided = options;
  one_sided.keep_per_point = false;
  std::array<DistanceStatistics, 2> stats;
  const std::array<const TriangleMesh*, 2> meshes = {&a, &b};
  const std::array<std::string, 2> names = {"a.", "b."};
  for (std::size_t from = 0; from < 2; ++from) {
    const std::size_t to = 1 - from;
    auto samples = sampleMesh(*meshes[from], sampling, names[from]);
    if (!samples) return samples.status();
    auto index = SurfaceDistanceIndex::build(*meshes[to]);
    if (!index) {
      // build() names "mesh.<field>"; report which mesh it was.
      const Status& s = index.status();
      const std::string field = s.field().rfind("mesh.", 0) == 0 ? s.field().substr(5) : s.field();
      return prefixed(Status(s.code(), s.message(), field), names[to]);
    }
    auto result = queryPoints(SurfaceIndexAccess::data(*index),
                              std::span<const Eigen::Vector3d>(*samples), one_sided);
    if (!result) return result.status();
    stats[from] = std::move(result->stats);
  }
  SymmetricDistance out;
  out.a_to_b = std::move(stats[0]);
  out.b_to_a = std::move(stats[1]);
  out.mean_abs_m = 0.5 * (out.a_to_b.mean_abs_m + out.b_to_a.mean_abs_m);
  out.hausdorff_m = std::max(out.a_to_b.max_abs_m, out.b_to_a.max_abs_m);
  out.complete = out.a_to_b.unmatched_count == 0 && out.b_to_a.unmatched_count == 0;
  return out;
}

// =============================================================================================
// Points to the fused surface of a TSDF volume.

Status TsdfDistanceOptions::validate() const {
  if (!(min_weight >= 0) || !std::isfinite(min_weight))
    return Status::invalidArgument("min_weight", "must be finite and non-negative");
  if (!(max_distance_m >= 0) || !std::isfinite(max_distance_m))
    return Status::invalidArgument("max_distance_m",
                                   "must be finite and non-negative (0 = truncation_m)");
  if (newton_steps < 0 || newton_steps > 8)
    return Status::invalidArgument("newton_steps", "must be in [0, 8]");
  return Status::ok();
}

namespace {

// Smallest gradient norm the Newton step trusts; a well-formed TSDF has |g| >= ~1.
constexpr double kMinGradientNorm = 0.5;

template <class Point>
StatusOr<TsdfDistanceResult> queryTsdf(const TsdfVolume& volume, std::span<const Point> points_W,
                                       const TsdfDistanceOptions& options) {
  if (Status s = options.validate(); !s) return s;
  const double trunc = volume.config().truncation_m;
  if (options.max_distance_m > trunc)
    return Status::invalidArgument(
        "max_distance_m",
        "exceeds the volume's truncation_m; beyond the band distances are unknown");
  const double max_d = options.max_distance_m > 0 ? options.max_distance_m : trunc;
  if (Status s =
          validateThresholds(options.thresholds_m, max_d, "max_distance_m (or truncation_m)");
      !s)
    return s;
  if (points_W.empty()) return Status::invalidArgument("points_W", "is empty");

  const TsdfVolume::Impl& impl = volume.impl();
  const VoxelTree& tree = impl.tree();
  const double vs = volume.voxelSize();
  const std::size_t n = points_W.size();
  std::vector<double> dist(n, kNaN);
  std::vector<PointState> state(n, PointState::kUnmatched);
  std::vector<std::uint8_t> unrefined(n, 0);
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, n, kQueryGrain),
                    [&](const tbb::blocked_range<std::size_t>& r) {
                      ConstVoxelAccessor acc(tree);
                      for (std::size_t i = r.begin(); i != r.end(); ++i) {
                        const Eigen::Vector3d p = toDouble(points_W[i]);
                        if (!p.allFinite()) {
                          state[i] = PointState::kInvalid;
                          continue;
                        }
                        FieldSample s;
                        if (!sampleField(acc, impl, vs, options.min_weight, p, s)) continue;
                        // A raw value at the band's edge is saturated (clamped by carving, or the
                        // last voxel of the band): the surface is at least that far, the distance
                        // unknown.
                        if (!(std::abs(s.distance_m) < trunc)) continue;
                        // Newton iteration on the zero level set (see
                        // TsdfDistanceOptions::newton_steps).
                        Eigen::Vector3d foot = p;
                        int steps = 0;
                        for (FieldSample at = s; steps < options.newton_steps; ++steps) {
                          const double g2 = at.gradient.squaredNorm();
                          if (!(g2 >= kMinGradientNorm * kMinGradientNorm)) break;
                          foot -= (at.distance_m / g2) * at.gradient;
                          if (steps + 1 < options.newton_steps &&
                              !sampleField(acc, impl, vs, options.min_weight, foot, at)) {
                            ++steps;  // this step was taken; the next cannot be
                            break;
                          }
                        }
                        if (steps < options.newton_steps) unrefined[i] = 1;
                        const double d = steps == 0
                                             ? s.distance_m
                                             : std::copysign((foot - p).norm(), s.distance_m);
                        if (!(std::abs(d) <= max_d)) {
                          unrefined[i] = 0;
                          continue;
                        }
                        dist[i] = d;
                        state[i] = PointState::kMatched;
                      }
                    });
  auto stats = summarizeStates(dist, state, options.thresholds_m);
  if (!stats) return stats.status();
  TsdfDistanceResult result;
  result.stats = std::move(stats).value();
  for (const std::uint8_t u : unrefined) result.unrefined_count += u;
  if (options.keep_per_point) result.signed_distances_m = std::move(dist);
  return result;
}

}  // namespace

StatusOr<TsdfDistanceResult> pointsToTsdfDistance(const TsdfVolume& volume,
                                                  std::span<const Eigen::Vector3d> points_W,
                                                  const TsdfDistanceOptions& options) {
  return queryTsdf(volume, points_W, options);
}

StatusOr<TsdfDistanceResult> pointsToTsdfDistance(const TsdfVolume& volume,
                                                  std::span<const Eigen::Vector3f> points_W,
                                                  const TsdfDistanceOptions& options) {
  return queryTsdf(volume, points_W, options);
}

}  // namespace adit::mapping
