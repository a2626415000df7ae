// Built-in simulator scenes with exact ground truth (SceneDescription::truth): an analytic
// plane, an analytic sphere, the ball bar of 004_eb51918cca1b8cdd.txt (Sect. 5.2), the bent
// steel plate of 000_ffe26f2a8e264b69.txt (Sect. 3.1), a chessboard target for calibration and a
// procedural mine tunnel for scale tests (002_520b8a1c6b683a35.txt: a tunnel with an
// intersection and a muck bay). World frame: metres, z up.
#pragma once

#include <cstdint>

#include "adit/tracking/sources/sim/scene.hpp"

namespace adit::tracking::sim {

// A textured (noise) rectangle, 2 half_extent_m wide, through `point_W` with normal `normal_W`.
SceneDescription makePlaneScene(const Eigen::Vector3d& point_W, const Eigen::Vector3d& normal_W,
                                double half_extent_m = 50.0);

// One textured sphere.
SceneDescription makeSphereScene(const Eigen::Vector3d& centre_W, double radius_m);

struct BallBarConfig {
  // 004_eb51918cca1b8cdd.txt, Sect. 5.2: radii 20.030 mm and 20.057 mm, centres 198.513 mm
  // apart, on a 400 mm x 500 mm white matt glass plate with 69 randomly placed markers.
  double radius1_m = 0.020030;
  double radius2_m = 0.020057;
  double centre_distance_m = 0.198513;
  double plate_x_m = 0.500, plate_y_m = 0.400;
  int marker_count = 69;
  double marker_radius_m = 0.003;
  double marker_min_spacing_m = 0.02;  // markers keep this far apart and off the spheres' feet
  std::uint32_t seed = 4;              // marker placement
  // The bar's placement on the plate (004 Sect. 5.2 measures it at ten positions and
  // orientations): the midpoint between the spheres' feet, and the bar's angle from +x about z.
  double bar_x_m = 0, bar_y_m = 0, bar_yaw_rad = 0;
};
// Plate in z = 0 centred on the origin, spheres resting on it (centres at z = radius) along x,
// symmetric about the origin, then turned by bar_yaw_rad about z and moved to (bar_x_m,
// bar_y_m); markers are dark discs 0.1 mm above the plate, off the spheres' feet.
SceneDescription makeBallBarScene(const BallBarConfig& config = {});

struct BentPlateConfig {
  // 000_ffe26f2a8e264b69.txt, Sect. 3.1: the reconstruction range of the bending plates was about
  // 6.5 m x 1.6 m. Modelled as one cylindrical bend: 6.5 m of arc, 1.6 m along the axis.
  double arc_length_m = 6.5;
  double width_m = 1.6;
  double bend_radius_m = 8.0;
};
// The plate lies on the floor (z = 0 at its lowest line, x along the arc), edges rising; the
// floor is a textured plane 5 mm below.
SceneDescription makeBentPlateScene(const BentPlateConfig& config = {});

struct ChessboardConfig {
  int inner_corners_x = 9, inner_corners_y = 6;  // OpenCV's pattern size
  double square_m = 0.03;
  double border_m = 0.03;  // white margin around the squares
};
// The board in the z = 0 plane of W centred on the origin, squares along +x and +y; inner
// corner (i, j) at ((i - (nx - 1) / 2) * square, (j - (ny - 1) / 2) * square, 0).
SceneDescription makeChessboardScene(const ChessboardConfig& config = {});

struct TunnelConfig {
  double width_m = 5.0;        // wall to wall
  double wall_height_m = 3.0;  // floor to where the arched roof starts
  double arch_height_m = 1.2;  // roof rise above the walls at the centreline
  double straight1_m = 25.0;   // first drive before the bend
  double bend_radius_m = 30.0;
  double bend_angle_deg = 35.0;
  double straight2_m = 30.0;       // after the bend; the cross drive meets it half way
  double cross_length_m = 30.0;    // the intersecting drive, centred on the main drive
  double muck_bay_length_m = 8.0;  // a dead-end bay off the end of the main drive, to the right
  double muck_bay_width_m = 4.5;
  double grid_m = 0.2;  // roof tessellation and wall contour resolution
  Material wall_material;
};
// A floor at z = 0, vertical walls along the free-space contour and an elliptic arched roof
// (max over drives, so the intersection's roof is continuous), closed on the outside. Drives
// start at the origin along +x. truth.centrelines_W: the main drive (with the bend), the cross
// drive, the muck bay.
SceneDescription makeTunnelScene(const TunnelConfig& config = {});

}  // namespace adit::tracking::sim
