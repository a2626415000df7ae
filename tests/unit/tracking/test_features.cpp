// Feature generation and 2-D correlation matching (adit/tracking/features.hpp, 002 Sect. IV-A):
// exact answers on analytic textures (integer and sub-pixel shifts, disparity refinement,
// depth of detected features on a known plane), ambiguity and bad-input rejection, the payload
// round trip and its corruption, and matching between two analytic views of a textured plane
// with a known motion (with and without the affine patch warp).
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <opencv2/core.hpp>
#include <random>

#include "adit/tracking/features.hpp"
#include "adit/tracking/visual_odometry.hpp"

namespace adit::tracking {
namespace {

// A smooth random texture: a sum of sinusoids with wavelengths in [min_wl, max_wl].
class Texture {
 public:
  Texture(double min_wl, double max_wl, std::uint64_t seed, int n = 40) {
    std::mt19937_64 rng(seed);
    std::uniform_real_distribution<double> u01(0, 1);
    double amp_sum = 0;
    for (int i = 0; i < n; ++i) {
      const double wl = min_wl * std::pow(max_wl / min_wl, u01(rng));
      const double th = 2 * M_PI * u01(rng);
      waves_.push_back(
          {2 * M_PI / wl * std::cos(th), 2 * M_PI / wl * std::sin(th), 2 * M_PI * u01(rng), wl});
      amp_sum += wl;
    }
    for (auto& w : waves_) w.amp /= amp_sum;
  }
  double operator()(double x, double y) const {
    double v = 0;
    for (const auto& w : waves_) v += w.amp * std::sin(w.kx * x + w.ky * y + w.phase);
    return v;  // roughly in [-0.5, 0.5]
  }

 private:
  struct Wave {
    double kx, ky, phase, amp;
  };
  std::vector<Wave> waves_;
};

cv::Mat renderShifted(const Texture& tex, int w, int h, double sx, double sy, double gain = 300) {
  cv::Mat img(h, w, CV_8UC1);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      img.at<std::uint8_t>(y, x) =
          cv::saturate_cast<std::uint8_t>(128 + gain * tex(x - sx, y - sy));
    }
  }
  return img;
}

cv::Mat templateAt(const cv::Mat& img, int cx, int cy, int r) {
  cv::Mat t;
  img(cv::Rect(cx - r, cy - r, 2 * r + 1, 2 * r + 1)).convertTo(t, CV_32F);
  return t;
}

TEST(Correlate, FindsAnIntegerShiftOfATexture) {
  const Texture tex(4, 24, 1);
  const cv::Mat a = renderShifted(tex, 120, 100, 0, 0);
  const cv::Mat b = renderShifted(tex, 120, 100, 3, -2);
  const cv::Mat t = templateAt(a, 60, 50, 5);
  const auto peak = correlate(b, t, Eigen::Vector2d(60, 50), 6);
  ASSERT_TRUE(peak.has_value());
  EXPECT_NEAR(peak->px.x(), 63.0, 0.05);
  EXPECT_NEAR(peak->px.y(), 48.0, 0.05);
  EXPECT_GT(peak->score, 0.99);
}

TEST(Correlate, FindsSubPixelShiftsByLucasKanade) {
  const Texture tex(6, 24, 2);
  const cv::Mat a = renderShifted(tex, 140, 120, 0, 0);
  for (const auto& [sx, sy] : {std::pair{1.3, 0.6}, std::pair{-2.7, 1.25}, std::pair{0.5, -0.5}}) {
    const cv::Mat b = renderShifted(tex, 140, 120, sx, sy);
    for (const auto& [cx, cy] : {std::pair{50, 50}, std::pair{80, 60}, std::pair{60, 75}}) {
      const cv::Mat t = templateAt(a, cx, cy, 5);
      // Predicted at the old place: the search window must contain the shift.
      const auto peak = correlate(b, t, Eigen::Vector2d(cx, cy), 5);
      ASSERT_TRUE(peak.has_value()) << sx << " " << sy;
      EXPECT_NEAR(peak->px.x(), cx + sx, 0.03) << sx << " " << sy << " at " << cx << "," << cy;
      EXPECT_NEAR(peak->px.y(), cy + sy, 0.03) << sx << " " << sy << " at " << cx << "," << cy;
      // The parabola alone is biased towards whole pixels, and that is measurable here.
      MatchOptions parabola_only;
      parabola_only.lk_iterations = 0;
      const auto rough = correlate(b, t, Eigen::Vector2d(cx, cy), 5, parabola_only);
      ASSERT_TRUE(rough.has_value());
      EXPECT_LT((peak->px - Eigen::Vector2d(cx + sx, cy + sy)).norm(),
                (rough->px - Eigen::Vector2d(cx + sx, cy + sy)).norm() + 1e-3);
    }
  }
}

TEST(Correlate, RejectsPeriodicAndFlatTemplatesAndWindowsOutsideTheImage) {
  // Vertical stripes with a 5 px period: every period is an equally good match.
  cv::Mat stripes(80, 80, CV_8UC1);
  for (int y = 0; y < 80; ++y) {
    for (int x = 0; x < 80; ++x) {
      stripes.at<std::uint8_t>(y, x) =
          cv::saturate_cast<std::uint8_t>(128 + 80 * std::sin(2 * M_PI * x / 5.0));
    }
  }
  EXPECT_FALSE(correlate(stripes, templateAt(stripes, 40, 40, 5), {40, 40}, 8).has_value());
  const Texture tex(4, 24, 3);
  const cv::Mat img = renderShifted(tex, 80, 80, 0, 0);
  const cv::Mat flat(11, 11, CV_32F, cv::Scalar(100));
  EXPECT_FALSE(correlate(img, flat, {40, 40}, 5).has_value());
  EXPECT_FALSE(correlate(img, templateAt(img, 40, 40, 5), {8, 40}, 5).has_value());
  EXPECT_FALSE(correlate(img, templateAt(img, 40, 40, 5), {40, 75}, 5).has_value());
  // The same texture is found (the rejections above are not a broken matcher).
  EXPECT_TRUE(correlate(img, templateAt(img, 40, 40, 5), {41, 39}, 5).has_value());
}

TEST(RefineDisparityAt, RecoversASubPixelDisparityFromAnIntegerStart) {
  const Texture tex(6, 24, 4);
  const double d_true = 12.37;
  // Right image: the left pixel (x, y) is seen at (x - d, y).
  const cv::Mat left = renderShifted(tex, 160, 100, 0, 0);
  const cv::Mat right = renderShifted(tex, 160, 100, -d_true, 0);
  for (const Eigen::Vector2d& px : {Eigen::Vector2d(80, 50), Eigen::Vector2d(100.4, 60.7)}) {
    const auto d = refineDisparityAt(left, right, px, 12.0, 4);
    ASSERT_TRUE(d.has_value());
    EXPECT_NEAR(*d, d_true, 0.03);
  }
  // A start more than max_step away from the answer is refused, not "refined" elsewhere.
  EXPECT_FALSE(refineDisparityAt(left, right, {80, 50}, 10.0, 4, 1.0).has_value());
  // Near the border (window outside): nullopt.
  EXPECT_FALSE(refineDisparityAt(left, right, {3, 50}, 12.0, 4).has_value());
}

StereoGeometry geometry320() {
  StereoGeometry g;
  g.fx_px = g.fy_px = 300;
  g.cx_px = 159.5;
  g.cy_px = 119.5;
  g.baseline_m = 0.2;
  return g;
}

TEST(DetectFeatures, CoverTheGridWhereDepthIsMeasuredWithTheTrueDepth) {
  const StereoGeometry g = geometry320();
  const double Z = 3.0, d = g.fx_px * g.baseline_m / Z;  // 20 px
  const Texture tex(5, 20, 5);
  const cv::Mat left = renderShifted(tex, 320, 240, 0, 0);
  const cv::Mat right = renderShifted(tex, 320, 240, -d, 0);
  DisparityResult disp;
  disp.disparity_px = cv::Mat(240, 320, CV_32FC1, cv::Scalar(std::round(d) + 0.3));
  disp.flags = cv::Mat(240, 320, CV_8UC1, cv::Scalar(kDisparityMeasured));
  // No depth in the left quarter: no features there.
  disp.flags(cv::Rect(0, 0, 80, 240)).setTo(kDisparityNone);
  FeatureOptions o;
  o.grid_cols = 8;
  o.grid_rows = 6;
  o.features_per_cell = 3;
  auto f = detectFeatures(left, disp, g, StereoNoise{}, o, 1, &right);
  ASSERT_TRUE(f.isOk()) << f.status().toString();
  EXPECT_EQ(f->rig, 1u);
  EXPECT_LE(f->features.size(), 8u * 6u * 3u);
  std::vector<int> per_cell(48, 0);
  for (std::size_t i = 0; i < f->features.size(); ++i) {
    const Feature& ft = f->features[i];
    EXPECT_GE(ft.px.x(), 80.0f);
    EXPECT_NEAR(ft.p_Cr.z(), Z, 0.003);  // refined from a disparity 0.3 px off
    EXPECT_NEAR(ft.p_Cr.x(), (ft.px.x() - g.cx_px) * ft.p_Cr.z() / g.fx_px, 1e-4);
    // The plane's normal from the depth around the feature; fronto-parallel to the ray where
    // the depth neighbours (normal_step_px away) fall outside the measured region.
    if (ft.px.x() >= static_cast<float>(80 + o.normal_step_px)) {
      EXPECT_GT(ft.normal_Cr.dot(Eigen::Vector3f(0, 0, -1)), 0.999f);
    } else {
      EXPECT_GT(ft.normal_Cr.dot(-ft.p_Cr.normalized()), 0.999f);
    }
    EXPECT_GT(ft.cov_Cr(2, 2), ft.cov_Cr(0, 0));  // depth is the uncertain direction
    // The patch is the image around the pixel.
    const int r = f->patch_radius_px;
    EXPECT_EQ(f->patch(i)[0], left.at<std::uint8_t>(static_cast<int>(ft.px.y()) - r,
                                                    static_cast<int>(ft.px.x()) - r));
    ++per_cell[static_cast<int>(ft.px.y()) * 6 / 240 * 8 + static_cast<int>(ft.px.x()) * 8 / 320];
  }
  // Every cell with depth (columns 2..7) has features.
  for (int cy = 0; cy < 6; ++cy) {
    for (int cx = 2; cx < 8; ++cx) EXPECT_GT(per_cell[cy * 8 + cx], 0) << cx << "," << cy;
  }
  // Bad input is named.
  EXPECT_EQ(detectFeatures(cv::Mat(), disp, g, {}, o).status().field(), "image");
  DisparityResult small = disp;
  small.flags = cv::Mat(10, 10, CV_8UC1, cv::Scalar(1));
  EXPECT_EQ(detectFeatures(left, small, g, {}, o).status().field(), "disparity");
  FeatureOptions bad = o;
  bad.patch_radius_px = 1;
  EXPECT_EQ(detectFeatures(left, disp, g, {}, bad).status().field(), "patch_radius_px");
}

// FeatureOptions::smooth_depth_steps (issue 5): corners next to a depth edge or a hole are
// dropped, corners on a slanted plane (disparity affine in the pixel) are kept.
TEST(DetectFeatures, DropCornersNextToDepthEdgesAndHolesButKeepSlantedPlanes) {
  const StereoGeometry g = geometry320();
  const Texture tex(5, 20, 7);
  const cv::Mat left = renderShifted(tex, 320, 240, 0, 0);
  DisparityResult disp;
  disp.disparity_px = cv::Mat(240, 320, CV_32FC1);
  disp.flags = cv::Mat(240, 320, CV_8UC1, cv::Scalar(kDisparityMeasured));
  // A depth edge at x = 160 (3 m left of it, 1.5 m right) and a hole around (240, 120).
  for (int y = 0; y < 240; ++y) {
    for (int x = 0; x < 320; ++x) disp.disparity_px.at<float>(y, x) = x < 160 ? 20.0f : 40.0f;
  }
  const cv::Rect hole(230, 110, 20, 20);
  disp.flags(hole).setTo(kDisparityNone);
  FeatureOptions o;
  o.features_per_cell = 1000;  // every candidate
  o.min_distance_px = 3;
  // Whether the depth samples of the check (+-k normal_step_px along both axes) of a feature
  // cross the edge or fall into the hole.
  const auto nearEdgeOrHole = [&](const Feature& f) {
    const int x = static_cast<int>(f.px.x()), y = static_cast<int>(f.px.y());
    for (int k = 1; k <= o.smooth_depth_steps; ++k) {
      const int r = k * o.normal_step_px;
      if ((x - r < 160) != (x + r < 160)) return true;
      for (const cv::Point p : {cv::Point(x - r, y), cv::Point(x + r, y), cv::Point(x, y - r),
                                cv::Point(x, y + r), cv::Point(x, y)}) {
        if (hole.contains(p)) return true;
      }
    }
    return false;
  };
  ASSERT_EQ(o.smooth_depth_steps, 2);  // on by default
  auto on = detectFeatures(left, disp, g, StereoNoise{}, o);
  ASSERT_TRUE(on.isOk()) << on.status().toString();
  std::size_t near_on = 0;
  for (const Feature& f : on->features) near_on += nearEdgeOrHole(f) ? 1 : 0;
  EXPECT_EQ(near_on, 0u);
  EXPECT_GT(on->features.size(), 100u);  // the rest of the image still has features
  FeatureOptions off = o;
  off.smooth_depth_steps = 0;
  auto all = detectFeatures(left, disp, g, StereoNoise{}, off);
  ASSERT_TRUE(all.isOk()) << all.status().toString();
  std::size_t near_off = 0;
  for (const Feature& f : all->features) near_off += nearEdgeOrHole(f) ? 1 : 0;
  EXPECT_GT(near_off, 5u);  // the test can fail: such corners exist without the check
  EXPECT_GT(all->features.size(), on->features.size());

  // A slanted plane: disparity affine in the pixel, second differences zero. Every cell keeps
  // its features.
  DisparityResult slanted;
  slanted.disparity_px = cv::Mat(240, 320, CV_32FC1);
  slanted.flags = cv::Mat(240, 320, CV_8UC1, cv::Scalar(kDisparityMeasured));
  for (int y = 0; y < 240; ++y) {
    for (int x = 0; x < 320; ++x) {
      slanted.disparity_px.at<float>(y, x) = static_cast<float>(10.0 + 0.1 * y + 0.02 * x);
    }
  }
  auto s_on = detectFeatures(left, slanted, g, StereoNoise{}, o);
  auto s_off = detectFeatures(left, slanted, g, StereoNoise{}, off);
  ASSERT_TRUE(s_on.isOk() && s_off.isOk());
  EXPECT_EQ(s_on->features.size(), s_off->features.size());

  FeatureOptions bad = o;
  bad.smooth_depth_steps = -1;
  EXPECT_EQ(detectFeatures(left, disp, g, {}, bad).status().field(), "smooth_depth_steps");
  bad = o;
  bad.max_disparity_curvature_px = 0;
  EXPECT_EQ(detectFeatures(left, disp, g, {}, bad).status().field(), "max_disparity_curvature_px");
}

FrameFeatures sampleFeatures() {
  FrameFeatures ff;
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<float> u(-1, 1);
  for (std::uint32_t r = 0; r < 2; ++r) {
    RigFeatures rf;
    rf.rig = r;
    rf.patch_radius_px = 7 + static_cast<int>(r);
    rf.geometry = geometry320();
    rf.geometry.doffs_px = 0.25 * r;
    rf.width_px = 320;
    rf.height_px = 240;
    const int side = rf.patchSide();
    for (int i = 0; i < 5 + 3 * static_cast<int>(r); ++i) {
      Feature f;
      f.px = {100 + 50 * u(rng), 100 + 50 * u(rng)};
      f.p_Cr = {u(rng), u(rng), 3 + u(rng)};
      Eigen::Matrix3f a = Eigen::Matrix3f::Random();
      f.cov_Cr = a * a.transpose();
      f.normal_Cr = Eigen::Vector3f(u(rng), u(rng), -1).normalized();
      rf.features.push_back(f);
      for (int k = 0; k < side * side; ++k) {
        rf.patches.push_back(static_cast<std::uint8_t>((i * 31 + k * 7) & 0xff));
      }
    }
    ff.rigs.push_back(rf);
  }
  return ff;
}

std::uint64_t fnv1a64(const std::uint8_t* p, std::size_t n) {
  std::uint64_t h = 0xcbf29ce484222325ull;
  for (std::size_t i = 0; i < n; ++i) h = (h ^ p[i]) * 0x100000001b3ull;
  return h;
}
void reseal(std::vector<std::uint8_t>& bytes) {
  const std::uint64_t h = fnv1a64(bytes.data(), bytes.size() - 8);
  std::memcpy(bytes.data() + bytes.size() - 8, &h, 8);
}

TEST(FeaturePayload, RoundTripsExactly) {
  const FrameFeatures ff = sampleFeatures();
  const std::vector<std::uint8_t> bytes = serializeFeatures(ff);
  auto back = deserializeFeatures(bytes);
  ASSERT_TRUE(back.isOk()) << back.status().toString();
  ASSERT_EQ(back->rigs.size(), ff.rigs.size());
  for (std::size_t r = 0; r < ff.rigs.size(); ++r) {
    const RigFeatures& a = ff.rigs[r];
    const RigFeatures& b = back->rigs[r];
    EXPECT_EQ(a.rig, b.rig);
    EXPECT_EQ(a.patch_radius_px, b.patch_radius_px);
    EXPECT_EQ(a.width_px, b.width_px);
    EXPECT_EQ(a.height_px, b.height_px);
    EXPECT_EQ(a.geometry.fx_px, b.geometry.fx_px);
    EXPECT_EQ(a.geometry.doffs_px, b.geometry.doffs_px);
    EXPECT_EQ(a.geometry.baseline_m, b.geometry.baseline_m);
    EXPECT_EQ(a.patches, b.patches);
    ASSERT_EQ(a.features.size(), b.features.size());
    for (std::size_t i = 0; i < a.features.size(); ++i) {
      EXPECT_EQ(a.features[i].px, b.features[i].px);
      EXPECT_EQ(a.features[i].p_Cr, b.features[i].p_Cr);
      EXPECT_EQ(a.features[i].normal_Cr, b.features[i].normal_Cr);
      // The covariance is stored by its upper triangle: symmetric input comes back exactly.
      EXPECT_EQ(a.features[i].cov_Cr, b.features[i].cov_Cr);
    }
  }
  // An empty frame round-trips too.
  auto empty = deserializeFeatures(serializeFeatures(FrameFeatures{}));
  ASSERT_TRUE(empty.isOk());
  EXPECT_TRUE(empty->rigs.empty());
}

TEST(FeaturePayload, CorruptOrTruncatedBytesAreDataLossNeverACrash) {
  const std::vector<std::uint8_t> good = serializeFeatures(sampleFeatures());
  // Every truncation.
  for (std::size_t n = 0; n < good.size(); ++n) {
    auto r = deserializeFeatures(std::span<const std::uint8_t>(good.data(), n));
    ASSERT_FALSE(r.isOk()) << n;
    EXPECT_EQ(r.status().code(), StatusCode::kDataLoss) << n;
    EXPECT_EQ(r.status().field(), "payload");
  }
  // Every single-bit flip (the checksum catches them).
  for (std::size_t i = 0; i < good.size(); ++i) {
    std::vector<std::uint8_t> bad = good;
    bad[i] ^= static_cast<std::uint8_t>(1u << (i % 8));
    auto r = deserializeFeatures(bad);
    ASSERT_FALSE(r.isOk()) << i;
    EXPECT_EQ(r.status().code(), StatusCode::kDataLoss) << i;
  }
  // Consistent checksum but inconsistent contents: unknown version, a feature count beyond
  // the data, an impossible patch radius, trailing bytes.
  {
    std::vector<std::uint8_t> bad = good;
    bad[4] = 9;
    reseal(bad);
    EXPECT_EQ(deserializeFeatures(bad).status().code(), StatusCode::kDataLoss);
  }
  {
    // Layout: magic 4, version 4, rigs 4, then rig 0: rig 4, radius 4, w 4, h 4, geometry 48,
    // count 4.
    std::vector<std::uint8_t> bad = good;
    const std::uint32_t huge = 0x7fffffff;
    std::memcpy(bad.data() + 12 + 16 + 48, &huge, 4);
    reseal(bad);
    EXPECT_EQ(deserializeFeatures(bad).status().code(), StatusCode::kDataLoss);
    bad = good;
    const std::int32_t radius = 100;
    std::memcpy(bad.data() + 16, &radius, 4);
    reseal(bad);
    EXPECT_EQ(deserializeFeatures(bad).status().code(), StatusCode::kDataLoss);
  }
  {
    std::vector<std::uint8_t> bad = good;
    bad.insert(bad.end() - 8, 0);
    reseal(bad);
    EXPECT_EQ(deserializeFeatures(bad).status().code(), StatusCode::kDataLoss);
  }
}

// --- Matching between two analytic views of a textured plane ----------------------------

struct PlaneScene {
  Eigen::Vector3d p0_W, n_W, e1_W, e2_W;
  Texture tex{0.05, 0.3, 11};

  double intensity(const Eigen::Vector3d& o, const Eigen::Vector3d& dir) const {
    const double t = n_W.dot(p0_W - o) / n_W.dot(dir);
    const Eigen::Vector3d X = o + t * dir;
    return 128 + 300 * tex(e1_W.dot(X - p0_W), e2_W.dot(X - p0_W));
  }
  double depth(const Eigen::Vector3d& o, const Eigen::Vector3d& dir_unit_z_C,
               const Eigen::Matrix3d& R_W_C) const {
    const Eigen::Vector3d dir = R_W_C * dir_unit_z_C;
    return n_W.dot(p0_W - o) / n_W.dot(dir);  // dir has z = 1 in C: t is the depth
  }
};

// Rectified left and right images and the exact left disparity of the plane.
struct StereoView {
  cv::Mat left, right;
  DisparityResult disparity;
};

StereoView renderView(const PlaneScene& s, const StereoGeometry& g,
                      const Eigen::Isometry3d& T_W_C) {
  const int w = 320, h = 240;
  StereoView v;
  v.left.create(h, w, CV_8UC1);
  v.right.create(h, w, CV_8UC1);
  v.disparity.disparity_px.create(h, w, CV_32FC1);
  v.disparity.flags = cv::Mat(h, w, CV_8UC1, cv::Scalar(kDisparityMeasured));
  const Eigen::Matrix3d R = T_W_C.linear();
  const Eigen::Vector3d oL = T_W_C.translation();
  const Eigen::Vector3d oR = T_W_C * Eigen::Vector3d(g.baseline_m, 0, 0);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      const Eigen::Vector3d ray((x - g.cx_px) / g.fx_px, (y - g.cy_px) / g.fy_px, 1);
      v.left.at<std::uint8_t>(y, x) = cv::saturate_cast<std::uint8_t>(s.intensity(oL, R * ray));
      v.right.at<std::uint8_t>(y, x) = cv::saturate_cast<std::uint8_t>(s.intensity(oR, R * ray));
      const double z = s.depth(oL, ray, R);
      v.disparity.disparity_px.at<float>(y, x) = static_cast<float>(g.fx_px * g.baseline_m / z);
    }
  }
  return v;
}

Eigen::Isometry3d lookFrom(const Eigen::Vector3d& eye, const Eigen::Vector3d& target) {
  // Camera z towards the target, y down (world z up).
  const Eigen::Vector3d z = (target - eye).normalized();
  const Eigen::Vector3d x = z.cross(Eigen::Vector3d::UnitZ()).normalized();
  const Eigen::Vector3d y = z.cross(x);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear().col(0) = x;
  T.linear().col(1) = y;
  T.linear().col(2) = z;
  T.translation() = eye;
  return T;
}

struct MatchOutcome {
  std::size_t predicted = 0, matches = 0;
  double median_px_error = 1e9;
  double translation_error_m = 1e9, rotation_error_rad = 1e9;
};

// A wall 4 m ahead, seen obliquely; the camera moves 1.2 m towards it (scale change ~1.4)
// and turns a few degrees.
MatchOutcome matchTwoViews(bool warp) {
  PlaneScene s;
  s.p0_W = Eigen::Vector3d(4, 0, 1);
  s.n_W = Eigen::Vector3d(-1, 0.5, 0).normalized();
  s.e1_W = Eigen::Vector3d(0.5, 1, 0).normalized();
  s.e2_W = Eigen::Vector3d::UnitZ();
  const StereoGeometry g = geometry320();
  const Eigen::Isometry3d T_W_A = lookFrom({0, 0, 1}, {4, 0, 1});
  Eigen::Isometry3d T_W_Bc = lookFrom({1.2, 0.1, 1.05}, {4, 0.3, 1.0});
  const StereoView a = renderView(s, g, T_W_A);
  const StereoView b = renderView(s, g, T_W_Bc);
  FeatureOptions fo;
  auto fa = detectFeatures(a.left, a.disparity, g, StereoNoise{}, fo, 0, &a.right);
  EXPECT_TRUE(fa.isOk());
  FrameFeatures ref;
  ref.rigs.push_back(*fa);
  // Body = camera here (T_B_Cr = identity): T_Br_B is the camera motion.
  const std::vector<Eigen::Isometry3d> ref_T_B_Cr = {Eigen::Isometry3d::Identity()};
  MatchTarget target;
  target.image = &b.left;
  target.right = &b.right;
  target.disparity = &b.disparity;
  target.geometry = g;
  const Eigen::Isometry3d T_A_B = T_W_A.inverse() * T_W_Bc;
  // Predicted with a small error (2 cm, 0.2 degree) and a covariance that covers it.
  Eigen::Matrix<double, 6, 1> err;
  err << 0.02, -0.01, 0.015, 0.002, -0.003, 0.001;
  const Eigen::Isometry3d T_A_B_pred = perturbPose(T_A_B, err);
  PoseCovariance6d C = PoseCovariance6d::Zero();
  C.diagonal() << 4e-4, 4e-4, 4e-4, 1e-5, 1e-5, 1e-5;
  MatchOptions mo;
  mo.warp = warp;
  MatchStatistics stats;
  auto m = matchFeatures(ref, ref_T_B_Cr, std::span<const MatchTarget>(&target, 1), T_A_B_pred, C,
                         StereoNoise{}, mo, &stats);
  EXPECT_TRUE(m.isOk());
  MatchOutcome out;
  out.predicted = stats.predicted_inside;
  out.matches = m->size();
  if (m->size() < 3) return out;
  std::vector<double> px_err;
  PointList3d pa, pb;
  PointCovList3d ca, cb;
  for (const FeatureMatch& fm : *m) {
    // The true pixel of the reference point in B.
    const Eigen::Vector3d p = T_A_B.inverse() * fm.p_ref_B;
    const Eigen::Vector2d truth(g.fx_px * p.x() / p.z() + g.cx_px,
                                g.fy_px * p.y() / p.z() + g.cy_px);
    px_err.push_back((fm.px - truth).norm());
    pa.push_back(fm.p_ref_B);
    pb.push_back(fm.p_new_B);
    ca.push_back(fm.cov_ref_B);
    cb.push_back(fm.cov_new_B);
  }
  std::nth_element(px_err.begin(), px_err.begin() + static_cast<long>(px_err.size() / 2),
                   px_err.end());
  out.median_px_error = px_err[px_err.size() / 2];
  RansacOptions ro;
  ro.cov_a = ca;
  ro.cov_b = cb;
  auto rr = ransacAbsoluteOrientation(pa, pb, ro);
  EXPECT_TRUE(rr.isOk());
  if (!rr) return out;
  auto refined = refinePoseMahalanobis(pa, pb, ca, cb, rr->T_A_B, rr->inliers);
  EXPECT_TRUE(refined.isOk());
  if (!refined) return out;
  const Eigen::Matrix<double, 6, 1> d = poseDifference(refined->T_A_B, T_A_B);
  out.translation_error_m = d.head<3>().norm();
  out.rotation_error_rad = d.tail<3>().norm();
  return out;
}

TEST(MatchFeatures, RecoverTheMotionBetweenTwoViewsOfATexturedWall) {
  const MatchOutcome warped = matchTwoViews(true);
  const MatchOutcome plain = matchTwoViews(false);
  std::printf("warped: %zu of %zu predicted, median %.3f px, pose %.4f m %.5f rad\n",
              warped.matches, warped.predicted, warped.median_px_error, warped.translation_error_m,
              warped.rotation_error_rad);
  std::printf("unwarped: %zu of %zu predicted, median %.3f px\n", plain.matches, plain.predicted,
              plain.median_px_error);
  ASSERT_GT(warped.predicted, 50u);
  EXPECT_GT(warped.matches, warped.predicted / 2);
  EXPECT_LT(warped.median_px_error, 0.1);
  EXPECT_LT(warped.translation_error_m, 0.003);
  EXPECT_LT(warped.rotation_error_rad, 0.001);
  // Under a 1.4x scale change and shear the plain patch still correlates above 0.8 but puts
  // the match several times farther from the truth (the warp skips the few features whose
  // scale change exceeds max_warp_scale).
  EXPECT_GT(warped.matches, warped.predicted * 6 / 10);
  EXPECT_LT(3 * warped.median_px_error, plain.median_px_error);
}

TEST(MatchFeatures, NamesBadInput) {
  FrameFeatures ref = sampleFeatures();
  const std::vector<Eigen::Isometry3d> one = {Eigen::Isometry3d::Identity()};
  MatchTarget t;  // no image
  auto r = matchFeatures(ref, one, std::span<const MatchTarget>(&t, 1),
                         Eigen::Isometry3d::Identity(), PoseCovariance6d::Zero(), {});
  EXPECT_EQ(r.status().field(), "targets[0]");
  cv::Mat img(240, 320, CV_8UC1, cv::Scalar(0));
  DisparityResult d;
  d.disparity_px = cv::Mat(240, 320, CV_32FC1, cv::Scalar(0));
  d.flags = cv::Mat(240, 320, CV_8UC1, cv::Scalar(0));
  t.image = &img;
  t.disparity = &d;
  t.geometry = geometry320();
  r = matchFeatures(ref, one, std::span<const MatchTarget>(&t, 1), Eigen::Isometry3d::Identity(),
                    PoseCovariance6d::Zero(), {});
  EXPECT_EQ(r.status().field(), "ref_T_B_Cr");  // rig 1 has no pose
  MatchOptions mo;
  mo.min_window_px = 0;
  r = matchFeatures(ref, one, std::span<const MatchTarget>(&t, 1), Eigen::Isometry3d::Identity(),
                    PoseCovariance6d::Zero(), {}, mo);
  EXPECT_EQ(r.status().field(), "min_window_px");
}

}  // namespace
}  // namespace adit::tracking
