// Durability of aditd under SIGKILL: a client posts batches as fast as the server takes them and
// records every acknowledgement; the server is killed at a random moment and restarted on the
// same data directory. Every acknowledged batch must be there (DESIGN.md "Durability": a crash
// loses nothing acknowledged), and the recovered mesh must equal the mesh that the facade, in
// this process and in a fresh directory, fuses from exactly the batches the server holds.
// Eigen (via the api headers) before httplib.h: a macro from httplib's system headers breaks
// Eigen's product kernels when the order is reversed.
#include "adit/api/map_service.hpp"

#include <gtest/gtest.h>
#include <httplib.h>
#include <signal.h>

#include <algorithm>
#include <atomic>
#include <fstream>
#include <mutex>
#include <nlohmann/json.hpp>
#include <random>
#include <thread>

#include "adit/mapping/mesh_io.hpp"
#include "adit/v1/measurements.pb.h"
#include "integration/server/process.hpp"

namespace adit::test {
namespace {

using nlohmann::json;

constexpr int kMeasurementsPerBatch = 4;
constexpr int kGrid = 30;  // points per measurement: kGrid^2

// Batch k: kMeasurementsPerBatch scans of a corrugated wall about 1 m in front of a sensor that
// moves along x. Deterministic in k.
api::IngestRequest makeBatch(int k) {
  api::IngestRequest r;
  r.map = "m1";
  r.run = "r1";
  for (int i = 0; i < kMeasurementsPerBatch; ++i) {
    api::Measurement m;
    m.kind = api::Measurement::Kind::kPoints;
    m.view_id = static_cast<api::ViewId>(k * kMeasurementsPerBatch + i + 1);
    m.stamp_ns = static_cast<std::int64_t>(m.view_id) * 1'000'000;
    m.T_W_S(0, 3) = 0.003 * (k * kMeasurementsPerBatch + i);
    m.T_W_S(1, 3) = 0.05 * std::sin(0.1 * k);
    for (int a = 0; a < kGrid; ++a) {
      for (int b = 0; b < kGrid; ++b) {
        const float x = -0.3f + 0.02f * static_cast<float>(a);
        const float y = -0.3f + 0.02f * static_cast<float>(b);
        const float z = 1.0f + 0.05f * std::sin(6.0f * x) * std::cos(5.0f * y);
        m.points.points_S.emplace_back(x, y, z);
      }
    }
    m.points.sigma_m = {0.002f};
    r.measurements.push_back(std::move(m));
  }
  return r;
}

// The wire form of a points-only batch (written here independently of the server's decoder).
std::string toProtobufBody(const api::IngestRequest& r) {
  adit::v1::IngestRequest msg;
  for (const auto& m : r.measurements) {
    auto* pm = msg.add_measurements();
    pm->set_view_id(m.view_id);
    pm->set_stamp_ns(m.stamp_ns);
    for (int row = 0; row < 4; ++row) {
      for (int col = 0; col < 4; ++col) pm->add_t_w_s(m.T_W_S(row, col));
    }
    auto* pts = pm->mutable_points();
    for (int c = 0; c < 3; ++c) pts->add_origin_s(m.points.origin_S[c]);
    for (const auto& p : m.points.points_S) {
      pts->add_points_s(p.x());
      pts->add_points_s(p.y());
      pts->add_points_s(p.z());
    }
    for (float s : m.points.sigma_m) pts->add_sigma_m(s);
  }
  return msg.SerializeAsString();
}

std::vector<std::array<float, 3>> sortedVertices(const mapping::TriangleMesh& mesh) {
  std::vector<std::array<float, 3>> v;
  for (const auto& p : mesh.vertices_W) v.push_back({p.x(), p.y(), p.z()});
  std::sort(v.begin(), v.end());
  return v;
}

StatusOr<mapping::TriangleMesh> parsePly(const std::string& bytes, const std::filesystem::path& p) {
  std::ofstream(p, std::ios::binary) << bytes;
  return mapping::readPly(p.string());
}

TEST(AditdDurability, KillNineDuringHeavyIngestLosesNothingAcked) {
  TempDir tmp("adit-durability");
  const auto data = tmp.path() / "data";
  const auto log = tmp.path() / "aditd.log";
  std::filesystem::create_directories(data);
  auto server = std::make_unique<AditdProcess>();
  ASSERT_EQ(server->start(data, {}, log), "");
  {
    httplib::Client cli("127.0.0.1", server->httpPort());
    auto m = cli.Post("/v1/maps", R"({"name": "m1", "voxel_size_m": 0.02, "truncation_m": 0.06})",
                      "application/json");
    ASSERT_TRUE(m);
    ASSERT_EQ(m->status, 201) << m->body;
    auto r = cli.Post("/v1/maps/m1/runs", R"({"name": "r1"})", "application/json");
    ASSERT_TRUE(r);
    ASSERT_EQ(r->status, 201) << r->body;
  }

  constexpr int kMaxBatches = 600;
  std::vector<std::string> bodies;
  for (int k = 0; k < kMaxBatches; ++k) bodies.push_back(toProtobufBody(makeBatch(k)));

  const unsigned seed = std::random_device{}();
  std::mt19937 rng(seed);
  const int kill_after_acks = std::uniform_int_distribution<int>(20, 120)(rng);
  SCOPED_TRACE("seed " + std::to_string(seed) + ", kill after " + std::to_string(kill_after_acks) +
               " acks");

  std::mutex mu;
  std::vector<std::uint64_t> acked;  // acked_seq of batch k at index k
  std::atomic<int> sent{0};          // batches whose request was started
  std::atomic<int> acked_count{0};
  std::atomic<bool> done{false};
  std::thread client([&] {
    httplib::Client cli("127.0.0.1", server->httpPort());
    cli.set_read_timeout(std::chrono::seconds(30));
    for (int k = 0; k < kMaxBatches;) {
      sent = k + 1;
      auto res = cli.Post("/v1/maps/m1/runs/r1/measurements", bodies[static_cast<std::size_t>(k)],
                          "application/x-protobuf");
      if (!res) break;           // the server is gone
      if (res->status == 429) {  // backpressure: not acked, retry the same batch
        std::this_thread::sleep_for(std::chrono::milliseconds(5));
        continue;
      }
      if (res->status != 200) {
        ADD_FAILURE() << "batch " << k << ": HTTP " << res->status << " " << res->body;
        break;
      }
      const auto j = json::parse(res->body);
      {
        std::lock_guard lock(mu);
        acked.push_back(j["acked_seq"].get<std::uint64_t>());
      }
      ++acked_count;
      ++k;
    }
    done = true;
  });
  while (acked_count < kill_after_acks && !done) {
    std::this_thread::sleep_for(std::chrono::microseconds(200));
  }
  // Kill in the middle of the next request (or right after an ack), with no warning.
  std::this_thread::sleep_for(
      std::chrono::microseconds(std::uniform_int_distribution<int>(0, 3000)(rng)));
  server->signal(SIGKILL);
  EXPECT_EQ(server->wait(std::chrono::seconds(10)), 128 + SIGKILL);
  client.join();
  ASSERT_GE(static_cast<int>(acked.size()), std::min(kill_after_acks, kMaxBatches));
  ASSERT_LT(static_cast<int>(acked.size()), kMaxBatches)
      << "the server was not killed during ingest";
  // One map, one run, one client in order: batch k has seq k + 1.
  for (std::size_t k = 0; k < acked.size(); ++k) ASSERT_EQ(acked[k], k + 1);
  const std::uint64_t last_acked = acked.back();

  // Restart on the same directory.
  server = std::make_unique<AditdProcess>();
  ASSERT_EQ(server->start(data, {}, log), "");
  httplib::Client cli("127.0.0.1", server->httpPort());
  auto run = cli.Get("/v1/maps/m1/runs/r1");
  ASSERT_TRUE(run);
  ASSERT_EQ(run->status, 200) << run->body;
  const auto run_json = json::parse(run->body);
  const std::uint64_t recovered = run_json["acked_seq"].get<std::uint64_t>();
  EXPECT_GE(recovered, last_acked);
  // At most the batch in flight at the kill may have made it to the WAL without its ack.
  EXPECT_LE(recovered, static_cast<std::uint64_t>(sent.load()));
  EXPECT_EQ(run_json["acked_measurements"].get<std::uint64_t>(), recovered * kMeasurementsPerBatch);
  auto mesh = cli.Get("/v1/maps/m1/mesh?format=ply&wait_seq=" + std::to_string(recovered));
  ASSERT_TRUE(mesh);
  ASSERT_EQ(mesh->status, 200) << mesh->body;

  // The reference: the facade in this process, fresh directory, exactly batches 1..recovered.
  std::string reference_bytes;
  {
    api::ServiceConfig cfg;
    cfg.storage_dir = (tmp.path() / "reference").string();
    auto service = api::MapService::open(cfg);
    ASSERT_TRUE(service.isOk()) << service.status().toString();
    api::CreateMapRequest cm;
    cm.name = "m1";
    cm.config.voxel_size_m = 0.02;
    cm.config.truncation_m = 0.06;
    ASSERT_TRUE((*service)->createMap(cm).isOk());
    api::CreateRunRequest cr;
    cr.map = "m1";
    cr.name = "r1";
    ASSERT_TRUE((*service)->createRun(cr).isOk());
    for (std::uint64_t k = 0; k < recovered; ++k) {
      while (true) {
        auto ack = (*service)->ingest(makeBatch(static_cast<int>(k)));
        if (!ack && ack.status().code() == StatusCode::kResourceExhausted) {
          std::this_thread::sleep_for(std::chrono::milliseconds(5));
          continue;
        }
        ASSERT_TRUE(ack.isOk()) << ack.status().toString();
        ASSERT_EQ(ack->acked_seq, k + 1);
        break;
      }
    }
    ASSERT_TRUE((*service)->waitFused("m1", recovered, std::chrono::seconds(60)).isOk());
    api::MeshRequest mr;
    mr.map = "m1";
    auto ref = (*service)->mesh(mr);
    ASSERT_TRUE(ref.isOk()) << ref.status().toString();
    reference_bytes = ref->bytes;
  }
  auto got = parsePly(mesh->body, tmp.path() / "recovered.ply");
  auto want = parsePly(reference_bytes, tmp.path() / "reference.ply");
  ASSERT_TRUE(got.isOk()) << got.status().toString();
  ASSERT_TRUE(want.isOk()) << want.status().toString();
  ASSERT_GT(want->vertexCount(), 0u);
  EXPECT_EQ(got->vertexCount(), want->vertexCount());
  EXPECT_EQ(got->triangleCount(), want->triangleCount());
  const auto a = sortedVertices(*got);
  const auto b = sortedVertices(*want);
  if (a.size() == b.size()) {
    float max_diff = 0;
    for (std::size_t i = 0; i < a.size(); ++i) {
      for (int c = 0; c < 3; ++c) max_diff = std::max(max_diff, std::abs(a[i][c] - b[i][c]));
    }
    EXPECT_LE(max_diff, 1e-6f);
  }
  // Replaying the WAL fuses the same batches in the same order: the same bytes.
  EXPECT_TRUE(mesh->body == reference_bytes) << "recovered PLY differs from the reference";
  RecordProperty("acked_before_kill", static_cast<int>(last_acked));
  RecordProperty("recovered_seq", static_cast<int>(recovered));
  RecordProperty("ply_bytes_identical", mesh->body == reference_bytes ? 1 : 0);
  server->signal(SIGTERM);
  EXPECT_EQ(server->wait(std::chrono::seconds(30)), 0);
}

}  // namespace
}  // namespace adit::test
