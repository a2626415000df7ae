// aditd's gRPC service from a C++ client (the generated adit.v1 stubs): bidirectional ingest with
// per-batch acknowledgements, the error status of a bad batch in the middle of a stream, mesh
// deltas, and auth through metadata. The Node client (tests/integration/grpc_node) covers the
// same service from another language and the health service.
#include "adit/api/map_service.hpp"

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <fstream>

#include "adit/v1/map_service.grpc.pb.h"
#include "integration/server/process.hpp"

namespace adit::test {
namespace {

namespace v1 = adit::v1;

v1::IngestRequest wallBatch(std::uint32_t view_id, double dx, std::uint64_t batch_id) {
  v1::IngestRequest r;
  r.set_map("m1");
  r.set_run("r1");
  r.set_client_batch_id(batch_id);
  auto* m = r.add_measurements();
  m->set_view_id(view_id);
  m->set_stamp_ns(static_cast<std::int64_t>(view_id) * 1000);
  for (int i = 0; i < 16; ++i) m->add_t_w_s(i % 5 == 0 ? 1.0 : 0.0);
  m->set_t_w_s(3, dx);
  auto* pts = m->mutable_points();
  for (int a = 0; a < 30; ++a) {
    for (int b = 0; b < 30; ++b) {
      pts->add_points_s(-0.3f + 0.02f * static_cast<float>(a));
      pts->add_points_s(-0.3f + 0.02f * static_cast<float>(b));
      pts->add_points_s(1.0f);
    }
  }
  return r;
}

class AditdGrpcTest : public ::testing::Test {
 protected:
  void startServer(const std::vector<std::string>& extra = {}) {
    const std::string err = server_.start(data_.path(), extra, tmp_.path() / "aditd.log");
    ASSERT_TRUE(err.empty()) << err;
    channel_ = grpc::CreateChannel("127.0.0.1:" + std::to_string(server_.grpcPort()),
                                   grpc::InsecureChannelCredentials());
    stub_ = v1::MapService::NewStub(channel_);
  }
  TempDir tmp_{"adit-grpc-test"};
  TempDir data_{"adit-grpc-data"};
  AditdProcess server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

TEST_F(AditdGrpcTest, IngestStreamAcksEachBatchAndStopsAtABadOne) {
  startServer();
  {
    grpc::ClientContext ctx;
    v1::CreateMapRequest req;
    req.set_name("m1");
    req.mutable_config()->set_voxel_size_m(0.02);
    req.mutable_config()->set_truncation_m(0.06);
    v1::MapInfo info;
    ASSERT_TRUE(stub_->CreateMap(&ctx, req, &info).ok());
    EXPECT_DOUBLE_EQ(info.config().voxel_size_m(), 0.02);
    EXPECT_DOUBLE_EQ(info.config().max_weight(), 1000.0);  // unset -> the default
    EXPECT_DOUBLE_EQ(info.config().mesh_max_sigma_m(), 0.0);
    EXPECT_FALSE(info.config().per_run_meshes());
  }
  {
    grpc::ClientContext ctx;
    v1::CreateRunRequest req;
    req.set_map("m1");
    req.set_name("r1");
    v1::RunInfo info;
    ASSERT_TRUE(stub_->CreateRun(&ctx, req, &info).ok());
  }
  grpc::ClientContext ctx;
  auto stream = stub_->IngestStream(&ctx);
  std::vector<v1::IngestAck> acks;
  for (std::uint32_t k = 0; k < 3; ++k) {
    ASSERT_TRUE(stream->Write(wallBatch(k + 1, 0.01 * k, 500 + k)));
    v1::IngestAck ack;
    ASSERT_TRUE(stream->Read(&ack));  // acknowledged before the next batch is sent
    acks.push_back(ack);
  }
  auto bad = wallBatch(10, 0, 999);
  bad.mutable_measurements(0)->set_t_w_s(5, std::nan(""));
  ASSERT_TRUE(stream->Write(bad));
  stream->WritesDone();
  v1::IngestAck extra;
  EXPECT_FALSE(stream->Read(&extra));
  const grpc::Status status = stream->Finish();
  EXPECT_EQ(status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(status.error_message().find("measurements[0].T_W_S"), std::string::npos)
      << status.error_message();
  const auto& trailers = ctx.GetServerTrailingMetadata();
  const auto field = trailers.find("adit-error-field");
  ASSERT_NE(field, trailers.end());
  EXPECT_EQ(std::string(field->second.data(), field->second.size()), "measurements[0].T_W_S");
  ASSERT_EQ(acks.size(), 3u);
  for (std::size_t k = 0; k < acks.size(); ++k) {
    EXPECT_EQ(acks[k].client_batch_id(), 500 + k);
    EXPECT_EQ(acks[k].acked_seq(), k + 1);
    EXPECT_EQ(acks[k].measurements(), 1u);
  }

  // The run holds the three good batches; the bad one left nothing.
  grpc::ClientContext rctx;
  v1::GetRunRequest rreq;
  rreq.set_map("m1");
  rreq.set_run("r1");
  v1::RunInfo run;
  ASSERT_TRUE(stub_->GetRun(&rctx, rreq, &run).ok());
  EXPECT_EQ(run.acked_seq(), 3u);
  EXPECT_EQ(run.acked_measurements(), 3u);

  // Whole mesh, then a delta since its version: nothing changed.
  v1::MeshResponse full;
  for (int attempt = 0; attempt < 500; ++attempt) {
    grpc::ClientContext mctx;
    v1::GetMeshRequest mreq;
    mreq.set_map("m1");
    ASSERT_TRUE(stub_->GetMesh(&mctx, mreq, &full).ok());
    grpc::ClientContext ictx;
    v1::GetMapRequest ireq;
    ireq.set_map("m1");
    v1::MapInfo info;
    ASSERT_TRUE(stub_->GetMap(&ictx, ireq, &info).ok());
    if (info.fused_seq() == 3 && info.mesh_version() == full.version()) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  EXPECT_EQ(full.data().rfind("ply\n", 0), 0u);
  EXPECT_GT(full.vertex_count(), 0u);
  EXPECT_FALSE(full.delta());
  grpc::ClientContext dctx;
  v1::GetMeshRequest dreq;
  dreq.set_map("m1");
  dreq.set_since(full.version());
  v1::MeshResponse delta;
  ASSERT_TRUE(stub_->GetMesh(&dctx, dreq, &delta).ok());
  EXPECT_TRUE(delta.delta());
  EXPECT_EQ(delta.changed_size(), 0);
  EXPECT_EQ(delta.version(), full.version());

  // Quantised delta blocks (docs/api.md, "Quantised mesh blocks"): every block since 0, each
  // "AQM1" with its counts; the whole mesh has no quantised form (INVALID_ARGUMENT).
  grpc::ClientContext qctx;
  v1::GetMeshRequest qreq;
  qreq.set_map("m1");
  qreq.set_since(0);
  qreq.set_format(v1::MESH_FORMAT_QMESH);
  v1::MeshResponse q;
  ASSERT_TRUE(stub_->GetMesh(&qctx, qreq, &q).ok());
  EXPECT_EQ(q.format(), v1::MESH_FORMAT_QMESH);
  ASSERT_GT(q.changed_size(), 0);
  std::uint64_t q_vertices = 0;
  for (const auto& b : q.changed()) {
    ASSERT_GE(b.data().size(), 32u);
    EXPECT_EQ(b.data().substr(0, 4), "AQM1");
    std::uint32_t n = 0;
    std::memcpy(&n, b.data().data() + 4, 4);
    EXPECT_EQ(n, b.vertex_count());
    q_vertices += n;
  }
  EXPECT_EQ(q_vertices, q.vertex_count());
  grpc::ClientContext fctx;
  qreq.clear_since();
  v1::MeshResponse qfull;
  EXPECT_EQ(stub_->GetMesh(&fctx, qreq, &qfull).error_code(), grpc::StatusCode::INVALID_ARGUMENT);

  // Unknown map: NOT_FOUND.
  grpc::ClientContext nctx;
  v1::GetMapRequest nreq;
  nreq.set_map("nope");
  v1::MapInfo ninfo;
  EXPECT_EQ(stub_->GetMap(&nctx, nreq, &ninfo).error_code(), grpc::StatusCode::NOT_FOUND);
}

// Server-side sources over gRPC: a bad setting is INVALID_ARGUMENT naming it; a simulator run
// starts, reports its settings and progress, and StopRun ends it.
TEST_F(AditdGrpcTest, CreateRunWithASourceAndStopIt) {
  startServer({"--scenes", ADIT_SHARED_DATA_DIR});
  {
    grpc::ClientContext ctx;
    v1::CreateMapRequest req;
    req.set_name("m1");
    req.mutable_config()->set_voxel_size_m(0.0625);
    req.mutable_config()->set_truncation_m(0.25);
    v1::MapInfo info;
    ASSERT_TRUE(stub_->CreateMap(&ctx, req, &info).ok());
  }
  v1::CreateRunRequest req;
  req.set_map("m1");
  req.set_name("sim");
  auto* src = req.mutable_source_config();
  src->set_kind("simulator");
  src->set_scene("tunnel");
  src->set_speed_m_per_s(-0.5);
  {
    grpc::ClientContext ctx;
    v1::RunInfo info;
    const grpc::Status st = stub_->CreateRun(&ctx, req, &info);
    EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
    EXPECT_NE(st.error_message().find("source.speed_m_per_s"), std::string::npos)
        << st.error_message();
  }
  src->set_speed_m_per_s(0.4);
  src->set_width_px(320);
  src->set_height_px(256);
  src->set_max_frames(1000);
  {
    grpc::ClientContext ctx;
    v1::RunInfo info;
    const grpc::Status st = stub_->CreateRun(&ctx, req, &info);
    ASSERT_TRUE(st.ok()) << st.error_message();
    EXPECT_EQ(info.source(), "simulator");
    EXPECT_EQ(info.source_config().scene(), "tunnel");
    EXPECT_EQ(info.source_config().width_px(), 320);
    EXPECT_DOUBLE_EQ(info.source_config().frame_rate_hz(), 7.0);  // unset -> the default
    EXPECT_EQ(info.progress().frames_total(), 1000u);
  }
  grpc::ClientContext ctx;
  v1::GetRunRequest stop;
  stop.set_map("m1");
  stop.set_run("sim");
  v1::RunInfo stopped;
  ASSERT_TRUE(stub_->StopRun(&ctx, stop, &stopped).ok());
  EXPECT_EQ(stopped.progress().state(), "stopped");
  EXPECT_LT(stopped.progress().frames_processed(), 1000u);
}

TEST_F(AditdGrpcTest, TokensInMetadata) {
  const auto cfg = tmp_.path() / "auth.json";
  std::ofstream(cfg) << R"({"tokens": [{"token": "r", "scopes": ["read"]},
                                        {"token": "w", "scopes": ["write"]}]})";
  startServer({"--config", cfg.string()});
  auto create = [&](const char* token) {
    grpc::ClientContext ctx;
    if (token != nullptr) ctx.AddMetadata("authorization", std::string("Bearer ") + token);
    v1::CreateMapRequest req;
    req.set_name("m1");
    v1::MapInfo info;
    return stub_->CreateMap(&ctx, req, &info).error_code();
  };
  EXPECT_EQ(create(nullptr), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_EQ(create("bogus"), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_EQ(create("r"), grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_EQ(create("w"), grpc::StatusCode::OK);
  grpc::ClientContext ctx;
  ctx.AddMetadata("authorization", "Bearer r");
  v1::ListMapsResponse maps;
  ASSERT_TRUE(stub_->ListMaps(&ctx, v1::ListMapsRequest(), &maps).ok());
  EXPECT_EQ(maps.maps_size(), 1);
}

}  // namespace
}  // namespace adit::test
