// The tracker chain of 000_ffe26f2a8e264b69.txt (Sect. 2.1.2-2.2.2, 3.2); see tracker_chain.hpp.
#include "adit/tracking/tracker_chain.hpp"

#include <Eigen/Cholesky>
#include <algorithm>
#include <cmath>
#include <optional>
#include <string>

namespace adit::tracking {

namespace {

using Matrix6d = Eigen::Matrix<double, 6, 6>;
using Vector6d = Eigen::Matrix<double, 6, 1>;

Eigen::Matrix3d skew(const Eigen::Vector3d& v) {
  Eigen::Matrix3d m;
  m << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return m;
}

bool finitePoints(const std::vector<Eigen::Vector3d>& pts) {
  return std::all_of(pts.begin(), pts.end(),
                     [](const Eigen::Vector3d& p) { return p.allFinite(); });
}

// d r / d pose for r = a - T b in the left-perturbation convention: [-I, [R b]x].
Eigen::Matrix<double, 3, 6> residualJacobian(const Eigen::Isometry3d& T, const Eigen::Vector3d& b) {
  Eigen::Matrix<double, 3, 6> M;
  M.leftCols<3>() = -Eigen::Matrix3d::Identity();
  M.rightCols<3>() = skew(T.linear() * b);
  return M;
}

struct Corr {
  std::size_t obs;
  std::size_t body;
};

// Minimises sum r_i^T C_i^-1 r_i: Horn (scalar weights 1 / trace C_i) then Gauss-Newton.
// `info` = M^T C^-1 M at the solution.
bool solvePose(const std::vector<LedObservation>& obs, const std::vector<Eigen::Vector3d>& body,
               const std::vector<Corr>& corrs, double body_var, int iterations,
               Eigen::Isometry3d& T, Matrix6d& info) {
  PointList3d a, b;
  std::vector<double> w;
  std::vector<Eigen::Matrix3d> W;
  for (const Corr& c : corrs) {
    a.push_back(obs[c.obs].p_T);
    b.push_back(body[c.body]);
    const Eigen::Matrix3d C = obs[c.obs].cov_T + body_var * Eigen::Matrix3d::Identity();
    w.push_back(1.0 / std::max(C.trace(), 1e-18));
    Eigen::LDLT<Eigen::Matrix3d> ldlt(C);
    if (ldlt.info() != Eigen::Success || !(C.trace() > 0)) return false;
    W.push_back(ldlt.solve(Eigen::Matrix3d::Identity()));
  }
  StatusOr<AbsoluteOrientationResult> ao = absoluteOrientation(a, b, w);
  if (!ao) return false;
  T = ao->T_A_B;
  const auto normal = [&](Matrix6d& H, Vector6d& g) {
    H.setZero();
    g.setZero();
    for (std::size_t i = 0; i < a.size(); ++i) {
      const Eigen::Vector3d r = a[i] - T * b[i];
      const Eigen::Matrix<double, 3, 6> M = residualJacobian(T, b[i]);
      H += M.transpose() * W[i] * M;
      g += M.transpose() * W[i] * r;
    }
  };
  Matrix6d H;
  Vector6d g;
  for (int it = 0; it < iterations; ++it) {
    normal(H, g);
    const Vector6d xi = -H.ldlt().solve(g);
    if (!xi.allFinite()) return false;
    T = perturbPose(T, xi);
    if (xi.norm() < 1e-13) break;
  }
  normal(H, g);
  info = H;
  return T.matrix().allFinite() && info.allFinite();
}

double medianSigma(const std::vector<LedObservation>& obs) {
  std::vector<double> s;
  s.reserve(obs.size());
  for (const LedObservation& o : obs) s.push_back(std::sqrt(std::max(o.cov_T.trace(), 0.0)));
  if (s.empty()) return 0;
  std::nth_element(s.begin(), s.begin() + static_cast<std::ptrdiff_t>(s.size() / 2), s.end());
  return s[s.size() / 2];
}

}  // namespace

// ----- Board calibration -----

StatusOr<std::vector<Eigen::Vector3d>> calibrateLedsWithBoard(
    const std::vector<BoardLedView>& views, double max_association_m) {
  if (views.empty() || views[0].leds_T.empty())
    return Status::invalidArgument("views", "need at least one view with LEDs");
  if (!std::isfinite(max_association_m) || max_association_m <= 0)
    return Status::invalidArgument("max_association_m", "must be positive");
  std::vector<Eigen::Vector3d> sum;
  std::vector<int> count;
  for (std::size_t v = 0; v < views.size(); ++v) {
    const BoardLedView& view = views[v];
    if (!finitePoints(view.leds_T) || !view.T_T_W.matrix().allFinite() ||
        !view.T_S_W.matrix().allFinite())
      return Status::invalidArgument("views[" + std::to_string(v) + "].leds_T",
                                     "LEDs and poses must be finite");
    // Eq. (2): T_TS = T_TW T_SW^-1; in our names the map T -> S is T_S_W * T_T_W^-1.
    const Eigen::Isometry3d T_S_T = view.T_S_W * view.T_T_W.inverse();
    for (const Eigen::Vector3d& p_T : view.leds_T) {
      const Eigen::Vector3d p_S = T_S_T * p_T;  // Eq. (3)
      if (v == 0) {
        sum.push_back(p_S);
        count.push_back(1);
        continue;
      }
      int best = -1;
      double best_d = max_association_m;
      for (std::size_t i = 0; i < sum.size(); ++i) {
        const double d = (sum[i] / count[i] - p_S).norm();
        if (d <= best_d) {
          best_d = d;
          best = static_cast<int>(i);
        }
      }
      if (best >= 0) {
        sum[static_cast<std::size_t>(best)] += p_S;
        ++count[static_cast<std::size_t>(best)];
      }
    }
  }
  std::vector<Eigen::Vector3d> out;
  for (std::size_t i = 0; i < sum.size(); ++i) out.push_back(sum[i] / count[i]);
  return out;
}

// ----- Body fit -----

Status BodyFitOptions::validate() const {
  if (Status s = graph.validate(); !s)
    return Status::invalidArgument("graph." + s.field(), s.message());
  if (!std::isfinite(graph_sigma_factor) || graph_sigma_factor < 0)
    return Status::invalidArgument("graph_sigma_factor", "must be >= 0");
  if (!std::isfinite(max_graph_tolerance_m) || max_graph_tolerance_m < graph.tolerance_m)
    return Status::invalidArgument("max_graph_tolerance_m", "must be >= graph.tolerance_m");
  if (!std::isfinite(gate_chi2) || gate_chi2 <= 0)
    return Status::invalidArgument("gate_chi2", "must be positive");
  if (!std::isfinite(body_sigma_m) || body_sigma_m < 0)
    return Status::invalidArgument("body_sigma_m", "must be >= 0");
  if (min_leds < 3) return Status::invalidArgument("min_leds", "must be >= 3");
  if (gauss_newton_iterations < 0 || gauss_newton_iterations > 100)
    return Status::invalidArgument("gauss_newton_iterations", "must be in [0, 100]");
  return Status::ok();
}

StatusOr<BodyFit> fitBody(const std::vector<LedObservation>& observed,
                          const std::vector<Eigen::Vector3d>& body_B,
                          const std::vector<int>& known_index, const BodyFitOptions& options) {
  if (Status s = options.validate(); !s)
    return Status::invalidArgument("options." + s.field(), s.message());
  if (body_B.size() < 3 || !finitePoints(body_B))
    return Status::invalidArgument("body_B", "need at least 3 finite LEDs");
  const std::size_t n = observed.size(), nb = body_B.size();
  for (std::size_t i = 0; i < n; ++i) {
    if (!observed[i].p_T.allFinite() || !observed[i].cov_T.allFinite())
      return Status::invalidArgument("observed[" + std::to_string(i) + "]", "must be finite");
  }
  BodyFit fit;
  fit.body_index.assign(n, -1);
  if (!known_index.empty()) {
    if (known_index.size() != n)
      return Status::invalidArgument("known_index", "must be empty or one per observation");
    std::vector<char> used(nb, 0);
    for (std::size_t i = 0; i < n; ++i) {
      const int k = known_index[i];
      if (k < -1 || k >= static_cast<int>(nb))
        return Status::invalidArgument("known_index", "index out of range");
      if (k < 0) continue;
      if (used[static_cast<std::size_t>(k)])
        return Status::invalidArgument("known_index", "a body LED is given twice");
      used[static_cast<std::size_t>(k)] = 1;
      fit.body_index[i] = k;
    }
  }
  const auto countKnown = [&] {
    return static_cast<int>(
        std::count_if(fit.body_index.begin(), fit.body_index.end(), [](int k) { return k >= 0; }));
  };
  if (countKnown() < options.min_leds) {
    if (static_cast<int>(n) < options.min_leds)
      return Status(StatusCode::kNotFound, "fewer LEDs observed than min_leds", "observed");
    std::vector<Eigen::Vector3d> pts;
    for (const LedObservation& o : observed) pts.push_back(o.p_T);
    GraphMatchOptions g = options.graph;
    g.tolerance_m = std::clamp(options.graph_sigma_factor * std::sqrt(2.0) * medianSigma(observed),
                               options.graph.tolerance_m, options.max_graph_tolerance_m);
    g.min_matches = std::max(g.min_matches, options.min_leds);
    StatusOr<MarkerMatch> mm = matchMarkerGraph(pts, body_B, g);
    if (!mm)
      return Status(StatusCode::kNotFound, "body not found: " + mm.status().message(), "observed");
    fit.body_index = mm->reference_index;
    fit.graph_matched = true;
  }
  const double body_var = options.body_sigma_m * options.body_sigma_m;
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  Matrix6d info = Matrix6d::Zero();
  const int max_rounds = 2 * static_cast<int>(n) + 2;
  for (int round = 0;; ++round) {
    std::vector<Corr> corrs;
    for (std::size_t i = 0; i < n; ++i)
      if (fit.body_index[i] >= 0) corrs.push_back({i, static_cast<std::size_t>(fit.body_index[i])});
    if (static_cast<int>(corrs.size()) < options.min_leds)
      return Status(StatusCode::kNotFound, "fewer than min_leds LEDs identified", "observed");
    if (!solvePose(observed, body_B, corrs, body_var, options.gauss_newton_iterations, T, info))
      return Status(StatusCode::kNotFound, "degenerate LED configuration", "observed");
    if (round >= max_rounds) break;
    // Gate: drop the worst identified LED beyond the chi-square threshold.
    double worst = 0;
    std::size_t worst_i = 0;
    for (const Corr& c : corrs) {
      const Eigen::Vector3d r = observed[c.obs].p_T - T * body_B[c.body];
      const Eigen::Matrix3d C = observed[c.obs].cov_T + body_var * Eigen::Matrix3d::Identity();
      const double chi2 = r.dot(C.ldlt().solve(r));
      if (chi2 > worst) {
        worst = chi2;
        worst_i = c.obs;
      }
    }
    if (worst > options.gate_chi2) {
      fit.body_index[worst_i] = -1;
      continue;
    }
    // Extend: unidentified observations near a predicted, unidentified body LED.
    std::vector<char> taken(nb, 0);
    for (int k : fit.body_index)
      if (k >= 0) taken[static_cast<std::size_t>(k)] = 1;
    Eigen::LDLT<Matrix6d> info_ldlt(info);
    const Matrix6d cov = info_ldlt.solve(Matrix6d::Identity());
    struct Cand {
      double chi2;
      std::size_t obs, body;
    };
    std::vector<Cand> cands;
    for (std::size_t j = 0; j < nb; ++j) {
      if (taken[j]) continue;
      const Eigen::Vector3d q = T * body_B[j];
      const Eigen::Matrix<double, 3, 6> M = residualJacobian(T, body_B[j]);
      const Eigen::Matrix3d Cq = M * cov * M.transpose() + body_var * Eigen::Matrix3d::Identity();
      for (std::size_t i = 0; i < n; ++i) {
        if (fit.body_index[i] >= 0) continue;
        const Eigen::Vector3d r = observed[i].p_T - q;
        const double chi2 = r.dot((observed[i].cov_T + Cq).ldlt().solve(r));
        if (chi2 <= options.gate_chi2) cands.push_back({chi2, i, j});
      }
    }
    std::sort(cands.begin(), cands.end(),
              [](const Cand& x, const Cand& y) { return x.chi2 < y.chi2; });
    bool added = false;
    for (const Cand& c : cands) {
      if (fit.body_index[c.obs] >= 0 || taken[c.body]) continue;
      fit.body_index[c.obs] = static_cast<int>(c.body);
      taken[c.body] = 1;
      added = true;
    }
    if (!added) break;
  }
  fit.T_T_B.T = T;
  fit.T_T_B.cov = info.ldlt().solve(Matrix6d::Identity());
  fit.T_T_B.cov = 0.5 * (fit.T_T_B.cov + fit.T_T_B.cov.transpose()).eval();
  double sum2 = 0;
  for (std::size_t i = 0; i < n; ++i) {
    if (fit.body_index[i] < 0) continue;
    const Eigen::Vector3d r =
        observed[i].p_T - T * body_B[static_cast<std::size_t>(fit.body_index[i])];
    const Eigen::Matrix3d C = observed[i].cov_T + body_var * Eigen::Matrix3d::Identity();
    fit.max_chi2 = std::max(fit.max_chi2, r.dot(C.ldlt().solve(r)));
    sum2 += r.squaredNorm();
    ++fit.used;
  }
  fit.rms_m = std::sqrt(sum2 / std::max(fit.used, 1));
  return fit;
}

// ----- The chain -----

Status TrackerChainOptions::validate() const {
  if (Status s = fit.validate(); !s)
    return Status::invalidArgument("fit." + s.field(), s.message());
  if (handover_min_leds < fit.min_leds)
    return Status::invalidArgument("handover_min_leds", "must be >= fit.min_leds");
  if (handover_frames < 1) return Status::invalidArgument("handover_frames", "must be >= 1");
  if (link_min_frames < 1) return Status::invalidArgument("link_min_frames", "must be >= 1");
  if (tracking_error_min_leds < 0 || (tracking_error_min_leds > 0 && tracking_error_min_leds < 2))
    return Status::invalidArgument("tracking_error_min_leds", "must be 0 (all) or >= 2");
  if (!std::isfinite(stationary_factor) || stationary_factor <= 0)
    return Status::invalidArgument("stationary_factor", "must be positive");
  if (!std::isfinite(predict_max_gap_s) || predict_max_gap_s < 0)
    return Status::invalidArgument("predict_max_gap_s", "must be >= 0");
  if (!std::isfinite(predict_sigma_m) || predict_sigma_m <= 0)
    return Status::invalidArgument("predict_sigma_m", "must be positive");
  if (predict_candidates_below < 0)
    return Status::invalidArgument("predict_candidates_below", "must be >= 0");
  return Status::ok();
}

StatusOr<TrackerChain> TrackerChain::create(
    std::vector<Eigen::Vector3d> scanner_leds_S,
    std::vector<std::vector<Eigen::Vector3d>> tracker_leds_B, const TrackerChainOptions& options) {
  if (Status s = options.validate(); !s) return s;
  if (scanner_leds_S.size() < 3 || !finitePoints(scanner_leds_S))
    return Status::invalidArgument("scanner_leds_S", "need at least 3 finite LEDs");
  for (std::size_t i = 0; i < tracker_leds_B.size(); ++i) {
    if (tracker_leds_B[i].size() < 3 || !finitePoints(tracker_leds_B[i]))
      return Status::invalidArgument("tracker_leds_B[" + std::to_string(i) + "]",
                                     "need at least 3 finite LEDs");
  }
  TrackerChain c;
  c.scanner_leds_S_ = std::move(scanner_leds_S);
  c.options_ = options;
  for (auto& leds : tracker_leds_B) {
    Link l;
    l.leds_B = std::move(leds);
    c.links_.push_back(std::move(l));
  }
  const std::size_t n = c.links_.size() + 1;
  c.scanner_identity_.resize(n);
  c.emerged_frames_.assign(n, 0);
  c.last_pose_.assign(n, LastPose{});
  const std::size_t ns = c.scanner_leds_S_.size();
  c.reference_d_.assign(ns * ns, std::numeric_limits<double>::quiet_NaN());
  return c;
}

Status TrackerChain::addLinkObservation(std::size_t k, const LedFrame& frame,
                                        const std::vector<std::uint64_t>& exclude_tracks) {
  if (k < 1 || k > links_.size()) return Status::invalidArgument("k", "no such link");
  Link& link = links_[k - 1];
  if (link.frozen) return Status::ok();
  for (std::uint64_t id : exclude_tracks) link.tracks.erase(id);
  for (const LedObservation& o : frame.leds) {
    if (std::find(exclude_tracks.begin(), exclude_tracks.end(), o.left_track) !=
        exclude_tracks.end())
      continue;
    // The frame's own triangulation when the LED tracker filtered it over time: the link
    // averages the stationary LEDs over frames itself, and its scatter test and covariance
    // (mean_cov / n) assume independent frames, which filtered points are not.
    const bool filtered = o.filtered_frames > 0;
    const Eigen::Vector3d& p = filtered ? o.raw_p_T : o.p_T;
    TrackAccumulator& a = link.tracks[o.left_track];
    ++a.n;
    a.sum += p;
    a.sum_outer += p * p.transpose();
    a.sum_cov += filtered ? o.raw_cov_T : o.cov_T;
  }
  return Status::ok();
}

StatusOr<PoseEstimate> TrackerChain::estimateLink(std::size_t k) {
  if (k < 1 || k > links_.size()) return Status::invalidArgument("k", "no such link");
  Link& link = links_[k - 1];
  if (link.frozen && link.have_estimate) return link.estimate;
  // 000, Sect. 2.1.3 / Eq. (4): the stationary tracker k's LEDs, each averaged over its track.
  std::vector<LedObservation> obs;
  std::vector<int> known;
  for (const auto& [id, a] : link.tracks) {
    if (a.n < static_cast<std::size_t>(options_.link_min_frames)) continue;
    const double n = static_cast<double>(a.n);
    const Eigen::Vector3d mean = a.sum / n;
    const Eigen::Matrix3d scatter = a.sum_outer / n - mean * mean.transpose();
    const Eigen::Matrix3d mean_cov = a.sum_cov / n;
    if (scatter.trace() > options_.stationary_factor * mean_cov.trace() + 1e-8) continue;
    LedObservation o;
    o.p_T = mean;
    o.cov_T = mean_cov / n;
    o.left_track = id;
    obs.push_back(o);
    const auto it = link.identity.find(id);
    known.push_back(it == link.identity.end() ? -1 : it->second);
  }
  if (obs.empty())
    return Status(StatusCode::kNotFound, "tracker's LEDs not observed long enough", "k");
  // Drop repeated identities (a later track of the same LED): keep the first.
  std::vector<char> seen(link.leds_B.size(), 0);
  for (int& q : known) {
    if (q < 0) continue;
    if (seen[static_cast<std::size_t>(q)])
      q = -1;
    else
      seen[static_cast<std::size_t>(q)] = 1;
  }
  StatusOr<BodyFit> fit = fitBody(obs, link.leds_B, known, options_.fit);
  if (!fit) return Status(StatusCode::kNotFound, fit.status().message(), "k");
  link.identity.clear();
  for (std::size_t i = 0; i < obs.size(); ++i)
    if (fit->body_index[i] >= 0) link.identity[obs[i].left_track] = fit->body_index[i];
  link.estimate = fit->T_T_B;
  link.have_estimate = true;
  return link.estimate;
}

StatusOr<PoseEstimate> TrackerChain::trackerPose(std::size_t k) {
  if (k >= trackerCount()) return Status::invalidArgument("k", "no such tracker");
  PoseEstimate P;  // tracker 0: the reference frame
  for (std::size_t j = 1; j <= k; ++j) {
    StatusOr<PoseEstimate> L = estimateLink(j);
    if (!L) return L.status();
    // Eq. (6): P_k = Gamma_{tau_2 tau_1} ... Gamma_{tau_k tau_k-1}; 002 Eq. (6)-(7).
    P.cov = composePoseCovariance(P.T, P.cov, L->T, L->cov);
    P.T = P.T * L->T;
  }
  return P;
}

bool TrackerChain::predictPose(std::size_t k, std::int64_t stamp_ns, Eigen::Isometry3d& T) const {
  const LastPose& lp = last_pose_[k];
  if (lp.count == 0 || options_.predict_max_gap_s <= 0) return false;
  const double gap_s = 1e-9 * static_cast<double>(stamp_ns - lp.stamp_ns);
  if (gap_s > options_.predict_max_gap_s) return false;
  // Constant velocity of the translation from the two last poses; the rotation of the last.
  T = lp.T_T_S;
  if (lp.count == 2 && lp.stamp_ns > lp.prev_stamp_ns) {
    const double a = static_cast<double>(stamp_ns - lp.stamp_ns) /
                     static_cast<double>(lp.stamp_ns - lp.prev_stamp_ns);
    T.translation() += a * (lp.T_T_S.translation() - lp.prev_T_T_S.translation());
  }
  return true;
}

void TrackerChain::resolveCandidates(std::size_t k, std::int64_t stamp_ns,
                                     const std::vector<LedObservation>& candidates,
                                     std::vector<LedObservation>& leds, std::vector<int>& known,
                                     std::vector<char>& seen) const {
  if (!options_.predict_candidates || candidates.empty()) return;
  if (std::count_if(known.begin(), known.end(), [](int q) { return q >= 0; }) >=
      options_.predict_candidates_below)
    return;
  Eigen::Isometry3d T;
  if (!predictPose(k, stamp_ns, T)) return;
  const double motion_var = options_.predict_sigma_m * options_.predict_sigma_m;
  const std::size_t nb = scanner_leds_S_.size();
  // Every (candidate, unidentified body LED) within the gate.
  struct Hit {
    std::size_t c, j;
  };
  std::vector<Hit> hits;
  for (std::size_t c = 0; c < candidates.size(); ++c) {
    const Eigen::LDLT<Eigen::Matrix3d> C(candidates[c].cov_T +
                                         motion_var * Eigen::Matrix3d::Identity());
    for (std::size_t j = 0; j < nb; ++j) {
      if (seen[j]) continue;
      const Eigen::Vector3d r = candidates[c].p_T - T * scanner_leds_S_[j];
      if (r.dot(C.solve(r)) <= options_.fit.gate_chi2) hits.push_back({c, j});
    }
  }
  // A hit is taken when it is the only one of its candidate's left track, of its right track and
  // of its body LED.
  std::map<std::uint64_t, int> per_left, per_right;
  std::vector<int> per_body(nb, 0);
  for (const Hit& h : hits) {
    ++per_left[candidates[h.c].left_track];
    ++per_right[candidates[h.c].right_track];
    ++per_body[h.j];
  }
  for (const Hit& h : hits) {
    const LedObservation& o = candidates[h.c];
    if (per_left[o.left_track] != 1 || per_right[o.right_track] != 1 || per_body[h.j] != 1)
      continue;
    leds.push_back(o);
    known.push_back(static_cast<int>(h.j));
    seen[h.j] = 1;
  }
}

void TrackerChain::identifyByPrediction(std::size_t k, std::int64_t stamp_ns,
                                        const std::vector<LedObservation>& leds,
                                        std::vector<int>& known, std::vector<char>& seen) const {
  const auto n_known = std::count_if(known.begin(), known.end(), [](int q) { return q >= 0; });
  if (n_known >= options_.fit.min_leds) return;
  Eigen::Isometry3d T;
  if (!predictPose(k, stamp_ns, T)) return;
  const double motion_var = options_.predict_sigma_m * options_.predict_sigma_m;
  const std::size_t nb = scanner_leds_S_.size();
  std::vector<int> claim(nb, -1);  // observation claiming each body LED (-2: more than one)
  std::vector<int> pick(leds.size(), -1);
  for (std::size_t i = 0; i < leds.size(); ++i) {
    if (known[i] >= 0) continue;
    const Eigen::LDLT<Eigen::Matrix3d> C(leds[i].cov_T + motion_var * Eigen::Matrix3d::Identity());
    int best = -1, within = 0;
    double best_chi2 = options_.fit.gate_chi2;
    for (std::size_t j = 0; j < nb; ++j) {
      if (seen[j]) continue;
      const Eigen::Vector3d r = leds[i].p_T - T * scanner_leds_S_[j];
      const double chi2 = r.dot(C.solve(r));
      if (chi2 > options_.fit.gate_chi2) continue;
      ++within;
      if (chi2 <= best_chi2) {
        best_chi2 = chi2;
        best = static_cast<int>(j);
      }
    }
    if (within != 1) continue;  // none, or ambiguous
    pick[i] = best;
    int& c = claim[static_cast<std::size_t>(best)];
    c = c == -1 ? static_cast<int>(i) : -2;
  }
  for (std::size_t i = 0; i < leds.size(); ++i) {
    if (pick[i] < 0 || claim[static_cast<std::size_t>(pick[i])] != static_cast<int>(i)) continue;
    known[i] = pick[i];
    seen[static_cast<std::size_t>(pick[i])] = 1;
  }
}

StatusOr<ScannerPoseEstimate> TrackerChain::update(std::int64_t stamp_ns,
                                                   const std::vector<const LedFrame*>& frames) {
  const std::size_t n = trackerCount();
  if (frames.size() != n) return Status::invalidArgument("frames", "one entry per tracker");
  if (have_stamp_ && stamp_ns <= last_stamp_ns_)
    return Status::invalidArgument("stamp_ns", "must increase from step to step");
  have_stamp_ = true;
  last_stamp_ns_ = stamp_ns;
  ScannerPoseEstimate out;
  out.stamp_ns = stamp_ns;
  out.identified.assign(n, 0);

  // The scanner in every tracker that has a frame.
  std::vector<std::optional<BodyFit>> fits(n);
  // Per tracker: its frame's LEDs, then the candidate pairs resolved by prediction.
  std::vector<std::vector<LedObservation>> observed(n);
  for (std::size_t k = 0; k < n; ++k) {
    auto& identity = scanner_identity_[k];
    if (frames[k] == nullptr || (frames[k]->leds.empty() &&
                                 (!options_.predict_candidates || frames[k]->candidates.empty()))) {
      identity.clear();
      continue;
    }
    std::vector<LedObservation>& leds = observed[k];
    leds = frames[k]->leds;
    std::vector<int> known(leds.size(), -1);
    std::vector<char> seen(scanner_leds_S_.size(), 0);
    for (std::size_t i = 0; i < leds.size(); ++i) {
      const auto it = identity.find(leds[i].left_track);
      if (it == identity.end() || seen[static_cast<std::size_t>(it->second)]) continue;
      known[i] = it->second;
      seen[static_cast<std::size_t>(it->second)] = 1;
    }
    identifyByPrediction(k, stamp_ns, leds, known, seen);
    resolveCandidates(k, stamp_ns, frames[k]->candidates, leds, known, seen);
    StatusOr<BodyFit> fit = fitBody(leds, scanner_leds_S_, known, options_.fit);
    if (!fit) {
      // Too few LEDs for a pose this step (merged or hidden for a moment): the identities the
      // live tracks carry stay valid (000 Sect. 2.2.2: the KLT tracks carry the matching), so
      // keep those of the tracks seen now and forget the rest.
      std::map<std::uint64_t, int> kept;
      for (std::size_t i = 0; i < leds.size(); ++i)
        if (known[i] >= 0) kept[leds[i].left_track] = known[i];
      identity = std::move(kept);
      continue;
    }
    identity.clear();
    for (std::size_t i = 0; i < leds.size(); ++i)
      if (fit->body_index[i] >= 0) identity[leds[i].left_track] = fit->body_index[i];
    LastPose& lp = last_pose_[k];
    lp.prev_T_T_S = lp.T_T_S;
    lp.prev_stamp_ns = lp.stamp_ns;
    lp.T_T_S = fit->T_T_B.T;
    lp.stamp_ns = stamp_ns;
    lp.count = std::min(lp.count + 1, 2);
    out.identified[k] = fit->used;
    fits[k] = std::move(*fit);
  }

  // Links accumulate the frames of the tracker before them, the scanner's tracks left out.
  for (std::size_t k = 1; k < n; ++k) {
    if (links_[k - 1].frozen || frames[k - 1] == nullptr) continue;
    std::vector<std::uint64_t> exclude;
    for (const auto& [id, led] : scanner_identity_[k - 1]) exclude.push_back(id);
    if (Status s = addLinkObservation(k, *frames[k - 1], exclude); !s) return s;
  }

  // Hand-over (000, Sect. 2.2.2): the next tracker takes over once the scanner has emerged in
  // its view, or at once when the working tracker has lost it.
  const std::size_t w = working_;
  if (w + 1 < n) {
    const bool seen_next =
        fits[w + 1].has_value() && fits[w + 1]->used >= options_.handover_min_leds;
    emerged_frames_[w + 1] = seen_next ? emerged_frames_[w + 1] + 1 : 0;
    const bool lost = !fits[w].has_value();
    if (fits[w + 1].has_value() && (emerged_frames_[w + 1] >= options_.handover_frames || lost)) {
      StatusOr<PoseEstimate> P_next = trackerPose(w + 1);
      if (P_next) {
        if (fits[w].has_value()) {
          StatusOr<PoseEstimate> P_w = trackerPose(w);
          if (P_w) {
            const Eigen::Vector3d t_old = (P_w->T * fits[w]->T_T_B.T).translation();
            const Eigen::Vector3d t_new = (P_next->T * fits[w + 1]->T_T_B.T).translation();
            out.handover_jump_m = (t_old - t_new).norm();
          }
        }
        links_[w].frozen = true;  // link w + 1 (tracker w sees tracker w + 1)
        working_ = w + 1;
        out.handed_over = true;
      }
    }
  }
  out.working_tracker = working_;
  const std::optional<BodyFit>& fw = fits[working_];
  if (!fw.has_value()) return out;
  StatusOr<PoseEstimate> P = trackerPose(working_);
  if (!P) return out;
  out.valid = true;
  out.T_Tw_S = fw->T_T_B;
  // Eq. (8): the scanner in tau_1 through the chain.
  out.T_T1_S.T = P->T * fw->T_T_B.T;
  out.T_T1_S.cov = composePoseCovariance(P->T, P->cov, fw->T_T_B.T, fw->T_T_B.cov);
  out.leds_used = fw->used;
  out.rms_m = fw->rms_m;

  // Tracking error E_t (000, Sect. 3.2) from the working tracker's triangulated LEDs.
  const std::size_t ns = scanner_leds_S_.size();
  std::vector<const Eigen::Vector3d*> pos(ns, nullptr);
  const std::vector<LedObservation>& leds = observed[working_];
  for (std::size_t i = 0; i < leds.size(); ++i)
    if (fw->body_index[i] >= 0) pos[static_cast<std::size_t>(fw->body_index[i])] = &leds[i].p_T;
  if (!error_.has_reference) {
    const int need = options_.tracking_error_min_leds > 0
                         ? std::min(options_.tracking_error_min_leds, static_cast<int>(ns))
                         : static_cast<int>(ns);
    if (fw->used >= need) {
      int edges = 0;
      for (std::size_t i = 0; i < ns; ++i) {
        for (std::size_t j = i + 1; j < ns; ++j) {
          if (pos[i] == nullptr || pos[j] == nullptr) continue;
          reference_d_[i * ns + j] = (*pos[i] - *pos[j]).norm();
          ++edges;
        }
      }
      error_.has_reference = true;
      error_.reference_stamp_ns = stamp_ns;
      error_.reference_edges = edges;
    }
    return out;
  }
  double sum = 0;
  int edges = 0;
  for (std::size_t i = 0; i < ns; ++i) {
    if (pos[i] == nullptr) continue;
    for (std::size_t j = i + 1; j < ns; ++j) {
      if (pos[j] == nullptr || std::isnan(reference_d_[i * ns + j])) continue;
      sum += std::abs(reference_d_[i * ns + j] - (*pos[i] - *pos[j]).norm());
      ++edges;
    }
  }
  if (edges > 0) {
    out.tracking_error_m = sum / edges;
    out.tracking_error_edges = edges;
    ++error_.samples;
    error_.last_m = out.tracking_error_m;
    error_.mean_m += (out.tracking_error_m - error_.mean_m) / static_cast<double>(error_.samples);
    error_.max_m = std::max(error_.max_m, out.tracking_error_m);
  }
  return out;
}

std::vector<Eigen::Vector3d> alignPoints(const Eigen::Isometry3d& T_T1_S,
                                         const std::vector<Eigen::Vector3d>& points_S) {
  std::vector<Eigen::Vector3d> out;
  out.reserve(points_S.size());
  for (const Eigen::Vector3d& p : points_S) out.push_back(T_T1_S * p);  // Eq. (9)
  return out;
}

}  // namespace adit::tracking
