// Analytic test scenes with exact ground truth (as voxblox's tests do): each shape knows its
// signed distance and its ray intersection, so rendered depth images and point scans are
// noise-free and the true surface is known everywhere.
#pragma once

#include <Eigen/Geometry>
#include <memory>
#include <optional>
#include <random>
#include <vector>

#include "adit/mapping/types.hpp"

namespace adit::test {

class Shape {
 public:
  virtual ~Shape() = default;
  // Signed distance (m), positive outside.
  virtual double sdf(const Eigen::Vector3d& p_W) const = 0;
  // Smallest t > 0 with origin + t dir on the surface (dir unit), if any.
  virtual std::optional<double> intersect(const Eigen::Vector3d& origin_W,
                                          const Eigen::Vector3d& dir_W) const = 0;
};

// Plane n . x = offset, positive side along n.
class PlaneShape : public Shape {
 public:
  PlaneShape(const Eigen::Vector3d& n, double offset) : n_(n.normalized()), offset_(offset) {}
  double sdf(const Eigen::Vector3d& p) const override { return n_.dot(p) - offset_; }
  std::optional<double> intersect(const Eigen::Vector3d& o,
                                  const Eigen::Vector3d& d) const override {
    const double denom = n_.dot(d);
    if (std::abs(denom) < 1e-12) return std::nullopt;
    const double t = (offset_ - n_.dot(o)) / denom;
    if (t <= 0) return std::nullopt;
    return t;
  }

 private:
  Eigen::Vector3d n_;
  double offset_;
};

class SphereShape : public Shape {
 public:
  SphereShape(const Eigen::Vector3d& c, double r) : c_(c), r_(r) {}
  double sdf(const Eigen::Vector3d& p) const override { return (p - c_).norm() - r_; }
  std::optional<double> intersect(const Eigen::Vector3d& o,
                                  const Eigen::Vector3d& d) const override {
    const Eigen::Vector3d oc = o - c_;
    const double b = oc.dot(d), c = oc.squaredNorm() - r_ * r_;
    const double disc = b * b - c;
    if (disc < 0) return std::nullopt;
    const double s = std::sqrt(disc);
    const double t0 = -b - s, t1 = -b + s;
    if (t0 > 0) return t0;
    if (t1 > 0) return t1;
    return std::nullopt;
  }

 private:
  Eigen::Vector3d c_;
  double r_;
};

// Upright cylinder (axis along z through (cx, cy), radius r, from the ground z = 0 to height h)
// standing on the ground plane z = 0; the scene is their union.
class CylinderOnGroundShape : public Shape {
 public:
  CylinderOnGroundShape(double cx, double cy, double r, double h)
      : cx_(cx), cy_(cy), r_(r), h_(h) {}
  double sdf(const Eigen::Vector3d& p) const override {
    const double ground = p.z();
    const double radial = std::hypot(p.x() - cx_, p.y() - cy_) - r_;
    const double cap = p.z() - h_;
    // Exact distance to a finite solid cylinder (outside: combine radial and cap).
    const double cyl = (radial > 0 && cap > 0) ? std::hypot(radial, cap) : std::max(radial, cap);
    return std::min(ground, cyl);
  }
  std::optional<double> intersect(const Eigen::Vector3d& o,
                                  const Eigen::Vector3d& d) const override {
    std::optional<double> best;
    auto take = [&](double t) {
      if (t > 1e-9 && (!best || t < *best)) best = t;
    };
    if (std::abs(d.z()) > 1e-12) {
      const double t = -o.z() / d.z();
      if (t > 0) {
        const Eigen::Vector3d p = o + t * d;
        if (std::hypot(p.x() - cx_, p.y() - cy_) >= r_) take(t);  // ground outside the cylinder
      }
      const double tc = (h_ - o.z()) / d.z();
      const Eigen::Vector3d pc = o + tc * d;
      if (tc > 0 && std::hypot(pc.x() - cx_, pc.y() - cy_) <= r_) take(tc);
    }
    const double ox = o.x() - cx_, oy = o.y() - cy_;
    const double a = d.x() * d.x() + d.y() * d.y();
    if (a > 1e-12) {
      const double b = ox * d.x() + oy * d.y(), c = ox * ox + oy * oy - r_ * r_;
      const double disc = b * b - a * c;
      if (disc >= 0) {
        for (double t : {(-b - std::sqrt(disc)) / a, (-b + std::sqrt(disc)) / a}) {
          const double z = o.z() + t * d.z();
          if (z >= 0 && z <= h_) take(t);
        }
      }
    }
    return best;
  }

 private:
  double cx_, cy_, r_, h_;
};

// A pinhole camera with its principal point at the image centre.
inline mapping::PinholeIntrinsics centredCamera(int width_px, int height_px, double focal_px) {
  mapping::PinholeIntrinsics K;
  K.width_px = width_px;
  K.height_px = height_px;
  K.fx_px = K.fy_px = focal_px;
  K.cx_px = 0.5 * (width_px - 1);
  K.cy_px = 0.5 * (height_px - 1);
  return K;
}

// Renders a z-depth image (metres, 0 = no surface) of `shape` from a camera at T_W_C.
inline std::vector<float> renderDepth(const Shape& shape, const mapping::PinholeIntrinsics& K,
                                      const Eigen::Isometry3d& T_W_C, double max_depth_m = 20) {
  std::vector<float> depth(static_cast<std::size_t>(K.width_px * K.height_px), 0.0f);
  const Eigen::Vector3d o = T_W_C.translation();
  for (int v = 0; v < K.height_px; ++v) {
    for (int u = 0; u < K.width_px; ++u) {
      const Eigen::Vector3d ray_C((u - K.cx_px) / K.fx_px, (v - K.cy_px) / K.fy_px, 1.0);
      const Eigen::Vector3d dir = (T_W_C.linear() * ray_C).normalized();
      if (auto t = shape.intersect(o, dir)) {
        const double z = *t * dir.dot(T_W_C.linear().col(2));
        if (z < max_depth_m)
          depth[static_cast<std::size_t>(v * K.width_px + u)] = static_cast<float>(z);
      }
    }
  }
  return depth;
}

// Scans `shape` from origin_W with `n` ray directions drawn uniformly in a cone around
// `axis_W` of half-angle `half_angle_rad`; returns the hit points in the world frame.
inline std::vector<Eigen::Vector3f> scanPoints(const Shape& shape, const Eigen::Vector3d& origin_W,
                                               const Eigen::Vector3d& axis_W, double half_angle_rad,
                                               int n, unsigned seed, double max_range_m = 20) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> uni(0.0, 1.0);
  const Eigen::Vector3d a = axis_W.normalized();
  const Eigen::Vector3d t1 = a.unitOrthogonal(), t2 = a.cross(t1);
  const double cos_max = std::cos(half_angle_rad);
  std::vector<Eigen::Vector3f> points;
  points.reserve(static_cast<std::size_t>(n));
  for (int i = 0; i < n; ++i) {
    const double cz = 1 - uni(rng) * (1 - cos_max);
    const double sz = std::sqrt(std::max(0.0, 1 - cz * cz));
    const double phi = 2 * M_PI * uni(rng);
    const Eigen::Vector3d dir = cz * a + sz * (std::cos(phi) * t1 + std::sin(phi) * t2);
    if (auto t = shape.intersect(origin_W, dir); t && *t < max_range_m)
      points.push_back((origin_W + *t * dir).cast<float>());
  }
  return points;
}

// Rotation Rz(rz) Ry(ry) Rx(rx) (radians) and translation t.
inline Eigen::Isometry3d makePose(double rx, double ry, double rz, const Eigen::Vector3d& t) {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = (Eigen::AngleAxisd(rz, Eigen::Vector3d::UnitZ()) *
                Eigen::AngleAxisd(ry, Eigen::Vector3d::UnitY()) *
                Eigen::AngleAxisd(rx, Eigen::Vector3d::UnitX()))
                   .toRotationMatrix();
  T.translation() = t;
  return T;
}

// Camera pose looking from `eye` at `target` (camera z forward, y down, x right).
inline Eigen::Isometry3d lookAt(const Eigen::Vector3d& eye, const Eigen::Vector3d& target,
                                const Eigen::Vector3d& up = Eigen::Vector3d::UnitZ()) {
  const Eigen::Vector3d z = (target - eye).normalized();
  Eigen::Vector3d x = z.cross(up);
  if (x.norm() < 1e-9) x = z.unitOrthogonal();
  x.normalize();
  const Eigen::Vector3d y = z.cross(x);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear().col(0) = x;
  T.linear().col(1) = y;
  T.linear().col(2) = z;
  T.translation() = eye;
  return T;
}

}  // namespace adit::test
