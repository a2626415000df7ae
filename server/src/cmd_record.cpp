#include "cmd_record.hpp"

#include <cstdio>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/live/aravis_camera.hpp"
#include "adit/tracking/sources/live/live_recorder.hpp"

namespace adit::cli {

namespace {

struct RecordArgs {
  std::vector<std::string> cameras;
  std::vector<std::string> names;
  std::optional<std::size_t> frames;
  std::optional<double> seconds;
  std::optional<double> exposure_us;
  std::optional<double> gain;
  std::optional<double> frame_rate_hz;
  std::optional<int> width_px, height_px;
  std::string pixel_format = "Mono8";
  std::string trigger = "free-run";
  std::string trigger_source = "Line0";
  std::string calibration;
  std::string out;
  double max_outage_s = 15;
  bool fsync = false;
  bool fake_interface = false;
};

// Exit codes: see cmd_record.hpp.
int fail(int code, const Status& st) {
  std::fprintf(stderr, "adit record: %s\n", st.toString().c_str());
  return code;
}

int runRecord(const RecordArgs& a) {
  using namespace adit::tracking;
  if (!a.names.empty() && a.names.size() != a.cameras.size())
    return fail(2, Status::invalidArgument("--name", "give one --name per --camera or none"));
  const auto format = parseLivePixelFormat(a.pixel_format);
  if (!format)
    return fail(2, Status::invalidArgument("--pixel-format", "'" + a.pixel_format +
                                                                 "' is not Mono8, Mono10, "
                                                                 "Mono12 or Mono16"));
  const auto trigger = parseLiveTriggerMode(a.trigger);
  if (!trigger)
    return fail(2, Status::invalidArgument("--trigger", "'" + a.trigger +
                                                            "' is not free-run, software or "
                                                            "hardware"));
  std::optional<CalibrationFile> calibration;
  if (!a.calibration.empty()) {
    auto c = readCalibrationFile(a.calibration);
    if (!c) return fail(2, c.status());
    calibration = std::move(*c);
  }
  if (a.fake_interface) enableAravisFakeInterface();

  std::vector<std::unique_ptr<AravisCamera>> cameras;
  for (std::size_t i = 0; i < a.cameras.size(); ++i) {
    AravisCameraOptions o;
    o.device = a.cameras[i];
    if (!a.names.empty()) o.name = a.names[i];
    o.pixel_format = *format;
    o.width_px = a.width_px;
    o.height_px = a.height_px;
    o.exposure_us = a.exposure_us;
    o.gain = a.gain;
    o.frame_rate_hz = a.frame_rate_hz;
    o.trigger = *trigger;
    o.hardware_trigger_source = a.trigger_source;
    // Recording must not drop frames while a PNG is being encoded.
    o.queue_capacity = 64;
    o.stream_buffers = 16;
    auto cam = AravisCamera::open(o);
    if (!cam) {
      const StatusCode c = cam.status().code();
      return fail(
          c == StatusCode::kUnavailable || c == StatusCode::kNotFound ? 1 : 2,
          Status{c, "--camera " + o.device + ": " + cam.status().message(), cam.status().field()});
    }
    const AravisCameraSettings s = (*cam)->settings();
    std::printf("adit record: camera '%s' = %s %s serial %s, %dx%d %s, exposure %g us, gain %g, ",
                (*cam)->name().c_str(), s.vendor.c_str(), s.model.c_str(), s.serial.c_str(),
                s.width_px, s.height_px, livePixelFormatName(s.pixel_format),
                s.exposure_us.value_or(0), s.gain.value_or(0));
    if (s.trigger == LiveTriggerMode::kFreeRun)
      std::printf("free-run at %g Hz\n", s.frame_rate_hz.value_or(0));
    else
      std::printf("%s trigger (%s)\n", liveTriggerModeName(s.trigger), s.trigger_source.c_str());
    cameras.push_back(std::move(*cam));
  }
  std::vector<const AravisCamera*> const_cams;
  std::vector<AravisCamera*> cams;
  for (auto& c : cameras) {
    const_cams.push_back(c.get());
    cams.push_back(c.get());
  }
  auto manifest = liveRecordingManifest(const_cams, calibration ? &*calibration : nullptr);
  if (!manifest) return fail(2, manifest.status());
  if (calibration) {
    // Rigs of the calibration whose two cameras are both recorded come along.
    for (const auto& rig : calibration->rigs)
      if (manifest->findCamera(rig.left_camera) && manifest->findCamera(rig.right_camera))
        manifest->rigs.push_back(rig);
    if (Status st = manifest->validate(); !st) return fail(2, st);
  }
  DatasetWriterOptions wopt;
  wopt.fsync_each_frame = a.fsync;
  auto writer = DatasetWriter::create(a.out, *manifest, wopt);
  if (!writer) return fail(2, writer.status());

  LiveRecordLimits limits;
  limits.frames_per_camera = a.frames;
  limits.seconds = a.seconds;
  limits.max_outage_s = a.max_outage_s;
  limits.progress = [](const LiveRecordProgress& p) {
    std::string line;
    for (std::size_t i = 0; i < p.cameras.size(); ++i)
      line += "  " + p.cameras[i] + ": " + std::to_string(p.frames_written[i]);
    std::printf("adit record: %6.1f s%s frames%s\n", p.elapsed_s, line.c_str(),
                p.losses > 0 ? ("  (" + std::to_string(p.losses) + " losses)").c_str() : "");
    std::fflush(stdout);
  };
  auto summary = recordLive(cams, **writer, limits);
  const Status closed = (*writer)->close();
  if (!summary) {
    fail(1, summary.status());
    if (closed)
      std::fprintf(stderr, "adit record: the frames recorded until then are in %s\n",
                   (*writer)->directory().c_str());
    return 1;
  }
  if (!closed) return fail(1, closed);
  for (const auto& c : cameras) {
    const AravisCameraStats s = c->stats();
    std::printf(
        "adit record: '%s': %llu delivered, %llu incomplete, %llu id gaps, %llu dropped by the "
        "queue, %llu stream underruns, %llu losses, %llu reconnects\n",
        c->name().c_str(), static_cast<unsigned long long>(s.delivered),
        static_cast<unsigned long long>(s.incomplete),
        static_cast<unsigned long long>(s.frame_id_gaps),
        static_cast<unsigned long long>(s.queue_dropped),
        static_cast<unsigned long long>(s.stream_underruns),
        static_cast<unsigned long long>(s.losses), static_cast<unsigned long long>(s.reconnects));
  }
  std::size_t total = 0, skipped = 0;
  for (std::size_t i = 0; i < summary->cameras.size(); ++i) {
    total += summary->frames_written[i];
    skipped += summary->frames_skipped[i];
  }
  std::printf("adit record: wrote %zu frames (%zu skipped: stamp not increasing) to %s in %.2f s\n",
              total, skipped, (*writer)->directory().c_str(), summary->elapsed_s);
  return 0;
}

}  // namespace

void addRecordCommand(CLI::App& app, int& exit_code) {
  static RecordArgs args;  // lives as long as the app (one parse per process)
  auto* r = app.add_subcommand("record", "Record live Aravis cameras into an adit dataset");
  r->add_option("--camera", args.cameras,
                "Camera: a GigE Vision IP address (opened directly) or an Aravis device id "
                "(a USB3 Vision id, Fake_1; GigE ids mean a broadcast discovery); repeat for more")
      ->required();
  r->add_option("--name", args.names, "Camera name in the dataset, one per --camera");
  auto* frames = r->add_option("--frames", args.frames, "Frames to record per camera");
  auto* seconds = r->add_option("--seconds", args.seconds, "Seconds to record");
  frames->excludes(seconds);
  seconds->excludes(frames);
  r->add_option("--exposure-us", args.exposure_us, "Exposure time (us)");
  r->add_option("--gain", args.gain, "Gain, in the camera's unit");
  r->add_option("--frame-rate", args.frame_rate_hz, "Frame rate (Hz), free-run only");
  r->add_option("--width", args.width_px, "Region width (px)");
  r->add_option("--height", args.height_px, "Region height (px)");
  r->add_option("--pixel-format", args.pixel_format, "Mono8, Mono10, Mono12 or Mono16")
      ->capture_default_str();
  r->add_option("--trigger", args.trigger, "free-run, software or hardware")->capture_default_str();
  r->add_option("--trigger-source", args.trigger_source, "Hardware trigger line")
      ->capture_default_str();
  r->add_option("--calibration", args.calibration,
                "Calibration file (adit calibrate) with the cameras' models and rigs")
      ->check(CLI::ExistingFile);
  r->add_option("--max-outage", args.max_outage_s,
                "Give up when a camera delivers nothing for this long (s)")
      ->capture_default_str();
  r->add_flag("--fsync", args.fsync, "fsync every PNG as it is written");
  r->add_flag("--fake-interface", args.fake_interface,
              "Enable Aravis' in-process fake camera (device Fake_1), for demos");
  r->add_option("--out", args.out, "Dataset directory (must not exist or be empty)")->required();
  r->callback([&exit_code] {
    if (!args.frames && !args.seconds) {
      std::fprintf(stderr, "adit record: give --frames N or --seconds S\n");
      exit_code = 2;
      return;
    }
    exit_code = runRecord(args);
  });
}

}  // namespace adit::cli
