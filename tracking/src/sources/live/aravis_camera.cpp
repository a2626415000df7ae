#include "adit/tracking/sources/live/aravis_camera.hpp"

#include <arpa/inet.h>
#include <arv.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstring>
#include <deque>
#include <mutex>
#include <sstream>
#include <thread>
#include <utility>

namespace adit::tracking {

namespace {

using SteadyClock = std::chrono::steady_clock;

// GigE Vision bootstrap registers (GigE Vision 2.0, Table 28-1).
constexpr guint64 kGvbsHeartbeatTimeoutRegister = 0x0938;
// How long the worker blocks in one arv_stream_timeout_pop_buffer: bounds how late it notices a
// stop request or a lost control channel.
constexpr guint64 kPopTimeoutUs = 50'000;
// next() waits this much beyond the frame timeout, so a loss the worker declares at the frame
// timeout is reported as the loss (with its cause) rather than as a plain timeout.
constexpr std::chrono::milliseconds kNextMargin{300};
// GigE Vision 1.x block ids are 16-bit and skip 0: 65535 is followed by 1.
constexpr std::uint64_t kGev16BitIdPeriod = 65535;

// Aravis (0.8) keeps process-wide device lists; opening devices from several worker threads at
// once is not documented as safe, so opens are serialised.
std::mutex& openMutex() {
  static std::mutex m;
  return m;
}

// Takes the message out of a GError and frees it.
std::string takeError(GError*& error) {
  if (error == nullptr) return "unknown error";
  std::string message = error->message != nullptr ? error->message : "unknown error";
  g_clear_error(&error);
  return message;
}

std::string joinStrings(const std::vector<std::string>& v) {
  std::string s;
  for (const auto& x : v) s += (s.empty() ? "" : ", ") + x;
  return s.empty() ? "none" : s;
}

std::string formatDouble(double v) {
  std::ostringstream os;
  os.precision(6);
  os << v;
  return os.str();
}

// Strings Aravis returns in a g_malloc'ed array of borrowed strings (the dup_*_as_strings calls).
std::vector<std::string> takeStringArray(const char** array, guint n) {
  std::vector<std::string> out;
  if (array == nullptr) return out;
  for (guint i = 0; i < n; ++i)
    if (array[i] != nullptr) out.emplace_back(array[i]);
  g_free(static_cast<gpointer>(array));
  return out;
}

bool contains(const std::vector<std::string>& v, std::string_view s) {
  return std::find(v.begin(), v.end(), s) != v.end();
}

// Releases Aravis objects of lost cameras on a thread of its own. Unreffing a dead GigE Vision
// camera blocks about 7.5 s in Aravis 0.8.26 (measured): the stream's dispose resets the stream
// channel (one GVCP write, 2.5 s to time out) and the device's dispose leaves control (two
// more). Doing that on the worker would delay the reconnect and the camera's destructor by as
// much. Writes that reach a camera that came back meanwhile are harmless: the new connection
// takes control first, and a camera ignores control writes of a host that is not its
// controller. The thread is joined at exit, after it has released everything handed to it.
class Reaper {
 public:
  static Reaper& instance() {
    static Reaper r;
    return r;
  }
  void release(ArvCamera* camera, ArvStream* stream) {
    {
      std::lock_guard<std::mutex> lock(m_);
      work_.push_back({camera, stream});
      if (!thread_.joinable()) thread_ = std::thread([this] { run(); });
    }
    cv_.notify_one();
  }
  ~Reaper() {
    {
      std::lock_guard<std::mutex> lock(m_);
      stop_ = true;
    }
    cv_.notify_one();
    if (thread_.joinable()) thread_.join();
  }

 private:
  struct Item {
    ArvCamera* camera;
    ArvStream* stream;
  };
  void run() {
    std::unique_lock<std::mutex> lock(m_);
    for (;;) {
      cv_.wait(lock, [&] { return stop_ || !work_.empty(); });
      if (work_.empty()) return;  // stop_ and nothing left
      Item item = work_.front();
      work_.pop_front();
      lock.unlock();
      if (item.stream != nullptr) g_object_unref(item.stream);
      if (item.camera != nullptr) g_object_unref(item.camera);
      lock.lock();
    }
  }
  std::mutex m_;
  std::condition_variable cv_;
  std::deque<Item> work_;
  std::thread thread_;
  bool stop_ = false;
};

// One GVCP READREG of the bootstrap version register (GigE Vision 2.0, Sect. 15.7) sent straight
// to ipv4:3956, up to `tries` times `timeout_ms`: does a GigE Vision device answer there? Much
// faster than Aravis' 5 x 500 ms when nobody does, and independent of Aravis' control channel.
bool gvcpAnswers(const std::string& ipv4, int tries, int timeout_ms) {
  sockaddr_in to{};
  to.sin_family = AF_INET;
  to.sin_port = htons(3956);
  if (inet_pton(AF_INET, ipv4.c_str(), &to.sin_addr) != 1) return false;
  const int fd = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return false;
  static std::atomic<std::uint16_t> next_id{0x7000};
  bool answered = false;
  for (int t = 0; t < tries && !answered; ++t) {
    std::uint16_t id = next_id.fetch_add(1);
    if (id == 0) id = next_id.fetch_add(1);
    // Header: key 0x42, flags 0x01 (ack required), command 0x0080 READREG_CMD, length 4, req id;
    // then the register address 0x00000000.
    const unsigned char packet[12] = {0x42,
                                      0x01,
                                      0x00,
                                      0x80,
                                      0x00,
                                      0x04,
                                      static_cast<unsigned char>(id >> 8),
                                      static_cast<unsigned char>(id & 0xff),
                                      0,
                                      0,
                                      0,
                                      0};
    if (::sendto(fd, packet, sizeof packet, 0, reinterpret_cast<const sockaddr*>(&to), sizeof to) !=
        static_cast<ssize_t>(sizeof packet))
      continue;
    const auto deadline = SteadyClock::now() + std::chrono::milliseconds(timeout_ms);
    while (!answered) {
      const auto left =
          std::chrono::duration_cast<std::chrono::milliseconds>(deadline - SteadyClock::now())
              .count();
      if (left <= 0) break;
      pollfd p{fd, POLLIN, 0};
      if (::poll(&p, 1, static_cast<int>(left)) <= 0) break;
      unsigned char ack[64];
      const ssize_t n = ::recv(fd, ack, sizeof ack, 0);
      // An ICMP port-unreachable surfaces as an error here: nobody listens.
      if (n < 0) break;
      // READREG_ACK 0x0081 with our id (status is ignored: any answer means a device).
      answered = n >= 8 && ack[2] == 0x00 && ack[3] == 0x81 &&
                 ack[6] == static_cast<unsigned char>(id >> 8) &&
                 ack[7] == static_cast<unsigned char>(id & 0xff);
    }
  }
  ::close(fd);
  return answered;
}

// The local address the kernel would send from to reach ipv4 (a connected UDP socket sends
// nothing); "" when there is no route.
std::string localAddressTowards(const std::string& ipv4) {
  sockaddr_in to{};
  to.sin_family = AF_INET;
  to.sin_port = htons(3956);
  if (inet_pton(AF_INET, ipv4.c_str(), &to.sin_addr) != 1) return {};
  const int fd = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return {};
  std::string out;
  sockaddr_in local{};
  socklen_t len = sizeof local;
  if (::connect(fd, reinterpret_cast<const sockaddr*>(&to), sizeof to) == 0 &&
      ::getsockname(fd, reinterpret_cast<sockaddr*>(&local), &len) == 0) {
    char buf[INET_ADDRSTRLEN] = {};
    if (inet_ntop(AF_INET, &local.sin_addr, buf, sizeof buf) != nullptr) out = buf;
  }
  ::close(fd);
  return out;
}

// Opens the GigE Vision camera at ipv4 directly. arv_camera_new(address) would do too, but when
// the camera does not answer, Aravis 0.8.26 falls back to a broadcast discovery on every network
// interface (arv_gv_interface_open_device); adit never broadcasts.
ArvCamera* openGvCameraAt(const std::string& ipv4, GError** error) {
  const std::string local = localAddressTowards(ipv4);
  if (local.empty()) {
    g_set_error(error, ARV_DEVICE_ERROR, ARV_DEVICE_ERROR_NOT_FOUND, "no route to %s",
                ipv4.c_str());
    return nullptr;
  }
  GInetAddress* interface_address = g_inet_address_new_from_string(local.c_str());
  GInetAddress* device_address = g_inet_address_new_from_string(ipv4.c_str());
  ArvDevice* device = arv_gv_device_new(interface_address, device_address, error);
  g_object_unref(interface_address);
  g_object_unref(device_address);
  if (device == nullptr) return nullptr;
  ArvCamera* camera = arv_camera_new_with_device(device, error);  // takes its own reference
  g_object_unref(device);
  return camera;
}

bool isIpv4Address(const std::string& s) {
  GInetAddress* a = g_inet_address_new_from_string(s.c_str());
  if (a == nullptr) return false;
  const bool v4 = g_inet_address_get_family(a) == G_SOCKET_FAMILY_IPV4;
  g_object_unref(a);
  return v4;
}

std::int64_t realtimeNs() { return static_cast<std::int64_t>(g_get_real_time()) * 1000; }

// cv type and bytes per pixel of an Aravis pixel format adit accepts; 0 for any other.
int cvTypeOf(ArvPixelFormat format, int* bytes_per_pixel) {
  switch (format) {
    case ARV_PIXEL_FORMAT_MONO_8:
      *bytes_per_pixel = 1;
      return CV_8UC1;
    case ARV_PIXEL_FORMAT_MONO_10:
    case ARV_PIXEL_FORMAT_MONO_12:
    case ARV_PIXEL_FORMAT_MONO_16:
      *bytes_per_pixel = 2;
      return CV_16UC1;
    default:
      *bytes_per_pixel = 0;
      return -1;
  }
}

Status rangeError(const std::string& field, double value, double lo, double hi,
                  const std::string& unit) {
  return {StatusCode::kOutOfRange,
          formatDouble(value) + unit + " is outside the camera's range [" + formatDouble(lo) +
              ", " + formatDouble(hi) + "]" + unit,
          field};
}

}  // namespace

const char* livePixelFormatName(LivePixelFormat format) {
  switch (format) {
    case LivePixelFormat::kMono8:
      return "Mono8";
    case LivePixelFormat::kMono10:
      return "Mono10";
    case LivePixelFormat::kMono12:
      return "Mono12";
    case LivePixelFormat::kMono16:
      return "Mono16";
  }
  return "Mono8";
}

std::optional<LivePixelFormat> parseLivePixelFormat(std::string_view name) {
  for (auto f : {LivePixelFormat::kMono8, LivePixelFormat::kMono10, LivePixelFormat::kMono12,
                 LivePixelFormat::kMono16})
    if (name == livePixelFormatName(f)) return f;
  return std::nullopt;
}

int livePixelFormatBitDepth(LivePixelFormat format) {
  return format == LivePixelFormat::kMono8 ? 8 : 16;
}

const char* liveTriggerModeName(LiveTriggerMode mode) {
  switch (mode) {
    case LiveTriggerMode::kFreeRun:
      return "free-run";
    case LiveTriggerMode::kSoftware:
      return "software";
    case LiveTriggerMode::kHardware:
      return "hardware";
  }
  return "free-run";
}

std::optional<LiveTriggerMode> parseLiveTriggerMode(std::string_view name) {
  for (auto m : {LiveTriggerMode::kFreeRun, LiveTriggerMode::kSoftware, LiveTriggerMode::kHardware})
    if (name == liveTriggerModeName(m)) return m;
  return std::nullopt;
}

std::string AravisCameraOptions::cameraName() const {
  if (!name.empty()) return name;
  std::string n = device.substr(0, 64);
  for (char& c : n) {
    const bool ok = (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') ||
                    c == '_' || c == '.' || c == '-';
    if (!ok) c = '_';
  }
  return n;
}

Status AravisCameraOptions::validate() const {
  if (device.empty()) return Status::invalidArgument("device", "empty device id / address");
  if (!name.empty()) {
    if (name.size() > 64) return Status::invalidArgument("name", "longer than 64 characters");
    for (char c : name) {
      const bool ok = (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') ||
                      c == '_' || c == '.' || c == '-';
      if (!ok) return Status::invalidArgument("name", "characters outside [A-Za-z0-9_.-]");
    }
  }
  if (width_px && *width_px <= 0) return Status::invalidArgument("width_px", "must be positive");
  if (height_px && *height_px <= 0) return Status::invalidArgument("height_px", "must be positive");
  if (offset_x_px && *offset_x_px < 0)
    return Status::invalidArgument("offset_x_px", "must not be negative");
  if (offset_y_px && *offset_y_px < 0)
    return Status::invalidArgument("offset_y_px", "must not be negative");
  if (exposure_us && !(std::isfinite(*exposure_us) && *exposure_us > 0))
    return Status::invalidArgument("exposure_us", "must be positive");
  if (gain && !std::isfinite(*gain)) return Status::invalidArgument("gain", "must be finite");
  if (frame_rate_hz && !(std::isfinite(*frame_rate_hz) && *frame_rate_hz > 0))
    return Status::invalidArgument("frame_rate_hz", "must be positive");
  if (frame_rate_hz && trigger != LiveTriggerMode::kFreeRun)
    return Status::invalidArgument(
        "frame_rate_hz", "only in free-run (a triggered camera runs at the trigger rate)");
  if (trigger == LiveTriggerMode::kHardware && hardware_trigger_source.empty())
    return Status::invalidArgument("hardware_trigger_source", "empty");
  if (queue_capacity == 0) return Status::invalidArgument("queue_capacity", "must be at least 1");
  if (stream_buffers < 2) return Status::invalidArgument("stream_buffers", "must be at least 2");
  if (frame_timeout_ms < 0) return Status::invalidArgument("frame_timeout_ms", "must be >= 0");
  if (reconnect_initial_backoff_ms <= 0)
    return Status::invalidArgument("reconnect_initial_backoff_ms", "must be positive");
  if (reconnect_max_backoff_ms < reconnect_initial_backoff_ms)
    return Status::invalidArgument("reconnect_max_backoff_ms",
                                   "must be >= reconnect_initial_backoff_ms");
  // Aravis' host heartbeat period is 1 s: a shorter camera-side timeout drops control at random.
  if (heartbeat_timeout_ms < 1500)
    return Status::invalidArgument("heartbeat_timeout_ms",
                                   "must be >= 1500 (Aravis sends a heartbeat every second)");
  if (packet_timeout_us <= 0) return Status::invalidArgument("packet_timeout_us", "must be > 0");
  if (frame_retention_us <= 0) return Status::invalidArgument("frame_retention_us", "must be > 0");
  return Status::ok();
}

struct AravisCamera::Impl {
  AravisCameraOptions opt;
  std::string name;

  // Aravis objects: owned by the worker thread (and by open() before the worker starts).
  // camera_mutex serialises GenICam access to `camera` between the worker and softwareTrigger().
  std::mutex camera_mutex;
  ArvCamera* camera = nullptr;
  ArvStream* stream = nullptr;
  gulong control_lost_handler = 0;
  // Set by the "control-lost" handler. Shared with the signal closure, which keeps it alive
  // until the handler is disconnected *and* no invocation is in flight (GClosure refcount).
  std::shared_ptr<std::atomic<bool>> control_lost = std::make_shared<std::atomic<bool>>(false);

  // Consumer-visible state.
  mutable std::mutex m;
  std::condition_variable frame_cv;   // consumer waits for frames / notices
  std::condition_variable worker_cv;  // worker waits out the reconnect backoff
  std::deque<LiveFrame> queue;
  std::optional<Status> loss_notice;  // reported once by the next waitFrame()
  Status last_connect_error;
  bool is_connected = false;
  bool stop = false;
  AravisCameraSettings settings;
  AravisCameraStats stats;
  AravisCameraStats stream_base;  // stream counters of earlier connections
  SteadyClock::time_point next_attempt{};

  // Worker-only grab state.
  std::thread worker;
  std::uint64_t epoch = 0;
  bool epoch_has_frame = false;
  std::uint64_t last_raw_id = 0, raw_wraps = 0, last_unwrapped = 0;
  std::int64_t id_offset = 0;
  std::uint64_t last_delivered_id = 0;
  bool any_delivered = false;
  SteadyClock::time_point last_buffer_time{}, last_probe_time{};
  // The GigE Vision camera's IPv4 address (from the options or the first connection): while it
  // does not answer a GVCP probe, reconnect attempts skip Aravis' 2.5 s open timeout.
  std::string probe_address;
  int backoff_ms = 0;

  // "control-lost" is emitted on Aravis' GigE Vision heartbeat thread (arvgvdevice.c), not
  // through a GMainContext: the handler runs there, so it only sets the flag.
  static void onControlLost(ArvDevice* /*device*/, gpointer user_data) {
    static_cast<std::shared_ptr<std::atomic<bool>>*>(user_data)->get()->store(true);
  }
  static void freeControlLostFlag(gpointer user_data, GClosure* /*closure*/) {
    delete static_cast<std::shared_ptr<std::atomic<bool>>*>(user_data);
  }

  std::chrono::milliseconds frameTimeout() const {
    return std::chrono::milliseconds(settings.frame_timeout_ms);
  }

  Status configure(ArvCamera* cam, AravisCameraSettings* out);
  Status connect();
  void teardown(bool camera_alive);
  void declareLost(const std::string& reason);
  void handleBuffer(ArvBuffer* buffer);
  void refreshStreamStats();
  void run();
};

Status AravisCamera::Impl::configure(ArvCamera* cam, AravisCameraSettings* out) {
  GError* error = nullptr;
  auto failed = [&](const std::string& field, const std::string& what) -> Status {
    return {StatusCode::kUnavailable, what + ": " + takeError(error), field};
  };

  // Pixel format.
  {
    guint n = 0;
    const char** array = arv_camera_dup_available_pixel_formats_as_strings(cam, &n, &error);
    auto offered = takeStringArray(array, n);  // after the call: it sets n
    if (error != nullptr) return failed("pixel_format", "cannot list pixel formats");
    const char* wanted = livePixelFormatName(opt.pixel_format);
    if (!contains(offered, wanted))
      return Status::invalidArgument("pixel_format", std::string("camera does not offer ") +
                                                         wanted + " (it offers " +
                                                         joinStrings(offered) + ")");
    arv_camera_set_pixel_format_from_string(cam, wanted, &error);
    if (error != nullptr) return failed("pixel_format", std::string("setting ") + wanted);
  }

  // Region of interest. Aravis does not range-check by default, so the bounds are checked here.
  if (opt.width_px || opt.height_px || opt.offset_x_px || opt.offset_y_px) {
    gint x = 0, y = 0, w = 0, h = 0, sensor_w = 0, sensor_h = 0;
    arv_camera_get_region(cam, &x, &y, &w, &h, &error);
    if (error != nullptr) return failed("width_px", "reading the region");
    arv_camera_get_sensor_size(cam, &sensor_w, &sensor_h, &error);
    if (error != nullptr) return failed("width_px", "reading the sensor size");
    const int want_w = opt.width_px.value_or(w), want_h = opt.height_px.value_or(h);
    const int want_x = opt.offset_x_px.value_or(opt.width_px ? 0 : x);
    const int want_y = opt.offset_y_px.value_or(opt.height_px ? 0 : y);
    struct Axis {
      const char* field;
      int value;
      void (*bounds)(ArvCamera*, gint*, gint*, GError**);
      gint (*increment)(ArvCamera*, GError**);
    };
    for (const Axis& a :
         {Axis{"width_px", want_w, arv_camera_get_width_bounds, arv_camera_get_width_increment},
          Axis{"height_px", want_h, arv_camera_get_height_bounds,
               arv_camera_get_height_increment}}) {
      gint lo = 0, hi = 0;
      a.bounds(cam, &lo, &hi, &error);
      if (error != nullptr) return failed(a.field, "reading bounds");
      gint inc = a.increment(cam, &error);
      if (error != nullptr) {
        g_clear_error(&error);
        inc = 1;
      }
      if (a.value < lo || a.value > hi) return rangeError(a.field, a.value, lo, hi, " px");
      if (inc > 1 && (a.value - lo) % inc != 0)
        return {StatusCode::kOutOfRange,
                std::to_string(a.value) + " px is not " + std::to_string(lo) + " + a multiple of " +
                    std::to_string(inc),
                a.field};
    }
    if (want_x + want_w > sensor_w)
      return rangeError("offset_x_px", want_x, 0, sensor_w - want_w, " px");
    if (want_y + want_h > sensor_h)
      return rangeError("offset_y_px", want_y, 0, sensor_h - want_h, " px");
    if ((want_x != 0 || want_y != 0) && !arv_camera_is_region_offset_available(cam, nullptr))
      return Status::invalidArgument("offset_x_px", "camera has no region offset");
    arv_camera_set_region(cam, want_x, want_y, want_w, want_h, &error);
    if (error != nullptr) return failed("width_px", "setting the region");
  }

  // Exposure.
  if (opt.exposure_us) {
    if (!arv_camera_is_exposure_time_available(cam, nullptr))
      return Status::invalidArgument("exposure_us", "camera has no exposure time feature");
    double lo = 0, hi = 0;
    arv_camera_get_exposure_time_bounds(cam, &lo, &hi, &error);
    if (error != nullptr) return failed("exposure_us", "reading exposure bounds");
    if (*opt.exposure_us < lo || *opt.exposure_us > hi)
      return rangeError("exposure_us", *opt.exposure_us, lo, hi, " us");
    if (arv_camera_is_exposure_auto_available(cam, nullptr)) {
      arv_camera_set_exposure_time_auto(cam, ARV_AUTO_OFF, &error);
      if (error != nullptr) return failed("exposure_us", "turning auto exposure off");
    }
    arv_camera_set_exposure_time(cam, *opt.exposure_us, &error);
    if (error != nullptr) return failed("exposure_us", "setting the exposure");
  }

  // Gain.
  if (opt.gain) {
    if (!arv_camera_is_gain_available(cam, nullptr))
      return Status::invalidArgument("gain", "camera has no gain feature");
    double lo = 0, hi = 0;
    arv_camera_get_gain_bounds(cam, &lo, &hi, &error);
    if (error != nullptr) return failed("gain", "reading gain bounds");
    if (*opt.gain < lo || *opt.gain > hi) return rangeError("gain", *opt.gain, lo, hi, "");
    if (arv_camera_is_gain_auto_available(cam, nullptr)) {
      arv_camera_set_gain_auto(cam, ARV_AUTO_OFF, &error);
      if (error != nullptr) return failed("gain", "turning auto gain off");
    }
    arv_camera_set_gain(cam, *opt.gain, &error);
    if (error != nullptr) return failed("gain", "setting the gain");
  }

  // Trigger first: some cameras tie the frame-rate feature to the trigger mode.
  const bool has_trigger = arv_camera_is_feature_available(cam, "TriggerMode", nullptr);
  switch (opt.trigger) {
    case LiveTriggerMode::kFreeRun:
      if (has_trigger) {
        arv_camera_clear_triggers(cam, &error);
        if (error != nullptr) return failed("trigger", "turning triggers off");
      }
      break;
    case LiveTriggerMode::kSoftware:
      if (!has_trigger || !arv_camera_is_software_trigger_supported(cam, nullptr))
        return Status::invalidArgument("trigger", "camera has no software trigger");
      arv_camera_set_trigger(cam, "Software", &error);
      if (error != nullptr) return failed("trigger", "setting the software trigger");
      break;
    case LiveTriggerMode::kHardware: {
      if (!has_trigger) return Status::invalidArgument("trigger", "camera has no trigger");
      guint n = 0;
      const char** array = arv_camera_dup_available_trigger_sources(cam, &n, &error);
      auto sources = takeStringArray(array, n);
      if (error != nullptr) return failed("hardware_trigger_source", "listing trigger sources");
      if (!contains(sources, opt.hardware_trigger_source))
        return Status::invalidArgument("hardware_trigger_source", "camera has no trigger source '" +
                                                                      opt.hardware_trigger_source +
                                                                      "' (it offers " +
                                                                      joinStrings(sources) + ")");
      arv_camera_set_trigger(cam, opt.hardware_trigger_source.c_str(), &error);
      if (error != nullptr) return failed("hardware_trigger_source", "setting the trigger");
      break;
    }
  }

  // Frame rate (free-run only; validate() rejects it otherwise).
  if (opt.frame_rate_hz) {
    if (!arv_camera_is_frame_rate_available(cam, nullptr))
      return Status::invalidArgument("frame_rate_hz", "camera has no frame rate feature");
    double lo = 0, hi = 0;
    arv_camera_get_frame_rate_bounds(cam, &lo, &hi, &error);
    if (error != nullptr) return failed("frame_rate_hz", "reading frame rate bounds");
    if (*opt.frame_rate_hz < lo || *opt.frame_rate_hz > hi)
      return rangeError("frame_rate_hz", *opt.frame_rate_hz, lo, hi, " Hz");
    arv_camera_set_frame_rate(cam, *opt.frame_rate_hz, &error);
    if (error != nullptr) return failed("frame_rate_hz", "setting the frame rate");
  }

  // Read everything back: what the camera runs with, not what was asked.
  AravisCameraSettings s;
  s.device_id = opt.device;
  s.gige_vision = arv_camera_is_gv_device(cam);
  if (const char* v = arv_camera_get_vendor_name(cam, nullptr)) s.vendor = v;
  if (const char* v = arv_camera_get_model_name(cam, nullptr)) s.model = v;
  if (const char* v = arv_camera_get_device_serial_number(cam, nullptr)) s.serial = v;
  const char* pf = arv_camera_get_pixel_format_as_string(cam, &error);
  if (error != nullptr) return failed("pixel_format", "reading the pixel format back");
  const auto parsed = parseLivePixelFormat(pf != nullptr ? pf : "");
  if (!parsed || *parsed != opt.pixel_format)
    return Status::invalidArgument("pixel_format", std::string("camera reports ") +
                                                       (pf ? pf : "?") + " after setting " +
                                                       livePixelFormatName(opt.pixel_format));
  s.pixel_format = *parsed;
  arv_camera_get_region(cam, &s.offset_x_px, &s.offset_y_px, &s.width_px, &s.height_px, &error);
  if (error != nullptr) return failed("width_px", "reading the region back");
  if (arv_camera_is_exposure_time_available(cam, nullptr)) {
    const double v = arv_camera_get_exposure_time(cam, &error);
    if (error != nullptr) return failed("exposure_us", "reading the exposure back");
    s.exposure_us = v;
  }
  if (arv_camera_is_gain_available(cam, nullptr)) {
    const double v = arv_camera_get_gain(cam, &error);
    if (error != nullptr) return failed("gain", "reading the gain back");
    s.gain = v;
  }
  if (arv_camera_is_frame_rate_available(cam, nullptr)) {
    const double v = arv_camera_get_frame_rate(cam, &error);
    if (error != nullptr) return failed("frame_rate_hz", "reading the frame rate back");
    s.frame_rate_hz = v;
  }
  s.trigger = opt.trigger;
  if (opt.trigger != LiveTriggerMode::kFreeRun) {
    const char* src = arv_camera_get_trigger_source(cam, &error);
    if (error != nullptr) return failed("trigger", "reading the trigger source back");
    s.trigger_source = src != nullptr ? src : "";
  }
  if (opt.frame_timeout_ms > 0) {
    s.frame_timeout_ms = opt.frame_timeout_ms;
  } else {
    double ms = 1000;
    if (opt.trigger == LiveTriggerMode::kFreeRun && s.frame_rate_hz && *s.frame_rate_hz > 0)
      ms = std::max(ms, 3000.0 / *s.frame_rate_hz + s.exposure_us.value_or(0) / 1000.0);
    s.frame_timeout_ms = static_cast<int>(std::ceil(ms));
  }
  *out = std::move(s);
  return Status::ok();
}

Status AravisCamera::Impl::connect() {
  GError* error = nullptr;
  if (probe_address.empty() && isIpv4Address(opt.device)) probe_address = opt.device;
  if (!probe_address.empty() && !gvcpAnswers(probe_address, 2, 250))
    return {StatusCode::kUnavailable,
            "cannot open camera '" + opt.device + "': no GigE Vision device answers at " +
                probe_address,
            "device"};
  ArvCamera* cam = nullptr;
  {
    std::lock_guard<std::mutex> lock(openMutex());
    cam = isIpv4Address(opt.device) ? openGvCameraAt(opt.device, &error)
                                    : arv_camera_new(opt.device.c_str(), &error);
  }
  if (cam == nullptr) {
    const bool not_found = error != nullptr && error->domain == ARV_DEVICE_ERROR &&
                           error->code == ARV_DEVICE_ERROR_NOT_FOUND && !isIpv4Address(opt.device);
    return {not_found ? StatusCode::kNotFound : StatusCode::kUnavailable,
            "cannot open camera '" + opt.device + "': " + takeError(error), "device"};
  }
  if (arv_camera_is_gv_device(cam)) {
    ArvGvDevice* gv = ARV_GV_DEVICE(arv_camera_get_device(cam));
    // Aravis opens a camera read-only when another host holds its control channel; every write
    // would then time out, so say so now.
    if (!arv_gv_device_is_controller(gv)) {
      Reaper::instance().release(cam, nullptr);
      return {StatusCode::kUnavailable,
              "camera '" + opt.device +
                  "' is controlled by another host (GigE Vision control privilege); it is "
                  "released when that host closes it or misses its heartbeats",
              "device"};
    }
    if (probe_address.empty()) {
      if (GSocketAddress* a = arv_gv_device_get_device_address(gv)) {
        if (G_IS_INET_SOCKET_ADDRESS(a)) {
          gchar* ip =
              g_inet_address_to_string(g_inet_socket_address_get_address(G_INET_SOCKET_ADDRESS(a)));
          if (ip != nullptr) probe_address = ip;
          g_free(ip);
        }
      }
    }
  }
  AravisCameraSettings s;
  if (Status st = configure(cam, &s); !st) {
    g_object_unref(cam);
    return st;
  }
  if (s.gige_vision) {
    // Best effort: the register is mandatory in GigE Vision, but a refusal is not fatal.
    if (!arv_device_write_register(arv_camera_get_device(cam), kGvbsHeartbeatTimeoutRegister,
                                   static_cast<guint32>(opt.heartbeat_timeout_ms), &error))
      g_clear_error(&error);
  }
  ArvStream* str = arv_camera_create_stream(cam, nullptr, nullptr, &error);
  if (str == nullptr) {
    Status st{StatusCode::kUnavailable, "cannot create the stream: " + takeError(error), "device"};
    g_object_unref(cam);
    return st;
  }
  if (ARV_IS_GV_STREAM(str))
    g_object_set(str, "packet-timeout", static_cast<guint>(opt.packet_timeout_us),
                 "frame-retention", static_cast<guint>(opt.frame_retention_us), nullptr);
  const guint payload = arv_camera_get_payload(cam, &error);
  if (error != nullptr || payload == 0) {
    Status st{StatusCode::kUnavailable, "cannot read the payload size: " + takeError(error),
              "device"};
    g_object_unref(str);
    g_object_unref(cam);
    return st;
  }
  for (std::size_t i = 0; i < opt.stream_buffers; ++i)
    arv_stream_push_buffer(str, arv_buffer_new_allocate(payload));
  control_lost = std::make_shared<std::atomic<bool>>(false);
  const gulong handler = g_signal_connect_data(arv_camera_get_device(cam), "control-lost",
                                               G_CALLBACK(&Impl::onControlLost),
                                               new std::shared_ptr<std::atomic<bool>>(control_lost),
                                               &Impl::freeControlLostFlag, GConnectFlags(0));
  arv_camera_set_acquisition_mode(cam, ARV_ACQUISITION_MODE_CONTINUOUS, &error);
  if (error == nullptr) arv_camera_start_acquisition(cam, &error);
  if (error != nullptr) {
    Status st{StatusCode::kUnavailable, "cannot start acquisition: " + takeError(error), "device"};
    g_signal_handler_disconnect(arv_camera_get_device(cam), handler);
    g_object_unref(str);
    g_object_unref(cam);
    return st;
  }
  {
    std::lock_guard<std::mutex> lock(camera_mutex);
    camera = cam;
    stream = str;
    control_lost_handler = handler;
  }
  epoch_has_frame = false;
  last_buffer_time = last_probe_time = SteadyClock::now();
  std::lock_guard<std::mutex> lock(m);
  settings = std::move(s);
  is_connected = true;
  return Status::ok();
}

void AravisCamera::Impl::refreshStreamStats() {
  if (stream == nullptr) return;
  guint64 completed = 0, failures = 0, underruns = 0;
  arv_stream_get_statistics(stream, &completed, &failures, &underruns);
  std::uint64_t missing = 0, resent = 0;
  if (ARV_IS_GV_STREAM(stream)) {
    missing = arv_stream_get_info_uint64_by_name(stream, "n_missing_packets");
    resent = arv_stream_get_info_uint64_by_name(stream, "n_resent_packets");
  }
  std::lock_guard<std::mutex> lock(m);
  stats.stream_underruns = stream_base.stream_underruns + underruns;
  stats.stream_failures = stream_base.stream_failures + failures;
  stats.missing_packets = stream_base.missing_packets + missing;
  stats.resent_packets = stream_base.resent_packets + resent;
}

void AravisCamera::Impl::teardown(bool camera_alive) {
  refreshStreamStats();
  {
    std::lock_guard<std::mutex> lock(m);
    stream_base.stream_underruns = stats.stream_underruns;
    stream_base.stream_failures = stats.stream_failures;
    stream_base.missing_packets = stats.missing_packets;
    stream_base.resent_packets = stats.resent_packets;
    is_connected = false;
  }
  ArvCamera* cam = nullptr;
  ArvStream* str = nullptr;
  gulong handler = 0;
  {
    std::lock_guard<std::mutex> lock(camera_mutex);
    std::swap(cam, camera);
    std::swap(str, stream);
    std::swap(handler, control_lost_handler);
  }
  if (cam == nullptr) return;
  if (handler != 0) g_signal_handler_disconnect(arv_camera_get_device(cam), handler);
  if (!camera_alive) {
    // Every GVCP command to a dead camera waits out its 2.5 s timeout: release elsewhere.
    Reaper::instance().release(cam, str);
    return;
  }
  arv_camera_stop_acquisition(cam, nullptr);
  if (str != nullptr) g_object_unref(str);
  g_object_unref(cam);
}

void AravisCamera::Impl::declareLost(const std::string& reason) {
  {
    std::lock_guard<std::mutex> lock(m);
    ++stats.losses;
    loss_notice = Status{
        StatusCode::kUnavailable,
        "camera '" + name + "' (" + opt.device + ") lost: " + reason + "; reconnecting", "device"};
    last_connect_error = *loss_notice;
    is_connected = false;
  }
  frame_cv.notify_all();
  teardown(/*camera_alive=*/false);
  backoff_ms = opt.reconnect_initial_backoff_ms;
  std::lock_guard<std::mutex> lock(m);
  next_attempt = SteadyClock::now() + std::chrono::milliseconds(backoff_ms);
}

void AravisCamera::Impl::handleBuffer(ArvBuffer* buffer) {
  last_buffer_time = SteadyClock::now();
  // Frame id: unwrap the 16-bit GigE Vision 1.x counter, then shift so ids keep increasing
  // across reconnects and device counter resets. GigE Vision block id 0 is invalid (Aravis gives
  // it to a frame whose leader packet was lost); USB3 Vision counts from 0.
  const std::uint64_t raw = arv_buffer_get_frame_id(buffer);
  const bool id_valid = !(settings.gige_vision && raw == 0);
  std::uint64_t gaps = 0;
  bool late = false;  // an id at or before the last one, shortly: a late or repeated frame
  std::uint64_t frame_id = last_delivered_id + 1;
  if (id_valid) {
    std::uint64_t wraps = raw_wraps;
    if (epoch_has_frame && raw < last_raw_id && last_raw_id <= kGev16BitIdPeriod &&
        last_raw_id - raw > kGev16BitIdPeriod / 2)
      ++wraps;
    const std::uint64_t unwrapped = raw + wraps * kGev16BitIdPeriod;
    if (!epoch_has_frame) {
      raw_wraps = 0;
      id_offset = any_delivered ? static_cast<std::int64_t>(last_delivered_id + 1) -
                                      static_cast<std::int64_t>(raw)
                                : 0;
      epoch_has_frame = true;
      last_raw_id = raw;
      last_unwrapped = raw;
    } else if (unwrapped > last_unwrapped) {
      gaps = unwrapped - last_unwrapped - 1;
      raw_wraps = wraps;
      last_raw_id = raw;
      last_unwrapped = unwrapped;
    } else if (last_unwrapped - unwrapped < 1024) {
      late = true;
    } else {
      // The counter went back without a wrap (the camera restarted it): continue after the last.
      id_offset +=
          static_cast<std::int64_t>(last_unwrapped + 1) - static_cast<std::int64_t>(unwrapped);
      raw_wraps = wraps;
      last_raw_id = raw;
      last_unwrapped = unwrapped;
    }
    frame_id = static_cast<std::uint64_t>(static_cast<std::int64_t>(last_unwrapped) + id_offset);
  }

  const ArvBufferStatus status = arv_buffer_get_status(buffer);
  LiveFrame lf;
  // Late frames are not delivered: ids (and stamps) must increase for the consumer.
  bool complete = status == ARV_BUFFER_STATUS_SUCCESS && !late;
  if (complete) {
    const int w = arv_buffer_get_image_width(buffer), h = arv_buffer_get_image_height(buffer);
    int bpp = 0;
    const int type = cvTypeOf(arv_buffer_get_image_pixel_format(buffer), &bpp);
    gint x_pad = 0, y_pad = 0;
    arv_buffer_get_image_padding(buffer, &x_pad, &y_pad);
    std::size_t size = 0;
    const void* data = arv_buffer_get_image_data(buffer, &size);
    const std::size_t stride = static_cast<std::size_t>(w) * static_cast<std::size_t>(bpp) +
                               static_cast<std::size_t>(std::max(x_pad, 0));
    const std::size_t needed = h > 0
                                   ? stride * static_cast<std::size_t>(h - 1) +
                                         static_cast<std::size_t>(w) * static_cast<std::size_t>(bpp)
                                   : 0;
    complete = type >= 0 && w > 0 && h > 0 && data != nullptr && size >= needed;
    if (complete) {
      // Copy out: the ArvBuffer goes straight back to the stream.
      lf.frame.image =
          cv::Mat(h, w, type, const_cast<void*>(data), stride).clone();  // NOLINT: read only
    }
  }
  std::lock_guard<std::mutex> lock(m);
  stats.frame_id_gaps += gaps;
  if (!complete) {
    ++stats.incomplete;
    return;
  }
  lf.frame.camera = name;
  lf.frame.frame_id = frame_id;
  lf.device_frame_id = raw;
  lf.epoch = epoch;
  lf.system_stamp_ns = static_cast<std::int64_t>(arv_buffer_get_system_timestamp(buffer));
  if (lf.system_stamp_ns == 0) lf.system_stamp_ns = realtimeNs();
  const auto device_ns = static_cast<std::int64_t>(arv_buffer_get_timestamp(buffer));
  if (device_ns != 0) {
    lf.frame.stamp_ns = device_ns;
    lf.stamp_source = StampSource::kDevice;
  } else {
    lf.frame.stamp_ns = lf.system_stamp_ns;
    lf.stamp_source = StampSource::kSystem;
    ++stats.system_stamped;
  }
  last_delivered_id = frame_id;
  any_delivered = true;
  if (queue.size() >= opt.queue_capacity) {
    queue.pop_front();
    ++stats.queue_dropped;
  }
  queue.push_back(std::move(lf));
  ++stats.delivered;
  frame_cv.notify_all();
}

void AravisCamera::Impl::run() {
  backoff_ms = opt.reconnect_initial_backoff_ms;
  for (;;) {
    if (stream == nullptr) {
      {
        std::unique_lock<std::mutex> lock(m);
        worker_cv.wait_until(lock, next_attempt, [&] { return stop; });
        if (stop) return;
      }
      Status st = connect();
      std::lock_guard<std::mutex> lock(m);
      if (st) {
        ++stats.reconnects;
        ++epoch;
        // Back before the consumer asked: the loss shows in the epoch and the stats, and a
        // stale "lost" would only make a consumer stop a healthy camera.
        loss_notice.reset();
        backoff_ms = opt.reconnect_initial_backoff_ms;
        last_connect_error = Status::ok();
      } else {
        ++stats.failed_connects;
        last_connect_error = Status{
            StatusCode::kUnavailable,
            "camera '" + name + "' (" + opt.device + ") unavailable: " + st.message(), st.field()};
        next_attempt = SteadyClock::now() + std::chrono::milliseconds(backoff_ms);
        backoff_ms = std::min(2 * backoff_ms, opt.reconnect_max_backoff_ms);
      }
      frame_cv.notify_all();
      continue;
    }
    {
      std::lock_guard<std::mutex> lock(m);
      if (stop) break;
    }
    if (ArvBuffer* b = arv_stream_timeout_pop_buffer(stream, kPopTimeoutUs)) {
      handleBuffer(b);
      arv_stream_push_buffer(stream, b);
    }
    refreshStreamStats();
    if (control_lost->load()) {
      declareLost("GigE Vision control channel lost (heartbeat failed)");
      continue;
    }
    const auto now = SteadyClock::now();
    if (now - last_buffer_time < frameTimeout()) continue;
    if (opt.trigger == LiveTriggerMode::kFreeRun) {
      // A free-running stream that stalls needs a restart whether or not the camera answers.
      declareLost("no frame within " + std::to_string(settings.frame_timeout_ms) +
                  " ms in free-run");
      continue;
    }
    if (now - last_probe_time < frameTimeout()) continue;
    // Triggered: a pause is normal, so ask the camera whether it is still there.
    last_probe_time = now;
    if (!probe_address.empty()) {
      // Three tries: one lost UDP packet must not restart a healthy camera.
      if (!gvcpAnswers(probe_address, 3, 200))
        declareLost("camera does not answer GVCP at " + probe_address);
      continue;
    }
    GError* error = nullptr;
    {
      std::lock_guard<std::mutex> lock(camera_mutex);
      arv_camera_get_payload(camera, &error);
    }
    if (error != nullptr) declareLost("camera does not answer: " + takeError(error));
  }
  teardown(/*camera_alive=*/is_connected);
}

void enableAravisFakeInterface() {
  std::lock_guard<std::mutex> lock(openMutex());
  arv_enable_interface("Fake");
}

AravisCamera::AravisCamera(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

AravisCamera::~AravisCamera() {
  {
    std::lock_guard<std::mutex> lock(impl_->m);
    impl_->stop = true;
  }
  impl_->worker_cv.notify_all();
  if (impl_->worker.joinable()) impl_->worker.join();
}

StatusOr<std::unique_ptr<AravisCamera>> AravisCamera::open(const AravisCameraOptions& options) {
  if (Status st = options.validate(); !st) return st;
  auto impl = std::make_unique<Impl>();
  impl->opt = options;
  impl->name = options.cameraName();
  if (Status st = impl->connect(); !st) return st;
  Impl* raw = impl.get();
  raw->worker = std::thread([raw] { raw->run(); });
  return std::unique_ptr<AravisCamera>(new AravisCamera(std::move(impl)));
}

StatusOr<std::optional<LiveFrame>> AravisCamera::waitFrame(std::chrono::milliseconds timeout) {
  Impl& d = *impl_;
  const auto deadline = SteadyClock::now() + timeout;
  std::unique_lock<std::mutex> lock(d.m);
  if (d.queue.empty() && d.is_connected && d.opt.trigger == LiveTriggerMode::kSoftware &&
      d.opt.trigger_on_next && !d.loss_notice) {
    lock.unlock();
    Status st = softwareTrigger();
    lock.lock();
    // A failed trigger of a camera that is going away is reported by the worker's probe.
    if (!st && d.is_connected) return st;
  }
  d.frame_cv.wait_until(lock, deadline,
                        [&] { return !d.queue.empty() || d.loss_notice.has_value(); });
  if (!d.queue.empty()) {
    LiveFrame f = std::move(d.queue.front());
    d.queue.pop_front();
    return std::optional<LiveFrame>(std::move(f));
  }
  if (d.loss_notice) {
    Status st = std::move(*d.loss_notice);
    d.loss_notice.reset();
    return st;
  }
  if (!d.is_connected) {
    const auto wait_ms =
        std::chrono::duration_cast<std::chrono::milliseconds>(d.next_attempt - SteadyClock::now())
            .count();
    std::string msg = d.last_connect_error.message();
    if (msg.empty()) msg = "camera '" + d.name + "' (" + d.opt.device + ") unavailable";
    msg += wait_ms > 0 ? "; next attempt in " + std::to_string(wait_ms) + " ms" : "; reconnecting";
    return Status{StatusCode::kUnavailable, msg, "device"};
  }
  return std::optional<LiveFrame>();
}

StatusOr<std::optional<Frame>> AravisCamera::next() {
  std::chrono::milliseconds timeout;
  {
    std::lock_guard<std::mutex> lock(impl_->m);
    timeout = impl_->frameTimeout() + kNextMargin;
  }
  auto f = waitFrame(timeout);
  if (!f) return f.status();
  if (!f->has_value())
    return Status{StatusCode::kUnavailable,
                  "camera '" + impl_->name + "': no frame within " +
                      std::to_string(timeout.count()) + " ms (" +
                      liveTriggerModeName(impl_->opt.trigger) + " trigger; camera connected)",
                  "device"};
  return std::optional<Frame>(std::move((*f)->frame));
}

std::size_t AravisCamera::queued() const {
  std::lock_guard<std::mutex> lock(impl_->m);
  return impl_->queue.size();
}

void AravisCamera::clearQueue() {
  std::lock_guard<std::mutex> lock(impl_->m);
  impl_->queue.clear();
}

Status AravisCamera::softwareTrigger() {
  if (impl_->opt.trigger != LiveTriggerMode::kSoftware)
    return {StatusCode::kFailedPrecondition,
            std::string("camera is in ") + liveTriggerModeName(impl_->opt.trigger) + " mode",
            "trigger"};
  std::lock_guard<std::mutex> lock(impl_->camera_mutex);
  if (impl_->camera == nullptr)
    return {StatusCode::kUnavailable, "camera '" + impl_->name + "' is not connected", "device"};
  GError* error = nullptr;
  arv_camera_software_trigger(impl_->camera, &error);
  if (error != nullptr)
    return {StatusCode::kUnavailable,
            "camera '" + impl_->name + "': software trigger failed: " + takeError(error), "device"};
  return Status::ok();
}

const std::string& AravisCamera::name() const { return impl_->name; }
const AravisCameraOptions& AravisCamera::options() const { return impl_->opt; }

AravisCameraSettings AravisCamera::settings() const {
  std::lock_guard<std::mutex> lock(impl_->m);
  return impl_->settings;
}

AravisCameraStats AravisCamera::stats() const {
  std::lock_guard<std::mutex> lock(impl_->m);
  return impl_->stats;
}

bool AravisCamera::connected() const {
  std::lock_guard<std::mutex> lock(impl_->m);
  return impl_->is_connected;
}

}  // namespace adit::tracking
