// Absolute orientation (Horn's quaternion method), RANSAC over 3-point subsets and the pose
// covariance of 002_520b8a1c6b683a35.txt Eq. (5) and its chaining, Eq. (6)-(7), checked against
// exact answers and Monte Carlo simulation (as 002 itself validates Eq. (5)).
#include "adit/tracking/absolute_orientation.hpp"
#include "support/scenes.hpp"

#include <gtest/gtest.h>

#include <Eigen/Cholesky>
#include <algorithm>
#include <cmath>
#include <random>
#include <vector>

namespace adit::tracking {
namespace {

using Vector6d = Eigen::Matrix<double, 6, 1>;

using test::makePose;  // tests/support/scenes.hpp

PointList3d randomPoints(std::size_t n, std::mt19937_64& rng, double half_extent_m) {
  std::uniform_real_distribution<double> u(-half_extent_m, half_extent_m);
  PointList3d pts(n);
  for (auto& p : pts) p = Eigen::Vector3d(u(rng), u(rng), u(rng) + 3.0);
  return pts;
}

PointList3d transformed(const Eigen::Isometry3d& T, const PointList3d& pts) {
  PointList3d out;
  for (const auto& p : pts) out.push_back(T * p);
  return out;
}

double poseError(const Eigen::Isometry3d& A, const Eigen::Isometry3d& B) {
  return (A.matrix() - B.matrix()).cwiseAbs().maxCoeff();
}

// A random SPD 3x3 with standard deviations around sigma (anisotropic, correlated), like the
// stereo point covariances of stereo_depth.hpp (depth much noisier than the image axes).
Eigen::Matrix3d randomPointCov(std::mt19937_64& rng, double sigma) {
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  const Eigen::Matrix3d Q =
      Eigen::Quaterniond(u(rng), u(rng), u(rng), u(rng)).normalized().toRotationMatrix();
  const Eigen::Vector3d s(sigma * 0.5, sigma * 0.8, sigma * 2.0);
  return Q * s.cwiseAbs2().asDiagonal() * Q.transpose();
}

Eigen::Vector3d sampleGauss(const Eigen::Matrix3d& C, std::mt19937_64& rng) {
  std::normal_distribution<double> n(0.0, 1.0);
  const Eigen::Matrix3d L = C.llt().matrixL();
  return L * Eigen::Vector3d(n(rng), n(rng), n(rng));
}

TEST(AbsoluteOrientation, RecoversKnownTransformExactly) {
  std::mt19937_64 rng(7);
  const Eigen::Isometry3d T_A_B = makePose(0.3, -1.1, 2.5, Eigen::Vector3d(1.5, -0.2, 4.0));
  const PointList3d b = randomPoints(25, rng, 1.0);
  const PointList3d a = transformed(T_A_B, b);
  auto r = absoluteOrientation(a, b);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_LT(poseError(r->T_A_B, T_A_B), 1e-12);
  EXPECT_LT(r->rms_m, 1e-12);
  // A proper rotation (Horn's quaternion method never returns a reflection).
  EXPECT_NEAR(r->T_A_B.linear().determinant(), 1.0, 1e-12);
}

TEST(AbsoluteOrientation, MinimalThreePointsAndRotationByPi) {
  const Eigen::Isometry3d T_A_B = makePose(M_PI, 0.0, 0.0, Eigen::Vector3d(0, 1, 0));
  const PointList3d b = {{0, 0, 0}, {1, 0, 0}, {0, 2, 1}};
  auto r = absoluteOrientation(transformed(T_A_B, b), b);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_LT(poseError(r->T_A_B, T_A_B), 1e-12);
}

TEST(AbsoluteOrientation, WeightsRecoverExactlyAndZeroWeightIgnoresOutlier) {
  std::mt19937_64 rng(11);
  const Eigen::Isometry3d T_A_B = makePose(-0.4, 0.2, -0.9, Eigen::Vector3d(-3, 0.5, 1));
  const PointList3d b = randomPoints(20, rng, 2.0);
  PointList3d a = transformed(T_A_B, b);
  std::uniform_real_distribution<double> uw(0.1, 5.0);
  std::vector<double> w(b.size());
  for (double& x : w) x = uw(rng);
  auto r = absoluteOrientation(a, b, w);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_LT(poseError(r->T_A_B, T_A_B), 1e-12);

  // A gross outlier with weight 0 has no influence; with weight 1 it does.
  a[3] += Eigen::Vector3d(0.7, -0.3, 0.2);
  w[3] = 0.0;
  r = absoluteOrientation(a, b, w);
  ASSERT_TRUE(r.isOk());
  EXPECT_LT(poseError(r->T_A_B, T_A_B), 1e-12);
  EXPECT_GT(r->rms_m, 0.1 / std::sqrt(20.0));  // rms is over all points, unweighted
  w[3] = 1.0;
  r = absoluteOrientation(a, b, w);
  ASSERT_TRUE(r.isOk());
  EXPECT_GT(poseError(r->T_A_B, T_A_B), 1e-3);
}

TEST(AbsoluteOrientation, BadInputsNamed) {
  const PointList3d b = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  const PointList3d two = {{0, 0, 0}, {1, 0, 0}};
  auto r = absoluteOrientation(two, two);
  EXPECT_FALSE(r.isOk());
  EXPECT_EQ(r.status().field(), "points_a");

  PointList3d three(b.begin(), b.begin() + 3);
  r = absoluteOrientation(b, three);
  EXPECT_EQ(r.status().field(), "points_b");  // size mismatch

  PointList3d nan_b = b;
  nan_b[2].y() = std::nan("");
  r = absoluteOrientation(b, nan_b);
  EXPECT_EQ(r.status().field(), "points_b");
  PointList3d inf_a = b;
  inf_a[1].x() = INFINITY;
  r = absoluteOrientation(inf_a, b);
  EXPECT_EQ(r.status().field(), "points_a");

  const PointList3d line = {{0, 0, 0}, {1, 1, 1}, {2, 2, 2}, {-3, -3, -3}};
  r = absoluteOrientation(line, b);
  EXPECT_EQ(r.status().field(), "points_a");
  EXPECT_NE(r.status().message().find("collinear"), std::string::npos);
  r = absoluteOrientation(b, line);
  EXPECT_EQ(r.status().field(), "points_b");
  // Collinear once the zero-weight point is dropped.
  const PointList3d almost = {{0, 0, 0}, {1, 0, 0}, {2, 0, 0}, {0, 1, 0}};
  r = absoluteOrientation(almost, almost, {1, 1, 1, 0});
  EXPECT_EQ(r.status().field(), "points_a");
  r = absoluteOrientation(almost, almost, {1, 1, 1, 1});
  EXPECT_TRUE(r.isOk());

  EXPECT_EQ(absoluteOrientation(b, b, {1, 1, 1}).status().field(), "weights");
  EXPECT_EQ(absoluteOrientation(b, b, {1, -1, 1, 1}).status().field(), "weights");
  EXPECT_EQ(absoluteOrientation(b, b, {0, 0, 0, 0}).status().field(), "weights");
  EXPECT_EQ(absoluteOrientation(b, b, {1, std::nan(""), 1, 1}).status().field(), "weights");
}

struct OutlierScene {
  Eigen::Isometry3d T_A_B;
  PointList3d a, b;
  std::vector<bool> truth;  // true = inlier
};

// 50 correspondences, 40 % of them gross outliers (0.3 .. 2 m off).
OutlierScene makeOutlierScene(std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  OutlierScene s;
  s.T_A_B = makePose(0.1, 0.7, -0.3, Eigen::Vector3d(2, -1, 0.5));
  s.b = randomPoints(50, rng, 1.5);
  s.a = transformed(s.T_A_B, s.b);
  s.truth.assign(50, true);
  std::uniform_real_distribution<double> u(-1.0, 1.0), mag(0.3, 2.0);
  std::vector<std::size_t> idx(50);
  for (std::size_t i = 0; i < 50; ++i) idx[i] = i;
  std::shuffle(idx.begin(), idx.end(), rng);
  for (std::size_t k = 0; k < 20; ++k) {
    const Eigen::Vector3d dir = Eigen::Vector3d(u(rng), u(rng), u(rng)).normalized();
    s.a[idx[k]] += mag(rng) * dir;
    s.truth[idx[k]] = false;
  }
  return s;
}

TEST(RansacAbsoluteOrientation, FortyPercentOutliersFlaggedExactly) {
  const OutlierScene s = makeOutlierScene(3);
  RansacOptions opt;
  opt.inlier_threshold_m = 0.01;
  opt.seed = 42;
  auto r = ransacAbsoluteOrientation(s.a, s.b, opt);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_LT(poseError(r->T_A_B, s.T_A_B), 1e-12);
  EXPECT_EQ(r->inliers, s.truth);
  EXPECT_EQ(r->num_inliers, 30u);
  EXPECT_DOUBLE_EQ(r->inlier_ratio, 0.6);
  EXPECT_LT(r->rms_m, 1e-12);
  // The adaptive count: w = 0.6, p = 0.999 -> log(0.001)/log(1-0.216) = 28.4 -> 29 draws
  // once the full consensus set is found (fewer than the 2000 cap).
  EXPECT_GE(r->iterations, 29);
  EXPECT_LT(r->iterations, 200);

  // Deterministic per seed: the same seed gives bit-identical results.
  auto r2 = ransacAbsoluteOrientation(s.a, s.b, opt);
  ASSERT_TRUE(r2.isOk());
  EXPECT_EQ(r2->iterations, r->iterations);
  EXPECT_EQ(r2->T_A_B.matrix(), r->T_A_B.matrix());
  EXPECT_EQ(r2->inliers, r->inliers);
  // Another seed draws other subsets but reaches the same answer.
  opt.seed = 9001;
  auto r3 = ransacAbsoluteOrientation(s.a, s.b, opt);
  ASSERT_TRUE(r3.isOk());
  EXPECT_EQ(r3->inliers, s.truth);
  EXPECT_LT(poseError(r3->T_A_B, s.T_A_B), 1e-12);

  // Without RANSAC the outliers ruin the fit.
  auto plain = absoluteOrientation(s.a, s.b);
  ASSERT_TRUE(plain.isOk());
  EXPECT_GT(poseError(plain->T_A_B, s.T_A_B), 0.01);
}

TEST(RansacAbsoluteOrientation, MahalanobisThresholdWithNoisyInliers) {
  OutlierScene s = makeOutlierScene(5);
  std::mt19937_64 rng(17);
  RansacOptions opt;
  opt.mahalanobis_threshold_sq = 16.27;  // chi-square 3 dof, 99.9 %
  for (std::size_t i = 0; i < s.a.size(); ++i) {
    opt.cov_a.push_back(randomPointCov(rng, 0.004));
    opt.cov_b.push_back(randomPointCov(rng, 0.004));
    if (!s.truth[i]) continue;
    // Noise drawn from the covariances, truncated at Mahalanobis^2 = 6 so the test's inlier set
    // is exact by construction.
    for (;;) {
      const Eigen::Vector3d na = sampleGauss(opt.cov_a[i], rng);
      const Eigen::Vector3d nb = sampleGauss(opt.cov_b[i], rng);
      if (na.dot(opt.cov_a[i].ldlt().solve(na)) > 6 || nb.dot(opt.cov_b[i].ldlt().solve(nb)) > 6)
        continue;
      s.a[i] += na;
      s.b[i] += nb;
      break;
    }
  }
  // Outliers stay >= 0.3 m off, far beyond the 99.9 % gate at sigmas of at most 8 mm.
  auto r = ransacAbsoluteOrientation(s.a, s.b, opt);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_EQ(r->inliers, s.truth);
  EXPECT_LT((r->T_A_B.translation() - s.T_A_B.translation()).norm(), 0.02);
  EXPECT_LT(Eigen::AngleAxisd(r->T_A_B.linear() * s.T_A_B.linear().transpose()).angle(), 0.01);

  // Bad options are named.
  RansacOptions bad = opt;
  bad.cov_b.pop_back();
  EXPECT_EQ(ransacAbsoluteOrientation(s.a, s.b, bad).status().field(), "cov_b");
  bad = opt;
  bad.cov_a.clear();
  EXPECT_EQ(ransacAbsoluteOrientation(s.a, s.b, bad).status().field(), "cov_a");
  bad = RansacOptions{};
  bad.confidence = 1.0;
  EXPECT_EQ(ransacAbsoluteOrientation(s.a, s.b, bad).status().field(), "confidence");
  bad = RansacOptions{};
  bad.inlier_threshold_m = -1;
  EXPECT_EQ(ransacAbsoluteOrientation(s.a, s.b, bad).status().field(), "inlier_threshold_m");
  bad = RansacOptions{};
  bad.max_iterations = 1;
  EXPECT_EQ(ransacAbsoluteOrientation(s.a, s.b, bad).status().field(), "max_iterations");
  EXPECT_EQ(
      ransacAbsoluteOrientation(s.a, PointList3d(s.b.begin(), s.b.end() - 1), {}).status().field(),
      "points_b");
  const PointList3d line = {{0, 0, 0}, {1, 1, 1}, {2, 2, 2}, {-3, -3, -3}};
  EXPECT_EQ(ransacAbsoluteOrientation(line, line, {}).status().field(), "points_b");
}

// 002 Eq. (5) vs Monte Carlo: noise from the per-point covariances on both point sets, the
// pose re-estimated with Horn each time, the sample covariance of the 6-vector compared.
void checkPoseCovarianceMonteCarlo(bool weighted) {
  std::mt19937_64 rng(weighted ? 23 : 21);
  const Eigen::Isometry3d T_A_B = makePose(0.5, -0.2, 1.2, Eigen::Vector3d(0.4, 2.0, -1.0));
  const std::size_t n = 12;
  const PointList3d b = randomPoints(n, rng, 1.0);
  const PointList3d a = transformed(T_A_B, b);
  PointCovList3d cov_a, cov_b;
  std::vector<double> w;
  std::uniform_real_distribution<double> uw(0.2, 3.0);
  for (std::size_t i = 0; i < n; ++i) {
    cov_a.push_back(randomPointCov(rng, 0.01));
    cov_b.push_back(randomPointCov(rng, 0.005));
    if (weighted) w.push_back(uw(rng));
  }
  auto C = poseCovariance(T_A_B, b, cov_a, cov_b, w);
  ASSERT_TRUE(C.isOk()) << C.status().toString();

  const int trials = 4000;
  PoseCovariance6d S = PoseCovariance6d::Zero();
  Vector6d mean = Vector6d::Zero();
  std::vector<Vector6d> xs;
  for (int k = 0; k < trials; ++k) {
    PointList3d na = a, nb = b;
    for (std::size_t i = 0; i < n; ++i) {
      na[i] += sampleGauss(cov_a[i], rng);
      nb[i] += sampleGauss(cov_b[i], rng);
    }
    auto r = absoluteOrientation(na, nb, w);
    ASSERT_TRUE(r.isOk());
    xs.push_back(poseDifference(r->T_A_B, T_A_B));
    mean += xs.back();
  }
  mean /= trials;
  for (const auto& x : xs) S += (x - mean) * (x - mean).transpose();
  S /= (trials - 1);
  for (int d = 0; d < 6; ++d) {
    EXPECT_NEAR(S(d, d) / (*C)(d, d), 1.0, 0.10) << "diag " << d << " weighted " << weighted;
  }
  // Correlations agree too (normalised off-diagonals within 0.06).
  for (int i = 0; i < 6; ++i) {
    for (int j = 0; j < i; ++j) {
      const double rc = (*C)(i, j) / std::sqrt((*C)(i, i) * (*C)(j, j));
      const double rs = S(i, j) / std::sqrt(S(i, i) * S(j, j));
      EXPECT_NEAR(rs, rc, 0.06) << i << "," << j;
    }
  }
  // The pose is (to first order) unbiased.
  for (int d = 0; d < 6; ++d) EXPECT_LT(std::abs(mean(d)), 4.0 * std::sqrt(S(d, d) / trials));
}

TEST(PoseCovariance, MatchesMonteCarlo) { checkPoseCovarianceMonteCarlo(false); }
TEST(PoseCovariance, WeightedMatchesMonteCarlo) { checkPoseCovarianceMonteCarlo(true); }

TEST(PoseCovariance, IsotropicClosedFormAndErrors) {
  // Isotropic noise sigma^2 I on a only, points symmetric about the origin of frame A with
  // T = identity: C_t = sigma^2 / N I, C_rot = sigma^2 (sum |p|^2 I - p p^T)^-1.
  const PointList3d b = {{1, 0, 0}, {-1, 0, 0}, {0, 2, 0}, {0, -2, 0}, {0, 0, 3}, {0, 0, -3}};
  const double s2 = 1e-4;
  const PointCovList3d cov_a(6, s2 * Eigen::Matrix3d::Identity());
  auto C = poseCovariance(Eigen::Isometry3d::Identity(), b, cov_a, {});
  ASSERT_TRUE(C.isOk()) << C.status().toString();
  Eigen::Matrix3d inertia = Eigen::Matrix3d::Zero();
  for (const auto& p : b)
    inertia += p.squaredNorm() * Eigen::Matrix3d::Identity() - p * p.transpose();
  EXPECT_LT(((C->topLeftCorner<3, 3>()) - s2 / 6.0 * Eigen::Matrix3d::Identity()).norm(), 1e-18);
  EXPECT_LT(((C->bottomRightCorner<3, 3>()) - s2 * inertia.inverse()).norm(), 1e-18);
  EXPECT_LT((C->topRightCorner<3, 3>()).norm(), 1e-18);

  EXPECT_EQ(
      poseCovariance(Eigen::Isometry3d::Identity(), b, PointCovList3d(5), {}).status().field(),
      "cov_a");
  EXPECT_EQ(
      poseCovariance(Eigen::Isometry3d::Identity(), b, {}, PointCovList3d(7)).status().field(),
      "cov_b");
  const PointList3d line = {{0, 0, 0}, {1, 1, 1}, {2, 2, 2}};
  EXPECT_EQ(poseCovariance(Eigen::Isometry3d::Identity(), line, {}, {}).status().field(),
            "points_b");
  Eigen::Isometry3d bad = Eigen::Isometry3d::Identity();
  bad.linear() *= 2.0;
  EXPECT_EQ(poseCovariance(bad, b, {}, {}).status().field(), "T_A_B");
}

// The a posteriori variance factor: per-point squared Mahalanobis residuals drawn as
// k chi-square(3) (true noise k x the model's), those beyond the 95 % gate dropped as the
// inlier test drops them. The gate-corrected factor recovers k; the plain mean over the dof
// is biased low by the truncation (2.63 / 3 = 0.88 at k = 1), which is what the correction is
// for. Without a gate it is exactly chi2 / (3 n - 6).
TEST(AbsoluteOrientationVarianceFactor, RecoversTheNoiseScaleUnderTheInlierGate) {
  std::mt19937_64 rng(41);
  std::normal_distribution<double> n01(0.0, 1.0);
  const double gate = 7.815;
  for (const double k : {0.25, 1.0, 2.0}) {
    double chi2 = 0;
    std::size_t kept = 0;
    for (int i = 0; i < 40000; ++i) {
      const double q = k * (std::pow(n01(rng), 2) + std::pow(n01(rng), 2) + std::pow(n01(rng), 2));
      if (q > gate) continue;
      chi2 += q;
      ++kept;
    }
    const double corrected = aPosterioriVarianceFactor(chi2, kept, gate);
    const double plain = chi2 / static_cast<double>(3 * kept - 6);
    EXPECT_NEAR(corrected / k, 1.0, 0.03) << k;
    if (k >= 1.0) {
      EXPECT_LT(plain / k, 0.9) << k;  // the uncorrected mean is off
    }
  }
  EXPECT_DOUBLE_EQ(aPosterioriVarianceFactor(12.0, 4), 2.0);  // 12 / (3 * 4 - 6)
  EXPECT_EQ(aPosterioriVarianceFactor(1.0, 2), 0.0);
  EXPECT_EQ(aPosterioriVarianceFactor(std::nan(""), 10), 0.0);
  EXPECT_EQ(aPosterioriVarianceFactor(0.0, 10, gate), 0.0);
  // Residuals bunched at the gate cannot come from a truncated chi-square: capped, finite.
  const double capped = aPosterioriVarianceFactor(7.8 * 100, 100, gate);
  EXPECT_TRUE(std::isfinite(capped));
  EXPECT_GT(capped, 7.8 * 100 / 294.0);
}

// 002 Eq. (6)-(7): covariance of T_1 * T_2 vs Monte Carlo of composed exact perturbations.
TEST(ComposePoseCovariance, MatchesMonteCarlo) {
  std::mt19937_64 rng(31);
  const Eigen::Isometry3d T1 = makePose(0.2, 0.4, -1.0, Eigen::Vector3d(5, -2, 1));
  const Eigen::Isometry3d T2 = makePose(-0.6, 0.1, 0.8, Eigen::Vector3d(4, 3, -2));
  auto randomCov6 = [&](double st, double sr) {
    std::normal_distribution<double> nd(0.0, 1.0);
    Eigen::Matrix<double, 6, 6> A;
    for (int i = 0; i < 6; ++i)
      for (int j = 0; j < 6; ++j) A(i, j) = nd(rng);
    const Vector6d s = (Vector6d() << st, st, st, sr, sr, sr).finished();
    const PoseCovariance6d C = s.asDiagonal() * (A * A.transpose() / 6.0) * s.asDiagonal();
    return C;
  };
  const PoseCovariance6d C1 = randomCov6(0.02, 0.01), C2 = randomCov6(0.03, 0.008);
  const PoseCovariance6d C = composePoseCovariance(T1, C1, T2, C2);
  const Eigen::Matrix<double, 6, 6> L1 = C1.llt().matrixL(), L2 = C2.llt().matrixL();
  const Eigen::Isometry3d T = T1 * T2;
  std::normal_distribution<double> nd(0.0, 1.0);
  const int trials = 20000;
  std::vector<Vector6d> xs;
  Vector6d mean = Vector6d::Zero();
  for (int k = 0; k < trials; ++k) {
    Vector6d z1, z2;
    for (int d = 0; d < 6; ++d) {
      z1(d) = nd(rng);
      z2(d) = nd(rng);
    }
    const Eigen::Isometry3d Tp = perturbPose(T1, L1 * z1) * perturbPose(T2, L2 * z2);
    xs.push_back(poseDifference(Tp, T));
    mean += xs.back();
  }
  mean /= trials;
  PoseCovariance6d S = PoseCovariance6d::Zero();
  for (const auto& x : xs) S += (x - mean) * (x - mean).transpose();
  S /= (trials - 1);
  for (int d = 0; d < 6; ++d) EXPECT_NEAR(S(d, d) / C(d, d), 1.0, 0.10) << "diag " << d;
  for (int i = 0; i < 6; ++i) {
    for (int j = 0; j < i; ++j) {
      EXPECT_NEAR(S(i, j) / std::sqrt(S(i, i) * S(j, j)), C(i, j) / std::sqrt(C(i, i) * C(j, j)),
                  0.05)
          << i << "," << j;
    }
  }
  // The lever-arm term matters: without J_1's -[R_1 t_2]x block (C_1 plus C_2 rotated by R_1)
  // some diagonal entry is off by far more than the 10 % tolerance, so the check above would
  // catch a missing cross term.
  PoseCovariance6d naive = C1;
  Eigen::Matrix<double, 6, 6> J2 = Eigen::Matrix<double, 6, 6>::Zero();
  J2.topLeftCorner<3, 3>() = T1.linear();
  J2.bottomRightCorner<3, 3>() = T1.linear();
  naive += J2 * C2 * J2.transpose();
  double worst = 0;
  for (int d = 0; d < 6; ++d) worst = std::max(worst, std::abs(naive(d, d) / S(d, d) - 1.0));
  EXPECT_GT(worst, 0.3);
}

TEST(PerturbPose, RoundTrip) {
  const Eigen::Isometry3d T = makePose(0.3, 0.2, 0.1, Eigen::Vector3d(1, 2, 3));
  const Vector6d xi = (Vector6d() << 0.1, -0.2, 0.3, 0.05, -0.02, 0.3).finished();
  EXPECT_LT((poseDifference(perturbPose(T, xi), T) - xi).norm(), 1e-14);
}

}  // namespace
}  // namespace adit::tracking
