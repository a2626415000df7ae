// Registration to a reference (002_520b8a1c6b683a35.txt Sect. V-A): depth-binned thinning with
// exact counts, outlier clipping, and ICP recovering a known transform on an analytic tunnel.
#include "adit/tracking/registration.hpp"
#include "support/scenes.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <numbers>
#include <random>
#include <vector>

namespace adit::tracking {
namespace {

constexpr double kPi = std::numbers::pi;

using test::makePose;  // tests/support/scenes.hpp

// An analytic tunnel along x: the wall at radius r(theta, x) around the x axis, rough at
// several scales (separable bumps, not helical ones, which would leave a screw motion nearly
// free) so that every degree of freedom is constrained, as by a mine's rock walls.
Eigen::Vector3f tunnelPoint(double x, double theta) {
  const double r = 2.0 + 0.15 * std::sin(3 * theta) * std::cos(2 * x) +
                   0.08 * std::cos(11 * theta + 1) * std::sin(5 * x + 0.5) +
                   0.05 * std::sin(17 * theta) * std::cos(9 * x + 1) + 0.05 * std::cos(theta);
  return Eigen::Vector3f(static_cast<float>(x), static_cast<float>(r * std::cos(theta)),
                         static_cast<float>(r * std::sin(theta)));
}

// Grid samples of the tunnel over x in [x0, x1), spacing ds (m, along x and along the wall),
// shifted by `phase` (a fraction of a step) so two samplings do not share points.
std::vector<Eigen::Vector3f> sampleTunnel(double x0, double x1, double ds, double phase) {
  std::vector<Eigen::Vector3f> pts;
  const int n_theta = static_cast<int>(std::round(2 * kPi * 2.0 / ds));
  for (double x = x0 + phase * ds; x < x1; x += ds)
    for (int k = 0; k < n_theta; ++k)
      pts.push_back(tunnelPoint(x, 2 * kPi * (k + phase) / n_theta));
  return pts;
}

std::vector<Eigen::Vector3f> transformed(const Eigen::Isometry3d& T,
                                         const std::vector<Eigen::Vector3f>& pts) {
  std::vector<Eigen::Vector3f> out;
  out.reserve(pts.size());
  for (const auto& p : pts) out.push_back((T * p.cast<double>()).cast<float>());
  return out;
}

double rotationErrorDeg(const Eigen::Isometry3d& A, const Eigen::Isometry3d& B) {
  return Eigen::AngleAxisd(A.linear().transpose() * B.linear()).angle() * 180 / kPi;
}

// --- Thinning ---------------------------------------------------------------------------------

// Bins of known sizes along the depth axis; heights distinct and shuffled.
struct BinnedCloud {
  std::vector<Eigen::Vector3f> points;
  std::vector<std::size_t> bin_of;  // per point
  std::vector<std::size_t> bin_size;
};

BinnedCloud makeBinnedCloud(const std::vector<std::size_t>& sizes, double bin_m) {
  BinnedCloud c;
  c.bin_size = sizes;
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> inside(0.05, 0.95);
  for (std::size_t b = 0; b < sizes.size(); ++b)
    for (std::size_t i = 0; i < sizes[b]; ++i) {
      // depth in the middle part of bin b, height i * 1 mm (distinct), y random.
      const double depth = (static_cast<double>(b) + inside(rng)) * bin_m;
      c.points.emplace_back(static_cast<float>(depth), static_cast<float>(inside(rng)),
                            static_cast<float>(0.001 * static_cast<double>(i)));
      c.bin_of.push_back(b);
    }
  // Shuffle so the input order says nothing about bins or heights.
  std::vector<std::size_t> order(c.points.size());
  for (std::size_t i = 0; i < order.size(); ++i) order[i] = i;
  std::shuffle(order.begin(), order.end(), rng);
  BinnedCloud s = c;
  for (std::size_t i = 0; i < order.size(); ++i) {
    s.points[i] = c.points[order[i]];
    s.bin_of[i] = c.bin_of[order[i]];
  }
  return s;
}

TEST(Thinning, KeepsAtMostMaxPointsPerDepthBin) {
  const std::vector<std::size_t> sizes = {50, 200, 201, 1000, 0, 3, 450};
  const BinnedCloud cloud = makeBinnedCloud(sizes, 0.1);
  ThinningConfig config;  // 0.1 m bins, 200 per bin, depth along x, height along z
  const auto kept = thinByDepthBins(cloud.points, config);
  ASSERT_TRUE(kept.isOk()) << kept.status().toString();
  std::vector<std::size_t> per_bin(sizes.size(), 0);
  for (std::size_t i : *kept) ++per_bin[cloud.bin_of[i]];
  std::size_t total = 0;
  for (std::size_t b = 0; b < sizes.size(); ++b) {
    EXPECT_EQ(per_bin[b], std::min<std::size_t>(sizes[b], 200)) << "bin " << b;
    total += std::min<std::size_t>(sizes[b], 200);
  }
  EXPECT_EQ(kept->size(), total);
  EXPECT_TRUE(std::is_sorted(kept->begin(), kept->end()));
}

TEST(Thinning, DecimatesEvenlyOverHeight) {
  // One bin of 1000 points with heights 0, 1, ..., 999 mm: ranks floor(k 1000 / 200) = 5 k.
  const BinnedCloud cloud = makeBinnedCloud({1000}, 0.1);
  const auto kept = thinByDepthBins(cloud.points, ThinningConfig{});
  ASSERT_TRUE(kept.isOk());
  std::vector<long> heights_mm;
  for (std::size_t i : *kept) heights_mm.push_back(std::lround(cloud.points[i].z() * 1000.0));
  std::sort(heights_mm.begin(), heights_mm.end());
  ASSERT_EQ(heights_mm.size(), 200u);
  for (std::size_t k = 0; k < 200; ++k) EXPECT_EQ(heights_mm[k], static_cast<long>(5 * k));
}

TEST(Thinning, DepthFromSensorPose) {
  // The same cloud seen by a camera at the origin looking along +x (z_S = x_M) with its y axis
  // down along -z_M (height = -y_S = z_M): the same bins and the same points as the axis rule.
  const BinnedCloud cloud = makeBinnedCloud({10, 300, 250}, 0.1);
  ThinningConfig by_sensor;
  Eigen::Isometry3d T_M_S = Eigen::Isometry3d::Identity();
  T_M_S.linear().col(0) = Eigen::Vector3d(0, -1, 0);  // x_S
  T_M_S.linear().col(1) = Eigen::Vector3d(0, 0, -1);  // y_S (down)
  T_M_S.linear().col(2) = Eigen::Vector3d(1, 0, 0);   // z_S (forward)
  by_sensor.T_M_S = T_M_S;
  const auto a = thinByDepthBins(cloud.points, by_sensor);
  const auto b = thinByDepthBins(cloud.points, ThinningConfig{});
  ASSERT_TRUE(a.isOk()) << a.status().toString();
  ASSERT_TRUE(b.isOk());
  EXPECT_EQ(a->size(), 10u + 200u + 200u);
  EXPECT_EQ(*a, *b);

  // Moving the sensor 0.05 m forward shifts every point by half a bin: bins regroup.
  T_M_S.translation() = Eigen::Vector3d(0.05, 0, 0);
  by_sensor.T_M_S = T_M_S;
  const auto shifted = thinByDepthBins(cloud.points, by_sensor);
  ASSERT_TRUE(shifted.isOk());
  EXPECT_NE(*shifted, *b);
}

TEST(Thinning, SkipsNonFinitePointsAndRejectsBadConfig) {
  std::vector<Eigen::Vector3f> pts = {Eigen::Vector3f(0.01f, 0, 0),
                                      Eigen::Vector3f(std::nanf(""), 0, 0),
                                      Eigen::Vector3f(0.02f, 0, INFINITY)};
  const auto kept = thinByDepthBins(pts, ThinningConfig{});
  ASSERT_TRUE(kept.isOk());
  EXPECT_EQ(*kept, std::vector<std::size_t>{0});

  ThinningConfig bad;
  bad.depth_bin_m = 0;
  EXPECT_EQ(thinByDepthBins(pts, bad).status().field(), "depth_bin_m");
  bad = ThinningConfig{};
  bad.max_points_per_bin = 0;
  EXPECT_EQ(thinByDepthBins(pts, bad).status().field(), "max_points_per_bin");
  bad = ThinningConfig{};
  bad.depth_axis_M = Eigen::Vector3d::Zero();
  EXPECT_EQ(thinByDepthBins(pts, bad).status().field(), "depth_axis_M");
  bad = ThinningConfig{};
  Eigen::Isometry3d sheared = Eigen::Isometry3d::Identity();
  sheared.linear()(0, 1) = 0.5;
  bad.T_M_S = sheared;
  EXPECT_EQ(thinByDepthBins(pts, bad).status().field(), "T_M_S");
}

// --- Nearest neighbours -----------------------------------------------------------------------

TEST(NearestNeighbourDistances, ExactOnAGrid) {
  std::vector<Eigen::Vector3f> ref;
  for (int i = 0; i < 10; ++i)
    for (int j = 0; j < 10; ++j)
      ref.emplace_back(0.1f * static_cast<float>(i), 0.1f * static_cast<float>(j), 0.0f);
  const std::vector<Eigen::Vector3f> query = {
      Eigen::Vector3f(0.3f, 0.4f, 0.02f), Eigen::Vector3f(0.5f, 0.5f, -0.07f),
      Eigen::Vector3f(2.0f, 0.0f, 0.0f), Eigen::Vector3f(std::nanf(""), 0, 0)};
  const auto d = nearestNeighbourDistances(query, ref);
  ASSERT_TRUE(d.isOk());
  EXPECT_NEAR((*d)[0], 0.02, 1e-6);
  EXPECT_NEAR((*d)[1], 0.07, 1e-6);
  EXPECT_NEAR((*d)[2], 1.1, 1e-6);
  EXPECT_TRUE(std::isnan((*d)[3]));
  EXPECT_EQ(nearestNeighbourDistances(query, {}).status().field(), "reference");
}

// --- ICP --------------------------------------------------------------------------------------

class RegistrationTest : public ::testing::Test {
 protected:
  void SetUp() override {
    // Reference: 2 cm grid over 6 m of tunnel (a ground-truth scan); model: a different,
    // coarser sampling of the middle 4 m, seen through a known transform.
    reference_ = sampleTunnel(-1.0, 5.0, 0.02, 0.0);
    model_true_R_ = sampleTunnel(0.0, 4.0, 0.04, 0.37);
    T_R_M_true_ = makePose(0.02, -0.015, 0.03, Eigen::Vector3d(0.08, -0.05, 0.06));
    model_M_ = transformed(T_R_M_true_.inverse(), model_true_R_);
  }
  std::vector<Eigen::Vector3f> reference_, model_true_R_, model_M_;
  Eigen::Isometry3d T_R_M_true_;
};

TEST_F(RegistrationTest, RecoversAKnownTransform) {
  RegistrationConfig config;  // identity initial alignment: the model starts ~12 cm, 2 deg off
  config.thinning.depth_axis_M = Eigen::Vector3d::UnitX();
  const auto r = registerPointCloud(model_M_, reference_, config);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_TRUE(r->converged);
  EXPECT_EQ(r->input_points, model_M_.size());
  EXPECT_EQ(r->clipped_points, 0u);
  // 4 m of tunnel in 0.1 m bins, each with far more than 200 points: 40 x 200 (+ at most one
  // partial bin at each end that the transform's tilt may create).
  EXPECT_GE(r->icp_points, 39u * 200u);
  EXPECT_LE(r->icp_points, 42u * 200u);
  const Eigen::Vector3d dt = r->T_R_M.translation() - T_R_M_true_.translation();
  EXPECT_LT(dt.norm(), 0.001) << dt.transpose();
  EXPECT_LT(rotationErrorDeg(r->T_R_M, T_R_M_true_), 0.02);
  EXPECT_GT(r->rms_before_m, 0.05);
  // After registration the point-to-point residual is the reference's sampling (2 cm grid on
  // a rough wall: about 8 mm to the nearest sample).
  EXPECT_LT(r->rms_after_m, 0.01);
  EXPECT_EQ(r->inliers, r->icp_points);
  EXPECT_NEAR(r->inlier_rms_m, r->rms_after_m, 1e-12);
  // correction_R composes with the initial alignment to the result.
  EXPECT_TRUE((r->correction_R * config.T_R_M_initial).matrix().isApprox(r->T_R_M.matrix(), 1e-12));
  EXPECT_GT(r->mean_displacement_m, 0.05);
}

TEST_F(RegistrationTest, StartsFromTheInitialAlignment) {
  // The model is 37 cm and 10 degrees off; registration starts from the given initial
  // alignment (002 aligns "approximately by hand" first), here within 4 cm and 1 degree.
  const Eigen::Isometry3d T_far = makePose(0.05, -0.05, 0.17, Eigen::Vector3d(0.3, -0.2, 0.1));
  const std::vector<Eigen::Vector3f> model_M = transformed(T_far.inverse(), model_true_R_);
  RegistrationConfig config;
  config.clip_distance_m = 0;  // nothing would survive clipping at identity
  config.T_R_M_initial = T_far * makePose(0.01, 0, -0.01, Eigen::Vector3d(0.03, 0.02, 0));
  const auto r = registerPointCloud(model_M, reference_, config);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_TRUE(r->converged);
  EXPECT_LT((r->T_R_M.translation() - T_far.translation()).norm(), 0.001);
  EXPECT_LT(rotationErrorDeg(r->T_R_M, T_far), 0.02);
}

TEST_F(RegistrationTest, PointToPointIsExactWhenTheSamplesCorrespond) {
  // The model is every third reference sample, moved by less than half the sample spacing:
  // every nearest neighbour is the true correspondence and the SVD step is exact.
  std::vector<Eigen::Vector3f> subset;
  for (std::size_t i = 0; i < reference_.size(); i += 3) subset.push_back(reference_[i]);
  const Eigen::Isometry3d T =
      makePose(0.001, -0.001, 0.0015, Eigen::Vector3d(0.003, -0.002, 0.002));
  RegistrationConfig config;
  config.metric = IcpMetric::kPointToPoint;
  const auto r = registerPointCloud(transformed(T.inverse(), subset), reference_, config);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_TRUE(r->converged);
  EXPECT_LT((r->T_R_M.translation() - T.translation()).norm(), 1e-4);
  EXPECT_LT(rotationErrorDeg(r->T_R_M, T), 0.002);
  EXPECT_LT(r->rms_after_m, 1e-4);
}

TEST_F(RegistrationTest, ClipsOutliersBeforeICP) {
  // 500 outliers inside the tunnel, at least 0.8 m from the wall (|radius| <= 1 m).
  std::vector<Eigen::Vector3f> with_outliers = model_true_R_;
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> u(-1.0, 1.0), ux(0.0, 4.0);
  for (int i = 0; i < 500; ++i) {
    Eigen::Vector3d p(ux(rng), u(rng), u(rng));
    p.tail<2>() *= 0.7;  // radius <= 0.99
    with_outliers.push_back(p.cast<float>());
  }
  const std::vector<Eigen::Vector3f> model_M = transformed(T_R_M_true_.inverse(), with_outliers);
  RegistrationConfig config;
  const auto r = registerPointCloud(model_M, reference_, config);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_EQ(r->input_points, model_M.size());
  EXPECT_EQ(r->clipped_points, 500u);
  EXPECT_LT((r->T_R_M.translation() - T_R_M_true_.translation()).norm(), 0.001);
  EXPECT_LT(r->rms_after_m, 0.01);

  // Without clipping the outliers reach ICP's input and its residual.
  config.clip_distance_m = 0;
  config.thin = false;
  const auto unclipped = registerPointCloud(model_M, reference_, config);
  ASSERT_TRUE(unclipped.isOk());
  EXPECT_EQ(unclipped->clipped_points, 0u);
  EXPECT_EQ(unclipped->icp_points, model_M.size());
  EXPECT_GT(unclipped->rms_after_m, 0.1);
  EXPECT_EQ(unclipped->inliers, model_true_R_.size());
}

TEST_F(RegistrationTest, ErrorsNameTheField) {
  RegistrationConfig config;
  EXPECT_EQ(registerPointCloud(model_M_, {}, config).status().field(), "reference");
  const std::vector<Eigen::Vector3f> few(model_M_.begin(), model_M_.begin() + 5);
  EXPECT_EQ(registerPointCloud(few, reference_, config).status().field(), "model");
  // Every model point farther than the clip distance: nothing left.
  config.clip_distance_m = 0.001;
  config.T_R_M_initial.translation() = Eigen::Vector3d(0, 0, 5);
  EXPECT_EQ(registerPointCloud(model_M_, reference_, config).status().field(), "model");
  config = RegistrationConfig{};
  config.max_correspondence_distance_m = -1;
  EXPECT_EQ(registerPointCloud(model_M_, reference_, config).status().field(),
            "max_correspondence_distance_m");
  config = RegistrationConfig{};
  config.thinning.depth_bin_m = std::nan("");
  EXPECT_EQ(registerPointCloud(model_M_, reference_, config).status().field(),
            "thinning.depth_bin_m");
  config = RegistrationConfig{};
  config.T_R_M_initial.linear() *= 2.0;
  EXPECT_EQ(registerPointCloud(model_M_, reference_, config).status().field(), "T_R_M_initial");
  config = RegistrationConfig{};
  config.normal_neighbours = 2;
  EXPECT_EQ(registerPointCloud(model_M_, reference_, config).status().field(), "normal_neighbours");
}

}  // namespace
}  // namespace adit::tracking
