// The Embree simulator: exact depth on analytic artefacts, real mine meshes in metres, texture,
// determinism, a chessboard calibration round trip and the vehicle rig / motion.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>

#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/sim/artefacts.hpp"
#include "adit/tracking/sources/sim/renderer.hpp"
#include "adit/tracking/sources/sim/route.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/sources/sim/scene.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "adit/tracking/sources/sim/vehicle.hpp"
#include "support/scenes.hpp"

namespace adit::tracking::sim {
namespace {

const std::filesystem::path kData = ADIT_SHARED_DATA_DIR;

CameraModel smallCamera(double k1 = 0.0) {
  CameraModel m;
  m.name = "cam";
  m.width_px = 320;
  m.height_px = 256;
  m.fx_px = m.fy_px = 300;
  m.cx_px = 159.5;
  m.cy_px = 127.5;
  m.distortion.k1 = k1;
  m.distortion.k2 = 0.02 * (k1 != 0);
  m.distortion.p1 = 0.001 * (k1 != 0);
  return m;
}

using test::lookAt;  // tests/support/scenes.hpp

MeshLoadOptions upAxis(UpAxis up) {
  MeshLoadOptions o;
  o.up_axis = up;
  return o;
}

MeshLoadOptions metresPerUnit(double mpu) {
  MeshLoadOptions o;
  o.metres_per_unit = mpu;
  return o;
}

// Writes an image for a person to look at when ADIT_SIM_DUMP_DIR is set.
void dump(const std::string& name, const cv::Mat& image) {
  if (const char* dir = std::getenv("ADIT_SIM_DUMP_DIR")) {
    cv::imwrite((std::filesystem::path(dir) / (name + ".png")).string(), image);
  }
}

RenderConfig noiselessConfig() {
  RenderConfig c;
  c.read_noise_dn = 0;
  c.want_points = true;
  return c;
}

std::shared_ptr<const Scene> build(SceneDescription d) {
  auto s = Scene::create(std::move(d));
  EXPECT_TRUE(s.isOk()) << s.status().toString();
  return s.isOk() ? *s : nullptr;
}

TEST(SimScene, AnalyticPlaneDepthIsExact) {
  const Eigen::Vector3d p0(0.3, -0.2, 0.0), n = Eigen::Vector3d(0.2, -0.1, 1.0).normalized();
  auto scene = build(makePlaneScene(p0, n));
  ASSERT_TRUE(scene);
  const CameraModel cam = smallCamera(-0.15);  // distorted: rays from backproject
  const Eigen::Isometry3d T_W_C = lookAt({1.0, 0.5, 2.2}, {0.2, 0.1, 0.0});
  Renderer r(scene, noiselessConfig());
  auto out = r.render(cam, T_W_C, 1);
  ASSERT_TRUE(out.isOk()) << out.status().toString();
  double max_err = 0;
  int checked = 0;
  for (int v = 0; v < cam.height_px; ++v) {
    for (int u = 0; u < cam.width_px; ++u) {
      const Eigen::Vector3d ray_C = cam.backproject({double(u), double(v)});
      const Eigen::Vector3d d_W = T_W_C.linear() * ray_C;
      const double t = n.dot(p0 - T_W_C.translation()) / n.dot(d_W);  // z, as ray_C.z = 1
      ASSERT_GT(t, 0);
      const float z = out->depth_m.at<float>(v, u);
      max_err = std::max(max_err, std::abs(z - t));
      const cv::Vec3f p = out->points_W.at<cv::Vec3f>(v, u);
      const Eigen::Vector3d p_true = T_W_C.translation() + t * d_W;
      max_err = std::max(max_err, (Eigen::Vector3d(p[0], p[1], p[2]) - p_true).norm());
      ++checked;
    }
  }
  EXPECT_EQ(checked, cam.width_px * cam.height_px);
  EXPECT_LT(max_err, 1e-4);
}

TEST(SimScene, AnalyticSphereDepthIsExact) {
  const Eigen::Vector3d c(0.1, -0.05, 0.0);
  const double radius = 0.4;
  auto scene = build(makeSphereScene(c, radius));
  ASSERT_TRUE(scene);
  const CameraModel cam = smallCamera(-0.1);
  const Eigen::Isometry3d T_W_C = lookAt({0.3, -1.6, 0.4}, c);
  Renderer r(scene, noiselessConfig());
  auto out = r.render(cam, T_W_C, 1);
  ASSERT_TRUE(out.isOk());
  double max_err = 0;
  int hits = 0, misses = 0, mismatched = 0;
  for (int v = 0; v < cam.height_px; ++v) {
    for (int u = 0; u < cam.width_px; ++u) {
      const Eigen::Vector3d d = T_W_C.linear() * cam.backproject({double(u), double(v)});
      const Eigen::Vector3d o = T_W_C.translation() - c;
      // |o + t d| = r, smallest root; z = t because the ray has unit z in C.
      const double a = d.squaredNorm(), b = o.dot(d), cc = o.squaredNorm() - radius * radius;
      const double disc = b * b - a * cc;
      const float z = out->depth_m.at<float>(v, u);
      if (std::abs(disc) < 1e-6 * a) continue;  // grazing rays: float rounding may go either way
      if (disc < 0) {
        ++misses;
        if (z != 0.f) ++mismatched;
        continue;
      }
      ++hits;
      const double t = (-b - std::sqrt(disc)) / a;
      max_err = std::max(max_err, std::abs(z - t));
    }
  }
  EXPECT_GT(hits, 5000);
  EXPECT_GT(misses, 5000);
  EXPECT_EQ(mismatched, 0);
  EXPECT_LT(max_err, 1e-4);
}

TEST(SimScene, PrimitiveIntersectionsMatchTheirDefinitions) {
  AnalyticPrimitive cyl;
  cyl.kind = AnalyticPrimitive::Kind::kCylinderPatch;
  cyl.radius = 8.0;
  cyl.half_angle_rad = 0.4;
  cyl.half_y = 0.8;
  double t;
  Eigen::Vector3d n;
  // Straight down onto the lowest line: hits z = 0 with normal +z.
  ASSERT_TRUE(intersectPrimitive(cyl, {0, 0.3, 5}, {0, 0, -1}, 0, 1e9, &t, &n));
  EXPECT_NEAR(t, 5.0, 1e-12);
  EXPECT_NEAR(n.z(), 1.0, 1e-12);
  // Off-centre: on the circle x^2 + (z - R)^2 = R^2.
  ASSERT_TRUE(intersectPrimitive(cyl, {2.0, 0, 5}, {0, 0, -1}, 0, 1e9, &t, &n));
  const double z = 5 - t;
  EXPECT_NEAR(4.0 + (z - 8) * (z - 8), 64.0, 1e-9);
  // Beyond the patch's angle and beyond its width: no hit.
  EXPECT_FALSE(intersectPrimitive(cyl, {3.5, 0, 5}, {0, 0, -1}, 0, 1e9, &t, &n));
  EXPECT_FALSE(intersectPrimitive(cyl, {0, 0.9, 5}, {0, 0, -1}, 0, 1e9, &t, &n));
}

TEST(SimArtefacts, BallBarCarriesThePaperDimensions) {
  const SceneDescription d = makeBallBarScene();
  ASSERT_EQ(d.truth.spheres.size(), 2u);
  EXPECT_DOUBLE_EQ(d.truth.spheres[0].radius_m, 0.020030);
  EXPECT_DOUBLE_EQ(d.truth.spheres[1].radius_m, 0.020057);
  EXPECT_NEAR((d.truth.spheres[0].centre_W - d.truth.spheres[1].centre_W).norm(), 0.198513, 1e-12);
  EXPECT_EQ(d.truth.marker_centres_W.size(), 69u);
  for (const auto& s : d.truth.spheres) EXPECT_NEAR(s.centre_W.z(), s.radius_m, 1e-12);
  // Rendered from above, the sphere tops are where the truth says (depth to the apex).
  auto scene = build(d);
  ASSERT_TRUE(scene);
  CameraModel cam = smallCamera();
  cam.fx_px = cam.fy_px = 900;
  const Eigen::Vector3d apex = d.truth.spheres[1].centre_W + Eigen::Vector3d(0, 0, 0.020057);
  Eigen::Isometry3d T_W_C =
      lookAt(apex + Eigen::Vector3d(0, 0, 0.5), apex, Eigen::Vector3d::UnitY());
  Renderer r(scene, noiselessConfig());
  auto out = r.render(cam, T_W_C, 1);
  ASSERT_TRUE(out.isOk());
  const Eigen::Vector2d px = cam.project(T_W_C.inverse() * apex);
  const int u = static_cast<int>(std::lround(px.x())), v = static_cast<int>(std::lround(px.y()));
  const Eigen::Vector3d ray = T_W_C.linear() * cam.backproject({double(u), double(v)});
  double t;
  ASSERT_TRUE(intersectPrimitive(d.primitives[2], T_W_C.translation(), ray, 0, 1e9, &t, nullptr));
  EXPECT_NEAR(out->depth_m.at<float>(v, u), t, 1e-5);
  EXPECT_NEAR(t, 0.5, 1e-4);
}

TEST(SimScene, MineMeshesLoadInMetres) {
  {
    auto mine = loadMeshFile(kData / "mines/edgar_mine.dae", upAxis(UpAxis::kY));
    ASSERT_TRUE(mine.isOk()) << mine.status().toString();
    EXPECT_DOUBLE_EQ(mine->file_metres_per_unit, 1.0);
    const Eigen::Vector3d size = mine->scene.bounds().sizes();
    // README: about 287 x 506 m in plan; a single level a few metres high.
    EXPECT_NEAR(size.x(), 287.7, 1.0);
    EXPECT_NEAR(size.y(), 507.1, 1.0);
    EXPECT_LT(size.z(), 10.0);
    EXPECT_GT(size.z(), 3.0);
    EXPECT_NEAR(static_cast<double>(mine->scene.triangleCount()), 22557.0, 20.0);
  }
  {
    auto section = loadMeshFile(kData / "mines/edgar_section_03.dae");
    ASSERT_TRUE(section.isOk()) << section.status().toString();
    EXPECT_DOUBLE_EQ(section->file_metres_per_unit, 0.01);  // centimetres
    EXPECT_EQ(section->file_up_axis, UpAxis::kY);
    const Eigen::Vector3d size = section->scene.bounds().sizes();
    EXPECT_NEAR(size.x(), 40.3, 0.2);
    EXPECT_NEAR(size.y(), 54.1, 0.2);
    EXPECT_NEAR(size.z(), 5.8, 0.2);  // floor to roof, z up after the Y_UP rotation
    // An explicit unit override replaces the file's centimetres.
    auto as_metres = loadMeshFile(kData / "mines/edgar_section_03.dae", metresPerUnit(1.0));
    ASSERT_TRUE(as_metres.isOk());
    EXPECT_NEAR(as_metres->scene.bounds().sizes().x(), 100 * size.x(), 1.0);
  }
  {
    auto bunny = loadMeshFile(kData / "meshes/stanford-bunny.obj");
    ASSERT_TRUE(bunny.isOk()) << bunny.status().toString();
    EXPECT_GT(bunny->scene.triangleCount(), 60000u);
  }
  EXPECT_EQ(loadMeshFile(kData / "mines/nope.dae").status().code(), StatusCode::kNotFound);
  EXPECT_EQ(loadMeshFile(kData / "mines/edgar_mine.model.config").status().code(),
            StatusCode::kDataLoss);
}

}  // namespace
}  // namespace adit::tracking::sim

namespace adit::tracking::sim {
namespace {

TEST(SimRender, SameSeedSameImageDifferentSeedDifferentImage) {
  auto scene = build(makeTunnelScene());
  ASSERT_TRUE(scene);
  const CameraModel cam = smallCamera(-0.1);
  const Eigen::Isometry3d T_W_C = lookAt({3, 0, 1.6}, {10, 0.5, 1.0});
  RenderConfig cfg;
  cfg.read_noise_dn = 2.0;
  Renderer r(scene, cfg);
  auto a = r.render(cam, T_W_C, 7), b = r.render(cam, T_W_C, 7), c = r.render(cam, T_W_C, 8);
  ASSERT_TRUE(a.isOk() && b.isOk() && c.isOk());
  EXPECT_EQ(cv::norm(a->image, b->image, cv::NORM_INF), 0.0);
  EXPECT_EQ(cv::norm(a->depth_m, b->depth_m, cv::NORM_INF), 0.0);
  const double diff = cv::norm(a->image, c->image, cv::NORM_L1) / double(a->image.total());
  EXPECT_GT(diff, 0.5);  // read noise of 2 DN: mean |difference| about 2.3 DN
  EXPECT_LT(diff, 4.0);  // but the same scene
  EXPECT_EQ(cv::norm(a->depth_m, c->depth_m, cv::NORM_INF), 0.0);  // noise is in the image only
  // A second renderer (fresh ray tables, other threads) gives the same bits.
  Renderer r2(scene, cfg);
  auto d = r2.render(cam, T_W_C, 7);
  ASSERT_TRUE(d.isOk());
  EXPECT_EQ(cv::norm(a->image, d->image, cv::NORM_INF), 0.0);
}

// Both images of a rig are lit by one lamp, so a surface point reads the same in both (a light
// on each camera would make them differ by the 1 / r^2 and incidence of two light positions:
// about 10 % here, 20 DN).
TEST(SimRender, StereoPairIsLitByOneLight) {
  SceneDescription d = makePlaneScene({0, 0, 0}, {-1, 0, 0});
  for (auto& p : d.primitives) p.material = Material{Material::Kind::kUniform, 0.6};
  auto scene = build(std::move(d));
  ASSERT_TRUE(scene);
  StereoRig rig;
  rig.name = "rig";
  rig.left = smallCamera();
  rig.left.name = "left";
  rig.right = smallCamera();
  rig.right.name = "right";
  rig.T_L_R.translation() = Eigen::Vector3d(0.3, 0, 0);
  // The left camera 1 m in front of the wall, looking at it; the rig's x along world -y.
  const Eigen::Isometry3d T_W_L = lookAt({-1.0, 0.15, 0.0}, {0.0, 0.15, 0.0});
  RenderConfig cfg = noiselessConfig();
  cfg.light_dn_at_1m = 300;
  Renderer r(scene, cfg);
  auto pair = r.renderStereo(rig, T_W_L, 3);
  ASSERT_TRUE(pair.isOk()) << pair.status().toString();
  const Eigen::Isometry3d T_R_W = (T_W_L * rig.T_L_R).inverse();
  double max_diff = 0;
  int compared = 0;
  for (int v = 20; v < rig.left.height_px - 20; v += 7) {
    for (int u = 20; u < rig.left.width_px - 20; u += 7) {
      const cv::Vec3f p = pair->first.points_W.at<cv::Vec3f>(v, u);
      const Eigen::Vector2d q = rig.right.project(T_R_W * Eigen::Vector3d(p[0], p[1], p[2]));
      const int ur = static_cast<int>(std::lround(q.x())),
                vr = static_cast<int>(std::lround(q.y()));
      if (ur < 1 || vr < 1 || ur >= rig.right.width_px - 1 || vr >= rig.right.height_px - 1)
        continue;
      max_diff = std::max(max_diff, std::abs(double(pair->first.image.at<std::uint8_t>(v, u)) -
                                             double(pair->second.image.at<std::uint8_t>(vr, ur))));
      ++compared;
    }
  }
  EXPECT_GT(compared, 200);
  EXPECT_LE(max_diff, 2.0);  // rounding and the half-pixel of the nearest right pixel
}

TEST(SimRender, AutoExposureDrivesThePercentileToItsTarget) {
  AutoExposureConfig c;  // 98th percentile to 220 DN, at most 4x per frame
  AutoExposure ae(c, 1.0);
  cv::Mat dim(100, 100, CV_8UC1, cv::Scalar(110));
  EXPECT_FALSE(ae.update(dim));
  EXPECT_NEAR(ae.exposure(), 2.0, 1e-12);  // 110 -> 220
  cv::Mat right(100, 100, CV_8UC1, cv::Scalar(220));
  EXPECT_TRUE(ae.update(right));
  EXPECT_NEAR(ae.exposure(), 2.0, 1e-12);
  cv::Mat burnt(100, 100, CV_8UC1, cv::Scalar(255));
  EXPECT_FALSE(ae.update(burnt));
  EXPECT_NEAR(ae.exposure(), 0.5, 1e-12);  // saturated: the largest step down
  // 97 % dark, 3 % bright: the 98th percentile is in the bright part.
  cv::Mat mixed(100, 100, CV_8UC1, cv::Scalar(10));
  mixed.rowRange(0, 3).setTo(55);
  ae.update(mixed);
  EXPECT_NEAR(ae.exposure(), 2.0, 1e-12);  // 55 -> 220 is 4x, the cap
  c.max_step = 0.5;
  EXPECT_FALSE(c.validate().isOk());
  EXPECT_EQ(c.validate().field(), "auto_exposure.max_step");
}

TEST(SimRender, TunnelViewHasValidDepthAndTexture) {
  TunnelConfig tc;
  auto scene = build(makeTunnelScene(tc));
  ASSERT_TRUE(scene);
  const CameraModel cam = smallCamera(-0.1);
  const Eigen::Isometry3d T_W_C = lookAt({3, 0.3, 1.8}, {12, 0.0, 1.2});
  Renderer r(scene, RenderConfig{});
  auto out = r.render(cam, T_W_C, 3);
  ASSERT_TRUE(out.isOk());
  dump("tunnel", out->image);
  // Closed tunnel: every ray hits, within the tunnel's extent.
  int valid = 0;
  for (int v = 0; v < cam.height_px; ++v) {
    for (int u = 0; u < cam.width_px; ++u) {
      const float z = out->depth_m.at<float>(v, u);
      if (z > 0.1f && z < 120.f) ++valid;
    }
  }
  EXPECT_EQ(valid, cam.width_px * cam.height_px);
  // Texture for stereo matching and KLT: many Shi-Tomasi corners, spread over the image.
  std::vector<cv::Point2f> corners;
  cv::goodFeaturesToTrack(out->image, corners, 1000, 0.01, 5);
  EXPECT_GT(corners.size(), 200u);
  int quadrants[4] = {0, 0, 0, 0};
  for (const auto& p : corners) {
    ++quadrants[(p.x > 0.5f * float(cam.width_px) ? 1 : 0) +
                (p.y > 0.5f * float(cam.height_px) ? 2 : 0)];
  }
  for (int q : quadrants) EXPECT_GT(q, 20);
  // Gradient energy of the texture itself (no read noise) where the light reaches.
  RenderConfig clean;
  clean.read_noise_dn = 0;
  r.setConfig(clean);
  auto noiseless = r.render(cam, T_W_C, 3);
  ASSERT_TRUE(noiseless.isOk());
  cv::Mat gx, gy, lit;
  cv::Sobel(noiseless->image, gx, CV_32F, 1, 0);
  cv::Sobel(noiseless->image, gy, CV_32F, 0, 1);
  cv::compare(noiseless->image, 40, lit, cv::CMP_GT);
  EXPECT_GT(cv::countNonZero(lit), 0.3 * cam.width_px * cam.height_px);
  const double energy = cv::mean(cv::abs(gx) + cv::abs(gy), lit)[0];
  EXPECT_GT(energy, 15.0);
  // The true wall distance: the left wall is at y = +2.5, seen straight left.
  const SceneHit hit = scene->intersect({5, 0, 1.5}, {0, 1, 0});
  EXPECT_NEAR(hit.t, 2.5, 0.02);
}

TEST(SimRender, MineSectionRenderFromInsideHasValidDepth) {
  auto section = loadMeshFile(kData / "mines/edgar_section_03.dae");
  ASSERT_TRUE(section.isOk());
  auto scene = build(section->scene);
  ASSERT_TRUE(scene);
  // Inside the tunnel: the floor cell farthest from the walls (found by casting rays).
  const Eigen::AlignedBox3d box = section->scene.bounds();
  const FloorMap floor =
      mapFloor(*scene, Eigen::AlignedBox2d(box.min().head<2>(), box.max().head<2>()),
               FloorMapConfig{.cell_m = 0.5});
  ASSERT_GT(floor.floorCellCount(), 500u);  // a few hundred m^2 of drivable floor
  const auto best = std::max_element(floor.clearance_m.begin(), floor.clearance_m.end()) -
                    floor.clearance_m.begin();
  const int bi = static_cast<int>(best % floor.nx), bj = static_cast<int>(best / floor.nx);
  EXPECT_GT(floor.clearance_m[static_cast<std::size_t>(best)], 1.5);
  const Eigen::Vector2d xy = floor.cellCentre(bi, bj);
  const Eigen::Vector3d eye(xy.x(), xy.y(), floor.floor_z[static_cast<std::size_t>(best)] + 1.5);
  const CameraModel cam = smallCamera(-0.1);
  Renderer r(scene, RenderConfig{});
  int good_views = 0;
  for (int k = 0; k < 4; ++k) {
    const double a = k * M_PI / 2;
    auto out =
        r.render(cam, lookAt(eye, eye + Eigen::Vector3d(std::cos(a), std::sin(a), -0.15)), 1);
    ASSERT_TRUE(out.isOk());
    dump("section" + std::to_string(k), out->image);
    int valid = 0;
    for (int v = 0; v < cam.height_px; ++v) {
      for (int u = 0; u < cam.width_px; ++u) {
        const float z = out->depth_m.at<float>(v, u);
        valid += z > 0.05f && z < 60.f;
      }
    }
    if (valid == cam.width_px * cam.height_px) ++good_views;  // a closed tube: every ray hits
  }
  EXPECT_EQ(good_views, 4);
}

TEST(SimRoute, RouteThroughTheProceduralTunnelKeepsToTheMiddle) {
  const TunnelConfig tc;
  const SceneDescription desc = makeTunnelScene(tc);
  auto scene = build(desc);
  ASSERT_TRUE(scene);
  const Eigen::AlignedBox3d box = desc.bounds();
  const FloorMap floor =
      mapFloor(*scene, Eigen::AlignedBox2d(box.min().head<2>(), box.max().head<2>()));
  const auto& main_line = desc.truth.centrelines_W[0];
  const auto& bay = desc.truth.centrelines_W[2];
  auto route =
      findRoute(floor, {Eigen::Vector2d(3, 0), main_line.back().head<2>(), bay.back().head<2>()});
  ASSERT_TRUE(route.isOk()) << route.status().toString();
  ASSERT_GT(route->size(), 100u);
  // Away from the junction and the bay, the route is on the main drive's centreline.
  auto distToLine = [](const std::vector<Eigen::Vector3d>& line, const Eigen::Vector3d& p) {
    double best = 1e9;
    for (std::size_t i = 0; i + 1 < line.size(); ++i) {
      const Eigen::Vector3d a = line[i], ab = line[i + 1] - line[i];
      const double s = std::clamp((p - a).dot(ab) / ab.squaredNorm(), 0.0, 1.0);
      best = std::min(best, (a + s * ab - p).norm());
    }
    return best;
  };
  int checked = 0;
  for (const auto& p : *route) {
    EXPECT_NEAR(p.z(), 0.0, 1e-3);
    if (p.x() > 5 && p.x() < tc.straight1_m + 5) {
      EXPECT_LT(distToLine(main_line, p), 0.3);
      ++checked;
    }
  }
  EXPECT_GT(checked, 30);
  EXPECT_EQ(findRoute(floor, {Eigen::Vector2d(3, 0), Eigen::Vector2d(3, 40)}).status().code(),
            StatusCode::kNotFound);
}

// A route cut to a length keeps its start, ends exactly that far along it, and is unchanged
// when the cut is not shorter than the route.
TEST(SimRoute, TruncateRouteCutsByArcLength) {
  const std::vector<Eigen::Vector3d> route = {
      {0, 0, 0}, {3, 0, 0}, {3, 4, 0}, {3, 4, 2}};  // 3 + 4 + 2 = 9 m
  const auto cut = truncateRoute(route, 5.0);
  ASSERT_EQ(cut.size(), 3u);
  EXPECT_TRUE(cut[1].isApprox(route[1]));
  EXPECT_NEAR((cut[2] - Eigen::Vector3d(3, 2, 0)).norm(), 0.0, 1e-12);
  const auto at_vertex = truncateRoute(route, 7.0);
  ASSERT_EQ(at_vertex.size(), 3u);
  EXPECT_NEAR((at_vertex[2] - route[2]).norm(), 0.0, 1e-12);
  EXPECT_EQ(truncateRoute(route, 9.5).size(), route.size());
  EXPECT_EQ(truncateRoute(route, -1).size(), route.size());
  auto traj = makeOutAndBack(truncateRoute(route, 5.0));
  ASSERT_TRUE(traj) << traj.status().toString();
  EXPECT_NEAR(traj->path_length_m, 5.0, 0.05);
}

// Views of the chessboard, calibrated with OpenCV, give back the simulator's intrinsics.
TEST(SimRender, ChessboardCalibrationRecoversIntrinsics) {
  const ChessboardConfig board;
  const SceneDescription desc = makeChessboardScene(board);
  const std::vector<Eigen::Vector3d> corners_W = desc.truth.chessboard_corners_W;
  auto scene = build(desc);
  ASSERT_TRUE(scene);
  CameraModel cam;
  cam.name = "calib";
  cam.width_px = 640;
  cam.height_px = 480;
  cam.fx_px = 620;
  cam.fy_px = 618;
  cam.cx_px = 322.3;
  cam.cy_px = 236.8;
  cam.distortion = {-0.12, 0.05, 0.0008, -0.0005, 0.0};
  RenderConfig cfg;
  cfg.supersampling = 3;  // antialiased edges, as a real lens and sensor give
  cfg.read_noise_dn = 1.0;
  cfg.light_dn_at_1m = 60;  // white squares at 120-200 DN: no clipping (it would bias the corners)
  cfg.ambient_dn = 10;
  Renderer r(scene, cfg);
  std::vector<std::vector<cv::Point3f>> object_points;
  std::vector<std::vector<cv::Point2f>> image_points;
  // Views: tilted about both board axes, and with the board pushed towards the image corners
  // so the distortion is seen across the field.
  struct View {
    double tilt_x_deg, tilt_y_deg, dist_m, shift_x_m, shift_y_m;
  };
  std::vector<View> views;
  for (double tx : {-25.0, 0.0, 25.0}) {
    for (double ty : {-30.0, 0.0, 30.0}) views.push_back({tx, ty, 0.5, 0, 0});
  }
  for (double sx : {-1.0, 1.0}) {
    for (double sy : {-1.0, 1.0}) {
      views.push_back({15 * sy, -15 * sx, 0.55, 0.09 * sx, 0.07 * sy});
      views.push_back({-10 * sy, 10 * sx, 0.65, 0.13 * sx, 0.1 * sy});
    }
  }
  int k = 0;
  for (const View& view : views) {
    ++k;
    const Eigen::Vector3d dir =
        Eigen::AngleAxisd(view.tilt_x_deg * M_PI / 180, Eigen::Vector3d::UnitX()) *
        Eigen::AngleAxisd(view.tilt_y_deg * M_PI / 180, Eigen::Vector3d::UnitY()) *
        Eigen::Vector3d::UnitZ();
    // The camera looks at a point beside the board centre, so the board sits off-centre.
    const Eigen::Vector3d target(view.shift_x_m, view.shift_y_m, 0);
    const Eigen::Isometry3d T_W_C =
        lookAt(view.dist_m * dir, target, Eigen::Vector3d(0.3 * (k % 2), -1, 0));
    auto out = r.render(cam, T_W_C, static_cast<std::uint64_t>(k));
    ASSERT_TRUE(out.isOk());
    dump("chessboard" + std::to_string(k), out->image);
    std::vector<cv::Point2f> found;
    if (!cv::findChessboardCorners(out->image, {board.inner_corners_x, board.inner_corners_y},
                                   found)) {
      continue;
    }
    cv::cornerSubPix(out->image, found, {5, 5}, {-1, -1},
                     {cv::TermCriteria::EPS + cv::TermCriteria::COUNT, 50, 1e-4});
    // Match each detection to the nearest true projection (OpenCV's order is ambiguous for a
    // 180-degree turn).
    std::vector<cv::Point3f> obj;
    std::vector<cv::Point2f> img;
    for (const auto& f : found) {
      double best = 1e9;
      Eigen::Vector3d best_p = Eigen::Vector3d::Zero();
      for (const auto& p : corners_W) {
        const double e = (cam.project(T_W_C.inverse() * p) - Eigen::Vector2d(f.x, f.y)).norm();
        if (e < best) {
          best = e;
          best_p = p;
        }
      }
      ASSERT_LT(best, 1.5);
      obj.emplace_back(float(best_p.x()), float(best_p.y()), float(best_p.z()));
      img.push_back(f);
    }
    // The rendered corners are where CameraModel::project puts them (antialiasing and noise
    // leave about 0.1 px).
    double sum = 0;
    for (std::size_t q = 0; q < obj.size(); ++q) {
      const Eigen::Vector3d p(obj[q].x, obj[q].y, obj[q].z);
      sum += (cam.project(T_W_C.inverse() * p) - Eigen::Vector2d(img[q].x, img[q].y)).norm();
    }
    EXPECT_LT(sum / double(obj.size()), 0.2) << "view " << k;
    object_points.push_back(obj);
    image_points.push_back(img);
  }
  ASSERT_GE(object_points.size(), 14u);
  cv::Mat K, D;
  std::vector<cv::Mat> rvecs, tvecs;
  const double rms = cv::calibrateCamera(object_points, image_points, {cam.width_px, cam.height_px},
                                         K, D, rvecs, tvecs);
  std::printf(
      "calibrated from %zu views: rms %.3f px, fx %.3f (true %.3f), fy %.3f (%.3f), "
      "cx %.3f (%.3f), cy %.3f (%.3f), k1 %.4f (%.4f)\n",
      object_points.size(), rms, K.at<double>(0, 0), cam.fx_px, K.at<double>(1, 1), cam.fy_px,
      K.at<double>(0, 2), cam.cx_px, K.at<double>(1, 2), cam.cy_px, D.at<double>(0),
      cam.distortion.k1);
  EXPECT_LT(rms, 0.2);
  EXPECT_NEAR(K.at<double>(0, 0) / cam.fx_px, 1.0, 0.002);
  EXPECT_NEAR(K.at<double>(1, 1) / cam.fy_px, 1.0, 0.002);
  EXPECT_NEAR(K.at<double>(0, 2), cam.cx_px, 0.5);
  EXPECT_NEAR(K.at<double>(1, 2), cam.cy_px, 0.5);
  EXPECT_NEAR(D.at<double>(0), cam.distortion.k1, 0.01);
}

TEST(SimRender, CalibrationErrorsAreSeededAndSmall) {
  VehicleRig v = makeVehicleRig();
  std::mt19937_64 a(5), b(5), c(6);
  const StereoRig ra = perturbRig(v.rigs[0], {}, a), rb = perturbRig(v.rigs[0], {}, b),
                  rc = perturbRig(v.rigs[0], {}, c);
  EXPECT_EQ(ra.left.fx_px, rb.left.fx_px);
  EXPECT_EQ(ra.T_L_R.matrix(), rb.T_L_R.matrix());
  EXPECT_NE(ra.left.fx_px, rc.left.fx_px);
  EXPECT_NE(ra.left.fx_px, v.rigs[0].left.fx_px);
  EXPECT_NEAR(ra.left.fx_px / v.rigs[0].left.fx_px, 1.0, 5 * 5e-4);
  EXPECT_NEAR(ra.left.cx_px, v.rigs[0].left.cx_px, 5 * 0.3);
  EXPECT_NEAR((ra.T_L_R.translation() - v.rigs[0].T_L_R.translation()).norm(), 0, 5 * 3.5e-4);
  EXPECT_TRUE(ra.validate().isOk());
}

TEST(SimVehicle, RigAndOutAndBackMotion) {
  const VehicleRig v = makeVehicleRig();
  ASSERT_EQ(v.rigs.size(), 2u);
  for (const auto& rig : v.rigs) {
    EXPECT_TRUE(rig.validate().isOk());
    EXPECT_NEAR(rig.baselineM(), 0.3, 1e-12);
  }
  // Combined horizontal field of view: the outer image edges of the two left cameras.
  auto edgeYawDeg = [&](int r, double u) {
    const Eigen::Vector3d d_V = v.T_V_L[static_cast<std::size_t>(r)].linear() *
                                v.rigs[static_cast<std::size_t>(r)].left.backproject(
                                    {u, 0.5 * (v.rigs[0].left.height_px - 1)});
    return std::atan2(d_V.y(), d_V.x()) * 180 / M_PI;
  };
  const double combined = edgeYawDeg(0, 0) - edgeYawDeg(1, v.rigs[1].left.width_px - 1);
  EXPECT_NEAR(combined, 70.0, 3.0);
  MotionConfig mc;
  mc.speed_m_per_s = 0.5;
  auto traj = makeOutAndBack({{0, 0, 0}, {10, 0, 0}, {10, 5, 0}}, mc);
  ASSERT_TRUE(traj.isOk());
  EXPECT_NEAR(traj->path_length_m, 15.0, 1e-12);
  const std::size_t n = traj->T_W_V.size();
  EXPECT_EQ(n, 2 * static_cast<std::size_t>(15.0 / (0.5 / 7.0)) + 1);
  EXPECT_NEAR((traj->T_W_V.front().translation() - traj->T_W_V.back().translation()).norm(), 0,
              1e-9);
  EXPECT_NEAR(static_cast<double>(traj->stamp_ns[1] - traj->stamp_ns[0]), 1e9 / 7, 1);
  for (std::size_t k = 1; k < n; ++k) {
    const double step = (traj->T_W_V[k].translation() - traj->T_W_V[k - 1].translation()).norm();
    EXPECT_NEAR(step, 0.5 / 7, 1e-9);
    // Reversing back: the heading on the way back matches the way out at the same place.
  }
  EXPECT_NEAR((traj->T_W_V[n / 2 + 10].linear() - traj->T_W_V[n / 2 - 10].linear()).norm(), 0,
              1e-9);
  EXPECT_FALSE(makeOutAndBack({{0, 0, 0}}, mc).isOk());
  mc.speed_m_per_s = 0;
  EXPECT_EQ(makeOutAndBack({{0, 0, 0}, {1, 0, 0}}, mc).status().field(), "speed_m_per_s");
}

}  // namespace
}  // namespace adit::tracking::sim

namespace adit::tracking::sim {
namespace {

std::filesystem::path uniqueTempDir(const std::string& tag) {
  const auto base = std::filesystem::temp_directory_path() /
                    ("adit_sim_" + tag + "_" + std::to_string(::getpid()) + "_" +
                     std::to_string(std::random_device{}()));
  std::filesystem::create_directories(base);
  return base;
}

std::string fileBytes(const std::filesystem::path& p) {
  std::ifstream in(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

TEST(SimRun, WritesADeterministicDatasetWithGroundTruth) {
  const auto dir = uniqueTempDir("run");
  SimulationConfig c;
  c.scene = "tunnel";
  c.data_dir = kData;
  c.max_frames = 3;
  c.seed = 11;
  c.vehicle.width_px = 320;  // small renders keep the test fast
  c.vehicle.height_px = 256;
  c.out_dir = dir / "a";
  std::size_t calls = 0;
  ASSERT_TRUE(runSimulation(c, [&](const SimulationProgress& p) {
                calls = p.step;
                EXPECT_EQ(p.steps, 3u);
              }).isOk());
  EXPECT_EQ(calls, 3u);
  c.out_dir = dir / "b";
  ASSERT_TRUE(runSimulation(c).isOk());
  c.out_dir = dir / "c";
  c.seed = 12;
  ASSERT_TRUE(runSimulation(c).isOk());

  auto reader = DatasetReader::open(dir / "a");
  ASSERT_TRUE(reader.isOk()) << reader.status().toString();
  const DatasetManifest& m = reader->manifest();
  ASSERT_EQ(m.cameras.size(), 4u);
  ASSERT_EQ(m.rigs.size(), 2u);
  ASSERT_EQ(m.ground_truth.true_cameras.size(), 4u);
  // The manifest carries perturbed calibration, the ground truth the true one.
  EXPECT_NE(m.cameras[0].model.fx_px, m.ground_truth.true_cameras[0].model.fx_px);
  EXPECT_NEAR(m.cameras[0].model.fx_px / m.ground_truth.true_cameras[0].model.fx_px, 1, 3e-3);
  ASSERT_TRUE(m.ground_truth.scene_mesh.has_value());
  EXPECT_TRUE(std::filesystem::exists(dir / "a" / m.ground_truth.scene_mesh->path));
  EXPECT_EQ(reader->totalFrameCount(), 12u);
  const auto poses = reader->groundTruthPoses("stereo_l");
  ASSERT_EQ(poses.size(), 3u);
  // 0.4 m/s at 7 frames/s along the tunnel.
  EXPECT_NEAR((poses[1].T_W_S.translation() - poses[0].T_W_S.translation()).norm(), 0.4 / 7, 1e-9);
  auto frame = reader->readFrame("stereo_r_right", 2);
  ASSERT_TRUE(frame.isOk());
  EXPECT_EQ(frame->image.cols, 320);
  EXPECT_GT(cv::mean(frame->image)[0], 10.0);  // lit, not black

  // Same seed, same bytes; another seed, other images (read noise) but the same poses.
  const std::string f = "frames/stereo_l_left/00000002.png";
  EXPECT_EQ(fileBytes(dir / "a" / f), fileBytes(dir / "b" / f));
  EXPECT_NE(fileBytes(dir / "a" / f), fileBytes(dir / "c" / f));
  EXPECT_EQ(fileBytes(dir / "a/ground_truth/poses.csv"),
            fileBytes(dir / "c/ground_truth/poses.csv"));

  // Errors name what is wrong.
  c.out_dir = dir / "d";
  c.rig = "no-such-rig";
  EXPECT_EQ(runSimulation(c).field(), "rig");
  c.rig = "handheld";  // a known rig, but not with the vehicle's motions
  EXPECT_EQ(runSimulation(c).field(), "motion");
  c.rig = "vehicle";
  c.scene = "no-such-scene";
  EXPECT_EQ(runSimulation(c).code(), StatusCode::kNotFound);
  std::filesystem::remove_all(dir);
}

TEST(SimRun, EdgarRouteRunsThroughTheMine) {
  auto named = makeNamedScene("edgar", kData);
  ASSERT_TRUE(named.isOk()) << named.status().toString();
  ASSERT_GT(named->route_W.size(), 100u);
  double length = 0;
  for (std::size_t i = 1; i < named->route_W.size(); ++i) {
    length += (named->route_W[i] - named->route_W[i - 1]).norm();
  }
  EXPECT_GT(length, 60.0);
  EXPECT_LT(length, 120.0);
  // Along the route, the floor is under the vehicle and walls are on both sides within a few m.
  auto scene = build(named->description);
  ASSERT_TRUE(scene);
  for (std::size_t i = 0; i < named->route_W.size(); i += 20) {
    const Eigen::Vector3d p = named->route_W[i] + Eigen::Vector3d(0, 0, 1.5);
    const SceneHit down = scene->intersect(p, {0, 0, -1});
    ASSERT_GE(down.geometry, 0);
    EXPECT_NEAR(down.t, 1.5, 0.3);
    int walls = 0;
    for (int k = 0; k < 8; ++k) {
      const double a = k * M_PI / 4;
      walls += scene->intersect(p, {std::cos(a), std::sin(a), 0}, 25.0).geometry >= 0;
    }
    EXPECT_GE(walls, 6) << "route point " << i;
  }
}

// --- The metrology rigs of 000_ffe26f2a8e264b69.txt: line projector, LEDs, trackers -----------

// A camera with a long focal length on a small image: the scanner's pixel footprint at its
// working distance, few pixels.
CameraModel scannerTestCamera(int w = 160, int h = 120, double f = 772) {
  CameraModel m;
  m.name = "scan";
  m.width_px = w;
  m.height_px = h;
  m.fx_px = m.fy_px = f;
  m.cx_px = 0.5 * (w - 1) + 0.3;  // off-centre: nothing relies on symmetry
  m.cy_px = 0.5 * (h - 1) - 0.2;
  return m;
}

AnalyticPrimitive uniformRect(const std::string& name, const Eigen::Vector3d& centre, double half_x,
                              double half_y, double albedo = 0.8) {
  AnalyticPrimitive r;
  r.kind = AnalyticPrimitive::Kind::kRectangle;
  r.name = name;
  r.T_W_P.translation() = centre;
  r.half_x = half_x;
  r.half_y = half_y;
  r.material = Material{Material::Kind::kUniform, albedo};
  return r;
}

// The projector looking down from `eye` (z_P = -z_W), turned about its axis and tilted.
Eigen::Isometry3d projectorPose(const Eigen::Vector3d& eye, double turn_rad, double tilt_rad) {
  Eigen::Matrix3d R0;
  R0 << 1, 0, 0, 0, -1, 0, 0, 0, -1;
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = R0 * Eigen::AngleAxisd(turn_rad, Eigen::Vector3d::UnitZ()).toRotationMatrix() *
               Eigen::AngleAxisd(tilt_rad, Eigen::Vector3d::UnitY()).toRotationMatrix();
  T.translation() = eye;
  return T;
}

struct RowProfile {
  double centroid_px = 0, fwhm_px = 0, peak = 0;
};
// Intensity centroid and Gaussian-equivalent FWHM (from the second moment) of row v around its
// maximum, +-8 px.
template <typename T>
RowProfile rowProfile(const cv::Mat& img, int v) {
  const T* row = img.ptr<T>(v);
  int best = 0;
  for (int u = 1; u < img.cols; ++u) {
    if (row[u] > row[best]) best = u;
  }
  RowProfile p;
  p.peak = static_cast<double>(row[best]);
  double s0 = 0, s1 = 0, s2 = 0;
  for (int u = std::max(0, best - 8); u <= std::min(img.cols - 1, best + 8); ++u) {
    const double w = static_cast<double>(row[u]);
    s0 += w;
    s1 += w * u;
    s2 += w * u * u;
  }
  if (s0 <= 0) return p;
  p.centroid_px = s1 / s0;
  p.fwhm_px = std::sqrt(8 * std::log(2.0)) *
              std::sqrt(std::max(0.0, s2 / s0 - p.centroid_px * p.centroid_px));
  return p;
}

TEST(SimScanner, StripeCentreOnAnAnalyticPlaneIsExact) {
  SceneDescription d;
  d.primitives.push_back(uniformRect("floor", {0, 0, 0}, 1.0, 1.0));
  auto scene = build(d);
  ASSERT_TRUE(scene);
  StripeRenderConfig sc;
  sc.background_gain = 0;
  sc.ambient_dn = 0;
  sc.read_noise_dn = 0;
  LineScannerRenderer renderer(scene, sc);
  LaserProjector proj;
  proj.T_W_P = projectorPose({0, 0, 0.4}, 0.12, 0.08);
  const CameraModel cam = scannerTestCamera();
  // Camera 0.1 m to the side, looking at the stripe; image x along world x, so the stripe (along
  // world y) runs down the image.
  const Eigen::Isometry3d T_W_C = lookAt({0.1, 0.01, 0.4}, {0.03, 0, 0}, Eigen::Vector3d::UnitY());
  auto out = renderer.render(cam, T_W_C, proj, 1);
  ASSERT_TRUE(out.isOk()) << out.status().toString();
  dump("stripe_plane", out->image);

  // The plane-floor intersection line, independently: n . x = d with z = 0.
  const Eigen::Vector3d n = proj.normal_W();
  const double dd = proj.d_W();
  const Eigen::Vector3d dir = n.cross(Eigen::Vector3d::UnitZ()).normalized();
  Eigen::Vector3d p0(0, 0, 0);
  p0.head<2>() = n.head<2>() * (dd / n.head<2>().squaredNorm());
  const Eigen::Isometry3d T_C_W = T_W_C.inverse();
  const Eigen::Vector2d a = cam.project(T_C_W * (p0 - 0.2 * dir));
  const Eigen::Vector2d b = cam.project(T_C_W * (p0 + 0.2 * dir));

  double worst_float = 0, worst_8bit = 0, worst_exact = 0, fwhm_sum = 0;
  int rows = 0;
  for (int v = 0; v < cam.height_px; ++v) {
    const double u_true = a.x() + (v - a.y()) * (b.x() - a.x()) / (b.y() - a.y());
    if (u_true < 10 || u_true > cam.width_px - 11) continue;
    const RowProfile pf = rowProfile<float>(out->stripe_dn, v);
    const RowProfile p8 = rowProfile<std::uint8_t>(out->image, v);
    ASSERT_GT(pf.peak, 50.0) << "row " << v;
    worst_float = std::max(worst_float, std::abs(pf.centroid_px - u_true));
    worst_8bit = std::max(worst_8bit, std::abs(p8.centroid_px - u_true));
    fwhm_sum += pf.fwhm_px;
    ++rows;
    int found = 0;
    for (const auto& c : out->centres) {
      if (c.v_px != v) continue;
      ++found;
      worst_exact = std::max(worst_exact, std::abs(c.u_px - u_true));
      EXPECT_NEAR(c.p_W.z(), 0.0, 1e-7);
    }
    EXPECT_EQ(found, 1) << "row " << v;
  }
  ASSERT_GT(rows, 100);
  const double fwhm = fwhm_sum / rows;
  std::printf(
      "stripe: %d rows, centroid error max %.4f px (float), %.4f px (8-bit), exact "
      "centre %.2e px, FWHM %.2f px\n",
      rows, worst_float, worst_8bit, worst_exact, fwhm);
  EXPECT_LT(worst_float, 0.05);
  EXPECT_LT(worst_8bit, 0.1);
  EXPECT_LT(worst_exact, 1e-4);
  EXPECT_GT(fwhm, 4.0);  // the issue: about 4-6 px at the working distance
  EXPECT_LT(fwhm, 6.0);

  // Noise, background and quantisation do what they say: the pure stripe image differs.
  LineScannerRenderer noisy(scene, StripeRenderConfig{});
  auto out2 = noisy.render(cam, T_W_C, proj, 1);
  ASSERT_TRUE(out2.isOk());
  EXPECT_GT(cv::norm(out2->image, out->image, cv::NORM_L1), 0.5 * cam.width_px * cam.height_px);
  EXPECT_EQ(cv::norm(out2->stripe_dn, out->stripe_dn, cv::NORM_INF), 0.0);
}

TEST(SimScanner, StripeIsAbsentWhereShadowedOrOccluded) {
  SceneDescription d;
  d.primitives.push_back(uniformRect("floor", {0, 0, 0}, 1.0, 1.0));
  // In the laser plane, half way up: casts a shadow on the floor for y in [0.02, 0.06].
  d.primitives.push_back(uniformRect("bar", {0, 0.02, 0.2}, 0.01, 0.01));
  // Off the plane, between the camera and the floor: hides the floor's stripe for y in
  // [-0.10, -0.06] (a camera ray to (0, Y, 0) crosses z = 0.2 at x = 0.05, y = Y / 2).
  d.primitives.push_back(uniformRect("occluder", {0.05, -0.04, 0.2}, 0.01, 0.01));
  auto scene = build(d);
  ASSERT_TRUE(scene);
  StripeRenderConfig sc;
  sc.read_noise_dn = 0;
  sc.background_gain = 5e-5;
  LineScannerRenderer renderer(scene, sc);
  LaserProjector proj;
  proj.T_W_P = projectorPose({0, 0, 0.4}, 0, 0);
  const CameraModel cam = scannerTestCamera(120, 160, 260);
  const Eigen::Isometry3d T_W_C = lookAt({0.1, 0, 0.4}, {0, 0, 0}, Eigen::Vector3d::UnitY());
  auto out = renderer.render(cam, T_W_C, proj, 3);
  ASSERT_TRUE(out.isOk());
  dump("stripe_shadow", out->image);
  const auto inShadow = [](double y) { return y > 0.0205 && y < 0.0595; };
  const auto inOcclusion = [](double y) { return y > -0.0995 && y < -0.0605; };
  int floor_before = 0, floor_between = 0, floor_after = 0, on_bar = 0;
  for (const auto& c : out->centres) {
    if (std::abs(c.p_W.z()) < 1e-6) {
      EXPECT_FALSE(inShadow(c.p_W.y())) << c.p_W.transpose();
      EXPECT_FALSE(inOcclusion(c.p_W.y())) << c.p_W.transpose();
      floor_before += c.p_W.y() < -0.1;
      floor_between += c.p_W.y() > -0.055 && c.p_W.y() < 0.015;
      floor_after += c.p_W.y() > 0.065;
    } else {
      EXPECT_NEAR(c.p_W.z(), 0.2, 1e-6);
      on_bar += std::abs(c.p_W.y() - 0.02) < 0.01;
    }
  }
  EXPECT_GT(floor_before, 5);
  EXPECT_GT(floor_between, 20);
  EXPECT_GT(floor_after, 10);
  EXPECT_GT(on_bar, 10);
  // The rendered stripe: no laser light on the shadowed floor or on the occluder, light on the
  // bar and on the floor outside the shadow.
  int lit_bar = 0, lit_floor = 0;
  for (int v = 0; v < cam.height_px; ++v) {
    for (int u = 0; u < cam.width_px; ++u) {
      if (out->stripe_dn.at<float>(v, u) < 1.0f) continue;
      const Eigen::Vector3d ray = T_W_C.linear() * cam.backproject(Eigen::Vector2d(u, v));
      const SceneHit hit = scene->intersect(T_W_C.translation(), ray);
      ASSERT_GE(hit.geometry, 0);
      const Eigen::Vector3d p = T_W_C.translation() + hit.t * ray;
      EXPECT_NE(hit.geometry, 2) << "occluder lit at " << u << "," << v;
      if (hit.geometry == 0) {
        EXPECT_FALSE(inShadow(p.y())) << p.transpose();
        ++lit_floor;
      }
      lit_bar += hit.geometry == 1;
    }
  }
  EXPECT_GT(lit_bar, 10);
  EXPECT_GT(lit_floor, 100);
  // The occluded rows show the occluder, dark: their brightest pixel is background.
  const Eigen::Vector2d occ = cam.project(T_W_C.inverse() * Eigen::Vector3d(0.05, -0.04, 0.2));
  const RowProfile p = rowProfile<std::uint8_t>(out->image, static_cast<int>(std::lround(occ.y())));
  EXPECT_LT(p.peak, 20.0);
}

TEST(SimLed, BlobCentroidIsTheProjectedLed) {
  auto scene = build(makePlaneScene({12, 0, 0}, {-1, 0, 0}));
  ASSERT_TRUE(scene);
  LedConfig lc;
  lc.read_noise_dn = 0;
  lc.background_gain = 0;
  lc.ambient_dn = 0;
  lc.energy_dn_at_1m = 4000;  // peak well below 255 at 3 m
  LedRenderer renderer(scene, lc);
  const CameraModel cam = smallCamera(-0.12);  // distorted: blobs go where project() says
  const Eigen::Isometry3d T_W_C = lookAt({0, 0, 0}, {1, 0, 0});
  const std::vector<Eigen::Vector3d> leds = {
      {3, 0.1234, 0.0567}, {3.2, -0.4321, 0.3141}, {2.8, 0.6, -0.5}, {3.1, -0.9, -0.7}};
  auto out = renderer.render(cam, T_W_C, leds, 1);
  ASSERT_TRUE(out.isOk()) << out.status().toString();
  dump("leds", out->image);
  double worst_f = 0, worst_8 = 0, peak = 0;
  for (std::size_t i = 0; i < leds.size(); ++i) {
    ASSERT_TRUE(out->visible[i]);
    const Eigen::Vector2d px = cam.project(T_W_C.inverse() * leds[i]);
    EXPECT_LT((px - out->px[i]).norm(), 1e-12);
    const auto centroid = [&](const cv::Mat& img, bool bytes) {
      double s0 = 0, su = 0, sv = 0;
      const int u0 = static_cast<int>(std::lround(px.x())),
                v0 = static_cast<int>(std::lround(px.y()));
      for (int v = v0 - 6; v <= v0 + 6; ++v) {
        for (int u = u0 - 6; u <= u0 + 6; ++u) {
          const double w = bytes ? img.at<std::uint8_t>(v, u) : img.at<float>(v, u);
          s0 += w;
          su += w * u;
          sv += w * v;
          peak = std::max(peak, w);
        }
      }
      return Eigen::Vector2d(su / s0, sv / s0);
    };
    worst_f = std::max(worst_f, (centroid(out->blob_dn, false) - px).norm());
    worst_8 = std::max(worst_8, (centroid(out->image, true) - px).norm());
  }
  std::printf("LED blobs: centroid error max %.4f px (float), %.4f px (8-bit), peak %.0f DN\n",
              worst_f, worst_8, peak);
  EXPECT_LT(worst_f, 0.01);
  EXPECT_LT(worst_8, 0.1);
  EXPECT_LT(peak, 255.0);
  // A longer exposure saturates the blobs.
  lc.exposure = 10;
  LedRenderer bright(scene, lc);
  auto sat = bright.render(cam, T_W_C, leds, 1);
  ASSERT_TRUE(sat.isOk());
  double maxv = 0;
  cv::minMaxLoc(sat->image, nullptr, &maxv);
  EXPECT_EQ(maxv, 255.0);
}

TEST(SimLed, OccludedLedIsNotRendered) {
  SceneDescription d = makePlaneScene({12, 0, 0}, {-1, 0, 0});
  // A small card between the camera and the second LED.
  AnalyticPrimitive card = uniformRect("card", {0, 0, 0}, 0.05, 0.05);
  card.T_W_P = lookAt({1.5, -0.15, 0}, {3, -0.15, 0});  // facing the camera, at x = 1.5
  d.primitives.push_back(card);
  auto scene = build(d);
  ASSERT_TRUE(scene);
  LedConfig lc;
  lc.read_noise_dn = 0;
  lc.background_gain = 0;
  lc.ambient_dn = 0;
  LedRenderer renderer(scene, lc);
  const CameraModel cam = smallCamera();
  const Eigen::Isometry3d T_W_C = lookAt({0, 0, 0}, {1, 0, 0});
  const std::vector<Eigen::Vector3d> leds = {{3, 0.3, 0}, {3, -0.3, 0}};
  auto out = renderer.render(cam, T_W_C, leds, 1);
  ASSERT_TRUE(out.isOk());
  EXPECT_TRUE(out->visible[0]);
  EXPECT_FALSE(out->visible[1]);
  EXPECT_FALSE(renderer.ledVisible(T_W_C.translation(), leds[1]));
  const auto windowMax = [&](const Eigen::Vector3d& led) {
    const Eigen::Vector2d px = cam.project(T_W_C.inverse() * led);
    const cv::Rect r(static_cast<int>(px.x()) - 5, static_cast<int>(px.y()) - 5, 11, 11);
    double m = 0;
    cv::minMaxLoc(out->image(r), nullptr, &m);
    return m;
  };
  EXPECT_GT(windowMax(leds[0]), 100.0);
  EXPECT_EQ(windowMax(leds[1]), 0.0);
}

TEST(SimMarkers, LayoutsHaveDistinctDistancesAndAreNotCoplanar) {
  MarkerLayoutConfig c;
  std::vector<std::vector<Eigen::Vector3d>> layouts;
  for (std::uint64_t seed = 1; seed <= 4; ++seed) {
    auto m = makeMarkerLayout(c, seed);
    ASSERT_TRUE(m.isOk()) << m.status().toString();
    ASSERT_EQ(m->size(), 12u);
    const MarkerLayoutStats s = markerLayoutStats(*m);
    EXPECT_GE(s.min_distance_gap_m, c.min_distance_gap_m);
    EXPECT_GE(s.min_distance_m, c.min_distance_m);
    EXPECT_GE(s.plane_rms_m, c.min_plane_rms_m);
    for (const auto& p : *m) {
      EXPECT_TRUE(((p - c.centre_m).cwiseAbs().array() <= c.half_extent_m.array()).all());
    }
    if (seed == 1) {
      std::printf("markers: min distance %.1f mm, min distance gap %.2f mm, plane RMS %.1f mm\n",
                  1e3 * s.min_distance_m, 1e3 * s.min_distance_gap_m, 1e3 * s.plane_rms_m);
    }
    layouts.push_back(*m);
  }
  auto again = makeMarkerLayout(c, 1);
  ASSERT_TRUE(again.isOk());
  EXPECT_EQ((*again)[5], layouts[0][5]);
  EXPECT_NE(layouts[0][5], layouts[1][5]);
  // The stats see through a bad layout: coplanar, repeated distances.
  std::vector<Eigen::Vector3d> square = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {1, 1, 0}};
  const MarkerLayoutStats bad = markerLayoutStats(square);
  EXPECT_LT(bad.plane_rms_m, 1e-12);
  EXPECT_LT(bad.min_distance_gap_m, 1e-12);
  // Impossible constraints are reported, not looped on.
  c.min_distance_m = 1.0;
  c.restarts = 2;
  c.candidates_per_marker = 200;
  EXPECT_EQ(makeMarkerLayout(c, 1).status().field(), "marker_layout");
}

TEST(SimScanner, MotionsFollowThePaper) {
  auto named = makeNamedScene("plate", kData);
  ASSERT_TRUE(named.isOk());
  auto scene = build(named->description);
  ASSERT_TRUE(scene);
  ScannerMotionConfig mc;
  auto lr = makeScannerMotion(*scene, "longrange", mc);
  ASSERT_TRUE(lr.isOk()) << lr.status().toString();
  const Eigen::Vector3d t1 = lr->T_W_T1.translation();
  EXPECT_NEAR((lr->T_W_T2.translation() - t1).x(), 6.0, 1e-12);  // tracker 2 6 m down the line
  EXPECT_NEAR(lr->T_W_S.front().translation().x() - t1.x(), 2.0, 1e-9);
  EXPECT_NEAR(lr->T_W_S.back().translation().x() - t1.x(), 16.0, 0.01);
  double max_step_xy = 0, max_step = 0, min_clear = 1e9, max_clear = 0;
  for (std::size_t k = 0; k < lr->T_W_S.size(); ++k) {
    const Eigen::Vector3d p = lr->T_W_S[k].translation();
    if (k > 0) {
      const Eigen::Vector3d step = p - lr->T_W_S[k - 1].translation();
      max_step_xy = std::max(max_step_xy, step.head<2>().norm());
      max_step = std::max(max_step, step.norm());
    }
    // The scanner looks down (z_S within the wobble of -z_W) and keeps at least the working
    // distance above the surface; over the plate not much more.
    EXPECT_LT(lr->T_W_S[k].linear().col(2).dot(-Eigen::Vector3d::UnitZ()), 1.0 + 1e-12);
    EXPECT_GT(lr->T_W_S[k].linear().col(2).dot(-Eigen::Vector3d::UnitZ()), std::cos(0.15));
    const SceneHit h = scene->intersect(p, -Eigen::Vector3d::UnitZ());
    ASSERT_GE(h.geometry, 0);
    min_clear = std::min(min_clear, h.t);
    if (std::abs(p.x()) < 2.8) max_clear = std::max(max_clear, h.t);
  }
  std::printf("longrange: %zu frames, max step %.3f m, vertical clearance %.3f-%.3f m\n",
              lr->T_W_S.size(), max_step, min_clear, max_clear);
  // Eased start and stop: the peak speed is pi/2 x 0.5 m/s at 15 frames/s.
  EXPECT_LT(max_step_xy, 0.5 * M_PI / 2 / 15 + 2e-3);
  EXPECT_LT(max_step, 0.08);
  EXPECT_GT(min_clear, mc.working_distance_m - 1e-3);
  EXPECT_LT(max_clear, mc.working_distance_m + 0.2);
  auto sw = makeScannerMotion(*scene, "sweep", mc);
  ASSERT_TRUE(sw.isOk());
  EXPECT_NEAR(sw->T_W_S.front().translation().x(), -0.3, 1e-12);
  EXPECT_NEAR(sw->T_W_S.back().translation().x(), -0.3, 1e-3);  // back and forth
  EXPECT_NEAR(sw->T_W_S[sw->T_W_S.size() / 2].translation().x(), 0.3, 1e-3);
  EXPECT_EQ(makeScannerMotion(*scene, "out-and-back", mc).status().field(), "motion");
}

// The long-range experiment's scene (000_ffe26f2a8e264b69.txt, Sect. 3.2: all LEDs seen while the
// scanner moves 14 m): on the bare hall floor the "longrange" motion keeps the working distance
// and every scanner LED stays in tracker 1's view with a free line of sight, and in tracker 2's
// once the scanner is past it.
TEST(SimScanner, LongRangeInTheHallKeepsEveryLedInView) {
  auto named = makeNamedScene("hall", kData);
  ASSERT_TRUE(named.isOk()) << named.status().toString();
  EXPECT_EQ(named->description.name, "hall");
  auto scene = build(named->description);
  ASSERT_TRUE(scene);
  ScannerMotionConfig mc;
  auto lr = makeScannerMotion(*scene, "longrange", mc);
  ASSERT_TRUE(lr.isOk()) << lr.status().toString();
  auto scanner = makeHandheldScanner(HandheldScannerConfig{}, 1);
  ASSERT_TRUE(scanner.isOk()) << scanner.status().toString();
  ASSERT_EQ(scanner->leds_S.size(), 12u);
  const StereoRig rig = makeStereoTracker("tracker1", StereoTrackerConfig{});
  LedRenderer renderer(scene, LedConfig{});
  const Eigen::Vector3d t1 = lr->T_W_T1.translation();
  std::size_t seen_by_2 = 0;
  for (std::size_t k = 0; k < lr->T_W_S.size(); ++k) {
    const Eigen::Vector3d p = lr->T_W_S[k].translation();
    const SceneHit h = scene->intersect(p, -Eigen::Vector3d::UnitZ());
    ASSERT_GE(h.geometry, 0) << "step " << k;
    EXPECT_NEAR(h.t, mc.working_distance_m, 1e-6) << "step " << k;  // a flat floor
    // The first 0.2 m (2.0-2.2 m from tracker 1) has one or two LEDs beside the right camera's
    // view (the scanner near its edge); tracker 2 (1.3 m beside the line) has the scanner in
    // view from about 3 m past it.
    const bool seen_1 = p.x() - t1.x() > 2.2;
    const bool past_2 = p.x() - lr->T_W_T2.translation().x() > 3.0;
    seen_by_2 += past_2 ? 1 : 0;
    for (int t = seen_1 ? 0 : 1; t < (past_2 ? 2 : 1); ++t) {
      const Eigen::Isometry3d& T_W_T = t == 0 ? lr->T_W_T1 : lr->T_W_T2;
      for (std::size_t i = 0; i < scanner->leds_S.size(); ++i) {
        const Eigen::Vector3d led_W = lr->T_W_S[k] * scanner->leds_S[i];
        EXPECT_TRUE(renderer.ledVisible(T_W_T.translation(), led_W))
            << "tracker " << t + 1 << " step " << k << " led " << i;
        for (int cam = 0; cam < 2; ++cam) {
          const Eigen::Isometry3d T_W_C = cam == 0 ? T_W_T : T_W_T * rig.T_L_R;
          const Eigen::Vector3d p_C = T_W_C.inverse() * led_W;
          ASSERT_GT(p_C.z(), 0);
          const Eigen::Vector2d px = (cam == 0 ? rig.left : rig.right).project(p_C);
          EXPECT_TRUE(px.x() > 0 && px.x() < rig.left.width_px && px.y() > 0 &&
                      px.y() < rig.left.height_px)
              << "tracker " << t + 1 << " camera " << cam << " step " << k << " led " << i;
        }
      }
    }
  }
  EXPECT_NEAR(lr->T_W_S.back().translation().x() - t1.x(), 16.0, 0.01);
  EXPECT_GT(seen_by_2, lr->T_W_S.size() / 3);
  // Nothing but the floor.
  EXPECT_EQ(named->description.primitives.size(), 1u);
  EXPECT_TRUE(named->description.meshes.empty());
}

TEST(SimRun, HandheldDatasetReadsBack) {
  const auto dir = uniqueTempDir("handheld");
  SimulationConfig c;
  c.scene = "ballbar";
  c.rig = "handheld";
  c.motion = "sweep";
  c.data_dir = kData;
  c.max_frames = 3;
  c.seed = 5;
  c.handheld.scanner.width_px = 320;  // small renders keep the test fast
  c.handheld.scanner.height_px = 240;
  c.handheld.scanner.fov_deg = 25;
  c.handheld.tracker.width_px = 320;
  c.handheld.tracker.height_px = 240;
  c.out_dir = dir / "a";
  ASSERT_TRUE(runSimulation(c).isOk());
  auto reader = DatasetReader::open(dir / "a");
  ASSERT_TRUE(reader.isOk()) << reader.status().toString();
  const DatasetManifest& m = reader->manifest();
  ASSERT_EQ(m.cameras.size(), 6u);
  ASSERT_EQ(m.rigs.size(), 3u);
  EXPECT_EQ(reader->totalFrameCount(), 18u);
  ASSERT_EQ(m.laser_planes.size(), 1u);
  ASSERT_EQ(m.ground_truth.true_laser_planes.size(), 1u);
  const LaserPlane& plane = m.ground_truth.true_laser_planes[0];
  EXPECT_EQ(plane.camera, "scanner_left");
  EXPECT_NEAR(plane.normal_C.norm(), 1.0, 1e-12);
  EXPECT_LT((m.laser_planes[0].normal_C - plane.normal_C).norm(), 1e-3);
  ASSERT_EQ(m.marker_bodies.size(), 2u);
  for (const auto& body : m.marker_bodies) {
    ASSERT_EQ(body.markers_B.size(), 12u) << body.name;
    EXPECT_GE(markerLayoutStats(body.markers_B).min_distance_gap_m, 1.5e-3);
    EXPECT_GE(markerLayoutStats(body.markers_B).plane_rms_m, 0.01);
  }
  const SensorDescription* scanner = m.findSensor("scanner");
  ASSERT_NE(scanner, nullptr);
  EXPECT_EQ(scanner->kind, SensorKind::kLineScanner);
  EXPECT_EQ(scanner->marker_body, "scanner_leds");
  ASSERT_NE(m.findSensor("tracker2"), nullptr);
  EXPECT_EQ(m.findSensor("tracker2")->marker_body, "tracker2_leds");
  const auto poses = reader->groundTruthPoses("scanner");
  ASSERT_EQ(poses.size(), 3u);
  ASSERT_EQ(reader->groundTruthPoses("tracker1").size(), 3u);
  ASSERT_EQ(reader->groundTruthPoses("scanner_stereo").size(), 3u);
  // The true plane in scanner_left is the plane x_S = 0 of the scanner pose.
  const Eigen::Isometry3d T_W_L = reader->groundTruthPoses("scanner_stereo")[1].T_W_S;
  const Eigen::Isometry3d T_W_S = poses[1].T_W_S;
  for (const Eigen::Vector3d& q_S :
       {Eigen::Vector3d(0, 0.05, 0.4), Eigen::Vector3d(0, -0.1, 0.3)}) {
    const Eigen::Vector3d q_L = T_W_L.inverse() * (T_W_S * q_S);
    EXPECT_NEAR(plane.normal_C.dot(q_L), plane.d_m, 1e-9);
  }
  // The scanner frames show the stripe on a dark background.
  auto sl = reader->readFrame("scanner_left", 1);
  ASSERT_TRUE(sl.isOk());
  double maxv = 0;
  cv::minMaxLoc(sl->image, nullptr, &maxv);
  EXPECT_GT(maxv, 60.0);
  EXPECT_LT(cv::mean(sl->image)[0], 20.0);
  dump("handheld_scanner_left", sl->image);
  // Tracker 1 sees the scanner's LEDs where the truth projects them.
  auto tl = reader->readFrame("tracker1_left", 1);
  ASSERT_TRUE(tl.isOk());
  dump("handheld_tracker1_left", tl->image);
  const CameraModel& t1cam = m.ground_truth.true_cameras[2].model;
  ASSERT_EQ(t1cam.name, "tracker1_left");
  const Eigen::Isometry3d T_W_T1 = reader->groundTruthPoses("tracker1")[1].T_W_S;
  int bright = 0;
  for (const auto& led_S : m.findMarkerBody("scanner_leds")->markers_B) {
    const Eigen::Vector2d px = t1cam.project(T_W_T1.inverse() * (T_W_S * led_S));
    ASSERT_TRUE(px.x() > 2 && px.y() > 2 && px.x() < t1cam.width_px - 3 &&
                px.y() < t1cam.height_px - 3);
    bright += tl->image.at<std::uint8_t>(static_cast<int>(std::lround(px.y())),
                                         static_cast<int>(std::lround(px.x()))) > 100;
  }
  EXPECT_GE(bright, 10);  // a few may hide behind each other's blobs or the ball bar
  EXPECT_LT(cv::mean(tl->image)[0], 10.0);
  // LED world positions per step.
  std::ifstream leds(dir / "a/ground_truth/leds_W.csv");
  int lines = 0;
  for (std::string line; std::getline(leds, line);) ++lines;
  EXPECT_EQ(lines, 1 + 3 * 24);
  EXPECT_GE(m.ground_truth.control_points.size(), 12u);
  // Deterministic for a seed.
  c.out_dir = dir / "b";
  c.max_frames = 2;
  ASSERT_TRUE(runSimulation(c).isOk());
  for (const char* f : {"frames/scanner_right/00000001.png", "frames/tracker1_left/00000001.png"}) {
    EXPECT_EQ(fileBytes(dir / "a" / f), fileBytes(dir / "b" / f)) << f;
  }
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace adit::tracking::sim
