// The recorded-dataset format (adit/tracking/sources/dataset.hpp), replay and stereo pairing:
// a small dataset round-trips bit-exactly, replay merges cameras in timestamp order (and takes
// the recorded duration in recorded-rate mode), and broken copies are rejected with messages that
// name the file and the field.
#include <gtest/gtest.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <functional>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <regex>
#include <sstream>
#include <thread>

#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/replay.hpp"
#include "adit/tracking/sources/stereo_pairing.hpp"

namespace adit::tracking {
namespace {

namespace fs = std::filesystem;

constexpr int kW = 64, kH = 48;
constexpr int kFrames = 5;
constexpr std::int64_t kStart_ns = 1'700'000'000'000'000'000;
constexpr std::int64_t kPeriod_ns = 20'000'000;   // 20 ms: 5 frames span 80 ms
constexpr std::int64_t kRightOffset_ns = 40'000;  // 40 us trigger skew

fs::path uniqueDir(const std::string& tag) {
  static int counter = 0;
  const fs::path d = fs::temp_directory_path() /
                     ("adit_dataset_test_" + tag + "_" + std::to_string(::getpid()) + "_" +
                      std::to_string(std::chrono::steady_clock::now().time_since_epoch().count()) +
                      "_" + std::to_string(counter++));
  return d;
}

struct TempDir {
  fs::path path;
  explicit TempDir(const std::string& tag) : path(uniqueDir(tag)) {}
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path, ec);
  }
};

CameraModel cameraModel(const std::string& name, double fx) {
  CameraModel m;
  m.name = name;
  m.width_px = kW;
  m.height_px = kH;
  m.fx_px = fx;
  m.fy_px = fx * 1.001;
  m.cx_px = 31.7;
  m.cy_px = 23.9;
  m.distortion = {-0.11, 0.031, 1e-4, -2e-4, 0.0017};
  return m;
}

Eigen::Isometry3d pose(double a, const Eigen::Vector3d& t) {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = Eigen::AngleAxisd(a, Eigen::Vector3d(0.3, -1, 0.2).normalized()).toRotationMatrix();
  T.translation() = t;
  return T;
}

DatasetManifest makeManifest() {
  DatasetManifest m;
  m.name = "unit";
  m.description = "two cameras, one rig, a laser plane, a marker body";
  m.cameras.push_back({cameraModel("left", 52.5), 8});
  m.cameras.push_back({cameraModel("right", 53.25), 16});
  StereoRigCalibration rig;
  rig.name = "scanner_rig";
  rig.left_camera = "left";
  rig.right_camera = "right";
  rig.T_L_R = pose(0.02, {0.15, 0.001, -0.0005});
  m.rigs.push_back(rig);
  LaserPlane plane;
  plane.name = "laser0";
  plane.camera = "left";
  plane.normal_C = Eigen::Vector3d(0.7, 0.1, -0.3).normalized();
  plane.d_m = 0.0731;
  m.laser_planes.push_back(plane);
  MarkerBody body;
  body.name = "scanner_leds";
  body.marker_diameter_m = 0.005;
  for (int i = 0; i < 12; ++i)
    body.markers_B.emplace_back(0.1 * std::cos(i * 0.5236), 0.07 * std::sin(i * 0.5236),
                                0.01 * (i % 3) + 1.0 / 3.0);
  m.marker_bodies.push_back(body);
  SensorDescription s;
  s.name = "scanner";
  s.kind = SensorKind::kLineScanner;
  s.rig = "scanner_rig";
  s.laser_planes = {"laser0"};
  s.marker_body = "scanner_leds";
  s.T_S_L = pose(0.1, {0.01, 0.02, 0.03});
  s.T_S_B = pose(-0.2, {0, 0, 0.05});
  m.sensors.push_back(s);
  m.ground_truth.control_points.push_back({"CP 1", {1.5, -2.25, 0.125}, 0.002});
  m.ground_truth.control_points.push_back({"CP-2", {10.0 / 3.0, 0, 7}, 0});
  m.ground_truth.scene_mesh =
      SceneMeshReference{"../meshes/tunnel.obj", 0.001, pose(0.3, {1, 2, 3})};
  CameraCalibration true_left{cameraModel("left", 52.0), 8};
  m.ground_truth.true_cameras.push_back(true_left);
  LaserPlane true_plane = plane;
  true_plane.d_m = 0.073;
  m.ground_truth.true_laser_planes.push_back(true_plane);
  m.metadata = {{"simulator.seed", "42"}, {"noise.pixel_sigma_px", "0.10"}, {"operator", "a: b"}};
  return m;
}

cv::Mat randomImage(int type, unsigned seed) {
  cv::Mat img(kH, kW, type);
  cv::RNG rng(seed);
  rng.fill(img, cv::RNG::UNIFORM, 0, type == CV_16UC1 ? 65536 : 256);
  return img;
}

struct Written {
  DatasetManifest manifest;
  std::vector<Frame> frames;  // in write order
  std::vector<GroundTruthPose> poses;
};

Written writeDataset(const fs::path& dir, std::function<std::int64_t(int cam, int k)> stamp = {}) {
  if (!stamp)
    stamp = [](int cam, int k) { return kStart_ns + k * kPeriod_ns + cam * kRightOffset_ns; };
  Written w;
  w.manifest = makeManifest();
  auto writer = DatasetWriter::create(dir, w.manifest);
  EXPECT_TRUE(writer) << writer.status().toString();
  if (!writer) return w;
  for (int k = 0; k < kFrames; ++k) {
    for (int cam = 0; cam < 2; ++cam) {
      Frame f;
      f.camera = cam == 0 ? "left" : "right";
      f.frame_id = static_cast<std::uint64_t>(100 + 2 * k);  // gaps: dropped frames are allowed
      f.stamp_ns = stamp(cam, k);
      f.image = randomImage(cam == 0 ? CV_8UC1 : CV_16UC1, static_cast<unsigned>(10 * k + cam + 1));
      EXPECT_TRUE((*writer)->writeFrame(f));
      w.frames.push_back(f);
    }
    GroundTruthPose p{"scanner", kStart_ns + k * kPeriod_ns,
                      pose(0.01 * k, {0.1 * k, 1.0 / 7.0, -0.3})};
    EXPECT_TRUE((*writer)->writeGroundTruthPose(p));
    w.poses.push_back(p);
  }
  GroundTruthPose rig_pose{"scanner_rig", kStart_ns, pose(0.5, {1, 1, 1})};
  EXPECT_TRUE((*writer)->writeGroundTruthPose(rig_pose));
  w.poses.push_back(rig_pose);
  EXPECT_TRUE((*writer)->close());
  return w;
}

bool sameImage(const cv::Mat& a, const cv::Mat& b) {
  if (a.type() != b.type() || a.size() != b.size()) return false;
  return cv::norm(a, b, cv::NORM_INF) == 0;
}

void expectSameCamera(const CameraCalibration& a, const CameraCalibration& b) {
  EXPECT_EQ(a.model.name, b.model.name);
  EXPECT_EQ(a.bit_depth, b.bit_depth);
  EXPECT_EQ(a.model.width_px, b.model.width_px);
  EXPECT_EQ(a.model.height_px, b.model.height_px);
  EXPECT_EQ(a.model.fx_px, b.model.fx_px);  // bit-exact: 17 significant digits on disk
  EXPECT_EQ(a.model.fy_px, b.model.fy_px);
  EXPECT_EQ(a.model.cx_px, b.model.cx_px);
  EXPECT_EQ(a.model.cy_px, b.model.cy_px);
  EXPECT_EQ(a.model.distortion.k1, b.model.distortion.k1);
  EXPECT_EQ(a.model.distortion.k2, b.model.distortion.k2);
  EXPECT_EQ(a.model.distortion.p1, b.model.distortion.p1);
  EXPECT_EQ(a.model.distortion.p2, b.model.distortion.p2);
  EXPECT_EQ(a.model.distortion.k3, b.model.distortion.k3);
}

TEST(Dataset, RoundTripIsBitExact) {
  TempDir tmp("roundtrip");
  const Written w = writeDataset(tmp.path);
  auto reader = DatasetReader::open(tmp.path);
  ASSERT_TRUE(reader) << reader.status().toString();
  const DatasetManifest& m = reader->manifest();
  const DatasetManifest& e = w.manifest;
  EXPECT_EQ(m.format_version, kDatasetFormatVersion);
  EXPECT_EQ(m.name, e.name);
  EXPECT_EQ(m.description, e.description);
  ASSERT_EQ(m.cameras.size(), 2u);
  for (std::size_t i = 0; i < 2; ++i) expectSameCamera(m.cameras[i], e.cameras[i]);
  ASSERT_EQ(m.rigs.size(), 1u);
  EXPECT_EQ(m.rigs[0].name, "scanner_rig");
  EXPECT_EQ(m.rigs[0].left_camera, "left");
  EXPECT_EQ(m.rigs[0].right_camera, "right");
  EXPECT_TRUE(m.rigs[0].T_L_R.matrix() == e.rigs[0].T_L_R.matrix());
  // Rectification was computed at create() and stored; it equals a fresh computation.
  ASSERT_TRUE(m.rigs[0].rectification.has_value());
  auto rig = m.stereoRig("scanner_rig");
  ASSERT_TRUE(rig) << rig.status().toString();
  auto rect = computeRectification(*rig);
  ASSERT_TRUE(rect);
  EXPECT_TRUE(m.rigs[0].rectification->P2 == rect->P2);
  EXPECT_TRUE(m.rigs[0].rectification->Q == rect->Q);
  EXPECT_TRUE(m.rigs[0].rectification->R1 == rect->R1);
  ASSERT_EQ(m.laser_planes.size(), 1u);
  EXPECT_EQ(m.laser_planes[0].camera, "left");
  EXPECT_TRUE(m.laser_planes[0].normal_C == e.laser_planes[0].normal_C);
  EXPECT_EQ(m.laser_planes[0].d_m, e.laser_planes[0].d_m);
  ASSERT_EQ(m.marker_bodies.size(), 1u);
  ASSERT_EQ(m.marker_bodies[0].markers_B.size(), 12u);
  for (int i = 0; i < 12; ++i)
    EXPECT_TRUE(m.marker_bodies[0].markers_B[i] == e.marker_bodies[0].markers_B[i]);
  EXPECT_EQ(m.marker_bodies[0].marker_diameter_m, 0.005);
  ASSERT_EQ(m.sensors.size(), 1u);
  EXPECT_EQ(m.sensors[0].kind, SensorKind::kLineScanner);
  EXPECT_EQ(m.sensors[0].rig, "scanner_rig");
  EXPECT_EQ(m.sensors[0].laser_planes, e.sensors[0].laser_planes);
  EXPECT_EQ(m.sensors[0].marker_body, "scanner_leds");
  EXPECT_TRUE(m.sensors[0].cameras.empty());
  EXPECT_TRUE(m.sensors[0].T_S_L.matrix() == e.sensors[0].T_S_L.matrix());
  EXPECT_TRUE(m.sensors[0].T_S_B.matrix() == e.sensors[0].T_S_B.matrix());
  const GroundTruthInfo& g = m.ground_truth;
  ASSERT_EQ(g.control_points.size(), 2u);
  EXPECT_EQ(g.control_points[0].id, "CP 1");
  EXPECT_TRUE(g.control_points[1].p_W == e.ground_truth.control_points[1].p_W);
  EXPECT_EQ(g.control_points[0].sigma_m, 0.002);
  ASSERT_TRUE(g.scene_mesh.has_value());
  EXPECT_EQ(g.scene_mesh->path, "../meshes/tunnel.obj");
  EXPECT_EQ(g.scene_mesh->metres_per_unit, 0.001);
  EXPECT_TRUE(g.scene_mesh->T_W_M.matrix() == e.ground_truth.scene_mesh->T_W_M.matrix());
  ASSERT_EQ(g.true_cameras.size(), 1u);
  expectSameCamera(g.true_cameras[0], e.ground_truth.true_cameras[0]);
  ASSERT_EQ(g.true_laser_planes.size(), 1u);
  EXPECT_EQ(g.true_laser_planes[0].d_m, 0.073);
  EXPECT_EQ(m.metadata, e.metadata);  // "42" and "0.10" stay strings

  // Frames: ids, stamps, and pixels bit-exact, 8- and 16-bit.
  std::size_t n = 0;
  for (const Frame& f : w.frames) {
    const auto* recs = reader->frames(f.camera);
    ASSERT_NE(recs, nullptr);
    const std::size_t k = n++ / 2;
    ASSERT_LT(k, recs->size());
    EXPECT_EQ((*recs)[k].frame_id, f.frame_id);
    EXPECT_EQ((*recs)[k].stamp_ns, f.stamp_ns);
    auto back = reader->readFrame(f.camera, k);
    ASSERT_TRUE(back) << back.status().toString();
    EXPECT_EQ(back->camera, f.camera);
    EXPECT_EQ(back->frame_id, f.frame_id);
    EXPECT_EQ(back->stamp_ns, f.stamp_ns);
    EXPECT_TRUE(sameImage(back->image, f.image)) << f.camera << " frame " << k;
  }
  EXPECT_EQ(reader->totalFrameCount(), w.frames.size());
  EXPECT_EQ(reader->readFrame("left", kFrames).status().code(), StatusCode::kOutOfRange);

  // Ground truth poses, bit-exact.
  ASSERT_EQ(reader->groundTruthPoses().size(), w.poses.size());
  for (std::size_t i = 0; i < w.poses.size(); ++i) {
    EXPECT_EQ(reader->groundTruthPoses()[i].body, w.poses[i].body);
    EXPECT_EQ(reader->groundTruthPoses()[i].stamp_ns, w.poses[i].stamp_ns);
    EXPECT_TRUE(reader->groundTruthPoses()[i].T_W_S.matrix() == w.poses[i].T_W_S.matrix());
  }
  EXPECT_EQ(reader->groundTruthPoses("scanner").size(), static_cast<std::size_t>(kFrames));
  EXPECT_EQ(reader->groundTruthPoses("scanner_rig").size(), 1u);
}

TEST(Dataset, WriterRejectsInconsistentInput) {
  TempDir tmp("writer");
  DatasetManifest m = makeManifest();
  {
    DatasetManifest bad = m;
    bad.cameras[1].model.fx_px = -3;
    auto w = DatasetWriter::create(tmp.path, bad);
    ASSERT_FALSE(w);
    EXPECT_EQ(w.status().field(), "manifest.yml: cameras[1].fx_px");
    bad = m;
    bad.rigs[0].right_camera = "nope";
    EXPECT_EQ(DatasetWriter::create(tmp.path, bad).status().field(),
              "manifest.yml: rigs[0].right_camera");
    bad = m;
    bad.sensors[0].marker_body = "ghost";
    EXPECT_EQ(DatasetWriter::create(tmp.path, bad).status().field(),
              "manifest.yml: sensors[0].marker_body");
    bad = m;
    bad.cameras[0].bit_depth = 12;
    EXPECT_EQ(DatasetWriter::create(tmp.path, bad).status().field(),
              "manifest.yml: cameras[0].bit_depth");
    bad = m;
    bad.cameras[1].model.name = "left";
    EXPECT_EQ(DatasetWriter::create(tmp.path, bad).status().field(),
              "manifest.yml: cameras[1].name");
  }
  auto w = DatasetWriter::create(tmp.path, m);
  ASSERT_TRUE(w) << w.status().toString();
  Frame f{"left", 1, 1000, randomImage(CV_8UC1, 1)};
  ASSERT_TRUE((*w)->writeFrame(f));
  Frame same_stamp = f;
  EXPECT_EQ((*w)->writeFrame(same_stamp).field(), "frame.stamp_ns");
  Frame unknown{"middle", 1, 2000, randomImage(CV_8UC1, 1)};
  EXPECT_EQ((*w)->writeFrame(unknown).field(), "frame.camera");
  Frame wrong_depth{"left", 2, 2000, randomImage(CV_16UC1, 1)};
  EXPECT_EQ((*w)->writeFrame(wrong_depth).field(), "frame.image");
  Frame wrong_size{"right", 2, 2000, cv::Mat(10, 10, CV_16UC1, cv::Scalar(0))};
  EXPECT_EQ((*w)->writeFrame(wrong_size).field(), "frame.image");
  EXPECT_EQ((*w)->writeGroundTruthPose({"nobody", 1, Eigen::Isometry3d::Identity()}).field(),
            "pose.body");
  ASSERT_TRUE((*w)->writeGroundTruthPose({"scanner", 5, Eigen::Isometry3d::Identity()}));
  EXPECT_EQ((*w)->writeGroundTruthPose({"scanner", 5, Eigen::Isometry3d::Identity()}).field(),
            "pose.stamp_ns");
  EXPECT_EQ((*w)->framesWritten("left"), 1u);
  ASSERT_TRUE((*w)->close());
  EXPECT_EQ((*w)->writeFrame({"left", 3, 9000, randomImage(CV_8UC1, 1)}).code(),
            StatusCode::kFailedPrecondition);
  // Not over an existing dataset.
  EXPECT_EQ(DatasetWriter::create(tmp.path, m).status().code(), StatusCode::kAlreadyExists);
  // What was written before close() is readable.
  auto r = DatasetReader::open(tmp.path);
  ASSERT_TRUE(r) << r.status().toString();
  EXPECT_EQ(r->frames("left")->size(), 1u);
  EXPECT_EQ(r->frames("right")->size(), 0u);
}

TEST(Dataset, FlushPublishesFramesWhileRecording) {
  TempDir tmp("flush");
  auto w = DatasetWriter::create(tmp.path, makeManifest());
  ASSERT_TRUE(w);
  ASSERT_TRUE((*w)->writeFrame({"left", 1, 1000, randomImage(CV_8UC1, 3)}));
  ASSERT_TRUE((*w)->flush());
  ASSERT_TRUE((*w)->writeFrame({"left", 2, 2000, randomImage(CV_8UC1, 4)}));
  // A reader during recording sees what the last flush published.
  auto r = DatasetReader::open(tmp.path);
  ASSERT_TRUE(r) << r.status().toString();
  EXPECT_EQ(r->frames("left")->size(), 1u);
  ASSERT_TRUE((*w)->close());
  auto r2 = DatasetReader::open(tmp.path);
  ASSERT_TRUE(r2);
  EXPECT_EQ(r2->frames("left")->size(), 2u);
}

TEST(Dataset, ConcurrentCameraThreadsWriteEverything) {
  TempDir tmp("threads");
  auto w = DatasetWriter::create(tmp.path, makeManifest());
  ASSERT_TRUE(w);
  constexpr int kN = 40;
  auto record = [&](const std::string& cam, int type) {
    for (int k = 0; k < kN; ++k) {
      Frame f{cam, static_cast<std::uint64_t>(k), kStart_ns + k * kPeriod_ns,
              randomImage(type, static_cast<unsigned>(k + 1))};
      EXPECT_TRUE((*w)->writeFrame(f));
    }
  };
  std::thread a(record, "left", CV_8UC1), b(record, "right", CV_16UC1);
  a.join();
  b.join();
  ASSERT_TRUE((*w)->close());
  auto r = DatasetReader::open(tmp.path);
  ASSERT_TRUE(r) << r.status().toString();
  ASSERT_EQ(r->frames("left")->size(), static_cast<std::size_t>(kN));
  ASSERT_EQ(r->frames("right")->size(), static_cast<std::size_t>(kN));
  for (int k = 0; k < kN; k += 13) {
    auto f = r->readFrame("right", static_cast<std::size_t>(k));
    ASSERT_TRUE(f);
    EXPECT_TRUE(sameImage(f->image, randomImage(CV_16UC1, static_cast<unsigned>(k + 1))));
  }
}

TEST(Dataset, HandMadeManifestWithoutRectificationGetsOne) {
  TempDir tmp("handmade");
  writeDataset(tmp.path);
  // Drop the stored rectification block (its lines are indented deeper than the rig's keys).
  std::ifstream in(tmp.path / "manifest.yml");
  std::stringstream ss;
  ss << in.rdbuf();
  in.close();
  const std::string text =
      std::regex_replace(ss.str(), std::regex(R"(\n {6}rectification:(\n {9,}[^\n]*)*)"), "");
  ASSERT_EQ(text.find("rectification"), std::string::npos);
  std::ofstream(tmp.path / "manifest.yml", std::ios::trunc) << text;
  auto r = DatasetReader::open(tmp.path);
  ASSERT_TRUE(r) << r.status().toString();
  ASSERT_TRUE(r->manifest().rigs[0].rectification.has_value());
  auto rig = r->manifest().stereoRig("scanner_rig");
  ASSERT_TRUE(rig);
  auto rect = computeRectification(*rig);
  ASSERT_TRUE(rect);
  EXPECT_TRUE(r->manifest().rigs[0].rectification->P2 == rect->P2);
}

TEST(Replay, MergesCamerasInTimestampOrderTiesByManifestOrder) {
  TempDir tmp("order");
  // Right frames at even k share the left stamp (a tie); at odd k they come 1 ms *earlier*.
  writeDataset(tmp.path, [](int cam, int k) {
    const std::int64_t t = kStart_ns + k * kPeriod_ns;
    return cam == 0 ? t : (k % 2 == 0 ? t : t - 1'000'000);
  });
  auto src = DatasetReplaySource::open(tmp.path);
  ASSERT_TRUE(src) << src.status().toString();
  EXPECT_EQ((*src)->frameCount(), 2u * kFrames);
  std::vector<std::pair<std::string, std::int64_t>> got;
  while (true) {
    auto f = (*src)->next();
    ASSERT_TRUE(f) << f.status().toString();
    if (!f->has_value()) break;
    EXPECT_FALSE((*f)->image.empty());
    got.emplace_back((*f)->camera, (*f)->stamp_ns);
  }
  ASSERT_EQ(got.size(), 2u * kFrames);
  for (int k = 0; k < kFrames; ++k) {
    const auto& a = got[2 * static_cast<std::size_t>(k)];
    const auto& b = got[2 * static_cast<std::size_t>(k) + 1];
    // Even k: tie, left (manifest camera 0) first. Odd k: right is earlier, so first.
    EXPECT_EQ(a.first, k % 2 == 0 ? "left" : "right") << k;
    EXPECT_EQ(b.first, k % 2 == 0 ? "right" : "left") << k;
    EXPECT_LE(a.second, b.second);
  }
  for (std::size_t i = 1; i < got.size(); ++i) EXPECT_LE(got[i - 1].second, got[i].second);
  // Camera selection.
  ReplayOptions only_right;
  only_right.cameras = {"right"};
  auto r = DatasetReplaySource::open(tmp.path, only_right);
  ASSERT_TRUE(r);
  EXPECT_EQ((*r)->frameCount(), static_cast<std::size_t>(kFrames));
  only_right.cameras = {"nope"};
  EXPECT_EQ(DatasetReplaySource::open(tmp.path, only_right).status().field(), "cameras[0]");
  ReplayOptions bad_speed;
  bad_speed.speed = 0;
  EXPECT_EQ(DatasetReplaySource::open(tmp.path, bad_speed).status().field(), "speed");
}

double replaySeconds(const fs::path& dir, const ReplayOptions& o, std::size_t& n) {
  auto src = DatasetReplaySource::open(dir, o);
  EXPECT_TRUE(src);
  if (!src) return 0;
  const auto t0 = std::chrono::steady_clock::now();
  n = 0;
  while (true) {
    auto f = (*src)->next();
    if (!f || !f->has_value()) break;
    ++n;
  }
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

TEST(Replay, RecordedRateTakesAboutTheRecordedSpan) {
  TempDir tmp("rate");
  writeDataset(tmp.path);
  const double span_s = static_cast<double>((kFrames - 1) * kPeriod_ns + kRightOffset_ns) * 1e-9;
  ReplayOptions o;
  o.rate = ReplayRate::kRecorded;
  std::size_t n = 0;
  // The clock starts at the first frame, so the last one leaves no earlier than the span later.
  const double t = replaySeconds(tmp.path, o, n);
  EXPECT_EQ(n, 2u * kFrames);
  EXPECT_GE(t, span_s * 0.999);
  o.speed = 4;
  const double t4 = replaySeconds(tmp.path, o, n);
  EXPECT_GE(t4, span_s / 4 * 0.999);
}

TEST(StereoPairing, PairsWithinToleranceAndGivesUpOnStrays) {
  StereoPairingOptions o;
  o.tolerance_ns = 100;
  // Left 0..5 every 1000 ns; right skewed by +30 ns, with frame 2 dropped and a stray at 2500.
  const std::vector<std::int64_t> L = {0, 1000, 2000, 3000, 4000, 5000};
  const std::vector<std::int64_t> R = {30, 1030, 2500, 3030, 3970, 5101};
  const auto pairs = pairStereoStamps(L, R, o);
  const std::vector<std::pair<std::size_t, std::size_t>> want = {{0, 0}, {1, 1}, {3, 3}, {4, 4}};
  EXPECT_EQ(pairs, want);  // 5000 vs 5101: 101 ns > tolerance

  // The streaming pairer gives the same answer when the cameras interleave out of step.
  StereoPairer p("L", "R", o);
  auto frame = [](const char* cam, std::size_t i, std::int64_t t) {
    Frame f;
    f.camera = cam;
    f.frame_id = i;
    f.stamp_ns = t;
    return f;
  };
  for (std::size_t i = 0; i < R.size(); ++i) p.push(frame("R", i, R[i]));  // right far ahead
  for (std::size_t i = 0; i < L.size(); ++i) p.push(frame("L", i, L[i]));
  std::vector<std::pair<std::size_t, std::size_t>> got;
  while (auto q = p.pop()) got.emplace_back(q->left.frame_id, q->right.frame_id);
  EXPECT_EQ(got, want);
  EXPECT_EQ(p.pairedCount(), 4u);
  EXPECT_FALSE(p.push(frame("L", 9, 4000)));  // not increasing
  EXPECT_EQ(p.outOfOrder(), 1u);
  EXPECT_FALSE(p.push(frame("X", 0, 1)));
}

TEST(StereoPairing, PairSourceOverReplay) {
  TempDir tmp("pairs");
  writeDataset(tmp.path);
  auto src = DatasetReplaySource::open(tmp.path);
  ASSERT_TRUE(src);
  StereoPairingOptions o;
  o.tolerance_ns = 100'000;  // 0.1 ms >= 40 us skew
  StereoPairSource pairs(std::move(*src), "left", "right", o);
  int n = 0;
  while (true) {
    auto p = pairs.next();
    ASSERT_TRUE(p) << p.status().toString();
    if (!p->has_value()) break;
    EXPECT_EQ((*p)->right.stamp_ns - (*p)->left.stamp_ns, kRightOffset_ns);
    EXPECT_EQ((*p)->left.image.type(), CV_8UC1);
    EXPECT_EQ((*p)->right.image.type(), CV_16UC1);
    ++n;
  }
  EXPECT_EQ(n, kFrames);
  // Too tight a tolerance pairs nothing.
  auto src2 = DatasetReplaySource::open(tmp.path);
  ASSERT_TRUE(src2);
  o.tolerance_ns = 1000;
  StereoPairSource none(std::move(*src2), "left", "right", o);
  auto p = none.next();
  ASSERT_TRUE(p);
  EXPECT_FALSE(p->has_value());
  EXPECT_EQ(none.pairer().unpairedLeft() + none.pairer().unpairedRight() +
                none.pairer().pendingLeft() + none.pairer().pendingRight(),
            2u * kFrames);
}

// --- Broken copies -------------------------------------------------------------------------------

std::string readText(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}
void writeText(const fs::path& p, const std::string& s) {
  std::ofstream out(p, std::ios::binary | std::ios::trunc);
  out << s;
}
// Replaces the n-th (0-based) match of `re` in the file ($1 etc. in `with` allowed); fails the test
// if there is none.
void replaceNth(const fs::path& p, const std::string& re, const std::string& with, int n = 0) {
  std::string s = readText(p);
  const std::regex r(re);
  auto it = std::sregex_iterator(s.begin(), s.end(), r);
  for (int i = 0; i < n && it != std::sregex_iterator(); ++i) ++it;
  ASSERT_NE(it, std::sregex_iterator()) << re << " in " << p;
  s.replace(static_cast<std::size_t>(it->position()), static_cast<std::size_t>(it->length()),
            it->format(with));
  writeText(p, s);
}

struct BrokenCase {
  const char* name;
  std::function<void(const fs::path&)> damage;
  std::vector<std::string> expect;  // substrings of Status::toString()
};

TEST(Dataset, RejectsBrokenCopiesNamingFileAndField) {
  TempDir good("good");
  writeDataset(good.path);
  ASSERT_TRUE(DatasetReader::open(good.path));
  const std::vector<BrokenCase> cases = {
      {"missing manifest field",
       [](const fs::path& d) { replaceNth(d / "manifest.yml", R"(\n\s*fx_px: [^\n]*)", "", 0); },
       {"manifest.yml: cameras[0].fx_px", "missing"}},
      {"negative fx",
       [](const fs::path& d) {
         replaceNth(d / "manifest.yml", R"(fx_px: [^\n]*)", "fx_px: -5.3e+01", 1);
       },
       {"manifest.yml: cameras[1].fx_px", "must be positive"}},
      {"unknown camera in rig",
       [](const fs::path& d) {
         replaceNth(d / "manifest.yml", R"(right_camera: "?right"?)", R"(right_camera: centre)");
       },
       {"manifest.yml: rigs[0].right_camera", "unknown camera \"centre\""}},
      {"bad version",
       [](const fs::path& d) {
         replaceNth(d / "manifest.yml", R"(format_version: 1)", "format_version: 2");
       },
       {"manifest.yml: format_version", "unsupported version 2"}},
      {"no manifest",
       [](const fs::path& d) { fs::remove(d / "manifest.yml"); },
       {"NOT_FOUND", "manifest.yml"}},
      {"manifest not YAML",
       [](const fs::path& d) { writeText(d / "manifest.yml", "%YAML:1.0\n---\n[ {{ :\n"); },
       {"manifest.yml"}},
      {"unknown plane camera",
       [](const fs::path& d) {
         replaceNth(d / "manifest.yml", R"(\n\s+camera: "?left"?)", "\n      camera: lft");
       },
       {"manifest.yml: laser_planes[0].camera"}},
      {"non-rigid T_L_R",
       [](const fs::path& d) {
         // The first matrix entry of T_L_R (a rotation entry near 1) becomes 2.
         replaceNth(d / "manifest.yml",
                    R"(T_L_R: !!opencv-matrix\s*rows: 4\s*cols: 4\s*dt: d\s*data: \[ [^,]*)",
                    "T_L_R: !!opencv-matrix\n         rows: 4\n         cols: 4\n         dt: d\n"
                    "         data: [ 2.");
       },
       {"manifest.yml: rigs[0].T_L_R", "rigid"}},
      {"missing PNG",
       [](const fs::path& d) { fs::remove(d / "frames/left/00000002.png"); },
       {"frames/left/00000002.png", "missing"}},
      {"wrong-size PNG",
       [](const fs::path& d) {
         cv::imwrite((d / "frames/right/00000001.png").string(),
                     cv::Mat(24, 32, CV_16UC1, cv::Scalar(7)));
       },
       {"frames/right/00000001.png: width_px", "32x24", "64x48"}},
      {"wrong bit depth",
       [](const fs::path& d) {
         cv::imwrite((d / "frames/right/00000003.png").string(),
                     cv::Mat(kH, kW, CV_8UC1, cv::Scalar(7)));
       },
       {"frames/right/00000003.png: bit_depth", "8-bit", "cameras[1].bit_depth is 16"}},
      {"not a PNG",
       [](const fs::path& d) {
         writeText(d / "frames/left/00000000.png", "hello, world; not a png at all");
       },
       {"frames/left/00000000.png", "not a PNG"}},
      {"non-increasing stamps",
       [](const fs::path& d) {
         // Line 4 (frame 2) gets frame 1's stamp.
         const std::string t1 = std::to_string(kStart_ns + kPeriod_ns);
         replaceNth(d / "frames/left/index.csv", "\n104,[0-9]+,", "\n104," + t1 + ",");
       },
       {"frames/left/index.csv line 4: stamp_ns", "not increasing"}},
      {"truncated index line",
       [](const fs::path& d) {
         std::string s = readText(d / "frames/right/index.csv");
         s = s.substr(0, s.rfind(',')) + "\n";  // the last line loses its file column
         writeText(d / "frames/right/index.csv", s);
       },
       {"frames/right/index.csv line 6: file", "missing"}},
      {"index cut mid-line",
       [](const fs::path& d) {
         std::string s = readText(d / "frames/right/index.csv");
         writeText(d / "frames/right/index.csv", s.substr(0, s.size() - 5));
       },
       {"frames/right/index.csv line 6", "truncated"}},
      {"index not a number",
       [](const fs::path& d) { replaceNth(d / "frames/left/index.csv", "\n108,", "\n10x8,"); },
       {"frames/left/index.csv line 6: frame_id"}},
      {"missing index",
       [](const fs::path& d) { fs::remove(d / "frames/right/index.csv"); },
       {"NOT_FOUND", "frames/right/index.csv"}},
      {"pose of unknown body",
       [](const fs::path& d) {
         replaceNth(d / "ground_truth/poses.csv", "\nscanner,", "\nscammer,");
       },
       {"ground_truth/poses.csv line 2: body", "scammer"}},
      {"pose not rigid",
       [](const fs::path& d) {
         replaceNth(d / "ground_truth/poses.csv", "\nscanner,([0-9]+),[^,]+,", "\nscanner,$1,3,");
       },
       {"ground_truth/poses.csv line 2: T_W_S", "rigid"}},
  };
  for (const BrokenCase& c : cases) {
    SCOPED_TRACE(c.name);
    TempDir bad("broken");
    fs::copy(good.path, bad.path, fs::copy_options::recursive);
    c.damage(bad.path);
    auto r = DatasetReader::open(bad.path);
    EXPECT_FALSE(r) << c.name << ": opened a broken dataset";
    if (r) continue;
    const std::string msg = r.status().toString();
    for (const std::string& e : c.expect) EXPECT_NE(msg.find(e), std::string::npos) << msg;
  }
}

}  // namespace
}  // namespace adit::tracking
