#include "adit/tracking/sources/live/live_recorder.hpp"

#include <chrono>
#include <sstream>
#include <utility>

namespace adit::tracking {

namespace {

using SteadyClock = std::chrono::steady_clock;

// While a camera has nothing queued the recorder waits on it this long before trying the next.
constexpr std::chrono::milliseconds kPollSlice{5};

std::string formatDouble(double v) {
  std::ostringstream os;
  os.precision(17);
  os << v;
  return os.str();
}

double secondsSince(SteadyClock::time_point t0) {
  return std::chrono::duration<double>(SteadyClock::now() - t0).count();
}

}  // namespace

StatusOr<DatasetManifest> liveRecordingManifest(const std::vector<const AravisCamera*>& cameras,
                                                const CalibrationFile* calibration,
                                                const std::string& dataset_name) {
  if (cameras.empty()) return Status::invalidArgument("cameras", "no camera to record");
  DatasetManifest m;
  m.name = dataset_name;
  m.description = "recorded live from Aravis cameras";
  for (const AravisCamera* cam : cameras) {
    const AravisCameraSettings s = cam->settings();
    CameraCalibration c;
    c.bit_depth = livePixelFormatBitDepth(s.pixel_format);
    const CameraCalibration* known = nullptr;
    std::size_t known_index = 0;
    if (calibration != nullptr) {
      for (std::size_t i = 0; i < calibration->cameras.size(); ++i)
        if (calibration->cameras[i].model.name == cam->name()) {
          known = &calibration->cameras[i];
          known_index = i;
        }
    }
    const std::string key = cam->name() + ".";
    if (known != nullptr) {
      if (known->model.width_px != s.width_px || known->model.height_px != s.height_px)
        return Status::invalidArgument(
            "calibration.cameras[" + std::to_string(known_index) + "]",
            "calibrated for " + std::to_string(known->model.width_px) + "x" +
                std::to_string(known->model.height_px) + " px but camera '" + cam->name() +
                "' delivers " + std::to_string(s.width_px) + "x" + std::to_string(s.height_px));
      c.model = known->model;
      m.metadata.emplace_back(key + "intrinsics", "calibrated");
    } else {
      c.model.name = cam->name();
      c.model.width_px = s.width_px;
      c.model.height_px = s.height_px;
      c.model.fx_px = c.model.fy_px = s.width_px;
      c.model.cx_px = (s.width_px - 1) / 2.0;
      c.model.cy_px = (s.height_px - 1) / 2.0;
      m.metadata.emplace_back(key + "intrinsics", "nominal (uncalibrated)");
    }
    m.cameras.push_back(c);
    m.metadata.emplace_back(key + "device", s.device_id);
    m.metadata.emplace_back(key + "vendor", s.vendor);
    m.metadata.emplace_back(key + "model", s.model);
    m.metadata.emplace_back(key + "serial", s.serial);
    m.metadata.emplace_back(key + "pixel_format", livePixelFormatName(s.pixel_format));
    if (s.exposure_us) m.metadata.emplace_back(key + "exposure_us", formatDouble(*s.exposure_us));
    if (s.gain) m.metadata.emplace_back(key + "gain", formatDouble(*s.gain));
    if (s.frame_rate_hz)
      m.metadata.emplace_back(key + "frame_rate_hz", formatDouble(*s.frame_rate_hz));
    m.metadata.emplace_back(key + "trigger", liveTriggerModeName(s.trigger));
    if (!s.trigger_source.empty())
      m.metadata.emplace_back(key + "trigger_source", s.trigger_source);
  }
  if (Status st = m.validate(); !st) return st;
  return m;
}

StatusOr<LiveRecordSummary> recordLive(const std::vector<AravisCamera*>& cameras,
                                       DatasetWriter& writer, const LiveRecordLimits& limits) {
  if (cameras.empty()) return Status::invalidArgument("cameras", "no camera to record");
  if (!limits.frames_per_camera && !limits.seconds)
    return Status::invalidArgument("limits", "set frames_per_camera or seconds");
  if (limits.frames_per_camera && *limits.frames_per_camera == 0)
    return Status::invalidArgument("limits.frames_per_camera", "must be positive");
  if (limits.seconds && !(*limits.seconds > 0))
    return Status::invalidArgument("limits.seconds", "must be positive");
  if (!(limits.max_outage_s > 0))
    return Status::invalidArgument("limits.max_outage_s", "must be positive");

  const std::size_t n = cameras.size();
  LiveRecordSummary sum;
  sum.frames_written.assign(n, 0);
  sum.frames_skipped.assign(n, 0);
  std::vector<std::uint64_t> losses_at_start(n);
  std::vector<std::optional<std::int64_t>> last_stamp(n);
  std::vector<std::uint64_t> last_epoch(n, 0);
  const auto t0 = SteadyClock::now();
  std::vector<SteadyClock::time_point> last_frame(n, t0);
  for (std::size_t i = 0; i < n; ++i) {
    sum.cameras.push_back(cameras[i]->name());
    losses_at_start[i] = cameras[i]->stats().losses;
  }
  auto losses = [&] {
    std::size_t total = 0;
    for (std::size_t i = 0; i < n; ++i)
      total += static_cast<std::size_t>(cameras[i]->stats().losses - losses_at_start[i]);
    return total;
  };
  auto report = [&] {
    if (!limits.progress) return;
    LiveRecordProgress p;
    p.cameras = sum.cameras;
    p.frames_written = sum.frames_written;
    p.elapsed_s = secondsSince(t0);
    p.losses = losses();
    limits.progress(p);
  };
  auto done = [&] {
    if (limits.seconds && secondsSince(t0) >= *limits.seconds) return true;
    if (!limits.frames_per_camera) return false;
    for (std::size_t i = 0; i < n; ++i)
      if (sum.frames_written[i] < *limits.frames_per_camera) return false;
    return true;
  };

  auto last_report = t0;
  while (!done()) {
    for (std::size_t i = 0; i < n; ++i) {
      if (limits.frames_per_camera && sum.frames_written[i] >= *limits.frames_per_camera) {
        cameras[i]->clearQueue();  // this camera is done; keep its queue from going stale
        last_frame[i] = SteadyClock::now();
        continue;
      }
      const auto wait = cameras[i]->queued() > 0 ? std::chrono::milliseconds(0) : kPollSlice;
      auto f = cameras[i]->waitFrame(wait);
      const auto now = SteadyClock::now();
      if (f && f->has_value()) {
        Frame& frame = (*f)->frame;
        last_frame[i] = now;
        if (last_stamp[i] && frame.stamp_ns <= *last_stamp[i]) {
          if ((*f)->epoch != last_epoch[i])
            return Status{StatusCode::kFailedPrecondition,
                          "camera '" + cameras[i]->name() +
                              "' came back with its clock reset (stamps go back across the "
                              "reconnect); the dataset needs increasing stamps: record the rest "
                              "into a new one",
                          "device"};
          ++sum.frames_skipped[i];
          continue;
        }
        last_epoch[i] = (*f)->epoch;
        if (Status st = writer.writeFrame(frame); !st) return st;
        last_stamp[i] = frame.stamp_ns;
        ++sum.frames_written[i];
        if (limits.on_frame) limits.on_frame(frame);
        if (std::chrono::duration<double>(now - last_report).count() >=
            limits.progress_interval_s) {
          last_report = now;
          report();
        }
        continue;
      }
      if (!f && f.status().code() != StatusCode::kUnavailable) return f.status();
      if (std::chrono::duration<double>(now - last_frame[i]).count() > limits.max_outage_s)
        return Status{StatusCode::kUnavailable,
                      "camera '" + cameras[i]->name() + "' delivered no frame for " +
                          formatDouble(limits.max_outage_s) + " s" +
                          (f ? std::string() : ": " + f.status().message()),
                      "device"};
    }
  }
  if (Status st = writer.flush(); !st) return st;
  sum.losses = losses();
  sum.elapsed_s = secondsSince(t0);
  report();
  return sum;
}

}  // namespace adit::tracking
