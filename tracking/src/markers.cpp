#include "adit/tracking/markers.hpp"

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <opencv2/imgproc.hpp>
#include <string>
#include <utility>

namespace adit::tracking {

const char* blobRejectReasonName(BlobRejectReason reason) {
  switch (reason) {
    case BlobRejectReason::kTooSmall:
      return "too_small";
    case BlobRejectReason::kTooLarge:
      return "too_large";
    case BlobRejectReason::kAtBorder:
      return "at_border";
    case BlobRejectReason::kElongated:
      return "elongated";
    case BlobRejectReason::kCount:
      break;
  }
  return "unknown";
}

Status BlobOptions::validate() const {
  if (!std::isfinite(threshold_sigma) || threshold_sigma <= 0) {
    return Status::invalidArgument("threshold_sigma", "must be positive");
  }
  if (!std::isfinite(min_above_background_dn) || min_above_background_dn < 0) {
    return Status::invalidArgument("min_above_background_dn", "must be >= 0");
  }
  if (min_area_px < 1) return Status::invalidArgument("min_area_px", "must be >= 1");
  if (max_area_px < min_area_px) {
    return Status::invalidArgument("max_area_px", "must be >= min_area_px");
  }
  if (!std::isfinite(max_elongation) || max_elongation < 1) {
    return Status::invalidArgument("max_elongation", "must be >= 1");
  }
  if (window_margin_px < 0 || window_margin_px > 50) {
    return Status::invalidArgument("window_margin_px", "must be in [0, 50]");
  }
  if (!std::isfinite(saturation_level) || saturation_level < 0) {
    return Status::invalidArgument("saturation_level", "must be >= 0 (0 = full scale)");
  }
  return Status::ok();
}

namespace {

double pixel(const cv::Mat& img, int v, int u) {
  return img.depth() == CV_8U ? static_cast<double>(img.at<std::uint8_t>(v, u))
                              : static_cast<double>(img.at<std::uint16_t>(v, u));
}

// Median and MAD from the image histogram (exact for integer images).
std::pair<double, double> medianMad(const cv::Mat& img) {
  const std::size_t bins = img.depth() == CV_8U ? 256 : 65536;
  std::vector<std::size_t> hist(bins, 0);
  for (int v = 0; v < img.rows; ++v) {
    for (int u = 0; u < img.cols; ++u) ++hist[static_cast<std::size_t>(pixel(img, v, u))];
  }
  const std::size_t n = static_cast<std::size_t>(img.rows) * static_cast<std::size_t>(img.cols);
  const auto quantile = [&](const std::vector<std::size_t>& h) {
    std::size_t acc = 0;
    for (std::size_t b = 0; b < h.size(); ++b) {
      acc += h[b];
      if (2 * acc >= n) return static_cast<double>(b);
    }
    return static_cast<double>(h.size() - 1);
  };
  const double med = quantile(hist);
  std::vector<std::size_t> dev(bins, 0);
  const auto m = static_cast<std::size_t>(med);
  for (std::size_t b = 0; b < bins; ++b) dev[b > m ? b - m : m - b] += hist[b];
  return {med, quantile(dev)};
}

}  // namespace

StatusOr<BlobDetection> detectBlobs(const cv::Mat& image, const BlobOptions& options) {
  if (image.empty()) return Status::invalidArgument("image", "is empty");
  if (image.type() != CV_8UC1 && image.type() != CV_16UC1) {
    return Status::invalidArgument("image", "must be CV_8UC1 or CV_16UC1");
  }
  if (Status s = options.validate(); !s) return s;
  const double full_scale = image.depth() == CV_8U ? 255.0 : 65535.0;
  const double sat_level = options.saturation_level > 0 ? options.saturation_level : full_scale;

  BlobDetection out;
  const auto [med, mad] = medianMad(image);
  out.background_dn = med;
  out.noise_dn = std::max(1.4826 * mad, 1.0 / std::sqrt(12.0));
  out.threshold_dn =
      med + std::max(options.min_above_background_dn, options.threshold_sigma * out.noise_dn);

  cv::Mat mask(image.size(), CV_8UC1);
  for (int v = 0; v < image.rows; ++v) {
    auto* m = mask.ptr<std::uint8_t>(v);
    for (int u = 0; u < image.cols; ++u) m[u] = pixel(image, v, u) > out.threshold_dn ? 255 : 0;
  }
  cv::Mat labels, stats, centroids;
  const int n = cv::connectedComponentsWithStats(mask, labels, stats, centroids, 8, CV_32S);
  const auto reject = [&](BlobRejectReason r) { ++out.rejected[static_cast<std::size_t>(r)]; };
  for (int l = 1; l < n; ++l) {
    const int x = stats.at<int>(l, cv::CC_STAT_LEFT), y = stats.at<int>(l, cv::CC_STAT_TOP);
    const int w = stats.at<int>(l, cv::CC_STAT_WIDTH), h = stats.at<int>(l, cv::CC_STAT_HEIGHT);
    const int area = stats.at<int>(l, cv::CC_STAT_AREA);
    if (area < options.min_area_px) {
      reject(BlobRejectReason::kTooSmall);
      continue;
    }
    if (area > options.max_area_px) {
      reject(BlobRejectReason::kTooLarge);
      continue;
    }
    if (x == 0 || y == 0 || x + w == image.cols || y + h == image.rows) {
      reject(BlobRejectReason::kAtBorder);
      continue;
    }
    const int u0 = std::max(0, x - options.window_margin_px);
    const int v0 = std::max(0, y - options.window_margin_px);
    const int u1 = std::min(image.cols - 1, x + w - 1 + options.window_margin_px);
    const int v1 = std::min(image.rows - 1, y + h - 1 + options.window_margin_px);
    // Background-subtracted weights, not clipped at zero: clipping would turn the zero-mean
    // noise of the window into a positive weight that pulls the centroid to the window centre.
    double s0 = 0, su = 0, sv = 0, suu = 0, svv = 0, suv = 0, peak = 0;
    bool saturated = false;
    for (int v = v0; v <= v1; ++v) {
      const int* lab = labels.ptr<int>(v);
      for (int u = u0; u <= u1; ++u) {
        if (lab[u] != 0 && lab[u] != l) continue;  // another blob's pixels
        const double raw = pixel(image, v, u);
        if (lab[u] == l) {
          peak = std::max(peak, raw);
          saturated = saturated || raw >= sat_level;
        }
        const double wgt = raw - med;
        s0 += wgt;
        su += wgt * u;
        sv += wgt * v;
        suu += wgt * u * u;
        svv += wgt * v * v;
        suv += wgt * u * v;
      }
    }
    if (!(s0 > 0)) {  // cannot happen for a component above the threshold; be safe
      reject(BlobRejectReason::kTooSmall);
      continue;
    }
    Blob b;
    b.centre_px = {su / s0, sv / s0};
    Eigen::Matrix2d cov;
    cov(0, 0) = suu / s0 - b.centre_px.x() * b.centre_px.x();
    cov(1, 1) = svv / s0 - b.centre_px.y() * b.centre_px.y();
    cov(0, 1) = cov(1, 0) = suv / s0 - b.centre_px.x() * b.centre_px.y();
    Eigen::SelfAdjointEigenSolver<Eigen::Matrix2d> es(cov);
    const double lmin = std::max(es.eigenvalues()(0), 1e-6);
    const double lmax = std::max(es.eigenvalues()(1), 1e-6);
    b.elongation = std::sqrt(lmax / lmin);
    b.sigma_px = std::sqrt(0.5 * (lmin + lmax));
    if (b.elongation > options.max_elongation) {
      reject(BlobRejectReason::kElongated);
      continue;
    }
    b.sum_dn = s0;
    b.peak_dn = peak;
    b.area_px = area;
    b.saturated = saturated;
    out.blobs.push_back(b);
  }
  return out;
}

// ----- Graph matching -----

Status GraphMatchOptions::validate() const {
  if (!std::isfinite(tolerance_m) || tolerance_m <= 0 || tolerance_m > 0.1) {
    return Status::invalidArgument("options.tolerance_m", "must be in (0, 0.1] m");
  }
  if (min_matches < 3) {
    return Status::invalidArgument("options.min_matches", "must be >= 3 (a pose needs 3)");
  }
  return Status::ok();
}

namespace {

Status checkPoints(const std::vector<Eigen::Vector3d>& p, const char* field) {
  if (p.size() < 3) return Status::invalidArgument(field, "needs at least 3 points");
  if (p.size() > 10000) return Status::invalidArgument(field, "more than 10000 points");
  for (const auto& x : p) {
    if (!x.allFinite()) return Status::invalidArgument(field, "has a non-finite point");
  }
  return Status::ok();
}

struct Candidate {
  int obs = 0, ref = 0, score = 0;
};

// Grows a one-to-one correspondence set from `seed` by adding candidates (best score first)
// whose distances to every member agree within tol: the verification of the set is built in.
std::vector<int> grow(const std::vector<Eigen::Vector3d>& obs,
                      const std::vector<Eigen::Vector3d>& ref,
                      const std::vector<Candidate>& candidates,
                      const std::vector<std::pair<int, int>>& seed, double tol) {
  std::vector<int> assign(obs.size(), -1);
  std::vector<char> used(ref.size(), 0);
  std::vector<std::pair<int, int>> members;
  const auto consistent = [&](int h, int i) {
    if (assign[static_cast<std::size_t>(h)] >= 0 || used[static_cast<std::size_t>(i)]) {
      return false;
    }
    for (const auto& [mh, mi] : members) {
      const double d_obs =
          (obs[static_cast<std::size_t>(h)] - obs[static_cast<std::size_t>(mh)]).norm();
      const double d_ref =
          (ref[static_cast<std::size_t>(i)] - ref[static_cast<std::size_t>(mi)]).norm();
      if (std::abs(d_obs - d_ref) > tol) return false;
    }
    return true;
  };
  const auto add = [&](int h, int i) {
    assign[static_cast<std::size_t>(h)] = i;
    used[static_cast<std::size_t>(i)] = 1;
    members.emplace_back(h, i);
  };
  for (const auto& [h, i] : seed) {
    if (!consistent(h, i)) return std::vector<int>(obs.size(), -1);
    add(h, i);
  }
  for (const auto& c : candidates) {
    if (consistent(c.obs, c.ref)) add(c.obs, c.ref);
  }
  return assign;
}

StatusOr<MarkerMatch> finish(const std::vector<Eigen::Vector3d>& obs,
                             const std::vector<Eigen::Vector3d>& ref, std::vector<int> best,
                             const GraphMatchOptions& options) {
  MarkerMatch m;
  m.reference_index = std::move(best);
  for (std::size_t h = 0; h < obs.size(); ++h) {
    if (m.reference_index.empty() || m.reference_index[h] < 0) continue;
    ++m.matched;
    for (std::size_t k = h + 1; k < obs.size(); ++k) {
      if (m.reference_index[k] < 0) continue;
      const double e =
          std::abs((obs[h] - obs[k]).norm() - (ref[static_cast<std::size_t>(m.reference_index[h])] -
                                               ref[static_cast<std::size_t>(m.reference_index[k])])
                                                  .norm());
      m.max_distance_error_m = std::max(m.max_distance_error_m, e);
    }
  }
  if (m.matched < options.min_matches) {
    return Status(StatusCode::kNotFound,
                  "no consistent set of " + std::to_string(options.min_matches) +
                      " markers (best " + std::to_string(m.matched) + ")",
                  "observed_points");
  }
  return m;
}

int count(const std::vector<int>& a) {
  return static_cast<int>(std::count_if(a.begin(), a.end(), [](int x) { return x >= 0; }));
}

}  // namespace

StatusOr<MarkerMatch> matchMarkerGraph(const std::vector<Eigen::Vector3d>& obs,
                                       const std::vector<Eigen::Vector3d>& ref,
                                       const GraphMatchOptions& options) {
  if (Status s = options.validate(); !s) return s;
  if (Status s = checkPoints(obs, "observed_points"); !s) return s;
  if (Status s = checkPoints(ref, "reference_points"); !s) return s;
  const double tol = options.tolerance_m;
  // 000, Algorithm 1, steps 4-5: one sorted row per reference vertex (the KD tree of a row of
  // scalars is a sorted array).
  std::vector<std::vector<double>> rows(ref.size());
  for (std::size_t i = 0; i < ref.size(); ++i) {
    for (std::size_t j = 0; j < ref.size(); ++j) {
      if (j != i) rows[i].push_back((ref[i] - ref[j]).norm());
    }
    std::sort(rows[i].begin(), rows[i].end());
  }
  // Steps 6-10: for every observed row h and reference row i, how many of row h's distances
  // have a nearest neighbour in row i within sigma.
  std::vector<Candidate> candidates;
  for (std::size_t h = 0; h < obs.size(); ++h) {
    for (std::size_t i = 0; i < ref.size(); ++i) {
      int score = 0;
      for (std::size_t k = 0; k < obs.size(); ++k) {
        if (k == h) continue;
        const double d = (obs[h] - obs[k]).norm();
        const auto it = std::lower_bound(rows[i].begin(), rows[i].end(), d - tol);
        if (it != rows[i].end() && *it <= d + tol) ++score;
      }
      // A vertex of a correct set of min_matches agrees in at least min_matches - 1 distances.
      if (score >= options.min_matches - 1) {
        candidates.push_back({static_cast<int>(h), static_cast<int>(i), score});
      }
    }
  }
  std::stable_sort(candidates.begin(), candidates.end(),
                   [](const Candidate& a, const Candidate& b) { return a.score > b.score; });
  // Steps 11-13 and verification: every candidate seeds a consistent set; keep the largest.
  std::vector<int> best;
  int best_n = 0;
  const int most = static_cast<int>(std::min(obs.size(), ref.size()));
  for (const auto& c : candidates) {
    std::vector<int> a = grow(obs, ref, candidates, {{c.obs, c.ref}}, tol);
    const int n = count(a);
    if (n > best_n) {
      best_n = n;
      best = std::move(a);
      if (best_n == most) break;
    }
  }
  return finish(obs, ref, std::move(best), options);
}

// ----- Distance library -----

StatusOr<DistanceLibrary> DistanceLibrary::build(const std::vector<Eigen::Vector3d>& map_points,
                                                 double max_distance_m) {
  if (Status s = checkPoints(map_points, "map_points"); !s) return s;
  if (!std::isfinite(max_distance_m) || max_distance_m < 0) {
    return Status::invalidArgument("max_distance_m", "must be >= 0 (0 = all distances)");
  }
  const double cap = max_distance_m > 0 ? max_distance_m : std::numeric_limits<double>::infinity();
  DistanceLibrary lib;
  lib.map_ = map_points;
  for (std::size_t a = 0; a < map_points.size(); ++a) {
    for (std::size_t b = a + 1; b < map_points.size(); ++b) {
      const double d = (map_points[a] - map_points[b]).norm();
      if (d <= cap) lib.entries_.push_back({d, static_cast<int>(a), static_cast<int>(b)});
    }
  }
  std::sort(lib.entries_.begin(), lib.entries_.end(),
            [](const Entry& x, const Entry& y) { return x.distance_m < y.distance_m; });
  return lib;
}

StatusOr<MarkerMatch> DistanceLibrary::locate(const std::vector<Eigen::Vector3d>& obs,
                                              const GraphMatchOptions& options) const {
  if (Status s = options.validate(); !s) return s;
  if (Status s = checkPoints(obs, "observed_points"); !s) return s;
  const double tol = options.tolerance_m;
  const std::size_t n_map = map_.size();
  // 004, Sect. 4.1, steps (1)-(2): every observed distance is looked up in the sorted library;
  // each hit votes for both assignments of its pair and is a two-marker seed. Steps (3)-(4),
  // checking the other distances of the candidates, is the growth: a marker joins only when its
  // distances to every member agree with the map within epsilon (tolerance_m).
  std::vector<int> votes(obs.size() * n_map, 0);
  std::vector<std::vector<std::pair<int, int>>> seeds;
  for (std::size_t h = 0; h < obs.size(); ++h) {
    for (std::size_t k = h + 1; k < obs.size(); ++k) {
      const double d = (obs[h] - obs[k]).norm();
      auto it = std::lower_bound(entries_.begin(), entries_.end(), d - tol,
                                 [](const Entry& e, double x) { return e.distance_m < x; });
      for (; it != entries_.end() && it->distance_m <= d + tol; ++it) {
        const auto a = static_cast<std::size_t>(it->a), b = static_cast<std::size_t>(it->b);
        ++votes[h * n_map + a];
        ++votes[h * n_map + b];
        ++votes[k * n_map + a];
        ++votes[k * n_map + b];
        const int hi = static_cast<int>(h), ki = static_cast<int>(k);
        seeds.push_back({{hi, it->a}, {ki, it->b}});
        seeds.push_back({{hi, it->b}, {ki, it->a}});
      }
    }
  }
  std::vector<Candidate> candidates;
  for (std::size_t h = 0; h < obs.size(); ++h) {
    for (std::size_t i = 0; i < n_map; ++i) {
      const int v = votes[h * n_map + i];
      if (v >= options.min_matches - 1) {
        candidates.push_back({static_cast<int>(h), static_cast<int>(i), v});
      }
    }
  }
  std::stable_sort(candidates.begin(), candidates.end(),
                   [](const Candidate& a, const Candidate& b) { return a.score > b.score; });
  std::vector<int> best;
  int best_n = 0;
  const int most = static_cast<int>(std::min(obs.size(), n_map));
  for (const auto& seed : seeds) {
    std::vector<int> a = grow(obs, map_, candidates, seed, tol);
    const int n = count(a);
    if (n > best_n) {
      best_n = n;
      best = std::move(a);
      if (best_n == most) break;
    }
  }
  return finish(obs, map_, std::move(best), options);
}

}  // namespace adit::tracking
