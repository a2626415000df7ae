// A survey dataset as the visual odometry consumes it: the stereo-depth rigs of one body (the
// vehicle of 002_520b8a1c6b683a35.txt, two rigs in the simulator) and their frames grouped into
// frame sets, one raw pair per rig per trigger.
//
// Rule for grouping: each rig's pairs come from pairStereoStamps (stereo_pairing.hpp); the rigs'
// pairs form one set when their stamps agree within the pairing tolerance. A trigger that some
// rig missed is skipped (counted in skipped()), since the body is tracked as one rigid whole.
// Thread safety: a SurveyFrameSource is used by one thread.
#pragma once

#include <filesystem>
#include <optional>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/stereo_pairing.hpp"
#include "adit/tracking/visual_odometry.hpp"

namespace adit::tracking {

struct SurveyBody {
  // The stereo_depth sensors of the body, in manifest order; rigs[i] belongs to sensors[i].
  std::vector<std::string> sensors;
  std::vector<BodyRig> rigs;  // manifest ("calibrated") values; T_B_L = the sensor's T_S_L
};

// The body made of the manifest's stereo_depth sensors (all of them when `sensors` is empty,
// else those named, in that order). Their frame S must be one body frame: every named sensor
// is taken as rigidly mounted on B with S = B. kNotFound naming "sensors" when there is none,
// or the missing name; the errors of DatasetManifest::stereoRig.
StatusOr<SurveyBody> surveyBodyFromManifest(const DatasetManifest& manifest,
                                            const std::vector<std::string>& sensors = {});

// The true body pose at each frame-set stamp, for scoring: poses.csv rows of the first sensor
// of the body (body = sensor name). Empty when the dataset has none.
std::vector<GroundTruthPose> surveyGroundTruth(const DatasetReader& reader, const SurveyBody& body);

class SurveyFrameSource {
 public:
  // `reader` must outlive the source. Errors of surveyBodyFromManifest.
  static StatusOr<SurveyFrameSource> create(const DatasetReader* reader, SurveyBody body,
                                            StereoPairingOptions pairing = {});

  // The next frame set in stamp order; std::nullopt after the last. 16-bit frames are scaled
  // to 8 bits (>> (bit_depth - 8)). Errors of DatasetReader::readFrame (kDataLoss naming the
  // file).
  StatusOr<std::optional<StereoFrameSet>> next();

  const SurveyBody& body() const { return body_; }
  std::size_t size() const { return sets_.size(); }  // frame sets in the dataset
  std::size_t position() const { return next_; }
  std::size_t skipped() const { return skipped_; }  // triggers missing some rig's pair

 private:
  SurveyFrameSource() = default;
  const DatasetReader* reader_ = nullptr;
  SurveyBody body_;
  // Per set: the stamp and, per rig, the (left, right) frame index in the camera indexes.
  struct Set {
    std::int64_t stamp_ns = 0;
    std::vector<std::pair<std::size_t, std::size_t>> frames;
  };
  std::vector<Set> sets_;
  std::vector<std::pair<int, int>> camera_indices_;  // per rig: manifest camera indices
  std::size_t next_ = 0, skipped_ = 0;
};

}  // namespace adit::tracking
