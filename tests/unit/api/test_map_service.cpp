// MapService: ingest, mesh queries and deltas, persistence and recovery, concurrent readers.
#include <gtest/gtest.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <thread>

#include "adit/api/map_service.hpp"
#include "api_test_util.hpp"

namespace adit::api {
namespace {

using namespace std::chrono_literals;
using test::TempDir;

constexpr double kVoxel = 0.05;

void createMapAndRun(MapService& svc, const std::string& map, const std::string& run) {
  CreateMapRequest m;
  m.name = map;
  m.config.voxel_size_m = kVoxel;
  m.config.truncation_m = 3 * kVoxel;
  auto info = svc.createMap(m);
  ASSERT_TRUE(info.isOk()) << info.status().toString();
  CreateRunRequest r;
  r.map = map;
  r.name = run;
  auto ri = svc.createRun(r);
  ASSERT_TRUE(ri.isOk()) << ri.status().toString();
}

std::uint64_t ingestOk(MapService& svc, const IngestRequest& req) {
  auto r = svc.ingest(req);
  EXPECT_TRUE(r.isOk()) << r.status().toString();
  return r.isOk() ? r->acked_seq : 0;
}

mapping::TriangleMesh fullMesh(const MapService& svc, const std::string& map, const TempDir& dir,
                               std::uint64_t* version = nullptr) {
  MeshRequest req;
  req.map = map;
  auto r = svc.mesh(req);
  EXPECT_TRUE(r.isOk()) << r.status().toString();
  if (!r.isOk()) return {};
  if (version) *version = r->version;
  return test::decodePly(r->bytes, dir);
}

void expectOnSphere(const mapping::TriangleMesh& mesh) {
  ASSERT_FALSE(mesh.empty());
  double max_err = 0;
  for (const auto& v : mesh.vertices_W)
    max_err = std::max(max_err, std::abs(v.cast<double>().norm() - test::kSphereRadius));
  EXPECT_LT(max_err, 0.5 * kVoxel);
  const double area = test::meshArea(mesh);
  const double expected = 4 * M_PI * test::kSphereRadius * test::kSphereRadius;
  EXPECT_NEAR(area, expected, 0.1 * expected);
}

TEST(ApiMapService, IngestThenMeshMatchesTheSphere) {
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "sphere", "r1");
  std::uint64_t seq = 0;
  for (int k = 0; k < 6; k += 2) seq = ingestOk(*svc, test::sphereBatch("sphere", "r1", k, 2));
  EXPECT_EQ(seq, 3u);
  ASSERT_TRUE(svc->waitFused("sphere", seq, 60s).isOk());
  const auto mesh = fullMesh(*svc, "sphere", dir);
  expectOnSphere(mesh);

  auto info = svc->getMap({"sphere"});
  ASSERT_TRUE(info.isOk());
  EXPECT_EQ(info->acked_seq, 3u);
  EXPECT_EQ(info->fused_seq, 3u);
  EXPECT_EQ(info->acked_measurements, 6u);
  EXPECT_GT(info->voxel_count, 1000u);
  EXPECT_GT(info->wal_bytes, 6u * 4000 * 12);  // about 4900 points per sensor
  auto run = svc->getRun({"sphere", "r1"});
  ASSERT_TRUE(run.isOk());
  EXPECT_EQ(run->acked_batches, 3u);
  EXPECT_EQ(run->fused_measurements, 6u);
  EXPECT_EQ(run->acked_seq, 3u);

  // Other formats carry the same mesh.
  MeshRequest obj;
  obj.map = "sphere";
  obj.format = MeshFormat::kObj;
  auto o = svc->mesh(obj);
  ASSERT_TRUE(o.isOk());
  EXPECT_EQ(o->triangle_count, mesh.triangleCount());
  EXPECT_EQ(o->mime_type, mapping::meshFormatMimeType(MeshFormat::kObj));
  obj.format = MeshFormat::kGlb;
  o = svc->mesh(obj);
  ASSERT_TRUE(o.isOk());
  EXPECT_EQ(o->bytes.substr(0, 4), "glTF");

  // A bbox around the +x cap keeps only that part.
  MeshRequest cap;
  cap.map = "sphere";
  // Blocks are 8 voxels = 0.4 m wide: only those with x in [0.4, 0.8] reach x >= 0.41.
  cap.bbox = BoundingBox{Eigen::Vector3d(0.41, -1, -1), Eigen::Vector3d(1, 1, 1)};
  auto c = svc->mesh(cap);
  ASSERT_TRUE(c.isOk());
  EXPECT_GT(c->triangle_count, 0u);
  EXPECT_LT(c->triangle_count, mesh.triangleCount() / 2);
  for (const auto& v : test::decodePly(c->bytes, dir).vertices_W) EXPECT_GT(v.x(), 0.4f - 1e-4f);

  const ServiceMetrics m = svc->metrics();
  EXPECT_EQ(m.batches_ingested_total, 3u);
  EXPECT_EQ(m.measurements_ingested_total, 6u);
  EXPECT_EQ(m.measurements_fused_total, 6u);
  EXPECT_EQ(m.maps, 1u);
  EXPECT_EQ(m.queue_depth, 0u);
  EXPECT_GT(m.memory_bytes, 0u);
}

TEST(ApiMapService, UnknownMapsRunsAndTakenNames) {
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "m", "r");
  IngestRequest req = test::sphereBatch("nope", "r", 0, 1);
  auto r = svc->ingest(req);
  EXPECT_EQ(r.status().code(), StatusCode::kNotFound);
  EXPECT_EQ(r.status().field(), "map");
  req.map = "m";
  req.run = "other";
  r = svc->ingest(req);
  EXPECT_EQ(r.status().code(), StatusCode::kNotFound);
  EXPECT_EQ(r.status().field(), "run");
  EXPECT_EQ(svc->getRun({"m", "zz"}).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(
      svc->mesh(MeshRequest{"zz", MeshFormat::kPly, std::nullopt, std::nullopt}).status().code(),
      StatusCode::kNotFound);
  EXPECT_EQ(svc->createMap(CreateMapRequest{"m", {}}).status().code(), StatusCode::kAlreadyExists);
  CreateRunRequest run;
  run.map = "m";
  run.name = "r";
  EXPECT_EQ(svc->createRun(run).status().code(), StatusCode::kAlreadyExists);
  run.map = "zz";
  EXPECT_EQ(svc->createRun(run).status().code(), StatusCode::kNotFound);
  run.map = "m";
  run.name = "live";
  run.source = SourceKind::kAravis;
  EXPECT_EQ(svc->createRun(run).status().field(), "source.cameras");
  run.source_config.cameras = {{"10.0.0.2", "10.0.0.3", "", ""}};
  run.source_config.calibration = (dir.path() / "no-such-calibration.yml").string();
  EXPECT_EQ(svc->createRun(run).status().field(), "source.calibration");
  // A view id may be used once per map.
  IngestRequest a = test::sphereBatch("m", "r", 0, 1);
  a.measurements[0].view_id = 42;
  EXPECT_TRUE(svc->ingest(a).isOk());
  auto dup = svc->ingest(a);
  EXPECT_EQ(dup.status().code(), StatusCode::kAlreadyExists);
  EXPECT_EQ(dup.status().field(), "measurements[0].view_id");
  EXPECT_EQ(svc->metrics().batches_rejected_total, 3u);
  EXPECT_EQ(svc->waitFused("m", 99, 1ms).code(), StatusCode::kOutOfRange);
}

// A tracked frame as a server-side source ingests it: two rigs' measurements sharing the
// keyframe's view id, the keyframe with its payload, and the tracked body pose. The trajectory
// holds the body pose with its tracking figures, drift adds them up, and both come back the
// same after a restart, from the WAL and from a snapshot.
TEST(ApiMapService, TrackedPosesAndSharedKeyframesSurviveRestarts) {
  TempDir dir;
  const ServiceConfig cfg = test::testConfig(dir);
  const auto frame = [](int k) {
    IngestRequest req = test::sphereBatch("t", "vo", 2 * k, 2);
    const ViewId view = static_cast<ViewId>(100 + k);
    for (auto& m : req.measurements) m.view_id = view;
    TrackedPose p;
    p.stamp_ns = 1'000'000'000LL * (k + 1);
    p.T_W_B.block<3, 1>(0, 3) = Eigen::Vector3d(0.5 * k, 0, 0);
    p.covariance = Matrix6d::Identity() * 1e-4 * (k + 1);
    p.view_id = view;
    p.reference = k == 0 ? 0 : 100;
    p.reference_switched = k == 2;
    p.inlier_ratio = 0.5 + 0.1 * k;
    p.position_error_m = 0.01 * k;
    req.pose = p;
    mapping::Keyframe kf;
    kf.id = view;
    kf.T_W_S.translation() = Eigen::Vector3d(0.5 * k, 0, 0);
    kf.stamp_ns = p.stamp_ns;
    kf.payload = std::make_shared<const std::vector<std::uint8_t>>(
        std::vector<std::uint8_t>{1, 2, static_cast<std::uint8_t>(k)});
    req.keyframe = kf;
    return req;
  };
  DriftResponse before;
  TrajectoryResponse traj_before;
  {
    auto svc = test::openService(cfg);
    createMapAndRun(*svc, "t", "vo");
    std::uint64_t seq = 0;
    for (int k = 0; k < 2; ++k) seq = ingestOk(*svc, frame(k));
    ASSERT_TRUE(svc->waitFused("t", seq, 60s).isOk());
    ASSERT_TRUE(svc->takeSnapshot({"t"}).isOk());  // frames 0-1 in the snapshot, 2 in the WAL
    seq = ingestOk(*svc, frame(2));
    ASSERT_TRUE(svc->waitFused("t", seq, 60s).isOk());
    // A view id shared without the keyframe that owns it is a duplicate.
    IngestRequest dup = frame(3);
    dup.keyframe.reset();
    EXPECT_EQ(svc->ingest(dup).status().field(), "measurements[1].view_id");
    // The keyframe's id is taken once per map.
    EXPECT_EQ(svc->ingest(frame(1)).status().code(), StatusCode::kAlreadyExists);
    auto t = svc->trajectory({"t", "vo"});
    ASSERT_TRUE(t.isOk());
    traj_before = *t;
    auto d = svc->drift({"t", "vo"});
    ASSERT_TRUE(d.isOk());
    before = *d;
  }
  ASSERT_EQ(traj_before.poses.size(), 3u);  // one per batch, not per measurement
  for (int k = 0; k < 3; ++k) {
    const TrajectoryPose& p = traj_before.poses[static_cast<std::size_t>(k)];
    EXPECT_EQ(p.view_id, static_cast<ViewId>(100 + k));
    EXPECT_DOUBLE_EQ(p.T_W_S(0, 3), 0.5 * k);
    ASSERT_TRUE(p.tracking.has_value());
    EXPECT_DOUBLE_EQ(p.tracking->inlier_ratio, 0.5 + 0.1 * k);
  }
  EXPECT_DOUBLE_EQ(before.distance_travelled_m, 1.0);
  EXPECT_EQ(before.reference_switches, 1u);
  EXPECT_NEAR(*before.mean_inlier_ratio, 0.6, 1e-12);
  EXPECT_NEAR(*before.last_inlier_ratio, 0.7, 1e-12);
  EXPECT_NEAR(*before.measured_error_m, 0.02, 1e-12);
  EXPECT_NEAR(*before.measured_error_percent, 2.0, 1e-9);
  EXPECT_NEAR(*before.sigma_position_m, std::sqrt(3 * 3e-4), 1e-12);
  ASSERT_EQ(before.points.size(), 3u);
  EXPECT_DOUBLE_EQ(before.points[2].distance_m, 1.0);

  auto svc = test::openService(cfg);
  auto t = svc->trajectory({"t", "vo"});
  ASSERT_TRUE(t.isOk());
  ASSERT_EQ(t->poses.size(), 3u);
  for (std::size_t k = 0; k < 3; ++k) {
    EXPECT_EQ(t->poses[k].T_W_S, traj_before.poses[k].T_W_S);
    ASSERT_TRUE(t->poses[k].tracking.has_value()) << k;
    EXPECT_EQ(t->poses[k].tracking->reference_switched,
              traj_before.poses[k].tracking->reference_switched);
    EXPECT_EQ(t->poses[k].tracking->position_error_m,
              traj_before.poses[k].tracking->position_error_m);
  }
  auto d = svc->drift({"t", "vo"});
  ASSERT_TRUE(d.isOk());
  EXPECT_EQ(d->reference_switches, before.reference_switches);
  EXPECT_EQ(d->mean_inlier_ratio, before.mean_inlier_ratio);
  EXPECT_EQ(d->measured_error_m, before.measured_error_m);
  // The keyframes (with the run) are back, from the snapshot and from the WAL.
  ViewsAtRequest v;
  v.map = "t";
  v.p_W = Eigen::Vector3d(test::kSphereRadius, 0, 0);
  auto views = svc->viewsAt(v);
  ASSERT_TRUE(views.isOk());
  ASSERT_FALSE(views->views.empty());
  for (const auto& w : views->views) EXPECT_EQ(w.run, "vo");
}

TEST(ApiMapService, SinceVersionDeltas) {
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "d", "r");
  ASSERT_TRUE(svc->waitFused("d", ingestOk(*svc, test::sphereBatch("d", "r", 0, 6)), 60s).isOk());

  MeshRequest req;
  req.map = "d";
  req.since = 0;
  auto first = svc->mesh(req);
  ASSERT_TRUE(first.isOk());
  EXPECT_TRUE(first->delta);
  EXPECT_FALSE(first->reset);
  EXPECT_TRUE(first->bytes.empty());
  ASSERT_FALSE(first->changed.empty());
  // The client's copy: block -> bytes.
  std::map<BlockIndex, std::string> client;
  for (const auto& b : first->changed) {
    EXPECT_LE(b.version, first->version);
    client[b.block] = b.bytes;
  }

  // Nothing changed: an empty delta at the same version.
  req.since = first->version;
  auto same = svc->mesh(req);
  ASSERT_TRUE(same.isOk());
  EXPECT_EQ(same->version, first->version);
  EXPECT_TRUE(same->changed.empty());
  EXPECT_TRUE(same->removed.empty());

  // The +x sensor again: only the blocks on the +x side change.
  ASSERT_TRUE(svc->waitFused("d", ingestOk(*svc, test::sphereBatch("d", "r", 0, 1)), 60s).isOk());
  auto delta = svc->mesh(req);
  ASSERT_TRUE(delta.isOk());
  EXPECT_GT(delta->version, first->version);
  ASSERT_FALSE(delta->changed.empty());
  for (const auto& b : delta->changed) {
    EXPECT_GT(b.version, first->version);
    EXPECT_LE(b.version, delta->version);
    client[b.block] = b.bytes;
  }
  for (const auto& b : delta->removed) client.erase(b);
  // Fewer blocks than the whole mesh came over.
  req.since = 0;
  auto all = svc->mesh(req);
  ASSERT_TRUE(all.isOk());
  EXPECT_LT(delta->changed.size(), all->changed.size());
  // The client's blocks are now exactly the current mesh.
  std::map<BlockIndex, std::string> now;
  for (const auto& b : all->changed) now[b.block] = b.bytes;
  EXPECT_EQ(client, now);

  // A version from another instance of the map: reset and everything.
  req.since = 17;
  auto reset = svc->mesh(req);
  ASSERT_TRUE(reset.isOk());
  EXPECT_TRUE(reset->reset);
  EXPECT_EQ(reset->changed.size(), all->changed.size());
}

// A qmesh block (docs/api.md, "Quantised mesh blocks") decoded by the documented layout, written
// here independently of the encoder.
struct QmeshBlock {
  mapping::TriangleMesh mesh;
  float scale_m = 0;
  Eigen::Vector3f origin_W = Eigen::Vector3f::Zero();
};

template <class T>
T readLittle(const std::string& bytes, std::size_t offset) {
  T v{};
  if (offset + sizeof(T) > bytes.size()) throw std::out_of_range("qmesh block truncated");
  std::memcpy(&v, bytes.data() + offset, sizeof(T));
  return v;
}

QmeshBlock decodeQmesh(const std::string& bytes) {
  QmeshBlock out;
  if (bytes.substr(0, 4) != "AQM1") throw std::invalid_argument("no AQM1 magic");
  const auto n = readLittle<std::uint32_t>(bytes, 4), t = readLittle<std::uint32_t>(bytes, 8);
  const auto flags = readLittle<std::uint32_t>(bytes, 12);
  for (int a = 0; a < 3; ++a)
    out.origin_W[a] = readLittle<float>(bytes, 16 + 4 * static_cast<std::size_t>(a));
  out.scale_m = readLittle<float>(bytes, 28);
  std::size_t at = 32;
  for (std::uint32_t i = 0; i < n; ++i, at += 6) {
    Eigen::Vector3f p;
    for (int a = 0; a < 3; ++a)
      p[a] = out.origin_W[a] + out.scale_m * static_cast<float>(readLittle<std::int16_t>(
                                                 bytes, at + 2 * static_cast<std::size_t>(a)));
    out.mesh.vertices_W.push_back(p);
  }
  if (flags & 1u) {
    for (std::uint32_t i = 0; i < n; ++i, at += 3) {
      Eigen::Vector3f v;
      for (int a = 0; a < 3; ++a)
        v[a] = readLittle<std::int8_t>(bytes, at + static_cast<std::size_t>(a));
      out.mesh.normals_W.push_back(v.normalized());
    }
    at = (at + 3) / 4 * 4;
  }
  for (std::uint32_t i = 0; i < t; ++i) {
    std::array<std::uint32_t, 3> tri{};
    for (auto& k : tri) {
      if (flags & 2u) {
        k = readLittle<std::uint32_t>(bytes, at);
        at += 4;
      } else {
        k = readLittle<std::uint16_t>(bytes, at);
        at += 2;
      }
    }
    out.mesh.triangles.push_back(tri);
  }
  if (at != bytes.size()) throw std::invalid_argument("qmesh block has trailing bytes");
  return out;
}

// MeshRequest::quantised: the same delta blocks as the PLY ones, positions within half a
// quantisation step, normals within the int8 rounding, the same triangles; far fewer bytes than
// GLB; deltas only.
TEST(ApiMapService, QuantisedDeltaBlocksMatchThePlyBlocks) {
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "q", "r");
  ASSERT_TRUE(svc->waitFused("q", ingestOk(*svc, test::sphereBatch("q", "r", 0, 6)), 60s).isOk());

  MeshRequest req;
  req.map = "q";
  req.since = 0;
  auto ply = svc->mesh(req);
  req.format = mapping::MeshFormat::kGlb;
  auto glb = svc->mesh(req);
  req.quantised = true;
  auto q = svc->mesh(req);
  ASSERT_TRUE(ply.isOk() && glb.isOk() && q.isOk()) << q.status().toString();
  EXPECT_TRUE(q->quantised);
  EXPECT_EQ(q->mime_type, "application/vnd.adit.qmesh");
  EXPECT_EQ(q->version, ply->version);
  ASSERT_EQ(q->changed.size(), ply->changed.size());
  ASSERT_FALSE(q->changed.empty());
  std::size_t q_bytes = 0, glb_bytes = 0;
  for (std::size_t i = 0; i < q->changed.size(); ++i) {
    const auto& qb = q->changed[i];
    const auto& pb = ply->changed[i];
    ASSERT_EQ(qb.block, pb.block);
    EXPECT_EQ(qb.version, pb.version);
    EXPECT_EQ(qb.vertex_count, pb.vertex_count);
    EXPECT_EQ(qb.triangle_count, pb.triangle_count);
    q_bytes += qb.bytes.size();
    glb_bytes += glb->changed[i].bytes.size();
    const QmeshBlock d = decodeQmesh(qb.bytes);
    const mapping::TriangleMesh ref = test::decodePly(pb.bytes, dir);
    // The origin is the block's (voxel indices x voxel size); 1024 steps per voxel.
    EXPECT_NEAR(d.origin_W.x(), qb.block.x * kVoxel, 1e-6);
    EXPECT_NEAR(d.origin_W.z(), qb.block.z * kVoxel, 1e-6);
    EXPECT_NEAR(d.scale_m, kVoxel / 1024, 1e-9);
    ASSERT_EQ(d.mesh.vertices_W.size(), ref.vertices_W.size());
    ASSERT_EQ(d.mesh.triangles, ref.triangles);
    ASSERT_EQ(d.mesh.normals_W.size(), ref.normals_W.size());
    for (std::size_t k = 0; k < ref.vertices_W.size(); ++k) {
      EXPECT_LE((d.mesh.vertices_W[k] - ref.vertices_W[k]).cwiseAbs().maxCoeff(),
                0.5f * d.scale_m + 1e-6f)
          << "block " << qb.block.x << "," << qb.block.y << "," << qb.block.z << " vertex " << k;
      if (!ref.normals_W.empty()) {
        EXPECT_GT(d.mesh.normals_W[k].dot(ref.normals_W[k].normalized()), 0.999f);
      }
    }
  }
  EXPECT_LT(q_bytes * 2, glb_bytes) << q_bytes << " qmesh bytes vs " << glb_bytes << " GLB";

  // Deltas only.
  MeshRequest full;
  full.map = "q";
  full.quantised = true;
  auto bad = svc->mesh(full);
  ASSERT_FALSE(bad.isOk());
  EXPECT_EQ(bad.status().field(), "format");
}

// ServiceConfig::mesh_delta_tolerance_voxels: a re-meshed block whose vertices moved less than
// the tolerance from the copy last sent in a delta is not sent again; the full mesh is exact.
TEST(ApiMapService, DeltasLeaveOutBlocksThatMovedLessThanTheTolerance) {
  // The sphere scanned by all six sensors, scaled about its centre (the origin) by `scale`.
  const auto scaledSphere = [](double scale) {
    IngestRequest req = test::sphereBatch("tol", "r", 0, 6);
    for (auto& m : req.measurements) {
      const Eigen::Vector3f o = m.T_W_S.block<3, 1>(0, 3).cast<float>();
      for (auto& p : m.points.points_S) p = (p + o) * static_cast<float>(scale) - o;
    }
    return req;
  };
  for (const double tolerance : {0.1, 0.0}) {
    SCOPED_TRACE("tolerance " + std::to_string(tolerance));
    TempDir dir;
    ServiceConfig cfg = test::testConfig(dir);
    cfg.mesh_delta_tolerance_voxels = tolerance;
    auto svc = test::openService(cfg);
    ASSERT_TRUE(svc);
    createMapAndRun(*svc, "tol", "r");
    ASSERT_TRUE(svc->waitFused("tol", ingestOk(*svc, scaledSphere(1.0)), 60s).isOk());
    MeshRequest req{"tol", MeshFormat::kPly, std::nullopt, 0};
    auto first = svc->mesh(req);
    ASSERT_TRUE(first.isOk());
    ASSERT_FALSE(first->changed.empty());
    MeshRequest full_req{"tol", MeshFormat::kPly, std::nullopt, std::nullopt};
    auto full_before = svc->mesh(full_req);
    ASSERT_TRUE(full_before.isOk());

    // The surface moves outwards by 0.2 mm (0.004 voxel; radius 0.5 m * 4e-4): every block is
    // re-meshed with its vertices slightly moved.
    ASSERT_TRUE(svc->waitFused("tol", ingestOk(*svc, scaledSphere(1.0004)), 60s).isOk());
    req.since = first->version;
    auto small = svc->mesh(req);
    ASSERT_TRUE(small.isOk());
    EXPECT_GT(small->version, first->version);
    auto full_small = svc->mesh(full_req);
    ASSERT_TRUE(full_small.isOk());
    EXPECT_NE(full_small->bytes, full_before->bytes) << "the full mesh is exact";
    if (tolerance > 0) {
      EXPECT_LT(small->changed.size(), first->changed.size() / 10)
          << "blocks within the tolerance were sent again";
    } else {
      EXPECT_GT(small->changed.size(), first->changed.size() / 2);
    }

    // Half a voxel further out (weight-averaged: the surface moves by about a quarter voxel per
    // batch): the blocks come over again.
    std::uint64_t seq = 0;
    for (int k = 0; k < 4; ++k) seq = ingestOk(*svc, scaledSphere(1.05));
    ASSERT_TRUE(svc->waitFused("tol", seq, 60s).isOk());
    req.since = small->version;
    auto big = svc->mesh(req);
    ASSERT_TRUE(big.isOk());
    EXPECT_GT(big->changed.size(), first->changed.size() / 2);
    // Every delta client agrees: since=0 now gives the same copies as the deltas applied.
    std::map<BlockIndex, std::string> client;
    for (const auto* d : {&*first, &*small, &*big}) {
      for (const auto& b : d->changed) client[b.block] = b.bytes;
      for (const auto& b : d->removed) client.erase(b);
    }
    req.since = 0;
    auto all = svc->mesh(req);
    ASSERT_TRUE(all.isOk());
    std::map<BlockIndex, std::string> now;
    for (const auto& b : all->changed) now[b.block] = b.bytes;
    EXPECT_EQ(client, now);
  }
}

TEST(ApiMapService, DeltasReportRemovedBlocks) {
  // Carving a surface away removes its blocks from the mesh; a client holding them learns it.
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  CreateMapRequest m;
  m.name = "carve";
  m.config.voxel_size_m = kVoxel;
  m.config.truncation_m = 3 * kVoxel;
  m.config.space_carving = true;
  m.config.max_weight = 5;
  ASSERT_TRUE(svc->createMap(m).isOk());
  ASSERT_TRUE(svc->createRun({"carve", "r", SourceKind::kPushed, "", std::nullopt, {}}).isOk());
  // A wall at x = 1 seen from the origin...
  // (The same rays for both walls, so the far wall's rays cross every voxel of the near one.)
  auto wall = [](double x) {
    Measurement w;
    const auto step = static_cast<float>(0.02 * x);
    for (int i = -10; i <= 10; ++i)
      for (int j = -10; j <= 10; ++j)
        w.points.points_S.emplace_back(static_cast<float>(x), step * static_cast<float>(i),
                                       step * static_cast<float>(j));
    return w;
  };
  IngestRequest near_wall{"carve", "r", {wall(1.0)}, {}, {}};
  ASSERT_TRUE(svc->waitFused("carve", ingestOk(*svc, near_wall), 60s).isOk());
  MeshRequest req{"carve", MeshFormat::kPly, std::nullopt, 0};
  auto before = svc->mesh(req);
  ASSERT_TRUE(before.isOk());
  ASSERT_FALSE(before->changed.empty());
  // ...then, many times, a wall at x = 2: the rays carve the first wall away.
  std::uint64_t seq = 0;
  for (int k = 0; k < 12; ++k)
    seq = ingestOk(*svc, IngestRequest{"carve", "r", {wall(2.0)}, {}, {}});
  ASSERT_TRUE(svc->waitFused("carve", seq, 60s).isOk());
  req.since = before->version;
  auto after = svc->mesh(req);
  ASSERT_TRUE(after.isOk());
  std::set<BlockIndex> old_blocks;
  for (const auto& b : before->changed) old_blocks.insert(b.block);
  std::set<BlockIndex> removed(after->removed.begin(), after->removed.end());
  ASSERT_FALSE(removed.empty());
  for (const auto& b : removed) EXPECT_TRUE(old_blocks.count(b));
  for (const auto& b : after->changed) EXPECT_FALSE(removed.count(b.block));
}

TEST(ApiMapService, RestartRecoversMapsRunsSeqAndMesh) {
  TempDir dir;
  const ServiceConfig cfg = test::testConfig(dir);
  std::vector<std::array<float, 9>> mesh_before;
  std::vector<TrajectoryPose> traj_before;
  {
    auto svc = test::openService(cfg);
    ASSERT_TRUE(svc);
    createMapAndRun(*svc, "a", "out");
    createMapAndRun(*svc, "b", "only");
    CreateRunRequest rig_run;
    rig_run.map = "a";
    rig_run.name = "back";
    rig_run.rig = tracking::StereoRig{};
    rig_run.rig->name = "rig0";
    rig_run.rig->left = {"left", 640, 480, 500, 501, 320, 240, {0.1, 0, 0, 0, 0}};
    rig_run.rig->right = {"right", 640, 480, 500, 501, 320, 240, {}};
    rig_run.rig->T_L_R.translation() = Eigen::Vector3d(0.12, 0, 0);
    ASSERT_TRUE(svc->createRun(rig_run).isOk());
    ingestOk(*svc, test::sphereBatch("a", "out", 0, 2, 100));
    ingestOk(*svc, test::sphereBatch("a", "back", 2, 2));
    IngestRequest with_cov = test::sphereBatch("a", "out", 4, 2);
    with_cov.measurements[1].covariance = Matrix6d::Identity() * 1e-4;
    const std::uint64_t seq = ingestOk(*svc, with_cov);
    ingestOk(*svc, test::sphereBatch("b", "only", 0, 1));
    ASSERT_TRUE(svc->waitFused("a", seq, 60s).isOk());
    mesh_before = test::canonicalTriangles(fullMesh(*svc, "a", dir));
    traj_before = svc->trajectory({"a", "out"})->poses;
    // Destroyed without a snapshot: everything comes back from the WAL.
  }
  auto svc = test::openService(cfg);
  ASSERT_TRUE(svc);
  const auto& report = svc->recoveryReport();
  ASSERT_EQ(report.maps.size(), 2u);
  EXPECT_EQ(report.maps[0].map, "a");
  EXPECT_EQ(report.maps[0].replayed_batches, 3u);
  EXPECT_FALSE(report.maps[0].snapshot_seq.has_value());
  EXPECT_EQ(report.maps[0].truncated_bytes, 0u);

  const auto maps = svc->listMaps();
  ASSERT_EQ(maps.size(), 2u);
  EXPECT_EQ(maps[0].name, "a");
  EXPECT_EQ(maps[0].runs, (std::vector<std::string>{"back", "out"}));
  EXPECT_EQ(maps[0].acked_seq, 3u);
  EXPECT_EQ(maps[0].fused_seq, 3u);
  EXPECT_EQ(maps[0].config.voxel_size_m, kVoxel);
  EXPECT_EQ(maps[1].acked_seq, 1u);
  auto back = svc->getRun({"a", "back"});
  ASSERT_TRUE(back.isOk());
  ASSERT_TRUE(back->rig.has_value());
  EXPECT_EQ(back->rig->left.fy_px, 501);
  EXPECT_EQ(back->rig->left.distortion.k1, 0.1);
  EXPECT_EQ(back->acked_seq, 2u);
  auto out = svc->getRun({"a", "out"});
  EXPECT_EQ(out->acked_batches, 2u);
  EXPECT_EQ(out->acked_measurements, 4u);
  EXPECT_EQ(out->acked_seq, 3u);

  EXPECT_EQ(test::canonicalTriangles(fullMesh(*svc, "a", dir)), mesh_before);
  const auto traj = svc->trajectory({"a", "out"})->poses;
  ASSERT_EQ(traj.size(), traj_before.size());
  for (std::size_t i = 0; i < traj.size(); ++i) {
    EXPECT_EQ(traj[i].seq, traj_before[i].seq);
    EXPECT_EQ(traj[i].T_W_S, traj_before[i].T_W_S);
    EXPECT_EQ(traj[i].covariance.has_value(), traj_before[i].covariance.has_value());
  }
  // Views survive too; new ingest continues the sequence and rejects old view ids.
  IngestRequest again = test::sphereBatch("a", "out", 0, 1);
  again.measurements[0].view_id = 100;
  EXPECT_EQ(svc->ingest(again).status().code(), StatusCode::kAlreadyExists);
  again.measurements[0].view_id = 0;
  EXPECT_EQ(ingestOk(*svc, again), 4u);
}

// Appends `bytes` to, or cuts `cut` bytes off, the newest WAL segment of `map`.
std::filesystem::path newestSegment(const TempDir& dir, const std::string& map) {
  std::filesystem::path newest;
  for (const auto& e : std::filesystem::directory_iterator(dir.path() / "maps" / map / "wal"))
    if (e.path().extension() == ".wal" && std::filesystem::file_size(e.path()) > 0 &&
        (newest.empty() || e.path() > newest))
      newest = e.path();
  return newest;
}

TEST(ApiMapService, TornWalTailRecoversAllCompleteRecords) {
  TempDir dir;
  const ServiceConfig cfg = test::testConfig(dir);
  std::vector<std::array<float, 9>> mesh_after_four;
  {
    auto svc = test::openService(cfg);
    ASSERT_TRUE(svc);
    createMapAndRun(*svc, "t", "r");
    for (int k = 0; k < 4; ++k) ingestOk(*svc, test::sphereBatch("t", "r", k, 1));
    ASSERT_TRUE(svc->waitFused("t", 4, 60s).isOk());
    mesh_after_four = test::canonicalTriangles(fullMesh(*svc, "t", dir));
    ingestOk(*svc, test::sphereBatch("t", "r", 4, 1));
  }
  // Crash in the middle of writing record 5: cut it, and leave garbage behind.
  const auto seg = newestSegment(dir, "t");
  ASSERT_FALSE(seg.empty());
  std::filesystem::resize_file(seg, std::filesystem::file_size(seg) - 1000);
  {
    std::ofstream out(seg, std::ios::binary | std::ios::app);
    out << std::string(300, '\x5a');
  }
  {
    auto svc = test::openService(cfg);
    ASSERT_TRUE(svc);
    const auto& rep = svc->recoveryReport().maps.at(0);
    EXPECT_EQ(rep.replayed_batches, 4u);
    EXPECT_GT(rep.truncated_bytes, 0u);
    EXPECT_FALSE(rep.warnings.empty());
    EXPECT_EQ(svc->getMap({"t"})->acked_seq, 4u);
    EXPECT_EQ(test::canonicalTriangles(fullMesh(*svc, "t", dir)), mesh_after_four);
    // The torn record was never acked from the log's point of view: seq 5 is reused.
    EXPECT_EQ(ingestOk(*svc, test::sphereBatch("t", "r", 5, 1)), 5u);
  }
  // Garbage only (a crash right after the header), on top of an intact log.
  {
    std::ofstream out(newestSegment(dir, "t"), std::ios::binary | std::ios::app);
    out << "AWAL";
  }
  auto svc = test::openService(cfg);
  ASSERT_TRUE(svc);
  EXPECT_EQ(svc->getMap({"t"})->acked_seq, 5u);
  EXPECT_EQ(svc->getRun({"t", "r"})->acked_measurements, 5u);
  EXPECT_EQ(svc->recoveryReport().maps.at(0).truncated_bytes, 4u);
}

TEST(ApiMapService, SnapshotPlusLaterWalRecordsRecover) {
  TempDir dir;
  ServiceConfig cfg = test::testConfig(dir);
  cfg.keep_snapshots = 1;
  std::vector<std::array<float, 9>> mesh_before;
  std::uint64_t snap_seq = 0;
  {
    auto svc = test::openService(cfg);
    ASSERT_TRUE(svc);
    createMapAndRun(*svc, "s", "r");
    EXPECT_EQ(svc->lastSnapshot({"s"}).status().code(), StatusCode::kNotFound);
    ingestOk(*svc, test::sphereBatch("s", "r", 0, 2, 10));
    ingestOk(*svc, test::sphereBatch("s", "r", 2, 1, 10));
    auto snap = svc->takeSnapshot({"s"});
    ASSERT_TRUE(snap.isOk()) << snap.status().toString();
    EXPECT_EQ(snap->seq, 2u);  // taken after the queued batches
    EXPECT_GT(snap->bytes, 0u);
    EXPECT_TRUE(std::filesystem::exists(std::filesystem::path(snap->directory) / "map.vdb"));
    snap_seq = snap->seq;
    ingestOk(*svc, test::sphereBatch("s", "r", 3, 2, 10));
    ASSERT_TRUE(
        svc->waitFused("s", ingestOk(*svc, test::sphereBatch("s", "r", 5, 1, 10)), 60s).isOk());
    mesh_before = test::canonicalTriangles(fullMesh(*svc, "s", dir));
    EXPECT_EQ(svc->lastSnapshot({"s"})->seq, snap_seq);
    EXPECT_EQ(svc->getMap({"s"})->snapshot_count, 1u);
  }
  {
    auto svc = test::openService(cfg);
    ASSERT_TRUE(svc);
    const auto& rep = svc->recoveryReport().maps.at(0);
    ASSERT_TRUE(rep.snapshot_seq.has_value());
    EXPECT_EQ(*rep.snapshot_seq, snap_seq);
    EXPECT_EQ(rep.replayed_batches, 2u);
    EXPECT_EQ(svc->getMap({"s"})->acked_seq, 4u);
    auto run = svc->getRun({"s", "r"});
    EXPECT_EQ(run->acked_measurements, 6u);
    EXPECT_EQ(run->acked_batches, 4u);
    EXPECT_EQ(svc->trajectory({"s", "r"})->poses.size(), 6u);
    EXPECT_EQ(test::canonicalTriangles(fullMesh(*svc, "s", dir)), mesh_before);
    // Keyframes from the snapshot and from the replayed WAL answer view queries.
    auto views = svc->viewsAt({"s", Eigen::Vector3d(0.5, 0, 0)});
    ASSERT_TRUE(views.isOk());
    std::set<ViewId> ids;
    for (const auto& v : views->views) ids.insert(v.view_id);
    EXPECT_TRUE(ids.count(10)) << "view of sensor +x (from the snapshot)";
    // A second snapshot lets the WAL before it go.
    auto snap2 = svc->takeSnapshot({"s"});
    ASSERT_TRUE(snap2.isOk());
    EXPECT_EQ(snap2->seq, 4u);
    std::uint64_t wal_records_before_2 = 0;
    for (const auto& e :
         std::filesystem::directory_iterator(dir.path() / "maps" / "s" / "snapshots")) {
      EXPECT_EQ(e.path().filename().string(), "00000000000000000004");
      ++wal_records_before_2;
    }
    EXPECT_EQ(wal_records_before_2, 1u);  // keep_snapshots = 1
    ingestOk(*svc, test::sphereBatch("s", "r", 0, 1));
  }
  auto svc = test::openService(cfg);
  ASSERT_TRUE(svc);
  const auto& rep = svc->recoveryReport().maps.at(0);
  EXPECT_EQ(rep.snapshot_seq.value_or(0), 4u);
  EXPECT_EQ(rep.replayed_batches, 1u);
  EXPECT_EQ(rep.skipped_records, 0u) << "segments before the snapshot were deleted";
  EXPECT_EQ(svc->getMap({"s"})->acked_seq, 5u);
}

TEST(ApiMapService, AutomaticSnapshotsEveryNBatches) {
  TempDir dir;
  ServiceConfig cfg = test::testConfig(dir);
  cfg.snapshot_every_batches = 2;
  auto svc = test::openService(cfg);
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "auto", "r");
  std::uint64_t seq = 0;
  for (int k = 0; k < 5; ++k) seq = ingestOk(*svc, test::sphereBatch("auto", "r", k, 1));
  ASSERT_TRUE(svc->waitFused("auto", seq, 60s).isOk());
  // The snapshot after batch 4 is taken by the executor right after fusing it.
  for (int i = 0; i < 200 && svc->getMap({"auto"})->snapshot_count < 2; ++i)
    std::this_thread::sleep_for(10ms);
  EXPECT_EQ(svc->getMap({"auto"})->snapshot_count, 2u);
  EXPECT_EQ(svc->lastSnapshot({"auto"})->seq, 4u);
}

TEST(ApiMapService, ReadersDuringIngestSeeConsistentVersions) {
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "c", "r");
  std::atomic<bool> done{false};
  std::map<std::uint64_t, std::map<BlockIndex, std::pair<std::uint64_t, std::size_t>>> seen;
  std::size_t inconsistent = 0, queries = 0, decreasing = 0;
  std::thread reader([&] {
    std::uint64_t last = 0;
    while (!done.load()) {
      MeshRequest req{"c", MeshFormat::kPly, std::nullopt, 0};
      auto r = svc->mesh(req);
      if (!r.isOk()) continue;
      ++queries;
      if (r->version < last) ++decreasing;
      last = r->version;
      std::map<BlockIndex, std::pair<std::uint64_t, std::size_t>> blocks;
      for (const auto& b : r->changed) {
        if (b.version > r->version) ++inconsistent;
        blocks[b.block] = {b.version, std::hash<std::string>{}(b.bytes)};
      }
      auto [it, inserted] = seen.try_emplace(r->version, blocks);
      if (!inserted && it->second != blocks) ++inconsistent;
    }
  });
  std::uint64_t seq = 0;
  for (int k = 0; k < 12; ++k) seq = ingestOk(*svc, test::sphereBatch("c", "r", k % 6, 1));
  ASSERT_TRUE(svc->waitFused("c", seq, 60s).isOk());
  done = true;
  reader.join();
  EXPECT_GT(queries, 0u);
  EXPECT_EQ(inconsistent, 0u);
  EXPECT_EQ(decreasing, 0u);
  // The last version seen by a reader, if it is the final one, equals the final mesh.
  MeshRequest req{"c", MeshFormat::kPly, std::nullopt, 0};
  auto final_mesh = svc->mesh(req);
  ASSERT_TRUE(final_mesh.isOk());
  auto it = seen.find(final_mesh->version);
  if (it != seen.end()) {
    EXPECT_EQ(it->second.size(), final_mesh->changed.size());
  }
}

// A camera at the origin looking along +z at the plane z = 1 m: 80x60 pixels, f 60 px.
Measurement planeDepth() {
  const int w = 80, h = 60;
  Measurement f;
  f.kind = Measurement::Kind::kDepth;
  f.depth.width_px = w;
  f.depth.height_px = h;
  f.depth.intrinsics = {w, h, 60.0, 60.0, 39.5, 29.5};
  f.depth.depth_m.assign(static_cast<std::size_t>(w * h), 1.0f);
  return f;
}

TEST(ApiMapService, DepthImagesFloatAndRaw) {
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "depth", "r");
  const Measurement f = planeDepth();
  Measurement raw = f;
  raw.depth.depth_m.clear();
  raw.depth.depth_raw.assign(f.depth.depth_m.size(), 1000);
  raw.T_W_S.block<3, 1>(0, 3) = Eigen::Vector3d(0.02, 0, 0);
  const auto seq = ingestOk(*svc, IngestRequest{"depth", "r", {f, raw}, {}, {}});
  ASSERT_TRUE(svc->waitFused("depth", seq, 60s).isOk());
  const auto mesh = fullMesh(*svc, "depth", dir);
  ASSERT_GT(mesh.triangleCount(), 100u);
  for (const auto& v : mesh.vertices_W) EXPECT_NEAR(v.z(), 1.0, 0.5 * kVoxel);
}

// MapConfig::mesh_max_sigma_m: the plane z = 1 m seen by one stereo depth image (sigma_z =
// z^2 sigma_d / (f b) = 0.3 / 60 = 5 mm, weight (10 mm / 5 mm)^2 = 4) has a fused 1-sigma of 5
// mm and is not meshed at mesh_max_sigma_m 3 mm (min weight 11.1); four images (2.5 mm) are.
// The setting survives a restart.
TEST(ApiMapService, MeshesWhereTheFusedSigmaIsSmallEnough) {
  TempDir dir;
  const ServiceConfig cfg = test::testConfig(dir);
  const Measurement f = planeDepth();
  {
    auto svc = test::openService(cfg);
    ASSERT_TRUE(svc);
    CreateMapRequest m;
    m.name = "sigma";
    m.config.voxel_size_m = kVoxel;
    m.config.truncation_m = 3 * kVoxel;
    m.config.weights.kind = WeightOptions::Kind::kStereo;
    m.config.weights.focal_px = 500;
    m.config.weights.baseline_m = 0.12;
    m.config.weights.sigma_disparity_px = 0.3;
    m.config.weights.sigma_ref_m = 0.01;
    m.config.mesh_max_sigma_m = 0.003;
    ASSERT_TRUE(svc->createMap(m).isOk());
    ASSERT_TRUE(svc->createRun({"sigma", "r", SourceKind::kPushed, "", std::nullopt, {}}).isOk());
    auto seq = ingestOk(*svc, IngestRequest{"sigma", "r", {f}, {}, {}});
    ASSERT_TRUE(svc->waitFused("sigma", seq, 60s).isOk());
    MeshRequest req;
    req.map = "sigma";
    auto once = svc->mesh(req);
    // Nothing to mesh is an empty mesh or kFailedPrecondition, never a surface.
    if (once.isOk()) {
      EXPECT_EQ(once->triangle_count, 0u);
    }
    seq = ingestOk(*svc, IngestRequest{"sigma", "r", {f, f, f}, {}, {}});
    ASSERT_TRUE(svc->waitFused("sigma", seq, 60s).isOk());
    const auto mesh = fullMesh(*svc, "sigma", dir);
    ASSERT_GT(mesh.triangleCount(), 100u);
    for (const auto& v : mesh.vertices_W) EXPECT_NEAR(v.z(), 1.0, 0.5 * kVoxel);
  }
  auto svc = test::openService(cfg);
  ASSERT_TRUE(svc);
  auto info = svc->getMap({"sigma"});
  ASSERT_TRUE(info.isOk());
  EXPECT_DOUBLE_EQ(info->config.mesh_max_sigma_m, 0.003);
  EXPECT_GT(fullMesh(*svc, "sigma", dir).triangleCount(), 100u);
}

TEST(ApiMapService, TrajectoryAndDrift) {
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "traj", "r");
  IngestRequest req{"traj", "r", {}, {}, {}};
  for (int i = 0; i < 5; ++i) {
    Measurement m = test::sphereMeasurement(0, 200);
    m.T_W_S.block<3, 1>(0, 3) = Eigen::Vector3d(1.5 + 0.5 * i, 0, 0);  // 0.5 m steps
    m.stamp_ns = 1'000'000'000LL * i;
    if (i == 3) {
      Matrix6d c = Matrix6d::Zero();
      c.diagonal() << 0.01, 0.01, 0.02, 0.001, 0.001, 0.0004;
      m.covariance = c;
    }
    req.measurements.push_back(m);
  }
  ingestOk(*svc, req);
  auto t = svc->trajectory({"traj", "r"});
  ASSERT_TRUE(t.isOk());
  ASSERT_EQ(t->poses.size(), 5u);
  for (std::uint32_t i = 0; i < 5; ++i) {
    EXPECT_EQ(t->poses[i].index, i);
    EXPECT_EQ(t->poses[i].seq, 1u);
    EXPECT_EQ(t->poses[i].stamp_ns, 1'000'000'000LL * i);
  }
  auto d = svc->drift({"traj", "r"});
  ASSERT_TRUE(d.isOk());
  EXPECT_EQ(d->measurements, 5u);
  EXPECT_NEAR(d->distance_travelled_m, 2.0, 1e-12);
  EXPECT_EQ(d->duration_ns, 4'000'000'000LL);
  ASSERT_TRUE(d->sigma_position_m.has_value());
  EXPECT_NEAR(*d->sigma_position_m, 0.2, 1e-12);
  EXPECT_NEAR(*d->sigma_heading_rad, 0.02, 1e-12);
  EXPECT_NEAR(*d->sigma_position_percent, 10.0, 1e-9);
  EXPECT_FALSE(d->reference_switches.has_value());
  EXPECT_FALSE(d->measured_error_m.has_value());
  // No covariances: no sigma.
  ASSERT_TRUE(svc->createRun({"traj", "plain", SourceKind::kPushed, "", std::nullopt, {}}).isOk());
  ingestOk(*svc, test::sphereBatch("traj", "plain", 0, 2));
  d = svc->drift({"traj", "plain"});
  ASSERT_TRUE(d.isOk());
  EXPECT_FALSE(d->sigma_position_m.has_value());
  EXPECT_NEAR(d->distance_travelled_m, 3.0, 1e-12);  // sensor +x to sensor -x
}

TEST(ApiMapService, ViewBankAtAPoint) {
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "v", "r");
  IngestRequest req = test::sphereBatch("v", "r", 0, 6, 1);  // views 1..6 for sensors 0..5
  req.measurements[0].covariance = Matrix6d::Identity() * 1e-3;
  ASSERT_TRUE(svc->waitFused("v", ingestOk(*svc, req), 60s).isOk());
  // The +x pole is seen by the +x sensor (view 1) only; the sensors on the y and z axes see it
  // at grazing angles that the lattice filter drops.
  auto at_pole = svc->viewsAt({"v", Eigen::Vector3d(test::kSphereRadius, 0, 0)});
  ASSERT_TRUE(at_pole.isOk());
  ASSERT_FALSE(at_pole->views.empty());
  EXPECT_EQ(at_pole->views[0].view_id, 1u);
  EXPECT_EQ(at_pole->views[0].run, "r");
  EXPECT_EQ(at_pole->views[0].T_W_S, req.measurements[0].T_W_S);
  EXPECT_EQ(at_pole->views[0].covariance, *req.measurements[0].covariance);
  for (const auto& v : at_pole->views) EXPECT_NE(v.view_id, 2u) << "-x sensor cannot see +x";
  auto far = svc->viewsAt({"v", Eigen::Vector3d(5, 5, 5)});
  ASSERT_TRUE(far.isOk());
  EXPECT_TRUE(far->views.empty());
}

// An icosphere of the analytic sphere, as the reference mesh.
mapping::TriangleMesh icosphere(double radius, int subdivisions) {
  const double t = (1.0 + std::sqrt(5.0)) / 2.0;
  std::vector<Eigen::Vector3d> v = {{-1, t, 0}, {1, t, 0}, {-1, -t, 0}, {1, -t, 0},
                                    {0, -1, t}, {0, 1, t}, {0, -1, -t}, {0, 1, -t},
                                    {t, 0, -1}, {t, 0, 1}, {-t, 0, -1}, {-t, 0, 1}};
  std::vector<std::array<std::uint32_t, 3>> f = {
      {0, 11, 5},  {0, 5, 1},  {0, 1, 7},  {0, 7, 10}, {0, 10, 11}, {1, 5, 9}, {5, 11, 4},
      {11, 10, 2}, {10, 7, 6}, {7, 1, 8},  {3, 9, 4},  {3, 4, 2},   {3, 2, 6}, {3, 6, 8},
      {3, 8, 9},   {4, 9, 5},  {2, 4, 11}, {6, 2, 10}, {8, 6, 7},   {9, 8, 1}};
  for (auto& p : v) p.normalize();
  for (int s = 0; s < subdivisions; ++s) {
    std::map<std::pair<std::uint32_t, std::uint32_t>, std::uint32_t> mid;
    auto midpoint = [&](std::uint32_t a, std::uint32_t b) {
      auto key = std::minmax(a, b);
      auto it = mid.find(key);
      if (it != mid.end()) return it->second;
      v.push_back((v[a] + v[b]).normalized());
      return mid[key] = static_cast<std::uint32_t>(v.size() - 1);
    };
    std::vector<std::array<std::uint32_t, 3>> next;
    for (const auto& tri : f) {
      const auto a = midpoint(tri[0], tri[1]), b = midpoint(tri[1], tri[2]),
                 c = midpoint(tri[2], tri[0]);
      next.push_back({tri[0], a, c});
      next.push_back({tri[1], b, a});
      next.push_back({tri[2], c, b});
      next.push_back({a, b, c});
    }
    f = std::move(next);
  }
  mapping::TriangleMesh m;
  for (const auto& p : v) m.vertices_W.push_back((radius * p).cast<float>());
  m.triangles = f;
  return m;
}

TEST(ApiMapService, CompareWithAReferenceMesh) {
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "cmp", "r");
  CompareRequest req;
  req.map = "cmp";
  req.reference = icosphere(test::kSphereRadius, 4);
  EXPECT_EQ(svc->compare(req).status().code(), StatusCode::kFailedPrecondition);  // no mesh yet
  ASSERT_TRUE(
      svc->waitFused("cmp", ingestOk(*svc, test::sphereBatch("cmp", "r", 0, 6)), 60s).isOk());
  req.sampling.samples_per_m2 = 4000;
  req.options.thresholds_m = {0.5 * kVoxel};
  auto r = svc->compare(req);
  ASSERT_TRUE(r.isOk()) << r.status().toString();
  EXPECT_LT(r->distance.mean_abs_m, 0.2 * kVoxel);
  EXPECT_TRUE(r->distance.complete);
  ASSERT_EQ(r->distance.a_to_b.within.size(), 1u);
  EXPECT_GT(r->distance.a_to_b.within[0].share, 0.95);
  EXPECT_EQ(r->reference_triangles, req.reference.triangleCount());
  // A shifted reference shows the shift.
  CompareRequest shifted = req;
  for (auto& v : shifted.reference.vertices_W) v.x() += 0.1f;
  auto s = svc->compare(shifted);
  ASSERT_TRUE(s.isOk());
  EXPECT_GT(s->distance.mean_abs_m, 0.03);
  // This map keeps no per-run meshes.
  req.run = "r";
  auto per_run = svc->compare(req);
  EXPECT_EQ(per_run.status().code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(per_run.status().field(), "run");
}

TEST(ApiMapService, PerRunMeshesCompareAndSurviveRestarts) {
  TempDir dir;
  const ServiceConfig cfg = test::testConfig(dir);
  const mapping::TriangleMesh reference = icosphere(test::kSphereRadius, 4);
  CompareRequest half;  // run "east" sees the sphere from +x only
  half.map = "pr";
  half.run = "east";
  half.reference = reference;
  half.sampling.samples_per_m2 = 4000;
  half.options.max_distance_m = 0.1;
  half.options.thresholds_m = {0.5 * kVoxel};
  double east_completion = 0;
  {
    auto svc = test::openService(cfg);
    ASSERT_TRUE(svc);
    CreateMapRequest m;
    m.name = "pr";
    m.config.voxel_size_m = kVoxel;
    m.config.truncation_m = 3 * kVoxel;
    m.config.per_run_meshes = true;
    ASSERT_TRUE(svc->createMap(m).isOk());
    for (const char* run : {"east", "all"})
      ASSERT_TRUE(svc->createRun({"pr", run, SourceKind::kPushed, "", std::nullopt, {}}).isOk());
    EXPECT_EQ(svc->compare(half).status().code(), StatusCode::kFailedPrecondition);
    ingestOk(*svc, test::sphereBatch("pr", "east", 0, 1));
    ASSERT_TRUE(svc->takeSnapshot({"pr"}).isOk());  // east's volume goes into the snapshot
    ASSERT_TRUE(
        svc->waitFused("pr", ingestOk(*svc, test::sphereBatch("pr", "all", 0, 6)), 60s).isOk());
    auto east = svc->compare(half);
    ASSERT_TRUE(east.isOk()) << east.status().toString();
    // The run's mesh is accurate where it exists...
    EXPECT_LT(east->distance.a_to_b.mean_abs_m, 0.2 * kVoxel);
    // ...but covers only the +x cap of the reference (b_to_a is the completion).
    east_completion = east->distance.b_to_a.within.at(0).share;
    EXPECT_LT(east_completion, 0.5);
    EXPECT_GT(east_completion, 0.1);
    CompareRequest all = half;
    all.run = "all";
    auto a = svc->compare(all);
    ASSERT_TRUE(a.isOk());
    EXPECT_GT(a->distance.b_to_a.within.at(0).share, 0.95);
  }
  // Restart: east's volume from the snapshot, all's from the WAL.
  auto svc = test::openService(cfg);
  ASSERT_TRUE(svc);
  EXPECT_TRUE(svc->getMap({"pr"})->config.per_run_meshes);
  EXPECT_EQ(svc->recoveryReport().maps.at(0).snapshot_seq.value_or(0), 1u);
  auto east = svc->compare(half);
  ASSERT_TRUE(east.isOk()) << east.status().toString();
  EXPECT_DOUBLE_EQ(east->distance.b_to_a.within.at(0).share, east_completion);
  CompareRequest all = half;
  all.run = "all";
  auto a = svc->compare(all);
  ASSERT_TRUE(a.isOk());
  EXPECT_GT(a->distance.b_to_a.within.at(0).share, 0.95);
}

TEST(ApiMapService, DeleteMapRemovesItsFiles) {
  TempDir dir;
  const ServiceConfig cfg = test::testConfig(dir);
  {
    auto svc = test::openService(cfg);
    ASSERT_TRUE(svc);
    createMapAndRun(*svc, "gone", "r");
    createMapAndRun(*svc, "kept", "r");
    ingestOk(*svc, test::sphereBatch("gone", "r", 0, 1));
    ASSERT_TRUE(svc->deleteMap({"gone"}).isOk());
    EXPECT_EQ(svc->getMap({"gone"}).status().code(), StatusCode::kNotFound);
    EXPECT_EQ(svc->deleteMap({"gone"}).code(), StatusCode::kNotFound);
    EXPECT_FALSE(std::filesystem::exists(dir.path() / "maps" / "gone"));
    // The name can be used again, and starts afresh.
    createMapAndRun(*svc, "gone", "r2");
    EXPECT_EQ(svc->getMap({"gone"})->acked_seq, 0u);
  }
  auto svc = test::openService(cfg);
  ASSERT_TRUE(svc);
  const auto maps = svc->listMaps();
  ASSERT_EQ(maps.size(), 2u);
  EXPECT_EQ(maps[0].runs, std::vector<std::string>{"r2"});
}

TEST(ApiMapService, FullQueueIsResourceExhaustedAndConsumesNoSeq) {
  TempDir dir;
  ServiceConfig cfg = test::testConfig(dir);
  cfg.max_queue_batches = 1;
  auto svc = test::openService(cfg);
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "bp", "r");
  // Fusing six sphere scans takes far longer than acknowledging the next batch, so the queue
  // of one fills within a few attempts.
  std::uint64_t acked = 0;
  bool exhausted = false;
  for (int i = 0; i < 200 && !exhausted; ++i) {
    auto r = svc->ingest(test::sphereBatch("bp", "r", 0, 6));  // rvalue overload
    if (r.isOk()) {
      EXPECT_EQ(r->acked_seq, acked + 1);
      acked = r->acked_seq;
    } else {
      EXPECT_EQ(r.status().code(), StatusCode::kResourceExhausted) << r.status().toString();
      EXPECT_EQ(r.status().field(), "map");
      exhausted = true;
    }
  }
  EXPECT_TRUE(exhausted);
  ASSERT_TRUE(svc->waitFused("bp", acked, 60s).isOk());
  EXPECT_EQ(svc->getMap({"bp"})->acked_seq, acked);
  EXPECT_EQ(svc->getRun({"bp", "r"})->fused_batches, acked);
  auto next = svc->ingest(test::sphereBatch("bp", "r", 0, 1));
  ASSERT_TRUE(next.isOk());
  EXPECT_EQ(next->acked_seq, acked + 1);
}

std::string runName(int t) {
  std::string name = "r";
  name += static_cast<char>('0' + t);
  return name;
}

TEST(ApiMapService, ConcurrentWritersGetUniqueConsecutiveSeqs) {
  TempDir dir;
  auto svc = test::openService(test::testConfig(dir));
  ASSERT_TRUE(svc);
  createMapAndRun(*svc, "w", "r0");
  for (const char* run : {"r1", "r2", "r3"})
    ASSERT_TRUE(svc->createRun({"w", run, SourceKind::kPushed, "", std::nullopt, {}}).isOk());
  constexpr int kThreads = 4, kBatches = 5;
  std::vector<std::vector<std::uint64_t>> seqs(kThreads);
  std::vector<std::thread> threads;
  for (int t = 0; t < kThreads; ++t) {
    threads.emplace_back([&, t] {
      for (int b = 0; b < kBatches; ++b) {
        Measurement m = test::sphereMeasurement(t, 2000);
        m.stamp_ns = b;
        for (;;) {  // retry on backpressure
          auto r = svc->ingest(IngestRequest{"w", runName(t), {m}, {}, {}});
          if (r.isOk()) {
            seqs[t].push_back(r->acked_seq);
            break;
          }
          if (r.status().code() != StatusCode::kResourceExhausted) {
            ADD_FAILURE() << r.status().toString();
            return;
          }
          std::this_thread::sleep_for(1ms);
        }
      }
    });
  }
  for (auto& th : threads) th.join();
  std::vector<std::uint64_t> all;
  for (int t = 0; t < kThreads; ++t) {
    EXPECT_TRUE(std::is_sorted(seqs[t].begin(), seqs[t].end()));
    all.insert(all.end(), seqs[t].begin(), seqs[t].end());
    auto traj = svc->trajectory({"w", runName(t)});
    ASSERT_TRUE(traj.isOk());
    ASSERT_EQ(traj->poses.size(), static_cast<std::size_t>(kBatches));
    for (int b = 0; b < kBatches; ++b) EXPECT_EQ(traj->poses[b].seq, seqs[t][b]);
    EXPECT_EQ(svc->getRun({"w", runName(t)})->acked_seq, seqs[t].back());
  }
  std::sort(all.begin(), all.end());
  for (std::size_t i = 0; i < all.size(); ++i) EXPECT_EQ(all[i], i + 1);
  ASSERT_TRUE(svc->waitFused("w", all.size(), 60s).isOk());
  EXPECT_EQ(svc->getMap({"w"})->fused_measurements, all.size());
}

TEST(ApiMapService, StorageDirDefault) {
  const char* old = std::getenv("XDG_DATA_HOME");
  const std::string saved = old ? old : "";
  ::setenv("XDG_DATA_HOME", "/tmp/xdg-test", 1);
  EXPECT_EQ(defaultStorageDir(), "/tmp/xdg-test/adit");
  ::setenv("XDG_DATA_HOME", "", 1);
  EXPECT_EQ(defaultStorageDir(), "./adit-data");
  if (old)
    ::setenv("XDG_DATA_HOME", saved.c_str(), 1);
  else
    ::unsetenv("XDG_DATA_HOME");
}

}  // namespace
}  // namespace adit::api
