// Live GigE Vision / USB3 Vision cameras through Aravis 0.8, as a FrameSource.
//
// An AravisCamera owns one worker thread that does every blocking Aravis call: it connects,
// configures the camera from AravisCameraOptions, grabs buffers, copies each one into a cv::Mat
// and puts it in a bounded queue the consumer drains with next(). When the camera is lost (its
// heartbeat fails, its stream stalls, or it stops answering) the worker reports the loss once,
// releases the device and reconnects with exponential backoff; frames flow again as soon as the
// camera answers. The consumer never waits longer than the frame timeout in next().
//
// Loss detection, as Aravis 0.8.26 behaves (measured on arv-fake-gv-camera-0.8 over loopback):
//  - A GVCP command to a dead camera takes 5 tries x 500 ms = 2.5 s to fail; arv_camera_new() on
//    a dead address fails after the same 2.5 s, and releasing a dead camera's ArvStream and
//    ArvCamera blocks about 7.5 s (each dispose sends GVCP writes). None of these timeouts can be
//    set through 0.8.26's public API.
//  - "control-lost" is emitted from the GigE heartbeat thread (no GMainContext is needed) about
//    6-7.5 s after the camera dies: a 1 s heartbeat period, then 5 s of retried reads.
//  - A camera another host controls is opened read-only by Aravis (its writes then time out);
//    the fake camera does not even answer another host's control requests.
// So: in free-run the worker declares the camera lost when no buffer arrives within the frame
// timeout (a stalled stream needs a restart even when the camera still answers). In triggered
// modes, where a pause is normal, it sends a GVCP read of its own (3 tries x 200 ms) after each
// frame timeout of silence; "control-lost" is the backstop. Reconnect attempts first send the
// same probe, so an absent camera costs 0.5 s per attempt instead of 2.5 s, and the lost
// camera's Aravis objects are released on a background thread (joined at exit).
//
// Frame ids: GigE Vision 1.x block ids are 16-bit (1..65535, then 1 again; the fake camera starts
// near 65400). Frame::frame_id is the device id unwrapped into 64 bits, and kept increasing across
// reconnects (a reconnect starts a new id epoch one past the last delivered id), so gaps within an
// epoch mean dropped frames and a consumer may rely on increasing ids. Stamps are the device's
// (StampSource says when the host clock stood in); a camera that restarts its clock when it comes
// back makes stamps go back across a reconnect (LiveFrame::epoch tells; the recorder stops then).
//
// Thread safety: one consumer calls next() / waitFrame(); softwareTrigger(), stats(),
// settings() and connected() may be called from any thread.
#pragma once

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/sources/frame.hpp"

namespace adit::tracking {

// Single-channel formats adit accepts. Mono10 / Mono12 are the unpacked 16-bit containers.
enum class LivePixelFormat { kMono8, kMono10, kMono12, kMono16 };
const char* livePixelFormatName(LivePixelFormat format);  // GenICam name: "Mono8", ...
std::optional<LivePixelFormat> parseLivePixelFormat(std::string_view name);
int livePixelFormatBitDepth(LivePixelFormat format);  // 8 or 16 (the cv::Mat depth)

enum class LiveTriggerMode {
  kFreeRun,   // the camera runs at its frame rate
  kSoftware,  // TriggerSource=Software: a frame per softwareTrigger() (or per next(), see below)
  kHardware,  // TriggerSource=<hardware_trigger_source>, rising edge
};
const char* liveTriggerModeName(LiveTriggerMode mode);  // "free-run", "software", "hardware"
std::optional<LiveTriggerMode> parseLiveTriggerMode(std::string_view name);

// Where Frame::stamp_ns came from.
enum class StampSource {
  kDevice,  // the camera's timestamp (GigE Vision: the leader packet's, in ns)
  kSystem,  // the host's receive time (CLOCK_REALTIME, ns): the device reported 0
};

struct AravisCameraOptions {
  // The GigE Vision camera's IPv4 address, or an Aravis device id (arv-tool-0.8 lists them: a
  // USB3 Vision id, "Fake_1"). An address is opened directly with unicast GVCP only; an id is
  // looked up by Aravis, which for GigE Vision means a broadcast discovery on every interface.
  std::string device;
  // Frame::camera; empty = `device` with characters outside [A-Za-z0-9_.-] replaced by '_'.
  std::string name;
  LivePixelFormat pixel_format = LivePixelFormat::kMono8;
  // Region of interest; unset fields keep the camera's current value.
  std::optional<int> width_px, height_px, offset_x_px, offset_y_px;
  std::optional<double> exposure_us;    // ExposureTime(Abs), microseconds
  std::optional<double> gain;           // Gain (dB) or GainRaw, in the camera's unit
  std::optional<double> frame_rate_hz;  // AcquisitionFrameRate; free-run only
  LiveTriggerMode trigger = LiveTriggerMode::kFreeRun;
  std::string hardware_trigger_source = "Line0";  // kHardware only
  // kSoftware only: next() fires the software trigger itself when no frame is waiting. Turn it
  // off when several cameras are triggered together (AravisStereoCamera does).
  bool trigger_on_next = true;

  // Frames kept for the consumer; when full the oldest is dropped (stats().queue_dropped).
  std::size_t queue_capacity = 8;
  std::size_t stream_buffers = 8;  // ArvBuffers given to the stream
  // No frame for this long: free-run -> camera lost; next() -> kUnavailable. 0 = automatic:
  // max(1000 ms, 3 frame periods + exposure).
  int frame_timeout_ms = 0;
  int reconnect_initial_backoff_ms = 250;  // doubled after each failed attempt ...
  int reconnect_max_backoff_ms = 4000;     // ... up to this
  // GigE Vision only: the camera releases control when it misses heartbeats this long (register
  // GevHeartbeatTimeout, 0x0938), so a crashed host does not lock the camera out for long.
  int heartbeat_timeout_ms = 3000;
  // GigE Vision stream: wait for a missing packet this long before asking a resend, and give up
  // an incomplete frame after frame_retention_us (ArvGvStream "packet-timeout", "frame-retention").
  int packet_timeout_us = 20000;
  int frame_retention_us = 100000;

  // Checks the values that do not need the camera; field names as above ("exposure_us", ...).
  Status validate() const;
  // The Frame::camera name these options give.
  std::string cameraName() const;
};

// The camera's settings as read back after the last (re)connect.
struct AravisCameraSettings {
  std::string device_id;  // as given in the options
  std::string vendor, model, serial;
  bool gige_vision = false;
  LivePixelFormat pixel_format = LivePixelFormat::kMono8;
  int width_px = 0, height_px = 0, offset_x_px = 0, offset_y_px = 0;
  std::optional<double> exposure_us;  // unset: the camera has no exposure feature
  std::optional<double> gain;
  std::optional<double> frame_rate_hz;
  LiveTriggerMode trigger = LiveTriggerMode::kFreeRun;
  std::string trigger_source;  // "" in free-run
  int frame_timeout_ms = 0;    // the effective value
};

struct AravisCameraStats {
  std::uint64_t delivered = 0;         // frames put in the queue
  std::uint64_t incomplete = 0;        // buffers not delivered: status other than success, or late
  std::uint64_t frame_id_gaps = 0;     // frames missing between consecutive device ids
  std::uint64_t queue_dropped = 0;     // frames dropped because the consumer fell behind
  std::uint64_t stream_underruns = 0;  // ArvStream: no buffer was free for a frame
  std::uint64_t stream_failures = 0;   // ArvStream: failed buffers
  std::uint64_t missing_packets = 0;   // ArvGvStream "n_missing_packets"
  std::uint64_t resent_packets = 0;    // ArvGvStream "n_resent_packets"
  std::uint64_t system_stamped = 0;    // frames stamped with the host clock (StampSource::kSystem)
  std::uint64_t losses = 0;            // times the camera was declared lost
  std::uint64_t reconnects = 0;        // successful reconnects after a loss
  std::uint64_t failed_connects = 0;   // failed reconnect attempts
};

// A frame with what only a live source knows.
struct LiveFrame {
  Frame frame;
  StampSource stamp_source = StampSource::kDevice;
  std::uint64_t device_frame_id = 0;  // the id as the buffer carried it (16-bit wrap for GEV 1.x)
  std::int64_t system_stamp_ns = 0;   // host receive time (CLOCK_REALTIME)
  std::uint64_t epoch = 0;            // connection number: 0 first, +1 per reconnect
};

// Makes Aravis' in-process fake camera openable as device "Fake_1" (it free-runs at 25 Hz and
// has no heartbeat); for tests and demos without hardware. Idempotent.
void enableAravisFakeInterface();

class AravisCamera final : public FrameSource {
 public:
  // Connects, configures and starts acquisition. Errors: kInvalidArgument / kOutOfRange naming
  // the option the camera does not support ("pixel_format", "exposure_us", ...), kUnavailable
  // when the camera does not answer (with Aravis' message), kNotFound for an unknown id.
  static StatusOr<std::unique_ptr<AravisCamera>> open(const AravisCameraOptions& options);
  ~AravisCamera() override;
  AravisCamera(const AravisCamera&) = delete;
  AravisCamera& operator=(const AravisCamera&) = delete;

  // The next frame (never std::nullopt: a live stream has no end). kUnavailable when the camera
  // was lost (once per loss, with the cause; frames queued before the loss come first; not at
  // all when it reconnected before this was called -- LiveFrame::epoch shows it then), while it
  // is reconnecting, or when no frame came within the frame timeout (+300 ms); a later call
  // returns frames again once the camera is back.
  StatusOr<std::optional<Frame>> next() override;
  // As next() with the live details; std::nullopt (not an error) when no frame came within
  // `timeout` while the camera is connected. Errors as next().
  StatusOr<std::optional<LiveFrame>> waitFrame(std::chrono::milliseconds timeout);
  // Frames already queued, without waiting.
  std::size_t queued() const;
  // Discards the queued frames (e.g. before a synchronised software trigger).
  void clearQueue();

  // kSoftware only: one frame. kFailedPrecondition in another trigger mode, kUnavailable while
  // disconnected or when the camera does not answer.
  Status softwareTrigger();

  const std::string& name() const;
  const AravisCameraOptions& options() const;
  AravisCameraSettings settings() const;
  AravisCameraStats stats() const;
  bool connected() const;

 private:
  struct Impl;
  explicit AravisCamera(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace adit::tracking
