#include "adit/tracking/sources/sim/renderer.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <limits>

#include "scene_internal.hpp"

namespace adit::tracking::sim {

namespace {

constexpr int kPacket = internal::kLanes;  // rtcIntersect16

std::uint64_t splitmix64(std::uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

std::uint64_t hashString(const std::string& s) {
  std::uint64_t h = 1469598103934665603ull;  // FNV-1a
  for (unsigned char c : s) h = (h ^ c) * 1099511628211ull;
  return h;
}

// Approximately standard normal from one 64-bit hash: the sum of four 16-bit uniforms
// (Irwin-Hall, n = 4: mean 2, variance 1/3), rescaled. Tails end at +-3.46 sigma, which is
// harmless for read noise and keeps the per-pixel cost at one hash.
float gaussianFromHash(std::uint64_t h) {
  constexpr float kInv = 1.f / 65536.f;
  const float s = static_cast<float>(h & 0xFFFF) + static_cast<float>((h >> 16) & 0xFFFF) +
                  static_cast<float>((h >> 32) & 0xFFFF) + static_cast<float>((h >> 48) & 0xFFFF);
  return (s * kInv + 2.f * kInv - 2.f) * 1.7320508f;
}

bool sameIntrinsics(const CameraModel& a, const CameraModel& b) {
  return a.width_px == b.width_px && a.height_px == b.height_px && a.fx_px == b.fx_px &&
         a.fy_px == b.fy_px && a.cx_px == b.cx_px && a.cy_px == b.cy_px &&
         a.distortion.k1 == b.distortion.k1 && a.distortion.k2 == b.distortion.k2 &&
         a.distortion.p1 == b.distortion.p1 && a.distortion.p2 == b.distortion.p2 &&
         a.distortion.k3 == b.distortion.k3;
}

Status validatePose(const Eigen::Isometry3d& T, const char* field) {
  const Eigen::Matrix3d R = T.linear();
  if (!R.allFinite() || !T.translation().allFinite() ||
      (R.transpose() * R - Eigen::Matrix3d::Identity()).norm() > 1e-6 || R.determinant() < 0) {
    return Status::invalidArgument(field, "must be a finite rigid transform");
  }
  return Status::ok();
}

}  // namespace

// Normalised ray directions (x, y) with z = 1 in C for every pixel and sub-sample, sample-major
// within a pixel: index ((v * width + u) * n2 + s).
struct Renderer::RayTable {
  CameraModel camera;
  int n = 1;
  int centre_sample = 0;
  std::vector<float> x, y;
};

Renderer::Renderer(std::shared_ptr<const Scene> scene, RenderConfig config)
    : scene_(std::move(scene)), config_(config) {}

std::shared_ptr<const Renderer::RayTable> Renderer::rayTable(const CameraModel& camera,
                                                             int supersampling) const {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    for (const auto& t : tables_) {
      if (t->n == supersampling && sameIntrinsics(t->camera, camera)) return t;
    }
  }
  auto table = std::make_shared<RayTable>();
  table->camera = camera;
  const int n = supersampling;
  table->n = n;
  // The sub-sample nearest the pixel centre (exactly the centre for odd n).
  table->centre_sample = (n / 2) * n + (n / 2);
  const int w = camera.width_px, h = camera.height_px, n2 = n * n;
  const auto count =
      static_cast<std::size_t>(w) * static_cast<std::size_t>(h) * static_cast<std::size_t>(n2);
  table->x.resize(count);
  table->y.resize(count);
  tbb::parallel_for(tbb::blocked_range<int>(0, h, 4), [&](const tbb::blocked_range<int>& rows) {
    for (int v = rows.begin(); v < rows.end(); ++v) {
      for (int u = 0; u < w; ++u) {
        for (int s = 0; s < n2; ++s) {
          const double du = (s % n + 0.5) / n - 0.5, dv = (s / n + 0.5) / n - 0.5;
          const Eigen::Vector3d ray = camera.backproject({u + du, v + dv});
          const std::size_t i = (static_cast<std::size_t>(v) * static_cast<std::size_t>(w) +
                                 static_cast<std::size_t>(u)) *
                                    static_cast<std::size_t>(n2) +
                                static_cast<std::size_t>(s);
          table->x[i] = static_cast<float>(ray.x());
          table->y[i] = static_cast<float>(ray.y());
        }
      }
    }
  });
  std::lock_guard<std::mutex> lock(mutex_);
  if (tables_.size() >= 8) tables_.erase(tables_.begin());
  tables_.push_back(table);
  return table;
}

StatusOr<RenderOutput> Renderer::render(const CameraModel& camera, const Eigen::Isometry3d& T_W_C,
                                        std::uint64_t seed, const Eigen::Vector3d* light_W) const {
  if (auto s = camera.validate(); !s) return s;
  if (auto s = validatePose(T_W_C, "T_W_C"); !s) return s;
  if (light_W && !light_W->allFinite()) {
    return Status::invalidArgument("light_W", "not finite");
  }
  const RenderConfig cfg = config_;
  if (cfg.supersampling < 1 || cfg.supersampling > 8) {
    return Status::invalidArgument("supersampling", "must be in [1, 8]");
  }
  const auto table = rayTable(camera, cfg.supersampling);
  const int w = camera.width_px, h = camera.height_px;
  const int n2 = cfg.supersampling * cfg.supersampling;
  RenderOutput out;
  out.image.create(h, w, CV_8UC1);
  if (cfg.want_depth) out.depth_m.create(h, w, CV_32FC1);
  if (cfg.want_points) out.points_W.create(h, w, CV_32FC3);

  const Scene::Impl& impl = scene_->impl();
  const SceneDescription& desc = scene_->description();
  const Eigen::Matrix3f R = T_W_C.linear().cast<float>();
  const Eigen::Vector3f o = T_W_C.translation().cast<float>();
  const Eigen::Vector3d o_d = T_W_C.translation();
  const bool light_at_camera = light_W == nullptr;
  const Eigen::Vector3f lo = light_at_camera ? o : light_W->cast<float>();
  const float gain = static_cast<float>(cfg.exposure * cfg.light_dn_at_1m);
  const float ambient = static_cast<float>(cfg.ambient_dn);
  const float noise_dn = static_cast<float>(cfg.read_noise_dn);
  const auto tfar = static_cast<float>(cfg.max_range_m);
  const std::uint64_t stream = splitmix64(seed ^ hashString(camera.name));
  const auto num_meshes = static_cast<unsigned>(desc.meshes.size());
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float inv_n2 = 1.f / static_cast<float>(n2);
  // Angle subtended by one (sub-)pixel at the centre, for texture band-limiting.
  const auto pixel_angle =
      static_cast<float>(1.0 / (std::min(camera.fx_px, camera.fy_px) * cfg.supersampling));

  tbb::parallel_for(tbb::blocked_range<int>(0, h, 2), [&](const tbb::blocked_range<int>& rows) {
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
    alignas(64) int valid[kPacket];
    alignas(64) RTCRayHit16 rh;
    thread_local std::vector<float> accum;  // one row; reused across frames
    accum.resize(static_cast<std::size_t>(w));
    for (int v = rows.begin(); v < rows.end(); ++v) {
      std::fill(accum.begin(), accum.end(), 0.f);
      for (int s = 0; s < n2; ++s) {
        for (int u0 = 0; u0 < w; u0 += kPacket) {
          for (int l = 0; l < kPacket; ++l) {
            const int u = std::min(u0 + l, w - 1);
            valid[l] = u0 + l < w ? -1 : 0;
            const std::size_t i = (static_cast<std::size_t>(v) * static_cast<std::size_t>(w) +
                                   static_cast<std::size_t>(u)) *
                                      static_cast<std::size_t>(n2) +
                                  static_cast<std::size_t>(s);
            const float x = table->x[i], y = table->y[i];
            rh.ray.org_x[l] = o.x();
            rh.ray.org_y[l] = o.y();
            rh.ray.org_z[l] = o.z();
            rh.ray.dir_x[l] = R(0, 0) * x + R(0, 1) * y + R(0, 2);
            rh.ray.dir_y[l] = R(1, 0) * x + R(1, 1) * y + R(1, 2);
            rh.ray.dir_z[l] = R(2, 0) * x + R(2, 1) * y + R(2, 2);
            rh.ray.tnear[l] = 0;
            rh.ray.tfar[l] = tfar;
            rh.ray.time[l] = 0;
            rh.ray.mask[l] = 0xFFFFFFFFu;
            rh.ray.id[l] = 0;
            rh.ray.flags[l] = 0;
            rh.hit.geomID[l] = RTC_INVALID_GEOMETRY_ID;
            rh.hit.instID[0][l] = RTC_INVALID_GEOMETRY_ID;
          }
          rtcIntersect16(valid, impl.scene, &ctx, &rh);
          const int lanes = std::min(kPacket, w - u0);
          // Geometry of the whole packet in branch-free loops (vectorised): hit mask, |cos| of
          // incidence, 1 / r^2, the ray length per unit t.
          alignas(64) float hit_[kPacket], cos_[kPacket], inv_r2_[kPacket], dlen_[kPacket];
          for (int l = 0; l < kPacket; ++l) {
            const bool h = rh.hit.geomID[l] != RTC_INVALID_GEOMETRY_ID;
            const float dx = rh.ray.dir_x[l], dy = rh.ray.dir_y[l], dz = rh.ray.dir_z[l];
            const float nx = h ? rh.hit.Ng_x[l] : 0.f, ny = h ? rh.hit.Ng_y[l] : 0.f,
                        nz = h ? rh.hit.Ng_z[l] : 1.f;
            const float t = h ? rh.ray.tfar[l] : 1.f;
            const float d2 = dx * dx + dy * dy + dz * dz;
            const float n2 = nx * nx + ny * ny + nz * nz;
            // From the hit point to the light (the camera centre o when light_at_camera).
            const float qx = lo.x() - (o.x() + t * dx), qy = lo.y() - (o.y() + t * dy),
                        qz = lo.z() - (o.z() + t * dz);
            const float q2 = light_at_camera ? t * t * d2 : qx * qx + qy * qy + qz * qz;
            const float ndq =
                light_at_camera ? t * (nx * dx + ny * dy + nz * dz) : nx * qx + ny * qy + nz * qz;
            hit_[l] = h ? 1.f : 0.f;
            cos_[l] = std::abs(ndq) / std::sqrt(std::max(q2 * n2, 1e-12f));
            inv_r2_[l] = 1.f / std::max(q2, 1e-6f);
            dlen_[l] = std::sqrt(d2);
          }
          // Albedo of the whole packet: noise textures in one vectorised call.
          alignas(64) float nx_[kPacket], ny_[kPacket], nz_[kPacket], gain_[kPacket],
              noise_[kPacket], albedo_[kPacket];
          alignas(64) std::uint32_t seed_[kPacket];
          alignas(64) int octaves_[kPacket];
          const Material* mats[kPacket];
          bool any_noise = false;
          for (int l = 0; l < kPacket; ++l) {
            mats[l] = nullptr;
            nx_[l] = ny_[l] = nz_[l] = 0.f;
            gain_[l] = 0.5f;
            seed_[l] = 0;
            octaves_[l] = 0;
            albedo_[l] = 0.f;
            if (l >= lanes || hit_[l] == 0.f) continue;
            const unsigned g = rh.hit.geomID[l];
            const Material& mat = g == impl.primitive_geom_id
                                      ? desc.primitives[rh.hit.primID[l]].material
                                      : desc.meshes[g].material;
            mats[l] = &mat;
            if (mat.kind == Material::Kind::kNoise) {
              const float t = rh.ray.tfar[l];
              const auto inv = static_cast<float>(1.0 / mat.wavelength_m);
              nx_[l] = (o.x() + t * rh.ray.dir_x[l]) * inv;
              ny_[l] = (o.y() + t * rh.ray.dir_y[l]) * inv;
              nz_[l] = (o.z() + t * rh.ray.dir_z[l]) * inv;
              gain_[l] = static_cast<float>(mat.roughness);
              seed_[l] = mat.texture_seed;
              // Band-limit the texture to the pixel (no aliasing, and cheaper far away): keep
              // octaves whose wavelength spans at least two footprints of the (sub-)pixel.
              // Octave k has wavelength 2^-k (in units of the material's wavelength).
              const float footprint_wl = t * dlen_[l] * pixel_angle / std::max(cos_[l], 0.2f) * inv;
              // keep = 1 + floor(log2(1 / (2 footprint))), from the float's exponent bits.
              const float x = 0.5f / std::max(footprint_wl, 1e-30f);
              std::uint32_t bits;
              std::memcpy(&bits, &x, sizeof(bits));
              const int log2x = static_cast<int>((bits >> 23) & 0xFFu) - 127;
              octaves_[l] = std::clamp(1 + log2x, 1, std::max(1, mat.octaves));
              any_noise = true;
            }
          }
          if (any_noise) internal::fbmLanes(nx_, ny_, nz_, seed_, gain_, octaves_, noise_);
          for (int l = 0; l < lanes; ++l) {
            const Material* mat = mats[l];
            if (!mat) continue;
            if (mat->kind == Material::Kind::kNoise) {
              albedo_[l] = std::clamp(static_cast<float>(mat->albedo) *
                                          (1.f + static_cast<float>(mat->contrast) * noise_[l]),
                                      0.f, 1.f);
            } else if (mat->kind == Material::Kind::kUniform) {
              albedo_[l] = static_cast<float>(mat->albedo);
            } else if (rh.hit.geomID[l] != impl.primitive_geom_id) {
              albedo_[l] = static_cast<float>(mat->albedo);  // chessboards are primitives only
            } else {
              const float t = rh.ray.tfar[l];
              const Eigen::Vector3d p_W =
                  o_d + static_cast<double>(t) *
                            Eigen::Vector3d(rh.ray.dir_x[l], rh.ray.dir_y[l], rh.ray.dir_z[l]);
              albedo_[l] = static_cast<float>(
                  scene_->albedoAt(static_cast<int>(num_meshes + rh.hit.primID[l]), p_W));
            }
          }
          alignas(64) float dn_[kPacket];
          for (int l = 0; l < kPacket; ++l) {
            dn_[l] = ambient + gain * albedo_[l] * cos_[l] * inv_r2_[l];  // albedo 0: no hit
          }
          for (int l = 0; l < lanes; ++l) {
            const int u = u0 + l;
            const float dn = dn_[l];
            if (s == table->centre_sample) {
              const bool hit = hit_[l] != 0.f;
              const float t = rh.ray.tfar[l];
              if (cfg.want_depth) out.depth_m.at<float>(v, u) = hit ? t : 0.f;
              if (cfg.want_points) {
                if (hit) {
                  const Eigen::Vector3d p_W =
                      o_d + static_cast<double>(t) *
                                Eigen::Vector3d(rh.ray.dir_x[l], rh.ray.dir_y[l], rh.ray.dir_z[l]);
                  out.points_W.at<cv::Vec3f>(v, u) =
                      cv::Vec3f(static_cast<float>(p_W.x()), static_cast<float>(p_W.y()),
                                static_cast<float>(p_W.z()));
                } else {
                  out.points_W.at<cv::Vec3f>(v, u) = cv::Vec3f(nan, nan, nan);
                }
              }
            }
            accum[static_cast<std::size_t>(u)] += dn;
          }
        }
      }
      auto* row = out.image.ptr<std::uint8_t>(v);
      for (int u = 0; u < w; ++u) {
        float dn = accum[static_cast<std::size_t>(u)] * inv_n2;
        if (noise_dn > 0) {
          const std::uint64_t pixel =
              static_cast<std::uint64_t>(v) * static_cast<std::uint64_t>(w) +
              static_cast<std::uint64_t>(u);
          dn += noise_dn * gaussianFromHash(splitmix64(stream ^ (pixel * 0xD6E8FEB86659FD93ull)));
        }
        row[u] = static_cast<std::uint8_t>(std::clamp(dn, 0.f, 255.f) + 0.5f);  // round
      }
    }
  });
  return out;
}

StatusOr<std::pair<RenderOutput, RenderOutput>> Renderer::renderStereo(
    const StereoRig& rig, const Eigen::Isometry3d& T_W_L, std::uint64_t seed) const {
  if (auto s = rig.validate(); !s) return s;
  // One light for both images: the rig's lamp midway between the camera centres.
  const Eigen::Isometry3d T_W_R = T_W_L * rig.T_L_R;
  const Eigen::Vector3d light_W = 0.5 * (T_W_L.translation() + T_W_R.translation());
  auto left = render(rig.left, T_W_L, seed, &light_W);
  if (!left) return left.status();
  auto right = render(rig.right, T_W_R, splitmix64(seed ^ 0x52494748544e4f49ull), &light_W);
  if (!right) return right.status();
  return std::make_pair(std::move(*left), std::move(*right));
}

// --- Auto exposure ---------------------------------------------------------------------------

Status AutoExposureConfig::validate() const {
  if (!(percentile > 0 && percentile < 1)) {
    return Status::invalidArgument("auto_exposure.percentile", "must be in (0, 1)");
  }
  if (!(target_dn >= 1 && target_dn < 255)) {
    return Status::invalidArgument("auto_exposure.target_dn", "must be in [1, 255)");
  }
  if (!(max_step > 1 && std::isfinite(max_step))) {
    return Status::invalidArgument("auto_exposure.max_step", "must be finite and > 1");
  }
  if (!(min_exposure > 0 && max_exposure >= min_exposure && std::isfinite(max_exposure))) {
    return Status::invalidArgument("auto_exposure.min_exposure",
                                   "need 0 < min_exposure <= max_exposure, finite");
  }
  return {};
}

AutoExposure::AutoExposure(AutoExposureConfig config, double initial_exposure)
    : config_(config), exposure_(initial_exposure) {}

bool AutoExposure::update(const cv::Mat& image) {
  if (!config_.enabled || image.empty() || image.type() != CV_8UC1) return true;
  std::array<std::size_t, 256> histogram{};
  for (int v = 0; v < image.rows; ++v) {
    const auto* row = image.ptr<std::uint8_t>(v);
    for (int u = 0; u < image.cols; ++u) ++histogram[row[u]];
  }
  const auto total = static_cast<double>(image.total());
  const double rank = config_.percentile * total;
  std::size_t below = 0;
  int dn = 255;
  for (int i = 0; i < 256; ++i) {
    below += histogram[static_cast<std::size_t>(i)];
    if (static_cast<double>(below) >= rank) {
      dn = i;
      break;
    }
  }
  // A burnt-out quantile (254, 255) only says "too bright": take the largest step down.
  const double ratio = dn >= 254 ? 1.0 / config_.max_step
                                 : std::clamp(config_.target_dn / std::max(dn, 1),
                                              1.0 / config_.max_step, config_.max_step);
  const double next = std::clamp(exposure_ * ratio, config_.min_exposure, config_.max_exposure);
  const bool settled = std::abs(next / exposure_ - 1.0) < 0.05;
  exposure_ = next;
  return settled;
}

StatusOr<std::pair<RenderOutput, RenderOutput>> renderStereoMetered(
    Renderer& renderer, const RenderConfig& base, AutoExposure& exposure, const StereoRig& rig,
    const Eigen::Isometry3d& T_W_L, std::uint64_t seed, bool* settled) {
  RenderConfig config = base;
  config.exposure = exposure.exposure();
  renderer.setConfig(config);
  auto images = renderer.renderStereo(rig, T_W_L, seed);
  if (!images) return images.status();
  const bool s = exposure.update(images->first.image);
  if (settled) *settled = s;
  return images;
}

Status settleExposure(Renderer& renderer, const RenderConfig& base, AutoExposure& exposure,
                      const StereoRig& rig, const Eigen::Isometry3d& T_W_L, std::uint64_t seed,
                      int max_renders) {
  bool settled = false;
  for (int i = 0; i < max_renders && !settled; ++i) {
    auto images = renderStereoMetered(renderer, base, exposure, rig, T_W_L, seed, &settled);
    if (!images) return images.status();
  }
  return Status::ok();
}

// --- Calibration error injection ----------------------------------------------------------

CameraModel perturbCamera(const CameraModel& truth, const CalibrationErrorConfig& c,
                          std::mt19937_64& rng) {
  std::normal_distribution<double> n01(0.0, 1.0);
  CameraModel m = truth;
  const double f = 1 + c.focal_rel_sigma * n01(rng);
  m.fx_px *= f;
  m.fy_px *= f;
  m.cx_px += c.principal_px_sigma * n01(rng);
  m.cy_px += c.principal_px_sigma * n01(rng);
  m.distortion.k1 += c.k1_sigma * n01(rng);
  m.distortion.k2 += c.k2_sigma * n01(rng);
  return m;
}

StereoRig perturbRig(const StereoRig& truth, const CalibrationErrorConfig& c,
                     std::mt19937_64& rng) {
  std::normal_distribution<double> n01(0.0, 1.0);
  StereoRig r = truth;
  r.left = perturbCamera(truth.left, c, rng);
  r.right = perturbCamera(truth.right, c, rng);
  const double s = c.rig_rotation_deg_sigma * M_PI / 180.0;
  const Eigen::Vector3d aa(s * n01(rng), s * n01(rng), s * n01(rng));
  const Eigen::Vector3d dt(c.rig_translation_m_sigma * n01(rng),
                           c.rig_translation_m_sigma * n01(rng),
                           c.rig_translation_m_sigma * n01(rng));
  Eigen::Isometry3d D = Eigen::Isometry3d::Identity();
  if (aa.norm() > 0) D.linear() = Eigen::AngleAxisd(aa.norm(), aa.normalized()).toRotationMatrix();
  D.translation() = dt;
  r.T_L_R = truth.T_L_R * D;
  return r;
}

}  // namespace adit::tracking::sim
