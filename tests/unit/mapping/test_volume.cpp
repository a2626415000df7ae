// De-integration, view banks against a brute-force reference, moments, threading, validation.
#include <gtest/gtest.h>

#include <limits>
#include <map>
#include <set>

#include <tbb/global_control.h>

#include "adit/mapping/integrators.hpp"
#include "support/scenes.hpp"

namespace adit::mapping {
namespace {

using test::SphereShape;

VolumeConfig config5cm() {
  VolumeConfig cfg;
  cfg.voxel_size_m = 0.05;
  cfg.truncation_m = 0.15;
  return cfg;
}

std::vector<Eigen::Vector3f> sphereScan(const Eigen::Vector3d& origin, int n, unsigned seed) {
  const SphereShape sphere(Eigen::Vector3d(0, 0, 0), 1.0);
  return test::scanPoints(sphere, origin, -origin, 0.5, n, seed);
}

std::map<std::tuple<int, int, int>, VoxelState> dump(const TsdfVolume& v) {
  std::map<std::tuple<int, int, int>, VoxelState> out;
  v.forEachObservedVoxel([&](const VoxelIndex& i, const VoxelState& s) {
    out[{i.x(), i.y(), i.z()}] = s;
  });
  return out;
}

TEST(Deintegration, RestoresVoxelsItChanged) {
  TsdfVolume volume(config5cm());
  const Eigen::Vector3d o1(3, 0, 0.5), o2(0.5, 3, 0.2);
  PointIntegrationOptions a;
  a.view_id = 1;
  ASSERT_TRUE(
      integratePoints(volume, Eigen::Isometry3d::Identity(), o1, sphereScan(o1, 20000, 1), a)
          .isOk());
  const auto before = dump(volume);
  const std::size_t blocks_before = volume.blockCount();

  const auto scan2 = sphereScan(o2, 20000, 2);
  PointIntegrationOptions b;
  b.view_id = 2;
  auto added = integratePoints(volume, Eigen::Isometry3d::Identity(), o2, scan2, b);
  ASSERT_TRUE(added.isOk());
  const auto peak = dump(volume);
  ASSERT_NE(peak.size(), before.size());
  b.deintegrate = true;
  auto removed = integratePoints(volume, Eigen::Isometry3d::Identity(), o2, scan2, b);
  ASSERT_TRUE(removed.isOk());
  EXPECT_EQ(*removed, *added) << "de-integration reports the same blocks as changed";

  const auto after = dump(volume);
  ASSERT_EQ(after.size(), before.size());
  for (const auto& [key, s] : before) {
    const auto it = after.find(key);
    ASSERT_NE(it, after.end());
    // Float tolerance: removing weight w from W + w divides the rounding error of the sums
    // by the remaining W, so the error grows with the condition number (W + w) / W.
    const float condition = peak.at(key).weight / s.weight;
    const float eps = std::numeric_limits<float>::epsilon();
    EXPECT_NEAR(it->second.distance_m, s.distance_m, 1e-6f + 8 * eps * 0.15f * condition);
    EXPECT_NEAR(it->second.weight, s.weight, 8 * eps * peak.at(key).weight);
  }
  EXPECT_EQ(volume.blockCount(), blocks_before) << "blocks only view 2 created are gone again";
  for (const auto& [key, s] : before) {
    const auto views =
        volume.viewsAt(VoxelIndex(std::get<0>(key), std::get<1>(key), std::get<2>(key)));
    for (ViewId v : views) EXPECT_EQ(v, 1u);
  }
}

TEST(Deintegration, DepthImageRestores) {
  TsdfVolume volume(config5cm());
  PinholeIntrinsics K{160, 120, 130, 130, 79.5, 59.5};
  const SphereShape sphere(Eigen::Vector3d(0, 0, 0), 1.0);
  const auto T1 = test::lookAt({3, 0, 0.5}, {0, 0, 0});
  const auto T2 = test::lookAt({0, 3, 1.0}, {0, 0, 0});
  const auto d1 = test::renderDepth(sphere, K, T1), d2 = test::renderDepth(sphere, K, T2);
  DepthImageView i1{d1.data(), nullptr, 1000, K.width_px, K.height_px};
  DepthImageView i2{d2.data(), nullptr, 1000, K.width_px, K.height_px};
  DepthIntegrationOptions opt;
  opt.view_id = 1;
  ASSERT_TRUE(integrateDepth(volume, i1, K, T1, opt).isOk());
  const auto before = dump(volume);
  opt.view_id = 2;
  ASSERT_TRUE(integrateDepth(volume, i2, K, T2, opt).isOk());
  opt.deintegrate = true;
  ASSERT_TRUE(integrateDepth(volume, i2, K, T2, opt).isOk());
  const auto after = dump(volume);
  ASSERT_EQ(after.size(), before.size());
  for (const auto& [key, s] : before) {
    const auto it = after.find(key);
    ASSERT_NE(it, after.end());
    EXPECT_NEAR(it->second.distance_m, s.distance_m, 1e-5f);
    EXPECT_NEAR(it->second.weight, s.weight, 1e-4f);
  }
}

// The reference: integrate every view alone into its own volume; a voxel of the fused volume
// must list exactly the views whose own volume observed it.
TEST(ViewBank, MatchesBruteForceReference) {
  const VolumeConfig cfg = config5cm();
  TsdfVolume fused(cfg);
  std::map<std::tuple<int, int, int>, std::set<ViewId>> expected;
  for (ViewId view = 1; view <= 10; ++view) {
    const double a = 2 * M_PI * view / 10.0;
    const Eigen::Vector3d origin(3 * std::cos(a), 3 * std::sin(a), 0.3 * std::sin(3 * a));
    const auto scan = sphereScan(origin, 8000, view);
    PointIntegrationOptions opt;
    opt.view_id = view;
    ASSERT_TRUE(integratePoints(fused, Eigen::Isometry3d::Identity(), origin, scan, opt).isOk());
    TsdfVolume alone(cfg);
    ASSERT_TRUE(integratePoints(alone, Eigen::Isometry3d::Identity(), origin, scan, opt).isOk());
    alone.forEachObservedVoxel([&](const VoxelIndex& i, const VoxelState&) {
      expected[{i.x(), i.y(), i.z()}].insert(view);
    });
  }
  std::size_t checked = 0;
  fused.forEachObservedVoxel([&](const VoxelIndex& i, const VoxelState&) {
    const auto views = fused.viewsAt(i);
    const auto& want = expected[{i.x(), i.y(), i.z()}];
    ASSERT_EQ(std::set<ViewId>(views.begin(), views.end()), want) << i.transpose();
    ++checked;
  });
  EXPECT_EQ(checked, expected.size());
  EXPECT_GT(checked, 1000u);
}

TEST(ViewBank, EvictsLeastReferencedViewWhenPaletteIsFull) {
  TsdfVolume volume(config5cm());
  // 17 views of the same small patch: the 17th evicts one of the first 16.
  const Eigen::Vector3d origin(0, 0, 2);
  const SphereShape sphere(Eigen::Vector3d(0, 0, 0), 1.0);
  for (ViewId view = 1; view <= 17; ++view) {
    // View 5 sees only a few points, so it explains the fewest voxels and is evicted.
    const int n = view == 5 ? 3 : 4000;
    const auto scan = test::scanPoints(sphere, origin, -origin, 0.08, n, view);
    PointIntegrationOptions opt;
    opt.view_id = view;
    ASSERT_TRUE(integratePoints(volume, Eigen::Isometry3d::Identity(), origin, scan, opt).isOk());
  }
  const auto views = volume.viewsAtPoint(Eigen::Vector3d(0, 0, 1.0));
  EXPECT_EQ(views.size(), static_cast<std::size_t>(TsdfVolume::kViewSlots));
  EXPECT_TRUE(std::find(views.begin(), views.end(), 17u) != views.end());
  EXPECT_TRUE(std::find(views.begin(), views.end(), 5u) == views.end());
}

TEST(Moments, PlaneFromSurfacePoints) {
  TsdfVolume volume(config5cm());
  const Eigen::Vector3d n = Eigen::Vector3d(0.3, -0.2, 1).normalized();
  const test::PlaneShape plane(n, 0.01);
  const Eigen::Vector3d origin = 2.0 * n + Eigen::Vector3d(0.1, 0.2, 0);
  const auto scan = test::scanPoints(plane, origin, -n, 0.3, 50000, 3);
  PointIntegrationOptions opt;
  opt.view_id = 1;
  ASSERT_TRUE(integratePoints(volume, Eigen::Isometry3d::Identity(), origin, scan, opt).isOk());
  const Eigen::Vector3d on_plane = n * 0.01;
  const auto p = volume.planeAt(volume.voxelIndexOf(on_plane));
  ASSERT_TRUE(p.has_value());
  EXPECT_GT(std::abs(p->normal_W.dot(n)), 0.999);
  EXPECT_NEAR(n.dot(p->centroid_W) - 0.01, 0.0, 1e-5);
  EXPECT_GT(p->planarity, 0.9);
  EXPECT_GT(p->weight, 3);
}

// Storage is sparse per leaf: weights and view masks cost their bytes per observed voxel (plus
// at most 23 voxels of allocation slack per leaf), however full the leaves are, and
// de-integration gives the storage back. Dense per-leaf arrays would cost 512 voxels' worth
// per leaf.
TEST(Memory, SideStorageScalesWithObservedVoxels) {
  TsdfVolume volume(config5cm());
  auto check = [&](const char* when) {
    const MemoryUsage m = volume.memoryUsage();
    const std::size_t observed = volume.observedVoxelCount(), leaves = volume.blockCount();
    const std::size_t slack = 23 * leaves;
    EXPECT_GE(m.weight_bytes, 4 * observed) << when;
    EXPECT_LE(m.weight_bytes, 4 * (observed + slack)) << when;
    EXPECT_LE(m.view_bank_bytes, 2 * (observed + slack) + leaves * (4 + 2) * TsdfVolume::kViewSlots)
        << when;
    EXPECT_LT(observed, leaves * TsdfVolume::kLeafVoxels / 2) << when << ": leaves not sparse";
    return m;
  };
  const Eigen::Vector3d o1(3, 0, 0.5), o2(0.5, 3, 0.2);
  PointIntegrationOptions a;
  a.view_id = 1;
  ASSERT_TRUE(
      integratePoints(volume, Eigen::Isometry3d::Identity(), o1, sphereScan(o1, 20000, 1), a)
          .isOk());
  const MemoryUsage first = check("after view 1");
  const auto scan2 = sphereScan(o2, 20000, 2);
  PointIntegrationOptions b;
  b.view_id = 2;
  ASSERT_TRUE(integratePoints(volume, Eigen::Isometry3d::Identity(), o2, scan2, b).isOk());
  const MemoryUsage both = check("after view 2");
  EXPECT_GT(both.weight_bytes, first.weight_bytes);
  b.deintegrate = true;
  ASSERT_TRUE(integratePoints(volume, Eigen::Isometry3d::Identity(), o2, scan2, b).isOk());
  const MemoryUsage back = check("after removing view 2");
  EXPECT_LT(back.weight_bytes, both.weight_bytes);
}

// Run under ThreadSanitizer by .ci/tsan: a large scan and a depth image so that TBB spreads
// the per-leaf phase over both cores; results must equal a single-threaded run bit for bit.
TEST(Threading, ParallelIntegrationIsDeterministicAndRaceFree) {
#if defined(ADIT_TSAN)
  // Under ThreadSanitizer the integrators run on std::threads (mapping/src/parallel.hpp); TBB
  // itself, which OpenVDB uses to build and free trees, is held to one thread because Debian's
  // libtbb is not instrumented and its hand-over of work would be reported as races.
  tbb::global_control one_tbb_thread(tbb::global_control::max_allowed_parallelism, 1);
#endif
  const VolumeConfig cfg = config5cm();
  const Eigen::Vector3d o(2.5, 0.5, 0.3);
  const auto scan = sphereScan(o, 60000, 11);
  PinholeIntrinsics K{160, 120, 130, 130, 79.5, 59.5};
  const SphereShape sphere(Eigen::Vector3d(0, 0, 0), 1.0);
  const auto T = test::lookAt({0, 3, 1.0}, {0, 0, 0});
  const auto depth = test::renderDepth(sphere, K, T);
  DepthImageView img{depth.data(), nullptr, 1000, K.width_px, K.height_px};
  auto fuse = [&](TsdfVolume& v) {
    PointIntegrationOptions po;
    po.view_id = 1;
    ASSERT_TRUE(integratePoints(v, Eigen::Isometry3d::Identity(), o, scan, po).isOk());
    DepthIntegrationOptions dopt;
    dopt.view_id = 2;
    ASSERT_TRUE(integrateDepth(v, img, K, T, dopt).isOk());
  };
  TsdfVolume a(cfg), b(cfg);
  fuse(a);
  fuse(b);
  const auto da = dump(a), db = dump(b);
  ASSERT_EQ(da.size(), db.size());
  for (const auto& [k, s] : da) {
    EXPECT_EQ(db.at(k).distance_m, s.distance_m);
    EXPECT_EQ(db.at(k).weight, s.weight);
  }
}

TEST(Validation, BadInputNamesTheField) {
  TsdfVolume volume(config5cm());
  std::vector<Eigen::Vector3f> pts = {{1, 0, 0}};
  Eigen::Isometry3d bad = Eigen::Isometry3d::Identity();
  bad.linear()(0, 0) = 2.0;
  auto r = integratePoints(volume, bad, Eigen::Vector3d::Zero(), pts, {});
  ASSERT_FALSE(r.isOk());
  EXPECT_EQ(r.status().field(), "T_W_S");
  Eigen::Isometry3d nan = Eigen::Isometry3d::Identity();
  nan.translation().x() = std::nan("");
  EXPECT_EQ(integratePoints(volume, nan, Eigen::Vector3d::Zero(), pts, {}).status().field(),
            "T_W_S");
  std::vector<float> sig = {0.1f, 0.2f};
  PointIntegrationOptions opt;
  opt.sigma_m = sig;
  EXPECT_EQ(
      integratePoints(volume, Eigen::Isometry3d::Identity(), Eigen::Vector3d::Zero(), pts, opt)
          .status()
          .field(),
      "sigma_m");
  PinholeIntrinsics K{4, 4, 2, 2, 1.5, 1.5};
  std::vector<float> d(9, 1.0f);
  DepthImageView img{d.data(), nullptr, 1000, 3, 3};
  EXPECT_EQ(integrateDepth(volume, img, K, Eigen::Isometry3d::Identity(), {}).status().field(),
            "depth.width_px");
  VolumeConfig cfg;
  cfg.truncation_m = 0.01;
  EXPECT_EQ(TsdfVolume::create(cfg).status().field(), "truncation_m");
  cfg = VolumeConfig{};
  cfg.voxel_size_m = -1;
  EXPECT_EQ(TsdfVolume::create(cfg).status().field(), "voxel_size_m");
  EXPECT_EQ(volume.observedVoxelCount(), 0u) << "rejected input changed nothing";
}

TEST(Integrators, NonFinitePointsAreSkipped) {
  TsdfVolume volume(config5cm());
  std::vector<Eigen::Vector3f> pts = {{2, 0, 0}, {NAN, 0, 0}, {0, INFINITY, 0}, {0.001f, 0, 0}};
  auto r = integratePoints(volume, Eigen::Isometry3d::Identity(), Eigen::Vector3d::Zero(), pts, {});
  ASSERT_TRUE(r.isOk());
  EXPECT_GT(volume.observedVoxelCount(), 0u);
  EXPECT_TRUE(volume.voxel(volume.voxelIndexOf({2, 0, 0})).has_value());
}

}  // namespace
}  // namespace adit::mapping
