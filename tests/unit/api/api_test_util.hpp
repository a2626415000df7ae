// Helpers for the api tests: unique temporary directories and an analytic sphere scanned by
// point sensors.
#pragma once

#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <atomic>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <vector>

#include "adit/api/map_service.hpp"
#include "adit/mapping/mesh_io.hpp"

namespace adit::api::test {

class TempDir {
 public:
  TempDir() {
    static std::atomic<int> counter{0};
    const auto stamp = std::chrono::steady_clock::now().time_since_epoch().count();
    path_ = std::filesystem::temp_directory_path() /
            ("adit_api_test_" + std::to_string(::getpid()) + "_" + std::to_string(stamp) + "_" +
             std::to_string(counter++));
    std::filesystem::create_directories(path_);
  }
  ~TempDir() {
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  std::string str() const { return path_.string(); }
  const std::filesystem::path& path() const { return path_; }

 private:
  std::filesystem::path path_;
};

inline constexpr double kSphereRadius = 0.5;

// Sensor k (of 6) sits on an axis at 1.5 m from the sphere's centre (the origin) with an
// identity rotation; it sees the points of a Fibonacci lattice on the sphere that face it.
inline Measurement sphereMeasurement(int k, int lattice = 20000, ViewId view = 0) {
  static const Eigen::Vector3d kAxes[6] = {{1.5, 0, 0},  {-1.5, 0, 0}, {0, 1.5, 0},
                                           {0, -1.5, 0}, {0, 0, 1.5},  {0, 0, -1.5}};
  const Eigen::Vector3d o = kAxes[k % 6];
  Measurement m;
  m.kind = Measurement::Kind::kPoints;
  m.T_W_S = Eigen::Matrix4d::Identity();
  m.T_W_S.block<3, 1>(0, 3) = o;
  m.view_id = view;
  m.stamp_ns = 1'000'000 * (k + 1);
  const double golden = M_PI * (3.0 - std::sqrt(5.0));
  for (int i = 0; i < lattice; ++i) {
    const double z = 1.0 - 2.0 * (i + 0.5) / lattice;
    const double r = std::sqrt(1.0 - z * z);
    const Eigen::Vector3d n(r * std::cos(golden * i), r * std::sin(golden * i), z);
    const Eigen::Vector3d p = kSphereRadius * n;
    if (n.dot((o - p).normalized()) < 0.2) continue;  // grazing or back-facing
    m.points.points_S.push_back((p - o).cast<float>());
  }
  return m;
}

inline IngestRequest sphereBatch(const std::string& map, const std::string& run, int first,
                                 int count, ViewId first_view = 0) {
  IngestRequest req;
  req.map = map;
  req.run = run;
  for (int k = first; k < first + count; ++k)
    req.measurements.push_back(
        sphereMeasurement(k, 20000, first_view == 0 ? 0 : first_view + static_cast<ViewId>(k)));
  return req;
}

inline ServiceConfig testConfig(const TempDir& dir) {
  ServiceConfig c;
  c.storage_dir = dir.str();
  c.snapshot_every_batches = 0;  // tests take snapshots explicitly
  c.snapshot_every_wal_bytes = 0;
  // Exact deltas: the tests compare them block for block (the tolerance has its own test).
  c.mesh_delta_tolerance_voxels = 0;
  return c;
}

inline std::unique_ptr<MapService> openService(const ServiceConfig& c) {
  auto s = MapService::open(c);
  EXPECT_TRUE(s.isOk()) << s.status().toString();
  return s.isOk() ? std::move(*s) : nullptr;
}

// Decodes PLY bytes with mapping's reader (through a file).
inline mapping::TriangleMesh decodePly(const std::string& bytes, const TempDir& dir) {
  static std::atomic<int> n{0};
  const std::string path = (dir.path() / ("decoded_" + std::to_string(n++) + ".ply")).string();
  {
    std::ofstream out(path, std::ios::binary);
    out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  }
  auto m = mapping::readPly(path);
  EXPECT_TRUE(m.isOk()) << m.status().toString();
  std::filesystem::remove(path);
  return m.isOk() ? std::move(*m) : mapping::TriangleMesh{};
}

// Triangles as sorted vertex-position triples, sorted: equal for meshes with the same surface
// whatever their vertex and triangle order.
inline std::vector<std::array<float, 9>> canonicalTriangles(const mapping::TriangleMesh& m) {
  std::vector<std::array<float, 9>> out;
  for (const auto& t : m.triangles) {
    std::array<std::array<float, 3>, 3> v;
    for (int i = 0; i < 3; ++i)
      v[i] = {m.vertices_W[t[i]].x(), m.vertices_W[t[i]].y(), m.vertices_W[t[i]].z()};
    // Rotate so the smallest vertex is first (keeps the orientation).
    int s = 0;
    for (int i = 1; i < 3; ++i)
      if (v[i] < v[s]) s = i;
    std::array<float, 9> row;
    for (int i = 0; i < 3; ++i)
      for (int c = 0; c < 3; ++c) row[i * 3 + c] = v[(s + i) % 3][c];
    out.push_back(row);
  }
  std::sort(out.begin(), out.end());
  return out;
}

inline double meshArea(const mapping::TriangleMesh& m) {
  double a = 0;
  for (const auto& t : m.triangles) {
    const Eigen::Vector3d p0 = m.vertices_W[t[0]].cast<double>();
    const Eigen::Vector3d p1 = m.vertices_W[t[1]].cast<double>();
    const Eigen::Vector3d p2 = m.vertices_W[t[2]].cast<double>();
    a += 0.5 * (p1 - p0).cross(p2 - p0).norm();
  }
  return a;
}

}  // namespace adit::api::test
