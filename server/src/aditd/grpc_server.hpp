// The gRPC transport of aditd: adit.v1.MapService (proto/adit/v1/map_service.proto) over the
// facade, plus the standard grpc.health.v1 health service.
//
// Every RPC runs inside one wrapper (like the REST routes): bearer-token scope from the
// "authorization" metadata, latency metrics, Status -> grpc::Status with the status map's code
// (the offending field in the message and in the "adit-error-field" trailer), exceptions ->
// INTERNAL with a log line. Streams (IngestStream, WatchMesh) end when the client cancels or
// the server shuts down.
#pragma once

#include <memory>

#include "adit/api/map_service.hpp"
#include "auth.hpp"
#include "config.hpp"
#include "metrics.hpp"

namespace adit::server {

class GrpcServer {
 public:
  GrpcServer(api::MapService& service, const ServerConfig& config, Metrics& metrics,
             const Authorizer& auth);
  ~GrpcServer();
  GrpcServer(const GrpcServer&) = delete;
  GrpcServer& operator=(const GrpcServer&) = delete;

  // Binds config.grpc and starts serving on gRPC's own threads; returns the bound port.
  StatusOr<int> start();
  // Marks the health service NOT_SERVING, ends the watch streams, waits up to `grace_s` for
  // in-flight RPCs, then cancels the rest.
  void shutdown(double grace_s);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace adit::server
