#include "cmd_calibrate.hpp"

#include <algorithm>
#include <cctype>
#include <cstdio>
#include <filesystem>
#include <string>
#include <vector>

#include "adit/tracking/calibration.hpp"
#include "adit/tracking/sources/dataset.hpp"

namespace adit::cli {

namespace {

namespace fs = std::filesystem;

struct CalibrateArgs {
  std::string images;
  std::string left_prefix = "left";
  std::string right_prefix = "right";
  bool mono = false;
  int cols = 9, rows = 6;
  double square_m = 0.025;
  bool same_focal = false, fix_aspect = false, zero_tangent = false, fix_k3 = false;
  bool fix_principal_point = false, fix_intrinsics = false;
  std::string rig_name = "rig0", left_name = "left", right_name = "right";
  int bit_depth = 8;
  std::string out;
};

int fail(int code, const Status& st) {
  std::fprintf(stderr, "adit calibrate: %s\n", st.toString().c_str());
  return code;
}

bool isImage(const fs::path& p) {
  std::string ext = p.extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  for (const char* e : {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"})
    if (ext == e) return true;
  return false;
}

void printCamera(const tracking::CameraModel& m) {
  std::printf(
      "  %s: %dx%d fx %.4f fy %.4f cx %.4f cy %.4f k1 %.6g k2 %.6g p1 %.6g p2 %.6g k3 %.6g\n",
      m.name.c_str(), m.width_px, m.height_px, m.fx_px, m.fy_px, m.cx_px, m.cy_px, m.distortion.k1,
      m.distortion.k2, m.distortion.p1, m.distortion.p2, m.distortion.k3);
}

int runCalibrate(const CalibrateArgs& a) {
  using namespace adit::tracking;
  if (a.bit_depth != 8 && a.bit_depth != 16)
    return fail(2, Status::invalidArgument("--bit-depth", "must be 8 or 16"));
  ChessboardPattern board{a.cols, a.rows, a.square_m};
  if (Status s = board.validate(); !s) return fail(2, s);
  // Image files in name order; a stereo pair is <left prefix>X and <right prefix>X.
  std::vector<fs::path> files;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(a.images, ec))
    if (e.is_regular_file() && isImage(e.path())) files.push_back(e.path());
  if (ec) return fail(2, Status(StatusCode::kNotFound, ec.message(), a.images));
  std::sort(files.begin(), files.end());
  CalibrationOptions intr;
  intr.constraints.fix_aspect_ratio = a.fix_aspect;
  intr.constraints.zero_tangential = a.zero_tangent;
  intr.constraints.fix_k3 = a.fix_k3;
  intr.constraints.fix_principal_point = a.fix_principal_point;
  CalibrationFile out;
  out.metadata = {{"images", fs::absolute(a.images).string()},
                  {"pattern", std::to_string(a.cols) + "x" + std::to_string(a.rows) +
                                  " inner corners, square " + std::to_string(a.square_m) + " m"}};
  if (a.mono) {
    std::vector<fs::path> imgs;
    for (const auto& f : files)
      if (f.filename().string().rfind(a.left_prefix, 0) == 0) imgs.push_back(f);
    std::printf("adit calibrate: %zu images\n", imgs.size());
    auto cal = calibrateCameraFromImages(imgs, board, a.left_name, intr);
    if (!cal)
      return fail(cal.status().code() == StatusCode::kFailedPrecondition ? 1 : 2, cal.status());
    std::printf("adit calibrate: board found in %zu of %zu images; RMS %.4f px\n",
                cal->used_images.size(), imgs.size(), cal->result.rms_px);
    printCamera(cal->result.model);
    out.cameras.push_back({cal->result.model, a.bit_depth});
    out.rms_px.emplace_back(a.left_name, cal->result.rms_px);
  } else {
    std::vector<fs::path> left, right;
    for (const auto& f : files) {
      const std::string name = f.filename().string();
      if (name.rfind(a.left_prefix, 0) != 0) continue;
      const fs::path r = f.parent_path() / (a.right_prefix + name.substr(a.left_prefix.size()));
      if (!fs::exists(r)) {
        std::fprintf(stderr, "adit calibrate: %s has no partner %s, skipped\n", name.c_str(),
                     r.filename().c_str());
        continue;
      }
      left.push_back(f);
      right.push_back(r);
    }
    std::printf("adit calibrate: %zu stereo pairs\n", left.size());
    StereoCalibrationOptions so;
    so.intrinsics = intr;
    so.same_focal_length = a.same_focal;
    so.fix_intrinsics = a.fix_intrinsics;
    auto cal =
        calibrateStereoFromImages(left, right, board, a.rig_name, a.left_name, a.right_name, so);
    if (!cal)
      return fail(cal.status().code() == StatusCode::kFailedPrecondition ? 1 : 2, cal.status());
    const StereoCalibrationResult& r = cal->result;
    std::printf("adit calibrate: board found in both images of %zu of %zu pairs\n",
                cal->used_pairs.size(), left.size());
    std::printf(
        "adit calibrate: stereo RMS %.4f px (single-camera %.4f / %.4f px), baseline %.5f m\n",
        r.rms_px, r.left_rms_px, r.right_rms_px, r.rig.baselineM());
    printCamera(r.rig.left);
    printCamera(r.rig.right);
    out.cameras.push_back({r.rig.left, a.bit_depth});
    out.cameras.push_back({r.rig.right, a.bit_depth});
    StereoRigCalibration rig;
    rig.name = a.rig_name;
    rig.left_camera = a.left_name;
    rig.right_camera = a.right_name;
    rig.T_L_R = r.rig.T_L_R;
    auto rect = computeRectification(r.rig);
    if (!rect) return fail(1, rect.status());
    rig.rectification = *rect;
    out.rigs.push_back(rig);
    out.rms_px.emplace_back(a.rig_name, r.rms_px);
    out.rms_px.emplace_back(a.left_name, r.left_rms_px);
    out.rms_px.emplace_back(a.right_name, r.right_rms_px);
  }
  if (Status s = writeCalibrationFile(a.out, out); !s) return fail(1, s);
  std::printf("adit calibrate: wrote %s\n", fs::absolute(a.out).c_str());
  return 0;
}

}  // namespace

void addCalibrateCommand(CLI::App& app, int& exit_code) {
  static CalibrateArgs args;  // lives as long as the app (one parse per process)
  auto* c = app.add_subcommand(
      "calibrate", "Calibrate a camera or a stereo rig from chessboard images; write the result");
  c->add_option("--images", args.images, "Directory of chessboard images")
      ->required()
      ->check(CLI::ExistingDirectory);
  c->add_option("--out", args.out, "Calibration file to write (YAML)")->required();
  c->add_option("--left-prefix", args.left_prefix,
                "Left images start with this (with --mono: the images to use)")
      ->capture_default_str();
  c->add_option("--right-prefix", args.right_prefix,
                "Right image of <left prefix>X is <right prefix>X")
      ->capture_default_str();
  c->add_flag("--mono", args.mono, "Calibrate one camera, not a stereo rig");
  c->add_option("--cols", args.cols, "Inner corners per chessboard row")->capture_default_str();
  c->add_option("--rows", args.rows, "Inner corners per chessboard column")->capture_default_str();
  c->add_option("--square", args.square_m, "Chessboard square size (m)")->capture_default_str();
  c->add_flag("--same-focal", args.same_focal, "One focal length for both cameras");
  c->add_flag("--fix-aspect", args.fix_aspect, "fx = fy");
  c->add_flag("--zero-tangent", args.zero_tangent, "No tangential distortion (p1 = p2 = 0)");
  c->add_flag("--fix-k3", args.fix_k3, "k3 = 0");
  c->add_flag("--fix-principal-point", args.fix_principal_point, "Principal point at the centre");
  c->add_flag("--fix-intrinsics", args.fix_intrinsics,
              "Stereo: keep the single-camera intrinsics, estimate only T_L_R");
  c->add_option("--rig-name", args.rig_name, "Rig name in the output")->capture_default_str();
  c->add_option("--left-name", args.left_name, "Left (or only) camera name")->capture_default_str();
  c->add_option("--right-name", args.right_name, "Right camera name")->capture_default_str();
  c->add_option("--bit-depth", args.bit_depth, "Bit depth the cameras record at (8 or 16)")
      ->capture_default_str();
  c->callback([&exit_code] { exit_code = runCalibrate(args); });
}

}  // namespace adit::cli
