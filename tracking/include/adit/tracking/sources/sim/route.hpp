// Drivable routes through a mine mesh, found by casting rays: a floor map (which plan-view cells
// have an enclosed floor with head room, and how far each is from the nearest wall) and the
// shortest route between given via points that keeps to the middle of the drives.
#pragma once

#include <Eigen/Geometry>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/tracking/sources/sim/scene.hpp"

namespace adit::tracking::sim {

struct FloorMapConfig {
  double cell_m = 0.25;
  double min_headroom_m = 2.0;        // free space above a floor hit (to the roof, or open)
  double probe_height_m = 1.2;        // horizontal probes at this height above the floor ...
  double max_wall_distance_m = 40.0;  // ... must hit a wall this close in 6 of 8 directions
  int max_hits_per_column = 8;
};

struct FloorMap {
  Eigen::Vector2d origin_xy = Eigen::Vector2d::Zero();  // centre of cell (0, 0)
  double cell_m = 0.25;
  int nx = 0, ny = 0;
  std::vector<float> floor_z;      // NaN where there is no floor; index j * nx + i
  std::vector<float> clearance_m;  // distance to the nearest non-floor cell (0 off the floor)

  bool inside(int i, int j) const { return i >= 0 && j >= 0 && i < nx && j < ny; }
  std::size_t index(int i, int j) const {
    return static_cast<std::size_t>(j) * static_cast<std::size_t>(nx) + static_cast<std::size_t>(i);
  }
  Eigen::Vector2d cellCentre(int i, int j) const {
    return origin_xy + cell_m * Eigen::Vector2d(i, j);
  }
  std::size_t floorCellCount() const;
};

// Casts rays down every cell of `region_xy` (parallel over rows); a cell's floor is the lowest
// hit with head room whose horizontal probes are enclosed. Thread-safe on the scene.
FloorMap mapFloor(const Scene& scene, const Eigen::AlignedBox2d& region_xy,
                  const FloorMapConfig& config = {});

struct RouteConfig {
  double min_clearance_m = 1.0;  // the vehicle's half width: cells closer to a wall are barred
  double snap_radius_m = 6.0;    // a via point moves to the best floor cell this close
  double smoothing_m = 2.0;      // moving-average half window along the route
  double spacing_m = 0.5;        // output point spacing
};

// The route (points on the floor, z = floor height) through `via_xy` in order. Step cost is
// length / clearance^2, so the route keeps to the middle of drives. kNotFound naming
// "via[k]" when a via point has no floor near it or two via points are not connected.
StatusOr<std::vector<Eigen::Vector3d>> findRoute(const FloorMap& map,
                                                 const std::vector<Eigen::Vector2d>& via_xy,
                                                 const RouteConfig& config = {});

// The first `length_m` of a route (by arc length; the last point is interpolated on its
// segment). The whole route when length_m <= 0 or not shorter than the route. Lets an
// out-and-back run turn round early, so a short run still has a return leg.
std::vector<Eigen::Vector3d> truncateRoute(const std::vector<Eigen::Vector3d>& route_W,
                                           double length_m);

}  // namespace adit::tracking::sim
