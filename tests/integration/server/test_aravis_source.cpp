// The "aravis" server-side source through a real aditd: two fake cameras -- an
// `arv-fake-gv-camera-0.8 -i 127.0.0.1` process (a real GigE Vision camera on loopback, reached
// by unicast at its address) as each rig's left camera and Aravis' in-process fake camera
// ("Fake_1", inside aditd) as the right one -- because only one GigE Vision camera can serve
// UDP 127.0.0.1:3956 at a time (test_live_camera.cpp), and no other loopback address is an
// interface address the fake GigE Vision camera can bind.
//
// What this can check: the run opens the cameras named in its config, frames arrive, are
// paired, counted and handed to the tracker (progress.frames_processed advances while the
// state is "running"); stop ends it and the count stops; a camera that is not there makes the
// run "failed" with an error naming that camera, and the server goes on serving; bad configs
// are 400 naming the field; a live run interrupted by kill -9 is "interrupted" after the
// restart (it is not resumed). What it cannot: the fake cameras serve a synthetic pattern (a
// moving gradient, different in the two cameras, unrelated to the calibration), so nothing can
// be said about tracking quality, depth or the mesh; frames are counted, not scored.
// Serial (RUN_SERIAL) with live_camera_tests: one fake GigE Vision camera per host.
#include "adit/api/map_service.hpp"

#include <fcntl.h>
#include <gtest/gtest.h>
#include <httplib.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstring>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <thread>

#include "adit/tracking/calibration.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "integration/server/json_client.hpp"
#include "integration/server/process.hpp"
#include "support/fake_gv_camera.hpp"

extern char** environ;

namespace adit::test {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using Clock = std::chrono::steady_clock;
using std::chrono::milliseconds;

constexpr int kWidthPx = 320, kHeightPx = 240;

// A calibration file (as `adit calibrate` writes it) for one rig of kWidthPx x kHeightPx
// cameras 0.12 m apart.
void writeCalibration(const fs::path& path) {
  tracking::CalibrationFile file;
  for (const char* name : {"left", "right"}) {
    tracking::CameraCalibration c;
    c.model.name = name;
    c.model.width_px = kWidthPx;
    c.model.height_px = kHeightPx;
    c.model.fx_px = c.model.fy_px = 300;
    c.model.cx_px = kWidthPx / 2.0;
    c.model.cy_px = kHeightPx / 2.0;
    file.cameras.push_back(c);
  }
  tracking::StereoRigCalibration rig;
  rig.name = "rig0";
  rig.left_camera = "left";
  rig.right_camera = "right";
  rig.T_L_R.translation() = Eigen::Vector3d(0.12, 0, 0);
  tracking::StereoRig stereo;
  stereo.left = file.cameras[0].model;
  stereo.right = file.cameras[1].model;
  stereo.T_L_R = rig.T_L_R;
  auto rect = tracking::computeRectification(stereo);
  ASSERT_TRUE(rect.isOk()) << rect.status().toString();
  rig.rectification = *rect;
  file.rigs.push_back(rig);
  ASSERT_TRUE(tracking::writeCalibrationFile(path, file).isOk());
}

class AravisSourceTest : public ::testing::Test {
 protected:
  void SetUp() override {
    camera_ = std::make_unique<FakeGvCamera>("ADITSRV" + std::to_string(::getpid() % 100000));
    const std::string err = camera_->start();
    ASSERT_EQ(err, "") << "the fake GigE Vision camera is needed for this test";
    writeCalibration(calibration());
    start();
  }

  void start() {
    server_ = std::make_unique<AditdProcess>();
    const std::string err =
        server_->start(data_.path(), {"--log-level", "info"}, tmp_.path() / "aditd.log");
    ASSERT_TRUE(err.empty()) << err;
    client_ = std::make_unique<httplib::Client>("127.0.0.1", server_->httpPort());
    client_->set_read_timeout(60);
  }

  fs::path calibration() const { return tmp_.path() / "calibration.yml"; }

  json post(const std::string& path, const json& body, int want) {
    return postJson(*client_, path, body, want);
  }
  json get(const std::string& path, int want = 200) { return getJson(*client_, path, want); }
  json waitRun(const std::string& path, const std::function<bool(const json&)>& done,
               std::chrono::seconds timeout) {
    return waitForRun(*client_, path, done, timeout);
  }

  // Left: the GigE Vision fake on 127.0.0.1; right: Aravis' in-process fake inside aditd.
  // Both free-run at 20 Hz stamped by the host clock: pairs are at most 25 ms apart.
  json aravisSource() const {
    return {{"kind", "aravis"},
            {"cameras", json::array({{{"left", "127.0.0.1"}, {"right", "Fake_1"}}})},
            {"calibration", calibration().string()},
            {"trigger", "free-run"},
            {"frame_rate_hz", 20},
            {"pairing_tolerance_ms", 26}};
  }

  TempDir tmp_{"adit-aravis-test"};
  TempDir data_{"adit-aravis-data"};
  std::unique_ptr<FakeGvCamera> camera_;
  std::unique_ptr<AditdProcess> server_;
  std::unique_ptr<httplib::Client> client_;
};

TEST_F(AravisSourceTest, FramesArriveAreCountedAndStopEndsTheRun) {
  post("/v1/maps", {{"name", "m"}, {"voxel_size_m", 0.05}, {"truncation_m", 0.15}}, 201);
  const json created = post("/v1/maps/m/runs", {{"name", "live"}, {"source", aravisSource()}}, 201);
  EXPECT_EQ(created["source"], "aravis");
  EXPECT_EQ(created["source_uri"], "aravis:127.0.0.1");
  EXPECT_EQ(created["source_config"]["cameras"][0]["right"], "Fake_1");
  EXPECT_EQ(created["source_config"]["trigger"], "free-run");
  EXPECT_EQ(created["progress"]["frames_total"], 0);  // a live source has no end

  // Frames arrive, are paired and go through the tracker: the count advances while running.
  json run = waitRun(
      "/v1/maps/m/runs/live",
      [](const json& r) {
        return r["progress"]["state"] == "failed" ||
               r["progress"]["frames_processed"].get<int>() >= 5;
      },
      std::chrono::seconds(60));
  ASSERT_EQ(run["progress"]["state"], "running") << run.dump();
  const int first = run["progress"]["frames_processed"].get<int>();
  EXPECT_GE(first, 5);
  EXPECT_EQ(
      run["progress"]["frames_tracked"].get<int>() + run["progress"]["frames_lost"].get<int>(),
      first - 1)
      << "every frame but the first (which initialises) is tracked or lost: " << run.dump();
  run = waitRun(
      "/v1/maps/m/runs/live",
      [&](const json& r) { return r["progress"]["frames_processed"].get<int>() > first; },
      std::chrono::seconds(30));
  EXPECT_GT(run["progress"]["frames_processed"].get<int>(), first) << run.dump();
  EXPECT_GT(run["progress"]["seconds"].get<double>(), 0.0);
  // Tracked frames went through the WAL like any other source's: one trajectory pose each.
  const json traj = get("/v1/maps/m/runs/live/trajectory");
  EXPECT_EQ(traj["poses"].size(), run["acked_batches"].get<std::size_t>());

  // For the log: what the tracker made of the synthetic pattern.
  std::cout << "live run after " << run["progress"]["seconds"] << " s: " << run["progress"].dump()
            << ", acked_batches " << run["acked_batches"] << "\n";

  // Stop: the state is "stopped" and the count no longer moves.
  const json stopped = post("/v1/maps/m/runs/live/stop", json::object(), 200);
  EXPECT_EQ(stopped["progress"]["state"], "stopped") << stopped.dump();
  const int at_stop = stopped["progress"]["frames_processed"].get<int>();
  std::this_thread::sleep_for(milliseconds(500));
  run = get("/v1/maps/m/runs/live");
  EXPECT_EQ(run["progress"]["frames_processed"].get<int>(), at_stop);
  EXPECT_EQ(run["progress"]["state"], "stopped");

  // max_frames ends a live run by itself ("finished").
  json limited = aravisSource();
  limited["max_frames"] = 3;
  post("/v1/maps/m/runs", {{"name", "three"}, {"source", limited}}, 201);
  run = waitRun(
      "/v1/maps/m/runs/three",
      [](const json& r) {
        const std::string st = r["progress"]["state"];
        return st == "finished" || st == "failed";
      },
      std::chrono::seconds(60));
  EXPECT_EQ(run["progress"]["state"], "finished") << run.dump();
  EXPECT_EQ(run["progress"]["frames_processed"], 3);
}

TEST_F(AravisSourceTest, AMissingCameraFailsTheRunNamingItAndTheServerGoesOn) {
  post("/v1/maps", {{"name", "m"}}, 201);
  json source = aravisSource();
  // Nothing answers GigE Vision at 127.0.0.9.
  source["cameras"][0]["left"] = "127.0.0.9";
  post("/v1/maps/m/runs", {{"name", "gone"}, {"source", source}}, 201);
  const json run = waitRun(
      "/v1/maps/m/runs/gone", [](const json& r) { return r["progress"]["state"] == "failed"; },
      std::chrono::seconds(60));
  ASSERT_EQ(run["progress"]["state"], "failed") << run.dump();
  const std::string error = run["progress"]["error"];
  EXPECT_NE(error.find("127.0.0.9"), std::string::npos) << error;
  EXPECT_NE(error.find("source.cameras[0].left"), std::string::npos) << error;
  EXPECT_EQ(run["progress"]["frames_processed"], 0);
  // The server still serves, and a good run starts next to the failed one.
  EXPECT_EQ(get("/healthz")["status"], "ok");
  post("/v1/maps/m/runs", {{"name", "ok"}, {"source", aravisSource()}}, 201);
  const json ok = waitRun(
      "/v1/maps/m/runs/ok",
      [](const json& r) {
        return r["progress"]["state"] == "failed" ||
               r["progress"]["frames_processed"].get<int>() >= 2;
      },
      std::chrono::seconds(60));
  EXPECT_EQ(ok["progress"]["state"], "running") << ok.dump();
  post("/v1/maps/m/runs/ok/stop", json::object(), 200);
}

TEST_F(AravisSourceTest, BadConfigsAre400NamingTheField) {
  post("/v1/maps", {{"name", "m"}}, 201);
  const auto expectField = [&](const json& source, const std::string& field) {
    const json e = post("/v1/maps/m/runs", {{"name", "bad"}, {"source", source}}, 400);
    ASSERT_TRUE(e.is_object() && e.contains("error")) << e.dump();
    EXPECT_EQ(e["error"]["field"], field) << e.dump();
  };
  json s = aravisSource();
  s.erase("cameras");
  expectField(s, "source.cameras");
  s = aravisSource();
  s["cameras"] = "127.0.0.1";
  expectField(s, "source.cameras");
  s = aravisSource();
  s["cameras"][0]["left"] = "";
  expectField(s, "source.cameras[0].left");
  s = aravisSource();
  s["cameras"][0].erase("right");
  expectField(s, "source.cameras[0].right");
  s = aravisSource();
  s["cameras"][0]["lens"] = "wide";
  expectField(s, "source.cameras[0].lens");
  s = aravisSource();
  s["cameras"][0]["right_name"] = "a b";
  expectField(s, "source.cameras[0].right_name");
  s = aravisSource();
  s["trigger"] = "sometimes";
  expectField(s, "source.trigger");
  s = aravisSource();
  s["pairing_tolerance_ms"] = -1;
  expectField(s, "source.pairing_tolerance_ms");
  s = aravisSource();
  s.erase("calibration");
  expectField(s, "source.calibration");
  s = aravisSource();
  s["calibration"] = (tmp_.path() / "none.yml").string();
  expectField(s, "source.calibration");
  s = aravisSource();
  s["cameras"].push_back({{"left", "127.0.0.2"}, {"right", "127.0.0.3"}});
  expectField(s, "source.cameras");  // two rigs, the calibration has one
  get("/v1/maps/m/runs/bad", 404);
}

TEST_F(AravisSourceTest, ALiveRunKilledWithTheServerIsInterruptedAfterTheRestart) {
  post("/v1/maps", {{"name", "m"}}, 201);
  post("/v1/maps/m/runs", {{"name", "live"}, {"source", aravisSource()}}, 201);
  const json run = waitRun(
      "/v1/maps/m/runs/live",
      [](const json& r) {
        return r["progress"]["state"] == "failed" ||
               r["progress"]["frames_processed"].get<int>() >= 2;
      },
      std::chrono::seconds(60));
  ASSERT_EQ(run["progress"]["state"], "running") << run.dump();
  server_->signal(SIGKILL);
  ASSERT_TRUE(server_->wait(std::chrono::seconds(30)).has_value());
  start();
  const json after = get("/v1/maps/m/runs/live");
  EXPECT_EQ(after["progress"]["state"], "interrupted") << after.dump();
  EXPECT_NE(after["progress"]["error"].get<std::string>().find("not resumed"), std::string::npos)
      << after.dump();
}

}  // namespace
}  // namespace adit::test
