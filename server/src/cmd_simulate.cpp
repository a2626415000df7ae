#include "cmd_simulate.hpp"

#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <memory>
#include <string>

#include "adit/tracking/sources/sim/simulator.hpp"

namespace adit::cli {

namespace {

struct SimulateArgs {
  std::string scene;
  std::string rig;
  std::string motion;
  std::string out;
  std::string data;
  std::uint64_t seed = 1;
  std::int64_t frames = -1;
  double speed_m_per_s = -1;   // < 0: the rig's and motion's default
  double route_length_m = -1;  // <= 0: the scene's whole route
  double fps = -1;
  double read_noise_dn = -1;
  bool quiet = false;
};

int runSimulate(const SimulateArgs& a) {
  using namespace adit::tracking::sim;
  SimulationConfig c;
  c.scene = a.scene;
  c.rig = a.rig;
  c.motion = a.motion;
  c.out_dir = a.out;
  c.data_dir = a.data;
  c.seed = a.seed;
  c.max_frames = a.frames;
  c.route_length_m = a.route_length_m;
  if (a.speed_m_per_s > 0) {
    c.speed_m_per_s = a.speed_m_per_s;
    c.handheld.motion.speed_m_per_s = a.speed_m_per_s;
  }
  if (a.fps > 0) {
    c.frame_rate_hz = a.fps;
    c.handheld.motion.frame_rate_hz = a.fps;
  }
  c.read_noise_dn = a.read_noise_dn;
  std::fprintf(stderr, "adit simulate: scene %s, rig %s, motion %s, seed %llu -> %s\n",
               a.scene.c_str(), a.rig.c_str(), a.motion.c_str(),
               static_cast<unsigned long long>(a.seed), a.out.c_str());
  const bool tty = isatty(fileno(stderr)) != 0;
  const Status st = runSimulation(c, [&](const SimulationProgress& p) {
    if (a.quiet) return;
    const double rate = p.seconds > 0 ? static_cast<double>(p.step) / p.seconds : 0.0;
    const double eta = rate > 0 ? static_cast<double>(p.steps - p.step) / rate : 0.0;
    // One line rewritten in place on a terminal; every 5 % otherwise (logs stay short).
    if (tty) {
      std::fprintf(stderr, "\r  step %zu/%zu  %.1f steps/s (%d images each)  eta %.0f s   ", p.step,
                   p.steps, rate, a.rig == "handheld" ? 6 : 4, eta);
      if (p.step == p.steps) std::fputc('\n', stderr);
    } else if (p.step == p.steps || p.step % std::max<std::size_t>(1, p.steps / 20) == 0) {
      std::fprintf(stderr, "  step %zu/%zu  %.1f steps/s  eta %.0f s\n", p.step, p.steps, rate,
                   eta);
    }
  });
  if (!st) {
    std::fprintf(stderr, "adit simulate: %s\n", st.toString().c_str());
    const bool usage = st.code() == StatusCode::kInvalidArgument ||
                       st.code() == StatusCode::kNotFound ||
                       st.code() == StatusCode::kAlreadyExists;
    return usage ? 2 : 1;
  }
  std::printf("adit simulate: wrote %s\n", a.out.c_str());
  return 0;
}

}  // namespace

void addSimulateCommand(CLI::App& app, int& exit_code) {
  auto args = std::make_shared<SimulateArgs>();
  if (const char* env = std::getenv("ADIT_SHARED_DATA_DIR")) {
    args->data = env;
  } else {
    args->data = "../shared/data";
  }
  auto* cmd = app.add_subcommand(
      "simulate", "Render a simulated survey run (Embree) and write it as a dataset");
  cmd->add_option("scene", args->scene,
                  "edgar, edgar-section, tunnel, ballbar, plate, bunny, or a mesh file "
                  "(.dae/.obj/.ply)")
      ->required();
  cmd->add_option("rig", args->rig,
                  "Sensor rig: vehicle (two stereo rigs, 70 deg combined) or handheld (line "
                  "scanner with 12 LEDs and two stereo trackers 6 m apart)")
      ->required();
  cmd->add_option("motion", args->motion,
                  "vehicle: out-and-back (reverse to the start) or out; handheld: sweep (over "
                  "the object and back) or longrange (2 m to 16 m from tracker 1)")
      ->required();
  cmd->add_option("--out", args->out, "Output dataset directory (must not exist or be empty)")
      ->required();
  cmd->add_option("--seed", args->seed, "Seed for noise and calibration errors")
      ->capture_default_str();
  cmd->add_option("--frames", args->frames, "Stop after this many time steps (-1: all)")
      ->capture_default_str();
  cmd->add_option("--speed", args->speed_m_per_s,
                  "Speed (m/s); <= 0: vehicle 0.4 (the paper: 0.3/0.4/0.5), sweep 0.1, "
                  "longrange 0.5")
      ->capture_default_str();
  cmd->add_option("--route-length", args->route_length_m,
                  "Vehicle: drive only this much of the route (m), then turn round; <= 0: all")
      ->capture_default_str();
  cmd->add_option("--fps", args->fps, "Frame rate (Hz); <= 0: vehicle 7, handheld 15")
      ->capture_default_str();
  cmd->add_option("--read-noise", args->read_noise_dn, "Read noise sigma (DN); < 0: scene default")
      ->capture_default_str();
  cmd->add_option("--data", args->data,
                  "Shared data directory (mines/...); env ADIT_SHARED_DATA_DIR")
      ->capture_default_str();
  cmd->add_flag("--quiet", args->quiet, "No progress output");
  cmd->callback([args, &exit_code] { exit_code = runSimulate(*args); });
}

}  // namespace adit::cli
