#include "adit/tracking/sources/sim/route.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <queue>

namespace adit::tracking::sim {

std::size_t FloorMap::floorCellCount() const {
  return static_cast<std::size_t>(
      std::count_if(floor_z.begin(), floor_z.end(), [](float z) { return std::isfinite(z); }));
}

FloorMap mapFloor(const Scene& scene, const Eigen::AlignedBox2d& region_xy,
                  const FloorMapConfig& c) {
  FloorMap map;
  map.cell_m = c.cell_m;
  map.origin_xy = region_xy.min() + Eigen::Vector2d::Constant(0.5 * c.cell_m);
  map.nx = std::max(1, static_cast<int>(std::floor(region_xy.sizes().x() / c.cell_m)));
  map.ny = std::max(1, static_cast<int>(std::floor(region_xy.sizes().y() / c.cell_m)));
  const std::size_t n = static_cast<std::size_t>(map.nx) * static_cast<std::size_t>(map.ny);
  map.floor_z.assign(n, std::numeric_limits<float>::quiet_NaN());
  map.clearance_m.assign(n, 0.f);
  const Eigen::AlignedBox3d box = scene.description().bounds();
  const double top = box.max().z() + 1.0;
  const Eigen::Vector3d down(0, 0, -1);
  tbb::parallel_for(tbb::blocked_range<int>(0, map.ny), [&](const tbb::blocked_range<int>& rows) {
    for (int j = rows.begin(); j < rows.end(); ++j) {
      for (int i = 0; i < map.nx; ++i) {
        const Eigen::Vector2d xy = map.cellCentre(i, j);
        Eigen::Vector3d o(xy.x(), xy.y(), top);
        double above_z = std::numeric_limits<double>::infinity();  // the previous hit (roof)
        for (int h = 0; h < c.max_hits_per_column; ++h) {
          const SceneHit hit = scene.intersect(o, down);
          if (hit.geometry < 0) break;
          const double z = o.z() - hit.t;
          o.z() = z - 1e-3;
          if (above_z - z < c.min_headroom_m) {
            above_z = z;
            continue;
          }
          const Eigen::Vector3d probe(xy.x(), xy.y(), z + c.probe_height_m);
          int walls = 0;
          for (int k = 0; k < 8; ++k) {
            const double a = k * M_PI / 4;
            const SceneHit w =
                scene.intersect(probe, {std::cos(a), std::sin(a), 0.0}, c.max_wall_distance_m);
            walls += w.geometry >= 0;
          }
          // The lowest qualifying hit wins: a roof seen from above can look like a floor
          // when walls stand above it.
          if (walls >= 6) map.floor_z[map.index(i, j)] = static_cast<float>(z);
          above_z = z;
        }
      }
    }
  });
  cv::Mat mask(map.ny, map.nx, CV_8UC1);
  for (int j = 0; j < map.ny; ++j) {
    for (int i = 0; i < map.nx; ++i) {
      mask.at<std::uint8_t>(j, i) = std::isfinite(map.floor_z[map.index(i, j)]) ? 255 : 0;
    }
  }
  cv::Mat dist;
  cv::distanceTransform(mask, dist, cv::DIST_L2, cv::DIST_MASK_PRECISE);
  for (int j = 0; j < map.ny; ++j) {
    for (int i = 0; i < map.nx; ++i) {
      map.clearance_m[map.index(i, j)] = dist.at<float>(j, i) * static_cast<float>(c.cell_m);
    }
  }
  return map;
}

StatusOr<std::vector<Eigen::Vector3d>> findRoute(const FloorMap& map,
                                                 const std::vector<Eigen::Vector2d>& via_xy,
                                                 const RouteConfig& c) {
  if (via_xy.size() < 2) return Status::invalidArgument("via", "needs two points");
  const auto passable = [&](int i, int j) {
    return map.inside(i, j) && map.clearance_m[map.index(i, j)] >= c.min_clearance_m;
  };
  // Snap every via point to the cell with the most clearance within the snap radius.
  std::vector<std::pair<int, int>> cells;
  for (std::size_t k = 0; k < via_xy.size(); ++k) {
    const Eigen::Vector2d g = (via_xy[k] - map.origin_xy) / map.cell_m;
    const int ci = static_cast<int>(std::lround(g.x())), cj = static_cast<int>(std::lround(g.y()));
    const int r = static_cast<int>(std::ceil(c.snap_radius_m / map.cell_m));
    double best = -1;
    std::pair<int, int> best_cell{-1, -1};
    for (int j = cj - r; j <= cj + r; ++j) {
      for (int i = ci - r; i <= ci + r; ++i) {
        if (!passable(i, j) || (i - ci) * (i - ci) + (j - cj) * (j - cj) > r * r) continue;
        // Prefer clearance, then nearness.
        const double score =
            map.clearance_m[map.index(i, j)] - 0.1 * map.cell_m * std::hypot(i - ci, j - cj);
        if (score > best) {
          best = score;
          best_cell = {i, j};
        }
      }
    }
    if (best_cell.first < 0) {
      return Status(StatusCode::kNotFound, "no drivable floor near this point",
                    "via[" + std::to_string(k) + "]");
    }
    cells.push_back(best_cell);
  }
  std::vector<Eigen::Vector3d> raw;
  const std::size_t n = map.floor_z.size();
  std::vector<double> cost(n);
  std::vector<std::int64_t> prev(n);
  for (std::size_t k = 0; k + 1 < cells.size(); ++k) {
    std::fill(cost.begin(), cost.end(), std::numeric_limits<double>::infinity());
    std::fill(prev.begin(), prev.end(), -1);
    using Item = std::pair<double, std::size_t>;
    std::priority_queue<Item, std::vector<Item>, std::greater<>> queue;
    const std::size_t src = map.index(cells[k].first, cells[k].second);
    const std::size_t dst = map.index(cells[k + 1].first, cells[k + 1].second);
    cost[src] = 0;
    queue.push({0, src});
    while (!queue.empty()) {
      const auto [d, u] = queue.top();
      queue.pop();
      if (d > cost[u]) continue;
      if (u == dst) break;
      const int ui = static_cast<int>(u % static_cast<std::size_t>(map.nx));
      const int uj = static_cast<int>(u / static_cast<std::size_t>(map.nx));
      for (int dj = -1; dj <= 1; ++dj) {
        for (int di = -1; di <= 1; ++di) {
          if ((di == 0 && dj == 0) || !passable(ui + di, uj + dj)) continue;
          const std::size_t v = map.index(ui + di, uj + dj);
          const double clear = map.clearance_m[v];
          const double step = map.cell_m * std::hypot(di, dj) / (clear * clear);
          if (d + step < cost[v]) {
            cost[v] = d + step;
            prev[v] = static_cast<std::int64_t>(u);
            queue.push({cost[v], v});
          }
        }
      }
    }
    if (!std::isfinite(cost[dst])) {
      return Status(StatusCode::kNotFound, "no drivable connection from the previous via point",
                    "via[" + std::to_string(k + 1) + "]");
    }
    std::vector<Eigen::Vector3d> leg;
    for (auto v = static_cast<std::int64_t>(dst); v >= 0; v = prev[static_cast<std::size_t>(v)]) {
      const auto s = static_cast<std::size_t>(v);
      const int i = static_cast<int>(s % static_cast<std::size_t>(map.nx));
      const int j = static_cast<int>(s / static_cast<std::size_t>(map.nx));
      const Eigen::Vector2d xy = map.cellCentre(i, j);
      leg.emplace_back(xy.x(), xy.y(), map.floor_z[s]);
    }
    std::reverse(leg.begin(), leg.end());
    if (!raw.empty()) leg.erase(leg.begin());
    raw.insert(raw.end(), leg.begin(), leg.end());
  }
  // Arc length, moving average over +-smoothing_m, resampling every spacing_m.
  std::vector<double> s(raw.size(), 0.0);
  for (std::size_t i = 1; i < raw.size(); ++i) s[i] = s[i - 1] + (raw[i] - raw[i - 1]).norm();
  std::vector<Eigen::Vector3d> smooth(raw.size());
  std::size_t lo = 0, hi = 0;
  Eigen::Vector3d sum = Eigen::Vector3d::Zero();
  for (std::size_t i = 0; i < raw.size(); ++i) {
    while (hi < raw.size() && s[hi] <= s[i] + c.smoothing_m) sum += raw[hi++];
    while (s[lo] < s[i] - c.smoothing_m) sum -= raw[lo++];
    smooth[i] = sum / static_cast<double>(hi - lo);
  }
  smooth.front() = raw.front();
  smooth.back() = raw.back();
  std::vector<Eigen::Vector3d> out{smooth.front()};
  double since = 0;
  for (std::size_t i = 1; i < smooth.size(); ++i) {
    since += (smooth[i] - smooth[i - 1]).norm();
    if (since >= c.spacing_m || i + 1 == smooth.size()) {
      out.push_back(smooth[i]);
      since = 0;
    }
  }
  return out;
}

std::vector<Eigen::Vector3d> truncateRoute(const std::vector<Eigen::Vector3d>& route_W,
                                           double length_m) {
  if (!(length_m > 0) || route_W.size() < 2) return route_W;
  std::vector<Eigen::Vector3d> out{route_W.front()};
  double walked = 0;
  for (std::size_t k = 1; k < route_W.size(); ++k) {
    const double step = (route_W[k] - route_W[k - 1]).norm();
    if (walked + step >= length_m) {
      const double f = step > 0 ? (length_m - walked) / step : 0;
      out.push_back(route_W[k - 1] + f * (route_W[k] - route_W[k - 1]));
      return out;
    }
    walked += step;
    out.push_back(route_W[k]);
  }
  return out;  // the route is not longer than length_m
}

}  // namespace adit::tracking::sim
