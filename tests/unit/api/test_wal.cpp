// The api's binary formats: CRC-32, batch serialisation and WAL segments with torn tails.
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>

#include "api_test_util.hpp"
#include "codec.hpp"
#include "wal.hpp"

namespace adit::api::internal {
namespace {

using test::TempDir;

TEST(ApiCodec, Crc32MatchesTheStandardCheckValue) {
  EXPECT_EQ(crc32("123456789"), 0xCBF43926u);
  EXPECT_EQ(crc32(""), 0u);
  // Chaining equals one pass.
  EXPECT_EQ(crc32("56789", crc32("1234")), crc32("123456789"));
}

TEST(ApiCodec, BatchRoundTripIsExact) {
  Batch b;
  b.run = "run-1";
  b.measurements.push_back(test::sphereMeasurement(0, 500, 3));
  b.measurements[0].covariance = Matrix6d::Identity() * 1e-4;
  b.measurements[0].points.sigma_m = {0.01f};
  Measurement d;
  d.kind = Measurement::Kind::kDepth;
  d.depth.width_px = 3;
  d.depth.height_px = 2;
  d.depth.intrinsics = {3, 2, 100, 101, 1.0, 0.5};
  d.depth.depth_raw = {1, 2, 3, 4, 5, 65535};
  d.depth.raw_per_m = 5000;
  d.stamp_ns = 123456789012345;
  b.measurements.push_back(d);
  Writer w;
  encodeBatch(b, w);
  Batch back;
  ASSERT_TRUE(decodeBatch(w.bytes(), back));
  ASSERT_EQ(back.run, b.run);
  ASSERT_EQ(back.measurements.size(), 2u);
  EXPECT_EQ(back.measurements[0].points.points_S, b.measurements[0].points.points_S);
  EXPECT_EQ(back.measurements[0].T_W_S, b.measurements[0].T_W_S);
  EXPECT_EQ(*back.measurements[0].covariance, *b.measurements[0].covariance);
  EXPECT_EQ(back.measurements[0].view_id, 3u);
  EXPECT_EQ(back.measurements[0].points.sigma_m, b.measurements[0].points.sigma_m);
  EXPECT_EQ(back.measurements[1].depth.depth_raw, d.depth.depth_raw);
  EXPECT_EQ(back.measurements[1].depth.intrinsics.fy_px, 101);
  EXPECT_EQ(back.measurements[1].depth.raw_per_m, 5000);
  EXPECT_EQ(back.measurements[1].stamp_ns, d.stamp_ns);
  EXPECT_FALSE(back.measurements[1].covariance.has_value());
  // Every truncation fails to decode instead of reading past the end.
  const std::string& bytes = w.bytes();
  for (std::size_t n = 0; n < bytes.size(); n += 97) {
    Batch partial;
    EXPECT_FALSE(decodeBatch(std::string_view(bytes).substr(0, n), partial)) << n;
  }
}

TEST(ApiCodec, SealedFilesDetectCorruption) {
  const std::string sealed = sealFile(0x1234u, "payload bytes");
  auto ok = unsealFile(0x1234u, sealed, "f");
  ASSERT_TRUE(ok.isOk());
  EXPECT_EQ(*ok, "payload bytes");
  std::string flipped = sealed;
  flipped[18] ^= 1;
  EXPECT_EQ(unsealFile(0x1234u, flipped, "f").status().code(), StatusCode::kDataLoss);
  EXPECT_EQ(unsealFile(0x1234u, sealed.substr(0, sealed.size() - 1), "f").status().code(),
            StatusCode::kDataLoss);
  EXPECT_EQ(unsealFile(0x9999u, sealed, "f").status().code(), StatusCode::kDataLoss);
}

std::vector<std::pair<std::uint64_t, std::string>> readAll(const std::string& path, bool repair,
                                                           WalScan* scan_out = nullptr) {
  std::vector<std::pair<std::uint64_t, std::string>> out;
  auto scan = scanWalSegment(path, repair, [&](std::uint64_t seq, std::string_view p) {
    out.emplace_back(seq, std::string(p));
    return Status::ok();
  });
  EXPECT_TRUE(scan.isOk()) << scan.status().toString();
  if (scan_out && scan.isOk()) *scan_out = *scan;
  return out;
}

TEST(ApiWal, TornTailsAreCutAndLaterAppendsSurvive) {
  TempDir dir;
  WalWriter w;
  ASSERT_TRUE(w.open(dir.str(), 1, 1 << 20, true).isOk());
  for (std::uint64_t s = 1; s <= 5; ++s)
    ASSERT_TRUE(w.append(s, std::string(100 + s, static_cast<char>('a' + s))).isOk());
  w.close();
  const std::string path = walSegmentPath(dir.str(), 1);
  const auto full_size = std::filesystem::file_size(path);
  EXPECT_EQ(readAll(path, false).size(), 5u);

  // Cut the last record in the middle of its payload, then append garbage.
  std::filesystem::resize_file(path, full_size - 50);
  {
    std::ofstream out(path, std::ios::binary | std::ios::app);
    out << "garbage that is not a record";
  }
  WalScan scan;
  auto recs = readAll(path, true, &scan);
  ASSERT_EQ(recs.size(), 4u);
  for (std::uint64_t s = 1; s <= 4; ++s) {
    EXPECT_EQ(recs[s - 1].first, s);
    EXPECT_EQ(recs[s - 1].second, std::string(100 + s, static_cast<char>('a' + s)));
  }
  EXPECT_GT(scan.truncated_bytes, 0u);
  EXPECT_EQ(std::filesystem::file_size(path), scan.valid_bytes);

  // A flipped payload byte is a bad checksum: the record and everything after it go.
  {
    std::fstream f(path, std::ios::binary | std::ios::in | std::ios::out);
    f.seekp(static_cast<std::streamoff>(kWalHeaderBytes + 101 + kWalHeaderBytes + 5));
    f.put('X');
  }
  recs = readAll(path, true, &scan);
  EXPECT_EQ(recs.size(), 1u);

  // Appending after the repair gives readable records again.
  WalWriter w2;
  ASSERT_TRUE(w2.open(dir.str(), 2, 1 << 20, true).isOk());
  ASSERT_TRUE(w2.append(2, "two").isOk());
  ASSERT_TRUE(w2.append(3, "three").isOk());
  w2.close();
  const auto segs = listWalSegments(dir.str());
  ASSERT_EQ(segs.size(), 2u);
  EXPECT_EQ(segs[0].first_seq, 1u);
  EXPECT_EQ(segs[1].first_seq, 2u);
  recs = readAll(segs[1].path, false);
  ASSERT_EQ(recs.size(), 2u);
  EXPECT_EQ(recs[1].second, "three");
}

TEST(ApiWal, SegmentsRotateAtTheSizeLimit) {
  TempDir dir;
  WalWriter w;
  ASSERT_TRUE(w.open(dir.str(), 1, 4096, true).isOk());
  for (std::uint64_t s = 1; s <= 10; ++s) ASSERT_TRUE(w.append(s, std::string(1500, 'x')).isOk());
  w.close();
  const auto segs = listWalSegments(dir.str());
  ASSERT_GE(segs.size(), 3u);
  std::uint64_t next = 1;
  for (const auto& seg : segs) {
    EXPECT_EQ(seg.first_seq, next);
    next += readAll(seg.path, false).size();
  }
  EXPECT_EQ(next, 11u);
}

}  // namespace
}  // namespace adit::api::internal
