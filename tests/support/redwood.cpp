#include "support/redwood.hpp"

#include <Eigen/SVD>
#include <algorithm>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <sstream>

namespace adit::test {

namespace {

Status dataLoss(const std::filesystem::path& path, const std::string& message) {
  return Status(StatusCode::kDataLoss, path.string() + ": " + message, path.string());
}

Status notFound(const std::filesystem::path& path) {
  return Status(StatusCode::kNotFound, "cannot open " + path.string(), path.string());
}

}  // namespace

StatusOr<std::vector<RedwoodLogEntry>> readRedwoodLog(const std::filesystem::path& path) {
  std::ifstream in(path);
  if (!in) return notFound(path);
  std::vector<RedwoodLogEntry> entries;
  std::string line;
  int line_no = 0;
  auto nextLine = [&]() {
    while (std::getline(in, line)) {
      ++line_no;
      if (line.find_first_not_of(" \t\r") != std::string::npos) return true;
    }
    return false;
  };
  while (nextLine()) {
    RedwoodLogEntry entry;
    {
      std::istringstream meta(line);
      if (!(meta >> entry.metadata[0] >> entry.metadata[1] >> entry.metadata[2]))
        return dataLoss(path, "line " + std::to_string(line_no) + ": expected three integers");
    }
    for (int row = 0; row < 4; ++row) {
      if (!nextLine())
        return dataLoss(path, "line " + std::to_string(line_no) + ": truncated matrix");
      std::istringstream values(line);
      for (int col = 0; col < 4; ++col) {
        if (!(values >> entry.T_W_C(row, col)))
          return dataLoss(path, "line " + std::to_string(line_no) + ": expected four numbers");
      }
    }
    entries.push_back(entry);
  }
  return entries;
}

StatusOr<mapping::PinholeIntrinsics> readRedwoodIntrinsics(const std::filesystem::path& path) {
  std::ifstream in(path);
  if (!in) return notFound(path);
  const nlohmann::json j = nlohmann::json::parse(in, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded()) return dataLoss(path, "not valid JSON");
  if (!j.contains("width") || !j.contains("height") || !j.contains("intrinsic_matrix"))
    return dataLoss(path, "needs width, height and intrinsic_matrix");
  const auto& m = j["intrinsic_matrix"];
  if (!j["width"].is_number_integer() || !j["height"].is_number_integer())
    return dataLoss(path, "width and height must be integers");
  if (!m.is_array() || m.size() != 9 ||
      !std::all_of(m.begin(), m.end(), [](const auto& v) { return v.is_number(); }))
    return dataLoss(path, "intrinsic_matrix must have 9 numbers");
  mapping::PinholeIntrinsics K;
  K.width_px = j["width"].get<int>();
  K.height_px = j["height"].get<int>();
  // Column-major 3x3 (Open3D writes Eigen's storage order): [fx 0 0, 0 fy 0, cx cy 1].
  K.fx_px = m[0].get<double>();
  K.fy_px = m[4].get<double>();
  K.cx_px = m[6].get<double>();
  K.cy_px = m[7].get<double>();
  return K;
}

Eigen::Isometry3d toIsometry(const Eigen::Matrix4d& T) {
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(T.topLeftCorner<3, 3>(),
                                              Eigen::ComputeFullU | Eigen::ComputeFullV);
  Eigen::Matrix3d R = svd.matrixU() * svd.matrixV().transpose();
  if (R.determinant() < 0) {
    Eigen::Matrix3d U = svd.matrixU();
    U.col(2) *= -1;
    R = U * svd.matrixV().transpose();
  }
  Eigen::Isometry3d out = Eigen::Isometry3d::Identity();
  out.linear() = R;
  out.translation() = T.topRightCorner<3, 1>();
  return out;
}

mapping::DepthImageView RedwoodSequence::depthView(std::size_t k) const {
  mapping::DepthImageView view;
  view.depth_raw = frames.at(k).depth_raw.data();
  view.raw_per_m = raw_per_m;
  view.width_px = intrinsics.width_px;
  view.height_px = intrinsics.height_px;
  return view;
}

StatusOr<RedwoodSequence> loadRedwood(const std::filesystem::path& dir,
                                      const RedwoodLoadOptions& options) {
  RedwoodSequence seq;
  seq.raw_per_m = options.raw_per_m;
  {
    auto K = readRedwoodIntrinsics(dir / "camera_primesense.json");
    if (!K) return K.status();
    seq.intrinsics = *K;
  }
  auto log = readRedwoodLog(dir / options.pose_log);
  if (!log) return log.status();

  const std::filesystem::path match_path = dir / "rgbd.match";
  std::ifstream match(match_path);
  if (!match) return notFound(match_path);
  std::string line;
  while (std::getline(match, line)) {
    std::istringstream fields(line);
    std::string depth_rel, color_rel;
    if (!(fields >> depth_rel)) continue;  // blank line
    fields >> color_rel;
    RedwoodFrame frame;
    frame.depth_path = dir / depth_rel;
    if (!color_rel.empty()) frame.color_path = dir / color_rel;
    seq.frames.push_back(std::move(frame));
  }
  if (seq.frames.empty()) return dataLoss(match_path, "lists no frames");
  if (log->size() < seq.frames.size())
    return dataLoss(dir / options.pose_log, "has " + std::to_string(log->size()) + " poses for " +
                                                std::to_string(seq.frames.size()) + " frames");

  const int W = seq.intrinsics.width_px, H = seq.intrinsics.height_px;
  for (std::size_t k = 0; k < seq.frames.size(); ++k) {
    RedwoodFrame& frame = seq.frames[k];
    frame.T_W_C = toIsometry((*log)[k].T_W_C);
    const cv::Mat depth = cv::imread(frame.depth_path.string(), cv::IMREAD_ANYDEPTH);
    if (depth.empty()) return notFound(frame.depth_path);
    if (depth.type() != CV_16UC1) return dataLoss(frame.depth_path, "is not 16-bit single-channel");
    if (depth.cols != W || depth.rows != H)
      return dataLoss(frame.depth_path, "size differs from the intrinsics");
    frame.depth_raw.resize(static_cast<std::size_t>(W) * static_cast<std::size_t>(H));
    for (int v = 0; v < H; ++v) {
      const auto* row = depth.ptr<std::uint16_t>(v);
      std::copy(row, row + W, frame.depth_raw.begin() + static_cast<std::ptrdiff_t>(v) * W);
    }
  }
  return seq;
}

}  // namespace adit::test
