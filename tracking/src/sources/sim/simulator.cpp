#include "adit/tracking/sources/sim/simulator.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <fstream>
#include <limits>
#include <queue>
#include <random>
#include <sstream>

#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/sim/artefacts.hpp"
#include "adit/tracking/sources/sim/route.hpp"

namespace adit::tracking::sim {

namespace {

std::uint64_t mix(std::uint64_t a, std::uint64_t b) {
  std::uint64_t x = a ^ (b + 0x9E3779B97F4A7C15ull + (a << 6) + (a >> 2));
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

std::vector<Eigen::Vector3d> straightRoute(const Eigen::Vector3d& a, const Eigen::Vector3d& b,
                                           double spacing_m = 0.5) {
  const int n = std::max(1, static_cast<int>(std::ceil((b - a).norm() / spacing_m)));
  std::vector<Eigen::Vector3d> r;
  for (int k = 0; k <= n; ++k) r.push_back(a + (b - a) * (static_cast<double>(k) / n));
  return r;
}

// A route through a mesh without hand-picked via points: from the floor cell with the most
// clearance to the cell farthest (along the floor) from it.
StatusOr<std::vector<Eigen::Vector3d>> automaticRoute(const Scene& scene,
                                                      const std::vector<Eigen::Vector2d>& via) {
  const Eigen::AlignedBox3d box = scene.description().bounds();
  Eigen::AlignedBox2d region(box.min().head<2>(), box.max().head<2>());
  if (!via.empty()) {
    region = Eigen::AlignedBox2d();
    for (const auto& v : via) region.extend(v);
    region.min().array() -= 15.0;
    region.max().array() += 15.0;
  }
  FloorMapConfig fc;
  fc.cell_m = region.sizes().maxCoeff() > 150 ? 0.5 : 0.25;
  const FloorMap map = mapFloor(scene, region, fc);
  RouteConfig rc;
  if (!via.empty()) return findRoute(map, via, rc);
  const auto best = static_cast<std::size_t>(
      std::max_element(map.clearance_m.begin(), map.clearance_m.end()) - map.clearance_m.begin());
  if (map.clearance_m[best] < rc.min_clearance_m) {
    return Status(StatusCode::kNotFound, "no drivable floor in the mesh", "route");
  }
  // Breadth-first over passable cells for the farthest one.
  std::vector<int> dist(map.floor_z.size(), -1);
  std::queue<std::size_t> q;
  dist[best] = 0;
  q.push(best);
  std::size_t far = best;
  const auto nx = static_cast<std::size_t>(map.nx);
  while (!q.empty()) {
    const std::size_t u = q.front();
    q.pop();
    if (dist[u] > dist[far]) far = u;
    const int ui = static_cast<int>(u % nx), uj = static_cast<int>(u / nx);
    const int di[4] = {1, -1, 0, 0}, dj[4] = {0, 0, 1, -1};
    for (int k = 0; k < 4; ++k) {
      const int i = ui + di[k], j = uj + dj[k];
      if (!map.inside(i, j)) continue;
      const std::size_t v = map.index(i, j);
      if (dist[v] >= 0 || map.clearance_m[v] < rc.min_clearance_m) continue;
      dist[v] = dist[u] + 1;
      q.push(v);
    }
  }
  const Eigen::Vector2d a =
      map.cellCentre(static_cast<int>(best % nx), static_cast<int>(best / nx));
  const Eigen::Vector2d b = map.cellCentre(static_cast<int>(far % nx), static_cast<int>(far / nx));
  if ((a - b).norm() < 2.0)
    return Status(StatusCode::kNotFound, "drivable floor too small", "route");
  return findRoute(map, {a, b}, rc);
}

// Binary little-endian PLY of the scene's triangle meshes (the tunnel's ground truth).
Status writePly(const SceneDescription& d, const std::filesystem::path& path) {
  std::size_t nv = 0, nt = 0;
  for (const auto& m : d.meshes) {
    nv += m.vertices_W.size();
    nt += m.triangles.size();
  }
  std::ofstream out(path, std::ios::binary);
  out << "ply\nformat binary_little_endian 1.0\ncomment adit simulator scene " << d.name
      << "\nelement vertex " << nv << "\nproperty float x\nproperty float y\nproperty float z\n"
      << "element face " << nt << "\nproperty list uchar int vertex_indices\nend_header\n";
  for (const auto& m : d.meshes) {
    for (const auto& v : m.vertices_W) out.write(reinterpret_cast<const char*>(v.data()), 12);
  }
  int base = 0;
  for (const auto& m : d.meshes) {
    for (const auto& t : m.triangles) {
      const std::uint8_t three = 3;
      out.write(reinterpret_cast<const char*>(&three), 1);
      const int idx[3] = {t[0] + base, t[1] + base, t[2] + base};
      out.write(reinterpret_cast<const char*>(idx), sizeof(idx));
    }
    base += static_cast<int>(m.vertices_W.size());
  }
  out.close();
  if (!out) return Status(StatusCode::kInternal, "cannot write scene mesh", path.string());
  return Status::ok();
}

std::string str(double v) {
  std::ostringstream s;
  s.precision(17);
  s << v;
  return s.str();
}

}  // namespace

StatusOr<SimulatorScene> makeNamedScene(const std::string& name,
                                        const std::filesystem::path& data_dir,
                                        const BallBarConfig& ballbar) {
  SimulatorScene s;
  if (name == "tunnel") {
    s.description = makeTunnelScene();
    const auto& lines = s.description.truth.centrelines_W;
    // From near the start, through the bend and past the cross drive, into the muck bay.
    std::vector<Eigen::Vector3d> route = {Eigen::Vector3d(2, 0, 0)};
    route.insert(route.end(), lines[0].begin() + 1, lines[0].end());
    route.push_back(lines[2].front() + 0.7 * (lines[2].back() - lines[2].front()));
    // Round the corner into the bay with a short chord instead of a right angle.
    s.route_W = route;
    return s;
  }
  if (name == "ballbar") {
    s.description = makeBallBarScene(ballbar);
    s.route_W = straightRoute({-4.5, 0, 0}, {-2.2, 0, 0});
    s.render.light_dn_at_1m = 2500;
    return s;
  }
  if (name == "plate") {
    s.description = makeBentPlateScene();
    s.route_W = straightRoute({-12, 0, 0}, {-5.5, 0, 0});
    return s;
  }
  if (name == "hall") {
    // The long-range tracking experiment of 000_ffe26f2a8e264b69.txt, Sect. 3.2: a hall floor
    // and nothing on it, so nothing stands between the trackers and the scanner's LEDs ("we
    // suppose all LED markers can be seen during the moving process"). The floor (40 m x 10 m,
    // textured) carries the scanner's stripe and the vehicle route.
    SceneDescription d;
    d.name = "hall";
    AnalyticPrimitive floor;
    floor.kind = AnalyticPrimitive::Kind::kRectangle;
    floor.name = "floor";
    floor.half_x = 20.0;
    floor.half_y = 5.0;
    floor.material = Material{Material::Kind::kNoise, 0.3, 0.5, 0.3, 5, 0.6, 53};
    d.primitives.push_back(floor);
    s.description = std::move(d);
    s.route_W = straightRoute({-12, 0, 0}, {-5.5, 0, 0});
    return s;
  }
  if (name == "bunny") {
    // The Stanford bunny (y up, metres) scaled to 150 mm tall, standing on the origin, on a
    // textured floor 1 mm below its lowest vertex.
    MeshLoadOptions bo;
    bo.up_axis = UpAxis::kY;
    bo.material = Material{Material::Kind::kUniform, 0.7};
    auto loaded = loadMeshFile(data_dir / "meshes/stanford-bunny.obj", bo);
    if (!loaded) return loaded.status();
    SceneDescription d = std::move(loaded->scene);
    const Eigen::AlignedBox3d box = d.bounds();
    const double scale = 0.150 / box.sizes().z();
    const Eigen::Vector3d shift(-scale * box.center().x(), -scale * box.center().y(),
                                -scale * box.min().z());
    for (auto& mesh : d.meshes) {
      for (auto& v : mesh.vertices_W) {
        v = (scale * v.cast<double>() + shift).cast<float>();
      }
    }
    d.mesh_metres_per_unit *= scale;
    Eigen::Isometry3d T = d.T_W_M;
    T.translation() = scale * T.translation() + shift;
    d.T_W_M = T;
    AnalyticPrimitive floor;
    floor.kind = AnalyticPrimitive::Kind::kRectangle;
    floor.name = "floor";
    floor.half_x = floor.half_y = 15.0;
    floor.T_W_P.translation() = Eigen::Vector3d(0, 0, -0.001);
    floor.material = Material{Material::Kind::kNoise, 0.35, 0.5, 0.3, 5, 0.6, 7};
    d.primitives.push_back(floor);
    d.name = "bunny";
    s.description = std::move(d);
    s.route_W = straightRoute({-4.5, 0, 0}, {-2.2, 0, 0});
    return s;
  }
  std::filesystem::path mesh;
  MeshLoadOptions opt;
  std::vector<Eigen::Vector2d> via;
  if (name == "edgar") {
    mesh = data_dir / "mines/edgar_mine.dae";
    opt.up_axis = UpAxis::kY;  // the file says Z_UP; its vertices are y up (see scene.hpp)
    // Hand-picked from a plan view of the floor map (mapFloor): east along a drive from near its
    // west end, straight through the intersection near (118, -273), on to the junction near
    // (148, -266), then right into the dead-end drive to the south-east (a muck bay, as in
    // 002_520b8a1c6b683a35.txt, Sect. V); about 80 m one way.
    via = {Eigen::Vector2d(102, -262), Eigen::Vector2d(118, -273), Eigen::Vector2d(148, -266),
           Eigen::Vector2d(157, -286)};
    s.render.light_dn_at_1m = 5000;  // drives of 3-5 m: walls close by
  } else if (name == "edgar-section") {
    mesh = data_dir / "mines/edgar_section_03.dae";
  } else {
    mesh = name;
    std::error_code ec;
    if (!std::filesystem::is_regular_file(mesh, ec)) {
      return Status(StatusCode::kNotFound,
                    "unknown scene (edgar, edgar-section, tunnel, ballbar, plate, bunny, hall or a "
                    "mesh file)",
                    "scene");
    }
  }
  auto loaded = loadMeshFile(mesh, opt);
  if (!loaded) return loaded.status();
  s.description = std::move(loaded->scene);
  auto scene = Scene::create(s.description);
  if (!scene) return scene.status();
  auto route = automaticRoute(**scene, via);
  if (!route) return route.status();
  s.route_W = std::move(*route);
  return s;
}

Status runSimulation(const SimulationConfig& c,
                     const std::function<void(const SimulationProgress&)>& progress) {
  using Clock = std::chrono::steady_clock;
  if (c.rig == "handheld") return runHandheldSimulation(c, progress);
  if (c.rig != "vehicle") {
    return Status::invalidArgument("rig", "unknown rig (known: vehicle, handheld)");
  }
  if (c.motion != "out-and-back" && c.motion != "out") {
    return Status::invalidArgument("motion", "unknown motion (known: out-and-back, out)");
  }
  if (auto s = c.auto_exposure.validate(); !s) return s;
  auto named = makeNamedScene(c.scene, c.data_dir, c.ballbar);
  if (!named) return named.status();
  RenderConfig render = named->render;
  if (c.read_noise_dn >= 0) render.read_noise_dn = c.read_noise_dn;
  render.want_depth = false;
  render.want_points = false;
  const SceneDescription desc = named->description;
  auto scene = Scene::create(named->description);
  if (!scene) return scene.status();
  const VehicleRig vehicle = makeVehicleRig(c.vehicle);
  MotionConfig mc;
  mc.speed_m_per_s = c.speed_m_per_s;
  mc.frame_rate_hz = c.frame_rate_hz;
  mc.reverse_back = c.motion == "out-and-back";
  auto traj = makeOutAndBack(truncateRoute(named->route_W, c.route_length_m), mc);
  if (!traj) return traj.status();

  // The manifest: perturbed calibration, true calibration and scene as ground truth.
  std::mt19937_64 rng(mix(c.seed, 0xCA11B8A7E));
  DatasetManifest m;
  m.name = "sim-" + c.scene;
  m.description = "adit simulator: scene " + c.scene + ", rig " + c.rig + ", motion " + c.motion;
  std::vector<StereoRig> calibrated;
  for (std::size_t r = 0; r < vehicle.rigs.size(); ++r) {
    const StereoRig& truth = vehicle.rigs[r];
    calibrated.push_back(perturbRig(truth, c.calibration_error, rng));
    const StereoRig& cal = calibrated.back();
    m.cameras.push_back({cal.left, 8});
    m.cameras.push_back({cal.right, 8});
    m.rigs.push_back({cal.name, cal.left.name, cal.right.name, cal.T_L_R, std::nullopt});
    m.ground_truth.true_cameras.push_back({truth.left, 8});
    m.ground_truth.true_cameras.push_back({truth.right, 8});
    m.ground_truth.true_rigs.push_back(
        {truth.name, truth.left.name, truth.right.name, truth.T_L_R, std::nullopt});
    SensorDescription sensor;
    sensor.name = "vehicle_" + truth.name;
    sensor.kind = SensorKind::kStereoDepth;
    sensor.rig = truth.name;
    sensor.T_S_L = vehicle.T_V_L[r];  // S is the vehicle frame V
    m.sensors.push_back(sensor);
  }
  int cp = 0;
  for (const auto& sphere : desc.truth.spheres) {
    m.ground_truth.control_points.push_back({sphere.name + "_centre", sphere.centre_W, 0.0});
    m.metadata.emplace_back("truth." + sphere.name + ".radius_m", str(sphere.radius_m));
  }
  for (const auto& p : desc.truth.marker_centres_W) {
    m.ground_truth.control_points.push_back({"marker" + std::to_string(++cp), p, 0.0});
  }
  if (desc.truth.cylinder_radius_m > 0) {
    m.metadata.emplace_back("truth.cylinder_radius_m", str(desc.truth.cylinder_radius_m));
  }
  const bool generated_mesh = desc.mesh_path.empty() && !desc.meshes.empty();
  if (!desc.mesh_path.empty()) {
    m.ground_truth.scene_mesh =
        SceneMeshReference{desc.mesh_path, desc.mesh_metres_per_unit, desc.T_W_M};
  } else if (generated_mesh) {
    m.ground_truth.scene_mesh =
        SceneMeshReference{"scene_mesh.ply", 1.0, Eigen::Isometry3d::Identity()};
  }
  const auto add = [&](const std::string& k, const std::string& v) {
    m.metadata.emplace_back(k, v);
  };
  add("sim.seed", std::to_string(c.seed));
  add("sim.scene", c.scene);
  add("sim.rig", c.rig);
  add("sim.motion", c.motion);
  add("sim.speed_m_per_s", str(c.speed_m_per_s));
  add("sim.frame_rate_hz", str(c.frame_rate_hz));
  add("sim.route_length_m", str(traj->path_length_m));
  add("sim.light_dn_at_1m", str(render.light_dn_at_1m));
  add("sim.read_noise_dn", str(render.read_noise_dn));
  add("sim.auto_exposure", c.auto_exposure.enabled
                               ? "percentile " + str(c.auto_exposure.percentile) + " at " +
                                     str(c.auto_exposure.target_dn) + " DN, per rig"
                               : "off");
  add("sim.calibration_error.focal_rel_sigma", str(c.calibration_error.focal_rel_sigma));
  add("sim.calibration_error.principal_px_sigma", str(c.calibration_error.principal_px_sigma));
  add("sim.calibration_error.k1_sigma", str(c.calibration_error.k1_sigma));
  add("sim.calibration_error.k2_sigma", str(c.calibration_error.k2_sigma));
  add("sim.calibration_error.rig_rotation_deg_sigma",
      str(c.calibration_error.rig_rotation_deg_sigma));
  add("sim.calibration_error.rig_translation_m_sigma",
      str(c.calibration_error.rig_translation_m_sigma));
  add("sim.ground_truth",
      "poses.csv: each rig's left camera T_W_L (body = rig name) and the vehicle T_W_V (body = "
      "sensor name; S = V, T_S_L in the sensor)");

  auto writer = DatasetWriter::create(c.out_dir, m);
  if (!writer) return writer.status();
  if (generated_mesh) {
    if (auto s = writePly(desc, c.out_dir / "scene_mesh.ply"); !s) return s;
  }
  Renderer renderer(*scene, render);
  std::size_t steps = traj->T_W_V.size();
  if (c.max_frames >= 0) steps = std::min(steps, static_cast<std::size_t>(c.max_frames));
  // Per rig exposure control, settled on the first pose before the run starts (a crew starts
  // the cameras before driving off).
  std::vector<AutoExposure> exposure;
  for (std::size_t r = 0; r < vehicle.rigs.size(); ++r) {
    exposure.emplace_back(c.auto_exposure, render.exposure);
    if (!c.auto_exposure.enabled || steps == 0) continue;
    if (auto s = settleExposure(renderer, render, exposure[r], vehicle.rigs[r],
                                traj->T_W_V[0] * vehicle.T_V_L[r], mix(c.seed, 0xE4705E));
        !s) {
      return s;
    }
  }
  const auto t0 = Clock::now();
  for (std::size_t k = 0; k < steps; ++k) {
    const Eigen::Isometry3d& T_W_V = traj->T_W_V[k];
    const std::int64_t stamp = traj->stamp_ns[k];
    for (std::size_t r = 0; r < vehicle.rigs.size(); ++r) {
      const StereoRig& truth = vehicle.rigs[r];
      const Eigen::Isometry3d T_W_L = T_W_V * vehicle.T_V_L[r];
      auto images =
          renderStereoMetered(renderer, render, exposure[r], truth, T_W_L, mix(mix(c.seed, k), r));
      if (!images) return images.status();
      Frame left{truth.left.name, k, stamp, images->first.image};
      Frame right{truth.right.name, k, stamp, images->second.image};
      if (auto s = (*writer)->writeFrame(left); !s) return s;
      if (auto s = (*writer)->writeFrame(right); !s) return s;
      if (auto s = (*writer)->writeGroundTruthPose({truth.name, stamp, T_W_L}); !s) return s;
      if (auto s = (*writer)->writeGroundTruthPose({"vehicle_" + truth.name, stamp, T_W_V}); !s) {
        return s;
      }
    }
    if (progress) {
      progress({k + 1, steps, std::chrono::duration<double>(Clock::now() - t0).count()});
    }
  }
  return (*writer)->close();
}

}  // namespace adit::tracking::sim
