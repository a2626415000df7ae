// Integrator accuracy on analytic scenes (plane, sphere, cylinder on a ground plane), rendered
// noise-free as depth images and as point scans, over several voxel sizes and truncations;
// de-integration; view-bank contents against a brute-force reference; moments.
#include <gtest/gtest.h>

#include <cmath>
#include <map>
#include <set>

#include "adit/mapping/integrators.hpp"
#include "support/scenes.hpp"

namespace adit::mapping {
namespace {

using test::CylinderOnGroundShape;
using test::PlaneShape;
using test::Shape;
using test::SphereShape;

PinholeIntrinsics smallCamera() { return test::centredCamera(320, 240, 260); }

struct Crossings {
  double rms_vox = 0, max_vox = 0;
  std::size_t count = 0;
};

// Zero crossings of the TSDF along voxel edges (what marching cubes places its vertices on),
// scored against the true surface. Only edges whose both ends have weight >= min_weight.
Crossings scoreZeroCrossings(const TsdfVolume& volume, const Shape& shape, float min_weight) {
  Crossings c;
  double sum_sq = 0;
  const double vs = volume.voxelSize();
  volume.forEachObservedVoxel([&](const VoxelIndex& ijk, const VoxelState& s0) {
    if (s0.weight < min_weight) return;
    for (int a = 0; a < 3; ++a) {
      VoxelIndex n = ijk;
      n[a] += 1;
      const auto s1 = volume.voxel(n);
      if (!s1 || s1->weight < min_weight) continue;
      if ((s0.distance_m < 0) == (s1->distance_m < 0)) continue;
      const double t = s0.distance_m / (s0.distance_m - s1->distance_m);
      Eigen::Vector3d p = volume.voxelCenter(ijk);
      p[a] += t * vs;
      const double e = std::abs(shape.sdf(p)) / vs;
      sum_sq += e * e;
      c.max_vox = std::max(c.max_vox, e);
      ++c.count;
    }
  });
  if (c.count) c.rms_vox = std::sqrt(sum_sq / static_cast<double>(c.count));
  return c;
}

struct SceneCase {
  const char* name;
  double voxel_m;
  double trunc_voxels;
};

class AnalyticScenes : public ::testing::TestWithParam<SceneCase> {};

// The three scenes, sized with `scale` so that voxel counts stay similar across voxel sizes.
struct AnalyticShapes {
  explicit AnalyticShapes(double scale)
      : plane(Eigen::Vector3d(0.2, 0.1, 1.0), 0.03 * scale),
        sphere(Eigen::Vector3d(0.01, -0.02, 0.03) * scale, 0.8 * scale),
        cylinder(0.02 * scale, 0.01 * scale, 0.5 * scale, 1.2 * scale) {}
  std::vector<std::pair<const char*, const Shape*>> all() const {
    return {{"plane", &plane}, {"sphere", &sphere}, {"cylinder", &cylinder}};
  }
  PlaneShape plane;
  SphereShape sphere;
  CylinderOnGroundShape cylinder;
};

std::vector<Eigen::Isometry3d> viewsAround(const Eigen::Vector3d& target, double radius,
                                           double height, int n) {
  std::vector<Eigen::Isometry3d> poses;
  for (int i = 0; i < n; ++i) {
    const double a = 2 * M_PI * i / n;
    const Eigen::Vector3d eye =
        target + Eigen::Vector3d(radius * std::cos(a), radius * std::sin(a), height);
    poses.push_back(test::lookAt(eye, target));
  }
  return poses;
}

// Cubes the mesher would emit: both ends observed with at least this weight (one full
// measurement counts 1; a point ray counts less the farther it passes from the voxel centre).
constexpr float kMinWeight = 2.0f;

// The criterion: RMS <= 0.1 voxel and maximum <= 0.5 voxel at the zero crossings.
void expectAccurate(const TsdfVolume& v, const Shape& shape, const char* what) {
  const Crossings c = scoreZeroCrossings(v, shape, kMinWeight);
  SCOPED_TRACE(what);
  ASSERT_GT(c.count, 100u);
  EXPECT_LE(c.rms_vox, 0.1) << "count " << c.count << " max " << c.max_vox;
  EXPECT_LE(c.max_vox, 0.5) << "count " << c.count << " rms " << c.rms_vox;
}

TEST_P(AnalyticScenes, DepthImagesAreAccurate) {
  const SceneCase p = GetParam();
  VolumeConfig cfg;
  cfg.voxel_size_m = p.voxel_m;
  cfg.truncation_m = p.voxel_m * p.trunc_voxels;
  const PinholeIntrinsics K = smallCamera();
  const double scale = p.voxel_m / 0.05;  // scene size grows with the voxel so counts stay similar

  const AnalyticShapes scene(scale);
  for (const auto& [name, shape] : scene.all()) {
    TsdfVolume volume(cfg);
    ViewId view = 1;
    for (const auto& T_W_C :
         viewsAround(Eigen::Vector3d(0, 0, 0.3 * scale), 2.5 * scale, 1.5 * scale, 6)) {
      const std::vector<float> depth = test::renderDepth(*shape, K, T_W_C);
      DepthImageView img;
      img.depth_m = depth.data();
      img.width_px = K.width_px;
      img.height_px = K.height_px;
      DepthIntegrationOptions opt;
      opt.view_id = view++;
      opt.max_depth_m = 10 * scale;
      auto changed = integrateDepth(volume, img, K, T_W_C, opt);
      ASSERT_TRUE(changed.isOk()) << changed.status().toString();
      EXPECT_FALSE(changed->empty());
    }
    expectAccurate(volume, *shape, name);
  }
}

TEST_P(AnalyticScenes, PointScansAreAccurate) {
  const SceneCase p = GetParam();
  VolumeConfig cfg;
  cfg.voxel_size_m = p.voxel_m;
  cfg.truncation_m = p.voxel_m * p.trunc_voxels;
  const double scale = p.voxel_m / 0.05;
  const AnalyticShapes scene(scale);
  for (const auto& [name, shape] : scene.all()) {
    TsdfVolume volume(cfg);
    ViewId view = 1;
    unsigned seed = 7;
    const Eigen::Vector3d target(0, 0, 0.3 * scale);
    for (const auto& T : viewsAround(target, 2.5 * scale, 1.5 * scale, 6)) {
      const Eigen::Vector3d origin = T.translation();
      const auto points =
          test::scanPoints(*shape, origin, target - origin, 0.6, 300000, seed++, 6 * scale);
      PointIntegrationOptions opt;
      opt.view_id = view++;
      auto changed = integratePoints(volume, Eigen::Isometry3d::Identity(), origin, points, opt);
      ASSERT_TRUE(changed.isOk()) << changed.status().toString();
    }
    expectAccurate(volume, *shape, name);
  }
}

INSTANTIATE_TEST_SUITE_P(VoxelSizes, AnalyticScenes,
                         ::testing::Values(SceneCase{"1cm_t3", 0.01, 3},
                                           SceneCase{"5cm_t3", 0.05, 3},
                                           SceneCase{"10cm_t3", 0.10, 3},
                                           SceneCase{"5cm_t4", 0.05, 4}),
                         [](const auto& info) { return std::string(info.param.name); });

}  // namespace
}  // namespace adit::mapping
