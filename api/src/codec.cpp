#include "codec.hpp"

#include <zlib.h>

#include <algorithm>
#include <array>

namespace adit::api::internal {

namespace {

constexpr std::array<std::uint32_t, 256> makeCrcTable() {
  std::array<std::uint32_t, 256> t{};
  for (std::uint32_t i = 0; i < 256; ++i) {
    std::uint32_t c = i;
    for (int k = 0; k < 8; ++k) c = (c & 1u) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
    t[i] = c;
  }
  return t;
}
constexpr std::array<std::uint32_t, 256> kCrcTable = makeCrcTable();

constexpr std::uint32_t kFileVersion = 1;

}  // namespace

std::uint32_t crc32(std::string_view bytes, std::uint32_t crc) {
  // zlib's crc32 computes the same CRC several bytes per step (a table lookup per byte costs
  // about 1.5 ms per 600 KB depth frame, on the ack path); the table is the reference for
  // tiny inputs and for the unit test.
  if (bytes.size() >= 64) {
    while (!bytes.empty()) {
      const auto n = static_cast<uInt>(std::min<std::size_t>(bytes.size(), 1u << 30));
      crc =
          static_cast<std::uint32_t>(::crc32(crc, reinterpret_cast<const Bytef*>(bytes.data()), n));
      bytes.remove_prefix(n);
    }
    return crc;
  }
  crc = ~crc;
  for (char ch : bytes) crc = kCrcTable[(crc ^ static_cast<std::uint8_t>(ch)) & 0xFFu] ^ (crc >> 8);
  return ~crc;
}

void encodeMatrix4(const Eigen::Matrix4d& m, Writer& w) {
  for (int i = 0; i < 16; ++i) w.f64(m.data()[i]);
}
Eigen::Matrix4d decodeMatrix4(Reader& r) {
  Eigen::Matrix4d m;
  for (int i = 0; i < 16; ++i) m.data()[i] = r.f64();
  return m;
}
void encodeMatrix6(const Matrix6d& m, Writer& w) {
  for (int i = 0; i < 36; ++i) w.f64(m.data()[i]);
}
Matrix6d decodeMatrix6(Reader& r) {
  Matrix6d m;
  for (int i = 0; i < 36; ++i) m.data()[i] = r.f64();
  return m;
}

void encodeBatch(const Batch& b, Writer& w) {
  w.str(b.run);
  w.u64(b.measurements.size());
  for (const Measurement& m : b.measurements) {
    w.u8(m.kind == Measurement::Kind::kPoints ? 0 : 1);
    encodeMatrix4(m.T_W_S, w);
    w.boolean(m.covariance.has_value());
    if (m.covariance) encodeMatrix6(*m.covariance, w);
    w.u32(m.view_id);
    w.i64(m.stamp_ns);
    if (m.kind == Measurement::Kind::kPoints) {
      w.points(m.points.points_S);
      for (int i = 0; i < 3; ++i) w.f64(m.points.origin_S[i]);
      w.array(m.points.sigma_m);
    } else {
      const DepthData& d = m.depth;
      w.pod(static_cast<std::int32_t>(d.width_px));
      w.pod(static_cast<std::int32_t>(d.height_px));
      w.pod(static_cast<std::int32_t>(d.intrinsics.width_px));
      w.pod(static_cast<std::int32_t>(d.intrinsics.height_px));
      w.f64(d.intrinsics.fx_px);
      w.f64(d.intrinsics.fy_px);
      w.f64(d.intrinsics.cx_px);
      w.f64(d.intrinsics.cy_px);
      w.array(d.depth_m);
      w.array(d.depth_raw);
      w.f64(d.raw_per_m);
      w.f64(d.min_depth_m);
      w.f64(d.max_depth_m);
    }
  }
  if (!b.pose && !b.keyframe) return;
  w.u8(static_cast<std::uint8_t>((b.pose ? 1 : 0) | (b.keyframe ? 2 : 0)));
  if (b.pose) {
    const TrackedPose& p = *b.pose;
    w.i64(p.stamp_ns);
    encodeMatrix4(p.T_W_B, w);
    w.boolean(p.covariance.has_value());
    if (p.covariance) encodeMatrix6(*p.covariance, w);
    w.u32(p.view_id);
    w.u32(p.reference);
    w.boolean(p.reference_switched);
    w.f64(p.inlier_ratio);
    w.boolean(p.position_error_m.has_value());
    w.f64(p.position_error_m.value_or(0.0));
  }
  if (b.keyframe) {
    const mapping::Keyframe& k = *b.keyframe;
    w.u32(k.id);
    w.str(k.sensor);
    encodeMatrix4(k.T_W_S.matrix(), w);
    encodeMatrix6(k.covariance, w);
    w.i64(k.stamp_ns);
    static const std::vector<std::uint8_t> kNone;
    w.array(k.payload ? *k.payload : kNone);
  }
}

bool decodeBatch(std::string_view payload, Batch& b) {
  Reader r(payload);
  b.run = r.str();
  const std::uint64_t n = r.u64();
  if (r.failed() || n > payload.size()) return false;
  b.measurements.clear();
  b.measurements.reserve(n);
  for (std::uint64_t i = 0; i < n && !r.failed(); ++i) {
    Measurement m;
    const std::uint8_t kind = r.u8();
    if (kind > 1) return false;
    m.kind = kind == 0 ? Measurement::Kind::kPoints : Measurement::Kind::kDepth;
    m.T_W_S = decodeMatrix4(r);
    if (r.boolean()) m.covariance = decodeMatrix6(r);
    m.view_id = r.u32();
    m.stamp_ns = r.i64();
    if (m.kind == Measurement::Kind::kPoints) {
      m.points.points_S = r.points();
      for (int k = 0; k < 3; ++k) m.points.origin_S[k] = r.f64();
      m.points.sigma_m = r.array<float>();
    } else {
      DepthData& d = m.depth;
      d.width_px = r.pod<std::int32_t>();
      d.height_px = r.pod<std::int32_t>();
      d.intrinsics.width_px = r.pod<std::int32_t>();
      d.intrinsics.height_px = r.pod<std::int32_t>();
      d.intrinsics.fx_px = r.f64();
      d.intrinsics.fy_px = r.f64();
      d.intrinsics.cx_px = r.f64();
      d.intrinsics.cy_px = r.f64();
      d.depth_m = r.array<float>();
      d.depth_raw = r.array<std::uint16_t>();
      d.raw_per_m = r.f64();
      d.min_depth_m = r.f64();
      d.max_depth_m = r.f64();
    }
    b.measurements.push_back(std::move(m));
  }
  b.pose.reset();
  b.keyframe.reset();
  if (r.failed()) return false;
  if (r.atEnd()) return true;
  const std::uint8_t flags = r.u8();
  if (flags == 0 || flags > 3) return false;
  if (flags & 1) {
    TrackedPose p;
    p.stamp_ns = r.i64();
    p.T_W_B = decodeMatrix4(r);
    if (r.boolean()) p.covariance = decodeMatrix6(r);
    p.view_id = r.u32();
    p.reference = r.u32();
    p.reference_switched = r.boolean();
    p.inlier_ratio = r.f64();
    const bool has_error = r.boolean();
    const double error = r.f64();
    if (has_error) p.position_error_m = error;
    b.pose = p;
  }
  if (flags & 2) {
    mapping::Keyframe k;
    k.id = r.u32();
    k.sensor = r.str();
    k.T_W_S.matrix() = decodeMatrix4(r);
    k.covariance = decodeMatrix6(r);
    k.stamp_ns = r.i64();
    auto payload = r.array<std::uint8_t>();
    if (!payload.empty())
      k.payload = std::make_shared<const std::vector<std::uint8_t>>(std::move(payload));
    b.keyframe = std::move(k);
  }
  return !r.failed() && r.atEnd();
}

void encodeMapConfig(const MapConfig& c, Writer& w) {
  w.f64(c.voxel_size_m);
  w.f64(c.truncation_m);
  w.u8(c.weights.kind == WeightOptions::Kind::kStereo ? 1 : 0);
  w.f32(c.weights.constant_weight);
  w.f64(c.weights.sigma_disparity_px);
  w.f64(c.weights.focal_px);
  w.f64(c.weights.baseline_m);
  w.f64(c.weights.sigma_ref_m);
  w.boolean(c.weights.drop_off);
  w.f64(c.weights.drop_off_start_m);
  w.f32(c.max_weight);
  w.boolean(c.track_moments);
  w.boolean(c.space_carving);
  w.f64(c.lateral_kernel_voxels);
  w.f32(c.mesh_min_weight);
}

MapConfig decodeMapConfig(Reader& r) {
  MapConfig c;
  c.voxel_size_m = r.f64();
  c.truncation_m = r.f64();
  c.weights.kind = r.u8() == 1 ? WeightOptions::Kind::kStereo : WeightOptions::Kind::kConstant;
  c.weights.constant_weight = r.f32();
  c.weights.sigma_disparity_px = r.f64();
  c.weights.focal_px = r.f64();
  c.weights.baseline_m = r.f64();
  c.weights.sigma_ref_m = r.f64();
  c.weights.drop_off = r.boolean();
  c.weights.drop_off_start_m = r.f64();
  c.max_weight = r.f32();
  c.track_moments = r.boolean();
  c.space_carving = r.boolean();
  c.lateral_kernel_voxels = r.f64();
  c.mesh_min_weight = r.f32();
  return c;
}

namespace {
void encodeCamera(const tracking::CameraModel& c, Writer& w) {
  w.str(c.name);
  w.pod(static_cast<std::int32_t>(c.width_px));
  w.pod(static_cast<std::int32_t>(c.height_px));
  for (double v : {c.fx_px, c.fy_px, c.cx_px, c.cy_px, c.distortion.k1, c.distortion.k2,
                   c.distortion.p1, c.distortion.p2, c.distortion.k3})
    w.f64(v);
}
tracking::CameraModel decodeCamera(Reader& r) {
  tracking::CameraModel c;
  c.name = r.str();
  c.width_px = r.pod<std::int32_t>();
  c.height_px = r.pod<std::int32_t>();
  for (double* v : {&c.fx_px, &c.fy_px, &c.cx_px, &c.cy_px, &c.distortion.k1, &c.distortion.k2,
                    &c.distortion.p1, &c.distortion.p2, &c.distortion.k3})
    *v = r.f64();
  return c;
}
}  // namespace

void encodeRig(const std::optional<tracking::StereoRig>& rig, Writer& w) {
  w.boolean(rig.has_value());
  if (!rig) return;
  w.str(rig->name);
  encodeCamera(rig->left, w);
  encodeCamera(rig->right, w);
  encodeMatrix4(rig->T_L_R.matrix(), w);
}

std::optional<tracking::StereoRig> decodeRig(Reader& r) {
  if (!r.boolean()) return std::nullopt;
  tracking::StereoRig rig;
  rig.name = r.str();
  rig.left = decodeCamera(r);
  rig.right = decodeCamera(r);
  rig.T_L_R.matrix() = decodeMatrix4(r);
  return rig;
}

std::string sealFile(std::uint32_t magic, std::string_view payload) {
  Writer w;
  w.u32(magic);
  w.u32(kFileVersion);
  w.u64(payload.size());
  w.bytes().append(payload);
  w.u32(crc32(payload));
  return std::move(w.bytes());
}

StatusOr<std::string> unsealFile(std::uint32_t magic, std::string_view bytes,
                                 const std::string& path) {
  Reader r(bytes);
  if (r.u32() != magic || r.failed())
    return Status(StatusCode::kDataLoss, "not an adit file of the expected kind", path);
  if (r.u32() != kFileVersion)
    return Status(StatusCode::kDataLoss, "unsupported file version", path);
  const std::uint64_t n = r.u64();
  if (r.failed() || n + 20 != bytes.size())
    return Status(StatusCode::kDataLoss, "truncated file", path);
  std::string payload(bytes.substr(16, n));
  Reader tail(bytes.substr(16 + n));
  if (tail.u32() != crc32(payload)) return Status(StatusCode::kDataLoss, "checksum mismatch", path);
  return payload;
}

}  // namespace adit::api::internal
