#include "adit/tracking/sources/stereo_pairing.hpp"

#include <algorithm>
#include <cstdlib>

namespace adit::tracking {

StereoPairer::StereoPairer(std::string left_camera, std::string right_camera,
                           StereoPairingOptions options)
    : left_camera_(std::move(left_camera)),
      right_camera_(std::move(right_camera)),
      options_(options) {
  if (options_.tolerance_ns < 0) options_.tolerance_ns = 0;
  if (options_.max_pending == 0) options_.max_pending = 1;
}

bool StereoPairer::push(Frame frame) {
  const bool is_left = frame.camera == left_camera_;
  if (!is_left && frame.camera != right_camera_) return false;
  std::optional<std::int64_t>& last = is_left ? last_left_ns_ : last_right_ns_;
  if (last && frame.stamp_ns <= *last) {
    ++out_of_order_;
    return false;
  }
  last = frame.stamp_ns;
  std::deque<Frame>& other = is_left ? right_ : left_;
  std::deque<Frame>& mine = is_left ? left_ : right_;
  std::size_t& other_unpaired = is_left ? unpaired_right_ : unpaired_left_;
  // Invariant: no waiting left frame is within tolerance of a waiting right frame (every arrival
  // pairs at once when it can). So the earliest waiting frame of the other camera within tolerance
  // is the match, and the ones before it are more than tolerance older than this frame -- and
  // than every later frame of this camera: they can never pair.
  const auto it = std::find_if(other.begin(), other.end(), [&](const Frame& f) {
    return std::llabs(f.stamp_ns - frame.stamp_ns) <= options_.tolerance_ns;
  });
  if (it != other.end()) {
    other_unpaired += static_cast<std::size_t>(it - other.begin());
    Frame match = std::move(*it);
    other.erase(other.begin(), it + 1);
    if (is_left)
      ready_.push_back({std::move(frame), std::move(match)});
    else
      ready_.push_back({std::move(match), std::move(frame)});
    ++paired_;
  } else {
    mine.push_back(std::move(frame));
  }
  prune();
  return true;
}

void StereoPairer::prune() {
  auto give_up = [&](std::deque<Frame>& q, const std::optional<std::int64_t>& other_last,
                     std::size_t& unpaired) {
    while (!q.empty() && other_last && q.front().stamp_ns < *other_last - options_.tolerance_ns) {
      q.pop_front();
      ++unpaired;
    }
    while (q.size() > options_.max_pending) {
      q.pop_front();
      ++unpaired;
    }
  };
  give_up(left_, last_right_ns_, unpaired_left_);
  give_up(right_, last_left_ns_, unpaired_right_);
}

std::optional<StereoFramePair> StereoPairer::pop() {
  if (ready_.empty()) return std::nullopt;
  StereoFramePair p = std::move(ready_.front());
  ready_.pop_front();
  return p;
}

std::vector<std::pair<std::size_t, std::size_t>> pairStereoStamps(
    const std::vector<std::int64_t>& left_stamps_ns,
    const std::vector<std::int64_t>& right_stamps_ns, const StereoPairingOptions& options) {
  StereoPairer pairer("L", "R", options);
  std::vector<std::pair<std::size_t, std::size_t>> out;
  std::size_t i = 0, j = 0;
  auto feed = [&](const char* cam, std::size_t k, std::int64_t t) {
    Frame f;
    f.camera = cam;
    f.frame_id = k;
    f.stamp_ns = t;
    pairer.push(std::move(f));
    while (auto p = pairer.pop())
      out.emplace_back(static_cast<std::size_t>(p->left.frame_id),
                       static_cast<std::size_t>(p->right.frame_id));
  };
  while (i < left_stamps_ns.size() || j < right_stamps_ns.size()) {
    const bool take_left = j >= right_stamps_ns.size() ||
                           (i < left_stamps_ns.size() && left_stamps_ns[i] <= right_stamps_ns[j]);
    if (take_left) {
      feed("L", i, left_stamps_ns[i]);
      ++i;
    } else {
      feed("R", j, right_stamps_ns[j]);
      ++j;
    }
  }
  return out;
}

StereoPairSource::StereoPairSource(std::unique_ptr<FrameSource> source, std::string left_camera,
                                   std::string right_camera, StereoPairingOptions options)
    : source_(std::move(source)),
      pairer_(std::move(left_camera), std::move(right_camera), options) {}

StatusOr<std::optional<StereoFramePair>> StereoPairSource::next() {
  while (true) {
    if (auto p = pairer_.pop()) return std::optional<StereoFramePair>(std::move(*p));
    auto f = source_->next();
    if (!f) return f.status();
    if (!f->has_value()) return std::optional<StereoFramePair>();
    pairer_.push(std::move(**f));
  }
}

}  // namespace adit::tracking
