// Integration tests of aditd: a real server process on 127.0.0.1 (ports picked by the kernel),
// driven with curl (a real, independent HTTP client) and httplib::Client.
// Eigen (via the api headers) before httplib.h: a macro from httplib's system headers breaks
// Eigen's product kernels when the order is reversed.
#include "adit/api/map_service.hpp"

#include <gtest/gtest.h>
#include <httplib.h>
#include <signal.h>

#include <atomic>
#include <cmath>
#include <cstring>
#include <fstream>
#include <nlohmann/json.hpp>
#include <random>
#include <sstream>
#include <thread>

#include "adit/mapping/mesh_io.hpp"
#include "adit/v1/map_service.pb.h"
#include "adit/v1/measurements.pb.h"
#include "integration/server/process.hpp"

namespace adit::test {
namespace {

using nlohmann::json;

struct CurlResult {
  int http_status = 0;
  std::string body;
  std::string headers;
  std::string header(const std::string& name) const {
    std::istringstream in(headers);
    std::string line;
    std::string lower_name = name;
    for (auto& c : lower_name) c = static_cast<char>(std::tolower(c));
    while (std::getline(in, line)) {
      const auto colon = line.find(':');
      if (colon == std::string::npos) continue;
      std::string key = line.substr(0, colon);
      for (auto& c : key) c = static_cast<char>(std::tolower(c));
      if (key == lower_name) {
        std::string v = line.substr(colon + 1);
        while (!v.empty() && (v.front() == ' ')) v.erase(v.begin());
        while (!v.empty() && (v.back() == '\r' || v.back() == '\n')) v.pop_back();
        return v;
      }
    }
    return {};
  }
  json bodyJson() const { return json::parse(body, nullptr, false); }
};

// Runs curl; `data` (if any) is written to a file and sent as the body.
CurlResult curl(const TempDir& tmp, const std::string& method, const std::string& url,
                const std::string& data = {}, const std::vector<std::string>& headers = {}) {
  static std::atomic<int> counter{0};
  const int n = counter++;
  const auto body_path = tmp.path() / ("curl-body-" + std::to_string(n));
  const auto head_path = tmp.path() / ("curl-head-" + std::to_string(n));
  const auto data_path = tmp.path() / ("curl-data-" + std::to_string(n));
  std::vector<std::string> args = {
      "curl", "-sS",         "-X", method, "-o", body_path.string(), "-D", head_path.string(),
      "-w",   "%{http_code}"};
  for (const auto& h : headers) {
    args.push_back("-H");
    args.push_back(h);
  }
  if (!data.empty()) {
    std::ofstream(data_path, std::ios::binary) << data;
    args.push_back("--data-binary");
    args.push_back("@" + data_path.string());
    bool has_ct = false;
    for (const auto& h : headers) has_ct |= h.rfind("Content-Type", 0) == 0;
    if (!has_ct) {
      args.push_back("-H");
      args.push_back("Content-Type: application/json");
    }
  }
  if (data.empty() && method == "POST") {
    args.push_back("-H");  // httplib wants a length on every POST
    args.push_back("Content-Length: 0");
  }
  args.push_back(url);
  std::string out;
  CurlResult r;
  const int rc = runCapture(args, &out);
  EXPECT_EQ(rc, 0) << "curl failed for " << method << " " << url;
  r.http_status = std::atoi(out.c_str());
  std::ifstream b(body_path, std::ios::binary);
  r.body.assign(std::istreambuf_iterator<char>(b), {});
  std::ifstream h(head_path, std::ios::binary);
  r.headers.assign(std::istreambuf_iterator<char>(h), {});
  return r;
}

// A wall of points at z = 1 m in the sensor frame, on a 40 x 40 grid of 2 cm.
json wallPoints() {
  json pts = json::array();
  for (int i = 0; i < 40; ++i) {
    for (int j = 0; j < 40; ++j) pts.push_back({-0.4 + i * 0.02, -0.4 + j * 0.02, 1.0});
  }
  return pts;
}

json pose(double dx) { return json::array({1, 0, 0, dx, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1}); }

json pointsMeasurement(int view_id, double dx) {
  return {{"kind", "points"},  {"view_id", view_id},    {"stamp_ns", view_id * 1000},
          {"T_W_S", pose(dx)}, {"origin_S", {0, 0, 0}}, {"points_S", wallPoints()},
          {"sigma_m", 0.001}};
}

// Parses the header of a binary PLY: magic and "element vertex N".
long plyVertexCount(const std::string& bytes) {
  if (bytes.rfind("ply\n", 0) != 0) return -1;
  const auto end = bytes.find("end_header\n");
  if (end == std::string::npos) return -1;
  std::istringstream in(bytes.substr(0, end));
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind("element vertex ", 0) == 0) return std::stol(line.substr(15));
  }
  return -1;
}

class AditdTest : public ::testing::Test {
 protected:
  void SetUp() override { start({}); }

  // Every server logs at debug (one line per request) so failures come with the request log.
  void start(std::vector<std::string> extra) {
    extra.insert(extra.begin(), {"--log-level", "debug"});
    server_ = std::make_unique<AditdProcess>();
    const std::string err = server_->start(data_.path(), extra, tmp_.path() / "aditd.log");
    ASSERT_TRUE(err.empty()) << err << "\nlog:\n" << log();
  }

  std::string log() const {
    std::ifstream in(tmp_.path() / "aditd.log");
    return std::string(std::istreambuf_iterator<char>(in), {});
  }

  std::string url(const std::string& path) const { return server_->httpBase() + path; }

  void createMapAndRun() {
    auto m = curl(tmp_, "POST", url("/v1/maps"),
                  R"({"name": "m1", "voxel_size_m": 0.02, "truncation_m": 0.06})");
    ASSERT_EQ(m.http_status, 201) << m.body;
    auto r = curl(tmp_, "POST", url("/v1/maps/m1/runs"), R"({"name": "r1"})");
    ASSERT_EQ(r.http_status, 201) << r.body;
  }

  TempDir tmp_{"adit-server-test"};
  TempDir data_{"adit-server-data"};
  std::unique_ptr<AditdProcess> server_;
};

TEST_F(AditdTest, CreateIngestJsonAndGetPlyMeshWithCurl) {
  createMapAndRun();
  json batch = {{"measurements", {pointsMeasurement(1, 0.0), pointsMeasurement(2, 0.01)}}};
  auto ack = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"), batch.dump());
  ASSERT_EQ(ack.http_status, 200) << ack.body;
  const auto seq = ack.bodyJson()["acked_seq"].get<std::uint64_t>();
  EXPECT_GE(seq, 1u);

  auto run = curl(tmp_, "GET", url("/v1/maps/m1/runs/r1"));
  ASSERT_EQ(run.http_status, 200) << run.body;
  EXPECT_EQ(run.bodyJson()["acked_seq"], seq);
  EXPECT_EQ(run.bodyJson()["acked_measurements"], 2);

  auto mesh = curl(tmp_, "GET", url("/v1/maps/m1/mesh?format=ply&wait_seq=" + std::to_string(seq)));
  ASSERT_EQ(mesh.http_status, 200) << mesh.body;
  EXPECT_GT(plyVertexCount(mesh.body), 0) << mesh.body.substr(0, 200);
  EXPECT_FALSE(mesh.header("X-Adit-Mesh-Version").empty());
  EXPECT_EQ(std::to_string(plyVertexCount(mesh.body)), mesh.header("X-Adit-Vertex-Count"));
  // Fused by now: the run reports both measurements fused.
  run = curl(tmp_, "GET", url("/v1/maps/m1/runs/r1"));
  EXPECT_EQ(run.bodyJson()["fused_measurements"], 2);

  // The mesh sits on the wall: every vertex has z close to 1 m.
  const auto path = tmp_.path() / "mesh.ply";
  std::ofstream(path, std::ios::binary) << mesh.body;
  auto parsed = mapping::readPly(path.string());
  ASSERT_TRUE(parsed.isOk()) << parsed.status().toString();
  for (const auto& v : parsed->vertices_W) EXPECT_NEAR(v.z(), 1.0, 0.03);

  // OBJ and GLB too; a delta since the current version has no changed blocks.
  auto obj = curl(tmp_, "GET", url("/v1/maps/m1/mesh?format=obj"));
  EXPECT_EQ(obj.http_status, 200);
  EXPECT_NE(obj.body.find("\nf "), std::string::npos);
  auto glb = curl(tmp_, "GET", url("/v1/maps/m1/mesh?format=glb"));
  EXPECT_EQ(glb.http_status, 200);
  EXPECT_EQ(glb.body.substr(0, 4), "glTF");
  const std::string version = mesh.header("X-Adit-Mesh-Version");
  auto delta = curl(tmp_, "GET", url("/v1/maps/m1/mesh?format=ply&since=" + version));
  ASSERT_EQ(delta.http_status, 200) << delta.body;
  EXPECT_TRUE(delta.bodyJson()["changed"].empty()) << delta.body.substr(0, 300);
  auto full_delta = curl(tmp_, "GET", url("/v1/maps/m1/mesh?format=ply&since=0"));
  ASSERT_EQ(full_delta.http_status, 200);
  EXPECT_FALSE(full_delta.bodyJson()["changed"].empty());
  // The binary delta (Accept: application/x-protobuf) holds the same blocks with the same
  // bytes as the JSON one.
  {
    httplib::Client cli("127.0.0.1", server_->httpPort());
    auto r = cli.Get("/v1/maps/m1/mesh?format=ply&since=0",
                     httplib::Headers{{"Accept", "application/x-protobuf"}});
    ASSERT_TRUE(r);
    ASSERT_EQ(r->status, 200);
    EXPECT_EQ(r->get_header_value("Content-Type"), "application/x-protobuf");
    adit::v1::MeshResponse msg;
    ASSERT_TRUE(msg.ParseFromString(r->body));
    const json j = full_delta.bodyJson();
    EXPECT_TRUE(msg.delta());
    EXPECT_EQ(msg.version(), j["version"].get<std::uint64_t>());
    ASSERT_EQ(static_cast<std::size_t>(msg.changed_size()), j["changed"].size());
    for (int i = 0; i < msg.changed_size(); ++i) {
      const auto& b = msg.changed(i);
      const json& jb = j["changed"][static_cast<std::size_t>(i)];
      EXPECT_EQ(b.block().x(), jb["block"][0].get<int>());
      EXPECT_EQ(b.vertex_count(), jb["vertex_count"].get<std::uint64_t>());
      EXPECT_EQ(b.data().substr(0, 3), "ply");
    }
  }
  // A box away from the wall holds no blocks.
  auto boxed = curl(tmp_, "GET", url("/v1/maps/m1/mesh?format=ply&bbox=5,5,5,6,6,6"));
  ASSERT_EQ(boxed.http_status, 200) << boxed.body;
  EXPECT_EQ(plyVertexCount(boxed.body), 0);
}

std::string base64Decode(const std::string& text) {
  static const std::string kAlphabet =
      "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  std::string out;
  std::uint32_t acc = 0;
  int bits = 0;
  for (char c : text) {
    if (c == '=') break;
    const auto v = kAlphabet.find(c);
    if (v == std::string::npos) continue;
    acc = (acc << 6) | static_cast<std::uint32_t>(v);
    bits += 6;
    if (bits >= 8) {
      bits -= 8;
      out += static_cast<char>((acc >> bits) & 0xFFu);
    }
  }
  return out;
}

template <class T>
T little(const std::string& b, std::size_t at) {
  T v{};
  std::memcpy(&v, b.data() + at, sizeof(T));
  return v;
}

// format=qmesh (docs/api.md, "Quantised mesh blocks"): JSON and protobuf deltas carry the same
// quantised blocks, whose decoded vertices lie on the wall; far fewer bytes than GLB blocks;
// deltas only. Every answer says the handler's own time (Server-Timing).
TEST_F(AditdTest, QuantisedDeltaBlocksOverJsonAndProtobuf) {
  createMapAndRun();
  json batch = {{"measurements", {pointsMeasurement(1, 0.0), pointsMeasurement(2, 0.01)}}};
  auto ack = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"), batch.dump());
  ASSERT_EQ(ack.http_status, 200) << ack.body;
  const auto seq = ack.bodyJson()["acked_seq"].get<std::uint64_t>();

  auto q = curl(tmp_, "GET",
                url("/v1/maps/m1/mesh?format=qmesh&since=0&wait_seq=" + std::to_string(seq)));
  ASSERT_EQ(q.http_status, 200) << q.body.substr(0, 300);
  EXPECT_EQ(q.header("Server-Timing").rfind("handler;dur=", 0), 0u) << q.headers;
  const json j = q.bodyJson();
  EXPECT_EQ(j["format"], "qmesh");
  EXPECT_EQ(j["mime_type"], "application/vnd.adit.qmesh");
  ASSERT_FALSE(j["changed"].empty());
  std::vector<std::string> json_blocks;
  std::size_t vertices = 0;
  for (const auto& jb : j["changed"]) {
    const std::string b = base64Decode(jb["data"].get<std::string>());
    json_blocks.push_back(b);
    ASSERT_GE(b.size(), 32u);
    ASSERT_EQ(b.substr(0, 4), "AQM1");
    const auto n = little<std::uint32_t>(b, 4), t = little<std::uint32_t>(b, 8);
    EXPECT_EQ(n, jb["vertex_count"].get<std::uint32_t>());
    EXPECT_EQ(t, jb["triangle_count"].get<std::uint32_t>());
    const auto flags = little<std::uint32_t>(b, 12);
    const std::size_t normals_end =
        32 + 6 * std::size_t{n} + ((flags & 1u) ? 3 * std::size_t{n} : 0);
    EXPECT_EQ(b.size(), (normals_end + 3) / 4 * 4 + 3 * std::size_t{t} * ((flags & 2u) ? 4 : 2));
    const float origin_z = little<float>(b, 24), scale = little<float>(b, 28);
    for (std::uint32_t i = 0; i < n; ++i) {
      const float z = origin_z + scale * static_cast<float>(
                                             little<std::int16_t>(b, 32 + 6 * std::size_t{i} + 4));
      EXPECT_NEAR(z, 1.0, 0.03);  // the wall
    }
    vertices += n;
  }
  EXPECT_EQ(vertices, j["vertex_count"].get<std::size_t>());

  httplib::Client cli("127.0.0.1", server_->httpPort());
  const httplib::Headers pb{{"Accept", "application/x-protobuf"}};
  auto r = cli.Get("/v1/maps/m1/mesh?format=qmesh&since=0", pb);
  ASSERT_TRUE(r);
  ASSERT_EQ(r->status, 200);
  adit::v1::MeshResponse msg;
  ASSERT_TRUE(msg.ParseFromString(r->body));
  EXPECT_EQ(msg.format(), adit::v1::MESH_FORMAT_QMESH);
  ASSERT_EQ(static_cast<std::size_t>(msg.changed_size()), json_blocks.size());
  std::size_t q_bytes = 0;
  for (int i = 0; i < msg.changed_size(); ++i) {
    EXPECT_EQ(msg.changed(i).data(), json_blocks[static_cast<std::size_t>(i)]);
    q_bytes += msg.changed(i).data().size();
  }
  auto g = cli.Get("/v1/maps/m1/mesh?format=glb&since=0", pb);
  ASSERT_TRUE(g);
  ASSERT_EQ(g->status, 200);
  adit::v1::MeshResponse glb;
  ASSERT_TRUE(glb.ParseFromString(g->body));
  std::size_t glb_bytes = 0;
  for (const auto& b : glb.changed()) glb_bytes += b.data().size();
  EXPECT_LT(q_bytes * 2, glb_bytes) << q_bytes << " qmesh bytes, " << glb_bytes << " GLB";

  auto full = curl(tmp_, "GET", url("/v1/maps/m1/mesh?format=qmesh"));
  EXPECT_EQ(full.http_status, 400) << full.body;
  EXPECT_EQ(full.bodyJson()["error"]["field"], "format") << full.body;
}

TEST_F(AditdTest, OtherRoutesAnswer) {
  createMapAndRun();
  json batch = {{"measurements", {pointsMeasurement(7, 0.0)}}};
  auto ack = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"), batch.dump());
  ASSERT_EQ(ack.http_status, 200) << ack.body;
  const auto seq = ack.bodyJson()["acked_seq"].get<std::uint64_t>();
  ASSERT_EQ(curl(tmp_, "GET", url("/v1/maps/m1/wait?seq=" + std::to_string(seq))).http_status, 200);

  auto maps = curl(tmp_, "GET", url("/v1/maps"));
  ASSERT_EQ(maps.http_status, 200);
  ASSERT_EQ(maps.bodyJson()["maps"].size(), 1u);
  EXPECT_EQ(maps.bodyJson()["maps"][0]["name"], "m1");
  EXPECT_GT(maps.bodyJson()["maps"][0]["voxel_count"].get<std::uint64_t>(), 0u);

  auto traj = curl(tmp_, "GET", url("/v1/maps/m1/runs/r1/trajectory"));
  ASSERT_EQ(traj.http_status, 200) << traj.body;
  ASSERT_EQ(traj.bodyJson()["poses"].size(), 1u);
  EXPECT_EQ(traj.bodyJson()["poses"][0]["view_id"], 7);
  auto drift = curl(tmp_, "GET", url("/v1/maps/m1/runs/r1/drift"));
  ASSERT_EQ(drift.http_status, 200) << drift.body;
  EXPECT_EQ(drift.bodyJson()["measurements"], 1);

  // The voxel on the wall in front of the sensor was seen by view 7.
  auto views = curl(tmp_, "GET", url("/v1/maps/m1/views?x=0&y=0&z=1"));
  ASSERT_EQ(views.http_status, 200) << views.body;
  bool found = false;
  const json views_json = views.bodyJson();
  for (const auto& v : views_json["views"]) found = found || v["view_id"] == 7;
  EXPECT_TRUE(found) << views.body;
  EXPECT_EQ(curl(tmp_, "GET", url("/v1/maps/m1/views?x=0&y=0")).bodyJson()["error"]["field"], "z");

  EXPECT_EQ(curl(tmp_, "GET", url("/v1/maps/m1/snapshot")).http_status, 404);
  auto snap = curl(tmp_, "POST", url("/v1/maps/m1/snapshot"));
  ASSERT_EQ(snap.http_status, 201) << snap.body;
  EXPECT_EQ(snap.bodyJson()["seq"], seq);
  auto last = curl(tmp_, "GET", url("/v1/maps/m1/snapshot"));
  ASSERT_EQ(last.http_status, 200) << last.body;
  EXPECT_EQ(last.bodyJson()["seq"], seq);

  // Compare the map against its own mesh written to a file: distance ~ 0.
  auto mesh = curl(tmp_, "GET", url("/v1/maps/m1/mesh?format=ply"));
  const auto ref = tmp_.path() / "ref.ply";
  std::ofstream(ref, std::ios::binary) << mesh.body;
  auto cmp = curl(tmp_, "GET",
                  url("/v1/maps/m1/compare?reference=" + ref.string() +
                      "&samples_per_m2=2000&thresholds=0.001,0.01"));
  ASSERT_EQ(cmp.http_status, 200) << cmp.body;
  EXPECT_LT(cmp.bodyJson()["mean_abs_m"].get<double>(), 1e-3) << cmp.body;

  auto health = curl(tmp_, "GET", url("/healthz"));
  EXPECT_EQ(health.http_status, 200);
  auto metrics = curl(tmp_, "GET", url("/metrics"));
  ASSERT_EQ(metrics.http_status, 200);
  for (const char* name :
       {"adit_ingest_measurements_total 1", "adit_ingest_queue_depth", "adit_wal_bytes",
        "adit_voxels", "adit_process_resident_memory_bytes", "adit_request_duration_seconds_bucket",
        "adit_ingest_rate", "adit_fused_measurements_total 1"}) {
    EXPECT_NE(metrics.body.find(name), std::string::npos) << name << "\n" << metrics.body;
  }

  // One structured log line per request at debug.
  EXPECT_NE(log().find("transport=http method=GET path=/v1/maps/m1/runs/r1/drift "
                       "route=/v1/maps/{map}/runs/{run}/drift status=200"),
            std::string::npos)
      << log();

  auto del = curl(tmp_, "DELETE", url("/v1/maps/m1"));
  EXPECT_EQ(del.http_status, 200) << del.body;
  EXPECT_EQ(curl(tmp_, "GET", url("/v1/maps/m1")).http_status, 404);
}

TEST_F(AditdTest, ErrorsAreJsonNamingTheField) {
  auto unknown = curl(tmp_, "GET", url("/v1/maps/nope"));
  EXPECT_EQ(unknown.http_status, 404);
  EXPECT_EQ(unknown.bodyJson()["error"]["code"], "NOT_FOUND");
  EXPECT_EQ(unknown.bodyJson()["error"]["field"], "map");

  auto bad_name = curl(tmp_, "POST", url("/v1/maps"), R"({"name": "no spaces allowed"})");
  EXPECT_EQ(bad_name.http_status, 400);
  EXPECT_EQ(bad_name.bodyJson()["error"]["field"], "name") << bad_name.body;
  EXPECT_EQ(bad_name.bodyJson()["error"]["code"], "INVALID_ARGUMENT");

  auto wrong_type = curl(tmp_, "POST", url("/v1/maps"), R"({"name": "m", "voxel_size_m": "big"})");
  EXPECT_EQ(wrong_type.http_status, 400);
  EXPECT_EQ(wrong_type.bodyJson()["error"]["field"], "voxel_size_m") << wrong_type.body;

  auto bad_value = curl(tmp_, "POST", url("/v1/maps"), R"({"name": "m", "voxel_size_m": -1})");
  EXPECT_EQ(bad_value.http_status, 400);
  EXPECT_EQ(bad_value.bodyJson()["error"]["field"], "voxel_size_m") << bad_value.body;

  // mesh_max_sigma_m needs stereo weights; with them it round-trips, as does per_run_meshes.
  auto constant_sigma =
      curl(tmp_, "POST", url("/v1/maps"), R"({"name": "m", "mesh_max_sigma_m": 0.01})");
  EXPECT_EQ(constant_sigma.http_status, 400);
  EXPECT_EQ(constant_sigma.bodyJson()["error"]["field"], "mesh_max_sigma_m") << constant_sigma.body;
  auto sigma = curl(tmp_, "POST", url("/v1/maps"),
                    R"({"name": "s", "mesh_max_sigma_m": 0.01, "per_run_meshes": true,
                        "weights": {"kind": "stereo"}})");
  ASSERT_EQ(sigma.http_status, 201) << sigma.body;
  EXPECT_DOUBLE_EQ(sigma.bodyJson()["mesh_max_sigma_m"].get<double>(), 0.01) << sigma.body;
  EXPECT_TRUE(sigma.bodyJson()["per_run_meshes"].get<bool>()) << sigma.body;

  auto bad_json = curl(tmp_, "POST", url("/v1/maps"), R"({"name": )");
  EXPECT_EQ(bad_json.http_status, 400);
  EXPECT_EQ(bad_json.bodyJson()["error"]["field"], "body");

  createMapAndRun();
  auto dup = curl(tmp_, "POST", url("/v1/maps"), R"({"name": "m1"})");
  EXPECT_EQ(dup.http_status, 409) << dup.body;

  // NaN in the pose: rejected by the facade's validation, naming the measurement's field.
  json m = pointsMeasurement(1, 0.0);
  m["T_W_S"][3] = "NaN";
  auto nan = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"),
                  json{{"measurements", {m}}}.dump());
  EXPECT_EQ(nan.http_status, 400);
  EXPECT_EQ(nan.bodyJson()["error"]["field"], "measurements[0].T_W_S") << nan.body;

  // The same through the binary (protobuf) body.
  adit::v1::IngestRequest msg;
  auto* pm = msg.add_measurements();
  for (int i = 0; i < 16; ++i) pm->add_t_w_s(i % 5 == 0 ? 1.0 : 0.0);
  pm->set_t_w_s(7, std::nan(""));
  for (float v : {0.f, 0.f, 1.f}) pm->mutable_points()->add_points_s(v);
  auto nan_pb = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"), msg.SerializeAsString(),
                     {"Content-Type: application/x-protobuf"});
  EXPECT_EQ(nan_pb.http_status, 400);
  EXPECT_EQ(nan_pb.bodyJson()["error"]["field"], "measurements[0].T_W_S") << nan_pb.body;

  auto bad_points = pointsMeasurement(1, 0.0);
  bad_points["points_S"][3] = json::array({1, 2});
  auto bp = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"),
                 json{{"measurements", {bad_points}}}.dump());
  EXPECT_EQ(bp.http_status, 400);
  EXPECT_EQ(bp.bodyJson()["error"]["field"], "measurements[0].points_S[3]") << bp.body;

  auto unknown_run = curl(tmp_, "POST", url("/v1/maps/m1/runs/zz/measurements"),
                          json{{"measurements", {pointsMeasurement(1, 0.0)}}}.dump());
  EXPECT_EQ(unknown_run.http_status, 404);
  EXPECT_EQ(unknown_run.bodyJson()["error"]["field"], "run") << unknown_run.body;

  auto fmt = curl(tmp_, "GET", url("/v1/maps/m1/mesh?format=stl"));
  EXPECT_EQ(fmt.http_status, 400);
  EXPECT_EQ(fmt.bodyJson()["error"]["field"], "format");
  auto bbox = curl(tmp_, "GET", url("/v1/maps/m1/mesh?bbox=1,2,3"));
  EXPECT_EQ(bbox.http_status, 400);
  EXPECT_EQ(bbox.bodyJson()["error"]["field"], "bbox");

  auto no_route = curl(tmp_, "GET", url("/v2/nothing"));
  EXPECT_EQ(no_route.http_status, 404);
  EXPECT_EQ(no_route.bodyJson()["error"]["code"], "NOT_FOUND");

  // Nothing above made the server abort.
  EXPECT_EQ(curl(tmp_, "GET", url("/healthz")).http_status, 200);
}

TEST_F(AditdTest, ProtobufAndDepthIngest) {
  createMapAndRun();
  // Binary body: the protobuf IngestRequest.
  adit::v1::IngestRequest msg;
  auto* pm = msg.add_measurements();
  pm->set_view_id(1);
  for (int i = 0; i < 16; ++i) pm->add_t_w_s(i % 5 == 0 ? 1.0 : 0.0);
  for (int i = 0; i < 40; ++i) {
    for (int j = 0; j < 40; ++j) {
      pm->mutable_points()->add_points_s(-0.4f + 0.02f * static_cast<float>(i));
      pm->mutable_points()->add_points_s(-0.4f + 0.02f * static_cast<float>(j));
      pm->mutable_points()->add_points_s(1.0f);
    }
  }
  httplib::Client cli("127.0.0.1", server_->httpPort());
  auto res = cli.Post("/v1/maps/m1/runs/r1/measurements", msg.SerializeAsString(),
                      "application/x-protobuf");
  ASSERT_TRUE(res);
  ASSERT_EQ(res->status, 200) << res->body;
  EXPECT_EQ(json::parse(res->body)["measurements"], 1);

  // A depth image (float32, base64) of a plane at 1.5 m.
  const int w = 32, h = 24;
  std::vector<float> depth(static_cast<std::size_t>(w * h), 1.5f);
  std::string raw(reinterpret_cast<const char*>(depth.data()), depth.size() * 4);
  // base64 via the shell's coreutils, an independent encoder.
  const auto raw_path = tmp_.path() / "depth.bin";
  std::ofstream(raw_path, std::ios::binary) << raw;
  std::string b64;
  ASSERT_EQ(runCapture({"base64", "-w0", raw_path.string()}, &b64), 0);
  json d = {{"kind", "depth"}, {"view_id", 2}, {"T_W_S", pose(0)}, {"width", w}, {"height", h},
            {"fx", 30.0},      {"fy", 30.0},   {"cx", 15.5},       {"cy", 11.5}, {"depth", b64}};
  auto ack = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"),
                  json{{"measurements", {d}}}.dump());
  ASSERT_EQ(ack.http_status, 200) << ack.body;
  // uint16 millimetres.
  std::vector<std::uint16_t> mm(static_cast<std::size_t>(w * h), 1500);
  std::ofstream(raw_path, std::ios::binary | std::ios::trunc)
      << std::string(reinterpret_cast<const char*>(mm.data()), mm.size() * 2);
  ASSERT_EQ(runCapture({"base64", "-w0", raw_path.string()}, &b64), 0);
  d["view_id"] = 3;
  d["depth"] = b64;
  d["depth_scale"] = 1000.0;
  ack = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"),
             json{{"measurements", {d}}}.dump());
  ASSERT_EQ(ack.http_status, 200) << ack.body;
  const auto seq = ack.bodyJson()["acked_seq"].get<std::uint64_t>();
  // A truncated image names the field.
  d["view_id"] = 4;
  d["depth"] = b64.substr(0, 16);
  auto bad = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"),
                  json{{"measurements", {d}}}.dump());
  EXPECT_EQ(bad.http_status, 400);
  EXPECT_EQ(bad.bodyJson()["error"]["field"], "measurements[0].depth") << bad.body;

  auto run = curl(tmp_, "GET", url("/v1/maps/m1/runs/r1"));
  EXPECT_EQ(run.bodyJson()["acked_measurements"], 3);
  auto mesh = curl(tmp_, "GET", url("/v1/maps/m1/mesh?format=ply&wait_seq=" + std::to_string(seq)));
  ASSERT_EQ(mesh.http_status, 200);
  EXPECT_GT(plyVertexCount(mesh.body), 0);
}

TEST_F(AditdTest, RequestSizeLimit) {
  server_.reset();
  const auto cfg = tmp_.path() / "small.json";
  std::ofstream(cfg) << R"({"max_request_bytes": 4096})";
  start({"--config", cfg.string()});
  createMapAndRun();
  json batch = {{"measurements", {pointsMeasurement(1, 0.0)}}};  // ~40 kB
  auto r = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"), batch.dump());
  EXPECT_EQ(r.http_status, 413);
  EXPECT_EQ(r.bodyJson()["error"]["code"], "RESOURCE_EXHAUSTED") << r.body;
  EXPECT_EQ(curl(tmp_, "GET", url("/healthz")).http_status, 200);
}

TEST_F(AditdTest, BearerTokenScopes) {
  server_.reset();
  const auto cfg = tmp_.path() / "auth.json";
  std::ofstream(cfg) << R"({"tokens": [{"token": "rtok", "scopes": ["read"]},
                                        {"token": "wtok", "scopes": ["read", "write"]}]})";
  start({"--config", cfg.string()});
  const std::string body = R"({"name": "m1"})";
  auto none = curl(tmp_, "POST", url("/v1/maps"), body);
  EXPECT_EQ(none.http_status, 401);
  EXPECT_EQ(none.bodyJson()["error"]["code"], "UNAUTHENTICATED");
  EXPECT_EQ(curl(tmp_, "GET", url("/v1/maps")).http_status, 401);
  EXPECT_EQ(curl(tmp_, "GET", url("/v1/maps"), {}, {"Authorization: Bearer wrong"}).http_status,
            401);
  auto read_on_write = curl(tmp_, "POST", url("/v1/maps"), body, {"Authorization: Bearer rtok"});
  EXPECT_EQ(read_on_write.http_status, 403);
  EXPECT_EQ(read_on_write.bodyJson()["error"]["code"], "PERMISSION_DENIED");
  EXPECT_EQ(curl(tmp_, "POST", url("/v1/maps"), body, {"Authorization: Bearer wtok"}).http_status,
            201);
  EXPECT_EQ(curl(tmp_, "GET", url("/v1/maps/m1"), {}, {"Authorization: Bearer rtok"}).http_status,
            200);
  EXPECT_EQ(
      curl(tmp_, "DELETE", url("/v1/maps/m1"), {}, {"Authorization: Bearer rtok"}).http_status,
      403);
  EXPECT_EQ(curl(tmp_, "GET", url("/metrics")).http_status, 401);
  EXPECT_EQ(curl(tmp_, "GET", url("/healthz")).http_status, 200);  // probes need no token
}

TEST_F(AditdTest, BadConfigIsRejectedAtStart) {
  server_.reset();
  const auto cfg = tmp_.path() / "bad.json";
  std::ofstream(cfg) << R"({"tokens": [{"token": "x", "scopes": ["admin"]}]})";
  AditdProcess p;
  const std::string err = p.start(data_.path(), {"--config", cfg.string()}, tmp_.path() / "b.log");
  EXPECT_FALSE(err.empty());
  EXPECT_EQ(p.wait(std::chrono::seconds(10)), 2);
  std::ifstream in(tmp_.path() / "b.log");
  const std::string text(std::istreambuf_iterator<char>(in), {});
  EXPECT_NE(text.find("tokens[0].scopes[0]"), std::string::npos) << text;
}

TEST_F(AditdTest, SigtermExitsZeroAndKeepsData) {
  createMapAndRun();
  json batch = {{"measurements", {pointsMeasurement(1, 0.0)}}};
  auto ack = curl(tmp_, "POST", url("/v1/maps/m1/runs/r1/measurements"), batch.dump());
  ASSERT_EQ(ack.http_status, 200);
  // A request in flight when the signal arrives (its body half sent) still gets its answer.
  const std::string body = json{{"measurements", {pointsMeasurement(2, 0.01)}}}.dump();
  std::atomic<bool> half_sent{false}, signalled{false};
  std::atomic<int> inflight_status{0};
  std::thread client([&] {
    httplib::Client cli("127.0.0.1", server_->httpPort());
    cli.set_read_timeout(std::chrono::seconds(20));
    // "In flight" means the server has the connection: a first request on the same keep-alive
    // connection makes sure it was accepted and handed to a worker before the signal (a
    // connection still in the kernel's accept queue when the listener closes is refused, which
    // is not what this test is about).
    cli.set_keep_alive(true);
    auto warm = cli.Get("/healthz");
    if (!warm || warm->status != 200) {
      half_sent = true;
      inflight_status = -2;
      return;
    }
    auto r = cli.Post(
        "/v1/maps/m1/runs/r1/measurements", body.size(),
        [&](std::size_t offset, std::size_t length, httplib::DataSink& sink) {
          if (offset == 0) {
            sink.write(body.data(), body.size() / 2);
            half_sent = true;
            while (!signalled) std::this_thread::sleep_for(std::chrono::milliseconds(1));
            // Let the server take the signal and close its listener first.
            std::this_thread::sleep_for(std::chrono::milliseconds(300));
            return true;
          }
          sink.write(body.data() + offset, length);
          return true;
        },
        "application/json");
    inflight_status = r ? r->status : -1;
  });
  while (!half_sent) std::this_thread::sleep_for(std::chrono::milliseconds(1));
  std::this_thread::sleep_for(std::chrono::milliseconds(50));
  server_->signal(SIGTERM);
  signalled = true;
  client.join();
  EXPECT_EQ(inflight_status.load(), 200);
  EXPECT_EQ(server_->wait(std::chrono::seconds(20)), 0) << log();
  EXPECT_NE(log().find("stopped"), std::string::npos);
  start({});
  auto run = curl(tmp_, "GET", url("/v1/maps/m1/runs/r1"));
  ASSERT_EQ(run.http_status, 200) << run.body;
  EXPECT_EQ(run.bodyJson()["acked_measurements"], 2);
  server_->signal(SIGINT);
  EXPECT_EQ(server_->wait(std::chrono::seconds(20)), 0);
}

}  // namespace
}  // namespace adit::test

namespace adit::test {
namespace {

// Mutated bodies (JSON and protobuf) never crash the server: every answer is 200 or a 4xx with
// a JSON error, and the server is still healthy at the end.
TEST_F(AditdTest, GarbageBodiesNeverCrashTheServer) {
  createMapAndRun();
  httplib::Client cli("127.0.0.1", server_->httpPort());
  const std::string good_json =
      json{{"measurements", {pointsMeasurement(1, 0.0)}}}.dump().substr(0, 4000);
  adit::v1::IngestRequest msg;
  auto* pm = msg.add_measurements();
  for (int i = 0; i < 16; ++i) pm->add_t_w_s(i % 5 == 0 ? 1.0 : 0.0);
  for (int i = 0; i < 30; ++i) pm->mutable_points()->add_points_s(0.1f * static_cast<float>(i));
  const std::string good_pb = msg.SerializeAsString();
  std::mt19937 rng(12345);
  int answered = 0;
  for (int round = 0; round < 300; ++round) {
    const bool pb = round % 2 == 1;
    std::string body = pb ? good_pb : good_json;
    const int edits = 1 + static_cast<int>(rng() % 8);
    for (int e = 0; e < edits && !body.empty(); ++e) {
      const std::size_t at = rng() % body.size();
      switch (rng() % 3) {
        case 0:
          body[at] = static_cast<char>(rng() % 256);
          break;
        case 1:
          body.erase(at, 1 + rng() % 16);
          break;
        default:
          body.insert(at, 1, static_cast<char>(rng() % 256));
      }
    }
    auto res = cli.Post("/v1/maps/m1/runs/r1/measurements", body,
                        pb ? "application/x-protobuf" : "application/json");
    ASSERT_TRUE(res) << "no answer in round " << round << "\n" << log();
    ++answered;
    if (res->status != 200) {
      EXPECT_GE(res->status, 400) << round;
      EXPECT_LT(res->status, 500) << round << " " << res->body;
      const auto j = json::parse(res->body, nullptr, false);
      EXPECT_TRUE(j.contains("error")) << res->body;
    }
  }
  EXPECT_EQ(answered, 300);
  EXPECT_EQ(curl(tmp_, "GET", url("/healthz")).http_status, 200);
}

TEST_F(AditdTest, ServesTheWebViewerDirectory) {
  server_.reset();
  const auto web = tmp_.path() / "web";
  std::filesystem::create_directories(web);
  std::ofstream(web / "index.html") << "<html>adit viewer</html>";
  start({"--web", web.string()});
  auto page = curl(tmp_, "GET", url("/viewer/?map=m1"));
  EXPECT_EQ(page.http_status, 200);
  EXPECT_EQ(page.body, "<html>adit viewer</html>");
  EXPECT_EQ(curl(tmp_, "GET", url("/viewer")).http_status, 302);
  EXPECT_EQ(curl(tmp_, "GET", url("/viewer/missing.js")).http_status, 404);
}

}  // namespace
}  // namespace adit::test
