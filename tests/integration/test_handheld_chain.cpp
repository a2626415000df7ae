// Issue 4: a short simulated handheld sweep (the simulator's rig "handheld": a line scanner with
// 12 LEDs and two stereo trackers, 000_ffe26f2a8e264b69.txt Sect. 3) through the LED chain from
// the raw tracker frames: blobs -> tracks -> trajectory-descriptor matching -> triangulated LEDs
// (led_tracking.hpp) -> scanner identification, pose and chain (tracker_chain.hpp). Only the
// dataset's calibrated (perturbed) rigs and marker bodies go in; the ground-truth poses score the
// result.
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <filesystem>
#include <numbers>
#include <random>

#include "adit/mapping/compare.hpp"
#include "adit/tracking/led_tracking.hpp"
#include "adit/tracking/line_scanner.hpp"
#include "adit/tracking/map_evaluation.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "adit/tracking/tracker_chain.hpp"

namespace adit::tracking {
namespace {

namespace fs = std::filesystem;

class HandheldChain : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    std::random_device rd;
    dir_ = new fs::path(fs::temp_directory_path() /
                        ("adit-handheld-chain-" + std::to_string(rd()) + std::to_string(rd())));
    sim::SimulationConfig c;
    c.scene = "bunny";
    c.rig = "handheld";
    c.motion = "sweep";
    c.out_dir = *dir_;
    c.data_dir = ADIT_SHARED_DATA_DIR;
    c.seed = 3;
    c.max_frames = 36;  // 2.4 s of the sweep at 15 Hz
    // Trackers at half the paper's 5-megapixel resolution (000, Sect. 3) so the test renders in
    // seconds, and the scanner's LEDs spread a little wider than the simulator's default box so
    // they stay apart in those images at the sweep's 2.5 m (with the default box and 1296 px
    // some LEDs merge into one blob, seen from the tracker's shallow angle).
    c.handheld.tracker.width_px = 1296;
    c.handheld.tracker.height_px = 972;
    c.handheld.scanner.leds.half_extent_m = Eigen::Vector3d(0.2, 0.12, 0.06);
    c.handheld.scanner.leds.min_distance_m = 0.07;
    status_ = new Status(sim::runSimulation(c));
  }
  static void TearDownTestSuite() {
    std::error_code ec;
    fs::remove_all(*dir_, ec);
    delete dir_;
    delete status_;
  }
  static fs::path* dir_;
  static Status* status_;
};
fs::path* HandheldChain::dir_ = nullptr;
Status* HandheldChain::status_ = nullptr;

TEST_F(HandheldChain, ScannerPosesFromRawTrackerFramesMatchTheTruth) {
  ASSERT_TRUE(status_->isOk()) << status_->toString();
  auto reader = DatasetReader::open(*dir_);
  ASSERT_TRUE(reader.isOk()) << reader.status().toString();
  const DatasetManifest& m = reader->manifest();
  const MarkerBody* scanner = m.findMarkerBody("scanner_leds");
  const MarkerBody* t2 = m.findMarkerBody("tracker2_leds");
  ASSERT_TRUE(scanner && t2);
  std::vector<LedStereoTracker> trackers;
  for (const char* rig_name : {"tracker1_stereo", "tracker2_stereo"}) {
    auto rig = m.stereoRig(rig_name);
    ASSERT_TRUE(rig.isOk());
    auto t = LedStereoTracker::create(*rig, *m.findRig(rig_name)->rectification);
    ASSERT_TRUE(t.isOk()) << t.status().toString();
    trackers.push_back(std::move(*t));
  }
  auto chain = TrackerChain::create(scanner->markers_B, {t2->markers_B});
  ASSERT_TRUE(chain.isOk()) << chain.status().toString();
  const std::vector<GroundTruthPose> gt_S = reader->groundTruthPoses("scanner");
  const std::vector<GroundTruthPose> gt_T1 = reader->groundTruthPoses("tracker1");
  const std::size_t steps = reader->frames("tracker1_left")->size();
  ASSERT_EQ(steps, 36u);
  ASSERT_EQ(gt_S.size(), steps);

  // The scanner's laser lines, posed by the chain (Eq. 8-9) and scored against the bunny mesh.
  auto scanner_rig = m.stereoRig("scanner_stereo");
  ASSERT_TRUE(scanner_rig.isOk());
  auto line_scanner = LineScanner::create(*scanner_rig, m.findSensor("scanner")->T_S_L);
  ASSERT_TRUE(line_scanner.isOk()) << line_scanner.status().toString();
  std::vector<Eigen::Vector3f> line_points_W;

  std::vector<double> pos_err, rot_err;
  std::size_t valid = 0, leds_t1 = 0, first_valid = 0;
  for (std::size_t k = 0; k < steps; ++k) {
    std::vector<LedFrame> frames;
    for (int t = 0; t < 2; ++t) {
      const std::string name = "tracker" + std::to_string(t + 1);
      auto l = reader->readFrame(name + "_left", k);
      auto r = reader->readFrame(name + "_right", k);
      ASSERT_TRUE(l.isOk() && r.isOk());
      auto f = trackers[static_cast<std::size_t>(t)].process(l->stamp_ns, l->image, r->image);
      ASSERT_TRUE(f.isOk()) << f.status().toString();
      frames.push_back(std::move(*f));
    }
    leds_t1 += frames[0].leds.size();
    auto p = chain->update(gt_S[k].stamp_ns, {&frames[0], &frames[1]});
    ASSERT_TRUE(p.isOk()) << p.status().toString();
    if (!p->valid) continue;
    if (valid == 0) first_valid = k;
    ++valid;
    EXPECT_EQ(p->working_tracker, 0u);  // the sweep stays in front of tracker 1
    const Eigen::Isometry3d T_T1_S = gt_T1[k].T_W_S.inverse() * gt_S[k].T_W_S;
    pos_err.push_back((p->T_T1_S.T.translation() - T_T1_S.translation()).norm());
    rot_err.push_back(
        Eigen::AngleAxisd(p->T_T1_S.T.linear() * T_T1_S.linear().transpose()).angle());
    auto sl = reader->readFrame("scanner_left", k);
    auto sr = reader->readFrame("scanner_right", k);
    ASSERT_TRUE(sl.isOk() && sr.isOk());
    auto line = line_scanner->process(sl->stamp_ns, sl->image, sr->image, p->T_T1_S,
                                      static_cast<mapping::ViewId>(k + 1));
    ASSERT_TRUE(line.isOk()) << line.status().toString();
    // Into W through tracker 1's true pose (the world frame is the simulator's; scoring only).
    for (const Eigen::Vector3f& q : line->points_S)
      line_points_W.push_back((gt_T1[k].T_W_S * line->T_W_S * q.cast<double>()).cast<float>());
    // The reported covariance is positive definite and of the right size.
    const Eigen::Matrix3d C = p->T_T1_S.cov.topLeftCorner<3, 3>();
    EXPECT_GT(C.determinant(), 0.0);
    EXPECT_LT(std::sqrt(C.trace()), 0.02);
  }
  // Tracker 1 sees the scanner's LEDs and tracker 2's (some of them on one row, which only the
  // trajectories tell apart; tracker 2's stand still and some never are).
  EXPECT_GT(leds_t1, steps * 10);
  // A pose at every step once the scanner's LEDs have been told apart (the sweep starts from
  // rest, so the first trajectories are alike for a few frames).
  EXPECT_LE(first_valid, 12u);
  EXPECT_EQ(valid, steps - first_valid);
  ASSERT_FALSE(pos_err.empty());
  std::sort(pos_err.begin(), pos_err.end());
  std::sort(rot_err.begin(), rot_err.end());
  const double median = pos_err[pos_err.size() / 2];
  std::printf(
      "handheld chain: %zu/%zu poses, position error median %.2f mm max %.2f mm, rotation "
      "median %.3f deg max %.3f deg, E_t mean %.3f mm\n",
      valid, steps, 1e3 * median, 1e3 * pos_err.back(),
      rot_err[rot_err.size() / 2] * 180 / std::numbers::pi, rot_err.back() * 180 / std::numbers::pi,
      1e3 * chain->trackingError().mean_m);
  // 2.5 m from a 0.5 m-baseline tracker with the simulator's calibration errors.
  EXPECT_LT(median, 3e-3);
  EXPECT_LT(pos_err.back(), 10e-3);
  EXPECT_LT(rot_err.back(), 0.5 * std::numbers::pi / 180);
  // Posed line points against the truth: on the bunny (its mesh) or on the floor (the analytic
  // plane z = -1 mm the bunny stands on). This sweep's first 2.4 s light mostly the floor.
  auto scene = sim::makeNamedScene("bunny", ADIT_SHARED_DATA_DIR);
  ASSERT_TRUE(scene.isOk());
  auto index = mapping::SurfaceDistanceIndex::build(sceneMesh(scene->description));
  ASSERT_TRUE(index.isOk()) << index.status().toString();
  mapping::DistanceOptions dopt;
  dopt.max_distance_m = 5e-3;
  dopt.keep_per_point = true;
  auto dist = mapping::pointsToSurfaceDistance(*index, line_points_W, dopt);
  ASSERT_TRUE(dist.isOk());
  double sum_abs = 0;
  std::size_t scored = 0;
  for (std::size_t i = 0; i < line_points_W.size(); ++i) {
    double d = dist->signed_distances_m[i];
    if (std::isnan(d)) d = line_points_W[i].z() + 1e-3;  // the floor
    if (std::abs(d) > 5e-3) continue;                    // neither (a stray point)
    sum_abs += std::abs(d);
    ++scored;
  }
  ASSERT_GT(scored, 0u);
  const double mean_abs = sum_abs / static_cast<double>(scored);
  std::printf("posed line points: %zu of %zu scored (%zu on the bunny), mean |d| %.3f mm\n", scored,
              line_points_W.size(), dist->stats.matched_count, 1e3 * mean_abs);
  EXPECT_GT(scored, line_points_W.size() * 9 / 10);
  EXPECT_LT(mean_abs, 1.5e-3);
  // The tracking error E_t (000 Sect. 3.2) is computed and small over a sweep that hardly moves
  // away from the tracker.
  EXPECT_TRUE(chain->trackingError().has_reference);
  EXPECT_GT(chain->trackingError().samples, steps / 2);
  EXPECT_LT(chain->trackingError().mean_m, 1e-3);
}

}  // namespace
}  // namespace adit::tracking
