// The REST transport of aditd: routes (docs/api.md) that convert JSON or protobuf bodies to
// the facade's request structs, call one MapService method and convert the answer back.
//
// Every handler runs inside one wrapper that checks the bearer token's scope, times the
// request into the metrics, turns a Status into {"error": {...}} with the status map's HTTP
// code, catches every exception (500, logged with its cause) and logs the request at debug.
// Thread safety: the routes run on httplib's worker pool; the facade is thread-safe.
#pragma once

#include <memory>

#include "adit/api/map_service.hpp"
#include "auth.hpp"
#include "config.hpp"
#include "metrics.hpp"

namespace adit::server {

class HttpServer {
 public:
  HttpServer(api::MapService& service, const ServerConfig& config, Metrics& metrics,
             const Authorizer& auth);
  ~HttpServer();
  HttpServer(const HttpServer&) = delete;
  HttpServer& operator=(const HttpServer&) = delete;

  // Binds config.http (port 0: any free port); returns the bound port.
  StatusOr<int> bind();
  // Serves until stop(); returns false when the listener failed.
  bool run();
  // Stops accepting; in-flight requests finish before run() returns.
  void stop();
  // True once run() is listening (stop() before that has no effect).
  bool running() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace adit::server
