#include "adit/tracking/sources/live/aravis_stereo.hpp"

#include <algorithm>
#include <string>
#include <utility>

namespace adit::tracking {

namespace {

using SteadyClock = std::chrono::steady_clock;

// While neither camera has a frame queued, next() waits on one camera this long before looking
// at the other: the added pairing latency is at most this.
constexpr std::chrono::milliseconds kPollSlice{5};
constexpr std::chrono::milliseconds kPairMargin{300};

Status prefixed(const std::string& side, const Status& st) {
  return {st.code(), side + " camera: " + st.message(),
          st.field().empty() ? side : side + "." + st.field()};
}

}  // namespace

Status AravisStereoOptions::validate() const {
  if (Status st = left.validate(); !st) return prefixed("left", st);
  if (Status st = right.validate(); !st) return prefixed("right", st);
  if (left.cameraName() == right.cameraName())
    return Status::invalidArgument("right.name", "both cameras are named '" + left.cameraName() +
                                                     "'; give them distinct names");
  if (left.trigger != right.trigger)
    return Status::invalidArgument("right.trigger", "both cameras need the same trigger mode");
  if (pairing.tolerance_ns <= 0)
    return Status::invalidArgument("pairing.tolerance_ns", "must be positive");
  if (pairing.max_pending == 0)
    return Status::invalidArgument("pairing.max_pending", "must be at least 1");
  if (pair_timeout_ms < 0) return Status::invalidArgument("pair_timeout_ms", "must be >= 0");
  return Status::ok();
}

AravisStereoCamera::AravisStereoCamera(std::unique_ptr<AravisCamera> left,
                                       std::unique_ptr<AravisCamera> right,
                                       const AravisStereoOptions& options)
    : left_(std::move(left)),
      right_(std::move(right)),
      pairer_(left_->name(), right_->name(), options.pairing),
      software_trigger_(options.left.trigger == LiveTriggerMode::kSoftware) {
  const int timeout_ms =
      options.pair_timeout_ms > 0
          ? options.pair_timeout_ms
          : std::max(left_->settings().frame_timeout_ms, right_->settings().frame_timeout_ms) +
                static_cast<int>(kPairMargin.count());
  pair_timeout_ = std::chrono::milliseconds(timeout_ms);
}

StatusOr<std::unique_ptr<AravisStereoCamera>> AravisStereoCamera::open(
    const AravisStereoOptions& options) {
  if (Status st = options.validate(); !st) return st;
  AravisCameraOptions left_opt = options.left, right_opt = options.right;
  if (left_opt.trigger == LiveTriggerMode::kSoftware) {
    left_opt.trigger_on_next = false;
    right_opt.trigger_on_next = false;
  }
  auto left = AravisCamera::open(left_opt);
  if (!left) return prefixed("left", left.status());
  auto right = AravisCamera::open(right_opt);
  if (!right) return prefixed("right", right.status());
  return std::unique_ptr<AravisStereoCamera>(
      new AravisStereoCamera(std::move(*left), std::move(*right), options));
}

StatusOr<std::optional<StereoFramePair>> AravisStereoCamera::next() {
  const auto deadline = SteadyClock::now() + pair_timeout_;
  if (auto p = pairer_.pop()) return std::optional<StereoFramePair>(std::move(*p));
  if (software_trigger_ && left_->queued() == 0 && right_->queued() == 0) {
    // Back to back, so the two exposures start as close together as the control channel allows.
    if (Status st = left_->softwareTrigger(); !st) return prefixed("left", st);
    if (Status st = right_->softwareTrigger(); !st) return prefixed("right", st);
  }
  AravisCamera* cams[2] = {left_.get(), right_.get()};
  const char* sides[2] = {"left", "right"};
  while (SteadyClock::now() < deadline) {
    bool got_any = false;
    for (int k = 0; k < 2; ++k) {
      // Drain what is queued without waiting.
      while (cams[k]->queued() > 0) {
        auto f = cams[k]->waitFrame(std::chrono::milliseconds(0));
        if (!f) return prefixed(sides[k], f.status());
        if (!f->has_value()) break;
        pairer_.push(std::move((*f)->frame));
        got_any = true;
      }
    }
    if (auto p = pairer_.pop()) return std::optional<StereoFramePair>(std::move(*p));
    if (got_any) continue;
    // Nothing queued: wait a slice on the camera the pairer is waiting for (the one with fewer
    // pending frames), then look again. waitFrame also surfaces a loss notice.
    const int k = pairer_.pendingLeft() <= pairer_.pendingRight() ? 0 : 1;
    auto f = cams[k]->waitFrame(kPollSlice);
    if (!f) return prefixed(sides[k], f.status());
    if (f->has_value()) pairer_.push(std::move((*f)->frame));
    // The other camera's loss notice must not wait for this one to recover.
    auto g = cams[1 - k]->waitFrame(std::chrono::milliseconds(0));
    if (!g) return prefixed(sides[1 - k], g.status());
    if (g->has_value()) pairer_.push(std::move((*g)->frame));
    if (auto p = pairer_.pop()) return std::optional<StereoFramePair>(std::move(*p));
  }
  return Status{StatusCode::kUnavailable,
                "no stereo pair of '" + left_->name() + "' and '" + right_->name() + "' within " +
                    std::to_string(pair_timeout_.count()) + " ms (pending " +
                    std::to_string(pairer_.pendingLeft()) + " left, " +
                    std::to_string(pairer_.pendingRight()) + " right; unpaired so far " +
                    std::to_string(pairer_.unpairedLeft()) + " left, " +
                    std::to_string(pairer_.unpairedRight()) + " right; tolerance " +
                    std::to_string(pairer_.options().tolerance_ns) + " ns)",
                "pairing.tolerance_ns"};
}

}  // namespace adit::tracking
