#include "marching_cubes.hpp"

#include <unordered_map>
#include <utility>
#include <vector>

namespace adit::mapping::mc {

namespace {

using Vec3 = std::array<double, 3>;
using Coord3 = std::array<int, 3>;

Vec3 sub(const Vec3& a, const Vec3& b) { return {a[0] - b[0], a[1] - b[1], a[2] - b[2]}; }
double dot(const Vec3& a, const Vec3& b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
Vec3 cross(const Vec3& a, const Vec3& b) {
  return {a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]};
}

int cornerIndex(const Coord3& p) { return p[0] | (p[1] << 1) | (p[2] << 2); }

// Inverse of edgeLower: the edge along `axis` whose lower corner is `lower` (lower[axis] == 0).
int edgeId(int axis, const Coord3& lower) {
  const int o1 = axis == 0 ? 1 : 0;
  const int o2 = axis == 2 ? 1 : 2;
  return axis * 4 + lower[static_cast<std::size_t>(o1)] + 2 * lower[static_cast<std::size_t>(o2)];
}

Vec3 edgeMidpoint(int e) {
  const Coord3 l = edgeLower(e);
  Vec3 m{static_cast<double>(l[0]), static_cast<double>(l[1]), static_cast<double>(l[2])};
  m[static_cast<std::size_t>(edgeAxis(e))] += 0.5;
  return m;
}

// The common cube face of edges e1 != e2 as 2 * axis + side, or -1 (face (b, s): coordinate b
// equals s). Two distinct edges share at most one face.
int commonFace(int e1, int e2) {
  const Coord3 l1 = edgeLower(e1), l2 = edgeLower(e2);
  for (int b = 0; b < 3; ++b) {
    if (b == edgeAxis(e1) || b == edgeAxis(e2)) continue;
    if (l1[static_cast<std::size_t>(b)] == l2[static_cast<std::size_t>(b)])
      return 2 * b + l1[static_cast<std::size_t>(b)];
  }
  return -1;
}

// Builds the triangles of one case; returns false if an invariant broke.
bool buildCase(int cube_case, CubeCase& out) {
  auto inside = [&](const Coord3& p) { return ((cube_case >> cornerIndex(p)) & 1) != 0; };
  std::array<int, kEdges> next;
  next.fill(-1);
  std::array<int, kEdges> incoming{};
  std::array<bool, kEdges> crossed{};
  for (int e = 0; e < kEdges; ++e) {
    Coord3 hi = edgeLower(e);
    hi[static_cast<std::size_t>(edgeAxis(e))] = 1;
    crossed[static_cast<std::size_t>(e)] = inside(edgeLower(e)) != inside(hi);
  }
  bool ok = true;

  // Step 2-3: directed segments on the six faces.
  for (int a = 0; a < 3; ++a) {
    const int p = a == 0 ? 1 : 0;  // face coordinates (p, q): the other axes, increasing
    const int q = a == 2 ? 1 : 2;
    const auto ap = static_cast<std::size_t>(a), pp = static_cast<std::size_t>(p),
               qp = static_cast<std::size_t>(q);
    for (int s = 0; s < 2; ++s) {
      auto faceCorner = [&](int i, int j) {
        Coord3 c{};
        c[ap] = s;
        c[pp] = i;
        c[qp] = j;
        return c;
      };
      auto edgeAlongP = [&](int j) {
        Coord3 l{};
        l[ap] = s;
        l[qp] = j;
        return edgeId(p, l);
      };
      auto edgeAlongQ = [&](int i) {
        Coord3 l{};
        l[ap] = s;
        l[pp] = i;
        return edgeId(q, l);
      };
      // Around the face: (0,0) -E0- (1,0) -E1- (1,1) -E2- (0,1) -E3- (0,0).
      const std::array<int, 4> face_edges = {edgeAlongP(0), edgeAlongQ(1), edgeAlongP(1),
                                             edgeAlongQ(0)};
      Vec3 centre{};
      centre[ap] = s;
      centre[pp] = 0.5;
      centre[qp] = 0.5;
      Vec3 n_f{};
      n_f[ap] = s ? 1.0 : -1.0;
      auto cornerPos = [&](const Coord3& c) {
        return Vec3{static_cast<double>(c[0]), static_cast<double>(c[1]),
                    static_cast<double>(c[2])};
      };
      // g: towards the outside (positive) corners, in the face plane.
      auto towardsOutside = [&](const Coord3& c) {
        Vec3 g = sub(cornerPos(c), centre);
        if (inside(c))
          for (double& v : g) v = -v;
        return g;
      };
      auto addSegment = [&](int e0, int e1, const Vec3& g) {
        const Vec3 t = cross(g, n_f);
        if (dot(sub(edgeMidpoint(e1), edgeMidpoint(e0)), t) < 0) std::swap(e0, e1);
        if (next[static_cast<std::size_t>(e0)] != -1 || incoming[static_cast<std::size_t>(e1)] != 0)
          ok = false;
        next[static_cast<std::size_t>(e0)] = e1;
        ++incoming[static_cast<std::size_t>(e1)];
      };

      std::array<int, 4> hits{};
      int n_hits = 0;
      for (int e : face_edges)
        if (crossed[static_cast<std::size_t>(e)]) hits[static_cast<std::size_t>(n_hits++)] = e;
      if (n_hits == 2) {
        Vec3 g{};
        for (int i = 0; i < 2; ++i)
          for (int j = 0; j < 2; ++j) {
            const Vec3 gc = towardsOutside(faceCorner(i, j));
            for (int k = 0; k < 3; ++k)
              g[static_cast<std::size_t>(k)] += gc[static_cast<std::size_t>(k)];
          }
        addSegment(hits[0], hits[1], g);
      } else if (n_hits == 4) {
        // Ambiguous face: keep the (0,0)-(1,1) diagonal joined, cut off (1,0) and (0,1).
        addSegment(face_edges[0], face_edges[1], towardsOutside(faceCorner(1, 0)));
        addSegment(face_edges[2], face_edges[3], towardsOutside(faceCorner(0, 1)));
      } else if (n_hits != 0) {
        ok = false;  // a face cannot have an odd number of crossings
      }
    }
  }
  for (int e = 0; e < kEdges; ++e) {
    const auto ei = static_cast<std::size_t>(e);
    const bool linked = next[ei] != -1 && incoming[ei] == 1;
    if (crossed[ei] != linked) ok = false;
    if (!crossed[ei] && (next[ei] != -1 || incoming[ei] != 0)) ok = false;
  }
  if (!ok) return false;

  // Step 4: loops, apex choice, fans.
  std::array<bool, kEdges> visited{};
  int n_tri = 0;
  for (int start = 0; start < kEdges; ++start) {
    if (!crossed[static_cast<std::size_t>(start)] || visited[static_cast<std::size_t>(start)])
      continue;
    std::vector<int> loop;
    for (int e = start; !visited[static_cast<std::size_t>(e)];
         e = next[static_cast<std::size_t>(e)]) {
      visited[static_cast<std::size_t>(e)] = true;
      loop.push_back(e);
      if (loop.size() > kEdges) return false;
    }
    if (loop.front() != start || next[static_cast<std::size_t>(loop.back())] != start) return false;
    const int n = static_cast<int>(loop.size());
    if (n < 3) return false;
    // Apex. A diagonal between two vertices of one face lies in that face, where the
    // neighbouring cube could draw the same diagonal (four triangles on one edge). Only the
    // cube on the face's + side may draw such diagonals: diagonals in a cube's +x/+y/+z faces
    // are ruled out, those in its -x/-y/-z faces are avoided where possible. Ties go to the
    // smallest edge id. (Only faces with four crossings have diagonals that are not segments.)
    int best = -1;
    std::pair<int, int> best_cost{0, 0};
    for (int i = 0; i < n; ++i) {
      std::pair<int, int> cost{0, 0};
      for (int k = 2; k <= n - 2; ++k) {
        const int f = commonFace(loop[static_cast<std::size_t>(i)],
                                 loop[static_cast<std::size_t>((i + k) % n)]);
        if (f < 0) continue;
        if (f & 1)
          ++cost.first;
        else
          ++cost.second;
      }
      if (best < 0 || cost < best_cost ||
          (cost == best_cost &&
           loop[static_cast<std::size_t>(i)] < loop[static_cast<std::size_t>(best)])) {
        best = i;
        best_cost = cost;
      }
    }
    if (best_cost.first != 0) return false;
    for (int k = 1; k + 1 < n; ++k) {
      if (n_tri >= kMaxTriangles) return false;
      auto& tri = out.triangles[static_cast<std::size_t>(n_tri++)];
      tri[0] = static_cast<std::uint8_t>(loop[static_cast<std::size_t>(best)]);
      tri[1] = static_cast<std::uint8_t>(loop[static_cast<std::size_t>((best + k) % n)]);
      tri[2] = static_cast<std::uint8_t>(loop[static_cast<std::size_t>((best + k + 1) % n)]);
    }
  }
  out.triangle_count = static_cast<std::uint8_t>(n_tri);
  return true;
}

Table generate() {
  Table t;
  for (int c = 0; c < kCases; ++c)
    if (!buildCase(c, t.cases[static_cast<std::size_t>(c)])) t.consistent = false;
  return t;
}

// Builds the table while the program loads rather than inside the first meshing call.
[[maybe_unused]] const Table& kBuiltAtStartup = table();

}  // namespace

const Table& table() {
  static const Table t = generate();
  return t;
}

TriangleMesh marchDenseGrid(std::span<const float> values, int nx, int ny, int nz, float spacing) {
  TriangleMesh mesh;
  if (nx < 2 || ny < 2 || nz < 2 ||
      values.size() != static_cast<std::size_t>(nx) * static_cast<std::size_t>(ny) *
                           static_cast<std::size_t>(nz))
    return mesh;
  auto index = [&](int x, int y, int z) {
    return (static_cast<std::size_t>(x) * static_cast<std::size_t>(ny) +
            static_cast<std::size_t>(y)) *
               static_cast<std::size_t>(nz) +
           static_cast<std::size_t>(z);
  };
  std::unordered_map<std::size_t, std::uint32_t> vertex_of_edge;  // key: 3 * sample + axis
  const Table& tab = table();
  for (int x = 0; x + 1 < nx; ++x)
    for (int y = 0; y + 1 < ny; ++y)
      for (int z = 0; z + 1 < nz; ++z) {
        int cube_case = 0;
        for (int c = 0; c < kCorners; ++c) {
          const Coord3 o = cornerOffset(c);
          if (values[index(x + o[0], y + o[1], z + o[2])] < 0) cube_case |= 1 << c;
        }
        const CubeCase& cc = tab.cases[static_cast<std::size_t>(cube_case)];
        for (int t = 0; t < cc.triangle_count; ++t) {
          std::array<std::uint32_t, 3> tri{};
          for (int k = 0; k < 3; ++k) {
            const int e = cc.triangles[static_cast<std::size_t>(t)][static_cast<std::size_t>(k)];
            const Coord3 l = edgeLower(e);
            const int a = edgeAxis(e);
            const Coord3 lo{x + l[0], y + l[1], z + l[2]};
            const std::size_t key = 3 * index(lo[0], lo[1], lo[2]) + static_cast<std::size_t>(a);
            auto [it, inserted] =
                vertex_of_edge.try_emplace(key, static_cast<std::uint32_t>(mesh.vertices_W.size()));
            if (inserted) {
              Coord3 hi = lo;
              ++hi[static_cast<std::size_t>(a)];
              const float d0 = values[index(lo[0], lo[1], lo[2])];
              const float d1 = values[index(hi[0], hi[1], hi[2])];
              const float s = d0 / (d0 - d1);
              Eigen::Vector3f p(static_cast<float>(lo[0]), static_cast<float>(lo[1]),
                                static_cast<float>(lo[2]));
              p[a] += s;
              mesh.vertices_W.push_back(p * spacing);
            }
            tri[static_cast<std::size_t>(k)] = it->second;
          }
          mesh.triangles.push_back(tri);
        }
      }
  return mesh;
}

}  // namespace adit::mapping::mc
