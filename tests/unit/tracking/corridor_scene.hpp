// An analytic textured corridor rendered into a stereo rig, for the visual odometry's tests
// (test_visual_odometry.cpp, test_vo_disparity_offset.cpp): the scene, its rig, the body's path
// and the rendered frame sets.
#pragma once

#include <Eigen/Geometry>
#include <cmath>
#include <cstdint>
#include <opencv2/core.hpp>
#include <random>
#include <string>
#include <vector>

#include "adit/tracking/visual_odometry.hpp"

namespace adit::tracking::corridor {

class Texture {
 public:
  explicit Texture(std::uint64_t seed) {
    std::mt19937_64 rng(seed);
    std::uniform_real_distribution<double> u01(0, 1);
    for (int i = 0; i < 24; ++i) {
      const double wl = 0.06 * std::pow(5.0, u01(rng));  // 6 to 30 cm
      const double th = 2 * M_PI * u01(rng);
      waves_.push_back({2 * M_PI / wl * std::cos(th), 2 * M_PI / wl * std::sin(th),
                        2 * M_PI * u01(rng), wl / 2.5});
    }
  }
  double operator()(double x, double y) const {
    double v = 0;
    for (const auto& w : waves_) v += w.amp * std::sin(w.kx * x + w.ky * y + w.phase);
    return v;
  }

 private:
  struct Wave {
    double kx, ky, phase, amp;
  };
  std::vector<Wave> waves_;
};

// A box corridor along +x in W (z up): floor z = 0, roof z = 3, walls y = +-2, end x = 40.
struct Corridor {
  Texture tex{21};
  double intensity(const Eigen::Vector3d& o, const Eigen::Vector3d& d) const {
    double best = 1e30;
    double value = 0;
    const auto plane = [&](int axis, double at, int u_axis, int v_axis) {
      if (std::abs(d[axis]) < 1e-12) return;
      const double t = (at - o[axis]) / d[axis];
      if (t <= 0 || t >= best) return;
      const Eigen::Vector3d X = o + t * d;
      best = t;
      value = 128 + 250 * tex(X[u_axis] + 7 * axis, X[v_axis] + 3 * at);
    };
    plane(2, 0.0, 0, 1);
    plane(2, 3.0, 0, 1);
    plane(1, 2.0, 0, 2);
    plane(1, -2.0, 0, 2);
    plane(0, 40.0, 1, 2);
    return value;
  }
};

inline CameraModel camera(const std::string& name) {
  CameraModel c;
  c.name = name;
  c.width_px = 320;
  c.height_px = 240;
  c.fx_px = c.fy_px = 260;
  c.cx_px = 159.5;
  c.cy_px = 119.5;
  return c;
}

inline BodyRig corridorRig() {
  BodyRig br;
  br.rig.name = "rig";
  br.rig.left = camera("left");
  br.rig.right = camera("right");
  br.rig.T_L_R.translation() = Eigen::Vector3d(0.25, 0, 0);
  // B: x forward, y left, z up; L: z forward, x right, y down; 1.5 m above the floor, slightly
  // pitched down.
  Eigen::Matrix3d R_B_L;
  R_B_L << 0, 0, 1, -1, 0, 0, 0, -1, 0;
  br.T_B_L.linear() = R_B_L * Eigen::AngleAxisd(0.1, Eigen::Vector3d::UnitX()).toRotationMatrix();
  br.T_B_L.translation() = Eigen::Vector3d(0, 0, 1.5);
  return br;
}

inline cv::Mat renderCamera(const Corridor& scene, const CameraModel& cam,
                            const Eigen::Isometry3d& T_W_C) {
  cv::Mat img(cam.height_px, cam.width_px, CV_8UC1);
  for (int y = 0; y < cam.height_px; ++y) {
    for (int x = 0; x < cam.width_px; ++x) {
      const Eigen::Vector3d ray((x - cam.cx_px) / cam.fx_px, (y - cam.cy_px) / cam.fy_px, 1);
      img.at<std::uint8_t>(y, x) = cv::saturate_cast<std::uint8_t>(
          scene.intensity(T_W_C.translation(), T_W_C.linear() * ray));
    }
  }
  return img;
}

inline Eigen::Isometry3d bodyPose(int k) {
  // 5 cm per frame forward, a gentle weave in y and yaw.
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.translation() = Eigen::Vector3d(0.05 * k, 0.1 * std::sin(0.15 * k), 0);
  T.linear() =
      Eigen::AngleAxisd(0.02 * std::sin(0.2 * k), Eigen::Vector3d::UnitZ()).toRotationMatrix();
  return T;
}

inline StereoFrameSet renderSet(const Corridor& scene, const BodyRig& br,
                                const Eigen::Isometry3d& T_W_B, std::int64_t stamp_ns) {
  StereoFrameSet s;
  s.stamp_ns = stamp_ns;
  const Eigen::Isometry3d T_W_L = T_W_B * br.T_B_L;
  s.left.push_back(renderCamera(scene, br.rig.left, T_W_L));
  s.right.push_back(renderCamera(scene, br.rig.right, T_W_L * br.rig.T_L_R));
  return s;
}

}  // namespace adit::tracking::corridor
