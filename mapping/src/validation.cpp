#include "adit/mapping/validation.hpp"

#include <cmath>

namespace adit::mapping {

Status validateRigidTransform(const Eigen::Isometry3d& T, const std::string& field) {
  const Eigen::Matrix4d& m = T.matrix();
  if (!m.allFinite()) return Status::invalidArgument(field, "contains NaN or infinite values");
  const Eigen::Matrix3d R = T.linear();
  if ((R.transpose() * R - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff() >
          kRotationTolerance ||
      R.determinant() < 0)
    return Status::invalidArgument(field, "rotation part is not orthonormal with determinant +1");
  if (std::abs(m(3, 0)) + std::abs(m(3, 1)) + std::abs(m(3, 2)) > 0 || m(3, 3) != 1.0)
    return Status::invalidArgument(field, "last row must be [0 0 0 1]");
  return Status::ok();
}

}  // namespace adit::mapping
