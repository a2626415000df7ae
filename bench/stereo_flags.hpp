// Command-line names of the stereo matcher's variants, shared by the benches that A/B them.
#pragma once

#include <optional>
#include <string_view>

#include "adit/tracking/stereo_depth.hpp"

namespace adit::bench {

// "5path" | "3way" | "8path" | "hh4" (cv::StereoSGBM's modes); nothing for any other name.
inline std::optional<tracking::SgbmMode> sgbmModeFromName(std::string_view name) {
  using tracking::SgbmMode;
  if (name == "5path") return SgbmMode::kFivePath;
  if (name == "3way") return SgbmMode::kThreeWay;
  if (name == "8path") return SgbmMode::kEightPath;
  if (name == "hh4") return SgbmMode::kHH4;
  return std::nullopt;
}

}  // namespace adit::bench
