// Recording live Aravis cameras into adit's dataset format (dataset.hpp): what `adit record`
// runs. One consumer thread pulls every camera in turn and hands each frame to DatasetWriter
// (which encodes PNGs outside its lock).
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/live/aravis_camera.hpp"

namespace adit::tracking {

// The manifest for recording `cameras`: one CameraCalibration per camera, named as its frames
// (AravisCamera::name()), of the camera's read-back size and bit depth. A camera found by name in
// `calibration` takes its model from there (its size must match the camera's region, else
// kInvalidArgument naming "calibration.cameras[i]"); any other gets a nominal pinhole model
// (fx = fy = width, principal point at the centre, no distortion) and the metadata key
// "<name>.intrinsics" = "nominal (uncalibrated)". Metadata also records each camera's vendor,
// model, serial, pixel format, exposure, gain, frame rate and trigger as read back.
StatusOr<DatasetManifest> liveRecordingManifest(const std::vector<const AravisCamera*>& cameras,
                                                const CalibrationFile* calibration = nullptr,
                                                const std::string& dataset_name = "live");

struct LiveRecordProgress {
  std::vector<std::string> cameras;
  std::vector<std::size_t> frames_written;  // per camera
  double elapsed_s = 0;
  std::size_t losses = 0;  // kUnavailable reports so far, all cameras
};

struct LiveRecordLimits {
  std::optional<std::size_t> frames_per_camera;  // stop once every camera wrote this many
  std::optional<double> seconds;                 // stop after this long
  // Give up (kUnavailable) when a camera has delivered nothing for this long (it may be lost and
  // reconnecting meanwhile).
  double max_outage_s = 15;
  // Called after every written frame at most every progress_interval_s (and once at the end).
  std::function<void(const LiveRecordProgress&)> progress;
  double progress_interval_s = 0.5;
  // Called with every frame that was written (tests keep copies to compare with the replay).
  std::function<void(const Frame&)> on_frame;
};

struct LiveRecordSummary {
  std::vector<std::string> cameras;
  std::vector<std::size_t> frames_written;
  // Frames not written because their stamp did not increase within one connection.
  std::vector<std::size_t> frames_skipped;
  std::size_t losses = 0;
  double elapsed_s = 0;
};

// Records until the limits are met (at least one of frames_per_camera / seconds must be set,
// else kInvalidArgument naming "limits"), then flushes the writer (the caller closes it).
// Frames beyond frames_per_camera for a camera that is ahead are not written. Errors: the
// writer's Status, kUnavailable after max_outage_s without frames from a camera, and
// kFailedPrecondition when a camera comes back from a loss with its clock reset (its stamps go
// back, which a dataset cannot hold); what was written until then is flushed by close().
StatusOr<LiveRecordSummary> recordLive(const std::vector<AravisCamera*>& cameras,
                                       DatasetWriter& writer, const LiveRecordLimits& limits);

}  // namespace adit::tracking
