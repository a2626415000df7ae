#include "adit/tracking/sources/survey.hpp"

#include <algorithm>
#include <opencv2/core.hpp>

namespace adit::tracking {

StatusOr<SurveyBody> surveyBodyFromManifest(const DatasetManifest& manifest,
                                            const std::vector<std::string>& sensors) {
  std::vector<const SensorDescription*> chosen;
  if (sensors.empty()) {
    for (const auto& s : manifest.sensors) {
      if (s.kind == SensorKind::kStereoDepth && !s.rig.empty()) chosen.push_back(&s);
    }
    if (chosen.empty()) {
      return Status(StatusCode::kNotFound, "the manifest has no stereo_depth sensor with a rig",
                    "sensors");
    }
  } else {
    for (std::size_t i = 0; i < sensors.size(); ++i) {
      const SensorDescription* s = manifest.findSensor(sensors[i]);
      const std::string field = "sensors[" + std::to_string(i) + "]";
      if (s == nullptr)
        return Status(StatusCode::kNotFound, "no sensor '" + sensors[i] + "'", field);
      if (s->rig.empty()) {
        return Status(StatusCode::kInvalidArgument, "sensor '" + sensors[i] + "' has no stereo rig",
                      field);
      }
      chosen.push_back(s);
    }
  }
  SurveyBody body;
  for (const SensorDescription* s : chosen) {
    auto rig = manifest.stereoRig(s->rig);
    if (!rig) return rig.status();
    body.sensors.push_back(s->name);
    // S is the body frame for every sensor of the body (the simulator's vehicle frame V).
    body.rigs.push_back({*rig, s->T_S_L});
  }
  return body;
}

std::vector<GroundTruthPose> surveyGroundTruth(const DatasetReader& reader,
                                               const SurveyBody& body) {
  if (body.sensors.empty()) return {};
  return reader.groundTruthPoses(body.sensors.front());
}

StatusOr<SurveyFrameSource> SurveyFrameSource::create(const DatasetReader* reader, SurveyBody body,
                                                      StereoPairingOptions pairing) {
  if (reader == nullptr) return Status(StatusCode::kInvalidArgument, "no dataset reader", "reader");
  if (body.rigs.empty())
    return Status(StatusCode::kInvalidArgument, "the body has no rig", "body.rigs");
  const DatasetManifest& m = reader->manifest();
  SurveyFrameSource source;
  source.reader_ = reader;
  // Per rig: the pairs of its two cameras, by the one pairing rule.
  std::vector<std::vector<std::pair<std::size_t, std::size_t>>> pairs;
  std::vector<std::vector<std::int64_t>> left_stamps;
  for (std::size_t r = 0; r < body.rigs.size(); ++r) {
    const StereoRig& rig = body.rigs[r].rig;
    const int li = m.cameraIndex(rig.left.name);
    const int ri = m.cameraIndex(rig.right.name);
    if (li < 0 || ri < 0) {
      return Status(StatusCode::kNotFound,
                    "rig '" + rig.name + "' names a camera not in the manifest",
                    "body.rigs[" + std::to_string(r) + "]");
    }
    source.camera_indices_.emplace_back(li, ri);
    std::vector<std::int64_t> ls, rs;
    for (const auto& f : reader->frames(static_cast<std::size_t>(li))) ls.push_back(f.stamp_ns);
    for (const auto& f : reader->frames(static_cast<std::size_t>(ri))) rs.push_back(f.stamp_ns);
    pairs.push_back(pairStereoStamps(ls, rs, pairing));
    std::vector<std::int64_t> stamps;
    for (const auto& p : pairs.back()) stamps.push_back(ls[p.first]);
    left_stamps.push_back(std::move(stamps));
  }
  // Sets: walk rig 0's pairs; every other rig contributes its pair within tolerance (stamps
  // increase, so one cursor per rig suffices).
  std::vector<std::size_t> cursor(body.rigs.size(), 0);
  for (std::size_t k = 0; k < pairs[0].size(); ++k) {
    const std::int64_t stamp = left_stamps[0][k];
    Set set{stamp, {pairs[0][k]}};
    bool complete = true;
    for (std::size_t r = 1; r < body.rigs.size(); ++r) {
      auto& c = cursor[r];
      while (c < left_stamps[r].size() && left_stamps[r][c] < stamp - pairing.tolerance_ns) ++c;
      if (c < left_stamps[r].size() && left_stamps[r][c] <= stamp + pairing.tolerance_ns) {
        set.frames.push_back(pairs[r][c]);
        ++c;
      } else {
        complete = false;
        break;
      }
    }
    if (complete) {
      source.sets_.push_back(std::move(set));
    } else {
      ++source.skipped_;
    }
  }
  source.body_ = std::move(body);
  return source;
}

namespace {
cv::Mat to8Bit(const cv::Mat& image, int bit_depth) {
  if (image.type() == CV_8UC1) return image;
  cv::Mat out;
  image.convertTo(out, CV_8UC1, 1.0 / static_cast<double>(1 << std::max(0, bit_depth - 8)));
  return out;
}
}  // namespace

StatusOr<std::optional<StereoFrameSet>> SurveyFrameSource::next() {
  if (next_ >= sets_.size()) return std::optional<StereoFrameSet>{};
  const Set& set = sets_[next_];
  const DatasetManifest& m = reader_->manifest();
  StereoFrameSet out;
  out.stamp_ns = set.stamp_ns;
  for (std::size_t r = 0; r < set.frames.size(); ++r) {
    const auto [li, ri] = camera_indices_[r];
    auto left = reader_->readFrame(static_cast<std::size_t>(li), set.frames[r].first);
    if (!left) return left.status();
    auto right = reader_->readFrame(static_cast<std::size_t>(ri), set.frames[r].second);
    if (!right) return right.status();
    out.left.push_back(to8Bit(left->image, m.cameras[static_cast<std::size_t>(li)].bit_depth));
    out.right.push_back(to8Bit(right->image, m.cameras[static_cast<std::size_t>(ri)].bit_depth));
  }
  ++next_;
  return std::optional<StereoFrameSet>(std::move(out));
}

}  // namespace adit::tracking
