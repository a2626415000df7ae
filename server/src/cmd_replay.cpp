#include "cmd_replay.hpp"

#include <chrono>
#include <cinttypes>
#include <cstdio>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/replay.hpp"
#include "adit/tracking/sources/stereo_pairing.hpp"

namespace adit::cli {

namespace {

struct ReplayArgs {
  std::string dataset;
  std::string rate = "fast";
  double speed = 1.0;
  std::vector<std::string> cameras;
  std::string pair_rig;
  std::int64_t tolerance_ns = 1'000'000;
  bool quiet = false;
};

int fail(int code, const Status& st) {
  std::fprintf(stderr, "adit replay: %s\n", st.toString().c_str());
  return code;
}

int runReplay(const ReplayArgs& a) {
  using namespace adit::tracking;
  using Clock = std::chrono::steady_clock;
  tracking::ReplayOptions opt;
  if (a.rate == "fast") {
    opt.rate = ReplayRate::kFast;
  } else if (a.rate == "recorded") {
    opt.rate = ReplayRate::kRecorded;
  } else {
    return fail(2, Status::invalidArgument("--rate", "must be 'fast' or 'recorded'"));
  }
  opt.speed = a.speed;
  opt.cameras = a.cameras;
  auto reader = DatasetReader::open(a.dataset);
  if (!reader) return fail(2, reader.status());
  auto shared = std::make_shared<const DatasetReader>(std::move(*reader));
  const DatasetManifest& m = shared->manifest();
  std::unique_ptr<StereoPairer> pairer;
  if (!a.pair_rig.empty()) {
    const StereoRigCalibration* rig = m.findRig(a.pair_rig);
    if (!rig) return fail(2, Status::invalidArgument("--pairs", "no rig '" + a.pair_rig + "'"));
    StereoPairingOptions po;
    po.tolerance_ns = a.tolerance_ns;
    pairer = std::make_unique<StereoPairer>(rig->left_camera, rig->right_camera, po);
  }
  auto src = DatasetReplaySource::create(shared, opt);
  if (!src) return fail(2, src.status());
  const std::size_t total = (*src)->frameCount();
  std::printf(
      "adit replay: %s: %zu cameras, %zu rigs, %zu frames over %.3f s, %zu ground-truth "
      "poses (rate %s, speed %g)\n",
      a.dataset.c_str(), m.cameras.size(), m.rigs.size(), total,
      static_cast<double>((*src)->spanNs()) * 1e-9, shared->groundTruthPoses().size(),
      a.rate.c_str(), a.speed);
  if (!a.quiet) std::printf("camera,frame_id,stamp_ns\n");
  const auto t0 = Clock::now();
  auto last_progress = t0;
  std::map<std::string, std::size_t> per_camera;
  std::size_t n = 0;
  while (true) {
    auto f = (*src)->next();
    if (!f) return fail(1, f.status());
    if (!f->has_value()) break;
    const Frame& frame = **f;
    ++n;
    ++per_camera[frame.camera];
    if (!a.quiet)
      std::printf("%s,%" PRIu64 ",%" PRId64 "\n", frame.camera.c_str(), frame.frame_id,
                  frame.stamp_ns);
    if (pairer) pairer->push(frame);
    const auto now = Clock::now();
    if (now - last_progress > std::chrono::seconds(1)) {
      std::fprintf(stderr, "adit replay: %zu/%zu frames (%.0f %%)\n", n, total,
                   100.0 * static_cast<double>(n) / static_cast<double>(total));
      last_progress = now;
    }
  }
  const double wall_s = std::chrono::duration<double>(Clock::now() - t0).count();
  std::printf("adit replay: %zu frames in %.3f s (%.1f frames/s)\n", n, wall_s,
              wall_s > 0 ? static_cast<double>(n) / wall_s : 0.0);
  for (const auto& c : m.cameras) {
    const auto it = per_camera.find(c.model.name);
    if (it == per_camera.end()) continue;
    std::printf("  %s: %zu frames, %dx%d, %d-bit\n", c.model.name.c_str(), it->second,
                c.model.width_px, c.model.height_px, c.bit_depth);
  }
  if (pairer)
    std::printf("  rig %s: %zu stereo pairs within %" PRId64
                " ns, %zu left and %zu right unpaired\n",
                a.pair_rig.c_str(), pairer->pairedCount(), a.tolerance_ns,
                pairer->unpairedLeft() + pairer->pendingLeft(),
                pairer->unpairedRight() + pairer->pendingRight());
  return 0;
}

}  // namespace

void addReplayCommand(CLI::App& app, int& exit_code) {
  static ReplayArgs args;  // lives as long as the app (one parse per process)
  auto* r = app.add_subcommand("replay", "Replay a recorded adit dataset and print its frames");
  r->add_option("dataset", args.dataset, "Dataset directory (manifest.yml, frames/)")
      ->required()
      ->check(CLI::ExistingDirectory);
  r->add_option("--rate", args.rate, "fast (as fast as possible) or recorded (real time)")
      ->capture_default_str();
  r->add_option("--speed", args.speed, "Speed factor for --rate recorded")->capture_default_str();
  r->add_option("--camera", args.cameras, "Replay only this camera (repeat for more)");
  r->add_option("--pairs", args.pair_rig, "Also pair the frames of this rig and count the pairs");
  r->add_option("--tolerance-ns", args.tolerance_ns, "Stereo pairing tolerance (ns)")
      ->capture_default_str();
  r->add_flag("--quiet", args.quiet, "Print only the summary, not every frame");
  r->callback([&exit_code] { exit_code = runReplay(args); });
}

}  // namespace adit::cli
