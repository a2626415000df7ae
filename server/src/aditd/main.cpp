// aditd: the adit map server. REST (cpp-httplib) and gRPC over one api::MapService.
//
//   aditd --http 127.0.0.1:8080 --grpc 127.0.0.1:50051 --data DIR [--config FILE]
//
// Port 0 binds any free port; once both listeners are bound, one line
//   aditd: http 127.0.0.1:PORT grpc 127.0.0.1:PORT
// goes to stdout (tests and scripts read the ports from it). SIGTERM / SIGINT: stop accepting,
// let in-flight requests finish, close the facade (which fuses what is queued) and exit 0.
#include <malloc.h>
#include <signal.h>
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>

#include <CLI/CLI.hpp>
#include <atomic>
#include <cstdio>
#include <thread>

#include "adit/api/map_service.hpp"
#include "auth.hpp"
#include "config.hpp"
#include "grpc_server.hpp"
#include "http_server.hpp"
#include "metrics.hpp"

namespace {

int fail(const adit::Status& s) {
  spdlog::critical("{}", s.toString());
  return 2;
}

}  // namespace

int main(int argc, char** argv) {
  using namespace adit;
  using namespace adit::server;

  // aditd allocates and frees buffers of hundreds of KB to MB per request and per fused frame
  // (request bodies, depth images, mesh encodings). glibc would return them to the kernel
  // (mmap'ed chunks, heap trimming) and take them back as fresh pages, which cost about 10 us
  // per 4 KiB page on first touch (DESIGN.md): keep freed memory in the heap for reuse. The
  // process's footprint stays at its working set's high-water mark.
  ::mallopt(M_MMAP_THRESHOLD, 32 << 20);  // glibc's maximum
  ::mallopt(M_TRIM_THRESHOLD, 512 << 20);

  CLI::App app{"aditd: the adit volumetric map server (REST and gRPC)"};
  std::string config_path, http_text, grpc_text, data_dir, log_level, web_dir, scenes_dir;
  std::size_t max_request_bytes = 0;
  app.add_option("--config", config_path, "JSON config file (docs/api.md lists the keys)");
  app.add_option("--http", http_text, "HTTP listen address HOST:PORT (port 0: any)");
  app.add_option("--grpc", grpc_text, "gRPC listen address HOST:PORT (port 0: any)");
  app.add_option("--data", data_dir, "data directory (maps, WAL, snapshots)");
  app.add_option("--web", web_dir, "directory served under /viewer/ (the web viewer bundle)");
  app.add_option("--log-level", log_level, "trace, debug, info, warn, error, critical, off");
  app.add_option("--scenes", scenes_dir,
                 "simulator scenes directory (holds mines/) for simulator run sources");
  app.add_option("--max-request-bytes", max_request_bytes, "request body limit");
  CLI11_PARSE(app, argc, argv);

  spdlog::set_default_logger(spdlog::stderr_color_mt("aditd"));
  spdlog::set_pattern("%Y-%m-%dT%H:%M:%S.%e %^%l%$ [%t] %v");

  ServerConfig config;
#ifdef ADIT_WEB_DIR_DEFAULT
  config.web_dir = ADIT_WEB_DIR_DEFAULT;  // the bundle of this build tree
#endif
#ifdef ADIT_SCENES_DIR_DEFAULT
  config.scenes_dir = ADIT_SCENES_DIR_DEFAULT;  // the shared data beside the source tree
#endif
  if (!config_path.empty()) {
    if (Status s = loadConfigFile(config_path, config); !s) return fail(s);
  }
  if (!http_text.empty()) {
    auto ep = parseEndpoint(http_text, "--http");
    if (!ep) return fail(ep.status());
    config.http = *ep;
    config.http_enabled = true;
  }
  if (!grpc_text.empty()) {
    auto ep = parseEndpoint(grpc_text, "--grpc");
    if (!ep) return fail(ep.status());
    config.grpc = *ep;
    config.grpc_enabled = true;
  }
  if (!data_dir.empty()) config.data_dir = data_dir;
  if (!log_level.empty()) config.log_level = log_level;
  if (!web_dir.empty()) config.web_dir = web_dir;
  if (!scenes_dir.empty()) config.scenes_dir = scenes_dir;
  if (max_request_bytes > 0) config.max_request_bytes = max_request_bytes;
  const auto level = spdlog::level::from_str(config.log_level);
  if (level == spdlog::level::off && config.log_level != "off") {
    return fail(Status::invalidArgument("log_level", "unknown level '" + config.log_level + "'"));
  }
  spdlog::set_level(level);

  // Signals are taken by sigwait below: block them before any thread exists so that every
  // thread (facade executors, gRPC, httplib) inherits the mask.
  sigset_t sigs;
  sigemptyset(&sigs);
  sigaddset(&sigs, SIGTERM);
  sigaddset(&sigs, SIGINT);
  pthread_sigmask(SIG_BLOCK, &sigs, nullptr);
  ::signal(SIGPIPE, SIG_IGN);

  config.service.storage_dir = config.data_dir;
  config.service.scenes_dir = config.scenes_dir;
  auto opened = api::MapService::open(config.service);
  if (!opened) return fail(opened.status());
  std::unique_ptr<api::MapService> service = std::move(*opened);
  for (const auto& m : service->recoveryReport().maps) {
    spdlog::info(
        "recovered map {}: snapshot seq {}, {} batches replayed, {} bytes truncated, "
        "acked seq {}",
        m.map, m.snapshot_seq ? std::to_string(*m.snapshot_seq) : "none", m.replayed_batches,
        m.truncated_bytes, m.acked_seq);
    for (const auto& w : m.warnings) spdlog::warn("map {}: {}", m.map, w);
  }

  Metrics metrics;
  const Authorizer auth(config.tokens);
  GrpcServer grpc_server(*service, config, metrics, auth);
  HttpServer http_server(*service, config, metrics, auth);

  int grpc_port = 0, http_port = 0;
  if (config.grpc_enabled) {
    auto p = grpc_server.start();
    if (!p) return fail(p.status());
    grpc_port = *p;
  }
  if (config.http_enabled) {
    auto p = http_server.bind();
    if (!p) {
      grpc_server.shutdown(0);
      return fail(p.status());
    }
    http_port = *p;
  }
  std::printf("aditd: http %s:%d grpc %s:%d\n", config.http.host.c_str(), http_port,
              config.grpc.host.c_str(), grpc_port);
  std::fflush(stdout);
  spdlog::info("serving data {} (http {}, grpc {}, auth {})", service->storageDir(),
               config.http_enabled ? config.http.host + ":" + std::to_string(http_port) : "off",
               config.grpc_enabled ? config.grpc.host + ":" + std::to_string(grpc_port) : "off",
               auth.enabled() ? "on" : "off");

  std::atomic<bool> http_failed{false};
  std::thread http_thread;
  if (config.http_enabled) {
    http_thread = std::thread([&] {
      if (!http_server.run()) http_failed = true;
    });
  }

  int exit_code = 0;
  while (true) {
    timespec timeout{0, 200'000'000};
    const int sig = sigtimedwait(&sigs, nullptr, &timeout);
    if (sig == SIGTERM || sig == SIGINT) {
      spdlog::info("signal {}: shutting down", sig);
      break;
    }
    if (http_failed) {
      spdlog::error("the HTTP listener failed");
      exit_code = 1;
      break;
    }
  }
  // Stop accepting on both transports; in-flight requests finish (httplib drains its pool,
  // gRPC waits up to the grace period).
  if (config.http_enabled) {
    while (!http_server.running() && !http_failed) {
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    }
    http_server.stop();
    http_thread.join();
  }
  grpc_server.shutdown(config.shutdown_grace_s);
  service.reset();  // fuses what is queued and closes the WAL
  spdlog::info("stopped");
  return exit_code;
}
