// Rendered laser-stripe frames for the line-extraction tests that compare two extraction paths
// on realistic images: the simulator's handheld scanner (default noise and light of the named
// scene) on its "sweep" motion, the left camera's stripe image at the given fractions of the
// motion.
#pragma once

#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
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

}  // namespace adit::tracking::test
