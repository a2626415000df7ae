// Server-side survey sources (CreateRunRequest::source kReplay / kSimulator): a thread per run
// that produces stereo frame sets, tracks them with tracking::VisualOdometry against the map
// itself and hands every tracked frame to the service's normal durable ingest path.
//
//   simulator: the Embree renderer draws the survey vehicle's stereo rigs (sim::makeVehicleRig)
//              along the scene's route (sim::makeOutAndBack) in-process; the tracker gets the
//              perturbed ("calibrated") rigs, the true vehicle pose is the ground truth.
//   replay:    a recorded dataset through tracking::SurveyFrameSource; poses.csv (if any) is
//              the ground truth.
//
// The tracker reads the map through SourceSink (view-bank queries and keyframes, under the
// map's reader lock: they never wait for more than one batch's integration) and writes it
// through SourceSink::ingest: one batch per tracked frame with each rig's depth as uint16
// millimetres (half the WAL bytes of float metres), the frame's keyframe with its payload and
// the tracked body pose (TrackedPose), so a crash loses nothing acknowledged and the run's
// trajectory and drift come from the WAL like any other run's. Each frame waits for its batch
// to be fused before the next is tracked (the next reference view may be this frame).
//
//   aravis:    live cameras, one tracking::AravisStereoCamera per rig, calibrated by a dataset
//              manifest, a calibration file or the run's rig (requests.hpp SourceConfig). The
//              cameras are opened on the source's thread: a camera that does not answer fails
//              the run (state "failed", the error naming the camera and its field) and the
//              service goes on. A camera lost later is retried: the run keeps running with the
//              loss in SourceProgress::error until frames flow again.
//
// Resuming (ResumePoint; MapService::open). A simulator or replay source interrupted by a
// restart of the service starts again at the last frame set whose batch was acknowledged (the
// "seed"): the tracker is initialised at that batch's tracked pose, the seed is tracked again
// (deterministic: the simulator renders frame k with the same noise draw, a replay reads the
// same images) but not ingested a second time; its keyframe stays with the source so the next
// frames register to it as they did before the restart, and the map's keyframes (recovered
// from the WAL) serve as references through the view bank as before. The covariance of frames
// whose reference chain goes back to the seed is the tracker's (which starts at zero there)
// plus the seed's acknowledged covariance carried through the chain (002 Eq. (6)-(7) with the
// relative part's covariance zero), so the accumulated uncertainty goes on from where it was.
// Not carried over: the tracker's motion model (the first step after the seed is predicted as
// "unknown motion", as after a lost frame) and its calibration-scale term, which restarts from
// the seed. Frames lost (not acknowledged) right before the crash are tracked again.
//
// Thread safety: start() may be called from any thread; stop() and the destructor from one.
#pragma once

#include <Eigen/Geometry>
#include <atomic>
#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "adit/api/requests.hpp"
#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/status.hpp"
#include "adit/mapping/view_bank.hpp"

namespace adit::api::internal {

// What a source needs from the service, for one map and run (implemented in map_service.cpp).
// Called from the source's thread only.
class SourceSink {
 public:
  virtual ~SourceSink() = default;
  virtual StatusOr<std::vector<mapping::ViewVotes>> visibleViews(
      const mapping::VisibleViewsQuery& query) = 0;
  virtual std::optional<mapping::Keyframe> keyframe(ViewId id) = 0;
  // The normal ingest (validation, WAL, fsync); returns the acked seq.
  virtual StatusOr<std::uint64_t> ingest(IngestRequest&& request) = 0;
  // Until batch `seq` is in the volume (not waiting for the mesh); kUnavailable on timeout.
  virtual Status waitIntegrated(std::uint64_t seq) = 0;
  // The first view id no view of the map uses (the tracker numbers its views from there).
  virtual ViewId nextFreeView() = 0;
  // The map's MapConfig::mesh_max_sigma_m (0: the map meshes by weight alone).
  virtual double meshMaxSigma() const = 0;
  virtual void progress(const SourceProgress& progress) = 0;
};

// Where a resumed source starts (see above): its run's last acknowledged tracked pose.
struct ResumePoint {
  std::int64_t stamp_ns = 0;
  Eigen::Isometry3d T_W_B = Eigen::Isometry3d::Identity();
  Matrix6d covariance = Matrix6d::Zero();
  std::uint64_t frames_done = 0;  // tracked batches acknowledged before the restart
  std::uint64_t resumes = 1;      // SourceProgress::resumes once started
};

class SurveySource {
 public:
  // Checks what can be checked at once (the dataset opens, the scene and its route exist),
  // naming the field ("source.dataset", "source.scene", "source.sensors") with
  // kInvalidArgument. `scenes_dir` is used when config.data_dir is empty. begin() starts it.
  // `rig`: the run's rig (a kAravis source without a calibration path uses it). `resume`: a
  // simulator or replay source restarted after the service was (see above).
  static StatusOr<std::unique_ptr<SurveySource>> create(
      const std::string& run, SourceKind kind, const SourceConfig& config,
      const std::string& scenes_dir, std::shared_ptr<SourceSink> sink,
      const std::optional<tracking::StereoRig>& rig = std::nullopt,
      const std::optional<ResumePoint>& resume = std::nullopt);
  // Starts the thread (once the run exists in the service).
  void begin();
  // Frame sets the source will produce.
  std::uint64_t framesTotal() const;
  ~SurveySource();  // stop()
  SurveySource(const SurveySource&) = delete;
  SurveySource& operator=(const SurveySource&) = delete;

  // Asks the thread to stop after the frame it is processing and joins it (state kStopped
  // unless it had finished or failed).
  void stop();

  struct Producer;  // survey_source.cpp

 private:
  SurveySource() = default;
  void run();

  std::string run_;
  SourceConfig config_;
  std::shared_ptr<SourceSink> sink_;
  std::unique_ptr<Producer> producer_;
  std::optional<ResumePoint> resume_;
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

}  // namespace adit::api::internal
