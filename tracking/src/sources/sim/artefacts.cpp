#include "adit/tracking/sources/sim/artefacts.hpp"

#include <algorithm>
#include <cmath>
#include <random>

namespace adit::tracking::sim {

namespace {

Eigen::Isometry3d frameWithNormal(const Eigen::Vector3d& point, const Eigen::Vector3d& normal) {
  const Eigen::Vector3d z = normal.normalized();
  const Eigen::Vector3d helper =
      std::abs(z.x()) < 0.9 ? Eigen::Vector3d::UnitX() : Eigen::Vector3d::UnitY();
  const Eigen::Vector3d x = (helper - helper.dot(z) * z).normalized();
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear().col(0) = x;
  T.linear().col(1) = z.cross(x);
  T.linear().col(2) = z;
  T.translation() = point;
  return T;
}

Material noiseMaterial(double albedo, double wavelength_m, std::uint32_t seed) {
  Material m;
  m.kind = Material::Kind::kNoise;
  m.albedo = albedo;
  m.wavelength_m = wavelength_m;
  m.texture_seed = seed;
  return m;
}

}  // namespace

SceneDescription makePlaneScene(const Eigen::Vector3d& point_W, const Eigen::Vector3d& normal_W,
                                double half_extent_m) {
  SceneDescription d;
  d.name = "plane";
  AnalyticPrimitive p;
  p.kind = AnalyticPrimitive::Kind::kRectangle;
  p.name = "plane";
  p.T_W_P = frameWithNormal(point_W, normal_W);
  p.half_x = p.half_y = half_extent_m;
  p.material = noiseMaterial(0.6, 0.2, 11);
  d.primitives.push_back(p);
  return d;
}

SceneDescription makeSphereScene(const Eigen::Vector3d& centre_W, double radius_m) {
  SceneDescription d;
  d.name = "sphere";
  AnalyticPrimitive p;
  p.kind = AnalyticPrimitive::Kind::kSphere;
  p.name = "sphere";
  p.T_W_P.translation() = centre_W;
  p.radius = radius_m;
  p.material = noiseMaterial(0.6, 0.2 * radius_m, 12);
  d.primitives.push_back(p);
  d.truth.spheres.push_back({"sphere", centre_W, radius_m});
  return d;
}

SceneDescription makeBallBarScene(const BallBarConfig& c) {
  SceneDescription d;
  d.name = "ballbar";
  AnalyticPrimitive plate;
  plate.kind = AnalyticPrimitive::Kind::kRectangle;
  plate.name = "plate";
  plate.half_x = 0.5 * c.plate_x_m;
  plate.half_y = 0.5 * c.plate_y_m;
  plate.material = Material{Material::Kind::kUniform, 0.85};  // white matt paint
  d.primitives.push_back(plate);
  const Eigen::Vector3d c1(-0.5 * c.centre_distance_m, 0, c.radius1_m);
  const Eigen::Vector3d c2(0.5 * c.centre_distance_m, 0, c.radius2_m);
  // The spheres rest on the plate, so their centres differ in height by the radius difference;
  // place them so the centre distance is exact.
  const double dz = c2.z() - c1.z();
  const double dx = std::sqrt(c.centre_distance_m * c.centre_distance_m - dz * dz);
  const Eigen::Vector3d bar_dir(std::cos(c.bar_yaw_rad), std::sin(c.bar_yaw_rad), 0);
  const Eigen::Vector3d bar_mid(c.bar_x_m, c.bar_y_m, 0);
  const Eigen::Vector3d s1 = bar_mid - 0.5 * dx * bar_dir + Eigen::Vector3d(0, 0, c.radius1_m);
  const Eigen::Vector3d s2 = bar_mid + 0.5 * dx * bar_dir + Eigen::Vector3d(0, 0, c.radius2_m);
  int k = 1;
  for (const auto& [centre, r] : {std::pair{s1, c.radius1_m}, std::pair{s2, c.radius2_m}}) {
    AnalyticPrimitive s;
    s.kind = AnalyticPrimitive::Kind::kSphere;
    s.name = "sphere" + std::to_string(k);
    s.T_W_P.translation() = centre;
    s.radius = r;
    s.material = Material{Material::Kind::kUniform, 0.8};
    d.primitives.push_back(s);
    d.truth.spheres.push_back({s.name, centre, r});
    ++k;
  }
  d.truth.sphere_centre_distance_m = (s2 - s1).norm();
  std::mt19937_64 rng(c.seed);
  const double margin = 0.01 + c.marker_radius_m;
  std::uniform_real_distribution<double> ux(-plate.half_x + margin, plate.half_x - margin);
  std::uniform_real_distribution<double> uy(-plate.half_y + margin, plate.half_y - margin);
  for (int attempt = 0;
       attempt < 100000 && static_cast<int>(d.truth.marker_centres_W.size()) < c.marker_count;
       ++attempt) {
    const Eigen::Vector3d m(ux(rng), uy(rng), 1e-4);
    bool ok = true;
    for (const auto& s : d.truth.spheres) {
      if ((m.head<2>() - s.centre_W.head<2>()).norm() < s.radius_m + c.marker_min_spacing_m) {
        ok = false;
      }
    }
    for (const auto& o : d.truth.marker_centres_W) {
      if ((m - o).norm() < c.marker_min_spacing_m) ok = false;
    }
    if (!ok) continue;
    d.truth.marker_centres_W.push_back(m);
    AnalyticPrimitive disc;
    disc.kind = AnalyticPrimitive::Kind::kDisc;
    disc.name = "marker" + std::to_string(d.truth.marker_centres_W.size());
    disc.T_W_P.translation() = m;
    disc.radius = c.marker_radius_m;
    disc.material = Material{Material::Kind::kUniform, 0.04};
    d.primitives.push_back(disc);
  }
  // A dark table under the plate so the plate's edges are visible.
  AnalyticPrimitive table;
  table.kind = AnalyticPrimitive::Kind::kRectangle;
  table.name = "table";
  table.half_x = table.half_y = 2.0;
  table.T_W_P.translation() = Eigen::Vector3d(0, 0, -0.01);
  table.material = noiseMaterial(0.25, 0.1, 21);
  d.primitives.push_back(table);
  return d;
}

SceneDescription makeBentPlateScene(const BentPlateConfig& c) {
  SceneDescription d;
  d.name = "plate";
  AnalyticPrimitive plate;
  plate.kind = AnalyticPrimitive::Kind::kCylinderPatch;
  plate.name = "bent_plate";
  plate.radius = c.bend_radius_m;
  plate.half_angle_rad = 0.5 * c.arc_length_m / c.bend_radius_m;
  plate.half_y = 0.5 * c.width_m;
  // Texture-less steel (the point of 000_ffe26f2a8e264b69.txt: smooth texture-less plates).
  plate.material = Material{Material::Kind::kUniform, 0.55};
  d.primitives.push_back(plate);
  AnalyticPrimitive floor;
  floor.kind = AnalyticPrimitive::Kind::kRectangle;
  floor.name = "floor";
  floor.half_x = floor.half_y = 15.0;
  floor.T_W_P.translation() = Eigen::Vector3d(0, 0, -0.005);
  floor.material = noiseMaterial(0.3, 0.5, 31);
  d.primitives.push_back(floor);
  d.truth.cylinder_axis_point_W = Eigen::Vector3d(0, 0, c.bend_radius_m);
  d.truth.cylinder_axis_dir_W = Eigen::Vector3d::UnitY();
  d.truth.cylinder_radius_m = c.bend_radius_m;
  return d;
}

SceneDescription makeChessboardScene(const ChessboardConfig& c) {
  SceneDescription d;
  d.name = "chessboard";
  AnalyticPrimitive board;
  board.kind = AnalyticPrimitive::Kind::kRectangle;
  board.name = "chessboard";
  board.checker_squares_x = c.inner_corners_x + 1;
  board.checker_squares_y = c.inner_corners_y + 1;
  board.checker_size_m = c.square_m;
  board.half_x = 0.5 * c.square_m * board.checker_squares_x + c.border_m;
  board.half_y = 0.5 * c.square_m * board.checker_squares_y + c.border_m;
  board.material = Material{Material::Kind::kChessboard, 0.85};
  board.material.dark_albedo = 0.05;
  d.primitives.push_back(board);
  for (int j = 0; j < c.inner_corners_y; ++j) {
    for (int i = 0; i < c.inner_corners_x; ++i) {
      d.truth.chessboard_corners_W.emplace_back((i - 0.5 * (c.inner_corners_x - 1)) * c.square_m,
                                                (j - 0.5 * (c.inner_corners_y - 1)) * c.square_m,
                                                0.0);
    }
  }
  return d;
}

// --- Procedural tunnel ------------------------------------------------------------------------

namespace {

struct Drive {
  std::vector<Eigen::Vector2d> line;
  double half_width = 2.5;
};

double distanceToPolyline(const std::vector<Eigen::Vector2d>& line, const Eigen::Vector2d& p) {
  double best = 1e300;
  for (std::size_t i = 0; i + 1 < line.size(); ++i) {
    const Eigen::Vector2d a = line[i], ab = line[i + 1] - line[i];
    const double l2 = ab.squaredNorm();
    const double s = l2 > 0 ? std::clamp((p - a).dot(ab) / l2, 0.0, 1.0) : 0.0;
    best = std::min(best, (a + s * ab - p).norm());
  }
  return best;
}

}  // namespace

SceneDescription makeTunnelScene(const TunnelConfig& c) {
  SceneDescription d;
  d.name = "tunnel";
  const double hw = 0.5 * c.width_m;
  // Main drive: straight, a left bend, straight.
  Drive main_drive;
  main_drive.half_width = hw;
  Eigen::Vector2d p(0, 0);
  double heading = 0;
  main_drive.line.push_back(p);
  p += Eigen::Vector2d(c.straight1_m, 0);
  main_drive.line.push_back(p);
  const double bend = c.bend_angle_deg * M_PI / 180.0;
  const int bend_steps = std::max(2, static_cast<int>(std::ceil(c.bend_radius_m * bend / 0.5)));
  const Eigen::Vector2d centre = p + Eigen::Vector2d(0, c.bend_radius_m);
  for (int k = 1; k <= bend_steps; ++k) {
    heading = bend * k / bend_steps;
    main_drive.line.push_back(centre + c.bend_radius_m *
                                           Eigen::Vector2d(std::sin(heading), -std::cos(heading)));
  }
  p = main_drive.line.back();
  const Eigen::Vector2d dir(std::cos(heading), std::sin(heading));
  const Eigen::Vector2d mid = p + 0.5 * c.straight2_m * dir;
  p += c.straight2_m * dir;
  main_drive.line.push_back(p);
  // The cross drive through the middle of the second straight.
  const Eigen::Vector2d left(-dir.y(), dir.x());
  Drive cross;
  cross.half_width = hw;
  cross.line = {mid - 0.5 * c.cross_length_m * left, mid + 0.5 * c.cross_length_m * left};
  // The muck bay: a dead end to the right at the end of the main drive.
  Drive bay;
  bay.half_width = 0.5 * c.muck_bay_width_m;
  bay.line = {p, p - c.muck_bay_length_m * left};
  const std::vector<Drive> drives = {main_drive, cross, bay};

  Eigen::AlignedBox2d box;
  for (const auto& dr : drives) {
    for (const auto& q : dr.line) box.extend(q);
  }
  const double pad = hw + 3 * c.grid_m;
  box.min().array() -= pad;
  box.max().array() += pad;
  const double g = c.grid_m;
  const int nx = static_cast<int>(std::ceil(box.sizes().x() / g)) + 1;
  const int ny = static_cast<int>(std::ceil(box.sizes().y() / g)) + 1;
  auto at = [&](int i, int j) -> Eigen::Vector2d {
    return box.min() + Eigen::Vector2d(i * g, j * g);
  };
  // Signed free-space function (negative inside a drive) and roof height per grid vertex.
  std::vector<double> f(static_cast<std::size_t>(nx) * static_cast<std::size_t>(ny));
  std::vector<double> roof(f.size());
  auto idx = [&](int i, int j) {
    return static_cast<std::size_t>(j) * static_cast<std::size_t>(nx) + static_cast<std::size_t>(i);
  };
  for (int j = 0; j < ny; ++j) {
    for (int i = 0; i < nx; ++i) {
      const Eigen::Vector2d q = at(i, j);
      double fi = 1e300, z = c.wall_height_m;
      for (const auto& dr : drives) {
        const double dist = distanceToPolyline(dr.line, q);
        fi = std::min(fi, dist - dr.half_width);
        const double rel = dist / dr.half_width;
        if (rel < 1) z = std::max(z, c.wall_height_m + c.arch_height_m * std::sqrt(1 - rel * rel));
      }
      f[idx(i, j)] = fi;
      roof[idx(i, j)] = z;
    }
  }
  TriangleMesh floor, roof_mesh, walls;
  floor.name = "floor";
  floor.material = noiseMaterial(0.35, 0.3, 41);
  const Eigen::Vector2d lo = box.min(), hi = box.max();
  floor.vertices_W = {Eigen::Vector3f(float(lo.x()), float(lo.y()), 0),
                      Eigen::Vector3f(float(hi.x()), float(lo.y()), 0),
                      Eigen::Vector3f(float(hi.x()), float(hi.y()), 0),
                      Eigen::Vector3f(float(lo.x()), float(hi.y()), 0)};
  floor.triangles = {Eigen::Vector3i(0, 1, 2), Eigen::Vector3i(0, 2, 3)};
  roof_mesh.name = "roof";
  roof_mesh.material = c.wall_material;
  walls.name = "walls";
  walls.material = c.wall_material;
  walls.material.texture_seed = c.wall_material.texture_seed + 1;
  // Roof: the height field over every cell that touches free space (plus one cell).
  std::vector<int> vid(f.size(), -1);
  auto roofVertex = [&](int i, int j) {
    int& v = vid[idx(i, j)];
    if (v < 0) {
      v = static_cast<int>(roof_mesh.vertices_W.size());
      const Eigen::Vector2d q = at(i, j);
      roof_mesh.vertices_W.emplace_back(float(q.x()), float(q.y()), float(roof[idx(i, j)]));
    }
    return v;
  };
  for (int j = 0; j + 1 < ny; ++j) {
    for (int i = 0; i + 1 < nx; ++i) {
      const double fmin =
          std::min({f[idx(i, j)], f[idx(i + 1, j)], f[idx(i, j + 1)], f[idx(i + 1, j + 1)]});
      if (fmin > g) continue;
      const int a = roofVertex(i, j), b = roofVertex(i + 1, j), cc = roofVertex(i + 1, j + 1),
                e = roofVertex(i, j + 1);
      roof_mesh.triangles.emplace_back(a, b, cc);
      roof_mesh.triangles.emplace_back(a, cc, e);
    }
  }
  // Walls: marching squares on f = 0, each contour segment extruded from the floor to above the
  // highest roof (the part above the roof is never visible from inside).
  const auto top = static_cast<float>(c.wall_height_m + c.arch_height_m + 0.1);
  auto addWall = [&](const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
    const int base = static_cast<int>(walls.vertices_W.size());
    walls.vertices_W.emplace_back(float(a.x()), float(a.y()), 0.f);
    walls.vertices_W.emplace_back(float(b.x()), float(b.y()), 0.f);
    walls.vertices_W.emplace_back(float(b.x()), float(b.y()), top);
    walls.vertices_W.emplace_back(float(a.x()), float(a.y()), top);
    walls.triangles.emplace_back(base, base + 1, base + 2);
    walls.triangles.emplace_back(base, base + 2, base + 3);
  };
  for (int j = 0; j + 1 < ny; ++j) {
    for (int i = 0; i + 1 < nx; ++i) {
      const double v[4] = {f[idx(i, j)], f[idx(i + 1, j)], f[idx(i + 1, j + 1)], f[idx(i, j + 1)]};
      const Eigen::Vector2d q[4] = {at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1)};
      int mask = 0;
      for (int k = 0; k < 4; ++k) mask |= (v[k] < 0 ? 1 : 0) << k;
      if (mask == 0 || mask == 15) continue;
      auto edgePoint = [&](int e) {
        const int a = e, b = (e + 1) % 4;
        const double s = v[a] / (v[a] - v[b]);
        return Eigen::Vector2d(q[a] + s * (q[b] - q[a]));
      };
      // Edges crossing the contour, paired; the saddles (5, 10) resolved by the centre value.
      std::vector<int> crossing;
      for (int e = 0; e < 4; ++e) {
        if ((v[e] < 0) != (v[(e + 1) % 4] < 0)) crossing.push_back(e);
      }
      if (crossing.size() == 2) {
        addWall(edgePoint(crossing[0]), edgePoint(crossing[1]));
      } else if (crossing.size() == 4) {
        const double centre_v = 0.25 * (v[0] + v[1] + v[2] + v[3]);
        const bool centre_in = centre_v < 0;
        const bool corner0_in = v[0] < 0;
        if (centre_in == corner0_in) {
          addWall(edgePoint(0), edgePoint(1));
          addWall(edgePoint(2), edgePoint(3));
        } else {
          addWall(edgePoint(3), edgePoint(0));
          addWall(edgePoint(1), edgePoint(2));
        }
      }
    }
  }
  d.meshes = {std::move(floor), std::move(roof_mesh), std::move(walls)};
  for (const auto& dr : drives) {
    std::vector<Eigen::Vector3d> line;
    for (const auto& q : dr.line) line.emplace_back(q.x(), q.y(), 0.0);
    d.truth.centrelines_W.push_back(std::move(line));
  }
  return d;
}

}  // namespace adit::tracking::sim
