// aditd's configuration: listening addresses, data directory, limits, tokens and logging.
// Read from a JSON file (--config) and then overridden by the command line; docs/api.md lists
// every key.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "adit/api/map_service.hpp"
#include "adit/mapping/status.hpp"

namespace adit::server {

// A host and a TCP port. Port 0 means "any free port" (the bound port is printed on stdout).
struct Endpoint {
  std::string host = "127.0.0.1";
  int port = 0;
  std::string toString() const { return host + ":" + std::to_string(port); }
};

// Parses "HOST:PORT" or ":PORT" or "PORT" (host defaults to 127.0.0.1). `field` names the
// option in the error.
StatusOr<Endpoint> parseEndpoint(const std::string& text, const std::string& field);

enum class Scope { kRead, kWrite };

struct TokenConfig {
  std::string token;
  bool read = true;    // GET routes, read RPCs, /metrics
  bool write = false;  // POST/DELETE routes, mutating RPCs (a write token may also read)
};

struct ServerConfig {
  static constexpr int kDefaultHttpPort = 8080;
  static constexpr int kDefaultGrpcPort = 50051;
  static constexpr std::size_t kDefaultMaxRequestBytes = 64u << 20;  // one large depth batch
  // cpp-httplib keeps one worker thread per open keep-alive connection (until it has been idle
  // for 5 s), so this is the number of keep-alive clients served without queueing: the web
  // viewers, pollers and sensor clients of a site together, with room to spare (an idle
  // worker costs only its stack).
  static constexpr int kDefaultHttpThreads = 64;
  static constexpr double kDefaultShutdownGraceS = 10.0;

  Endpoint http{"127.0.0.1", kDefaultHttpPort};
  Endpoint grpc{"127.0.0.1", kDefaultGrpcPort};
  bool http_enabled = true;
  bool grpc_enabled = true;
  std::string data_dir = "adit-data";
  // The simulator's scenes (the shared data directory holding mines/) for simulator sources
  // that name no data_dir; default: the build's ADIT_SCENES_DIR_DEFAULT.
  std::string scenes_dir;
  std::size_t max_request_bytes = kDefaultMaxRequestBytes;
  int http_threads = kDefaultHttpThreads;
  // In-flight requests get this long to finish after SIGTERM before the servers close.
  double shutdown_grace_s = kDefaultShutdownGraceS;
  // Static files served under /viewer/ (the bundled web viewer); empty or missing: not served.
  std::string web_dir;
  std::string log_level = "info";  // spdlog level name: trace debug info warn error critical off
  // Empty: no authentication. Otherwise every route but /healthz needs a bearer token.
  std::vector<TokenConfig> tokens;
  // The facade's settings (storage_dir is set from data_dir): queue, snapshot and WAL limits.
  api::ServiceConfig service;
};

// Reads a JSON config file into `config` (keys not present keep their values). Errors name the
// file or the key ("tokens[1].scopes").
Status loadConfigFile(const std::string& path, ServerConfig& config);

// Parses a JSON config document (the file's text).
Status parseConfigJson(const std::string& text, ServerConfig& config);

}  // namespace adit::server
