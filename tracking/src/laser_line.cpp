#include "adit/tracking/laser_line.hpp"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>

#if defined(__AVX2__)
#include <immintrin.h>
#endif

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
  if (noise != Noise::kPerImage && noise != Noise::kPerRow)
    return Status::invalidArgument("noise", "must be kPerImage or kPerRow");
  if (dog_arithmetic != DogArithmetic::kFloat && dog_arithmetic != DogArithmetic::kDouble)
    return Status::invalidArgument("dog_arithmetic", "must be kFloat or kDouble");
  if (raw_peak_half_rows < 2 || raw_peak_half_rows > 1000)
    return Status::invalidArgument("raw_peak_half_rows", "must be in [2, 1000]");
  if (noise_row_stride < 1 || noise_row_stride > 4096)
    return Status::invalidArgument("noise_row_stride", "must be in [1, 4096]");
  return Status::ok();
}

namespace {

// The DoG kernel of one row width with the quantities the contrast rule and the windowed path
// need. `half` is clipped to width - 1 (reflect() needs overshoot < width); the taps used are
// taps[j + centre] for j in [-half, half].
struct RowKernel {
  std::vector<double> taps;
  std::vector<float> taps_f;  // taps[centre - half .. centre + half] in float (DogArithmetic)
  bool use_float = true;      // LineExtractionOptions::dog_arithmetic == kFloat
  int centre = 0;
  int half = 0;
  double norm = 0;     // ||kernel||_2 over the used taps
  double pos_sum = 0;  // sum of the positive used taps
  double neg_sum = 0;  // -(sum of the negative used taps), >= 0
  int pos_reach = 0;   // the positive taps are within [-pos_reach, pos_reach]
  // (A^T A)^-1 of the parabola fit over t = -k..k for k = parabola_half_window_px (the same for
  // every row away from the borders).
  int parabola_k = 0;
  Eigen::Matrix3d parabola_inv = Eigen::Matrix3d::Identity();
  double tap(int j) const { return taps[static_cast<std::size_t>(j + centre)]; }
};

// (A^T A)^-1 for the least-squares parabola y = a + b t + c t^2 over t = -k..k.
Eigen::Matrix3d parabolaNormalInverse(int k) {
  Eigen::Matrix3d AtA = Eigen::Matrix3d::Zero();
  for (int t = -k; t <= k; ++t) {
    const Eigen::Vector3d a(1.0, t, double(t) * t);
    AtA += a * a.transpose();
  }
  return AtA.inverse();
}

// Requests the cache lines of a row of `width` bytes (a hint; no effect on any result).
void prefetchRow(const std::uint8_t* row, int width) {
  for (int c = 0; c < width; c += 64) __builtin_prefetch(row + c, 0, 3);
}

RowKernel rowKernel(const LineExtractionOptions& opt, int width) {
  RowKernel k;
  int full_half = 0;
  k.taps = dogKernel(opt.stripe_width_px, 0.5 * opt.stripe_width_px, full_half);
  k.centre = full_half;
  k.half = std::min(full_half, width - 1);
  double n2 = 0;
  for (int j = -k.half; j <= k.half; ++j) {
    const double v = k.tap(j);
    n2 += v * v;
    if (v > 0) {
      k.pos_sum += v;
      k.pos_reach = std::max(k.pos_reach, std::abs(j));
    } else
      k.neg_sum -= v;
  }
  k.norm = std::sqrt(n2);
  k.use_float = opt.dog_arithmetic == LineExtractionOptions::DogArithmetic::kFloat;
  for (int j = -k.half; j <= k.half; ++j) k.taps_f.push_back(static_cast<float>(k.tap(j)));
  k.parabola_k = opt.parabola_half_window_px;
  k.parabola_inv = parabolaNormalInverse(k.parabola_k);
  return k;
}

// Responses at the kLanes * NB consecutive columns lo.. from w = the (reflected) row samples
// at lo - half .., each column summed over j ascending (fused multiply-adds where the target
// has them). The columns are independent lanes: NB of them at once only hides the FMA
// latency (the single-block version was latency-bound, 4 cycles per tap) and changes no
// column's arithmetic. Both sources compute through dogRange, so the windowed path computes
// the same numbers bit for bit.
constexpr int kLanes = 4;
template <int NB>
void dogBlocks(const double* w, const RowKernel& k, double* out) {
#if defined(__AVX2__) && defined(__FMA__)
  __m256d acc[NB];
  for (int i = 0; i < NB; ++i) acc[i] = _mm256_setzero_pd();
  const double* src = w;
  for (int j = -k.half; j <= k.half; ++j, ++src) {
    const __m256d kv = _mm256_set1_pd(k.tap(j));
    for (int i = 0; i < NB; ++i)
      acc[i] = _mm256_fmadd_pd(kv, _mm256_loadu_pd(src + kLanes * i), acc[i]);
  }
  for (int i = 0; i < NB; ++i) _mm256_storeu_pd(out + kLanes * i, acc[i]);
#else
  double acc[NB * kLanes] = {};
  const double* src = w;
  for (int j = -k.half; j <= k.half; ++j, ++src) {
    const double kv = k.tap(j);
    for (int i = 0; i < NB * kLanes; ++i) acc[i] += kv * src[i];
  }
  for (int i = 0; i < NB * kLanes; ++i) out[i] = acc[i];
#endif
}

// nb blocks of kLanes responses into out from the samples w (kLanes * nb + 2 half of them).
void dogRange(const double* w, const RowKernel& k, int nb, double* out) {
  constexpr int kMax = 8;  // 8 accumulators cover the FMA latency x throughput
  for (; nb >= kMax; nb -= kMax, w += kMax * kLanes, out += kMax * kLanes)
    dogBlocks<kMax>(w, k, out);
  switch (nb) {
    case 7:
      dogBlocks<7>(w, k, out);
      break;
    case 6:
      dogBlocks<6>(w, k, out);
      break;
    case 5:
      dogBlocks<5>(w, k, out);
      break;
    case 4:
      dogBlocks<4>(w, k, out);
      break;
    case 3:
      dogBlocks<3>(w, k, out);
      break;
    case 2:
      dogBlocks<2>(w, k, out);
      break;
    case 1:
      dogBlocks<1>(w, k, out);
      break;
    default:
      break;
  }
}

// The float kernel (DogArithmetic::kFloat, the default): eight columns per 256-bit vector, G
// vectors at once, and each column's sum split into two partial sums over the even and the odd
// taps (counted from -half), added at the end. Why: the double kernel above is bound by the FMA
// latency (the window around the stripe is only 5-6 blocks, fewer independent accumulators
// than latency x throughput), and float halves the instructions; the split gives 2 G
// independent chains. The order of a column's arithmetic depends on nothing but the column's
// samples, so both sources still compute the same numbers bit for bit. The responses are
// stored as double (everything downstream is unchanged); float rounding of a 31-tap sum of
// 8-bit samples is below 1e-3 DN, which moves a parabola centre by about 1e-6 px (tests:
// LaserLineFloatDog.*).
constexpr int kFloatGroup = 8;                            // columns per vector
constexpr int kFloatMaxGroups = 4;                        // 8 accumulators
constexpr int kFloatPad = kFloatGroup * kFloatMaxGroups;  // window samples past the last column
// Stores the first `valid` (a multiple of 4) of the 8 G responses.
template <int G>
void dogGroupsF(const float* w, const RowKernel& k, int valid, double* out) {
  const int n = 2 * k.half + 1;
  const float* taps = k.taps_f.data();
#if defined(__AVX2__) && defined(__FMA__)
  __m256 even[G], odd[G];
  for (int g = 0; g < G; ++g) even[g] = odd[g] = _mm256_setzero_ps();
  int j = 0;
  for (; j + 2 <= n; j += 2) {
    const __m256 ke = _mm256_broadcast_ss(taps + j), ko = _mm256_broadcast_ss(taps + j + 1);
    for (int g = 0; g < G; ++g) {
      even[g] = _mm256_fmadd_ps(ke, _mm256_loadu_ps(w + j + kFloatGroup * g), even[g]);
      odd[g] = _mm256_fmadd_ps(ko, _mm256_loadu_ps(w + j + 1 + kFloatGroup * g), odd[g]);
    }
  }
  if (j < n) {
    const __m256 ke = _mm256_broadcast_ss(taps + j);
    for (int g = 0; g < G; ++g)
      even[g] = _mm256_fmadd_ps(ke, _mm256_loadu_ps(w + j + kFloatGroup * g), even[g]);
  }
  for (int g = 0; g < G; ++g) {
    const __m256 sum = _mm256_add_ps(even[g], odd[g]);
    if (kFloatGroup * g < valid)
      _mm256_storeu_pd(out + kFloatGroup * g, _mm256_cvtps_pd(_mm256_castps256_ps128(sum)));
    if (kFloatGroup * g + 4 < valid)
      _mm256_storeu_pd(out + kFloatGroup * g + 4, _mm256_cvtps_pd(_mm256_extractf128_ps(sum, 1)));
  }
#else
  for (int col = 0; col < valid; ++col) {
    float s[2] = {0, 0};
    for (int j = 0; j < n; ++j) s[j & 1] += taps[j] * w[col + j];
    out[col] = static_cast<double>(s[0] + s[1]);
  }
#endif
}

// ncols (a multiple of 4) responses into out from the float samples w (ncols + 2 half of
// them, then kFloatPad more that may be anything: lanes past ncols are computed and dropped).
void dogRangeF(const float* w, const RowKernel& k, int ncols, double* out) {
  for (int c = 0; c < ncols;) {
    const int left = ncols - c;
    const int g = std::min(kFloatMaxGroups, (left + kFloatGroup - 1) / kFloatGroup);
    const int valid = std::min(left, kFloatGroup * g);
    if (g == 4)
      dogGroupsF<4>(w + c, k, valid, out + c);
    else if (g == 3)
      dogGroupsF<3>(w + c, k, valid, out + c);
    else if (g == 2)
      dogGroupsF<2>(w + c, k, valid, out + c);
    else
      dogGroupsF<1>(w + c, k, valid, out + c);
    c += valid;
  }
}

// The samples dogRange needs for the n columns from lo of a row: w[i] = row[lo - half + i]
// reflected (0 past the reflectable range; those columns are dropped).
template <typename T, typename V>
void sampleWindow(const T* row, int width, int lo, int n, int half, std::vector<V>& w) {
  const int m = n + 2 * half;
  // The float kernel reads up to kFloatPad samples past the window (dropped lanes).
  w.resize(static_cast<std::size_t>(m + (std::is_same_v<V, float> ? kFloatPad : 0)));
  V* out = w.data();
  if (lo - half >= 0 && lo + n + half <= width) {
    const T* src = row + (lo - half);
    int i = 0;
#if defined(__AVX2__)
    if constexpr (std::is_same_v<T, std::uint8_t> && std::is_same_v<V, double>) {
      // Four bytes at a time to four doubles (exact, as the scalar conversion).
      for (; i + 4 <= m; i += 4) {
        std::int32_t word;
        std::memcpy(&word, src + i, 4);
        _mm256_storeu_pd(out + i, _mm256_cvtepi32_pd(_mm_cvtepu8_epi32(_mm_cvtsi32_si128(word))));
      }
    }
    if constexpr (std::is_same_v<T, std::uint8_t> && std::is_same_v<V, float>) {
      // Eight bytes at a time to eight floats (exact).
      for (; i + 8 <= m; i += 8) {
        std::int64_t word;
        std::memcpy(&word, src + i, 8);
        _mm256_storeu_ps(out + i,
                         _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_cvtsi64_si128(word))));
      }
    }
#endif
    for (; i < m; ++i) out[i] = static_cast<V>(src[i]);
  } else {
    for (int i = 0; i < m; ++i) {
      const int c = lo - half + i;
      out[i] = c > -width && c < 2 * width - 1 ? static_cast<V>(row[reflect(c, width)]) : V(0);
    }
  }
  // The float kernel's pad past m is left as it is (zeros or an earlier row's samples): the
  // lanes that read it are dropped.
}

// The responses of the n = kLanes * nb columns from lo of a row, by the kernel's arithmetic
// (RowKernel::use_float); `wd` / `wf` are the caller's sample buffers.
template <typename T>
void responses(const T* row, int width, int lo, int nb, const RowKernel& k, std::vector<double>& wd,
               std::vector<float>& wf, double* out) {
  if (k.use_float) {
    sampleWindow(row, width, lo, nb * kLanes, k.half, wf);
    dogRangeF(wf.data(), k, nb * kLanes, out);
  } else {
    sampleWindow(row, width, lo, nb * kLanes, k.half, wd);
    dogRange(wd.data(), k, nb, out);
  }
}

double noiseSigma(double mad) {
  return std::max(kMadToSigma * mad / std::sqrt(2.0), 1.0 / std::sqrt(12.0));
}

// The reference source of a row: the whole row in double, every response computed (the
// method as written in 000, Sect. 2.2.1). The windowed source below must answer every question
// the same way.
class FullRowSource {
 public:
  // fixed_sigma_n >= 0: the image's noise (LineExtractionOptions::Noise::kPerImage).
  FullRowSource(const double* row, int width, const RowKernel& kernel, double fixed_sigma_n = -1)
      : row_(row), width_(width), k_(kernel), fixed_sigma_n_(fixed_sigma_n) {}
  double at(int x) const { return row_[x]; }
  // Can a sample of the row be >= level? (No pass to find out here: always.)
  bool mayReach(double /*level*/) const { return true; }
  double sigmaN() const {
    if (fixed_sigma_n_ >= 0) return fixed_sigma_n_;
    const auto n = static_cast<std::size_t>(width_);
    std::vector<double> diffs(n - 1);
    for (std::size_t i = 0; i + 1 < n; ++i) diffs[i] = row_[i + 1] - row_[i];
    const double med_d = median(diffs);
    for (double& d : diffs) d = std::abs(d - med_d);
    return noiseSigma(median(diffs));
  }
  // The first strongest response; `level` is unused here (the windowed source may skip
  // columns whose response is provably below it).
  void findPeak(double /*level*/, int& peak, double& r_peak) {
    const int nb = (width_ + kLanes - 1) / kLanes;
    resp_.resize(static_cast<std::size_t>(nb * kLanes));
    std::vector<double> wd;
    std::vector<float> wf;
    responses(row_, width_, 0, nb, k_, wd, wf, resp_.data());
    peak = 0;
    for (int x = 1; x < width_; ++x)
      if (resp_[static_cast<std::size_t>(x)] > resp_[static_cast<std::size_t>(peak)]) peak = x;
    r_peak = resp_[static_cast<std::size_t>(peak)];
  }
  double background() const { return median(std::vector<double>(row_, row_ + width_)); }
  // The largest local maximum of the response outside the kernel support around the peak
  // (0 if none is positive); exact when >= level.
  double secondPeak(int peak, double /*level*/) {
    double second = 0;
    for (int x = 1; x + 1 < width_; ++x) {
      if (std::abs(x - peak) <= k_.half) continue;
      const double r = resp_[static_cast<std::size_t>(x)];
      if (r > second && r >= resp_[static_cast<std::size_t>(x - 1)] &&
          r >= resp_[static_cast<std::size_t>(x + 1)])
        second = r;
    }
    return second;
  }
  double response(int x) { return resp_[static_cast<std::size_t>(x)]; }

 private:
  const double* row_;
  int width_;
  const RowKernel& k_;
  double fixed_sigma_n_;
  std::vector<double> resp_;
};

// ----- The windowed source for 8-bit rows -----
//
// Same answers as FullRowSource, far less work:
//  - Medians (row background, first differences and their absolute deviations) are exact
//    rank selections by counting: the value v at sorted position m is the smallest t with
//    #(x <= t) > m. One pass over the row (32 bytes at a time) gets its extremes and confirms
//    the previous row's three medians as guesses (#(x <= g - 1) <= m < #(x <= g)); a miss
//    searches by more counting passes, and a value the 8-bit lanes cannot represent exactly
//    falls back to the sort. Under the image's noise (Noise::kPerImage) the pass counts only
//    the values (extremes and the background's two counts): one cheap pass per row. The same
//    pass keeps the lane maxima of each 128-byte group (Prescan::groups), from which the
//    brightest pixel and the maximum outside the stripe's window are found without reading the
//    row again.
//  - DoG responses are computed per block of kBlock columns, only where they can matter. The
//    response at x is at most pos_sum * (brightest pixel under the positive taps, |j| <=
//    pos_reach) - neg_sum * (darkest pixel of the row), so a block whose bound is below the
//    level in question (the best response so far or the contrast rule's level, for the peak;
//    ambiguity_ratio * peak for the second peak) cannot change the answer and is skipped. The
//    window around the brightest pixel (a stripe width plus the positive taps' reach each
//    side) is computed in one wide pass, the rest of the row is bounded at once by its
//    brightest pixel; only if that fails (a second bright structure, or no stripe) is every
//    block bounded. Rows without a stripe thus still cost about the full-row DoG.
constexpr int kBlock = kLanes;

enum class CountMode { kValue, kDiff, kAbsDev };

// #(x > t[i]) for i = 0..3 over the items of the mode: kValue: row[i] (i < width); kDiff:
// row[i + 1] - row[i] (i < width - 1); kAbsDev: |row[i + 1] - row[i] - med|. Exact for kValue
// with t in [-1, 255], kDiff with |t| <= 126, kAbsDev with |med| <= 60 and t in [-1, 60].
void countGreater(const std::uint8_t* row, int width, CountMode mode, int med, const int t[4],
                  std::int64_t out[4]) {
  for (int i = 0; i < 4; ++i) out[i] = 0;
  const int n = mode == CountMode::kValue ? width : width - 1;
  int x = 0;
#if defined(__AVX2__)
  const __m256i bias = _mm256_set1_epi8(static_cast<char>(0x80));
  const __m256i zero = _mm256_setzero_si256();
  const __m256i m127 = _mm256_set1_epi8(-127);
  const __m256i med8 = _mm256_set1_epi8(static_cast<char>(med));
  __m256i tv[4];
  for (int i = 0; i < 4; ++i) {
    // kValue compares row ^ 0x80 (signed) against t ^ 0x80; t = -1 is handled after the loop.
    const int ti = mode == CountMode::kValue ? std::max(t[i], 0) - 128 : t[i];
    tv[i] = _mm256_set1_epi8(static_cast<char>(ti));
  }
  // Need 32 items and, for the differences, row[x + 32].
  const int simd_end = mode == CountMode::kValue ? n : width - 1;
  while (x + 32 <= simd_end) {
    __m256i acc[4] = {zero, zero, zero, zero};
    // Byte counters: at most 255 steps before they are added up.
    for (int step = 0; step < 255 && x + 32 <= simd_end; ++step, x += 32) {
      const __m256i a = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + x));
      __m256i v;
      if (mode == CountMode::kValue) {
        v = _mm256_xor_si256(a, bias);
      } else {
        const __m256i b = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + x + 1));
        v = _mm256_subs_epi8(_mm256_xor_si256(b, bias), _mm256_xor_si256(a, bias));
        if (mode == CountMode::kAbsDev)
          v = _mm256_abs_epi8(_mm256_max_epi8(_mm256_subs_epi8(v, med8), m127));
      }
      for (int i = 0; i < 4; ++i) acc[i] = _mm256_sub_epi8(acc[i], _mm256_cmpgt_epi8(v, tv[i]));
    }
    for (int i = 0; i < 4; ++i) {
      const __m256i s = _mm256_sad_epu8(acc[i], zero);
      out[i] += _mm256_extract_epi64(s, 0) + _mm256_extract_epi64(s, 1) +
                _mm256_extract_epi64(s, 2) + _mm256_extract_epi64(s, 3);
    }
  }
  if (mode == CountMode::kValue)
    for (int i = 0; i < 4; ++i)
      if (t[i] < 0) out[i] = x;  // every value so far is > -1
#endif
  for (; x < n; ++x) {
    int v = row[x];
    if (mode != CountMode::kValue) v = row[x + 1] - row[x];
    if (mode == CountMode::kAbsDev) v = std::abs(v - med);
    for (int i = 0; i < 4; ++i) out[i] += v > t[i] ? 1 : 0;
  }
}

// The value at sorted position m of the mode's items, or nothing when it is outside the range
// countGreater represents exactly. `guess` is moved to the answer.
bool selectRank(const std::uint8_t* row, int width, CountMode mode, int med, std::int64_t m,
                int& guess) {
  const std::int64_t n = mode == CountMode::kValue ? width : width - 1;
  const int lo = mode == CountMode::kDiff ? -126 : -1;  // lowest threshold allowed
  const int hi = mode == CountMode::kValue ? 255 : (mode == CountMode::kDiff ? 126 : 60);
  if (mode == CountMode::kAbsDev && std::abs(med) > 60) return false;
  int g = std::clamp(guess, lo + 2, hi - 1);
  for (int pass = 0; pass < 8; ++pass) {
    const int t[4] = {g - 2, g - 1, g, g + 1};
    std::int64_t gt[4];
    countGreater(row, width, mode, med, t, gt);
    // #(x <= t) = n - #(x > t); the answer is the smallest t with #(x <= t) > m.
    if (n - gt[0] > m) {
      if (t[0] == lo) return false;  // answer <= lo: not represented (kDiff only)
      g = std::max(lo + 2, g - 3);
      continue;
    }
    if (n - gt[3] <= m) {
      if (t[3] == hi) return false;
      g = std::min(hi - 1, g + 3);
      continue;
    }
    for (int i = 1; i < 4; ++i) {
      if (n - gt[i] > m) {
        guess = t[i];
        return true;
      }
    }
  }
  return false;
}

// Per image: buffers reused across rows and the previous row's medians as guesses.
struct WindowScratch {
  std::vector<double> resp;
  std::vector<std::uint8_t> done;       // per block
  std::vector<double> window;           // reflected row samples of some blocks, in double
  std::vector<float> window_f;          // the same in float (DogArithmetic::kFloat)
  std::vector<std::uint8_t> group_max;  // the prescan's group maxima (Prescan::groups)
  int guess_background = 0, guess_diff = 0, guess_mad = 1;
  // The blocks of `done` the last row set (only those are cleared for the next row).
  int done_lo = 0, done_hi = std::numeric_limits<int>::max() - 1;
};

// One pass over the row: its extremes and, for the three medians, #(x > t) at the two
// thresholds that confirm each guess g (#(x <= g - 1) <= m < #(x <= g)).
struct Prescan {
  int max = 0, min = 255;
  std::int64_t value_gt[2] = {0, 0};   // row values > gb - 1, > gb
  std::int64_t diff_gt[2] = {0, 0};    // differences > gd - 1, > gd
  std::int64_t absdev_gt[2] = {0, 0};  // |difference - gd| > gm - 1, > gm
  // Lane-wise maxima of the row's whole kGroup-byte groups (group g: bytes [g kGroup, (g + 1)
  // kGroup), g < groups), kept by the same pass so that finding the brightest pixel and the
  // maximum outside the stripe's window read 32 bytes per group instead of the row again.
  int groups = 0;
};
constexpr int kGroup = 128;

// gb in [0, 255], gd in [-60, 60], gm in [0, 60] (exact in the 8-bit lanes; see countGreater).
// Two loops (values; differences) so each keeps its counters and thresholds in registers; the
// last partial vector is done on the final 32 (33) bytes with the lanes already counted masked.
#if defined(__AVX2__)
// Horizontal maximum / minimum of 32 unsigned bytes.
int hmaxU8(__m256i v) {
  __m128i m = _mm_max_epu8(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
  m = _mm_max_epu8(m, _mm_srli_si128(m, 8));
  m = _mm_max_epu8(m, _mm_srli_si128(m, 4));
  m = _mm_max_epu8(m, _mm_srli_si128(m, 2));
  m = _mm_max_epu8(m, _mm_srli_si128(m, 1));
  return _mm_cvtsi128_si32(m) & 0xff;
}
int hminU8(__m256i v) {
  __m128i m = _mm_min_epu8(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
  m = _mm_min_epu8(m, _mm_srli_si128(m, 8));
  m = _mm_min_epu8(m, _mm_srli_si128(m, 4));
  m = _mm_min_epu8(m, _mm_srli_si128(m, 2));
  m = _mm_min_epu8(m, _mm_srli_si128(m, 1));
  return _mm_cvtsi128_si32(m) & 0xff;
}
#endif

// with_noise = false (the image's noise is given): the differences are not counted.
// group_max: room for width / kGroup groups of 32 lane maxima.
Prescan prescan(const std::uint8_t* row, int width, int gb, int gd, int gm, bool with_noise,
                std::uint8_t* group_max) {
  Prescan s;
  int x = 0, xd = 0;  // next value / difference not counted
#if defined(__AVX2__)
  const __m256i bias = _mm256_set1_epi8(static_cast<char>(0x80));
  const __m256i zero = _mm256_setzero_si256();
  const __m256i lane = _mm256_setr_epi8(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16,
                                        17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31);
  const auto sum = [&](__m256i c) {
    const __m256i t = _mm256_sad_epu8(c, zero);
    return _mm256_extract_epi64(t, 0) + _mm256_extract_epi64(t, 1) + _mm256_extract_epi64(t, 2) +
           _mm256_extract_epi64(t, 3);
  };
  if (width >= 33) {
    // Values: extremes and the background's two counts.
    const __m256i tb0 = _mm256_set1_epi8(static_cast<char>(std::max(gb - 1, 0) - 128));
    const __m256i tb1 = _mm256_set1_epi8(static_cast<char>(gb - 128));
    __m256i vmax = zero, vmin = _mm256_set1_epi8(-1);
    std::int64_t items = 0;
    const auto values = [&](__m256i a, __m256i valid, __m256i& c0, __m256i& c1) {
      vmax = _mm256_max_epu8(vmax, a);
      vmin = _mm256_min_epu8(vmin, a);
      const __m256i sa = _mm256_xor_si256(a, bias);
      c0 = _mm256_sub_epi8(c0, _mm256_and_si256(valid, _mm256_cmpgt_epi8(sa, tb0)));
      c1 = _mm256_sub_epi8(c1, _mm256_and_si256(valid, _mm256_cmpgt_epi8(sa, tb1)));
    };
    const __m256i all = _mm256_set1_epi8(-1);
    {
      // Byte counters: flushed before 255 steps. Whole groups first (their maxima stored),
      // then the remaining whole vectors.
      __m256i c0 = zero, c1 = zero;
      int steps = 0;
      const auto flush = [&] {
        s.value_gt[0] += sum(c0);
        s.value_gt[1] += sum(c1);
        c0 = c1 = zero;
        steps = 0;
      };
      for (; x + kGroup <= width; x += kGroup, items += kGroup) {
        if (steps > 255 - kGroup / 32) flush();
        const __m256i g_max = vmax;
        vmax = zero;
        for (int v = 0; v < kGroup; v += 32)
          values(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + x + v)), all, c0, c1);
        steps += kGroup / 32;
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(group_max + s.groups * 32), vmax);
        ++s.groups;
        vmax = _mm256_max_epu8(vmax, g_max);
      }
      for (; x + 32 <= width; x += 32, items += 32) {
        if (steps == 255) flush();
        values(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + x)), all, c0, c1);
        ++steps;
      }
      flush();
    }
    if (x < width) {
      const int x0 = width - 32;
      const __m256i valid =
          _mm256_cmpgt_epi8(lane, _mm256_set1_epi8(static_cast<char>(x - x0 - 1)));
      __m256i c0 = zero, c1 = zero;
      values(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + x0)), valid, c0, c1);
      s.value_gt[0] += sum(c0);
      s.value_gt[1] += sum(c1);
      items += width - x;
      x = width;
    }
    if (gb == 0) s.value_gt[0] = items;  // every value is > -1
    s.max = hmaxU8(vmax);
    s.min = hminU8(vmin);
    // Differences row[i + 1] - row[i], i < width - 1: the noise's two medians.
    if (!with_noise) xd = width - 1;
    const __m256i m127 = _mm256_set1_epi8(-127);
    const __m256i med8 = _mm256_set1_epi8(static_cast<char>(gd));
    const __m256i td0 = _mm256_set1_epi8(static_cast<char>(gd - 1));
    const __m256i td1 = _mm256_set1_epi8(static_cast<char>(gd));
    const __m256i tm0 = _mm256_set1_epi8(static_cast<char>(gm - 1));
    const __m256i tm1 = _mm256_set1_epi8(static_cast<char>(gm));
    const auto diffs = [&](int at, __m256i valid, __m256i* c) {
      const __m256i a = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + at));
      const __m256i b = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + at + 1));
      const __m256i d = _mm256_subs_epi8(_mm256_xor_si256(b, bias), _mm256_xor_si256(a, bias));
      const __m256i e = _mm256_abs_epi8(_mm256_max_epi8(_mm256_subs_epi8(d, med8), m127));
      c[0] = _mm256_sub_epi8(c[0], _mm256_and_si256(valid, _mm256_cmpgt_epi8(d, td0)));
      c[1] = _mm256_sub_epi8(c[1], _mm256_and_si256(valid, _mm256_cmpgt_epi8(d, td1)));
      c[2] = _mm256_sub_epi8(c[2], _mm256_and_si256(valid, _mm256_cmpgt_epi8(e, tm0)));
      c[3] = _mm256_sub_epi8(c[3], _mm256_and_si256(valid, _mm256_cmpgt_epi8(e, tm1)));
    };
    const int nd = width - 1;
    while (with_noise && xd + 32 <= nd) {
      __m256i c[4] = {zero, zero, zero, zero};
      for (int step = 0; step < 255 && xd + 32 <= nd; ++step, xd += 32) diffs(xd, all, c);
      s.diff_gt[0] += sum(c[0]);
      s.diff_gt[1] += sum(c[1]);
      s.absdev_gt[0] += sum(c[2]);
      s.absdev_gt[1] += sum(c[3]);
    }
    if (with_noise && xd < nd) {
      const int x0 = nd - 32;
      const __m256i valid =
          _mm256_cmpgt_epi8(lane, _mm256_set1_epi8(static_cast<char>(xd - x0 - 1)));
      __m256i c[4] = {zero, zero, zero, zero};
      diffs(x0, valid, c);
      s.diff_gt[0] += sum(c[0]);
      s.diff_gt[1] += sum(c[1]);
      s.absdev_gt[0] += sum(c[2]);
      s.absdev_gt[1] += sum(c[3]);
      xd = nd;
    }
  }
#endif
  for (; x < width; ++x) {
    const int v = row[x];
    s.max = std::max(s.max, v);
    s.min = std::min(s.min, v);
    s.value_gt[0] += v > gb - 1 ? 1 : 0;
    s.value_gt[1] += v > gb ? 1 : 0;
  }
  for (; with_noise && xd + 1 < width; ++xd) {
    const int d = row[xd + 1] - row[xd];
    s.diff_gt[0] += d > gd - 1 ? 1 : 0;
    s.diff_gt[1] += d > gd ? 1 : 0;
    s.absdev_gt[0] += std::abs(d - gd) > gm - 1 ? 1 : 0;
    s.absdev_gt[1] += std::abs(d - gd) > gm ? 1 : 0;
  }
  return s;
}

// Is g the value at sorted position m of n items, given #(x > g - 1) and #(x > g)?
bool confirms(std::int64_t n, std::int64_t m, const std::int64_t gt[2]) {
  return n - gt[0] <= m && n - gt[1] > m;
}

// First i with v[i] == t (n if none). Vector compares: v was just written by 256-bit stores,
// which scalar loads of single lanes would wait on.
int firstEqualD(const double* v, int n, double t) {
  int i = 0;
#if defined(__AVX2__)
  const __m256d tv = _mm256_set1_pd(t);
  for (; i + 4 <= n; i += 4) {
    const int mask = _mm256_movemask_pd(_mm256_cmp_pd(_mm256_loadu_pd(v + i), tv, _CMP_EQ_OQ));
    if (mask != 0) return i + __builtin_ctz(static_cast<unsigned>(mask));
  }
#endif
  for (; i < n; ++i)
    if (v[i] == t) return i;
  return n;
}

// Largest of v[0, n) (-inf for n = 0); the responses are finite.
double rangeMaxD(const double* v, int n) {
  double m = -std::numeric_limits<double>::infinity();
  int i = 0;
#if defined(__AVX2__)
  if (n >= 8) {
    __m256d a = _mm256_loadu_pd(v), b = _mm256_loadu_pd(v + 4);
    for (i = 8; i + 8 <= n; i += 8) {
      a = _mm256_max_pd(a, _mm256_loadu_pd(v + i));
      b = _mm256_max_pd(b, _mm256_loadu_pd(v + i + 4));
    }
    alignas(32) double l[4];
    _mm256_store_pd(l, _mm256_max_pd(a, b));
    m = std::max(std::max(l[0], l[1]), std::max(l[2], l[3]));
  }
#endif
  for (; i < n; ++i) m = std::max(m, v[i]);
  return m;
}

// Largest value of row[lo, hi).
int rangeMax(const std::uint8_t* row, int lo, int hi) {
  int x = lo;
  int m = 0;
#if defined(__AVX2__)
  if (hi - lo >= 32) {
    __m256i v = _mm256_setzero_si256();
    for (; x + 32 <= hi; x += 32)
      v = _mm256_max_epu8(v, _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + x)));
    // The last partial vector as the final 32 bytes (overlap is harmless for a maximum).
    if (x < hi)
      v = _mm256_max_epu8(v, _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + hi - 32)));
    return hmaxU8(v);
  }
#endif
  for (; x < hi; ++x) m = std::max<int>(m, row[x]);
  return m;
}

// First x with row[x] == v (width if none).
int firstEqual(const std::uint8_t* row, int width, std::uint8_t v) {
  int x = 0;
#if defined(__AVX2__)
  const __m256i t = _mm256_set1_epi8(static_cast<char>(v));
  for (; x + 32 <= width; x += 32) {
    const __m256i a = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + x));
    const auto mask = static_cast<unsigned>(_mm256_movemask_epi8(_mm256_cmpeq_epi8(a, t)));
    if (mask != 0) return x + __builtin_ctz(mask);
  }
#endif
  for (; x < width; ++x)
    if (row[x] == v) return x;
  return width;
}

// rangeMax and firstEqual from the prescan's group maxima (the same answers).
int rangeMaxGrouped(const std::uint8_t* row, int lo, int hi, const std::uint8_t* group_max,
                    int groups) {
#if defined(__AVX2__)
  const int g0 = (lo + kGroup - 1) / kGroup, g1 = std::min(groups, hi / kGroup);
  if (g1 - g0 >= 2) {
    __m256i v = _mm256_setzero_si256();
    for (int g = g0; g < g1; ++g)
      v = _mm256_max_epu8(v,
                          _mm256_loadu_si256(reinterpret_cast<const __m256i*>(group_max + g * 32)));
    int m = hmaxU8(v);
    if (lo < g0 * kGroup) m = std::max(m, rangeMax(row, lo, g0 * kGroup));
    if (g1 * kGroup < hi) m = std::max(m, rangeMax(row, g1 * kGroup, hi));
    return m;
  }
#else
  (void)group_max;
  (void)groups;
#endif
  return rangeMax(row, lo, hi);
}

#if defined(__AVX2__)
// rangeMaxGrouped's maximum of row[lo, hi) as 32 lane maxima (zero lanes where there is
// nothing; width >= 32): whole groups from their stored maxima, the ends by (masked) loads.
__m256i rangeMaxLanes(const std::uint8_t* row, int width, int lo, int hi,
                      const std::uint8_t* group_max, int groups) {
  __m256i v = _mm256_setzero_si256();
  const auto bytes = [&](int x0, int x1) {
    int x = x0;
    for (; x + 32 <= x1; x += 32)
      v = _mm256_max_epu8(v, _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + x)));
    if (x < x1) {
      // The last partial vector: the 32 bytes from s, lanes outside [x, x1) zeroed.
      const int s = std::min(x, width - 32);
      const __m256i lane =
          _mm256_setr_epi8(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20,
                           21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31);
      const __m256i keep =
          _mm256_and_si256(_mm256_cmpgt_epi8(lane, _mm256_set1_epi8(static_cast<char>(x - s - 1))),
                           _mm256_cmpgt_epi8(_mm256_set1_epi8(static_cast<char>(x1 - s)), lane));
      v = _mm256_max_epu8(
          v, _mm256_and_si256(keep, _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + s))));
    }
  };
  if (lo >= hi) return v;
  const int g0 = (lo + kGroup - 1) / kGroup, g1 = std::min(groups, hi / kGroup);
  if (g1 > g0) {
    for (int g = g0; g < g1; ++g)
      v = _mm256_max_epu8(v,
                          _mm256_loadu_si256(reinterpret_cast<const __m256i*>(group_max + g * 32)));
    bytes(lo, g0 * kGroup);
    bytes(g1 * kGroup, hi);
  } else {
    bytes(lo, hi);
  }
  return v;
}
#endif

int firstEqualGrouped(const std::uint8_t* row, int width, std::uint8_t v,
                      const std::uint8_t* group_max, int groups) {
#if defined(__AVX2__)
  const __m256i t = _mm256_set1_epi8(static_cast<char>(v));
  for (int g = 0; g < groups; ++g) {
    const __m256i a = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(group_max + g * 32));
    if (_mm256_movemask_epi8(_mm256_cmpeq_epi8(a, t)) != 0)
      return g * kGroup + firstEqual(row + g * kGroup, kGroup, v);
  }
  const int done = groups * kGroup;
  return done + firstEqual(row + done, width - done, v);
#else
  (void)group_max;
  (void)groups;
  return firstEqual(row, width, v);
#endif
}

class WindowedSource {
 public:
  // fixed_sigma_n >= 0: the image's noise (LineExtractionOptions::Noise::kPerImage).
  WindowedSource(const std::uint8_t* row, int width, const RowKernel& kernel,
                 double stripe_width_px, WindowScratch& s, double fixed_sigma_n = -1)
      : row_(row), width_(width), k_(kernel), s_(s), fixed_sigma_n_(fixed_sigma_n) {
    nb_ = (width + kBlock - 1) / kBlock;
    s_.resp.resize(static_cast<std::size_t>(nb_ * kBlock));
    if (s_.done.size() != static_cast<std::size_t>(nb_)) {
      s_.done.assign(static_cast<std::size_t>(nb_), 0);
    } else if (s_.done_lo <= s_.done_hi) {
      const int hi = std::min(s_.done_hi, nb_ - 1);
      std::fill(s_.done.begin() + s_.done_lo, s_.done.begin() + hi + 1, std::uint8_t{0});
    }
    s_.done_lo = std::numeric_limits<int>::max();
    s_.done_hi = -1;
    gb_ = std::clamp(s_.guess_background, 0, 255);
    gd_ = std::clamp(s_.guess_diff, -60, 60);
    gm_ = std::clamp(s_.guess_mad, 0, 60);
    s_.group_max.resize(static_cast<std::size_t>(width / kGroup + 1) * 32);
    pre_ = prescan(row, width, gb_, gd_, gm_, fixed_sigma_n < 0, s_.group_max.data());
    // The stripe's neighbourhood around the brightest pixel: the positive taps' reach plus
    // one stripe width each side, so the positive taps of the responses outside it see the
    // stripe's tails at most (at a stripe width from its centre a Gaussian profile of that FWHM
    // is down to 6 %; the rest bound below covers them, and anything it cannot exclude is
    // computed).
    margin_ = k_.pos_reach + static_cast<int>(std::ceil(stripe_width_px));
  }
  double at(int x) const { return row_[x]; }
  // Can a sample of the row be >= level? The prescan's maximum says.
  bool mayReach(double level) const { return pre_.max >= level; }
  double sigmaN() const {
    if (fixed_sigma_n_ >= 0) return fixed_sigma_n_;
    const std::int64_t n = width_ - 1, m = (width_ - 1) / 2;  // median() of width - 1 diffs
    int med = gd_;
    if (!confirms(n, m, pre_.diff_gt) && !selectRank(row_, width_, CountMode::kDiff, 0, m, med))
      return fallbackSigmaN();
    int mad = gm_;
    if ((med != gd_ || !confirms(n, m, pre_.absdev_gt)) &&
        !selectRank(row_, width_, CountMode::kAbsDev, med, m, mad))
      return fallbackSigmaN();
    s_.guess_diff = med;
    s_.guess_mad = mad;
    return noiseSigma(static_cast<double>(mad));
  }
  void findPeak(double level, int& peak, double& r_peak) {
    best_ = -std::numeric_limits<double>::infinity();
    // Around the brightest pixel (the first one) first, then every block of the window that
    // could hold a larger response or one above the contrast level.
    const int p = firstEqualGrouped(row_, width_, static_cast<std::uint8_t>(pre_.max),
                                    s_.group_max.data(), pre_.groups);
    w_lo_ = std::max(0, p - margin_) / kBlock;
    w_hi_ = std::min(width_ - 1, p + margin_) / kBlock;
    // The whole window at once: the stripe's blocks all pass their bounds, and one wide pass
    // costs less than bounding the rest one by one.
    computeBlocks(w_lo_, w_hi_);
    // Every response outside the window: its positive taps see only columns outside
    // [a + pos_reach, z - pos_reach).
    const int a = w_lo_ * kBlock, z = std::min(width_, (w_hi_ + 1) * kBlock);
    int rest_max = 0;
    const std::uint8_t* gm = s_.group_max.data();
    const int left_hi = a > 0 ? std::min(width_, a + k_.pos_reach) : 0;
    const int right_lo = z < width_ ? std::max(0, z - k_.pos_reach) : width_;
#if defined(__AVX2__)
    if (width_ >= 32) {
      // Both sides' lane maxima first, one horizontal maximum at the end (the same value).
      rest_max =
          hmaxU8(_mm256_max_epu8(rangeMaxLanes(row_, width_, 0, left_hi, gm, pre_.groups),
                                 rangeMaxLanes(row_, width_, right_lo, width_, gm, pre_.groups)));
    } else
#endif
    {
      if (left_hi > 0) rest_max = rangeMaxGrouped(row_, 0, left_hi, gm, pre_.groups);
      if (right_lo < width_)
        rest_max = std::max(rest_max, rangeMaxGrouped(row_, right_lo, width_, gm, pre_.groups));
    }
    rest_bound_ = a == 0 && z == width_
                      ? -std::numeric_limits<double>::infinity()
                      : marginBound(k_.pos_sum * rest_max - k_.neg_sum * pre_.min);
    if (!(rest_bound_ >= std::max(best_, level))) {
      // The usual case: the window's first maximum (everything else is below it).
      r_peak = best_;
      peak = firstEqualD(s_.resp.data() + a, z - a, r_peak) + a;
      return;
    }
    // Something else is bright: every block that could matter, by its own bound.
    for (int b = 0; b < nb_; ++b)
      if (!done(b) && bound(b) >= std::max(best_, level)) computeBlock(b);
    // First strongest among the computed blocks (the skipped ones are all below it).
    peak = -1;
    r_peak = -std::numeric_limits<double>::infinity();
    for (int b = first_; b <= last_; ++b) {
      if (!done(b)) continue;
      for (int x = b * kBlock; x < std::min(width_, (b + 1) * kBlock); ++x)
        if (s_.resp[static_cast<std::size_t>(x)] > r_peak) {
          r_peak = s_.resp[static_cast<std::size_t>(x)];
          peak = x;
        }
    }
  }
  double background() const {
    int v = gb_;
    if (!confirms(width_, width_ / 2, pre_.value_gt) &&
        !selectRank(row_, width_, CountMode::kValue, 0, width_ / 2, v)) {
      std::vector<double> all(row_, row_ + width_);
      return median(std::move(all));
    }
    s_.guess_background = v;
    return v;
  }
  double secondPeak(int peak, double level) {
    const bool everywhere = rest_bound_ >= level;
    for (int b = everywhere ? 0 : w_lo_; b <= (everywhere ? nb_ - 1 : w_hi_); ++b)
      if (!done(b) && bound(b) >= level) computeBlock(b);
    double second = 0;
    const int support_lo = peak - k_.half, support_end = peak + k_.half + 1;
    for (int b = first_; b <= last_; ++b) {
      const int lo = std::max(1, b * kBlock), hi = std::min(width_ - 1, (b + 1) * kBlock);
      if (lo >= support_lo && hi <= support_end) {
        // This block and those up to the one holding support_end lie inside the kernel
        // support around the peak: nothing to look at (the loop below would skip them).
        b = std::max(b, support_end / kBlock - 1);
        continue;
      }
      if (!done(b)) continue;
      for (int x = lo; x < hi; ++x) {
        if (std::abs(x - peak) <= k_.half) {
          x = peak + k_.half;  // past the kernel support around the peak
          continue;
        }
        const double r = s_.resp[static_cast<std::size_t>(x)];
        if (r > second && r >= response(x - 1) && r >= response(x + 1)) second = r;
      }
    }
    return second;
  }
  double response(int x) {
    const int b = x / kBlock;
    if (!done(b)) computeBlock(b);
    return s_.resp[static_cast<std::size_t>(x)];
  }

 private:
  bool done(int b) const { return s_.done[static_cast<std::size_t>(b)] != 0; }
  // Margins cover the rounding of the computed sums: a few ulps of terms <= 255 in double; in
  // float (31 taps, |taps| summing to < 2) at most about 31 * 2^-24 * 510 < 1e-3 DN.
  double marginBound(double bound) const {
    return bound + (k_.use_float ? 1e-5 : 1e-9) * (std::abs(bound) + 255.0);
  }
  // Upper bound of the responses of block b: the positive taps against the brightest pixel
  // they reach, the negative ones against the row's darkest (reflected border columns are
  // within the range).
  double bound(int b) const {
    const int lo = std::max(0, b * kBlock - k_.pos_reach);
    const int hi = std::min(width_, (b + 1) * kBlock + k_.pos_reach);
    int mx = 0;
    for (int x = lo; x < hi; ++x) mx = std::max<int>(mx, row_[x]);
    return marginBound(k_.pos_sum * mx - k_.neg_sum * pre_.min);
  }
  double fallbackSigmaN() const {
    std::vector<double> row(row_, row_ + width_);
    return FullRowSource(row.data(), width_, k_).sigmaN();
  }
  // The responses of blocks b0..b1, by the reference's arithmetic (dogRange) so they are the
  // same numbers; lanes past the row end are computed on zeros and dropped. Blocks already
  // done are computed again (the same values).
  void computeBlocks(int b0, int b1) {
    const int lo = b0 * kBlock;
    const int nb = b1 - b0 + 1;
    double* resp = s_.resp.data() + lo;  // sized to whole blocks
    responses(row_, width_, lo, nb, k_, s_.window, s_.window_f, resp);
    const int n = std::min(width_ - lo, nb * kBlock);
    best_ = std::max(best_, rangeMaxD(resp, n));
    for (int b = b0; b <= b1; ++b) s_.done[static_cast<std::size_t>(b)] = 1;
    first_ = std::min(first_, b0);
    last_ = std::max(last_, b1);
    s_.done_lo = first_;
    s_.done_hi = last_;
  }
  void computeBlock(int b) { computeBlocks(b, b); }

  const std::uint8_t* row_;
  int width_;
  const RowKernel& k_;
  WindowScratch& s_;
  double fixed_sigma_n_;
  int nb_ = 0;
  int gb_ = 0, gd_ = 0, gm_ = 0;
  Prescan pre_;
  int margin_ = 0;
  int w_lo_ = 0, w_hi_ = -1;  // the window's blocks
  double best_ = 0;
  double rest_bound_ = std::numeric_limits<double>::infinity();
  int first_ = std::numeric_limits<int>::max(), last_ = -1;
};

// kDogRawPeak's raw peak (see LineMethod): weighted least squares of l = ln(I - background) =
// a + b t + c t^2 + d t^3 over the five raw samples t = -2..2 around the brightest, weights
// (I - background)^2 (the inverse variance of l under additive noise); the peak is the root of
// b + 2 c t + 3 d t^2 next to -b / (2c), by Newton. Why the cubic: a parabola through the
// logarithms (kDogGaussian) is exact for a Gaussian profile, but a curved surface skews the
// profile, and on five samples the skew (the t^3 term) would move a parabola's vertex towards
// the heavier tail (rendered sphere: 0.035-0.06 mm depth bias with the quadratic, 0.005-0.03
// with the cubic). NaN when a sample is saturated or not above the background, the fit is not a
// maximum, or the peak is more than 1.5 px from the window's centre.
template <typename Source>
double rawPeakFit(const Source& src, int raw_peak, int width, double background,
                  double saturation_level) {
  constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
  if (raw_peak < 2 || raw_peak > width - 3) return kNaN;
  double m[7] = {0, 0, 0, 0, 0, 0, 0};  // sum w t^k
  double r[4] = {0, 0, 0, 0};           // sum w l t^k
  for (int t = -2; t <= 2; ++t) {
    const double v = src.at(raw_peak + t);
    const double i = v - background;
    if (!(i > 0) || v >= saturation_level) return kNaN;
    const double l = std::log(i);
    double wt = i * i;
    for (int k = 0; k < 7; ++k, wt *= t) {
      m[k] += wt;
      if (k < 4) r[k] += wt * l;
    }
  }
  Eigen::Matrix4d A;
  for (int j = 0; j < 4; ++j)
    for (int k = 0; k < 4; ++k) A(j, k) = m[j + k];
  const Eigen::LDLT<Eigen::Matrix4d> ldlt(A);
  if (ldlt.info() != Eigen::Success) return kNaN;
  const Eigen::Vector4d coef = ldlt.solve(Eigen::Vector4d(r[0], r[1], r[2], r[3]));
  const double b = coef(1), c = coef(2), d = coef(3);
  if (!(c < 0)) return kNaN;
  double t0 = -b / (2 * c);
  for (int it = 0; it < 6; ++it) {
    const double slope = 2 * c + 6 * d * t0;
    if (!(slope < 0)) return kNaN;  // not a maximum there
    const double step = (b + 2 * c * t0 + 3 * d * t0 * t0) / slope;
    t0 -= step;
    if (std::abs(step) < 1e-9) break;
  }
  if (!(std::abs(t0) <= 1.5)) return kNaN;
  return raw_peak + t0;
}
// The fit re-centred once on the sample nearest its peak when that is not the brightest (a
// skewed peak between two samples): the five samples then straddle the peak, where the cubic
// model holds best.
template <typename Source>
double rawPeakColumn(const Source& src, int raw_peak, int width, double background,
                     double saturation_level) {
  double x = rawPeakFit(src, raw_peak, width, background, saturation_level);
  const int nearest = std::isfinite(x) ? static_cast<int>(std::lround(x)) : raw_peak;
  if (nearest != raw_peak) x = rawPeakFit(src, nearest, width, background, saturation_level);
  return std::abs(x - raw_peak) <= 1.0 ? x : std::numeric_limits<double>::quiet_NaN();
}

// kDogRawPeak's correction along the stripe (see LineMethod): each point's col_px moves by a
// robust straight-line fit, evaluated at its row, of raw_offset_px against the row over itself
// and its contiguous neighbours (consecutive rows, centres at most 2 px apart: the same
// stripe) within half_rows rows: offsets beyond 3 robust sigmas (1.4826 MAD) of the window's
// median are dropped first (the five-sample fits' rare gross errors). Why a line, not the
// median: the offset drifts along the stripe (it grows with the polar angle on a ball) and the
// windows are one-sided at a stripe's ends, where a median lags behind; a line fitted over a
// window centred on the row costs no more noise there. Needs at least 5 offsets; the windows
// are taken on the uncorrected centres.
void applyRawPeakCorrection(std::vector<LinePoint>& points, int half_rows) {
  thread_local std::vector<double> shift, sigma, win;
  const std::size_t n = points.size();
  shift.assign(n, 0.0);
  sigma.assign(n, 0.0);
  const auto linked = [&](std::size_t a, std::size_t b) {  // b = a + 1
    return points[b].row == points[a].row + 1 &&
           std::abs(points[b].col_px - points[a].col_px) <= 2.0;
  };
  const auto hk = static_cast<std::size_t>(half_rows);
  for (std::size_t i = 0; i < n; ++i) {
    std::size_t lo = i, hi = i;
    while (lo > 0 && i - lo < hk && linked(lo - 1, lo)) --lo;
    while (hi + 1 < n && hi - i < hk && linked(hi, hi + 1)) ++hi;
    win.clear();
    for (std::size_t j = lo; j <= hi; ++j)
      if (std::isfinite(points[j].raw_offset_px)) win.push_back(points[j].raw_offset_px);
    if (win.size() < 5) continue;
    const auto mid = win.begin() + static_cast<std::ptrdiff_t>(win.size() / 2);
    std::nth_element(win.begin(), mid, win.end());
    const double med = *mid;
    for (double& v : win) v = std::abs(v - med);
    std::nth_element(win.begin(), mid, win.end());
    const double robust_sigma = 1.4826 * *mid;
    const double limit = 3 * robust_sigma;
    // Least-squares line d = a + b k (k = row - this row) over the kept offsets; a is the
    // correction, its standard error robust_sigma sqrt(S_kk / det).
    double s0 = 0, s1 = 0, s2 = 0, y0 = 0, y1 = 0;
    for (std::size_t j = lo; j <= hi; ++j) {
      const double d = points[j].raw_offset_px;
      if (!std::isfinite(d) || std::abs(d - med) > limit) continue;
      const double k = points[j].row - points[i].row;
      s0 += 1;
      s1 += k;
      s2 += k * k;
      y0 += d;
      y1 += k * d;
    }
    const double det = s0 * s2 - s1 * s1;
    if (s0 < 5 || !(det > 0)) continue;
    shift[i] = (s2 * y0 - s1 * y1) / det;
    sigma[i] = robust_sigma * std::sqrt(s2 / det);
  }
  for (std::size_t i = 0; i < n; ++i) {
    points[i].col_px += shift[i];
    points[i].sigma_px = std::hypot(points[i].sigma_px, sigma[i]);
  }
}

// The method, for either source: the checks in RejectReason's order.
template <typename Source>
RowResult extractRowWith(Source& src, int width, int row_index, double saturation_level,
                         const RowKernel& kernel, const LineExtractionOptions& opt) {
  RowResult out;
  const int half = kernel.half;
  // Row noise: MAD of first differences (robust to the few stripe pixels), / sqrt(2) for the
  // difference, floored at the quantisation noise.
  const double sigma_n = src.sigmaN();
  const double sigma_r = sigma_n * kernel.norm;

  // Strongest peak (000, Sect. 2.2.1: "the peak with the biggest gray value").
  int peak = 0;
  double r_peak = 0;
  // Below this the contrast rule rejects the row whatever the peak (a margin for the division).
  src.findPeak(opt.min_snr * sigma_r * (1 - 1e-9), peak, r_peak);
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
  p.background_dn = src.background();
  int raw_peak = peak;
  for (int x = std::max(0, peak - 2); x <= std::min(width - 1, peak + 2); ++x)
    if (src.at(x) > src.at(raw_peak)) raw_peak = x;
  p.peak_dn = src.at(raw_peak);
  const double contrast = p.peak_dn - p.background_dn;
  if (contrast < opt.min_peak_above_background) {
    out.reason = RejectReason::kLowIntensity;
    return out;
  }
  // Saturation within the kernel support around the peak (a flare is a wide saturated area; a
  // bright stripe with a short saturated top -- 000's trapezoid -- is still fine).
  int saturated = 0;
  if (src.mayReach(saturation_level))
    for (int x = std::max(0, peak - half); x <= std::min(width - 1, peak + half); ++x)
      if (src.at(x) >= saturation_level) ++saturated;
  if (saturated > opt.max_saturated_px) {
    out.reason = RejectReason::kSaturated;
    return out;
  }
  // FWHM of the raw profile above background, linear interpolation at the half level.
  const double half_level = p.background_dn + 0.5 * contrast;
  double left_cross = -1, right_cross = -1;
  for (int x = raw_peak; x > 0; --x) {
    if (src.at(x - 1) < half_level) {
      left_cross = (x - 1) + (half_level - src.at(x - 1)) / (src.at(x) - src.at(x - 1));
      break;
    }
  }
  for (int x = raw_peak; x + 1 < width; ++x) {
    if (src.at(x + 1) < half_level) {
      right_cross = x + (src.at(x) - half_level) / (src.at(x) - src.at(x + 1));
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
  const double ambiguous_level = opt.ambiguity_ratio * r_peak;
  if (src.secondPeak(peak, ambiguous_level * (1 - 1e-9)) >= ambiguous_level) {
    out.reason = RejectReason::kAmbiguous;
    return out;
  }

  if (opt.method != LineMethod::kGrayCentroid) {
    // Least-squares parabola y = a + b t + c t^2 (t = x - peak) over the window (000, Sect.
    // 2.2.1); the vertex -b / (2c) is the centre.
    const int k = std::min({opt.parabola_half_window_px, peak, width - 1 - peak});
    double s0 = 0, s1 = 0, s2 = 0;  // A^T b, accumulated in scalars (no temporaries)
    for (int t = -k; t <= k; ++t) {
      const double r = src.response(peak + t), td = t;
      s0 += r;
      s1 += td * r;
      s2 += td * td * r;
    }
    const Eigen::Vector3d Atb(s0, s1, s2);
    // By reference for the usual window (a copy per row was a measurable block move).
    Eigen::Matrix3d border_inv;
    if (k != kernel.parabola_k) border_inv = parabolaNormalInverse(k);
    const Eigen::Matrix3d& AtA_inv = k == kernel.parabola_k ? kernel.parabola_inv : border_inv;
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
    if (opt.method == LineMethod::kDogGaussian && raw_peak > 0 && raw_peak < width - 1) {
      // Gaussian peak interpolation on the raw profile (see LineMethod): with l_j = ln(I_j -
      // background), offset = (l_-1 - l_+1) / (2 (l_-1 - 2 l_0 + l_+1)).
      const double im = src.at(raw_peak - 1) - p.background_dn;
      const double i0 = src.at(raw_peak) - p.background_dn;
      const double ip = src.at(raw_peak + 1) - p.background_dn;
      const bool usable = im > 0 && i0 > 0 && ip > 0 && src.at(raw_peak - 1) < saturation_level &&
                          src.at(raw_peak) < saturation_level &&
                          src.at(raw_peak + 1) < saturation_level;
      const double lm = usable ? std::log(im) : 0, l0 = usable ? std::log(i0) : 0,
                   lp = usable ? std::log(ip) : 0;
      const double den = lm - 2.0 * l0 + lp;
      if (usable && den < 0) {
        const double g = 0.5 * (lm - lp) / den;
        if (std::abs(g) <= 1.0) {
          p.col_px = raw_peak + g;
          // First-order propagation of the read noise through the three logarithms.
          const double dm = (0.5 - g) / den, d0 = 2.0 * g / den, dp = (-0.5 - g) / den;
          p.sigma_px =
              sigma_n * std::sqrt(dm * dm / (im * im) + d0 * d0 / (i0 * i0) + dp * dp / (ip * ip));
        }
      }
    }
    if (opt.method == LineMethod::kDogRawPeak)
      p.raw_offset_px =
          rawPeakColumn(src, raw_peak, width, p.background_dn, saturation_level) - p.col_px;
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
        const double w = f * std::max(src.at(x) - p.background_dn, 0.0);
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

}  // namespace

RowResult extractRow(const double* row, int width, int row_index, double saturation_level,
                     const LineExtractionOptions& opt) {
  if (width < 3) return RowResult{};
  const RowKernel kernel = rowKernel(opt, width);
  FullRowSource src(row, width, kernel);
  return extractRowWith(src, width, row_index, saturation_level, kernel, opt);
}

RowResult extractRowWindowed(const std::uint8_t* row, int width, int row_index,
                             double saturation_level, const LineExtractionOptions& opt) {
  if (width < 3) return RowResult{};
  const RowKernel kernel = rowKernel(opt, width);
  WindowScratch scratch;
  WindowedSource src(row, width, kernel, opt.stripe_width_px, scratch);
  return extractRowWith(src, width, row_index, saturation_level, kernel, opt);
}

StatusOr<LineExtractionResult> extractLaserLine(const cv::Mat& image,
                                                const LineExtractionOptions& options) {
  LineExtractionResult out;
  if (Status s = extractLaserLine(image, options, out); !s) return s;
  return out;
}

Status extractLaserLine(const cv::Mat& image, const LineExtractionOptions& options,
                        LineExtractionResult& out) {
  out.points.clear();
  out.rejected.fill(0);
  out.rows_processed = 0;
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
  RowKernel kernel = rowKernel(options, image.cols);
  // 16-bit rows keep the double kernel: their samples use up to 16 of float's 24 bits, so the
  // sums' rounding would no longer be far below the noise of the brightest stripes.
  if (image.type() == CV_16UC1) kernel.use_float = false;
  out.points.reserve(static_cast<std::size_t>(row_end - options.row_begin));
  const auto add = [&out](const RowResult& rr) {
    ++out.rows_processed;
    if (rr.found)
      out.points.push_back(rr.point);
    else
      ++out.rejected[static_cast<std::size_t>(rr.reason)];
  };
  const bool windowed = image.type() == CV_8UC1 && options.windowed;
  // Per thread, reused across images (its guesses only steer the search, never the answer).
  thread_local WindowScratch scratch;
  thread_local std::vector<double> buf, row_sigmas;
  buf.resize(static_cast<std::size_t>(image.cols));
  const auto toDouble = [&](int r) {
    if (image.type() == CV_8UC1) {
      const auto* src = image.ptr<std::uint8_t>(r);
      for (int c = 0; c < image.cols; ++c) buf[static_cast<std::size_t>(c)] = src[c];
    } else {
      const auto* src = image.ptr<std::uint16_t>(r);
      for (int c = 0; c < image.cols; ++c) buf[static_cast<std::size_t>(c)] = src[c];
    }
  };
  // Noise::kPerImage: the median of the sampled rows' own estimates (each exact, so both
  // sources agree on it).
  double sigma_n = -1;
  if (options.noise == LineExtractionOptions::Noise::kPerImage) {
    const int rows = row_end - options.row_begin;
    const int stride = std::max(1, std::min(options.noise_row_stride, rows / 16));
    row_sigmas.clear();
    for (int r = options.row_begin; r < row_end; r += stride) {
      // The sampled rows are a stride apart, which the hardware's stream prefetch does not
      // follow: the row after next is requested now.
      if (windowed && r + 2 * stride < row_end)
        prefetchRow(image.ptr<std::uint8_t>(r + 2 * stride), image.cols);
      if (windowed) {
        row_sigmas.push_back(WindowedSource(image.ptr<std::uint8_t>(r), image.cols, kernel,
                                            options.stripe_width_px, scratch)
                                 .sigmaN());
      } else {
        toDouble(r);
        row_sigmas.push_back(FullRowSource(buf.data(), image.cols, kernel).sigmaN());
      }
    }
    sigma_n = median(row_sigmas);
  }
  if (windowed) {
    for (int r = options.row_begin; r < row_end; ++r) {
      // Two rows ahead, so their bytes arrive while this row's stripe is fitted (the row's
      // pass alone is about as fast as the memory, the work after it is not).
      if (r + 2 < row_end) prefetchRow(image.ptr<std::uint8_t>(r + 2), image.cols);
      WindowedSource src(image.ptr<std::uint8_t>(r), image.cols, kernel, options.stripe_width_px,
                         scratch, sigma_n);
      add(extractRowWith(src, image.cols, r, sat, kernel, options));
    }
  } else {
    for (int r = options.row_begin; r < row_end; ++r) {
      toDouble(r);
      FullRowSource src(buf.data(), image.cols, kernel, sigma_n);
      add(extractRowWith(src, image.cols, r, sat, kernel, options));
    }
  }
  if (options.method == LineMethod::kDogRawPeak)
    applyRawPeakCorrection(out.points, options.raw_peak_half_rows);
  return Status::ok();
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
  if (jacobian != Jacobian::kClosedForm && jacobian != Jacobian::kCentralDifference)
    return Status::invalidArgument("jacobian", "must be kClosedForm or kCentralDifference");
  if (undistortion != Undistortion::kNewtonStep && undistortion != Undistortion::kConfirmed)
    return Status::invalidArgument("undistortion", "must be kNewtonStep or kConfirmed");
  return Status::ok();
}

namespace {

// A pixel's ray (x, y, 1) in its camera frame and its derivative along the pixel row.
struct PixelRay {
  Eigen::Vector3d ray = Eigen::Vector3d::UnitZ();
  Eigen::Vector3d d_ray_dx = Eigen::Vector3d::Zero();
  Eigen::Vector2d d_ray_dy = Eigen::Vector2d::Zero();  // along the column (x, y of the ray)
};

// distortNormalised and its Jacobian (Brown-Conrady, OpenCV's order), in scalars: the
// undistortion runs 2-3 of these per centre, three centres per 3-D point.
struct Distorted {
  double x, y;                // distorted normalised coordinates
  double j00, j01, j10, j11;  // d distorted / d undistorted
};
inline Distorted distortWithJacobian(const Distortion& d, double x, double y) {
  const double r2 = x * x + y * y;
  const double radial = 1 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
  const double dradial = d.k1 + r2 * (2 * d.k2 + 3 * r2 * d.k3);  // d radial / d r2
  Distorted o;
  o.j00 = radial + 2 * x * x * dradial + 2 * d.p1 * y + 6 * d.p2 * x;
  o.j01 = 2 * x * y * dradial + 2 * d.p1 * x + 2 * d.p2 * y;
  o.j10 = o.j01;
  o.j11 = radial + 2 * y * y * dradial + 6 * d.p1 * y + 2 * d.p2 * x;
  o.x = x * radial + 2 * d.p1 * x * y + d.p2 * (r2 + 2 * x * x);
  o.y = y * radial + d.p1 * (r2 + 2 * y * y) + 2 * d.p2 * x * y;
  return o;
}

// CameraModel::backproject (Gauss-Newton on distort(x) = x_d to the same 1e-12 tolerance)
// with an analytic Jacobian, a starting guess (a neighbouring centre's solution converges in
// one or two steps) and the derivative of the ray along the row, d ray / d u = J^-1 (1/fx, 0).
// The Jacobian of the converging evaluation is the one at the solution (no extra evaluation).
//
// small_step (TriangulationOptions::Undistortion::kNewtonStep, the default): a step shorter
// than kSmallStep ends the iteration without the evaluation that would confirm it. Why: with a
// guess that close the iteration is Newton's (the Jacobian is exact), so the error after the
// step is about |J^-1 D^2 f| / 2 |step|^2 <= 5e-14 for |J^-1 D^2 f| <= 10 (Brown-Conrady
// inside the image: about 6 |k1| r + ...), below the 1e-12 the confirmation would check; the
// chained and interpolated guesses of triangulateStripe are that close for nearly every centre,
// so each costs one evaluation instead of two (tested: LineTriangulationNewtonStep.*). The
// Jacobian is then the one at the guess, 1e-7 from the solution (a relative ~1e-8 in d_ray_dx).
constexpr double kSmallStep = 1e-7;  // normalised image coordinates (about 2e-4 px at f = 2000)
PixelRay backprojectRay(const CameraModel& cam, const Eigen::Vector2d& px,
                        const Eigen::Vector2d* guess = nullptr, bool small_step = false) {
  const double xdx = (px.x() - cam.cx_px) / cam.fx_px, xdy = (px.y() - cam.cy_px) / cam.fy_px;
  PixelRay out;
  if (cam.distortion.isZero()) {
    out.ray = Eigen::Vector3d(xdx, xdy, 1.0);
    out.d_ray_dx = Eigen::Vector3d(1.0 / cam.fx_px, 0, 0);
    out.d_ray_dy = Eigen::Vector2d(0, 1.0 / cam.fy_px);
    return out;
  }
  const Distortion& dist = cam.distortion;
  double x = xdx, y = xdy;
  if (guess && guess->allFinite()) {
    x = guess->x();
    y = guess->y();
  }
  Distorted e{};
  bool converged = false;
  for (int attempt = 0; attempt < 2 && !converged; ++attempt) {
    if (attempt == 1) {  // a far guess that did not converge: from x_d, as the camera
      x = xdx;
      y = xdy;
    }
    for (int i = 0; i < 20; ++i) {
      e = distortWithJacobian(dist, x, y);
      const double ex = e.x - xdx, ey = e.y - xdy;
      if (ex * ex + ey * ey < 1e-24) {
        converged = true;
        break;
      }
      const double inv_det = 1.0 / (e.j00 * e.j11 - e.j01 * e.j10);
      const double sx = (e.j11 * ex - e.j01 * ey) * inv_det;
      const double sy = (e.j00 * ey - e.j10 * ex) * inv_det;
      x -= sx;
      y -= sy;
      if (small_step && sx * sx + sy * sy < kSmallStep * kSmallStep) {
        converged = true;
        break;
      }
    }
  }
  if (!converged) e = distortWithJacobian(dist, x, y);
  const double inv_det = 1.0 / (e.j00 * e.j11 - e.j01 * e.j10);
  out.ray = Eigen::Vector3d(x, y, 1.0);
  const double sx = inv_det / cam.fx_px, sy = inv_det / cam.fy_px;
  out.d_ray_dx = Eigen::Vector3d(e.j11 * sx, -e.j10 * sx, 0.0);
  out.d_ray_dy = Eigen::Vector2d(-e.j01 * sy, e.j00 * sy);
  return out;
}

// Midpoint of the shortest segment between the two rays (003, Sect. 3.3: "the best 3D location
// that serves as an intersection of the pixel rays ... in the least-squares sense"), from their
// unit directions d1 (through the origin of L) and d2 (through the right centre o2, in L).
bool midpointUnit(const Eigen::Vector3d& d1, const Eigen::Vector3d& d2, const Eigen::Vector3d& o2,
                  Eigen::Vector3d& p_L) {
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

// d p / d x_l and d p / d x_r of the midpoint p in closed form, for the rays a + x_l da (through
// the origin) and b + x_r db (through o2), at x_l = x_r = 0. The midpoint does not depend on the
// directions' lengths, so the unnormalised rays serve. With f(s, t) = s a - o2 - t b the normal
// equations are M (s, t) = g, M = [a.a, -a.b; a.b, -b.b], g = (a.o2, b.o2), and p = (s a + o2 +
// t b) / 2; differentiating them, (ds, dt) = M^-1 (dg - dM (s, t)), and dp = (ds a + dt b + s da
// + t db) / 2 (only one of da, db nonzero per column). Replaces four more midpoints (central
// differences of +-0.05 px on the linearised rays, equal to O(h^2): a relative 1e-8 here).
bool midpointJacobian(const Eigen::Vector3d& a, const Eigen::Vector3d& da, const Eigen::Vector3d& b,
                      const Eigen::Vector3d& db, const Eigen::Vector3d& o2,
                      Eigen::Matrix<double, 3, 2>& J) {
  const double aa = a.dot(a), ab = a.dot(b), bb = b.dot(b), ao = a.dot(o2), bo = b.dot(o2);
  const double det = ab * ab - aa * bb;  // det M
  if (!(std::abs(det) > 1e-12 * aa * bb)) return false;
  const double inv = 1.0 / det;
  // M^-1 = [-bb, ab; -ab, aa] / det.
  const double s = inv * (-bb * ao + ab * bo), t = inv * (-ab * ao + aa * bo);
  const auto solve = [&](double r0, double r1, double& ds, double& dt) {
    ds = inv * (-bb * r0 + ab * r1);
    dt = inv * (-ab * r0 + aa * r1);
  };
  double ds, dt;
  // Left: dM = [2 a.da, -da.b; da.b, 0], dg = (da.o2, 0).
  const double adl = a.dot(da), bdl = b.dot(da);
  solve(da.dot(o2) - 2 * adl * s + bdl * t, -bdl * s, ds, dt);
  J.col(0) = 0.5 * (ds * a + dt * b + s * da);
  // Right: dM = [0, -a.db; a.db, -2 b.db], dg = (0, db.o2).
  const double adr = a.dot(db), bdr = b.dot(db);
  solve(adr * t, db.dot(o2) - adr * s + 2 * bdr * t, ds, dt);
  J.col(1) = 0.5 * (ds * a + dt * b + t * db);
  return J.allFinite();
}

enum class Outcome { kOk, kDepth, kReprojection };

// One correspondence from its rays (right ray and derivative already rotated into L): the
// midpoint, the depth check, the reprojection check in both raw images (with distortion) and
// the first-order covariance J diag(sl^2, sr^2) J^T, J by central differences of +-kStep px
// along the rows on the rays linearised at the centres (the rays' second derivative over 0.05
// px is far below the 1e-12 of the undistortion).
Outcome triangulateOne(const StereoRig& rig, const Eigen::Isometry3d& T_R_L,
                       const StereoCorrespondence& c, const PixelRay& l, const PixelRay& r_L,
                       const TriangulationOptions& options, StripePoint3& sp) {
  const Eigen::Vector3d o2 = rig.T_L_R.translation();
  // Each direction normalised once for the midpoint and its four differences.
  const Eigen::Vector3d dl = l.ray.normalized(), dr = r_L.ray.normalized();
  Eigen::Vector3d p_L;
  if (!midpointUnit(dl, dr, o2, p_L)) return Outcome::kDepth;
  const Eigen::Vector3d p_R = T_R_L * p_L;
  if (p_L.z() < options.min_depth_m || p_R.z() < options.min_depth_m) return Outcome::kDepth;
  // 003, Sect. 3.3: back-project into both cameras and drop the point if either pixel error
  // exceeds the threshold.
  sp.p_L = p_L;
  sp.reprojection_left_px = (rig.left.project(p_L) - c.left_px).norm();
  sp.reprojection_right_px = (rig.right.project(p_R) - c.right_px).norm();
  if (sp.reprojection_left_px > options.max_reprojection_px ||
      sp.reprojection_right_px > options.max_reprojection_px)
    return Outcome::kReprojection;
  Eigen::Matrix<double, 3, 2> J;
  if (options.jacobian == TriangulationOptions::Jacobian::kCentralDifference) {
    // The previous path (kept as the reference of the closed form): central differences of
    // +-0.05 px along the rows on the linearised rays.
    constexpr double kStep = 0.05;
    Eigen::Vector3d pp, pm;
    if (!midpointUnit((l.ray + kStep * l.d_ray_dx).normalized(), dr, o2, pp) ||
        !midpointUnit((l.ray - kStep * l.d_ray_dx).normalized(), dr, o2, pm))
      return Outcome::kDepth;
    J.col(0) = (pp - pm) / (2 * kStep);
    if (!midpointUnit(dl, (r_L.ray + kStep * r_L.d_ray_dx).normalized(), o2, pp) ||
        !midpointUnit(dl, (r_L.ray - kStep * r_L.d_ray_dx).normalized(), o2, pm))
      return Outcome::kDepth;
    J.col(1) = (pp - pm) / (2 * kStep);
  } else if (!midpointJacobian(l.ray, l.d_ray_dx, r_L.ray, r_L.d_ray_dx, o2, J)) {
    return Outcome::kDepth;
  }
  const double vl = c.left_sigma_px * c.left_sigma_px, vr = c.right_sigma_px * c.right_sigma_px;
  // J diag(vl, vr) J^T, symmetric, in scalars.
  for (int i = 0; i < 3; ++i)
    for (int k = i; k < 3; ++k) {
      const double v = vl * J(i, 0) * J(k, 0) + vr * J(i, 1) * J(k, 1);
      sp.cov_L(i, k) = v;
      sp.cov_L(k, i) = v;
    }
  return Outcome::kOk;
}

#if defined(__AVX2__) && defined(__FMA__)
// triangulateOne for four correspondences at once (lane k: correspondence k), with the
// closed-form Jacobian. Why: per point, the midpoint, the two reprojections and the Jacobian are
// one long chain of divisions and square roots that the core cannot overlap across points
// (bench/run line_speed: about half of the rectify + triangulate stage); four independent points
// fill the 256-bit lanes. The same formulas in the same order as triangulateOne, midpointUnit,
// CameraModel::project and midpointJacobian; only the fused multiply-adds differ from the scalar
// code, in the last bits (LaserStereoBatch.*: the scalar path's outcomes and its points to
// 1e-12 m; LaserStereoFast.*: triangulateCorrespondences' points). The outcomes are decided per
// lane as triangulateOne decides them.
struct Lanes3 {
  __m256d x, y, z;
};
inline __m256d dot4(const Lanes3& a, const Lanes3& b) {
  return _mm256_fmadd_pd(a.z, b.z, _mm256_fmadd_pd(a.y, b.y, _mm256_mul_pd(a.x, b.x)));
}
inline Lanes3 scale4(__m256d s, const Lanes3& a) {
  return {_mm256_mul_pd(s, a.x), _mm256_mul_pd(s, a.y), _mm256_mul_pd(s, a.z)};
}
inline Lanes3 add4(const Lanes3& a, const Lanes3& b) {
  return {_mm256_add_pd(a.x, b.x), _mm256_add_pd(a.y, b.y), _mm256_add_pd(a.z, b.z)};
}
inline __m256d finite4(__m256d v) {  // all-ones where v is finite
  const __m256d abs = _mm256_andnot_pd(_mm256_set1_pd(-0.0), v);
  return _mm256_cmp_pd(abs, _mm256_set1_pd(std::numeric_limits<double>::max()), _CMP_LE_OQ);
}
// Reprojection error of p (camera frame) against the pixel (u, v): CameraModel::project.
inline __m256d reprojection4(const CameraModel& cam, const Lanes3& p, __m256d u, __m256d v) {
  const Distortion& d = cam.distortion;
  const __m256d x = _mm256_div_pd(p.x, p.z), y = _mm256_div_pd(p.y, p.z);
  const __m256d two = _mm256_set1_pd(2.0);
  const __m256d r2 = _mm256_fmadd_pd(y, y, _mm256_mul_pd(x, x));
  const __m256d radial = _mm256_fmadd_pd(
      r2,
      _mm256_fmadd_pd(r2, _mm256_fmadd_pd(r2, _mm256_set1_pd(d.k3), _mm256_set1_pd(d.k2)),
                      _mm256_set1_pd(d.k1)),
      _mm256_set1_pd(1.0));
  const __m256d xy = _mm256_mul_pd(x, y);
  const __m256d p1 = _mm256_set1_pd(d.p1), p2 = _mm256_set1_pd(d.p2);
  const __m256d xd =
      _mm256_add_pd(_mm256_fmadd_pd(x, radial, _mm256_mul_pd(_mm256_mul_pd(two, p1), xy)),
                    _mm256_mul_pd(p2, _mm256_fmadd_pd(_mm256_mul_pd(two, x), x, r2)));
  const __m256d yd = _mm256_add_pd(
      _mm256_fmadd_pd(y, radial, _mm256_mul_pd(p1, _mm256_fmadd_pd(_mm256_mul_pd(two, y), y, r2))),
      _mm256_mul_pd(_mm256_mul_pd(two, p2), xy));
  const __m256d du =
      _mm256_sub_pd(_mm256_fmadd_pd(_mm256_set1_pd(cam.fx_px), xd, _mm256_set1_pd(cam.cx_px)), u);
  const __m256d dv =
      _mm256_sub_pd(_mm256_fmadd_pd(_mm256_set1_pd(cam.fy_px), yd, _mm256_set1_pd(cam.cy_px)), v);
  return _mm256_sqrt_pd(_mm256_fmadd_pd(dv, dv, _mm256_mul_pd(du, du)));
}

// The inputs of four correspondences: c[k], the left ray l[k] and the right ray in L r[k].
// Writes sp[k] (index not set) and returns the outcomes.
void triangulateFour(const StereoRig& rig, const Eigen::Isometry3d& T_R_L,
                     const StereoCorrespondence* const c[4], const PixelRay* const l[4],
                     const PixelRay* const r[4], const TriangulationOptions& options,
                     StripePoint3 sp[4], Outcome outcome[4]) {
  alignas(32) double in[18][4];
  for (int k = 0; k < 4; ++k) {
    const double v[18] = {l[k]->ray.x(),      l[k]->ray.y(),       l[k]->ray.z(),
                          l[k]->d_ray_dx.x(), l[k]->d_ray_dx.y(),  l[k]->d_ray_dx.z(),
                          r[k]->ray.x(),      r[k]->ray.y(),       r[k]->ray.z(),
                          r[k]->d_ray_dx.x(), r[k]->d_ray_dx.y(),  r[k]->d_ray_dx.z(),
                          c[k]->left_px.x(),  c[k]->left_px.y(),   c[k]->right_px.x(),
                          c[k]->right_px.y(), c[k]->left_sigma_px, c[k]->right_sigma_px};
    for (int i = 0; i < 18; ++i) in[i][k] = v[i];
  }
  const auto ld = [&](int i) { return _mm256_load_pd(in[i]); };
  const Lanes3 a{ld(0), ld(1), ld(2)}, da{ld(3), ld(4), ld(5)};
  const Lanes3 b{ld(6), ld(7), ld(8)}, db{ld(9), ld(10), ld(11)};
  const Eigen::Vector3d o2v = rig.T_L_R.translation();
  const Lanes3 o2{_mm256_set1_pd(o2v.x()), _mm256_set1_pd(o2v.y()), _mm256_set1_pd(o2v.z())};
  const __m256d half = _mm256_set1_pd(0.5), two = _mm256_set1_pd(2.0);
  // midpointUnit on the normalised directions (Eigen's normalized(): v / sqrt(v.v)).
  const __m256d na = _mm256_sqrt_pd(dot4(a, a)), nb = _mm256_sqrt_pd(dot4(b, b));
  const Lanes3 dl{_mm256_div_pd(a.x, na), _mm256_div_pd(a.y, na), _mm256_div_pd(a.z, na)};
  const Lanes3 dr{_mm256_div_pd(b.x, nb), _mm256_div_pd(b.y, nb), _mm256_div_pd(b.z, nb)};
  const __m256d ma = dot4(dl, dl), mb = dot4(dl, dr), mc = dot4(dr, dr);
  const __m256d md = dot4(dl, o2), me = dot4(dr, o2);
  const __m256d den = _mm256_fmsub_pd(ma, mc, _mm256_mul_pd(mb, mb));
  const __m256d ok_den = _mm256_cmp_pd(den, _mm256_set1_pd(1e-12), _CMP_GT_OQ);
  const __m256d ms = _mm256_div_pd(_mm256_fmsub_pd(md, mc, _mm256_mul_pd(mb, me)), den);
  const __m256d mt = _mm256_div_pd(_mm256_fmsub_pd(mb, md, _mm256_mul_pd(ma, me)), den);
  const Lanes3 p = scale4(half, add4(add4(scale4(ms, dl), o2), scale4(mt, dr)));
  const __m256d ok_p =
      _mm256_and_pd(ok_den, _mm256_and_pd(finite4(p.x), _mm256_and_pd(finite4(p.y), finite4(p.z))));
  // p_R = T_R_L p.
  const Eigen::Matrix3d R = T_R_L.linear();
  const Eigen::Vector3d t = T_R_L.translation();
  const auto row = [&](int i) {
    return _mm256_fmadd_pd(
        _mm256_set1_pd(R(i, 2)), p.z,
        _mm256_fmadd_pd(_mm256_set1_pd(R(i, 1)), p.y,
                        _mm256_fmadd_pd(_mm256_set1_pd(R(i, 0)), p.x, _mm256_set1_pd(t(i)))));
  };
  const Lanes3 pR{row(0), row(1), row(2)};
  const __m256d zmin = _mm256_set1_pd(options.min_depth_m);
  const __m256d ok_depth = _mm256_and_pd(
      ok_p,
      _mm256_and_pd(_mm256_cmp_pd(p.z, zmin, _CMP_NLT_UQ), _mm256_cmp_pd(pR.z, zmin, _CMP_NLT_UQ)));
  const __m256d rep_l = reprojection4(rig.left, p, ld(12), ld(13));
  const __m256d rep_r = reprojection4(rig.right, pR, ld(14), ld(15));
  const __m256d maxrep = _mm256_set1_pd(options.max_reprojection_px);
  const __m256d ok_rep = _mm256_and_pd(_mm256_cmp_pd(rep_l, maxrep, _CMP_NGT_UQ),
                                       _mm256_cmp_pd(rep_r, maxrep, _CMP_NGT_UQ));
  // midpointJacobian on the unnormalised rays.
  const __m256d aa = dot4(a, a), ab = dot4(a, b), bb = dot4(b, b), ao = dot4(a, o2),
                bo = dot4(b, o2);
  const __m256d det = _mm256_fmsub_pd(ab, ab, _mm256_mul_pd(aa, bb));
  const __m256d absdet = _mm256_andnot_pd(_mm256_set1_pd(-0.0), det);
  const __m256d ok_det = _mm256_cmp_pd(
      absdet, _mm256_mul_pd(_mm256_mul_pd(_mm256_set1_pd(1e-12), aa), bb), _CMP_GT_OQ);
  const __m256d inv = _mm256_div_pd(_mm256_set1_pd(1.0), det);
  const __m256d js = _mm256_mul_pd(
      inv, _mm256_fmadd_pd(ab, bo, _mm256_mul_pd(_mm256_sub_pd(_mm256_setzero_pd(), bb), ao)));
  const __m256d jt = _mm256_mul_pd(
      inv, _mm256_fmadd_pd(aa, bo, _mm256_mul_pd(_mm256_sub_pd(_mm256_setzero_pd(), ab), ao)));
  const auto solve = [&](__m256d r0, __m256d r1, __m256d& ds, __m256d& dt) {
    ds = _mm256_mul_pd(
        inv, _mm256_fmadd_pd(ab, r1, _mm256_mul_pd(_mm256_sub_pd(_mm256_setzero_pd(), bb), r0)));
    dt = _mm256_mul_pd(
        inv, _mm256_fmadd_pd(aa, r1, _mm256_mul_pd(_mm256_sub_pd(_mm256_setzero_pd(), ab), r0)));
  };
  __m256d ds, dt;
  const __m256d adl = dot4(a, da), bdl = dot4(b, da);
  solve(_mm256_fmadd_pd(bdl, jt, _mm256_fnmadd_pd(_mm256_mul_pd(two, adl), js, dot4(da, o2))),
        _mm256_mul_pd(_mm256_sub_pd(_mm256_setzero_pd(), bdl), js), ds, dt);
  const Lanes3 J0 = scale4(half, add4(add4(scale4(ds, a), scale4(dt, b)), scale4(js, da)));
  const __m256d adr = dot4(a, db), bdr = dot4(b, db);
  solve(_mm256_mul_pd(adr, jt),
        _mm256_fmadd_pd(_mm256_mul_pd(two, bdr), jt, _mm256_fnmadd_pd(adr, js, dot4(db, o2))), ds,
        dt);
  const Lanes3 J1 = scale4(half, add4(add4(scale4(ds, a), scale4(dt, b)), scale4(jt, db)));
  __m256d ok_j = ok_det;
  for (const __m256d v : {J0.x, J0.y, J0.z, J1.x, J1.y, J1.z})
    ok_j = _mm256_and_pd(ok_j, finite4(v));
  const __m256d sl = ld(16), sr = ld(17);
  const __m256d vl = _mm256_mul_pd(sl, sl), vr = _mm256_mul_pd(sr, sr);
  const __m256d j0[3] = {J0.x, J0.y, J0.z}, j1[3] = {J1.x, J1.y, J1.z};
  alignas(32) double cov[3][3][4], pl[3][4], rl[4], rr[4];
  for (int i = 0; i < 3; ++i)
    for (int k = i; k < 3; ++k)
      _mm256_store_pd(cov[i][k], _mm256_fmadd_pd(_mm256_mul_pd(vr, j1[i]), j1[k],
                                                 _mm256_mul_pd(_mm256_mul_pd(vl, j0[i]), j0[k])));
  _mm256_store_pd(pl[0], p.x);
  _mm256_store_pd(pl[1], p.y);
  _mm256_store_pd(pl[2], p.z);
  _mm256_store_pd(rl, rep_l);
  _mm256_store_pd(rr, rep_r);
  const int m_depth = _mm256_movemask_pd(ok_depth), m_rep = _mm256_movemask_pd(ok_rep),
            m_j = _mm256_movemask_pd(ok_j);
  for (int k = 0; k < 4; ++k) {
    if (!((m_depth >> k) & 1)) {
      outcome[k] = Outcome::kDepth;
      continue;
    }
    sp[k].p_L = Eigen::Vector3d(pl[0][k], pl[1][k], pl[2][k]);
    sp[k].reprojection_left_px = rl[k];
    sp[k].reprojection_right_px = rr[k];
    if (!((m_rep >> k) & 1)) {
      outcome[k] = Outcome::kReprojection;
      continue;
    }
    if (!((m_j >> k) & 1)) {
      outcome[k] = Outcome::kDepth;
      continue;
    }
    for (int i = 0; i < 3; ++i)
      for (int j = i; j < 3; ++j) {
        sp[k].cov_L(i, j) = cov[i][j][k];
        sp[k].cov_L(j, i) = cov[i][j][k];
      }
    outcome[k] = Outcome::kOk;
  }
}
#endif

void count(Outcome o, TriangulationResult& out) {
  if (o == Outcome::kDepth) ++out.rejected_depth;
  if (o == Outcome::kReprojection) ++out.rejected_reprojection;
}

PixelRay rotated(const Eigen::Matrix3d& R, const PixelRay& r) {
  return {R * r.ray, R * r.d_ray_dx};
}

}  // namespace

StatusOr<TriangulationResult> triangulateCorrespondences(
    const StereoRig& rig, const std::vector<StereoCorrespondence>& pairs,
    const TriangulationOptions& options) {
  if (Status s = rig.validate(); !s) return s;
  if (Status s = options.validate(); !s) return s;
  TriangulationResult out;
  out.points.reserve(pairs.size());
  const Eigen::Isometry3d T_R_L = rig.T_L_R.inverse();
  const Eigen::Matrix3d R_L_R = rig.T_L_R.linear();
  const bool newton = options.undistortion == TriangulationOptions::Undistortion::kNewtonStep;
  for (std::size_t i = 0; i < pairs.size(); ++i) {
    const StereoCorrespondence& c = pairs[i];
    if (!c.left_px.allFinite() || !c.right_px.allFinite() || !std::isfinite(c.left_sigma_px) ||
        !std::isfinite(c.right_sigma_px) || c.left_sigma_px < 0 || c.right_sigma_px < 0)
      return Status::invalidArgument("pairs[" + std::to_string(i) + "]",
                                     "pixels and sigmas must be finite, sigmas >= 0");
    StripePoint3 sp;
    sp.index = i;
    const Outcome o = triangulateOne(
        rig, T_R_L, c, backprojectRay(rig.left, c.left_px, nullptr, newton),
        rotated(R_L_R, backprojectRay(rig.right, c.right_px, nullptr, newton)), options, sp);
    if (o == Outcome::kOk)
      out.points.push_back(sp);
    else
      count(o, out);
  }
  return out;
}

StatusOr<TriangulationResult> triangulateStripe(const StereoRig& rig,
                                                const StereoRectification& rectification,
                                                const LineExtractionResult& left,
                                                const LineExtractionResult& right,
                                                const TriangulationOptions& options) {
  TriangulationResult out;
  if (Status s = triangulateStripe(rig, rectification, left, right, options, out); !s) return s;
  return out;
}

Status triangulateStripe(const StereoRig& rig, const StereoRectification& rectification,
                         const LineExtractionResult& left, const LineExtractionResult& right,
                         const TriangulationOptions& options, TriangulationResult& out) {
  out.points.clear();
  out.unpaired = out.rejected_reprojection = out.rejected_depth = 0;
  if (Status s = rig.validate(); !s) return s;
  if (Status s = rectification.validate(); !s) return s;
  if (Status s = options.validate(); !s) return s;
  // Every centre is undistorted once (rows in order, each starting from the previous row's
  // solution moved by its first-order change, J^-1 times the pixel step: the Gauss-Newton then
  // converges in one step) and only the centres are rectified: rectifyPoints' arithmetic,
  // KR * ray.
  // One image's centre i (the chain of guesses runs along each image's rows).
  struct RayChain {
    const CameraModel& cam;
    const LineExtractionResult& r;
    bool newton;
    Eigen::Matrix3d KR;
    std::vector<PixelRay>& ray;
    std::vector<Eigen::Vector2d>& rect;
    Eigen::Vector2d prev_px = Eigen::Vector2d::Zero();
    void step(std::size_t i) {
      const Eigen::Vector2d px(r.points[i].col_px, static_cast<double>(r.points[i].row));
      Eigen::Vector2d guess = Eigen::Vector2d::Zero();
      if (i > 0) {
        const PixelRay& q = ray[i - 1];
        guess = q.ray.head<2>() + q.d_ray_dx.head<2>() * (px.x() - prev_px.x()) +
                q.d_ray_dy * (px.y() - prev_px.y());
      }
      prev_px = px;
      ray[i] = backprojectRay(cam, px, i > 0 ? &guess : nullptr, newton);
      const Eigen::Vector3d h = KR * ray[i].ray;
      rect[i] = Eigen::Vector2d(h.x() / h.z(), h.y() / h.z());
    }
  };
  // Per-thread scratch: fresh buffers of this size per call cost page faults (freed memory at
  // the heap's top is returned to the system and touched anew next time).
  thread_local std::vector<PixelRay> left_ray, right_ray;
  thread_local std::vector<Eigen::Vector2d> left_rect, right_rect;
  thread_local std::vector<std::size_t> order;
  thread_local std::vector<double> ys;
  left_ray.resize(left.points.size());
  left_rect.resize(left.points.size());
  right_ray.resize(right.points.size());
  right_rect.resize(right.points.size());
  const bool newton = options.undistortion == TriangulationOptions::Undistortion::kNewtonStep;
  RayChain lc{rig.left,
              left,
              newton,
              rectification.P1.leftCols<3>() * rectification.R1,
              left_ray,
              left_rect,
              Eigen::Vector2d::Zero()};
  RayChain rc{rig.right,
              right,
              newton,
              rectification.P2.leftCols<3>() * rectification.R2,
              right_ray,
              right_rect,
              Eigen::Vector2d::Zero()};
  // The two images' chains alternately: each undistortion waits on its predecessor's in the
  // same image (the guess), so interleaving two independent chains lets the core overlap them
  // (the same arithmetic per centre).
  const std::size_t n_common = std::min(left.points.size(), right.points.size());
  for (std::size_t i = 0; i < n_common; ++i) {
    lc.step(i);
    rc.step(i);
  }
  for (std::size_t i = n_common; i < left.points.size(); ++i) lc.step(i);
  for (std::size_t i = n_common; i < right.points.size(); ++i) rc.step(i);
  // Right centres ordered by rectified row (usually already: raw rows ascend and the
  // rectification keeps their order, so the sort is skipped).
  order.resize(right_rect.size());
  bool ascending = true;
  for (std::size_t i = 0; i < order.size(); ++i) {
    order[i] = i;
    ascending = ascending && (i == 0 || !(right_rect[i].y() < right_rect[i - 1].y()));
  }
  if (!ascending)
    std::sort(order.begin(), order.end(),
              [&](std::size_t a, std::size_t b) { return right_rect[a].y() < right_rect[b].y(); });
  ys.resize(order.size());
  for (std::size_t i = 0; i < order.size(); ++i) ys[i] = right_rect[order[i]].y();
  // lower_bound(ys, y), searched forward from the previous answer when y did not decrease (the
  // left rows ascend too): usually a step or two instead of a binary search.
  std::size_t cursor = 0;
  const auto lowerBound = [&](double y) {
    if (cursor > 0 && !(ys[cursor - 1] < y)) cursor = 0;  // y went back: from the start
    std::size_t k = cursor;
    for (int step = 0; step < 8 && k < ys.size() && ys[k] < y; ++step) ++k;
    if (k < ys.size() && ys[k] < y)
      k = static_cast<std::size_t>(
          std::lower_bound(ys.begin() + static_cast<std::ptrdiff_t>(k), ys.end(), y) - ys.begin());
    cursor = k;
    return k;
  };

  out.points.reserve(left_rect.size());
  const Eigen::Isometry3d T_R_L = rig.T_L_R.inverse();
  const Eigen::Matrix3d R_L_R = rig.T_L_R.linear();
  struct Pending {
    std::size_t i;  // left centre
    StereoCorrespondence c;
    PixelRay r_L;  // the interpolated right pixel's ray, in L
  };
  thread_local std::vector<Pending> pending;
  pending.clear();
  for (std::size_t i = 0; i < left_rect.size(); ++i) {
    const double y = left_rect[i].y();
    const std::size_t hi = lowerBound(y);
    // Exactly on the first/last right row only.
    if ((hi == 0 || hi == ys.size()) && !(hi < ys.size() && ys[hi] == y)) {
      ++out.unpaired;
      continue;
    }
    const std::size_t a = order[hi == 0 ? 0 : hi - 1];
    const std::size_t b = order[hi == ys.size() ? hi - 1 : hi];
    const double ya = right_rect[a].y(), yb = right_rect[b].y();
    if (yb - ya > options.max_row_gap_px) {
      ++out.unpaired;
      continue;
    }
    const double w = yb > ya ? (y - ya) / (yb - ya) : 0.0;
    StereoCorrespondence c;
    c.left_px = Eigen::Vector2d(left.points[i].col_px, static_cast<double>(left.points[i].row));
    c.right_px =
        (1 - w) *
            Eigen::Vector2d(right.points[a].col_px, static_cast<double>(right.points[a].row)) +
        w * Eigen::Vector2d(right.points[b].col_px, static_cast<double>(right.points[b].row));
    c.left_sigma_px = left.points[i].sigma_px;
    const double sa = right.points[a].sigma_px, sb = right.points[b].sigma_px;
    c.right_sigma_px = std::sqrt((1 - w) * (1 - w) * sa * sa + w * w * sb * sb);
    if (!std::isfinite(c.left_sigma_px) || !std::isfinite(c.right_sigma_px) ||
        c.left_sigma_px < 0 || c.right_sigma_px < 0)
      return Status::invalidArgument("left/right.points", "sigmas must be finite and >= 0");
    // The interpolated right pixel's own ray, from the interpolated rays as the guess.
    const Eigen::Vector2d guess = ((1 - w) * right_ray[a].ray + w * right_ray[b].ray).head<2>();
    pending.push_back(
        {i, c, rotated(R_L_R, backprojectRay(rig.right, c.right_px, &guess, newton))});
  }
  // Triangulated in a second loop: in the first, the pairs' undistortions are independent of
  // each other and overlap (with triangulateOne between them they did not).
  std::size_t next = 0;
#if defined(__AVX2__) && defined(__FMA__)
  // Four at a time (triangulateFour; the closed-form Jacobian only), in the same order.
  if (options.jacobian == TriangulationOptions::Jacobian::kClosedForm)
    for (; next + 4 <= pending.size(); next += 4) {
      const StereoCorrespondence* c[4];
      const PixelRay* l[4];
      const PixelRay* r[4];
      for (int k = 0; k < 4; ++k) {
        const Pending& q = pending[next + static_cast<std::size_t>(k)];
        c[k] = &q.c;
        l[k] = &left_ray[q.i];
        r[k] = &q.r_L;
      }
      StripePoint3 sp[4];
      Outcome o[4];
      triangulateFour(rig, T_R_L, c, l, r, options, sp, o);
      for (int k = 0; k < 4; ++k) {
        if (o[k] == Outcome::kOk) {
          sp[k].index = pending[next + static_cast<std::size_t>(k)].i;
          out.points.push_back(sp[k]);
        } else {
          count(o[k], out);
        }
      }
    }
#endif
  for (; next < pending.size(); ++next) {
    const Pending& q = pending[next];
    StripePoint3 sp;
    sp.index = q.i;
    const Outcome o = triangulateOne(rig, T_R_L, q.c, left_ray[q.i], q.r_L, options, sp);
    if (o == Outcome::kOk)
      out.points.push_back(sp);
    else
      count(o, out);
  }
  return Status::ok();
}

}  // namespace adit::tracking
