// LED tracks, trajectory descriptors and stereo matching of one tracker
// (000_ffe26f2a8e264b69.txt, Sect. 2.1.1); see led_tracking.hpp.
#include "adit/tracking/led_tracking.hpp"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <string>

#include "adit/tracking/laser_line.hpp"

namespace adit::tracking {

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr std::size_t kMaxVotePairs = 64 * 64;
// Row-offset bootstrap (processBlobs): the cluster half width (a few times the row noise of a
// pair, 0.05-0.1 px) and how much denser than a uniform spread it must be.
constexpr double kBootstrapHalfWidthPx = 0.2;
constexpr double kBootstrapDensity = 3.0;

bool positiveFinite(double v) { return std::isfinite(v) && v > 0; }

double pixelAt(const cv::Mat& image, int v, int u) {
  return image.depth() == CV_16U ? static_cast<double>(image.at<std::uint16_t>(v, u))
                                 : static_cast<double>(image.at<std::uint8_t>(v, u));
}

// The centre of a blob by the Gaussian-weighted centroid, iterated to its fixed point (the
// weight centred on the previous estimate, width the blob's sigma, at least 0.8 px): for a
// symmetric spot the fixed point is its centre, and the weight keeps the noise of the window's
// far pixels out. detectBlobs' centroid weighs every pixel of its window (the box plus a
// margin) equally; far from the tracker, where an LED's energy falls as 1/Z^2, that window's
// noise dominates (about 0.05 px for a 9 x 9 px window with 1 DN of noise and 470 DN of energy,
// an LED 8 m away), ten times the Cramer-Rao bound, and the triangulated depth error, Z^2 / (f b)
// times it, grows as Z^4. Falls back to detectBlobs' centre when the weighted sum is not
// positive or the estimate wanders more than 1.5 px from it (a neighbour, not this LED).
Eigen::Vector2d gaussianWeightedCentroid(const cv::Mat& image, const Blob& b, double background,
                                         int iterations) {
  const double sw = std::clamp(b.sigma_px, 0.8, 3.0);
  const int half = static_cast<int>(std::ceil(3.0 * sw));
  const double k = -0.5 / (sw * sw);
  Eigen::Vector2d c = b.centre_px;
  for (int it = 0; it < iterations; ++it) {
    const int u0 = static_cast<int>(std::lround(c.x())), v0 = static_cast<int>(std::lround(c.y()));
    double s0 = 0, su = 0, sv = 0;
    for (int v = std::max(0, v0 - half); v <= std::min(image.rows - 1, v0 + half); ++v) {
      for (int u = std::max(0, u0 - half); u <= std::min(image.cols - 1, u0 + half); ++u) {
        const double du = u - c.x(), dv = v - c.y();
        const double w = std::exp(k * (du * du + dv * dv)) * (pixelAt(image, v, u) - background);
        s0 += w;
        su += w * u;
        sv += w * v;
      }
    }
    if (!(s0 > 0)) return b.centre_px;
    const Eigen::Vector2d next(su / s0, sv / s0);
    if ((next - b.centre_px).norm() > 1.5) return b.centre_px;
    const bool done = (next - c).norm() < 1e-4;
    c = next;
    if (done) break;
  }
  return c;
}

// The densest cluster of the sorted values v (the most of them within 2 kBootstrapHalfWidthPx
// of each other) as (first index, count); count 0 when it holds fewer than min_n values or fewer
// than kBootstrapDensity times what a uniform spread over +-range would put in its width.
std::pair<std::size_t, std::size_t> densestCluster(const std::vector<double>& v, double range,
                                                   int min_n) {
  std::size_t best_lo = 0, best_n = 0;
  for (std::size_t i = 0, j = 0; i < v.size(); ++i) {
    // v[i .. j) lies within 2 * half width of v[i].
    j = std::max(j, i);
    while (j < v.size() && v[j] - v[i] <= 2 * kBootstrapHalfWidthPx) ++j;
    if (j - i > best_n) {
      best_n = j - i;
      best_lo = i;
    }
  }
  const double uniform = static_cast<double>(v.size()) * 2 * kBootstrapHalfWidthPx /
                         std::max(2 * range, 2 * kBootstrapHalfWidthPx);
  if (best_n < static_cast<std::size_t>(min_n) ||
      static_cast<double>(best_n) < kBootstrapDensity * uniform)
    return {0, 0};
  return {best_lo, best_n};
}

// ----- Deblending (DeblendOptions) -----

// The chi-square quantile of `dof` degrees of freedom at the one-sided normal level z, by the
// Wilson-Hilferty cube-root approximation (chi2 / dof)^(1/3) ~ N(1 - 2 / (9 dof), 2 / (9 dof)):
// within a few per cent of the exact quantile from a handful of degrees of freedom on.
double chi2Quantile(double dof, double z) {
  const double a = 2.0 / (9.0 * std::max(dof, 1.0));
  const double c = std::max(1.0 - a + z * std::sqrt(a), 0.0);
  return std::max(dof, 1.0) * c * c * c;
}

double normalCdf(double x) { return 0.5 * std::erfc(-x * 0.5 * std::numbers::sqrt2); }
double normalPdf(double x) {
  return std::exp(-0.5 * x * x) * 0.5 * std::numbers::sqrt2 * std::numbers::inv_sqrtpi;
}

// The fraction of a Gaussian of centre c and width s that falls on pixel u (the pixel covers
// [u - 0.5, u + 0.5]; what the simulator renders, and a camera's pixel integration), with its
// derivatives by c and s.
struct PixelGauss {
  double g, dc, ds;
};
PixelGauss pixelGauss(double u, double c, double s) {
  const double a = (u + 0.5 - c) / s, b = (u - 0.5 - c) / s;
  const double pa = normalPdf(a), pb = normalPdf(b);
  return {normalCdf(a) - normalCdf(b), (pb - pa) / s, (b * pb - a * pa) / s};
}

// The fit of k PSFs to the pixels (u, v, z = value - background): parameters [s, (E, x, y) x k].
// The PSF is separable, so per component its column and row factors are tabulated once per
// evaluation over the window's columns and rows (W + H erfc pairs, not one per pixel).
class PsfFit {
 public:
  // Pixels as integer window coordinates (iu, iv) of a window at (u0, v0) of size w x h.
  PsfFit(int u0, int v0, int w, int h, std::vector<int> iu, std::vector<int> iv,
         std::vector<double> z)
      : u0_(u0), v0_(v0), w_(w), h_(h), iu_(std::move(iu)), iv_(std::move(iv)), z_(std::move(z)) {}
  std::size_t pixels() const { return z_.size(); }
  Eigen::Vector2d pixel(std::size_t i) const { return {u0_ + iu_[i], v0_ + iv_[i]}; }
  double value(std::size_t i) const { return z_[i]; }
  // Sum of squared residuals at p; the model m and J (N x P) when asked.
  double cost(const Eigen::VectorXd& p, Eigen::VectorXd* m_out, Eigen::MatrixXd* J) const {
    const Eigen::Index k = (p.size() - 1) / 3;
    tabulate(p);
    const auto N = static_cast<Eigen::Index>(z_.size());
    if (J) J->setZero(N, p.size());
    if (m_out) m_out->resize(N);
    double c = 0;
    for (Eigen::Index i = 0; i < N; ++i) {
      const auto ui = static_cast<std::size_t>(iu_[static_cast<std::size_t>(i)]);
      const auto vi = static_cast<std::size_t>(iv_[static_cast<std::size_t>(i)]);
      double m = 0;
      for (Eigen::Index j = 0; j < k; ++j) {
        const auto jj = static_cast<std::size_t>(j);
        const PixelGauss& gx = tx_[jj * static_cast<std::size_t>(w_) + ui];
        const PixelGauss& gy = ty_[jj * static_cast<std::size_t>(h_) + vi];
        const double e = p(1 + 3 * j);
        m += e * gx.g * gy.g;
        if (J) {
          (*J)(i, 0) += e * (gx.ds * gy.g + gx.g * gy.ds);
          (*J)(i, 1 + 3 * j) = gx.g * gy.g;
          (*J)(i, 2 + 3 * j) = e * gx.dc * gy.g;
          (*J)(i, 3 + 3 * j) = e * gx.g * gy.dc;
        }
      }
      if (m_out) (*m_out)(i) = m;
      const double r = z_[static_cast<std::size_t>(i)] - m;
      c += r * r;
    }
    return c;
  }
  // Levenberg-Marquardt from p; returns the final cost.
  double solve(Eigen::VectorXd& p, int iterations) const {
    const auto N = static_cast<Eigen::Index>(z_.size());
    Eigen::MatrixXd J;
    Eigen::VectorXd m;
    double c = cost(p, &m, &J);
    double lambda = 1e-3;
    Eigen::VectorXd z(N);
    for (Eigen::Index i = 0; i < N; ++i) z(i) = z_[static_cast<std::size_t>(i)];
    for (int it = 0; it < iterations; ++it) {
      const Eigen::MatrixXd H = J.transpose() * J;
      const Eigen::VectorXd g = J.transpose() * (z - m);
      bool improved = false;
      for (int tries = 0; tries < 8 && !improved; ++tries) {
        Eigen::MatrixXd A = H;
        A.diagonal() += lambda * (H.diagonal().array() + 1e-9).matrix();
        const Eigen::VectorXd step = A.ldlt().solve(g);
        if (!step.allFinite()) return c;
        Eigen::VectorXd q = p + step;
        q(0) = std::clamp(q(0), 0.3, 6.0);
        const double cq = cost(q, nullptr, nullptr);
        if (cq < c) {
          const double gain = c - cq;
          p = q;
          c = cost(p, &m, &J);
          lambda = std::max(lambda / 3, 1e-9);
          improved = true;
          if (gain < 1e-10 * (c + 1e-12) || step.norm() < 1e-7) return c;
        } else {
          lambda *= 4;
        }
      }
      if (!improved) break;
    }
    return c;
  }

 private:
  void tabulate(const Eigen::VectorXd& p) const {
    const Eigen::Index k = (p.size() - 1) / 3;
    const auto ks = static_cast<std::size_t>(k);
    tx_.resize(ks * static_cast<std::size_t>(w_));
    ty_.resize(ks * static_cast<std::size_t>(h_));
    for (std::size_t j = 0; j < ks; ++j) {
      const auto b = static_cast<Eigen::Index>(1 + 3 * j);
      for (int u = 0; u < w_; ++u)
        tx_[j * static_cast<std::size_t>(w_) + static_cast<std::size_t>(u)] =
            pixelGauss(u0_ + u, p(b + 1), p(0));
      for (int v = 0; v < h_; ++v)
        ty_[j * static_cast<std::size_t>(h_) + static_cast<std::size_t>(v)] =
            pixelGauss(v0_ + v, p(b + 2), p(0));
    }
  }
  int u0_, v0_, w_, h_;
  std::vector<int> iu_, iv_;
  std::vector<double> z_;
  mutable std::vector<PixelGauss> tx_, ty_;
};

}  // namespace

Status DeblendOptions::validate() const {
  if (max_components < 1 || max_components > 6)
    return Status::invalidArgument("max_components", "must be in [1, 6]");
  if (!std::isfinite(min_elongation) || min_elongation < 1)
    return Status::invalidArgument("min_elongation", "must be >= 1");
  if (!std::isfinite(sigma_factor) || sigma_factor < 1)
    return Status::invalidArgument("sigma_factor", "must be >= 1");
  if (max_area_px < 1) return Status::invalidArgument("max_area_px", "must be >= 1");
  if (!std::isfinite(min_delta_chi2) || min_delta_chi2 < 0)
    return Status::invalidArgument("min_delta_chi2", "must be >= 0");
  if (!std::isfinite(min_fraction) || min_fraction < 0 || min_fraction >= 0.5)
    return Status::invalidArgument("min_fraction", "must be in [0, 0.5)");
  if (!std::isfinite(min_separation_px) || min_separation_px < 0)
    return Status::invalidArgument("min_separation_px", "must be >= 0");
  if (iterations < 1 || iterations > 1000)
    return Status::invalidArgument("iterations", "must be in [1, 1000]");
  if (!std::isfinite(noise_dn) || noise_dn < 0)
    return Status::invalidArgument("noise_dn", "must be >= 0");
  if (!std::isfinite(gain_dn) || gain_dn < 0)
    return Status::invalidArgument("gain_dn", "must be >= 0");
  if (!std::isfinite(model_error) || model_error < 0 || model_error >= 1)
    return Status::invalidArgument("model_error", "must be in [0, 1)");
  if (!std::isfinite(chi2_z)) return Status::invalidArgument("chi2_z", "must be finite");
  if (!std::isfinite(min_separation_sigmas) || min_separation_sigmas < 0)
    return Status::invalidArgument("min_separation_sigmas", "must be >= 0");
  return Status::ok();
}

StatusOr<BlobDeblend> deblendBlob(const cv::Mat& image, const Blob& blob,
                                  const BlobDetection& detection, const DeblendOptions& options) {
  if (image.empty() || (image.type() != CV_8UC1 && image.type() != CV_16UC1))
    return Status::invalidArgument("image", "must be a non-empty CV_8UC1 or CV_16UC1 image");
  if (Status s = options.validate(); !s) return s;
  const double full_scale = image.depth() == CV_16U ? 65535.0 : 255.0;
  // The blob's second moments: lambda_max, lambda_min from sigma_px and the elongation.
  const double e2 = blob.elongation * blob.elongation;
  const double var = blob.sigma_px * blob.sigma_px;
  const double lmax = 2 * var * e2 / (1 + e2), lmin = 2 * var / (1 + e2);
  const int half = std::min(30, static_cast<int>(std::ceil(3.0 * std::sqrt(lmax))) + 4);
  const int cu = static_cast<int>(std::lround(blob.centre_px.x()));
  const int cv_ = static_cast<int>(std::lround(blob.centre_px.y()));
  const int u0 = std::max(0, cu - half), u1 = std::min(image.cols - 1, cu + half);
  const int v0 = std::max(0, cv_ - half), v1 = std::min(image.rows - 1, cv_ + half);
  if (u1 < u0 || v1 < v0) return Status(StatusCode::kNotFound, "blob outside the image", "blob");
  const cv::Rect roi(u0, v0, u1 - u0 + 1, v1 - v0 + 1);
  cv::Mat mask(roi.size(), CV_8UC1);
  for (int v = 0; v < roi.height; ++v)
    for (int u = 0; u < roi.width; ++u)
      mask.at<std::uint8_t>(v, u) =
          pixelAt(image, v0 + v, u0 + u) > detection.threshold_dn ? 255 : 0;
  cv::Mat labels;
  const int nl = cv::connectedComponents(mask, labels, 8, CV_32S);
  // The blob's component: the label with the most pixels within sqrt(lambda_max) + 1 of its
  // centre (the centroid of a merged pair can fall between its LEDs).
  const double reach2 = std::pow(std::sqrt(lmax) + 1.0, 2);
  std::vector<int> near_count(static_cast<std::size_t>(nl), 0);
  for (int v = 0; v < roi.height; ++v)
    for (int u = 0; u < roi.width; ++u) {
      const int l = labels.at<int>(v, u);
      const double du = u0 + u - blob.centre_px.x(), dv = v0 + v - blob.centre_px.y();
      if (l > 0 && du * du + dv * dv <= reach2) ++near_count[static_cast<std::size_t>(l)];
    }
  int label = 0;
  for (int l = 1; l < nl; ++l)
    if (near_count[static_cast<std::size_t>(l)] > near_count[static_cast<std::size_t>(label)])
      label = l;
  if (label == 0) return Status(StatusCode::kNotFound, "no pixel above the threshold", "blob");
  cv::Mat own = labels == label;
  cv::Mat grown;
  cv::dilate(own, grown, cv::getStructuringElement(cv::MORPH_RECT, cv::Size(5, 5)));
  std::vector<Eigen::Vector2d> px;
  std::vector<int> iu, iv;
  std::vector<double> z;
  double sum = 0;
  for (int v = 0; v < roi.height; ++v)
    for (int u = 0; u < roi.width; ++u) {
      if (!grown.at<std::uint8_t>(v, u)) continue;
      const int l = labels.at<int>(v, u);
      if (l != 0 && l != label) continue;  // another blob's pixels
      const double raw = pixelAt(image, v0 + v, u0 + u);
      if (raw >= full_scale) continue;  // saturated: the model does not hold there
      px.emplace_back(u0 + u, v0 + v);
      iu.push_back(u);
      iv.push_back(v);
      z.push_back(raw - detection.background_dn);
      sum += raw - detection.background_dn;
    }
  if (px.size() < 8 || !(sum > 0))
    return Status(StatusCode::kNotFound, "too few pixels to fit", "blob");
  const PsfFit fit(u0, v0, roi.width, roi.height, iu, iv, z);
  const double n2 = std::max(detection.noise_dn * detection.noise_dn, 1.0 / 12.0);
  const double N = static_cast<double>(px.size());
  const double energy = std::max(sum, blob.sum_dn);
  const double s0 = std::clamp(std::sqrt(std::max(lmin - 1.0 / 12.0, 0.25)), 0.5, 4.0);
  // The major axis of the second moments (for the initial guesses along it).
  Eigen::Vector2d axis(1, 0);
  {
    double s0m = 0, suu = 0, svv = 0, suv = 0;
    for (std::size_t i = 0; i < px.size(); ++i) {
      const Eigen::Vector2d d = px[i] - blob.centre_px;
      s0m += z[i];
      suu += z[i] * d.x() * d.x();
      svv += z[i] * d.y() * d.y();
      suv += z[i] * d.x() * d.y();
    }
    if (s0m > 0) {
      Eigen::Matrix2d C;
      C << suu / s0m, suv / s0m, suv / s0m, svv / s0m;
      Eigen::SelfAdjointEigenSolver<Eigen::Matrix2d> es(C);
      axis = es.eigenvectors().col(1);
    }
  }
  const auto makeParams = [&](double s, const std::vector<Eigen::Vector2d>& c,
                              const std::vector<double>& e) {
    Eigen::VectorXd p(1 + 3 * static_cast<Eigen::Index>(c.size()));
    p(0) = s;
    for (std::size_t j = 0; j < c.size(); ++j) {
      const auto b = static_cast<Eigen::Index>(1 + 3 * j);
      p(b) = e[j];
      p(b + 1) = c[j].x();
      p(b + 2) = c[j].y();
    }
    return p;
  };
  // Is model k a valid split: components inside the window, energies, separations.
  // too_close: valid but for two components nearer than min_separation_px.
  const auto valid = [&](const Eigen::VectorXd& p, bool* too_close) {
    const Eigen::Index k = (p.size() - 1) / 3;
    double total = 0;
    bool close = false;
    for (Eigen::Index j = 0; j < k; ++j) total += p(1 + 3 * j);
    if (!(total > 0)) return false;
    for (Eigen::Index j = 0; j < k; ++j) {
      if (p(1 + 3 * j) < options.min_fraction * total || !(p(1 + 3 * j) > 0)) return false;
      const Eigen::Vector2d c(p(2 + 3 * j), p(3 + 3 * j));
      if (c.x() < u0 || c.x() > u1 || c.y() < v0 || c.y() > v1) return false;
      for (Eigen::Index i = 0; i < j; ++i)
        if ((c - Eigen::Vector2d(p(2 + 3 * i), p(3 + 3 * i))).norm() < options.min_separation_px)
          close = true;
    }
    if (too_close) *too_close = close;
    return !close;
  };
  // DeblendOptions::chi2_test: the pixel variance from the sensor's noise model at the model's
  // value (the fit itself is unweighted: with gain_dn = model_error = 0 the two agree).
  const double var_read =
      options.noise_dn > 0 ? options.noise_dn * options.noise_dn + 1.0 / 12.0 : n2;
  const auto chi2Of = [&](const Eigen::VectorXd& p) {
    Eigen::VectorXd m;
    fit.cost(p, &m, nullptr);
    double x2 = 0;
    for (std::size_t i = 0; i < z.size(); ++i) {
      const double mi = std::max(m(static_cast<Eigen::Index>(i)), 0.0);
      const double var =
          var_read + options.gain_dn * mi + options.model_error * options.model_error * mi * mi;
      const double r = z[i] - m(static_cast<Eigen::Index>(i));
      x2 += r * r / var;
    }
    return x2;
  };
  // The parameters' covariance at p: (J^T J)^-1 times the residual variance (at least the
  // noise's); the Cramer-Rao bound of the model when the fit passes its chi-square test.
  const auto covarianceOf = [&](const Eigen::VectorXd& p) {
    Eigen::MatrixXd J;
    const double c = fit.cost(p, nullptr, &J);
    const double dof = std::max(1.0, N - static_cast<double>(p.size()));
    const double res_var = std::max(options.chi2_test ? var_read : n2, c / dof);
    const Eigen::MatrixXd H = J.transpose() * J;
    return Eigen::MatrixXd(H.ldlt().solve(Eigen::MatrixXd::Identity(p.size(), p.size())) * res_var);
  };
  // chi2_test: every two components at least min_separation_sigmas of the fit's sigma of their
  // separation (along it) apart: closer ones trade energy and position with each other, their
  // centres are not two LEDs' measurements.
  const auto separated = [&](const Eigen::VectorXd& p) {
    const Eigen::Index k = (p.size() - 1) / 3;
    const Eigen::MatrixXd C = covarianceOf(p);
    for (Eigen::Index a = 0; a < k; ++a)
      for (Eigen::Index b = 0; b < a; ++b) {
        const Eigen::Vector2d d(p(2 + 3 * a) - p(2 + 3 * b), p(3 + 3 * a) - p(3 + 3 * b));
        const double len = d.norm();
        if (!(len > 0)) return false;
        const Eigen::Vector2d u = d / len;
        const Eigen::Matrix2d Cd =
            C.block<2, 2>(2 + 3 * a, 2 + 3 * a) + C.block<2, 2>(2 + 3 * b, 2 + 3 * b) -
            C.block<2, 2>(2 + 3 * a, 2 + 3 * b) - C.block<2, 2>(2 + 3 * b, 2 + 3 * a);
        const double var = u.dot(Cd * u);
        if (!std::isfinite(var) || len * len < options.min_separation_sigmas *
                                                   options.min_separation_sigmas *
                                                   std::max(var, 0.0))
          return false;
      }
    return true;
  };
  BlobDeblend out;
  out.pixels = static_cast<int>(px.size());
  std::vector<Eigen::VectorXd> best_p;
  std::vector<double> best_c;
  std::size_t chosen = 0;
  const int kmax = blob.area_px > options.max_area_px ? 1 : options.max_components;
  for (int k = 1; k <= kmax; ++k) {
    std::vector<Eigen::VectorXd> starts;
    if (k == 1) {
      starts.push_back(makeParams(s0, {blob.centre_px}, {energy}));
    } else {
      // Along the major axis, spread as the second moments say (k equally spaced points of
      // spacing d have variance d^2 (k^2 - 1) / 12 along it).
      const double spread = std::max(lmax - lmin, 0.25);
      const double d = std::sqrt(12.0 * spread / (k * k - 1.0));
      std::vector<Eigen::Vector2d> c;
      std::vector<double> e;
      for (int j = 0; j < k; ++j) {
        c.push_back(blob.centre_px + (j - 0.5 * (k - 1)) * d * axis);
        e.push_back(energy / k);
      }
      starts.push_back(makeParams(s0, c, e));
      // The k - 1 fit plus a component at its largest residual.
      const Eigen::VectorXd& prev = best_p.back();
      Eigen::VectorXd m;
      fit.cost(prev, &m, nullptr);
      std::size_t imax = 0;
      for (std::size_t i = 0; i < z.size(); ++i)
        if (z[i] - m(static_cast<Eigen::Index>(i)) > z[imax] - m(static_cast<Eigen::Index>(imax)))
          imax = i;
      const double s = prev(0);
      const double add =
          std::max((z[imax] - m(static_cast<Eigen::Index>(imax))) * 2 * std::numbers::pi * s * s,
                   0.05 * energy);
      Eigen::VectorXd q(prev.size() + 3);
      q.head(prev.size()) = prev;
      q(prev.size()) = add;
      q(prev.size() + 1) = px[imax].x();
      q(prev.size() + 2) = px[imax].y();
      starts.push_back(q);
    }
    Eigen::VectorXd best;
    double bc = kInf;
    for (Eigen::VectorXd p : starts) {
      const double c = fit.solve(p, options.iterations);
      if (c < bc && p.allFinite()) {
        bc = c;
        best = p;
      }
    }
    if (!std::isfinite(bc)) break;
    best_p.push_back(best);
    best_c.push_back(bc);
    if (options.chi2_test) {
      const double x2 = chi2Of(best);
      const double bound = chi2Quantile(N - static_cast<double>(best.size()), options.chi2_z);
      out.chi2.push_back(x2);
      out.chi2_bound.push_back(bound);
      if (k == 1) {
        if (x2 <= bound) break;  // one LED
        out.merged = true;
        continue;
      }
      if (!(x2 <= bound)) continue;  // not k LEDs either: try k + 1
      // k PSFs explain the blob: its components if they are valid and apart, else no centre.
      if (valid(best, nullptr) && separated(best)) chosen = best_p.size() - 1;
      break;
    }
    out.chi2.push_back(bc / n2);
    if (k == 1) continue;
    // k replaces k - 1 (and k + 1 is tried) only when it is a valid split that explains the blob
    // better by the BIC-like margin.
    const double dof = std::max(1.0, N - static_cast<double>(best.size()));
    const double reduced = std::max(1.0, out.chi2.back() / dof);
    const double drop = (out.chi2[chosen] - out.chi2.back()) / reduced;
    bool too_close = false;
    const bool ok = valid(best, &too_close);
    if (drop <= options.min_delta_chi2 + 3 * std::log(N)) break;
    // Two LEDs closer than min_separation_px: the blob is clearly not one LED, but their centres
    // are not separable either; its one-PSF centre lies between them (longrange bench: 5-7 mm
    // off at 6 m for two LEDs 0.7-1.2 px apart).
    if (too_close && chosen == 0) out.unresolved = true;
    if (!ok) break;
    chosen = best_p.size() - 1;
  }
  if (best_p.empty()) return Status(StatusCode::kNotFound, "fit failed", "blob");
  if (options.chi2_test && out.merged && chosen == 0) out.unresolved = true;
  const Eigen::VectorXd& p = best_p[chosen];
  const Eigen::Index k = (p.size() - 1) / 3;
  out.psf_sigma_px = p(0);
  const Eigen::MatrixXd cov = covarianceOf(p);
  for (Eigen::Index j = 0; j < k; ++j) {
    PsfComponent pc;
    pc.energy_dn = p(1 + 3 * j);
    pc.centre_px = {p(2 + 3 * j), p(3 + 3 * j)};
    const double vx = cov(2 + 3 * j, 2 + 3 * j), vy = cov(3 + 3 * j, 3 + 3 * j);
    pc.centre_sigma_px = std::sqrt(std::max(0.5 * (vx + vy), 0.0));
    if (!std::isfinite(pc.centre_sigma_px)) pc.centre_sigma_px = 1.0;
    out.components.push_back(pc);
  }
  return out;
}

Status TemporalFilterOptions::validate() const {
  if (window_frames < 1 || window_frames > 1000)
    return Status::invalidArgument("window_frames", "must be in [1, 1000]");
  if (degree < 0 || degree > 3) return Status::invalidArgument("degree", "must be in [0, 3]");
  if (!positiveFinite(gate_chi2)) return Status::invalidArgument("gate_chi2", "must be positive");
  if (min_scale_frames < 1) return Status::invalidArgument("min_scale_frames", "must be >= 1");
  if (!positiveFinite(min_scale)) return Status::invalidArgument("min_scale", "must be positive");
  if (!positiveFinite(max_reduced_chi2))
    return Status::invalidArgument("max_reduced_chi2", "must be positive");
  return Status::ok();
}

bool fitLedTrajectory(const std::deque<LedStereoTracker::Track::FilterSample>& samples,
                      std::uint64_t frame, int degree, LedTrajectoryFit& fit) {
  if (samples.empty() || degree < 0) return false;
  const int deg = std::min(degree, static_cast<int>(samples.size()) - 1);
  const int m = deg + 1;  // coefficients per axis
  // tau = (frame_i - frame) / span keeps the normal equations well conditioned.
  double span = 1;
  for (const auto& smp : samples)
    span = std::max(span, std::abs(static_cast<double>(smp.frame) - static_cast<double>(frame)));
  // p(tau) = sum_j c_j tau^j (c_j in R^3); normal equations N c = g with the 3 x 3 blocks
  // N_jk = sum_i tau_i^(j + k) W_i, g_j = sum_i tau_i^j W_i p_i (W_i = C_i^-1).
  Eigen::MatrixXd N = Eigen::MatrixXd::Zero(3 * m, 3 * m);
  Eigen::VectorXd g = Eigen::VectorXd::Zero(3 * m);
  std::vector<Eigen::Matrix3d> W(samples.size());
  std::vector<double> tau(samples.size());
  for (std::size_t i = 0; i < samples.size(); ++i) {
    const auto& smp = samples[i];
    Eigen::LDLT<Eigen::Matrix3d> ldlt(smp.cov_T);
    if (ldlt.info() != Eigen::Success || !(ldlt.vectorD().minCoeff() > 0)) return false;
    W[i] = ldlt.solve(Eigen::Matrix3d::Identity());
    tau[i] = (static_cast<double>(smp.frame) - static_cast<double>(frame)) / span;
    double pj = 1;
    for (int j = 0; j < m; ++j) {
      double pk = 1;
      for (int k = 0; k < m; ++k) {
        N.block<3, 3>(3 * j, 3 * k) += pj * pk * W[i];
        pk *= tau[i];
      }
      g.segment<3>(3 * j) += pj * W[i] * smp.p_T;
      pj *= tau[i];
    }
  }
  Eigen::LDLT<Eigen::MatrixXd> ldlt(N);
  if (ldlt.info() != Eigen::Success) return false;
  const Eigen::VectorXd c = ldlt.solve(g);
  const Eigen::MatrixXd Ninv = ldlt.solve(Eigen::MatrixXd::Identity(3 * m, 3 * m));
  if (!c.allFinite() || !Ninv.allFinite()) return false;
  // The value at tau = 0 is c_0, its covariance N^-1's first block.
  fit.p_T = c.head<3>();
  fit.cov_T = 0.5 * (Ninv.topLeftCorner<3, 3>() + Ninv.topLeftCorner<3, 3>().transpose());
  double chi2 = 0;
  for (std::size_t i = 0; i < samples.size(); ++i) {
    Eigen::Vector3d q = Eigen::Vector3d::Zero();
    double pj = 1;
    for (int j = 0; j < m; ++j) {
      q += pj * c.segment<3>(3 * j);
      pj *= tau[i];
    }
    const Eigen::Vector3d r = samples[i].p_T - q;
    chi2 += r.dot(W[i] * r);
  }
  fit.dof = 3 * static_cast<int>(samples.size()) - 3 * m;
  fit.reduced_chi2 = fit.dof > 0 ? chi2 / fit.dof : 1.0;
  return fit.p_T.allFinite() && fit.cov_T.allFinite();
}

Status LedTrackingOptions::validate() const {
  if (Status s = blobs.validate(); !s)
    return Status::invalidArgument("blobs." + s.field(), s.message());
  if (Status s = temporal.validate(); !s)
    return Status::invalidArgument("temporal." + s.field(), s.message());
  if (Status s = deblend.validate(); !s)
    return Status::invalidArgument("deblend." + s.field(), s.message());
  if (!positiveFinite(gate_px)) return Status::invalidArgument("gate_px", "must be positive");
  if (!positiveFinite(max_jump_px))
    return Status::invalidArgument("max_jump_px", "must be positive");
  if (!positiveFinite(shift_agreement_px))
    return Status::invalidArgument("shift_agreement_px", "must be positive");
  if (min_shift_support < 1) return Status::invalidArgument("min_shift_support", "must be >= 1");
  if (max_missed_frames < 0 || max_missed_frames > 1000)
    return Status::invalidArgument("max_missed_frames", "must be in [0, 1000]");
  if (window_frames < 1 || window_frames > 10000)
    return Status::invalidArgument("window_frames", "must be in [1, 10000]");
  if (gaussian_centroid_iterations < 0 || gaussian_centroid_iterations > 100)
    return Status::invalidArgument("gaussian_centroid_iterations", "must be in [0, 100]");
  if (row_offset_samples < 0) return Status::invalidArgument("row_offset_samples", "must be >= 0");
  if (!std::isfinite(local_row_offset_radius_frac) || local_row_offset_radius_frac < 0)
    return Status::invalidArgument("local_row_offset_radius_frac", "must be >= 0");
  if (!positiveFinite(local_row_offset_range_px))
    return Status::invalidArgument("local_row_offset_range_px", "must be positive");
  if (local_row_offset_frames < 1)
    return Status::invalidArgument("local_row_offset_frames", "must be >= 1");
  if (row_offset_min_samples < 1)
    return Status::invalidArgument("row_offset_min_samples", "must be >= 1");
  if (!std::isfinite(max_row_offset_px) || max_row_offset_px < 0)
    return Status::invalidArgument("max_row_offset_px", "must be >= 0");
  if (!positiveFinite(row_tolerance_px))
    return Status::invalidArgument("row_tolerance_px", "must be positive");
  if (!positiveFinite(max_descriptor_rms_px))
    return Status::invalidArgument("max_descriptor_rms_px", "must be positive");
  if (!std::isfinite(ambiguity_gap_px) || ambiguity_gap_px < 0)
    return Status::invalidArgument("ambiguity_gap_px", "must be >= 0");
  if (!positiveFinite(min_depth_m))
    return Status::invalidArgument("min_depth_m", "must be positive");
  if (!std::isfinite(max_depth_m) || max_depth_m <= min_depth_m)
    return Status::invalidArgument("max_depth_m", "must be finite and > min_depth_m");
  if (!std::isfinite(min_centroid_sigma_px) || min_centroid_sigma_px < 0)
    return Status::invalidArgument("min_centroid_sigma_px", "must be >= 0");
  return Status::ok();
}

double blobCentroidSigmaPx(const Blob& blob, double noise_dn, double floor_px) {
  // Cramer-Rao bound of the centre of a Gaussian spot of energy E and width s in white noise
  // n: Fisher information E^2 / (8 pi s^4 n^2) per axis.
  const double s = std::max(blob.sigma_px, 0.3);
  const double n = std::max(noise_dn, 1.0 / std::sqrt(12.0));
  if (!(blob.sum_dn > 0)) return std::max(1.0, floor_px);
  const double sigma = std::sqrt(8.0 * std::numbers::pi) * s * s * n / blob.sum_dn;
  return std::max(sigma, floor_px);
}

bool triangulateRectifiedLed(const StereoGeometry& g, const Eigen::Matrix3d& R1,
                             const Eigen::Vector2d& left_px, const Eigen::Vector2d& right_px,
                             double left_sigma_px, double right_sigma_px, Eigen::Vector3d& p_T,
                             Eigen::Matrix3d& cov_T) {
  const double dd = left_px.x() - right_px.x() + g.doffs_px;
  if (!(dd > 0) || !std::isfinite(dd)) return false;
  const double v = 0.5 * (left_px.y() + right_px.y());
  const double z = g.fx_px * g.baseline_m / dd;
  const double xn = (left_px.x() - g.cx_px) / g.fx_px;
  const double yn = (v - g.cy_px) / g.fy_px;
  const Eigen::Vector3d p_rect(xn * z, yn * z, z);
  // Jacobian with respect to (x_l, x_r, v).
  const double dz_dxl = -z / dd, dz_dxr = z / dd;
  Eigen::Matrix3d J;
  J << z / g.fx_px + xn * dz_dxl, xn * dz_dxr, 0,  //
      yn * dz_dxl, yn * dz_dxr, z / g.fy_px,       //
      dz_dxl, dz_dxr, 0;
  const double vl = left_sigma_px * left_sigma_px, vr = right_sigma_px * right_sigma_px;
  const Eigen::Vector3d var(vl, vr, 0.25 * (vl + vr));
  const Eigen::Matrix3d cov_rect = J * var.asDiagonal() * J.transpose();
  p_T = R1.transpose() * p_rect;
  cov_T = R1.transpose() * cov_rect * R1;
  return p_T.allFinite() && cov_T.allFinite();
}

StatusOr<LedCentres> detectLedCentres(const cv::Mat& image, const LedTrackingOptions& options) {
  if (Status s = options.deblend.validate(); !s)
    return Status::invalidArgument("deblend." + s.field(), s.message());
  const DeblendOptions& db = options.deblend;
  BlobOptions bo = options.blobs;
  // Deblending needs the elongated blobs detectBlobs would reject.
  if (db.enabled) bo.max_elongation = std::max(bo.max_elongation, 1e6);
  StatusOr<BlobDetection> d = detectBlobs(image, bo);
  if (!d) return d.status();
  // The image's single-LED width: the median sigma_px of its round blobs.
  double typical_sigma = 0;
  if (db.enabled && !db.chi2_test) {
    std::vector<double> sig;
    for (const Blob& b : d->blobs)
      if (b.elongation <= db.min_elongation && !b.saturated) sig.push_back(b.sigma_px);
    if (!sig.empty()) {
      std::nth_element(sig.begin(), sig.begin() + static_cast<std::ptrdiff_t>(sig.size() / 2),
                       sig.end());
      typical_sigma = sig[sig.size() / 2];
    }
  }
  LedCentres out;
  for (const Blob& b : d->blobs) {
    const bool elongated = b.elongation > options.blobs.max_elongation;
    // With the chi-square test every blob the fit can model is tested (a pair 1 px apart looks
    // round); without it, only those whose shape says "more than one LED".
    const bool fittable = db.enabled && (db.split_saturated || !b.saturated);
    const bool suspect =
        fittable &&
        (db.chi2_test ? b.area_px <= db.max_area_px
                      : (b.elongation > db.min_elongation ||
                         (typical_sigma > 0 && b.sigma_px > db.sigma_factor * typical_sigma)));
    if (suspect) {
      StatusOr<BlobDeblend> fit = deblendBlob(image, b, *d, db);
      if (fit) ++out.tested_blobs;
      if (fit && fit->merged) ++out.merged_blobs;
      if (fit && fit->components.size() > 1) {
        ++out.split_blobs;
        for (const PsfComponent& c : fit->components) {
          ++out.split_components;
          out.centres.push_back(
              {c.centre_px, std::max(c.centre_sigma_px, options.min_centroid_sigma_px), true});
        }
        continue;
      }
      if (fit && fit->unresolved) {
        ++out.unresolved_blobs;
        continue;  // two LEDs too close to split: no LED's centre
      }
    }
    if (elongated) continue;  // two LEDs or a streak that did not split: no LED's centre
    if (db.psf_centroid && !b.saturated) {
      DeblendOptions one = db;
      one.max_components = 1;
      StatusOr<BlobDeblend> fit = deblendBlob(image, b, *d, one);
      if (fit && fit->components.size() == 1 &&
          (fit->components[0].centre_px - b.centre_px).norm() <= 1.5) {
        out.centres.push_back({fit->components[0].centre_px,
                               blobCentroidSigmaPx(b, d->noise_dn, options.min_centroid_sigma_px),
                               false});
        continue;
      }
    }
    out.centres.push_back({options.gaussian_centroid_iterations > 0
                               ? gaussianWeightedCentroid(image, b, d->background_dn,
                                                          options.gaussian_centroid_iterations)
                               : b.centre_px,
                           blobCentroidSigmaPx(b, d->noise_dn, options.min_centroid_sigma_px),
                           false});
  }
  return out;
}

StatusOr<LedStereoTracker> LedStereoTracker::create(const StereoRig& rig,
                                                    const LedTrackingOptions& options) {
  if (Status s = rig.validate(); !s) return s;
  StatusOr<StereoRectification> rect = computeRectification(rig);
  if (!rect) return rect.status();
  return create(rig, *rect, options);
}

StatusOr<LedStereoTracker> LedStereoTracker::create(const StereoRig& rig,
                                                    const StereoRectification& rectification,
                                                    const LedTrackingOptions& options) {
  if (Status s = rig.validate(); !s) return s;
  if (Status s = rectification.validate(); !s) return s;
  if (Status s = options.validate(); !s) return s;
  StatusOr<StereoGeometry> g = stereoGeometryFromRectification(rectification);
  if (!g) return g.status();
  LedStereoTracker t;
  t.rig_ = rig;
  t.rect_ = rectification;
  t.geometry_ = *g;
  t.options_ = options;
  return t;
}

void LedStereoTracker::reset() {
  left_.clear();
  right_.clear();
  local_samples_.clear();
  local_offset_.clear();
}

Eigen::Vector2d LedStereoTracker::projectRectified(const Eigen::Vector3d& p_T, bool right) const {
  const Eigen::Vector3d p_rect = rect_.R1 * p_T;
  const Eigen::Vector3d h = (right ? rect_.P2 : rect_.P1) * p_rect.homogeneous();
  return {h.x() / h.z(), h.y() / h.z()};
}

StatusOr<LedFrame> LedStereoTracker::process(std::int64_t stamp_ns, const cv::Mat& left,
                                             const cv::Mat& right) {
  const auto detect = [&](const cv::Mat& image, const CameraModel& camera, const char* field,
                          const Eigen::Matrix3d& R, const Eigen::Matrix<double, 3, 4>& P,
                          std::vector<RectifiedBlob>& out) -> Status {
    if (image.cols != camera.width_px || image.rows != camera.height_px)
      return Status::invalidArgument(field, "image size differs from the camera model");
    StatusOr<LedCentres> c = detectLedCentres(image, options_);
    if (!c) return Status(c.status().code(), c.status().message(), field);
    split_blobs_ += c->split_blobs;
    split_components_ += c->split_components;
    dropped_blobs_ += c->unresolved_blobs;
    merged_blobs_ += c->merged_blobs;
    std::vector<Eigen::Vector2d> raw;
    for (const LedCentre& lc : c->centres) raw.push_back(lc.px);
    const std::vector<Eigen::Vector2d> rect = rectifyPoints(camera, R, P, raw);
    out.clear();
    for (std::size_t i = 0; i < rect.size(); ++i) {
      if (!rect[i].allFinite()) continue;
      out.push_back({rect[i], c->centres[i].sigma_px, c->centres[i].split});
    }
    return Status::ok();
  };
  std::vector<RectifiedBlob> lb, rb;
  split_blobs_ = split_components_ = dropped_blobs_ = merged_blobs_ = 0;
  if (Status s = detect(left, rig_.left, "left", rect_.R1, rect_.P1, lb); !s) return s;
  if (Status s = detect(right, rig_.right, "right", rect_.R2, rect_.P2, rb); !s) return s;
  StatusOr<LedFrame> f = processBlobs(stamp_ns, lb, rb);
  if (f) {
    f->split_blobs = split_blobs_;
    f->split_components = split_components_;
    f->dropped_blobs = dropped_blobs_;
    f->merged_blobs = merged_blobs_;
  }
  return f;
}

void LedStereoTracker::associate(std::vector<Track>& tracks,
                                 const std::vector<RectifiedBlob>& blobs, std::uint64_t frame,
                                 std::uint64_t& next_id) {
  const std::size_t nt = tracks.size(), nb = blobs.size();
  std::vector<int> owner_of_blob(nb, -1);
  std::vector<int> blob_of_track(nt, -1);
  // Where each track is expected now: constant velocity when known, else where it was.
  std::vector<Eigen::Vector2d> base(nt);
  for (std::size_t t = 0; t < nt; ++t) {
    const Sample& last = tracks[t].samples.back();
    const double gap = static_cast<double>(frame - last.frame);
    base[t] =
        tracks[t].has_velocity ? Eigen::Vector2d(last.px + gap * tracks[t].velocity_px) : last.px;
  }
  struct Cand {
    double d;
    std::size_t t, b;
  };
  const auto greedy = [&](std::vector<Cand>& cands) {
    std::sort(cands.begin(), cands.end(), [](const Cand& a, const Cand& b) {
      return a.d < b.d || (a.d == b.d && (a.t < b.t || (a.t == b.t && a.b < b.b)));
    });
    std::size_t n = 0;
    for (const Cand& c : cands) {
      if (blob_of_track[c.t] >= 0 || owner_of_blob[c.b] >= 0) continue;
      blob_of_track[c.t] = static_cast<int>(c.b);
      owner_of_blob[c.b] = static_cast<int>(c.t);
      ++n;
    }
    return n;
  };
  // Stage 1: tracks with a velocity, nearest blob to the prediction within the gate.
  {
    std::vector<Cand> cands;
    for (std::size_t t = 0; t < nt; ++t) {
      if (!tracks[t].has_velocity) continue;
      for (std::size_t b = 0; b < nb; ++b) {
        const double d = (blobs[b].px - base[t]).norm();
        if (d <= options_.gate_px) cands.push_back({d, t, b});
      }
    }
    greedy(cands);
  }
  // Stage 2: a common shift voted among the remaining tracks.
  for (;;) {
    std::vector<std::size_t> rt, rb;
    for (std::size_t t = 0; t < nt; ++t)
      if (blob_of_track[t] < 0) rt.push_back(t);
    for (std::size_t b = 0; b < nb; ++b)
      if (owner_of_blob[b] < 0) rb.push_back(b);
    if (rt.empty() || rb.empty()) break;
    // The vote costs (tracks x blobs)^2; beyond a few LED bodies' worth (a flare, a lit
    // surface breaking into many blobs) it is skipped and stage 3 alone applies.
    if (rt.size() * rb.size() > kMaxVotePairs) break;
    int best_support = 0;
    double best_len = kInf;
    Eigen::Vector2d best_shift = Eigen::Vector2d::Zero();
    const double agree = options_.shift_agreement_px;
    for (std::size_t t : rt) {
      for (std::size_t b : rb) {
        const Eigen::Vector2d s = blobs[b].px - base[t];
        const double len = s.norm();
        if (len > options_.max_jump_px) continue;
        int support = 0;
        for (std::size_t t2 : rt) {
          const Eigen::Vector2d q = base[t2] + s;
          for (std::size_t b2 : rb) {
            if ((blobs[b2].px - q).norm() <= agree) {
              ++support;
              break;
            }
          }
        }
        if (support > best_support || (support == best_support && len < best_len)) {
          best_support = support;
          best_len = len;
          best_shift = s;
        }
      }
    }
    if (best_support < options_.min_shift_support) break;
    std::vector<Cand> cands;
    for (std::size_t t : rt) {
      for (std::size_t b : rb) {
        const double d = (blobs[b].px - base[t] - best_shift).norm();
        if (d <= agree) cands.push_back({d, t, b});
      }
    }
    if (greedy(cands) == 0) break;
  }
  // Stage 3: what is left only moves a little.
  {
    std::vector<Cand> cands;
    for (std::size_t t = 0; t < nt; ++t) {
      if (blob_of_track[t] >= 0) continue;
      for (std::size_t b = 0; b < nb; ++b) {
        if (owner_of_blob[b] >= 0) continue;
        const double d = (blobs[b].px - base[t]).norm();
        if (d <= options_.gate_px) cands.push_back({d, t, b});
      }
    }
    greedy(cands);
  }
  // Update, end and start tracks.
  const auto window = static_cast<std::size_t>(options_.window_frames);
  for (std::size_t t = 0; t < nt; ++t) {
    Track& tr = tracks[t];
    if (blob_of_track[t] < 0) {
      ++tr.missed;
      continue;
    }
    const RectifiedBlob& b = blobs[static_cast<std::size_t>(blob_of_track[t])];
    const Sample& last = tr.samples.back();
    tr.velocity_px = (b.px - last.px) / static_cast<double>(frame - last.frame);
    tr.has_velocity = true;
    tr.missed = 0;
    tr.samples.push_back({frame, b.px, b.sigma_px, b.split});
    while (tr.samples.size() > window) tr.samples.pop_front();
  }
  tracks.erase(
      std::remove_if(tracks.begin(), tracks.end(),
                     [&](const Track& tr) { return tr.missed > options_.max_missed_frames; }),
      tracks.end());
  for (std::size_t b = 0; b < nb; ++b) {
    if (owner_of_blob[b] >= 0) continue;
    Track tr;
    tr.id = next_id++;
    tr.samples.push_back({frame, blobs[b].px, blobs[b].sigma_px, blobs[b].split});
    tracks.push_back(std::move(tr));
  }
}

double LedStereoTracker::descriptorRms(const Track& l, const Track& r, int& frames) const {
  // 000, Sect. 2.1.1: D_l = (y_l(1..T0)), D_r = (y_r(1..T0)); equal for the same LED.
  const std::uint64_t window = static_cast<std::uint64_t>(options_.window_frames);
  const std::uint64_t first = frame_ + 1 >= window ? frame_ + 1 - window : 0;
  double sum = 0;
  frames = 0;
  const double offset = offsetFor(l);
  auto ir = r.samples.begin();
  for (const Sample& s : l.samples) {
    if (s.frame < first) continue;
    while (ir != r.samples.end() && ir->frame < s.frame) ++ir;
    if (ir == r.samples.end()) break;
    if (ir->frame != s.frame) continue;
    const double dy = s.px.y() - ir->px.y() - offset;
    sum += dy * dy;
    ++frames;
  }
  return frames > 0 ? std::sqrt(sum / frames) : kInf;
}

bool LedStereoTracker::pairConsistent(const Track& l, const Track& r) const {
  if (!l.seenAt(frame_) || !r.seenAt(frame_)) return false;
  const Sample& a = l.samples.back();
  const Sample& b = r.samples.back();
  if (std::abs(a.px.y() - b.px.y() - offsetFor(l)) > options_.row_tolerance_px) return false;
  const double dd = a.px.x() - b.px.x() + geometry_.doffs_px;
  if (!(dd > 0)) return false;
  const double z = geometry_.fx_px * geometry_.baseline_m / dd;
  return z >= options_.min_depth_m && z <= options_.max_depth_m;
}

bool LedStereoTracker::filterPair(Track& l, const Track& r, std::uint64_t frame,
                                  LedObservation& o) const {
  const TemporalFilterOptions& tf = options_.temporal;
  const auto window = static_cast<std::uint64_t>(tf.window_frames);
  auto& hist = l.filter;
  // Adds one point, first gated against the fit of the points before it; true: restarted.
  const auto add = [&](std::uint64_t f, const Eigen::Vector3d& p, const Eigen::Matrix3d& C,
                       bool split) {
    while (!hist.empty() && hist.front().frame + window <= f) hist.pop_front();
    bool reset = tf.restart_on_split_change && !hist.empty() && hist.back().split != split;
    LedTrajectoryFit pred;
    // The gate needs a prediction of the full degree (fewer points cannot extrapolate the
    // motion: a point's one predecessor predicts no velocity) with a degree of freedom to spare.
    if (!reset && static_cast<int>(hist.size()) >= tf.degree + 2 &&
        fitLedTrajectory(hist, f, tf.degree, pred)) {
      const double scale = static_cast<int>(hist.size()) >= tf.min_scale_frames
                               ? std::max(l.filter_scale, tf.min_scale)
                               : 1.0;
      const Eigen::Vector3d d = p - pred.p_T;
      const Eigen::Matrix3d S = scale * (C + pred.cov_T);
      Eigen::LDLT<Eigen::Matrix3d> ldlt(S);
      const double chi2 = d.dot(ldlt.solve(d));
      if (!(chi2 <= tf.gate_chi2)) reset = true;
    }
    if (reset) {
      hist.clear();
      l.filter_scale = 1;
    }
    hist.push_back({f, p, C, split});
    return reset;
  };
  o.raw_p_T = o.p_T;
  o.raw_cov_T = o.cov_T;
  if (l.filter_partner != r.id) {
    // A new pair: start from the common frames the two tracks still hold, gated one by one.
    hist.clear();
    l.filter_scale = 1;
    l.filter_partner = r.id;
    auto ir = r.samples.begin();
    for (const Sample& sl : l.samples) {
      if (sl.frame >= frame) break;
      while (ir != r.samples.end() && ir->frame < sl.frame) ++ir;
      if (ir == r.samples.end()) break;
      if (ir->frame != sl.frame) continue;
      Eigen::Vector3d p;
      Eigen::Matrix3d C;
      if (!triangulateRectifiedLed(geometry_, rect_.R1, sl.px, ir->px, sl.sigma_px, ir->sigma_px, p,
                                   C))
        continue;
      add(sl.frame, p, C, sl.split || ir->split);
    }
  }
  bool reset = add(frame, o.p_T, o.cov_T, l.samples.back().split || r.samples.back().split);
  LedTrajectoryFit fit;
  if (!fitLedTrajectory(hist, frame, tf.degree, fit)) {
    o.filtered_frames = 1;
    return reset;
  }
  if (fit.dof > 0 && fit.reduced_chi2 > tf.max_reduced_chi2) {
    // The window's points scatter more than their covariances allow: not one LED on a smooth
    // path (two LEDs sharing the track, a centre drifting with a neighbour's merge); its fit
    // would pass a biased point with an inflated covariance. This frame's point alone.
    hist.erase(hist.begin(), hist.end() - 1);
    l.filter_scale = 1;
    o.filtered_frames = 1;
    return true;
  }
  l.filter_scale = fit.dof > 0 ? fit.reduced_chi2 : 1.0;
  o.p_T = fit.p_T;
  o.cov_T = fit.cov_T;
  o.filtered_frames = static_cast<int>(hist.size());
  return reset;
}

double LedStereoTracker::offsetFor(const Track& l) const {
  for (const auto& [id, offset] : local_offset_)
    if (id == l.id) return offset;
  return row_offset_px_;
}

void LedStereoTracker::updateLocalOffsets(std::uint64_t frame) {
  local_offset_.clear();
  const double radius = options_.local_row_offset_radius_frac * rig_.left.width_px;
  if (!(radius > 0) || !row_offset_known_ || options_.row_offset_samples <= 0) {
    local_samples_.clear();
    return;
  }
  const double range = options_.local_row_offset_range_px;
  for (const Track& l : left_) {
    if (!l.seenAt(frame)) continue;
    for (const Track& r : right_) {
      if (!r.seenAt(frame)) continue;
      const Sample& a = l.samples.back();
      const Sample& b = r.samples.back();
      const double dy = a.px.y() - b.px.y();
      if (std::abs(dy - row_offset_px_) > range) continue;
      const double dd = a.px.x() - b.px.x() + geometry_.doffs_px;
      if (!(dd > 0)) continue;
      const double z = geometry_.fx_px * geometry_.baseline_m / dd;
      if (z < options_.min_depth_m || z > options_.max_depth_m) continue;
      local_samples_.push_back({a.px, dy, frame});
    }
  }
  const auto frames = static_cast<std::uint64_t>(options_.local_row_offset_frames);
  while (!local_samples_.empty() && local_samples_.front().frame + frames <= frame)
    local_samples_.pop_front();
  std::vector<double> v;
  for (const Track& l : left_) {
    if (!l.seenAt(frame)) continue;
    const Eigen::Vector2d p = l.samples.back().px;
    v.clear();
    for (const OffsetSample& s : local_samples_)
      if ((s.left_px - p).squaredNorm() <= radius * radius) v.push_back(s.dy);
    if (v.size() < static_cast<std::size_t>(options_.row_offset_min_samples)) continue;
    std::sort(v.begin(), v.end());
    const auto [best_lo, best_n] = densestCluster(v, range, options_.row_offset_min_samples);
    if (best_n == 0) continue;
    local_offset_.emplace_back(l.id, v[best_lo + best_n / 2]);
  }
}

StatusOr<LedFrame> LedStereoTracker::processBlobs(std::int64_t stamp_ns,
                                                  const std::vector<RectifiedBlob>& left,
                                                  const std::vector<RectifiedBlob>& right) {
  if (have_stamp_ && stamp_ns <= last_stamp_ns_)
    return Status::invalidArgument("stamp_ns", "must increase from frame to frame");
  for (int side = 0; side < 2; ++side) {
    const auto& blobs = side == 0 ? left : right;
    for (std::size_t i = 0; i < blobs.size(); ++i) {
      if (!blobs[i].px.allFinite() || !std::isfinite(blobs[i].sigma_px) || blobs[i].sigma_px < 0)
        return Status::invalidArgument(
            std::string(side == 0 ? "left_blobs[" : "right_blobs[") + std::to_string(i) + "]",
            "pixel must be finite and sigma >= 0");
    }
  }
  have_stamp_ = true;
  last_stamp_ns_ = stamp_ns;
  const std::uint64_t frame = frame_;

  associate(left_, left, frame, next_left_id_);
  associate(right_, right, frame, next_right_id_);

  const auto findTrack = [](std::vector<Track>& tracks, std::uint64_t id) -> Track* {
    for (Track& t : tracks)
      if (t.id == id) return &t;
    return nullptr;
  };
  // The residual row offset between the rectified views (calibration error: a principal point
  // or a rotation of the rig off by a little shifts every right row by a fraction of a pixel,
  // enough to swap LEDs whose rows differ by less). Once known, it is sampled from isolated
  // pairs -- a left and a right track that are each other's only row candidate -- and taken as
  // their running median.
  //
  // Bootstrap (until known): the offset can exceed row_tolerance_px (about 1.2 px for a
  // 1944 x 1458 tracker with the simulator's default calibration errors: it grows with the
  // focal length in pixels), and then no correct pair is consistent at offset 0, the isolated
  // pairs are all wrong ones and their median locks the estimate on a wrong value. So every
  // left/right pair seen now with |y_l - y_r| within max_row_offset_px + row_tolerance_px and a
  // depth in range casts its y_l - y_r; correct pairs pile up at the offset frame after frame,
  // wrong ones spread over the window. The offset is the median of the densest
  // +-kBootstrapHalfWidthPx cluster once it holds row_offset_min_samples and kBootstrapDensity
  // times the samples a uniform spread would put there.
  if (options_.row_offset_samples > 0 && !row_offset_known_) {
    const double window = options_.max_row_offset_px + options_.row_tolerance_px;
    for (const Track& l : left_) {
      if (!l.seenAt(frame)) continue;
      for (const Track& r : right_) {
        if (!r.seenAt(frame)) continue;
        const Sample& a = l.samples.back();
        const Sample& b = r.samples.back();
        const double dy = a.px.y() - b.px.y();
        if (std::abs(dy) > window) continue;
        const double dd = a.px.x() - b.px.x() + geometry_.doffs_px;
        if (!(dd > 0)) continue;
        const double z = geometry_.fx_px * geometry_.baseline_m / dd;
        if (z < options_.min_depth_m || z > options_.max_depth_m) continue;
        bootstrap_samples_.push_back(dy);
      }
    }
    const std::size_t cap = 4 * static_cast<std::size_t>(options_.row_offset_samples);
    while (bootstrap_samples_.size() > cap) bootstrap_samples_.pop_front();
    std::vector<double> v(bootstrap_samples_.begin(), bootstrap_samples_.end());
    std::sort(v.begin(), v.end());
    const auto [best_lo, best_n] = densestCluster(v, window, options_.row_offset_min_samples);
    if (best_n > 0) {
      const double median = v[best_lo + best_n / 2];
      row_offset_px_ = std::clamp(median, -options_.max_row_offset_px, options_.max_row_offset_px);
      row_offset_known_ = true;
      // The running median of isolated pairs starts from the cluster.
      row_offset_samples_.assign(v.begin() + static_cast<std::ptrdiff_t>(best_lo),
                                 v.begin() + static_cast<std::ptrdiff_t>(best_lo + best_n));
      while (row_offset_samples_.size() > static_cast<std::size_t>(options_.row_offset_samples))
        row_offset_samples_.pop_front();
      bootstrap_samples_.clear();
    }
  } else if (options_.row_offset_samples > 0) {
    std::vector<int> count_l(left_.size(), 0), count_r(right_.size(), 0), only_l(left_.size(), -1);
    for (std::size_t i = 0; i < left_.size(); ++i) {
      if (!left_[i].seenAt(frame)) continue;
      for (std::size_t j = 0; j < right_.size(); ++j) {
        if (!pairConsistent(left_[i], right_[j])) continue;
        ++count_l[i];
        ++count_r[j];
        only_l[i] = static_cast<int>(j);
      }
    }
    bool added = false;
    for (std::size_t i = 0; i < left_.size(); ++i) {
      if (count_l[i] != 1 || count_r[static_cast<std::size_t>(only_l[i])] != 1) continue;
      const Track& r = right_[static_cast<std::size_t>(only_l[i])];
      row_offset_samples_.push_back(left_[i].samples.back().px.y() - r.samples.back().px.y());
      added = true;
    }
    while (row_offset_samples_.size() > static_cast<std::size_t>(options_.row_offset_samples))
      row_offset_samples_.pop_front();
    if (added &&
        row_offset_samples_.size() >= static_cast<std::size_t>(options_.row_offset_min_samples)) {
      std::vector<double> v(row_offset_samples_.begin(), row_offset_samples_.end());
      std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2), v.end());
      row_offset_px_ =
          std::clamp(v[v.size() / 2], -options_.max_row_offset_px, options_.max_row_offset_px);
      row_offset_known_ = true;
    }
  }
  updateLocalOffsets(frame);
  // Until the offset is known, only isolated pairs are accepted: a pair among close rows could
  // be the wrong one by the very offset not yet removed.
  const bool isolated_only = options_.row_offset_samples > 0 && !row_offset_known_;

  // Existing pairs: kept while both tracks live and stay consistent; a pair whose tracks are
  // both alive but inconsistent now is dissolved; a pair with a track missing this frame waits.
  for (Track& l : left_) {
    if (l.partner == 0) continue;
    Track* r = findTrack(right_, l.partner);
    bool keep = options_.keep_matches && r != nullptr && r->partner == l.id;
    if (keep && l.seenAt(frame) && r->seenAt(frame)) {
      int n = 0;
      keep = pairConsistent(l, *r) && descriptorRms(l, *r, n) <= options_.max_descriptor_rms_px;
    }
    if (!keep) {
      if (r != nullptr && r->partner == l.id) r->partner = 0;
      l.partner = 0;
    }
  }
  for (Track& r : right_) {
    if (r.partner != 0 && findTrack(left_, r.partner) == nullptr) r.partner = 0;
    if (r.partner != 0 && findTrack(left_, r.partner)->partner != r.id) r.partner = 0;
  }

  LedFrame out;
  out.stamp_ns = stamp_ns;
  out.frame_index = frame;
  out.left_blobs = left.size();
  out.right_blobs = right.size();

  // New pairs by descriptor distance.
  struct Cand {
    double cost;
    int frames;
    std::size_t l, r;
  };
  std::vector<Cand> cands;
  for (std::size_t i = 0; i < left_.size(); ++i) {
    const Track& l = left_[i];
    if (l.partner != 0 || !l.seenAt(frame)) continue;
    for (std::size_t j = 0; j < right_.size(); ++j) {
      const Track& r = right_[j];
      if (r.partner != 0 || !pairConsistent(l, r)) continue;
      int n = 0;
      const double cost = descriptorRms(l, r, n);
      cands.push_back({cost, n, i, j});
    }
  }
  std::vector<double> best_l(left_.size(), kInf), second_l(left_.size(), kInf);
  std::vector<double> best_r(right_.size(), kInf), second_r(right_.size(), kInf);
  std::vector<int> arg_l(left_.size(), -1), arg_r(right_.size(), -1);
  const auto note = [](double c, std::size_t other, double& best, double& second, int& arg) {
    if (c < best) {
      second = best;
      best = c;
      arg = static_cast<int>(other);
    } else if (c < second) {
      second = c;
    }
  };
  for (const Cand& c : cands) {
    note(c.cost, c.r, best_l[c.l], second_l[c.l], arg_l[c.l]);
    note(c.cost, c.l, best_r[c.r], second_r[c.r], arg_r[c.r]);
  }
  std::vector<char> has_cand(left_.size(), 0);
  for (const Cand& c : cands) {
    has_cand[c.l] = 1;
    if (arg_l[c.l] != static_cast<int>(c.r) || arg_r[c.r] != static_cast<int>(c.l)) continue;
    if (c.cost > options_.max_descriptor_rms_px) continue;
    if (second_l[c.l] < c.cost + options_.ambiguity_gap_px ||
        second_r[c.r] < c.cost + options_.ambiguity_gap_px)
      continue;
    if (isolated_only && (second_l[c.l] < kInf || second_r[c.r] < kInf)) continue;
    left_[c.l].partner = right_[c.r].id;
    right_[c.r].partner = left_[c.l].id;
    left_[c.l].matched_since = frame;
    right_[c.r].matched_since = frame;
  }
  for (std::size_t i = 0; i < left_.size(); ++i)
    if (has_cand[i] && left_[i].partner == 0) ++out.ambiguous;
  if (options_.report_candidates) {
    for (const Cand& c : cands) {
      const Track& l = left_[c.l];
      const Track& r = right_[c.r];
      if (l.partner != 0 || r.partner != 0 || c.cost > options_.max_descriptor_rms_px) continue;
      const Sample& a = l.samples.back();
      const Sample& b = r.samples.back();
      LedObservation o;
      if (!triangulateRectifiedLed(geometry_, rect_.R1, a.px, b.px, a.sigma_px, b.sigma_px, o.p_T,
                                   o.cov_T))
        continue;
      o.left_track = l.id;
      o.right_track = r.id;
      o.left_rect_px = a.px;
      o.right_rect_px = b.px;
      o.descriptor_frames = c.frames;
      o.descriptor_rms_px = c.cost;
      o.matched_since = frame;
      o.from_split = a.split || b.split;
      out.candidates.push_back(o);
    }
  }

  // Triangulate the pairs seen now.
  for (Track& l : left_) {
    if (l.partner == 0) {
      l.filter.clear();
      l.filter_partner = 0;
    }
    if (l.partner == 0 || !l.seenAt(frame)) continue;
    Track* r = findTrack(right_, l.partner);
    if (r == nullptr || !r->seenAt(frame)) continue;
    const Sample& a = l.samples.back();
    const Sample& b = r->samples.back();
    LedObservation o;
    if (!triangulateRectifiedLed(geometry_, rect_.R1, a.px, b.px, a.sigma_px, b.sigma_px, o.p_T,
                                 o.cov_T) ||
        o.p_T.norm() < options_.min_depth_m || o.p_T.norm() > options_.max_depth_m * 2) {
      ++out.rejected_depth;
      continue;
    }
    o.left_track = l.id;
    o.right_track = r->id;
    o.left_rect_px = a.px;
    o.right_rect_px = b.px;
    o.descriptor_rms_px = descriptorRms(l, *r, o.descriptor_frames);
    o.matched_since = l.matched_since;
    o.from_split = a.split || b.split;
    if (options_.temporal.enabled && filterPair(l, *r, frame, o)) ++out.filter_resets;
    out.leds.push_back(o);
  }
  out.left_tracks = left_.size();
  out.right_tracks = right_.size();
  ++frame_;
  return out;
}

}  // namespace adit::tracking
