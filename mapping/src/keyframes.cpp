#include "adit/mapping/keyframes.hpp"
#include "adit/mapping/validation.hpp"

#include <cmath>
#include <cstring>
#include <fstream>
#include <sstream>

#include "file_util.hpp"

namespace adit::mapping {

namespace {

constexpr char kMagic[8] = {'A', 'D', 'I', 'T', 'K', 'F', '0', '1'};

Status validateCovariance(const Matrix6d& C) {
  if (!C.allFinite())
    return Status::invalidArgument("covariance", "contains NaN or infinite values");
  if ((C - C.transpose()).cwiseAbs().maxCoeff() > 1e-9 * std::max(1.0, C.cwiseAbs().maxCoeff()))
    return Status::invalidArgument("covariance", "must be symmetric");
  if ((C.diagonal().array() < 0).any())
    return Status::invalidArgument("covariance", "diagonal must be non-negative");
  return Status::ok();
}

// Little-endian plain-old-data writer/reader over a byte string.
class Writer {
 public:
  template <class T>
  void put(const T& v) {
    out_.append(reinterpret_cast<const char*>(&v), sizeof(T));
  }
  void putString(const std::string& s) {
    put(static_cast<std::uint64_t>(s.size()));
    out_.append(s);
  }
  std::string& bytes() { return out_; }

 private:
  std::string out_;
};

class Reader {
 public:
  explicit Reader(std::string_view in) : in_(in) {}
  template <class T>
  bool get(T& v) {
    if (in_.size() - pos_ < sizeof(T)) return false;
    std::memcpy(&v, in_.data() + pos_, sizeof(T));
    pos_ += sizeof(T);
    return true;
  }
  bool getBytes(std::size_t n, std::string_view& out) {
    if (in_.size() - pos_ < n) return false;
    out = in_.substr(pos_, n);
    pos_ += n;
    return true;
  }
  bool getString(std::string& s) {
    std::uint64_t n = 0;
    std::string_view v;
    if (!get(n) || !getBytes(static_cast<std::size_t>(n), v)) return false;
    s.assign(v);
    return true;
  }
  bool done() const { return pos_ == in_.size(); }

 private:
  std::string_view in_;
  std::size_t pos_ = 0;
};

}  // namespace

Status Keyframe::validate() const {
  if (id == kNoView) return Status::invalidArgument("id", "view id 0 is reserved for 'no view'");
  if (Status s = validateRigidTransform(T_W_S, "T_W_S"); !s) return s;
  return validateCovariance(covariance);
}

KeyframeStore::KeyframeStore(const KeyframeStore& other) {
  std::lock_guard lock(other.mutex_);
  frames_ = other.frames_;
}

KeyframeStore& KeyframeStore::operator=(const KeyframeStore& other) {
  if (this == &other) return *this;
  std::map<ViewId, Keyframe> copy;
  {
    std::lock_guard lock(other.mutex_);
    copy = other.frames_;
  }
  std::lock_guard lock(mutex_);
  frames_ = std::move(copy);
  return *this;
}

Status KeyframeStore::add(Keyframe keyframe) {
  if (Status s = keyframe.validate(); !s) return s;
  std::lock_guard lock(mutex_);
  const ViewId id = keyframe.id;
  if (!frames_.emplace(id, std::move(keyframe)).second)
    return {StatusCode::kAlreadyExists,
            "view " + std::to_string(id) + " is already in the keyframe store", "id"};
  return Status::ok();
}

Status KeyframeStore::updatePose(ViewId id, const Eigen::Isometry3d& T_W_S,
                                 const Matrix6d& covariance) {
  if (Status s = validateRigidTransform(T_W_S, "T_W_S"); !s) return s;
  if (Status s = validateCovariance(covariance); !s) return s;
  std::lock_guard lock(mutex_);
  auto it = frames_.find(id);
  if (it == frames_.end()) return {StatusCode::kNotFound, "no view " + std::to_string(id), "id"};
  it->second.T_W_S = T_W_S;
  it->second.covariance = covariance;
  return Status::ok();
}

std::optional<Keyframe> KeyframeStore::get(ViewId id) const {
  std::lock_guard lock(mutex_);
  auto it = frames_.find(id);
  if (it == frames_.end()) return std::nullopt;
  return it->second;
}

std::vector<ViewId> KeyframeStore::ids() const {
  std::lock_guard lock(mutex_);
  std::vector<ViewId> out;
  out.reserve(frames_.size());
  for (const auto& [id, kf] : frames_) out.push_back(id);
  return out;
}

std::size_t KeyframeStore::size() const {
  std::lock_guard lock(mutex_);
  return frames_.size();
}

Status KeyframeStore::write(const std::string& path) const {
  Writer w;
  w.bytes().append(kMagic, sizeof(kMagic));
  {
    std::lock_guard lock(mutex_);
    w.put(static_cast<std::uint64_t>(frames_.size()));
    for (const auto& [id, kf] : frames_) {
      w.put(kf.id);
      w.putString(kf.run);
      w.putString(kf.sensor);
      for (int r = 0; r < 4; ++r)
        for (int c = 0; c < 4; ++c) w.put(kf.T_W_S.matrix()(r, c));
      for (int r = 0; r < 6; ++r)
        for (int c = 0; c < 6; ++c) w.put(kf.covariance(r, c));
      w.put(kf.stamp_ns);
      const std::size_t n = kf.payload ? kf.payload->size() : 0;
      w.put(static_cast<std::uint64_t>(n));
      if (n) w.bytes().append(reinterpret_cast<const char*>(kf.payload->data()), n);
    }
  }
  w.put(fnv1a64(w.bytes()));
  return writeFileAtomic(path, w.bytes());
}

StatusOr<KeyframeStore> KeyframeStore::read(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status(StatusCode::kNotFound, "cannot open keyframe file", path);
  std::stringstream ss;
  ss << in.rdbuf();
  const std::string bytes = ss.str();
  auto corrupt = [&](const std::string& what) {
    return Status(StatusCode::kDataLoss, "keyframe file " + what, path);
  };
  if (bytes.size() < sizeof(kMagic) + 16 || std::memcmp(bytes.data(), kMagic, sizeof(kMagic)) != 0)
    return corrupt("has no adit keyframe header");
  std::uint64_t stored_sum = 0;
  std::memcpy(&stored_sum, bytes.data() + bytes.size() - 8, 8);
  const std::string_view body(bytes.data(), bytes.size() - 8);
  if (fnv1a64(body) != stored_sum) return corrupt("checksum mismatch (truncated or corrupt)");
  Reader r(body.substr(sizeof(kMagic)));
  std::uint64_t count = 0;
  if (!r.get(count)) return corrupt("is truncated");
  KeyframeStore store;
  for (std::uint64_t i = 0; i < count; ++i) {
    Keyframe kf;
    bool ok = r.get(kf.id) && r.getString(kf.run) && r.getString(kf.sensor);
    Eigen::Matrix4d m;
    for (int a = 0; a < 4 && ok; ++a)
      for (int c = 0; c < 4 && ok; ++c) ok = r.get(m(a, c));
    for (int a = 0; a < 6 && ok; ++a)
      for (int c = 0; c < 6 && ok; ++c) ok = r.get(kf.covariance(a, c));
    std::uint64_t n = 0;
    std::string_view payload;
    ok = ok && r.get(kf.stamp_ns) && r.get(n) && r.getBytes(static_cast<std::size_t>(n), payload);
    if (!ok) return corrupt("is truncated");
    kf.T_W_S.matrix() = m;
    if (n)
      kf.payload =
          std::make_shared<const std::vector<std::uint8_t>>(payload.begin(), payload.end());
    if (Status s = store.add(std::move(kf)); !s)
      return corrupt("holds an invalid keyframe: " + s.toString());
  }
  if (!r.done()) return corrupt("has trailing bytes");
  return store;
}

double poseDistance(const Eigen::Isometry3d& a, const Eigen::Isometry3d& b,
                    double rotation_weight_m_per_rad) {
  const double dt = (a.translation() - b.translation()).norm();
  const Eigen::AngleAxisd rel(a.linear().transpose() * b.linear());
  return dt + rotation_weight_m_per_rad * std::abs(rel.angle());
}

}  // namespace adit::mapping
