// simulator_bench: rendering speed of the Embree simulator on the Edgar mine (and the other
// built-in scenes): 1280x1024 frames of the vehicle's cameras along the scene's route, after a
// warm-up (ray tables built, pages touched). Last lines "name: value".
//   simulator_bench --data DIR [--frames N] [--scene NAME]
#include <sys/resource.h>

#include <chrono>
#include <cstdio>
#include <cstring>
#include <opencv2/core.hpp>
#include <string>

#include "adit/tracking/sources/sim/simulator.hpp"

namespace {

using Clock = std::chrono::steady_clock;
using namespace adit::tracking::sim;

double seconds(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

// Process CPU time (all threads), to read the figure on a shared machine.
double cpuSeconds() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return static_cast<double>(u.ru_utime.tv_sec + u.ru_stime.tv_sec) +
         1e-6 * static_cast<double>(u.ru_utime.tv_usec + u.ru_stime.tv_usec);
}

}  // namespace

int main(int argc, char** argv) {
  std::string data = "../shared/data", scene_name = "edgar";
  int frames = 40;
  for (int i = 1; i + 1 < argc; i += 2) {
    if (!std::strcmp(argv[i], "--data")) data = argv[i + 1];
    if (!std::strcmp(argv[i], "--frames")) frames = std::atoi(argv[i + 1]);
    if (!std::strcmp(argv[i], "--scene")) scene_name = argv[i + 1];
  }
  const auto t_load = Clock::now();
  auto named = makeNamedScene(scene_name, data);
  if (!named) {
    std::fprintf(stderr, "simulator_bench: %s\n", named.status().toString().c_str());
    return 1;
  }
  auto scene = Scene::create(named->description);
  if (!scene) {
    std::fprintf(stderr, "simulator_bench: %s\n", scene.status().toString().c_str());
    return 1;
  }
  const auto t_built = Clock::now();
  const VehicleRig vehicle = makeVehicleRig();
  auto traj = makeOutAndBack(named->route_W, {});
  if (!traj) {
    std::fprintf(stderr, "simulator_bench: %s\n", traj.status().toString().c_str());
    return 1;
  }
  RenderConfig cfg = named->render;
  cfg.want_depth = true;  // what a depth-checking consumer asks for; images alone are cheaper
  Renderer renderer(*scene, cfg);
  const std::size_t steps = traj->T_W_V.size();
  auto poseOf = [&](int f, std::size_t* cam) {
    const std::size_t k = (static_cast<std::size_t>(f) * 37) % steps;
    *cam = static_cast<std::size_t>(f) % 2;
    return Eigen::Isometry3d(traj->T_W_V[k] * vehicle.T_V_L[*cam]);
  };
  // Warm-up: every camera model once (ray tables), output buffers touched.
  for (const auto& rig : vehicle.rigs) {
    if (!renderer.renderStereo(rig, traj->T_W_V[0] * vehicle.T_V_L[0], 0)) return 1;
  }
  std::size_t valid = 0, total = 0;
  const auto t0 = Clock::now();
  for (int f = 0; f < frames; ++f) {
    std::size_t cam;
    const Eigen::Isometry3d T_W_C = poseOf(f, &cam);
    auto out = renderer.render(vehicle.rigs[cam].left, T_W_C, static_cast<std::uint64_t>(f));
    if (!out) {
      std::fprintf(stderr, "simulator_bench: %s\n", out.status().toString().c_str());
      return 1;
    }
    valid += static_cast<std::size_t>(cv::countNonZero(out->depth_m));
    total += out->depth_m.total();
  }
  const auto t1 = Clock::now();
  cfg.want_depth = false;
  renderer.setConfig(cfg);
  const auto t2 = Clock::now();
  const double cpu2 = cpuSeconds();
  for (int f = 0; f < frames; ++f) {
    std::size_t cam;
    const Eigen::Isometry3d T_W_C = poseOf(f, &cam);
    if (!renderer.render(vehicle.rigs[cam].left, T_W_C, static_cast<std::uint64_t>(f))) return 1;
  }
  const auto t3 = Clock::now();
  const double cpu3 = cpuSeconds();
  std::printf("scene %s: %zu triangles, %zu primitives, route %.1f m, %zu steps\n",
              scene_name.c_str(), named->description.triangleCount(),
              named->description.primitives.size(), traj->path_length_m, steps);
  std::printf("scene_load_and_route_s: %.3f\n", seconds(t_load, t_built));
  std::printf("valid_depth_fraction: %.4f\n",
              static_cast<double>(valid) / static_cast<double>(total));
  std::printf("frames_per_s_1280x1024_with_depth: %.2f\n", frames / seconds(t0, t1));
  std::printf("cpu_ms_per_frame_1280x1024: %.1f\n", 1e3 * (cpu3 - cpu2) / frames);
  std::printf("frames_per_s_1280x1024: %.2f\n", frames / seconds(t2, t3));
  return 0;
}
