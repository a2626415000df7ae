#include "support/tunnel_scans.hpp"

#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <numbers>
#include <random>

namespace adit::test {

namespace {

constexpr double kSampleSpacingM = 0.05;  // centre-line sampling along x
constexpr double kMarginM = 60.0;         // centre line beyond both ends of the run
constexpr double kHitEpsilonM = 1e-4;     // sphere tracing stops this close to the surface

}  // namespace

TunnelModel::TunnelModel(const TunnelConfig& config) : config_(config) {
  const double k = 2.0 * std::numbers::pi / config.wavelength_m;
  auto centre = [&](double x) { return Eigen::Vector2d(x, config.amplitude_m * std::sin(k * x)); };
  // Arc length >= x extent, so sampling x over [-margin, run + margin] covers the run.
  const double run_m = config.step_m * std::max(config.scan_count, 1);
  const double x0 = -kMarginM, x1 = run_m + kMarginM;
  const auto n = static_cast<std::size_t>((x1 - x0) / kSampleSpacingM) + 1;
  centre_.reserve(n);
  arc_m_.reserve(n);
  double arc = 0;
  for (std::size_t i = 0; i < n; ++i) {
    const Eigen::Vector2d c = centre(x0 + static_cast<double>(i) * kSampleSpacingM);
    if (i > 0) arc += (c - centre_.back()).norm();
    centre_.push_back(c);
    arc_m_.push_back(arc);
  }
  // Scan 0 at x = 0.
  start_index_ = static_cast<std::size_t>(std::lround(-x0 / kSampleSpacingM));
}

Eigen::Isometry3d TunnelModel::sensorPose(int k) const {
  const double s = arc_m_[start_index_] + config_.step_m * k;
  const auto it = std::upper_bound(arc_m_.begin(), arc_m_.end(), s);
  const std::size_t i =
      std::clamp<std::size_t>(static_cast<std::size_t>(it - arc_m_.begin()), 1, arc_m_.size() - 1);
  const double f = (s - arc_m_[i - 1]) / (arc_m_[i] - arc_m_[i - 1]);
  const Eigen::Vector2d p = centre_[i - 1] + f * (centre_[i] - centre_[i - 1]);
  const Eigen::Vector2d t = (centre_[i] - centre_[i - 1]).normalized();
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear().col(0) = Eigen::Vector3d(t.x(), t.y(), 0);   // forward
  T.linear().col(1) = Eigen::Vector3d(-t.y(), t.x(), 0);  // left
  T.linear().col(2) = Eigen::Vector3d::UnitZ();           // up
  T.translation() = Eigen::Vector3d(p.x(), p.y(), 0);
  return T;
}

double TunnelModel::lateralDistanceSq(const Eigen::Vector2d& q, std::size_t& i) const {
  // Local descent from the hint: the centre line's curvature radius is far larger than the
  // tunnel radius, so the distance along the samples is unimodal near the tube.
  auto d2 = [&](std::size_t j) { return (centre_[j] - q).squaredNorm(); };
  const std::size_t n = centre_.size();
  while (i + 1 < n && d2(i + 1) < d2(i)) ++i;
  while (i > 0 && d2(i - 1) < d2(i)) --i;
  double best = d2(i);
  for (std::size_t a : {i == 0 ? i : i - 1, i}) {
    if (a + 1 >= n) continue;
    const Eigen::Vector2d e = centre_[a + 1] - centre_[a];
    const double t = std::clamp((q - centre_[a]).dot(e) / e.squaredNorm(), 0.0, 1.0);
    best = std::min(best, (centre_[a] + t * e - q).squaredNorm());
  }
  return best;
}

double TunnelModel::freeSpaceSdf(const Eigen::Vector3d& p, std::size_t& hint) const {
  const double rho = std::sqrt(lateralDistanceSq(p.head<2>(), hint) + p.z() * p.z());
  return std::max(rho - config_.radius_m, -(p.z() + config_.floor_below_m));
}

double TunnelModel::freeSpaceSdf(const Eigen::Vector3d& p_W) const {
  std::size_t hint = start_index_;
  // Start the descent from the nearest sample in x (the curve is a graph over x).
  const double x0 = centre_.front().x();
  const auto guess = static_cast<std::ptrdiff_t>(std::lround((p_W.x() - x0) / kSampleSpacingM));
  hint = static_cast<std::size_t>(
      std::clamp<std::ptrdiff_t>(guess, 0, static_cast<std::ptrdiff_t>(centre_.size()) - 1));
  return freeSpaceSdf(p_W, hint);
}

TunnelScan TunnelModel::scan(int k) const {
  TunnelScan out;
  out.T_W_S = sensorPose(k);
  const Eigen::Matrix3d R_W_S = out.T_W_S.linear();
  const Eigen::Vector3d o_W = out.T_W_S.translation();
  std::mt19937 rng(config_.seed * 1000003u + static_cast<std::uint32_t>(k));
  std::normal_distribution<double> noise(0.0, config_.range_noise_m);
  std::size_t sensor_hint = start_index_;
  freeSpaceSdf(o_W, sensor_hint);  // settles the hint at the sensor's sample
  const int beams = std::max(config_.beams, 1);
  const double deg = std::numbers::pi / 180.0;
  out.points_S.reserve(static_cast<std::size_t>(beams) *
                       static_cast<std::size_t>(config_.azimuth_steps));
  for (int b = 0; b < beams; ++b) {
    const double elev =
        beams == 1 ? config_.min_elevation_deg * deg
                   : (config_.min_elevation_deg +
                      (config_.max_elevation_deg - config_.min_elevation_deg) * b / (beams - 1)) *
                         deg;
    for (int a = 0; a < config_.azimuth_steps; ++a) {
      const double az = 2.0 * std::numbers::pi * a / config_.azimuth_steps;
      const Eigen::Vector3d dir_S(std::cos(elev) * std::cos(az), std::cos(elev) * std::sin(az),
                                  std::sin(elev));
      const Eigen::Vector3d dir_W = R_W_S * dir_S;
      // Sphere tracing through free space.
      std::size_t hint = sensor_hint;
      double t = 0;
      bool hit = false;
      const double t_max = config_.max_range_m + 4 * config_.range_noise_m;
      while (t < t_max) {
        const double g = freeSpaceSdf(o_W + t * dir_W, hint);
        if (g > -kHitEpsilonM) {
          hit = true;
          break;
        }
        t += std::max(-g, kHitEpsilonM);
      }
      if (!hit) continue;
      const double r = t + noise(rng);
      if (r < config_.min_range_m || r > config_.max_range_m) continue;
      out.points_S.push_back((dir_S * r).cast<float>());
    }
  }
  return out;
}

std::vector<TunnelScan> makeTunnelScans(const TunnelConfig& config) {
  const TunnelModel model(config);
  std::vector<TunnelScan> scans(static_cast<std::size_t>(std::max(config.scan_count, 0)));
  tbb::parallel_for(0, static_cast<int>(scans.size()),
                    [&](int k) { scans[static_cast<std::size_t>(k)] = model.scan(k); });
  return scans;
}

}  // namespace adit::test
