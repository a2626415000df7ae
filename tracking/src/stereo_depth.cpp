#include "adit/tracking/stereo_depth.hpp"

#include <algorithm>
#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#endif
#include <cmath>
#include <limits>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <string>
#include <vector>

namespace adit::tracking {

namespace {

constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();
// The refinement corrects the fits' bias (~0.1-0.2 px); a larger move is not trusted.
constexpr double kRefineMaxStepPx = 0.5;
// A Gauss-Newton step this small has converged: further iterations move d by less than this.
constexpr double kRefineConvergedPx = 1e-3;
// lr_narrow_right_search: the right map's search extends this far (plus lr_max_difference_px)
// beyond the left map's disparities, so the best right match just outside the left map's
// range is still found and rejects its left partner as the full search would.
constexpr int kRightSearchMarginPx = 2;
// probe_search_range: the search extends this far beyond twice the half-resolution probe's
// largest disparity (its error at half resolution, edges where pyrDown blurs a near object into
// its background, a near object partly outside the probe's view).
constexpr int kProbeMarginPx = 16;

Status checkImage(const cv::Mat& image, const char* field) {
  if (image.empty()) return Status::invalidArgument(field, "is empty");
  if (image.depth() != CV_8U) return Status::invalidArgument(field, "must be 8-bit (CV_8U)");
  if (image.channels() != 1 && image.channels() != 3)
    return Status::invalidArgument(field, "must have 1 or 3 channels");
  return Status::ok();
}

Status checkPair(const cv::Mat& left, const cv::Mat& right, const StereoMatchingOptions& o) {
  if (Status s = o.validate(); !s) return s;
  if (Status s = checkImage(left, "left"); !s) return s;
  if (Status s = checkImage(right, "right"); !s) return s;
  if (left.size() != right.size())
    return Status::invalidArgument("right", "size differs from the left image");
  if (left.type() != right.type())
    return Status::invalidArgument("right", "type differs from the left image");
  if (left.cols < o.block_size_px || left.rows < o.block_size_px)
    return Status::invalidArgument("left", "is smaller than block_size_px");
  return Status::ok();
}

cv::Mat toGray(const cv::Mat& image) {
  if (image.channels() == 1) return image;
  cv::Mat gray;
  cv::cvtColor(image, gray, cv::COLOR_BGR2GRAY);
  return gray;
}

// OpenCV's SGBM over the horopter. Its search range must be a multiple of 16, so it searches
// [d_min, d_min + n - 1] with n >= d_max - d_min + 1 and results above d_max are dropped.
// Returns CV_32FC1, NaN where SGBM has no estimate.
cv::Mat sgbmOneWay(const cv::Mat& left, const cv::Mat& right, const StereoMatchingOptions& o) {
  const int range = o.max_disparity_px - o.min_disparity_px + 1;
  const int n = (range + 15) / 16 * 16;
  // SGBM leaves columns x < d_min + n without a full search; padding by n moves them into the
  // pad except x < d_min, whose matches (x - d < 0 for every d >= d_min) all lie left of the
  // right image anyway. (A pad of d_min + n costs d_min more columns for no measurement.)
  const int pad = o.pad_left ? n : 0;
  cv::Mat lp, rp;
  cv::copyMakeBorder(left, lp, 0, 0, pad, 0, cv::BORDER_REPLICATE);
  cv::copyMakeBorder(right, rp, 0, 0, pad, 0, cv::BORDER_REPLICATE);
  const int cn = left.channels();
  const int b2 = o.block_size_px * o.block_size_px;
  // OpenCV's SGBM always runs its own left-right test on the right map it derives from the
  // aggregated costs (disp12MaxDiff <= 0 means 1 px in OpenCV 4.6, calib3d/src/stereosgbm.cpp);
  // kSemiGlobalCosts relies on it, kMirroredPair adds ours on top. Speckle window 0: the
  // speckle filter is ours and runs the same way for both matchers.
  const int disp12_max_diff =
      std::max(1, static_cast<int>(std::ceil(o.lr_max_difference_px - 1e-9)));
  int mode = cv::StereoSGBM::MODE_SGBM;
  switch (o.sgbm_mode) {
    case SgbmMode::kFivePath:
      mode = cv::StereoSGBM::MODE_SGBM;
      break;
    case SgbmMode::kThreeWay:
      mode = cv::StereoSGBM::MODE_SGBM_3WAY;
      break;
    case SgbmMode::kEightPath:
      mode = cv::StereoSGBM::MODE_HH;
      break;
    case SgbmMode::kHH4:
      mode = cv::StereoSGBM::MODE_HH4;
      break;
  }
  cv::Ptr<cv::StereoSGBM> sgbm =
      cv::StereoSGBM::create(o.min_disparity_px, n, o.block_size_px, o.sgbm_p1_per_pixel * cn * b2,
                             o.sgbm_p2_per_pixel * cn * b2, disp12_max_diff, o.sgbm_prefilter_cap,
                             o.uniqueness_ratio_percent, 0, 0, mode);
  cv::Mat d16;
  sgbm->compute(lp, rp, d16);
  d16 = d16.colRange(pad, pad + left.cols);
  cv::Mat out(left.size(), CV_32FC1);
  for (int v = 0; v < out.rows; ++v) {
    const auto* in = d16.ptr<std::int16_t>(v);
    auto* o_row = out.ptr<float>(v);
    for (int u = 0; u < out.cols; ++u) {
      const float d = static_cast<float>(in[u]) / 16.0f;
      const bool valid =
          in[u] >= o.min_disparity_px * 16 && d <= static_cast<float>(o.max_disparity_px);
      o_row[u] = valid ? (o.subpixel ? d : std::round(d)) : kNaN;
    }
  }
  return out;
}

// SAD block matching over the horopter [d_min, d_max] with winner-take-all, a uniqueness test
// and a sub-pixel fit on the cost curve. Costs are window sums of |L(u, v) - R(u - d, v)| on
// the grey images. Two passes over the disparities keep memory at a few images instead of a
// W x H x D cost volume: the first finds the minimum, the second the costs next to it (for the
// sub-pixel fit) and the best cost away from it (for the uniqueness test).
cv::Mat sadOneWay(const cv::Mat& left_in, const cv::Mat& right_in, const StereoMatchingOptions& o) {
  const cv::Mat left = toGray(left_in);
  const cv::Mat right = toGray(right_in);
  const int w = left.cols;
  const int h = left.rows;
  const int pad = o.pad_left ? o.max_disparity_px : 0;
  cv::Mat lp, rp;
  cv::copyMakeBorder(left, lp, 0, 0, pad, 0, cv::BORDER_REPLICATE);
  cv::copyMakeBorder(right, rp, 0, 0, pad, 0, cv::BORDER_REPLICATE);
  const cv::Mat l_roi = lp.colRange(pad, pad + w);
  const cv::Size window(o.block_size_px, o.block_size_px);

  // cost(d)(v, u): window SAD; +inf where u - d falls outside the (padded) right image.
  cv::Mat diff, cost;
  auto computeCost = [&](int d) {
    const int first_u = std::max(0, d - pad);  // first column whose match exists
    cost.create(h, w, CV_32FC1);
    if (first_u >= w) {
      cost.setTo(std::numeric_limits<float>::infinity());
      return;
    }
    cv::absdiff(l_roi.colRange(first_u, w), rp.colRange(pad + first_u - d, pad + w - d), diff);
    cv::Mat part = cost.colRange(first_u, w);
    // Sums of at most b^2 * 255 are exact in float.
    cv::boxFilter(diff, part, CV_32F, window, cv::Point(-1, -1), false, cv::BORDER_REPLICATE);
    if (first_u > 0) cost.colRange(0, first_u).setTo(std::numeric_limits<float>::infinity());
  };

  constexpr float kInf = std::numeric_limits<float>::infinity();
  cv::Mat best(h, w, CV_32FC1, cv::Scalar(kInf));
  cv::Mat best_d(h, w, CV_32SC1, cv::Scalar(o.min_disparity_px));
  for (int d = o.min_disparity_px; d <= o.max_disparity_px; ++d) {
    computeCost(d);
    for (int v = 0; v < h; ++v) {
      const float* c = cost.ptr<float>(v);
      float* b = best.ptr<float>(v);
      int* bd = best_d.ptr<int>(v);
      for (int u = 0; u < w; ++u)
        if (c[u] < b[u]) {
          b[u] = c[u];
          bd[u] = d;
        }
    }
  }
  cv::Mat second(h, w, CV_32FC1, cv::Scalar(kInf));
  cv::Mat minus(h, w, CV_32FC1, cv::Scalar(kInf));
  cv::Mat plus(h, w, CV_32FC1, cv::Scalar(kInf));
  for (int d = o.min_disparity_px; d <= o.max_disparity_px; ++d) {
    computeCost(d);
    for (int v = 0; v < h; ++v) {
      const float* c = cost.ptr<float>(v);
      const int* bd = best_d.ptr<int>(v);
      float* s = second.ptr<float>(v);
      float* m = minus.ptr<float>(v);
      float* p = plus.ptr<float>(v);
      for (int u = 0; u < w; ++u) {
        const int k = d - bd[u];
        if (k == -1)
          m[u] = c[u];
        else if (k == 1)
          p[u] = c[u];
        else if (k != 0 && c[u] < s[u])
          s[u] = c[u];
      }
    }
  }

  cv::Mat out(h, w, CV_32FC1);
  const float ratio = 1.0f + static_cast<float>(o.uniqueness_ratio_percent) / 100.0f;
  for (int v = 0; v < h; ++v) {
    const float* b = best.ptr<float>(v);
    const int* bd = best_d.ptr<int>(v);
    const float* s = second.ptr<float>(v);
    const float* m = minus.ptr<float>(v);
    const float* p = plus.ptr<float>(v);
    float* o_row = out.ptr<float>(v);
    for (int u = 0; u < w; ++u) {
      // Unique: every cost away from the minimum exceeds best * (1 + ratio). "<=" also rejects
      // textureless windows, where best and second are both 0.
      if (!std::isfinite(b[u]) || s[u] <= b[u] * ratio) {
        o_row[u] = kNaN;
        continue;
      }
      float d = static_cast<float>(bd[u]);
      if (o.subpixel && std::isfinite(m[u]) && std::isfinite(p[u])) {
        float offset = 0;
        if (o.subpixel_fit == SubpixelFit::kParabola) {
          const float denom = m[u] - 2.0f * b[u] + p[u];
          if (denom > 0) offset = (m[u] - p[u]) / (2.0f * denom);
        } else {
          const float denom = std::max(m[u], p[u]) - b[u];
          if (denom > 0) offset = (m[u] - p[u]) / (2.0f * denom);
        }
        d += std::clamp(offset, -0.5f, 0.5f);
      }
      o_row[u] = d;
    }
  }
  return out;
}

// cv::filterSpeckles on a 1/16 px fixed-point copy (as SGBM does internally); removed pixels
// become NaN.
void removeSpeckles(cv::Mat& disparity, const StereoMatchingOptions& o) {
  if (o.speckle_window_px <= 0) return;
  constexpr std::int16_t kInvalid = std::numeric_limits<std::int16_t>::min();
  cv::Mat d16(disparity.size(), CV_16SC1);
  for (int v = 0; v < disparity.rows; ++v) {
    const float* in = disparity.ptr<float>(v);
    auto* out = d16.ptr<std::int16_t>(v);
    for (int u = 0; u < disparity.cols; ++u)
      out[u] =
          std::isfinite(in[u]) ? static_cast<std::int16_t>(std::lround(in[u] * 16.0f)) : kInvalid;
  }
  cv::filterSpeckles(d16, kInvalid, o.speckle_window_px, o.speckle_range_px * 16.0);
  for (int v = 0; v < disparity.rows; ++v) {
    const auto* in = d16.ptr<std::int16_t>(v);
    float* out = disparity.ptr<float>(v);
    for (int u = 0; u < disparity.cols; ++u)
      if (in[u] == kInvalid) out[u] = kNaN;
  }
}

// Gauss-Newton refinement of each disparity on the window's sum of squared differences, with
// the right image interpolated linearly along the row (Lucas-Kanade restricted to the
// epipolar line). Cost-curve fits at whole-pixel samples are biased towards integers ("pixel
// locking": a parabola on the V-shaped SAD curve of a 0.25 px shift returns 0.17 px, SGBM's
// 1/16 px parabola shows the same bias); the refinement removes it where the window has
// texture. A step that leaves +-max_step of the matcher's value is not taken.
// The images the refinement reads: float copies of both and the right image's row gradient.
class SubpixelRefiner {
 public:
  SubpixelRefiner(const cv::Mat& left_in, const cv::Mat& right_in, const StereoMatchingOptions& o)
      : half_(o.block_size_px / 2), iterations_(o.subpixel_refine_iterations) {
    // Rows padded by zeros (finite) so the vector path may read a few floats past a row's end.
    const cv::Mat lg = toGray(left_in), rg = toGray(right_in);
    const int w = lg.cols, h = lg.rows;
    for (cv::Mat* m : {&left_, &right_, &grad_}) {
      cv::Mat padded(h, w + kRowPadFloats, CV_32FC1, cv::Scalar(0));
      *m = padded.colRange(0, w);
    }
    lg.convertTo(left_, CV_32F);
    rg.convertTo(right_, CV_32F);
    for (int v = 0; v < h; ++v) {
      const float* r = right_.ptr<float>(v);
      float* g = grad_.ptr<float>(v);
      for (int u = 1; u + 1 < w; ++u) g[u] = 0.5f * (r[u + 1] - r[u - 1]);
    }
    for (int i = 0; i < 8; ++i) lane_mask_[i] = i <= 2 * half_ ? -1 : 0;
  }

  // The refined disparity of left pixel (u, v) from the matcher's d0 (finite); d0 itself where
  // the window leaves the image, the window has no texture or a step leaves +-max_step.
  float refine(int u, int v, float d0_f) const {
    const int w = left_.cols;
    if (u < half_ || u >= w - half_ || v < half_ || v >= left_.rows - half_) return d0_f;
    const double max_step = kRefineMaxStepPx;
    const double d0 = d0_f;
    double d = d0;
    for (int it = 0; it < iterations_; ++it) {
      // Every window pixel u + i samples the right row at u + i - d: one integer base and
      // one interpolation weight for the whole window.
      const double x = u - d;
      const double x_floor = std::floor(x);
      const int x0 = static_cast<int>(x_floor);
      if (x0 - half_ < 1 || x0 + half_ + 2 >= w) return d0_f;
      const float a = static_cast<float>(x - x_floor);
      double jtj = 0, jtr = 0;
      windowSums(u, v, x0, a, &jtj, &jtr);
      if (jtj <= 1e-6) break;
      const double step = jtr / jtj;
      d -= step;
      if (std::abs(d - d0) > max_step) return d0_f;
      if (std::abs(step) < kRefineConvergedPx) break;
    }
    return static_cast<float>(d);
  }

 private:
  // Floats each row is padded by: the vector path reads 8 from u - half (u < w - half) and 9
  // from x0 - half (x0 + half + 2 < w), at most 3 past the row's end for half >= 2.
  static constexpr int kRowPadFloats = 16;

  // J^T J and J^T r of the window at left pixel (u, v) against the right row at x0 + a + i.
  void windowSums(int u, int v, int x0, float a, double* jtj_out, double* jtr_out) const {
    const float b = 1.0f - a;
#if defined(__AVX2__) && defined(__FMA__)
    if (2 * half_ + 1 <= 8) {
      // One 8-lane row per window row; lanes beyond the window are masked off.
      const __m256 mask =
          _mm256_castsi256_ps(_mm256_load_si256(reinterpret_cast<const __m256i*>(lane_mask_)));
      const __m256 va = _mm256_set1_ps(a), vb = _mm256_set1_ps(b);
      __m256 vjtj = _mm256_setzero_ps(), vjtr = _mm256_setzero_ps();
      for (int j = -half_; j <= half_; ++j) {
        const float* l = left_.ptr<float>(v + j) + u - half_;
        const float* r = right_.ptr<float>(v + j) + x0 - half_;
        const float* g = grad_.ptr<float>(v + j) + x0 - half_;
        const __m256 rv =
            _mm256_fmadd_ps(vb, _mm256_loadu_ps(r), _mm256_mul_ps(va, _mm256_loadu_ps(r + 1)));
        const __m256 gv = _mm256_and_ps(
            mask,
            _mm256_fmadd_ps(vb, _mm256_loadu_ps(g), _mm256_mul_ps(va, _mm256_loadu_ps(g + 1))));
        const __m256 res = _mm256_sub_ps(_mm256_loadu_ps(l), rv);  // d(res)/dd = +gv
        vjtj = _mm256_fmadd_ps(gv, gv, vjtj);
        vjtr = _mm256_fmadd_ps(gv, res, vjtr);
      }
      alignas(32) float sj[8], sr[8];
      _mm256_store_ps(sj, vjtj);
      _mm256_store_ps(sr, vjtr);
      double jtj = 0, jtr = 0;
      for (int i = 0; i < 8; ++i) {
        jtj += sj[i];
        jtr += sr[i];
      }
      *jtj_out = jtj;
      *jtr_out = jtr;
      return;
    }
#endif
    double jtj = 0, jtr = 0;
    for (int j = -half_; j <= half_; ++j) {
      const float* l = left_.ptr<float>(v + j) + u - half_;
      const float* r = right_.ptr<float>(v + j) + x0 - half_;
      const float* g = grad_.ptr<float>(v + j) + x0 - half_;
      float row_jtj = 0, row_jtr = 0;
      for (int i = 0; i <= 2 * half_; ++i) {
        const float rv = b * r[i] + a * r[i + 1];
        const float gv = b * g[i] + a * g[i + 1];
        const float res = l[i] - rv;  // d(res)/dd = +gv
        row_jtj += gv * gv;
        row_jtr += gv * res;
      }
      jtj += row_jtj;
      jtr += row_jtr;
    }
    *jtj_out = jtj;
    *jtr_out = jtr;
  }

  cv::Mat left_, right_, grad_;
  int half_;
  int iterations_;
  alignas(32) std::int32_t lane_mask_[8] = {};  // -1 for the window's lanes, 0 beyond
};

void refineSubpixel(const cv::Mat& left, const cv::Mat& right, cv::Mat& disparity,
                    const StereoMatchingOptions& o) {
  const SubpixelRefiner refiner(left, right, o);
  for (int v = 0; v < disparity.rows; ++v) {
    float* drow = disparity.ptr<float>(v);
    for (int u = 0; u < disparity.cols; ++u)
      if (std::isfinite(drow[u])) drow[u] = refiner.refine(u, v, drow[u]);
  }
}

cv::Mat oneWay(const cv::Mat& left, const cv::Mat& right, const StereoMatchingOptions& o) {
  cv::Mat d = o.matcher == StereoMatcherKind::kSemiGlobal ? sgbmOneWay(left, right, o)
                                                          : sadOneWay(left, right, o);
  if (o.subpixel && o.subpixel_refine_iterations > 0) refineSubpixel(left, right, d, o);
  removeSpeckles(d, o);
  return d;
}

// The right map from the mirrored pair: mirroring both images and swapping them turns "right
// pixel u matches left u + d" into a left-image search, so both matchers run unchanged.
cv::Mat rightOneWay(const cv::Mat& left, const cv::Mat& right, const StereoMatchingOptions& o) {
  cv::Mat lf, rf;
  cv::flip(left, lf, 1);
  cv::flip(right, rf, 1);
  cv::Mat d = oneWay(rf, lf, o);
  cv::Mat out;
  cv::flip(d, out, 1);
  return out;
}

}  // namespace

Status StereoMatchingOptions::validate() const {
  if (min_disparity_px < 0) return Status::invalidArgument("min_disparity_px", "must be >= 0");
  if (max_disparity_px <= min_disparity_px)
    return Status::invalidArgument("max_disparity_px", "must be > min_disparity_px");
  if (max_disparity_px - min_disparity_px > 4096)
    return Status::invalidArgument("max_disparity_px", "horopter wider than 4096 px");
  if (block_size_px < 1 || block_size_px % 2 == 0 || block_size_px > 51)
    return Status::invalidArgument("block_size_px", "must be odd and in [1, 51]");
  if (uniqueness_ratio_percent < 0 || uniqueness_ratio_percent > 100)
    return Status::invalidArgument("uniqueness_ratio_percent", "must be in [0, 100]");
  if (!(lr_max_difference_px >= 0))
    return Status::invalidArgument("lr_max_difference_px", "must be >= 0");
  if (speckle_window_px < 0) return Status::invalidArgument("speckle_window_px", "must be >= 0");
  if (!(speckle_range_px >= 0) || speckle_range_px > 1000)
    return Status::invalidArgument("speckle_range_px", "must be in [0, 1000]");
  if (subpixel_refine_iterations < 0 || subpixel_refine_iterations > 20)
    return Status::invalidArgument("subpixel_refine_iterations", "must be in [0, 20]");
  if (sgbm_p1_per_pixel < 0) return Status::invalidArgument("sgbm_p1_per_pixel", "must be >= 0");
  if (sgbm_p2_per_pixel <= sgbm_p1_per_pixel)
    return Status::invalidArgument("sgbm_p2_per_pixel", "must be > sgbm_p1_per_pixel");
  if (sgbm_prefilter_cap < 1 || sgbm_prefilter_cap > 63)
    return Status::invalidArgument("sgbm_prefilter_cap", "must be in [1, 63]");
  if (downsample != 1 && downsample != 2 && downsample != 4)
    return Status::invalidArgument("downsample", "must be 1, 2 or 4");
  return Status::ok();
}

StatusOr<cv::Mat> computeLeftDisparity(const cv::Mat& left, const cv::Mat& right,
                                       const StereoMatchingOptions& options) {
  if (Status s = checkPair(left, right, options); !s) return s;
  return oneWay(left, right, options);
}

StatusOr<cv::Mat> computeRightDisparity(const cv::Mat& left, const cv::Mat& right,
                                        const StereoMatchingOptions& options) {
  if (Status s = checkPair(left, right, options); !s) return s;
  return rightOneWay(left, right, options);
}

namespace {

// StereoMatchingOptions::probe_search_range: the horopter's largest disparity (its near end)
// lowered to what a match at half the resolution finds (see the option). Returns `o` unchanged when
// the probe does not apply or finds nothing.
StereoMatchingOptions probedOptions(const cv::Mat& left, const cv::Mat& right,
                                    const StereoMatchingOptions& o) {
  if (!o.probe_search_range || left.cols < 4 * o.block_size_px || left.rows < 4 * o.block_size_px ||
      o.max_disparity_px - o.min_disparity_px < 64) {
    return o;
  }
  cv::Mat lq, rq;
  cv::pyrDown(left, lq);
  cv::pyrDown(right, rq);
  StereoMatchingOptions po = o;
  po.min_disparity_px = o.min_disparity_px / 2;
  po.max_disparity_px = std::max(po.min_disparity_px + 1, (o.max_disparity_px + 1) / 2);
  po.subpixel_refine_iterations = 0;
  po.speckle_window_px = o.speckle_window_px / 4;
  const cv::Mat dq = oneWay(lq, rq, po);
  float hi = -std::numeric_limits<float>::infinity();
  for (int v = 0; v < dq.rows; ++v) {
    const float* d = dq.ptr<float>(v);
    for (int u = 0; u < dq.cols; ++u)
      if (std::isfinite(d[u])) hi = std::max(hi, d[u]);
  }
  if (!std::isfinite(hi)) return o;
  StereoMatchingOptions out = o;
  out.max_disparity_px =
      std::max(o.min_disparity_px + 1,
               std::min(o.max_disparity_px, static_cast<int>(std::ceil(2 * hi)) + kProbeMarginPx));
  return out;
}

// computeDisparity at 1/options.downsample of the resolution, brought back to full size.
StatusOr<DisparityResult> downsampledDisparity(const cv::Mat& left, const cv::Mat& right,
                                               const StereoMatchingOptions& options) {
  const int f = options.downsample;
  cv::Mat l = left, r = right;
  for (int k = f; k > 1; k /= 2) {
    cv::Mat l2, r2;
    cv::pyrDown(l, l2);
    cv::pyrDown(r, r2);
    l = l2;
    r = r2;
  }
  StereoMatchingOptions low = options;
  low.downsample = 1;
  low.min_disparity_px = options.min_disparity_px / f;
  low.max_disparity_px = std::max(low.min_disparity_px + 1, (options.max_disparity_px + f - 1) / f);
  low.speckle_window_px = options.speckle_window_px / (f * f);
  auto coarse = computeDisparity(l, r, low);
  if (!coarse) return coarse.status();
  // pyrDown centres low-resolution pixel x on full-resolution pixel f x, so full pixel X samples
  // the low-resolution maps at X / f: bilinear for the disparity, the nearest sample
  // (floor(X / f + 1/2)) for the flag. This is cv::warpAffine's result for the scale 1/f
  // (INTER_LINEAR / INTER_NEAREST, constant border; f = 2, 4 puts X / f on its 1/32 px grid, so
  // the weights are exact) in one pass over the image instead of four warps.
  const cv::Mat& dl = coarse->disparity_px;
  const cv::Mat& fl_low = coarse->flags;
  const int wl = dl.cols, hl = dl.rows;
  const auto tapDisparity = [&](int y, int x) {
    return x >= 0 && x < wl && y >= 0 && y < hl ? dl.ptr<float>(y)[x] : kNaN;
  };
  const auto tapMeasured = [&](int y, int x) {
    return x >= 0 && x < wl && y >= 0 && y < hl &&
           fl_low.ptr<std::uint8_t>(y)[x] == kDisparityMeasured;
  };
  DisparityResult out;
  out.disparity_px.create(left.size(), CV_32FC1);
  out.flags.create(left.size(), CV_8UC1);
  const float ff = static_cast<float>(f);
  for (int v = 0; v < left.rows; ++v) {
    const int y0 = v / f;
    const float ay = static_cast<float>(v % f) / ff;
    const int ny = (2 * v + f) / (2 * f);
    float* d = out.disparity_px.ptr<float>(v);
    std::uint8_t* fl = out.flags.ptr<std::uint8_t>(v);
    for (int u = 0; u < left.cols; ++u) {
      const int x0 = u / f;
      const float ax = static_cast<float>(u % f) / ff;
      const int nx = (2 * u + f) / (2 * f);
      // Every tap counts for the value (a NaN neighbour makes NaN, as in cv::warpAffine: next
      // to a hole the pixel is a hole) ...
      const float value =
          (1 - ay) * ((1 - ax) * tapDisparity(y0, x0) + ax * tapDisparity(y0, x0 + 1)) +
          ay * ((1 - ax) * tapDisparity(y0 + 1, x0) + ax * tapDisparity(y0 + 1, x0 + 1));
      // ... only the taps with weight for "measured": next to a filled pixel the value mixes
      // measured and filled disparities, so such pixels are not measurements.
      const bool all_measured = tapMeasured(y0, x0) && (ax == 0 || tapMeasured(y0, x0 + 1)) &&
                                (ay == 0 || tapMeasured(y0 + 1, x0)) &&
                                (ax == 0 || ay == 0 || tapMeasured(y0 + 1, x0 + 1));
      const bool near_inside = nx < wl && ny < hl;
      std::uint8_t flag =
          near_inside ? fl_low.ptr<std::uint8_t>(ny)[nx] : std::uint8_t{kDisparityNone};
      const float nearest = near_inside ? dl.ptr<float>(ny)[nx] : kNaN;
      const float full = ff * value;
      // Between the two sides of a depth edge bilinear interpolation invents a surface in
      // between (flying pixels): where it is more than one low-resolution pixel from the nearest
      // sample, the pixel is a hole.
      if (!std::isfinite(full) || !(std::abs(full - ff * nearest) <= ff)) {
        flag = kDisparityNone;
      } else if (flag == kDisparityMeasured && !all_measured) {
        flag = options.fill_holes ? kDisparityFilled : kDisparityNone;
      }
      fl[u] = flag;
      d[u] = flag == kDisparityNone ? kNaN : full;
      if (flag == kDisparityMeasured) ++out.measured;
      if (flag == kDisparityFilled) ++out.filled;
    }
  }
  return out;
}

}  // namespace

StatusOr<DisparityResult> computeDisparity(const cv::Mat& left, const cv::Mat& right,
                                           const StereoMatchingOptions& options) {
  if (Status s = checkPair(left, right, options); !s) return s;
  if (options.downsample > 1) return downsampledDisparity(left, right, options);
  const int w = left.cols;
  const int h = left.rows;
  DisparityResult r;
  r.disparity_px = oneWay(left, right, probedOptions(left, right, options));
  r.flags = cv::Mat(h, w, CV_8UC1, cv::Scalar(kDisparityNone));

  // With kSemiGlobalCosts, SGBM has already run the test on its own right map (sgbmOneWay);
  // what is left here is rejecting matches that fall into the left pad.
  const bool mirrored =
      options.left_right_check && (options.matcher != StereoMatcherKind::kSemiGlobal ||
                                   options.lr_source == LeftRightSource::kMirroredPair);
  // The right map (kMirroredPair) in the mirrored images' coordinates: right pixel ur is
  // column w - 1 - ur there.
  cv::Mat right_flipped, left_flipped, right_d;
  bool lazy_refine = false;
  if (mirrored) {
    StereoMatchingOptions ro = options;
    if (options.lr_narrow_right_search) {
      // Only disparities within the margin of the left map's can pass the test, so the right
      // map is searched over [min dL - m, max dL + m] instead of the whole horopter (a tunnel's
      // nearest wall is usually far nearer the horopter's far end than its near end: Edgar at
      // 640x480, half resolution, found [12, 55-70] of [12, 165]). A right pixel whose best
      // match lies outside that range fails the test in the full search (|dL - dR| > m); here
      // it takes the best inside or none.
      float lo = std::numeric_limits<float>::infinity(), hi = -lo;
      for (int v = 0; v < h; ++v) {
        const float* dl = r.disparity_px.ptr<float>(v);
        for (int u = 0; u < w; ++u)
          if (std::isfinite(dl[u])) {
            lo = std::min(lo, dl[u]);
            hi = std::max(hi, dl[u]);
          }
      }
      if (lo <= hi) {
        const int margin =
            static_cast<int>(std::ceil(options.lr_max_difference_px - 1e-9)) + kRightSearchMarginPx;
        ro.min_disparity_px =
            std::max(options.min_disparity_px, static_cast<int>(std::floor(lo)) - margin);
        ro.max_disparity_px =
            std::max(ro.min_disparity_px + 1,
                     std::min(options.max_disparity_px, static_cast<int>(std::ceil(hi)) + margin));
      }
    }
    // The right map's refinement is needed only where it can change the test's outcome: it
    // moves a disparity by at most kRefineMaxStepPx, so |dL - dR| outside lr_max_difference_px
    // +- kRefineMaxStepPx decides without it (same outcome as refining every right pixel).
    lazy_refine = options.lr_refine_where_decisive && options.subpixel &&
                  options.subpixel_refine_iterations > 0;
    if (lazy_refine) ro.subpixel_refine_iterations = 0;
    cv::flip(left, left_flipped, 1);
    cv::flip(right, right_flipped, 1);
    // Mirroring both images and swapping them turns "right pixel u matches left u + d" into a
    // left-image search (see rightOneWay).
    right_d = oneWay(right_flipped, left_flipped, ro);
  }
  std::optional<SubpixelRefiner> right_refiner;
  cv::Mat right_refined;
  if (lazy_refine) {
    right_refiner.emplace(right_flipped, left_flipped, options);
    right_refined = cv::Mat(h, w, CV_8UC1, cv::Scalar(0));
  }
  const float max_diff = static_cast<float>(options.lr_max_difference_px);
  constexpr float kBandSlackPx = 1e-3f;  // float rounding of the refined value
  const float band_lo = max_diff - static_cast<float>(kRefineMaxStepPx) - kBandSlackPx;
  const float band_hi = max_diff + static_cast<float>(kRefineMaxStepPx) + kBandSlackPx;
  for (int v = 0; v < h; ++v) {
    float* dl = r.disparity_px.ptr<float>(v);
    std::uint8_t* f = r.flags.ptr<std::uint8_t>(v);
    float* dr = mirrored ? right_d.ptr<float>(v) : nullptr;
    std::uint8_t* done = lazy_refine ? right_refined.ptr<std::uint8_t>(v) : nullptr;
    for (int u = 0; u < w; ++u) {
      if (!std::isfinite(dl[u])) continue;
      if (options.left_right_check && dr == nullptr &&
          std::lround(static_cast<float>(u) - dl[u]) < 0) {
        dl[u] = kNaN;
        continue;
      }
      if (dr != nullptr) {
        // A match in the left pad (u - d < 0) has no right pixel: rejected like an occlusion.
        const long ur = std::lround(static_cast<float>(u) - dl[u]);
        if (ur < 0 || ur >= w) {
          dl[u] = kNaN;
          continue;
        }
        const int xf = w - 1 - static_cast<int>(ur);  // column in the mirrored images
        if (!std::isfinite(dr[xf])) {
          dl[u] = kNaN;
          continue;
        }
        float diff = std::abs(dl[u] - dr[xf]);
        if (done != nullptr && !done[xf] && diff > band_lo && diff <= band_hi) {
          dr[xf] = right_refiner->refine(xf, v, dr[xf]);
          done[xf] = 1;
          diff = std::abs(dl[u] - dr[xf]);
        }
        if (diff > max_diff) {
          dl[u] = kNaN;
          continue;
        }
      }
      f[u] = kDisparityMeasured;
      ++r.measured;
    }
  }

  if (options.fill_holes) {
    // Holes are filled along the row from the background side: the smaller of the nearest
    // measured disparities to the left and to the right (one side alone at the row ends).
    // Occlusions in a left image lie next to a depth edge, on the side of the farther surface,
    // so the smaller disparity is the one the hidden pixels most likely share -- the rule of
    // Hirschmueller's "Stereo Processing by Semiglobal Matching and Mutual Information"
    // (IEEE PAMI 2008) for occluded pixels. We apply it to every hole (mismatches too, where
    // he interpolates): simpler, and such pixels are flagged kDisparityFilled either way.
    std::vector<float> left_valid(static_cast<std::size_t>(w));
    for (int v = 0; v < h; ++v) {
      float* d = r.disparity_px.ptr<float>(v);
      std::uint8_t* f = r.flags.ptr<std::uint8_t>(v);
      float last = kNaN;
      for (int u = 0; u < w; ++u) {
        if (f[u] == kDisparityMeasured) last = d[u];
        left_valid[static_cast<std::size_t>(u)] = last;
      }
      float next = kNaN;
      for (int u = w - 1; u >= 0; --u) {
        if (f[u] == kDisparityMeasured) {
          next = d[u];
          continue;
        }
        const float a = left_valid[static_cast<std::size_t>(u)];
        float fill = kNaN;
        if (std::isfinite(a) && std::isfinite(next))
          fill = std::min(a, next);
        else if (std::isfinite(a))
          fill = a;
        else if (std::isfinite(next))
          fill = next;
        if (std::isfinite(fill)) {
          d[u] = fill;
          f[u] = kDisparityFilled;
          ++r.filled;
        }
      }
    }
  }
  return r;
}

Status FarBandOptions::validate() const {
  if (max_disparity_px < 1) return Status::invalidArgument("max_disparity_px", "must be >= 1");
  if (!(max_difference_px >= 0) || !std::isfinite(max_difference_px))
    return Status::invalidArgument("max_difference_px", "must be >= 0 and finite");
  return Status::ok();
}

StatusOr<DisparityResult> computeFarBandDisparity(const cv::Mat& left, const cv::Mat& right,
                                                  const DisparityResult& coarse,
                                                  const StereoMatchingOptions& options,
                                                  const FarBandOptions& band) {
  StereoMatchingOptions fine = options;
  fine.downsample = 1;
  fine.fill_holes = false;
  fine.probe_search_range = false;
  if (Status s = checkPair(left, right, fine); !s) return s;
  if (Status s = band.validate(); !s) return s;
  if (coarse.disparity_px.size() != left.size() || coarse.disparity_px.type() != CV_32FC1 ||
      coarse.flags.size() != left.size() || coarse.flags.type() != CV_8UC1) {
    return Status::invalidArgument("coarse", "must be a disparity result of the pair's size");
  }
  const int w = left.cols, h = left.rows;
  DisparityResult out;
  out.disparity_px = cv::Mat(h, w, CV_32FC1, cv::Scalar(kNaN));
  out.flags = cv::Mat(h, w, CV_8UC1, cv::Scalar(kDisparityNone));
  // The band's coarse pixels and their bounding box.
  const float band_max = static_cast<float>(band.max_disparity_px);
  int u0 = w, u1 = -1, v0 = h, v1 = -1;
  for (int v = 0; v < h; ++v) {
    const float* d = coarse.disparity_px.ptr<float>(v);
    const std::uint8_t* f = coarse.flags.ptr<std::uint8_t>(v);
    for (int u = 0; u < w; ++u)
      if (f[u] == kDisparityMeasured && d[u] <= band_max) {
        u0 = std::min(u0, u);
        u1 = std::max(u1, u);
        v0 = std::min(v0, v);
        v1 = std::max(v1, v);
      }
  }
  if (u1 < 0 || band.max_disparity_px <= options.min_disparity_px) return out;
  // The search reaches a little beyond the band (as lr_narrow_right_search does), so a band
  // pixel whose best full-resolution match lies just outside is found there and fails the
  // agreement test rather than taking the best inside.
  const int margin_px =
      static_cast<int>(std::ceil(band.max_difference_px - 1e-9)) + kRightSearchMarginPx;
  fine.max_disparity_px =
      std::min(options.max_disparity_px,
               std::max(options.min_disparity_px + 1, band.max_disparity_px + margin_px));
  // The crop: the box, widened by the matching window and the speckle/aggregation context
  // (kCropContextPx) on every side, and on the left by the search range, so every band pixel's
  // matches in the right image lie inside the crop (the pad then only covers the context).
  constexpr int kCropContextPx = 16;
  const int context = kCropContextPx + options.block_size_px;
  const int cu0 = std::max(0, u0 - fine.max_disparity_px - context);
  const int cu1 = std::min(w, u1 + 1 + context);
  const int cv0 = std::max(0, v0 - context);
  const int cv1 = std::min(h, v1 + 1 + context);
  const cv::Rect crop(cu0, cv0, cu1 - cu0, cv1 - cv0);
  if (crop.width < 2 * options.block_size_px || crop.height < 2 * options.block_size_px) return out;
  const cv::Mat lc = left(crop), rc = right(crop);
  cv::Mat df_map, ff_map;  // the crop's full-resolution disparities and flags
  std::optional<SubpixelRefiner> refiner;
  if (band.left_right_check) {
    auto matched = computeDisparity(lc, rc, fine);
    if (!matched) return matched.status();
    df_map = matched->disparity_px;
    ff_map = matched->flags;
  } else {
    // One-way match and speckle filter; the sub-pixel refinement below only at the band's
    // pixels that the agreement test can still accept.
    StereoMatchingOptions one = fine;
    one.subpixel_refine_iterations = 0;
    df_map = oneWay(lc, rc, one);
    if (fine.subpixel && fine.subpixel_refine_iterations > 0) refiner.emplace(lc, rc, fine);
  }
  const float max_diff = static_cast<float>(band.max_difference_px);
  // The refinement moves a disparity by at most kRefineMaxStepPx: beyond max_diff + that, the
  // match cannot agree.
  const float pre_diff = max_diff + static_cast<float>(refiner ? kRefineMaxStepPx : 0.0);
  for (int v = v0; v <= v1; ++v) {
    const float* dc = coarse.disparity_px.ptr<float>(v);
    const std::uint8_t* fc = coarse.flags.ptr<std::uint8_t>(v);
    const float* df = df_map.ptr<float>(v - cv0);
    const std::uint8_t* ff = ff_map.empty() ? nullptr : ff_map.ptr<std::uint8_t>(v - cv0);
    float* d = out.disparity_px.ptr<float>(v);
    std::uint8_t* f = out.flags.ptr<std::uint8_t>(v);
    for (int u = u0; u <= u1; ++u) {
      if (fc[u] != kDisparityMeasured || !(dc[u] <= band_max)) continue;
      const int x = u - cu0;
      if (ff != nullptr && ff[x] != kDisparityMeasured) continue;
      float value = df[x];
      if (!(std::abs(value - dc[u]) <= pre_diff)) continue;  // also NaN: no match
      if (refiner) value = refiner->refine(x, v - cv0, value);
      if (!(std::abs(value - dc[u]) <= max_diff)) continue;
      d[u] = value;
      f[u] = kDisparityMeasured;
      ++out.measured;
    }
  }
  return out;
}

Status StereoGeometry::validate() const {
  auto positive = [](double x) { return std::isfinite(x) && x > 0; };
  if (!positive(fx_px)) return Status::invalidArgument("fx_px", "must be positive");
  if (!positive(fy_px)) return Status::invalidArgument("fy_px", "must be positive");
  if (!std::isfinite(cx_px)) return Status::invalidArgument("cx_px", "must be finite");
  if (!std::isfinite(cy_px)) return Status::invalidArgument("cy_px", "must be finite");
  if (!positive(baseline_m)) return Status::invalidArgument("baseline_m", "must be positive");
  if (!std::isfinite(doffs_px)) return Status::invalidArgument("doffs_px", "must be finite");
  return Status::ok();
}

StatusOr<StereoGeometry> stereoGeometryFromRectification(const StereoRectification& rect) {
  if (Status s = rect.validate(); !s) return s;
  StereoGeometry g;
  g.fx_px = rect.P1(0, 0);
  g.fy_px = rect.P1(1, 1);
  g.cx_px = rect.P1(0, 2);
  g.cy_px = rect.P1(1, 2);
  if (rect.P2(1, 3) != 0)
    return Status::invalidArgument("P2", "vertical rectification is not supported");
  if (!(rect.P2(0, 0) > 0)) return Status::invalidArgument("P2", "focal length must be positive");
  // P2 = [f 0 cx2 f*Tx; ...] with Tx = -baseline for a right camera to the right.
  g.baseline_m = -rect.P2(0, 3) / rect.P2(0, 0);
  g.doffs_px = rect.P2(0, 2) - rect.P1(0, 2);
  if (Status s = g.validate(); !s)
    return Status::invalidArgument("P2", "does not give a positive baseline: " + s.message());
  return g;
}

Eigen::Vector3d triangulateStereo(double u_px, double v_px, double d_px, const StereoGeometry& g) {
  const double z = g.fx_px * g.baseline_m / (d_px + g.doffs_px);
  return {(u_px - g.cx_px) * z / g.fx_px, (v_px - g.cy_px) * z / g.fy_px, z};
}

Eigen::Matrix3d stereoPointCovariance(double u_px, double v_px, double d_px,
                                      const StereoGeometry& g, const StereoNoise& noise) {
  const double dd = d_px + g.doffs_px;
  const Eigen::Vector3d p = triangulateStereo(u_px, v_px, d_px, g);
  // d/d(u, v, d) of X = (u - cx) b fx / (fx dd), Y = (v - cy) b fx / (fy dd), Z = fx b / dd.
  Eigen::Matrix3d J;
  J << p.z() / g.fx_px, 0, -p.x() / dd,  //
      0, p.z() / g.fy_px, -p.y() / dd,   //
      0, 0, -p.z() / dd;                 // = -Z^2 / (fx b)
  const double sp2 = noise.sigma_pixel_px * noise.sigma_pixel_px;
  const double sd2 = noise.sigma_disparity_px * noise.sigma_disparity_px;
  const Eigen::Vector3d var(sp2, sp2, sd2);
  return J * var.asDiagonal() * J.transpose();
}

StatusOr<cv::Mat> depthFromDisparity(const cv::Mat& disparity_px, const StereoGeometry& g) {
  if (Status s = g.validate(); !s) return s;
  if (disparity_px.empty() || disparity_px.type() != CV_32FC1)
    return Status::invalidArgument("disparity_px", "must be a non-empty CV_32FC1 image");
  cv::Mat depth(disparity_px.size(), CV_32FC1);
  const double fb = g.fx_px * g.baseline_m;
  for (int v = 0; v < depth.rows; ++v) {
    const float* d = disparity_px.ptr<float>(v);
    float* z = depth.ptr<float>(v);
    for (int u = 0; u < depth.cols; ++u) {
      const double dd = static_cast<double>(d[u]) + g.doffs_px;
      z[u] = std::isfinite(dd) && dd > 0 ? static_cast<float>(fb / dd) : kNaN;
    }
  }
  return depth;
}

StatusOr<std::vector<StereoPoint>> disparityToPoints(const DisparityResult& disparity,
                                                     const StereoGeometry& g,
                                                     const PointConversionOptions& options) {
  if (Status s = g.validate(); !s) return s;
  if (disparity.disparity_px.empty() || disparity.disparity_px.type() != CV_32FC1)
    return Status::invalidArgument("disparity_px", "must be a non-empty CV_32FC1 image");
  if (disparity.flags.size() != disparity.disparity_px.size() || disparity.flags.type() != CV_8UC1)
    return Status::invalidArgument("flags", "must be CV_8UC1 of the disparity's size");
  if (options.stride_px < 1) return Status::invalidArgument("stride_px", "must be >= 1");
  if (!(options.noise.sigma_disparity_px >= 0))
    return Status::invalidArgument("noise.sigma_disparity_px", "must be >= 0");
  if (!(options.noise.sigma_pixel_px >= 0))
    return Status::invalidArgument("noise.sigma_pixel_px", "must be >= 0");
  std::vector<StereoPoint> points;
  for (int v = 0; v < disparity.disparity_px.rows; v += options.stride_px) {
    const float* d = disparity.disparity_px.ptr<float>(v);
    const std::uint8_t* f = disparity.flags.ptr<std::uint8_t>(v);
    for (int u = 0; u < disparity.disparity_px.cols; u += options.stride_px) {
      const bool filled = f[u] == kDisparityFilled;
      if (f[u] == kDisparityNone || (filled && !options.include_filled)) continue;
      const double dd = static_cast<double>(d[u]) + g.doffs_px;
      if (!std::isfinite(dd) || dd <= 0) continue;
      StereoPoint p;
      p.p_Cr = triangulateStereo(u, v, d[u], g);
      if (p.p_Cr.z() > options.max_depth_m) continue;
      p.cov_Cr = stereoPointCovariance(u, v, d[u], g, options.noise);
      p.u_px = u;
      p.v_px = v;
      p.filled = filled;
      points.push_back(p);
    }
  }
  return points;
}

StatusOr<StereoRectifier> StereoRectifier::create(const StereoRig& rig,
                                                  const RectificationOptions& options) {
  StatusOr<StereoRectification> rect = computeRectification(rig, options);
  if (!rect.isOk()) return rect.status();
  StatusOr<RectificationMaps> maps = computeRectificationMaps(rig, *rect);
  if (!maps.isOk()) return maps.status();
  StatusOr<StereoGeometry> geometry = stereoGeometryFromRectification(*rect);
  if (!geometry.isOk()) return geometry.status();
  StereoRectifier r;
  r.rect_ = *rect;
  r.maps_ = *maps;
  r.geometry_ = *geometry;
  return r;
}

Status StereoRectifier::rectify(const cv::Mat& left, const cv::Mat& right, cv::Mat* left_rect,
                                cv::Mat* right_rect) const {
  const cv::Size size(rect_.width_px, rect_.height_px);
  if (left.empty() || left.size() != size)
    return Status::invalidArgument("left", "must have the rig's image size");
  if (right.empty() || right.size() != size)
    return Status::invalidArgument("right", "must have the rig's image size");
  if (left_rect == nullptr || right_rect == nullptr)
    return Status::invalidArgument("left_rect", "output images must not be null");
  cv::remap(left, *left_rect, maps_.left_x, maps_.left_y, cv::INTER_LINEAR, cv::BORDER_CONSTANT);
  cv::remap(right, *right_rect, maps_.right_x, maps_.right_y, cv::INTER_LINEAR,
            cv::BORDER_CONSTANT);
  return Status::ok();
}

}  // namespace adit::tracking
