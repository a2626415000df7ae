// Real data against a number nobody here chose: the five Redwood frames fused with Open3D's
// own test parameters (tests/pipelines/integration/UniformTSDFVolume.cpp, "RealData": volume
// 4 m, 100 voxels, sdf_trunc 0.04 m, depth scale 1000, cut-off 4 m, extrinsic = inverse of the
// odometry.log matrices), once by Open3D 0.16 in this process and once by adit.
//
// Open3D must reproduce its published mesh (3,198 vertices, 4,402 triangles), so the inputs
// are known to be the ones Open3D's test used; adit's mesh must then lie on the same surface
// (symmetric mean surface distance <= 0.25 voxel) with a vertex count within 10 %.
//
// Grids. Open3D's voxel (i, j, k) is centred at origin + (i + 0.5, j + 0.5, k + 0.5) * 4 cm and
// its volume covers [origin, origin + 4 m)^3 only; adit's voxel (i, j, k) is centred at
// (i, j, k) * 4 cm and the volume is unbounded. adit's mesh is therefore cropped to the box
// spanned by Open3D's voxel centres (where Open3D can place a vertex at all). With Open3D's
// published origin 0 the two grids are offset by half a voxel, and with a truncation of one
// voxel that offset decides which voxels of a surface seen at a grazing angle (the floor) fall
// inside the thin band: each library meshes different patches of the floor, so the *mean*
// distance between the meshes is dominated by those patches (about 40 mm) while the median
// stays below 0.25 voxel. The mean is therefore required against Open3D run with its origin at
// -voxel/2, where its voxel centres are adit's and both sample the field at the same points;
// against the published grid the median is required.
//
// adit runs with space carving: Open3D updates every voxel in front of the surface (its tsdf
// clamped to +1), which is what gives marching cubes the outside corners of a one-voxel band.
#include <gtest/gtest.h>

#include <algorithm>
#include <filesystem>

#include "adit/mapping/compare.hpp"
#include "adit/mapping/integrators.hpp"
#include "adit/mapping/mesher.hpp"
#include "adit/mapping/tsdf_volume.hpp"
#include "adit/tracking/sources/rgbd_sequence.hpp"
#include "support/open3d_peer.hpp"

namespace adit::mapping {
namespace {

// Open3D's published results for this input (shared/data/README.md).
constexpr std::size_t kOpen3dVertices = 3198;
constexpr std::size_t kOpen3dTriangles = 4402;
constexpr double kVoxelM = 4.0 / 100.0;
constexpr double kTruncationM = 0.04;
constexpr double kMaxDepthM = 4.0;
// Tolerances of the comparison (named so a change is visible in review).
constexpr double kMaxMeanDistanceVoxels = 0.25;
constexpr double kMaxVertexCountRatioError = 0.10;

std::filesystem::path redwoodDir() {
  return std::filesystem::path(ADIT_SHARED_DATA_DIR) / "rgbd_redwood";
}

class RedwoodOpen3dTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    test::setOpen3dThreads(2);
    auto published = test::runOpen3dUniformRealData(redwoodDir());
    ASSERT_TRUE(published.isOk()) << published.status().toString();
    open3d_ = new test::Open3dUniformResult(std::move(*published));
    test::Open3dUniformSettings aligned;
    aligned.origin_W = Eigen::Vector3d::Constant(-kVoxelM / 2);
    auto run = test::runOpen3dUniformRealData(redwoodDir(), aligned);
    ASSERT_TRUE(run.isOk()) << run.status().toString();
    open3d_aligned_ = new test::Open3dUniformResult(std::move(*run));
    auto seq = tracking::loadRgbdSequence(redwoodDir());
    ASSERT_TRUE(seq.isOk()) << seq.status().toString();
    sequence_ = new tracking::RgbdSequence(std::move(*seq));
  }
  static void TearDownTestSuite() {
    delete open3d_;
    delete open3d_aligned_;
    delete sequence_;
    open3d_ = open3d_aligned_ = nullptr;
    sequence_ = nullptr;
  }
  void SetUp() override {
    ASSERT_NE(open3d_, nullptr);
    ASSERT_NE(open3d_aligned_, nullptr);
    ASSERT_NE(sequence_, nullptr);
  }

  static test::Open3dUniformResult* open3d_;          // origin 0, as published
  static test::Open3dUniformResult* open3d_aligned_;  // origin -voxel/2: adit's voxel centres
  static tracking::RgbdSequence* sequence_;
};

test::Open3dUniformResult* RedwoodOpen3dTest::open3d_ = nullptr;
test::Open3dUniformResult* RedwoodOpen3dTest::open3d_aligned_ = nullptr;
tracking::RgbdSequence* RedwoodOpen3dTest::sequence_ = nullptr;

TEST_F(RedwoodOpen3dTest, LoaderReadsWhatOpen3dReads) {
  const auto& seq = *sequence_;
  ASSERT_EQ(seq.frames.size(), 5u);
  EXPECT_EQ(seq.intrinsics.width_px, 640);
  EXPECT_EQ(seq.intrinsics.height_px, 480);
  EXPECT_DOUBLE_EQ(seq.intrinsics.fx_px, 525.0);
  EXPECT_DOUBLE_EQ(seq.intrinsics.fy_px, 525.0);
  EXPECT_DOUBLE_EQ(seq.intrinsics.cx_px, 319.5);
  EXPECT_DOUBLE_EQ(seq.intrinsics.cy_px, 239.5);
  // Frame 0's pose is the first odometry.log matrix, used as T_W_C (camera at (2, 2, -0.3)).
  EXPECT_TRUE(seq.frames[0].T_W_C.translation().isApprox(Eigen::Vector3d(2, 2, -0.3)));
  EXPECT_TRUE(seq.frames[0].T_W_C.linear().isIdentity(1e-12));
  EXPECT_EQ(seq.frames[4].depth_path.filename(), "00004.png");
  // The depth pixels are the ones Open3D decodes.
  ASSERT_EQ(open3d_->frame0_depth_raw.size(), seq.frames[0].depth_raw.size());
  EXPECT_TRUE(open3d_->frame0_depth_raw == seq.frames[0].depth_raw);
  const auto valid = std::count_if(seq.frames[0].depth_raw.begin(), seq.frames[0].depth_raw.end(),
                                   [](std::uint16_t d) { return d > 0; });
  EXPECT_GT(valid, 640 * 480 / 2);
}

TEST_F(RedwoodOpen3dTest, Open3dReproducesItsPublishedMesh) {
  EXPECT_EQ(open3d_->mesh.vertexCount(), kOpen3dVertices);
  EXPECT_EQ(open3d_->mesh.triangleCount(), kOpen3dTriangles);
  EXPECT_DOUBLE_EQ(open3d_->voxel_size_m, kVoxelM);
}

// adit's mesh of the five frames with Open3D's parameters.
TriangleMesh aditRedwoodMesh(const tracking::RgbdSequence& seq) {
  VolumeConfig config;
  config.voxel_size_m = kVoxelM;
  config.truncation_m = kTruncationM;
  config.track_moments = false;
  TsdfVolume volume(config);
  DepthIntegrationOptions options;
  options.max_depth_m = kMaxDepthM;
  options.weights.drop_off = false;  // Open3D weighs every observation 1
  options.space_carving = true;      // Open3D updates all voxels in front (see the top)
  for (std::size_t k = 0; k < seq.frames.size(); ++k) {
    options.view_id = static_cast<ViewId>(k + 1);
    const auto changed =
        integrateDepth(volume, seq.depthView(k), seq.intrinsics, seq.frames[k].T_W_C, options);
    EXPECT_TRUE(changed.isOk()) << changed.status().toString();
  }
  return extractMesh(volume);
}

TEST_F(RedwoodOpen3dTest, AditMeshLiesOnOpen3dSurface) {
  const TriangleMesh full = aditRedwoodMesh(*sequence_);
  const TriangleMesh& o3d = open3d_aligned_->mesh;
  const TriangleMesh adit = open3d_aligned_->cropToVolume(full);
  ASSERT_FALSE(adit.empty());

  const double ratio =
      static_cast<double>(adit.vertexCount()) / static_cast<double>(o3d.vertexCount());
  EXPECT_NEAR(ratio, 1.0, kMaxVertexCountRatioError)
      << "adit " << adit.vertexCount() << " vertices (uncropped " << full.vertexCount()
      << "), Open3D " << o3d.vertexCount();

  const auto distance = symmetricMeshDistance(adit, o3d);
  ASSERT_TRUE(distance.isOk()) << distance.status().toString();
  EXPECT_TRUE(distance->complete);
  EXPECT_LE(distance->mean_abs_m / kVoxelM, kMaxMeanDistanceVoxels)
      << "adit->Open3D " << distance->a_to_b.mean_abs_m * 1000 << " mm, Open3D->adit "
      << distance->b_to_a.mean_abs_m * 1000 << " mm";
}

TEST_F(RedwoodOpen3dTest, AditMeshMatchesPublishedGridInTheMedian) {
  const TriangleMesh adit = open3d_->cropToVolume(aditRedwoodMesh(*sequence_));
  const auto distance = symmetricMeshDistance(adit, open3d_->mesh);
  ASSERT_TRUE(distance.isOk()) << distance.status().toString();
  EXPECT_LE(distance->a_to_b.p50_abs_m / kVoxelM, kMaxMeanDistanceVoxels);
  EXPECT_LE(distance->b_to_a.p50_abs_m / kVoxelM, kMaxMeanDistanceVoxels);
  const double ratio =
      static_cast<double>(adit.vertexCount()) / static_cast<double>(open3d_->mesh.vertexCount());
  EXPECT_NEAR(ratio, 1.0, kMaxVertexCountRatioError)
      << "adit " << adit.vertexCount() << ", Open3D " << open3d_->mesh.vertexCount();
}

}  // namespace
}  // namespace adit::mapping
