// LED blob detection (000_ffe26f2a8e264b69.txt, Sect. 2.1.1), marker graph matching (000,
// Algorithm 1) and the distance library (004_eb51918cca1b8cdd.txt, Sect. 4.1).
#include "adit/tracking/markers.hpp"

#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <numeric>
#include <random>

#include "adit/tracking/sources/sim/artefacts.hpp"
#include "adit/tracking/sources/sim/scanner.hpp"
#include "adit/tracking/sources/sim/scene.hpp"

namespace adit::tracking {
namespace {

using sim::LedConfig;
using sim::LedRenderer;

CameraModel smallCamera() {
  CameraModel m;
  m.name = "cam";
  m.width_px = 320;
  m.height_px = 256;
  m.fx_px = m.fy_px = 300;
  m.cx_px = 159.5;
  m.cy_px = 127.5;
  m.distortion.k1 = -0.12;
  m.distortion.k2 = 0.02;
  m.distortion.p1 = 0.001;
  return m;
}

// Camera at the origin looking along world +x, image "up" near +z.
Eigen::Isometry3d lookAlongX() {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear().col(0) = Eigen::Vector3d(0, -1, 0);
  T.linear().col(1) = Eigen::Vector3d(0, 0, -1);
  T.linear().col(2) = Eigen::Vector3d(1, 0, 0);
  return T;
}

std::shared_ptr<const sim::Scene> wallScene() {
  auto s = sim::Scene::create(sim::makePlaneScene({12, 0, 0}, {-1, 0, 0}));
  EXPECT_TRUE(s.isOk()) << s.status().toString();
  return s.isOk() ? *s : nullptr;
}

const std::vector<Eigen::Vector3d>& testLeds() {
  static const std::vector<Eigen::Vector3d> leds = {{3, 0.1234, 0.0567},  {3.2, -0.4321, 0.3141},
                                                    {2.8, 0.6, -0.5},     {3.1, -0.9, -0.7},
                                                    {3.05, 0.333, 0.444}, {2.9, -0.2, -0.25}};
  return leds;
}

// Worst distance from each projected LED to its nearest blob; also checks one blob per LED.
double worstCentroidError(const BlobDetection& det, const sim::LedRender& r) {
  EXPECT_EQ(det.blobs.size(), r.px.size());
  double worst = 0;
  for (const auto& px : r.px) {
    double best = std::numeric_limits<double>::infinity();
    for (const auto& b : det.blobs) best = std::min(best, (b.centre_px - px).norm());
    worst = std::max(worst, best);
  }
  return worst;
}

TEST(MarkerBlobs, CentroidsOfNoiselessRenderedLeds) {
  auto scene = wallScene();
  ASSERT_TRUE(scene);
  LedConfig lc;
  lc.read_noise_dn = 0;
  lc.background_gain = 0;
  lc.ambient_dn = 0;
  lc.energy_dn_at_1m = 6000;  // peak below 255 at ~3 m
  LedRenderer renderer(scene, lc);
  const CameraModel cam = smallCamera();
  auto r = renderer.render(cam, lookAlongX(), testLeds(), 1);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  auto det = detectBlobs(r->image);
  ASSERT_TRUE(det.isOk()) << det.status().toString();
  const double worst = worstCentroidError(*det, *r);
  double sigma = 0;
  for (const auto& b : det->blobs) {
    EXPECT_FALSE(b.saturated);
    EXPECT_LT(b.elongation, 1.3);
    sigma = std::max(sigma, b.sigma_px);
  }
  std::printf("noiseless 8-bit LEDs: worst centroid error %.4f px, max sigma %.3f px\n", worst,
              sigma);
  EXPECT_LT(worst, 0.05);
  // psf 0.8 px and a 5 mm disc at 3 m (0.25 px radius): sigma ~0.8-0.9 px (plus quantisation).
  EXPECT_GT(sigma, 0.6);
  EXPECT_LT(sigma, 1.2);

  // The same image at 16 bits (x 256) gives the same centroids.
  cv::Mat img16;
  r->image.convertTo(img16, CV_16UC1, 256.0);
  auto det16 = detectBlobs(img16);
  ASSERT_TRUE(det16.isOk());
  ASSERT_EQ(det16->blobs.size(), det->blobs.size());
  for (std::size_t i = 0; i < det->blobs.size(); ++i) {
    EXPECT_LT((det16->blobs[i].centre_px - det->blobs[i].centre_px).norm(), 1e-9);
  }
}

TEST(MarkerBlobs, NoisyAndSaturatedLeds) {
  auto scene = wallScene();
  ASSERT_TRUE(scene);
  LedConfig lc;  // defaults: dark textured wall, ambient 1 DN, read noise 1 DN
  lc.energy_dn_at_1m = 6000;
  LedRenderer renderer(scene, lc);
  const CameraModel cam = smallCamera();
  double worst = 0;
  for (std::uint64_t seed = 1; seed <= 10; ++seed) {
    auto r = renderer.render(cam, lookAlongX(), testLeds(), seed);
    ASSERT_TRUE(r.isOk());
    auto det = detectBlobs(r->image);
    ASSERT_TRUE(det.isOk());
    worst = std::max(worst, worstCentroidError(*det, *r));
  }
  std::printf("read noise 1 DN, ~650 DN blobs: worst centroid error %.4f px over 10 images\n",
              worst);
  // Documented bound: with 1 DN noise on a 11x11 window and ~650 DN of blob energy the centroid
  // std is ~ sigma_n * sqrt(sum (u - c)^2) / E ~ 0.05 px; 0.2 px is ~4 sigma.
  EXPECT_LT(worst, 0.2);

  lc.exposure = 10;  // saturates the blobs
  LedRenderer bright(scene, lc);
  auto r = bright.render(cam, lookAlongX(), testLeds(), 3);
  ASSERT_TRUE(r.isOk());
  auto det = detectBlobs(r->image);
  ASSERT_TRUE(det.isOk());
  for (const auto& b : det->blobs) EXPECT_TRUE(b.saturated);
  const double worst_sat = worstCentroidError(*det, *r);
  std::printf("saturated LEDs: worst centroid error %.4f px\n", worst_sat);
  EXPECT_LT(worst_sat, 0.2);  // clipping is symmetric: the centroid stays close
}

TEST(MarkerBlobs, RejectionRules) {
  cv::Mat img(100, 120, CV_8UC1, cv::Scalar(10));
  const auto put = [&](int u, int v, int value) {
    img.at<std::uint8_t>(v, u) = static_cast<std::uint8_t>(value);
  };
  // A good 3x3 blob centred on (30, 30).
  for (int dv = -1; dv <= 1; ++dv)
    for (int du = -1; du <= 1; ++du) put(30 + du, 30 + dv, (du == 0 && dv == 0) ? 200 : 100);
  put(60, 20, 200);  // hot pixel: too small
  for (int v = 60; v < 95; ++v)
    for (int u = 40; u < 110; ++u) put(u, v, 150);  // a lit patch: too large (2450 > ... see below)
  for (int u = 70; u < 90; ++u) put(u, 40, 180), put(u, 41, 180);  // streak: elongated
  for (int v = 10; v < 13; ++v)
    for (int u = 0; u < 3; ++u) put(u, v, 180);  // at the border
  BlobOptions o;
  o.max_area_px = 2000;
  auto det = detectBlobs(img, o);
  ASSERT_TRUE(det.isOk()) << det.status().toString();
  EXPECT_EQ(det->background_dn, 10.0);
  ASSERT_EQ(det->blobs.size(), 1u);
  EXPECT_NEAR(det->blobs[0].centre_px.x(), 30.0, 1e-9);
  EXPECT_NEAR(det->blobs[0].centre_px.y(), 30.0, 1e-9);
  EXPECT_EQ(det->blobs[0].area_px, 9);
  EXPECT_EQ(det->rejectedCount(BlobRejectReason::kTooSmall), 1u);
  EXPECT_EQ(det->rejectedCount(BlobRejectReason::kTooLarge), 1u);
  EXPECT_EQ(det->rejectedCount(BlobRejectReason::kAtBorder), 1u);
  EXPECT_EQ(det->rejectedCount(BlobRejectReason::kElongated), 1u);
  EXPECT_STREQ(blobRejectReasonName(BlobRejectReason::kElongated), "elongated");
}

TEST(MarkerBlobs, BadInputIsNamed) {
  EXPECT_EQ(detectBlobs(cv::Mat()).status().field(), "image");
  EXPECT_EQ(detectBlobs(cv::Mat(10, 10, CV_32FC1, cv::Scalar(0))).status().field(), "image");
  BlobOptions o;
  o.max_area_px = 1;
  EXPECT_EQ(detectBlobs(cv::Mat(10, 10, CV_8UC1, cv::Scalar(0)), o).status().field(),
            "max_area_px");
  o = {};
  o.threshold_sigma = std::numeric_limits<double>::quiet_NaN();
  EXPECT_EQ(detectBlobs(cv::Mat(10, 10, CV_8UC1, cv::Scalar(0)), o).status().field(),
            "threshold_sigma");
}

// ----- Graph matching -----

Eigen::Isometry3d randomPose(std::mt19937& rng) {
  std::normal_distribution<double> n(0, 1);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = Eigen::Quaterniond(n(rng), n(rng), n(rng), n(rng)).normalized().toRotationMatrix();
  T.translation() = Eigen::Vector3d(n(rng), n(rng), n(rng)) * 2.0;
  return T;
}

TEST(MarkerGraph, HalfOccludedWithSpuriousPointsMatchesExactly) {
  auto layout = sim::makeMarkerLayout({}, 7);
  ASSERT_TRUE(layout.isOk()) << layout.status().toString();
  const std::vector<Eigen::Vector3d>& ref = *layout;
  ASSERT_EQ(ref.size(), 12u);
  std::mt19937 rng(42);
  std::normal_distribution<double> noise(0, 0.1e-3);
  std::uniform_real_distribution<double> box(-0.15, 0.15);
  int trials_ok = 0;
  const int trials = 30;
  for (int t = 0; t < trials; ++t) {
    std::vector<int> idx(12);
    std::iota(idx.begin(), idx.end(), 0);
    std::shuffle(idx.begin(), idx.end(), rng);
    idx.resize(6);  // 6 of 12 occluded
    const Eigen::Isometry3d T = randomPose(rng);
    std::vector<Eigen::Vector3d> obs;
    std::vector<int> truth;
    for (int i : idx) {
      obs.push_back(T * ref[static_cast<std::size_t>(i)] +
                    Eigen::Vector3d(noise(rng), noise(rng), noise(rng)));
      truth.push_back(i);
    }
    for (int s = 0; s < 2; ++s) {  // spurious points (reflections) among the markers
      obs.push_back(T * Eigen::Vector3d(box(rng), 0.5 * box(rng), 0.25 * box(rng)));
      truth.push_back(-1);
    }
    auto m = matchMarkerGraph(obs, ref);
    ASSERT_TRUE(m.isOk()) << m.status().toString();
    EXPECT_EQ(m->matched, 6) << "trial " << t;
    EXPECT_EQ(m->reference_index, truth) << "trial " << t;
    EXPECT_LT(m->max_distance_error_m, 1e-3);
    trials_ok += (m->reference_index == truth);
  }
  std::printf("12-marker layout, 6 occluded + 2 spurious, 0.1 mm noise: %d/%d exact\n", trials_ok,
              trials);

  // All visible, no noise: identity-like full match.
  auto full = matchMarkerGraph(ref, ref);
  ASSERT_TRUE(full.isOk());
  EXPECT_EQ(full->matched, 12);
  for (int i = 0; i < 12; ++i) EXPECT_EQ(full->reference_index[static_cast<std::size_t>(i)], i);
}

TEST(MarkerGraph, BadInputAndNoMatchAreNamed) {
  auto layout = sim::makeMarkerLayout({}, 7);
  ASSERT_TRUE(layout.isOk());
  GraphMatchOptions o;
  o.tolerance_m = 0;
  EXPECT_EQ(matchMarkerGraph(*layout, *layout, o).status().field(), "options.tolerance_m");
  o.tolerance_m = -1e-3;
  EXPECT_EQ(matchMarkerGraph(*layout, *layout, o).status().field(), "options.tolerance_m");
  o.tolerance_m = std::numeric_limits<double>::quiet_NaN();
  EXPECT_EQ(matchMarkerGraph(*layout, *layout, o).status().field(), "options.tolerance_m");
  o = {};
  o.min_matches = 2;
  EXPECT_EQ(matchMarkerGraph(*layout, *layout, o).status().field(), "options.min_matches");
  const std::vector<Eigen::Vector3d> two = {{0, 0, 0}, {1, 0, 0}};
  EXPECT_EQ(matchMarkerGraph(two, *layout).status().field(), "observed_points");
  EXPECT_EQ(matchMarkerGraph(*layout, two).status().field(), "reference_points");
  auto bad = *layout;
  bad[3].x() = std::numeric_limits<double>::infinity();
  EXPECT_EQ(matchMarkerGraph(bad, *layout).status().field(), "observed_points");
  // Points of another shape (much larger) match nothing.
  std::vector<Eigen::Vector3d> other;
  for (const auto& p : *layout) other.push_back(p * 3.0);
  auto none = matchMarkerGraph(other, *layout);
  EXPECT_EQ(none.status().code(), StatusCode::kNotFound);
  EXPECT_EQ(none.status().field(), "observed_points");
}

// ----- Distance library (004, Sect. 4.1) -----

TEST(MarkerLibrary, FindsFiveObservedMarkersAmongSixty) {
  std::mt19937 rng(2024);
  std::uniform_real_distribution<double> ux(-1.0, 1.0), uy(-0.5, 0.5), uz(-0.25, 0.25);
  std::vector<Eigen::Vector3d> map;
  while (map.size() < 60) {  // markers stuck on an object, at least 3 cm apart
    const Eigen::Vector3d p(ux(rng), uy(rng), uz(rng));
    bool ok = true;
    for (const auto& q : map) ok = ok && (p - q).norm() > 0.03;
    if (ok) map.push_back(p);
  }
  auto lib = DistanceLibrary::build(map);
  ASSERT_TRUE(lib.isOk()) << lib.status().toString();
  ASSERT_EQ(lib->entries().size(), 60u * 59u / 2u);
  EXPECT_TRUE(
      std::is_sorted(lib->entries().begin(), lib->entries().end(),
                     [](const auto& a, const auto& b) { return a.distance_m < b.distance_m; }));
  std::normal_distribution<double> noise(0, 0.1e-3);
  int exact = 0;
  const int trials = 30;
  for (int t = 0; t < trials; ++t) {
    // A camera sees a local patch: the 5 map markers nearest a random map marker.
    const Eigen::Vector3d c = map[static_cast<std::size_t>(rng() % 60)];
    std::vector<int> idx(60);
    std::iota(idx.begin(), idx.end(), 0);
    std::sort(idx.begin(), idx.end(), [&](int a, int b) {
      return (map[static_cast<std::size_t>(a)] - c).norm() <
             (map[static_cast<std::size_t>(b)] - c).norm();
    });
    idx.resize(5);
    std::shuffle(idx.begin(), idx.end(), rng);
    const Eigen::Isometry3d T = randomPose(rng);
    std::vector<Eigen::Vector3d> obs;
    for (int i : idx) {
      obs.push_back(T * map[static_cast<std::size_t>(i)] +
                    Eigen::Vector3d(noise(rng), noise(rng), noise(rng)));
    }
    auto m = lib->locate(obs);
    ASSERT_TRUE(m.isOk()) << m.status().toString();
    EXPECT_EQ(m->matched, 5);
    EXPECT_EQ(m->reference_index, idx) << "trial " << t;
    exact += (m->reference_index == idx);
  }
  std::printf("distance library: 5 of 60 markers, 0.1 mm noise: %d/%d exact\n", exact, trials);

  // 004's working-range cap (here 0.6 m) and one spurious point among the observed ones.
  auto capped = DistanceLibrary::build(map, 0.6);
  ASSERT_TRUE(capped.isOk());
  EXPECT_LT(capped->entries().size(), lib->entries().size());
  EXPECT_LE(capped->entries().back().distance_m, 0.6);
  std::uniform_real_distribution<double> off(-0.1, 0.1);
  int exact_spurious = 0;
  for (int t = 0; t < trials; ++t) {
    const Eigen::Vector3d c = map[static_cast<std::size_t>(rng() % 60)];
    std::vector<int> idx(60);
    std::iota(idx.begin(), idx.end(), 0);
    std::sort(idx.begin(), idx.end(), [&](int a, int b) {
      return (map[static_cast<std::size_t>(a)] - c).norm() <
             (map[static_cast<std::size_t>(b)] - c).norm();
    });
    idx.resize(5);
    const Eigen::Isometry3d T = randomPose(rng);
    std::vector<Eigen::Vector3d> obs;
    for (int i : idx) {
      obs.push_back(T * map[static_cast<std::size_t>(i)] +
                    Eigen::Vector3d(noise(rng), noise(rng), noise(rng)));
    }
    obs.insert(obs.begin() + 2, T * (c + Eigen::Vector3d(off(rng), off(rng), off(rng))));
    idx.insert(idx.begin() + 2, -1);
    auto m = capped->locate(obs);
    ASSERT_TRUE(m.isOk()) << m.status().toString();
    EXPECT_EQ(m->reference_index, idx) << "trial " << t;
    exact_spurious += (m->reference_index == idx);
  }
  std::printf("capped library (0.6 m), 5 markers + 1 spurious: %d/%d exact\n", exact_spurious,
              trials);
  EXPECT_EQ(DistanceLibrary::build(map, -1.0).status().field(), "max_distance_m");
  EXPECT_EQ(lib->locate({{0, 0, 0}, {1, 0, 0}}).status().field(), "observed_points");
  EXPECT_EQ(DistanceLibrary::build({{0, 0, 0}}).status().field(), "map_points");
}

}  // namespace
}  // namespace adit::tracking
