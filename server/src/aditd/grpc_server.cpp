#include "grpc_server.hpp"
#include "status_map.hpp"

#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <spdlog/spdlog.h>

#include <atomic>
#include <chrono>
#include <thread>

#include "adit/v1/map_service.grpc.pb.h"
#include "proto_codec.hpp"

namespace adit::server {

namespace {

using Clock = std::chrono::steady_clock;
namespace v1 = adit::v1;

grpc::Status toGrpc(const Status& s) {
  if (s.isOk()) return grpc::Status::OK;
  const std::string msg =
      s.field().empty() ? s.message() : protoFieldName(s.field()) + ": " + s.message();
  return {static_cast<grpc::StatusCode>(grpcStatusFor(s.code())), msg};
}

class MapServiceImpl final : public v1::MapService::Service {
 public:
  MapServiceImpl(api::MapService& service, Metrics& metrics, const Authorizer& auth,
                 std::atomic<bool>& stopping)
      : service_(service), metrics_(metrics), auth_(auth), stopping_(stopping) {}

  grpc::Status CreateMap(grpc::ServerContext* ctx, const v1::CreateMapRequest* req,
                         v1::MapInfo* out) override {
    return call(ctx, "CreateMap", Scope::kWrite, [&] {
      auto r = createMapFromProto(*req);
      if (!r) return r.status();
      auto info = service_.createMap(*r);
      if (!info) return info.status();
      toProto(*info, out);
      return Status::ok();
    });
  }
  grpc::Status ListMaps(grpc::ServerContext* ctx, const v1::ListMapsRequest*,
                        v1::ListMapsResponse* out) override {
    return call(ctx, "ListMaps", Scope::kRead, [&] {
      for (const auto& m : service_.listMaps()) toProto(m, out->add_maps());
      return Status::ok();
    });
  }
  grpc::Status GetMap(grpc::ServerContext* ctx, const v1::GetMapRequest* req,
                      v1::MapInfo* out) override {
    return call(ctx, "GetMap", Scope::kRead, [&] {
      auto info = service_.getMap({req->map()});
      if (!info) return info.status();
      toProto(*info, out);
      return Status::ok();
    });
  }
  grpc::Status DeleteMap(grpc::ServerContext* ctx, const v1::DeleteMapRequest* req,
                         v1::DeleteMapResponse*) override {
    return call(ctx, "DeleteMap", Scope::kWrite, [&] { return service_.deleteMap({req->map()}); });
  }
  grpc::Status CreateRun(grpc::ServerContext* ctx, const v1::CreateRunRequest* req,
                         v1::RunInfo* out) override {
    return call(ctx, "CreateRun", Scope::kWrite, [&] {
      auto r = createRunFromProto(*req);
      if (!r) return r.status();
      auto info = service_.createRun(*r);
      if (!info) return info.status();
      toProto(*info, out);
      return Status::ok();
    });
  }
  grpc::Status GetRun(grpc::ServerContext* ctx, const v1::GetRunRequest* req,
                      v1::RunInfo* out) override {
    return call(ctx, "GetRun", Scope::kRead, [&] {
      auto info = service_.getRun({req->map(), req->run()});
      if (!info) return info.status();
      toProto(*info, out);
      return Status::ok();
    });
  }
  grpc::Status StopRun(grpc::ServerContext* ctx, const v1::GetRunRequest* req,
                       v1::RunInfo* out) override {
    return call(ctx, "StopRun", Scope::kWrite, [&] {
      auto info = service_.stopRun({req->map(), req->run()});
      if (!info) return info.status();
      toProto(*info, out);
      return Status::ok();
    });
  }
  grpc::Status Ingest(grpc::ServerContext* ctx, const v1::IngestRequest* req,
                      v1::IngestAck* out) override {
    return call(ctx, "Ingest", Scope::kWrite, [&] { return ingestOne(*req, out); });
  }
  grpc::Status IngestStream(
      grpc::ServerContext* ctx,
      grpc::ServerReaderWriter<v1::IngestAck, v1::IngestRequest>* stream) override {
    return call(ctx, "IngestStream", Scope::kWrite, [&] {
      v1::IngestRequest req;
      while (stream->Read(&req)) {
        v1::IngestAck ack;
        Status s = ingestOne(req, &ack);
        if (!s) return s;
        if (!stream->Write(ack)) break;  // client gone; what was acked is durable anyway
      }
      return Status::ok();
    });
  }
  grpc::Status GetMesh(grpc::ServerContext* ctx, const v1::GetMeshRequest* req,
                       v1::MeshResponse* out) override {
    return call(ctx, "GetMesh", Scope::kRead, [&] {
      auto r = meshRequestFromProto(*req);
      if (!r) return r.status();
      auto m = service_.mesh(*r);
      if (!m) return m.status();
      toProto(*m, out);
      return Status::ok();
    });
  }
  grpc::Status WatchMesh(grpc::ServerContext* ctx, const v1::WatchMeshRequest* req,
                         grpc::ServerWriter<v1::MeshUpdate>* writer) override {
    return call(ctx, "WatchMesh", Scope::kRead, [&] {
      api::MeshRequest r;
      r.map = req->map();
      if (req->format() == v1::MESH_FORMAT_QMESH) {
        r.quantised = true;  // the stream sends only deltas, which qmesh is made for
      } else {
        auto f = meshFormatFromProto(req->format());
        if (!f) return f.status();
        r.format = *f;
      }
      std::uint64_t since = req->has_since() ? req->since() : 0;
      const auto poll = std::chrono::milliseconds(req->poll_ms() == 0 ? 100 : req->poll_ms());
      bool first = true;
      while (!ctx->IsCancelled() && !stopping_.load()) {
        r.since = since;
        auto m = service_.mesh(r);
        if (!m) return m.status();  // e.g. the map was deleted
        if (first || m->version != since) {
          v1::MeshUpdate u;
          u.set_version(m->version);
          u.set_reset(m->reset);
          for (const auto& b : m->changed) toProto(b, u.add_changed());
          for (const auto& b : m->removed) toProto(b, u.add_removed());
          if (!writer->Write(u)) break;
          since = m->version;
          first = false;
        }
        std::this_thread::sleep_for(poll);
      }
      return Status::ok();
    });
  }
  grpc::Status GetTrajectory(grpc::ServerContext* ctx, const v1::GetTrajectoryRequest* req,
                             v1::Trajectory* out) override {
    return call(ctx, "GetTrajectory", Scope::kRead, [&] {
      auto t = service_.trajectory({req->map(), req->run()});
      if (!t) return t.status();
      toProto(*t, out);
      return Status::ok();
    });
  }
  grpc::Status GetDrift(grpc::ServerContext* ctx, const v1::GetDriftRequest* req,
                        v1::DriftReport* out) override {
    return call(ctx, "GetDrift", Scope::kRead, [&] {
      auto d = service_.drift({req->map(), req->run()});
      if (!d) return d.status();
      toProto(*d, out);
      return Status::ok();
    });
  }
  grpc::Status GetViews(grpc::ServerContext* ctx, const v1::GetViewsRequest* req,
                        v1::ViewsResponse* out) override {
    return call(ctx, "GetViews", Scope::kRead, [&] {
      api::ViewsAtRequest r;
      r.map = req->map();
      r.p_W = {req->x(), req->y(), req->z()};
      auto v = service_.viewsAt(r);
      if (!v) return v.status();
      toProto(*v, out);
      return Status::ok();
    });
  }
  grpc::Status Snapshot(grpc::ServerContext* ctx, const v1::SnapshotRequest* req,
                        v1::SnapshotInfo* out) override {
    return call(ctx, "Snapshot", Scope::kWrite, [&] {
      auto s = service_.takeSnapshot({req->map()});
      if (!s) return s.status();
      toProto(*s, out);
      return Status::ok();
    });
  }
  grpc::Status Compare(grpc::ServerContext* ctx, const v1::CompareRequest* req,
                       v1::CompareResponse* out) override {
    return call(ctx, "Compare", Scope::kRead, [&] {
      auto r = compareFromProto(*req);
      if (!r) return r.status();
      auto c = service_.compare(*r);
      if (!c) return c.status();
      toProto(*c, out);
      return Status::ok();
    });
  }

 private:
  Status ingestOne(const v1::IngestRequest& req, v1::IngestAck* out) {
    auto r = ingestFromProto(req);
    if (!r) return r.status();
    auto ack = service_.ingest(std::move(*r));
    if (!ack) return ack.status();
    metrics_.addIngested(ack->measurements, 1);
    out->set_acked_seq(ack->acked_seq);
    out->set_client_batch_id(req.client_batch_id());
    out->set_measurements(ack->measurements);
    return Status::ok();
  }

  template <class Fn>
  grpc::Status call(grpc::ServerContext* ctx, const char* method, Scope scope, Fn&& fn) {
    const auto t0 = Clock::now();
    grpc::Status result;
    Status status;
    if (auth_.enabled()) {
      std::string header;
      const auto& md = ctx->client_metadata();
      if (auto it = md.find("authorization"); it != md.end()) {
        header.assign(it->second.data(), it->second.size());
      }
      switch (auth_.check(header, scope)) {
        case AuthResult::kUnauthenticated:
          result = {grpc::StatusCode::UNAUTHENTICATED, "a valid bearer token is required"};
          break;
        case AuthResult::kForbidden:
          result = {grpc::StatusCode::PERMISSION_DENIED,
                    std::string("the token lacks the ") +
                        (scope == Scope::kWrite ? "write" : "read") + " scope"};
          break;
        case AuthResult::kAllowed:
          break;
      }
    }
    if (result.ok()) {
      try {
        status = fn();
        if (!status.field().empty()) {
          ctx->AddTrailingMetadata("adit-error-field", protoFieldName(status.field()));
        }
        result = toGrpc(status);
      } catch (const std::exception& e) {
        status = Status(StatusCode::kInternal, std::string("unhandled exception: ") + e.what());
        result = {grpc::StatusCode::INTERNAL, "internal error"};
      } catch (...) {
        status = Status(StatusCode::kInternal, "unhandled non-standard exception");
        result = {grpc::StatusCode::INTERNAL, "internal error"};
      }
    }
    const double dt = std::chrono::duration<double>(Clock::now() - t0).count();
    metrics_.observeRequest("grpc", method, static_cast<int>(result.error_code()), dt);
    const auto code = result.error_code();
    if (code == grpc::StatusCode::INTERNAL || code == grpc::StatusCode::DATA_LOSS ||
        code == grpc::StatusCode::UNKNOWN) {
      spdlog::error("transport=grpc method={} status={} ms={:.3f} cause=\"{}\"", method,
                    static_cast<int>(code), dt * 1e3, status.toString());
    } else {
      spdlog::debug("transport=grpc method={} status={} ms={:.3f}{}", method,
                    static_cast<int>(code), dt * 1e3,
                    result.ok() ? "" : " error=\"" + result.error_message() + "\"");
    }
    return result;
  }

  api::MapService& service_;
  Metrics& metrics_;
  const Authorizer& auth_;
  std::atomic<bool>& stopping_;
};

}  // namespace

struct GrpcServer::Impl {
  const ServerConfig& config;
  std::atomic<bool> stopping{false};
  MapServiceImpl impl;
  std::unique_ptr<grpc::Server> server;

  Impl(api::MapService& s, const ServerConfig& c, Metrics& m, const Authorizer& a)
      : config(c), impl(s, m, a, stopping) {}
};

GrpcServer::GrpcServer(api::MapService& service, const ServerConfig& config, Metrics& metrics,
                       const Authorizer& auth)
    : impl_(std::make_unique<Impl>(service, config, metrics, auth)) {}

GrpcServer::~GrpcServer() {
  if (impl_->server) shutdown(0);
}

StatusOr<int> GrpcServer::start() {
  grpc::EnableDefaultHealthCheckService(true);
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort(impl_->config.grpc.toString(), grpc::InsecureServerCredentials(), &port);
  builder.SetMaxReceiveMessageSize(
      static_cast<int>(std::min<std::size_t>(impl_->config.max_request_bytes, INT32_MAX)));
  builder.SetMaxSendMessageSize(INT32_MAX);
  builder.RegisterService(&impl_->impl);
  impl_->server = builder.BuildAndStart();
  if (!impl_->server || port == 0) {
    impl_->server.reset();
    return Status(StatusCode::kUnavailable, "cannot bind " + impl_->config.grpc.toString(), "grpc");
  }
  if (auto* health = impl_->server->GetHealthCheckService()) {
    health->SetServingStatus(true);
    health->SetServingStatus("adit.v1.MapService", true);
  }
  return port;
}

void GrpcServer::shutdown(double grace_s) {
  if (!impl_->server) return;
  impl_->stopping = true;
  if (auto* health = impl_->server->GetHealthCheckService()) health->SetServingStatus(false);
  impl_->server->Shutdown(std::chrono::system_clock::now() +
                          std::chrono::milliseconds(static_cast<long>(grace_s * 1000)));
  impl_->server->Wait();
  impl_->server.reset();
}

}  // namespace adit::server
