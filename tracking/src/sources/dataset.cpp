#include "adit/tracking/sources/dataset.hpp"

#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <opencv2/core.hpp>
#include <opencv2/core/persistence.hpp>
#include <opencv2/imgcodecs.hpp>
#include <set>
#include <sstream>
#include <system_error>

namespace adit::tracking {

namespace fs = std::filesystem;

// ---------------------------------------------------------------------------------------------
// Small helpers: errors, names, numbers, files.
// ---------------------------------------------------------------------------------------------
namespace {

constexpr const char* kManifestFile = "manifest.yml";
constexpr const char* kPosesFile = "ground_truth/poses.csv";
constexpr const char* kFormatMagic = "adit-dataset";
constexpr const char* kIndexHeader = "frame_id,stamp_ns,file";
constexpr const char* kPosesHeader =
    "body,stamp_ns,T00,T01,T02,T03,T10,T11,T12,T13,T20,T21,T22,T23";

Status fieldError(const std::string& where, const std::string& message,
                  StatusCode code = StatusCode::kInvalidArgument) {
  return Status(code, message, where);
}

// "[A-Za-z0-9_.-]{1,64}", not "." or "..": safe as a directory name on every file system.
bool validName(std::string_view name) {
  if (name.empty() || name.size() > 64 || name == "." || name == "..") return false;
  return std::all_of(name.begin(), name.end(), [](char c) {
    return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '_' ||
           c == '.' || c == '-';
  });
}

// Free text that must survive a CSV field and a YAML scalar: no control characters, no comma.
bool validId(std::string_view id) {
  if (id.empty() || id.size() > 256) return false;
  return std::all_of(id.begin(), id.end(), [](char c) {
    return static_cast<unsigned char>(c) >= 0x20 && c != ',' && c != 0x7f;
  });
}

bool isRigid(const Eigen::Isometry3d& T) {
  const Eigen::Matrix3d R = T.linear();
  return T.matrix().allFinite() &&
         (R.transpose() * R - Eigen::Matrix3d::Identity()).norm() < 1e-6 && R.determinant() > 0 &&
         T.matrix().row(3) == Eigen::RowVector4d(0, 0, 0, 1);
}

std::string idx(const std::string& list, std::size_t i) {
  return list + "[" + std::to_string(i) + "]";
}

std::string formatDouble(double v) {
  char buf[40];
  std::snprintf(buf, sizeof buf, "%.17g", v);
  return buf;
}

template <class T>
bool parseNumber(std::string_view s, T& out) {
  if (s.empty()) return false;
  const char* first = s.data();
  const char* last = s.data() + s.size();
  if constexpr (std::is_floating_point_v<T>) {
    // from_chars does not take a leading '+'; %.17g never writes one, but people do.
    if (*first == '+') ++first;
  }
  const auto [ptr, ec] = std::from_chars(first, last, out);
  return ec == std::errc() && ptr == last;
}

std::vector<std::string_view> splitCsv(std::string_view line) {
  std::vector<std::string_view> out;
  std::size_t start = 0;
  while (true) {
    const std::size_t comma = line.find(',', start);
    if (comma == std::string_view::npos) {
      out.push_back(line.substr(start));
      break;
    }
    out.push_back(line.substr(start, comma - start));
    start = comma + 1;
  }
  return out;
}

Status errnoStatus(const fs::path& path, const std::string& what) {
  return Status(StatusCode::kInternal, what + ": " + std::strerror(errno), path.string());
}

Status writeAll(int fd, const void* data, std::size_t size, const fs::path& path) {
  const char* p = static_cast<const char*>(data);
  while (size > 0) {
    const ssize_t n = ::write(fd, p, size);
    if (n < 0) {
      if (errno == EINTR) continue;
      return errnoStatus(path, "write failed");
    }
    p += n;
    size -= static_cast<std::size_t>(n);
  }
  return Status::ok();
}

Status fsyncPath(const fs::path& path, bool directory) {
  const int fd = ::open(path.c_str(), directory ? (O_RDONLY | O_DIRECTORY) : O_RDONLY);
  if (fd < 0) return errnoStatus(path, "open for fsync failed");
  const int rc = ::fsync(fd);
  ::close(fd);
  if (rc != 0) return errnoStatus(path, "fsync failed");
  return Status::ok();
}

// Writes a whole file, optionally fsync'ed (not atomic: the caller publishes it later).
Status writeFile(const fs::path& path, const void* data, std::size_t size, bool sync) {
  const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) return errnoStatus(path, "cannot create");
  Status s = writeAll(fd, data, size, path);
  if (s && sync && ::fsync(fd) != 0) s = errnoStatus(path, "fsync failed");
  if (::close(fd) != 0 && s) s = errnoStatus(path, "close failed");
  return s;
}

// Atomic replace: write "<name>.tmp", fsync it, rename over the target, fsync the directory. A
// reader sees the old file or the new one, never a mix (POSIX rename).
Status writeFileAtomic(const fs::path& path, const std::string& content) {
  fs::path tmp = path;
  tmp += ".tmp";
  if (auto s = writeFile(tmp, content.data(), content.size(), /*sync=*/true); !s) return s;
  if (::rename(tmp.c_str(), path.c_str()) != 0) {
    const Status s = errnoStatus(path, "rename failed");
    ::unlink(tmp.c_str());
    return s;
  }
  return fsyncPath(path.parent_path().empty() ? fs::path(".") : path.parent_path(), true);
}

cv::Mat toMat(const Eigen::MatrixXd& m) {
  cv::Mat out(static_cast<int>(m.rows()), static_cast<int>(m.cols()), CV_64F);
  for (int r = 0; r < out.rows; ++r)
    for (int c = 0; c < out.cols; ++c) out.at<double>(r, c) = m(r, c);
  return out;
}

// ---------------------------------------------------------------------------------------------
// Manifest writing (cv::FileStorage YAML).
// ---------------------------------------------------------------------------------------------

void writeVec3(cv::FileStorage& fs, const char* key, const Eigen::Vector3d& v) {
  fs << key << "[:" << v.x() << v.y() << v.z() << "]";
}

void writeCamera(cv::FileStorage& fs, const CameraCalibration& c) {
  const CameraModel& m = c.model;
  fs << "{";
  fs << "name" << m.name << "width_px" << m.width_px << "height_px" << m.height_px << "bit_depth"
     << c.bit_depth;
  fs << "fx_px" << m.fx_px << "fy_px" << m.fy_px << "cx_px" << m.cx_px << "cy_px" << m.cy_px;
  fs << "distortion"
     << "{"
     << "k1" << m.distortion.k1 << "k2" << m.distortion.k2 << "p1" << m.distortion.p1 << "p2"
     << m.distortion.p2 << "k3" << m.distortion.k3 << "}";
  fs << "}";
}

void writeRectification(cv::FileStorage& fs, const StereoRectification& r) {
  fs << "rectification"
     << "{";
  fs << "width_px" << r.width_px << "height_px" << r.height_px << "alpha" << r.alpha;
  fs << "R1" << toMat(r.R1) << "R2" << toMat(r.R2) << "P1" << toMat(r.P1) << "P2" << toMat(r.P2)
     << "Q" << toMat(r.Q);
  fs << "}";
}

void writeRig(cv::FileStorage& fs, const StereoRigCalibration& r) {
  fs << "{";
  fs << "name" << r.name << "left_camera" << r.left_camera << "right_camera" << r.right_camera;
  fs << "T_L_R" << toMat(r.T_L_R.matrix());
  if (r.rectification) writeRectification(fs, *r.rectification);
  fs << "}";
}

void writePlane(cv::FileStorage& fs, const LaserPlane& p) {
  fs << "{"
     << "name" << p.name << "camera" << p.camera;
  writeVec3(fs, "normal_C", p.normal_C);
  fs << "d_m" << p.d_m << "}";
}

void writeStringList(cv::FileStorage& fs, const char* key, const std::vector<std::string>& v) {
  if (v.empty()) return;
  fs << key << "[:";
  for (const auto& s : v) fs << s;
  fs << "]";
}

void writeCameraList(cv::FileStorage& fs, const char* key,
                     const std::vector<CameraCalibration>& cams) {
  if (cams.empty()) return;
  fs << key << "[";
  for (const auto& c : cams) writeCamera(fs, c);
  fs << "]";
}
void writeRigList(cv::FileStorage& fs, const char* key,
                  const std::vector<StereoRigCalibration>& rigs) {
  if (rigs.empty()) return;
  fs << key << "[";
  for (const auto& r : rigs) writeRig(fs, r);
  fs << "]";
}
void writePlaneList(cv::FileStorage& fs, const char* key, const std::vector<LaserPlane>& planes) {
  if (planes.empty()) return;
  fs << key << "[";
  for (const auto& p : planes) writePlane(fs, p);
  fs << "]";
}
void writeMetadata(cv::FileStorage& fs,
                   const std::vector<std::pair<std::string, std::string>>& metadata) {
  if (metadata.empty()) return;
  fs << "metadata"
     << "[";
  for (const auto& [k, v] : metadata)
    fs << "{"
       << "key" << k << "value" << v << "}";
  fs << "]";
}

std::string manifestYaml(const DatasetManifest& m) {
  cv::FileStorage fs(kManifestFile, cv::FileStorage::WRITE | cv::FileStorage::MEMORY |
                                        cv::FileStorage::FORMAT_YAML);
  fs << "format" << kFormatMagic << "format_version" << m.format_version;
  if (!m.name.empty()) fs << "name" << m.name;
  if (!m.description.empty()) fs << "description" << m.description;
  writeCameraList(fs, "cameras", m.cameras);
  writeRigList(fs, "rigs", m.rigs);
  writePlaneList(fs, "laser_planes", m.laser_planes);
  if (!m.marker_bodies.empty()) {
    fs << "marker_bodies"
       << "[";
    for (const auto& b : m.marker_bodies) {
      fs << "{"
         << "name" << b.name << "marker_diameter_m" << b.marker_diameter_m;
      fs << "markers_B"
         << "[";
      for (const auto& p : b.markers_B) fs << "[:" << p.x() << p.y() << p.z() << "]";
      fs << "]"
         << "}";
    }
    fs << "]";
  }
  if (!m.sensors.empty()) {
    fs << "sensors"
       << "[";
    for (const auto& s : m.sensors) {
      fs << "{"
         << "name" << s.name << "kind" << sensorKindName(s.kind);
      if (!s.rig.empty()) fs << "rig" << s.rig;
      writeStringList(fs, "cameras", s.cameras);
      writeStringList(fs, "laser_planes", s.laser_planes);
      if (!s.marker_body.empty()) fs << "marker_body" << s.marker_body;
      fs << "T_S_L" << toMat(s.T_S_L.matrix()) << "T_S_B" << toMat(s.T_S_B.matrix());
      fs << "}";
    }
    fs << "]";
  }
  const GroundTruthInfo& gt = m.ground_truth;
  fs << "ground_truth"
     << "{";
  fs << "poses_file" << kPosesFile;
  if (!gt.control_points.empty()) {
    fs << "control_points"
       << "[";
    for (const auto& cp : gt.control_points) {
      fs << "{"
         << "id" << cp.id;
      writeVec3(fs, "p_W", cp.p_W);
      fs << "sigma_m" << cp.sigma_m << "}";
    }
    fs << "]";
  }
  if (gt.scene_mesh) {
    fs << "scene_mesh"
       << "{"
       << "path" << gt.scene_mesh->path << "metres_per_unit" << gt.scene_mesh->metres_per_unit
       << "T_W_M" << toMat(gt.scene_mesh->T_W_M.matrix()) << "}";
  }
  writeCameraList(fs, "true_cameras", gt.true_cameras);
  writeRigList(fs, "true_rigs", gt.true_rigs);
  writePlaneList(fs, "true_laser_planes", gt.true_laser_planes);
  fs << "}";
  writeMetadata(fs, m.metadata);
  return fs.releaseAndGetString();
}

// ---------------------------------------------------------------------------------------------
// Manifest reading. Every accessor names "<file>: <path>.<key>" in its error.
// ---------------------------------------------------------------------------------------------

class NodeReader {
 public:
  explicit NodeReader(std::string file) : file_(std::move(file)) {}

  std::string where(const std::string& path, const std::string& key) const {
    return file_ + ": " + (path.empty() ? key : path + "." + key);
  }

  Status str(const cv::FileNode& parent, const std::string& path, const std::string& key,
             std::string& out, bool required = true) const {
    const cv::FileNode n = parent[key];
    if (n.isNone()) {
      if (required) return fieldError(where(path, key), "missing");
      out.clear();
      return Status::ok();
    }
    if (!n.isString()) return fieldError(where(path, key), "must be a string");
    out = static_cast<std::string>(n);
    return Status::ok();
  }

  Status real(const cv::FileNode& parent, const std::string& path, const std::string& key,
              double& out, bool required = true) const {
    const cv::FileNode n = parent[key];
    if (n.isNone()) {
      if (required) return fieldError(where(path, key), "missing");
      return Status::ok();
    }
    if (!n.isReal() && !n.isInt()) return fieldError(where(path, key), "must be a number");
    out = static_cast<double>(n);
    if (!std::isfinite(out)) return fieldError(where(path, key), "must be finite");
    return Status::ok();
  }

  Status integer(const cv::FileNode& parent, const std::string& path, const std::string& key,
                 int& out) const {
    const cv::FileNode n = parent[key];
    if (n.isNone()) return fieldError(where(path, key), "missing");
    if (!n.isInt()) return fieldError(where(path, key), "must be an integer");
    out = static_cast<int>(n);
    return Status::ok();
  }

  Status vec3(const cv::FileNode& parent, const std::string& path, const std::string& key,
              Eigen::Vector3d& out) const {
    return vec3Node(parent[key], where(path, key), out);
  }

  Status vec3Node(const cv::FileNode& n, const std::string& at, Eigen::Vector3d& out) const {
    if (n.isNone()) return fieldError(at, "missing");
    if (!n.isSeq() || n.size() != 3) return fieldError(at, "must be a list of 3 numbers");
    for (int i = 0; i < 3; ++i) {
      const cv::FileNode e = n[i];
      if (!e.isReal() && !e.isInt()) return fieldError(at, "must be a list of 3 numbers");
      out[i] = static_cast<double>(e);
    }
    if (!out.allFinite()) return fieldError(at, "must be finite");
    return Status::ok();
  }

  Status matrix(const cv::FileNode& parent, const std::string& path, const std::string& key,
                int rows, int cols, Eigen::MatrixXd& out) const {
    const cv::FileNode n = parent[key];
    const std::string at = where(path, key);
    if (n.isNone()) return fieldError(at, "missing");
    cv::Mat m;
    try {
      n >> m;
    } catch (const cv::Exception&) {
      return fieldError(at, "must be an opencv-matrix");
    }
    if (m.empty() || !n.isMap()) return fieldError(at, "must be an opencv-matrix");
    if (m.rows != rows || m.cols != cols || m.channels() != 1)
      return fieldError(at, "must be " + std::to_string(rows) + "x" + std::to_string(cols) +
                                ", is " + std::to_string(m.rows) + "x" + std::to_string(m.cols));
    m.convertTo(m, CV_64F);
    out.resize(rows, cols);
    for (int r = 0; r < rows; ++r)
      for (int c = 0; c < cols; ++c) out(r, c) = m.at<double>(r, c);
    if (!out.allFinite()) return fieldError(at, "must be finite");
    return Status::ok();
  }

  Status rigid(const cv::FileNode& parent, const std::string& path, const std::string& key,
               Eigen::Isometry3d& out, bool required = true) const {
    if (parent[key].isNone() && !required) return Status::ok();
    Eigen::MatrixXd m;
    if (auto s = matrix(parent, path, key, 4, 4, m); !s) return s;
    out.matrix() = m;
    if (!isRigid(out)) return fieldError(where(path, key), "must be a rigid transform");
    return Status::ok();
  }

  // A list node (absent = empty when !required).
  Status list(const cv::FileNode& parent, const std::string& path, const std::string& key,
              cv::FileNode& out, bool required = false) const {
    out = parent[key];
    if (out.isNone()) {
      if (required) return fieldError(where(path, key), "missing");
      return Status::ok();
    }
    if (!out.isSeq()) return fieldError(where(path, key), "must be a list");
    return Status::ok();
  }

  Status stringList(const cv::FileNode& parent, const std::string& path, const std::string& key,
                    std::vector<std::string>& out) const {
    cv::FileNode n;
    if (auto s = list(parent, path, key, n); !s) return s;
    out.clear();
    if (n.isNone()) return Status::ok();
    for (int i = 0; i < static_cast<int>(n.size()); ++i) {
      if (!n[i].isString())
        return fieldError(where(path, key) + "[" + std::to_string(i) + "]", "must be a string");
      out.push_back(static_cast<std::string>(n[i]));
    }
    return Status::ok();
  }

  const std::string& file() const { return file_; }

 private:
  std::string file_;
};

#define ADIT_RETURN_IF_ERROR(expr)          \
  do {                                      \
    if (Status _s = (expr); !_s) return _s; \
  } while (0)

Status parseCamera(const NodeReader& r, const cv::FileNode& n, const std::string& path,
                   CameraCalibration& c) {
  if (!n.isMap()) return fieldError(r.file() + ": " + path, "must be a map");
  CameraModel& m = c.model;
  ADIT_RETURN_IF_ERROR(r.str(n, path, "name", m.name));
  ADIT_RETURN_IF_ERROR(r.integer(n, path, "width_px", m.width_px));
  ADIT_RETURN_IF_ERROR(r.integer(n, path, "height_px", m.height_px));
  ADIT_RETURN_IF_ERROR(r.integer(n, path, "bit_depth", c.bit_depth));
  ADIT_RETURN_IF_ERROR(r.real(n, path, "fx_px", m.fx_px));
  ADIT_RETURN_IF_ERROR(r.real(n, path, "fy_px", m.fy_px));
  ADIT_RETURN_IF_ERROR(r.real(n, path, "cx_px", m.cx_px));
  ADIT_RETURN_IF_ERROR(r.real(n, path, "cy_px", m.cy_px));
  const cv::FileNode d = n["distortion"];
  const std::string dpath = path + ".distortion";
  if (d.isNone()) return fieldError(r.where(path, "distortion"), "missing");
  if (!d.isMap()) return fieldError(r.where(path, "distortion"), "must be a map");
  ADIT_RETURN_IF_ERROR(r.real(d, dpath, "k1", m.distortion.k1));
  ADIT_RETURN_IF_ERROR(r.real(d, dpath, "k2", m.distortion.k2));
  ADIT_RETURN_IF_ERROR(r.real(d, dpath, "p1", m.distortion.p1));
  ADIT_RETURN_IF_ERROR(r.real(d, dpath, "p2", m.distortion.p2));
  ADIT_RETURN_IF_ERROR(r.real(d, dpath, "k3", m.distortion.k3));
  return Status::ok();
}

Status parseRig(const NodeReader& r, const cv::FileNode& n, const std::string& path,
                StereoRigCalibration& rig) {
  if (!n.isMap()) return fieldError(r.file() + ": " + path, "must be a map");
  ADIT_RETURN_IF_ERROR(r.str(n, path, "name", rig.name));
  ADIT_RETURN_IF_ERROR(r.str(n, path, "left_camera", rig.left_camera));
  ADIT_RETURN_IF_ERROR(r.str(n, path, "right_camera", rig.right_camera));
  ADIT_RETURN_IF_ERROR(r.rigid(n, path, "T_L_R", rig.T_L_R));
  const cv::FileNode rn = n["rectification"];
  if (!rn.isNone()) {
    const std::string rp = path + ".rectification";
    if (!rn.isMap()) return fieldError(r.where(path, "rectification"), "must be a map");
    StereoRectification rect;
    ADIT_RETURN_IF_ERROR(r.integer(rn, rp, "width_px", rect.width_px));
    ADIT_RETURN_IF_ERROR(r.integer(rn, rp, "height_px", rect.height_px));
    ADIT_RETURN_IF_ERROR(r.real(rn, rp, "alpha", rect.alpha));
    Eigen::MatrixXd m;
    ADIT_RETURN_IF_ERROR(r.matrix(rn, rp, "R1", 3, 3, m));
    rect.R1 = m;
    ADIT_RETURN_IF_ERROR(r.matrix(rn, rp, "R2", 3, 3, m));
    rect.R2 = m;
    ADIT_RETURN_IF_ERROR(r.matrix(rn, rp, "P1", 3, 4, m));
    rect.P1 = m;
    ADIT_RETURN_IF_ERROR(r.matrix(rn, rp, "P2", 3, 4, m));
    rect.P2 = m;
    ADIT_RETURN_IF_ERROR(r.matrix(rn, rp, "Q", 4, 4, m));
    rect.Q = m;
    rig.rectification = rect;
  }
  return Status::ok();
}

Status parsePlane(const NodeReader& r, const cv::FileNode& n, const std::string& path,
                  LaserPlane& p) {
  if (!n.isMap()) return fieldError(r.file() + ": " + path, "must be a map");
  ADIT_RETURN_IF_ERROR(r.str(n, path, "name", p.name));
  ADIT_RETURN_IF_ERROR(r.str(n, path, "camera", p.camera));
  ADIT_RETURN_IF_ERROR(r.vec3(n, path, "normal_C", p.normal_C));
  ADIT_RETURN_IF_ERROR(r.real(n, path, "d_m", p.d_m));
  return Status::ok();
}

template <class T, class F>
Status parseList(const NodeReader& r, const cv::FileNode& parent, const std::string& parent_path,
                 const std::string& key, std::vector<T>& out, F&& parse_one) {
  cv::FileNode n;
  ADIT_RETURN_IF_ERROR(r.list(parent, parent_path, key, n));
  out.clear();
  if (n.isNone()) return Status::ok();
  const std::string base = parent_path.empty() ? key : parent_path + "." + key;
  for (int i = 0; i < static_cast<int>(n.size()); ++i) {
    T item;
    ADIT_RETURN_IF_ERROR(parse_one(r, n[i], idx(base, static_cast<std::size_t>(i)), item));
    out.push_back(std::move(item));
  }
  return Status::ok();
}

Status parseMetadata(const NodeReader& r, const cv::FileNode& root,
                     std::vector<std::pair<std::string, std::string>>& out) {
  cv::FileNode n;
  ADIT_RETURN_IF_ERROR(r.list(root, "", "metadata", n));
  out.clear();
  if (n.isNone()) return Status::ok();
  for (int i = 0; i < static_cast<int>(n.size()); ++i) {
    const std::string path = idx("metadata", static_cast<std::size_t>(i));
    if (!n[i].isMap()) return fieldError(r.file() + ": " + path, "must be a map");
    std::pair<std::string, std::string> kv;
    ADIT_RETURN_IF_ERROR(r.str(n[i], path, "key", kv.first));
    ADIT_RETURN_IF_ERROR(r.str(n[i], path, "value", kv.second));
    out.push_back(std::move(kv));
  }
  return Status::ok();
}

Status parseManifest(const cv::FileNode& root, DatasetManifest& m) {
  const NodeReader r(kManifestFile);
  std::string magic;
  ADIT_RETURN_IF_ERROR(r.str(root, "", "format", magic));
  if (magic != kFormatMagic)
    return fieldError(r.where("", "format"), "must be \"" + std::string(kFormatMagic) + "\"");
  ADIT_RETURN_IF_ERROR(r.integer(root, "", "format_version", m.format_version));
  if (m.format_version != kDatasetFormatVersion)
    return fieldError(r.where("", "format_version"),
                      "unsupported version " + std::to_string(m.format_version) +
                          " (this reader supports " + std::to_string(kDatasetFormatVersion) + ")",
                      StatusCode::kFailedPrecondition);
  ADIT_RETURN_IF_ERROR(r.str(root, "", "name", m.name, false));
  ADIT_RETURN_IF_ERROR(r.str(root, "", "description", m.description, false));
  cv::FileNode cams;
  ADIT_RETURN_IF_ERROR(r.list(root, "", "cameras", cams, /*required=*/true));
  ADIT_RETURN_IF_ERROR(parseList(r, root, "", "cameras", m.cameras, parseCamera));
  ADIT_RETURN_IF_ERROR(parseList(r, root, "", "rigs", m.rigs, parseRig));
  ADIT_RETURN_IF_ERROR(parseList(r, root, "", "laser_planes", m.laser_planes, parsePlane));
  ADIT_RETURN_IF_ERROR(parseList(
      r, root, "", "marker_bodies", m.marker_bodies,
      [](const NodeReader& rd, const cv::FileNode& n, const std::string& path, MarkerBody& b) {
        if (!n.isMap()) return fieldError(rd.file() + ": " + path, "must be a map");
        ADIT_RETURN_IF_ERROR(rd.str(n, path, "name", b.name));
        ADIT_RETURN_IF_ERROR(rd.real(n, path, "marker_diameter_m", b.marker_diameter_m, false));
        cv::FileNode pts;
        ADIT_RETURN_IF_ERROR(rd.list(n, path, "markers_B", pts, true));
        for (int i = 0; i < static_cast<int>(pts.size()); ++i) {
          Eigen::Vector3d p;
          ADIT_RETURN_IF_ERROR(rd.vec3Node(
              pts[i], rd.where(path, idx("markers_B", static_cast<std::size_t>(i))), p));
          b.markers_B.push_back(p);
        }
        return Status::ok();
      }));
  ADIT_RETURN_IF_ERROR(parseList(
      r, root, "", "sensors", m.sensors,
      [](const NodeReader& rd, const cv::FileNode& n, const std::string& path,
         SensorDescription& s) {
        if (!n.isMap()) return fieldError(rd.file() + ": " + path, "must be a map");
        ADIT_RETURN_IF_ERROR(rd.str(n, path, "name", s.name));
        std::string kind;
        ADIT_RETURN_IF_ERROR(rd.str(n, path, "kind", kind));
        const auto k = parseSensorKind(kind);
        if (!k)
          return fieldError(
              rd.where(path, "kind"),
              "unknown kind \"" + kind + "\" (stereo_tracker, line_scanner, stereo_depth, camera)");
        s.kind = *k;
        ADIT_RETURN_IF_ERROR(rd.str(n, path, "rig", s.rig, false));
        ADIT_RETURN_IF_ERROR(rd.stringList(n, path, "cameras", s.cameras));
        ADIT_RETURN_IF_ERROR(rd.stringList(n, path, "laser_planes", s.laser_planes));
        ADIT_RETURN_IF_ERROR(rd.str(n, path, "marker_body", s.marker_body, false));
        ADIT_RETURN_IF_ERROR(rd.rigid(n, path, "T_S_L", s.T_S_L, false));
        ADIT_RETURN_IF_ERROR(rd.rigid(n, path, "T_S_B", s.T_S_B, false));
        return Status::ok();
      }));
  const cv::FileNode gt = root["ground_truth"];
  if (!gt.isNone()) {
    if (!gt.isMap()) return fieldError(r.where("", "ground_truth"), "must be a map");
    GroundTruthInfo& g = m.ground_truth;
    std::string poses_file;
    ADIT_RETURN_IF_ERROR(r.str(gt, "ground_truth", "poses_file", poses_file, false));
    if (!poses_file.empty() && poses_file != kPosesFile)
      return fieldError(r.where("ground_truth", "poses_file"),
                        "must be \"" + std::string(kPosesFile) + "\" in version 1");
    ADIT_RETURN_IF_ERROR(parseList(
        r, gt, "ground_truth", "control_points", g.control_points,
        [](const NodeReader& rd, const cv::FileNode& n, const std::string& path, ControlPoint& cp) {
          if (!n.isMap()) return fieldError(rd.file() + ": " + path, "must be a map");
          ADIT_RETURN_IF_ERROR(rd.str(n, path, "id", cp.id));
          ADIT_RETURN_IF_ERROR(rd.vec3(n, path, "p_W", cp.p_W));
          ADIT_RETURN_IF_ERROR(rd.real(n, path, "sigma_m", cp.sigma_m, false));
          return Status::ok();
        }));
    const cv::FileNode mesh = gt["scene_mesh"];
    if (!mesh.isNone()) {
      const std::string mp = "ground_truth.scene_mesh";
      if (!mesh.isMap()) return fieldError(r.where("ground_truth", "scene_mesh"), "must be a map");
      SceneMeshReference ref;
      ADIT_RETURN_IF_ERROR(r.str(mesh, mp, "path", ref.path));
      ADIT_RETURN_IF_ERROR(r.real(mesh, mp, "metres_per_unit", ref.metres_per_unit));
      ADIT_RETURN_IF_ERROR(r.rigid(mesh, mp, "T_W_M", ref.T_W_M, false));
      g.scene_mesh = ref;
    }
    ADIT_RETURN_IF_ERROR(
        parseList(r, gt, "ground_truth", "true_cameras", g.true_cameras, parseCamera));
    ADIT_RETURN_IF_ERROR(parseList(r, gt, "ground_truth", "true_rigs", g.true_rigs, parseRig));
    ADIT_RETURN_IF_ERROR(
        parseList(r, gt, "ground_truth", "true_laser_planes", g.true_laser_planes, parsePlane));
  }
  return parseMetadata(r, root, m.metadata);
}

// Validation shared by the manifest and stand-alone calibration files.
Status validateCamera(const std::string& file, const std::string& path,
                      const CameraCalibration& c) {
  if (!validName(c.model.name))
    return fieldError(file + ": " + path + ".name",
                      "\"" + c.model.name + "\" is not a valid name ([A-Za-z0-9_.-]{1,64})");
  CameraModel unnamed = c.model;
  unnamed.name.clear();
  if (Status s = unnamed.validate(); !s)
    return fieldError(file + ": " + path + "." + s.field(), s.message());
  if (c.bit_depth != 8 && c.bit_depth != 16)
    return fieldError(file + ": " + path + ".bit_depth", "must be 8 or 16");
  return Status::ok();
}

Status validateRectification(const std::string& where, const StereoRectification& r,
                             const CameraModel& left) {
  if (Status s = r.validate(); !s) return fieldError(where + "." + s.field(), s.message());
  if (r.width_px != left.width_px || r.height_px != left.height_px)
    return fieldError(where + ".width_px", "must match the cameras' size");
  return Status::ok();
}

// `cameras` resolves the rig's camera names.
Status validateRig(const std::string& file, const std::string& path, const StereoRigCalibration& r,
                   const std::vector<CameraCalibration>& cameras) {
  const std::string at = file + ": " + path;
  if (!validName(r.name))
    return fieldError(at + ".name",
                      "\"" + r.name + "\" is not a valid name ([A-Za-z0-9_.-]{1,64})");
  auto find = [&](const std::string& n) -> const CameraCalibration* {
    for (const auto& c : cameras)
      if (c.model.name == n) return &c;
    return nullptr;
  };
  const CameraCalibration* left = find(r.left_camera);
  if (!left) return fieldError(at + ".left_camera", "unknown camera \"" + r.left_camera + "\"");
  const CameraCalibration* right = find(r.right_camera);
  if (!right) return fieldError(at + ".right_camera", "unknown camera \"" + r.right_camera + "\"");
  if (left == right) return fieldError(at + ".right_camera", "must differ from left_camera");
  if (left->model.width_px != right->model.width_px ||
      left->model.height_px != right->model.height_px)
    return fieldError(at + ".right_camera", "must have the left camera's image size");
  if (!isRigid(r.T_L_R)) return fieldError(at + ".T_L_R", "must be a rigid transform");
  if (!(r.T_L_R.translation().norm() > 0))
    return fieldError(at + ".T_L_R", "baseline must be positive");
  if (r.rectification)
    ADIT_RETURN_IF_ERROR(
        validateRectification(at + ".rectification", *r.rectification, left->model));
  return Status::ok();
}

Status validatePlane(const std::string& file, const std::string& path, const LaserPlane& p,
                     const std::vector<CameraCalibration>& cameras) {
  const std::string at = file + ": " + path;
  if (!validName(p.name)) return fieldError(at + ".name", "\"" + p.name + "\" is not a valid name");
  if (std::none_of(cameras.begin(), cameras.end(),
                   [&](const CameraCalibration& c) { return c.model.name == p.camera; }))
    return fieldError(at + ".camera", "unknown camera \"" + p.camera + "\"");
  if (!p.normal_C.allFinite() || std::abs(p.normal_C.norm() - 1.0) > 1e-9)
    return fieldError(at + ".normal_C", "must be a finite unit vector");
  if (!std::isfinite(p.d_m)) return fieldError(at + ".d_m", "must be finite");
  return Status::ok();
}

template <class T, class Name>
Status checkUnique(const std::string& file, const std::string& list, const std::vector<T>& v,
                   Name&& name) {
  std::set<std::string> seen;
  for (std::size_t i = 0; i < v.size(); ++i)
    if (!seen.insert(name(v[i])).second)
      return fieldError(file + ": " + idx(list, i) + ".name",
                        "duplicate name \"" + name(v[i]) + "\"");
  return Status::ok();
}

Status validateCalibrationLists(const std::string& file, const std::string& prefix,
                                const std::vector<CameraCalibration>& cameras,
                                const std::vector<StereoRigCalibration>& rigs) {
  for (std::size_t i = 0; i < cameras.size(); ++i)
    ADIT_RETURN_IF_ERROR(validateCamera(file, idx(prefix + "cameras", i), cameras[i]));
  ADIT_RETURN_IF_ERROR(checkUnique(file, prefix + "cameras", cameras,
                                   [](const CameraCalibration& c) { return c.model.name; }));
  for (std::size_t i = 0; i < rigs.size(); ++i)
    ADIT_RETURN_IF_ERROR(validateRig(file, idx(prefix + "rigs", i), rigs[i], cameras));
  ADIT_RETURN_IF_ERROR(checkUnique(file, prefix + "rigs", rigs,
                                   [](const StereoRigCalibration& r) { return r.name; }));
  return Status::ok();
}

// The manifest's cameras with the true models substituted where ground truth gives them.
std::vector<CameraCalibration> trueCameras(const DatasetManifest& m) {
  std::vector<CameraCalibration> out = m.cameras;
  for (const auto& t : m.ground_truth.true_cameras)
    for (auto& c : out)
      if (c.model.name == t.model.name) c = t;
  return out;
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Model.
// ---------------------------------------------------------------------------------------------

const char* sensorKindName(SensorKind kind) {
  switch (kind) {
    case SensorKind::kStereoTracker:
      return "stereo_tracker";
    case SensorKind::kLineScanner:
      return "line_scanner";
    case SensorKind::kStereoDepth:
      return "stereo_depth";
    case SensorKind::kCamera:
      return "camera";
  }
  return "camera";
}

std::optional<SensorKind> parseSensorKind(std::string_view name) {
  for (SensorKind k : {SensorKind::kStereoTracker, SensorKind::kLineScanner,
                       SensorKind::kStereoDepth, SensorKind::kCamera})
    if (name == sensorKindName(k)) return k;
  return std::nullopt;
}

Status DatasetManifest::validate() const {
  const std::string f = kManifestFile;
  if (format_version != kDatasetFormatVersion)
    return fieldError(f + ": format_version",
                      "unsupported version " + std::to_string(format_version) +
                          " (this code supports " + std::to_string(kDatasetFormatVersion) + ")",
                      StatusCode::kFailedPrecondition);
  if (cameras.empty()) return fieldError(f + ": cameras", "at least one camera is required");
  ADIT_RETURN_IF_ERROR(validateCalibrationLists(f, "", cameras, rigs));
  for (std::size_t i = 0; i < laser_planes.size(); ++i)
    ADIT_RETURN_IF_ERROR(validatePlane(f, idx("laser_planes", i), laser_planes[i], cameras));
  ADIT_RETURN_IF_ERROR(
      checkUnique(f, "laser_planes", laser_planes, [](const LaserPlane& p) { return p.name; }));
  for (std::size_t i = 0; i < marker_bodies.size(); ++i) {
    const MarkerBody& b = marker_bodies[i];
    const std::string at = f + ": " + idx("marker_bodies", i);
    if (!validName(b.name))
      return fieldError(at + ".name", "\"" + b.name + "\" is not a valid name");
    if (b.markers_B.empty())
      return fieldError(at + ".markers_B", "at least one marker is required");
    for (std::size_t k = 0; k < b.markers_B.size(); ++k)
      if (!b.markers_B[k].allFinite())
        return fieldError(at + "." + idx("markers_B", k), "must be finite");
    if (!std::isfinite(b.marker_diameter_m) || b.marker_diameter_m < 0)
      return fieldError(at + ".marker_diameter_m", "must be finite and >= 0");
  }
  ADIT_RETURN_IF_ERROR(
      checkUnique(f, "marker_bodies", marker_bodies, [](const MarkerBody& b) { return b.name; }));
  std::set<std::string> body_names;
  for (const auto& r : rigs) body_names.insert(r.name);
  for (std::size_t i = 0; i < sensors.size(); ++i) {
    const SensorDescription& s = sensors[i];
    const std::string at = f + ": " + idx("sensors", i);
    if (!validName(s.name))
      return fieldError(at + ".name", "\"" + s.name + "\" is not a valid name");
    if (!body_names.insert(s.name).second)
      return fieldError(at + ".name", "\"" + s.name + "\" is already the name of a rig or sensor");
    if (!s.rig.empty() && !findRig(s.rig))
      return fieldError(at + ".rig", "unknown rig \"" + s.rig + "\"");
    for (std::size_t k = 0; k < s.cameras.size(); ++k)
      if (!findCamera(s.cameras[k]))
        return fieldError(at + "." + idx("cameras", k), "unknown camera \"" + s.cameras[k] + "\"");
    for (std::size_t k = 0; k < s.laser_planes.size(); ++k)
      if (!findLaserPlane(s.laser_planes[k]))
        return fieldError(at + "." + idx("laser_planes", k),
                          "unknown laser plane \"" + s.laser_planes[k] + "\"");
    if (!s.marker_body.empty() && !findMarkerBody(s.marker_body))
      return fieldError(at + ".marker_body", "unknown marker body \"" + s.marker_body + "\"");
    if (!isRigid(s.T_S_L)) return fieldError(at + ".T_S_L", "must be a rigid transform");
    if (!isRigid(s.T_S_B)) return fieldError(at + ".T_S_B", "must be a rigid transform");
  }
  const GroundTruthInfo& g = ground_truth;
  std::set<std::string> ids;
  for (std::size_t i = 0; i < g.control_points.size(); ++i) {
    const ControlPoint& cp = g.control_points[i];
    const std::string at = f + ": " + idx("ground_truth.control_points", i);
    if (!validId(cp.id)) return fieldError(at + ".id", "must be non-empty text without commas");
    if (!ids.insert(cp.id).second) return fieldError(at + ".id", "duplicate id \"" + cp.id + "\"");
    if (!cp.p_W.allFinite()) return fieldError(at + ".p_W", "must be finite");
    if (!std::isfinite(cp.sigma_m) || cp.sigma_m < 0)
      return fieldError(at + ".sigma_m", "must be finite and >= 0");
  }
  if (g.scene_mesh) {
    const std::string at = f + ": ground_truth.scene_mesh";
    if (g.scene_mesh->path.empty()) return fieldError(at + ".path", "must not be empty");
    if (!std::isfinite(g.scene_mesh->metres_per_unit) || !(g.scene_mesh->metres_per_unit > 0))
      return fieldError(at + ".metres_per_unit", "must be positive");
    if (!isRigid(g.scene_mesh->T_W_M))
      return fieldError(at + ".T_W_M", "must be a rigid transform");
  }
  for (std::size_t i = 0; i < g.true_cameras.size(); ++i) {
    ADIT_RETURN_IF_ERROR(validateCamera(f, idx("ground_truth.true_cameras", i), g.true_cameras[i]));
    if (!findCamera(g.true_cameras[i].model.name))
      return fieldError(f + ": " + idx("ground_truth.true_cameras", i) + ".name",
                        "no camera of that name in cameras");
  }
  ADIT_RETURN_IF_ERROR(checkUnique(f, "ground_truth.true_cameras", g.true_cameras,
                                   [](const CameraCalibration& c) { return c.model.name; }));
  const std::vector<CameraCalibration> true_or_calibrated = trueCameras(*this);
  for (std::size_t i = 0; i < g.true_rigs.size(); ++i)
    ADIT_RETURN_IF_ERROR(
        validateRig(f, idx("ground_truth.true_rigs", i), g.true_rigs[i], true_or_calibrated));
  ADIT_RETURN_IF_ERROR(checkUnique(f, "ground_truth.true_rigs", g.true_rigs,
                                   [](const StereoRigCalibration& r) { return r.name; }));
  for (std::size_t i = 0; i < g.true_rigs.size(); ++i)
    if (!findRig(g.true_rigs[i].name))
      return fieldError(f + ": " + idx("ground_truth.true_rigs", i) + ".name",
                        "no rig of that name in rigs");
  for (std::size_t i = 0; i < g.true_laser_planes.size(); ++i) {
    ADIT_RETURN_IF_ERROR(validatePlane(f, idx("ground_truth.true_laser_planes", i),
                                       g.true_laser_planes[i], cameras));
    if (!findLaserPlane(g.true_laser_planes[i].name))
      return fieldError(f + ": " + idx("ground_truth.true_laser_planes", i) + ".name",
                        "no laser plane of that name in laser_planes");
  }
  for (std::size_t i = 0; i < metadata.size(); ++i)
    if (metadata[i].first.empty())
      return fieldError(f + ": " + idx("metadata", i) + ".key", "must not be empty");
  return Status::ok();
}

const CameraCalibration* DatasetManifest::findCamera(std::string_view n) const {
  for (const auto& c : cameras)
    if (c.model.name == n) return &c;
  return nullptr;
}
int DatasetManifest::cameraIndex(std::string_view n) const {
  for (std::size_t i = 0; i < cameras.size(); ++i)
    if (cameras[i].model.name == n) return static_cast<int>(i);
  return -1;
}
const StereoRigCalibration* DatasetManifest::findRig(std::string_view n) const {
  for (const auto& r : rigs)
    if (r.name == n) return &r;
  return nullptr;
}
const LaserPlane* DatasetManifest::findLaserPlane(std::string_view n) const {
  for (const auto& p : laser_planes)
    if (p.name == n) return &p;
  return nullptr;
}
const MarkerBody* DatasetManifest::findMarkerBody(std::string_view n) const {
  for (const auto& b : marker_bodies)
    if (b.name == n) return &b;
  return nullptr;
}
const SensorDescription* DatasetManifest::findSensor(std::string_view n) const {
  for (const auto& s : sensors)
    if (s.name == n) return &s;
  return nullptr;
}

StatusOr<StereoRig> DatasetManifest::stereoRig(std::string_view rig_name) const {
  const StereoRigCalibration* r = findRig(rig_name);
  if (!r) return Status(StatusCode::kNotFound, "no such rig", std::string(rig_name));
  const CameraCalibration* l = findCamera(r->left_camera);
  const CameraCalibration* rc = findCamera(r->right_camera);
  if (!l || !rc) return Status(StatusCode::kNotFound, "rig camera missing", std::string(rig_name));
  StereoRig rig;
  rig.name = r->name;
  rig.left = l->model;
  rig.right = rc->model;
  rig.T_L_R = r->T_L_R;
  return rig;
}

// ---------------------------------------------------------------------------------------------
// Writer.
// ---------------------------------------------------------------------------------------------

struct DatasetWriter::CameraState {
  std::string name;
  fs::path dir;  // absolute frames/<name>
  int width = 0, height = 0, cv_type = CV_8UC1;
  std::vector<FrameRecord> records;  // file relative to the camera directory
  std::vector<fs::path> unsynced;    // PNGs written since the last flush
  std::optional<std::int64_t> last_stamp_ns;
};

namespace {
Status fillRectifications(std::vector<StereoRigCalibration>& rigs,
                          const std::vector<CameraCalibration>& cameras, const std::string& list) {
  for (std::size_t i = 0; i < rigs.size(); ++i) {
    StereoRigCalibration& r = rigs[i];
    if (r.rectification) continue;
    StereoRig rig;
    rig.name = r.name;
    for (const auto& c : cameras) {
      if (c.model.name == r.left_camera) rig.left = c.model;
      if (c.model.name == r.right_camera) rig.right = c.model;
    }
    rig.T_L_R = r.T_L_R;
    auto rect = computeRectification(rig);
    if (!rect)
      return fieldError(std::string(kManifestFile) + ": " + idx(list, i) + ".rectification",
                        "cannot compute: " + rect.status().toString());
    r.rectification = *rect;
  }
  return Status::ok();
}
}  // namespace

DatasetWriter::DatasetWriter(fs::path dir, DatasetManifest manifest, DatasetWriterOptions options)
    : dir_(std::move(dir)), manifest_(std::move(manifest)), options_(options) {}

DatasetWriter::~DatasetWriter() { (void)close(); }

StatusOr<std::unique_ptr<DatasetWriter>> DatasetWriter::create(
    const fs::path& dir, const DatasetManifest& manifest, const DatasetWriterOptions& options) {
  if (Status s = manifest.validate(); !s) return s;
  if (options.png_compression < 0 || options.png_compression > 9)
    return Status::invalidArgument("png_compression", "must be in 0..9");
  DatasetManifest m = manifest;
  ADIT_RETURN_IF_ERROR(fillRectifications(m.rigs, m.cameras, "rigs"));
  ADIT_RETURN_IF_ERROR(
      fillRectifications(m.ground_truth.true_rigs, trueCameras(m), "ground_truth.true_rigs"));
  std::error_code ec;
  if (fs::exists(dir, ec)) {
    if (!fs::is_directory(dir, ec))
      return Status(StatusCode::kAlreadyExists, "exists and is not a directory", dir.string());
    if (!fs::is_empty(dir, ec))
      return Status(StatusCode::kAlreadyExists, "directory is not empty", dir.string());
  }
  fs::create_directories(dir / "frames", ec);
  if (ec) return Status(StatusCode::kInternal, "cannot create: " + ec.message(), dir.string());
  std::unique_ptr<DatasetWriter> w(new DatasetWriter(dir, std::move(m), options));
  for (const auto& c : w->manifest_.cameras) {
    auto st = std::make_unique<CameraState>();
    st->name = c.model.name;
    st->dir = dir / "frames" / c.model.name;
    st->width = c.model.width_px;
    st->height = c.model.height_px;
    st->cv_type = c.bit_depth == 16 ? CV_16UC1 : CV_8UC1;
    fs::create_directories(st->dir, ec);
    if (ec)
      return Status(StatusCode::kInternal, "cannot create: " + ec.message(), st->dir.string());
    w->cameras_.push_back(std::move(st));
  }
  try {
    ADIT_RETURN_IF_ERROR(writeFileAtomic(dir / kManifestFile, manifestYaml(w->manifest_)));
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kInternal, std::string("cannot encode manifest: ") + e.what(),
                  (dir / kManifestFile).string());
  }
  // Empty indexes at once: a dataset that records nothing is still a valid (empty) dataset.
  ADIT_RETURN_IF_ERROR(w->flush());
  return w;
}

Status DatasetWriter::writeFrame(const Frame& frame) {
  // Checks that need no lock (the manifest and the camera list never change after create()).
  CameraState* cam = nullptr;
  for (const auto& c : cameras_)
    if (c->name == frame.camera) cam = c.get();
  if (!cam)
    return Status::invalidArgument("frame.camera",
                                   "camera \"" + frame.camera + "\" is not in the manifest");
  if (frame.image.empty() || frame.image.type() != cam->cv_type)
    return Status::invalidArgument(
        "frame.image", "must be " + std::string(cam->cv_type == CV_16UC1 ? "CV_16UC1" : "CV_8UC1") +
                           " for camera \"" + cam->name + "\"");
  if (frame.image.cols != cam->width || frame.image.rows != cam->height)
    return Status::invalidArgument("frame.image", "is " + std::to_string(frame.image.cols) + "x" +
                                                      std::to_string(frame.image.rows) +
                                                      " px, camera \"" + cam->name + "\" is " +
                                                      std::to_string(cam->width) + "x" +
                                                      std::to_string(cam->height));
  {
    std::lock_guard lock(mutex_);
    if (closed_) return Status(StatusCode::kFailedPrecondition, "writer is closed", "frame");
    if (cam->last_stamp_ns && frame.stamp_ns <= *cam->last_stamp_ns)
      return Status::invalidArgument("frame.stamp_ns",
                                     "must increase per camera (" + std::to_string(frame.stamp_ns) +
                                         " after " + std::to_string(*cam->last_stamp_ns) + ")");
  }
  // Encoding is the expensive part: outside the lock, so cameras on other threads proceed.
  std::vector<uchar> png;
  try {
    if (!cv::imencode(".png", frame.image, png,
                      {cv::IMWRITE_PNG_COMPRESSION, options_.png_compression}))
      return Status(StatusCode::kInternal, "PNG encoding failed", "frame.image");
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kInternal, std::string("PNG encoding failed: ") + e.what(),
                  "frame.image");
  }
  std::lock_guard lock(mutex_);
  if (closed_) return Status(StatusCode::kFailedPrecondition, "writer is closed", "frame");
  // Re-check under the lock: another thread may have written this camera meanwhile.
  if (cam->last_stamp_ns && frame.stamp_ns <= *cam->last_stamp_ns)
    return Status::invalidArgument("frame.stamp_ns", "must increase per camera");
  char name[32];
  std::snprintf(name, sizeof name, "%08zu.png", cam->records.size());
  const fs::path path = cam->dir / name;
  // A failed write is not recorded: the index never names it, and the caller may go on.
  if (Status s = writeFile(path, png.data(), png.size(), options_.fsync_each_frame); !s) {
    std::error_code ec;
    fs::remove(path, ec);
    return s;
  }
  if (!options_.fsync_each_frame) cam->unsynced.push_back(path);
  cam->records.push_back({frame.frame_id, frame.stamp_ns, name});
  cam->last_stamp_ns = frame.stamp_ns;
  return Status::ok();
}

Status DatasetWriter::writeGroundTruthPose(const GroundTruthPose& pose) {
  std::lock_guard lock(mutex_);
  if (closed_) return Status(StatusCode::kFailedPrecondition, "writer is closed", "pose");
  if (!manifest_.findRig(pose.body) && !manifest_.findSensor(pose.body))
    return Status::invalidArgument("pose.body",
                                   "\"" + pose.body + "\" is neither a rig nor a sensor");
  if (!isRigid(pose.T_W_S))
    return Status::invalidArgument("pose.T_W_S", "must be a rigid transform");
  for (auto& [body, last] : last_pose_stamp_) {
    if (body != pose.body) continue;
    if (pose.stamp_ns <= last)
      return Status::invalidArgument("pose.stamp_ns", "must increase per body");
    last = pose.stamp_ns;
    poses_.push_back(pose);
    return Status::ok();
  }
  last_pose_stamp_.emplace_back(pose.body, pose.stamp_ns);
  poses_.push_back(pose);
  return Status::ok();
}

std::size_t DatasetWriter::framesWritten(std::string_view camera) const {
  std::lock_guard lock(mutex_);
  for (const auto& c : cameras_)
    if (c->name == camera) return c->records.size();
  return 0;
}

Status DatasetWriter::flush() {
  std::lock_guard lock(mutex_);
  if (closed_) return Status(StatusCode::kFailedPrecondition, "writer is closed", "flush");
  return flushLocked();
}

Status DatasetWriter::flushLocked() {
  for (auto& cam : cameras_) {
    // The PNGs must be durable before an index that names them is.
    for (const auto& p : cam->unsynced) ADIT_RETURN_IF_ERROR(fsyncPath(p, false));
    if (!cam->unsynced.empty()) ADIT_RETURN_IF_ERROR(fsyncPath(cam->dir, true));
    cam->unsynced.clear();
    std::string csv = std::string(kIndexHeader) + "\n";
    for (const auto& r : cam->records)
      csv += std::to_string(r.frame_id) + "," + std::to_string(r.stamp_ns) + "," + r.file + "\n";
    ADIT_RETURN_IF_ERROR(writeFileAtomic(cam->dir / "index.csv", csv));
  }
  if (!poses_.empty()) {
    std::error_code ec;
    fs::create_directories(dir_ / "ground_truth", ec);
    if (ec) return Status(StatusCode::kInternal, "cannot create: " + ec.message(), "ground_truth");
    std::string csv = std::string(kPosesHeader) + "\n";
    for (const auto& p : poses_) {
      csv += p.body + "," + std::to_string(p.stamp_ns);
      const Eigen::Matrix4d& M = p.T_W_S.matrix();
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 4; ++c) csv += "," + formatDouble(M(r, c));
      csv += "\n";
    }
    ADIT_RETURN_IF_ERROR(writeFileAtomic(dir_ / kPosesFile, csv));
  }
  return Status::ok();
}

Status DatasetWriter::close() {
  std::lock_guard lock(mutex_);
  if (closed_) return Status::ok();
  Status s = flushLocked();
  closed_ = true;
  return s;
}

// ---------------------------------------------------------------------------------------------
// Reader.
// ---------------------------------------------------------------------------------------------

namespace {

struct PngHeader {
  int width = 0, height = 0, bit_depth = 0, color_type = 0;
};

// The IHDR chunk: 8-byte signature, length 13, "IHDR", width, height (big-endian), bit depth,
// colour type (0 = grey). https://www.w3.org/TR/png/#11IHDR
Status readPngHeader(const fs::path& path, const std::string& rel, PngHeader& h) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return fieldError(rel, "missing (cannot open)", StatusCode::kNotFound);
  std::array<unsigned char, 26> b{};
  in.read(reinterpret_cast<char*>(b.data()), static_cast<std::streamsize>(b.size()));
  if (in.gcount() != static_cast<std::streamsize>(b.size()))
    return fieldError(rel, "truncated PNG", StatusCode::kDataLoss);
  static constexpr unsigned char kSig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  if (!std::equal(kSig, kSig + 8, b.begin()) || std::memcmp(b.data() + 12, "IHDR", 4) != 0)
    return fieldError(rel, "not a PNG file", StatusCode::kDataLoss);
  auto be32 = [&](std::size_t o) {
    return static_cast<int>((std::uint32_t{b[o]} << 24) | (std::uint32_t{b[o + 1]} << 16) |
                            (std::uint32_t{b[o + 2]} << 8) | std::uint32_t{b[o + 3]});
  };
  h.width = be32(16);
  h.height = be32(20);
  h.bit_depth = b[24];
  h.color_type = b[25];
  return Status::ok();
}

Status checkPng(const fs::path& dir, const std::string& rel, const CameraCalibration& cam,
                std::size_t camera_index) {
  PngHeader h;
  ADIT_RETURN_IF_ERROR(readPngHeader(dir / rel, rel, h));
  const std::string cam_field = std::string(kManifestFile) + ": " + idx("cameras", camera_index);
  if (h.color_type != 0)
    return fieldError(rel + ": color_type",
                      "must be grey (PNG colour type 0), is " + std::to_string(h.color_type));
  if (h.width != cam.model.width_px || h.height != cam.model.height_px)
    return fieldError(rel + ": width_px", "image is " + std::to_string(h.width) + "x" +
                                              std::to_string(h.height) + " px, " + cam_field +
                                              " is " + std::to_string(cam.model.width_px) + "x" +
                                              std::to_string(cam.model.height_px));
  if (h.bit_depth != cam.bit_depth)
    return fieldError(rel + ": bit_depth", "image is " + std::to_string(h.bit_depth) + "-bit, " +
                                               cam_field + ".bit_depth is " +
                                               std::to_string(cam.bit_depth));
  return Status::ok();
}

// Reads a whole text file; lines must end in '\n' (the writer always ends them; a missing
// final newline means a file cut short).
Status readLines(const fs::path& path, const std::string& rel, std::vector<std::string>& lines) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return fieldError(rel, "missing (cannot open)", StatusCode::kNotFound);
  std::stringstream ss;
  ss << in.rdbuf();
  const std::string text = ss.str();
  lines.clear();
  std::size_t start = 0;
  while (start < text.size()) {
    const std::size_t nl = text.find('\n', start);
    if (nl == std::string::npos) {
      return fieldError(rel + " line " + std::to_string(lines.size() + 1),
                        "truncated (no end of line)", StatusCode::kDataLoss);
    }
    std::string line = text.substr(start, nl - start);
    if (!line.empty() && line.back() == '\r') line.pop_back();
    lines.push_back(std::move(line));
    start = nl + 1;
  }
  return Status::ok();
}

bool validPngName(std::string_view f) {
  return f.size() > 4 && f.substr(f.size() - 4) == ".png" && validName(f);
}

Status readIndex(const fs::path& dir, const CameraCalibration& cam, std::size_t camera_index,
                 bool check_files, std::vector<FrameRecord>& out) {
  const std::string cam_rel = "frames/" + cam.model.name;
  const std::string rel = cam_rel + "/index.csv";
  std::vector<std::string> lines;
  ADIT_RETURN_IF_ERROR(readLines(dir / rel, rel, lines));
  if (lines.empty() || lines[0] != kIndexHeader)
    return fieldError(rel + " line 1", "header must be \"" + std::string(kIndexHeader) + "\"",
                      StatusCode::kDataLoss);
  std::set<std::string> files;
  for (std::size_t i = 1; i < lines.size(); ++i) {
    const std::string at = rel + " line " + std::to_string(i + 1);
    if (lines[i].empty()) return fieldError(at, "empty line", StatusCode::kDataLoss);
    const auto f = splitCsv(lines[i]);
    static const char* kCols[] = {"frame_id", "stamp_ns", "file"};
    if (f.size() < 3)
      return fieldError(at + ": " + kCols[f.size()], "missing (truncated line)",
                        StatusCode::kDataLoss);
    if (f.size() > 3) return fieldError(at, "more than 3 fields", StatusCode::kDataLoss);
    FrameRecord r;
    if (!parseNumber(f[0], r.frame_id))
      return fieldError(at + ": frame_id", "not an unsigned integer", StatusCode::kDataLoss);
    if (!parseNumber(f[1], r.stamp_ns))
      return fieldError(at + ": stamp_ns", "not an integer", StatusCode::kDataLoss);
    if (!out.empty() && r.stamp_ns <= out.back().stamp_ns)
      return fieldError(at + ": stamp_ns", "not increasing (" + std::to_string(r.stamp_ns) +
                                               " after " + std::to_string(out.back().stamp_ns) +
                                               ")");
    if (!validPngName(f[2]))
      return fieldError(at + ": file", "must be a PNG name in the camera directory",
                        StatusCode::kDataLoss);
    if (!files.insert(std::string(f[2])).second)
      return fieldError(at + ": file", "listed twice", StatusCode::kDataLoss);
    r.file = cam_rel + "/" + std::string(f[2]);
    if (check_files) ADIT_RETURN_IF_ERROR(checkPng(dir, r.file, cam, camera_index));
    out.push_back(std::move(r));
  }
  return Status::ok();
}

Status readPoses(const fs::path& dir, const DatasetManifest& m, std::vector<GroundTruthPose>& out) {
  const std::string rel = kPosesFile;
  std::error_code ec;
  if (!fs::exists(dir / rel, ec)) return Status::ok();
  std::vector<std::string> lines;
  ADIT_RETURN_IF_ERROR(readLines(dir / rel, rel, lines));
  if (lines.empty() || lines[0] != kPosesHeader)
    return fieldError(rel + " line 1", "header must be \"" + std::string(kPosesHeader) + "\"",
                      StatusCode::kDataLoss);
  std::vector<std::pair<std::string, std::int64_t>> last;
  for (std::size_t i = 1; i < lines.size(); ++i) {
    const std::string at = rel + " line " + std::to_string(i + 1);
    const auto f = splitCsv(lines[i]);
    if (f.size() != 14)
      return fieldError(at, "expected 14 fields, got " + std::to_string(f.size()),
                        StatusCode::kDataLoss);
    GroundTruthPose p;
    p.body = std::string(f[0]);
    if (!m.findRig(p.body) && !m.findSensor(p.body))
      return fieldError(at + ": body",
                        "\"" + p.body + "\" is neither a rig nor a sensor of the manifest");
    if (!parseNumber(f[1], p.stamp_ns))
      return fieldError(at + ": stamp_ns", "not an integer", StatusCode::kDataLoss);
    Eigen::Matrix4d M = Eigen::Matrix4d::Identity();
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 4; ++c) {
        const std::size_t k = 2 + static_cast<std::size_t>(r * 4 + c);
        if (!parseNumber(f[k], M(r, c)))
          return fieldError(at + ": T" + std::to_string(r) + std::to_string(c), "not a number",
                            StatusCode::kDataLoss);
      }
    p.T_W_S.matrix() = M;
    if (!isRigid(p.T_W_S)) return fieldError(at + ": T_W_S", "not a rigid transform");
    bool found = false;
    for (auto& [body, stamp] : last) {
      if (body != p.body) continue;
      found = true;
      if (p.stamp_ns <= stamp)
        return fieldError(at + ": stamp_ns", "not increasing for body \"" + body + "\"");
      stamp = p.stamp_ns;
    }
    if (!found) last.emplace_back(p.body, p.stamp_ns);
    out.push_back(std::move(p));
  }
  return Status::ok();
}

}  // namespace

StatusOr<DatasetReader> DatasetReader::open(const fs::path& dir,
                                            const DatasetOpenOptions& options) {
  std::error_code ec;
  if (!fs::is_directory(dir, ec))
    return Status(StatusCode::kNotFound, "not a directory", dir.string());
  const fs::path manifest_path = dir / kManifestFile;
  if (!fs::exists(manifest_path, ec))
    return Status(StatusCode::kNotFound, "missing", kManifestFile);
  DatasetReader reader;
  reader.dir_ = dir;
  try {
    cv::FileStorage fs(manifest_path.string(),
                       cv::FileStorage::READ | cv::FileStorage::FORMAT_YAML);
    if (!fs.isOpened()) return Status(StatusCode::kDataLoss, "cannot parse", kManifestFile);
    if (!fs.root().isMap())
      return Status(StatusCode::kDataLoss, "top level must be a map", kManifestFile);
    ADIT_RETURN_IF_ERROR(parseManifest(fs.root(), reader.manifest_));
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kDataLoss, std::string("not valid YAML: ") + e.err, kManifestFile);
  }
  ADIT_RETURN_IF_ERROR(reader.manifest_.validate());
  // Rigs written without rectification (hand-made datasets) get the default one.
  ADIT_RETURN_IF_ERROR(fillRectifications(reader.manifest_.rigs, reader.manifest_.cameras, "rigs"));
  ADIT_RETURN_IF_ERROR(fillRectifications(reader.manifest_.ground_truth.true_rigs,
                                          trueCameras(reader.manifest_), "ground_truth.true_rigs"));
  reader.frames_.resize(reader.manifest_.cameras.size());
  for (std::size_t i = 0; i < reader.manifest_.cameras.size(); ++i)
    ADIT_RETURN_IF_ERROR(readIndex(dir, reader.manifest_.cameras[i], i, options.check_frame_files,
                                   reader.frames_[i]));
  ADIT_RETURN_IF_ERROR(readPoses(dir, reader.manifest_, reader.poses_));
  return reader;
}

const std::vector<FrameRecord>* DatasetReader::frames(std::string_view camera) const {
  const int i = manifest_.cameraIndex(camera);
  return i < 0 ? nullptr : &frames_[static_cast<std::size_t>(i)];
}

std::size_t DatasetReader::totalFrameCount() const {
  std::size_t n = 0;
  for (const auto& f : frames_) n += f.size();
  return n;
}

StatusOr<Frame> DatasetReader::readFrame(std::size_t camera_index, std::size_t k) const {
  if (camera_index >= frames_.size())
    return Status(StatusCode::kOutOfRange, "no camera " + std::to_string(camera_index),
                  "camera_index");
  if (k >= frames_[camera_index].size())
    return Status(StatusCode::kOutOfRange,
                  "camera has " + std::to_string(frames_[camera_index].size()) + " frames", "k");
  const CameraCalibration& cam = manifest_.cameras[camera_index];
  const FrameRecord& rec = frames_[camera_index][k];
  Frame f;
  f.camera = cam.model.name;
  f.frame_id = rec.frame_id;
  f.stamp_ns = rec.stamp_ns;
  try {
    f.image = cv::imread((dir_ / rec.file).string(), cv::IMREAD_UNCHANGED);
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kDataLoss, std::string("cannot decode: ") + e.err, rec.file);
  }
  if (f.image.empty()) return Status(StatusCode::kDataLoss, "cannot decode PNG", rec.file);
  const int want = cam.bit_depth == 16 ? CV_16UC1 : CV_8UC1;
  if (f.image.type() != want || f.image.cols != cam.model.width_px ||
      f.image.rows != cam.model.height_px)
    return Status(StatusCode::kDataLoss, "decoded image does not match the camera", rec.file);
  return f;
}

StatusOr<Frame> DatasetReader::readFrame(std::string_view camera, std::size_t k) const {
  const int i = manifest_.cameraIndex(camera);
  if (i < 0) return Status(StatusCode::kNotFound, "no such camera", std::string(camera));
  return readFrame(static_cast<std::size_t>(i), k);
}

std::vector<GroundTruthPose> DatasetReader::groundTruthPoses(std::string_view body) const {
  std::vector<GroundTruthPose> out;
  for (const auto& p : poses_)
    if (p.body == body) out.push_back(p);
  return out;
}

// ---------------------------------------------------------------------------------------------
// Stand-alone calibration files.
// ---------------------------------------------------------------------------------------------

Status writeCalibrationFile(const fs::path& path, const CalibrationFile& file) {
  const std::string fname = path.filename().string();
  ADIT_RETURN_IF_ERROR(validateCalibrationLists(fname, "", file.cameras, file.rigs));
  std::vector<StereoRigCalibration> rigs = file.rigs;
  ADIT_RETURN_IF_ERROR(fillRectifications(rigs, file.cameras, "rigs"));
  std::string yaml;
  try {
    cv::FileStorage fs(
        fname, cv::FileStorage::WRITE | cv::FileStorage::MEMORY | cv::FileStorage::FORMAT_YAML);
    fs << "format"
       << "adit-calibration"
       << "format_version" << kDatasetFormatVersion;
    writeCameraList(fs, "cameras", file.cameras);
    writeRigList(fs, "rigs", rigs);
    if (!file.rms_px.empty()) {
      fs << "rms_px"
         << "[";
      for (const auto& [n, v] : file.rms_px)
        fs << "{"
           << "name" << n << "rms_px" << v << "}";
      fs << "]";
    }
    writeMetadata(fs, file.metadata);
    yaml = fs.releaseAndGetString();
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kInternal, std::string("cannot encode: ") + e.err, path.string());
  }
  return writeFileAtomic(path, yaml);
}

StatusOr<CalibrationFile> readCalibrationFile(const fs::path& path) {
  const std::string fname = path.filename().string();
  std::error_code ec;
  if (!fs::exists(path, ec)) return Status(StatusCode::kNotFound, "missing", path.string());
  CalibrationFile out;
  try {
    cv::FileStorage fs(path.string(), cv::FileStorage::READ | cv::FileStorage::FORMAT_YAML);
    if (!fs.isOpened() || !fs.root().isMap())
      return Status(StatusCode::kDataLoss, "cannot parse", fname);
    const NodeReader r(fname);
    std::string magic;
    ADIT_RETURN_IF_ERROR(r.str(fs.root(), "", "format", magic));
    if (magic != "adit-calibration")
      return fieldError(r.where("", "format"), "must be \"adit-calibration\"");
    ADIT_RETURN_IF_ERROR(parseList(r, fs.root(), "", "cameras", out.cameras, parseCamera));
    ADIT_RETURN_IF_ERROR(parseList(r, fs.root(), "", "rigs", out.rigs, parseRig));
    cv::FileNode rms;
    ADIT_RETURN_IF_ERROR(r.list(fs.root(), "", "rms_px", rms));
    for (int i = 0; !rms.isNone() && i < static_cast<int>(rms.size()); ++i) {
      const std::string p = idx("rms_px", static_cast<std::size_t>(i));
      std::pair<std::string, double> e;
      ADIT_RETURN_IF_ERROR(r.str(rms[i], p, "name", e.first));
      ADIT_RETURN_IF_ERROR(r.real(rms[i], p, "rms_px", e.second));
      out.rms_px.push_back(e);
    }
    ADIT_RETURN_IF_ERROR(parseMetadata(r, fs.root(), out.metadata));
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kDataLoss, std::string("not valid YAML: ") + e.err, fname);
  }
  ADIT_RETURN_IF_ERROR(validateCalibrationLists(fname, "", out.cameras, out.rigs));
  return out;
}

}  // namespace adit::tracking
