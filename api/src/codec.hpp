// Compact little-endian binary serialisation for the WAL payloads and the metadata files
// (no protobuf: the api must not depend on the wire format), and CRC-32.
//
// Encodings: integers and floats as their little-endian bytes (the machines adit targets are
// little-endian; a static_assert checks it); strings and arrays as a u64 count then the items.
// A Reader never reads past its buffer: a short buffer sets its failure flag and yields zeros,
// so corrupt input becomes kDataLoss, never a crash.
#pragma once

#include <Eigen/Core>
#include <bit>
#include <cstdint>
#include <cstring>
#include <string>
#include <string_view>
#include <vector>

#include "adit/api/map_service.hpp"
#include "adit/api/requests.hpp"

namespace adit::api::internal {

static_assert(std::endian::native == std::endian::little, "adit's files are little-endian");

// CRC-32 (IEEE 802.3, reflected polynomial 0xEDB88320), as zlib's crc32(); `crc` chains calls.
std::uint32_t crc32(std::string_view bytes, std::uint32_t crc = 0);

class Writer {
 public:
  template <class T>
  void pod(const T& v) {
    static_assert(std::is_trivially_copyable_v<T>);
    const auto* p = reinterpret_cast<const char*>(&v);
    out_.append(p, sizeof(T));
  }
  void u8(std::uint8_t v) { pod(v); }
  void u32(std::uint32_t v) { pod(v); }
  void u64(std::uint64_t v) { pod(v); }
  void i64(std::int64_t v) { pod(v); }
  void f64(double v) { pod(v); }
  void f32(float v) { pod(v); }
  void boolean(bool v) { u8(v ? 1 : 0); }
  void str(std::string_view s) {
    u64(s.size());
    out_.append(s.data(), s.size());
  }
  template <class T>
  void array(const std::vector<T>& v) {
    static_assert(std::is_trivially_copyable_v<T>);
    u64(v.size());
    if (!v.empty()) out_.append(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(T));
  }
  // Eigen vectors are not trivially copyable but are plain packed floats in memory.
  void points(const std::vector<Eigen::Vector3f>& v) {
    static_assert(sizeof(Eigen::Vector3f) == 12);
    u64(v.size());
    if (!v.empty()) out_.append(reinterpret_cast<const char*>(v.data()->data()), v.size() * 12);
  }
  std::string& bytes() { return out_; }

 private:
  std::string out_;
};

class Reader {
 public:
  explicit Reader(std::string_view in) : in_(in) {}
  template <class T>
  T pod() {
    static_assert(std::is_trivially_copyable_v<T>);
    T v{};
    if (!need(sizeof(T))) return v;
    std::memcpy(&v, in_.data() + pos_, sizeof(T));
    pos_ += sizeof(T);
    return v;
  }
  std::uint8_t u8() { return pod<std::uint8_t>(); }
  std::uint32_t u32() { return pod<std::uint32_t>(); }
  std::uint64_t u64() { return pod<std::uint64_t>(); }
  std::int64_t i64() { return pod<std::int64_t>(); }
  double f64() { return pod<double>(); }
  float f32() { return pod<float>(); }
  bool boolean() { return u8() != 0; }
  std::string str() {
    const std::uint64_t n = u64();
    if (!need(n)) return {};
    std::string s(in_.substr(pos_, n));
    pos_ += n;
    return s;
  }
  template <class T>
  std::vector<T> array() {
    static_assert(std::is_trivially_copyable_v<T>);
    const std::uint64_t n = u64();
    if (failed_ || n > (in_.size() - pos_) / sizeof(T)) {
      failed_ = true;
      return {};
    }
    std::vector<T> v(n);
    if (n) std::memcpy(v.data(), in_.data() + pos_, n * sizeof(T));
    pos_ += n * sizeof(T);
    return v;
  }
  std::vector<Eigen::Vector3f> points() {
    const std::uint64_t n = u64();
    if (failed_ || n > (in_.size() - pos_) / 12) {
      failed_ = true;
      return {};
    }
    std::vector<Eigen::Vector3f> v(n);
    if (n) std::memcpy(static_cast<void*>(v.data()), in_.data() + pos_, n * 12);
    pos_ += n * 12;
    return v;
  }
  bool failed() const { return failed_; }
  bool atEnd() const { return pos_ == in_.size(); }

 private:
  bool need(std::uint64_t n) {
    if (failed_ || n > in_.size() - pos_) {
      failed_ = true;
      return false;
    }
    return true;
  }
  std::string_view in_;
  std::size_t pos_ = 0;
  bool failed_ = false;
};

// One ingest batch as logged and as fused.
struct Batch {
  std::uint64_t seq = 0;
  std::string run;
  std::vector<Measurement> measurements;
  std::optional<TrackedPose> pose;            // IngestRequest::pose
  std::optional<mapping::Keyframe> keyframe;  // IngestRequest::keyframe (run set on fusion)
};

// Records written before poses and keyframes existed end after the measurements; a trailing
// section (flags, then the pose and the keyframe) follows them when either is present.
void encodeBatch(const Batch& batch, Writer& w);
// false for a payload that does not decode (kDataLoss for the caller).
bool decodeBatch(std::string_view payload, Batch& batch);

void encodeMapConfig(const MapConfig& c, Writer& w);
MapConfig decodeMapConfig(Reader& r);
void encodeRig(const std::optional<tracking::StereoRig>& rig, Writer& w);
std::optional<tracking::StereoRig> decodeRig(Reader& r);
void encodeMatrix4(const Eigen::Matrix4d& m, Writer& w);
Eigen::Matrix4d decodeMatrix4(Reader& r);
void encodeMatrix6(const Matrix6d& m, Writer& w);
Matrix6d decodeMatrix6(Reader& r);

// A checksummed file body: magic (u32), version (u32), payload length (u64), payload,
// CRC-32 of the payload (u32).
std::string sealFile(std::uint32_t magic, std::string_view payload);
// The payload, or an error (kDataLoss naming `path`) for a torn or corrupt file.
StatusOr<std::string> unsealFile(std::uint32_t magic, std::string_view bytes,
                                 const std::string& path);

}  // namespace adit::api::internal
