#include "adit/tracking/laser_line.hpp"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <limits>

namespace adit::tracking {

namespace {

constexpr double kMadToSigma = 1.4826;

// Narrow-minus-wide Gaussian: 000_ffe26f2a8e264b69.txt, Eq. (7) with the sign flipped so a
// bright stripe is a maximum. Each Gaussian is normalised over its samples so the kernel sums
// to exactly zero (no response to a constant background).
std::vector<double> dogKernel(double sigma1, double sigma2, int& half) {
  half = static_cast<int>(std::ceil(3.0 * sigma1));
  std::vector<double> g1(static_cast<std::size_t>(2 * half + 1));
  std::vector<double> g2(g1.size());
  double s1 = 0, s2 = 0;
  for (int i = -half; i <= half; ++i) {
    const auto k = static_cast<std::size_t>(i + half);
    g1[k] = std::exp(-0.5 * i * i / (sigma1 * sigma1));
    g2[k] = std::exp(-0.5 * i * i / (sigma2 * sigma2));
    s1 += g1[k];
    s2 += g2[k];
  }
  std::vector<double> k(g1.size());
  for (std::size_t i = 0; i < k.size(); ++i) k[i] = g2[i] / s2 - g1[i] / s1;
  return k;
}

int reflect(int i, int n) {
  // BORDER_REFLECT_101, valid for |overshoot| < n.
  if (i < 0) return -i;
  if (i >= n) return 2 * n - 2 - i;
  return i;
}

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  const auto mid = v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2);
  std::nth_element(v.begin(), mid, v.end());
  return *mid;
}

}  // namespace

const char* rejectReasonName(RejectReason reason) {
  switch (reason) {
    case RejectReason::kLowContrast:
      return "low_contrast";
    case RejectReason::kAtBorder:
      return "at_border";
    case RejectReason::kLowIntensity:
      return "low_intensity";
    case RejectReason::kSaturated:
      return "saturated";
    case RejectReason::kTooWide:
      return "too_wide";
    case RejectReason::kAmbiguous:
      return "ambiguous";
    case RejectReason::kBadFit:
      return "bad_fit";
    case RejectReason::kCount:
      break;
  }
  return "unknown";
}

Status LineExtractionOptions::validate() const {
  auto positive = [](double v) { return std::isfinite(v) && v > 0; };
  if (!positive(stripe_width_px) || stripe_width_px < 1.0 || stripe_width_px > 100)
    return Status::invalidArgument("stripe_width_px", "must be in [1, 100]");
  if (!positive(min_snr)) return Status::invalidArgument("min_snr", "must be positive");
  if (!std::isfinite(min_peak_above_background) || min_peak_above_background < 0)
    return Status::invalidArgument("min_peak_above_background", "must be >= 0");
  if (!positive(max_width_px)) return Status::invalidArgument("max_width_px", "must be positive");
  if (!std::isfinite(saturation_level) || saturation_level < 0)
    return Status::invalidArgument("saturation_level", "must be >= 0 (0 = full scale)");
  if (!std::isfinite(max_saturated_px) || max_saturated_px < 0)
    return Status::invalidArgument("max_saturated_px", "must be >= 0");
  if (!std::isfinite(ambiguity_ratio) || ambiguity_ratio <= 0 || ambiguity_ratio > 1)
    return Status::invalidArgument("ambiguity_ratio", "must be in (0, 1]");
  if (parabola_half_window_px < 1 || parabola_half_window_px > 20)
    return Status::invalidArgument("parabola_half_window_px", "must be in [1, 20]");
  if (!std::isfinite(centroid_half_window_px) || centroid_half_window_px < 0)
    return Status::invalidArgument("centroid_half_window_px", "must be >= 0 (0 = automatic)");
  if (row_begin < 0) return Status::invalidArgument("row_begin", "must be >= 0");
  if (row_end < 0 || (row_end != 0 && row_end <= row_begin))
    return Status::invalidArgument("row_end", "must be 0 or > row_begin");
  return Status::ok();
}

RowResult extractRow(const double* row, int width, int row_index, double saturation_level,
                     const LineExtractionOptions& opt) {
  RowResult out;
  const auto n = static_cast<std::size_t>(width);
  if (width < 3) return out;
  const double sigma1 = opt.stripe_width_px;
  const double sigma2 = 0.5 * opt.stripe_width_px;
  int half = 0;
  const std::vector<double> kernel = dogKernel(sigma1, sigma2, half);
  half = std::min(half, width - 1);  // reflect() needs overshoot < width

  // Row noise: MAD of first differences (robust to the few stripe pixels), / sqrt(2) for the
  // difference, floored at the quantisation noise.
  std::vector<double> diffs(n - 1);
  for (std::size_t i = 0; i + 1 < n; ++i) diffs[i] = row[i + 1] - row[i];
  const double med_d = median(diffs);
  for (double& d : diffs) d = std::abs(d - med_d);
  const double sigma_n =
      std::max(kMadToSigma * median(diffs) / std::sqrt(2.0), 1.0 / std::sqrt(12.0));
  double k_norm2 = 0;
  const int kc = static_cast<int>(kernel.size()) / 2;
  for (int j = -half; j <= half; ++j) {
    const double kv = kernel[static_cast<std::size_t>(j + kc)];
    k_norm2 += kv * kv;
  }
  const double sigma_r = sigma_n * std::sqrt(k_norm2);

  // DoG response.
  std::vector<double> resp(n);
  for (int x = 0; x < width; ++x) {
    double acc = 0;
    for (int j = -half; j <= half; ++j)
      acc += kernel[static_cast<std::size_t>(j + kc)] * row[reflect(x + j, width)];
    resp[static_cast<std::size_t>(x)] = acc;
  }
  // Strongest peak (000, Sect. 2.2.1: "the peak with the biggest gray value").
  int peak = 0;
  for (int x = 1; x < width; ++x)
    if (resp[static_cast<std::size_t>(x)] > resp[static_cast<std::size_t>(peak)]) peak = x;
  const double r_peak = resp[static_cast<std::size_t>(peak)];
  LinePoint& p = out.point;
  p.row = row_index;
  p.response = r_peak;
  p.snr = r_peak / sigma_r;
  if (!(r_peak > 0) || p.snr < opt.min_snr) {
    out.reason = RejectReason::kLowContrast;
    return out;
  }
  if (peak == 0 || peak == width - 1) {
    out.reason = RejectReason::kAtBorder;
    return out;
  }
  // Raw peak near the DoG peak and the background (median of the row).
  p.background_dn = median(std::vector<double>(row, row + width));
  int raw_peak = peak;
  for (int x = std::max(0, peak - 2); x <= std::min(width - 1, peak + 2); ++x)
    if (row[x] > row[raw_peak]) raw_peak = x;
  p.peak_dn = row[raw_peak];
  const double contrast = p.peak_dn - p.background_dn;
  if (contrast < opt.min_peak_above_background) {
    out.reason = RejectReason::kLowIntensity;
    return out;
  }
  // Saturation within the kernel support around the peak (a flare is a wide saturated area; a
  // bright stripe with a short saturated top -- 000's trapezoid -- is still fine).
  int saturated = 0;
  for (int x = std::max(0, peak - half); x <= std::min(width - 1, peak + half); ++x)
    if (row[x] >= saturation_level) ++saturated;
  if (saturated > opt.max_saturated_px) {
    out.reason = RejectReason::kSaturated;
    return out;
  }
  // FWHM of the raw profile above background, linear interpolation at the half level.
  const double half_level = p.background_dn + 0.5 * contrast;
  double left_cross = -1, right_cross = -1;
  for (int x = raw_peak; x > 0; --x) {
    if (row[x - 1] < half_level) {
      left_cross = (x - 1) + (half_level - row[x - 1]) / (row[x] - row[x - 1]);
      break;
    }
  }
  for (int x = raw_peak; x + 1 < width; ++x) {
    if (row[x + 1] < half_level) {
      right_cross = x + (row[x] - half_level) / (row[x] - row[x + 1]);
      break;
    }
  }
  if (left_cross < 0 || right_cross < 0) {
    out.reason = RejectReason::kTooWide;
    return out;
  }
  p.width_px = right_cross - left_cross;
  if (p.width_px > opt.max_width_px) {
    out.reason = RejectReason::kTooWide;
    return out;
  }
  // Second peak: the largest local maximum of the response outside the kernel support.
  double second = 0;
  for (int x = 1; x + 1 < width; ++x) {
    if (std::abs(x - peak) <= half) continue;
    const double r = resp[static_cast<std::size_t>(x)];
    if (r > second && r >= resp[static_cast<std::size_t>(x - 1)] &&
        r >= resp[static_cast<std::size_t>(x + 1)])
      second = r;
  }
  if (second >= opt.ambiguity_ratio * r_peak) {
    out.reason = RejectReason::kAmbiguous;
    return out;
  }

  if (opt.method == LineMethod::kDogParabola) {
    // Least-squares parabola y = a + b t + c t^2 (t = x - peak) over the window (000, Sect.
    // 2.2.1); the vertex -b / (2c) is the centre.
    const int k = std::min({opt.parabola_half_window_px, peak, width - 1 - peak});
    Eigen::Matrix3d AtA = Eigen::Matrix3d::Zero();
    Eigen::Vector3d Atb = Eigen::Vector3d::Zero();
    for (int t = -k; t <= k; ++t) {
      const Eigen::Vector3d a(1.0, t, double(t) * t);
      AtA += a * a.transpose();
      Atb += a * resp[static_cast<std::size_t>(peak + t)];
    }
    const Eigen::Matrix3d AtA_inv = AtA.inverse();
    const Eigen::Vector3d coef = AtA_inv * Atb;
    const double b = coef(1), c = coef(2);
    if (!(c < 0)) {
      out.reason = RejectReason::kBadFit;
      return out;
    }
    const double offset = -b / (2.0 * c);
    if (std::abs(offset) > 1.0) {
      out.reason = RejectReason::kBadFit;
      return out;
    }
    p.col_px = peak + offset;
    // d(offset)/db = -1/(2c); at the vertex d(offset)/dc = b/(2c^2) is small and neglected.
    const double sigma_b = sigma_r * std::sqrt(AtA_inv(1, 1));
    p.sigma_px = sigma_b / (2.0 * std::abs(c));
  } else {
    // Gray-weight centroid (004_eb51918cca1b8cdd.txt, Sect. 3.2) of the background-subtracted
    // intensities; the window is re-centred on the estimate with fractional edge weights.
    const double h =
        opt.centroid_half_window_px > 0 ? opt.centroid_half_window_px : 1.2 * opt.stripe_width_px;
    double c = raw_peak;
    double sw = 0, sxx = 0;
    for (int it = 0; it < 6; ++it) {
      double swx = 0;
      sw = 0;
      const int lo = std::max(0, static_cast<int>(std::floor(c - h - 0.5)));
      const int hi = std::min(width - 1, static_cast<int>(std::ceil(c + h + 0.5)));
      for (int x = lo; x <= hi; ++x) {
        const double f = std::clamp(h + 0.5 - std::abs(x - c), 0.0, 1.0);
        const double w = f * std::max(row[x] - p.background_dn, 0.0);
        sw += w;
        swx += w * x;
      }
      if (!(sw > 0)) break;
      c = swx / sw;
    }
    if (!(sw > 0) || std::abs(c - raw_peak) > 2.0) {
      out.reason = RejectReason::kBadFit;
      return out;
    }
    const int lo = std::max(0, static_cast<int>(std::floor(c - h - 0.5)));
    const int hi = std::min(width - 1, static_cast<int>(std::ceil(c + h + 0.5)));
    sxx = 0;
    for (int x = lo; x <= hi; ++x) {
      const double f = std::clamp(h + 0.5 - std::abs(x - c), 0.0, 1.0);
      sxx += f * f * (x - c) * (x - c);
    }
    p.col_px = c;
    p.sigma_px = sigma_n * std::sqrt(sxx) / sw;
  }
  out.found = true;
  return out;
}

StatusOr<LineExtractionResult> extractLaserLine(const cv::Mat& image,
                                                const LineExtractionOptions& options) {
  if (Status s = options.validate(); !s) return s;
  if (image.empty()) return Status::invalidArgument("image", "is empty");
  if (image.type() != CV_8UC1 && image.type() != CV_16UC1)
    return Status::invalidArgument("image", "must be CV_8UC1 or CV_16UC1");
  if (image.cols < 3) return Status::invalidArgument("image", "needs at least 3 columns");
  const int row_end = options.row_end == 0 ? image.rows : options.row_end;
  if (row_end > image.rows) return Status::invalidArgument("row_end", "beyond the image height");
  if (options.row_begin >= image.rows)
    return Status::invalidArgument("row_begin", "beyond the image height");
  const double full_scale = image.type() == CV_8UC1 ? 255.0 : 65535.0;
  const double sat = options.saturation_level > 0 ? options.saturation_level : full_scale;
  LineExtractionResult out;
  std::vector<double> buf(static_cast<std::size_t>(image.cols));
  for (int r = options.row_begin; r < row_end; ++r) {
    if (image.type() == CV_8UC1) {
      const auto* src = image.ptr<std::uint8_t>(r);
      for (int c = 0; c < image.cols; ++c) buf[static_cast<std::size_t>(c)] = src[c];
    } else {
      const auto* src = image.ptr<std::uint16_t>(r);
      for (int c = 0; c < image.cols; ++c) buf[static_cast<std::size_t>(c)] = src[c];
    }
    ++out.rows_processed;
    RowResult rr = extractRow(buf.data(), image.cols, r, sat, options);
    if (rr.found)
      out.points.push_back(rr.point);
    else
      ++out.rejected[static_cast<std::size_t>(rr.reason)];
  }
  return out;
}

std::vector<Eigen::Vector2d> rectifyPoints(const CameraModel& camera, const Eigen::Matrix3d& R_rect,
                                           const Eigen::Matrix<double, 3, 4>& P_rect,
                                           const std::vector<Eigen::Vector2d>& raw_px) {
  std::vector<Eigen::Vector2d> out;
  out.reserve(raw_px.size());
  const Eigen::Matrix3d KR = P_rect.leftCols<3>() * R_rect;
  for (const Eigen::Vector2d& px : raw_px) {
    const Eigen::Vector3d h = KR * camera.backproject(px);
    out.emplace_back(h.x() / h.z(), h.y() / h.z());
  }
  return out;
}

Status TriangulationOptions::validate() const {
  if (!std::isfinite(max_row_gap_px) || max_row_gap_px <= 0)
    return Status::invalidArgument("max_row_gap_px", "must be positive");
  if (!std::isfinite(max_reprojection_px) || max_reprojection_px <= 0)
    return Status::invalidArgument("max_reprojection_px", "must be positive");
  if (!std::isfinite(min_depth_m) || min_depth_m < 0)
    return Status::invalidArgument("min_depth_m", "must be >= 0");
  return Status::ok();
}

namespace {

// Midpoint of the shortest segment between the two rays (003, Sect. 3.3: "the best 3D location
// that serves as an intersection of the pixel rays ... in the least-squares sense").
bool midpoint(const StereoRig& rig, const Eigen::Vector2d& l_px, const Eigen::Vector2d& r_px,
              Eigen::Vector3d& p_L) {
  const Eigen::Vector3d d1 = rig.left.backproject(l_px).normalized();
  const Eigen::Vector3d d2 = (rig.T_L_R.linear() * rig.right.backproject(r_px)).normalized();
  const Eigen::Vector3d o2 = rig.T_L_R.translation();
  // Minimise |s d1 - (o2 + t d2)|^2.
  const double a = d1.dot(d1), b = d1.dot(d2), c = d2.dot(d2);
  const double d = d1.dot(o2), e = d2.dot(o2);
  const double den = a * c - b * b;
  if (!(den > 1e-12)) return false;
  const double s = (d * c - b * e) / den;
  const double t = (b * d - a * e) / den;
  p_L = 0.5 * (s * d1 + o2 + t * d2);
  return std::isfinite(p_L.x()) && std::isfinite(p_L.y()) && std::isfinite(p_L.z());
}

}  // namespace

StatusOr<TriangulationResult> triangulateCorrespondences(
    const StereoRig& rig, const std::vector<StereoCorrespondence>& pairs,
    const TriangulationOptions& options) {
  if (Status s = rig.validate(); !s) return s;
  if (Status s = options.validate(); !s) return s;
  TriangulationResult out;
  const Eigen::Isometry3d T_R_L = rig.T_L_R.inverse();
  for (std::size_t i = 0; i < pairs.size(); ++i) {
    const StereoCorrespondence& c = pairs[i];
    if (!c.left_px.allFinite() || !c.right_px.allFinite() || !std::isfinite(c.left_sigma_px) ||
        !std::isfinite(c.right_sigma_px) || c.left_sigma_px < 0 || c.right_sigma_px < 0)
      return Status::invalidArgument("pairs[" + std::to_string(i) + "]",
                                     "pixels and sigmas must be finite, sigmas >= 0");
    Eigen::Vector3d p_L;
    if (!midpoint(rig, c.left_px, c.right_px, p_L)) {
      ++out.rejected_depth;
      continue;
    }
    const Eigen::Vector3d p_R = T_R_L * p_L;
    if (p_L.z() < options.min_depth_m || p_R.z() < options.min_depth_m) {
      ++out.rejected_depth;
      continue;
    }
    // 003, Sect. 3.3: back-project into both cameras (raw, with distortion) and drop the point
    // if either pixel error exceeds the threshold.
    StripePoint3 sp;
    sp.p_L = p_L;
    sp.index = i;
    sp.reprojection_left_px = (rig.left.project(p_L) - c.left_px).norm();
    sp.reprojection_right_px = (rig.right.project(p_R) - c.right_px).norm();
    if (sp.reprojection_left_px > options.max_reprojection_px ||
        sp.reprojection_right_px > options.max_reprojection_px) {
      ++out.rejected_reprojection;
      continue;
    }
    // First-order covariance from the centre sigmas along the rows (central differences).
    constexpr double kStep = 0.05;
    Eigen::Matrix<double, 3, 2> J;
    bool ok = true;
    for (int k = 0; k < 2 && ok; ++k) {
      const Eigen::Vector2d dx(kStep, 0);
      Eigen::Vector3d pp, pm;
      ok = k == 0 ? midpoint(rig, c.left_px + dx, c.right_px, pp) &&
                        midpoint(rig, c.left_px - dx, c.right_px, pm)
                  : midpoint(rig, c.left_px, c.right_px + dx, pp) &&
                        midpoint(rig, c.left_px, c.right_px - dx, pm);
      if (ok) J.col(k) = (pp - pm) / (2 * kStep);
    }
    if (!ok) {
      ++out.rejected_depth;
      continue;
    }
    const Eigen::Vector2d var(c.left_sigma_px * c.left_sigma_px,
                              c.right_sigma_px * c.right_sigma_px);
    sp.cov_L = J * var.asDiagonal() * J.transpose();
    out.points.push_back(sp);
  }
  return out;
}

StatusOr<TriangulationResult> triangulateStripe(const StereoRig& rig,
                                                const StereoRectification& rectification,
                                                const LineExtractionResult& left,
                                                const LineExtractionResult& right,
                                                const TriangulationOptions& options) {
  if (Status s = rig.validate(); !s) return s;
  if (Status s = rectification.validate(); !s) return s;
  if (Status s = options.validate(); !s) return s;
  auto raw = [](const LineExtractionResult& r) {
    std::vector<Eigen::Vector2d> v;
    v.reserve(r.points.size());
    for (const LinePoint& p : r.points) v.emplace_back(p.col_px, static_cast<double>(p.row));
    return v;
  };
  const std::vector<Eigen::Vector2d> left_raw = raw(left), right_raw = raw(right);
  const std::vector<Eigen::Vector2d> left_rect =
      rectifyPoints(rig.left, rectification.R1, rectification.P1, left_raw);
  const std::vector<Eigen::Vector2d> right_rect =
      rectifyPoints(rig.right, rectification.R2, rectification.P2, right_raw);
  // Right centres ordered by rectified row.
  std::vector<std::size_t> order(right_rect.size());
  for (std::size_t i = 0; i < order.size(); ++i) order[i] = i;
  std::sort(order.begin(), order.end(),
            [&](std::size_t a, std::size_t b) { return right_rect[a].y() < right_rect[b].y(); });
  std::vector<double> ys(order.size());
  for (std::size_t i = 0; i < order.size(); ++i) ys[i] = right_rect[order[i]].y();

  std::vector<StereoCorrespondence> pairs;
  std::vector<std::size_t> left_index;
  std::size_t unpaired = 0;
  for (std::size_t i = 0; i < left_rect.size(); ++i) {
    const double y = left_rect[i].y();
    const auto it = std::lower_bound(ys.begin(), ys.end(), y);
    const auto hi = static_cast<std::size_t>(it - ys.begin());
    if (hi == 0 || hi == ys.size()) {
      // Exactly on the last/first row only.
      if (hi < ys.size() && ys[hi] == y) {
        // fall through below with lo = hi
      } else {
        ++unpaired;
        continue;
      }
    }
    const std::size_t a = order[hi == 0 ? 0 : hi - 1];
    const std::size_t b = order[hi == ys.size() ? hi - 1 : hi];
    const double ya = right_rect[a].y(), yb = right_rect[b].y();
    if (yb - ya > options.max_row_gap_px) {
      ++unpaired;
      continue;
    }
    const double w = yb > ya ? (y - ya) / (yb - ya) : 0.0;
    StereoCorrespondence c;
    c.left_px = left_raw[i];
    c.right_px = (1 - w) * right_raw[a] + w * right_raw[b];
    c.left_sigma_px = left.points[i].sigma_px;
    const double sa = right.points[a].sigma_px, sb = right.points[b].sigma_px;
    c.right_sigma_px = std::sqrt((1 - w) * (1 - w) * sa * sa + w * w * sb * sb);
    pairs.push_back(c);
    left_index.push_back(i);
  }
  auto res = triangulateCorrespondences(rig, pairs, options);
  if (!res) return res.status();
  for (StripePoint3& p : res->points) p.index = left_index[p.index];
  res->unpaired = unpaired;
  return res;
}

}  // namespace adit::tracking
