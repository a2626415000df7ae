// ICP registration to a reference after outlier clipping and depth-binned thinning
// (002_520b8a1c6b683a35.txt Sect. V-A); see registration.hpp.
//
// PCL is compiled with PCL_NO_PRECOMPILE: every PCL template used here is instantiated in this
// translation unit with the project's flags. The Debian PCL libraries are built without AVX,
// and Eigen's alignment of fixed-size types (Matrix4f members of the registration classes,
// the k-d tree's state) depends on it; mixing their precompiled instances with code built for
// x86-64-v3 would disagree on object layout.
#define PCL_NO_PRECOMPILE 1

#include "adit/tracking/registration.hpp"

#include <pcl/kdtree/kdtree_flann.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/registration/icp.h>
#include <pcl/registration/transformation_estimation_point_to_plane_lls.h>

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <numeric>
#include <string>

namespace adit::tracking {
namespace {

bool finite(const Eigen::Vector3f& p) { return p.allFinite(); }

Status checkPositiveFinite(double v, const char* field) {
  if (!std::isfinite(v) || v <= 0) return Status::invalidArgument(field, "must be positive");
  return Status::ok();
}

Status checkRigid(const Eigen::Isometry3d& T, const std::string& field) {
  if (!T.matrix().allFinite()) return Status::invalidArgument(field, "must be finite");
  const Eigen::Matrix3d R = T.linear();
  if ((R.transpose() * R - Eigen::Matrix3d::Identity()).norm() > 1e-6 || R.determinant() < 0)
    return Status::invalidArgument(field, "must be a rigid transform (orthonormal rotation)");
  return Status::ok();
}

using Cloud = pcl::PointCloud<pcl::PointXYZ>;

// Points (already finite) shifted by -origin, as PCL's float cloud. Shifting to the reference's
// centroid keeps float precision at micrometres for models far from W's origin.
Cloud::Ptr toCloud(const std::vector<Eigen::Vector3d>& points, const Eigen::Vector3d& origin) {
  auto cloud = std::make_shared<Cloud>();
  cloud->reserve(points.size());
  for (const Eigen::Vector3d& p : points) {
    const Eigen::Vector3d q = p - origin;
    cloud->push_back(pcl::PointXYZ(static_cast<float>(q.x()), static_cast<float>(q.y()),
                                   static_cast<float>(q.z())));
  }
  cloud->width = static_cast<std::uint32_t>(cloud->size());
  cloud->height = 1;
  cloud->is_dense = true;
  return cloud;
}

using NormalCloud = pcl::PointCloud<pcl::PointNormal>;

NormalCloud::Ptr toNormalCloud(const Cloud& cloud) {
  auto out = std::make_shared<NormalCloud>();
  out->reserve(cloud.size());
  for (const pcl::PointXYZ& p : cloud) {
    pcl::PointNormal q;
    q.x = p.x;
    q.y = p.y;
    q.z = p.z;
    q.normal_x = q.normal_y = q.normal_z = 0;
    q.curvature = 0;
    out->push_back(q);
  }
  out->width = static_cast<std::uint32_t>(out->size());
  out->height = 1;
  out->is_dense = true;
  return out;
}

// Reference normals: the principal axis of least spread of each point's k nearest points
// (itself included). Points whose neighbourhood is degenerate (all on a line) keep a zero
// normal, which gives their pairs no weight in the point-to-plane estimate.
void estimateNormals(const pcl::KdTreeFLANN<pcl::PointXYZ>& tree, int k, NormalCloud& cloud) {
  const Cloud& points = *tree.getInputCloud();
  pcl::Indices index(static_cast<std::size_t>(k));
  std::vector<float> sq(static_cast<std::size_t>(k));
  for (std::size_t i = 0; i < points.size(); ++i) {
    const int n = tree.nearestKSearch(points[i], k, index, sq);
    if (n < 3) continue;
    Eigen::Vector3d mean = Eigen::Vector3d::Zero();
    for (int j = 0; j < n; ++j) {
      const pcl::PointXYZ& q = points[static_cast<std::size_t>(index[static_cast<std::size_t>(j)])];
      mean += Eigen::Vector3d(q.x, q.y, q.z);
    }
    mean /= n;
    Eigen::Matrix3d scatter = Eigen::Matrix3d::Zero();
    for (int j = 0; j < n; ++j) {
      const pcl::PointXYZ& q = points[static_cast<std::size_t>(index[static_cast<std::size_t>(j)])];
      const Eigen::Vector3d d = Eigen::Vector3d(q.x, q.y, q.z) - mean;
      scatter += d * d.transpose();
    }
    const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(scatter);
    if (eig.eigenvalues()(1) <= 1e-12 * eig.eigenvalues()(2)) continue;  // a line
    const Eigen::Vector3d normal = eig.eigenvectors().col(0);
    cloud[i].normal_x = static_cast<float>(normal.x());
    cloud[i].normal_y = static_cast<float>(normal.y());
    cloud[i].normal_z = static_cast<float>(normal.z());
  }
}

// Nearest-neighbour distance from each point (shifted frame) to the tree's cloud.
std::vector<double> nearestDistances(const pcl::KdTreeFLANN<pcl::PointXYZ>& tree,
                                     const std::vector<Eigen::Vector3d>& points,
                                     const Eigen::Vector3d& origin) {
  std::vector<double> d(points.size());
  pcl::Indices index(1);
  std::vector<float> sq(1);
  for (std::size_t i = 0; i < points.size(); ++i) {
    const Eigen::Vector3d q = points[i] - origin;
    const pcl::PointXYZ p(static_cast<float>(q.x()), static_cast<float>(q.y()),
                          static_cast<float>(q.z()));
    if (tree.nearestKSearch(p, 1, index, sq) < 1) {
      d[i] = std::numeric_limits<double>::infinity();
      continue;
    }
    // The distance in double from the stored reference point, not FLANN's float square.
    const pcl::PointXYZ& r = (*tree.getInputCloud())[static_cast<std::size_t>(index[0])];
    d[i] = (q - Eigen::Vector3d(r.x, r.y, r.z)).norm();
  }
  return d;
}

double rms(const std::vector<double>& d) {
  if (d.empty()) return 0;
  double s = 0;
  for (double v : d) s += v * v;
  return std::sqrt(s / static_cast<double>(d.size()));
}

}  // namespace

Status ThinningConfig::validate() const {
  if (Status s = checkPositiveFinite(depth_bin_m, "depth_bin_m"); !s) return s;
  if (max_points_per_bin == 0)
    return Status::invalidArgument("max_points_per_bin", "must be at least 1");
  if (T_M_S) {
    if (Status s = checkRigid(*T_M_S, "T_M_S"); !s) return s;
  } else {
    if (!depth_axis_M.allFinite() || depth_axis_M.norm() < 1e-9)
      return Status::invalidArgument("depth_axis_M", "must be a finite non-zero vector");
    if (!up_axis_M.allFinite() || up_axis_M.norm() < 1e-9)
      return Status::invalidArgument("up_axis_M", "must be a finite non-zero vector");
  }
  return Status::ok();
}

StatusOr<std::vector<std::size_t>> thinByDepthBins(std::span<const Eigen::Vector3f> points_M,
                                                   const ThinningConfig& config) {
  if (Status s = config.validate(); !s) return s;
  struct Key {
    std::int64_t bin;
    double height;
    std::size_t index;
  };
  std::vector<Key> keys;
  keys.reserve(points_M.size());
  const Eigen::Isometry3d T_S_M =
      config.T_M_S ? config.T_M_S->inverse() : Eigen::Isometry3d::Identity();
  const Eigen::Vector3d depth_axis = config.depth_axis_M.normalized();
  const Eigen::Vector3d up_axis = config.up_axis_M.normalized();
  for (std::size_t i = 0; i < points_M.size(); ++i) {
    if (!finite(points_M[i])) continue;
    const Eigen::Vector3d p = points_M[i].cast<double>();
    double depth = 0, height = 0;
    if (config.T_M_S) {
      const Eigen::Vector3d p_S = T_S_M * p;
      depth = p_S.z();
      height = -p_S.y();  // camera y points down
    } else {
      depth = depth_axis.dot(p);
      height = up_axis.dot(p);
    }
    const double bin = std::floor(depth / config.depth_bin_m);
    if (!std::isfinite(bin) || std::abs(bin) > 9e15) continue;
    keys.push_back({static_cast<std::int64_t>(bin), height, i});
  }
  // 002 Sect. V-A: sort on depth (bin), then within each bin on height.
  std::sort(keys.begin(), keys.end(), [](const Key& a, const Key& b) {
    if (a.bin != b.bin) return a.bin < b.bin;
    if (a.height != b.height) return a.height < b.height;
    return a.index < b.index;
  });
  std::vector<std::size_t> kept;
  const std::size_t m = config.max_points_per_bin;
  for (std::size_t begin = 0; begin < keys.size();) {
    std::size_t end = begin;
    while (end < keys.size() && keys[end].bin == keys[begin].bin) ++end;
    const std::size_t n = end - begin;
    if (n <= m) {
      for (std::size_t j = begin; j < end; ++j) kept.push_back(keys[j].index);
    } else {
      for (std::size_t k = 0; k < m; ++k) kept.push_back(keys[begin + k * n / m].index);
    }
    begin = end;
  }
  std::sort(kept.begin(), kept.end());
  return kept;
}

Status RegistrationConfig::validate() const {
  if (Status s = checkRigid(T_R_M_initial, "T_R_M_initial"); !s) return s;
  if (!std::isfinite(clip_distance_m) || clip_distance_m < 0)
    return Status::invalidArgument("clip_distance_m", "must be finite and >= 0");
  if (thin) {
    if (Status s = thinning.validate(); !s)
      return Status::invalidArgument("thinning." + s.field(), s.message());
  }
  if (Status s =
          checkPositiveFinite(max_correspondence_distance_m, "max_correspondence_distance_m");
      !s)
    return s;
  if (max_iterations < 1) return Status::invalidArgument("max_iterations", "must be at least 1");
  if (!std::isfinite(transformation_epsilon) || transformation_epsilon < 0)
    return Status::invalidArgument("transformation_epsilon", "must be finite and >= 0");
  if (!std::isfinite(euclidean_fitness_epsilon) || euclidean_fitness_epsilon < 0)
    return Status::invalidArgument("euclidean_fitness_epsilon", "must be finite and >= 0");
  if (Status s = checkPositiveFinite(inlier_distance_m, "inlier_distance_m"); !s) return s;
  if (metric == IcpMetric::kPointToPlane && normal_neighbours < 3)
    return Status::invalidArgument("normal_neighbours", "must be at least 3");
  if (min_points < 3) return Status::invalidArgument("min_points", "must be at least 3");
  return Status::ok();
}

StatusOr<std::vector<double>> nearestNeighbourDistances(
    std::span<const Eigen::Vector3f> query, std::span<const Eigen::Vector3f> reference) {
  std::vector<Eigen::Vector3d> ref;
  ref.reserve(reference.size());
  for (const Eigen::Vector3f& p : reference)
    if (finite(p)) ref.push_back(p.cast<double>());
  if (ref.empty()) return Status::invalidArgument("reference", "has no finite point");
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& p : ref) origin += p;
  origin /= static_cast<double>(ref.size());
  pcl::KdTreeFLANN<pcl::PointXYZ> tree;
  tree.setInputCloud(toCloud(ref, origin));
  std::vector<Eigen::Vector3d> q;
  std::vector<std::size_t> slot;
  q.reserve(query.size());
  for (std::size_t i = 0; i < query.size(); ++i) {
    if (!finite(query[i])) continue;
    q.push_back(query[i].cast<double>());
    slot.push_back(i);
  }
  std::vector<double> out(query.size(), std::numeric_limits<double>::quiet_NaN());
  const std::vector<double> d = nearestDistances(tree, q, origin);
  for (std::size_t j = 0; j < d.size(); ++j) out[slot[j]] = d[j];
  return out;
}

StatusOr<RegistrationResult> registerPointCloud(std::span<const Eigen::Vector3f> model_M,
                                                std::span<const Eigen::Vector3f> reference_R,
                                                const RegistrationConfig& config) {
  if (Status s = config.validate(); !s) return s;
  std::vector<Eigen::Vector3d> ref;
  ref.reserve(reference_R.size());
  for (const Eigen::Vector3f& p : reference_R)
    if (finite(p)) ref.push_back(p.cast<double>());
  if (ref.size() < 3) return Status::invalidArgument("reference", "needs at least 3 finite points");
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& p : ref) origin += p;
  origin /= static_cast<double>(ref.size());
  const Cloud::Ptr target = toCloud(ref, origin);
  pcl::KdTreeFLANN<pcl::PointXYZ> tree;
  tree.setInputCloud(target);

  RegistrationResult result;
  // 1-2. Initial alignment and outlier clipping (in R).
  std::vector<std::size_t> finite_index;
  std::vector<Eigen::Vector3d> aligned;
  for (std::size_t i = 0; i < model_M.size(); ++i) {
    if (!finite(model_M[i])) continue;
    finite_index.push_back(i);
    aligned.push_back(config.T_R_M_initial * model_M[i].cast<double>());
  }
  result.input_points = finite_index.size();
  std::vector<Eigen::Vector3f> kept_M;  // model-frame points that survive clipping
  kept_M.reserve(aligned.size());
  if (config.clip_distance_m > 0) {
    const std::vector<double> d = nearestDistances(tree, aligned, origin);
    for (std::size_t j = 0; j < aligned.size(); ++j)
      if (d[j] <= config.clip_distance_m) kept_M.push_back(model_M[finite_index[j]]);
  } else {
    for (std::size_t i : finite_index) kept_M.push_back(model_M[i]);
  }
  result.clipped_points = result.input_points - kept_M.size();

  // 3. Depth-binned thinning (in M, where the sensor pose or axes are given).
  std::vector<Eigen::Vector3d> icp_R;  // the ICP points at the initial alignment
  if (config.thin) {
    StatusOr<std::vector<std::size_t>> keep = thinByDepthBins(kept_M, config.thinning);
    if (!keep) return keep.status();
    for (std::size_t i : *keep) icp_R.push_back(config.T_R_M_initial * kept_M[i].cast<double>());
  } else {
    for (const Eigen::Vector3f& p : kept_M)
      icp_R.push_back(config.T_R_M_initial * p.cast<double>());
  }
  result.icp_points = icp_R.size();
  if (icp_R.size() < config.min_points)
    return Status::invalidArgument(
        "model", std::to_string(icp_R.size()) + " points left after clipping and thinning, " +
                     "fewer than min_points = " + std::to_string(config.min_points));
  result.rms_before_m = rms(nearestDistances(tree, icp_R, origin));

  // 4. ICP in the frame shifted to the reference centroid.
  pcl::IterativeClosestPoint<pcl::PointNormal, pcl::PointNormal> icp;
  const NormalCloud::Ptr target_n = toNormalCloud(*target);
  if (config.metric == IcpMetric::kPointToPlane) {
    estimateNormals(tree, config.normal_neighbours, *target_n);
    icp.setTransformationEstimation(
        std::make_shared<pcl::registration::TransformationEstimationPointToPlaneLLS<
            pcl::PointNormal, pcl::PointNormal>>());
  }
  icp.setInputSource(toNormalCloud(*toCloud(icp_R, origin)));
  icp.setInputTarget(target_n);
  icp.setMaxCorrespondenceDistance(config.max_correspondence_distance_m);
  icp.setMaximumIterations(config.max_iterations);
  icp.setTransformationEpsilon(config.transformation_epsilon);
  icp.setEuclideanFitnessEpsilon(config.euclidean_fitness_epsilon);
  // Reaching max_iterations without meeting a criterion is not convergence.
  icp.getConvergeCriteria()->setFailureAfterMaximumIterations(true);
  NormalCloud aligned_cloud;
  icp.align(aligned_cloud);
  result.converged = icp.hasConverged();
  const Eigen::Matrix4d T_shift = icp.getFinalTransformation().cast<double>();
  Eigen::Isometry3d correction_shift = Eigen::Isometry3d::Identity();
  // Re-orthonormalise the float rotation before putting it into an Isometry.
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(T_shift.topLeftCorner<3, 3>(),
                                              Eigen::ComputeFullU | Eigen::ComputeFullV);
  correction_shift.linear() = svd.matrixU() * svd.matrixV().transpose();
  correction_shift.translation() = T_shift.topRightCorner<3, 1>();
  result.correction_R =
      Eigen::Translation3d(origin) * correction_shift * Eigen::Translation3d(-origin);
  result.T_R_M = result.correction_R * config.T_R_M_initial;

  // 5. Residuals at the registered pose.
  std::vector<Eigen::Vector3d> registered(icp_R.size());
  double displacement = 0;
  for (std::size_t i = 0; i < icp_R.size(); ++i) {
    registered[i] = result.correction_R * icp_R[i];
    displacement += (registered[i] - icp_R[i]).norm();
  }
  result.mean_displacement_m = displacement / static_cast<double>(icp_R.size());
  const std::vector<double> after = nearestDistances(tree, registered, origin);
  result.rms_after_m = rms(after);
  std::vector<double> inlier;
  for (double d : after)
    if (d <= config.inlier_distance_m) inlier.push_back(d);
  result.inliers = inlier.size();
  result.inlier_rms_m = rms(inlier);
  return result;
}

}  // namespace adit::tracking
