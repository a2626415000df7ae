// Calibration through adit's code path (adit/tracking/calibration.hpp): the real OpenCV stereo
// sample set against OpenCV's published result, plus synthetic boards with known answers.
#include <gtest/gtest.h>

#include <unistd.h>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/core/persistence.hpp>
#include <opencv2/imgcodecs.hpp>
#include <random>
#include <sstream>

#include "adit/tracking/calibration.hpp"
#include "adit/tracking/sources/dataset.hpp"

namespace adit::tracking {
namespace {

namespace fs = std::filesystem;

const fs::path kCalibDir = fs::path(ADIT_SHARED_DATA_DIR) / "stereo_calib_opencv";

struct Reference {
  double f = 0, cx1 = 0, cy1 = 0, cx2 = 0, cy2 = 0;
};

Reference readReference() {
  // The file is stored indented by two spaces, which cv::FileStorage refuses: dedent first.
  std::ifstream in(kCalibDir / "reference_intrinsics.yml");
  std::string text, line;
  while (std::getline(in, line)) text += (line.rfind("  ", 0) == 0 ? line.substr(2) : line) + "\n";
  cv::FileStorage fs(text, cv::FileStorage::READ | cv::FileStorage::MEMORY);
  cv::Mat M1, M2;
  fs["M1"] >> M1;
  fs["M2"] >> M2;
  Reference r;
  r.f = M1.at<double>(0, 0);
  r.cx1 = M1.at<double>(0, 2);
  r.cy1 = M1.at<double>(1, 2);
  r.cx2 = M2.at<double>(0, 2);
  r.cy2 = M2.at<double>(1, 2);
  return r;
}

// The pairs the data set has: leftNN.jpg with rightNN.jpg (NN = 01..14, 10 is absent).
void listPairs(std::vector<fs::path>& left, std::vector<fs::path>& right) {
  for (int i = 1; i <= 14; ++i) {
    char l[32], r[32];
    std::snprintf(l, sizeof l, "left%02d.jpg", i);
    std::snprintf(r, sizeof r, "right%02d.jpg", i);
    if (fs::exists(kCalibDir / l) && fs::exists(kCalibDir / r)) {
      left.push_back(kCalibDir / l);
      right.push_back(kCalibDir / r);
    }
  }
}

StereoCalibrationOptions referenceConstraints() {
  // What reference_intrinsics.yml shows: one focal length for both cameras, fx = fy, p1 = p2 = 0,
  // k3 = 0 (shared/data/README.md, "Published numbers on this data").
  StereoCalibrationOptions o;
  o.intrinsics.constraints.fix_aspect_ratio = true;
  o.intrinsics.constraints.zero_tangential = true;
  o.intrinsics.constraints.fix_k3 = true;
  o.same_focal_length = true;
  return o;
}

TEST(Calibration, OpenCvStereoSampleReproducesPublishedIntrinsics) {
  ASSERT_TRUE(fs::exists(kCalibDir / "reference_intrinsics.yml")) << kCalibDir;
  const Reference ref = readReference();
  ASSERT_GT(ref.f, 0);
  std::vector<fs::path> left, right;
  listPairs(left, right);
  ASSERT_EQ(left.size(), 13u);
  ChessboardPattern board;  // 9x6 inner corners; square size does not affect intrinsics
  board.square_m = 0.025;
  auto cal = calibrateStereoFromImages(left, right, board, "opencv_sample", "left", "right",
                                       referenceConstraints());
  ASSERT_TRUE(cal) << cal.status().toString();
  const StereoCalibrationResult& r = cal->result;
  EXPECT_GE(cal->used_pairs.size(), 10u);
  EXPECT_EQ(r.views_used, cal->used_pairs.size());
  const CameraModel& L = r.rig.left;
  const CameraModel& R = r.rig.right;
  std::printf(
      "calibration: f_L %.3f f_R %.3f (ref %.3f), cL (%.2f %.2f) ref (%.2f %.2f), "
      "cR (%.2f %.2f) ref (%.2f %.2f), stereo RMS %.3f px, single %.3f / %.3f px, "
      "baseline %.4f m, pairs %zu\n",
      L.fx_px, R.fx_px, ref.f, L.cx_px, L.cy_px, ref.cx1, ref.cy1, R.cx_px, R.cy_px, ref.cx2,
      ref.cy2, r.rms_px, r.left_rms_px, r.right_rms_px, r.rig.baselineM(), cal->used_pairs.size());
  // Constraints hold.
  EXPECT_DOUBLE_EQ(L.fx_px, L.fy_px);
  EXPECT_DOUBLE_EQ(R.fx_px, R.fy_px);
  EXPECT_NEAR(L.fx_px, R.fx_px, 1e-9 * L.fx_px);
  EXPECT_EQ(L.distortion.p1, 0);
  EXPECT_EQ(L.distortion.p2, 0);
  EXPECT_EQ(L.distortion.k3, 0);
  EXPECT_EQ(R.distortion.p1, 0);
  EXPECT_EQ(R.distortion.k3, 0);
  // The published result, within 0.5 % (focal length) and 2 px (principal points).
  EXPECT_NEAR(L.fx_px, ref.f, 0.005 * ref.f);
  EXPECT_NEAR(R.fx_px, ref.f, 0.005 * ref.f);
  EXPECT_NEAR(L.cx_px, ref.cx1, 2.0);
  EXPECT_NEAR(L.cy_px, ref.cy1, 2.0);
  EXPECT_NEAR(R.cx_px, ref.cx2, 2.0);
  EXPECT_NEAR(R.cy_px, ref.cy2, 2.0);
  EXPECT_LT(r.rms_px, 1.0);
  EXPECT_GT(r.rig.baselineM(), 0);
  // The sample's cameras sit side by side: the right camera is along +x of the left one.
  EXPECT_GT(r.rig.T_L_R.translation().x(), 0);

  // Rectification: the same board corner lands on the same rectified row in both images.
  auto rect = computeRectification(r.rig);
  ASSERT_TRUE(rect) << rect.status().toString();
  auto toMat = [](const auto& m) {
    cv::Mat out(static_cast<int>(m.rows()), static_cast<int>(m.cols()), CV_64F);
    for (int i = 0; i < out.rows; ++i)
      for (int j = 0; j < out.cols; ++j) out.at<double>(i, j) = m(i, j);
    return out;
  };
  auto detL = detectChessboard(cv::imread(left[0].string(), cv::IMREAD_GRAYSCALE), board);
  auto detR = detectChessboard(cv::imread(right[0].string(), cv::IMREAD_GRAYSCALE), board);
  ASSERT_TRUE(detL && detR && detL->found && detR->found);
  std::vector<cv::Point2f> uL, uR;
  const cv::Mat K1 = (cv::Mat_<double>(3, 3) << L.fx_px, 0, L.cx_px, 0, L.fy_px, L.cy_px, 0, 0, 1);
  const cv::Mat K2 = (cv::Mat_<double>(3, 3) << R.fx_px, 0, R.cx_px, 0, R.fy_px, R.cy_px, 0, 0, 1);
  const cv::Mat D1 = (cv::Mat_<double>(5, 1) << L.distortion.k1, L.distortion.k2, 0, 0, 0);
  const cv::Mat D2 = (cv::Mat_<double>(5, 1) << R.distortion.k1, R.distortion.k2, 0, 0, 0);
  cv::undistortPoints(detL->corners_px, uL, K1, D1, toMat(rect->R1), toMat(rect->P1));
  cv::undistortPoints(detR->corners_px, uR, K2, D2, toMat(rect->R2), toMat(rect->P2));
  double max_dy = 0;
  for (std::size_t i = 0; i < uL.size(); ++i)
    max_dy = std::max(max_dy, static_cast<double>(std::abs(uL[i].y - uR[i].y)));
  std::printf("rectified row difference, pair 1: max %.3f px\n", max_dy);
  EXPECT_LT(max_dy, 1.5);
}

// Synthetic board views of a known camera.
struct SyntheticViews {
  std::vector<BoardView> left, right;
};

CameraModel knownCamera(const std::string& name) {
  CameraModel m;
  m.name = name;
  m.width_px = 640;
  m.height_px = 480;
  m.fx_px = 610;
  m.fy_px = 605;
  m.cx_px = 322;
  m.cy_px = 236;
  m.distortion = {-0.12, 0.05, 0.0008, -0.0005, 0};
  return m;
}

SyntheticViews synthesise(const CameraModel& cl, const CameraModel& cr,
                          const Eigen::Isometry3d& T_L_R, const ChessboardPattern& board,
                          int n_views) {
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> ang(-0.5, 0.5), off(-0.06, 0.06), depth(0.45, 0.8);
  SyntheticViews out;
  const std::vector<cv::Point3f> obj = board.objectPoints();
  const Eigen::Vector3d centre(0.5 * (board.cols - 1) * board.square_m,
                               0.5 * (board.rows - 1) * board.square_m, 0);
  const Eigen::Isometry3d T_R_L = T_L_R.inverse();
  while (static_cast<int>(out.left.size()) < n_views) {
    Eigen::Isometry3d T_L_B = Eigen::Isometry3d::Identity();
    T_L_B.linear() = (Eigen::AngleAxisd(ang(rng), Eigen::Vector3d::UnitX()) *
                      Eigen::AngleAxisd(ang(rng), Eigen::Vector3d::UnitY()) *
                      Eigen::AngleAxisd(0.3 * ang(rng), Eigen::Vector3d::UnitZ()))
                         .toRotationMatrix();
    T_L_B.translation() =
        Eigen::Vector3d(off(rng) + 0.03, off(rng), depth(rng)) - T_L_B.linear() * centre;
    BoardView l, r;
    bool inside = true;
    for (const auto& p : obj) {
      const Eigen::Vector3d p_L = T_L_B * Eigen::Vector3d(p.x, p.y, p.z);
      const Eigen::Vector3d p_R = T_R_L * p_L;
      const Eigen::Vector2d a = cl.project(p_L), b = cr.project(p_R);
      inside = inside && p_L.z() > 0 && p_R.z() > 0 && a.x() > 5 && a.y() > 5 && a.x() < 635 &&
               a.y() < 475 && b.x() > 5 && b.y() > 5 && b.x() < 635 && b.y() < 475;
      l.emplace_back(static_cast<float>(a.x()), static_cast<float>(a.y()));
      r.emplace_back(static_cast<float>(b.x()), static_cast<float>(b.y()));
    }
    if (!inside) continue;
    out.left.push_back(std::move(l));
    out.right.push_back(std::move(r));
  }
  return out;
}

TEST(Calibration, SyntheticSingleCameraRecoversIntrinsicsAndPoses) {
  const CameraModel truth = knownCamera("cam");
  ChessboardPattern board;
  board.cols = 9;
  board.rows = 6;
  board.square_m = 0.03;
  const SyntheticViews v =
      synthesise(truth, truth, Eigen::Isometry3d(Eigen::Translation3d(0.1, 0, 0)), board, 15);
  auto res = calibrateCamera(v.left, board, {640, 480}, "cam");
  ASSERT_TRUE(res) << res.status().toString();
  // Corners are float-rounded only, so the fit is near perfect.
  EXPECT_LT(res->rms_px, 1e-3);
  EXPECT_NEAR(res->model.fx_px, truth.fx_px, 0.05);
  EXPECT_NEAR(res->model.fy_px, truth.fy_px, 0.05);
  EXPECT_NEAR(res->model.cx_px, truth.cx_px, 0.05);
  EXPECT_NEAR(res->model.cy_px, truth.cy_px, 0.05);
  EXPECT_NEAR(res->model.distortion.k1, truth.distortion.k1, 1e-3);
  EXPECT_NEAR(res->model.distortion.p1, truth.distortion.p1, 1e-4);
  EXPECT_EQ(res->model.name, "cam");
  ASSERT_EQ(res->T_C_B.size(), 15u);
  ASSERT_EQ(res->per_view_rms_px.size(), 15u);

  // Constraints are honoured: fx = fy and zero tangential terms when asked.
  CalibrationOptions c;
  c.constraints.fix_aspect_ratio = true;
  c.constraints.zero_tangential = true;
  c.constraints.fix_k3 = true;
  auto constrained = calibrateCamera(v.left, board, {640, 480}, "cam", c);
  ASSERT_TRUE(constrained) << constrained.status().toString();
  EXPECT_DOUBLE_EQ(constrained->model.fx_px, constrained->model.fy_px);
  EXPECT_EQ(constrained->model.distortion.p1, 0);
  EXPECT_EQ(constrained->model.distortion.p2, 0);
  EXPECT_EQ(constrained->model.distortion.k3, 0);
  EXPECT_GT(constrained->rms_px, res->rms_px);  // the truth has fx != fy and tangential terms
}

TEST(Calibration, SyntheticStereoRecoversExtrinsicsAndRectifies) {
  const CameraModel cl = knownCamera("left");
  CameraModel cr = knownCamera("right");
  cr.fx_px = 600;
  cr.fy_px = 598;
  cr.cx_px = 318;
  Eigen::Isometry3d T_L_R = Eigen::Isometry3d::Identity();
  T_L_R.linear() =
      Eigen::AngleAxisd(0.05, Eigen::Vector3d(0.1, 1, 0.05).normalized()).toRotationMatrix();
  T_L_R.translation() = Eigen::Vector3d(0.12, 0.004, -0.002);
  ChessboardPattern board;
  board.square_m = 0.03;
  const SyntheticViews v = synthesise(cl, cr, T_L_R, board, 15);
  for (bool fixed : {true, false}) {
    StereoCalibrationOptions o;
    o.fix_intrinsics = fixed;
    auto res = calibrateStereo(v.left, v.right, board, {640, 480}, "rig", "left", "right", o);
    ASSERT_TRUE(res) << res.status().toString();
    EXPECT_LT(res->rms_px, 1e-3);
    EXPECT_LT((res->rig.T_L_R.translation() - T_L_R.translation()).norm(), 1e-4);
    EXPECT_LT(Eigen::AngleAxisd(res->rig.T_L_R.linear().transpose() * T_L_R.linear()).angle(),
              1e-4);
    EXPECT_NEAR(res->rig.right.fx_px, cr.fx_px, 0.1);
    EXPECT_EQ(res->rig.left.name, "left");
    EXPECT_EQ(res->rig.right.name, "right");
  }
  // Rectify the true rig: a point projects to one rectified row in both cameras, and Q
  // reprojects its disparity to the point's depth in the rectified left frame.
  StereoRig rig{"rig", cl, cr, T_L_R};
  auto rect = computeRectification(rig);
  ASSERT_TRUE(rect) << rect.status().toString();
  const Eigen::Vector3d p_L(0.05, -0.03, 1.2);
  const Eigen::Vector3d p_R = T_L_R.inverse() * p_L;
  const Eigen::Vector3d r1 = rect->P1 * (rect->R1 * p_L).homogeneous();
  // P2 projects points of the rectified *left* frame (its 4th column holds the baseline); the
  // right camera's own rectified frame sees the same pixel through P2's 3x3 part.
  const Eigen::Vector3d r2 = rect->P2 * (rect->R1 * p_L).homogeneous();
  const Eigen::Vector3d r2_own = rect->P2.leftCols<3>() * (rect->R2 * p_R);
  EXPECT_NEAR(r2.x() / r2.z(), r2_own.x() / r2_own.z(), 1e-6);
  EXPECT_NEAR(r2.y() / r2.z(), r2_own.y() / r2_own.z(), 1e-6);
  const double u1 = r1.x() / r1.z(), v1 = r1.y() / r1.z(), u2 = r2.x() / r2.z(),
               v2 = r2.y() / r2.z();
  EXPECT_NEAR(v1, v2, 1e-6);
  const Eigen::Vector4d X = rect->Q * Eigen::Vector4d(u1, v1, u1 - u2, 1);
  EXPECT_NEAR(X.z() / X.w(), (rect->R1 * p_L).z(), 1e-6);
  auto maps = computeRectificationMaps(rig, *rect);
  ASSERT_TRUE(maps) << maps.status().toString();
  EXPECT_EQ(maps->left_x.size(), cv::Size(640, 480));
  EXPECT_EQ(maps->right_y.type(), CV_32FC1);
}

TEST(Calibration, DetectsTheBoardIn8And16BitImages) {
  const cv::Mat grey = cv::imread((kCalibDir / "left01.jpg").string(), cv::IMREAD_GRAYSCALE);
  ASSERT_FALSE(grey.empty());
  ChessboardPattern board;
  auto d8 = detectChessboard(grey, board);
  ASSERT_TRUE(d8) << d8.status().toString();
  ASSERT_TRUE(d8->found);
  ASSERT_EQ(d8->corners_px.size(), 54u);
  // A 12-bit sensor stored as 16-bit: values 0..4095.
  cv::Mat g16;
  grey.convertTo(g16, CV_16U, 4095.0 / 255.0);
  auto d16 = detectChessboard(g16, board);
  ASSERT_TRUE(d16) << d16.status().toString();
  ASSERT_TRUE(d16->found);
  ASSERT_EQ(d16->corners_px.size(), 54u);
  double max_d = 0;
  for (std::size_t i = 0; i < 54; ++i)
    max_d = std::max(max_d, static_cast<double>(cv::norm(d8->corners_px[i] - d16->corners_px[i])));
  EXPECT_LT(max_d, 0.1);
}

TEST(Calibration, RejectsBadInput) {
  ChessboardPattern board;
  EXPECT_EQ(detectChessboard(cv::Mat(), board).status().field(), "image");
  auto none = detectChessboard(cv::Mat(120, 160, CV_8UC1, cv::Scalar(128)), board);
  ASSERT_TRUE(none) << none.status().toString();
  EXPECT_FALSE(none->found);
  EXPECT_TRUE(none->corners_px.empty());
  ChessboardPattern bad = board;
  bad.square_m = -1;
  EXPECT_EQ(bad.validate().field(), "pattern.square_m");
  EXPECT_EQ(calibrateCamera({}, board, {640, 480}, "x").status().field(), "views");
  std::vector<BoardView> short_views(3, BoardView(10));
  EXPECT_EQ(calibrateCamera(short_views, board, {640, 480}, "x").status().field(), "views[0]");
  StereoRig rig{"r", knownCamera("a"), knownCamera("b"), Eigen::Isometry3d::Identity()};
  EXPECT_FALSE(computeRectification(rig));  // zero baseline
  auto missing = calibrateStereoFromImages({"/nonexistent/l.png", "/nonexistent/l2.png"},
                                           {"/nonexistent/r.png", "/nonexistent/r2.png"}, board,
                                           "r", "a", "b");
  EXPECT_EQ(missing.status().field(), "/nonexistent/l.png");
}

TEST(Calibration, CalibrationFileRoundTrip) {
  const fs::path dir =
      fs::temp_directory_path() /
      ("adit_calib_test_" + std::to_string(::getpid()) + "_" +
       std::to_string(std::chrono::steady_clock::now().time_since_epoch().count()));
  fs::create_directories(dir);
  CalibrationFile f;
  f.cameras.push_back({knownCamera("left"), 8});
  f.cameras.push_back({knownCamera("right"), 16});
  StereoRigCalibration rig;
  rig.name = "rig0";
  rig.left_camera = "left";
  rig.right_camera = "right";
  rig.T_L_R =
      Eigen::Translation3d(0.1, 0.001, 0) * Eigen::AngleAxisd(0.01, Eigen::Vector3d::UnitY());
  f.rigs.push_back(rig);
  f.rms_px = {{"rig0", 0.1234567890123}};
  f.metadata = {{"images", "/some/dir"}};
  ASSERT_TRUE(writeCalibrationFile(dir / "calib.yml", f));
  auto back = readCalibrationFile(dir / "calib.yml");
  ASSERT_TRUE(back) << back.status().toString();
  ASSERT_EQ(back->cameras.size(), 2u);
  EXPECT_EQ(back->cameras[0].model.fx_px, f.cameras[0].model.fx_px);
  EXPECT_EQ(back->cameras[0].model.distortion.p1, f.cameras[0].model.distortion.p1);
  EXPECT_EQ(back->cameras[1].bit_depth, 16);
  ASSERT_EQ(back->rigs.size(), 1u);
  EXPECT_TRUE(back->rigs[0].T_L_R.matrix() == rig.T_L_R.matrix());
  ASSERT_TRUE(back->rigs[0].rectification.has_value());  // computed on write
  EXPECT_EQ(back->rms_px, f.rms_px);
  EXPECT_EQ(back->metadata, f.metadata);
  // A broken file is rejected naming the file and the field.
  {
    std::ifstream in(dir / "calib.yml");
    std::stringstream ss;
    ss << in.rdbuf();
    std::string text = ss.str();
    const std::size_t at = text.find("fx_px: ");
    ASSERT_NE(at, std::string::npos);
    text.insert(at + 7, "-");
    std::ofstream(dir / "broken.yml") << text;
  }
  auto broken = readCalibrationFile(dir / "broken.yml");
  ASSERT_FALSE(broken);
  EXPECT_EQ(broken.status().field(), "broken.yml: cameras[0].fx_px");
  EXPECT_EQ(readCalibrationFile(dir / "absent.yml").status().code(), StatusCode::kNotFound);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace adit::tracking
