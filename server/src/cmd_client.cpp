// Eigen (through the RGB-D reader) before httplib: httplib.h pulls in system headers whose
// macros break Eigen's product kernels when they come first.
#include "cmd_client.hpp"
#include "adit/tracking/sources/rgbd_sequence.hpp"

#include <httplib.h>

#include <unistd.h>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>

namespace adit::cli {

namespace {

using Json = nlohmann::json;

struct ServerArgs {
  std::string url = "http://127.0.0.1:8080";
  std::string token;  // or $ADIT_TOKEN
  double timeout_s = 120;
};

void addServerOptions(CLI::App* cmd, ServerArgs& s) {
  cmd->add_option("--server", s.url, "aditd's REST address")->capture_default_str();
  cmd->add_option("--token", s.token, "Bearer token (default: $ADIT_TOKEN)");
  cmd->add_option("--timeout", s.timeout_s, "Per-request timeout (s)")->capture_default_str();
}

// One HTTP client per command; errors print the server's JSON error or the transport failure.
class Client {
 public:
  explicit Client(const ServerArgs& args) : client_(args.url) {
    const auto timeout = std::chrono::duration<double>(args.timeout_s);
    client_.set_read_timeout(std::chrono::duration_cast<std::chrono::microseconds>(timeout));
    client_.set_write_timeout(std::chrono::duration_cast<std::chrono::microseconds>(timeout));
    std::string token = args.token;
    if (token.empty()) {
      if (const char* env = std::getenv("ADIT_TOKEN")) token = env;
    }
    if (!token.empty()) client_.set_bearer_token_auth(token);
    url_ = args.url;
  }

  // The response body of a 2xx answer, or std::nullopt after printing why not.
  std::optional<std::string> call(const std::string& method, const std::string& path,
                                  const std::string& body = {},
                                  const std::string& content_type = "application/json",
                                  httplib::Progress progress = nullptr, bool quiet = false) {
    httplib::Result r{nullptr, httplib::Error::Unknown};
    if (method == "GET") {
      r = client_.Get(path, httplib::Headers{}, std::move(progress));
    } else if (method == "POST") {
      r = client_.Post(path, body, content_type);
    } else if (method == "DELETE") {
      r = client_.Delete(path);
    }
    if (!r) {
      std::fprintf(stderr, "adit: %s %s%s: %s\n", method.c_str(), url_.c_str(), path.c_str(),
                   httplib::to_string(r.error()).c_str());
      return std::nullopt;
    }
    if (r->status < 200 || r->status >= 300) {
      if (quiet) return std::nullopt;
      std::string message = r->body;
      try {
        const Json j = Json::parse(r->body);
        const Json& e = j.at("error");
        message = e.value("code", "") + ": " + e.value("message", "");
        if (e.contains("field") && e["field"].is_string()) {
          message += " (field " + e["field"].get<std::string>() + ")";
        }
      } catch (const std::exception&) {
        // not a JSON error body: print it as it came
      }
      std::fprintf(stderr, "adit: %s %s: HTTP %d: %s\n", method.c_str(), path.c_str(), r->status,
                   message.c_str());
      return std::nullopt;
    }
    last_headers_ = r->headers;
    return r->body;
  }

  std::string header(const std::string& name) const {
    const auto it = last_headers_.find(name);
    return it == last_headers_.end() ? std::string() : it->second;
  }

 private:
  httplib::Client client_;
  std::string url_;
  httplib::Headers last_headers_;
};

std::string mapPath(const std::string& map) { return "/v1/maps/" + map; }
std::string runPath(const std::string& map, const std::string& run) {
  return mapPath(map) + "/runs/" + run;
}

std::string base64(const void* data, std::size_t size) {
  static constexpr char k[] = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  const auto* p = static_cast<const unsigned char*>(data);
  std::string out;
  out.reserve((size + 2) / 3 * 4);
  for (std::size_t i = 0; i < size; i += 3) {
    const unsigned v = (unsigned{p[i]} << 16) | (i + 1 < size ? unsigned{p[i + 1]} << 8 : 0u) |
                       (i + 2 < size ? unsigned{p[i + 2]} : 0u);
    out += k[(v >> 18) & 63];
    out += k[(v >> 12) & 63];
    out += i + 1 < size ? k[(v >> 6) & 63] : '=';
    out += i + 2 < size ? k[v & 63] : '=';
  }
  return out;
}

Json rowMajor(const Eigen::Matrix4d& T) {
  Json a = Json::array();
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) a.push_back(T(r, c));
  }
  return a;
}

// A one-line progress meter on stderr, redrawn in place on a terminal; elsewhere (logs) only the
// final line is printed.
class Progress {
 public:
  Progress(std::string what, std::size_t total) : what_(std::move(what)), total_(total) {}
  void update(std::size_t done, const std::string& extra = {}) {
    const auto now = std::chrono::steady_clock::now();
    const bool tty = isatty(2) != 0;
    if (done < total_ && (!tty || now - last_ < std::chrono::milliseconds(200))) return;
    last_ = now;
    const double s = std::chrono::duration<double>(now - start_).count();
    std::fprintf(stderr, "%s%s: %zu/%zu (%.0f %%) %.1f s %s   ", tty ? "\r" : "", what_.c_str(),
                 done, total_,
                 total_ ? 100.0 * static_cast<double>(done) / static_cast<double>(total_) : 100.0,
                 s, extra.c_str());
    if (done >= total_) std::fprintf(stderr, "\n");
  }

 private:
  std::string what_;
  std::size_t total_;
  std::chrono::steady_clock::time_point start_ = std::chrono::steady_clock::now();
  std::chrono::steady_clock::time_point last_{};
};

// --- maps ----------------------------------------------------------------------------------

struct MapsArgs {
  ServerArgs server;
  std::string create;
  std::string remove;
  double voxel_size_m = 0.05;
  double truncation_m = 0.15;
};

int runMaps(const MapsArgs& a) {
  Client client(a.server);
  if (!a.create.empty()) {
    const Json body = {
        {"name", a.create}, {"voxel_size_m", a.voxel_size_m}, {"truncation_m", a.truncation_m}};
    if (!client.call("POST", "/v1/maps", body.dump())) return 1;
    std::printf("created map %s (voxel %.4g m, truncation %.4g m)\n", a.create.c_str(),
                a.voxel_size_m, a.truncation_m);
    return 0;
  }
  if (!a.remove.empty()) {
    if (!client.call("DELETE", mapPath(a.remove))) return 1;
    std::printf("deleted map %s\n", a.remove.c_str());
    return 0;
  }
  const auto body = client.call("GET", "/v1/maps");
  if (!body) return 1;
  const Json j = Json::parse(*body, nullptr, false);
  const Json maps = j.is_array() ? j : j.value("maps", Json::array());
  std::printf("%-24s %8s %10s %12s %8s %s\n", "map", "voxel_m", "acked_seq", "voxels", "mesh_v",
              "runs");
  for (const Json& m : maps) {
    std::string runs;
    for (const Json& r : m.value("runs", Json::array())) {
      runs += (runs.empty() ? "" : ",") + r.get<std::string>();
    }
    std::printf("%-24s %8.4g %10llu %12llu %8llu %s\n", m.value("name", "").c_str(),
                m.value("voxel_size_m", 0.0),
                static_cast<unsigned long long>(m.value("acked_seq", 0ull)),
                static_cast<unsigned long long>(m.value("voxel_count", 0ull)),
                static_cast<unsigned long long>(m.value("mesh_version", 0ull)), runs.c_str());
  }
  return 0;
}

// --- ingest --------------------------------------------------------------------------------

struct IngestArgs {
  ServerArgs server;
  std::string map;
  std::string run;
  std::string rgbd;  // a Redwood-layout RGB-D directory
  std::string file;  // a JSON measurement file {"measurements": [...]}
  std::string pose_log = "odometry.log";
  std::size_t batch = 1;
  bool create = false;
  bool wait = false;
  double voxel_size_m = 0.05;
  double truncation_m = 0.15;
  double max_depth_m = 4.0;
};

bool ensureMapAndRun(Client& client, const IngestArgs& a) {
  if (!a.create) return true;
  if (!client.call("GET", mapPath(a.map), {}, {}, nullptr, /*quiet=*/true)) {
    const Json body = {
        {"name", a.map}, {"voxel_size_m", a.voxel_size_m}, {"truncation_m", a.truncation_m}};
    if (!client.call("POST", "/v1/maps", body.dump())) return false;
    std::fprintf(stderr, "adit: created map %s\n", a.map.c_str());
  }
  if (!client.call("GET", runPath(a.map, a.run), {}, {}, nullptr, /*quiet=*/true)) {
    if (!client.call("POST", mapPath(a.map) + "/runs", Json{{"name", a.run}}.dump())) return false;
    std::fprintf(stderr, "adit: created run %s\n", a.run.c_str());
  }
  return true;
}

int runIngest(const IngestArgs& a) {
  Client client(a.server);
  if (a.rgbd.empty() == a.file.empty()) {
    std::fprintf(stderr, "adit ingest: give exactly one of --rgbd DIR or --file FILE\n");
    return 2;
  }
  std::vector<Json> measurements;
  if (!a.file.empty()) {
    std::ifstream in(a.file);
    if (!in) {
      std::fprintf(stderr, "adit ingest: %s: cannot open\n", a.file.c_str());
      return 2;
    }
    const Json j = Json::parse(in, nullptr, false);
    if (j.is_discarded() || !j.contains("measurements") || !j["measurements"].is_array()) {
      std::fprintf(stderr, "adit ingest: %s: not a JSON object with a \"measurements\" array\n",
                   a.file.c_str());
      return 2;
    }
    for (const Json& m : j["measurements"]) measurements.push_back(m);
  } else {
    auto seq = tracking::loadRgbdSequence(a.rgbd, {a.pose_log, "camera_primesense.json", 1000.0});
    if (!seq) {
      std::fprintf(stderr, "adit ingest: %s\n", seq.status().toString().c_str());
      return 2;
    }
    const auto& K = seq->intrinsics;
    for (std::size_t k = 0; k < seq->frames.size(); ++k) {
      const auto& f = seq->frames[k];
      measurements.push_back(
          Json{{"kind", "depth"},
               {"view_id", k + 1},
               {"stamp_ns", static_cast<std::int64_t>(k) * 33'333'333},
               {"T_W_S", rowMajor(f.T_W_C.matrix())},
               {"width", K.width_px},
               {"height", K.height_px},
               {"fx", K.fx_px},
               {"fy", K.fy_px},
               {"cx", K.cx_px},
               {"cy", K.cy_px},
               {"depth_scale", seq->raw_per_m},
               {"max_depth_m", a.max_depth_m},
               {"depth", base64(f.depth_raw.data(), f.depth_raw.size() * sizeof(std::uint16_t))}});
    }
  }
  if (!ensureMapAndRun(client, a)) return 1;
  const std::size_t batch = std::max<std::size_t>(1, a.batch);
  Progress progress("ingest " + a.map + "/" + a.run, measurements.size());
  std::uint64_t acked = 0;
  std::size_t sent_bytes = 0;
  for (std::size_t i = 0; i < measurements.size(); i += batch) {
    Json body = {{"measurements", Json::array()}};
    for (std::size_t k = i; k < std::min(measurements.size(), i + batch); ++k) {
      body["measurements"].push_back(measurements[k]);
    }
    const std::string text = body.dump();
    sent_bytes += text.size();
    const auto answer = client.call("POST", runPath(a.map, a.run) + "/measurements", text);
    if (!answer) return 1;
    acked = Json::parse(*answer).value("acked_seq", 0ull);
    progress.update(
        std::min(measurements.size(), i + batch),
        "acked_seq " + std::to_string(acked) + ", " + std::to_string(sent_bytes >> 20) + " MiB");
  }
  std::printf("ingested %zu measurements into %s/%s, acked_seq %llu\n", measurements.size(),
              a.map.c_str(), a.run.c_str(), static_cast<unsigned long long>(acked));
  if (a.wait) {
    // Acknowledged means durable; fusion may lag behind. Wait until the map has fused it all.
    const std::string path =
        mapPath(a.map) + "/wait?seq=" + std::to_string(acked) +
        "&timeout_ms=" + std::to_string(static_cast<long long>(a.server.timeout_s * 1000));
    if (!client.call("GET", path)) return 1;
    std::printf("fused up to seq %llu\n", static_cast<unsigned long long>(acked));
  }
  return 0;
}

// --- mesh, drift, snapshot ---------------------------------------------------------------------

struct MeshArgs {
  ServerArgs server;
  std::string map;
  std::string out;
  std::string format;  // default: from the extension
  std::string bbox;
};

int runMesh(const MeshArgs& a) {
  std::string format = a.format;
  if (format.empty()) {
    format = std::filesystem::path(a.out).extension().string();
    if (!format.empty()) format = format.substr(1);
  }
  if (format != "ply" && format != "obj" && format != "glb") {
    std::fprintf(stderr, "adit mesh: --format: \"%s\" is not ply, obj or glb\n", format.c_str());
    return 2;
  }
  Client client(a.server);
  std::string path = mapPath(a.map) + "/mesh?format=" + format;
  if (!a.bbox.empty()) path += "&bbox=" + a.bbox;
  auto last = std::chrono::steady_clock::now();
  const auto body = client.call("GET", path, {}, {}, [&](std::uint64_t got, std::uint64_t total) {
    const auto now = std::chrono::steady_clock::now();
    if (isatty(2) && total > 0 && now - last > std::chrono::milliseconds(200)) {
      last = now;
      std::fprintf(stderr, "\rmesh %s: %llu/%llu KiB   ", a.map.c_str(),
                   static_cast<unsigned long long>(got >> 10),
                   static_cast<unsigned long long>(total >> 10));
    }
    return true;
  });
  if (!body) return 1;
  const std::filesystem::path out = std::filesystem::absolute(a.out);
  std::filesystem::create_directories(out.parent_path());
  std::ofstream file(out, std::ios::binary);
  file.write(body->data(), static_cast<std::streamsize>(body->size()));
  if (!file) {
    std::fprintf(stderr, "adit mesh: %s: cannot write\n", out.c_str());
    return 2;
  }
  if (isatty(2)) std::fprintf(stderr, "\r%60s\r", "");
  std::printf("wrote %s (%zu bytes, mesh version %s)\n", out.c_str(), body->size(),
              client.header("X-Adit-Mesh-Version").c_str());
  return 0;
}

void printJsonFields(const Json& j, const std::string& prefix = {}) {
  for (const auto& [key, value] : j.items()) {
    if (value.is_object()) {
      printJsonFields(value, prefix + key + ".");
    } else {
      std::printf("%s%s: %s\n", prefix.c_str(), key.c_str(),
                  value.is_string() ? value.get<std::string>().c_str() : value.dump().c_str());
    }
  }
}

struct RunArgs {
  ServerArgs server;
  std::string map;
  std::string run;
  bool take = false;
};

int runDrift(const RunArgs& a) {
  Client client(a.server);
  const auto body = client.call("GET", runPath(a.map, a.run) + "/drift");
  if (!body) return 1;
  Json drift = Json::parse(*body);
  // One point per tracked frame is for plots; a terminal gets their count.
  if (drift.contains("points") && drift["points"].is_array())
    drift["points"] = std::to_string(drift["points"].size()) + " (per tracked pose; GET .../drift)";
  printJsonFields(drift);
  return 0;
}

int runSnapshot(const RunArgs& a) {
  Client client(a.server);
  const auto body = client.call(a.take ? "POST" : "GET", mapPath(a.map) + "/snapshot", "{}");
  if (!body) return 1;
  printJsonFields(Json::parse(*body));
  return 0;
}

}  // namespace

void addClientCommands(CLI::App& app, int& exit_code) {
  // The argument structs live as long as the app (static: one parse per process).
  static MapsArgs maps;
  static IngestArgs ingest;
  static MeshArgs mesh;
  static RunArgs drift;
  static RunArgs snapshot;

  auto* m = app.add_subcommand("maps", "List the server's maps, or create / delete one");
  addServerOptions(m, maps.server);
  m->add_option("--create", maps.create, "Create a map of this name");
  m->add_option("--delete", maps.remove, "Delete this map and everything in it");
  m->add_option("--voxel-size", maps.voxel_size_m, "Voxel size of a new map (m)")
      ->capture_default_str();
  m->add_option("--truncation", maps.truncation_m, "Truncation distance of a new map (m)")
      ->capture_default_str();
  m->callback([&exit_code] { exit_code = runMaps(maps); });

  auto* i = app.add_subcommand("ingest", "Send measurements to a run: an RGB-D dataset or a file");
  addServerOptions(i, ingest.server);
  i->add_option("--map", ingest.map, "Map name")->required();
  i->add_option("--run", ingest.run, "Run name")->required();
  i->add_option("--rgbd", ingest.rgbd, "RGB-D directory (Redwood layout) sent as depth images")
      ->check(CLI::ExistingDirectory);
  i->add_option("--file", ingest.file, "JSON file {\"measurements\": [...]} (docs/api.md)")
      ->check(CLI::ExistingFile);
  i->add_option("--poses", ingest.pose_log, "Pose log of the RGB-D directory")
      ->capture_default_str();
  i->add_option("--batch", ingest.batch, "Measurements per request")->capture_default_str();
  i->add_option("--max-depth", ingest.max_depth_m, "Depth cut-off for RGB-D frames (m)")
      ->capture_default_str();
  i->add_flag("--create", ingest.create, "Create the map and the run when they do not exist");
  i->add_flag("--wait", ingest.wait, "Return only when the server has fused everything sent");
  i->add_option("--voxel-size", ingest.voxel_size_m, "Voxel size when creating the map (m)")
      ->capture_default_str();
  i->add_option("--truncation", ingest.truncation_m, "Truncation when creating the map (m)")
      ->capture_default_str();
  i->callback([&exit_code] { exit_code = runIngest(ingest); });

  auto* g = app.add_subcommand("mesh", "Download a map's mesh");
  addServerOptions(g, mesh.server);
  g->add_option("--map", mesh.map, "Map name")->required();
  g->add_option("--out", mesh.out, "Output file (.ply, .obj, .glb)")->required();
  g->add_option("--format", mesh.format, "ply, obj or glb (default: from --out)");
  g->add_option("--bbox", mesh.bbox, "minx,miny,minz,maxx,maxy,maxz in metres");
  g->callback([&exit_code] { exit_code = runMesh(mesh); });

  auto* d = app.add_subcommand("drift", "Print a run's drift statistics");
  addServerOptions(d, drift.server);
  d->add_option("--map", drift.map, "Map name")->required();
  d->add_option("--run", drift.run, "Run name")->required();
  d->callback([&exit_code] { exit_code = runDrift(drift); });

  auto* s = app.add_subcommand("snapshot", "Show a map's last snapshot, or take one (--take)");
  addServerOptions(s, snapshot.server);
  s->add_option("--map", snapshot.map, "Map name")->required();
  s->add_flag("--take", snapshot.take, "Take a snapshot now");
  s->callback([&exit_code] { exit_code = runSnapshot(snapshot); });
}

}  // namespace adit::cli
