// Stereo depth (adit/tracking/stereo_depth.hpp) on synthetic pairs with known answers: analytic
// textures shifted by a known sub-pixel disparity, a fronto-parallel plane through the
// rectifier, a two-layer scene with an occlusion, and the covariance against Monte Carlo.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <opencv2/core.hpp>
#include <random>
#include <vector>

#include "adit/tracking/stereo_depth.hpp"

namespace adit::tracking {
namespace {

// A band-limited analytic texture: sums of plane waves below the Nyquist rate, so an image
// of f(x + s, y) is an exact sample of the texture shifted by s (no interpolation error).
struct Texture {
  struct Wave {
    double wx, wy, phase, amplitude;
  };
  std::vector<Wave> waves;

  explicit Texture(unsigned seed) {
    std::mt19937 rng(seed);
    std::uniform_real_distribution<double> freq(0.12, 1.3), sign(-1, 1), phase(0, 2 * M_PI);
    for (int k = 0; k < 16; ++k) waves.push_back({freq(rng), 0.6 * sign(rng), phase(rng), 9.0});
  }
  double operator()(double x, double y) const {
    double s = 128;
    for (const Wave& w : waves) s += w.amplitude * std::sin(w.wx * x + w.wy * y + w.phase);
    return std::clamp(s, 0.0, 255.0);
  }
};

// Image whose pixel (u, v) is texture(u + shift(u), v).
template <class Shift>
cv::Mat render(const Texture& t, int w, int h, Shift shift) {
  cv::Mat img(h, w, CV_8UC1);
  for (int v = 0; v < h; ++v)
    for (int u = 0; u < w; ++u)
      img.at<std::uint8_t>(v, u) = cv::saturate_cast<std::uint8_t>(t(u + shift(u), v));
  return img;
}

StereoMatchingOptions baseOptions(StereoMatcherKind kind) {
  StereoMatchingOptions o;
  o.matcher = kind;
  o.min_disparity_px = 0;
  o.max_disparity_px = 31;
  o.block_size_px = 7;
  return o;
}

// Renders TwoLayerPair's scene (below) into left and right (allocated 8-bit images); the
// background's disparity may be fractional.
void renderTwoLayers(const Texture& bg, const Texture& fg, int fg_begin, int fg_end, double d_bg,
                     int d_fg, cv::Mat& left, cv::Mat& right) {
  for (int v = 0; v < left.rows; ++v)
    for (int u = 0; u < left.cols; ++u) {
      const bool in_fg = u >= fg_begin && u < fg_end;
      left.at<std::uint8_t>(v, u) = cv::saturate_cast<std::uint8_t>(in_fg ? fg(u, v) : bg(u, v));
      const bool right_fg = u + d_fg >= fg_begin && u + d_fg < fg_end;
      right.at<std::uint8_t>(v, u) =
          cv::saturate_cast<std::uint8_t>(right_fg ? fg(u + d_fg, v) : bg(u + d_bg, v));
    }
}

// Two fronto-parallel layers: background texture at disparity d_bg everywhere, a foreground slab
// at d_fg over left columns [fg_begin, fg_end). The slab covers right columns [fg_begin - d_fg,
// fg_end - d_fg), so the background left pixels just left of the slab, whose match it hides,
// are occluded in the right view.
struct TwoLayerPair {
  int w, h, fg_begin, fg_end, d_bg, d_fg;
  cv::Mat left, right;

  TwoLayerPair(const Texture& bg, const Texture& fg, int w_px, int h_px, int fg_begin_px,
               int fg_end_px, int d_bg_px, int d_fg_px)
      : w(w_px),
        h(h_px),
        fg_begin(fg_begin_px),
        fg_end(fg_end_px),
        d_bg(d_bg_px),
        d_fg(d_fg_px),
        left(h_px, w_px, CV_8UC1),
        right(h_px, w_px, CV_8UC1) {
    renderTwoLayers(bg, fg, fg_begin, fg_end, d_bg, d_fg, left, right);
  }
  // The occluded background columns, one pixel in from each end: [begin, end).
  int occludedBegin() const { return fg_begin - (d_fg - d_bg) + 1; }
  int occludedEnd() const { return fg_begin - 1; }
  // Occluded pixels (rows 10 px in from the borders) and how many of them `flags` calls measured.
  std::pair<int, int> occludedMeasured(const cv::Mat& flags) const {
    int occluded = 0, measured = 0;
    for (int v = 10; v < h - 10; ++v)
      for (int u = occludedBegin(); u < occludedEnd(); ++u) {
        ++occluded;
        if (flags.at<std::uint8_t>(v, u) == kDisparityMeasured) ++measured;
      }
    return {occluded, measured};
  }
};

class BothMatchers : public ::testing::TestWithParam<StereoMatcherKind> {};

TEST_P(BothMatchers, RecoversSubpixelShiftOverTheInterior) {
  const Texture tex(7);
  const int w = 220, h = 120;
  const double d_true = 7.25;
  const cv::Mat left = render(tex, w, h, [](int) { return 0.0; });
  const cv::Mat right = render(tex, w, h, [&](int) { return d_true; });
  StereoMatchingOptions o = baseOptions(GetParam());
  auto r = computeDisparity(left, right, o);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  int count = 0, within = 0;
  double max_err = 0, sum_err = 0;
  for (int v = 10; v < h - 10; ++v)
    for (int u = 20; u < w - 10; ++u) {
      ++count;
      const float d = r->disparity_px.at<float>(v, u);
      ASSERT_EQ(r->flags.at<std::uint8_t>(v, u), kDisparityMeasured) << u << "," << v;
      const double err = std::abs(d - d_true);
      sum_err += d - d_true;
      max_err = std::max(max_err, err);
      if (err < 0.1) ++within;
    }
  EXPECT_EQ(within, count) << "max error " << max_err << " mean " << sum_err / count;
}

INSTANTIATE_TEST_SUITE_P(Stereo, BothMatchers,
                         ::testing::Values(StereoMatcherKind::kSemiGlobal,
                                           StereoMatcherKind::kBlockSad),
                         [](const ::testing::TestParamInfo<StereoMatcherKind>& info) {
                           return info.param == StereoMatcherKind::kSemiGlobal ? "Sgbm" : "Sad";
                         });

TEST(StereoDepth, EverySgbmModeAndRightMapSourceRecoversSubpixelShift) {
  // The same exact answer (7.25 px everywhere in the interior) from each cv::StereoSGBM mode
  // and from the LR check on SGBM's own right map as on the mirrored pair's.
  const Texture tex(7);
  const int w = 220, h = 120;
  const double d_true = 7.25;
  const cv::Mat left = render(tex, w, h, [](int) { return 0.0; });
  const cv::Mat right = render(tex, w, h, [&](int) { return d_true; });
  for (SgbmMode mode :
       {SgbmMode::kFivePath, SgbmMode::kThreeWay, SgbmMode::kEightPath, SgbmMode::kHH4})
    for (LeftRightSource lr : {LeftRightSource::kMirroredPair, LeftRightSource::kSemiGlobalCosts}) {
      SCOPED_TRACE(::testing::Message()
                   << "mode " << static_cast<int>(mode) << " lr " << static_cast<int>(lr));
      StereoMatchingOptions o = baseOptions(StereoMatcherKind::kSemiGlobal);
      o.sgbm_mode = mode;
      o.lr_source = lr;
      o.fill_holes = false;
      auto r = computeDisparity(left, right, o);
      ASSERT_TRUE(r.isOk()) << r.status().toString();
      int count = 0, within = 0;
      for (int v = 10; v < h - 10; ++v)
        for (int u = 20; u < w - 10; ++u) {
          ++count;
          if (r->flags.at<std::uint8_t>(v, u) == kDisparityMeasured &&
              std::abs(r->disparity_px.at<float>(v, u) - d_true) < 0.1)
            ++within;
        }
      EXPECT_EQ(within, count);
      // Matches that would fall into the left pad (u - d < 0) have no right pixel.
      for (int v = 0; v < h; ++v)
        for (int u = 0; u < 7; ++u) EXPECT_NE(r->flags.at<std::uint8_t>(v, u), kDisparityMeasured);
    }
}

TEST(StereoDepth, DownsampledMatchingComesBackAtFullSize) {
  // Matching at half resolution: full-size maps, disparities in full-resolution pixels, the
  // interior measured; a shift of 9.5 px is 4.75 px at half resolution.
  const Texture tex(5);
  const int w = 240, h = 120;
  const double d_true = 9.5;
  const cv::Mat left = render(tex, w, h, [](int) { return 0.0; });
  const cv::Mat right = render(tex, w, h, [&](int) { return d_true; });
  StereoMatchingOptions o = baseOptions(StereoMatcherKind::kSemiGlobal);
  o.downsample = 2;
  o.fill_holes = false;
  auto r = computeDisparity(left, right, o);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  ASSERT_EQ(r->disparity_px.size(), left.size());
  ASSERT_EQ(r->flags.size(), left.size());
  int count = 0, measured = 0;
  double max_err = 0, sum_err = 0;
  for (int v = 12; v < h - 12; ++v)
    for (int u = 24; u < w - 12; ++u) {
      ++count;
      if (r->flags.at<std::uint8_t>(v, u) != kDisparityMeasured) continue;
      ++measured;
      const double err = std::abs(r->disparity_px.at<float>(v, u) - d_true);
      max_err = std::max(max_err, err);
      sum_err += err;
    }
  std::printf("downsample 2: %d of %d measured, |error| mean %.3f max %.3f px\n", measured, count,
              sum_err / std::max(measured, 1), max_err);
  EXPECT_GT(measured, 0.95 * count);
  // Half-resolution sub-pixel error (about 0.25 px there, pixel-locking towards whole pixels)
  // doubles in full-resolution pixels; a registration off by one pixel or a wrong scale would
  // be off by whole pixels.
  EXPECT_LT(max_err, 0.6);
  EXPECT_LT(sum_err / std::max(measured, 1), 0.3);
  EXPECT_EQ(r->measured,
            static_cast<std::size_t>(cv::countNonZero(r->flags == kDisparityMeasured)));
  o.downsample = 3;
  EXPECT_EQ(computeDisparity(left, right, o).status().field(), "downsample");
}

// Adds seeded Gaussian read noise to an 8-bit image.
cv::Mat withNoise(const cv::Mat& image, double sigma, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<double> n(0, sigma);
  cv::Mat out = image.clone();
  for (int v = 0; v < out.rows; ++v)
    for (int u = 0; u < out.cols; ++u)
      out.at<std::uint8_t>(v, u) =
          cv::saturate_cast<std::uint8_t>(out.at<std::uint8_t>(v, u) + n(rng));
  return out;
}

TEST(StereoDepth, FarBandAtFullResolutionHalvesTheFarNoiseAndKeepsNearPixelsOut) {
  // A far plane at a known disparity of 30.3 px (full resolution) behind a near slab at 70 px,
  // with read noise. The half-resolution map measures both; the far band [20, 40] px re-matched
  // at full resolution gives the plane's disparity with less error, leaves the slab (outside the
  // band) and every pixel the coarse map did not measure alone, and drops a pixel whose coarse
  // disparity disagrees (an injected 3 px error).
  const Texture bg(11), fg(12);
  const int w = 320, h = 160;
  const double d_bg = 30.3;
  const int d_fg = 70, fg_begin = 200, fg_end = 300;
  cv::Mat left(h, w, CV_8UC1), right(h, w, CV_8UC1);
  renderTwoLayers(bg, fg, fg_begin, fg_end, d_bg, d_fg, left, right);
  left = withNoise(left, 2.0, 1);
  right = withNoise(right, 2.0, 2);
  StereoMatchingOptions o = baseOptions(StereoMatcherKind::kSemiGlobal);
  o.min_disparity_px = 20;
  o.max_disparity_px = 90;
  o.downsample = 2;
  o.fill_holes = false;
  auto coarse = computeDisparity(left, right, o);
  ASSERT_TRUE(coarse.isOk()) << coarse.status().toString();
  // The injected disagreement: a 3 px error in the coarse map at one interior background pixel.
  const int iu = 120, iv = 80;
  ASSERT_EQ(coarse->flags.at<std::uint8_t>(iv, iu), kDisparityMeasured);
  coarse->disparity_px.at<float>(iv, iu) += 3.0f;
  FarBandOptions band;
  band.max_disparity_px = 40;
  auto far = computeFarBandDisparity(left, right, *coarse, o, band);
  ASSERT_TRUE(far.isOk()) << far.status().toString();
  ASSERT_EQ(far->disparity_px.size(), left.size());
  EXPECT_EQ(far->flags.at<std::uint8_t>(iv, iu), kDisparityNone);
  int band_pixels = 0, far_measured = 0, outside = 0;
  double coarse_sq = 0, far_sq = 0;
  for (int v = 0; v < h; ++v)
    for (int u = 0; u < w; ++u) {
      const bool measured = far->flags.at<std::uint8_t>(v, u) == kDisparityMeasured;
      const bool coarse_band =
          coarse->flags.at<std::uint8_t>(v, u) == kDisparityMeasured &&
          coarse->disparity_px.at<float>(v, u) <= static_cast<float>(band.max_disparity_px);
      if (measured && !coarse_band) ++outside;
      // The background's interior, clear of the borders and the slab's edges and occlusion.
      const bool interior = v >= 12 && v < h - 12 && u >= 60 && u < fg_begin - 50;
      if (!interior || !coarse_band || (u == iu && v == iv)) continue;
      ++band_pixels;
      const double ec = coarse->disparity_px.at<float>(v, u) - d_bg;
      coarse_sq += ec * ec;
      if (!measured) continue;
      ++far_measured;
      const double ef = far->disparity_px.at<float>(v, u) - d_bg;
      far_sq += ef * ef;
    }
  EXPECT_EQ(outside, 0);
  // The slab's pixels are not in the band, so none is in the result.
  for (int v = 12; v < h - 12; ++v)
    for (int u = fg_begin + 8; u < fg_end - 8; ++u)
      ASSERT_EQ(far->flags.at<std::uint8_t>(v, u), kDisparityNone) << u << "," << v;
  ASSERT_GT(band_pixels, 1000);
  const double coarse_rms = std::sqrt(coarse_sq / band_pixels);
  const double far_rms = std::sqrt(far_sq / std::max(far_measured, 1));
  std::printf("far band: %d of %d background pixels, rms %.3f px (coarse %.3f px)\n", far_measured,
              band_pixels, far_rms, coarse_rms);
  EXPECT_GT(far_measured, 0.95 * band_pixels);
  EXPECT_LT(far_rms, 0.6 * coarse_rms);
  EXPECT_EQ(far->measured,
            static_cast<std::size_t>(cv::countNonZero(far->flags == kDisparityMeasured)));
  // With the band's own left-right check as well: the same pixels at most, as accurate.
  FarBandOptions checked = band;
  checked.left_right_check = true;
  auto far_lr = computeFarBandDisparity(left, right, *coarse, o, checked);
  ASSERT_TRUE(far_lr.isOk()) << far_lr.status().toString();
  EXPECT_EQ(far_lr->flags.at<std::uint8_t>(iv, iu), kDisparityNone);
  EXPECT_GT(static_cast<double>(far_lr->measured), 0.9 * static_cast<double>(far->measured));
  double lr_sq = 0;
  int lr_n = 0;
  for (int v = 12; v < h - 12; ++v)
    for (int u = 60; u < fg_begin - 50; ++u)
      if (far_lr->flags.at<std::uint8_t>(v, u) == kDisparityMeasured) {
        const double e = far_lr->disparity_px.at<float>(v, u) - d_bg;
        lr_sq += e * e;
        ++lr_n;
      }
  EXPECT_LT(std::sqrt(lr_sq / std::max(lr_n, 1)), 0.6 * coarse_rms);
  // Bad input names the field.
  band.max_disparity_px = 0;
  EXPECT_EQ(computeFarBandDisparity(left, right, *coarse, o, band).status().field(),
            "max_disparity_px");
  band.max_disparity_px = 40;
  DisparityResult wrong;
  EXPECT_EQ(computeFarBandDisparity(left, right, wrong, o, band).status().field(), "coarse");
}

TEST(StereoDepth, PaddingLetsTheLeftBorderBeMatched) {
  // Without padding SGBM leaves the first columns unmatched; with it every column whose match
  // lies inside the right image is measured.
  const Texture tex(11);
  const cv::Mat left = render(tex, 160, 60, [](int) { return 0.0; });
  const cv::Mat right = render(tex, 160, 60, [](int) { return 5.0; });
  for (StereoMatcherKind kind : {StereoMatcherKind::kSemiGlobal, StereoMatcherKind::kBlockSad}) {
    StereoMatchingOptions o = baseOptions(kind);
    o.fill_holes = false;
    auto r = computeDisparity(left, right, o);
    ASSERT_TRUE(r.isOk());
    for (int u = 8; u < 40; ++u)
      EXPECT_NEAR(r->disparity_px.at<float>(30, u), 5.0, 0.1) << "column " << u;
  }
}

TEST(StereoDepth, HoropterWithPositiveMinimumMatchesFromTheFirstColumnThatCan) {
  // Horopter [16, 47], true disparity 20.5: a left column u has its match inside the right
  // image from u = 21 on; with padding every such column is measured, and none before it.
  const Texture tex(13);
  const int w = 200, h = 60;
  const double d_true = 20.5;
  const cv::Mat left = render(tex, w, h, [](int) { return 0.0; });
  const cv::Mat right = render(tex, w, h, [&](int) { return d_true; });
  for (SgbmMode mode : {SgbmMode::kFivePath, SgbmMode::kThreeWay}) {
    SCOPED_TRACE(static_cast<int>(mode));
    StereoMatchingOptions o = baseOptions(StereoMatcherKind::kSemiGlobal);
    o.min_disparity_px = 16;
    o.max_disparity_px = 47;
    o.sgbm_mode = mode;
    o.fill_holes = false;
    auto r = computeDisparity(left, right, o);
    ASSERT_TRUE(r.isOk()) << r.status().toString();
    // A half-pixel shift of this texture is the sub-pixel refinement's worst case (and columns
    // < 26 have its window partly off the right image): a few pixels keep SGBM's 1/16 px
    // estimate, so the bound is on the mean, with a whole-pixel bound on each.
    double sum_err = 0;
    int count = 0;
    for (int v = 10; v < h - 10; ++v) {
      for (int u = 0; u < 20; ++u)
        EXPECT_NE(r->flags.at<std::uint8_t>(v, u), kDisparityMeasured) << u << "," << v;
      for (int u = 24; u < w - 10; ++u) {
        ASSERT_EQ(r->flags.at<std::uint8_t>(v, u), kDisparityMeasured) << u << "," << v;
        if (u < 26) continue;
        const double err = std::abs(r->disparity_px.at<float>(v, u) - d_true);
        EXPECT_LT(err, 0.3) << u << "," << v;
        sum_err += err;
        ++count;
      }
    }
    EXPECT_LT(sum_err / count, 0.05);
  }
}

TEST(StereoDepth, LeftRightCheckRejectsOccludedPixels) {
  // Background at d = 8 everywhere, a foreground slab at d = 20 over left columns [80, 120).
  // The slab covers right columns [60, 100), so background left pixels u in [68, 80) (whose
  // match u - 8 lies in [60, 72)) are hidden in the right view.
  const TwoLayerPair pair(Texture(3), Texture(4), 200, 80, 80, 120, 8, 20);
  const int w = pair.w, h = pair.h, fg_begin = pair.fg_begin, fg_end = pair.fg_end;
  const int d_bg = pair.d_bg, d_fg = pair.d_fg;
  // SGBM with either source of the right map (its own costs: one matcher run), the SAD matcher.
  // SGBM's own right map is the weaker test (it keeps a left pixel whenever that map has no
  // value there): measured 45 of 600 occluded pixels kept against <= 30 with the mirrored pair,
  // hence its looser bounds (max_kept_per_mille, min_filled_bg_percent).
  struct Variant {
    const char* name;
    StereoMatcherKind kind;
    LeftRightSource lr;
    SgbmMode mode;
    int max_kept_per_mille;
    int min_filled_bg_percent;
  };
  const Variant variants[] = {
      {"sgbm mirrored", StereoMatcherKind::kSemiGlobal, LeftRightSource::kMirroredPair,
       SgbmMode::kFivePath, 50, 90},
      {"sgbm 3-way mirrored", StereoMatcherKind::kSemiGlobal, LeftRightSource::kMirroredPair,
       SgbmMode::kThreeWay, 50, 90},
      {"sgbm 3-way own costs", StereoMatcherKind::kSemiGlobal, LeftRightSource::kSemiGlobalCosts,
       SgbmMode::kThreeWay, 100, 80},
      {"sad", StereoMatcherKind::kBlockSad, LeftRightSource::kMirroredPair, SgbmMode::kFivePath, 50,
       90},
  };
  for (const Variant& variant : variants) {
    SCOPED_TRACE(variant.name);
    StereoMatchingOptions o = baseOptions(variant.kind);
    o.lr_source = variant.lr;
    o.sgbm_mode = variant.mode;
    o.speckle_window_px = 0;
    auto r = computeDisparity(pair.left, pair.right, o);
    ASSERT_TRUE(r.isOk());
    int occluded = 0, occluded_measured = 0, occluded_filled_bg = 0;
    for (int v = 10; v < h - 10; ++v)
      for (int u = pair.occludedBegin(); u < pair.occludedEnd(); ++u) {
        ++occluded;
        const auto f = r->flags.at<std::uint8_t>(v, u);
        if (f == kDisparityMeasured) ++occluded_measured;
        if (f == kDisparityFilled &&
            std::abs(r->disparity_px.at<float>(v, u) - static_cast<float>(d_bg)) <= 1.0)
          ++occluded_filled_bg;
      }
    EXPECT_LE(occluded_measured, occluded * variant.max_kept_per_mille / 1000) << "of " << occluded;
    // The fill takes the background (smaller) disparity.
    EXPECT_GE(occluded_filled_bg, occluded * variant.min_filled_bg_percent / 100);
    // The visible layers stay measured and correct away from the edges.
    int visible = 0, good = 0;
    for (int v = 10; v < h - 10; ++v)
      for (int u = 20; u < w - 10; ++u) {
        if (u > fg_begin - (d_fg - d_bg) - 5 && u < fg_begin + 5) continue;
        if (u > fg_end - 5 && u < fg_end + 5) continue;
        ++visible;
        const double truth = (u >= fg_begin && u < fg_end) ? d_fg : d_bg;
        if (r->flags.at<std::uint8_t>(v, u) == kDisparityMeasured &&
            std::abs(r->disparity_px.at<float>(v, u) - truth) < 0.5)
          ++good;
      }
    EXPECT_GE(good, visible * 98 / 100);

    // Filled pixels are flagged, counted, and left out of the points unless asked for.
    EXPECT_EQ(static_cast<std::size_t>(cv::countNonZero(r->flags == kDisparityMeasured)),
              r->measured);
    EXPECT_EQ(static_cast<std::size_t>(cv::countNonZero(r->flags == kDisparityFilled)), r->filled);
    EXPECT_GT(r->filled, static_cast<std::size_t>(occluded));
    StereoGeometry g;
    g.fx_px = g.fy_px = 200;
    g.cx_px = 100;
    g.cy_px = 40;
    g.baseline_m = 0.1;
    // Points exist where d > 0 (d <= 0 lies at or beyond infinity).
    std::size_t positive_measured = 0, positive_all = 0;
    for (int v = 0; v < h; ++v)
      for (int u = 0; u < w; ++u) {
        const auto f = r->flags.at<std::uint8_t>(v, u);
        if (f == kDisparityNone || !(r->disparity_px.at<float>(v, u) > 0)) continue;
        ++positive_all;
        if (f == kDisparityMeasured) ++positive_measured;
      }
    EXPECT_GE(positive_all, (r->measured + r->filled) * 99 / 100);
    auto measured_points = disparityToPoints(*r, g);
    ASSERT_TRUE(measured_points.isOk());
    EXPECT_EQ(measured_points->size(), positive_measured);
    PointConversionOptions all;
    all.include_filled = true;
    auto all_points = disparityToPoints(*r, g, all);
    ASSERT_TRUE(all_points.isOk());
    EXPECT_EQ(all_points->size(), positive_all);
  }
}

// The speed-ups of computeDisparity (stereo_depth.hpp: lr_narrow_right_search,
// lr_refine_where_decisive, probe_search_range) against the plain pipeline on the two-layer
// scene with a horopter five times wider than the scene's disparities, as in a tunnel.
TEST(StereoDepth, SpeedUpsKeepTheLeftRightCheck) {
  const TwoLayerPair pair(Texture(5), Texture(6), 240, 90, 110, 150, 9, 22);
  const int w = pair.w, h = pair.h;
  StereoMatchingOptions plain = baseOptions(StereoMatcherKind::kSemiGlobal);
  plain.max_disparity_px = 111;
  plain.fill_holes = false;
  plain.lr_narrow_right_search = false;
  plain.lr_refine_where_decisive = false;
  plain.probe_search_range = false;
  auto reference = computeDisparity(pair.left, pair.right, plain);
  ASSERT_TRUE(reference.isOk());
  ASSERT_GT(reference->measured, static_cast<std::size_t>(w * h / 2));

  struct Variant {
    const char* name;
    bool narrow, lazy, probe;
  };
  for (const Variant& variant : {Variant{"narrow right search", true, false, false},
                                 Variant{"refine where decisive", false, true, false},
                                 Variant{"both (the defaults)", true, true, false},
                                 Variant{"all three", true, true, true}}) {
    SCOPED_TRACE(variant.name);
    StereoMatchingOptions o = plain;
    o.lr_narrow_right_search = variant.narrow;
    o.lr_refine_where_decisive = variant.lazy;
    o.probe_search_range = variant.probe;
    auto r = computeDisparity(pair.left, pair.right, o);
    ASSERT_TRUE(r.isOk());
    // The same pixels pass the test, up to a few; the left map itself is untouched by the
    // right map's options (bit-identical where both measured), and the probe moves it little.
    // The refinement where decisive alone gives the same pixels exactly.
    int differ = 0, both = 0, off = 0;
    for (int v = 0; v < h; ++v)
      for (int u = 0; u < w; ++u) {
        const bool a = reference->flags.at<std::uint8_t>(v, u) == kDisparityMeasured;
        const bool b = r->flags.at<std::uint8_t>(v, u) == kDisparityMeasured;
        if (a != b) ++differ;
        if (!a || !b) continue;
        ++both;
        const float da = reference->disparity_px.at<float>(v, u);
        const float db = r->disparity_px.at<float>(v, u);
        if (variant.probe ? std::abs(da - db) > 0.05f : da != db) ++off;
      }
    // Measured 2026-12-13: 0 (refinement where decisive), 71 (narrow right search: its right
    // map has fewer competitors, so a few more right pixels are unique) and 126 (with the probe)
    // of 19,153; 35 pixels of the probe's map moved by more than 0.05 px.
    const int max_differ = static_cast<int>(reference->measured) / (variant.probe ? 100 : 200);
    EXPECT_LE(differ, max_differ) << "of " << reference->measured;
    if (variant.lazy && !variant.narrow) {
      EXPECT_EQ(differ, 0);
    }
    EXPECT_LE(off, both / 200) << "of " << both;
    // The occluded background (left columns whose match the slab hides) stays rejected.
    const auto [occluded, occluded_measured] = pair.occludedMeasured(r->flags);
    EXPECT_LE(occluded_measured, occluded / 20) << "of " << occluded;
  }
}

TEST(StereoDepth, FrontoParallelPlaneThroughTheRectifier) {
  StereoRig rig;
  rig.name = "synthetic";
  CameraModel cam;
  cam.width_px = 240;
  cam.height_px = 120;
  cam.fx_px = cam.fy_px = 300;
  cam.cx_px = 119.5;
  cam.cy_px = 59.5;
  cam.name = "left";
  rig.left = cam;
  cam.name = "right";
  rig.right = cam;
  rig.T_L_R.translation() = Eigen::Vector3d(0.12, 0, 0);  // right camera 12 cm to the right
  auto rectifier = StereoRectifier::create(rig);
  ASSERT_TRUE(rectifier.isOk()) << rectifier.status().toString();
  const StereoGeometry& g = rectifier->geometry();
  EXPECT_NEAR(g.baseline_m, 0.12, 1e-9);
  EXPECT_NEAR(g.doffs_px, 0, 1e-9);

  const double z_true = 3.1;  // d = f b / Z = 11.61 px in the raw cameras
  const Texture tex(5);
  const double d_raw = cam.fx_px * 0.12 / z_true;
  const cv::Mat left = render(tex, cam.width_px, cam.height_px, [](int) { return 0.0; });
  const cv::Mat right = render(tex, cam.width_px, cam.height_px, [&](int) { return d_raw; });
  cv::Mat left_r, right_r;
  ASSERT_TRUE(rectifier->rectify(left, right, &left_r, &right_r).isOk());
  for (StereoMatcherKind kind : {StereoMatcherKind::kSemiGlobal, StereoMatcherKind::kBlockSad}) {
    auto r = computeDisparity(left_r, right_r, baseOptions(kind));
    ASSERT_TRUE(r.isOk());
    auto depth = depthFromDisparity(r->disparity_px, g);
    ASSERT_TRUE(depth.isOk());
    auto points = disparityToPoints(*r, g);
    ASSERT_TRUE(points.isOk());
    ASSERT_GT(points->size(), 100u);
    int inner = 0, good = 0;
    for (const StereoPoint& p : *points) {
      if (p.u_px < 30 || p.u_px >= cam.width_px - 20 || p.v_px < 15 || p.v_px >= cam.height_px - 15)
        continue;
      ++inner;
      if (std::abs(p.p_Cr.z() - z_true) < 0.01 * z_true) ++good;
      EXPECT_NEAR(depth->at<float>(p.v_px, p.u_px), p.p_Cr.z(), 1e-4);
      // The ray through the pixel: X / Z = (u - cx) / f.
      EXPECT_NEAR(p.p_Cr.x() / p.p_Cr.z(), (p.u_px - g.cx_px) / g.fx_px, 1e-9);
    }
    EXPECT_GE(good, inner * 99 / 100) << inner;
  }
}

TEST(StereoDepth, CovarianceMatchesClosedFormAndMonteCarlo) {
  StereoGeometry g;
  g.fx_px = 600;
  g.fy_px = 610;
  g.cx_px = 320;
  g.cy_px = 240;
  g.baseline_m = 0.2;
  const StereoNoise noise{0.2, 0.4};
  const double u = 500, v = 100, d = 30;  // Z = 4 m, off-axis so X, Y, Z all correlate
  const Eigen::Vector3d p = triangulateStereo(u, v, d, g);
  EXPECT_NEAR(p.z(), 4.0, 1e-12);
  const Eigen::Matrix3d cov = stereoPointCovariance(u, v, d, g, noise);
  const double sigma_z = p.z() * p.z() * noise.sigma_disparity_px / (g.fx_px * g.baseline_m);
  EXPECT_NEAR(std::sqrt(cov(2, 2)), sigma_z, 1e-12);
  EXPECT_TRUE(cov.isApprox(cov.transpose()));

  std::mt19937_64 rng(42);
  std::normal_distribution<double> n(0, 1);
  const int samples = 200000;
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  Eigen::Matrix3d second = Eigen::Matrix3d::Zero();
  for (int i = 0; i < samples; ++i) {
    const Eigen::Vector3d q =
        triangulateStereo(u + noise.sigma_pixel_px * n(rng), v + noise.sigma_pixel_px * n(rng),
                          d + noise.sigma_disparity_px * n(rng), g);
    mean += q;
    second += q * q.transpose();
  }
  mean /= samples;
  const Eigen::Matrix3d sample = second / samples - mean * mean.transpose();
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      const double scale = std::sqrt(cov(i, i) * cov(j, j));
      EXPECT_NEAR(sample(i, j), cov(i, j), 0.05 * scale) << i << "," << j;
    }
}

TEST(StereoDepth, BadInputNamesTheField) {
  const cv::Mat a(40, 60, CV_8UC1, cv::Scalar(1));
  const cv::Mat b(40, 61, CV_8UC1, cv::Scalar(1));
  const cv::Mat f(40, 60, CV_32FC1, cv::Scalar(1));
  StereoMatchingOptions o = baseOptions(StereoMatcherKind::kBlockSad);
  EXPECT_EQ(computeDisparity(a, b, o).status().field(), "right");
  EXPECT_EQ(computeDisparity(f, a, o).status().field(), "left");
  EXPECT_EQ(computeDisparity(a, f, o).status().field(), "right");
  EXPECT_EQ(computeDisparity(cv::Mat(), a, o).status().field(), "left");
  o.min_disparity_px = 10;
  o.max_disparity_px = 10;
  auto bad = computeDisparity(a, a, o);
  EXPECT_EQ(bad.status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(bad.status().field(), "max_disparity_px");
  o = baseOptions(StereoMatcherKind::kSemiGlobal);
  o.block_size_px = 4;
  EXPECT_EQ(computeDisparity(a, a, o).status().field(), "block_size_px");
  o = baseOptions(StereoMatcherKind::kSemiGlobal);
  o.min_disparity_px = -1;
  EXPECT_EQ(computeDisparity(a, a, o).status().field(), "min_disparity_px");

  StereoGeometry g;
  g.fx_px = g.fy_px = 100;
  EXPECT_EQ(depthFromDisparity(f, g).status().field(), "baseline_m");
  g.baseline_m = 0.1;
  EXPECT_EQ(depthFromDisparity(a, g).status().field(), "disparity_px");
  DisparityResult r;
  r.disparity_px = f;
  EXPECT_EQ(disparityToPoints(r, g).status().field(), "flags");

  StereoRig rig;  // empty rig: the rig's own validation names the field
  EXPECT_FALSE(StereoRectifier::create(rig).isOk());
}

}  // namespace
}  // namespace adit::tracking
