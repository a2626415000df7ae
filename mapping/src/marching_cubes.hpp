// Marching-cubes case table, generated when the program starts from first principles (no
// published table is copied), plus a small dense-grid mesher that tests use to check the table
// on its own.
//
// Conventions shared by the table, the mesher (mesher.cpp) and the tests:
//   * corner c in [0, 8) sits at offset (c & 1, (c >> 1) & 1, (c >> 2) & 1) from the cube's min
//     corner; bit c of a case index is set when corner c is *inside* (distance < 0). A distance
//     of exactly 0 counts as outside, so every edge has a well-defined crossing or none.
//   * edge e in [0, 12) runs along axis a = e / 4 (0 = x, 1 = y, 2 = z) from its lower corner
//     to lower + e_a; the lower corner's other two coordinates, in increasing axis order, are
//     (e & 1, (e >> 1) & 1). Its coordinate along a is 0.
//   * triangles list edge ids and are counter-clockwise seen from outside (the +distance side),
//     i.e. (v1 - v0) x (v2 - v0) points out of the solid.
//
// How the table is built (marching_cubes.cpp):
//   1. every edge whose two corners differ in sign gets a vertex;
//   2. on each of the six faces the vertices are joined by segments: a face has 0, 2 or 4
//      crossings. Two crossings give one segment. Four crossings (an ambiguous face: the corners
//      on each diagonal share a sign) are resolved by one fixed rule: the two corners of the
//      diagonal through the face's min corner (face coordinates (0,0) and (1,1)) stay joined
//      across the face centre and the other two corners are cut off by one segment each. The
//      rule reads only that face's four corner signs and its position in world axes, so the two
//      cubes that share a face always build the same segments and the surface is closed; it is
//      also unchanged when all signs flip, so complementary cases give the same segments.
//   3. each segment is directed by t = g x n_f (g: in-face direction from the inside corners
//      towards the outside ones, n_f: the face's outward normal); the directed segments chain
//      into closed loops that run counter-clockwise seen from outside (Stokes orientation of the
//      surface patch whose normal is g);
//   4. each loop is fan-triangulated from an apex whose diagonals do not join two vertices of a
//      common cube face where that is possible (a diagonal inside a face could be made by the
//      neighbouring cube too and then four triangles would share one edge); ties go to the
//      smallest edge id, so the choice does not depend on the loop's direction and a
//      complementary case is exactly the same triangles reversed.
#pragma once

#include <array>
#include <cstdint>
#include <span>

#include "adit/mapping/mesh.hpp"

namespace adit::mapping::mc {

inline constexpr int kCorners = 8;
inline constexpr int kEdges = 12;
inline constexpr int kCases = 256;
// Upper bound of triangles per case (loops total at most 12 vertices; the generator checks it).
inline constexpr int kMaxTriangles = 12;

constexpr int edgeAxis(int e) { return e >> 2; }

// Offset of the lower corner of edge e from the cube's min corner.
constexpr std::array<int, 3> edgeLower(int e) {
  const int a = edgeAxis(e);
  const int o1 = a == 0 ? 1 : 0;
  const int o2 = a == 2 ? 1 : 2;
  std::array<int, 3> l{0, 0, 0};
  l[static_cast<std::size_t>(o1)] = e & 1;
  l[static_cast<std::size_t>(o2)] = (e >> 1) & 1;
  return l;
}

constexpr std::array<int, 3> cornerOffset(int c) { return {c & 1, (c >> 1) & 1, (c >> 2) & 1}; }

struct CubeCase {
  std::uint8_t triangle_count = 0;
  std::array<std::array<std::uint8_t, 3>, kMaxTriangles> triangles{};  // edge ids
};

struct Table {
  std::array<CubeCase, kCases> cases{};
  // True when the generator's own invariants held for every case (each crossing has exactly
  // one incoming and one outgoing face segment; no case exceeds kMaxTriangles). Tests assert it;
  // the mesher never sees an inconsistent table in a correct build.
  bool consistent = true;
};

// The table, built on first use (also forced at static initialisation in marching_cubes.cpp).
// Thread-safe.
const Table& table();

// Reference mesher for tests: marches a dense grid of samples values[(x * ny + y) * nz + z]
// (sample (x, y, z) at position (x, y, z) * spacing) with the table, welding vertices by edge.
// Every cube is meshed; no weights. Vertices are placed by linear interpolation.
TriangleMesh marchDenseGrid(std::span<const float> values, int nx, int ny, int nz, float spacing);

}  // namespace adit::mapping::mc
