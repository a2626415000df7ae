#include "adit/tracking/survey_calibration.hpp"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <map>
#include <numeric>
#include <opencv2/imgproc.hpp>
#include <opencv2/video/tracking.hpp>
#include <optional>
#include <sstream>
#include <utility>

#include "adit/tracking/absolute_orientation.hpp"
#include "adit/tracking/calibration.hpp"
#include "adit/tracking/stereo_depth.hpp"

namespace adit::tracking {

namespace {

constexpr int kR = kRigParameterCount;    // 16 rig parameters
constexpr int kP = kSurveyRigParameters;  // 22 per rig
constexpr int kMount = kR;                // offset of the mount parameters within a rig
using Vector6 = Eigen::Matrix<double, 6, 1>;

Eigen::Matrix3d expSo3(const Eigen::Vector3d& w) {
  const double a = w.norm();
  if (a < 1e-300) return Eigen::Matrix3d::Identity();
  return Eigen::AngleAxisd(a, w / a).toRotationMatrix();
}

Eigen::Matrix3d skew(const Eigen::Vector3d& v) {
  Eigen::Matrix3d m;
  m << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return m;
}

// The basis of the right camera's translation parameters: the input baseline's direction u
// (its component is the scale reference and is never estimated), then e1 = e2 x u and
// e2 = u x y_L normalised (for a baseline along L's x: x, y, z).
Eigen::Matrix3d baselineBasis(const Eigen::Vector3d& t0) {
  const Eigen::Vector3d u =
      t0.norm() > 0 ? Eigen::Vector3d(t0.normalized()) : Eigen::Vector3d::UnitX();
  Eigen::Vector3d e2 = u.cross(Eigen::Vector3d::UnitY());
  if (e2.norm() < 1e-6) e2 = u.cross(Eigen::Vector3d::UnitZ());
  e2.normalize();
  Eigen::Matrix3d B;
  B.col(0) = u;
  B.col(1) = e2.cross(u);
  B.col(2) = e2;
  return B;
}

// A rig (and mount) after applying the shared parameters `d` (one rig's kP block) to `base`.
BodyRig applyRig(const BodyRig& base, const Eigen::Ref<const Eigen::VectorXd>& d) {
  BodyRig out = base;
  const auto cam = [&](CameraModel& c, const CameraModel& c0, int o) {
    c.fx_px = c0.fx_px * (1.0 + d(o));
    c.fy_px = c0.fy_px * (1.0 + d(o));
    c.cx_px = c0.cx_px + d(o + 1);
    c.cy_px = c0.cy_px + d(o + 2);
    c.distortion.k1 = c0.distortion.k1 + d(o + 3);
    c.distortion.k2 = c0.distortion.k2 + d(o + 4);
  };
  cam(out.rig.left, base.rig.left, static_cast<int>(RigParameter::kLeftFocalScale));
  cam(out.rig.right, base.rig.right, static_cast<int>(RigParameter::kRightFocalScale));
  const int ro = static_cast<int>(RigParameter::kRotationX);
  const int to = static_cast<int>(RigParameter::kTranslationX);
  out.rig.T_L_R.linear() = expSo3(d.segment<3>(ro)) * base.rig.T_L_R.linear();
  out.rig.T_L_R.translation() =
      base.rig.T_L_R.translation() + baselineBasis(base.rig.T_L_R.translation()) * d.segment<3>(to);
  out.T_B_L.linear() = expSo3(d.segment<3>(kMount)) * base.T_B_L.linear();
  out.T_B_L.translation() = base.T_B_L.translation() + d.segment<3>(kMount + 3);
  return out;
}

Eigen::Isometry3d applyPose(const Eigen::Isometry3d& T, const Vector6& d) {
  Eigen::Isometry3d out = T;
  out.linear() = expSo3(d.head<3>()) * T.linear();
  out.translation() = T.translation() + d.tail<3>();
  return out;
}

// Projection of p_C by `c` and its Jacobians: d px / d p_C (2x3) and d px / d (focal scale, cx,
// cy, k1, k2) (2x5), the focal scale relative to fx0 / fy0 (the input model's focal lengths).
bool projectWithJacobians(const CameraModel& c, double fx0, double fy0, const Eigen::Vector3d& p,
                          Eigen::Vector2d* px, Eigen::Matrix<double, 2, 3>* J_p,
                          Eigen::Matrix<double, 2, 5>* J_i) {
  if (!(p.z() > 1e-3)) return false;
  const double iz = 1.0 / p.z();
  const double x = p.x() * iz, y = p.y() * iz;
  const Distortion& d = c.distortion;
  const double r2 = x * x + y * y;
  const double radial = 1 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
  const double dradial = d.k1 + r2 * (2 * d.k2 + 3 * r2 * d.k3);
  const double xd = x * radial + 2 * d.p1 * x * y + d.p2 * (r2 + 2 * x * x);
  const double yd = y * radial + d.p1 * (r2 + 2 * y * y) + 2 * d.p2 * x * y;
  *px = Eigen::Vector2d(c.fx_px * xd + c.cx_px, c.fy_px * yd + c.cy_px);
  if (J_p) {
    Eigen::Matrix2d D;
    D(0, 0) = radial + 2 * x * x * dradial + 2 * d.p1 * y + 6 * d.p2 * x;
    D(0, 1) = 2 * x * y * dradial + 2 * d.p1 * x + 2 * d.p2 * y;
    D(1, 0) = 2 * x * y * dradial + 2 * d.p1 * x + 2 * d.p2 * y;
    D(1, 1) = radial + 2 * y * y * dradial + 6 * d.p1 * y + 2 * d.p2 * x;
    Eigen::Matrix<double, 2, 3> Jn;
    Jn << iz, 0, -x * iz, 0, iz, -y * iz;
    const Eigen::Matrix2d F = Eigen::Vector2d(c.fx_px, c.fy_px).asDiagonal();
    *J_p = F * D * Jn;
  }
  if (J_i) {
    J_i->setZero();
    (*J_i)(0, 0) = fx0 * xd;
    (*J_i)(1, 0) = fy0 * yd;
    (*J_i)(0, 1) = 1;
    (*J_i)(1, 2) = 1;
    (*J_i)(0, 3) = c.fx_px * x * r2;
    (*J_i)(1, 3) = c.fy_px * y * r2;
    (*J_i)(0, 4) = c.fx_px * x * r2 * r2;
    (*J_i)(1, 4) = c.fy_px * y * r2 * r2;
  }
  return true;
}

// triangulateRawMidpoint within the depths a tunnel's features can have.
std::optional<Eigen::Vector3d> triangulate(const StereoRig& rig, const Eigen::Vector2d& uL,
                                           const Eigen::Vector2d& uR) {
  const auto p = triangulateRawMidpoint(rig, uL, uR);
  if (!p || !p->allFinite() || p->z() < 0.05 || p->z() > 100) return std::nullopt;
  return p;
}

// One image observation (one camera) of a point.
struct Obs {
  std::size_t frame = 0;
  std::size_t rig = 0;
  int camera = 0;  // 0 left, 1 right
  Eigen::Vector2d px = Eigen::Vector2d::Zero();
  bool inlier = true;
};

struct Point {
  Eigen::Vector3d X_W = Eigen::Vector3d::Zero();
  std::size_t first = 0, count = 0;  // into Problem::obs
  bool active = true;
};

struct Problem {
  std::vector<BodyRig> base;  // input rigs
  std::vector<Obs> obs;
  std::vector<Point> points;
  std::size_t frames = 0;
  std::size_t parameters = 0;  // kP x rigs
  // Per shared parameter, the prior's information in the residuals' units (pixel_sigma_px /
  // prior sigma)^2; 0 = no prior.
  Eigen::VectorXd prior_information;
};

struct State {
  std::vector<Eigen::Isometry3d> T_W_B;
  std::vector<Eigen::Vector3d> X_W;
  Eigen::VectorXd p;  // shared parameters (corrections from the input)
};

// Per rig, the quantities every observation needs.
struct RigCache {
  BodyRig rig;
  Eigen::Matrix3d R_L_B, R_R_L;
  Eigen::Vector3d t_B_L, t_L_R;
  Eigen::Matrix3d baseline_basis;
};

std::vector<RigCache> rigCaches(const Problem& pr, const Eigen::VectorXd& p) {
  std::vector<RigCache> out(pr.base.size());
  for (std::size_t r = 0; r < pr.base.size(); ++r) {
    out[r].rig = applyRig(pr.base[r], p.segment(static_cast<Eigen::Index>(r) * kP, kP));
    out[r].R_L_B = out[r].rig.T_B_L.linear().transpose();
    out[r].t_B_L = out[r].rig.T_B_L.translation();
    out[r].R_R_L = out[r].rig.rig.T_L_R.linear().transpose();
    out[r].t_L_R = out[r].rig.rig.T_L_R.translation();
    out[r].baseline_basis = baselineBasis(pr.base[r].rig.T_L_R.translation());
  }
  return out;
}

// The column layout of the reduced system: poses of frames 1..F-1 (6 each), then the estimated
// shared parameters.
// A segment's first frame (the gauge of its poses, SurveyCalibrationOptions::allow_segments)
// keeps its columns, unobserved (regularised in reduce()).
struct Layout {
  std::size_t frames = 0;
  std::vector<int> param_col;  // per shared parameter: column or -1 (fixed)
  std::vector<bool> gauge;     // per frame: its pose is fixed (frame 0, a segment's first)
  int n = 0;
  int poseCol(std::size_t f) const {
    return f == 0 || (f < gauge.size() && gauge[f]) ? -1 : static_cast<int>(6 * (f - 1));
  }
};

// tie[k] (when given): the parameter whose column k shares (k itself if none; the tied-to
// parameter comes first). A tied parameter is estimated with its partner, so `estimated` is read
// only for untied ones; its correction equals its partner's.
Layout makeLayout(std::size_t frames, const std::vector<bool>& estimated,
                  const std::vector<bool>& gauge, const std::vector<std::size_t>& tie = {}) {
  Layout l;
  l.frames = frames;
  l.gauge = gauge;
  int c = static_cast<int>(6 * (frames - 1));
  l.param_col.assign(estimated.size(), -1);
  for (std::size_t k = 0; k < estimated.size(); ++k) {
    if (k < tie.size() && tie[k] != k) {
      l.param_col[k] = l.param_col[tie[k]];
      continue;
    }
    if (estimated[k]) l.param_col[k] = c++;
  }
  l.n = c;
  return l;
}

// Residual (predicted - observed) of one observation and, optionally, its Jacobians: J_X (2x3)
// and up to 23 reduced-system columns (cols[i] < 0: not in the system).
struct Linearized {
  Eigen::Vector2d r = Eigen::Vector2d::Zero();
  Eigen::Matrix<double, 2, 3> J_X = Eigen::Matrix<double, 2, 3>::Zero();
  std::array<int, 24> cols{};
  Eigen::Matrix<double, 2, 24> J = Eigen::Matrix<double, 2, 24>::Zero();
  int m = 0;
};

bool evaluate(const Problem& pr, const std::vector<RigCache>& rc, const State& s,
              const Layout* layout, const Obs& o, const Eigen::Vector3d& X_W, Linearized* out) {
  const RigCache& c = rc[o.rig];
  const Eigen::Isometry3d& T = s.T_W_B[o.frame];
  const Eigen::Matrix3d R_B_W = T.linear().transpose();
  const Eigen::Vector3d Xt = X_W - T.translation();
  const Eigen::Vector3d X_B = R_B_W * Xt;
  const Eigen::Vector3d p_L = c.R_L_B * (X_B - c.t_B_L);
  const bool right = o.camera == 1;
  const Eigen::Vector3d p_C = right ? Eigen::Vector3d(c.R_R_L * (p_L - c.t_L_R)) : p_L;
  const CameraModel& cam = right ? c.rig.rig.right : c.rig.rig.left;
  const CameraModel& cam0 = right ? pr.base[o.rig].rig.right : pr.base[o.rig].rig.left;
  Eigen::Vector2d px;
  Eigen::Matrix<double, 2, 3> Jp;
  Eigen::Matrix<double, 2, 5> Ji;
  if (!projectWithJacobians(cam, cam0.fx_px, cam0.fy_px, p_C, &px, layout ? &Jp : nullptr,
                            layout ? &Ji : nullptr))
    return false;
  out->r = px - o.px;
  if (!layout) return true;
  // d p_C / d p_L
  const Eigen::Matrix3d M = right ? c.R_R_L : Eigen::Matrix3d::Identity();
  const Eigen::Matrix<double, 2, 3> J_L = Jp * M;         // d px / d p_L
  const Eigen::Matrix<double, 2, 3> J_B = J_L * c.R_L_B;  // d px / d X_B
  out->J_X = J_B * R_B_W;
  out->m = 0;
  const auto push = [&](int col, const Eigen::Vector2d& j) {
    if (col < 0) return;
    out->cols[static_cast<std::size_t>(out->m)] = col;
    out->J.col(out->m) = j;
    ++out->m;
  };
  const int pc = layout->poseCol(o.frame);
  if (pc >= 0) {
    const Eigen::Matrix<double, 2, 3> Jw = J_B * R_B_W * skew(Xt);
    const Eigen::Matrix<double, 2, 3> Jt = -J_B * R_B_W;
    for (int k = 0; k < 3; ++k) push(pc + k, Jw.col(k));
    for (int k = 0; k < 3; ++k) push(pc + 3 + k, Jt.col(k));
  }
  const int base = static_cast<int>(o.rig) * kP;
  const auto col = [&](int k) { return layout->param_col[static_cast<std::size_t>(base + k)]; };
  const int io = right ? static_cast<int>(RigParameter::kRightFocalScale)
                       : static_cast<int>(RigParameter::kLeftFocalScale);
  for (int k = 0; k < 5; ++k) push(col(io + k), Ji.col(k));
  if (right) {
    const Eigen::Matrix<double, 2, 3> Jw = Jp * c.R_R_L * skew(p_L - c.t_L_R);
    const Eigen::Matrix<double, 2, 3> Jt = -Jp * c.R_R_L * c.baseline_basis;
    const int ro = static_cast<int>(RigParameter::kRotationX);
    const int to = static_cast<int>(RigParameter::kTranslationX);
    for (int k = 0; k < 3; ++k) push(col(ro + k), Jw.col(k));
    for (int k = 0; k < 3; ++k) push(col(to + k), Jt.col(k));
  }
  {
    const Eigen::Matrix<double, 2, 3> Jw = J_L * c.R_L_B * skew(X_B - c.t_B_L);
    const Eigen::Matrix<double, 2, 3> Jt = -J_L * c.R_L_B;
    for (int k = 0; k < 3; ++k) push(col(kMount + k), Jw.col(k));
    for (int k = 0; k < 3; ++k) push(col(kMount + 3 + k), Jt.col(k));
  }
  return true;
}

double huberWeight(double norm, double k) { return norm <= k ? 1.0 : k / norm; }
double huberCost(double norm, double k) { return norm <= k ? norm * norm : 2 * k * norm - k * k; }

struct CostSummary {
  double cost = 0;            // robust
  double weighted_sq = 0;     // sum w |r|^2 (IRLS weights at this state)
  double sq = 0;              // sum |r|^2
  std::size_t residuals = 0;  // image coordinates
  bool valid = true;
};

CostSummary cost(const Problem& pr, const State& s, double huber_px) {
  const std::vector<RigCache> rc = rigCaches(pr, s.p);
  CostSummary out;
  Linearized lin;
  for (std::size_t j = 0; j < pr.points.size(); ++j) {
    const Point& pt = pr.points[j];
    if (!pt.active) continue;
    for (std::size_t i = pt.first; i < pt.first + pt.count; ++i) {
      const Obs& o = pr.obs[i];
      if (!o.inlier) continue;
      if (!evaluate(pr, rc, s, nullptr, o, s.X_W[j], &lin)) {
        out.valid = false;
        out.cost += 1e6;
        continue;
      }
      const double n = lin.r.norm();
      out.cost += huberCost(n, huber_px);
      out.weighted_sq += huberWeight(n, huber_px) * n * n;
      out.sq += n * n;
      out.residuals += 2;
    }
  }
  out.cost += (pr.prior_information.array() * s.p.array().square()).sum();
  return out;
}

// The reduced normal equations (points eliminated) at state s with Marquardt damping lambda,
// plus what back-substitution needs.
struct Reduced {
  Eigen::MatrixXd S;       // n x n
  Eigen::VectorXd b;       // n (negative gradient, reduced)
  Eigen::VectorXd diag_H;  // diagonal of H_yy before elimination (undamped)
  struct PointBlock {
    Eigen::Matrix3d H_inv = Eigen::Matrix3d::Zero();
    Eigen::Vector3d g = Eigen::Vector3d::Zero();
    std::vector<int> cols;
    Eigen::Matrix<double, 3, Eigen::Dynamic> W;
    bool used = false;
  };
  std::vector<PointBlock> points;
};

Reduced reduce(const Problem& pr, const State& s, const Layout& layout, double lambda,
               double huber_px, bool with_prior = true) {
  const std::vector<RigCache> rc = rigCaches(pr, s.p);
  Reduced red;
  const int n = layout.n;
  red.S = Eigen::MatrixXd::Zero(n, n);
  red.b = Eigen::VectorXd::Zero(n);
  red.diag_H = Eigen::VectorXd::Zero(n);
  red.points.resize(pr.points.size());
  std::vector<int> local(static_cast<std::size_t>(n), -1);
  Linearized lin;
  std::vector<Linearized> lins;
  std::vector<double> ws;
  for (std::size_t j = 0; j < pr.points.size(); ++j) {
    const Point& pt = pr.points[j];
    Reduced::PointBlock& pb = red.points[j];
    if (!pt.active) continue;
    lins.clear();
    ws.clear();
    Eigen::Matrix3d Hxx = Eigen::Matrix3d::Zero();
    Eigen::Vector3d gx = Eigen::Vector3d::Zero();
    for (std::size_t i = pt.first; i < pt.first + pt.count; ++i) {
      const Obs& o = pr.obs[i];
      if (!o.inlier) continue;
      if (!evaluate(pr, rc, s, &layout, o, s.X_W[j], &lin)) continue;
      const double w = huberWeight(lin.r.norm(), huber_px);
      Hxx += w * lin.J_X.transpose() * lin.J_X;
      gx -= w * lin.J_X.transpose() * lin.r;
      lins.push_back(lin);
      ws.push_back(w);
    }
    if (lins.size() < 3) continue;
    Eigen::Matrix3d Hd = Hxx;
    Hd.diagonal() *= 1.0 + lambda;
    const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es(Hd);
    if (!(es.eigenvalues()(0) > 1e-12 * std::max(1e-300, es.eigenvalues()(2)))) continue;
    pb.used = true;
    pb.H_inv = Hd.inverse();
    pb.g = gx;
    pb.cols.clear();
    for (const Linearized& l : lins)
      for (int a = 0; a < l.m; ++a) {
        const int c = l.cols[static_cast<std::size_t>(a)];
        if (local[static_cast<std::size_t>(c)] < 0) {
          local[static_cast<std::size_t>(c)] = static_cast<int>(pb.cols.size());
          pb.cols.push_back(c);
        }
      }
    const auto U = static_cast<Eigen::Index>(pb.cols.size());
    pb.W = Eigen::Matrix<double, 3, Eigen::Dynamic>::Zero(3, U);
    for (std::size_t q = 0; q < lins.size(); ++q) {
      const Linearized& l = lins[q];
      const double w = ws[q];
      const Eigen::Matrix<double, 3, 2> JXw = w * l.J_X.transpose();
      for (int a = 0; a < l.m; ++a) {
        const int ca = l.cols[static_cast<std::size_t>(a)];
        pb.W.col(local[static_cast<std::size_t>(ca)]) += JXw * l.J.col(a);
        red.b(ca) -= w * l.J.col(a).dot(l.r);
        red.diag_H(ca) += w * l.J.col(a).squaredNorm();
        for (int bb = 0; bb < l.m; ++bb) {
          const int cb = l.cols[static_cast<std::size_t>(bb)];
          red.S(ca, cb) += w * l.J.col(a).dot(l.J.col(bb));
        }
      }
    }
    const Eigen::Matrix<double, 3, Eigen::Dynamic> HW = pb.H_inv * pb.W;
    const Eigen::MatrixXd upd = pb.W.transpose() * HW;
    const Eigen::VectorXd bu = HW.transpose() * gx;
    for (Eigen::Index a = 0; a < U; ++a) {
      const int ca = pb.cols[static_cast<std::size_t>(a)];
      red.b(ca) -= bu(a);
      for (Eigen::Index bb = 0; bb < U; ++bb)
        red.S(ca, pb.cols[static_cast<std::size_t>(bb)]) -= upd(a, bb);
    }
    for (int c : pb.cols) local[static_cast<std::size_t>(c)] = -1;
  }
  if (with_prior)
    for (std::size_t k = 0; k < layout.param_col.size(); ++k) {
      const int c = layout.param_col[k];
      const double info = pr.prior_information(static_cast<Eigen::Index>(k));
      if (c < 0 || info <= 0) continue;
      red.S(c, c) += info;
      red.b(c) -= info * s.p(static_cast<Eigen::Index>(k));
    }
  for (int i = 0; i < n; ++i) {
    const double d = red.diag_H(i);
    red.S(i, i) += lambda * (d > 0 ? d : 1.0);
    if (d <= 0) red.S(i, i) += 1.0;  // a column nothing observes: keep the system regular
  }
  return red;
}

State applyStep(const Problem& pr, const State& s, const Layout& layout, const Reduced& red,
                const Eigen::VectorXd& dy) {
  State out = s;
  for (std::size_t f = 1; f < s.T_W_B.size(); ++f)
    if (layout.poseCol(f) >= 0)
      out.T_W_B[f] = applyPose(s.T_W_B[f], dy.segment<6>(layout.poseCol(f)));
  for (std::size_t k = 0; k < layout.param_col.size(); ++k)
    if (layout.param_col[k] >= 0) out.p(static_cast<Eigen::Index>(k)) += dy(layout.param_col[k]);
  for (std::size_t j = 0; j < pr.points.size(); ++j) {
    const Reduced::PointBlock& pb = red.points[j];
    if (!pb.used) continue;
    Eigen::Vector3d rhs = pb.g;
    for (std::size_t a = 0; a < pb.cols.size(); ++a)
      rhs -= pb.W.col(static_cast<Eigen::Index>(a)) * dy(pb.cols[a]);
    out.X_W[j] += pb.H_inv * rhs;
  }
  return out;
}

struct SolveReport {
  int iterations = 0;
  bool converged = false;
  double last_relative_decrease = 0;
};

SolveReport levenbergMarquardt(const Problem& pr, State* s, const Layout& layout,
                               const SurveyCalibrationOptions& o, double huber_px) {
  SolveReport rep;
  double lambda = o.initial_lambda;
  double c0 = cost(pr, *s, huber_px).cost;
  for (int it = 0; it < o.max_iterations; ++it) {
    rep.iterations = it + 1;
    bool accepted = false;
    while (lambda < 1e12) {
      const Reduced red = reduce(pr, *s, layout, lambda, huber_px);
      const Eigen::LDLT<Eigen::MatrixXd> ldlt(red.S);
      if (ldlt.info() != Eigen::Success) {
        lambda *= 10;
        continue;
      }
      const Eigen::VectorXd dy = ldlt.solve(red.b);
      if (!dy.allFinite()) {
        lambda *= 10;
        continue;
      }
      const State cand = applyStep(pr, *s, layout, red, dy);
      const CostSummary cs = cost(pr, cand, huber_px);
      if (cs.valid && cs.cost < c0) {
        rep.last_relative_decrease = (c0 - cs.cost) / std::max(1e-300, c0);
        *s = cand;
        c0 = cs.cost;
        lambda = std::max(1e-12, lambda / 10);
        accepted = true;
        break;
      }
      lambda *= 10;
    }
    if (!accepted) {  // no step decreases the cost: at a minimum (to the damping's resolution)
      rep.converged = true;
      rep.last_relative_decrease = 0;
      return rep;
    }
    if (rep.last_relative_decrease < o.cost_tolerance) {
      rep.converged = true;
      return rep;
    }
  }
  rep.converged = rep.last_relative_decrease < 1e-6;
  return rep;
}

// The shared parameters' information with poses and points eliminated (undamped), over the
// columns of `layout`'s estimated parameters, and diag(H) of those parameters before elimination.
std::pair<Eigen::MatrixXd, Eigen::VectorXd> sharedInformation(const Problem& pr, const State& s,
                                                              const Layout& layout, double huber_px,
                                                              bool with_prior) {
  const Reduced red = reduce(pr, s, layout, 0.0, huber_px, with_prior);
  const int np = static_cast<int>(6 * (layout.frames - 1));
  const int ns = layout.n - np;
  const Eigen::MatrixXd A = red.S.topLeftCorner(np, np);
  const Eigen::MatrixXd B = red.S.topRightCorner(np, ns);
  const Eigen::MatrixXd C = red.S.bottomRightCorner(ns, ns);
  Eigen::MatrixXd Sm = C;
  if (np > 0) {
    const Eigen::LDLT<Eigen::MatrixXd> ldlt(A);
    Sm -= B.transpose() * ldlt.solve(B);
  }
  return {0.5 * (Sm + Sm.transpose()), red.diag_H.tail(ns)};
}

}  // namespace

// ---- names ----------------------------------------------------------------------------------

std::string surveyParameterName(int index) {
  if (index < 0) return "invalid";
  const int rig = index / kP, k = index % kP;
  std::string name = "rig" + std::to_string(rig) + ".";
  if (k < kR) return name + rigParameterName(static_cast<RigParameter>(k));
  static const char* const kMountNames[kSurveyMountParameters] = {
      "mount.rotation_x",    "mount.rotation_y",    "mount.rotation_z",
      "mount.translation_x", "mount.translation_y", "mount.translation_z"};
  return name + kMountNames[k - kR];
}

// ---- left-right patch refinement ------------------------------------------------------------

namespace {

// Bilinear sample of a CV_32FC1 image; false outside [0, cols - 1] x [0, rows - 1].
inline bool sampleBilinear(const cv::Mat& img, double x, double y, double* v) {
  if (!(x >= 0 && y >= 0 && x <= img.cols - 1 && y <= img.rows - 1)) return false;
  const int x0 = std::min(static_cast<int>(x), img.cols - 2);
  const int y0 = std::min(static_cast<int>(y), img.rows - 2);
  const double fx = x - x0, fy = y - y0;
  const float* r0 = img.ptr<float>(y0);
  const float* r1 = img.ptr<float>(y0 + 1);
  *v =
      (1 - fy) * ((1 - fx) * r0[x0] + fx * r0[x0 + 1]) + fy * ((1 - fx) * r1[x0] + fx * r1[x0 + 1]);
  return true;
}

// The image at (x, y) and its central differences over one pixel (the patch refinements'
// gradient, so the Gauss-Newton steps of refineStereoPatch and refineAffinePatch agree).
inline bool sampleWithGradient(const cv::Mat& img, double x, double y, double* v, double* dx,
                               double* dy) {
  double xp, xm, yp, ym;
  if (!sampleBilinear(img, x, y, v) || !sampleBilinear(img, x + 0.5, y, &xp) ||
      !sampleBilinear(img, x - 0.5, y, &xm) || !sampleBilinear(img, x, y + 0.5, &yp) ||
      !sampleBilinear(img, x, y - 0.5, &ym))
    return false;
  *dx = xp - xm;
  *dy = yp - ym;
  return true;
}

}  // namespace

std::optional<LeftRightRefinement> refineStereoPatch(const cv::Mat& src, const cv::Mat& dst,
                                                     const Eigen::Vector2d& src_px,
                                                     const Eigen::Vector2d& dst_guess_px,
                                                     const LeftRightRefineOptions& o,
                                                     double slope_x0, double slope_y0) {
  if (src.type() != CV_32FC1 || dst.type() != CV_32FC1 || src.cols < 4 || dst.cols < 4 ||
      src.rows < 4 || dst.rows < 4 || o.radius_px < 1)
    return std::nullopt;
  const int r = o.radius_px;
  const int side = 2 * r + 1;
  const auto n = static_cast<std::size_t>(side * side);
  // The template: bilinear samples of src at src_px + (u, v).
  std::vector<double> T(n);
  std::vector<int> U(n), V(n);
  {
    std::size_t i = 0;
    for (int v = -r; v <= r; ++v)
      for (int u = -r; u <= r; ++u, ++i) {
        if (!sampleBilinear(src, src_px.x() + u, src_px.y() + v, &T[i])) return std::nullopt;
        U[i] = u;
        V[i] = v;
      }
  }
  const bool affine = o.model == LeftRightModel::kAffine;
  // Parameters: centre x, centre y, (s_x, s_y), gain, offset.
  const int k = affine ? 6 : 4;
  Eigen::VectorXd p(k);
  if (affine)
    p << dst_guess_px.x(), dst_guess_px.y(), slope_x0, slope_y0, 1.0, 0.0;
  else
    p << dst_guess_px.x(), dst_guess_px.y(), 1.0, 0.0;
  const int ig = affine ? 4 : 2;  // gain index
  Eigen::MatrixXd H(k, k);
  Eigen::VectorXd g(k), J(k);
  LeftRightRefinement out;
  double ssq = 0;
  for (int it = 0; it < o.max_iterations; ++it) {
    H.setZero();
    g.setZero();
    ssq = 0;
    const double sx = affine ? p(2) : 0.0, sy = affine ? p(3) : 0.0;
    const double gain = p(ig), off = p(ig + 1);
    for (std::size_t i = 0; i < n; ++i) {
      const double x = p(0) + (1 + sx) * U[i] + sy * V[i];
      const double y = p(1) + V[i];
      double D, Dx, Dy;
      if (!sampleWithGradient(dst, x, y, &D, &Dx, &Dy)) return std::nullopt;
      const double gx = gain * Dx, gy = gain * Dy;
      const double res = gain * D + off - T[i];
      J(0) = gx;
      J(1) = gy;
      if (affine) {
        J(2) = gx * U[i];
        J(3) = gx * V[i];
      }
      J(ig) = D;
      J(ig + 1) = 1;
      H.selfadjointView<Eigen::Lower>().rankUpdate(J);
      g += J * res;
      ssq += res * res;
    }
    const Eigen::MatrixXd Hf = H.selfadjointView<Eigen::Lower>();
    const Eigen::LDLT<Eigen::MatrixXd> ldlt(Hf);
    if (ldlt.info() != Eigen::Success || !(ldlt.vectorD().minCoeff() > 1e-12)) return std::nullopt;
    const Eigen::VectorXd step = -ldlt.solve(g);
    if (!step.allFinite()) return std::nullopt;
    p += step;
    out.iterations = it + 1;
    if ((p.head<2>() - dst_guess_px).norm() > o.max_shift_px) return std::nullopt;
    if (affine && (std::abs(p(2)) > o.max_slope || std::abs(p(3)) > o.max_slope))
      return std::nullopt;
    double move = step.head<2>().norm();
    if (affine) move = std::max(move, r * step.segment<2>(2).norm());
    if (move < o.step_tolerance_px) break;
  }
  // Covariance at the solution: sigma^2 H^-1, sigma^2 = residual SSE / (n - k) (last
  // linearisation; the final step is below the tolerance).
  const Eigen::MatrixXd Hf = H.selfadjointView<Eigen::Lower>();
  const Eigen::MatrixXd C = Hf.inverse();
  const double s2 = ssq / static_cast<double>(static_cast<int>(n) - k);
  out.dst_px = p.head<2>();
  if (affine) {
    out.slope_x = p(2);
    out.slope_y = p(3);
  }
  out.gain = p(ig);
  out.offset = p(ig + 1);
  out.sigma_x_px = std::sqrt(std::max(0.0, s2 * C(0, 0)));
  out.rms = std::sqrt(ssq / static_cast<double>(n));
  {
    double m1 = 0, m2 = 0;
    for (double t : T) {
      m1 += t;
      m2 += t * t;
    }
    m1 /= static_cast<double>(n);
    out.template_std = std::sqrt(std::max(0.0, m2 / static_cast<double>(n) - m1 * m1));
  }
  if (!out.dst_px.allFinite() || !(out.gain > 0)) return std::nullopt;
  return out;
}

std::optional<LeftRightMatch> matchLeftRight(const cv::Mat& left, const cv::Mat& right,
                                             const Eigen::Vector2d& left_px,
                                             const Eigen::Vector2d& right_guess_px,
                                             const LeftRightRefineOptions& options) {
  const auto fwd = refineStereoPatch(left, right, left_px, right_guess_px, options);
  if (!fwd) return std::nullopt;
  // The inverse of x_R - c_R = (1 + s_x) u + s_y v, y_R - c_R.y = v: u = (U - s_y v) / (1 + s_x).
  const double ix = 1.0 / (1.0 + fwd->slope_x) - 1.0;
  const double iy = -fwd->slope_y / (1.0 + fwd->slope_x);
  const auto bwd = refineStereoPatch(right, left, fwd->dst_px, left_px, options, ix, iy);
  if (!bwd) return std::nullopt;
  LeftRightMatch m;
  m.right_px = fwd->dst_px;
  m.disparity_px = left_px.x() - fwd->dst_px.x();
  m.slope_x = fwd->slope_x;
  m.slope_y = fwd->slope_y;
  m.sigma_x_px = fwd->sigma_x_px;
  m.left_right_px = (bwd->dst_px - left_px).norm();
  m.residual_rel = fwd->rms / std::max(1e-12, fwd->template_std);
  return m;
}

namespace {

// The template of refineAffinePatch: bilinear samples of src at src_px + (u, v), |u|, |v| <= r.
bool sampleTemplate(const cv::Mat& src, const Eigen::Vector2d& src_px, int r,
                    std::vector<float>* T) {
  const int side = 2 * r + 1;
  T->resize(static_cast<std::size_t>(side * side));
  std::size_t i = 0;
  for (int v = -r; v <= r; ++v)
    for (int u = -r; u <= r; ++u, ++i) {
      double s;
      if (!sampleBilinear(src, src_px.x() + u, src_px.y() + v, &s)) return false;
      (*T)[i] = static_cast<float>(s);
    }
  return true;
}

std::optional<AffinePatchRefinement> refineAffineTemplate(const std::vector<float>& T, int r,
                                                          const cv::Mat& dst,
                                                          const Eigen::Vector2d& dst_guess_px,
                                                          const Eigen::Matrix2d& A0,
                                                          const AffinePatchOptions& o) {
  const int side = 2 * r + 1;
  const auto n = static_cast<std::size_t>(side * side);
  if (T.size() != n || dst.type() != CV_32FC1 || dst.cols < 4 || dst.rows < 4) return std::nullopt;
  // Parameters: centre x, y; A - I (a11, a12, a21, a22); gain; offset.
  Eigen::Matrix<double, 8, 1> p;
  p << dst_guess_px.x(), dst_guess_px.y(), A0(0, 0) - 1, A0(0, 1), A0(1, 0), A0(1, 1) - 1, 1.0, 0.0;
  Eigen::Matrix<double, 8, 8> H;
  Eigen::Matrix<double, 8, 1> g, J;
  AffinePatchRefinement out;
  double ssq = 0;
  for (int it = 0; it < o.max_iterations; ++it) {
    H.setZero();
    g.setZero();
    ssq = 0;
    const double a11 = 1 + p(2), a12 = p(3), a21 = p(4), a22 = 1 + p(5), gain = p(6), off = p(7);
    std::size_t i = 0;
    for (int v = -r; v <= r; ++v)
      for (int u = -r; u <= r; ++u, ++i) {
        const double x = p(0) + a11 * u + a12 * v;
        const double y = p(1) + a21 * u + a22 * v;
        double D, Dx, Dy;
        if (!sampleWithGradient(dst, x, y, &D, &Dx, &Dy)) return std::nullopt;
        const double gx = gain * Dx, gy = gain * Dy;
        const double res = gain * D + off - T[i];
        J << gx, gy, gx * u, gx * v, gy * u, gy * v, D, 1.0;
        H.selfadjointView<Eigen::Lower>().rankUpdate(J);
        g += J * res;
        ssq += res * res;
      }
    const Eigen::Matrix<double, 8, 8> Hf = H.selfadjointView<Eigen::Lower>();
    const Eigen::LDLT<Eigen::Matrix<double, 8, 8>> ldlt(Hf);
    if (ldlt.info() != Eigen::Success || !(ldlt.vectorD().minCoeff() > 1e-12)) return std::nullopt;
    const Eigen::Matrix<double, 8, 1> step = -ldlt.solve(g);
    if (!step.allFinite()) return std::nullopt;
    p += step;
    out.iterations = it + 1;
    if ((p.head<2>() - dst_guess_px).norm() > o.max_shift_px) return std::nullopt;
    if (p.segment<4>(2).cwiseAbs().maxCoeff() > o.max_deformation) return std::nullopt;
    const double move = std::max(step.head<2>().norm(), r * step.segment<4>(2).norm());
    if (move < o.step_tolerance_px) break;
  }
  const Eigen::Matrix<double, 8, 8> Hf = H.selfadjointView<Eigen::Lower>();
  const Eigen::Matrix<double, 8, 8> C = Hf.inverse();
  const double s2 = ssq / static_cast<double>(static_cast<int>(n) - 8);
  out.dst_px = p.head<2>();
  out.A << 1 + p(2), p(3), p(4), 1 + p(5);
  out.gain = p(6);
  out.offset = p(7);
  out.sigma_px = std::sqrt(std::max(0.0, s2 * std::max(C(0, 0), C(1, 1))));
  out.rms = std::sqrt(ssq / static_cast<double>(n));
  double m1 = 0, m2 = 0;
  for (float t : T) {
    m1 += t;
    m2 += static_cast<double>(t) * t;
  }
  m1 /= static_cast<double>(n);
  out.template_std = std::sqrt(std::max(0.0, m2 / static_cast<double>(n) - m1 * m1));
  if (!out.dst_px.allFinite() || !(out.gain > 0)) return std::nullopt;
  return out;
}

}  // namespace

std::optional<AffinePatchRefinement> refineAffinePatch(const cv::Mat& src, const cv::Mat& dst,
                                                       const Eigen::Vector2d& src_px,
                                                       const Eigen::Vector2d& dst_guess_px,
                                                       const Eigen::Matrix2d& A0,
                                                       const AffinePatchOptions& options) {
  if (src.type() != CV_32FC1 || options.radius_px < 1) return std::nullopt;
  std::vector<float> T;
  if (!sampleTemplate(src, src_px, options.radius_px, &T)) return std::nullopt;
  return refineAffineTemplate(T, options.radius_px, dst, dst_guess_px, A0, options);
}

// ---- options --------------------------------------------------------------------------------

Status SurveyTrackOptions::validate() const {
  const auto bad = [](const std::string& f, const char* m) {
    return Status::invalidArgument("options." + f, m);
  };
  // The two patch refinements (temporal, left-right) share their iteration settings.
  const auto patchRefinement = [&bad](const auto& p, const std::string& name) {
    if (p.radius_px < 2 || p.radius_px > 15) return bad(name + ".radius_px", "must be in [2, 15]");
    if (p.max_iterations < 1) return bad(name + ".max_iterations", "must be at least 1");
    if (!(p.step_tolerance_px > 0)) return bad(name + ".step_tolerance_px", "must be positive");
    if (!(p.max_shift_px > 0)) return bad(name + ".max_shift_px", "must be positive");
    return Status::ok();
  };
  if (max_features_per_rig < 8) return bad("max_features_per_rig", "must be at least 8");
  if (min_distance_px < 1) return bad("min_distance_px", "must be at least 1");
  if (!(quality_level > 0 && quality_level < 1)) return bad("quality_level", "must be in (0, 1)");
  if (border_px < 0) return bad("border_px", "must not be negative");
  if (klt_window_px < 5 || klt_window_px % 2 == 0)
    return bad("klt_window_px", "must be odd and at least 5");
  if (klt_levels < 0 || klt_levels > 6) return bad("klt_levels", "must be in [0, 6]");
  if (!(max_forward_backward_px > 0)) return bad("max_forward_backward_px", "must be positive");
  if (max_track_frames < 2) return bad("max_track_frames", "must be at least 2");
  if (Status s = patchRefinement(temporal, "temporal"); !s.isOk()) return s;
  if (!(temporal.max_deformation > 0 && temporal.max_deformation < 1))
    return bad("temporal.max_deformation", "must be in (0, 1)");
  if (!(max_temporal_shift_px > 0)) return bad("max_temporal_shift_px", "must be positive");
  if (!(max_temporal_residual_rel > 0)) return bad("max_temporal_residual_rel", "must be positive");
  if (template_radius_px < 2 || template_radius_px > 15)
    return bad("template_radius_px", "must be in [2, 15]");
  if (row_search_px < 0 || row_search_px > 10) return bad("row_search_px", "must be in [0, 10]");
  if (!(min_score > 0 && min_score < 1)) return bad("min_score", "must be in (0, 1)");
  if (!(uniqueness_margin >= 0)) return bad("uniqueness_margin", "must not be negative");
  if (!(max_left_right_px > 0)) return bad("max_left_right_px", "must be positive");
  if (Status s = patchRefinement(left_right, "left_right"); !s.isOk()) return s;
  if (!(left_right.max_slope > 0 && left_right.max_slope < 1))
    return bad("left_right.max_slope", "must be in (0, 1)");
  if (!(max_left_right_sigma_px >= 0))
    return bad("max_left_right_sigma_px", "must not be negative");
  if (!(min_depth_m > 0)) return bad("min_depth_m", "must be positive");
  if (!(max_depth_m > min_depth_m)) return bad("max_depth_m", "must exceed min_depth_m");
  if (min_track_frames < 2) return bad("min_track_frames", "must be at least 2");
  return Status::ok();
}

Status SurveyCalibrationOptions::validate() const {
  const auto bad = [](const char* f, const char* m) {
    return Status::invalidArgument(std::string("options.") + f, m);
  };
  if (min_frames < 2) return bad("min_frames", "must be at least 2");
  if (min_points < 3) return bad("min_points", "must be at least 3");
  if (!(min_travel_m >= 0)) return bad("min_travel_m", "must not be negative");
  if (!(pixel_sigma_px > 0)) return bad("pixel_sigma_px", "must be positive");
  if (!(huber_k_sigma > 0)) return bad("huber_k_sigma", "must be positive");
  if (max_iterations < 1) return bad("max_iterations", "must be at least 1");
  if (!(initial_lambda > 0)) return bad("initial_lambda", "must be positive");
  if (!(cost_tolerance > 0)) return bad("cost_tolerance", "must be positive");
  if (!(min_eigenvalue > 0 && min_eigenvalue < 1))
    return bad("min_eigenvalue", "must be in (0, 1)");
  if (!(outlier_gate_sigma > 0)) return bad("outlier_gate_sigma", "must be positive");
  if (outlier_rounds < 0) return bad("outlier_rounds", "must not be negative");
  if (!(initial_inlier_m > 0)) return bad("initial_inlier_m", "must be positive");
  if (chain_back_frames < 1) return bad("chain_back_frames", "must be at least 1");
  if (min_segment_points < 6) return bad("min_segment_points", "must be at least 6");
  for (double v : {prior.focal_rel, prior.principal_px, prior.k1, prior.k2, prior.rig_rotation_rad,
                   prior.rig_translation_m, prior.mount_rotation_rad, prior.mount_translation_m})
    if (!(v >= 0)) return bad("prior", "prior sigmas must not be negative");
  return Status::ok();
}

// ---- front end ------------------------------------------------------------------------------

struct SurveyTrackBuilder::Impl {
  struct Live {
    std::size_t track = 0;
    cv::Point2f pt;
    float disparity = -1;
    int frames = 0;
    // kAnchorAffine: the first frame's patch (band-passed float) and the current warp.
    std::vector<float> anchor;
    Eigen::Matrix2d A = Eigen::Matrix2d::Identity();
  };
  struct Rig {
    BodyRig body;
    StereoRectifier rectifier;
    double fb = 0, doffs = 0;
    cv::Mat prev;
    std::vector<Live> live;
  };
  SurveyTrackOptions options;
  std::vector<Rig> rigs;
  std::vector<SurveyTrack> tracks;
  std::size_t frames = 0;
  std::vector<RigCounts> counts;

  // L, R: the 8-bit band-passed pair (NCC, kTranslation); Lf, Rf: the same in float, before
  // the 8-bit quantisation (kAffine).
  void stereo(Rig& rig, const cv::Mat& L, const cv::Mat& R, const cv::Mat& Lf, const cv::Mat& Rf,
              std::size_t rig_index);
};

SurveyTrackBuilder::SurveyTrackBuilder(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
SurveyTrackBuilder::SurveyTrackBuilder(SurveyTrackBuilder&&) noexcept = default;
SurveyTrackBuilder& SurveyTrackBuilder::operator=(SurveyTrackBuilder&&) noexcept = default;
SurveyTrackBuilder::~SurveyTrackBuilder() = default;

StatusOr<SurveyTrackBuilder> SurveyTrackBuilder::create(const std::vector<BodyRig>& rigs,
                                                        const SurveyTrackOptions& options) {
  if (Status st = options.validate(); !st) return st;
  if (rigs.empty()) return Status::invalidArgument("rigs", "at least one rig is needed");
  auto impl = std::make_unique<Impl>();
  impl->options = options;
  for (std::size_t r = 0; r < rigs.size(); ++r) {
    auto rect = StereoRectifier::create(rigs[r].rig);
    if (!rect) {
      const Status& st = rect.status();
      return Status(st.code(), st.message(), "rigs[" + std::to_string(r) + "].rig." + st.field());
    }
    Impl::Rig rig{rigs[r], std::move(*rect), 0, 0, {}, {}};
    rig.fb = rig.rectifier.geometry().fx_px * rig.rectifier.geometry().baseline_m;
    rig.doffs = rig.rectifier.geometry().doffs_px;
    impl->rigs.push_back(std::move(rig));
  }
  return SurveyTrackBuilder(std::move(impl));
}

std::size_t SurveyTrackBuilder::frames() const { return impl_->frames; }
const std::vector<SurveyTrackBuilder::RigCounts>& SurveyTrackBuilder::lastCounts() const {
  return impl_->counts;
}

std::vector<SurveyTrack> SurveyTrackBuilder::tracks() const {
  std::vector<SurveyTrack> out;
  for (const SurveyTrack& t : impl_->tracks)
    if (t.observations.size() >= impl_->options.min_track_frames) out.push_back(t);
  return out;
}

// Left-right matches of the live points of one rig: NCC along the row, Lucas-Kanade sub-pixel,
// Lucas-Kanade back to the left image as the check. Records raw-pixel observations.
void SurveyTrackBuilder::Impl::stereo(Rig& rig, const cv::Mat& L, const cv::Mat& R,
                                      const cv::Mat& Lf, const cv::Mat& Rf, std::size_t rig_index) {
  const SurveyTrackOptions& o = options;
  const int tr = o.template_radius_px;
  const double d_lo_all = rig.fb / o.max_depth_m - rig.doffs;
  const double d_hi_all = rig.fb / o.min_depth_m - rig.doffs;
  std::vector<cv::Point2f> left_pts, right_guess;
  std::vector<std::size_t> which;
  for (std::size_t i = 0; i < rig.live.size(); ++i) {
    Live& lv = rig.live[i];
    double d_lo = d_lo_all, d_hi = d_hi_all;
    if (lv.disparity > 0) {
      d_lo = std::max(d_lo, 0.7 * lv.disparity - 3);
      d_hi = std::min(d_hi, 1.4 * lv.disparity + 3);
    }
    const int dl = static_cast<int>(std::floor(std::max(0.0, d_lo)));
    const int dh = static_cast<int>(std::ceil(d_hi));
    if (dh <= dl + 2) continue;
    const double ptx = lv.pt.x, pty = lv.pt.y;
    const double x_first = std::max(2.0 + tr, ptx - dh);  // right centre range
    const double x_last = std::min(static_cast<double>(R.cols - 3 - tr), ptx - dl);
    if (x_last - x_first < 2) continue;
    const int ws = static_cast<int>(std::floor(x_last - x_first)) + 2 * tr + 1;
    const int hs = 2 * o.row_search_px + 2 * tr + 1;
    const double x0 = x_first - tr;  // strip's left edge (pixel centre)
    const double y0 = pty - o.row_search_px - tr;
    if (y0 < 1 || y0 + hs > R.rows - 2 || pty - tr < 1 || pty + tr > L.rows - 2) continue;
    cv::Mat templ, strip, score;
    cv::getRectSubPix(L, cv::Size(2 * tr + 1, 2 * tr + 1), lv.pt, templ, CV_32F);
    cv::getRectSubPix(R, cv::Size(ws, hs),
                      cv::Point2f(static_cast<float>(x0 + 0.5 * (ws - 1)),
                                  static_cast<float>(y0 + 0.5 * (hs - 1))),
                      strip, CV_32F);
    cv::matchTemplate(strip, templ, score, cv::TM_CCOEFF_NORMED);
    double best;
    cv::Point bp;
    cv::minMaxLoc(score, nullptr, &best, nullptr, &bp);
    if (best < o.min_score) continue;
    double second = -1;
    for (int y = 0; y < score.rows; ++y)
      for (int x = 0; x < score.cols; ++x)
        if (std::abs(x - bp.x) > 2)
          second = std::max(second, static_cast<double>(score.at<float>(y, x)));
    if (best - second < o.uniqueness_margin) continue;
    double sx = 0, sy = 0;
    if (bp.x > 0 && bp.x < score.cols - 1) {
      const double a = score.at<float>(bp.y, bp.x - 1), b = score.at<float>(bp.y, bp.x),
                   c = score.at<float>(bp.y, bp.x + 1);
      const double den = a - 2 * b + c;
      if (den < 0) sx = std::clamp(0.5 * (a - c) / den, -0.5, 0.5);
    }
    if (bp.y > 0 && bp.y < score.rows - 1) {
      const double a = score.at<float>(bp.y - 1, bp.x), b = score.at<float>(bp.y, bp.x),
                   c = score.at<float>(bp.y + 1, bp.x);
      const double den = a - 2 * b + c;
      if (den < 0) sy = std::clamp(0.5 * (a - c) / den, -0.5, 0.5);
    }
    left_pts.push_back(lv.pt);
    right_guess.emplace_back(static_cast<float>(x0 + tr + bp.x + sx),
                             static_cast<float>(y0 + tr + bp.y + sy));
    which.push_back(i);
  }
  counts[rig_index].candidates = left_pts.size();
  if (left_pts.empty()) return;
  std::vector<cv::Point2f> right_pts = right_guess, back = left_pts;
  std::vector<unsigned char> st1, st2;
  std::vector<std::array<float, 4>> quality(left_pts.size(), {0.f, 0.f, 0.f, 0.f});
  if (o.left_right.model == LeftRightModel::kTranslation) {
    const cv::Size win(2 * tr + 1 + 4, 2 * tr + 1 + 4);
    const cv::TermCriteria term(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 30, 1e-3);
    std::vector<float> err;
    cv::calcOpticalFlowPyrLK(L, R, left_pts, right_pts, st1, err, win, 0, term,
                             cv::OPTFLOW_USE_INITIAL_FLOW);
    cv::calcOpticalFlowPyrLK(R, L, right_pts, back, st2, err, win, 0, term,
                             cv::OPTFLOW_USE_INITIAL_FLOW);
  } else {
    st1.assign(left_pts.size(), 0);
    st2.assign(left_pts.size(), 0);
    for (std::size_t q = 0; q < left_pts.size(); ++q) {
      const auto m =
          matchLeftRight(Lf, Rf, Eigen::Vector2d(left_pts[q].x, left_pts[q].y),
                         Eigen::Vector2d(right_guess[q].x, right_guess[q].y), o.left_right);
      if (!m) continue;
      if (o.max_left_right_sigma_px > 0 && m->sigma_x_px > o.max_left_right_sigma_px) continue;
      st1[q] = st2[q] = 1;
      right_pts[q] =
          cv::Point2f(static_cast<float>(m->right_px.x()), static_cast<float>(m->right_px.y()));
      // The check's distance, put where the translation path's back-projection would be.
      back[q] = cv::Point2f(left_pts[q].x + static_cast<float>(m->left_right_px), left_pts[q].y);
      quality[q] = {static_cast<float>(m->sigma_x_px), static_cast<float>(m->slope_x),
                    static_cast<float>(m->slope_y), static_cast<float>(m->residual_rel)};
    }
  }
  const StereoRectification& rect = rig.rectifier.rectification();
  for (std::size_t q = 0; q < left_pts.size(); ++q) {
    RigCounts& cnt = counts[rig_index];
    if (!st1[q] || !st2[q]) {
      ++cnt.refine_failed;
      continue;
    }
    const cv::Point2f& pl = left_pts[q];
    const cv::Point2f& pr = right_pts[q];
    if (std::hypot(back[q].x - pl.x, back[q].y - pl.y) > o.max_left_right_px) {
      ++cnt.check_failed;
      continue;
    }
    const double d = pl.x - pr.x;
    if (std::hypot(pr.x - right_guess[q].x, pr.y - right_guess[q].y) > 1.5 ||
        std::abs(static_cast<double>(pr.y - pl.y)) > o.row_search_px || d < d_lo_all ||
        d > d_hi_all || pr.x < static_cast<float>(tr) ||
        pr.x > static_cast<float>(R.cols - 1 - tr)) {
      ++cnt.other_failed;
      continue;
    }
    Live& lv = rig.live[which[q]];
    lv.disparity = static_cast<float>(d);
    SurveyObservation ob;
    ob.frame = frames;
    ob.left_px = unrectifyPoint(rig.body.rig.left, rect.R1, rect.P1, Eigen::Vector2d(pl.x, pl.y));
    ob.right_px = unrectifyPoint(rig.body.rig.right, rect.R2, rect.P2, Eigen::Vector2d(pr.x, pr.y));
    ob.left_right_px = static_cast<float>(std::hypot(back[q].x - pl.x, back[q].y - pl.y));
    ob.sigma_x_px = quality[q][0];
    ob.slope_x = quality[q][1];
    ob.slope_y = quality[q][2];
    ob.residual_rel = quality[q][3];
    tracks[lv.track].observations.push_back(ob);
    ++counts[rig_index].stereo;
  }
}

Status SurveyTrackBuilder::add(const StereoFrameSet& frame) {
  Impl& m = *impl_;
  const SurveyTrackOptions& o = m.options;
  if (frame.left.size() != m.rigs.size() || frame.right.size() != m.rigs.size())
    return Status::invalidArgument("frame.left", "one left and one right image per rig needed");
  m.counts.assign(m.rigs.size(), RigCounts{});
  for (std::size_t r = 0; r < m.rigs.size(); ++r) {
    Impl::Rig& rig = m.rigs[r];
    const cv::Mat& l = frame.left[r];
    const cv::Mat& rr = frame.right[r];
    if (l.type() != CV_8UC1 || l.cols != rig.body.rig.left.width_px ||
        l.rows != rig.body.rig.left.height_px)
      return Status::invalidArgument("frame.left", "8-bit images of the rig's size needed");
    if (rr.type() != CV_8UC1 || rr.cols != rig.body.rig.right.width_px ||
        rr.rows != rig.body.rig.right.height_px)
      return Status::invalidArgument("frame.right", "8-bit images of the rig's size needed");
    cv::Mat L, R, Lf, Rf;
    if (Status st = rig.rectifier.rectify(l, rr, &L, &R); !st) return st;
    // Band-pass: the lamp rides on the vehicle, so the smooth fall-off of its light moves with
    // the cameras, not with the rock, and Lucas-Kanade (which assumes constant brightness)
    // follows it on weakly textured walls; the rigs' auto exposure also changes the gain from
    // frame to frame. Both images of a rig get the same mapping (one exposure per rig).
    {
      cv::Mat Ll, Rl;
      L.convertTo(Lf, CV_32F);
      R.convertTo(Rf, CV_32F);
      if (o.blur_sigma_px > 0) {
        cv::GaussianBlur(Lf, Lf, cv::Size(0, 0), o.blur_sigma_px);
        cv::GaussianBlur(Rf, Rf, cv::Size(0, 0), o.blur_sigma_px);
      }
      if (o.highpass_sigma_px > 0) {
        cv::GaussianBlur(Lf, Ll, cv::Size(0, 0), o.highpass_sigma_px);
        cv::GaussianBlur(Rf, Rl, cv::Size(0, 0), o.highpass_sigma_px);
        Lf -= Ll;
        Rf -= Rl;
      }
      cv::Scalar mean, stddev;
      cv::meanStdDev(Lf, mean, stddev, L > 0);  // the rectification's black border left out
      const double a = 40.0 / std::max(1e-3, stddev[0]);
      Lf.convertTo(L, CV_8U, a, 128.0 - a * mean[0]);
      Rf.convertTo(R, CV_8U, a, 128.0 - a * mean[0]);
    }
    const float b = static_cast<float>(o.border_px);
    const auto inside = [&](const cv::Point2f& p) {
      return p.x >= b && p.y >= b && p.x <= static_cast<float>(L.cols - 1) - b &&
             p.y <= static_cast<float>(L.rows - 1) - b;
    };
    // Frame-to-frame tracks.
    if (!rig.prev.empty() && !rig.live.empty()) {
      std::vector<cv::Point2f> p0, p1, pb;
      for (const Impl::Live& lv : rig.live) p0.push_back(lv.pt);
      std::vector<unsigned char> s1, s2;
      std::vector<float> err;
      const cv::Size win(o.klt_window_px, o.klt_window_px);
      const cv::TermCriteria term(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 30, 1e-3);
      cv::calcOpticalFlowPyrLK(rig.prev, L, p0, p1, s1, err, win, o.klt_levels, term);
      pb = p0;
      cv::calcOpticalFlowPyrLK(L, rig.prev, p1, pb, s2, err, win, o.klt_levels, term,
                               cv::OPTFLOW_USE_INITIAL_FLOW);
      std::vector<Impl::Live> kept;
      for (std::size_t i = 0; i < rig.live.size(); ++i) {
        if (!s1[i] || !s2[i]) continue;
        if (std::hypot(pb[i].x - p0[i].x, pb[i].y - p0[i].y) > o.max_forward_backward_px) continue;
        if (!inside(p1[i])) continue;
        if (rig.live[i].frames + 1 > o.max_track_frames) continue;
        Impl::Live lv = rig.live[i];
        if (o.temporal_model == TemporalModel::kAnchorAffine) {
          const Eigen::Vector2d klt(p1[i].x, p1[i].y);
          const auto a =
              refineAffineTemplate(lv.anchor, o.temporal.radius_px, Lf, klt, lv.A, o.temporal);
          if (!a || (a->dst_px - klt).norm() > o.max_temporal_shift_px ||
              a->rms > o.max_temporal_residual_rel * a->template_std) {
            ++m.counts[r].temporal_failed;
            continue;
          }
          p1[i] = cv::Point2f(static_cast<float>(a->dst_px.x()), static_cast<float>(a->dst_px.y()));
          if (!inside(p1[i])) continue;
          lv.A = a->A;
        }
        lv.pt = p1[i];
        ++lv.frames;
        kept.push_back(lv);
      }
      rig.live = std::move(kept);
      m.counts[r].tracked = rig.live.size();
    } else {
      rig.live.clear();
    }
    // Top up with new corners away from the live ones.
    const int want = o.max_features_per_rig - static_cast<int>(rig.live.size());
    if (want > 0) {
      cv::Mat mask(L.size(), CV_8UC1, cv::Scalar(0));
      mask(cv::Rect(o.border_px, o.border_px, L.cols - 2 * o.border_px, L.rows - 2 * o.border_px))
          .setTo(255);
      for (const Impl::Live& lv : rig.live) cv::circle(mask, lv.pt, o.min_distance_px, 0, -1);
      std::vector<cv::Point2f> corners;
      cv::goodFeaturesToTrack(L, corners, want, o.quality_level, o.min_distance_px, mask, 5);
      if (!corners.empty()) {
        const cv::TermCriteria term(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 20, 0.01);
        cv::cornerSubPix(L, corners, cv::Size(3, 3), cv::Size(-1, -1), term);
      }
      for (const cv::Point2f& c : corners) {
        if (!inside(c)) continue;
        Impl::Live lv;
        lv.track = m.tracks.size();
        lv.pt = c;
        lv.frames = 1;
        if (o.temporal_model == TemporalModel::kAnchorAffine &&
            !sampleTemplate(Lf, Eigen::Vector2d(c.x, c.y), o.temporal.radius_px, &lv.anchor))
          continue;
        ++m.counts[r].started;
        SurveyTrack t;
        t.rig = r;
        m.tracks.push_back(std::move(t));
        rig.live.push_back(lv);
      }
    }
    m.stereo(rig, L, R, Lf, Rf, r);
    rig.prev = L;
  }
  ++m.frames;
  return Status::ok();
}

// ---- back end -------------------------------------------------------------------------------

std::optional<Eigen::Vector3d> triangulateRawMidpoint(const StereoRig& rig,
                                                      const Eigen::Vector2d& uL,
                                                      const Eigen::Vector2d& uR) {
  const Eigen::Vector3d dL = rig.left.backproject(uL);
  const Eigen::Vector3d dR = rig.T_L_R.linear() * rig.right.backproject(uR);
  const Eigen::Vector3d oR = rig.T_L_R.translation();
  // min |s dL - (oR + t dR)|: 2x2 normal equations.
  const double a = dL.dot(dL), b = dL.dot(dR), c = dR.dot(dR), d = dL.dot(oR), e = dR.dot(oR);
  const double den = a * c - b * b;
  if (!(std::abs(den) > 1e-12)) return std::nullopt;
  const double sL = (d * c - b * e) / den, tR = (b * d - a * e) / den;
  if (!(sL > 0) || !(tR > 0)) return std::nullopt;
  return 0.5 * (sL * dL + oR + tR * dR);
}

StatusOr<SurveyCalibrationResult> calibrateSurveyRigs(const std::vector<BodyRig>& rigs,
                                                      const std::vector<SurveyTrack>& tracks,
                                                      const SurveyCalibrationOptions& options) {
  if (Status st = options.validate(); !st) return st;
  if (rigs.empty()) return Status::invalidArgument("rigs", "at least one rig is needed");
  for (std::size_t r = 0; r < rigs.size(); ++r)
    if (Status st = rigs[r].rig.validate(); !st)
      return Status(st.code(), st.message(), "rigs[" + std::to_string(r) + "].rig." + st.field());
  Problem pr;
  pr.base = rigs;
  pr.parameters = static_cast<std::size_t>(kP) * rigs.size();
  pr.prior_information = Eigen::VectorXd::Zero(static_cast<Eigen::Index>(pr.parameters));
  {
    const auto info = [&](double sigma) {
      return sigma > 0 ? std::pow(options.pixel_sigma_px / sigma, 2) : 0.0;
    };
    const SurveyCalibrationPrior& q = options.prior;
    for (std::size_t r = 0; r < rigs.size(); ++r) {
      const auto b = static_cast<Eigen::Index>(r) * kP;
      for (int cam = 0; cam < 2; ++cam) {
        const Eigen::Index o = b + (cam == 0 ? static_cast<int>(RigParameter::kLeftFocalScale)
                                             : static_cast<int>(RigParameter::kRightFocalScale));
        pr.prior_information(o) = info(q.focal_rel);
        pr.prior_information(o + 1) = info(q.principal_px);
        pr.prior_information(o + 2) = info(q.principal_px);
        pr.prior_information(o + 3) = info(q.k1);
        pr.prior_information(o + 4) = info(q.k2);
      }
      for (int k = 0; k < 3; ++k) {
        pr.prior_information(b + static_cast<int>(RigParameter::kRotationX) + k) =
            info(q.rig_rotation_rad);
        pr.prior_information(b + static_cast<int>(RigParameter::kTranslationX) + k) =
            info(q.rig_translation_m);
        pr.prior_information(b + kMount + k) = info(q.mount_rotation_rad);
        pr.prior_information(b + kMount + 3 + k) = info(q.mount_translation_m);
      }
    }
  }
  // Frames and tracks.
  std::size_t frames = 0;
  for (std::size_t i = 0; i < tracks.size(); ++i) {
    const SurveyTrack& t = tracks[i];
    const std::string field = "tracks[" + std::to_string(i) + "]";
    if (t.rig >= rigs.size()) return Status::invalidArgument(field, "rig index out of range");
    for (std::size_t k = 0; k < t.observations.size(); ++k) {
      const SurveyObservation& ob = t.observations[k];
      if (!ob.left_px.allFinite() || !ob.right_px.allFinite())
        return Status::invalidArgument(field, "non-finite pixel");
      if (k > 0 && ob.frame <= t.observations[k - 1].frame)
        return Status::invalidArgument(field, "frames must increase along a track");
      frames = std::max(frames, ob.frame + 1);
    }
  }
  std::vector<std::size_t> per_frame(frames, 0);
  for (const SurveyTrack& t : tracks)
    if (t.observations.size() >= 2)
      for (const SurveyObservation& ob : t.observations) ++per_frame[ob.frame];
  const auto observed_frames = static_cast<std::size_t>(
      std::count_if(per_frame.begin(), per_frame.end(), [](std::size_t c) { return c > 0; }));
  if (observed_frames < options.min_frames) {
    std::ostringstream m;
    m << "tracks seen in at least two frames cover " << observed_frames << " frames (min_frames "
      << options.min_frames << ")";
    return Status(StatusCode::kFailedPrecondition, m.str(), "frames");
  }
  pr.frames = frames;

  // Initial poses: frame-to-frame RANSAC absolute orientation on points triangulated with the
  // input rigs (in B), chained from frame 0.
  std::vector<std::vector<std::pair<std::size_t, Eigen::Vector3d>>> pts_by_frame(frames);
  for (std::size_t i = 0; i < tracks.size(); ++i) {
    const SurveyTrack& t = tracks[i];
    if (t.observations.size() < 2) continue;
    for (const SurveyObservation& ob : t.observations) {
      const auto p_L = triangulate(rigs[t.rig].rig, ob.left_px, ob.right_px);
      if (!p_L) continue;
      pts_by_frame[ob.frame].emplace_back(i, rigs[t.rig].T_B_L * *p_L);
    }
  }
  State s;
  s.T_W_B.assign(frames, Eigen::Isometry3d::Identity());
  s.p = Eigen::VectorXd::Zero(static_cast<Eigen::Index>(pr.parameters));
  // A frame that shares too few tracks with the previous usable ones (a view of a blank wall,
  // a lost track) is left out: its observations are dropped.
  std::vector<bool> usable(frames, false), gauge(frames, false);
  std::vector<std::size_t> segment(frames, 0);
  std::size_t segments = 1;
  usable[0] = !pts_by_frame[0].empty();
  if (!usable[0])
    return Status(StatusCode::kFailedPrecondition, "frame 0 has no triangulated observation",
                  "frames[0]");
  std::size_t dropped_frames = 0;
  std::string first_dropped;
  for (std::size_t f = 1; f < frames; ++f) {
    bool ok = false;
    std::size_t best_shared = 0, tried = 0;
    for (std::size_t g = f; g-- > 0 && tried < options.chain_back_frames && !ok;) {
      if (!usable[g]) continue;
      ++tried;
      std::map<std::size_t, Eigen::Vector3d> at_g(pts_by_frame[g].begin(), pts_by_frame[g].end());
      PointList3d a, b;
      for (const auto& [tr, p] : pts_by_frame[f]) {
        const auto it = at_g.find(tr);
        if (it == at_g.end()) continue;
        a.push_back(it->second);
        b.push_back(p);
      }
      best_shared = std::max(best_shared, a.size());
      if (a.size() < 6) continue;
      RansacOptions ro;
      ro.inlier_threshold_m = options.initial_inlier_m;
      auto res = ransacAbsoluteOrientation(a, b, ro);
      if (!res || res->num_inliers < 6) continue;
      s.T_W_B[f] = s.T_W_B[g] * res->T_A_B;
      segment[f] = segment[g];
      ok = true;
    }
    usable[f] = ok;
    if (!ok && options.allow_segments && pts_by_frame[f].size() >= options.min_segment_points) {
      // A new segment: its own world (the body at this frame), no track shared with the others.
      usable[f] = gauge[f] = true;
      segment[f] = segments++;
      s.T_W_B[f] = Eigen::Isometry3d::Identity();
    } else if (!ok) {
      s.T_W_B[f] = s.T_W_B[f - 1];
      if (dropped_frames++ == 0) {
        std::ostringstream m;
        m << "frame " << f << " (" << pts_by_frame[f].size()
          << " triangulated observations, at most " << best_shared
          << " shared with one of the previous usable frames)";
        first_dropped = m.str();
      }
    }
  }
  const auto usable_frames =
      static_cast<std::size_t>(std::count(usable.begin(), usable.end(), true));
  if (usable_frames < options.min_frames) {
    std::ostringstream m;
    m << usable_frames << " frames could be chained to frame 0 (min_frames " << options.min_frames
      << "); the first left out: " << first_dropped;
    return Status(StatusCode::kFailedPrecondition, m.str(), "frames");
  }
  double travel = 0;
  for (const Eigen::Isometry3d& T : s.T_W_B) travel = std::max(travel, T.translation().norm());
  if (travel < options.min_travel_m) {
    std::ostringstream m;
    m.precision(3);
    m << "the vehicle travelled " << travel << " m from frame 0 (min_travel_m "
      << options.min_travel_m
      << "): a pure rotation or standing still keeps every point's depth, so the rigs' depth "
         "scale (focal scales, disparity offsets) is not observed";
    return Status(StatusCode::kFailedPrecondition, m.str(), "frames");
  }

  // Observations and initial points (mean of the track's triangulations in W).
  // A track crossing segments becomes one point per segment (their worlds differ).
  for (std::size_t i = 0; i < tracks.size(); ++i) {
    const SurveyTrack& t = tracks[i];
    if (t.observations.size() < 2) continue;
    std::vector<std::size_t> segs;
    for (const SurveyObservation& ob : t.observations)
      if (usable[ob.frame] && std::find(segs.begin(), segs.end(), segment[ob.frame]) == segs.end())
        segs.push_back(segment[ob.frame]);
    for (std::size_t sg : segs) {
      Eigen::Vector3d sum = Eigen::Vector3d::Zero();
      int n = 0;
      for (const SurveyObservation& ob : t.observations) {
        if (!usable[ob.frame] || segment[ob.frame] != sg) continue;
        const auto p_L = triangulate(rigs[t.rig].rig, ob.left_px, ob.right_px);
        if (!p_L) continue;
        sum += s.T_W_B[ob.frame] * (rigs[t.rig].T_B_L * *p_L);
        ++n;
      }
      if (n < 2) continue;
      Point pt;
      pt.X_W = sum / n;
      pt.first = pr.obs.size();
      for (const SurveyObservation& ob : t.observations) {
        if (!usable[ob.frame] || segment[ob.frame] != sg) continue;
        pr.obs.push_back({ob.frame, t.rig, 0, ob.left_px, true});
        pr.obs.push_back({ob.frame, t.rig, 1, ob.right_px, true});
      }
      pt.count = pr.obs.size() - pt.first;
      pr.points.push_back(pt);
      s.X_W.push_back(pt.X_W);
    }
  }
  if (pr.points.size() < options.min_points) {
    std::ostringstream m;
    m << pr.points.size() << " tracks with two or more triangulated frames (min_points "
      << options.min_points << ")";
    return Status(StatusCode::kFailedPrecondition, m.str(), "tracks");
  }
  const double huber = options.huber_k_sigma * options.pixel_sigma_px;

  // Drop gross initial outliers (a wrong match that still triangulates): 20 sigma with the
  // input rigs at the initial points and poses is not a calibration error.
  {
    const std::vector<RigCache> rc = rigCaches(pr, s.p);
    Linearized lin;
    for (std::size_t j = 0; j < pr.points.size(); ++j)
      for (std::size_t i = pr.points[j].first; i < pr.points[j].first + pr.points[j].count; ++i)
        if (!evaluate(pr, rc, s, nullptr, pr.obs[i], s.X_W[j], &lin) || lin.r.norm() > 50.0)
          pr.obs[i].inlier = false;
  }

  SurveyCalibrationResult out;
  // Stage A: poses and points with the input rigs.
  std::vector<bool> estimated(pr.parameters, false);
  {
    const Layout la = makeLayout(frames, estimated, gauge);
    const SolveReport rep = levenbergMarquardt(pr, &s, la, options, huber);
    const CostSummary cs = cost(pr, s, huber);
    out.rms_before_px =
        std::sqrt(cs.sq / static_cast<double>(std::max<std::size_t>(1, cs.residuals)));
    (void)rep;
  }
  // Which parameters are candidates.
  std::vector<bool> always_fixed(pr.parameters, false);
  for (std::size_t r = 0; r < rigs.size(); ++r) {
    const std::size_t b = static_cast<std::size_t>(kP) * r;
    for (int k = 0; k < kSurveyMountParameters; ++k)
      if (r == 0 || !options.estimate_mounts)
        always_fixed[b + static_cast<std::size_t>(kMount + k)] = true;
    // The baseline's length is the scale reference (images alone cannot tell scale).
    always_fixed[b + static_cast<std::size_t>(RigParameter::kTranslationX)] = true;
    if (!options.estimate_k2) {
      always_fixed[b + static_cast<std::size_t>(RigParameter::kLeftK2)] = true;
      always_fixed[b + static_cast<std::size_t>(RigParameter::kRightK2)] = true;
    }
  }
  // The reduced models (SurveyCalibrationModel): only what moves a rig's depths.
  std::vector<std::size_t> tie(pr.parameters);
  std::iota(tie.begin(), tie.end(), std::size_t{0});
  if (options.model != SurveyCalibrationModel::kFull)
    for (std::size_t r = 0; r < rigs.size(); ++r) {
      const std::size_t b = static_cast<std::size_t>(kP) * r;
      const auto at = [&](RigParameter q) { return b + static_cast<std::size_t>(q); };
      for (RigParameter q :
           {RigParameter::kLeftK1, RigParameter::kLeftK2, RigParameter::kRightK1,
            RigParameter::kRightK2, RigParameter::kRotationX, RigParameter::kRotationY,
            RigParameter::kRotationZ, RigParameter::kTranslationY, RigParameter::kTranslationZ})
        always_fixed[at(q)] = true;
      for (int k = 0; k < kSurveyMountParameters; ++k)
        always_fixed[b + static_cast<std::size_t>(kMount + k)] = true;
      if (options.model == SurveyCalibrationModel::kDisparity) {
        for (RigParameter q :
             {RigParameter::kLeftCx, RigParameter::kLeftCy, RigParameter::kRightCy})
          always_fixed[at(q)] = true;
        tie[at(RigParameter::kRightFocalScale)] = at(RigParameter::kLeftFocalScale);
      }
    }
  for (std::size_t k = 0; k < pr.parameters; ++k) estimated[k] = !always_fixed[k];
  // A tied parameter is estimated exactly when its partner is.
  const auto syncTies = [&] {
    for (std::size_t k = 0; k < pr.parameters; ++k)
      if (tie[k] != k) estimated[k] = estimated[tie[k]];
  };
  syncTies();
  const int pose_columns = static_cast<int>(6 * (frames - 1));

  // Observability: the data's information alone (the prior left out). A weak direction is
  // fixed through its largest prior-free parameter; directions whose parameters all have a prior
  // are left to it (they are reported in prior_dominated after the solution).
  const auto analyse = [&](const State& st) {
    for (;;) {
      const Layout l = makeLayout(frames, estimated, gauge, tie);
      const auto [Sm, dH] = sharedInformation(pr, st, l, huber, false);
      const auto ns = Sm.rows();
      if (ns == 0) return 0.0;
      // column -> its (first) parameter
      std::vector<std::size_t> param_of(static_cast<std::size_t>(ns), pr.parameters);
      for (std::size_t k = 0; k < pr.parameters; ++k) {
        const int c = l.param_col[k] - pose_columns;
        if (c >= 0 && param_of[static_cast<std::size_t>(c)] == pr.parameters)
          param_of[static_cast<std::size_t>(c)] = k;
      }
      Eigen::VectorXd scale(ns);
      for (Eigen::Index i = 0; i < ns; ++i) scale(i) = 1.0 / std::sqrt(std::max(1e-300, dH(i)));
      const Eigen::MatrixXd Ss = scale.asDiagonal() * Sm * scale.asDiagonal();
      const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(Ss);
      bool fixed_one = false;
      for (Eigen::Index e = 0; e < ns && es.eigenvalues()(e) < options.min_eigenvalue; ++e) {
        double best = 0.3;  // the fixed parameter must carry a real share of the direction
        std::size_t pick = pr.parameters;
        for (Eigen::Index i = 0; i < ns; ++i) {
          const std::size_t k = param_of[static_cast<std::size_t>(i)];
          if (pr.prior_information(static_cast<Eigen::Index>(k)) > 0) continue;
          if (std::abs(es.eigenvectors()(i, e)) > best) {
            best = std::abs(es.eigenvectors()(i, e));
            pick = k;
          }
        }
        if (pick == pr.parameters) continue;
        estimated[pick] = false;
        syncTies();
        out.fixed_unobservable.push_back(surveyParameterName(static_cast<int>(pick)));
        fixed_one = true;
        break;
      }
      if (!fixed_one) return es.eigenvalues()(0);
    }
  };
  out.smallest_eigenvalue = analyse(s);

  // Stage B: everything, with outlier rounds.
  SolveReport rep;
  double sigma0 = options.pixel_sigma_px;
  std::size_t outliers = 0;
  for (int round = 0; round <= options.outlier_rounds; ++round) {
    const Layout l = makeLayout(frames, estimated, gauge, tie);
    rep = levenbergMarquardt(pr, &s, l, options, huber);
    out.iterations += rep.iterations;
    if (!rep.converged) {
      std::ostringstream m;
      m << "the bundle adjustment did not converge in " << options.max_iterations
        << " iterations (last relative cost decrease " << rep.last_relative_decrease << ")";
      return Status(StatusCode::kFailedPrecondition, m.str(), "options.max_iterations");
    }
    CostSummary cs = cost(pr, s, huber);
    const std::size_t n_unknowns =
        6 * (frames - 1) + 3 * pr.points.size() + static_cast<std::size_t>(l.n - pose_columns);
    sigma0 = std::sqrt(cs.weighted_sq /
                       static_cast<double>(std::max<std::size_t>(
                           1, cs.residuals > n_unknowns ? cs.residuals - n_unknowns : 1)));
    if (round == options.outlier_rounds) break;
    const std::vector<RigCache> rc = rigCaches(pr, s.p);
    Linearized lin;
    std::size_t dropped = 0;
    for (std::size_t j = 0; j < pr.points.size(); ++j)
      for (std::size_t i = pr.points[j].first; i < pr.points[j].first + pr.points[j].count; ++i) {
        Obs& o = pr.obs[i];
        if (!o.inlier) continue;
        if (!evaluate(pr, rc, s, nullptr, o, s.X_W[j], &lin) ||
            lin.r.norm() > options.outlier_gate_sigma * sigma0) {
          o.inlier = false;
          ++dropped;
        }
      }
    outliers += dropped;
    if (dropped == 0) break;
  }

  // Covariance of the estimated parameters and the final figures.
  const Layout l = makeLayout(frames, estimated, gauge, tie);
  const auto [Sm, dH] = sharedInformation(pr, s, l, huber, true);
  (void)dH;
  const auto ns = Sm.rows();
  out.covariance = Eigen::MatrixXd::Zero(ns, ns);
  if (ns > 0) {
    const Eigen::LDLT<Eigen::MatrixXd> ldlt(Sm);
    out.covariance = sigma0 * sigma0 * ldlt.solve(Eigen::MatrixXd::Identity(ns, ns));
  }
  out.estimated = estimated;
  out.sigma = Eigen::VectorXd::Zero(static_cast<Eigen::Index>(pr.parameters));
  for (std::size_t k = 0; k < pr.parameters; ++k) {
    if (!estimated[k] || l.param_col[k] < 0) continue;
    const auto ci = static_cast<Eigen::Index>(l.param_col[k] - pose_columns);
    if (tie[k] == k) out.estimated_index.push_back(static_cast<int>(k));
    out.sigma(static_cast<Eigen::Index>(k)) = std::sqrt(std::max(0.0, out.covariance(ci, ci)));
  }
  for (std::size_t k = 0; k < pr.parameters; ++k) {
    const double info = pr.prior_information(static_cast<Eigen::Index>(k));
    if (!estimated[k] || info <= 0) continue;
    const double prior_sigma = sigma0 / std::sqrt(info);  // in the same a-posteriori scale
    if (out.sigma(static_cast<Eigen::Index>(k)) > options.prior_dominated_ratio * prior_sigma)
      out.prior_dominated.push_back(surveyParameterName(static_cast<int>(k)));
  }
  out.correction = s.p;
  out.rigs.resize(rigs.size());
  for (std::size_t r = 0; r < rigs.size(); ++r) {
    out.rigs[r] = applyRig(rigs[r], s.p.segment(static_cast<Eigen::Index>(r) * kP, kP));
    // The rig part as rigParameterDifference reports it (identical by construction, up to the
    // rotation vector's composition): the documented meaning of `correction`.
    out.correction.segment(static_cast<Eigen::Index>(r) * kP, kR) =
        rigParameterDifference(rigs[r].rig, out.rigs[r].rig);
  }
  const CostSummary cs = cost(pr, s, huber);
  out.rms_after_px = std::sqrt(cs.sq / static_cast<double>(std::max<std::size_t>(1, cs.residuals)));
  out.sigma0_px = sigma0;
  out.T_W_B = s.T_W_B;
  out.frames = usable_frames;
  out.frames_left_out = dropped_frames;
  out.segments = segments;
  out.points = pr.points.size();
  out.observations = cs.residuals / 2;
  out.outliers = outliers;
  out.travel_m = travel;
  return out;
}

}  // namespace adit::tracking
