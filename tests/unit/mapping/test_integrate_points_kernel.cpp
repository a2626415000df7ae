// integratePoints' two band kernels (PointIntegrationOptions::Kernel): the ray walk (each
// ray's band once, across its leaves, rays in input order) and the per-leaf slices must give
// the same volume -- the same observed voxels with the same distances and weights (bit for
// bit: the kernels share the arithmetic), the same view banks, moments and changed blocks --
// on random rays, laser lines, the same lines again up to the weight cap and back, rays along
// the axes and diagonals with exact (tie) distances, leaf borders, every option, bands that
// cross into leaves that do not exist yet, de-integration and long bands.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <map>
#include <random>
#include <tuple>
#include <vector>

#include "adit/mapping/integrators.hpp"

namespace adit::mapping {
namespace {

using Kernel = PointIntegrationOptions::Kernel;

// Relative tolerance of distances and weights between the kernels: none. The kernels apply
// the same float operations to each voxel in the same order (the ray walk's windows are
// built to reproduce the per-leaf kernel's), so they agree bit for bit.
constexpr double kRelTol = 0;

struct Scan {
  Eigen::Isometry3d T_W_S = Eigen::Isometry3d::Identity();
  Eigen::Vector3d origin_S = Eigen::Vector3d::Zero();
  std::vector<Eigen::Vector3f> points_S;
  std::vector<float> sigma_m;  // empty or one per point
};

using VoxelKey = std::tuple<int, int, int>;

std::map<VoxelKey, VoxelState> observed(const TsdfVolume& v) {
  std::map<VoxelKey, VoxelState> out;
  v.forEachObservedVoxel([&](const VoxelIndex& ijk, const VoxelState& s) {
    out[{ijk.x(), ijk.y(), ijk.z()}] = s;
  });
  return out;
}

bool close(double a, double b, double scale) {
  return std::abs(a - b) <= kRelTol * std::max({std::abs(a), std::abs(b), scale});
}

// The two volumes hold the same observed voxels, values, views and moments. Returns the
// number of observed voxels (so callers can check the case is not empty).
std::size_t expectSameVolume(const TsdfVolume& walk, const TsdfVolume& slices,
                             const std::string& what) {
  const auto a = observed(walk), b = observed(slices);
  EXPECT_EQ(a.size(), b.size()) << what << ": observed voxel counts differ";
  EXPECT_EQ(walk.blocks(), slices.blocks()) << what << ": leaf sets differ";
  const double trunc = walk.config().truncation_m;
  std::size_t mismatches = 0;
  for (const auto& [key, s] : a) {
    const auto it = b.find(key);
    const VoxelIndex ijk(std::get<0>(key), std::get<1>(key), std::get<2>(key));
    if (it == b.end()) {
      if (++mismatches <= 5)
        ADD_FAILURE() << what << ": voxel " << ijk.transpose() << " only in the ray walk";
      continue;
    }
    if (!close(s.distance_m, it->second.distance_m, trunc) ||
        !close(s.weight, it->second.weight, 0)) {
      if (++mismatches <= 5)
        ADD_FAILURE() << what << ": voxel " << ijk.transpose() << " walk (" << s.distance_m << ", "
                      << s.weight << ") slices (" << it->second.distance_m << ", "
                      << it->second.weight << ")";
      continue;
    }
    if (walk.viewsAt(ijk) != slices.viewsAt(ijk) && ++mismatches <= 5)
      ADD_FAILURE() << what << ": views of " << ijk.transpose() << " differ";
    const auto pa = walk.planeAt(ijk), pb = slices.planeAt(ijk);
    if (pa.has_value() != pb.has_value() ||
        (pa &&
         (!close(pa->weight, pb->weight, 0) || !(pa->centroid_W - pb->centroid_W).isZero(1e-9)))) {
      if (++mismatches <= 5)
        ADD_FAILURE() << what << ": moments of " << ijk.transpose() << " differ";
    }
  }
  for (const auto& [key, s] : b)
    if (!a.count(key) && ++mismatches <= 5)
      ADD_FAILURE() << what << ": voxel " << std::get<0>(key) << " " << std::get<1>(key) << " "
                    << std::get<2>(key) << " only in the slice kernel";
  EXPECT_EQ(mismatches, 0u) << what;
  return a.size();
}

// Integrates the scans, in order, into both volumes with the two kernels; the changed blocks
// of every call must agree.
void integrateBoth(TsdfVolume& walk, TsdfVolume& slices, const std::vector<Scan>& scans,
                   PointIntegrationOptions options, ViewId first_view = 1) {
  ViewId view = first_view;
  for (const Scan& scan : scans) {
    options.view_id = view++;
    options.sigma_m = scan.sigma_m;
    options.kernel = Kernel::kRayWalk;
    auto a = integratePoints(walk, scan.T_W_S, scan.origin_S, scan.points_S, options);
    options.kernel = Kernel::kSlices;
    auto b = integratePoints(slices, scan.T_W_S, scan.origin_S, scan.points_S, options);
    ASSERT_TRUE(a.isOk()) << a.status().toString();
    ASSERT_TRUE(b.isOk()) << b.status().toString();
    EXPECT_EQ(*a, *b) << "changed blocks differ (view " << options.view_id << ")";
  }
}

VolumeConfig config(double voxel_m, double trunc_voxels, bool moments = true) {
  VolumeConfig c;
  c.voxel_size_m = voxel_m;
  c.truncation_m = trunc_voxels * voxel_m;
  c.track_moments = moments;
  return c;
}

// Rays from an origin to random points at ranges [r0, r1] (m) in a cone, with per-point
// sigmas (as a laser line gives them); T_W_S moves the sensor to origin_W.
Scan randomScan(std::mt19937& rng, const Eigen::Vector3d& origin_W, double r0, double r1,
                std::size_t n, bool sigmas) {
  Scan s;
  std::uniform_real_distribution<double> u(-1, 1), range(r0, r1), sig(5e-5, 3e-4);
  Eigen::Quaterniond q(u(rng), u(rng), u(rng), u(rng));
  s.T_W_S.linear() = q.normalized().toRotationMatrix();
  s.T_W_S.translation() = origin_W;
  s.origin_S = Eigen::Vector3d(u(rng), u(rng), u(rng)) * 0.01;
  for (std::size_t k = 0; k < n; ++k) {
    Eigen::Vector3d d(u(rng) * 0.6, u(rng) * 0.6, 1.0);
    s.points_S.push_back((s.origin_S + d.normalized() * range(rng)).cast<float>());
    if (sigmas) s.sigma_m.push_back(static_cast<float>(sig(rng)));
  }
  return s;
}

// A laser line: the scanner at origin_W looking down -z of W onto a plane tilted by `tilt`
// rad, the laser sheet fanning `n` rays across it (nearly coplanar rays in line order).
Scan laserLine(const Eigen::Vector3d& origin_W, double standoff_m, double tilt, double yaw,
               std::size_t n) {
  Scan s;
  s.T_W_S.translation() = origin_W;
  s.T_W_S.linear() = Eigen::AngleAxisd(yaw, Eigen::Vector3d::UnitZ()).toRotationMatrix() *
                     Eigen::AngleAxisd(M_PI, Eigen::Vector3d::UnitX()).toRotationMatrix();
  // In S: z forward; plane z = standoff + tan(tilt) * x; sheet x in [-0.4, 0.4] standoff.
  s.origin_S = Eigen::Vector3d(-0.06, 0, 0);  // the camera, beside the laser
  for (std::size_t k = 0; k < n; ++k) {
    const double x = (-0.4 + 0.8 * double(k) / double(n - 1)) * standoff_m;
    const double z = standoff_m + std::tan(tilt) * x + 2e-4 * std::sin(40 * x);
    s.points_S.emplace_back(static_cast<float>(x), 0.0f, static_cast<float>(z));
    s.sigma_m.push_back(static_cast<float>(8e-5 + 4e-5 * std::abs(x) / standoff_m));
  }
  return s;
}

TEST(IntegratePointsKernel, RandomRaysSameVolume) {
  for (unsigned seed : {1u, 2u, 3u}) {
    std::mt19937 rng(seed);
    TsdfVolume walk(config(5e-4, 4)), slices(config(5e-4, 4));
    std::vector<Scan> scans;
    const Eigen::Vector3d origin(1.3 + seed, -2.1, 0.7);  // metres from the world origin
    for (int k = 0; k < 6; ++k) scans.push_back(randomScan(rng, origin, 0.15, 0.45, 2000, true));
    integrateBoth(walk, slices, scans, {});
    EXPECT_GT(expectSameVolume(walk, slices, "seed " + std::to_string(seed)), 1000u);
  }
}

TEST(IntegratePointsKernel, RandomRaysNearTheWorldOriginSameVolume) {
  // Origins with more fractional bits than the distances to the leaves: the ray walk's frame
  // check sends many rays through its per-leaf fallback.
  std::mt19937 rng(11);
  TsdfVolume walk(config(5e-4, 4)), slices(config(5e-4, 4));
  std::vector<Scan> scans;
  for (int k = 0; k < 4; ++k)
    scans.push_back(randomScan(rng, Eigen::Vector3d(1e-5, -3e-6, 7e-6), 0.1, 0.6, 2000, true));
  integrateBoth(walk, slices, scans, {});
  EXPECT_GT(expectSameVolume(walk, slices, "near origin"), 1000u);
}

TEST(IntegratePointsKernel, LaserLinesSameVolume) {
  // The bench's kind of input: ~2,000 nearly coplanar rays per line, lines 0.5 mm apart.
  TsdfVolume walk(config(5e-4, 4)), slices(config(5e-4, 4));
  std::vector<Scan> scans;
  for (int k = 0; k < 12; ++k)
    scans.push_back(
        laserLine(Eigen::Vector3d(2.0 + 5e-4 * k, 0.3, 1.2), 0.25, 0.35, 0.2 + 0.01 * k, 1943));
  integrateBoth(walk, slices, scans, {});
  EXPECT_GT(expectSameVolume(walk, slices, "laser lines"), 20000u);
}

TEST(IntegratePointsKernel, RepeatedLinesToTheWeightCapAndBackSameVolume) {
  // The bench's warm case: the same lines again and again into voxels that exist, up to the weight
  // cap, with the sensor a fraction of a voxel from the world origin in y (the leaves' frames o -
  // lo round differently); then every second line de-integrated (voxels emptied and dropped while
  // their leaf's others stay), then two lines into a volume shifted by half a voxel (new voxels
  // among existing ones in the same leaves).
  for (const double voxel_m : {5e-4, 1e-3}) {
    VolumeConfig c = config(voxel_m, 4);
    c.max_weight = 3e4f;
    TsdfVolume walk(c), slices(c);
    std::vector<Scan> lines;
    for (int k = 0; k < 6; ++k)
      lines.push_back(laserLine(Eigen::Vector3d(-0.05 + 0.4 * voxel_m * k, 0.3 * voxel_m, 0.45),
                                0.3, -0.25, 0.1 + 0.02 * k, 1943));
    for (int pass = 0; pass < 4; ++pass) integrateBoth(walk, slices, lines, {}, 1);
    EXPECT_GT(expectSameVolume(walk, slices, "repeated lines " + std::to_string(voxel_m)), 5000u);
    PointIntegrationOptions deint;
    deint.deintegrate = true;
    for (int k = 1; k < 6; k += 2) {
      integrateBoth(walk, slices, {lines[static_cast<std::size_t>(k)]}, deint,
                    static_cast<ViewId>(k + 1));
      integrateBoth(walk, slices, {lines[static_cast<std::size_t>(k)]}, deint,
                    static_cast<ViewId>(k + 1));
    }
    EXPECT_GT(expectSameVolume(walk, slices, "lines removed " + std::to_string(voxel_m)), 5000u);
    std::vector<Scan> shifted = {lines[0], lines[3]};
    for (Scan& s : shifted) s.T_W_S.translation() += Eigen::Vector3d(0.5, 0.5, 0.5) * voxel_m;
    integrateBoth(walk, slices, shifted, {}, 7);
    EXPECT_GT(expectSameVolume(walk, slices, "shifted lines " + std::to_string(voxel_m)), 5000u);
  }
}

TEST(IntegratePointsKernel, AxisAndDiagonalRaysWithExactDistances) {
  // Origins at voxel centres, corners and leaf corners; points at whole and half voxel
  // distances along the axes, face and space diagonals, so that sdf = +-truncation, lateral
  // offsets of exactly half a voxel and band ends on leaf borders occur exactly.
  const double vs = 0.01;
  for (const Eigen::Vector3d& origin_vox :
       {Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(-0.5, -0.5, -0.5),
        Eigen::Vector3d(8.5, 16.5, -7.5), Eigen::Vector3d(-64.5, 40, 3.25)}) {
    TsdfVolume walk(config(vs, 4)), slices(config(vs, 4));
    Scan s;
    s.T_W_S.translation() = origin_vox * vs;
    std::vector<Eigen::Vector3d> dirs;
    for (int x = -1; x <= 1; ++x)
      for (int y = -1; y <= 1; ++y)
        for (int z = -1; z <= 1; ++z)
          if (x || y || z) dirs.emplace_back(x, y, z);
    for (const Eigen::Vector3d& d : dirs)
      for (double r_vox : {8.0, 12.0, 16.0, 20.5, 24.0, 31.5, 40.0}) {
        s.points_S.push_back((d * (r_vox * vs)).cast<float>());               // along d, r * |d|
        s.points_S.push_back((d.normalized() * (r_vox * vs)).cast<float>());  // range r
      }
    integrateBoth(walk, slices, {s, s}, {});
    EXPECT_GT(expectSameVolume(walk, slices, "axes from " + std::to_string(origin_vox.x())), 100u);
  }
}

TEST(IntegratePointsKernel, LeafBordersSameVolume) {
  // Surface points on and next to leaf faces, edges and corners (multiples of 8 voxels).
  const double vs = 5e-4;
  TsdfVolume walk(config(vs, 4)), slices(config(vs, 4));
  std::mt19937 rng(5);
  std::uniform_int_distribution<int> cell(-4, 4);
  std::uniform_real_distribution<double> jitter(-0.02, 0.02);
  Scan s;
  s.T_W_S.translation() = Eigen::Vector3d(0.8, 1.1, 0.9);
  const Eigen::Vector3d o_vox = s.T_W_S.translation() / vs;
  for (int k = 0; k < 3000; ++k) {
    Eigen::Vector3d p_vox = (o_vox / 8).array().round() * 8;
    p_vox += Eigen::Vector3d(8 * cell(rng) + jitter(rng), 8 * cell(rng) + jitter(rng),
                             400 + 8 * cell(rng) + jitter(rng));
    s.points_S.push_back(((p_vox - o_vox) * vs).cast<float>());
  }
  integrateBoth(walk, slices, {s}, {});
  EXPECT_GT(expectSameVolume(walk, slices, "leaf borders"), 1000u);
}

TEST(IntegratePointsKernel, EveryOptionSameVolume) {
  std::mt19937 rng(21);
  std::vector<Scan> scans;
  for (int k = 0; k < 3; ++k)
    scans.push_back(randomScan(rng, Eigen::Vector3d(0.9, 0.4, -1.7), 0.2, 0.4, 1500, k != 1));
  struct Case {
    std::string name;
    PointIntegrationOptions options;
    bool moments = true;
    double trunc_voxels = 4;
  };
  std::vector<Case> cases;
  cases.push_back({"defaults", {}});
  {
    Case c{"no moments", {}, false};
    cases.push_back(c);
  }
  {
    Case c{"stereo noise weights", {}};
    c.options.weights.kind = WeightModel::Kind::kStereoNoise;
    c.options.weights.focal_px = 1800;
    c.options.weights.baseline_m = 0.15;
    cases.push_back(c);
  }
  {
    Case c{"no drop-off", {}};
    c.options.weights.drop_off = false;
    cases.push_back(c);
  }
  {
    Case c{"drop-off from 2.5 voxels", {}};
    c.options.weights.drop_off_start_m = 2.5 * 5e-4;
    cases.push_back(c);
  }
  {
    Case c{"lateral kernel 0.3", {}};
    c.options.lateral_kernel_voxels = 0.3;
    cases.push_back(c);
  }
  {
    Case c{"truncation 2.5 voxels", {}};
    c.trunc_voxels = 2.5;
    cases.push_back(c);
  }
  {
    // Not the slice kernels' path: both run the per-leaf voxel walk.
    Case c{"lateral kernel 0.87", {}};
    c.options.lateral_kernel_voxels = 0.87;
    cases.push_back(c);
  }
  {
    Case c{"space carving", {}};
    c.options.space_carving = true;
    cases.push_back(c);
  }
  for (const Case& c : cases) {
    TsdfVolume walk(config(5e-4, c.trunc_voxels, c.moments));
    TsdfVolume slices(config(5e-4, c.trunc_voxels, c.moments));
    integrateBoth(walk, slices, scans, c.options);
    EXPECT_GT(expectSameVolume(walk, slices, c.name), 1000u) << c.name;
  }
}

TEST(IntegratePointsKernel, DeintegrationSameVolume) {
  // Integrate three scans, de-integrate the second (with each kernel), on top of a volume
  // both kernels built the same way; de-integration never allocates.
  std::mt19937 rng(31);
  std::vector<Scan> scans;
  for (int k = 0; k < 3; ++k)
    scans.push_back(randomScan(rng, Eigen::Vector3d(-1.2, 0.6, 2.2), 0.2, 0.3, 1500, true));
  TsdfVolume walk(config(5e-4, 4)), slices(config(5e-4, 4));
  integrateBoth(walk, slices, scans, {});
  PointIntegrationOptions deint;
  deint.deintegrate = true;
  integrateBoth(walk, slices, {scans[1]}, deint, /*first_view=*/2);
  // A scan that was never integrated, far away: nothing to remove, nothing allocated.
  Scan elsewhere = randomScan(rng, Eigen::Vector3d(5, 5, 5), 0.2, 0.3, 500, true);
  const std::size_t blocks = walk.blockCount();
  integrateBoth(walk, slices, {elsewhere}, deint, 9);
  EXPECT_EQ(walk.blockCount(), blocks);
  EXPECT_GT(expectSameVolume(walk, slices, "de-integration"), 1000u);
}

TEST(IntegratePointsKernel, BandsIntoNewAndExistingLeaves) {
  // Half of the scene exists (integrated by the slice kernel into both volumes), then scans
  // whose bands cross from existing leaves into leaves that do not exist yet.
  std::mt19937 rng(41);
  const Eigen::Vector3d origin(0.3, -0.8, 1.4);
  TsdfVolume walk(config(5e-4, 4)), slices(config(5e-4, 4));
  Scan first = randomScan(rng, origin, 0.2, 0.25, 3000, true);
  PointIntegrationOptions o;
  o.kernel = Kernel::kSlices;
  o.view_id = 1;
  o.sigma_m = first.sigma_m;
  ASSERT_TRUE(integratePoints(walk, first.T_W_S, first.origin_S, first.points_S, o).isOk());
  ASSERT_TRUE(integratePoints(slices, first.T_W_S, first.origin_S, first.points_S, o).isOk());
  const std::size_t blocks_before = walk.blockCount();
  Scan second = first;  // the same rays, 0.1 to 3 mm further: bands shifted over leaf borders
  std::uniform_real_distribution<double> shift(1e-4, 3e-3);
  for (Eigen::Vector3f& p : second.points_S) {
    const Eigen::Vector3d d = (p.cast<double>() - second.origin_S).normalized();
    p += (d * shift(rng)).cast<float>();
  }
  integrateBoth(walk, slices, {second}, {}, 2);
  EXPECT_GT(walk.blockCount(), blocks_before);
  EXPECT_GT(expectSameVolume(walk, slices, "new leaves"), 1000u);
}

TEST(IntegratePointsKernel, ManyViewsAndUnorderedPointsSameVolume) {
  // More views than a leaf palette holds (eviction) and points in random order (the ray walk
  // commits and reloads leaves as it goes).
  std::mt19937 rng(51);
  std::vector<Scan> scans;
  for (int k = 0; k < 20; ++k) {
    Scan s = laserLine(Eigen::Vector3d(-0.7 + 2e-4 * k, 2.0, 0.4), 0.2, 0.2, 0.5 + 0.002 * k, 800);
    std::vector<std::size_t> order(s.points_S.size());
    for (std::size_t i = 0; i < order.size(); ++i) order[i] = i;
    if (k % 2) std::shuffle(order.begin(), order.end(), rng);
    Scan shuffled = s;
    for (std::size_t i = 0; i < order.size(); ++i) {
      shuffled.points_S[i] = s.points_S[order[i]];
      shuffled.sigma_m[i] = s.sigma_m[order[i]];
    }
    scans.push_back(shuffled);
  }
  TsdfVolume walk(config(5e-4, 4)), slices(config(5e-4, 4));
  integrateBoth(walk, slices, scans, {});
  EXPECT_GT(expectSameVolume(walk, slices, "many views"), 1000u);
}

TEST(IntegratePointsKernel, LongBandsSameVolume) {
  // Truncation of 20 voxels: bands span more than the four leaves per axis of the ray walk's
  // one-pass frame; of 40 voxels: more than the eight leaves it bins per ray (both go leaf by
  // leaf).
  for (const double trunc_voxels : {20.0, 40.0}) {
    std::mt19937 rng(61);
    std::vector<Scan> scans;
    for (int k = 0; k < 2; ++k)
      scans.push_back(randomScan(rng, Eigen::Vector3d(1.5, 1.5, 1.5), 0.2, 0.3, 800, true));
    TsdfVolume walk(config(5e-4, trunc_voxels)), slices(config(5e-4, trunc_voxels));
    integrateBoth(walk, slices, scans, {});
    EXPECT_GT(expectSameVolume(walk, slices, "long bands " + std::to_string(trunc_voxels)), 1000u);
  }
}

TEST(IntegratePointsKernel, AutoMatchesBothAndBadPointsAreSkipped) {
  std::mt19937 rng(71);
  Scan s = randomScan(rng, Eigen::Vector3d(0.2, 0.1, 3.0), 0.2, 0.3, 1000, true);
  s.points_S[10] = Eigen::Vector3f(NAN, 0, 0);
  s.points_S[11] = s.origin_S.cast<float>();  // closer than a voxel to the origin
  s.sigma_m[12] = -1;                         // unusable sigma: the point is skipped
  TsdfVolume automatic(config(5e-4, 4)), slices(config(5e-4, 4));
  PointIntegrationOptions o;
  o.view_id = 3;
  o.sigma_m = s.sigma_m;
  ASSERT_TRUE(integratePoints(automatic, s.T_W_S, s.origin_S, s.points_S, o).isOk());
  o.kernel = Kernel::kSlices;
  ASSERT_TRUE(integratePoints(slices, s.T_W_S, s.origin_S, s.points_S, o).isOk());
  EXPECT_GT(expectSameVolume(automatic, slices, "auto"), 100u);
}

}  // namespace
}  // namespace adit::mapping
