// The keyframe store: every view id's pose, covariance, time and image data, stored once
// (002_520b8a1c6b683a35.txt Sect. IV-A: the "bank" of image data indexed by the 3-D model).
// Voxels hold only view ids (view banks in TsdfVolume); everything else about a view is here.
//
// Thread safety: all methods may be called concurrently (one internal mutex); the payload is
// shared, immutable, and never copied on lookup.
#pragma once

#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"
#include "adit/mapping/types.hpp"

namespace adit::mapping {

using Matrix6d = Eigen::Matrix<double, 6, 6>;

struct Keyframe {
  ViewId id = kNoView;
  std::string run;     // survey run the view belongs to
  std::string sensor;  // rig / camera / scanner name
  Eigen::Isometry3d T_W_S = Eigen::Isometry3d::Identity();
  // Pose covariance, order (x, y, z, rx, ry, rz): translation in m^2, rotation (small-angle,
  // in the world frame) in rad^2.
  Matrix6d covariance = Matrix6d::Zero();
  std::int64_t stamp_ns = 0;
  // Opaque bytes (image patches for later matching); shared, never mutated after add.
  std::shared_ptr<const std::vector<std::uint8_t>> payload;

  // Checks id, pose (finite, orthonormal rotation) and covariance (finite, symmetric).
  Status validate() const;
};

class KeyframeStore {
 public:
  KeyframeStore() = default;
  KeyframeStore(const KeyframeStore& other);
  KeyframeStore& operator=(const KeyframeStore& other);

  // Adds a keyframe; kAlreadyExists if the id is taken, kInvalidArgument for a bad field.
  Status add(Keyframe keyframe);
  // Replaces the pose and covariance of an existing keyframe (after re-optimisation).
  Status updatePose(ViewId id, const Eigen::Isometry3d& T_W_S, const Matrix6d& covariance);
  std::optional<Keyframe> get(ViewId id) const;
  std::vector<ViewId> ids() const;  // ascending
  std::size_t size() const;

  // Binary file with a checksum; a truncated or corrupt file reads as kDataLoss.
  Status write(const std::string& path) const;
  static StatusOr<KeyframeStore> read(const std::string& path);

 private:
  mutable std::mutex mutex_;
  std::map<ViewId, Keyframe> frames_;
};

// Distance between two poses used to pick the closest view (002 Sect. IV-A picks the
// reference view by closest pose): ||t_a - t_b|| + rotation_weight_m_per_rad * angle(R_a^T R_b).
// With the default 0.5 m/rad, turning by 90 degrees counts like moving 0.79 m, which matches
// how quickly the overlap of a tunnel rig's view falls with rotation versus translation.
double poseDistance(const Eigen::Isometry3d& a, const Eigen::Isometry3d& b,
                    double rotation_weight_m_per_rad = 0.5);

}  // namespace adit::mapping
