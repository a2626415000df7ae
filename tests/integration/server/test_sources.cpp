// Server-side survey sources through a real aditd: a short simulator run (a few frame sets of
// the simulated tunnel, rendered, tracked by the visual odometry against the map and ingested
// through the WAL inside aditd), its progress, mesh, trajectory and drift; the figures survive
// a restart (they come from the WAL); a replay of a recorded dataset; SIGTERM stops a running
// source gracefully; bad source configs are 400 naming the field.
// Eigen (via the api headers) before httplib.h (see test_aditd.cpp).
#include "adit/api/map_service.hpp"

#include <gtest/gtest.h>
#include <httplib.h>
#include <signal.h>

#include <chrono>
#include <iostream>
#include <nlohmann/json.hpp>
#include <thread>

#include "adit/tracking/sources/sim/simulator.hpp"
#include "integration/server/json_client.hpp"
#include "integration/server/process.hpp"

namespace adit::test {
namespace {

using nlohmann::json;
using Clock = std::chrono::steady_clock;

class SourcesTest : public ::testing::Test {
 protected:
  void SetUp() override { start(); }

  void start() {
    server_ = std::make_unique<AditdProcess>();
    const std::string err =
        server_->start(data_.path(), {"--log-level", "info", "--scenes", ADIT_SHARED_DATA_DIR},
                       tmp_.path() / "aditd.log");
    ASSERT_TRUE(err.empty()) << err;
    client_ = std::make_unique<httplib::Client>("127.0.0.1", server_->httpPort());
    client_->set_read_timeout(120);
  }

  json post(const std::string& path, const json& body, int want) {
    return postJson(*client_, path, body, want);
  }
  json get(const std::string& path, int want = 200) { return getJson(*client_, path, want); }

  json waitRun(const std::string& path, const std::function<bool(const json&)>& done,
               std::chrono::seconds timeout) {
    return waitForRun(*client_, path, done, timeout);
  }

  std::size_t triangles(const std::string& map, std::uint64_t wait_seq) {
    auto r =
        client_->Get("/v1/maps/" + map + "/mesh?format=ply&wait_seq=" + std::to_string(wait_seq));
    EXPECT_TRUE(r && r->status == 200);
    if (!r) return 0;
    return std::stoul(r->get_header_value("X-Adit-Triangle-Count", 0).empty()
                          ? "0"
                          : r->get_header_value("X-Adit-Triangle-Count", 0));
  }

  void createMap(const std::string& name) {
    // 002 Sect. III's voxels; stereo weights of the simulated rigs.
    post("/v1/maps", {{"name", name}, {"voxel_size_m", 0.0625}, {"truncation_m", 0.25}}, 201);
  }

  static json simulatorSource(int frames) {
    return {{"kind", "simulator"},  {"scene", "tunnel"}, {"motion", "out"},
            {"speed_m_per_s", 0.4}, {"width_px", 640},   {"height_px", 512},
            {"max_frames", frames}, {"max_depth_m", 8.0}};
  }

  TempDir tmp_{"adit-sources-test"};
  TempDir data_{"adit-sources-data"};
  std::unique_ptr<AditdProcess> server_;
  std::unique_ptr<httplib::Client> client_;
};

TEST_F(SourcesTest, BadSourceConfigsAre400NamingTheField) {
  createMap("m");
  const auto expectField = [&](const json& source, int status, const std::string& field) {
    const json e = post("/v1/maps/m/runs", {{"name", "bad"}, {"source", source}}, status);
    ASSERT_TRUE(e.is_object() && e.contains("error")) << e.dump();
    EXPECT_EQ(e["error"]["field"], field) << e.dump();
  };
  json s = simulatorSource(3);
  s["speed_m_per_s"] = -1;
  expectField(s, 400, "source.speed_m_per_s");
  s = simulatorSource(3);
  s["width_px"] = 10;
  expectField(s, 400, "source.width_px");
  s = simulatorSource(3);
  s["scene"] = "no-such-scene";
  expectField(s, 400, "source.scene");
  s = simulatorSource(3);
  s["bogus"] = 1;
  expectField(s, 400, "source.bogus");
  s = simulatorSource(3);
  s["speed_m_per_s"] = "fast";
  expectField(s, 400, "source.speed_m_per_s");
  expectField({{"kind", "replay"}}, 400, "source.dataset");
  expectField({{"kind", "replay"}, {"dataset", (tmp_.path() / "none").string()}}, 400,
              "source.dataset");
  expectField({{"kind", "lidar"}}, 400, "source.kind");
  expectField({{"scene", "tunnel"}}, 400, "source.kind");
  // Live cameras need cameras (test_aravis_source.cpp checks the rest of their config).
  expectField({{"kind", "aravis"}}, 400, "source.cameras");
  // Nothing was created by the rejected requests.
  get("/v1/maps/m/runs/bad", 404);
}

TEST_F(SourcesTest, SimulatorRunTracksFusesAndReportsDrift) {
  createMap("m");
  constexpr int kFrames = 6;
  const json created =
      post("/v1/maps/m/runs", {{"name", "sim"}, {"source", simulatorSource(kFrames)}}, 201);
  EXPECT_EQ(created["source"], "simulator");
  EXPECT_EQ(created["source_config"]["scene"], "tunnel");
  EXPECT_EQ(created["progress"]["frames_total"], kFrames);

  // The run advances: the first frame's batch, then the rest.
  json run = waitRun(
      "/v1/maps/m/runs/sim", [](const json& r) { return r["fused_batches"].get<int>() >= 1; },
      std::chrono::seconds(120));
  ASSERT_GE(run["fused_batches"].get<int>(), 1) << run.dump();
  const std::size_t first_triangles = triangles("m", run["fused_seq"].get<std::uint64_t>());
  run = waitRun(
      "/v1/maps/m/runs/sim",
      [](const json& r) {
        const std::string st = r["progress"]["state"];
        return st == "finished" || st == "failed";
      },
      std::chrono::seconds(240));
  ASSERT_EQ(run["progress"]["state"], "finished") << run.dump();
  EXPECT_EQ(run["progress"]["frames_processed"], kFrames);
  const int tracked = run["progress"]["frames_tracked"].get<int>();
  EXPECT_GE(tracked, kFrames - 2) << run.dump();
  // One batch per fused frame (the first frame and every tracked one), each with both rigs.
  const int batches = run["acked_batches"].get<int>();
  EXPECT_EQ(batches, kFrames - run["progress"]["frames_lost"].get<int>());
  EXPECT_EQ(run["acked_measurements"].get<int>(), 2 * batches);

  // The mesh grew as the vehicle drove on.
  const std::size_t last_triangles = triangles("m", run["acked_seq"].get<std::uint64_t>());
  EXPECT_GT(first_triangles, 0u);
  EXPECT_GT(last_triangles, first_triangles);

  // Trajectory: the tracker's body poses with their tracking figures.
  const json traj = get("/v1/maps/m/runs/sim/trajectory");
  ASSERT_EQ(traj["poses"].size(), static_cast<std::size_t>(batches));
  for (const auto& p : traj["poses"]) {
    ASSERT_TRUE(p.contains("tracking")) << p.dump();
    EXPECT_FALSE(p["covariance"].is_null());
    const double inl = p["tracking"]["inlier_ratio"];
    EXPECT_GE(inl, 0.0);
    EXPECT_LE(inl, 1.0);
    EXPECT_TRUE(p["tracking"]["position_error_m"].is_number());
  }
  // The vehicle drives forward: x/y move, the poses are not all the same.
  const auto& p0 = traj["poses"].front()["T_W_S"];
  const auto& pn = traj["poses"].back()["T_W_S"];
  const double moved = std::hypot(pn[3].get<double>() - p0[3].get<double>(),
                                  pn[7].get<double>() - p0[7].get<double>());
  EXPECT_GT(moved, 0.1);

  // Drift: distance, predicted sigma, switches, inlier ratio, the measured error (the
  // simulator knows the truth), a point per tracked pose.
  const json drift = get("/v1/maps/m/runs/sim/drift");
  EXPECT_NEAR(drift["distance_travelled_m"].get<double>(), moved, 0.3) << drift.dump();
  EXPECT_GT(drift["sigma_position_m"].get<double>(), 0.0);
  EXPECT_TRUE(drift["reference_switches"].is_number());
  EXPECT_GT(drift["mean_inlier_ratio"].get<double>(), 0.0);
  ASSERT_TRUE(drift["measured_error_m"].is_number()) << drift.dump();
  // A few frames of tracking stay within decimetres of the truth.
  EXPECT_LT(drift["measured_error_m"].get<double>(), 0.3);
  EXPECT_EQ(drift["points"].size(), static_cast<std::size_t>(batches));
  EXPECT_EQ(drift["progress"]["state"], "finished");

  // Everything came through the WAL: a restart reports the same trajectory and drift.
  server_->signal(SIGTERM);
  ASSERT_EQ(server_->wait(std::chrono::seconds(30)), 0);
  start();
  const json traj2 = get("/v1/maps/m/runs/sim/trajectory");
  EXPECT_EQ(traj2["poses"], traj["poses"]);
  const json drift2 = get("/v1/maps/m/runs/sim/drift");
  EXPECT_EQ(drift2["measured_error_m"], drift["measured_error_m"]);
  EXPECT_EQ(drift2["reference_switches"], drift["reference_switches"]);
  EXPECT_EQ(drift2["progress"]["state"], "finished");  // ended for good: not resumed
  EXPECT_EQ(drift2["progress"]["resumes"], 0);
  EXPECT_EQ(triangles("m", run["acked_seq"].get<std::uint64_t>()), last_triangles);
}

// A replay source over a recorded survey dataset (written by the simulator, as `adit simulate`
// does): tracked inside aditd like the simulator, scored against the dataset's poses.csv.
TEST_F(SourcesTest, ReplayRunOfARecordedDataset) {
  tracking::sim::SimulationConfig sim;
  sim.scene = "tunnel";
  sim.motion = "out";
  sim.out_dir = tmp_.path() / "dataset";
  sim.data_dir = ADIT_SHARED_DATA_DIR;
  sim.max_frames = 5;
  sim.vehicle.width_px = 640;
  sim.vehicle.height_px = 512;
  ASSERT_TRUE(tracking::sim::runSimulation(sim).isOk());
  createMap("m");
  const json created = post(
      "/v1/maps/m/runs",
      {{"name", "rec"}, {"source", {{"kind", "replay"}, {"dataset", sim.out_dir.string()}}}}, 201);
  EXPECT_EQ(created["source_uri"], sim.out_dir.string());
  EXPECT_EQ(created["progress"]["frames_total"], 5);
  const json run = waitRun(
      "/v1/maps/m/runs/rec",
      [](const json& r) {
        const std::string st = r["progress"]["state"];
        return st == "finished" || st == "failed";
      },
      std::chrono::seconds(240));
  ASSERT_EQ(run["progress"]["state"], "finished") << run.dump();
  EXPECT_EQ(run["progress"]["frames_processed"], 5);
  EXPECT_GE(run["acked_batches"].get<int>(), 3);
  const json drift = get("/v1/maps/m/runs/rec/drift");
  ASSERT_TRUE(drift["measured_error_m"].is_number()) << drift.dump();  // from poses.csv
  EXPECT_LT(drift["measured_error_m"].get<double>(), 0.3);
  EXPECT_GT(drift["distance_travelled_m"].get<double>(), 0.05);
  EXPECT_EQ(drift["points"].size(), run["acked_batches"].get<std::size_t>());
}

TEST_F(SourcesTest, SigtermStopsARunningSourceAndStopEndsOne) {
  createMap("m");
  post("/v1/maps/m/runs", {{"name", "long"}, {"source", simulatorSource(500)}}, 201);
  json run = waitRun(
      "/v1/maps/m/runs/long", [](const json& r) { return r["fused_batches"].get<int>() >= 1; },
      std::chrono::seconds(120));
  ASSERT_GE(run["fused_batches"].get<int>(), 1) << run.dump();
  // POST .../stop ends the source; the run stays.
  post("/v1/maps/m/runs", {{"name", "second"}, {"source", simulatorSource(500)}}, 201);
  const json stopped = post("/v1/maps/m/runs/second/stop", json::object(), 200);
  EXPECT_EQ(stopped["progress"]["state"], "stopped") << stopped.dump();

  // SIGTERM with a source still running: aditd stops it and exits 0 ...
  server_->signal(SIGTERM);
  EXPECT_EQ(server_->wait(std::chrono::seconds(60)), 0);
  start();
  // ... and resumes it at the next start, after its last acknowledged frame set; the run
  // stopped by POST .../stop stays stopped.
  run = get("/v1/maps/m/runs/long");
  const int before = run["acked_batches"].get<int>();
  EXPECT_LT(before, 500);
  EXPECT_EQ(run["progress"]["resumes"], 1) << run.dump();
  EXPECT_EQ(get("/v1/maps/m/runs/second")["progress"]["state"], "stopped");
  run = waitRun(
      "/v1/maps/m/runs/long",
      [&](const json& r) {
        return r["progress"]["state"] == "failed" || r["acked_batches"].get<int>() > before + 1;
      },
      std::chrono::seconds(120));
  EXPECT_EQ(run["progress"]["state"], "running") << run.dump();
  EXPECT_GT(run["acked_batches"].get<int>(), before + 1);
  const json stopped_long = post("/v1/maps/m/runs/long/stop", json::object(), 200);
  const json traj = get("/v1/maps/m/runs/long/trajectory");
  EXPECT_EQ(traj["poses"].size(), stopped_long["acked_batches"].get<std::size_t>());
  for (std::size_t i = 1; i < traj["poses"].size(); ++i)
    EXPECT_GT(traj["poses"][i]["stamp_ns"].get<std::int64_t>(),
              traj["poses"][i - 1]["stamp_ns"].get<std::int64_t>())
        << "pose " << i << ": a frame set was ingested twice";
}

// kill -9 in the middle of a simulator run: the restarted aditd resumes the source from the
// frame set after the last acknowledged one, the tracker re-seeded from that frame's pose and
// covariance. Every frame set of the route ends up in the run exactly once (none twice, none
// skipped, bar frames the tracker loses), tracking goes on as well as before the crash, and
// the accumulated covariance carries on from where it was.
TEST_F(SourcesTest, Kill9DuringASimulatorRunResumesAfterTheLastAckedFrame) {
  createMap("m");
  constexpr int kFrames = 14;
  post("/v1/maps/m/runs", {{"name", "sim"}, {"source", simulatorSource(kFrames)}}, 201);
  json run = waitRun(
      "/v1/maps/m/runs/sim",
      [](const json& r) {
        return r["progress"]["state"] != "running" && r["progress"]["state"] != "starting"
                   ? true
                   : r["acked_batches"].get<int>() >= 5;
      },
      std::chrono::seconds(240));
  ASSERT_EQ(run["progress"]["state"], "running") << run.dump();
  server_->signal(SIGKILL);
  ASSERT_TRUE(server_->wait(std::chrono::seconds(30)).has_value());
  start();
  const json traj_before = get("/v1/maps/m/runs/sim/trajectory");
  const std::size_t acked_before = traj_before["poses"].size();
  ASSERT_GE(acked_before, 5u);
  ASSERT_LT(acked_before, static_cast<std::size_t>(kFrames)) << "the run ended before the kill";

  run = waitRun(
      "/v1/maps/m/runs/sim",
      [](const json& r) {
        const std::string st = r["progress"]["state"];
        return st == "finished" || st == "failed" || st == "interrupted";
      },
      std::chrono::seconds(240));
  ASSERT_EQ(run["progress"]["state"], "finished") << run.dump();
  EXPECT_EQ(run["progress"]["resumes"], 1);
  EXPECT_EQ(run["progress"]["frames_processed"], kFrames) << run.dump();

  const json traj = get("/v1/maps/m/runs/sim/trajectory");
  const auto& poses = traj["poses"];
  // The poses acked before the crash are untouched; the resumed ones follow, each frame set
  // once, in order.
  ASSERT_GT(poses.size(), acked_before);
  for (std::size_t i = 0; i < acked_before; ++i) EXPECT_EQ(poses[i], traj_before["poses"][i]);
  for (std::size_t i = 1; i < poses.size(); ++i)
    EXPECT_GT(poses[i]["stamp_ns"].get<std::int64_t>(),
              poses[i - 1]["stamp_ns"].get<std::int64_t>())
        << "pose " << i;
  EXPECT_GE(poses.size(), static_cast<std::size_t>(kFrames - 2)) << "frames skipped or lost";
  // At 7 frames/s the resumed first frame set is one period after the seed.
  const std::int64_t gap = poses[acked_before]["stamp_ns"].get<std::int64_t>() -
                           poses[acked_before - 1]["stamp_ns"].get<std::int64_t>();
  const std::int64_t period =
      poses[1]["stamp_ns"].get<std::int64_t>() - poses[0]["stamp_ns"].get<std::int64_t>();
  EXPECT_EQ(gap, period);
  // The covariance carries on: the first resumed pose is at least as uncertain as the seed.
  const auto trace3 = [](const json& p) {
    return p["covariance"][0].get<double>() + p["covariance"][7].get<double>() +
           p["covariance"][14].get<double>();
  };
  EXPECT_GE(trace3(poses[acked_before]), 0.99 * trace3(poses[acked_before - 1]));
  // Tracking after the resume is as good as before: within decimetres of the truth.
  for (std::size_t i = acked_before; i < poses.size(); ++i) {
    EXPECT_LT(poses[i]["tracking"]["position_error_m"].get<double>(), 0.3) << "pose " << i;
    EXPECT_GT(poses[i]["tracking"]["inlier_ratio"].get<double>(), 0.5) << "pose " << i;
  }
  const json drift = get("/v1/maps/m/runs/sim/drift");
  EXPECT_LT(drift["measured_error_m"].get<double>(), 0.3) << drift.dump();
  std::cout << "killed after " << acked_before << " acked frame sets; " << poses.size()
            << " in the run after the resume; seed error "
            << poses[acked_before - 1]["tracking"]["position_error_m"] << " m, first resumed "
            << poses[acked_before]["tracking"]["position_error_m"] << " m, last "
            << poses.back()["tracking"]["position_error_m"] << " m; seed sigma^2 trace "
            << trace3(poses[acked_before - 1]) << ", first resumed " << trace3(poses[acked_before])
            << "\n";
}

}  // namespace
}  // namespace adit::test
