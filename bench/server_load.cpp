// server_load: a real aditd on 127.0.0.1 under sustained depth ingest while many clients poll
// mesh deltas, then full-mesh throughput against nginx serving the same bytes as a static file.
// What each figure measures is in bench/README.md; `bench/run server_load` builds and runs this.
//
// Figures come last, one "name: value" line each, with their target where there is one.
// Timings use std::chrono::steady_clock. aditd, nginx and this program share the machine, so
// the load average at start and end is printed with the figures.
#include <arpa/inet.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdarg>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <nlohmann/json.hpp>
#include <random>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include "adit/tracking/sources/rgbd_sequence.hpp"
#include "adit/v1/measurements.pb.h"
#include "httplib.h"
#include "process.hpp"
#include "report.hpp"

namespace adit::bench {
namespace {

using Clock = std::chrono::steady_clock;
using Json = nlohmann::json;

double secondsBetween(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

// Nearest-rank percentile (q in [0, 1]) of `v` (sorted in place).
double percentile(std::vector<double>& v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const auto rank = static_cast<std::size_t>(std::ceil(q * static_cast<double>(v.size())));
  return v[std::min(v.size() - 1, rank == 0 ? 0 : rank - 1)];
}

struct BenchError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

// ---------------------------------------------------------------------------------------------
// Options.

struct Options {
  std::filesystem::path data_dir = std::filesystem::path(ADIT_REPO_ROOT) / ".." / "shared" / "data";
  double duration_s = 60;
  double fps = 30;
  int pollers = 32;
  int ingest_clients = 4;     // frames in flight at most
  int http_threads = 0;       // aditd's http_threads; 0: aditd's default
  int mesh_interval_ms = -1;  // aditd's mesh_interval_ms; -1: aditd's default
  double poll_period_s = 0.2;
  int throughput_clients = 8;
  double throughput_s = 10;  // per server, split into two alternating rounds
  bool quick = false;
  bool binary_deltas = false;      // Accept: application/x-protobuf for the delta polls
  std::filesystem::path poll_log;  // one line per poll (--poll-log FILE); empty: none
  // The pollers' mesh?format= (--delta-format): qmesh, the quantised blocks the web viewer
  // polls, or glb, the format it polled before (for the comparison in bench/README.md).
  std::string delta_format = "qmesh";
};

void usage() {
  std::printf(
      "usage: server_load [--duration S] [--fps F] [--pollers N] [--quick] [--data DIR]\n"
      "  --duration S   ingest + polling window (default 60 s)\n"
      "  --fps F        depth frames per second offered (default 30)\n"
      "  --pollers N    concurrent mesh?since= pollers, one every 200 ms each (default 32)\n"
      "  --ingest-clients N  ingest connections, frames in flight at most (default 4)\n"
      "  --http-threads N    aditd http_threads (default: aditd's own default)\n"
      "  --mesh-interval-ms N  aditd mesh_interval_ms (default: aditd's own default)\n"
      "  --throughput-s S  full-mesh throughput time per server (default 10 s)\n"
      "  --quick        a 10 s smoke run with 3 s throughput rounds (not figures to quote)\n"
      "  --binary-deltas  pollers ask for the protobuf delta (Accept: application/x-protobuf)\n"
      "                 instead of the JSON one\n"
      "  --delta-format F  the pollers' mesh?format=: qmesh (default; what the web viewer\n"
      "                 polls) or glb (GLB blocks, what it polled before)\n"
      "  --poll-log FILE  write one line per poll: poller, t_s (since the window start), ms,\n"
      "                 bytes, version, aditd's handler ms (its Server-Timing header)\n"
      "  --data DIR     shared data (default <repo>/../shared/data)\n");
}

Options parseOptions(int argc, char** argv) {
  Options o;
  bool duration_given = false, tput_given = false;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> std::string {
      if (i + 1 >= argc) throw BenchError(a + " needs a value");
      return argv[++i];
    };
    if (a == "--duration") {
      o.duration_s = std::stod(next());
      duration_given = true;
    } else if (a == "--fps") {
      o.fps = std::stod(next());
    } else if (a == "--http-threads") {
      o.http_threads = std::stoi(next());
    } else if (a == "--mesh-interval-ms") {
      o.mesh_interval_ms = std::stoi(next());
    } else if (a == "--ingest-clients") {
      o.ingest_clients = std::stoi(next());
    } else if (a == "--pollers") {
      o.pollers = std::stoi(next());
    } else if (a == "--throughput-s") {
      o.throughput_s = std::stod(next());
      tput_given = true;
    } else if (a == "--quick") {
      o.quick = true;
    } else if (a == "--binary-deltas") {
      o.binary_deltas = true;
    } else if (a == "--delta-format") {
      o.delta_format = next();
      if (o.delta_format != "qmesh" && o.delta_format != "glb")
        throw BenchError("--delta-format must be qmesh or glb");
    } else if (a == "--poll-log") {
      o.poll_log = next();
    } else if (a == "--data") {
      o.data_dir = next();
    } else if (a == "-h" || a == "--help") {
      usage();
      std::exit(0);
    } else {
      usage();
      throw BenchError("unknown option " + a);
    }
  }
  if (o.quick) {
    if (!duration_given) o.duration_s = 10;
    if (!tput_given) o.throughput_s = 3;
  }
  if (!(o.duration_s > 1) || !(o.fps > 0) || o.pollers < 0 || o.ingest_clients < 1 ||
      !(o.throughput_s > 0))
    throw BenchError(
        "--duration must be > 1 s, --fps > 0, --pollers >= 0, --ingest-clients >= 1, "
        "--throughput-s > 0");
  return o;
}

// CPU seconds (user + system, all threads) of process `pid` from /proc/PID/stat; -1 if unknown.
double processCpuSeconds(pid_t pid) {
  std::ifstream f("/proc/" + std::to_string(pid) + "/stat");
  std::string text((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  const auto close_paren = text.rfind(')');
  if (close_paren == std::string::npos) return -1;
  std::istringstream rest(text.substr(close_paren + 2));
  std::string field;
  double utime = 0, stime = 0;
  for (int i = 3; i <= 15 && rest >> field; ++i) {  // fields 14 and 15: utime, stime (ticks)
    if (i == 14) utime = std::stod(field);
    if (i == 15) stime = std::stod(field);
  }
  return (utime + stime) / static_cast<double>(::sysconf(_SC_CLK_TCK));
}

// ---------------------------------------------------------------------------------------------
// nginx, started by the bench with a generated minimal config; SIGKILLed by the destructor if
// still running (and by the kernel if this process dies: PR_SET_PDEATHSIG).

class NginxProcess {
 public:
  ~NginxProcess() { stop(); }
  void start(const std::filesystem::path& dir, int port) {
    const auto conf = dir / "nginx.conf";
    std::ofstream f(conf);
    f << "daemon off;\nmaster_process on;\nworker_processes 2;\n";
    if (::geteuid() == 0) f << "user root;\n";
    f << "pid " << (dir / "nginx.pid").string() << ";\n"
      << "error_log " << (dir / "error.log").string() << " warn;\n"
      << "events { worker_connections 1024; }\n"
      << "http {\n"
      << "  access_log " << (dir / "access.log").string() << ";\n"
      << "  client_body_temp_path " << (dir / "body").string() << ";\n"
      << "  proxy_temp_path " << (dir / "proxy").string() << ";\n"
      << "  fastcgi_temp_path " << (dir / "fastcgi").string() << ";\n"
      << "  uwsgi_temp_path " << (dir / "uwsgi").string() << ";\n"
      << "  scgi_temp_path " << (dir / "scgi").string() << ";\n"
      << "  types { application/ply ply; }\n"
      << "  sendfile on;\n  keepalive_requests 1000000;\n"
      << "  server {\n    listen 127.0.0.1:" << port << ";\n    root " << (dir / "www").string()
      << ";\n  }\n}\n";
    f.close();
    if (!f) throw BenchError("cannot write " + conf.string());
    const std::string conf_s = conf.string(), prefix = dir.string() + "/",
                      err = (dir / "error.log").string();
    pid_ = ::fork();
    if (pid_ < 0) throw BenchError("fork failed");
    if (pid_ == 0) {
      ::prctl(PR_SET_PDEATHSIG, SIGKILL);
      ::execlp("nginx", "nginx", "-p", prefix.c_str(), "-e", err.c_str(), "-c", conf_s.c_str(),
               static_cast<char*>(nullptr));
      std::fprintf(stderr, "server_load: cannot exec nginx: %s\n", std::strerror(errno));
      ::_exit(127);
    }
  }
  void stop() {
    if (pid_ <= 0) return;
    ::kill(pid_, SIGTERM);  // fast shutdown; the master ends its workers
    for (int i = 0; i < 300; ++i) {
      int st = 0;
      if (::waitpid(pid_, &st, WNOHANG) == pid_) {
        pid_ = -1;
        return;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    ::kill(pid_, SIGKILL);
    int st = 0;
    ::waitpid(pid_, &st, 0);
    pid_ = -1;
  }
  bool exited() {
    int st = 0;
    return pid_ > 0 && ::waitpid(pid_, &st, WNOHANG) == pid_ ? (pid_ = -1, true) : false;
  }

 private:
  pid_t pid_ = -1;
};

int freePort() {
  const int s = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  a.sin_port = 0;
  socklen_t len = sizeof a;
  if (s < 0 || ::bind(s, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 ||
      ::getsockname(s, reinterpret_cast<sockaddr*>(&a), &len) != 0) {
    if (s >= 0) ::close(s);
    throw BenchError("cannot find a free port");
  }
  ::close(s);
  return ntohs(a.sin_port);
}

// ---------------------------------------------------------------------------------------------
// HTTP helpers.

std::unique_ptr<httplib::Client> client(int port) {
  auto c = std::make_unique<httplib::Client>("127.0.0.1", port);
  c->set_keep_alive(true);
  c->set_connection_timeout(10);
  c->set_read_timeout(30);
  c->set_write_timeout(30);
  return c;
}

Json postJson(httplib::Client& c, const std::string& path, const Json& body, int want) {
  auto r = c.Post(path, body.dump(), "application/json");
  if (!r) throw BenchError("POST " + path + ": " + httplib::to_string(r.error()));
  if (r->status != want)
    throw BenchError("POST " + path + ": HTTP " + std::to_string(r->status) + " " + r->body);
  return Json::parse(r->body);
}

Json getJson(httplib::Client& c, const std::string& path) {
  auto r = c.Get(path);
  if (!r) throw BenchError("GET " + path + ": " + httplib::to_string(r.error()));
  if (r->status != 200)
    throw BenchError("GET " + path + ": HTTP " + std::to_string(r->status) + " " + r->body);
  return Json::parse(r->body);
}

// The `dur` (ms) of a `Server-Timing: handler;dur=MS` header; -1 when absent.
double serverTimingMs(const std::string& header) {
  const auto p = header.find("dur=");
  return p == std::string::npos ? -1 : std::strtod(header.c_str() + p + 4, nullptr);
}

// Errors seen by the load clients: counted, the first few kept for the log.
class ErrorLog {
 public:
  void add(const std::string& what) {
    std::lock_guard<std::mutex> lock(mu_);
    ++count_;
    if (first_.size() < 8) first_.push_back(what);
  }
  long count() const {
    std::lock_guard<std::mutex> lock(mu_);
    return count_;
  }
  void print() const {
    std::lock_guard<std::mutex> lock(mu_);
    for (const auto& e : first_) note("error: %s", e.c_str());
  }

 private:
  mutable std::mutex mu_;
  long count_ = 0;
  std::vector<std::string> first_;
};

// ---------------------------------------------------------------------------------------------
// Ingest frames: the five Redwood frames in a loop, each send with a small pose perturbation
// (deterministic) so that every frame changes the map, as a moving sensor would.

class FrameSource {
 public:
  FrameSource(const tracking::RgbdSequence& seq, std::uint32_t seed) : seq_(seq), seed_(seed) {}

  // The protobuf body of frame number k (view id k + 1, stamp k / fps); thread-safe.
  std::string body(std::size_t k, double fps) const {
    std::mt19937 rng_(seed_ + static_cast<std::uint32_t>(k));
    const auto& frame = seq_.frames[k % seq_.frames.size()];
    std::uniform_real_distribution<double> rot(-1.0, 1.0), trans(-0.02, 0.02);
    const Eigen::Vector3d axis = Eigen::Vector3d(rot(rng_), rot(rng_), rot(rng_)).normalized();
    const double angle_rad = rot(rng_) * M_PI / 180.0;  // up to 1 degree
    Eigen::Isometry3d delta = Eigen::Isometry3d::Identity();
    delta.linear() = Eigen::AngleAxisd(angle_rad, axis).toRotationMatrix();
    delta.translation() = Eigen::Vector3d(trans(rng_), trans(rng_), trans(rng_));
    const Eigen::Isometry3d T_W_C = frame.T_W_C * delta;

    adit::v1::IngestRequest req;
    auto* m = req.add_measurements();
    m->set_view_id(static_cast<std::uint32_t>(k + 1));
    m->set_stamp_ns(static_cast<std::int64_t>(static_cast<double>(k) / fps * 1e9));
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) m->add_t_w_s(T_W_C.matrix()(r, c));
    auto* d = m->mutable_depth();
    const auto& in = seq_.intrinsics;
    d->set_width(in.width_px);
    d->set_height(in.height_px);
    d->set_fx(in.fx_px);
    d->set_fy(in.fy_px);
    d->set_cx(in.cx_px);
    d->set_cy(in.cy_px);
    // Little-endian uint16, as on this (x86-64) machine.
    d->set_depth_u16(reinterpret_cast<const char*>(frame.depth_raw.data()),
                     frame.depth_raw.size() * sizeof(std::uint16_t));
    d->set_depth_scale(seq_.raw_per_m);
    d->set_min_depth_m(0.1);
    d->set_max_depth_m(4.0);
    return req.SerializeAsString();
  }

 private:
  const tracking::RgbdSequence& seq_;
  std::uint32_t seed_;
};

// ---------------------------------------------------------------------------------------------
// Full-mesh throughput: `clients` threads, each a keep-alive client, GET `path` back to back for
// `seconds`; every answer must be 200 with `expected_bytes` bytes.

struct Throughput {
  long requests = 0;
  long errors = 0;
  double seconds = 0;
};

Throughput hammer(int port, const std::string& path, std::size_t expected_bytes, int clients,
                  double seconds, ErrorLog& errors) {
  std::atomic<long> ok{0}, bad{0};
  const auto t0 = Clock::now();
  const auto end =
      t0 + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(seconds));
  std::vector<std::thread> threads;
  for (int i = 0; i < clients; ++i) {
    threads.emplace_back([&] {
      auto c = client(port);
      while (Clock::now() < end) {
        auto r = c->Get(path);
        if (!r) {
          bad++;
          errors.add("GET " + path + ": " + httplib::to_string(r.error()));
        } else if (r->status != 200 || r->body.size() != expected_bytes) {
          bad++;
          errors.add("GET " + path + ": HTTP " + std::to_string(r->status) + ", " +
                     std::to_string(r->body.size()) + " bytes");
        } else {
          ok++;
        }
      }
    });
  }
  for (auto& t : threads) t.join();
  return {ok.load(), bad.load(), secondsBetween(t0, Clock::now())};
}

// ---------------------------------------------------------------------------------------------

int run(const Options& opt) {
  Report report;
  const double load_start = loadAverage();
  // cpp-httplib holds a worker thread per keep-alive connection while it is open; aditd's
  // default pool (64) is sized for that, so the bench runs aditd's defaults unless
  // --http-threads is given.
  const int http_threads = opt.http_threads;
  note(
      "server_load: duration %.0f s, %.1f frames/s offered (640x480 uint16 depth, protobuf, "
      "one frame per POST, %d ingest clients), %d pollers every %.0f ms (%s deltas), throughput "
      "%d clients x %.1f s per server; aditd http_threads %d (0: its default); load average "
      "%.2f; %u cores",
      opt.duration_s, opt.fps, opt.ingest_clients, opt.pollers, opt.poll_period_s * 1e3,
      (std::string(opt.binary_deltas ? "protobuf" : "JSON") + ", format=" + opt.delta_format)
          .c_str(),
      opt.throughput_clients, opt.throughput_s, http_threads, load_start,
      std::thread::hardware_concurrency());

  auto seq_or = tracking::loadRgbdSequence(opt.data_dir / "rgbd_redwood");
  if (!seq_or) throw BenchError("loading rgbd_redwood: " + seq_or.status().toString());
  const tracking::RgbdSequence& seq = *seq_or;
  note("frames: %zu Redwood frames %dx%d, looped with pose perturbations (<= 1 deg, <= 2 cm)",
       seq.frames.size(), seq.intrinsics.width_px, seq.intrinsics.height_px);

  test::TempDir tmp("adit-server-load");
  const auto log_path = tmp.path() / "aditd.log";
  {
    std::ofstream cfg(tmp.path() / "aditd.json");
    Json c = {{"log_level", "warn"}};
    if (http_threads > 0) c["http_threads"] = http_threads;
    if (opt.mesh_interval_ms >= 0) c["mesh_interval_ms"] = opt.mesh_interval_ms;
    cfg << c.dump();
  }
  test::AditdProcess aditd;
  if (auto e = aditd.start(tmp.path() / "data", {"--config", (tmp.path() / "aditd.json").string()},
                           log_path);
      !e.empty())
    throw BenchError("starting aditd: " + e + " (log " + log_path.string() + ")");
  const int port = aditd.httpPort();
  note("aditd: %s (pid %d, data %s)", aditd.httpBase().c_str(), static_cast<int>(aditd.pid()),
       (tmp.path() / "data").c_str());

  auto ctl = client(port);
  postJson(*ctl, "/v1/maps", {{"name", "load"}, {"voxel_size_m", 0.02}, {"truncation_m", 0.08}},
           201);
  postJson(*ctl, "/v1/maps/load/runs", {{"name", "r1"}}, 201);

  // Frames are encoded by the ingest clients before each slot's send time (every send has its
  // own pose and view id).
  FrameSource frames(seq, 1);
  ErrorLog load_errors;
  std::atomic<bool> stop_polls{false};
  std::atomic<long> ingest_acked{0}, ingest_sent{0}, poll_bytes{0};
  std::atomic<std::uint64_t> last_seq{0};
  const auto t0 = Clock::now() + std::chrono::milliseconds(300);  // pollers connect first
  const auto t_end = t0 + std::chrono::duration_cast<Clock::duration>(
                              std::chrono::duration<double>(opt.duration_s));
  const auto period = std::chrono::duration<double>(1.0 / opt.fps);

  std::this_thread::sleep_until(t0 - std::chrono::milliseconds(100));
  const double aditd_cpu_start = processCpuSeconds(aditd.pid());
  const double bench_cpu_start = processCpuSeconds(::getpid());
  // Pollers.
  std::vector<std::vector<double>> poll_ms(static_cast<std::size_t>(opt.pollers));
  // Per poll, for the breakdown lines: seconds since t0, latency (ms), body bytes.
  struct PollSample {
    double t_s, ms;
    std::size_t bytes;
    std::uint64_t version;
    double handler_ms;  // aditd's own handler time (Server-Timing), -1 when absent
  };
  std::vector<std::vector<PollSample>> poll_samples(static_cast<std::size_t>(opt.pollers));
  std::vector<std::thread> pollers;
  for (int i = 0; i < opt.pollers; ++i) {
    pollers.emplace_back([&, i] {
      auto c = client(port);
      std::uint64_t since = 0;
      // Stagger the pollers over one period so they do not arrive in lockstep.
      auto next = t0 + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(
                           opt.poll_period_s * i / std::max(1, opt.pollers)));
      while (true) {
        std::this_thread::sleep_until(next);
        if (next >= t_end || stop_polls) break;
        const std::string path =
            "/v1/maps/load/mesh?format=" + opt.delta_format + "&since=" + std::to_string(since);
        const auto a = Clock::now();
        auto r = opt.binary_deltas
                     ? c->Get(path, httplib::Headers{{"Accept", "application/x-protobuf"}})
                     : c->Get(path);
        const auto b = Clock::now();
        if (!r) {
          load_errors.add("poll: " + httplib::to_string(r.error()));
        } else if (r->status < 200 || r->status > 299) {
          load_errors.add("poll: HTTP " + std::to_string(r->status) + " " + r->body.substr(0, 200));
        } else {
          poll_ms[static_cast<std::size_t>(i)].push_back(secondsBetween(a, b) * 1e3);
          poll_bytes += static_cast<long>(r->body.size());
          const std::string v = r->get_header_value("X-Adit-Mesh-Version");
          if (!v.empty()) since = std::strtoull(v.c_str(), nullptr, 10);
          poll_samples[static_cast<std::size_t>(i)].push_back(
              {secondsBetween(t0, a), secondsBetween(a, b) * 1e3, r->body.size(), since,
               serverTimingMs(r->get_header_value("Server-Timing"))});
        }
        next += std::chrono::duration_cast<Clock::duration>(
            std::chrono::duration<double>(opt.poll_period_s));
        if (next < Clock::now()) next = Clock::now();  // late: poll now, do not burst
      }
    });
  }

  // Fusion monitor: the map's fused count once a second (first sample 1 s into the window).
  struct Sample {
    Clock::time_point t;
    long fused;
    long queue_depth;
  };
  std::vector<Sample> samples;
  std::thread monitor([&] {
    auto c = client(port);
    auto next = t0 + std::chrono::seconds(1);
    while (next <= t_end + std::chrono::milliseconds(1)) {
      std::this_thread::sleep_until(next);
      auto r = c->Get("/v1/maps/load");
      const auto t = Clock::now();
      const Json j = r && r->status == 200 ? Json::parse(r->body, nullptr, false) : Json();
      if (j.is_object() && j.contains("fused_measurements") && j.contains("queue_depth")) {
        samples.push_back({t, j["fused_measurements"].get<long>(), j["queue_depth"].get<long>()});
      } else {
        load_errors.add("monitor: GET /v1/maps/load failed");
      }
      next += std::chrono::seconds(1);
    }
  });

  // Ingest: frame k is sent no earlier than its slot t0 + k / fps, by ingest client k mod N
  // (N = --ingest-clients, so up to N frames are in flight, as a sensor client that does not
  // wait for one acknowledgement before sending the next frame). A late frame is sent at once,
  // so the average never exceeds fps; frames not sent by the window end are not sent.
  std::vector<std::vector<double>> ingest_ms_per(static_cast<std::size_t>(opt.ingest_clients));
  std::vector<std::thread> ingesters;
  for (int j = 0; j < opt.ingest_clients; ++j) {
    ingesters.emplace_back([&, j] {
      auto c = client(port);
      for (auto k = static_cast<std::size_t>(j);;
           k += static_cast<std::size_t>(opt.ingest_clients)) {
        const auto slot =
            t0 + std::chrono::duration_cast<Clock::duration>(period * static_cast<double>(k));
        if (slot >= t_end || Clock::now() >= t_end) break;
        std::string body = frames.body(k, opt.fps);
        std::this_thread::sleep_until(slot);
        if (Clock::now() >= t_end) break;
        const auto a = Clock::now();
        auto r = c->Post("/v1/maps/load/runs/r1/measurements", body, "application/x-protobuf");
        ingest_sent++;
        if (!r) {
          load_errors.add("ingest: " + httplib::to_string(r.error()));
        } else if (r->status != 200) {
          load_errors.add("ingest: HTTP " + std::to_string(r->status) + " " +
                          r->body.substr(0, 200));
        } else {
          ingest_ms_per[static_cast<std::size_t>(j)].push_back(secondsBetween(a, Clock::now()) *
                                                               1e3);
          ingest_acked++;
          const Json js = Json::parse(r->body, nullptr, false);
          if (js.is_object() && js.contains("acked_seq") && js["acked_seq"].is_number_unsigned()) {
            const auto seq_k = js["acked_seq"].get<std::uint64_t>();
            std::uint64_t prev = last_seq.load();
            while (prev < seq_k && !last_seq.compare_exchange_weak(prev, seq_k)) {
            }
          } else {
            load_errors.add("ingest: no acked_seq in " + r->body.substr(0, 200));
          }
        }
      }
    });
  }
  for (auto& t : ingesters) t.join();
  std::this_thread::sleep_until(t_end);
  const double aditd_cpu_window_s = processCpuSeconds(aditd.pid()) - aditd_cpu_start;
  const double bench_cpu_window_s = processCpuSeconds(::getpid()) - bench_cpu_start;
  std::vector<double> ingest_ms;
  for (const auto& v : ingest_ms_per) ingest_ms.insert(ingest_ms.end(), v.begin(), v.end());
  std::this_thread::sleep_until(t_end);
  monitor.join();
  stop_polls = true;
  for (auto& t : pollers) t.join();
  const auto t_load_done = Clock::now();
  const Json end_info = getJson(*ctl, "/v1/maps/load");
  if (samples.empty()) throw BenchError("no fusion samples (the window is under 1 s?)");
  // At the window end (the monitor's last sample), not after the pollers stopped.
  const long queue_end = samples.back().queue_depth;
  const long fused_end = samples.back().fused;
  const double fused_end_s = secondsBetween(t0, samples.back().t);
  const long fusion_errors = end_info.at("fusion_errors").get<long>();

  // Drain: how long fusion needs after the window for what was acknowledged in it.
  const auto td = Clock::now();
  if (last_seq > 0) {
    auto r =
        ctl->Get("/v1/maps/load/wait?seq=" + std::to_string(last_seq.load()) + "&timeout_ms=60000");
    if (!r || r->status != 200) load_errors.add("wait for the last batch failed");
  }
  const double drain_s = secondsBetween(td, Clock::now());

  double sustained = 0;
  if (samples.size() >= 2) {
    sustained = static_cast<double>(samples.back().fused - samples.front().fused) /
                secondsBetween(samples.front().t, samples.back().t);
  }
  long max_queue = 0;
  for (const auto& s : samples) max_queue = std::max(max_queue, s.queue_depth);
  std::vector<double> all_polls;
  for (const auto& v : poll_ms) all_polls.insert(all_polls.end(), v.begin(), v.end());
  const long load_error_count = load_errors.count();
  load_errors.print();
  note(
      "load phase: %ld frames sent, %ld acked, %ld fused at %.2f s, queue depth %ld "
      "then; after the pollers stopped (+%.2f s): %ld fused, queue depth %ld; drain %.2f s; "
      "%zu polls",
      ingest_sent.load(), ingest_acked.load(), fused_end, fused_end_s, queue_end,
      secondsBetween(t_end, t_load_done), end_info.at("fused_measurements").get<long>(),
      end_info.at("queue_depth").get<long>(), drain_s, all_polls.size());

  const double window_s = opt.duration_s;
  // Frames fused by the window end (the monitor's last sample) / the time from t0 to that
  // sample. Compared after rounding to 0.1 frame/s: the one or two frames still being fused at
  // the end cost 0.03-0.05 frame/s over 60 s. The steady-state rate (from the sample 1 s into
  // the window, so without the pipeline filling) is information only: after a stall it also
  // counts the catch-up, which can exceed the offered rate.
  const double fused_rate = static_cast<double>(fused_end) / fused_end_s;
  report.atLeast("ingest_fps_sustained", std::round(fused_rate * 10) / 10, opt.fps, 1);
  report.info("ingest_fps_sustained_unrounded", fused_rate, 3);
  report.info("ingest_fps_acked", static_cast<double>(ingest_acked.load()) / window_s, 2);
  report.info("ingest_fps_steady_state", sustained, 2);
  report.info("ingest_frames_offered", std::floor(window_s * opt.fps), 0);
  report.info("ingest_frames_sent", static_cast<double>(ingest_sent.load()), 0);
  report.info("ingest_queue_depth_end", static_cast<double>(queue_end), 0);
  report.info("ingest_queue_depth_max", static_cast<double>(max_queue), 0);
  report.info("ingest_drain_after_window_s", drain_s, 3);
  report.info("ingest_fusion_errors", static_cast<double>(fusion_errors), 0);
  {
    auto v = ingest_ms;
    report.info("ingest_ack_p50_ms", percentile(v, 0.5), 2);
    report.info("ingest_ack_p99_ms", percentile(v, 0.99), 2);
  }
  report.info("aditd_cpu_cores_during_window", aditd_cpu_window_s / window_s, 2);
  // This process (ingest clients, pollers, monitor) on the same cores.
  report.info("bench_clients_cpu_cores_during_window", bench_cpu_window_s / window_s, 2);
  // All of aditd's work in the window (fusion, meshing, WAL, and serving the polls) per frame.
  report.info("aditd_cpu_ms_per_fused_frame",
              fused_end > 0 ? aditd_cpu_window_s * 1e3 / static_cast<double>(fused_end) : 0, 1);
  report.info("mesh_delta_polls", static_cast<double>(all_polls.size()), 0);
  report.info("mesh_delta_kb_mean",
              all_polls.empty() ? 0
                                : static_cast<double>(poll_bytes.load()) / 1e3 /
                                      static_cast<double>(all_polls.size()),
              1);
  report.info("mesh_delta_polls_per_s", static_cast<double>(all_polls.size()) / window_s, 1);
  {
    auto v = all_polls;
    report.info("mesh_delta_p50_ms", percentile(v, 0.5), 2);
    if (v.empty())
      report.info("mesh_delta_p99_ms", 0, 2);  // --pollers 0: no target to judge
    else
      report.atMost("mesh_delta_p99_ms", percentile(v, 0.99), 50, 2);
    report.info("mesh_delta_max_ms", v.empty() ? 0 : v.back(), 2);
  }
  {
    // Where the p99 goes: polls that brought blocks (> 1 KB: a new version's delta) vs empty
    // ones, and the second half of the window (the map settled) vs the whole.
    std::vector<double> big, big_late, late;
    std::size_t late_bytes = 0, late_n = 0;
    for (const auto& per : poll_samples) {
      for (const auto& p : per) {
        const bool is_late = p.t_s >= window_s / 2;
        if (p.bytes > 1024) big.push_back(p.ms);
        if (p.bytes > 1024 && is_late) big_late.push_back(p.ms);
        if (is_late) {
          late.push_back(p.ms);
          late_bytes += p.bytes;
          ++late_n;
        }
      }
    }
    report.info("mesh_delta_polls_with_blocks", static_cast<double>(big.size()), 0);
    report.info("mesh_delta_p50_ms_polls_with_blocks", percentile(big, 0.5), 2);
    report.info("mesh_delta_p99_ms_second_half", percentile(late, 0.99), 2);
    report.info("mesh_delta_kb_mean_second_half",
                late_n ? static_cast<double>(late_bytes) / 1e3 / static_cast<double>(late_n) : 0,
                1);
    report.info("mesh_delta_polls_with_blocks_second_half", static_cast<double>(big_late.size()),
                0);
  }
  if (!opt.poll_log.empty()) {
    std::ofstream f(opt.poll_log);
    f << "# poller t_s ms bytes version handler_ms\n";
    for (std::size_t i = 0; i < poll_samples.size(); ++i)
      for (const auto& p : poll_samples[i])
        f << i << ' ' << p.t_s << ' ' << p.ms << ' ' << p.bytes << ' ' << p.version << ' '
          << p.handler_ms << '\n';
    if (!f) throw BenchError("cannot write " + opt.poll_log.string());
    note("poll log: %s", opt.poll_log.c_str());
  }
  {
    // Server side: aditd's own handler time for the mesh route (request parsed to response
    // ready; the body is sent after it), from /metrics histogram buckets: the smallest bucket
    // bound that 99 % of the mesh requests fit in.
    auto c = client(port);
    auto r = c->Get("/metrics");
    double bound_ms = -1;
    if (r && r->status == 200) {
      std::istringstream in(r->body);
      std::string line;
      std::vector<std::pair<double, double>> buckets;  // (le, count)
      const std::string want =
          "adit_request_duration_seconds_bucket{transport=\"http\",route=\"/v1/maps/{map}/"
          "mesh\",le=\"";
      for (; std::getline(in, line);) {
        if (line.rfind(want, 0) != 0) continue;
        const std::string rest = line.substr(want.size());
        const auto q = rest.find('"');
        const std::string le = rest.substr(0, q);
        const double count = std::strtod(rest.substr(rest.find(' ') + 1).c_str(), nullptr);
        buckets.emplace_back(le == "+Inf" ? 1e9 : std::strtod(le.c_str(), nullptr), count);
      }
      if (!buckets.empty()) {
        const double total = buckets.back().second;
        for (const auto& [le, n] : buckets)
          if (n >= 0.99 * total) {
            bound_ms = le * 1e3;
            break;
          }
      }
    }
    report.info("mesh_delta_server_handler_p99_ms_at_most", bound_ms, 1);
  }
  report.atMost("errors", static_cast<double>(load_error_count + fusion_errors), 0, 0);
  const double load_mid = loadAverage();

  // --- full-mesh throughput against nginx ---
  auto full = ctl->Get("/v1/maps/load/mesh?format=ply");
  if (!full || full->status != 200) throw BenchError("GET full mesh (ply) failed");
  const std::string mesh_bytes = full->body;
  std::filesystem::create_directories(tmp.path() / "nginx" / "www");
  {
    std::ofstream f(tmp.path() / "nginx" / "www" / "mesh.ply", std::ios::binary);
    f.write(mesh_bytes.data(), static_cast<std::streamsize>(mesh_bytes.size()));
    if (!f) throw BenchError("cannot write mesh.ply");
  }
  note("full mesh: %zu bytes, %s vertices, %s triangles", mesh_bytes.size(),
       full->get_header_value("X-Adit-Vertex-Count").c_str(),
       full->get_header_value("X-Adit-Triangle-Count").c_str());
  const int nginx_port = freePort();
  NginxProcess nginx;
  nginx.start(tmp.path() / "nginx", nginx_port);
  {
    auto c = client(nginx_port);
    c->set_connection_timeout(1);
    bool up = false;
    for (int i = 0; i < 100 && !up; ++i) {
      if (nginx.exited()) break;
      auto r = c->Get("/mesh.ply");
      if (r && r->status == 200) {
        if (r->body != mesh_bytes) throw BenchError("nginx's mesh.ply differs from adit's mesh");
        up = true;
      } else {
        std::this_thread::sleep_for(std::chrono::milliseconds(50));
      }
    }
    if (!up)
      throw BenchError("nginx did not serve mesh.ply (log " +
                       (tmp.path() / "nginx" / "error.log").string() + ")");
  }
  note("nginx: 127.0.0.1:%d serves the same %zu bytes (checked)", nginx_port, mesh_bytes.size());

  ErrorLog tput_errors;
  Throughput adit_t, nginx_t;
  const double round_s = opt.throughput_s / 2;
  for (int round = 0; round < 2; ++round) {  // alternate so machine noise hits both alike
    const auto a = hammer(port, "/v1/maps/load/mesh?format=ply", mesh_bytes.size(),
                          opt.throughput_clients, round_s, tput_errors);
    const auto n = hammer(nginx_port, "/mesh.ply", mesh_bytes.size(), opt.throughput_clients,
                          round_s, tput_errors);
    note("throughput round %d: adit %.1f req/s, nginx %.1f req/s", round + 1,
         static_cast<double>(a.requests) / a.seconds, static_cast<double>(n.requests) / n.seconds);
    adit_t.requests += a.requests, adit_t.errors += a.errors, adit_t.seconds += a.seconds;
    nginx_t.requests += n.requests, nginx_t.errors += n.errors, nginx_t.seconds += n.seconds;
  }
  nginx.stop();
  tput_errors.print();
  const double adit_rps = static_cast<double>(adit_t.requests) / adit_t.seconds;
  const double nginx_rps = static_cast<double>(nginx_t.requests) / nginx_t.seconds;
  report.info("full_mesh_bytes", static_cast<double>(mesh_bytes.size()), 0);
  report.info("full_mesh_rps_adit", adit_rps, 1);
  report.info("full_mesh_rps_nginx", nginx_rps, 1);
  report.info("full_mesh_mb_per_s_adit", adit_rps * static_cast<double>(mesh_bytes.size()) / 1e6,
              1);
  report.info("full_mesh_errors", static_cast<double>(adit_t.errors + nginx_t.errors), 0);
  report.atLeast("full_mesh_rps_ratio_vs_nginx", nginx_rps > 0 ? adit_rps / nginx_rps : 0, 0.5, 3);
  report.info("load_average_start", load_start, 2);
  report.info("load_average_after_ingest", load_mid, 2);
  report.info("load_average_end", loadAverage(), 2);

  // SIGTERM: aditd must shut down cleanly (exit 0) after the load.
  aditd.signal(SIGTERM);
  const auto rc = aditd.wait(std::chrono::seconds(30));
  if (!rc || *rc != 0) note("aditd did not exit 0 after SIGTERM (log %s)", log_path.c_str());
  report.print();
  return 0;
}

}  // namespace
}  // namespace adit::bench

int main(int argc, char** argv) {
  ::signal(SIGPIPE, SIG_IGN);
  try {
    return adit::bench::run(adit::bench::parseOptions(argc, argv));
  } catch (const std::exception& e) {
    std::fprintf(stderr, "server_load: %s\n", e.what());
    return 1;
  }
}
