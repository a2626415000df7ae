// A camera frame as every source delivers it (dataset replay, the simulator, live Aravis
// cameras), and the pull interface they share. Images are 8- or 16-bit single channel
// (CV_8UC1 or CV_16UC1); colour is not used by the tracking core.
#pragma once

#include <cstdint>
#include <opencv2/core/mat.hpp>
#include <optional>
#include <string>

#include "adit/mapping/status.hpp"

namespace adit::tracking {

struct Frame {
  std::string camera;          // the camera's name in the dataset manifest / source config
  std::uint64_t frame_id = 0;  // the camera's own counter (gaps mean dropped frames)
  std::int64_t stamp_ns = 0;   // hardware (trigger) timestamp, nanoseconds
  cv::Mat image;               // CV_8UC1 or CV_16UC1, width x height of the camera model
};

// A stream of frames in timestamp order. Not thread-safe: one consumer calls next().
class FrameSource {
 public:
  virtual ~FrameSource() = default;
  // The next frame; std::nullopt at the end of a finite stream. Errors: kUnavailable when a
  // device is lost (a later call may reconnect), kDataLoss for a corrupt file, with the cause.
  virtual StatusOr<std::optional<Frame>> next() = 0;
};

}  // namespace adit::tracking
