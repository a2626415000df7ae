// LED tracks, trajectory descriptors and stereo matching of one tracker
// (000_ffe26f2a8e264b69.txt, Sect. 2.1.1); see led_tracking.hpp.
#include "adit/tracking/led_tracking.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>
#include <opencv2/core.hpp>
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

}  // namespace

Status LedTrackingOptions::validate() const {
  if (Status s = blobs.validate(); !s)
    return Status::invalidArgument("blobs." + s.field(), s.message());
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
    StatusOr<BlobDetection> d = detectBlobs(image, options_.blobs);
    if (!d) return Status(d.status().code(), d.status().message(), field);
    std::vector<Eigen::Vector2d> raw;
    raw.reserve(d->blobs.size());
    for (const Blob& b : d->blobs)
      raw.push_back(options_.gaussian_centroid_iterations > 0
                        ? gaussianWeightedCentroid(image, b, d->background_dn,
                                                   options_.gaussian_centroid_iterations)
                        : b.centre_px);
    const std::vector<Eigen::Vector2d> rect = rectifyPoints(camera, R, P, raw);
    out.clear();
    for (std::size_t i = 0; i < rect.size(); ++i) {
      if (!rect[i].allFinite()) continue;
      out.push_back(
          {rect[i], blobCentroidSigmaPx(d->blobs[i], d->noise_dn, options_.min_centroid_sigma_px)});
    }
    return Status::ok();
  };
  std::vector<RectifiedBlob> lb, rb;
  if (Status s = detect(left, rig_.left, "left", rect_.R1, rect_.P1, lb); !s) return s;
  if (Status s = detect(right, rig_.right, "right", rect_.R2, rect_.P2, rb); !s) return s;
  return processBlobs(stamp_ns, lb, rb);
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
    tr.samples.push_back({frame, b.px, b.sigma_px});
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
    tr.samples.push_back({frame, blobs[b].px, blobs[b].sigma_px});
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

  // Triangulate the pairs seen now.
  for (const Track& l : left_) {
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
    out.leds.push_back(o);
  }
  out.left_tracks = left_.size();
  out.right_tracks = right_.size();
  ++frame_;
  return out;
}

}  // namespace adit::tracking
