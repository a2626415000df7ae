// Validation shared by every entry point that takes a pose (integrators, keyframes, view
// queries, and later the api facade), so the rule and its message are the same everywhere.
#pragma once

#include <Eigen/Geometry>
#include <string>

#include "adit/mapping/status.hpp"

namespace adit::mapping {

// Rotations may deviate from orthonormal by this much per entry (poses that went through text
// with 6 significant digits still pass).
inline constexpr double kRotationTolerance = 1e-5;

// OK for a finite rigid transform: orthonormal rotation with determinant +1 and last row
// [0 0 0 1]. Otherwise kInvalidArgument naming `field`.
Status validateRigidTransform(const Eigen::Isometry3d& T, const std::string& field);

}  // namespace adit::mapping
