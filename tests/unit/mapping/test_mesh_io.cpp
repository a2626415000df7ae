// Mesh export: PLY / OBJ / GLB read back by an independent reader (assimp), our PLY reader's
// exact round trip, ASCII and big-endian PLY input, and the error statuses.
#include <assimp/postprocess.h>
#include <assimp/scene.h>
#include <gtest/gtest.h>
#include <assimp/Importer.hpp>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>

#include "adit/mapping/integrators.hpp"
#include "adit/mapping/mesh_io.hpp"
#include "adit/mapping/mesher.hpp"
#include "support/scenes.hpp"

namespace adit::mapping {
namespace {

namespace fs = std::filesystem;

// A latitude-longitude sphere: distinct vertices (so an importer that joins identical vertices
// keeps them all), unit radial normals, triangles counter-clockwise seen from outside.
TriangleMesh uvSphere(int rings, int segments, float radius) {
  TriangleMesh m;
  m.vertices_W.emplace_back(0.0f, 0.0f, radius);
  m.normals_W.emplace_back(0.0f, 0.0f, 1.0f);
  for (int r = 1; r < rings; ++r) {
    const double theta = M_PI * r / rings;
    for (int s = 0; s < segments; ++s) {
      const double phi = 2 * M_PI * s / segments;
      const Eigen::Vector3d n(std::sin(theta) * std::cos(phi), std::sin(theta) * std::sin(phi),
                              std::cos(theta));
      m.normals_W.push_back(n.cast<float>());
      m.vertices_W.push_back((n * radius + Eigen::Vector3d(0.25, -1.5, 3.0)).cast<float>());
    }
  }
  m.vertices_W.emplace_back(0.0f, 0.0f, -radius);
  m.normals_W.emplace_back(0.0f, 0.0f, -1.0f);
  m.vertices_W.front() += Eigen::Vector3f(0.25f, -1.5f, 3.0f);
  m.vertices_W.back() += Eigen::Vector3f(0.25f, -1.5f, 3.0f);
  auto ring = [&](int r, int s) {
    return static_cast<std::uint32_t>(1 + (r - 1) * segments + (s % segments));
  };
  const auto south = static_cast<std::uint32_t>(m.vertices_W.size() - 1);
  for (int s = 0; s < segments; ++s) {
    m.triangles.push_back({0, ring(1, s), ring(1, s + 1)});
    for (int r = 1; r + 1 < rings; ++r) {
      m.triangles.push_back({ring(r, s), ring(r + 1, s), ring(r + 1, s + 1)});
      m.triangles.push_back({ring(r, s), ring(r + 1, s + 1), ring(r, s + 1)});
    }
    m.triangles.push_back({ring(rings - 1, s), south, ring(rings - 1, s + 1)});
  }
  return m;
}

std::string tempPath(const std::string& name) {
  return (fs::path(::testing::TempDir()) / name).string();
}

void writeFile(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

struct Imported {
  std::size_t vertices = 0, triangles = 0;
  std::vector<Eigen::Vector3f> positions;
};

Imported summarise(const aiScene* scene) {
  Imported out;
  for (unsigned m = 0; m < scene->mNumMeshes; ++m) {
    const aiMesh* mesh = scene->mMeshes[m];
    out.vertices += mesh->mNumVertices;
    for (unsigned f = 0; f < mesh->mNumFaces; ++f)
      out.triangles += mesh->mFaces[f].mNumIndices == 3 ? 1 : 0;
    for (unsigned v = 0; v < mesh->mNumVertices; ++v)
      out.positions.emplace_back(mesh->mVertices[v].x, mesh->mVertices[v].y, mesh->mVertices[v].z);
  }
  return out;
}

constexpr unsigned kImportFlags = aiProcess_JoinIdenticalVertices | aiProcess_Triangulate;

void expectSamePositions(const std::vector<Eigen::Vector3f>& ours,
                         const std::vector<Eigen::Vector3f>& theirs) {
  ASSERT_EQ(ours.size(), theirs.size());
  for (const auto& p : ours) {
    float best = 1e30f;
    for (const auto& q : theirs) best = std::min(best, (p - q).norm());
    EXPECT_LT(best, 1e-5f);
  }
}

// (d) Each format read back by assimp gives the same vertex and triangle counts and positions.
TEST(MeshIo, AssimpReadsEveryFormat) {
  const TriangleMesh mesh = uvSphere(12, 20, 0.7f);
  for (const bool normals : {true, false}) {
    TriangleMesh m = mesh;
    if (!normals) m.normals_W.clear();
    for (const MeshFormat format : {MeshFormat::kPly, MeshFormat::kObj, MeshFormat::kGlb}) {
      SCOPED_TRACE(std::string(meshFormatName(format)) +
                   (normals ? " with normals" : " without normals"));
      const std::string path = tempPath(std::string("adit_mesh_io.") + meshFormatName(format));
      ASSERT_TRUE(writeMesh(m, path, format).isOk());
      Assimp::Importer importer;
      const aiScene* scene = importer.ReadFile(path, kImportFlags);
      ASSERT_NE(scene, nullptr) << importer.GetErrorString();
      const Imported got = summarise(scene);
      EXPECT_EQ(got.vertices, m.vertexCount());
      EXPECT_EQ(got.triangles, m.triangleCount());
      expectSamePositions(m.vertices_W, got.positions);
      ASSERT_EQ(scene->mNumMeshes, 1u);
      EXPECT_EQ(scene->mMeshes[0]->HasNormals(), normals);

      // The in-memory bytes are the file's bytes.
      const std::string bytes = encodeMesh(m, format);
      std::ifstream in(path, std::ios::binary);
      const std::string file((std::istreambuf_iterator<char>(in)),
                             std::istreambuf_iterator<char>());
      EXPECT_EQ(bytes, file);
      Assimp::Importer memory_importer;
      const aiScene* from_memory = memory_importer.ReadFileFromMemory(
          bytes.data(), bytes.size(), kImportFlags, meshFormatName(format));
      ASSERT_NE(from_memory, nullptr) << memory_importer.GetErrorString();
      EXPECT_EQ(summarise(from_memory).triangles, m.triangleCount());
    }
  }
}

TEST(MeshIo, GlbIsWellFormed) {
  for (const TriangleMesh& m : {uvSphere(6, 8, 1.0f), TriangleMesh{}}) {
    const std::string glb = encodeMesh(m, MeshFormat::kGlb);
    ASSERT_GE(glb.size(), 20u);
    EXPECT_EQ(glb.substr(0, 4), "glTF");
    std::uint32_t version, length;
    std::memcpy(&version, glb.data() + 4, 4);
    std::memcpy(&length, glb.data() + 8, 4);
    EXPECT_EQ(version, 2u);
    EXPECT_EQ(length, glb.size());
    EXPECT_EQ(glb.size() % 4, 0u);
  }
}

// readPly gives back exactly what writeMesh wrote, for a mesher mesh too.
TEST(MeshIo, PlyRoundTripIsExact) {
  VolumeConfig cfg;
  cfg.voxel_size_m = 0.05;
  cfg.truncation_m = 0.15;
  TsdfVolume volume(cfg);
  const test::SphereShape sphere(Eigen::Vector3d(0.1, 0.2, -0.05), 0.6);
  const Eigen::Vector3d origin(2.0, 0.3, 0.4);
  const auto points =
      test::scanPoints(sphere, origin, Eigen::Vector3d(0.1, 0.2, -0.05) - origin, 0.35, 20000, 9);
  ASSERT_TRUE(integratePoints(volume, Eigen::Isometry3d::Identity(), origin, points, {}).isOk());
  const TriangleMesh from_mesher = extractMesh(volume);
  ASSERT_FALSE(from_mesher.empty());
  TriangleMesh no_normals = uvSphere(5, 7, 2.0f);
  no_normals.normals_W.clear();
  for (const TriangleMesh& m : {from_mesher, uvSphere(9, 11, 0.3f), no_normals, TriangleMesh{}}) {
    const std::string path = tempPath("adit_round_trip.ply");
    ASSERT_TRUE(writeMesh(m, path, MeshFormat::kPly).isOk());
    const auto back = readPly(path);
    ASSERT_TRUE(back.isOk()) << back.status().toString();
    EXPECT_EQ(back->vertices_W, m.vertices_W);
    EXPECT_EQ(back->normals_W, m.normals_W);
    EXPECT_EQ(back->triangles, m.triangles);
  }
}

TEST(MeshIo, ReadsAsciiPlyWithPolygonsAndExtraData) {
  const std::string path = tempPath("adit_ascii.ply");
  writeFile(path,
            "ply\r\nformat ascii 1.0\r\ncomment hand written\r\nelement vertex 5\r\n"
            "property double x\r\nproperty double y\r\nproperty double z\r\nproperty uchar red\r\n"
            "element face 2\r\nproperty list uchar int vertex_indices\r\nproperty float quality\r\n"
            "element edge 1\r\nproperty int vertex1\r\nproperty int vertex2\r\nend_header\r\n"
            "0 0 0 255\r\n1 0 0 0\r\n1 1 0 7\r\n0 1 0 9\r\n0.5 0.5 1.25 1\r\n"
            "4 0 1 2 3 0.5\r\n3 0 1 4 1\r\n0 1\r\n");
  const auto m = readPly(path);
  ASSERT_TRUE(m.isOk()) << m.status().toString();
  ASSERT_EQ(m->vertexCount(), 5u);
  EXPECT_TRUE(m->normals_W.empty());
  EXPECT_EQ(m->vertices_W[4], Eigen::Vector3f(0.5f, 0.5f, 1.25f));
  const std::vector<std::array<std::uint32_t, 3>> expected = {{0, 1, 2}, {0, 2, 3}, {0, 1, 4}};
  EXPECT_EQ(m->triangles, expected);
}

TEST(MeshIo, ReadsBigEndianPly) {
  std::string body;
  auto putBig = [&](auto v) {
    char b[sizeof v];
    std::memcpy(b, &v, sizeof v);
    std::reverse(b, b + sizeof v);  // this test host is little-endian
    body.append(b, sizeof v);
  };
  const float xyz[3][3] = {{1.5f, -2.0f, 0.25f}, {3.0f, 4.0f, 5.0f}, {-1.0f, 0.0f, 1e-3f}};
  for (const auto& v : xyz)
    for (float c : v) putBig(c);
  putBig(std::uint8_t{3});
  for (std::uint32_t i : {2u, 1u, 0u}) putBig(i);
  const std::string path = tempPath("adit_big.ply");
  writeFile(
      path,
      "ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
      "property float z\nelement face 1\nproperty list uchar uint vertex_index\nend_header\n" +
          body);
  const auto m = readPly(path);
  ASSERT_TRUE(m.isOk()) << m.status().toString();
  ASSERT_EQ(m->vertexCount(), 3u);
  EXPECT_EQ(m->vertices_W[2], Eigen::Vector3f(-1.0f, 0.0f, 1e-3f));
  ASSERT_EQ(m->triangleCount(), 1u);
  EXPECT_EQ(m->triangles[0], (std::array<std::uint32_t, 3>{2, 1, 0}));
}

TEST(MeshIo, Errors) {
  const TriangleMesh m = uvSphere(4, 5, 1.0f);
  const std::string bad_dir = "/nonexistent_adit_dir/out.ply";
  const Status unwritable = writeMesh(m, bad_dir, MeshFormat::kPly);
  EXPECT_FALSE(unwritable.isOk());
  EXPECT_EQ(unwritable.field(), bad_dir);
  EXPECT_NE(unwritable.message().find(bad_dir), std::string::npos);

  TriangleMesh broken = m;
  broken.triangles.push_back({0, 1, 999});
  EXPECT_EQ(writeMesh(broken, tempPath("x.ply"), MeshFormat::kObj).field(), "mesh.triangles");
  EXPECT_THROW(encodeMesh(broken, MeshFormat::kGlb), std::invalid_argument);
  broken = m;
  broken.normals_W.pop_back();
  EXPECT_EQ(validateMesh(broken).field(), "mesh.normals_W");

  const auto missing = readPly("/nonexistent_adit_dir/in.ply");
  EXPECT_EQ(missing.status().code(), StatusCode::kNotFound);
  EXPECT_EQ(missing.status().field(), "/nonexistent_adit_dir/in.ply");

  std::string bytes = encodeMesh(m, MeshFormat::kPly);
  const std::string path = tempPath("adit_truncated.ply");
  writeFile(path, bytes.substr(0, bytes.size() - 5));
  const auto truncated = readPly(path);
  EXPECT_EQ(truncated.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(truncated.status().message().find(path), std::string::npos);

  writeFile(path, "solid not a ply\n");
  EXPECT_EQ(readPly(path).status().code(), StatusCode::kDataLoss);
  writeFile(path,
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty "
            "float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n3 0 0 5\n");
  EXPECT_EQ(readPly(path).status().code(), StatusCode::kInvalidArgument);
}

TEST(MeshIo, ParseFormat) {
  EXPECT_EQ(*parseMeshFormat("ply"), MeshFormat::kPly);
  EXPECT_EQ(*parseMeshFormat("OBJ"), MeshFormat::kObj);
  EXPECT_EQ(*parseMeshFormat("Glb"), MeshFormat::kGlb);
  const auto bad = parseMeshFormat("stl");
  ASSERT_FALSE(bad.isOk());
  EXPECT_EQ(bad.status().field(), "format");
  EXPECT_EQ(std::string(meshFormatMimeType(MeshFormat::kGlb)), "model/gltf-binary");
}

}  // namespace
}  // namespace adit::mapping
