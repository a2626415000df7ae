// Rendered laser-stripe frames for the line-extraction tests that compare two extraction paths
// on realistic images: the simulator's handheld scanner (default noise and light of the named
// scene) on its "sweep" motion, the left camera's stripe image at the given fractions of the
// motion; and a stereo pair of the same scanner over one ball of the ball bar (a curved
// surface with an exact answer).
#pragma once

#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/sources/sim/artefacts.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"

namespace adit::tracking::test {

// width_px x (width_px * 3 / 4) images; the scanner's calibration draw uses seed 3 and the
// rendering's noise render_seed, as the tests always did.
inline StatusOr<std::vector<cv::Mat>> renderSweepStripes(const std::string& scene_name,
                                                         int width_px,
                                                         const std::vector<double>& fractions,
                                                         std::uint64_t render_seed) {
  auto named = sim::makeNamedScene(scene_name, ADIT_SHARED_DATA_DIR);
  if (!named) return named.status();
  auto scene = sim::Scene::create(named->description);
  if (!scene) return scene.status();
  sim::HandheldScannerConfig hc;
  hc.width_px = width_px;
  hc.height_px = width_px * 3 / 4;
  auto scanner = sim::makeHandheldScanner(hc, 3);
  if (!scanner) return scanner.status();
  auto motion = sim::makeScannerMotion(**scene, "sweep", sim::ScannerMotionConfig{});
  if (!motion) return motion.status();
  sim::StripeRenderConfig sc;
  sc.scene_light_dn_at_1m = named->render.light_dn_at_1m;
  const sim::LineScannerRenderer renderer(*scene, sc);
  std::vector<cv::Mat> images;
  for (double f : fractions) {
    const auto step = static_cast<std::size_t>(f * double(motion->T_W_S.size()));
    sim::LaserProjector projector;
    projector.T_W_P = motion->T_W_S[step];
    projector.config = scanner->laser;
    auto img = renderer.render(scanner->rig.left, motion->T_W_S[step] * scanner->T_S_L, projector,
                               render_seed);
    if (!img) return img.status();
    images.push_back(img->image);
  }
  return images;
}

// The handheld scanner (640 x 480, 0.4 m working distance, seed 3) looking straight down at
// sphere 1 of the default ball bar (r = 20.03 mm) from 0.4 m above its centre, moved by
// (dx_m, dy_m) so the laser sheet (x_S = 0) cuts the ball dx_m off its centre; both cameras'
// 8-bit images with the given read noise (0: only the quantisation).
struct SphereStripePair {
  cv::Mat left, right;
  StereoRig rig;  // the true rig (pinhole)
  Eigen::Isometry3d T_W_L = Eigen::Isometry3d::Identity();
  Eigen::Vector3d centre_W = Eigen::Vector3d::Zero();
  double radius_m = 0;
};
inline StatusOr<SphereStripePair> renderSphereStripePair(double dx_m, double dy_m,
                                                         double read_noise_dn,
                                                         std::uint64_t render_seed) {
  auto scene = sim::Scene::create(sim::makeBallBarScene(sim::BallBarConfig{}));
  if (!scene) return scene.status();
  const sim::SphereTruth ball = (*scene)->description().truth.spheres[0];
  auto scanner = sim::makeHandheldScanner(sim::HandheldScannerConfig{}, 3);
  if (!scanner) return scanner.status();
  sim::StripeRenderConfig sc;
  sc.read_noise_dn = read_noise_dn;
  const sim::LineScannerRenderer renderer(*scene, sc);
  sim::LaserProjector projector;
  projector.T_W_P.linear() = Eigen::Vector3d(1, -1, -1).asDiagonal();  // looking down
  projector.T_W_P.translation() = ball.centre_W + Eigen::Vector3d(dx_m, dy_m, 0.4);
  projector.config = scanner->laser;
  SphereStripePair out;
  out.rig = scanner->rig;
  out.T_W_L = projector.T_W_P * scanner->T_S_L;
  out.centre_W = ball.centre_W;
  out.radius_m = ball.radius_m;
  auto l = renderer.render(out.rig.left, out.T_W_L, projector, render_seed);
  if (!l) return l.status();
  auto r = renderer.render(out.rig.right, out.T_W_L * out.rig.T_L_R, projector, render_seed + 1);
  if (!r) return r.status();
  out.left = l->image;
  out.right = r->image;
  return out;
}

}  // namespace adit::tracking::test
