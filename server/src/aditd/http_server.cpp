#include "http_server.hpp"
#include "status_map.hpp"

#include <spdlog/spdlog.h>

#include <httplib.h>
#include <algorithm>
#include <cctype>
#include <charconv>
#include <chrono>
#include <cstdio>
#include <deque>
#include <map>
#include <mutex>
#include <optional>
#include <sstream>

#include "json_codec.hpp"
#include "proto_codec.hpp"

namespace adit::server {

namespace {

using Clock = std::chrono::steady_clock;
using httplib::Request;
using httplib::Response;

constexpr const char* kJson = "application/json";
constexpr const char* kProtobuf = "application/x-protobuf";

// True when the client asked for the binary (protobuf) form of a response.
bool acceptsProtobuf(const httplib::Request& req) {
  const std::string accept = req.get_header_value("Accept");
  return accept.find(kProtobuf) != std::string::npos ||
         accept.find("application/protobuf") != std::string::npos;
}

// The outcome of a handler: a Status (error), or a body already set on the response.
using HandlerFn = std::function<Status(const Request&, Response&)>;

void setJson(Response& res, int http_status, const Json& body) {
  res.status = http_status;
  res.set_content(body.dump(), kJson);
}

void setError(Response& res, const Status& s) {
  setJson(res, httpStatusFor(s.code()), errorJson(s));
}

std::string pathArg(const Request& req, std::size_t i) {
  return i < req.matches.size() ? req.matches[i].str() : std::string();
}

// Query parameters: a typed value or a Status naming the parameter.
StatusOr<double> doubleParam(const Request& req, const char* name) {
  const std::string v = req.get_param_value(name);
  double d = 0;
  const auto [p, ec] = std::from_chars(v.data(), v.data() + v.size(), d);
  if (v.empty() || ec != std::errc() || p != v.data() + v.size()) {
    return Status::invalidArgument(name, "must be a number");
  }
  return d;
}

StatusOr<std::uint64_t> uintParam(const Request& req, const char* name) {
  const std::string v = req.get_param_value(name);
  std::uint64_t u = 0;
  const auto [p, ec] = std::from_chars(v.data(), v.data() + v.size(), u);
  if (v.empty() || ec != std::errc() || p != v.data() + v.size()) {
    return Status::invalidArgument(name, "must be a non-negative integer");
  }
  return u;
}

StatusOr<std::vector<double>> doubleListParam(const Request& req, const char* name) {
  std::vector<double> out;
  std::stringstream ss(req.get_param_value(name));
  std::string item;
  while (std::getline(ss, item, ',')) {
    double d = 0;
    const auto [p, ec] = std::from_chars(item.data(), item.data() + item.size(), d);
    if (item.empty() || ec != std::errc() || p != item.data() + item.size()) {
      return Status::invalidArgument(name, "must be a comma-separated list of numbers");
    }
    out.push_back(d);
  }
  return out;
}

bool isProtobuf(const Request& req) {
  const std::string ct = req.get_header_value("Content-Type");
  return ct.rfind(kProtobuf, 0) == 0 || ct.rfind("application/protobuf", 0) == 0;
}

// An encoded mesh response, immutable once made, shared by every client that asks for the
// same thing.
struct MeshBody {
  std::string bytes;
  std::string content_type;
  std::uint64_t version = 0;
  std::size_t vertex_count = 0, triangle_count = 0;
};

// Encoded mesh responses per (map, published version, since, format, encoding). Many clients
// poll the same map (the web viewer, `mesh?since=` pollers): all that hold the previous
// version ask for the same delta, so it is encoded once per version, and sent from the shared
// bytes (no per-request copy, allocation or compression). The first request for a key
// encodes, concurrent ones wait for it. Bounded by kMaxEntries and kMaxBytes, oldest first
// out; a version never changes once published, so entries never go stale.
class MeshBodyCache {
 public:
  static constexpr std::size_t kMaxEntries = 32;
  static constexpr std::size_t kMaxBytes = 256u << 20;

  struct Key {
    std::string map;
    std::uint64_t version = 0;
    std::optional<std::uint64_t> since;
    int format = 0;
    bool protobuf = false;
    auto operator<=>(const Key&) const = default;
  };

  // The cached body for `key`, or make() (cached when its version is the key's: a version
  // published meanwhile answers this request only).
  StatusOr<std::shared_ptr<const MeshBody>> get(const Key& key,
                                                const std::function<StatusOr<MeshBody>()>& make) {
    std::shared_ptr<Slot> slot;
    {
      std::lock_guard lock(mutex_);
      auto [it, inserted] = slots_.try_emplace(key);
      if (inserted) {
        it->second = std::make_shared<Slot>();
        order_.push_back(key);
      }
      slot = it->second;
    }
    std::lock_guard slot_lock(slot->mutex);
    if (slot->body) return slot->body;
    StatusOr<MeshBody> made = make();
    if (!made || made->version != key.version) {
      forget(key);
      if (!made) return made.status();
      return std::make_shared<const MeshBody>(std::move(*made));
    }
    slot->body = std::make_shared<const MeshBody>(std::move(*made));
    {
      std::lock_guard lock(mutex_);
      bytes_ += slot->body->bytes.size();
      evict();
    }
    return slot->body;
  }

 private:
  struct Slot {
    std::mutex mutex;
    std::shared_ptr<const MeshBody> body;
  };

  void forget(const Key& key) {
    std::lock_guard lock(mutex_);
    slots_.erase(key);
    order_.erase(std::remove(order_.begin(), order_.end(), key), order_.end());
  }

  // mutex_ held. Drops the oldest entries (a request still sending one keeps it alive).
  void evict() {
    while (!order_.empty() && (order_.size() > kMaxEntries || bytes_ > kMaxBytes)) {
      auto it = slots_.find(order_.front());
      if (it != slots_.end()) {
        if (it->second->body) bytes_ -= it->second->body->bytes.size();
        slots_.erase(it);
      }
      order_.pop_front();
    }
  }

  std::mutex mutex_;
  std::map<Key, std::shared_ptr<Slot>> slots_;
  std::deque<Key> order_;
  std::size_t bytes_ = 0;
};

// Sends `body` from its shared bytes: httplib writes straight from them (a content provider
// with a known length is neither copied nor compressed).
void sendShared(Response& res, std::shared_ptr<const MeshBody> body) {
  res.status = 200;
  res.set_header("X-Adit-Mesh-Version", std::to_string(body->version));
  res.set_header("X-Adit-Vertex-Count", std::to_string(body->vertex_count));
  res.set_header("X-Adit-Triangle-Count", std::to_string(body->triangle_count));
  if (body->bytes.empty()) {
    res.set_content("", body->content_type);
    return;
  }
  const std::size_t n = body->bytes.size();
  const std::string type = body->content_type;
  res.set_content_provider(
      n, type,
      [body = std::move(body)](std::size_t offset, std::size_t length, httplib::DataSink& sink) {
        return sink.write(body->bytes.data() + offset, length);
      });
}

}  // namespace

struct HttpServer::Impl {
  api::MapService& service;
  const ServerConfig& config;
  Metrics& metrics;
  const Authorizer& auth;
  httplib::Server svr;
  MeshBodyCache mesh_cache;

  Impl(api::MapService& s, const ServerConfig& c, Metrics& m, const Authorizer& a)
      : service(s), config(c), metrics(m), auth(a) {}

  // Registers one route behind the common wrapper.
  void route(const char* method, const std::string& pattern, const std::string& name,
             std::optional<Scope> scope, HandlerFn fn) {
    auto handler = [this, name, scope, fn = std::move(fn), method](const Request& req,
                                                                   Response& res) {
      const auto t0 = Clock::now();
      Status status;
      try {
        const AuthResult a = scope ? auth.check(req.get_header_value("Authorization"), *scope)
                                   : AuthResult::kAllowed;
        if (a == AuthResult::kUnauthenticated) {
          res.set_header("WWW-Authenticate", "Bearer");
          setJson(res, 401,
                  Json{{"error",
                        {{"code", "UNAUTHENTICATED"},
                         {"message", "a valid bearer token is required"},
                         {"field", "Authorization"}}}});
        } else if (a == AuthResult::kForbidden) {
          setJson(res, 403,
                  Json{{"error",
                        {{"code", "PERMISSION_DENIED"},
                         {"message", std::string("the token lacks the ") +
                                         (*scope == Scope::kWrite ? "write" : "read") + " scope"},
                         {"field", "Authorization"}}}});
        } else {
          status = fn(req, res);
          if (!status.isOk()) setError(res, status);
        }
      } catch (const std::exception& e) {
        status = Status(StatusCode::kInternal, std::string("unhandled exception: ") + e.what());
        setError(res, Status(StatusCode::kInternal, "internal error"));
      } catch (...) {
        status = Status(StatusCode::kInternal, "unhandled non-standard exception");
        setError(res, Status(StatusCode::kInternal, "internal error"));
      }
      const double dt = std::chrono::duration<double>(Clock::now() - t0).count();
      metrics.observeRequest("http", name, res.status, dt);
      // The handler's own time (request parsed to response ready, the same figure as the
      // /metrics histogram), so a client can tell server work from queueing and transfer.
      char timing[48];
      std::snprintf(timing, sizeof timing, "handler;dur=%.3f", dt * 1e3);
      res.set_header("Server-Timing", timing);
      if (res.status >= 500) {
        spdlog::error("transport=http method={} path={} route={} status={} ms={:.3f} cause=\"{}\"",
                      method, req.path, name, res.status, dt * 1e3, status.toString());
      } else {
        spdlog::debug(
            "transport=http method={} path={} route={} status={} ms={:.3f} bytes_in={} "
            "bytes_out={}{}",
            method, req.path, name, res.status, dt * 1e3, req.body.size(), res.body.size(),
            status.isOk() ? "" : " error=\"" + status.toString() + "\"");
      }
    };
    const std::string m = method;
    if (m == "GET") {
      svr.Get(pattern, handler);
    } else if (m == "POST") {
      svr.Post(pattern, handler);
    } else if (m == "DELETE") {
      svr.Delete(pattern, handler);
    }
  }

  void registerRoutes();
};

void HttpServer::Impl::registerRoutes() {
  const std::string kName = "([^/]+)";
  const std::string kMap = "/v1/maps/" + kName;
  const std::string kRun = kMap + "/runs/" + kName;

  route("GET", "/healthz", "/healthz", std::nullopt, [](const Request&, Response& res) {
    setJson(res, 200, Json{{"status", "ok"}});
    return Status::ok();
  });

  route("GET", "/metrics", "/metrics", Scope::kRead, [this](const Request&, Response& res) {
    const api::ServiceMetrics m = service.metrics();
    Metrics::Gauges g;
    g.queue_depth = m.queue_depth;
    g.wal_bytes = m.wal_bytes;
    g.voxels = m.voxel_count;
    g.maps = m.maps;
    g.memory_bytes = m.memory_bytes;
    g.measurements_fused_total = m.measurements_fused_total;
    g.batches_fused_total = m.batches_fused_total;
    g.batches_rejected_total = m.batches_rejected_total;
    res.status = 200;
    res.set_content(metrics.render(g), "text/plain; version=0.0.4");
    return Status::ok();
  });

  // --- maps ---
  route("POST", "/v1/maps", "/v1/maps", Scope::kWrite, [this](const Request& req, Response& res) {
    auto body = parseJsonBody(req.body);
    if (!body) return body.status();
    auto r = createMapFromJson(*body);
    if (!r) return r.status();
    auto info = service.createMap(*r);
    if (!info) return info.status();
    setJson(res, 201, toJson(*info));
    return Status::ok();
  });
  route("GET", "/v1/maps", "/v1/maps", Scope::kRead, [this](const Request&, Response& res) {
    Json maps = Json::array();
    for (const auto& m : service.listMaps()) maps.push_back(toJson(m));
    setJson(res, 200, Json{{"maps", std::move(maps)}});
    return Status::ok();
  });
  route("GET", kMap, "/v1/maps/{map}", Scope::kRead, [this](const Request& req, Response& res) {
    auto info = service.getMap({pathArg(req, 1)});
    if (!info) return info.status();
    setJson(res, 200, toJson(*info));
    return Status::ok();
  });
  route("DELETE", kMap, "/v1/maps/{map}", Scope::kWrite, [this](const Request& req, Response& res) {
    Status s = service.deleteMap({pathArg(req, 1)});
    if (!s) return s;
    setJson(res, 200, Json{{"deleted", pathArg(req, 1)}});
    return Status::ok();
  });
  route("GET", kMap + "/wait", "/v1/maps/{map}/wait", Scope::kRead,
        [this](const Request& req, Response& res) {
          api::WaitFusedRequest w;
          w.map = pathArg(req, 1);
          auto seq = uintParam(req, "seq");
          if (!seq) return seq.status();
          w.seq = *seq;
          if (req.has_param("timeout_ms")) {
            auto t = uintParam(req, "timeout_ms");
            if (!t) return t.status();
            w.timeout_ms = static_cast<std::int64_t>(std::min<std::uint64_t>(*t, 3'600'000));
          }
          Status s = service.waitFused(w);
          if (!s) return s;
          setJson(res, 200, Json{{"fused_seq_at_least", w.seq}});
          return Status::ok();
        });

  // --- runs ---
  route("POST", kMap + "/runs", "/v1/maps/{map}/runs", Scope::kWrite,
        [this](const Request& req, Response& res) {
          auto body = parseJsonBody(req.body);
          if (!body) return body.status();
          auto r = createRunFromJson(pathArg(req, 1), *body);
          if (!r) return r.status();
          auto info = service.createRun(*r);
          if (!info) return info.status();
          setJson(res, 201, toJson(*info));
          return Status::ok();
        });
  route("GET", kMap + "/runs", "/v1/maps/{map}/runs", Scope::kRead,
        [this](const Request& req, Response& res) {
          auto runs = service.listRuns({pathArg(req, 1)});
          if (!runs) return runs.status();
          Json a = Json::array();
          for (const auto& r : *runs) a.push_back(toJson(r));
          setJson(res, 200, Json{{"runs", std::move(a)}});
          return Status::ok();
        });
  route("GET", kRun, "/v1/maps/{map}/runs/{run}", Scope::kRead,
        [this](const Request& req, Response& res) {
          auto info = service.getRun({pathArg(req, 1), pathArg(req, 2)});
          if (!info) return info.status();
          setJson(res, 200, toJson(*info));
          return Status::ok();
        });
  route(
      "POST", kRun + "/measurements", "/v1/maps/{map}/runs/{run}/measurements", Scope::kWrite,
      [this](const Request& req, Response& res) {
        StatusOr<api::IngestRequest> r = Status::ok();
        if (isProtobuf(req)) {
          adit::v1::IngestRequest msg;
          if (!msg.ParseFromString(req.body)) {
            return Status::invalidArgument("body", "not a valid adit.v1.IngestRequest message");
          }
          msg.set_map(pathArg(req, 1));
          msg.set_run(pathArg(req, 2));
          r = ingestFromProto(msg);
        } else {
          auto body = parseJsonBody(req.body);
          if (!body) return body.status();
          r = ingestFromJson(pathArg(req, 1), pathArg(req, 2), *body);
        }
        if (!r) return r.status();
        auto ack = service.ingest(std::move(*r));
        if (!ack) return ack.status();
        metrics.addIngested(ack->measurements, 1);
        setJson(res, 200, Json{{"acked_seq", ack->acked_seq}, {"measurements", ack->measurements}});
        return Status::ok();
      });
  route("POST", kRun + "/stop", "/v1/maps/{map}/runs/{run}/stop", Scope::kWrite,
        [this](const Request& req, Response& res) {
          auto info = service.stopRun({pathArg(req, 1), pathArg(req, 2)});
          if (!info) return info.status();
          setJson(res, 200, toJson(*info));
          return Status::ok();
        });
  route("GET", kRun + "/trajectory", "/v1/maps/{map}/runs/{run}/trajectory", Scope::kRead,
        [this](const Request& req, Response& res) {
          auto t = service.trajectory({pathArg(req, 1), pathArg(req, 2)});
          if (!t) return t.status();
          setJson(res, 200, toJson(*t));
          return Status::ok();
        });
  route("GET", kRun + "/drift", "/v1/maps/{map}/runs/{run}/drift", Scope::kRead,
        [this](const Request& req, Response& res) {
          auto d = service.drift({pathArg(req, 1), pathArg(req, 2)});
          if (!d) return d.status();
          setJson(res, 200, toJson(*d));
          return Status::ok();
        });

  // --- queries ---
  route("GET", kMap + "/mesh", "/v1/maps/{map}/mesh", Scope::kRead,
        [this](const Request& req, Response& res) {
          api::MeshRequest r;
          r.map = pathArg(req, 1);
          if (req.has_param("format")) {
            std::string name = req.get_param_value("format");
            std::transform(name.begin(), name.end(), name.begin(),
                           [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
            if (name == "qmesh") {
              r.quantised = true;  // deltas only: MeshRequest::validate names "format"
            } else {
              auto f = mapping::parseMeshFormat(name);
              if (!f) return f.status();
              r.format = *f;
            }
          }
          if (req.has_param("since")) {
            auto s = uintParam(req, "since");
            if (!s) return s.status();
            r.since = *s;
          }
          if (req.has_param("bbox")) {
            auto b = doubleListParam(req, "bbox");
            if (!b) return b.status();
            if (b->size() != 6) {
              return Status::invalidArgument("bbox", "must be minx,miny,minz,maxx,maxy,maxz");
            }
            const auto& v = *b;
            r.bbox = api::BoundingBox{{v[0], v[1], v[2]}, {v[3], v[4], v[5]}};
          }
          if (req.has_param("wait_seq")) {
            // Read-your-writes: wait until the batch with this seq is fused.
            auto w = uintParam(req, "wait_seq");
            if (!w) return w.status();
            Status s = service.waitFused(r.map, *w, std::chrono::milliseconds(30'000));
            if (!s) return s;
          }
          const bool protobuf = r.since && acceptsProtobuf(req);
          const auto encode = [&]() -> StatusOr<MeshBody> {
            auto m = service.mesh(r);
            if (!m) return m.status();
            MeshBody body;
            body.version = m->version;
            body.vertex_count = m->vertex_count;
            body.triangle_count = m->triangle_count;
            if (m->delta && protobuf) {
              // The compact binary delta: adit.v1.MeshResponse, block bytes as they are (no
              // base64, no JSON), for clients that poll often.
              adit::v1::MeshResponse msg;
              toProto(*m, &msg);
              body.bytes = msg.SerializeAsString();
              body.content_type = kProtobuf;
            } else if (m->delta) {
              body.bytes = meshDeltaJsonText(*m);
              body.content_type = kJson;
            } else {
              body.bytes = std::move(m->bytes);
              body.content_type = m->mime_type;
            }
            return body;
          };
          if (r.bbox) {
            // A box selects blocks per request: not worth caching.
            auto body = encode();
            if (!body) return body.status();
            sendShared(res, std::make_shared<const MeshBody>(std::move(*body)));
            return Status::ok();
          }
          auto version = service.meshVersion({r.map});
          if (!version) return version.status();
          // (Format key: a mapping::MeshFormat, or -1 for the quantised blocks.)
          auto body = mesh_cache.get(
              {r.map, *version, r.since, r.quantised ? -1 : static_cast<int>(r.format), protobuf},
              encode);
          if (!body) return body.status();
          sendShared(res, std::move(*body));
          return Status::ok();
        });
  route("GET", kMap + "/views", "/v1/maps/{map}/views", Scope::kRead,
        [this](const Request& req, Response& res) {
          api::ViewsAtRequest r;
          r.map = pathArg(req, 1);
          for (int i = 0; i < 3; ++i) {
            const char* name = i == 0 ? "x" : (i == 1 ? "y" : "z");
            auto v = doubleParam(req, name);
            if (!v) return v.status();
            r.p_W[i] = *v;
          }
          auto v = service.viewsAt(r);
          if (!v) return v.status();
          setJson(res, 200, toJson(*v));
          return Status::ok();
        });
  route("POST", kMap + "/snapshot", "/v1/maps/{map}/snapshot", Scope::kWrite,
        [this](const Request& req, Response& res) {
          auto s = service.takeSnapshot({pathArg(req, 1)});
          if (!s) return s.status();
          setJson(res, 201, toJson(*s));
          return Status::ok();
        });
  route("GET", kMap + "/snapshot", "/v1/maps/{map}/snapshot", Scope::kRead,
        [this](const Request& req, Response& res) {
          auto s = service.lastSnapshot({pathArg(req, 1)});
          if (!s) return s.status();
          setJson(res, 200, toJson(*s));
          return Status::ok();
        });
  route("GET", kMap + "/compare", "/v1/maps/{map}/compare", Scope::kRead,
        [this](const Request& req, Response& res) {
          api::CompareRequest r;
          r.map = pathArg(req, 1);
          r.run = req.get_param_value("run");
          r.reference_ply_path = req.get_param_value("reference");
          if (req.has_param("sampling")) {
            const std::string k = req.get_param_value("sampling");
            if (k == "vertices") {
              r.sampling.kind = mapping::MeshSampling::Kind::kVertices;
            } else if (k != "area") {
              return Status::invalidArgument("sampling", "must be \"area\" or \"vertices\"");
            }
          }
          if (req.has_param("samples_per_m2")) {
            auto v = doubleParam(req, "samples_per_m2");
            if (!v) return v.status();
            r.sampling.samples_per_m2 = *v;
          }
          if (req.has_param("seed")) {
            auto v = uintParam(req, "seed");
            if (!v) return v.status();
            r.sampling.seed = *v;
          }
          if (req.has_param("max_distance_m")) {
            auto v = doubleParam(req, "max_distance_m");
            if (!v) return v.status();
            r.options.max_distance_m = *v;
          }
          if (req.has_param("thresholds")) {
            auto v = doubleListParam(req, "thresholds");
            if (!v) return v.status();
            r.options.thresholds_m = *v;
          }
          auto c = service.compare(r);
          if (!c) return c.status();
          setJson(res, 200, toJson(*c));
          return Status::ok();
        });
}

HttpServer::HttpServer(api::MapService& service, const ServerConfig& config, Metrics& metrics,
                       const Authorizer& auth)
    : impl_(std::make_unique<Impl>(service, config, metrics, auth)) {
  auto& svr = impl_->svr;
  const auto threads = static_cast<std::size_t>(config.http_threads);
  svr.new_task_queue = [threads] { return new httplib::ThreadPool(threads); };
  svr.set_payload_max_length(config.max_request_bytes);
  svr.set_keep_alive_max_count(1000);
  // Refuse oversized bodies before reading them, with a JSON error.
  svr.set_pre_routing_handler([this](const Request& req, Response& res) {
    const std::string len = req.get_header_value("Content-Length");
    std::uint64_t n = 0;
    const auto [p, ec] = std::from_chars(len.data(), len.data() + len.size(), n);
    if (!len.empty() && ec == std::errc() && n > impl_->config.max_request_bytes) {
      res.set_header("Connection", "close");
      setJson(res, 413,
              Json{{"error",
                    {{"code", "RESOURCE_EXHAUSTED"},
                     {"message", "request body of " + len + " bytes exceeds the limit of " +
                                     std::to_string(impl_->config.max_request_bytes)},
                     {"field", "body"}}}});
      impl_->metrics.observeRequest("http", "(too large)", 413, 0);
      return httplib::Server::HandlerResponse::Handled;
    }
    return httplib::Server::HandlerResponse::Unhandled;
  });
  // Unknown routes and httplib's own errors get a JSON body too.
  svr.set_error_handler(httplib::Server::HandlerWithResponse([](const Request& req, Response& res) {
    if (!res.body.empty()) return httplib::Server::HandlerResponse::Unhandled;
    const char* code = res.status == 404   ? "NOT_FOUND"
                       : res.status == 413 ? "RESOURCE_EXHAUSTED"
                       : res.status < 500  ? "INVALID_ARGUMENT"
                                           : "INTERNAL";
    setJson(res, res.status,
            Json{{"error",
                  {{"code", code},
                   {"message", res.status == 404 ? "no route for " + req.method + " " + req.path
                                                 : "HTTP status " + std::to_string(res.status)},
                   {"field", nullptr}}}});
    return httplib::Server::HandlerResponse::Handled;
  }));
  svr.set_exception_handler([](const Request& req, Response& res, std::exception_ptr ep) {
    std::string what = "unknown";
    try {
      if (ep) std::rethrow_exception(ep);
    } catch (const std::exception& e) {
      what = e.what();
    } catch (...) {
    }
    spdlog::error("http {} {}: unhandled exception: {}", req.method, req.path, what);
    setError(res, Status(StatusCode::kInternal, "internal error"));
  });
  impl_->registerRoutes();
  if (!config.web_dir.empty()) {
    svr.Get("/viewer", [](const Request&, Response& res) { res.set_redirect("/viewer/"); });
    if (svr.set_mount_point("/viewer/", config.web_dir)) {
      spdlog::info("serving {} under /viewer/", config.web_dir);
    } else {
      spdlog::warn("web_dir {} is not a directory: /viewer/ is not served", config.web_dir);
    }
  }
}

HttpServer::~HttpServer() = default;

StatusOr<int> HttpServer::bind() {
  const auto& ep = impl_->config.http;
  if (ep.port == 0) {
    const int port = impl_->svr.bind_to_any_port(ep.host);
    if (port <= 0) return Status(StatusCode::kUnavailable, "cannot bind " + ep.toString(), "http");
    return port;
  }
  if (!impl_->svr.bind_to_port(ep.host, ep.port)) {
    return Status(StatusCode::kUnavailable, "cannot bind " + ep.toString(), "http");
  }
  return ep.port;
}

bool HttpServer::run() { return impl_->svr.listen_after_bind(); }

void HttpServer::stop() { impl_->svr.stop(); }

bool HttpServer::running() const { return impl_->svr.is_running(); }

}  // namespace adit::server
