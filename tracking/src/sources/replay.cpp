#include "adit/tracking/sources/replay.hpp"

#include <algorithm>
#include <cmath>
#include <thread>

namespace adit::tracking {

StatusOr<std::vector<ReplayEntry>> replayOrder(const DatasetReader& reader,
                                               const std::vector<std::string>& cameras) {
  const DatasetManifest& m = reader.manifest();
  std::vector<bool> selected(m.cameras.size(), cameras.empty());
  for (std::size_t i = 0; i < cameras.size(); ++i) {
    const int c = m.cameraIndex(cameras[i]);
    if (c < 0)
      return Status(StatusCode::kNotFound, "camera \"" + cameras[i] + "\" is not in the manifest",
                    "cameras[" + std::to_string(i) + "]");
    selected[static_cast<std::size_t>(c)] = true;
  }
  std::vector<ReplayEntry> order;
  for (std::size_t c = 0; c < m.cameras.size(); ++c) {
    if (!selected[c]) continue;
    const auto& frames = reader.frames(c);
    for (std::size_t k = 0; k < frames.size(); ++k) order.push_back({c, k, frames[k].stamp_ns});
  }
  // Timestamp order; ties by the camera's manifest position (then index order, which per camera
  // is stamp order already).
  std::sort(order.begin(), order.end(), [](const ReplayEntry& a, const ReplayEntry& b) {
    if (a.stamp_ns != b.stamp_ns) return a.stamp_ns < b.stamp_ns;
    if (a.camera_index != b.camera_index) return a.camera_index < b.camera_index;
    return a.frame_index < b.frame_index;
  });
  return order;
}

DatasetReplaySource::DatasetReplaySource(std::shared_ptr<const DatasetReader> reader,
                                         ReplayOptions options, std::vector<ReplayEntry> order)
    : reader_(std::move(reader)), options_(std::move(options)), order_(std::move(order)) {}

StatusOr<std::unique_ptr<DatasetReplaySource>> DatasetReplaySource::open(
    const std::filesystem::path& dir, const ReplayOptions& options) {
  auto reader = DatasetReader::open(dir);
  if (!reader) return reader.status();
  return create(std::make_shared<const DatasetReader>(std::move(*reader)), options);
}

StatusOr<std::unique_ptr<DatasetReplaySource>> DatasetReplaySource::create(
    std::shared_ptr<const DatasetReader> reader, const ReplayOptions& options) {
  if (!reader) return Status::invalidArgument("reader", "must not be null");
  if (!std::isfinite(options.speed) || !(options.speed > 0))
    return Status::invalidArgument("speed", "must be positive");
  auto order = replayOrder(*reader, options.cameras);
  if (!order) return order.status();
  return std::unique_ptr<DatasetReplaySource>(
      new DatasetReplaySource(std::move(reader), options, std::move(*order)));
}

std::int64_t DatasetReplaySource::spanNs() const {
  if (order_.size() < 2) return 0;
  return order_.back().stamp_ns - order_.front().stamp_ns;
}

StatusOr<std::optional<Frame>> DatasetReplaySource::next() {
  if (cursor_ >= order_.size()) return std::optional<Frame>();
  const ReplayEntry e = order_[cursor_++];  // a frame that fails to decode is skipped next time
  auto frame = reader_->readFrame(e.camera_index, e.frame_index);
  if (!frame) return frame.status();
  if (options_.rate == ReplayRate::kRecorded) {
    const auto now = std::chrono::steady_clock::now();
    if (!start_) start_ = now;
    // Decode first, then wait: the frame leaves at its recorded offset, not offset + decode time.
    const double offset_ns =
        static_cast<double>(e.stamp_ns - order_.front().stamp_ns) / options_.speed;
    const auto due = *start_ + std::chrono::nanoseconds(static_cast<std::int64_t>(offset_ns));
    if (due > now) std::this_thread::sleep_until(due);
  }
  return std::optional<Frame>(std::move(*frame));
}

}  // namespace adit::tracking
