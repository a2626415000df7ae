// Two live Aravis cameras as a stereo pair: frames paired by their (trigger) timestamps with the
// rule of stereo_pairing.hpp (|stamp_L - stamp_R| <= tolerance_ns; a frame that can no longer
// pair is given up and counted).
//
// Tolerance: hardware-triggered cameras stamp one trigger microseconds apart, so the default
// 1 ms is generous; free-running or software-triggered cameras are only as close as their
// phases (software triggers go out one after the other over the control channel, each taking a
// GVCP round trip), so such pairs need a tolerance up to half the frame period.
// Thread safety: one consumer calls next(); the cameras' own accessors are thread-safe.
#pragma once

#include <chrono>
#include <memory>
#include <optional>

#include "adit/mapping/status.hpp"
#include "adit/tracking/sources/live/aravis_camera.hpp"
#include "adit/tracking/sources/stereo_pairing.hpp"

namespace adit::tracking {

struct AravisStereoOptions {
  AravisCameraOptions left;
  AravisCameraOptions right;
  StereoPairingOptions pairing;
  // next() gives up after this long without a pair (kUnavailable). 0 = the larger of the two
  // cameras' frame timeouts plus 300 ms.
  int pair_timeout_ms = 0;

  // Both cameras' options, distinct camera names, equal trigger modes, a positive tolerance.
  Status validate() const;
};

class AravisStereoCamera {
 public:
  // Opens both cameras (left first). With software triggers the cameras' trigger_on_next is
  // turned off and next() triggers both cameras back to back instead.
  static StatusOr<std::unique_ptr<AravisStereoCamera>> open(const AravisStereoOptions& options);

  // The next pair (never std::nullopt: a live stream has no end). Errors: a camera's
  // kUnavailable (lost, reconnecting), or kUnavailable when no pair formed within the pair
  // timeout (the message gives the pending and unpaired counts).
  StatusOr<std::optional<StereoFramePair>> next();

  AravisCamera& left() { return *left_; }
  AravisCamera& right() { return *right_; }
  const StereoPairer& pairer() const { return pairer_; }

 private:
  AravisStereoCamera(std::unique_ptr<AravisCamera> left, std::unique_ptr<AravisCamera> right,
                     const AravisStereoOptions& options);
  std::unique_ptr<AravisCamera> left_, right_;
  StereoPairer pairer_;
  std::chrono::milliseconds pair_timeout_;
  bool software_trigger_ = false;
};

}  // namespace adit::tracking
