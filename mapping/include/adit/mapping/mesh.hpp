// A triangle mesh in the world frame, as produced by the mesher and consumed by the exporters
// and the comparison primitive.
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <vector>

namespace adit::mapping {

struct TriangleMesh {
  std::vector<Eigen::Vector3f> vertices_W;  // metres
  std::vector<Eigen::Vector3f> normals_W;   // unit, per vertex; empty or one per vertex
  std::vector<std::array<std::uint32_t, 3>>
      triangles;  // counter-clockwise seen from outside (+sdf side)

  std::size_t vertexCount() const { return vertices_W.size(); }
  std::size_t triangleCount() const { return triangles.size(); }
  bool empty() const { return triangles.empty(); }
};

}  // namespace adit::mapping
