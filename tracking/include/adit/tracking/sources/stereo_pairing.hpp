// Pairing the frames of a stereo rig's two cameras by hardware timestamp. One rule for every
// source (dataset replay, live Aravis cameras, the simulator):
//
//   A left and a right frame pair when |stamp_L - stamp_R| <= tolerance_ns. Each frame pairs at
//   most once; a new frame pairs with the *earliest* waiting frame of the other camera within
//   tolerance. A waiting frame is given up (counted as unpaired) once the other camera has
//   delivered a frame stamped more than tolerance_ns after it -- since each camera's stamps
//   increase, nothing can pair with it any more -- or when more than max_pending frames wait.
//
// With hardware-triggered cameras the two stamps of one trigger differ by microseconds and the
// frame period is milliseconds; choose tolerance_ns well below half the frame period so at most
// one candidate is ever in range and the rule is the obvious one-to-one match.
// Input per camera must be in increasing stamp order; the two cameras may interleave in any
// order (live cameras deliver on their own threads).
#pragma once

#include <cstddef>
#include <cstdint>
#include <deque>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/sources/frame.hpp"

namespace adit::tracking {

struct StereoPairingOptions {
  std::int64_t tolerance_ns = 1'000'000;  // 1 ms
  std::size_t max_pending = 64;           // per camera; older waiting frames are given up
};

struct StereoFramePair {
  Frame left;
  Frame right;
  // The pair's stamp: the left frame's (the rig frame is the left camera's).
  std::int64_t stampNs() const { return left.stamp_ns; }
};

// Streaming pairer. Not thread-safe: guard it with a mutex when cameras push from their threads.
class StereoPairer {
 public:
  StereoPairer(std::string left_camera, std::string right_camera,
               StereoPairingOptions options = {});

  // Offers a frame. Frames of other cameras are ignored (returns false); so are frames whose
  // stamp does not increase for their camera (kept count in outOfOrder()). Returns true when the
  // frame was taken.
  bool push(Frame frame);
  // The next completed pair, oldest first.
  std::optional<StereoFramePair> pop();

  std::size_t pairedCount() const { return paired_; }
  std::size_t unpairedLeft() const { return unpaired_left_; }
  std::size_t unpairedRight() const { return unpaired_right_; }
  std::size_t outOfOrder() const { return out_of_order_; }
  std::size_t pendingLeft() const { return left_.size(); }
  std::size_t pendingRight() const { return right_.size(); }

  const std::string& leftCamera() const { return left_camera_; }
  const std::string& rightCamera() const { return right_camera_; }
  const StereoPairingOptions& options() const { return options_; }

 private:
  void prune();
  std::string left_camera_, right_camera_;
  StereoPairingOptions options_;
  std::deque<Frame> left_, right_;
  std::deque<StereoFramePair> ready_;
  std::optional<std::int64_t> last_left_ns_, last_right_ns_;
  std::size_t paired_ = 0, unpaired_left_ = 0, unpaired_right_ = 0, out_of_order_ = 0;
};

// The same rule on two sorted stamp lists (offline, e.g. over a dataset's indexes): the
// (left index, right index) pairs in stamp order. Frames are fed in merged stamp order, left
// first on ties.
std::vector<std::pair<std::size_t, std::size_t>> pairStereoStamps(
    const std::vector<std::int64_t>& left_stamps_ns,
    const std::vector<std::int64_t>& right_stamps_ns, const StereoPairingOptions& options = {});

// Pairs over any FrameSource (frames of other cameras are skipped).
class StereoPairSource {
 public:
  StereoPairSource(std::unique_ptr<FrameSource> source, std::string left_camera,
                   std::string right_camera, StereoPairingOptions options = {});
  // The next pair; std::nullopt at the end of the underlying stream. Errors of the source are
  // passed through.
  StatusOr<std::optional<StereoFramePair>> next();
  const StereoPairer& pairer() const { return pairer_; }

 private:
  std::unique_ptr<FrameSource> source_;
  StereoPairer pairer_;
};

}  // namespace adit::tracking
