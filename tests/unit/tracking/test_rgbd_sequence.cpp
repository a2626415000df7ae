// The RGB-D sequence reader on the real Redwood frames and on broken copies of them.
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>

#include "adit/tracking/sources/rgbd_sequence.hpp"

namespace adit::tracking {
namespace {

namespace fs = std::filesystem;

const fs::path kRedwood = fs::path(ADIT_SHARED_DATA_DIR) / "rgbd_redwood";

TEST(RgbdSequence, ReadsTheRedwoodFrames) {
  auto seq = loadRgbdSequence(kRedwood);
  ASSERT_TRUE(seq.isOk()) << seq.status().toString();
  ASSERT_EQ(seq->frames.size(), 5u);
  EXPECT_EQ(seq->intrinsics.width_px, 640);
  EXPECT_DOUBLE_EQ(seq->intrinsics.fx_px, 525.0);
  EXPECT_DOUBLE_EQ(seq->intrinsics.cy_px, 239.5);
  EXPECT_EQ(seq->frames[0].depth_raw.size(), 640u * 480u);
  EXPECT_TRUE(seq->frames[0].T_W_C.translation().isApprox(Eigen::Vector3d(2, 2, -0.3)));
  const auto view = seq->depthView(2);
  EXPECT_EQ(view.depth_raw, seq->frames[2].depth_raw.data());
  EXPECT_EQ(view.raw_per_m, 1000.0);
}

class BrokenCopy : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() / ("adit_rgbd_" + std::to_string(::getpid()));
    fs::remove_all(dir_);
    fs::copy(kRedwood, dir_, fs::copy_options::recursive);
  }
  void TearDown() override { fs::remove_all(dir_); }
  fs::path dir_;
};

TEST_F(BrokenCopy, TruncatedLogIsDataLossNamingTheFile) {
  fs::resize_file(dir_ / "odometry.log", fs::file_size(dir_ / "odometry.log") / 2);
  auto seq = loadRgbdSequence(dir_);
  ASSERT_FALSE(seq.isOk());
  EXPECT_EQ(seq.status().code(), StatusCode::kDataLoss);
  EXPECT_EQ(seq.status().field(), (dir_ / "odometry.log").string());
}

TEST_F(BrokenCopy, MissingDepthImageIsNotFound) {
  fs::remove(dir_ / "depth" / "00003.png");
  auto seq = loadRgbdSequence(dir_);
  EXPECT_EQ(seq.status().code(), StatusCode::kNotFound);
  EXPECT_NE(seq.status().field().find("00003.png"), std::string::npos);
}

TEST_F(BrokenCopy, ColourImageInPlaceOfDepthIsRejected) {
  fs::copy_file(dir_ / "color" / "00001.jpg", dir_ / "depth" / "00001.png",
                fs::copy_options::overwrite_existing);
  auto seq = loadRgbdSequence(dir_);
  EXPECT_EQ(seq.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(seq.status().message().find("16-bit"), std::string::npos);
}

TEST_F(BrokenCopy, BadIntrinsicsAreNamed) {
  std::ofstream(dir_ / "camera_primesense.json") << "{\"width\": 640}";
  auto seq = loadRgbdSequence(dir_);
  EXPECT_EQ(seq.status().code(), StatusCode::kDataLoss);
  EXPECT_EQ(seq.status().field(), (dir_ / "camera_primesense.json").string());
}

}  // namespace
}  // namespace adit::tracking
