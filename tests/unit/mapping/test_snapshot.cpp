// Snapshot round trip (bit-exact), the keyframe store, vdb_print compatibility, corrupt files.
#include <gtest/gtest.h>

#include <cstdio>
#include <filesystem>
#include <fstream>

#include "adit/mapping/integrators.hpp"
#include "adit/mapping/snapshot.hpp"
#include "adit/mapping/view_bank.hpp"
#include "support/scenes.hpp"

namespace adit::mapping {
namespace {

namespace fs = std::filesystem;

fs::path tempDir(const char* name) {
  const fs::path dir = fs::temp_directory_path() /
                       (std::string("adit_test_") + name + "_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  return dir;
}

TsdfVolume fusedSphere() {
  VolumeConfig cfg;
  cfg.voxel_size_m = 0.05;
  cfg.truncation_m = 0.15;
  TsdfVolume volume(cfg);
  const test::SphereShape sphere(Eigen::Vector3d(0.1, 0, 0), 1.0);
  for (ViewId v = 1; v <= 20; ++v) {  // more than 16 views: palettes evict too
    const double a = v * 0.7;
    const Eigen::Vector3d o(3 * std::cos(a), 3 * std::sin(a), 0.5);
    PointIntegrationOptions opt;
    opt.view_id = v;
    const auto pts = test::scanPoints(sphere, o, -o, 0.4, 5000, v);
    EXPECT_TRUE(integratePoints(volume, Eigen::Isometry3d::Identity(), o, pts, opt).isOk());
  }
  return volume;
}

Keyframe keyframe(ViewId id) {
  Keyframe kf;
  kf.id = id;
  kf.run = "r1";
  kf.sensor = "rig_left";
  kf.T_W_S =
      Eigen::Translation3d(id * 0.5, 0, 0) * Eigen::AngleAxisd(0.1 * id, Eigen::Vector3d::UnitZ());
  kf.covariance = Matrix6d::Identity() * 1e-4 * id;
  kf.stamp_ns = 1000000000LL * id;
  kf.payload = std::make_shared<const std::vector<std::uint8_t>>(
      std::vector<std::uint8_t>{1, 2, 3, static_cast<std::uint8_t>(id)});
  return kf;
}

TEST(Snapshot, RoundTripIsBitExact) {
  const TsdfVolume volume = fusedSphere();
  KeyframeStore store;
  for (ViewId v = 1; v <= 20; ++v) ASSERT_TRUE(store.add(keyframe(v)).isOk());
  const fs::path dir = tempDir("snapshot");
  const std::string path = (dir / "map.vdb").string();
  ASSERT_TRUE(writeSnapshot(volume, &store, path, {{"name", "m1"}}).isOk());
  ASSERT_TRUE(fs::exists(keyframesPathFor(path)));

  auto snap = readSnapshot(path);
  ASSERT_TRUE(snap.isOk()) << snap.status().toString();
  const TsdfVolume& back = *snap->volume;
  EXPECT_EQ(back.config().voxel_size_m, volume.config().voxel_size_m);
  EXPECT_EQ(back.config().truncation_m, volume.config().truncation_m);
  EXPECT_EQ(snap->metadata.at("name"), "m1");
  ASSERT_EQ(back.observedVoxelCount(), volume.observedVoxelCount());
  ASSERT_EQ(back.blocks(), volume.blocks());
  std::size_t planes = 0;
  volume.forEachObservedVoxel([&](const VoxelIndex& i, const VoxelState& s) {
    const auto b = back.voxel(i);
    ASSERT_TRUE(b.has_value());
    EXPECT_EQ(std::memcmp(&b->distance_m, &s.distance_m, sizeof(float)), 0);
    EXPECT_EQ(std::memcmp(&b->weight, &s.weight, sizeof(float)), 0);
    EXPECT_EQ(back.viewsAt(i), volume.viewsAt(i));
    const auto pa = volume.planeAt(i), pb = back.planeAt(i);
    ASSERT_EQ(pa.has_value(), pb.has_value());
    if (pa) {
      EXPECT_EQ(pa->centroid_W, pb->centroid_W);
      EXPECT_EQ(pa->weight, pb->weight);
      ++planes;
    }
  });
  EXPECT_GT(planes, 100u);
  ASSERT_EQ(snap->keyframes.size(), 20u);
  for (ViewId v = 1; v <= 20; ++v) {
    const auto a = store.get(v), b = snap->keyframes.get(v);
    ASSERT_TRUE(b.has_value());
    EXPECT_EQ(a->T_W_S.matrix(), b->T_W_S.matrix());
    EXPECT_EQ(a->covariance, b->covariance);
    EXPECT_EQ(a->stamp_ns, b->stamp_ns);
    EXPECT_EQ(*a->payload, *b->payload);
    EXPECT_EQ(a->run, b->run);
  }
  // Written again from the loaded copy, the file is byte-identical.
  const std::string again = (dir / "again.vdb").string();
  ASSERT_TRUE(writeSnapshot(back, &snap->keyframes, again, snap->metadata).isOk());
  auto slurp = [](const std::string& p) {
    std::ifstream in(p, std::ios::binary);
    return std::string(std::istreambuf_iterator<char>(in), {});
  };
  EXPECT_EQ(slurp(keyframesPathFor(path)), slurp(keyframesPathFor(again)));
  fs::remove_all(dir);
}

TEST(Snapshot, VdbPrintListsTheGrids) {
  if (std::system("command -v vdb_print > /dev/null 2>&1") != 0)
    GTEST_SKIP() << "vdb_print not installed";
  const TsdfVolume volume = fusedSphere();
  const fs::path dir = tempDir("vdbprint");
  const std::string path = (dir / "map.vdb").string();
  ASSERT_TRUE(writeSnapshot(volume, nullptr, path).isOk());
  const std::string out = (dir / "list.txt").string();
  ASSERT_EQ(std::system(("vdb_print -l '" + path + "' > '" + out + "' 2>&1").c_str()), 0);
  std::ifstream in(out);
  const std::string listing((std::istreambuf_iterator<char>(in)), {});
  for (const char* grid :
       {"distance", "weight", "view_mask", "view_palette", "moment_weight", "moment_sum"})
    EXPECT_NE(listing.find(grid), std::string::npos) << grid << " missing in:\n" << listing;
  fs::remove_all(dir);
}

TEST(Snapshot, BadFilesGiveClearErrors) {
  const fs::path dir = tempDir("badsnap");
  auto missing = readSnapshot((dir / "nope.vdb").string());
  EXPECT_EQ(missing.status().code(), StatusCode::kNotFound);
  const std::string junk = (dir / "junk.vdb").string();
  std::ofstream(junk) << "this is not a vdb file";
  EXPECT_EQ(readSnapshot(junk).status().code(), StatusCode::kDataLoss);

  const TsdfVolume volume = fusedSphere();
  KeyframeStore store;
  ASSERT_TRUE(store.add(keyframe(1)).isOk());
  const std::string path = (dir / "map.vdb").string();
  ASSERT_TRUE(writeSnapshot(volume, &store, path).isOk());
  // Truncate the keyframe file: reading the snapshot reports data loss naming that file.
  const std::string kf = keyframesPathFor(path);
  fs::resize_file(kf, fs::file_size(kf) - 3);
  auto r = readSnapshot(path);
  EXPECT_EQ(r.status().code(), StatusCode::kDataLoss);
  EXPECT_EQ(r.status().field(), kf);
  fs::remove_all(dir);
}

TEST(KeyframeStore, ValidatesAndRejectsDuplicates) {
  KeyframeStore store;
  EXPECT_TRUE(store.add(keyframe(3)).isOk());
  EXPECT_EQ(store.add(keyframe(3)).code(), StatusCode::kAlreadyExists);
  Keyframe bad = keyframe(4);
  bad.T_W_S.linear()(0, 1) = 0.5;
  EXPECT_EQ(store.add(bad).field(), "T_W_S");
  bad = keyframe(5);
  bad.covariance(0, 1) = 1;
  EXPECT_EQ(store.add(bad).field(), "covariance");
  bad = keyframe(0);
  EXPECT_EQ(store.add(bad).field(), "id");
  EXPECT_EQ(store.size(), 1u);
  EXPECT_EQ(store.updatePose(9, Eigen::Isometry3d::Identity(), Matrix6d::Zero()).code(),
            StatusCode::kNotFound);
}

TEST(ViewQueries, VisibleViewsAndClosestPose) {
  VolumeConfig cfg;
  cfg.voxel_size_m = 0.05;
  cfg.truncation_m = 0.15;
  TsdfVolume volume(cfg);
  KeyframeStore store;
  const test::SphereShape sphere(Eigen::Vector3d(0, 0, 0), 1.0);
  PinholeIntrinsics K{160, 120, 130, 130, 79.5, 59.5};
  // Views 1..4 look from +x, +y, -x, -y.
  std::vector<Eigen::Isometry3d> poses;
  for (ViewId v = 1; v <= 4; ++v) {
    const double a = (v - 1) * M_PI / 2;
    const auto T = test::lookAt({3 * std::cos(a), 3 * std::sin(a), 0.2}, {0, 0, 0});
    poses.push_back(T);
    const auto depth = test::renderDepth(sphere, K, T);
    DepthImageView img{depth.data(), nullptr, 1000, K.width_px, K.height_px};
    DepthIntegrationOptions opt;
    opt.view_id = v;
    ASSERT_TRUE(integrateDepth(volume, img, K, T, opt).isOk());
    Keyframe kf;
    kf.id = v;
    kf.T_W_S = T;
    ASSERT_TRUE(store.add(kf).isOk());
  }
  // A camera near view 1 sees mostly what view 1 saw; view 3 (opposite side) saw only the
  // silhouette band that the camera sees at grazing angles, the rest of its surface is hidden.
  VisibleViewsQuery q;
  q.T_W_C = test::lookAt({3.2, 0.3, 0.3}, {0, 0, 0});
  q.intrinsics = K;
  auto votesOf = [](const std::vector<ViewVotes>& votes, ViewId id) {
    for (const auto& v : votes)
      if (v.view == id) return v.voxels;
    return std::size_t{0};
  };
  auto votes = visibleViews(volume, q);
  ASSERT_TRUE(votes.isOk()) << votes.status().toString();
  ASSERT_FALSE(votes->empty());
  EXPECT_EQ(votes->front().view, 1u);
  EXPECT_LT(votesOf(*votes, 3), votesOf(*votes, 1) / 5);
  std::vector<ViewId> ids;
  for (const auto& v : *votes) ids.push_back(v.view);
  EXPECT_EQ(closestView(store, ids, q.T_W_C), std::optional<ViewId>(1));
  // Without occlusion the far side's voxels count too.
  q.occlusion = false;
  auto all = visibleViews(volume, q);
  ASSERT_TRUE(all.isOk());
  EXPECT_GT(votesOf(*all, 3), 3 * votesOf(*votes, 3) + 10);
  q.max_range_m = -1;
  EXPECT_EQ(visibleViews(volume, q).status().field(), "max_range_m");
  // poseDistance: pure translation and pure rotation.
  const Eigen::Isometry3d I = Eigen::Isometry3d::Identity();
  Eigen::Isometry3d R = I;
  R.linear() = Eigen::AngleAxisd(M_PI / 2, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  EXPECT_NEAR(poseDistance(I, Eigen::Isometry3d(Eigen::Translation3d(1, 2, 2))), 3.0, 1e-12);
  EXPECT_NEAR(poseDistance(I, R, 0.5), 0.5 * M_PI / 2, 1e-12);
}

}  // namespace
}  // namespace adit::mapping
