// A curved laser stripe as a camera sees it, for the stripe triangulation tests: the points
// x = 0.1 + 0.3 (z - 0.4), z = 0.4 + 0.01 sin(40 y) (a bumpy surface, left camera frame) for
// y in [-y_half_m, y_half_m], one centre per raw row where the projected curve crosses it.
#pragma once

#include <Eigen/Geometry>
#include <cmath>
#include <vector>

#include "adit/tracking/camera.hpp"
#include "adit/tracking/laser_line.hpp"

namespace adit::tracking::test {

// `samples` + 1 points along the curve; sigma_px(row) gives each centre's sigma.
template <class Sigma>
LineExtractionResult curvedStripeCentres(const CameraModel& cam, const Eigen::Isometry3d& T_C_L,
                                         double y_half_m, int samples, Sigma sigma_px) {
  std::vector<Eigen::Vector2d> px;
  for (int i = 0; i <= samples; ++i) {
    const double y = -y_half_m + 2 * y_half_m * i / static_cast<double>(samples);
    const double z = 0.4 + 0.01 * std::sin(40 * y);
    px.push_back(cam.project(T_C_L * Eigen::Vector3d(0.1 + 0.3 * (z - 0.4), y, z)));
  }
  LineExtractionResult out;
  for (std::size_t i = 1; i < px.size(); ++i) {
    const double r = std::ceil(px[i - 1].y());
    if (r > px[i].y() || r < 0 || r >= cam.height_px) continue;
    const double t = (r - px[i - 1].y()) / (px[i].y() - px[i - 1].y());
    LinePoint p;
    p.row = static_cast<int>(r);
    p.col_px = px[i - 1].x() + t * (px[i].x() - px[i - 1].x());
    p.sigma_px = sigma_px(r);
    out.points.push_back(p);
  }
  return out;
}

}  // namespace adit::tracking::test
