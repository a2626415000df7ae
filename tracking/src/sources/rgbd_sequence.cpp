#include "adit/tracking/sources/rgbd_sequence.hpp"

#include <fstream>
#include <opencv2/core/persistence.hpp>
#include <opencv2/imgcodecs.hpp>
#include <sstream>

namespace adit::tracking {

namespace {

Status fileError(StatusCode code, const std::filesystem::path& path, const std::string& what) {
  return {code, what, path.string()};
}

}  // namespace

mapping::DepthImageView RgbdSequence::depthView(std::size_t k) const {
  mapping::DepthImageView v;
  v.depth_raw = frames[k].depth_raw.data();
  v.raw_per_m = raw_per_m;
  v.width_px = intrinsics.width_px;
  v.height_px = intrinsics.height_px;
  return v;
}

StatusOr<std::vector<Eigen::Matrix4d>> readRedwoodLogMatrices(const std::filesystem::path& path) {
  std::ifstream in(path);
  if (!in) return fileError(StatusCode::kNotFound, path, "cannot open pose log");
  std::vector<Eigen::Matrix4d> matrices;
  std::string line;
  int line_no = 0;
  while (std::getline(in, line)) {
    ++line_no;
    if (line.find_first_not_of(" \t\r") == std::string::npos) continue;  // blank line
    // Header "i j k", then four rows of four numbers.
    Eigen::Matrix4d m;
    for (int r = 0; r < 4; ++r) {
      if (!std::getline(in, line))
        return fileError(StatusCode::kDataLoss, path,
                         "truncated matrix after line " + std::to_string(line_no));
      ++line_no;
      std::istringstream row(line);
      for (int c = 0; c < 4; ++c)
        if (!(row >> m(r, c)))
          return fileError(StatusCode::kDataLoss, path,
                           "line " + std::to_string(line_no) + ": expected 4 numbers");
    }
    if (!m.allFinite() || (m.row(3) - Eigen::RowVector4d(0, 0, 0, 1)).cwiseAbs().maxCoeff() > 1e-6)
      return fileError(StatusCode::kDataLoss, path,
                       "line " + std::to_string(line_no) + ": not a rigid transform");
    matrices.push_back(m);
  }
  return matrices;
}

StatusOr<std::vector<Eigen::Isometry3d>> readRedwoodLog(const std::filesystem::path& path) {
  auto matrices = readRedwoodLogMatrices(path);
  if (!matrices) return matrices.status();
  std::vector<Eigen::Isometry3d> poses;
  for (std::size_t k = 0; k < matrices->size(); ++k) {
    const Eigen::Matrix4d& m = (*matrices)[k];
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    const Eigen::JacobiSVD<Eigen::Matrix3d> svd(m.topLeftCorner<3, 3>(),
                                                Eigen::ComputeFullU | Eigen::ComputeFullV);
    T.linear() = svd.matrixU() * svd.matrixV().transpose();
    if ((T.linear() - m.topLeftCorner<3, 3>()).cwiseAbs().maxCoeff() > 1e-3)
      return fileError(StatusCode::kDataLoss, path,
                       "matrix " + std::to_string(k) + ": rotation is not orthonormal");
    T.translation() = m.topRightCorner<3, 1>();
    poses.push_back(T);
  }
  return poses;
}

StatusOr<RgbdSequence> loadRgbdSequence(const std::filesystem::path& dir,
                                        const RgbdLoadOptions& options) {
  if (!(options.raw_per_m > 0)) return Status::invalidArgument("raw_per_m", "must be positive");
  RgbdSequence seq;
  seq.raw_per_m = options.raw_per_m;
  const auto intr_path = dir / options.intrinsics_file;
  try {
    cv::FileStorage fs(intr_path.string(), cv::FileStorage::READ | cv::FileStorage::FORMAT_JSON);
    if (!fs.isOpened())
      return fileError(StatusCode::kNotFound, intr_path, "cannot open intrinsics");
    const cv::FileNode k = fs["intrinsic_matrix"];
    if (fs["width"].empty() || fs["height"].empty() || k.size() != 9)
      return fileError(StatusCode::kDataLoss, intr_path,
                       "need width, height and a 9-element intrinsic_matrix");
    seq.intrinsics.width_px = static_cast<int>(fs["width"]);
    seq.intrinsics.height_px = static_cast<int>(fs["height"]);
    // Column-major 3x3: fx at 0, fy at 4, cx at 6, cy at 7.
    seq.intrinsics.fx_px = static_cast<double>(k[0]);
    seq.intrinsics.fy_px = static_cast<double>(k[4]);
    seq.intrinsics.cx_px = static_cast<double>(k[6]);
    seq.intrinsics.cy_px = static_cast<double>(k[7]);
  } catch (const cv::Exception& e) {
    return fileError(StatusCode::kDataLoss, intr_path,
                     std::string("cannot parse intrinsics: ") + e.what());
  }
  if (seq.intrinsics.width_px <= 0 || seq.intrinsics.height_px <= 0 ||
      !(seq.intrinsics.fx_px > 0) || !(seq.intrinsics.fy_px > 0))
    return fileError(StatusCode::kDataLoss, intr_path,
                     "image size and focal lengths must be positive");

  auto poses = readRedwoodLog(dir / options.pose_log);
  if (!poses) return poses.status();
  const auto match_path = dir / "rgbd.match";
  std::ifstream match(match_path);
  if (!match) return fileError(StatusCode::kNotFound, match_path, "cannot open frame list");
  std::string line;
  int line_no = 0;
  while (std::getline(match, line)) {
    ++line_no;
    std::istringstream ls(line);
    std::string depth_rel;
    if (!(ls >> depth_rel)) continue;
    const std::size_t k = seq.frames.size();
    if (k >= poses->size())
      return fileError(
          StatusCode::kDataLoss, dir / options.pose_log,
          "has " + std::to_string(poses->size()) + " poses but rgbd.match lists more frames");
    RgbdFrame f;
    f.depth_path = dir / depth_rel;
    const cv::Mat img = cv::imread(f.depth_path.string(), cv::IMREAD_UNCHANGED);
    if (img.empty())
      return fileError(StatusCode::kNotFound, f.depth_path, "cannot read depth image");
    if (img.type() != CV_16UC1 || img.cols != seq.intrinsics.width_px ||
        img.rows != seq.intrinsics.height_px)
      return fileError(
          StatusCode::kDataLoss, f.depth_path,
          "depth must be 16-bit single-channel of the intrinsics' size (rgbd.match line " +
              std::to_string(line_no) + ")");
    f.depth_raw.assign(img.begin<std::uint16_t>(), img.end<std::uint16_t>());
    f.T_W_C = (*poses)[k];
    seq.frames.push_back(std::move(f));
  }
  if (seq.frames.empty()) return fileError(StatusCode::kDataLoss, match_path, "lists no frames");
  return seq;
}

}  // namespace adit::tracking
