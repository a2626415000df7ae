// The survey source (adit/tracking/sources/survey.hpp): the stereo_depth sensors of a dataset
// become one body of rigs, frames are grouped one pair per rig per trigger, a trigger some rig
// missed is skipped, 16-bit frames arrive as 8-bit, and bad sensor names are named.
#include <gtest/gtest.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <opencv2/core.hpp>

#include "adit/tracking/sources/survey.hpp"

namespace adit::tracking {
namespace {

namespace fs = std::filesystem;

constexpr int kW = 32, kH = 24;
constexpr std::int64_t kPeriod_ns = 100'000'000;

struct TempDir {
  fs::path path = fs::temp_directory_path() /
                  ("adit_survey_test_" + std::to_string(::getpid()) + "_" +
                   std::to_string(std::chrono::steady_clock::now().time_since_epoch().count()));
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path, ec);
  }
};

CameraModel camera(const std::string& name) {
  CameraModel m;
  m.name = name;
  m.width_px = kW;
  m.height_px = kH;
  m.fx_px = m.fy_px = 30;
  m.cx_px = 15.5;
  m.cy_px = 11.5;
  return m;
}

// Two rigs on the body (S = V), rig "b" 16-bit; a third, non-depth sensor that must be ignored.
DatasetManifest manifest() {
  DatasetManifest m;
  m.name = "survey";
  for (const char* rig : {"a", "b"}) {
    const std::string r(rig);
    m.cameras.push_back({camera(r + "_left"), r == "b" ? 16 : 8});
    m.cameras.push_back({camera(r + "_right"), r == "b" ? 16 : 8});
    Eigen::Isometry3d T_L_R = Eigen::Isometry3d::Identity();
    T_L_R.translation() = Eigen::Vector3d(0.3, 0, 0);
    m.rigs.push_back({"rig_" + r, r + "_left", r + "_right", T_L_R, std::nullopt});
    SensorDescription s;
    s.name = "vehicle_" + r;
    s.kind = SensorKind::kStereoDepth;
    s.rig = "rig_" + r;
    s.T_S_L.translation() = Eigen::Vector3d(1.0, r == "a" ? 0.3 : -0.3, 1.8);
    m.sensors.push_back(s);
  }
  m.cameras.push_back({camera("other"), 8});
  SensorDescription other;
  other.name = "cam";
  other.kind = SensorKind::kCamera;
  other.cameras = {"other"};
  m.sensors.push_back(other);
  return m;
}

// Frame k of a camera carries value 10 k + camera index (times 256 for 16-bit cameras), so the
// test can see which frame went where. Rig b misses its right frame of trigger 2.
void writeDataset(const fs::path& dir) {
  auto writer = DatasetWriter::create(dir, manifest());
  ASSERT_TRUE(writer) << writer.status().toString();
  const DatasetManifest& m = (*writer)->manifest();
  for (int k = 0; k < 4; ++k) {
    for (std::size_t c = 0; c < 4; ++c) {
      if (k == 2 && m.cameras[c].model.name == "b_right") continue;
      const bool sixteen = m.cameras[c].bit_depth == 16;
      const double value = 10.0 * k + static_cast<double>(c);
      Frame f{
          m.cameras[c].model.name, static_cast<std::uint64_t>(k),
          1'000'000'000 + k * kPeriod_ns + static_cast<std::int64_t>(c) * 20'000,
          cv::Mat(kH, kW, sixteen ? CV_16UC1 : CV_8UC1, cv::Scalar(sixteen ? value * 256 : value))};
      ASSERT_TRUE((*writer)->writeFrame(f));
    }
    GroundTruthPose p{"vehicle_a", 1'000'000'000 + k * kPeriod_ns, Eigen::Isometry3d::Identity()};
    p.T_W_S.translation() = Eigen::Vector3d(0.1 * k, 0, 0);
    ASSERT_TRUE((*writer)->writeGroundTruthPose(p));
  }
  ASSERT_TRUE((*writer)->close());
}

TEST(Survey, GroupsOnePairPerRigAndSkipsIncompleteTriggers) {
  TempDir tmp;
  writeDataset(tmp.path);
  auto reader = DatasetReader::open(tmp.path);
  ASSERT_TRUE(reader) << reader.status().toString();
  auto body = surveyBodyFromManifest(reader->manifest());
  ASSERT_TRUE(body) << body.status().toString();
  ASSERT_EQ(body->sensors, (std::vector<std::string>{"vehicle_a", "vehicle_b"}));
  EXPECT_NEAR(body->rigs[1].T_B_L.translation().y(), -0.3, 1e-12);
  EXPECT_NEAR(body->rigs[0].rig.baselineM(), 0.3, 1e-12);

  auto source = SurveyFrameSource::create(&*reader, *body);
  ASSERT_TRUE(source) << source.status().toString();
  EXPECT_EQ(source->size(), 3u);
  EXPECT_EQ(source->skipped(), 1u);
  std::vector<int> triggers;
  while (true) {
    auto set = source->next();
    ASSERT_TRUE(set) << set.status().toString();
    if (!set->has_value()) break;
    const StereoFrameSet& s = **set;
    ASSERT_EQ(s.left.size(), 2u);
    ASSERT_EQ(s.right.size(), 2u);
    const int k = static_cast<int>((s.stamp_ns - 1'000'000'000) / kPeriod_ns);
    triggers.push_back(k);
    EXPECT_EQ(s.left[0].type(), CV_8UC1);
    EXPECT_EQ(s.left[1].type(), CV_8UC1);  // 16-bit rig scaled to 8 bits
    EXPECT_EQ(s.left[0].at<std::uint8_t>(0, 0), 10 * k + 0);
    EXPECT_EQ(s.right[0].at<std::uint8_t>(0, 0), 10 * k + 1);
    EXPECT_EQ(s.left[1].at<std::uint8_t>(0, 0), 10 * k + 2);
    EXPECT_EQ(s.right[1].at<std::uint8_t>(0, 0), 10 * k + 3);
  }
  EXPECT_EQ(triggers, (std::vector<int>{0, 1, 3}));
  EXPECT_EQ(surveyGroundTruth(*reader, *body).size(), 4u);
}

TEST(Survey, NamesBadSensors) {
  const DatasetManifest m = manifest();
  auto missing = surveyBodyFromManifest(m, {"vehicle_a", "nope"});
  ASSERT_FALSE(missing);
  EXPECT_EQ(missing.status().code(), StatusCode::kNotFound);
  EXPECT_EQ(missing.status().field(), "sensors[1]");
  auto no_rig = surveyBodyFromManifest(m, {"cam"});
  ASSERT_FALSE(no_rig);
  EXPECT_EQ(no_rig.status().field(), "sensors[0]");
  DatasetManifest empty = m;
  empty.sensors.clear();
  auto none = surveyBodyFromManifest(empty);
  ASSERT_FALSE(none);
  EXPECT_EQ(none.status().field(), "sensors");
}

}  // namespace
}  // namespace adit::tracking
