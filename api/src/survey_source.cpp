#include "survey_source.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <map>
#include <random>
#include <unordered_set>

#include "adit/tracking/absolute_orientation.hpp"
#include "adit/tracking/sources/dataset.hpp"
#include "adit/tracking/sources/live/aravis_stereo.hpp"
#include "adit/tracking/sources/sim/renderer.hpp"
#include "adit/tracking/sources/sim/scene.hpp"
#include "adit/tracking/sources/sim/simulator.hpp"
#include "adit/tracking/sources/sim/vehicle.hpp"
#include "adit/tracking/sources/survey.hpp"
#include "adit/tracking/visual_odometry.hpp"
#include "internal.hpp"

namespace adit::api::internal {

using Clock = std::chrono::steady_clock;

// One frame set and, when the source knows it, the true body pose at its trigger.
struct SourceFrame {
  tracking::StereoFrameSet frames;
  std::optional<Eigen::Isometry3d> T_W_B_true;
};

// Produces the frame sets of a source (used by the source's thread only).
struct SurveySource::Producer {
  virtual ~Producer() = default;
  // Heavy preparation (scene acceleration structure) on the source's thread.
  virtual Status prepare() { return Status::ok(); }
  virtual StatusOr<std::optional<SourceFrame>> next() = 0;
  // Positions the source so that next() returns the frame set stamped `stamp_ns` (a resumed
  // source's seed, after prepare()); false when there is none.
  virtual StatusOr<bool> seek(std::int64_t stamp_ns) {
    (void)stamp_ns;
    return false;
  }
  virtual std::uint64_t total() const = 0;  // 0: unknown (a live source)
  // Live sources: a kUnavailable from next() (a camera lost, reconnecting) is reported and
  // retried instead of ending the run.
  bool live = false;
  std::vector<tracking::BodyRig> rigs;  // as the tracker knows them (calibrated)
  std::optional<Eigen::Isometry3d> T_W_B_start;
  std::string sensor = "vehicle";
};

namespace {

// --- the simulator ----------------------------------------------------------------------------
struct SimulatorProducer : SurveySource::Producer {
  tracking::sim::SimulatorScene named;
  tracking::sim::VehicleRig vehicle;  // the true rigs (rendering)
  tracking::sim::VehicleTrajectory trajectory;
  std::unique_ptr<tracking::sim::Renderer> renderer;
  tracking::sim::RenderConfig render_config;
  // Per rig exposure control (renderer.hpp), settled on the first frame rendered (the start,
  // or the frame a resumed run seeks to), as runSimulation does.
  std::vector<tracking::sim::AutoExposure> exposure;
  std::uint64_t seed = 1;
  std::size_t steps = 0, k = 0;

  Status prepare() override {
    auto scene = tracking::sim::Scene::create(named.description);
    if (!scene) return withFieldPrefix(scene.status(), "source.scene: ");
    tracking::sim::RenderConfig render = named.render;
    render.want_depth = false;
    render.want_points = false;
    renderer = std::make_unique<tracking::sim::Renderer>(*scene, render);
    render_config = render;
    return Status::ok();
  }

  StatusOr<std::optional<SourceFrame>> next() override {
    if (k >= steps) return std::optional<SourceFrame>();
    SourceFrame f;
    const Eigen::Isometry3d& T_W_V = trajectory.T_W_V[k];
    f.frames.stamp_ns = trajectory.stamp_ns[k];
    f.T_W_B_true = T_W_V;
    while (exposure.size() < vehicle.rigs.size()) {
      const std::size_t r = exposure.size();
      tracking::sim::AutoExposure meter({}, render_config.exposure);
      if (auto s = tracking::sim::settleExposure(*renderer, render_config, meter, vehicle.rigs[r],
                                                 T_W_V * vehicle.T_V_L[r], seed);
          !s) {
        return s;
      }
      exposure.push_back(meter);
    }
    for (std::size_t r = 0; r < vehicle.rigs.size(); ++r) {
      // Rendered with the true rig; the tracker only knows the calibrated one.
      auto images = tracking::sim::renderStereoMetered(*renderer, render_config, exposure[r],
                                                       vehicle.rigs[r], T_W_V * vehicle.T_V_L[r],
                                                       seed * 1'000'003ull + 2 * k + r);
      if (!images) return images.status();
      f.frames.left.push_back(images->first.image);
      f.frames.right.push_back(images->second.image);
    }
    ++k;
    return std::optional<SourceFrame>(std::move(f));
  }
  StatusOr<bool> seek(std::int64_t stamp_ns) override {
    for (std::size_t i = 0; i < steps; ++i) {
      if (trajectory.stamp_ns[i] == stamp_ns) {
        k = i;
        return true;
      }
    }
    return false;
  }
  std::uint64_t total() const override { return steps; }
};

StatusOr<std::unique_ptr<SurveySource::Producer>> makeSimulator(const SourceConfig& c,
                                                                const std::string& scenes_dir) {
  auto p = std::make_unique<SimulatorProducer>();
  auto named = tracking::sim::makeNamedScene(c.scene, c.data_dir.empty() ? scenes_dir : c.data_dir);
  if (!named)
    return Status::invalidArgument("source.scene",
                                   "scene '" + c.scene + "': " + named.status().toString());
  p->named = std::move(*named);
  tracking::sim::VehicleRigConfig vc;
  vc.width_px = c.width_px;
  vc.height_px = c.height_px;
  p->vehicle = tracking::sim::makeVehicleRig(vc);
  tracking::sim::MotionConfig mc;
  mc.speed_m_per_s = c.speed_m_per_s;
  mc.frame_rate_hz = c.frame_rate_hz;
  mc.reverse_back = c.motion == "out-and-back";
  auto trajectory = tracking::sim::makeOutAndBack(p->named.route_W, mc);
  if (!trajectory) return withFieldPrefix(trajectory.status(), "source.");
  p->trajectory = std::move(*trajectory);
  p->seed = c.seed;
  p->steps = p->trajectory.T_W_V.size();
  if (c.max_frames > 0) p->steps = std::min(p->steps, static_cast<std::size_t>(c.max_frames));
  if (p->steps == 0) return Status::invalidArgument("source.scene", "the route has no frames");
  // The calibration a real survey would have: perturbed as runSimulation perturbs it.
  std::mt19937_64 rng(c.seed ^ 0xCA11B8A7Eull);
  for (std::size_t r = 0; r < p->vehicle.rigs.size(); ++r) {
    tracking::BodyRig b;
    b.rig =
        tracking::sim::perturbRig(p->vehicle.rigs[r], tracking::sim::CalibrationErrorConfig{}, rng);
    b.T_B_L = p->vehicle.T_V_L[r];
    p->rigs.push_back(std::move(b));
  }
  // The survey starts at a surveyed point: the true start pose (as 002's runs start at a
  // known position), after which only the images are used.
  p->T_W_B_start = p->trajectory.T_W_V.front();
  return std::unique_ptr<SurveySource::Producer>(std::move(p));
}

// --- replay of a recorded dataset -------------------------------------------------------------
struct ReplayProducer : SurveySource::Producer {
  std::unique_ptr<tracking::DatasetReader> reader;
  std::optional<tracking::SurveyFrameSource> source;
  std::map<std::int64_t, Eigen::Isometry3d> truth;  // by stamp
  std::uint64_t limit = 0;
  std::uint64_t produced = 0;

  std::optional<tracking::StereoFrameSet> pending;  // read by seek(), returned first

  StatusOr<std::optional<SourceFrame>> next() override {
    if (produced >= limit) return std::optional<SourceFrame>();
    SourceFrame f;
    if (pending) {
      f.frames = std::move(*pending);
      pending.reset();
    } else {
      auto set = source->next();
      if (!set) return set.status();
      if (!*set) return std::optional<SourceFrame>();
      f.frames = std::move(**set);
    }
    if (auto it = truth.find(f.frames.stamp_ns); it != truth.end()) f.T_W_B_true = it->second;
    ++produced;
    return std::optional<SourceFrame>(std::move(f));
  }
  // Reads (and decodes) the frame sets before the seed: the dataset index has no stamp seek.
  StatusOr<bool> seek(std::int64_t stamp_ns) override {
    while (produced < limit) {
      auto set = source->next();
      if (!set) return set.status();
      if (!*set || (*set)->stamp_ns > stamp_ns) return false;
      if ((*set)->stamp_ns == stamp_ns) {
        pending = std::move(**set);
        return true;
      }
      ++produced;
    }
    return false;
  }
  std::uint64_t total() const override { return limit; }
};

StatusOr<std::unique_ptr<SurveySource::Producer>> makeReplay(const SourceConfig& c) {
  auto p = std::make_unique<ReplayProducer>();
  auto reader = tracking::DatasetReader::open(c.dataset);
  if (!reader)
    return Status::invalidArgument(
        "source.dataset", "cannot open dataset '" + c.dataset + "': " + reader.status().toString());
  p->reader = std::make_unique<tracking::DatasetReader>(std::move(*reader));
  auto body = tracking::surveyBodyFromManifest(p->reader->manifest(), c.sensors);
  if (!body) return Status::invalidArgument("source.sensors", body.status().toString());
  for (const auto& g : tracking::surveyGroundTruth(*p->reader, *body))
    p->truth[g.stamp_ns] = g.T_W_S;
  p->rigs = body->rigs;
  if (!body->sensors.empty()) p->sensor = body->sensors.front();
  auto source = tracking::SurveyFrameSource::create(p->reader.get(), std::move(*body));
  if (!source) return Status::invalidArgument("source.dataset", source.status().toString());
  p->source.emplace(std::move(*source));
  p->limit = p->source->size();
  if (c.max_frames > 0)
    p->limit = std::min<std::uint64_t>(p->limit, static_cast<std::uint64_t>(c.max_frames));
  if (p->limit == 0)
    return Status::invalidArgument("source.dataset", "the dataset has no frame set");
  if (!p->truth.empty()) p->T_W_B_start = p->truth.begin()->second;
  return std::unique_ptr<SurveySource::Producer>(std::move(p));
}

// --- live Aravis cameras ---------------------------------------------------------------------
// The rigs of a kAravis source from its calibration (SourceConfig::calibration).
StatusOr<std::vector<tracking::BodyRig>> aravisRigs(const SourceConfig& c,
                                                    const std::optional<tracking::StereoRig>& rig,
                                                    std::string* sensor) {
  std::vector<tracking::BodyRig> rigs;
  std::error_code ec;
  if (c.calibration.empty()) {
    tracking::BodyRig b;
    b.rig = *rig;  // CreateRunRequest::validate requires it
    rigs.push_back(std::move(b));
  } else if (std::filesystem::is_directory(c.calibration, ec)) {
    tracking::DatasetOpenOptions o;
    o.check_frame_files = false;
    auto reader = tracking::DatasetReader::open(c.calibration, o);
    if (!reader)
      return Status::invalidArgument("source.calibration", "cannot open dataset '" + c.calibration +
                                                               "': " + reader.status().toString());
    auto body = tracking::surveyBodyFromManifest(reader->manifest(), c.sensors);
    if (!body) return Status::invalidArgument("source.sensors", body.status().toString());
    rigs = body->rigs;
    if (!body->sensors.empty()) *sensor = body->sensors.front();
  } else {
    auto file = tracking::readCalibrationFile(c.calibration);
    if (!file)
      return Status::invalidArgument(
          "source.calibration",
          "cannot read calibration file '" + c.calibration + "': " + file.status().toString());
    tracking::DatasetManifest m;
    m.cameras = file->cameras;
    m.rigs = file->rigs;
    for (const auto& r : file->rigs) {
      auto stereo = m.stereoRig(r.name);
      if (!stereo)
        return Status::invalidArgument("source.calibration",
                                       c.calibration + ": " + stereo.status().toString());
      tracking::BodyRig b;
      b.rig = std::move(*stereo);
      rigs.push_back(std::move(b));
    }
  }
  if (rigs.size() != c.cameras.size())
    return Status::invalidArgument("source.cameras", "has " + std::to_string(c.cameras.size()) +
                                                         " rigs but the calibration has " +
                                                         std::to_string(rigs.size()));
  return rigs;
}

struct AravisProducer : SurveySource::Producer {
  SourceConfig config;
  std::vector<tracking::AravisStereoOptions> options;  // per rig
  std::vector<std::unique_ptr<tracking::AravisStereoCamera>> cameras;
  std::uint64_t limit = 0;  // 0: until stopped
  std::uint64_t produced = 0;
  std::int64_t tolerance_ns = 0;

  static std::string cameraField(std::size_t rig, const std::string& side) {
    return "source.cameras[" + std::to_string(rig) + "]." + side;
  }
  // "left camera: ..." / field "left.<option>" of AravisStereoCamera -> the camera by name.
  Status named(std::size_t rig, const Status& st) const {
    const bool right = st.message().rfind("right", 0) == 0 || st.field().rfind("right", 0) == 0;
    const auto& o = right ? options[rig].right : options[rig].left;
    return Status(st.code(),
                  "camera " + o.device + " ('" + o.cameraName() + "', rig " + std::to_string(rig) +
                      (right ? " right" : " left") + "): " + st.message(),
                  cameraField(rig, right ? "right" : "left"));
  }

  Status prepare() override {
    for (std::size_t r = 0; r < options.size(); ++r) {
      for (const auto* o : {&options[r].left, &options[r].right})
        if (o->device.rfind("Fake_", 0) == 0) tracking::enableAravisFakeInterface();
      auto cam = tracking::AravisStereoCamera::open(options[r]);
      if (!cam) return named(r, cam.status());
      cameras.push_back(std::move(*cam));
    }
    return Status::ok();
  }

  StatusOr<std::optional<SourceFrame>> next() override {
    if (limit > 0 && produced >= limit) return std::optional<SourceFrame>();
    SourceFrame f;
    for (std::size_t r = 0; r < cameras.size(); ++r) {
      // Rigs after the first: drop pairs older than rig 0's by more than the tolerance (a
      // trigger another rig missed), a few at most.
      for (int attempt = 0;; ++attempt) {
        auto pair = cameras[r]->next();
        if (!pair) return named(r, pair.status());
        if (!*pair) return std::optional<SourceFrame>();
        const std::int64_t stamp = (*pair)->stampNs();
        if (r > 0 && stamp < f.frames.stamp_ns - tolerance_ns && attempt < 8) continue;
        if (r > 0 && std::llabs(stamp - f.frames.stamp_ns) > tolerance_ns)
          return Status(StatusCode::kUnavailable,
                        "rig " + std::to_string(r) + "'s pair (" + std::to_string(stamp) +
                            " ns) is not within the pairing tolerance of rig 0's (" +
                            std::to_string(f.frames.stamp_ns) +
                            " ns): are the rigs triggered "
                            "together?",
                        cameraField(r, "left"));
        if (r == 0) f.frames.stamp_ns = stamp;
        f.frames.left.push_back((*pair)->left.image);
        f.frames.right.push_back((*pair)->right.image);
        break;
      }
    }
    ++produced;
    return std::optional<SourceFrame>(std::move(f));
  }
  std::uint64_t total() const override { return limit; }
};

StatusOr<std::unique_ptr<SurveySource::Producer>> makeAravis(
    const SourceConfig& c, const std::optional<tracking::StereoRig>& rig) {
  auto p = std::make_unique<AravisProducer>();
  p->live = true;
  p->config = c;
  p->sensor = "aravis";
  auto rigs = aravisRigs(c, rig, &p->sensor);
  if (!rigs) return rigs.status();
  p->rigs = std::move(*rigs);
  const auto trigger = tracking::parseLiveTriggerMode(c.trigger);
  if (!trigger) return Status::invalidArgument("source.trigger", "unknown trigger mode");
  const double period_ms = 1000.0 / c.frame_rate_hz;
  p->tolerance_ns = static_cast<std::int64_t>(
      1e6 * (c.pairing_tolerance_ms > 0                         ? c.pairing_tolerance_ms
             : *trigger == tracking::LiveTriggerMode::kHardware ? 1.0
                                                                : 0.5 * period_ms));
  for (std::size_t r = 0; r < c.cameras.size(); ++r) {
    const AravisRigCameras& cams = c.cameras[r];
    tracking::AravisStereoOptions o;
    const std::string rig_name = "rig" + std::to_string(r);
    const auto side = [&](tracking::AravisCameraOptions& co, const std::string& device,
                          const std::string& name, const tracking::CameraModel& model,
                          const char* which) {
      co.device = device;
      co.name = name.empty() ? rig_name + "_" + which : name;
      co.trigger = *trigger;
      co.width_px = model.width_px;
      co.height_px = model.height_px;
      if (*trigger == tracking::LiveTriggerMode::kFreeRun) co.frame_rate_hz = c.frame_rate_hz;
    };
    side(o.left, cams.left, cams.left_name, p->rigs[r].rig.left, "left");
    side(o.right, cams.right, cams.right_name, p->rigs[r].rig.right, "right");
    o.pairing.tolerance_ns = p->tolerance_ns;
    if (Status s = o.validate(); !s) {
      const bool right = s.field().rfind("right", 0) == 0;
      return Status::invalidArgument(AravisProducer::cameraField(r, right ? "right" : "left"),
                                     s.message());
    }
    p->options.push_back(std::move(o));
  }
  if (c.max_frames > 0) p->limit = static_cast<std::uint64_t>(c.max_frames);
  return std::unique_ptr<SurveySource::Producer>(std::move(p));
}

Matrix6d symmetric(const Matrix6d& c) { return 0.5 * (c + c.transpose()); }

// The tracker's view of the map: reads through the sink, writes tracked frames as ingest
// batches and waits for their fusion.
class SinkTrackingMap : public tracking::TrackingMap {
 public:
  SinkTrackingMap(std::shared_ptr<SourceSink> sink, std::string run, double max_depth_m)
      : sink_(std::move(sink)), run_(std::move(run)), max_depth_m_(max_depth_m) {}

  void setTruth(std::optional<Eigen::Isometry3d> T) { truth_ = T; }

  // A resumed source (survey_source.hpp "Resuming"): the first tracked frame is the seed.
  void setResume(const ResumePoint& resume) {
    seeding_ = true;
    resumed_ = true;
    T_W_seed_ = resume.T_W_B;
    C_W_seed_ = symmetric(resume.covariance);
  }

  StatusOr<std::vector<mapping::ViewVotes>> visibleViews(
      const mapping::VisibleViewsQuery& query) override {
    return sink_->visibleViews(query);
  }
  std::optional<mapping::Keyframe> keyframe(mapping::ViewId id) override {
    if (seed_keyframe_ && id == seed_keyframe_->id) return seed_keyframe_;
    return sink_->keyframe(id);
  }

  Status fuse(const tracking::TrackedFrame& frame) override {
    if (seeding_) {
      // The seed was acknowledged before the restart: keep its keyframe here, ingest nothing.
      seeding_ = false;
      if (frame.keyframe) {
        seed_keyframe_ = *frame.keyframe;
        seed_keyframe_->covariance = C_W_seed_;
      }
      rooted_.insert(frame.view);
      last_rooted_ = true;
      return Status::ok();
    }
    Matrix6d cov = symmetric(frame.covariance);
    if (resumed_) {
      // Registered to a view whose chain starts at the seed (or coasting from such a frame):
      // add the seed's own covariance carried to this pose, 002 Eq. (7) with the tracker's
      // relative part (which it computed from a zero covariance at the seed).
      const bool rooted =
          frame.reference == mapping::kNoView ? last_rooted_ : rooted_.count(frame.reference) > 0;
      if (rooted) {
        cov += tracking::composePoseCovariance(T_W_seed_, C_W_seed_,
                                               T_W_seed_.inverse() * frame.T_W_B, Matrix6d::Zero());
        cov = symmetric(cov);
        rooted_.insert(frame.view);
      }
      last_rooted_ = rooted;
    }
    IngestRequest r;
    r.run = run_;
    for (std::size_t k = 0; k < frame.depth.size(); ++k) {
      const tracking::RigDepth& d = frame.depth[k];
      if (d.depth_m.empty()) continue;
      if (d.depth_m.type() != CV_32FC1 || !d.depth_m.isContinuous())
        return Status::invalidArgument("depth[" + std::to_string(k) + "].depth_m",
                                       "must be a continuous CV_32FC1 image");
      Measurement m;
      m.kind = Measurement::Kind::kDepth;
      m.T_W_S = d.T_W_Cr.matrix();
      // The body's accumulated covariance (the rig's lever arm is not propagated).
      m.covariance = cov;
      m.view_id = frame.view;
      m.stamp_ns = frame.stamp_ns;
      DepthData& dd = m.depth;
      dd.width_px = d.depth_m.cols;
      dd.height_px = d.depth_m.rows;
      dd.intrinsics = d.intrinsics;
      dd.intrinsics.width_px = dd.width_px;
      dd.intrinsics.height_px = dd.height_px;
      // Millimetres in 16 bits (up to 65.5 m): half the WAL bytes of float metres, well below
      // the stereo depth noise.
      dd.depth_raw.resize(static_cast<std::size_t>(dd.width_px) *
                          static_cast<std::size_t>(dd.height_px));
      const float* z = d.depth_m.ptr<float>();
      for (std::size_t i = 0; i < dd.depth_raw.size(); ++i) {
        const float v = z[i];
        dd.depth_raw[i] = std::isfinite(v) && v > 0 && v < 65.5f
                              ? static_cast<std::uint16_t>(std::lround(v * 1000.0f))
                              : std::uint16_t{0};
      }
      dd.raw_per_m = 1000.0;
      dd.min_depth_m = 0.1;
      dd.max_depth_m = max_depth_m_;
      r.measurements.push_back(std::move(m));
    }
    if (r.measurements.empty()) return Status::ok();
    TrackedPose pose;
    pose.stamp_ns = frame.stamp_ns;
    pose.T_W_B = frame.T_W_B.matrix();
    pose.covariance = cov;
    pose.view_id = frame.view;
    pose.reference = frame.reference;
    pose.reference_switched = frame.reference_switched;
    pose.inlier_ratio = std::clamp(frame.inlier_ratio, 0.0, 1.0);
    if (truth_) pose.position_error_m = (frame.T_W_B.translation() - truth_->translation()).norm();
    r.pose = pose;
    if (frame.keyframe) {
      r.keyframe = *frame.keyframe;
      r.keyframe->covariance = cov;
    } else {
      // The rigs of one frame share its view id, which a keyframe must own.
      r.keyframe = mapping::Keyframe{};
      r.keyframe->id = frame.view;
      r.keyframe->T_W_S = frame.T_W_B;
      r.keyframe->stamp_ns = frame.stamp_ns;
    }
    r.keyframe->covariance = symmetric(r.keyframe->covariance);
    for (auto& m : r.measurements) m.view_id = r.keyframe->id;
    auto seq = sink_->ingest(std::move(r));
    if (!seq) return seq.status();
    return sink_->waitIntegrated(*seq);
  }

 private:
  std::shared_ptr<SourceSink> sink_;
  std::string run_;
  double max_depth_m_;
  std::optional<Eigen::Isometry3d> truth_;
  bool seeding_ = false, resumed_ = false;
  Eigen::Isometry3d T_W_seed_ = Eigen::Isometry3d::Identity();
  Matrix6d C_W_seed_ = Matrix6d::Zero();
  std::optional<mapping::Keyframe> seed_keyframe_;
  std::unordered_set<mapping::ViewId> rooted_;  // views whose covariance chain starts at the seed
  bool last_rooted_ = false;
};

}  // namespace

StatusOr<std::unique_ptr<SurveySource>> SurveySource::create(
    const std::string& run, SourceKind kind, const SourceConfig& config,
    const std::string& scenes_dir, std::shared_ptr<SourceSink> sink,
    const std::optional<tracking::StereoRig>& rig, const std::optional<ResumePoint>& resume) {
  StatusOr<std::unique_ptr<Producer>> producer = Status::ok();
  if (kind == SourceKind::kSimulator) {
    producer = makeSimulator(config, scenes_dir);
  } else if (kind == SourceKind::kReplay) {
    producer = makeReplay(config);
  } else if (kind == SourceKind::kAravis) {
    producer = makeAravis(config, rig);
  } else {
    return Status(StatusCode::kFailedPrecondition,
                  std::string("source ") + sourceKindName(kind) + " cannot run in aditd",
                  "source.kind");
  }
  if (!producer) return producer.status();
  std::unique_ptr<SurveySource> s(new SurveySource());
  s->run_ = run;
  s->config_ = config;
  s->sink_ = std::move(sink);
  s->producer_ = std::move(*producer);
  if (resume && !s->producer_->live) s->resume_ = resume;
  SourceProgress p;
  p.state = SourceProgress::State::kStarting;
  p.frames_total = s->producer_->total();
  if (s->resume_) {
    p.resumes = s->resume_->resumes;
    p.frames_processed = p.frames_tracked = s->resume_->frames_done;
  }
  s->sink_->progress(p);
  return s;
}

std::uint64_t SurveySource::framesTotal() const { return producer_->total(); }

void SurveySource::begin() {
  if (!thread_.joinable()) thread_ = std::thread([this] { run(); });
}

SurveySource::~SurveySource() { stop(); }

void SurveySource::stop() {
  stop_ = true;
  if (thread_.joinable()) thread_.join();
}

void SurveySource::run() {
  const auto t0 = Clock::now();
  SourceProgress progress;
  progress.state = SourceProgress::State::kRunning;
  progress.frames_total = producer_->total();
  // Counts before a restart: the acknowledged frame sets (frames lost then are not known).
  const std::uint64_t base = resume_ ? resume_->frames_done : 0;
  if (resume_) progress.resumes = resume_->resumes;
  progress.frames_processed = progress.frames_tracked = base;
  const auto report = [&](SourceProgress::State state, const Status& error = Status::ok()) {
    progress.state = state;
    progress.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
    progress.frames_per_s =
        progress.seconds > 0
            ? static_cast<double>(progress.frames_processed - base) / progress.seconds
            : 0;
    if (!error) progress.error = error.toString();
    sink_->progress(progress);
  };
  const auto fail = [&](const Status& s) { report(SourceProgress::State::kFailed, s); };
  try {
    if (Status s = producer_->prepare(); !s) return fail(s);
    if (resume_) {
      auto found = producer_->seek(resume_->stamp_ns);
      if (!found) return fail(found.status());
      if (!*found)
        return report(
            SourceProgress::State::kInterrupted,
            Status(StatusCode::kFailedPrecondition,
                   "cannot resume after the restart: the source has no frame set "
                   "stamped " +
                       std::to_string(resume_->stamp_ns) + " ns (the last acknowledged one)",
                   "source"));
    }
    tracking::VisualOdometryConfig vc;
    vc.rigs = producer_->rigs;
    vc.run = run_;
    vc.sensor = producer_->sensor;
    vc.first_view_id = sink_->nextFreeView();
    if (producer_->T_W_B_start) vc.T_W_B_start = *producer_->T_W_B_start;
    if (resume_) vc.T_W_B_start = resume_->T_W_B;
    vc.max_depth_m = config_.max_depth_m;
    // The cheap dense variant tests/integration/test_tunnel_vo.cpp tracks with: dense
    // disparity serves fusion and seeds the features' own sub-pixel refinement.
    // A configured max_disparity_px fixes the horopter; otherwise it follows each rig's
    // geometry and the tracker's depth range (VisualOdometryConfig::horopter_from_depth_range).
    if (config_.max_disparity_px > 0) {
      vc.horopter_from_depth_range = false;
      vc.stereo.max_disparity_px = config_.max_disparity_px;
    }
    vc.stereo.fill_holes = false;
    vc.stereo.subpixel_refine_iterations = 0;
    vc.stereo.left_right_check = false;
    // A map meshed by the fused estimate's sigma (MapConfig::mesh_max_sigma_m, the server's
    // form of the tracker's map_max_sigma_m) takes every depth with its noise weight, as the
    // tracker's own map does. A map meshed by weight alone (mesh_min_weight, 0 by default)
    // keeps the former per-measurement gate: without it single far measurements would be
    // meshed.
    if (!(sink_->meshMaxSigma() > 0)) vc.max_fused_sigma_m = 0.05;
    SinkTrackingMap map(sink_, run_, config_.max_depth_m);
    if (resume_) map.setResume(*resume_);
    auto vo = tracking::VisualOdometry::create(vc, &map);
    if (!vo) return fail(withFieldPrefix(vo.status(), "source.tracker."));
    report(SourceProgress::State::kRunning);
    std::optional<std::int64_t> first_stamp;
    while (!stop_) {
      auto frame = producer_->next();
      if (!frame && producer_->live && frame.status().code() == StatusCode::kUnavailable) {
        // A lost camera reconnects by itself (AravisCamera); the run goes on meanwhile.
        progress.error = frame.status().toString();
        report(SourceProgress::State::kRunning);
        std::this_thread::sleep_for(std::chrono::milliseconds(100));
        continue;
      }
      if (!frame) return fail(frame.status());
      if (producer_->live) progress.error.clear();
      if (!*frame) return report(SourceProgress::State::kFinished);
      SourceFrame& f = **frame;
      if (config_.real_time && !producer_->live) {
        if (!first_stamp) first_stamp = f.frames.stamp_ns;
        const auto due = t0 + std::chrono::nanoseconds(f.frames.stamp_ns - *first_stamp);
        while (!stop_ && Clock::now() < due)
          std::this_thread::sleep_for(
              std::min<Clock::duration>(due - Clock::now(), std::chrono::milliseconds(50)));
      }
      map.setTruth(f.T_W_B_true);
      auto tracked = (*vo)->process(f.frames);
      if (!tracked) return fail(tracked.status());
      if (f.T_W_B_true) (*vo)->setGroundTruth(*f.T_W_B_true);
      const tracking::DriftStatistics& d = (*vo)->drift();
      // The seed of a resumed run was counted before the restart.
      const std::uint64_t seed = resume_ ? 1 : 0;
      progress.frames_processed = base + d.frames - std::min<std::uint64_t>(seed, d.frames);
      progress.frames_tracked = base + d.tracked;
      progress.frames_lost = d.lost;
      report(SourceProgress::State::kRunning);
    }
    report(SourceProgress::State::kStopped);
  } catch (const std::exception& e) {
    fail(Status(StatusCode::kInternal, std::string("source threw: ") + e.what(), "source"));
  }
}

}  // namespace adit::api::internal
