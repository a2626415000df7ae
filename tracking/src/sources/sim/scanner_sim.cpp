// runHandheldSimulation: the line scanner with 12 LEDs swept over an artefact and tracked by two
// stereo trackers one after another along a line (000_ffe26f2a8e264b69.txt, Sect. 2, 3.2),
// written in the dataset format (docs/dataset.md).
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <random>
#include <sstream>

#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"

namespace adit::tracking::sim {

namespace {

std::uint64_t mix(std::uint64_t a, std::uint64_t b) {
  std::uint64_t x = a ^ (b + 0x9E3779B97F4A7C15ull + (a << 6) + (a >> 2));
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

std::string str(double v) {
  std::ostringstream s;
  s.precision(17);
  s << v;
  return s.str();
}

std::string ledId(const std::string& body, std::size_t i) {
  char buf[16];
  std::snprintf(buf, sizeof(buf), "%02zu", i + 1);
  return body + "_led" + buf;
}

}  // namespace

Status runHandheldSimulation(const SimulationConfig& c,
                             const std::function<void(const SimulationProgress&)>& progress) {
  using Clock = std::chrono::steady_clock;
  const HandheldSimConfig& hc = c.handheld;
  auto named = makeNamedScene(c.scene, c.data_dir, c.ballbar);
  if (!named) return named.status();
  const SceneDescription desc = named->description;
  auto scene_or = Scene::create(named->description);
  if (!scene_or) return scene_or.status();
  const std::shared_ptr<const Scene> scene = *scene_or;
  auto motion = makeScannerMotion(*scene, c.motion, hc.motion);
  if (!motion) return motion.status();
  auto scanner = makeHandheldScanner(hc.scanner, mix(c.seed, 0x5CA9));
  if (!scanner) return scanner.status();
  auto t2_leds = makeMarkerLayout(hc.tracker2_leds, mix(c.seed, 0x72));
  if (!t2_leds) return t2_leds.status();
  const StereoRig tracker1 = makeStereoTracker("tracker1", hc.tracker);
  const StereoRig tracker2 = makeStereoTracker("tracker2", hc.tracker);

  StripeRenderConfig sc = hc.stripe;
  sc.scene_light_dn_at_1m = named->render.light_dn_at_1m;
  if (c.read_noise_dn >= 0) sc.read_noise_dn = c.read_noise_dn;
  LedConfig lc = hc.led;
  lc.scene_light_dn_at_1m = named->render.light_dn_at_1m;
  if (c.read_noise_dn >= 0) lc.read_noise_dn = c.read_noise_dn;
  const LineScannerRenderer stripe_renderer(scene, sc);
  const LedRenderer led_renderer(scene, lc);

  // --- Manifest: perturbed calibration; the truth, the LEDs and the scene as ground truth.
  std::mt19937_64 rng(mix(c.seed, 0xCA11B8A7E));
  DatasetManifest m;
  m.name = "sim-" + c.scene + "-handheld";
  m.description = "adit simulator: scene " + c.scene + ", rig handheld (line scanner, 12 LEDs, " +
                  "two stereo trackers), motion " + c.motion;
  const std::vector<StereoRig> truth_rigs = {scanner->rig, tracker1, tracker2};
  for (const StereoRig& truth : truth_rigs) {
    const StereoRig cal = perturbRig(truth, c.calibration_error, rng);
    m.cameras.push_back({cal.left, 8});
    m.cameras.push_back({cal.right, 8});
    m.rigs.push_back({cal.name, cal.left.name, cal.right.name, cal.T_L_R, std::nullopt});
    m.ground_truth.true_cameras.push_back({truth.left, 8});
    m.ground_truth.true_cameras.push_back({truth.right, 8});
    m.ground_truth.true_rigs.push_back(
        {truth.name, truth.left.name, truth.right.name, truth.T_L_R, std::nullopt});
  }
  LaserPlane true_plane{"scanner_laser", scanner->rig.left.name, scanner->plane_normal_L,
                        scanner->plane_d_m};
  {
    std::normal_distribution<double> N(0.0, 1.0);
    const double s = hc.laser_plane_rotation_deg_sigma * 3.14159265358979323846 / 180.0;
    const Eigen::Vector3d aa(s * N(rng), s * N(rng), s * N(rng));
    LaserPlane cal = true_plane;
    if (aa.norm() > 0) cal.normal_C = Eigen::AngleAxisd(aa.norm(), aa.normalized()) * cal.normal_C;
    cal.normal_C.normalize();
    cal.d_m += hc.laser_plane_offset_m_sigma * N(rng);
    m.laser_planes.push_back(cal);
    m.ground_truth.true_laser_planes.push_back(true_plane);
  }
  m.marker_bodies.push_back({"scanner_leds", scanner->leds_S, lc.diameter_m});
  m.marker_bodies.push_back({"tracker2_leds", *t2_leds, lc.diameter_m});
  {
    SensorDescription s;
    s.name = "scanner";
    s.kind = SensorKind::kLineScanner;
    s.rig = scanner->rig.name;
    s.laser_planes = {"scanner_laser"};
    s.marker_body = "scanner_leds";
    s.T_S_L = scanner->T_S_L;
    m.sensors.push_back(s);
    SensorDescription t1;
    t1.name = "tracker1";
    t1.kind = SensorKind::kStereoTracker;
    t1.rig = tracker1.name;
    m.sensors.push_back(t1);
    SensorDescription t2 = t1;
    t2.name = "tracker2";
    t2.rig = tracker2.name;
    t2.marker_body = "tracker2_leds";
    m.sensors.push_back(t2);
  }
  std::vector<Eigen::Vector3d> t2_leds_W;
  for (std::size_t i = 0; i < t2_leds->size(); ++i) {
    t2_leds_W.push_back(motion->T_W_T2 * (*t2_leds)[i]);
    m.ground_truth.control_points.push_back({ledId("tracker2", i), t2_leds_W.back(), 0.0});
  }
  for (const auto& sphere : desc.truth.spheres) {
    m.ground_truth.control_points.push_back({sphere.name + "_centre", sphere.centre_W, 0.0});
    m.metadata.emplace_back("truth." + sphere.name + ".radius_m", str(sphere.radius_m));
  }
  int cp = 0;
  for (const auto& p : desc.truth.marker_centres_W) {
    m.ground_truth.control_points.push_back({"marker" + std::to_string(++cp), p, 0.0});
  }
  if (desc.truth.cylinder_radius_m > 0) {
    m.metadata.emplace_back("truth.cylinder_radius_m", str(desc.truth.cylinder_radius_m));
  }
  if (!desc.mesh_path.empty()) {
    m.ground_truth.scene_mesh =
        SceneMeshReference{desc.mesh_path, desc.mesh_metres_per_unit, desc.T_W_M};
  }
  const auto add = [&](const std::string& k, const std::string& v) {
    m.metadata.emplace_back(k, v);
  };
  add("sim.seed", std::to_string(c.seed));
  add("sim.scene", c.scene);
  add("sim.rig", "handheld");
  add("sim.motion", c.motion);
  add("sim.frame_rate_hz", str(hc.motion.frame_rate_hz));
  add("sim.path_length_m", str(motion->path_length_m));
  add("sim.laser.waist_fwhm_m", str(hc.scanner.laser.waist_fwhm_m));
  add("sim.laser.divergence_fwhm_rad", str(hc.scanner.laser.divergence_fwhm_rad));
  add("sim.stripe.background_gain", str(sc.background_gain));
  add("sim.stripe.read_noise_dn", str(sc.read_noise_dn));
  add("sim.led.energy_dn_at_1m", str(lc.energy_dn_at_1m));
  add("sim.led.psf_sigma_px", str(lc.psf_sigma_px));
  add("sim.led.read_noise_dn", str(lc.read_noise_dn));
  add("sim.ground_truth",
      "poses.csv: T_W_S of scanner (S: projector at the origin, laser plane x_S = 0), tracker1, "
      "tracker2 (S = left camera) and T_W_L of each rig; ground_truth/leds_W.csv: every LED in W "
      "per time step; control points tracker2_ledNN: tracker 2's LEDs in W");

  auto writer = DatasetWriter::create(c.out_dir, m);
  if (!writer) return writer.status();
  std::ostringstream leds_csv;
  leds_csv.precision(17);
  leds_csv << "body,stamp_ns,led,x_m,y_m,z_m\n";

  std::size_t steps = motion->T_W_S.size();
  if (c.max_frames >= 0) steps = std::min(steps, static_cast<std::size_t>(c.max_frames));
  const auto t0 = Clock::now();
  const auto write = [&](const std::string& cam, std::uint64_t k, std::int64_t stamp,
                         const cv::Mat& image) {
    return (*writer)->writeFrame(Frame{cam, k, stamp, image});
  };
  for (std::size_t k = 0; k < steps; ++k) {
    const Eigen::Isometry3d& T_W_S = motion->T_W_S[k];
    const std::int64_t stamp = motion->stamp_ns[k];
    LaserProjector projector;
    projector.name = "scanner_laser";
    projector.T_W_P = T_W_S;
    projector.config = scanner->laser;
    const Eigen::Isometry3d T_W_L = T_W_S * scanner->T_S_L;
    const Eigen::Isometry3d T_W_R = T_W_L * scanner->rig.T_L_R;
    if (hc.render_scanner_frames) {
      auto sl = stripe_renderer.render(scanner->rig.left, T_W_L, projector, mix(c.seed, 4 * k));
      if (!sl) return sl.status();
      auto sr =
          stripe_renderer.render(scanner->rig.right, T_W_R, projector, mix(c.seed, 4 * k + 1));
      if (!sr) return sr.status();
      if (auto s = write(scanner->rig.left.name, k, stamp, sl->image); !s) return s;
      if (auto s = write(scanner->rig.right.name, k, stamp, sr->image); !s) return s;
    }

    std::vector<Eigen::Vector3d> leds_W;
    for (std::size_t i = 0; i < scanner->leds_S.size(); ++i) {
      leds_W.push_back(T_W_S * scanner->leds_S[i]);
      leds_csv << "scanner," << stamp << "," << ledId("scanner", i) << "," << leds_W.back().x()
               << "," << leds_W.back().y() << "," << leds_W.back().z() << "\n";
    }
    for (std::size_t i = 0; i < t2_leds_W.size(); ++i) {
      leds_csv << "tracker2," << stamp << "," << ledId("tracker2", i) << "," << t2_leds_W[i].x()
               << "," << t2_leds_W[i].y() << "," << t2_leds_W[i].z() << "\n";
    }
    std::vector<Eigen::Vector3d> seen_by_1 = leds_W;
    seen_by_1.insert(seen_by_1.end(), t2_leds_W.begin(), t2_leds_W.end());
    const struct {
      const StereoRig* rig;
      Eigen::Isometry3d T_W_T;
      const std::vector<Eigen::Vector3d>* leds;
    } trackers[2] = {{&tracker1, motion->T_W_T1, &seen_by_1}, {&tracker2, motion->T_W_T2, &leds_W}};
    for (int t = 0; t < 2; ++t) {
      if (t == 1 && !hc.render_tracker2_frames) continue;
      const StereoRig& rig = *trackers[t].rig;
      const std::uint64_t seed = mix(c.seed, 4 * k + 2 + static_cast<std::uint64_t>(t) * 7919);
      auto l = led_renderer.render(rig.left, trackers[t].T_W_T, *trackers[t].leds, seed);
      if (!l) return l.status();
      auto r = led_renderer.render(rig.right, trackers[t].T_W_T * rig.T_L_R, *trackers[t].leds,
                                   mix(seed, 1));
      if (!r) return r.status();
      if (auto s = write(rig.left.name, k, stamp, l->image); !s) return s;
      if (auto s = write(rig.right.name, k, stamp, r->image); !s) return s;
    }
    const GroundTruthPose poses[] = {
        {"scanner", stamp, T_W_S},           {scanner->rig.name, stamp, T_W_L},
        {"tracker1", stamp, motion->T_W_T1}, {tracker1.name, stamp, motion->T_W_T1},
        {"tracker2", stamp, motion->T_W_T2}, {tracker2.name, stamp, motion->T_W_T2}};
    for (const auto& p : poses) {
      if (auto s = (*writer)->writeGroundTruthPose(p); !s) return s;
    }
    if (progress) {
      progress({k + 1, steps, std::chrono::duration<double>(Clock::now() - t0).count()});
    }
  }
  if (auto s = (*writer)->close(); !s) return s;
  const std::filesystem::path leds_path = c.out_dir / "ground_truth" / "leds_W.csv";
  std::filesystem::create_directories(leds_path.parent_path());
  std::ofstream out(leds_path);
  out << leds_csv.str();
  out.close();
  if (!out) return Status(StatusCode::kInternal, "cannot write", "ground_truth/leds_W.csv");
  return Status::ok();
}

}  // namespace adit::tracking::sim
