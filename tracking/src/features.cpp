// Feature generation and 2-D correlation matching (002_520b8a1c6b683a35.txt, Sect. IV-A); see
// features.hpp for the method and what goes beyond the paper.
#include "adit/tracking/features.hpp"

#include <Eigen/SVD>
#include <algorithm>
#include <bit>
#include <cmath>
#include <cstring>
#include <limits>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <string>

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

namespace adit::tracking {

namespace {

static_assert(std::endian::native == std::endian::little,
              "the feature payload is written in host order, which must be little-endian");

constexpr char kMagic[4] = {'A', 'D', 'F', 'T'};
constexpr std::uint32_t kVersion = 1;
constexpr int kMinPatchRadius = 3;
constexpr int kMaxPatchRadius = 15;
constexpr int kMaxImageSide = 1 << 16;
constexpr std::size_t kFeatureFloats = 2 + 3 + 6 + 3;  // px, p, cov (upper), normal

std::uint64_t fnv1a64(const std::uint8_t* data, std::size_t n) {
  std::uint64_t h = 0xcbf29ce484222325ull;
  for (std::size_t i = 0; i < n; ++i) {
    h ^= data[i];
    h *= 0x100000001b3ull;
  }
  return h;
}

Eigen::Matrix3d skew(const Eigen::Vector3d& v) {
  Eigen::Matrix3d m;
  m << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return m;
}

bool measured(const cv::Mat& flags, int x, int y) {
  return flags.at<std::uint8_t>(y, x) == kDisparityMeasured;
}

// FeatureOptions::smooth_depth_steps: the disparity is measured at +-k normal_step_px along
// both image axes for k = 1..steps, and its second difference there stays within
// max_disparity_curvature_px (a plane's disparity is affine in the pixel, so its second
// difference is zero up to noise; a depth edge or a hole is not).
bool smoothDepthAround(const DisparityResult& disparity, int x, int y,
                       const FeatureOptions& options) {
  const cv::Mat& D = disparity.disparity_px;
  const double d0 = D.at<float>(y, x);
  for (int k = 1; k <= options.smooth_depth_steps; ++k) {
    const int r = k * options.normal_step_px;
    if (x - r < 0 || x + r >= D.cols || y - r < 0 || y + r >= D.rows) return false;
    if (!measured(disparity.flags, x - r, y) || !measured(disparity.flags, x + r, y) ||
        !measured(disparity.flags, x, y - r) || !measured(disparity.flags, x, y + r)) {
      return false;
    }
    const double cxx = D.at<float>(y, x - r) + D.at<float>(y, x + r) - 2 * d0;
    const double cyy = D.at<float>(y - r, x) + D.at<float>(y + r, x) - 2 * d0;
    if (std::abs(cxx) > options.max_disparity_curvature_px ||
        std::abs(cyy) > options.max_disparity_curvature_px) {
      return false;
    }
  }
  return true;
}

class Writer {
 public:
  template <class T>
  void put(const T& v) {
    const auto* p = reinterpret_cast<const std::uint8_t*>(&v);
    out_.insert(out_.end(), p, p + sizeof(T));
  }
  void bytes(const std::uint8_t* p, std::size_t n) { out_.insert(out_.end(), p, p + n); }
  std::vector<std::uint8_t>& out() { return out_; }

 private:
  std::vector<std::uint8_t> out_;
};

class Reader {
 public:
  Reader(const std::uint8_t* p, std::size_t n) : p_(p), n_(n) {}
  template <class T>
  bool get(T* v) {
    if (n_ - pos_ < sizeof(T)) return false;
    std::memcpy(v, p_ + pos_, sizeof(T));
    pos_ += sizeof(T);
    return true;
  }
  bool bytes(std::uint8_t* dst, std::size_t n) {
    if (n_ - pos_ < n) return false;
    if (n > 0) std::memcpy(dst, p_ + pos_, n);
    pos_ += n;
    return true;
  }
  std::size_t remaining() const { return n_ - pos_; }

 private:
  const std::uint8_t* p_;
  std::size_t n_;
  std::size_t pos_ = 0;
};

Status dataLoss(const std::string& why) {
  return Status(StatusCode::kDataLoss, "feature payload: " + why, "payload");
}

// Pixel of a point in a rectified camera.
Eigen::Vector2d project(const StereoGeometry& g, const Eigen::Vector3d& p) {
  return {g.fx_px * p.x() / p.z() + g.cx_px, g.fy_px * p.y() / p.z() + g.cy_px};
}

Eigen::Vector3d ray(const StereoGeometry& g, const Eigen::Vector2d& px) {
  return {(px.x() - g.cx_px) / g.fx_px, (px.y() - g.cy_px) / g.fy_px, 1.0};
}

// Disparity at a sub-pixel position: bilinear over the four neighbours when all are measured
// and agree within max_step (a depth edge between them would interpolate across surfaces).
std::optional<double> interpolateDisparity(const DisparityResult& d, const Eigen::Vector2d& px,
                                           double max_step) {
  const int x0 = static_cast<int>(std::floor(px.x()));
  const int y0 = static_cast<int>(std::floor(px.y()));
  if (x0 < 0 || y0 < 0 || x0 + 1 >= d.disparity_px.cols || y0 + 1 >= d.disparity_px.rows) {
    return std::nullopt;
  }
  double v[4];
  int k = 0;
  for (int dy = 0; dy <= 1; ++dy) {
    for (int dx = 0; dx <= 1; ++dx) {
      if (!measured(d.flags, x0 + dx, y0 + dy)) return std::nullopt;
      v[k++] = d.disparity_px.at<float>(y0 + dy, x0 + dx);
    }
  }
  const double lo = std::min({v[0], v[1], v[2], v[3]});
  const double hi = std::max({v[0], v[1], v[2], v[3]});
  if (!(hi - lo <= max_step)) return std::nullopt;
  const double fx = px.x() - x0, fy = px.y() - y0;
  return (1 - fy) * ((1 - fx) * v[0] + fx * v[1]) + fy * ((1 - fx) * v[2] + fx * v[3]);
}

// Bilinear sample of an 8-bit image (the caller keeps (x, y) at least one pixel inside).
inline double sample(const cv::Mat& img, double x, double y) {
  const int x0 = static_cast<int>(std::floor(x)), y0 = static_cast<int>(std::floor(y));
  const double a = x - x0, b = y - y0;
  const std::uint8_t* r0 = img.ptr<std::uint8_t>(y0) + x0;
  const std::uint8_t* r1 = img.ptr<std::uint8_t>(y0 + 1) + x0;
  return (1 - b) * ((1 - a) * r0[0] + a * r0[1]) + b * ((1 - a) * r1[0] + a * r1[1]);
}

}  // namespace

std::optional<double> refineDisparityAt(const cv::Mat& left, const cv::Mat& right,
                                        const Eigen::Vector2d& px, double d0, int radius_px,
                                        double max_step_px) {
  if (left.type() != CV_8UC1 || right.type() != CV_8UC1 || left.size() != right.size() ||
      radius_px < 1 || !px.allFinite() || !std::isfinite(d0)) {
    return std::nullopt;
  }
  const int r = radius_px;
  const int n = (2 * r + 1) * (2 * r + 1);
  const double margin = r + 2.0;
  const auto inside = [&](double x, double y) {
    return x >= margin && y >= margin && x <= left.cols - 1 - margin && y <= left.rows - 1 - margin;
  };
  if (!inside(px.x(), px.y())) return std::nullopt;
  std::vector<double> L(static_cast<std::size_t>(n)), Rv(L.size()), G(L.size());
  double lmean = 0;
  int k = 0;
  for (int j = -r; j <= r; ++j) {
    for (int i = -r; i <= r; ++i) {
      L[static_cast<std::size_t>(k)] = sample(left, px.x() + i, px.y() + j);
      lmean += L[static_cast<std::size_t>(k++)];
    }
  }
  lmean /= n;
  double d = d0;
  for (int it = 0; it < 8; ++it) {
    if (!inside(px.x() - d, px.y())) return std::nullopt;
    double rmean = 0, gmean = 0;
    k = 0;
    for (int j = -r; j <= r; ++j) {
      for (int i = -r; i <= r; ++i) {
        const double x = px.x() + i - d, y = px.y() + j;
        const auto idx = static_cast<std::size_t>(k++);
        Rv[idx] = sample(right, x, y);
        G[idx] = 0.5 * (sample(right, x + 1, y) - sample(right, x - 1, y));
        rmean += Rv[idx];
        gmean += G[idx];
      }
    }
    rmean /= n;
    gmean /= n;
    // Residual e = (L - mean L) - (R(x - d) - mean R); de/dd = +(g - mean g).
    double jtj = 0, jte = 0;
    for (std::size_t q = 0; q < L.size(); ++q) {
      const double e = (L[q] - lmean) - (Rv[q] - rmean);
      const double g = G[q] - gmean;
      jtj += g * g;
      jte += g * e;
    }
    if (jtj < 1e-6 * n) return std::nullopt;  // no horizontal texture
    const double step = -jte / jtj;
    d += step;
    if (std::abs(d - d0) > max_step_px) return std::nullopt;
    if (std::abs(step) < 1e-3) break;
  }
  return d;
}

Status FeatureOptions::validate() const {
  if (grid_cols < 1 || grid_cols > 1000)
    return Status::invalidArgument("grid_cols", "in [1, 1000]");
  if (grid_rows < 1 || grid_rows > 1000)
    return Status::invalidArgument("grid_rows", "in [1, 1000]");
  if (features_per_cell < 1) return Status::invalidArgument("features_per_cell", "must be >= 1");
  if (min_distance_px < 1) return Status::invalidArgument("min_distance_px", "must be >= 1");
  if (eigen_block_px < 3 || eigen_block_px % 2 == 0 || eigen_block_px > 31) {
    return Status::invalidArgument("eigen_block_px", "odd, in [3, 31]");
  }
  if (!(quality_level >= 0 && quality_level < 1)) {
    return Status::invalidArgument("quality_level", "in [0, 1)");
  }
  if (!(min_eigenvalue >= 0)) return Status::invalidArgument("min_eigenvalue", "must be >= 0");
  if (patch_radius_px < kMinPatchRadius || patch_radius_px > kMaxPatchRadius) {
    return Status::invalidArgument("patch_radius_px", "in [3, 15]");
  }
  if (!(min_depth_m > 0)) return Status::invalidArgument("min_depth_m", "must be positive");
  if (!(max_depth_m > min_depth_m)) {
    return Status::invalidArgument("max_depth_m", "must exceed min_depth_m");
  }
  if (normal_step_px < 1 || normal_step_px > 50) {
    return Status::invalidArgument("normal_step_px", "in [1, 50]");
  }
  if (refine_disparity_radius_px < 0 || refine_disparity_radius_px > 15) {
    return Status::invalidArgument("refine_disparity_radius_px", "in [0, 15]");
  }
  if (smooth_depth_steps < 0 || smooth_depth_steps > 4) {
    return Status::invalidArgument("smooth_depth_steps", "in [0, 4] (0 = off)");
  }
  if (!(max_disparity_curvature_px > 0)) {
    return Status::invalidArgument("max_disparity_curvature_px", "must be positive");
  }
  return Status::ok();
}

Status MatchOptions::validate() const {
  if (template_radius_px < 2 || template_radius_px >= kMaxPatchRadius) {
    return Status::invalidArgument("template_radius_px", "in [2, 14]");
  }
  if (!(window_sigmas > 0)) return Status::invalidArgument("window_sigmas", "must be positive");
  if (!(min_window_px >= 1)) return Status::invalidArgument("min_window_px", "must be >= 1");
  if (!(max_window_px >= min_window_px) || max_window_px > 500) {
    return Status::invalidArgument("max_window_px", "in [min_window_px, 500]");
  }
  if (!(min_score > -1 && min_score <= 1))
    return Status::invalidArgument("min_score", "in (-1, 1]");
  if (!(uniqueness_margin >= 0)) return Status::invalidArgument("uniqueness_margin", ">= 0");
  if (uniqueness_exclusion_px < 1)
    return Status::invalidArgument("uniqueness_exclusion_px", ">= 1");
  if (!(max_warp_scale >= 1)) return Status::invalidArgument("max_warp_scale", "must be >= 1");
  if (lk_iterations < 0 || lk_iterations > 50) {
    return Status::invalidArgument("lk_iterations", "in [0, 50]");
  }
  if (!(sigma_pixel_px >= 0)) return Status::invalidArgument("sigma_pixel_px", "must be >= 0");
  if (!(max_depth_m > 0)) return Status::invalidArgument("max_depth_m", "must be positive");
  if (!(max_disparity_step_px > 0)) {
    return Status::invalidArgument("max_disparity_step_px", "must be positive");
  }
  if (refine_disparity_radius_px < 0 || refine_disparity_radius_px > 15) {
    return Status::invalidArgument("refine_disparity_radius_px", "in [0, 15]");
  }
  return Status::ok();
}

StatusOr<RigFeatures> detectFeatures(const cv::Mat& image, const DisparityResult& disparity,
                                     const StereoGeometry& geometry, const StereoNoise& noise,
                                     const FeatureOptions& options, std::uint32_t rig,
                                     const cv::Mat* right) {
  if (auto s = options.validate(); !s) return s;
  if (auto s = geometry.validate(); !s) return s;
  if (image.empty() || image.type() != CV_8UC1) {
    return Status::invalidArgument("image", "must be a non-empty CV_8UC1 image");
  }
  if (disparity.disparity_px.size() != image.size() || disparity.flags.size() != image.size() ||
      disparity.disparity_px.type() != CV_32FC1 || disparity.flags.type() != CV_8UC1) {
    return Status::invalidArgument("disparity", "must be CV_32FC1 + CV_8UC1 of the image's size");
  }
  if (right != nullptr && (right->type() != CV_8UC1 || right->size() != image.size())) {
    return Status::invalidArgument("right", "must be CV_8UC1 of the left image's size");
  }
  RigFeatures out;
  out.rig = rig;
  out.patch_radius_px = options.patch_radius_px;
  out.geometry = geometry;
  out.width_px = image.cols;
  out.height_px = image.rows;

  // Shi-Tomasi: the smaller eigenvalue of the structure tensor; local maxima in 3x3.
  cv::Mat eig, dilated;
  cv::cornerMinEigenVal(image, eig, options.eigen_block_px, 3);
  cv::dilate(eig, dilated, cv::Mat());
  double max_eig = 0;
  cv::minMaxLoc(eig, nullptr, &max_eig);
  const float threshold =
      static_cast<float>(std::max(options.min_eigenvalue, options.quality_level * max_eig));

  const int border = std::max(options.patch_radius_px, options.normal_step_px) + 1;
  const int w = image.cols, h = image.rows;
  if (w <= 2 * border || h <= 2 * border) return out;  // nothing fits
  const int gc = options.grid_cols, gr = options.grid_rows;
  struct Candidate {
    float score;
    int x, y;
  };
  std::vector<std::vector<Candidate>> cells(static_cast<std::size_t>(gc * gr));
  for (int y = border; y < h - border; ++y) {
    const float* e = eig.ptr<float>(y);
    const float* dl = dilated.ptr<float>(y);
    const std::uint8_t* f = disparity.flags.ptr<std::uint8_t>(y);
    const float* d = disparity.disparity_px.ptr<float>(y);
    const int cy = std::min(gr - 1, y * gr / h);
    for (int x = border; x < w - border; ++x) {
      if (e[x] < threshold || e[x] < dl[x] || f[x] != kDisparityMeasured) continue;
      if (!(d[x] + geometry.doffs_px > 0)) continue;
      const double z = geometry.fx_px * geometry.baseline_m / (d[x] + geometry.doffs_px);
      if (z < options.min_depth_m || z > options.max_depth_m) continue;
      const int cx = std::min(gc - 1, x * gc / w);
      cells[static_cast<std::size_t>(cy * gc + cx)].push_back({e[x], x, y});
    }
  }
  const int side = out.patchSide();
  const int min_d2 = options.min_distance_px * options.min_distance_px;
  const int s = options.normal_step_px;
  const auto point = [&](int x, int y) {
    return triangulateStereo(x, y, disparity.disparity_px.at<float>(y, x), geometry);
  };
  for (auto& cell : cells) {
    std::sort(cell.begin(), cell.end(), [](const Candidate& a, const Candidate& b) {
      return a.score > b.score || (a.score == b.score && (a.y < b.y || (a.y == b.y && a.x < b.x)));
    });
    std::vector<Candidate> kept;
    for (const Candidate& c : cell) {
      if (static_cast<int>(kept.size()) >= options.features_per_cell) break;
      bool far = true;
      for (const Candidate& k : kept) {
        const int dx = k.x - c.x, dy = k.y - c.y;
        if (dx * dx + dy * dy < min_d2) {
          far = false;
          break;
        }
      }
      if (!far) continue;
      double dpx = disparity.disparity_px.at<float>(c.y, c.x);
      if (!smoothDepthAround(disparity, c.x, c.y, options)) continue;
      if (right != nullptr && options.refine_disparity_radius_px > 0) {
        const auto refined = refineDisparityAt(image, *right, Eigen::Vector2d(c.x, c.y), dpx,
                                               options.refine_disparity_radius_px);
        if (!refined || !(*refined + geometry.doffs_px > 0)) continue;
        dpx = *refined;
      }
      kept.push_back(c);
      const Eigen::Vector3d p = triangulateStereo(c.x, c.y, dpx, geometry);
      const Eigen::Matrix3d cov = stereoPointCovariance(c.x, c.y, dpx, geometry, noise);
      // The local plane from the frame's own depth: the cross product of the horizontal and
      // vertical point differences; fronto-parallel to the ray without depth there.
      Eigen::Vector3d n = -p.normalized();
      if (measured(disparity.flags, c.x - s, c.y) && measured(disparity.flags, c.x + s, c.y) &&
          measured(disparity.flags, c.x, c.y - s) && measured(disparity.flags, c.x, c.y + s)) {
        const Eigen::Vector3d du = point(c.x + s, c.y) - point(c.x - s, c.y);
        const Eigen::Vector3d dv = point(c.x, c.y + s) - point(c.x, c.y - s);
        Eigen::Vector3d m = du.cross(dv);
        // Accept only a plausible plane: not seen within ~6 degrees of edge-on.
        if (m.norm() > 0) {
          m.normalize();
          if (m.dot(p) > 0) m = -m;
          if (-m.dot(p.normalized()) > 0.1) n = m;
        }
      }
      Feature f;
      f.px = Eigen::Vector2f(static_cast<float>(c.x), static_cast<float>(c.y));
      f.p_Cr = p.cast<float>();
      f.cov_Cr = cov.cast<float>();
      f.normal_Cr = n.cast<float>();
      out.features.push_back(f);
      const std::size_t at = out.patches.size();
      out.patches.resize(at + static_cast<std::size_t>(side * side));
      for (int r = 0; r < side; ++r) {
        const std::uint8_t* src = image.ptr<std::uint8_t>(c.y - options.patch_radius_px + r) + c.x -
                                  options.patch_radius_px;
        std::memcpy(out.patches.data() + at + static_cast<std::size_t>(r * side), src,
                    static_cast<std::size_t>(side));
      }
    }
  }
  return out;
}

std::vector<std::uint8_t> serializeFeatures(const FrameFeatures& features) {
  Writer w;
  w.bytes(reinterpret_cast<const std::uint8_t*>(kMagic), 4);
  w.put(kVersion);
  w.put(static_cast<std::uint32_t>(features.rigs.size()));
  for (const RigFeatures& r : features.rigs) {
    w.put(r.rig);
    w.put(static_cast<std::int32_t>(r.patch_radius_px));
    w.put(static_cast<std::int32_t>(r.width_px));
    w.put(static_cast<std::int32_t>(r.height_px));
    for (double v : {r.geometry.fx_px, r.geometry.fy_px, r.geometry.cx_px, r.geometry.cy_px,
                     r.geometry.baseline_m, r.geometry.doffs_px}) {
      w.put(v);
    }
    w.put(static_cast<std::uint32_t>(r.features.size()));
    for (const Feature& f : r.features) {
      const float v[kFeatureFloats] = {
          f.px.x(),       f.px.y(),        f.p_Cr.x(),      f.p_Cr.y(),     f.p_Cr.z(),
          f.cov_Cr(0, 0), f.cov_Cr(0, 1),  f.cov_Cr(0, 2),  f.cov_Cr(1, 1), f.cov_Cr(1, 2),
          f.cov_Cr(2, 2), f.normal_Cr.x(), f.normal_Cr.y(), f.normal_Cr.z()};
      for (float x : v) w.put(x);
    }
    w.bytes(r.patches.data(), r.patches.size());
  }
  const std::uint64_t sum = fnv1a64(w.out().data(), w.out().size());
  w.put(sum);
  return std::move(w.out());
}

StatusOr<FrameFeatures> deserializeFeatures(std::span<const std::uint8_t> bytes) {
  if (bytes.size() < 4 + 4 + 4 + 8)
    return dataLoss("truncated (" + std::to_string(bytes.size()) + " bytes)");
  if (std::memcmp(bytes.data(), kMagic, 4) != 0) return dataLoss("wrong magic");
  std::uint64_t stored = 0;
  std::memcpy(&stored, bytes.data() + bytes.size() - 8, 8);
  if (stored != fnv1a64(bytes.data(), bytes.size() - 8)) return dataLoss("checksum mismatch");
  Reader in(bytes.data() + 4, bytes.size() - 4 - 8);
  std::uint32_t version = 0, rigs = 0;
  if (!in.get(&version) || !in.get(&rigs)) return dataLoss("truncated header");
  if (version != kVersion) return dataLoss("unknown version " + std::to_string(version));
  if (rigs > 1024) return dataLoss("implausible rig count");
  FrameFeatures out;
  for (std::uint32_t k = 0; k < rigs; ++k) {
    RigFeatures r;
    std::int32_t radius = 0, w = 0, h = 0;
    double g[6];
    std::uint32_t n = 0;
    if (!in.get(&r.rig) || !in.get(&radius) || !in.get(&w) || !in.get(&h)) {
      return dataLoss("truncated rig header");
    }
    for (double& v : g) {
      if (!in.get(&v)) return dataLoss("truncated rig geometry");
      if (!std::isfinite(v)) return dataLoss("non-finite geometry");
    }
    if (!in.get(&n)) return dataLoss("truncated feature count");
    if (radius < kMinPatchRadius || radius > kMaxPatchRadius) return dataLoss("bad patch radius");
    if (w <= 0 || h <= 0 || w > kMaxImageSide || h > kMaxImageSide) return dataLoss("bad size");
    r.patch_radius_px = radius;
    r.width_px = w;
    r.height_px = h;
    r.geometry = {g[0], g[1], g[2], g[3], g[4], g[5]};
    const std::size_t side = static_cast<std::size_t>(2 * radius + 1);
    const std::size_t per = kFeatureFloats * sizeof(float) + side * side;
    if (n > in.remaining() / per) return dataLoss("feature count exceeds the data");
    r.features.resize(n);
    for (Feature& f : r.features) {
      float v[kFeatureFloats];
      for (float& x : v) {
        if (!in.get(&x)) return dataLoss("truncated feature");
        if (!std::isfinite(x)) return dataLoss("non-finite feature value");
      }
      f.px = {v[0], v[1]};
      f.p_Cr = {v[2], v[3], v[4]};
      f.cov_Cr << v[5], v[6], v[7], v[6], v[8], v[9], v[7], v[9], v[10];
      f.normal_Cr = {v[11], v[12], v[13]};
    }
    r.patches.resize(static_cast<std::size_t>(n) * side * side);
    if (!in.bytes(r.patches.data(), r.patches.size())) return dataLoss("truncated patches");
    out.rigs.push_back(std::move(r));
  }
  if (in.remaining() != 0) return dataLoss("trailing bytes");
  return out;
}

std::optional<CorrelationPeak> correlate(const cv::Mat& image, const cv::Mat& templ,
                                         const Eigen::Vector2d& centre_px, int radius_px,
                                         const MatchOptions& options) {
  if (image.empty() || templ.empty() || templ.rows != templ.cols || templ.rows % 2 == 0 ||
      radius_px < 1 || !centre_px.allFinite()) {
    return std::nullopt;
  }
  const int half = templ.rows / 2;
  const long icx = std::lround(centre_px.x()), icy = std::lround(centre_px.y());
  const long x0 = icx - radius_px - half, y0 = icy - radius_px - half;
  const int side = 2 * (radius_px + half) + 1;
  if (x0 < 0 || y0 < 0 || x0 + side > image.cols || y0 + side > image.rows) return std::nullopt;
  cv::Mat roi = image(cv::Rect(static_cast<int>(x0), static_cast<int>(y0), side, side));
  cv::Mat t = templ;
  if (roi.depth() != CV_32F) roi.convertTo(roi, CV_32F);
  if (t.depth() != CV_32F) t.convertTo(t, CV_32F);
  // A flat template has no defined NCC: OpenCV would return 1 everywhere.
  cv::Scalar mean, stddev;
  cv::meanStdDev(t, mean, stddev);
  if (stddev[0] < 1e-3) return std::nullopt;
  cv::Mat result;
  cv::matchTemplate(roi, t, result, cv::TM_CCOEFF_NORMED);
  cv::Point best;
  double best_score = 0;
  cv::minMaxLoc(result, nullptr, &best_score, nullptr, &best);
  if (!(best_score >= options.min_score)) return std::nullopt;
  const int n = result.cols;
  // The peak on the window border: the true peak may lie outside; no parabola either.
  if (best.x == 0 || best.y == 0 || best.x == n - 1 || best.y == n - 1) return std::nullopt;
  // Uniqueness: the best other local maximum (3x3) away from the peak. Not simply the best
  // value away from the peak: on smooth texture the main peak's own flanks would count.
  double second = -1;
  for (int y = 0; y < n; ++y) {
    const float* r = result.ptr<float>(y);
    for (int x = 0; x < n; ++x) {
      if (std::max(std::abs(x - best.x), std::abs(y - best.y)) <= options.uniqueness_exclusion_px) {
        continue;
      }
      const float v = r[x];
      if (v <= second) continue;
      bool local_max = true;
      for (int dy = -1; dy <= 1 && local_max; ++dy) {
        for (int dx = -1; dx <= 1; ++dx) {
          const int xx = x + dx, yy = y + dy;
          if ((dx == 0 && dy == 0) || xx < 0 || yy < 0 || xx >= n || yy >= n) continue;
          if (result.at<float>(yy, xx) > v) {
            local_max = false;
            break;
          }
        }
      }
      if (local_max) second = v;
    }
  }
  if (best_score - second < options.uniqueness_margin) return std::nullopt;
  const auto parabola = [](double l, double c, double r) {
    const double den = l - 2 * c + r;
    if (!(den < 0)) return 0.0;
    return std::clamp(0.5 * (l - r) / den, -0.5, 0.5);
  };
  const double ox = parabola(result.at<float>(best.y, best.x - 1), result.at<float>(best.y, best.x),
                             result.at<float>(best.y, best.x + 1));
  const double oy = parabola(result.at<float>(best.y - 1, best.x), result.at<float>(best.y, best.x),
                             result.at<float>(best.y + 1, best.x));
  CorrelationPeak peak;
  peak.px = {static_cast<double>(icx - radius_px + best.x) + ox,
             static_cast<double>(icy - radius_px + best.y) + oy};
  peak.score = best_score;
  peak.second_score = second;
  // The parabola through the NCC peak is biased towards whole pixels (up to ~0.2 px on
  // smooth texture). Lucas-Kanade on the template then finds the sub-pixel translation:
  // minimise sum (I(x + p) - a T(x) - b)^2 (gain a and offset b solved in closed form per
  // step), keeping the parabola's answer when it does not converge within half a pixel.
  if (options.lk_iterations > 0) {
    const cv::Mat& img = roi;  // CV_32F, the window with the template's margin
    const int side_t = t.rows;
    // p in ROI coordinates of the template's top-left corner.
    Eigen::Vector2d p(best.x + ox, best.y + oy);
    const Eigen::Vector2d p0 = p;
    const auto at = [&](double x, double y) {
      const int x0 = static_cast<int>(std::floor(x)), y0 = static_cast<int>(std::floor(y));
      const double a = x - x0, b = y - y0;
      const float* r0 = img.ptr<float>(y0) + x0;
      const float* r1 = img.ptr<float>(y0 + 1) + x0;
      return (1 - b) * ((1 - a) * r0[0] + a * r0[1]) + b * ((1 - a) * r1[0] + a * r1[1]);
    };
    bool ok = true;
    for (int it = 0; it < options.lk_iterations && ok; ++it) {
      if (p.x() < 1 || p.y() < 1 || p.x() + side_t + 1 > img.cols - 1 ||
          p.y() + side_t + 1 > img.rows - 1) {
        ok = false;
        break;
      }
      // Gain and offset by linear regression of I(x + p) on T.
      double st = 0, si = 0, stt = 0, sti = 0;
      const int nt = side_t * side_t;
      for (int j = 0; j < side_t; ++j) {
        const float* tr = t.ptr<float>(j);
        for (int i = 0; i < side_t; ++i) {
          const double iv = at(p.x() + i, p.y() + j);
          st += tr[i];
          si += iv;
          stt += static_cast<double>(tr[i]) * tr[i];
          sti += tr[i] * iv;
        }
      }
      const double var_t = stt - st * st / nt;
      if (!(var_t > 0)) {
        ok = false;
        break;
      }
      const double gain = (sti - st * si / nt) / var_t;
      const double offset = (si - gain * st) / nt;
      Eigen::Matrix2d H = Eigen::Matrix2d::Zero();
      Eigen::Vector2d g = Eigen::Vector2d::Zero();
      for (int j = 0; j < side_t; ++j) {
        const float* tr = t.ptr<float>(j);
        for (int i = 0; i < side_t; ++i) {
          const double x = p.x() + i, y = p.y() + j;
          const double e = at(x, y) - gain * tr[i] - offset;
          const Eigen::Vector2d J(0.5 * (at(x + 1, y) - at(x - 1, y)),
                                  0.5 * (at(x, y + 1) - at(x, y - 1)));
          H += J * J.transpose();
          g += J * e;
        }
      }
      if (!(H.determinant() > 1e-9)) {
        ok = false;
        break;
      }
      const Eigen::Vector2d step = -H.ldlt().solve(g);
      p += step;
      if ((p - p0).cwiseAbs().maxCoeff() > 0.5) {
        ok = false;
        break;
      }
      if (step.norm() < 1e-3) break;
    }
    if (ok) {
      peak.px = {static_cast<double>(x0) + p.x() + half, static_cast<double>(y0) + p.y() + half};
    }
  }
  return peak;
}

StatusOr<std::vector<FeatureMatch>> matchFeatures(
    const FrameFeatures& reference, std::span<const Eigen::Isometry3d> ref_T_B_Cr,
    std::span<const MatchTarget> targets, const Eigen::Isometry3d& T_Br_B,
    const PoseCovariance6d& C_Br_B, const StereoNoise& noise, const MatchOptions& options,
    MatchStatistics* statistics) {
  if (auto s = options.validate(); !s) return s;
  for (std::size_t k = 0; k < targets.size(); ++k) {
    const MatchTarget& t = targets[k];
    const std::string field = "targets[" + std::to_string(k) + "]";
    if (t.image == nullptr || t.disparity == nullptr || t.image->type() != CV_8UC1 ||
        t.image->empty() || t.disparity->disparity_px.size() != t.image->size() ||
        t.disparity->flags.size() != t.image->size()) {
      return Status::invalidArgument(field, "needs a CV_8UC1 image and its disparity");
    }
    if (auto s = t.geometry.validate(); !s) return Status::invalidArgument(field, s.message());
  }
  for (const RigFeatures& r : reference.rigs) {
    if (r.rig >= ref_T_B_Cr.size()) {
      return Status::invalidArgument("ref_T_B_Cr",
                                     "no pose for reference rig " + std::to_string(r.rig));
    }
    if (r.patch_radius_px <= options.template_radius_px) {
      return Status::invalidArgument("reference", "patches smaller than the template");
    }
    if (r.patches.size() !=
        r.features.size() * static_cast<std::size_t>(r.patchSide() * r.patchSide())) {
      return Status::invalidArgument("reference", "patch bytes do not match the features");
    }
  }
  MatchStatistics stats;
  std::vector<FeatureMatch> matches;
  std::vector<cv::Mat> images(targets.size());
  std::vector<Eigen::Isometry3d> T_Ct_B(targets.size());
  for (std::size_t k = 0; k < targets.size(); ++k) {
    const cv::Mat* f = targets[k].image_f32;
    if (f != nullptr && f->type() == CV_32FC1 && f->size() == targets[k].image->size()) {
      images[k] = *f;  // shares the caller's buffer
    } else {
      targets[k].image->convertTo(images[k], CV_32F);
    }
    T_Ct_B[k] = targets[k].T_B_Cr.inverse();
  }
  const Eigen::Matrix3d R = T_Br_B.linear();
  const Eigen::Vector3d t = T_Br_B.translation();
  const Eigen::Isometry3d T_B_Br = T_Br_B.inverse();
  const int tr = options.template_radius_px;
  const int tside = 2 * tr + 1;

  // Every reference feature is matched on its own (in parallel: the correlation is most of
  // the cost after the per-rig stereo, and it would otherwise run on one core); the results
  // are gathered in the reference's order, so the output does not depend on the scheduling.
  struct Job {
    std::size_t rig = 0, i = 0;  // reference.rigs[rig].features[i]
    bool predicted = false;      // counted in predicted_inside
    bool windowed = false;       // window is counted in mean_window_px
    bool correlated = false;
    double window = 0;
    std::optional<FeatureMatch> match;  // with depth
  };
  std::vector<Job> jobs;
  for (std::size_t r = 0; r < reference.rigs.size(); ++r)
    for (std::size_t i = 0; i < reference.rigs[r].features.size(); ++i) {
      Job job;
      job.rig = r;
      job.i = i;
      jobs.push_back(job);
    }
  const auto matchOne = [&](Job& job) {
    const RigFeatures& rf = reference.rigs[job.rig];
    const std::size_t i = job.i;
    const Eigen::Isometry3d& T_Br_Cr = ref_T_B_Cr[rf.rig];
    const Eigen::Isometry3d T_Cr_Br = T_Br_Cr.inverse();
    const int pr = rf.patch_radius_px;
    const int pside = rf.patchSide();
    cv::Mat patch_f, templ(tside, tside, CV_32F);
    const Feature& f = rf.features[i];
    const Eigen::Vector3d p_Br = T_Br_Cr * f.p_Cr.cast<double>();
    const Eigen::Matrix3d cov_Br =
        T_Br_Cr.linear() * f.cov_Cr.cast<double>() * T_Br_Cr.linear().transpose();
    const Eigen::Vector3d n_Br = T_Br_Cr.linear() * f.normal_Cr.cast<double>();
    const Eigen::Vector3d p_B = T_B_Br * p_Br;
    // The target where the prediction is farthest inside the image.
    int best_k = -1;
    double best_margin = 0;
    Eigen::Vector2d best_px;
    Eigen::Vector3d best_p;
    for (std::size_t k = 0; k < targets.size(); ++k) {
      const Eigen::Vector3d p = T_Ct_B[k] * p_B;
      if (p.z() < 0.1) continue;
      const Eigen::Vector2d px = project(targets[k].geometry, p);
      const double margin = std::min({px.x(), px.y(), targets[k].image->cols - 1 - px.x(),
                                      targets[k].image->rows - 1 - px.y()});
      if (margin > tr + 1 && margin > best_margin) {
        best_margin = margin;
        best_k = static_cast<int>(k);
        best_px = px;
        best_p = p;
      }
    }
    if (best_k < 0) return;
    job.predicted = true;
    const MatchTarget& target = targets[static_cast<std::size_t>(best_k)];
    const Eigen::Isometry3d& T_Ct = T_Ct_B[static_cast<std::size_t>(best_k)];
    const StereoGeometry& g = target.geometry;

    // Predicted pixel covariance: d p_B / d xi = [-R^T, R^T [p_Br - t]x] for the left
    // perturbation xi of T_Br_B (absolute_orientation.hpp), then into Ct and the pinhole.
    Eigen::Matrix<double, 3, 6> J_B;
    J_B.leftCols<3>() = -R.transpose();
    J_B.rightCols<3>() = R.transpose() * skew(p_Br - t);
    const Eigen::Matrix<double, 3, 6> J_C = T_Ct.linear() * J_B;
    const Eigen::Matrix3d R_CtBr = T_Ct.linear() * R.transpose();
    const Eigen::Matrix3d cov_C =
        J_C * C_Br_B * J_C.transpose() + R_CtBr * cov_Br * R_CtBr.transpose();
    Eigen::Matrix<double, 2, 3> J_p;
    const double z = best_p.z();
    J_p << g.fx_px / z, 0, -g.fx_px * best_p.x() / (z * z), 0, g.fy_px / z,
        -g.fy_px * best_p.y() / (z * z);
    Eigen::Matrix2d cov_px = J_p * cov_C * J_p.transpose();
    cov_px += options.sigma_pixel_px * options.sigma_pixel_px * Eigen::Matrix2d::Identity();
    // Largest eigenvalue of the symmetric 2x2 (closed form).
    const double ha = 0.5 * (cov_px(0, 0) + cov_px(1, 1));
    const double hd = 0.5 * (cov_px(0, 0) - cov_px(1, 1));
    const double lambda_max = ha + std::sqrt(hd * hd + cov_px(0, 1) * cov_px(0, 1));
    const double sigma_max = std::sqrt(std::max(0.0, lambda_max));
    const double window =
        std::clamp(options.window_sigmas * sigma_max, options.min_window_px, options.max_window_px);

    // The template: the reference patch warped by the affine part of the plane-induced
    // homography (new pixel offsets -> reference pixel offsets), or its centre crop.
    cv::Mat patch8(pside, pside, CV_8U, const_cast<std::uint8_t*>(rf.patch(i)));
    patch8.convertTo(patch_f, CV_32F);
    if (options.warp) {
      const Eigen::Isometry3d T_Cref_Ct = T_Cr_Br * T_Br_B * target.T_B_Cr;
      const Eigen::Vector3d P = best_p;
      Eigen::Vector3d N = (T_Ct.linear() * R.transpose()) * n_Br;
      const auto refPixel = [&](const Eigen::Vector2d& q, const Eigen::Vector3d& normal,
                                Eigen::Vector2d* out) {
        const Eigen::Vector3d r = ray(g, q);
        const double den = normal.dot(r);
        if (std::abs(den) < 1e-9) return false;
        const Eigen::Vector3d X = (normal.dot(P) / den) * r;
        const Eigen::Vector3d X_ref = T_Cref_Ct * X;
        if (X_ref.z() < 0.05) return false;
        *out = project(rf.geometry, X_ref);
        return true;
      };
      Eigen::Vector2d c0, cu, cvv;
      bool ok = refPixel(best_px, N, &c0) && refPixel(best_px + Eigen::Vector2d(1, 0), N, &cu) &&
                refPixel(best_px + Eigen::Vector2d(0, 1), N, &cvv);
      // Grazing view of the plane in the new frame: use the fronto-parallel plane.
      if (!ok || std::abs(N.dot(P.normalized())) < 0.1) {
        N = -P.normalized();
        ok = refPixel(best_px, N, &c0) && refPixel(best_px + Eigen::Vector2d(1, 0), N, &cu) &&
             refPixel(best_px + Eigen::Vector2d(0, 1), N, &cvv);
      }
      if (!ok) return;
      Eigen::Matrix2d A;
      A.col(0) = cu - c0;
      A.col(1) = cvv - c0;
      const Eigen::JacobiSVD<Eigen::Matrix2d> svd(A);
      const double smax = svd.singularValues()(0), smin = svd.singularValues()(1);
      if (!(smax <= options.max_warp_scale && smin >= 1.0 / options.max_warp_scale)) return;
      // Every template pixel must sample inside the stored patch (bilinear: one pixel inside).
      const double reach = (A.cwiseAbs() * Eigen::Vector2d(tr, tr)).maxCoeff();
      if (reach > pr - 1) return;
      const cv::Matx23d M(A(0, 0), A(0, 1), pr - (A(0, 0) + A(0, 1)) * tr, A(1, 0), A(1, 1),
                          pr - (A(1, 0) + A(1, 1)) * tr);
      cv::warpAffine(patch_f, templ, M, templ.size(), cv::INTER_LINEAR | cv::WARP_INVERSE_MAP,
                     cv::BORDER_REPLICATE);
    } else {
      patch_f(cv::Rect(pr - tr, pr - tr, tside, tside)).copyTo(templ);
    }
    const auto peak = correlate(images[static_cast<std::size_t>(best_k)], templ, best_px,
                                static_cast<int>(std::ceil(window)), options);
    job.window = window;
    job.windowed = true;
    if (!peak) return;
    job.correlated = true;
    auto d = interpolateDisparity(*target.disparity, peak->px, options.max_disparity_step_px);
    if (d && target.right != nullptr && options.refine_disparity_radius_px > 0) {
      d = refineDisparityAt(*target.image, *target.right, peak->px, *d,
                            options.refine_disparity_radius_px);
    }
    if (!d || !(*d + g.doffs_px > 0)) return;
    const Eigen::Vector3d p_new = triangulateStereo(peak->px.x(), peak->px.y(), *d, g);
    if (p_new.z() > options.max_depth_m) return;
    const Eigen::Matrix3d cov_new = stereoPointCovariance(peak->px.x(), peak->px.y(), *d, g, noise);
    FeatureMatch m;
    m.ref_rig = rf.rig;
    m.new_rig = target.rig;
    m.ref_index = i;
    m.predicted_px = best_px;
    m.px = peak->px;
    m.window_px = window;
    m.score = peak->score;
    m.p_ref_B = p_Br;
    m.cov_ref_B = cov_Br;
    m.p_new_B = target.T_B_Cr * p_new;
    m.cov_new_B = target.T_B_Cr.linear() * cov_new * target.T_B_Cr.linear().transpose();
    job.match = m;
  };
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, jobs.size(), 8),
                    [&](const tbb::blocked_range<std::size_t>& range) {
                      for (std::size_t j = range.begin(); j != range.end(); ++j) matchOne(jobs[j]);
                    });
  double window_sum = 0;
  std::size_t window_n = 0;
  for (Job& job : jobs) {
    if (job.predicted) ++stats.predicted_inside;
    if (job.windowed) {
      window_sum += job.window;
      ++window_n;
    }
    if (job.correlated) ++stats.correlated;
    if (job.match) {
      ++stats.with_depth;
      matches.push_back(std::move(*job.match));
    }
  }
  stats.mean_window_px = window_n > 0 ? window_sum / static_cast<double>(window_n) : 0.0;
  if (statistics != nullptr) *statistics = stats;
  return matches;
}

}  // namespace adit::tracking
