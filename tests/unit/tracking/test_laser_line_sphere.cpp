// Stripe centres on a curved surface through the stereo triangulation: the simulator's
// handheld scanner over one ball of the ball bar (004_eb51918cca1b8cdd.txt, Sect. 5.2), both
// cameras rendered, extracted (extractLaserLine), triangulated with the true rig
// (triangulateStripe); the points must lie on the known sphere. The simulator renders the
// laser's Lambertian irradiance on the surface (view-independent), point-sampled per pixel, so
// the raw profiles of both cameras peak at one surface point (off the sheet's centre plane
// where the sheet cuts the ball off its centre): an estimator of that peak triangulates onto
// the sphere; the DoG parabola, which each camera's foreshortening skews differently, does not.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <map>
#include <vector>

#include "adit/tracking/calibration.hpp"
#include "adit/tracking/laser_line.hpp"
#include "rendered_stripes.hpp"

namespace adit::tracking {
namespace {

constexpr int kBands = 4;  // polar angle from the ball's top: 0-20, 20-40, 40-60, 60-80 deg

struct BandMeans {
  double sum_m[kBands] = {0, 0, 0, 0};
  int count[kBands] = {0, 0, 0, 0};
  double mean(int b) const { return count[b] ? sum_m[b] / count[b] : 0.0; }
};

// Adds the signed distances from the sphere of the pair's triangulated points (those within
// 2 mm of it and above its equator: the plate's points are not the ball's).
void addDistances(const test::SphereStripePair& pair, LineMethod method, BandMeans& out) {
  LineExtractionOptions eo;
  eo.method = method;
  auto l = extractLaserLine(pair.left, eo);
  auto r = extractLaserLine(pair.right, eo);
  ASSERT_TRUE(l && r);
  RectificationOptions ro;
  ro.alpha = 1;  // as LineScanner::create
  auto rect = computeRectification(pair.rig, ro);
  ASSERT_TRUE(rect);
  auto tri = triangulateStripe(pair.rig, *rect, *l, *r);
  ASSERT_TRUE(tri);
  for (const StripePoint3& p : tri->points) {
    const Eigen::Vector3d v = pair.T_W_L * p.p_L - pair.centre_W;
    const double e = v.norm() - pair.radius_m;
    if (std::abs(e) > 2e-3 || v.z() < 0) continue;
    const double polar_deg = std::acos(std::clamp(v.z() / v.norm(), -1.0, 1.0)) * 180 / M_PI;
    const int b = static_cast<int>(polar_deg / 20);
    if (b >= kBands) continue;
    out.sum_m[b] += e;
    ++out.count[b];
  }
}

// The sheet through the ball's centre and 4, 8, 12, 16 mm off it, the ball in the image's
// middle and 40 mm along the stripe: noise-free renders (8-bit quantisation only).
TEST(LaserLineSphere, RawPeakTriangulatesOntoTheSurface) {
  std::map<LineMethod, BandMeans> means;
  for (double dy_m : {0.0, 0.04}) {
    for (double dx_m : {0.0, 0.004, 0.008, 0.012, 0.016}) {
      auto pair = test::renderSphereStripePair(dx_m, dy_m, 0.0, 1);
      ASSERT_TRUE(pair) << pair.status().toString();
      for (LineMethod m :
           {LineMethod::kDogParabola, LineMethod::kDogGaussian, LineMethod::kDogRawPeak})
        addDistances(*pair, m, means[m]);
    }
  }
  for (const auto& [m, bm] : means) {
    std::printf("%-12s mean distance from the sphere, 0-20/20-40/40-60/60-80 deg:",
                m == LineMethod::kDogParabola   ? "DoG+parabola"
                : m == LineMethod::kDogGaussian ? "DoG+Gaussian"
                                                : "DoG+raw peak");
    for (int b = 0; b < kBands; ++b) std::printf(" %+.4f (%d)", 1e3 * bm.mean(b), bm.count[b]);
    std::printf(" mm\n");
    for (int b = 0; b < kBands; ++b) EXPECT_GT(bm.count[b], 60) << b;
  }
  // The default's points lie up to 0.14 mm inside; the raw peak's within 0.03 mm everywhere.
  double worst_parabola = 0, worst_raw = 0;
  for (int b = 0; b < kBands; ++b) {
    worst_parabola = std::max(worst_parabola, std::abs(means[LineMethod::kDogParabola].mean(b)));
    worst_raw = std::max(worst_raw, std::abs(means[LineMethod::kDogRawPeak].mean(b)));
    EXPECT_LT(std::abs(means[LineMethod::kDogRawPeak].mean(b)), 0.03e-3) << "band " << b;
  }
  EXPECT_GT(worst_parabola, 0.1e-3);
  RecordProperty("worst_band_parabola_mm", std::to_string(1e3 * worst_parabola));
  RecordProperty("worst_band_raw_peak_mm", std::to_string(1e3 * worst_raw));
}

// Per-row noise with the simulator's read noise (1.5 DN): each method's centres on noisy renders
// against its own on the noise-free render, robust sigma (1.4826 MAD) over both cameras.
TEST(LaserLineSphere, RawPeakCorrectionKeepsTheParabolasNoise) {
  std::map<LineMethod, std::vector<double>> dev;
  for (double dx_m : {0.0, 0.008}) {
    auto clean = test::renderSphereStripePair(dx_m, 0.0, 0.0, 1);
    ASSERT_TRUE(clean);
    for (std::uint64_t seed : {11, 13, 15}) {
      auto noisy = test::renderSphereStripePair(dx_m, 0.0, 1.5, seed);
      ASSERT_TRUE(noisy);
      for (LineMethod m :
           {LineMethod::kDogParabola, LineMethod::kDogGaussian, LineMethod::kDogRawPeak}) {
        LineExtractionOptions eo;
        eo.method = m;
        for (const auto& [a, b] :
             {std::pair{&clean->left, &noisy->left}, std::pair{&clean->right, &noisy->right}}) {
          auto ca = extractLaserLine(*a, eo);
          auto nb = extractLaserLine(*b, eo);
          ASSERT_TRUE(ca && nb);
          std::map<int, double> ref;
          for (const LinePoint& p : ca->points) ref[p.row] = p.col_px;
          for (const LinePoint& p : nb->points) {
            const auto it = ref.find(p.row);
            if (it != ref.end()) dev[m].push_back(std::abs(p.col_px - it->second));
          }
        }
      }
    }
  }
  std::map<LineMethod, double> sigma;
  for (auto& [m, d] : dev) {
    ASSERT_GT(d.size(), 500u);
    std::nth_element(d.begin(), d.begin() + static_cast<std::ptrdiff_t>(d.size() / 2), d.end());
    sigma[m] = 1.4826 * d[d.size() / 2];
    std::printf("method %d: robust per-row sigma %.4f px over %zu rows\n", static_cast<int>(m),
                sigma[m], d.size());
  }
  EXPECT_LT(sigma[LineMethod::kDogRawPeak], 1.5 * sigma[LineMethod::kDogParabola]);
  EXPECT_LT(sigma[LineMethod::kDogRawPeak], 0.75 * sigma[LineMethod::kDogGaussian]);
}

}  // namespace
}  // namespace adit::tracking
