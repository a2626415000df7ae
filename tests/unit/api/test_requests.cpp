// Validation of the api's request structs: every bad field is named precisely.
#include <gtest/gtest.h>

#include <functional>
#include <limits>

#include "adit/api/requests.hpp"

namespace adit::api {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kInf = std::numeric_limits<double>::infinity();

Measurement goodPoints() {
  Measurement m;
  m.kind = Measurement::Kind::kPoints;
  m.points.points_S = {Eigen::Vector3f(0, 0, 1), Eigen::Vector3f(0.1f, 0, 1)};
  return m;
}

Measurement goodDepth() {
  Measurement m;
  m.kind = Measurement::Kind::kDepth;
  m.depth.width_px = 4;
  m.depth.height_px = 3;
  m.depth.intrinsics = {4, 3, 2.0, 2.0, 1.5, 1.0};
  m.depth.depth_m.assign(12, 1.0f);
  return m;
}

IngestRequest goodIngest() {
  IngestRequest r;
  r.map = "tunnel-1";
  r.run = "outbound_2024.06";
  r.measurements = {goodPoints(), goodDepth(), goodPoints()};
  return r;
}

struct IngestCase {
  const char* name;
  std::function<void(IngestRequest&)> mutate;
  StatusCode code;
  const char* field;
};

TEST(ApiRequests, GoodIngestIsValid) {
  const IngestRequest r = goodIngest();
  EXPECT_TRUE(r.validate().isOk()) << r.validate().toString();
}

TEST(ApiRequests, IngestValidationNamesTheBadField) {
  const std::vector<IngestCase> cases = {
      {"empty map name", [](IngestRequest& r) { r.map.clear(); }, StatusCode::kInvalidArgument,
       "map"},
      {"bad map char", [](IngestRequest& r) { r.map = "a/b"; }, StatusCode::kInvalidArgument,
       "map"},
      {"map too long", [](IngestRequest& r) { r.map = std::string(65, 'a'); },
       StatusCode::kInvalidArgument, "map"},
      {"map dotdot", [](IngestRequest& r) { r.map = ".."; }, StatusCode::kInvalidArgument, "map"},
      {"bad run", [](IngestRequest& r) { r.run = "run 1"; }, StatusCode::kInvalidArgument, "run"},
      {"empty batch", [](IngestRequest& r) { r.measurements.clear(); },
       StatusCode::kInvalidArgument, "measurements"},
      {"oversized batch", [](IngestRequest& r) { r.measurements.resize(1025, goodPoints()); },
       StatusCode::kResourceExhausted, "measurements"},
      {"not a rotation", [](IngestRequest& r) { r.measurements[2].T_W_S(0, 0) = 2.0; },
       StatusCode::kInvalidArgument, "measurements[2].T_W_S"},
      {"reflection", [](IngestRequest& r) { r.measurements[1].T_W_S(2, 2) = -1.0; },
       StatusCode::kInvalidArgument, "measurements[1].T_W_S"},
      {"NaN pose", [](IngestRequest& r) { r.measurements[0].T_W_S(1, 3) = kNaN; },
       StatusCode::kInvalidArgument, "measurements[0].T_W_S"},
      {"bad last row", [](IngestRequest& r) { r.measurements[0].T_W_S(3, 0) = 1.0; },
       StatusCode::kInvalidArgument, "measurements[0].T_W_S"},
      {"inf covariance",
       [](IngestRequest& r) {
         Matrix6d c = Matrix6d::Identity();
         c(3, 3) = kInf;
         r.measurements[2].covariance = c;
       },
       StatusCode::kInvalidArgument, "measurements[2].covariance"},
      {"asymmetric covariance",
       [](IngestRequest& r) {
         Matrix6d c = Matrix6d::Identity();
         c(0, 1) = 0.5;
         r.measurements[0].covariance = c;
       },
       StatusCode::kInvalidArgument, "measurements[0].covariance"},
      {"negative stamp", [](IngestRequest& r) { r.measurements[1].stamp_ns = -1; },
       StatusCode::kInvalidArgument, "measurements[1].stamp_ns"},
      {"duplicate view in batch",
       [](IngestRequest& r) {
         r.measurements[0].view_id = 7;
         r.measurements[2].view_id = 7;
       },
       StatusCode::kInvalidArgument, "measurements[2].view_id"},
      {"empty points", [](IngestRequest& r) { r.measurements[0].points.points_S.clear(); },
       StatusCode::kInvalidArgument, "measurements[0].points.points_S"},
      {"NaN point",
       [](IngestRequest& r) { r.measurements[2].points.points_S[1].y() = std::nanf(""); },
       StatusCode::kInvalidArgument, "measurements[2].points.points_S[1]"},
      {"inf origin", [](IngestRequest& r) { r.measurements[0].points.origin_S.z() = kInf; },
       StatusCode::kInvalidArgument, "measurements[0].points.origin_S"},
      {"sigma count",
       [](IngestRequest& r) {
         r.measurements[0].points.sigma_m = {0.1f, 0.1f, 0.1f};
       },
       StatusCode::kInvalidArgument, "measurements[0].points.sigma_m"},
      {"sigma non-positive", [](IngestRequest& r) { r.measurements[0].points.sigma_m = {0.0f}; },
       StatusCode::kInvalidArgument, "measurements[0].points.sigma_m[0]"},
      {"depth width vs intrinsics",
       [](IngestRequest& r) { r.measurements[1].depth.intrinsics.width_px = 5; },
       StatusCode::kInvalidArgument, "measurements[1].depth.intrinsics.width_px"},
      {"depth height vs intrinsics",
       [](IngestRequest& r) { r.measurements[1].depth.intrinsics.height_px = 2; },
       StatusCode::kInvalidArgument, "measurements[1].depth.intrinsics.height_px"},
      {"depth size vs pixels", [](IngestRequest& r) { r.measurements[1].depth.depth_m.resize(11); },
       StatusCode::kInvalidArgument, "measurements[1].depth.depth_m"},
      {"depth both kinds",
       [](IngestRequest& r) { r.measurements[1].depth.depth_raw.assign(12, 1000); },
       StatusCode::kInvalidArgument, "measurements[1].depth.depth_m"},
      {"raw size",
       [](IngestRequest& r) {
         r.measurements[1].depth.depth_m.clear();
         r.measurements[1].depth.depth_raw.assign(13, 1000);
       },
       StatusCode::kInvalidArgument, "measurements[1].depth.depth_raw"},
      {"raw scale",
       [](IngestRequest& r) {
         r.measurements[1].depth.depth_m.clear();
         r.measurements[1].depth.depth_raw.assign(12, 1000);
         r.measurements[1].depth.raw_per_m = 0;
       },
       StatusCode::kInvalidArgument, "measurements[1].depth.raw_per_m"},
      {"zero width", [](IngestRequest& r) { r.measurements[1].depth.width_px = 0; },
       StatusCode::kInvalidArgument, "measurements[1].depth.width_px"},
      {"NaN focal", [](IngestRequest& r) { r.measurements[1].depth.intrinsics.fx_px = kNaN; },
       StatusCode::kInvalidArgument, "measurements[1].depth.intrinsics.fx_px"},
      {"depth range", [](IngestRequest& r) { r.measurements[1].depth.max_depth_m = 0.05; },
       StatusCode::kInvalidArgument, "measurements[1].depth.max_depth_m"},
  };
  for (const auto& c : cases) {
    IngestRequest r = goodIngest();
    c.mutate(r);
    const Status s = r.validate();
    EXPECT_EQ(s.code(), c.code) << c.name << ": " << s.toString();
    EXPECT_EQ(s.field(), c.field) << c.name << ": " << s.toString();
  }
}

TEST(ApiRequests, LimitsAreConfigurable) {
  IngestRequest r = goodIngest();
  Limits tight;
  tight.max_points_per_measurement = 1;
  Status s = r.validate(tight);
  EXPECT_EQ(s.code(), StatusCode::kResourceExhausted);
  EXPECT_EQ(s.field(), "measurements[0].points.points_S");
  tight = Limits{};
  tight.max_batch_bytes = 40;
  s = r.validate(tight);
  EXPECT_EQ(s.code(), StatusCode::kResourceExhausted);
  EXPECT_EQ(s.field(), "measurements");
  tight = Limits{};
  tight.max_depth_pixels = 11;
  s = r.validate(tight);
  EXPECT_EQ(s.code(), StatusCode::kResourceExhausted);
  EXPECT_EQ(s.field(), "measurements[1].depth.width_px");
}

TEST(ApiRequests, MapAndRunValidation) {
  CreateMapRequest m;
  m.name = "mine_A.1";
  EXPECT_TRUE(m.validate().isOk());
  auto expectField = [](const Status& s, const char* field) {
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << s.toString();
    EXPECT_EQ(s.field(), field) << s.toString();
  };
  CreateMapRequest bad = m;
  bad.config.voxel_size_m = kNaN;
  expectField(bad.validate(), "config.voxel_size_m");
  bad = m;
  bad.config.truncation_m = 0.01;
  expectField(bad.validate(), "config.truncation_m");
  bad = m;
  bad.config.max_weight = 0;
  expectField(bad.validate(), "config.max_weight");
  bad = m;
  bad.config.weights.kind = WeightOptions::Kind::kStereo;
  bad.config.weights.baseline_m = -1;
  expectField(bad.validate(), "config.weights.baseline_m");
  bad = m;
  bad.config.weights.constant_weight = 0;
  expectField(bad.validate(), "config.weights.constant_weight");
  bad = m;
  bad.config.lateral_kernel_voxels = 3;
  expectField(bad.validate(), "config.lateral_kernel_voxels");
  bad = m;
  bad.config.mesh_max_sigma_m = -0.01;
  expectField(bad.validate(), "config.mesh_max_sigma_m");
  bad = m;
  bad.config.mesh_max_sigma_m = 0.01;  // constant weights carry no sigma
  expectField(bad.validate(), "config.mesh_max_sigma_m");
  bad.config.weights.kind = WeightOptions::Kind::kStereo;
  EXPECT_TRUE(bad.validate().isOk());
  bad = m;
  bad.name = "";
  expectField(bad.validate(), "name");

  CreateRunRequest run;
  run.map = "m";
  run.name = "r1";
  EXPECT_TRUE(run.validate().isOk());
  CreateRunRequest bad_run = run;
  bad_run.name = "r#1";
  expectField(bad_run.validate(), "name");
  // Server-side sources: their settings name themselves "source.<field>".
  bad_run = run;
  bad_run.source = SourceKind::kSimulator;
  EXPECT_TRUE(bad_run.validate().isOk()) << bad_run.validate().toString();
  bad_run.source_config.speed_m_per_s = -1;
  expectField(bad_run.validate(), "source.speed_m_per_s");
  bad_run.source_config = {};
  bad_run.source_config.frame_rate_hz = std::nan("");
  expectField(bad_run.validate(), "source.frame_rate_hz");
  bad_run.source_config = {};
  bad_run.source_config.motion = "loop";
  expectField(bad_run.validate(), "source.motion");
  bad_run.source_config = {};
  bad_run.source_config.max_frames = 0;
  expectField(bad_run.validate(), "source.max_frames");
  bad_run = run;
  bad_run.source = SourceKind::kReplay;
  expectField(bad_run.validate(), "source.dataset");
  bad_run.source_config.dataset = "/data/survey-1";
  EXPECT_TRUE(bad_run.validate().isOk());
  bad_run = run;
  bad_run.source = SourceKind::kAravis;
  expectField(bad_run.validate(), "source.cameras");
  bad_run.source_config.cameras = {{"10.0.0.2", "", "", ""}};
  expectField(bad_run.validate(), "source.cameras[0].right");
  bad_run.source_config.cameras = {{"10.0.0.2", "10.0.0.2", "", ""}};
  expectField(bad_run.validate(), "source.cameras[0].right");
  bad_run.source_config.cameras = {{"10.0.0.2", "10.0.0.3", "", ""}};
  expectField(bad_run.validate(), "source.calibration");  // no calibration and no rig
  bad_run.source_config.trigger = "now";
  expectField(bad_run.validate(), "source.trigger");
  bad_run.source_config.trigger = "software";
  bad_run.source_config.calibration = "/data/rig.yml";
  EXPECT_TRUE(bad_run.validate().isOk());
  bad_run = run;
  bad_run.rig = tracking::StereoRig{};
  bad_run.rig->left = {"left", 640, 480, 500, 500, 320, 240, {}};
  bad_run.rig->right = {"right", 640, 480, 500, 500, 320, 240, {}};
  bad_run.rig->T_L_R.translation() = Eigen::Vector3d(0.12, 0, 0);
  EXPECT_TRUE(bad_run.validate().isOk()) << bad_run.validate().toString();
  bad_run.rig->right.fx_px = -1;
  expectField(bad_run.validate(), "rig.right.fx_px");

  MeshRequest mesh;
  mesh.map = "m";
  mesh.bbox = BoundingBox{Eigen::Vector3d(1, 0, 0), Eigen::Vector3d(0, 1, 1)};
  expectField(mesh.validate(), "bbox");
  ViewsAtRequest views;
  views.map = "m";
  views.p_W.x() = kNaN;
  expectField(views.validate(), "p_W");
  WaitFusedRequest wait;
  wait.map = "m";
  wait.timeout_ms = -1;
  expectField(wait.validate(), "timeout_ms");
  CompareRequest cmp;
  cmp.map = "m";
  expectField(cmp.validate(), "reference");
  cmp.reference_ply_path = "/x.ply";
  cmp.sampling.samples_per_m2 = -1;
  expectField(cmp.validate(), "sampling.samples_per_m2");
}

TEST(ApiRequests, SourceKindNames) {
  for (SourceKind k :
       {SourceKind::kPushed, SourceKind::kReplay, SourceKind::kSimulator, SourceKind::kAravis}) {
    auto parsed = parseSourceKind(sourceKindName(k));
    ASSERT_TRUE(parsed.isOk());
    EXPECT_EQ(*parsed, k);
  }
  EXPECT_EQ(parseSourceKind("camera").status().field(), "source");
}

}  // namespace
}  // namespace adit::api
