// Replay of a recorded dataset as a FrameSource: all cameras' frames merged in timestamp order,
// ties broken by the cameras' order in the manifest (then by index order), either as fast as the
// consumer pulls or at the recorded rate.
#pragma once

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/frame.hpp"

namespace adit::tracking {

enum class ReplayRate {
  kFast,      // each next() returns at once (decode time only)
  kRecorded,  // next() sleeps until start + (stamp - first stamp) / speed on a steady clock
};

struct ReplayOptions {
  ReplayRate rate = ReplayRate::kFast;
  double speed = 1.0;                // kRecorded only: 2 = twice as fast; must be > 0
  std::vector<std::string> cameras;  // replay only these (empty = all cameras)
};

// One entry of the merged order.
struct ReplayEntry {
  std::size_t camera_index = 0;  // manifest order
  std::size_t frame_index = 0;   // index into DatasetReader::frames(camera_index)
  std::int64_t stamp_ns = 0;
};

// The merged order of a dataset's frames (the replay schedule), restricted to `cameras` when
// not empty. kNotFound naming "cameras[i]" for a camera not in the manifest.
StatusOr<std::vector<ReplayEntry>> replayOrder(const DatasetReader& reader,
                                               const std::vector<std::string>& cameras = {});

// Not thread-safe (one consumer, as every FrameSource). The clock starts at the first next().
class DatasetReplaySource : public FrameSource {
 public:
  // Opens and validates the dataset at `dir` (DatasetReader::open) and plans the order.
  static StatusOr<std::unique_ptr<DatasetReplaySource>> open(const std::filesystem::path& dir,
                                                             const ReplayOptions& options = {});
  // Over a reader already open (shared so several sources may replay one dataset).
  static StatusOr<std::unique_ptr<DatasetReplaySource>> create(
      std::shared_ptr<const DatasetReader> reader, const ReplayOptions& options = {});

  StatusOr<std::optional<Frame>> next() override;

  const DatasetReader& reader() const { return *reader_; }
  std::size_t frameCount() const { return order_.size(); }
  std::size_t framesEmitted() const { return cursor_; }
  // Recorded span first..last stamp of the planned frames (0 for fewer than two frames).
  std::int64_t spanNs() const;

 private:
  DatasetReplaySource(std::shared_ptr<const DatasetReader> reader, ReplayOptions options,
                      std::vector<ReplayEntry> order);
  std::shared_ptr<const DatasetReader> reader_;
  ReplayOptions options_;
  std::vector<ReplayEntry> order_;
  std::size_t cursor_ = 0;
  std::optional<std::chrono::steady_clock::time_point> start_;
};

}  // namespace adit::tracking
