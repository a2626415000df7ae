#include "support/handheld_chain.hpp"

#include <string>
#include <utility>

#include "adit/tracking/led_tracking.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/tracker_chain.hpp"

namespace adit::test {

using namespace adit::tracking;

sim::SimulationConfig handheldChainSimConfig(const std::string& scene,
                                             const std::filesystem::path& out_dir,
                                             const std::filesystem::path& data_dir) {
  sim::SimulationConfig c;
  c.scene = scene;
  c.rig = "handheld";
  c.motion = "sweep";
  c.out_dir = out_dir;
  c.data_dir = data_dir;
  c.handheld.tracker.width_px = 1296;
  c.handheld.tracker.height_px = 972;
  c.handheld.scanner.leds.half_extent_m = Eigen::Vector3d(0.2, 0.12, 0.06);
  c.handheld.scanner.leds.min_distance_m = 0.07;
  return c;
}

StatusOr<HandheldChainResult> runHandheldChain(const std::filesystem::path& dataset_dir,
                                               const LineScannerOptions& options,
                                               bool true_scanner_calibration,
                                               const StereoRig* tracker1_rig) {
  auto reader = DatasetReader::open(dataset_dir);
  if (!reader) return reader.status();
  const DatasetManifest& m = reader->manifest();
  const MarkerBody* scanner_leds = m.findMarkerBody("scanner_leds");
  const MarkerBody* t2_leds = m.findMarkerBody("tracker2_leds");
  if (!scanner_leds) return Status(StatusCode::kNotFound, "no marker body", "scanner_leds");
  if (!t2_leds) return Status(StatusCode::kNotFound, "no marker body", "tracker2_leds");
  std::vector<LedStereoTracker> trackers;
  for (const char* rig_name : {"tracker1_stereo", "tracker2_stereo"}) {
    auto rig = m.stereoRig(rig_name);
    if (!rig) return rig.status();
    const auto* desc = m.findRig(rig_name);
    if (!desc || !desc->rectification) {
      return Status(StatusCode::kNotFound, "no rectification", rig_name);
    }
    const bool corrected = tracker1_rig && std::string(rig_name) == "tracker1_stereo";
    auto t = corrected ? LedStereoTracker::create(*tracker1_rig)
                       : LedStereoTracker::create(*rig, *desc->rectification);
    if (!t) return t.status();
    trackers.push_back(std::move(*t));
  }
  auto chain = TrackerChain::create(scanner_leds->markers_B, {t2_leds->markers_B});
  if (!chain) return chain.status();
  DatasetManifest truth = m;
  if (true_scanner_calibration) {
    truth.cameras = m.ground_truth.true_cameras;
    truth.rigs = m.ground_truth.true_rigs;
  }
  auto scanner_rig = (true_scanner_calibration ? truth : m).stereoRig("scanner_stereo");
  if (!scanner_rig) return scanner_rig.status();
  const SensorDescription* scanner = m.findSensor("scanner");
  if (!scanner) return Status(StatusCode::kNotFound, "no sensor", "scanner");
  auto line_scanner = LineScanner::create(*scanner_rig, scanner->T_S_L, options);
  if (!line_scanner) return line_scanner.status();

  const std::vector<GroundTruthPose> gt_S = reader->groundTruthPoses("scanner");
  const std::vector<GroundTruthPose> gt_T1 = reader->groundTruthPoses("tracker1");
  const std::vector<FrameRecord>* index = reader->frames("tracker1_left");
  if (!index) return Status(StatusCode::kNotFound, "no camera", "tracker1_left");
  HandheldChainResult out;
  out.steps = index->size();
  if (gt_S.size() != out.steps || gt_T1.size() != out.steps) {
    return Status(StatusCode::kDataLoss, "ground truth and frames differ in length", "poses");
  }
  for (std::size_t k = 0; k < out.steps; ++k) {
    std::vector<LedFrame> frames;
    for (std::size_t t = 0; t < 2; ++t) {
      const std::string name = "tracker" + std::to_string(t + 1);
      auto l = reader->readFrame(name + "_left", k);
      if (!l) return l.status();
      auto r = reader->readFrame(name + "_right", k);
      if (!r) return r.status();
      auto f = trackers[t].process(l->stamp_ns, l->image, r->image);
      if (!f) return f.status();
      frames.push_back(std::move(*f));
    }
    auto p = chain->update(gt_S[k].stamp_ns, {&frames[0], &frames[1]});
    if (!p) return p.status();
    out.leds_t1.push_back(frames[0].leds.size());
    out.ambiguous_t1.push_back(frames[0].ambiguous);
    out.scanner_leds_identified.push_back(p->valid ? p->leds_used : 0);
    if (!p->valid) continue;
    if (out.valid == 0) out.first_valid = k;
    ++out.valid;
    auto sl = reader->readFrame("scanner_left", k);
    if (!sl) return sl.status();
    auto sr = reader->readFrame("scanner_right", k);
    if (!sr) return sr.status();
    auto line = line_scanner->process(sl->stamp_ns, sl->image, sr->image, p->T_T1_S,
                                      static_cast<mapping::ViewId>(k + 1));
    if (!line) return line.status();
    out.line_points += line->points_S.size();
    out.lines.push_back(std::move(*line));
    out.true_T_W_S.push_back(gt_S[k].T_W_S);
    out.true_T_W_T1 = gt_T1[k].T_W_S;
    const Eigen::Isometry3d T_T1_S = gt_T1[k].T_W_S.inverse() * gt_S[k].T_W_S;
    out.position_error_m.push_back((p->T_T1_S.T.translation() - T_T1_S.translation()).norm());
    out.rotation_error_rad.push_back(
        Eigen::AngleAxisd(p->T_T1_S.T.linear() * T_T1_S.linear().transpose()).angle());
  }
  return out;
}

StatusOr<Tracker1Calibration> calibrateTracker1(const std::filesystem::path& dir,
                                                const TrackerCalibrationOptions& options) {
  auto reader = DatasetReader::open(dir);
  if (!reader) return reader.status();
  const DatasetManifest& m = reader->manifest();
  const MarkerBody* body = m.findMarkerBody("scanner_leds");
  if (!body) return Status(StatusCode::kNotFound, "no marker body", "scanner_leds");
  auto rig = m.stereoRig("tracker1_stereo");
  if (!rig) return rig.status();
  const auto* desc = m.findRig("tracker1_stereo");
  if (!desc || !desc->rectification) {
    return Status(StatusCode::kNotFound, "no rectification", "tracker1_stereo");
  }
  auto tracker = LedStereoTracker::create(*rig, *desc->rectification);
  if (!tracker) return tracker.status();
  DatasetManifest truth = m;
  truth.cameras = m.ground_truth.true_cameras;
  truth.rigs = m.ground_truth.true_rigs;
  auto true_rig = truth.stereoRig("tracker1_stereo");
  if (!true_rig) return true_rig.status();
  const std::vector<FrameRecord>* index = reader->frames("tracker1_left");
  if (!index) return Status(StatusCode::kNotFound, "no camera", "tracker1_left");
  Tracker1Calibration out;
  out.manifest_rig = *rig;
  out.true_rig = *true_rig;
  out.steps = index->size();
  std::vector<BodyCalibrationFrame> frames;
  for (std::size_t k = 0; k < out.steps; ++k) {
    auto l = reader->readFrame("tracker1_left", k);
    if (!l) return l.status();
    auto r = reader->readFrame("tracker1_right", k);
    if (!r) return r.status();
    auto f = tracker->process(l->stamp_ns, l->image, r->image);
    if (!f) return f.status();
    auto cf = bodyCalibrationFrame(*tracker, *f, body->markers_B);
    out.leds.push_back(f->leds.size());
    out.body_leds.push_back(cf ? cf->leds.size() : 0);
    if (!cf) {
      if (cf.status().code() == StatusCode::kNotFound) continue;  // body not identified here
      return cf.status();
    }
    frames.push_back(std::move(*cf));
  }
  out.body_frames = frames.size();
  auto result = calibrateTrackerWithBody(*rig, body->markers_B, frames, options);
  if (!result) return result.status();
  out.result = std::move(*result);
  return out;
}

Status fuseHandheldLines(mapping::TsdfVolume& volume, const HandheldChainResult& result,
                         const mapping::PointIntegrationOptions& options) {
  for (const LineMeasurement& chain_line : result.lines) {
    if (chain_line.points_S.empty()) continue;
    LineMeasurement line = chain_line;
    line.T_W_S = result.true_T_W_T1 * chain_line.T_W_S;
    auto changed = integrateLine(volume, line, options);
    if (!changed) return changed.status();
  }
  return Status::ok();
}

mapping::PointIntegrationOptions handheldIntegrationOptions() {
  mapping::PointIntegrationOptions o;
  o.weights.sigma_ref_m = 1e-4;
  o.lateral_kernel_voxels = 0.87;
  return o;
}

}  // namespace adit::test
