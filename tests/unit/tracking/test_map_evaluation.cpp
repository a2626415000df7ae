// Map scoring against a ground-truth mesh (002_520b8a1c6b683a35.txt Sect. V-A): accuracy after
// ICP registration and completion over the part the views saw, on analytic scenes whose answers
// follow from their geometry.
#include "adit/tracking/map_evaluation.hpp"
#include "adit/tracking/visual_odometry.hpp"
#include "support/scenes.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <limits>
#include <numbers>
#include <opencv2/core.hpp>
#include <vector>

namespace adit::tracking {
namespace {

// A height field z = f(x, y) over [x0, x1] x [y0, y1] as a triangle mesh (step `h`), triangles
// facing -z (towards a camera at the origin looking along +z).
mapping::TriangleMesh heightField(double x0, double x1, double y0, double y1, double h,
                                  const std::function<double(double, double)>& f) {
  mapping::TriangleMesh mesh;
  const int nx = static_cast<int>(std::lround((x1 - x0) / h));
  const int ny = static_cast<int>(std::lround((y1 - y0) / h));
  for (int j = 0; j <= ny; ++j)
    for (int i = 0; i <= nx; ++i) {
      const double x = x0 + (x1 - x0) * i / nx, y = y0 + (y1 - y0) * j / ny;
      mesh.vertices_W.emplace_back(static_cast<float>(x), static_cast<float>(y),
                                   static_cast<float>(f(x, y)));
    }
  auto id = [&](int i, int j) { return static_cast<std::uint32_t>(j * (nx + 1) + i); };
  for (int j = 0; j < ny; ++j)
    for (int i = 0; i < nx; ++i) {
      mesh.triangles.push_back({id(i, j), id(i, j + 1), id(i + 1, j)});
      mesh.triangles.push_back({id(i + 1, j), id(i, j + 1), id(i + 1, j + 1)});
    }
  return mesh;
}

double flatWall(double, double) { return 2.0; }
double roughWall(double x, double y) {
  return 2.0 + 0.12 * std::sin(3 * x) * std::cos(4 * y) + 0.05 * std::sin(7 * x + 1) +
         0.04 * std::cos(9 * y - 0.5) * std::sin(5 * x);
}

sim::TriangleMesh toSimMesh(const mapping::TriangleMesh& m) {
  sim::TriangleMesh out;
  out.name = "wall";
  out.vertices_W = m.vertices_W;
  for (const auto& t : m.triangles)
    out.triangles.emplace_back(static_cast<int>(t[0]), static_cast<int>(t[1]),
                               static_cast<int>(t[2]));
  return out;
}

// One camera at the origin looking along +z (the camera frame is W): 200 x 100 px, f = 100 px,
// so at the wall (z = 2) it sees x in [-2, 2), y in [-1, 1): 8 m^2.
EvaluationView cameraAtOrigin() {
  EvaluationView v;
  v.intrinsics = {200, 100, 100.0, 100.0, 100.0, 50.0};
  return v;
}

using test::makePose;  // tests/support/scenes.hpp

TEST(MapCompletion, ShareOfTheSeenWallCoveredByTheMap) {
  const mapping::TriangleMesh wall = heightField(-3, 3, -3, 3, 0.1, flatWall);  // 36 m^2
  sim::SceneDescription desc;
  desc.meshes.push_back(toSimMesh(wall));
  auto scene = sim::Scene::create(desc);
  ASSERT_TRUE(scene.isOk()) << scene.status().toString();
  const std::vector<EvaluationView> views = {cameraAtOrigin()};
  MapEvaluationConfig config;  // 400 samples / m^2, 5 cm threshold

  // The whole wall fused: everything seen is complete, exactly.
  const auto full =
      evaluateMapCompletion(wall, Eigen::Isometry3d::Identity(), wall, **scene, views, config);
  ASSERT_TRUE(full.isOk()) << full.status().toString();
  EXPECT_NEAR(static_cast<double>(full->ground_truth_samples), 36 * 400.0, 36 * 400.0 * 0.02);
  // Seen: the 8 m^2 frustum footprint out of 36 m^2 (area-uniform samples: ~1 % noise).
  EXPECT_NEAR(
      static_cast<double>(full->seen_samples) / static_cast<double>(full->ground_truth_samples),
      8.0 / 36.0, 0.01);
  EXPECT_EQ(full->completed_samples, full->seen_samples);
  EXPECT_DOUBLE_EQ(full->completion, 1.0);

  // Only the x <= 0 half fused: the seen part with x <= 0.05 (the threshold) is complete,
  // (2.05 x 2) / (4 x 2) of it.
  const mapping::TriangleMesh half = heightField(-3, 0, -3, 3, 0.1, flatWall);
  const auto h =
      evaluateMapCompletion(half, Eigen::Isometry3d::Identity(), wall, **scene, views, config);
  ASSERT_TRUE(h.isOk());
  EXPECT_EQ(h->seen_samples, full->seen_samples);
  EXPECT_NEAR(h->completion, 2.05 / 4.0, 0.02);

  // The same half map moved 10 cm off the wall (beyond the threshold): nothing is complete;
  // moved back by T_W_fused, all of the half is again.
  Eigen::Isometry3d off = Eigen::Isometry3d::Identity();
  off.translation().z() = 0.1;
  mapping::TriangleMesh moved = half;
  for (auto& v : moved.vertices_W) v = (off * v.cast<double>()).cast<float>();
  const auto m =
      evaluateMapCompletion(moved, Eigen::Isometry3d::Identity(), wall, **scene, views, config);
  ASSERT_TRUE(m.isOk());
  EXPECT_EQ(m->completed_samples, 0u);
  const auto back = evaluateMapCompletion(moved, off.inverse(), wall, **scene, views, config);
  ASSERT_TRUE(back.isOk());
  EXPECT_NEAR(back->completion, h->completion, 1e-12);
}

TEST(MapCompletion, OccludedSurfaceIsNotSeen) {
  const mapping::TriangleMesh wall = heightField(-3, 3, -3, 3, 0.1, flatWall);
  sim::SceneDescription desc;
  desc.meshes.push_back(toSimMesh(wall));
  // A 0.5 m square plate at z = 1 (not part of the ground-truth mesh): its shadow on the wall
  // from the origin is the 1 m^2 square |x|, |y| <= 0.5.
  sim::AnalyticPrimitive plate;
  plate.kind = sim::AnalyticPrimitive::Kind::kRectangle;
  plate.half_x = plate.half_y = 0.25;
  plate.T_W_P.translation() = Eigen::Vector3d(0, 0, 1);
  desc.primitives.push_back(plate);
  auto scene = sim::Scene::create(desc);
  ASSERT_TRUE(scene.isOk()) << scene.status().toString();
  const std::vector<EvaluationView> views = {cameraAtOrigin()};
  const auto c = evaluateMapCompletion(wall, Eigen::Isometry3d::Identity(), wall, **scene, views);
  ASSERT_TRUE(c.isOk()) << c.status().toString();
  EXPECT_NEAR(static_cast<double>(c->seen_samples) / static_cast<double>(c->ground_truth_samples),
              7.0 / 36.0, 0.01);

  // Nearer than the depth range: nothing seen.
  MapEvaluationConfig far;
  far.min_depth_m = 2.5;
  const auto n =
      evaluateMapCompletion(wall, Eigen::Isometry3d::Identity(), wall, **scene, views, far);
  ASSERT_TRUE(n.isOk()) << n.status().toString();
  EXPECT_EQ(n->seen_samples, 0u);
  EXPECT_EQ(n->completion, 0.0);
}

TEST(MapAccuracy, RegistrationRemovesAKnownMisalignment) {
  const mapping::TriangleMesh gt = heightField(-2, 2, -2, 2, 0.04, roughWall);
  const Eigen::Isometry3d T_fused_W =
      makePose(0.004, -0.006, 0.008, Eigen::Vector3d(0.02, -0.015, 0.01));
  mapping::TriangleMesh fused = gt;
  for (auto& v : fused.vertices_W) v = (T_fused_W * v.cast<double>()).cast<float>();
  MapEvaluationConfig config;
  config.registration.thinning.depth_axis_M = Eigen::Vector3d::UnitZ();  // depth from the camera
  config.registration.thinning.up_axis_M = -Eigen::Vector3d::UnitY();
  config.registration.thin = false;  // a 25 cm deep wall: thinning would leave 3 x 200 points
  const auto a = evaluateMapAccuracy(fused, gt, config);
  ASSERT_TRUE(a.isOk()) << a.status().toString();
  EXPECT_TRUE(a->registration.converged);
  const Eigen::Isometry3d err = a->registration.T_R_M * T_fused_W;  // identity when exact
  EXPECT_LT(err.translation().norm(), 0.001);
  EXPECT_LT(Eigen::AngleAxisd(err.linear()).angle(), 0.02 * std::numbers::pi / 180);
  EXPECT_GT(a->rms_unregistered_m, 0.01);
  // The fused surface is the ground truth after registration: only the residual misalignment.
  EXPECT_LT(a->rms_registered_m, 0.001);
  EXPECT_LE(a->median_registered_m, a->rms_registered_m * 1.5);
  // A rigid 2.6 cm / 0.6 degree offset: every sample is off by about that much.
  EXPECT_GT(a->median_unregistered_m, 0.005);
  EXPECT_EQ(a->outliers_registered, 0u);
  EXPECT_EQ(a->outliers_unregistered, 0u);
  // 400 / m^2 over the wall's area (16 m^2 in plan, more with its bumps).
  EXPECT_GT(static_cast<double>(a->fused_samples), 400.0 * 16 * 0.97);
}

TEST(MapAccuracy, OutliersAreCountedNotAveraged) {
  const mapping::TriangleMesh gt = heightField(-2, 2, -2, 2, 0.04, roughWall);
  mapping::TriangleMesh fused = gt;
  // A 1 m^2 flat patch 1 m in front of the wall: its samples are outliers.
  const mapping::TriangleMesh patch =
      heightField(-0.5, 0.5, -0.5, 0.5, 0.1, [](double, double) { return 1.0; });
  const auto base = static_cast<std::uint32_t>(fused.vertices_W.size());
  fused.vertices_W.insert(fused.vertices_W.end(), patch.vertices_W.begin(), patch.vertices_W.end());
  for (auto t : patch.triangles) fused.triangles.push_back({t[0] + base, t[1] + base, t[2] + base});
  MapEvaluationConfig config;
  config.registration.thin = false;
  const auto a = evaluateMapAccuracy(fused, gt, config);
  ASSERT_TRUE(a.isOk()) << a.status().toString();
  EXPECT_NEAR(static_cast<double>(a->outliers_registered), 400.0, 400.0 * 0.15);
  EXPECT_EQ(a->outliers_registered, a->outliers_unregistered);
  EXPECT_LT(a->rms_registered_m, 0.001);
  EXPECT_GE(a->registration.clipped_points, a->outliers_registered);
}

TEST(MapEvaluation, ErrorsNameTheField) {
  const mapping::TriangleMesh wall = heightField(-1, 1, -1, 1, 0.1, flatWall);
  sim::SceneDescription desc;
  desc.meshes.push_back(toSimMesh(wall));
  auto scene = sim::Scene::create(desc);
  ASSERT_TRUE(scene.isOk());
  const std::vector<EvaluationView> none;
  EXPECT_EQ(evaluateMapCompletion(wall, Eigen::Isometry3d::Identity(), wall, **scene, none)
                .status()
                .field(),
            "views");
  const std::vector<EvaluationView> views = {cameraAtOrigin()};
  EXPECT_EQ(evaluateMapCompletion({}, Eigen::Isometry3d::Identity(), wall, **scene, views)
                .status()
                .field(),
            "fused");
  MapEvaluationConfig bad;
  bad.max_depth_m = 0.1;
  EXPECT_EQ(evaluateMapCompletion(wall, Eigen::Isometry3d::Identity(), wall, **scene, views, bad)
                .status()
                .field(),
            "max_depth_m");
  bad = MapEvaluationConfig{};
  bad.registration.max_iterations = 0;
  EXPECT_EQ(evaluateMapAccuracy(wall, wall, bad).status().field(), "registration.max_iterations");
  EXPECT_EQ(evaluateMapAccuracy({}, wall, {}).status().field(), "fused");
  mapping::TriangleMesh far = wall;
  for (auto& v : far.vertices_W) v.z() += 100.0f;
  EXPECT_EQ(evaluateMapAccuracy(far, wall, {}).status().field(), "ground_truth");
}

TEST(MapEvaluation, SceneMeshAndCrop) {
  sim::SceneDescription desc;
  desc.meshes.push_back(toSimMesh(heightField(0, 1, 0, 1, 0.5, flatWall)));  // 9 v, 8 t
  desc.meshes.push_back(toSimMesh(heightField(5, 6, 0, 1, 1.0, flatWall)));  // 4 v, 2 t
  const mapping::TriangleMesh all = sceneMesh(desc);
  EXPECT_EQ(all.vertices_W.size(), 13u);
  EXPECT_EQ(all.triangles.size(), 10u);
  EXPECT_EQ(all.triangles[8][0], 9u);  // second mesh's indices are offset
  const mapping::TriangleMesh right =
      cropMesh(all, Eigen::AlignedBox3d(Eigen::Vector3d(4, -1, 0), Eigen::Vector3d(7, 2, 3)));
  EXPECT_EQ(right.triangles.size(), 2u);
  EXPECT_EQ(right.vertices_W.size(), 4u);
  EXPECT_TRUE(cropMesh(all, Eigen::AlignedBox3d()).empty());
}

// --diagnose-map: the missed half of a seen wall is classified by what its pixels had.
TEST(MapDiagnosis, MissedSamplesAreClassifiedByTheirPixels) {
  const mapping::TriangleMesh wall = heightField(-3, 3, -3, 3, 0.1, flatWall);
  sim::SceneDescription desc;
  desc.meshes.push_back(toSimMesh(wall));
  auto scene = sim::Scene::create(desc);
  ASSERT_TRUE(scene.isOk()) << scene.status().toString();
  const std::vector<EvaluationView> views = {cameraAtOrigin()};
  const mapping::TriangleMesh half = heightField(-3, 0, -3, 3, 0.1, flatWall);  // x <= 0 fused
  mapping::VolumeConfig vc;
  vc.voxel_size_m = 0.05;
  const mapping::TsdfVolume empty(vc);
  const auto reference =
      evaluateMapCompletion(half, Eigen::Isometry3d::Identity(), wall, **scene, views);
  ASSERT_TRUE(reference.isOk());
  // The camera (f = 100 px, cx = 100) sees the wall at z = 2: pixel column u is x = (u - 100) / 50.
  const auto coverageWith = [&](DepthPixelCode right_code, float right_depth) {
    DepthCoverageImage c;
    c.width_px = 200;
    c.height_px = 100;
    c.code.assign(200 * 100, static_cast<std::uint8_t>(DepthPixelCode::kFused));
    c.depth_m.assign(200 * 100, 2.0f);
    for (int v = 0; v < 100; ++v)
      for (int u = 100; u < 200; ++u) {
        c.code[static_cast<std::size_t>(v * 200 + u)] = static_cast<std::uint8_t>(right_code);
        c.depth_m[static_cast<std::size_t>(v * 200 + u)] = right_depth;
      }
    return std::vector<DepthCoverageImage>{c};
  };
  const float nan = std::numeric_limits<float>::quiet_NaN();
  for (const auto& [code, depth] :
       std::vector<std::pair<DepthPixelCode, float>>{{DepthPixelCode::kGated, 2.0f},
                                                     {DepthPixelCode::kLrRejected, 2.0f},
                                                     {DepthPixelCode::kGated, 2.5f},
                                                     {DepthPixelCode::kNoMatch, nan},
                                                     {DepthPixelCode::kFused, 2.0f}}) {
    const auto cov = coverageWith(code, depth);
    const auto d = diagnoseMapCompletion(half, empty, wall, **scene, views, cov, 3.0);
    ASSERT_TRUE(d.isOk()) << d.status().toString();
    // The same seen samples and the same completion as the figure.
    EXPECT_EQ(d->seen_samples, reference->seen_samples);
    EXPECT_EQ(d->completed_samples, reference->completed_samples);
    const std::size_t missed = d->seen_samples - d->completed_samples;
    EXPECT_EQ(d->missed_samples, missed);
    EXPECT_GT(missed, 1000u);  // about 0.46 x 8 m^2 x 400 / m^2
    std::size_t total = d->missed_wrong_depth + d->missed_no_depth;
    for (std::size_t n : d->missed_hit_by_stage) total += n;
    EXPECT_EQ(total, missed);
    if (code == DepthPixelCode::kNoMatch) {
      EXPECT_EQ(d->missed_no_depth, missed);
    } else if (depth != 2.0f) {
      EXPECT_EQ(d->missed_wrong_depth, missed);  // 0.5 m off: beyond the 5 cm threshold
    } else {
      EXPECT_EQ(d->missed_hit_by_stage[static_cast<std::size_t>(code)], missed);
    }
    if (code == DepthPixelCode::kFused && depth == 2.0f) {
      // Fused there but not in the map: with an empty volume, every corner is unobserved.
      EXPECT_EQ(d->fused_lost_unobserved, missed);
    }
    // All seen at 2 m (the edge of the [2, 3.5) m bin: rounding puts some in [0, 2)), none
    // grazing.
    EXPECT_EQ(d->seen_by_nearest_depth[0] + d->seen_by_nearest_depth[1], d->seen_samples);
    EXPECT_EQ(d->missed_grazing_only, 0u);
  }
  const auto wrong = coverageWith(DepthPixelCode::kGated, 2.0f);
  std::vector<DepthCoverageImage> two = {wrong[0], wrong[0]};
  EXPECT_EQ(diagnoseMapCompletion(half, empty, wall, **scene, views, two, 3.0).status().field(),
            "coverage");
}

// The accuracy diagnosis: a patch 10 cm in front of the wall is counted as 5-30 cm, in front.
TEST(MapDiagnosis, FarSamplesAreInFrontOrBehind) {
  const mapping::TriangleMesh gt = heightField(-3, 3, -3, 3, 0.1, flatWall);
  sim::SceneDescription desc;
  desc.meshes.push_back(toSimMesh(gt));
  auto scene = sim::Scene::create(desc);
  ASSERT_TRUE(scene.isOk());
  const std::vector<EvaluationView> views = {cameraAtOrigin()};
  const std::vector<mapping::ViewId> ids = {7};
  // A volume whose voxels near the patch recorded view 7 (one fused depth image at 1.9 m; the
  // truncation band reaches both patches).
  mapping::VolumeConfig vc;
  vc.voxel_size_m = 0.05;
  vc.truncation_m = 0.3;
  mapping::TsdfVolume volume(vc);
  RigDepth d;
  d.depth_m = cv::Mat(100, 200, CV_32FC1, cv::Scalar(1.9f));
  d.intrinsics = views[0].intrinsics;
  d.focal_px = 100;
  d.baseline_m = 0.3;
  d.sigma_disparity_px = 0.25;
  ASSERT_TRUE(fuseRigDepth(volume, d, 7, 10.0).isOk());
  for (double z : {1.9, 2.1}) {
    const mapping::TriangleMesh patch =
        heightField(-0.5, 0.5, -0.5, 0.5, 0.1, [z](double, double) { return z; });
    const auto a = diagnoseMapAccuracy(patch, volume, gt, **scene, views, ids);
    ASSERT_TRUE(a.isOk()) << a.status().toString();
    EXPECT_EQ(a->between_5_30cm, a->samples);
    EXPECT_EQ(a->within_5cm, 0u);
    EXPECT_EQ(z < 2 ? a->in_front : a->behind, a->samples);
    EXPECT_EQ(a->at_depth_edge, 0u);
    EXPECT_NEAR(a->rms_m, 0.1, 1e-4);
    EXPECT_NEAR(a->between_share_of_mean_square, 1.0, 1e-12);
  }
}

// The mesher setting of the fusion: a surface is meshed once the inverse-variance weight fused
// there reaches that of one measurement with the chosen 1-sigma.
TEST(FusedMapMesher, MeshesWhereTheFusedSigmaIsSmallEnough) {
  auto c = fusedMapMesherConfig(0.02);
  ASSERT_TRUE(c.isOk());
  EXPECT_FLOAT_EQ(c->min_weight, 0.25f);  // (0.01 / 0.02)^2, sigma_ref 1 cm
  EXPECT_EQ(fusedMapMesherConfig(0).status().field(), "max_sigma_m");
  EXPECT_EQ(fusedMapMesherConfig(std::numeric_limits<double>::infinity()).status().field(),
            "max_sigma_m");
  // A wall at 2.02 m (off the voxel centres) seen by a rig whose single measurement there has
  // sigma_z = z^2 s_d / (f b) = 2.02^2 x 0.6 / (100 x 0.3) = 8.16 cm: one frame weighs
  // (1 / 8.16)^2 = 0.0150 of a 1 cm measurement, n frames n times that.
  mapping::VolumeConfig vc;
  vc.voxel_size_m = 0.05;
  vc.truncation_m = 0.15;
  mapping::TsdfVolume volume(vc);
  RigDepth d;
  d.depth_m = cv::Mat(100, 200, CV_32FC1, cv::Scalar(2.02f));
  d.intrinsics = cameraAtOrigin().intrinsics;
  d.focal_px = 100;
  d.baseline_m = 0.3;
  d.sigma_disparity_px = 0.6;
  // Shown only where the fused 1-sigma is at most 4.3 cm (weight 0.0541): 8.16 / sqrt(4) = 4.08
  // cm after 4 frames, 8.16 / sqrt(3) = 4.71 cm after 3.
  auto mesher = fusedMapMesherConfig(0.043);
  ASSERT_TRUE(mesher.isOk());
  for (int frame = 1; frame <= 4; ++frame) {
    ASSERT_TRUE(fuseRigDepth(volume, d, static_cast<mapping::ViewId>(frame), 10.0).isOk());
    const mapping::TriangleMesh mesh = mapping::extractMesh(volume, *mesher);
    EXPECT_EQ(mesh.empty(), frame < 4) << "frame " << frame;
    EXPECT_FALSE(mapping::extractMesh(volume).empty());  // any weight
  }
}

}  // namespace
}  // namespace adit::tracking
