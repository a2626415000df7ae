#include "adit/tracking/sources/sim/scanner.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <random>

#include <Eigen/Eigenvalues>

namespace adit::tracking::sim {

namespace {

constexpr double kPi = 3.14159265358979323846;
// FWHM = kFwhmPerSigma * sigma for a Gaussian.
const double kFwhmPerSigma = 2.0 * std::sqrt(2.0 * std::log(2.0));

std::uint64_t hash64(std::uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

// Counter-based N(0, 1) of (seed, pixel): renders are pure functions of their inputs.
double gaussianNoise(std::uint64_t seed, int u, int v) {
  const std::uint64_t h1 =
      hash64(seed ^ hash64((static_cast<std::uint64_t>(static_cast<std::uint32_t>(v)) << 32) |
                           static_cast<std::uint32_t>(u)));
  const std::uint64_t h2 = hash64(h1 ^ 0xD1B54A32D192ED03ull);
  const double u1 = (static_cast<double>(h1 >> 11) + 0.5) * (1.0 / 9007199254740992.0);
  const double u2 = static_cast<double>(h2 >> 11) * (1.0 / 9007199254740992.0);
  return std::sqrt(-2.0 * std::log(u1)) * std::cos(2.0 * kPi * u2);
}

// Background + signal + read noise, clamped to [0, 255] and rounded: the 8-bit sensor.
cv::Mat quantise(const cv::Mat& background, const cv::Mat& signal, double read_noise_dn,
                 std::uint64_t seed) {
  cv::Mat out(background.rows, background.cols, CV_8UC1);
  for (int v = 0; v < out.rows; ++v) {
    const auto* bg = background.ptr<std::uint8_t>(v);
    const auto* s = signal.ptr<float>(v);
    auto* o = out.ptr<std::uint8_t>(v);
    for (int u = 0; u < out.cols; ++u) {
      double dn = static_cast<double>(bg[u]) + static_cast<double>(s[u]);
      if (read_noise_dn > 0) dn += read_noise_dn * gaussianNoise(seed, u, v);
      o[u] = static_cast<std::uint8_t>(std::clamp(std::lround(dn), 0l, 255l));
    }
  }
  return out;
}

Status validatePose(const Eigen::Isometry3d& T, const char* field) {
  if (!T.matrix().allFinite()) return Status::invalidArgument(field, "not finite");
  const Eigen::Matrix3d R = T.linear();
  if ((R.transpose() * R - Eigen::Matrix3d::Identity()).norm() > 1e-6) {
    return Status::invalidArgument(field, "rotation not orthonormal");
  }
  return Status::ok();
}

// T_W_C of a camera at `eye` looking at `target`, image down near -up.
Eigen::Isometry3d lookAt(const Eigen::Vector3d& eye, const Eigen::Vector3d& target,
                         const Eigen::Vector3d& up = Eigen::Vector3d::UnitZ()) {
  const Eigen::Vector3d z = (target - eye).normalized();
  Eigen::Vector3d x = z.cross(up);
  if (x.norm() < 1e-6) x = z.cross(Eigen::Vector3d::UnitY());
  x.normalize();
  const Eigen::Vector3d y = z.cross(x);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear().col(0) = x;
  T.linear().col(1) = y;
  T.linear().col(2) = z;
  T.translation() = eye;
  return T;
}

CameraModel pinhole(const std::string& name, int w, int h, double fov_deg) {
  CameraModel m;
  m.name = name;
  m.width_px = w;
  m.height_px = h;
  m.fx_px = m.fy_px = 0.5 * w / std::tan(0.5 * fov_deg * kPi / 180.0);
  m.cx_px = 0.5 * (w - 1);
  m.cy_px = 0.5 * (h - 1);
  return m;
}

}  // namespace

// --- Laser -----------------------------------------------------------------------------------

double LaserProjector::fwhmAt(double range_m) const {
  const double a = config.waist_fwhm_m, b = config.divergence_fwhm_rad * range_m;
  return std::sqrt(a * a + b * b);
}

LineScannerRenderer::LineScannerRenderer(std::shared_ptr<const Scene> scene,
                                         StripeRenderConfig config)
    : scene_(std::move(scene)), config_(config) {
  RenderConfig rc;
  rc.light_dn_at_1m = config_.scene_light_dn_at_1m * config_.background_gain;
  rc.exposure = config_.exposure;
  rc.ambient_dn = config_.ambient_dn;
  rc.read_noise_dn = 0;  // added once, over background and stripe, in quantise()
  rc.want_depth = false;
  rc.want_points = true;
  background_ = std::make_unique<Renderer>(scene_, rc);
}

bool LineScannerRenderer::lit(const Eigen::Vector3d& p_W, const Eigen::Vector3d& normal_W,
                              const LaserProjector& projector) const {
  const Eigen::Vector3d o = projector.T_W_P.translation();
  const Eigen::Vector3d to_o = o - p_W;
  const double r = to_o.norm();
  if (r <= 0 || r > projector.config.max_range_m) return false;
  if (normal_W.dot(to_o) <= 0) return false;  // the projector is behind the surface
  const Eigen::Vector3d p_P = projector.T_W_P.inverse() * p_W;
  if (p_P.z() <= 0 ||
      std::atan2(std::abs(p_P.y()), p_P.z()) > projector.config.fan_half_angle_rad) {
    return false;
  }
  // Shadow ray to the projector: anything in between hides the point from the laser.
  const Eigen::Vector3d start = p_W + 1e-5 * to_o + 1e-6 * normal_W;
  const SceneHit hit = scene_->intersect(start, o - start, 1.0 - 1e-9);
  return hit.geometry < 0;
}

double LineScannerRenderer::laserDn(const Eigen::Vector3d& p_W, const Eigen::Vector3d& normal_W,
                                    int geometry, const LaserProjector& projector) const {
  if (!lit(p_W, normal_W, projector)) return 0;
  const LaserConfig& lc = projector.config;
  const Eigen::Vector3d to_o = projector.T_W_P.translation() - p_W;
  const double r = to_o.norm();
  const double fwhm = projector.fwhmAt(r);
  const double dist = projector.normal_W().dot(p_W) - projector.d_W();
  const double cos_inc = std::abs(normal_W.dot(to_o)) / r;
  // The line's power spreads over the fan (1 / r) and over the sheet's thickness (1 / fwhm).
  const double peak = lc.peak_dn * config_.exposure * scene_->albedoAt(geometry, p_W) * cos_inc *
                      (lc.reference_range_m / r) * (projector.fwhmAt(lc.reference_range_m) / fwhm);
  return peak * std::exp(-4.0 * std::log(2.0) * dist * dist / (fwhm * fwhm));
}

namespace {

// The surface point of the ray through the (continuous, distorted) pixel (u, v). Out of line:
// GCC 12 reports a false maybe-uninitialized on the inlined Eigen expression otherwise.
[[gnu::noinline]] Eigen::Vector3d pixelHit(const Scene& scene, const CameraModel& camera,
                                           const Eigen::Isometry3d& T_W_C, double u, double v,
                                           SceneHit* hit) {
  Eigen::Vector3d dir = T_W_C.linear() * camera.backproject(Eigen::Vector2d(u, v));
  *hit = scene.intersect(T_W_C.translation(), dir);
  Eigen::Vector3d p = T_W_C.translation();
  p += hit->t * dir;
  return p;
}

// Centres along each row from the background render's surface points: brackets where the
// signed plane distance changes sign between neighbouring pixels, refined on exact rays.
template <typename Lit>
std::vector<StripePoint> findCentres(const Scene& scene, const cv::Mat& points_W,
                                     const CameraModel& camera, const Eigen::Isometry3d& T_W_C,
                                     const LaserProjector& projector, const Lit& is_lit) {
  std::vector<StripePoint> out;
  const Eigen::Vector3d n = projector.normal_W();
  const double d = projector.d_W();
  const auto exact = [&](double u, double v, SceneHit* hit) {
    return pixelHit(scene, camera, T_W_C, u, v, hit);
  };

  for (int v = 0; v < points_W.rows; ++v) {
    const auto* row = points_W.ptr<cv::Vec3f>(v);
    for (int u = 0; u + 1 < points_W.cols; ++u) {
      const cv::Vec3f a = row[u], b = row[u + 1];
      if (!std::isfinite(a[0]) || !std::isfinite(b[0])) continue;
      const double fa = n.dot(Eigen::Vector3d(a[0], a[1], a[2])) - d;
      const double fb = n.dot(Eigen::Vector3d(b[0], b[1], b[2])) - d;
      if ((fa > 0) == (fb > 0) || fa == 0) continue;
      SceneHit ha, hb;
      const Eigen::Vector3d pa = exact(u, v, &ha), pb = exact(u + 1, v, &hb);
      if (ha.geometry < 0 || ha.geometry != hb.geometry) continue;  // an edge, not a crossing
      double lo = u, hi = u + 1, flo = n.dot(pa) - d;
      if ((flo > 0) == (n.dot(pb) - d > 0)) continue;
      for (int it = 0; it < 40 && hi - lo > 1e-7; ++it) {
        const double mid = 0.5 * (lo + hi);
        SceneHit hm;
        const double fm = n.dot(exact(mid, v, &hm)) - d;
        if ((fm > 0) == (flo > 0)) {
          lo = mid;
          flo = fm;
        } else {
          hi = mid;
        }
      }
      SceneHit hit;
      const double uc = 0.5 * (lo + hi);
      const Eigen::Vector3d p = exact(uc, v, &hit);
      if (hit.geometry != ha.geometry || !is_lit(p, hit.normal_W)) continue;
      out.push_back({uc, static_cast<double>(v), p});
    }
  }
  return out;
}

}  // namespace

std::vector<StripePoint> LineScannerRenderer::stripeCentres(const CameraModel& camera,
                                                            const Eigen::Isometry3d& T_W_C,
                                                            const LaserProjector& projector) const {
  auto bg = background_->render(camera, T_W_C, 0);
  if (!bg) return {};
  return findCentres(
      *scene_, bg->points_W, camera, T_W_C, projector,
      [&](const Eigen::Vector3d& p, const Eigen::Vector3d& nrm) { return lit(p, nrm, projector); });
}

StatusOr<StripeRender> LineScannerRenderer::render(const CameraModel& camera,
                                                   const Eigen::Isometry3d& T_W_C,
                                                   const LaserProjector& projector,
                                                   std::uint64_t seed) const {
  if (auto s = validatePose(projector.T_W_P, "projector.T_W_P"); !s) return s;
  auto bg = background_->render(camera, T_W_C, seed);
  if (!bg) return bg.status();
  StripeRender out;
  out.stripe_dn = cv::Mat::zeros(camera.height_px, camera.width_px, CV_32FC1);
  const Eigen::Vector3d n = projector.normal_W();
  const double d = projector.d_W();
  const Eigen::Vector3d o = projector.T_W_P.translation();
  for (int v = 0; v < camera.height_px; ++v) {
    const auto* pts = bg->points_W.ptr<cv::Vec3f>(v);
    auto* s = out.stripe_dn.ptr<float>(v);
    for (int u = 0; u < camera.width_px; ++u) {
      if (!std::isfinite(pts[u][0])) continue;
      const Eigen::Vector3d p(pts[u][0], pts[u][1], pts[u][2]);
      // Only pixels within 4 sigma of the sheet need the exact (double, shadow-ray) treatment.
      const double sigma = projector.fwhmAt((p - o).norm()) / kFwhmPerSigma;
      if (std::abs(n.dot(p) - d) > 4.0 * sigma) continue;
      SceneHit hit;
      const Eigen::Vector3d q = pixelHit(*scene_, camera, T_W_C, u, v, &hit);
      if (hit.geometry < 0) continue;
      s[u] = static_cast<float>(laserDn(q, hit.normal_W, hit.geometry, projector));
    }
  }
  out.centres = findCentres(
      *scene_, bg->points_W, camera, T_W_C, projector,
      [&](const Eigen::Vector3d& p, const Eigen::Vector3d& nrm) { return lit(p, nrm, projector); });
  out.image = quantise(bg->image, out.stripe_dn, config_.read_noise_dn, hash64(seed ^ 0x57121Eull));
  return out;
}

// --- LEDs --------------------------------------------------------------------------------------

LedRenderer::LedRenderer(std::shared_ptr<const Scene> scene, LedConfig config)
    : scene_(std::move(scene)), config_(config) {
  RenderConfig rc;
  rc.light_dn_at_1m = config_.scene_light_dn_at_1m * config_.background_gain;
  rc.exposure = config_.exposure;
  rc.ambient_dn = config_.ambient_dn;
  rc.read_noise_dn = 0;
  rc.want_depth = false;
  rc.want_points = false;
  background_ = std::make_unique<Renderer>(scene_, rc);
}

bool LedRenderer::ledVisible(const Eigen::Vector3d& camera_W, const Eigen::Vector3d& led_W) const {
  const Eigen::Vector3d dir = led_W - camera_W;
  const double len = dir.norm();
  if (len <= 0) return false;
  // Stop short of the LED's own housing (the LED is not scene geometry, its mount may be).
  const double t_max = std::max(0.0, 1.0 - config_.diameter_m / len);
  return scene_->intersect(camera_W, dir, t_max).geometry < 0;
}

StatusOr<LedRender> LedRenderer::render(const CameraModel& camera, const Eigen::Isometry3d& T_W_C,
                                        const std::vector<Eigen::Vector3d>& leds_W,
                                        std::uint64_t seed) const {
  auto bg = background_->render(camera, T_W_C, seed);
  if (!bg) return bg.status();
  LedRender out;
  out.blob_dn = cv::Mat::zeros(camera.height_px, camera.width_px, CV_32FC1);
  const Eigen::Isometry3d T_C_W = T_W_C.inverse();
  const Eigen::Vector3d c = T_W_C.translation();
  const auto Phi = [](double x) { return 0.5 * std::erfc(-x / std::sqrt(2.0)); };
  for (const auto& led : leds_W) {
    const Eigen::Vector3d p_C = T_C_W * led;
    Eigen::Vector2d px(std::numeric_limits<double>::quiet_NaN(),
                       std::numeric_limits<double>::quiet_NaN());
    bool vis = p_C.z() > 1e-3;
    if (vis) {
      px = camera.project(p_C);
      vis = px.x() > -5 && px.y() > -5 && px.x() < camera.width_px + 5 &&
            px.y() < camera.height_px + 5 && ledVisible(c, led);
    }
    out.px.push_back(px);
    out.visible.push_back(vis ? 1 : 0);
    if (!vis) continue;
    const double r2 = p_C.squaredNorm();
    // A disc of image radius a has per-axis variance a^2 / 4; the PSF adds in quadrature.
    const double a_px = camera.fx_px * 0.5 * config_.diameter_m / p_C.z();
    const double sigma =
        std::sqrt(config_.psf_sigma_px * config_.psf_sigma_px + 0.25 * a_px * a_px);
    const double energy = config_.energy_dn_at_1m * config_.exposure / r2;
    const int half = static_cast<int>(std::ceil(5.0 * sigma)) + 1;
    const int u0 = std::max(0, static_cast<int>(std::floor(px.x())) - half);
    const int u1 = std::min(camera.width_px - 1, static_cast<int>(std::floor(px.x())) + half);
    const int v0 = std::max(0, static_cast<int>(std::floor(px.y())) - half);
    const int v1 = std::min(camera.height_px - 1, static_cast<int>(std::floor(px.y())) + half);
    for (int v = v0; v <= v1; ++v) {
      const double gy = Phi((v + 0.5 - px.y()) / sigma) - Phi((v - 0.5 - px.y()) / sigma);
      auto* row = out.blob_dn.ptr<float>(v);
      for (int u = u0; u <= u1; ++u) {
        const double gx = Phi((u + 0.5 - px.x()) / sigma) - Phi((u - 0.5 - px.x()) / sigma);
        row[u] += static_cast<float>(energy * gx * gy);
      }
    }
  }
  out.image = quantise(bg->image, out.blob_dn, config_.read_noise_dn, hash64(seed ^ 0x1EDull));
  return out;
}

// --- Marker layouts ----------------------------------------------------------------------------

MarkerLayoutStats markerLayoutStats(const std::vector<Eigen::Vector3d>& m) {
  MarkerLayoutStats s;
  std::vector<double> d;
  for (std::size_t i = 0; i < m.size(); ++i) {
    for (std::size_t j = i + 1; j < m.size(); ++j) d.push_back((m[i] - m[j]).norm());
  }
  std::sort(d.begin(), d.end());
  s.min_distance_m = d.empty() ? 0 : d.front();
  s.min_distance_gap_m = std::numeric_limits<double>::infinity();
  for (std::size_t k = 1; k < d.size(); ++k) {
    s.min_distance_gap_m = std::min(s.min_distance_gap_m, d[k] - d[k - 1]);
  }
  if (m.size() >= 3) {
    Eigen::Vector3d mean = Eigen::Vector3d::Zero();
    for (const auto& p : m) mean += p;
    mean /= static_cast<double>(m.size());
    Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
    for (const auto& p : m) cov += (p - mean) * (p - mean).transpose();
    cov /= static_cast<double>(m.size());
    Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es(cov);
    s.plane_rms_m = std::sqrt(std::max(0.0, es.eigenvalues()(0)));
  }
  return s;
}

StatusOr<std::vector<Eigen::Vector3d>> makeMarkerLayout(const MarkerLayoutConfig& c,
                                                        std::uint64_t seed) {
  if (c.count < 4) return Status::invalidArgument("marker_layout.count", "must be at least 4");
  if (!(c.half_extent_m.array() > 0).all()) {
    return Status::invalidArgument("marker_layout.half_extent_m", "must be positive");
  }
  if (c.min_distance_m < 0 || c.min_distance_gap_m < 0 || c.min_plane_rms_m < 0) {
    return Status::invalidArgument("marker_layout", "thresholds must be non-negative");
  }
  std::mt19937_64 rng(hash64(seed ^ 0x1ED5ull));
  std::uniform_real_distribution<double> U(-1.0, 1.0);
  for (int attempt = 0; attempt < c.restarts; ++attempt) {
    std::vector<Eigen::Vector3d> m;
    std::vector<double> dists;  // sorted
    while (static_cast<int>(m.size()) < c.count) {
      bool placed = false;
      for (int k = 0; k < c.candidates_per_marker && !placed; ++k) {
        const Eigen::Vector3d p =
            c.centre_m + Eigen::Vector3d(U(rng), U(rng), U(rng)).cwiseProduct(c.half_extent_m);
        std::vector<double> nd;
        bool ok = true;
        for (const auto& q : m) {
          const double dd = (p - q).norm();
          if (dd < c.min_distance_m) {
            ok = false;
            break;
          }
          nd.push_back(dd);
        }
        if (!ok) continue;
        std::sort(nd.begin(), nd.end());
        for (std::size_t i = 1; i < nd.size() && ok; ++i)
          ok = nd[i] - nd[i - 1] >= c.min_distance_gap_m;
        for (std::size_t i = 0; i < nd.size() && ok; ++i) {
          const auto it = std::lower_bound(dists.begin(), dists.end(), nd[i]);
          if (it != dists.end() && *it - nd[i] < c.min_distance_gap_m) ok = false;
          if (it != dists.begin() && nd[i] - *(it - 1) < c.min_distance_gap_m) ok = false;
        }
        if (!ok) continue;
        m.push_back(p);
        dists.insert(dists.end(), nd.begin(), nd.end());
        std::sort(dists.begin(), dists.end());
        placed = true;
      }
      if (!placed) break;
    }
    if (static_cast<int>(m.size()) == c.count &&
        markerLayoutStats(m).plane_rms_m >= c.min_plane_rms_m) {
      return m;
    }
  }
  return Status(StatusCode::kNotFound, "no marker layout satisfies the constraints",
                "marker_layout");
}

// --- Rigs ----------------------------------------------------------------------------------------

StatusOr<HandheldScanner> makeHandheldScanner(const HandheldScannerConfig& c, std::uint64_t seed) {
  if (c.baseline_m <= 0 || c.working_distance_m <= 0) {
    return Status::invalidArgument("scanner", "baseline and working distance must be positive");
  }
  HandheldScanner s;
  s.laser = c.laser;
  const auto camAt = [&](double x) {
    // Converge on the laser plane at the working distance (x_S = 0, z_S = working distance).
    const Eigen::Vector3d eye(x, 0, 0);
    const Eigen::Vector3d z = (Eigen::Vector3d(0, 0, c.working_distance_m) - eye).normalized();
    const Eigen::Vector3d y = Eigen::Vector3d::UnitY();
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.linear().col(0) = y.cross(z).normalized();
    T.linear().col(1) = y;
    T.linear().col(2) = z;
    T.translation() = eye;
    return T;
  };
  const Eigen::Isometry3d T_S_L = camAt(-0.5 * c.baseline_m);
  const Eigen::Isometry3d T_S_R = camAt(0.5 * c.baseline_m);
  s.T_S_L = T_S_L;
  s.rig.name = "scanner_stereo";
  s.rig.left = pinhole("scanner_left", c.width_px, c.height_px, c.fov_deg);
  s.rig.right = pinhole("scanner_right", c.width_px, c.height_px, c.fov_deg);
  s.rig.T_L_R = T_S_L.inverse() * T_S_R;
  s.plane_normal_L = T_S_L.linear().transpose() * Eigen::Vector3d::UnitX();
  s.plane_d_m = -T_S_L.translation().x();
  auto leds = makeMarkerLayout(c.leds, seed);
  if (!leds) return leds.status();
  s.leds_S = std::move(*leds);
  return s;
}

StereoRig makeStereoTracker(const std::string& name, const StereoTrackerConfig& c) {
  StereoRig rig;
  rig.name = name + "_stereo";
  rig.left = pinhole(name + "_left", c.width_px, c.height_px, c.fov_deg);
  rig.right = pinhole(name + "_right", c.width_px, c.height_px, c.fov_deg);
  rig.T_L_R.translation() = Eigen::Vector3d(c.baseline_m, 0, 0);
  return rig;
}

// --- Motions -------------------------------------------------------------------------------------

StatusOr<ScannerMotion> makeScannerMotion(const Scene& scene, const std::string& motion,
                                          const ScannerMotionConfig& c) {
  const bool calibration = motion == "calibration";
  // The calibration motion places tracker 1 exactly as "sweep" does (same height profile).
  const bool sweep = motion == "sweep" || calibration;
  const bool pass = motion == "pass";
  if (!sweep && !pass && motion != "longrange") {
    return Status::invalidArgument(
        "motion", "unknown motion for the handheld rig (sweep, longrange, pass, calibration)");
  }
  if (calibration && !(c.calibration_near_m > 0 && c.calibration_far_m >= c.calibration_near_m &&
                       c.calibration_duration_s > 0 && std::isfinite(c.calibration_tilt_deg))) {
    return Status::invalidArgument("calibration_near_m",
                                   "calibration: need 0 < near <= far and a positive duration");
  }
  if (c.frame_rate_hz <= 0) return Status::invalidArgument("frame_rate_hz", "must be positive");
  if (pass && !(c.pass_line_spacing_m > 0))
    return Status::invalidArgument("pass_line_spacing_m", "must be positive");
  const double speed = c.speed_m_per_s > 0 ? c.speed_m_per_s
                       : pass              ? c.pass_line_spacing_m * c.frame_rate_hz
                                           : (sweep ? 0.1 : 0.5);
  const double L = sweep ? c.sweep_length_m : pass ? c.pass_length_m : c.long_range_length_m;
  if (L <= 0) return Status::invalidArgument("motion", "path length must be positive");
  const double x0 = -0.5 * L;  // over the scene origin half way

  // The surface height along the path: highest hit of three rays cast down, then the max over
  // +-0.3 m and a moving average over +-0.3 m, so the scanner rises smoothly over the object and
  // never comes closer (vertically) than the working distance: every max in the average's
  // window covers the centre point.
  const Eigen::AlignedBox3d box = scene.description().bounds();
  const double top = box.max().z() + 1.0;
  const double step = 0.02;
  const int n = static_cast<int>(std::ceil((L + 1.0) / step)) + 1;
  std::vector<double> raw(static_cast<std::size_t>(n), std::numeric_limits<double>::lowest());
  const double xs = x0 - 0.5;
  for (int i = 0; i < n; ++i) {
    for (double y : {-0.1, 0.0, 0.1}) {
      const SceneHit h =
          scene.intersect(Eigen::Vector3d(xs + i * step, y, top), Eigen::Vector3d(0, 0, -1), 1e4);
      if (h.geometry >= 0)
        raw[static_cast<std::size_t>(i)] = std::max(raw[static_cast<std::size_t>(i)], top - h.t);
    }
  }
  for (auto& r : raw) {
    if (r == std::numeric_limits<double>::lowest()) r = 0;
  }
  const auto windowed = [&](const std::vector<double>& in, int half, bool take_max) {
    std::vector<double> out(in.size());
    for (int i = 0; i < n; ++i) {
      double acc = take_max ? std::numeric_limits<double>::lowest() : 0.0;
      int cnt = 0;
      for (int k = std::max(0, i - half); k <= std::min(n - 1, i + half); ++k, ++cnt) {
        acc = take_max ? std::max(acc, in[static_cast<std::size_t>(k)])
                       : acc + in[static_cast<std::size_t>(k)];
      }
      out[static_cast<std::size_t>(i)] = take_max ? acc : acc / cnt;
    }
    return out;
  };
  const std::vector<double> height = windowed(windowed(raw, 15, true), 15, false);
  const auto heightAt = [&](double x) {
    const double f = std::clamp((x - xs) / step, 0.0, static_cast<double>(n - 1));
    const auto i = static_cast<std::size_t>(std::min(static_cast<double>(n - 2), std::floor(f)));
    const double a = f - static_cast<double>(i);
    return (1 - a) * height[i] + a * height[i + 1];
  };

  ScannerMotion out;
  out.path_length_m = sweep ? 2 * L : L;
  const double T = out.path_length_m / speed;
  const auto frames = static_cast<std::size_t>(std::floor(T * c.frame_rate_hz)) + 1;
  const double wob = c.wobble_deg * kPi / 180.0;
  Eigen::Matrix3d R0;  // looking down: x_S = x_W, z_S = -z_W
  R0 << 1, 0, 0, 0, -1, 0, 0, 0, -1;
  for (std::size_t k = 0; k < frames; ++k) {
    const double t = static_cast<double>(k) / c.frame_rate_hz;
    const double phi = 2 * kPi * t / T;
    const double x = sweep  ? -0.5 * L * std::cos(phi)
                     : pass ? x0 + speed * t
                            : x0 + L * 0.5 * (1 - std::cos(0.5 * phi));
    const double y = c.wobble_lateral_m * std::sin(3 * phi);
    const double z = heightAt(x) + c.working_distance_m;
    Eigen::Isometry3d T_W_S = Eigen::Isometry3d::Identity();
    T_W_S.linear() = R0 *
                     Eigen::AngleAxisd(wob * std::sin(2 * phi + 0.3), Eigen::Vector3d::UnitX())
                         .toRotationMatrix() *
                     Eigen::AngleAxisd(0.75 * wob * std::sin(3 * phi), Eigen::Vector3d::UnitY())
                         .toRotationMatrix();
    T_W_S.translation() = Eigen::Vector3d(x, y, z);
    out.T_W_S.push_back(T_W_S);
    out.stamp_ns.push_back(static_cast<std::int64_t>(std::llround(t * 1e9)));
  }
  // Tracker 1 behind the start of the path, tracker 2 down the line, both facing +x
  // (000_ffe26f2a8e264b69.txt, Sect. 3.2: tau_2 6 m from tau_1, in tau_1's view).
  const double xT1 = sweep ? -2.5 : x0 - c.long_range_start_m;
  const Eigen::Vector3d eye1(xT1, -0.5, c.tracker_height_m);
  const Eigen::Vector3d target1 =
      sweep ? Eigen::Vector3d(0, 0, heightAt(0) + c.working_distance_m)
            : Eigen::Vector3d(xT1 + 9.0, 0, heightAt(0) + c.working_distance_m);
  out.T_W_T1 = lookAt(eye1, target1);
  out.T_W_T2 = out.T_W_T1;
  out.T_W_T2.translation() = eye1 + Eigen::Vector3d(c.tracker_spacing_m, 1.3, 0);
  if (calibration) {
    // Replace the sweep's path by the calibration path in tracker 1's frame (x right, y down,
    // z forward), eased so that the LED tracks' constant-velocity prediction holds.
    out.T_W_S.clear();
    out.stamp_ns.clear();
    const double Tc = c.calibration_duration_s;
    const auto n_frames = static_cast<std::size_t>(std::floor(Tc * c.frame_rate_hz)) + 1;
    const double tilt = c.calibration_tilt_deg * kPi / 180.0;
    Eigen::Vector3d prev = Eigen::Vector3d::Zero();
    out.path_length_m = 0;
    for (std::size_t k = 0; k < n_frames; ++k) {
      const double t = static_cast<double>(k) / c.frame_rate_hz;
      const double u = t / Tc;
      const double d = c.calibration_near_m +
                       (c.calibration_far_m - c.calibration_near_m) * 0.5 * (1 - std::cos(kPi * u));
      // Across the view from left to right about the middle of the stereo overlap (x = half the
      // baseline, calibration_centre_x_m); near tracker 1 the overlap is narrow (at 1.2 m only
      // about 0.6 m wide at 50 deg and a 0.5 m baseline), so the lateral swing grows with d.
      const double swing = 0.3 * std::max(0.0, d - 0.9);
      const Eigen::Vector3d p_T1(c.calibration_centre_x_m - swing * std::cos(kPi * u),
                                 0.15 * d * std::sin(2 * kPi * u) - 0.05 * d, d);
      Eigen::Isometry3d T_W_S = Eigen::Isometry3d::Identity();
      T_W_S.linear() =
          R0 *
          Eigen::AngleAxisd(tilt * std::sin(2 * kPi * u + 0.3), Eigen::Vector3d::UnitX())
              .toRotationMatrix() *
          Eigen::AngleAxisd(tilt * std::sin(2 * kPi * u + 2.0), Eigen::Vector3d::UnitY())
              .toRotationMatrix() *
          Eigen::AngleAxisd(0.5 * tilt * std::sin(kPi * u), Eigen::Vector3d::UnitZ())
              .toRotationMatrix();
      T_W_S.translation() = out.T_W_T1 * p_T1;
      if (k > 0) out.path_length_m += (T_W_S.translation() - prev).norm();
      prev = T_W_S.translation();
      out.T_W_S.push_back(T_W_S);
      out.stamp_ns.push_back(static_cast<std::int64_t>(std::llround(t * 1e9)));
    }
  }
  return out;
}

}  // namespace adit::tracking::sim
