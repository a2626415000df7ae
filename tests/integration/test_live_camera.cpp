// Live cameras through Aravis against real GigE Vision cameras on loopback: each test starts its
// own `arv-fake-gv-camera-0.8 -i 127.0.0.1 -s <unique serial>` process (and kills it), and
// checks the serial it reaches is its own. Only one fake camera can serve UDP 127.0.0.1:3956 at
// a time, so these tests run serially (RUN_SERIAL) and fail -- never skip -- when the camera
// cannot start.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <opencv2/core.hpp>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/live/aravis_camera.hpp"
#include "adit/tracking/sources/live/aravis_stereo.hpp"
#include "adit/tracking/sources/live/live_recorder.hpp"
#include "adit/tracking/sources/replay.hpp"
#include "support/fake_gv_camera.hpp"

extern char** environ;

namespace adit::tracking {
namespace {

namespace fs = std::filesystem;
using test::FakeGvCamera;
using Clock = std::chrono::steady_clock;
using std::chrono::milliseconds;

constexpr const char* kCameraAddress = "127.0.0.1";

double secondsSince(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

fs::path makeTempDir(const std::string& tag) {
  static int counter = 0;
  fs::path dir =
      fs::temp_directory_path() /
      ("adit_live_" + tag + "_" + std::to_string(::getpid()) + "_" + std::to_string(++counter));
  fs::remove_all(dir);
  fs::create_directories(dir);
  return dir;
}

std::string readFile(const fs::path& p) {
  std::ifstream in(p);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// Runs a program (found on PATH), output to `log`; kills it after `timeout`. Returns the exit
// code, or -1 when it could not start or was killed.
int runProcess(const std::vector<std::string>& args, const fs::path& log, milliseconds timeout) {
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_addopen(&fa, 0, "/dev/null", O_RDONLY, 0);
  posix_spawn_file_actions_addopen(&fa, 1, log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  posix_spawn_file_actions_adddup2(&fa, 1, 2);
  std::vector<char*> argv;
  for (const auto& a : args) argv.push_back(const_cast<char*>(a.c_str()));
  argv.push_back(nullptr);
  pid_t pid = 0;
  const int rc = posix_spawnp(&pid, argv[0], &fa, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&fa);
  if (rc != 0) return -1;
  const auto deadline = Clock::now() + timeout;
  int status = 0;
  while (true) {
    const pid_t r = ::waitpid(pid, &status, WNOHANG);
    if (r == pid) break;
    if (Clock::now() > deadline) {
      ::kill(pid, SIGKILL);
      ::waitpid(pid, &status, 0);
      return -1;
    }
    std::this_thread::sleep_for(milliseconds(10));
  }
  return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
}

std::string uniqueSerial() {
  static int counter = 0;
  return "ADIT" + std::to_string(::getpid() % 100000) + "X" + std::to_string(++counter);
}

class LiveCameraTest : public testing::Test {
 protected:
  void SetUp() override {
    fake_ = std::make_unique<FakeGvCamera>(uniqueSerial(), fakeCameraArgs());
    const std::string error = fake_->start();
    ASSERT_EQ(error, "") << "the fake GigE Vision camera is needed for this test";
  }
  void TearDown() override { fake_.reset(); }
  virtual std::vector<std::string> fakeCameraArgs() const { return {}; }

  AravisCameraOptions options() const {
    AravisCameraOptions o;
    o.device = kCameraAddress;
    o.name = "cam0";
    return o;
  }

  // Opens and checks that the camera reached is this test's fake camera.
  std::unique_ptr<AravisCamera> openOwn(const AravisCameraOptions& o) {
    auto cam = AravisCamera::open(o);
    EXPECT_TRUE(cam.isOk()) << cam.status().toString();
    if (!cam) return nullptr;
    EXPECT_EQ((*cam)->settings().serial, fake_->serial())
        << "reached another GigE Vision camera on 127.0.0.1";
    return std::move(*cam);
  }

  std::unique_ptr<FakeGvCamera> fake_;
};

// --- Options that need no camera ----------------------------------------------------------------

TEST(AravisCameraOptionsTest, ValidateNamesTheBadField) {
  AravisCameraOptions o;
  EXPECT_EQ(o.validate().field(), "device");
  o.device = "127.0.0.1";
  EXPECT_TRUE(o.validate().isOk());
  EXPECT_EQ(o.cameraName(), "127.0.0.1");
  auto with = [&](auto f) {
    AravisCameraOptions c = o;
    f(c);
    return c.validate().field();
  };
  EXPECT_EQ(with([](auto& c) { c.exposure_us = -1; }), "exposure_us");
  EXPECT_EQ(with([](auto& c) { c.frame_rate_hz = 0; }), "frame_rate_hz");
  EXPECT_EQ(with([](auto& c) {
              c.frame_rate_hz = 10;
              c.trigger = LiveTriggerMode::kSoftware;
            }),
            "frame_rate_hz");
  EXPECT_EQ(with([](auto& c) { c.width_px = 0; }), "width_px");
  EXPECT_EQ(with([](auto& c) { c.name = "a b"; }), "name");
  EXPECT_EQ(with([](auto& c) { c.queue_capacity = 0; }), "queue_capacity");
  EXPECT_EQ(with([](auto& c) { c.heartbeat_timeout_ms = 500; }), "heartbeat_timeout_ms");
  AravisCameraOptions named;
  named.device = "Aravis-Fake GV/01";
  EXPECT_EQ(named.cameraName(), "Aravis-Fake_GV_01");
  EXPECT_EQ(parseLivePixelFormat("Mono16"), LivePixelFormat::kMono16);
  EXPECT_FALSE(parseLivePixelFormat("RGB8").has_value());
  EXPECT_EQ(parseLiveTriggerMode("software"), LiveTriggerMode::kSoftware);
}

// --- Against the fake GigE Vision camera --------------------------------------------------------

TEST_F(LiveCameraTest, GrabsFramesOfTheConfiguredSizeWithIncreasingStamps) {
  AravisCameraOptions o = options();
  o.width_px = 320;
  o.height_px = 240;
  o.frame_rate_hz = 100;
  auto cam = openOwn(o);
  ASSERT_TRUE(cam);
  EXPECT_TRUE(cam->settings().gige_vision);
  EXPECT_EQ(cam->settings().width_px, 320);
  EXPECT_EQ(cam->settings().height_px, 240);
  std::int64_t last_stamp = 0;
  std::uint64_t last_id = 0;
  for (int k = 0; k < 20; ++k) {
    auto f = cam->waitFrame(milliseconds(3000));
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    ASSERT_TRUE(f->has_value()) << "no frame within 3 s";
    const LiveFrame& lf = **f;
    EXPECT_EQ(lf.frame.camera, "cam0");
    EXPECT_EQ(lf.frame.image.cols, 320);
    EXPECT_EQ(lf.frame.image.rows, 240);
    EXPECT_EQ(lf.frame.image.type(), CV_8UC1);
    EXPECT_EQ(lf.stamp_source, StampSource::kDevice);
    EXPECT_EQ(lf.epoch, 0u);
    if (k > 0) {
      EXPECT_GT(lf.frame.stamp_ns, last_stamp) << "frame " << k;
      EXPECT_GT(lf.frame.frame_id, last_id) << "frame " << k;
    }
    last_stamp = lf.frame.stamp_ns;
    last_id = lf.frame.frame_id;
  }
  const AravisCameraStats s = cam->stats();
  EXPECT_GE(s.delivered, 20u);
  EXPECT_EQ(s.losses, 0u);
  EXPECT_EQ(s.system_stamped, 0u);
}

TEST_F(LiveCameraTest, DeliversMono16As16BitImages) {
  AravisCameraOptions o = options();
  o.pixel_format = LivePixelFormat::kMono16;
  o.width_px = 256;
  o.height_px = 128;
  auto cam = openOwn(o);
  ASSERT_TRUE(cam);
  EXPECT_EQ(cam->settings().pixel_format, LivePixelFormat::kMono16);
  for (int k = 0; k < 5; ++k) {
    auto f = cam->next();
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    ASSERT_TRUE(f->has_value());
    EXPECT_EQ((*f)->image.type(), CV_16UC1);
    EXPECT_EQ((*f)->image.cols, 256);
    EXPECT_EQ((*f)->image.rows, 128);
  }
}

// Reads features with arv-tool-0.8, a second GigE Vision client: an independent read-back.
std::map<std::string, double> readFeaturesWithArvTool(const std::vector<std::string>& features) {
  const fs::path log = makeTempDir("arvtool") / "out.txt";
  std::vector<std::string> args = {"arv-tool-0.8", "-a", kCameraAddress, "control"};
  args.insert(args.end(), features.begin(), features.end());
  std::map<std::string, double> values;
  if (runProcess(args, log, milliseconds(15000)) != 0) return values;
  std::istringstream in(readFile(log));
  std::string line;
  while (std::getline(in, line)) {
    const auto eq = line.find(" = ");
    if (eq == std::string::npos) continue;
    values[line.substr(0, eq)] = std::atof(line.c_str() + eq + 3);
  }
  fs::remove_all(log.parent_path());
  return values;
}

TEST_F(LiveCameraTest, ConfiguresExposureGainAndFrameRateAndReadsThemBack) {
  struct Case {
    double exposure_us, gain, frame_rate_hz;
  };
  for (const Case c : {Case{2500, 4, 40}, Case{800, 7, 25}}) {
    AravisCameraOptions o = options();
    o.exposure_us = c.exposure_us;
    o.gain = c.gain;
    o.frame_rate_hz = c.frame_rate_hz;
    auto cam = openOwn(o);
    ASSERT_TRUE(cam);
    const AravisCameraSettings s = cam->settings();
    ASSERT_TRUE(s.exposure_us && s.gain && s.frame_rate_hz);
    EXPECT_DOUBLE_EQ(*s.exposure_us, c.exposure_us);
    EXPECT_DOUBLE_EQ(*s.gain, c.gain);
    EXPECT_NEAR(*s.frame_rate_hz, c.frame_rate_hz, 1e-9 * c.frame_rate_hz);
    auto f = cam->next();
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    // What the device itself holds, asked by another client once this one has let go (while
    // it holds control, the fake camera ignores other hosts' control requests and arv-tool
    // waits out two 2.5 s timeouts).
    cam.reset();
    auto dev = readFeaturesWithArvTool({"ExposureTimeAbs", "GainRaw", "AcquisitionFrameRate"});
    ASSERT_EQ(dev.size(), 3u) << "arv-tool-0.8 did not read the features back";
    EXPECT_DOUBLE_EQ(dev["ExposureTimeAbs"], c.exposure_us);
    EXPECT_DOUBLE_EQ(dev["GainRaw"], c.gain);
    EXPECT_NEAR(dev["AcquisitionFrameRate"], c.frame_rate_hz, 1e-6);
  }
}

TEST_F(LiveCameraTest, ReportsUnsupportedSettingsNamingTheOption) {
  struct Case {
    const char* what;
    void (*apply)(AravisCameraOptions&);
    StatusCode code;
    const char* field;
  };
  const Case cases[] = {
      {"Mono10 (the fake camera has no Mono10)",
       [](AravisCameraOptions& o) { o.pixel_format = LivePixelFormat::kMono10; },
       StatusCode::kInvalidArgument, "pixel_format"},
      {"exposure beyond the maximum", [](AravisCameraOptions& o) { o.exposure_us = 1e9; },
       StatusCode::kOutOfRange, "exposure_us"},
      {"gain beyond the maximum", [](AravisCameraOptions& o) { o.gain = 50; },
       StatusCode::kOutOfRange, "gain"},
      {"frame rate beyond the maximum", [](AravisCameraOptions& o) { o.frame_rate_hz = 5000; },
       StatusCode::kOutOfRange, "frame_rate_hz"},
      {"width beyond the sensor", [](AravisCameraOptions& o) { o.width_px = 100000; },
       StatusCode::kOutOfRange, "width_px"},
      {"offset beyond the sensor",
       [](AravisCameraOptions& o) {
         o.width_px = 2000;  // the fake camera's sensor is 2048 px wide
         o.offset_x_px = 100;
       },
       StatusCode::kOutOfRange, "offset_x_px"},
      {"unknown trigger line",
       [](AravisCameraOptions& o) {
         o.trigger = LiveTriggerMode::kHardware;
         o.hardware_trigger_source = "Line7";
       },
       StatusCode::kInvalidArgument, "hardware_trigger_source"},
  };
  for (const Case& c : cases) {
    AravisCameraOptions o = options();
    c.apply(o);
    auto cam = AravisCamera::open(o);
    ASSERT_FALSE(cam.isOk()) << c.what;
    EXPECT_EQ(cam.status().code(), c.code) << c.what << ": " << cam.status().toString();
    EXPECT_EQ(cam.status().field(), c.field) << c.what << ": " << cam.status().toString();
  }
  // The camera is still usable after the refusals.
  auto cam = openOwn(options());
  ASSERT_TRUE(cam);
  auto f = cam->next();
  EXPECT_TRUE(f.isOk()) << f.status().toString();
}

TEST_F(LiveCameraTest, SoftwareTriggerGivesOneFramePerTrigger) {
  AravisCameraOptions o = options();
  o.trigger = LiveTriggerMode::kSoftware;
  o.trigger_on_next = false;
  auto cam = openOwn(o);
  ASSERT_TRUE(cam);
  EXPECT_EQ(cam->settings().trigger_source, "Software");
  // No trigger, no frame.
  auto idle = cam->waitFrame(milliseconds(400));
  ASSERT_TRUE(idle.isOk()) << idle.status().toString();
  EXPECT_FALSE(idle->has_value()) << "a triggered camera sent a frame without a trigger";
  std::uint64_t last_id = 0;
  for (int k = 0; k < 3; ++k) {
    ASSERT_TRUE(cam->softwareTrigger().isOk());
    auto f = cam->waitFrame(milliseconds(3000));
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    ASSERT_TRUE(f->has_value()) << "no frame after trigger " << k;
    if (k > 0) {
      EXPECT_GT((*f)->frame.frame_id, last_id);
    }
    last_id = (*f)->frame.frame_id;
  }
  EXPECT_EQ(cam->stats().delivered, 3u);
  cam.reset();

  // trigger_on_next: next() triggers by itself.
  o.trigger_on_next = true;
  cam = openOwn(o);
  ASSERT_TRUE(cam);
  for (int k = 0; k < 3; ++k) {
    auto f = cam->next();
    ASSERT_TRUE(f.isOk()) << f.status().toString();
  }
  cam.reset();

  auto free_run = openOwn(options());
  ASSERT_TRUE(free_run);
  EXPECT_EQ(free_run->softwareTrigger().code(), StatusCode::kFailedPrecondition);
}

TEST_F(LiveCameraTest, LostCameraIsUnavailableWithinSecondsThenFramesFlowAgain) {
  AravisCameraOptions o = options();
  o.frame_rate_hz = 50;
  o.width_px = 128;
  o.height_px = 96;
  auto cam = openOwn(o);
  ASSERT_TRUE(cam);
  const int frame_timeout_ms = cam->settings().frame_timeout_ms;
  std::uint64_t last_id = 0;
  std::int64_t last_stamp = 0;
  for (int k = 0; k < 5; ++k) {
    auto f = cam->next();
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    last_id = (*f)->frame_id;
    last_stamp = (*f)->stamp_ns;
  }

  fake_->kill();
  const auto killed = Clock::now();
  // Frames already queued may still come; then the loss, within a few seconds, and each call
  // returns within the frame timeout (plus scheduling slack) -- never a hang.
  const double call_bound_s = frame_timeout_ms / 1000.0 + 2.0;
  Status lost;
  while (secondsSince(killed) < 10) {
    const auto t = Clock::now();
    auto f = cam->next();
    EXPECT_LT(secondsSince(t), call_bound_s);
    if (!f) {
      lost = f.status();
      break;
    }
    last_id = (*f)->frame_id;
    last_stamp = (*f)->stamp_ns;
  }
  const double detect_s = secondsSince(killed);
  ASSERT_EQ(lost.code(), StatusCode::kUnavailable) << lost.toString();
  EXPECT_NE(lost.message().find("lost"), std::string::npos) << lost.toString();
  EXPECT_LT(detect_s, 5.0) << "the loss took " << detect_s << " s to report";
  EXPECT_FALSE(cam->connected());

  // While the camera is away, next() keeps saying so, promptly.
  for (int k = 0; k < 2; ++k) {
    const auto t = Clock::now();
    auto f = cam->next();
    EXPECT_LT(secondsSince(t), call_bound_s);
    ASSERT_FALSE(f.isOk());
    EXPECT_EQ(f.status().code(), StatusCode::kUnavailable) << f.status().toString();
  }

  // The camera comes back (a new process, same serial): frames flow again.
  ASSERT_EQ(fake_->start(), "");
  const auto restarted = Clock::now();
  bool flowing = false;
  while (secondsSince(restarted) < 30) {
    const auto t = Clock::now();
    auto f = cam->next();
    EXPECT_LT(secondsSince(t), call_bound_s);
    if (f) {
      EXPECT_GT((*f)->frame_id, last_id) << "frame ids keep increasing across a reconnect";
      EXPECT_EQ((*f)->image.cols, 128);
      flowing = true;
      break;
    }
    EXPECT_EQ(f.status().code(), StatusCode::kUnavailable) << f.status().toString();
  }
  ASSERT_TRUE(flowing) << "no frame within 30 s of the camera's restart";
  EXPECT_TRUE(cam->connected());
  EXPECT_EQ(cam->settings().serial, fake_->serial());
  EXPECT_EQ(cam->settings().width_px, 128) << "options are applied again on reconnect";
  const AravisCameraStats s = cam->stats();
  EXPECT_EQ(s.losses, 1u);
  EXPECT_EQ(s.reconnects, 1u);
  for (int k = 0; k < 5; ++k) {
    auto f = cam->waitFrame(milliseconds(3000));
    ASSERT_TRUE(f.isOk() && f->has_value());
    EXPECT_EQ((*f)->epoch, 1u);
    EXPECT_GT((*f)->frame.stamp_ns, last_stamp);
    last_stamp = (*f)->frame.stamp_ns;
  }
}

TEST_F(LiveCameraTest, LossOfATriggeredCameraIsFoundByProbing) {
  // A triggered camera may be silent for long; the worker asks it whether it is there.
  AravisCameraOptions o = options();
  o.trigger = LiveTriggerMode::kHardware;
  o.hardware_trigger_source = "Line0";
  auto cam = openOwn(o);
  ASSERT_TRUE(cam);
  EXPECT_EQ(cam->settings().trigger_source, "Line0");
  // No trigger pulse: no frame, and no loss while the camera answers.
  auto idle = cam->waitFrame(milliseconds(1500));
  ASSERT_TRUE(idle.isOk()) << idle.status().toString();
  EXPECT_FALSE(idle->has_value());
  EXPECT_TRUE(cam->connected());
  fake_->kill();
  const auto killed = Clock::now();
  Status lost;
  while (secondsSince(killed) < 10) {
    auto f = cam->next();
    ASSERT_FALSE(f.isOk()) << "a frame without a trigger";
    if (f.status().message().find("lost") != std::string::npos) {
      lost = f.status();
      break;
    }
    // Before the probe fails, next() times out with a connected camera.
    EXPECT_NE(f.status().message().find("no frame within"), std::string::npos)
        << f.status().toString();
  }
  EXPECT_EQ(lost.code(), StatusCode::kUnavailable) << lost.toString();
  EXPECT_LT(secondsSince(killed), 5.0);
  EXPECT_EQ(cam->stats().losses, 1u);
}

TEST_F(LiveCameraTest, HeartbeatControlLostSignalReportsTheLoss) {
  // With a long frame timeout only Aravis' heartbeat notices the dead camera: "control-lost"
  // comes from its heartbeat thread about 7.5 s after the death (1 s period + 5 s of retries).
  AravisCameraOptions o = options();
  o.frame_timeout_ms = 60000;
  auto cam = openOwn(o);
  ASSERT_TRUE(cam);
  auto f = cam->waitFrame(milliseconds(3000));
  ASSERT_TRUE(f.isOk() && f->has_value());
  fake_->kill();
  const auto killed = Clock::now();
  Status lost;
  while (secondsSince(killed) < 20) {
    auto g = cam->waitFrame(milliseconds(500));
    if (!g) {
      lost = g.status();
      break;
    }
  }
  EXPECT_EQ(lost.code(), StatusCode::kUnavailable) << lost.toString();
  EXPECT_NE(lost.message().find("heartbeat"), std::string::npos) << lost.toString();
  EXPECT_EQ(cam->stats().losses, 1u);
}

TEST_F(LiveCameraTest, CountsFramesTheConsumerWasTooSlowFor) {
  AravisCameraOptions o = options();
  o.frame_rate_hz = 200;
  o.width_px = 64;
  o.height_px = 48;
  o.queue_capacity = 2;
  auto cam = openOwn(o);
  ASSERT_TRUE(cam);
  auto first = cam->waitFrame(milliseconds(3000));
  ASSERT_TRUE(first.isOk() && first->has_value());
  // Let ~40 frames arrive into a queue of 2.
  std::this_thread::sleep_for(milliseconds(200));
  auto next = cam->waitFrame(milliseconds(3000));
  ASSERT_TRUE(next.isOk() && next->has_value());
  const AravisCameraStats s = cam->stats();
  EXPECT_GT(s.queue_dropped, 0u);
  // The queue drops the oldest: the frame now delivered is recent, ids jumped over the dropped.
  EXPECT_GT((*next)->frame.frame_id, (*first)->frame.frame_id + 1);
  EXPECT_EQ(s.delivered, s.queue_dropped + 2 + cam->queued());
  EXPECT_EQ(s.frame_id_gaps, 0u) << "the camera itself dropped nothing";
}

// The fake camera drops 3 % of its GVSP packets and does not resend: frames arrive incomplete,
// or not at all when their leader packet was lost.
class LossyLiveCameraTest : public LiveCameraTest {
 protected:
  std::vector<std::string> fakeCameraArgs() const override { return {"-r", "30"}; }
};

TEST_F(LossyLiveCameraTest, CountsIncompleteAndMissingFrames) {
  AravisCameraOptions o = options();
  o.frame_rate_hz = 100;
  o.width_px = 256;
  o.height_px = 64;  // 12 packets a frame
  o.queue_capacity = 64;
  auto cam = openOwn(o);
  ASSERT_TRUE(cam);
  std::uint64_t last_id = 0, first_id = 0;
  for (int k = 0; k < 60; ++k) {
    auto f = cam->waitFrame(milliseconds(3000));
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    ASSERT_TRUE(f->has_value());
    EXPECT_EQ((*f)->frame.image.rows, 64) << "only complete frames are delivered";
    if (k > 0) {
      EXPECT_GT((*f)->frame.frame_id, last_id);
    } else {
      first_id = (*f)->frame.frame_id;
    }
    last_id = (*f)->frame.frame_id;
  }
  const AravisCameraStats s = cam->stats();
  EXPECT_GT(s.incomplete + s.frame_id_gaps, 0u);
  EXPECT_GT(s.missing_packets, 0u);
  // A frame whose leader was lost arrives with the invalid block id 0 or not at all: it is a
  // gap, never a 16-bit wrap (which would count ~65535 missing frames).
  EXPECT_LT(s.frame_id_gaps, s.delivered + s.incomplete);
  EXPECT_LT(last_id - first_id, 2 * (s.delivered + s.incomplete + s.frame_id_gaps));
  EXPECT_EQ(s.losses, 0u);
}

TEST_F(LiveCameraTest, OpenFailsCleanlyWhenNoCameraAnswers) {
  fake_->kill();
  const auto t = Clock::now();
  auto cam = AravisCamera::open(options());
  ASSERT_FALSE(cam.isOk());
  EXPECT_EQ(cam.status().code(), StatusCode::kUnavailable) << cam.status().toString();
  EXPECT_EQ(cam.status().field(), "device");
  EXPECT_LT(secondsSince(t), 10.0);
}

TEST_F(LiveCameraTest, StereoPairsTwoCamerasByTimestamp) {
  // The second camera is Aravis' in-process fake; both stamp frames from the host's real-time
  // clock, free-running at 20 Hz, so a pair is at most half a period (25 ms) apart.
  enableAravisFakeInterface();
  AravisStereoOptions so;
  so.left = options();
  so.left.name = "left";
  so.left.frame_rate_hz = 20;
  so.right.device = "Fake_1";
  so.right.name = "right";
  so.right.frame_rate_hz = 20;
  so.pairing.tolerance_ns = 26'000'000;
  auto rig = AravisStereoCamera::open(so);
  ASSERT_TRUE(rig.isOk()) << rig.status().toString();
  EXPECT_EQ((*rig)->left().settings().serial, fake_->serial());
  std::int64_t last_left = 0, last_right = 0;
  for (int k = 0; k < 8; ++k) {
    auto p = (*rig)->next();
    ASSERT_TRUE(p.isOk()) << p.status().toString();
    ASSERT_TRUE(p->has_value());
    const StereoFramePair& pair = **p;
    EXPECT_EQ(pair.left.camera, "left");
    EXPECT_EQ(pair.right.camera, "right");
    EXPECT_LE(std::llabs(pair.left.stamp_ns - pair.right.stamp_ns), so.pairing.tolerance_ns);
    if (k > 0) {
      EXPECT_GT(pair.left.stamp_ns, last_left);
      EXPECT_GT(pair.right.stamp_ns, last_right);
    }
    last_left = pair.left.stamp_ns;
    last_right = pair.right.stamp_ns;
  }
  EXPECT_GE((*rig)->pairer().pairedCount(), 8u);

  // A loss of one camera surfaces as that camera's kUnavailable.
  fake_->kill();
  Status st;
  const auto killed = Clock::now();
  while (secondsSince(killed) < 10) {
    auto p = (*rig)->next();
    if (!p) {
      st = p.status();
      break;
    }
  }
  EXPECT_EQ(st.code(), StatusCode::kUnavailable) << st.toString();
  EXPECT_EQ(st.message().rfind("left camera:", 0), 0u) << st.toString();
}

TEST_F(LiveCameraTest, RecordsADatasetThatReplaysIdentically) {
  AravisCameraOptions o = options();
  o.width_px = 200;
  o.height_px = 150;
  o.frame_rate_hz = 50;
  o.exposure_us = 3000;
  o.queue_capacity = 64;
  auto cam = openOwn(o);
  ASSERT_TRUE(cam);
  auto manifest = liveRecordingManifest({cam.get()});
  ASSERT_TRUE(manifest.isOk()) << manifest.status().toString();
  const fs::path dir = makeTempDir("record") / "dataset";
  auto writer = DatasetWriter::create(dir, *manifest);
  ASSERT_TRUE(writer.isOk()) << writer.status().toString();
  std::vector<Frame> written;
  LiveRecordLimits limits;
  limits.frames_per_camera = 10;
  limits.on_frame = [&](const Frame& f) {
    Frame copy = f;
    copy.image = f.image.clone();
    written.push_back(std::move(copy));
  };
  int progress_calls = 0;
  limits.progress = [&](const LiveRecordProgress&) { ++progress_calls; };
  auto summary = recordLive({cam.get()}, **writer, limits);
  ASSERT_TRUE(summary.isOk()) << summary.status().toString();
  ASSERT_TRUE((*writer)->close().isOk());
  EXPECT_EQ(summary->frames_written, std::vector<std::size_t>{10});
  EXPECT_GE(progress_calls, 1);
  ASSERT_EQ(written.size(), 10u);

  auto reader = DatasetReader::open(dir);
  ASSERT_TRUE(reader.isOk()) << reader.status().toString();
  ASSERT_EQ(reader->manifest().cameras.size(), 1u);
  EXPECT_EQ(reader->manifest().cameras[0].model.width_px, 200);
  EXPECT_EQ(reader->manifest().cameras[0].bit_depth, 8);
  bool serial_recorded = false;
  for (const auto& [k, v] : reader->manifest().metadata)
    if (k == "cam0.serial") serial_recorded = v == fake_->serial();
  EXPECT_TRUE(serial_recorded);
  ASSERT_EQ(reader->frames(0).size(), 10u);
  for (std::size_t k = 0; k < 10; ++k) {
    auto f = reader->readFrame(0, k);
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    EXPECT_EQ(f->stamp_ns, written[k].stamp_ns);
    EXPECT_EQ(f->frame_id, written[k].frame_id);
    ASSERT_EQ(f->image.size(), written[k].image.size());
    EXPECT_EQ(cv::norm(f->image, written[k].image, cv::NORM_INF), 0) << "frame " << k;
  }
  // Replay gives the same frames in the same order.
  auto replay = DatasetReplaySource::open(dir);
  ASSERT_TRUE(replay.isOk()) << replay.status().toString();
  for (std::size_t k = 0; k < 10; ++k) {
    auto f = (*replay)->next();
    ASSERT_TRUE(f.isOk() && f->has_value());
    EXPECT_EQ((*f)->camera, "cam0");
    EXPECT_EQ((*f)->stamp_ns, written[k].stamp_ns);
    EXPECT_EQ(cv::norm((*f)->image, written[k].image, cv::NORM_INF), 0) << "frame " << k;
  }
  auto end = (*replay)->next();
  ASSERT_TRUE(end.isOk());
  EXPECT_FALSE(end->has_value());
  fs::remove_all(dir.parent_path());
}

TEST_F(LiveCameraTest, RecordingGoesOnAcrossALossAndReconnect) {
  AravisCameraOptions o = options();
  o.width_px = 64;
  o.height_px = 48;
  o.frame_rate_hz = 50;
  o.queue_capacity = 64;
  auto cam = openOwn(o);
  ASSERT_TRUE(cam);
  auto manifest = liveRecordingManifest({cam.get()});
  ASSERT_TRUE(manifest.isOk()) << manifest.status().toString();
  const fs::path dir = makeTempDir("record_loss") / "dataset";
  auto writer = DatasetWriter::create(dir, *manifest);
  ASSERT_TRUE(writer.isOk()) << writer.status().toString();
  // Mid-recording the camera dies and comes back 300 ms later.
  std::string restart_error = "not restarted";
  std::thread chaos([&] {
    std::this_thread::sleep_for(milliseconds(500));
    fake_->kill();
    std::this_thread::sleep_for(milliseconds(300));
    restart_error = fake_->start();
  });
  LiveRecordLimits limits;
  limits.frames_per_camera = 60;
  auto summary = recordLive({cam.get()}, **writer, limits);
  chaos.join();
  ASSERT_EQ(restart_error, "");
  ASSERT_TRUE(summary.isOk()) << summary.status().toString();
  ASSERT_TRUE((*writer)->close().isOk());
  EXPECT_EQ(summary->losses, 1u);
  EXPECT_EQ(cam->stats().reconnects, 1u);
  auto reader = DatasetReader::open(dir);
  ASSERT_TRUE(reader.isOk()) << reader.status().toString();
  ASSERT_EQ(reader->frames(0).size(), 60u);  // the reader checked the stamps increase
  fs::remove_all(dir.parent_path());
}

TEST_F(LiveCameraTest, AditRecordCommandWritesADataset) {
  const fs::path dir = makeTempDir("cli");
  const fs::path out = dir / "dataset";
  const int rc = runProcess(
      {ADIT_CLI_PATH, "record", "--camera", kCameraAddress, "--name", "cam0", "--frames", "6",
       "--exposure-us", "3000", "--width", "160", "--height", "120", "--out", out.string()},
      dir / "log.txt", milliseconds(60000));
  const std::string log = readFile(dir / "log.txt");
  ASSERT_EQ(rc, 0) << log;
  EXPECT_NE(log.find("wrote 6 frames"), std::string::npos) << log;
  EXPECT_NE(log.find(fake_->serial()), std::string::npos) << log;
  auto reader = DatasetReader::open(out);
  ASSERT_TRUE(reader.isOk()) << reader.status().toString();
  ASSERT_EQ(reader->manifest().cameras.size(), 1u);
  ASSERT_EQ(reader->frames(0).size(), 6u);
  for (std::size_t k = 0; k < 6; ++k) {
    auto f = reader->readFrame(0, k);
    ASSERT_TRUE(f.isOk()) << f.status().toString();
    EXPECT_EQ(f->image.cols, 160);
    EXPECT_EQ(f->image.rows, 120);
    if (k > 0) {
      EXPECT_GT(f->stamp_ns, reader->frames(0)[k - 1].stamp_ns);
    }
  }
  bool exposure_recorded = false;
  for (const auto& [k, v] : reader->manifest().metadata)
    if (k == "cam0.exposure_us") exposure_recorded = v == "3000";
  EXPECT_TRUE(exposure_recorded);

  // Bad options are refused with a message naming them, writing nothing.
  const fs::path out2 = dir / "dataset2";
  const int rc2 = runProcess({ADIT_CLI_PATH, "record", "--camera", kCameraAddress, "--frames", "3",
                              "--exposure-us", "1e9", "--out", out2.string()},
                             dir / "log2.txt", milliseconds(60000));
  EXPECT_EQ(rc2, 2);
  EXPECT_NE(readFile(dir / "log2.txt").find("exposure_us"), std::string::npos)
      << readFile(dir / "log2.txt");
  EXPECT_FALSE(fs::exists(out2));
  fs::remove_all(dir);
}

}  // namespace
}  // namespace adit::tracking
