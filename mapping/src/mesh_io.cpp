#include "adit/mapping/mesh_io.hpp"

#include <algorithm>
#include <bit>
#include <cerrno>
#include <charconv>
#include <cstring>
#include <fstream>
#include <limits>
#include <sstream>
#include <stdexcept>
#include <vector>

// tinygltf is header-only; this is the one translation unit that compiles its implementation.
// Images are never written, so its stb_image dependencies are left out.
#define TINYGLTF_IMPLEMENTATION
#define TINYGLTF_NO_STB_IMAGE
#define TINYGLTF_NO_STB_IMAGE_WRITE
#define TINYGLTF_NO_EXTERNAL_IMAGE
#include <tiny_gltf.h>

namespace adit::mapping {

namespace {

// ---------------------------------------------------------------------------------------------
// Little-endian writing (PLY and glTF are little-endian whatever the host is).

template <class T>
void putLittle(char*& out, T value) {
  static_assert(std::is_trivially_copyable_v<T>);
  char bytes[sizeof(T)];
  std::memcpy(bytes, &value, sizeof(T));
  if constexpr (std::endian::native == std::endian::big) std::reverse(bytes, bytes + sizeof(T));
  std::memcpy(out, bytes, sizeof(T));
  out += sizeof(T);
}

bool hasNormals(const TriangleMesh& mesh) { return !mesh.normals_W.empty(); }

std::string encodePly(const TriangleMesh& mesh) {
  const bool normals = hasNormals(mesh);
  std::string header =
      "ply\nformat binary_little_endian 1.0\ncomment adit mesh, world frame W, metres\n"
      "element vertex " +
      std::to_string(mesh.vertices_W.size()) +
      "\nproperty float x\nproperty float y\nproperty float z\n";
  if (normals) header += "property float nx\nproperty float ny\nproperty float nz\n";
  header += "element face " + std::to_string(mesh.triangles.size()) +
            "\nproperty list uchar uint vertex_indices\nend_header\n";
  const std::size_t vertex_bytes = normals ? 24 : 12;
  std::string out;
  out.resize(header.size() + mesh.vertices_W.size() * vertex_bytes + mesh.triangles.size() * 13);
  std::memcpy(out.data(), header.data(), header.size());
  char* p = out.data() + header.size();
  for (std::size_t i = 0; i < mesh.vertices_W.size(); ++i) {
    for (int a = 0; a < 3; ++a) putLittle(p, mesh.vertices_W[i][a]);
    if (normals)
      for (int a = 0; a < 3; ++a) putLittle(p, mesh.normals_W[i][a]);
  }
  for (const auto& t : mesh.triangles) {
    putLittle(p, std::uint8_t{3});
    for (std::uint32_t v : t) putLittle(p, v);
  }
  return out;
}

void appendFloat(std::string& out, float v) {
  char buf[32];
  const auto res = std::to_chars(buf, buf + sizeof buf, v);  // shortest round-trip form
  out.append(buf, res.ptr);
}
void appendUint(std::string& out, std::uint64_t v) {
  char buf[24];
  const auto res = std::to_chars(buf, buf + sizeof buf, v);
  out.append(buf, res.ptr);
}

std::string encodeObj(const TriangleMesh& mesh) {
  const bool normals = hasNormals(mesh);
  std::string out;
  out.reserve(mesh.vertices_W.size() * (normals ? 72 : 36) +
              mesh.triangles.size() * (normals ? 48 : 28) + 64);
  out += "# adit mesh, world frame W, metres\n";
  for (const auto& v : mesh.vertices_W) {
    out += "v ";
    appendFloat(out, v.x());
    out += ' ';
    appendFloat(out, v.y());
    out += ' ';
    appendFloat(out, v.z());
    out += '\n';
  }
  for (const auto& n : mesh.normals_W) {
    out += "vn ";
    appendFloat(out, n.x());
    out += ' ';
    appendFloat(out, n.y());
    out += ' ';
    appendFloat(out, n.z());
    out += '\n';
  }
  for (const auto& t : mesh.triangles) {
    out += 'f';
    for (std::uint32_t i : t) {
      out += ' ';
      appendUint(out, std::uint64_t{i} + 1);
      if (normals) {
        out += "//";
        appendUint(out, std::uint64_t{i} + 1);
      }
    }
    out += '\n';
  }
  return out;
}

std::string encodeGlb(const TriangleMesh& mesh) {
  tinygltf::Model model;
  model.asset.version = "2.0";
  model.asset.generator = "adit";
  tinygltf::Scene scene;
  if (!mesh.triangles.empty()) {
    const bool normals = hasNormals(mesh);
    const std::size_t n = mesh.vertices_W.size();
    const std::size_t position_bytes = n * 12, normal_bytes = normals ? n * 12 : 0;
    const std::size_t index_bytes = mesh.triangles.size() * 12;
    const std::size_t total = position_bytes + normal_bytes + index_bytes;
    // GLB chunk lengths are 32-bit; leave room for the header and the JSON chunk.
    if (total > std::numeric_limits<std::uint32_t>::max() - (1u << 20))
      throw std::length_error("mesh too large for a GLB file (4 GiB)");

    tinygltf::Buffer buffer;
    buffer.data.resize(total);
    char* p = reinterpret_cast<char*>(buffer.data.data());
    Eigen::Vector3f lo = Eigen::Vector3f::Constant(std::numeric_limits<float>::infinity());
    Eigen::Vector3f hi = -lo;
    for (const auto& v : mesh.vertices_W) {
      for (int a = 0; a < 3; ++a) putLittle(p, v[a]);
      lo = lo.cwiseMin(v);
      hi = hi.cwiseMax(v);
    }
    for (const auto& v : mesh.normals_W)
      for (int a = 0; a < 3; ++a) putLittle(p, v[a]);
    for (const auto& t : mesh.triangles)
      for (std::uint32_t i : t) putLittle(p, i);
    model.buffers.push_back(std::move(buffer));

    auto addView = [&](std::size_t offset, std::size_t length, int target) {
      tinygltf::BufferView view;
      view.buffer = 0;
      view.byteOffset = offset;
      view.byteLength = length;
      view.target = target;
      model.bufferViews.push_back(view);
      return static_cast<int>(model.bufferViews.size() - 1);
    };
    auto addAccessor = [&](int view, int component, int type, std::size_t count) {
      tinygltf::Accessor acc;
      acc.bufferView = view;
      acc.byteOffset = 0;
      acc.componentType = component;
      acc.type = type;
      acc.count = count;
      model.accessors.push_back(acc);
      return static_cast<int>(model.accessors.size() - 1);
    };
    tinygltf::Primitive primitive;
    primitive.mode = TINYGLTF_MODE_TRIANGLES;
    const int pos = addAccessor(addView(0, position_bytes, TINYGLTF_TARGET_ARRAY_BUFFER),
                                TINYGLTF_COMPONENT_TYPE_FLOAT, TINYGLTF_TYPE_VEC3, n);
    model.accessors[static_cast<std::size_t>(pos)].minValues = {lo.x(), lo.y(), lo.z()};
    model.accessors[static_cast<std::size_t>(pos)].maxValues = {hi.x(), hi.y(), hi.z()};
    primitive.attributes["POSITION"] = pos;
    if (normals)
      primitive.attributes["NORMAL"] =
          addAccessor(addView(position_bytes, normal_bytes, TINYGLTF_TARGET_ARRAY_BUFFER),
                      TINYGLTF_COMPONENT_TYPE_FLOAT, TINYGLTF_TYPE_VEC3, n);
    primitive.indices = addAccessor(
        addView(position_bytes + normal_bytes, index_bytes, TINYGLTF_TARGET_ELEMENT_ARRAY_BUFFER),
        TINYGLTF_COMPONENT_TYPE_UNSIGNED_INT, TINYGLTF_TYPE_SCALAR, mesh.triangles.size() * 3);
    tinygltf::Mesh gltf_mesh;
    gltf_mesh.name = "adit_mesh";
    gltf_mesh.primitives.push_back(std::move(primitive));
    model.meshes.push_back(std::move(gltf_mesh));
    tinygltf::Node node;
    node.mesh = 0;
    model.nodes.push_back(std::move(node));
    scene.nodes.push_back(0);
  }
  model.scenes.push_back(std::move(scene));
  model.defaultScene = 0;

  std::ostringstream os(std::ios::binary);
  tinygltf::TinyGLTF writer;
  if (!writer.WriteGltfSceneToStream(&model, os, /*prettyPrint=*/false, /*writeBinary=*/true))
    throw std::runtime_error("tinygltf failed to serialise the mesh");
  return std::move(os).str();
}

// ---------------------------------------------------------------------------------------------
// PLY reading.

enum class PlyType { kInt8, kUint8, kInt16, kUint16, kInt32, kUint32, kFloat32, kFloat64 };

bool parsePlyType(std::string_view s, PlyType& t) {
  static const std::pair<std::string_view, PlyType> kNames[] = {
      {"char", PlyType::kInt8},      {"int8", PlyType::kInt8},       {"uchar", PlyType::kUint8},
      {"uint8", PlyType::kUint8},    {"short", PlyType::kInt16},     {"int16", PlyType::kInt16},
      {"ushort", PlyType::kUint16},  {"uint16", PlyType::kUint16},   {"int", PlyType::kInt32},
      {"int32", PlyType::kInt32},    {"uint", PlyType::kUint32},     {"uint32", PlyType::kUint32},
      {"float", PlyType::kFloat32},  {"float32", PlyType::kFloat32}, {"double", PlyType::kFloat64},
      {"float64", PlyType::kFloat64}};
  for (const auto& [name, type] : kNames)
    if (s == name) {
      t = type;
      return true;
    }
  return false;
}

std::size_t plyTypeSize(PlyType t) {
  switch (t) {
    case PlyType::kInt8:
    case PlyType::kUint8:
      return 1;
    case PlyType::kInt16:
    case PlyType::kUint16:
      return 2;
    case PlyType::kInt32:
    case PlyType::kUint32:
    case PlyType::kFloat32:
      return 4;
    case PlyType::kFloat64:
      return 8;
  }
  return 0;
}

struct PlyProperty {
  std::string name;
  PlyType type = PlyType::kFloat32;
  bool list = false;
  PlyType count_type = PlyType::kUint8;
};

struct PlyElement {
  std::string name;
  std::uint64_t count = 0;
  std::vector<PlyProperty> properties;
};

enum class PlyEncoding { kAscii, kLittle, kBig };

// One value of a property, kept exactly: integers as int64, floats as their own type.
struct PlyValue {
  double real = 0;  // every type, for positions (float32 -> double is exact)
  std::int64_t integer = 0;
  bool is_integer = false;
};

class PlyBody {
 public:
  PlyBody(const char* begin, const char* end, PlyEncoding encoding)
      : p_(begin), end_(end), encoding_(encoding) {}

  bool read(PlyType type, PlyValue& v) {
    return encoding_ == PlyEncoding::kAscii ? readAscii(type, v) : readBinary(type, v);
  }

 private:
  bool readBinary(PlyType type, PlyValue& v) {
    const std::size_t size = plyTypeSize(type);
    unsigned char b[8];
    // (size <= 8 always; saying so also stops GCC 12's -Wstringop-overflow at -march=x86-64-v3)
    if (size > sizeof b || static_cast<std::size_t>(end_ - p_) < size) return false;
    std::memcpy(b, p_, size);
    p_ += size;
    const bool swap = (encoding_ == PlyEncoding::kBig) != (std::endian::native == std::endian::big);
    if (swap) std::reverse(b, b + size);
    auto as = [&](auto zero) {
      decltype(zero) x;
      std::memcpy(&x, b, sizeof x);
      return x;
    };
    v.is_integer = true;
    switch (type) {
      case PlyType::kInt8:
        v.integer = as(std::int8_t{});
        break;
      case PlyType::kUint8:
        v.integer = as(std::uint8_t{});
        break;
      case PlyType::kInt16:
        v.integer = as(std::int16_t{});
        break;
      case PlyType::kUint16:
        v.integer = as(std::uint16_t{});
        break;
      case PlyType::kInt32:
        v.integer = as(std::int32_t{});
        break;
      case PlyType::kUint32:
        v.integer = as(std::uint32_t{});
        break;
      case PlyType::kFloat32:
        v.is_integer = false;
        v.real = static_cast<double>(as(float{}));
        return true;
      case PlyType::kFloat64:
        v.is_integer = false;
        v.real = as(double{});
        return true;
    }
    v.real = static_cast<double>(v.integer);
    return true;
  }

  bool readAscii(PlyType type, PlyValue& v) {
    while (p_ < end_ && (*p_ == ' ' || *p_ == '\t' || *p_ == '\n' || *p_ == '\r')) ++p_;
    const char* tok = p_;
    while (p_ < end_ && !(*p_ == ' ' || *p_ == '\t' || *p_ == '\n' || *p_ == '\r')) ++p_;
    if (tok == p_) return false;
    if (type == PlyType::kFloat32) {
      float f;
      const auto r = std::from_chars(tok, p_, f);
      if (r.ec != std::errc() || r.ptr != p_) return false;
      v.is_integer = false;
      v.real = static_cast<double>(f);
      return true;
    }
    if (type == PlyType::kFloat64) {
      const auto r = std::from_chars(tok, p_, v.real);
      v.is_integer = false;
      return r.ec == std::errc() && r.ptr == p_;
    }
    const auto r = std::from_chars(tok, p_, v.integer);
    v.is_integer = true;
    v.real = static_cast<double>(v.integer);
    return r.ec == std::errc() && r.ptr == p_;
  }

  const char* p_;
  const char* end_;
  PlyEncoding encoding_;
};

Status dataLoss(const std::string& path, const std::string& what) {
  return Status(StatusCode::kDataLoss, path + ": " + what, path);
}

}  // namespace

StatusOr<MeshFormat> parseMeshFormat(std::string_view name) {
  std::string lower(name);
  std::transform(lower.begin(), lower.end(), lower.begin(), [](char c) {
    return (c >= 'A' && c <= 'Z') ? static_cast<char>(c - 'A' + 'a') : c;
  });
  if (lower == "ply") return MeshFormat::kPly;
  if (lower == "obj") return MeshFormat::kObj;
  if (lower == "glb") return MeshFormat::kGlb;
  return Status::invalidArgument(
      "format", "unknown mesh format '" + std::string(name) + "' (use ply, obj or glb)");
}

const char* meshFormatName(MeshFormat format) {
  switch (format) {
    case MeshFormat::kPly:
      return "ply";
    case MeshFormat::kObj:
      return "obj";
    case MeshFormat::kGlb:
      return "glb";
  }
  return "unknown";
}

const char* meshFormatMimeType(MeshFormat format) {
  switch (format) {
    case MeshFormat::kPly:
      return "application/ply";
    case MeshFormat::kObj:
      return "model/obj";
    case MeshFormat::kGlb:
      return "model/gltf-binary";
  }
  return "application/octet-stream";
}

Status validateMesh(const TriangleMesh& mesh) {
  if (!mesh.normals_W.empty() && mesh.normals_W.size() != mesh.vertices_W.size())
    return Status::invalidArgument("mesh.normals_W", "must be empty or have one normal per vertex");
  const std::size_t n = mesh.vertices_W.size();
  for (const auto& t : mesh.triangles)
    for (std::uint32_t i : t)
      if (i >= n)
        return Status::invalidArgument("mesh.triangles",
                                       "vertex index " + std::to_string(i) + " out of range");
  return Status::ok();
}

std::string encodeMesh(const TriangleMesh& mesh, MeshFormat format) {
  if (Status s = validateMesh(mesh); !s) throw std::invalid_argument(s.toString());
  switch (format) {
    case MeshFormat::kPly:
      return encodePly(mesh);
    case MeshFormat::kObj:
      return encodeObj(mesh);
    case MeshFormat::kGlb:
      return encodeGlb(mesh);
  }
  throw std::invalid_argument("unknown MeshFormat");
}

Status writeMesh(const TriangleMesh& mesh, const std::string& path, MeshFormat format) {
  if (Status s = validateMesh(mesh); !s) return s;
  std::string bytes;
  try {
    bytes = encodeMesh(mesh, format);
  } catch (const std::length_error& e) {
    return Status(StatusCode::kResourceExhausted, path + ": " + e.what(), path);
  }
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  if (!out)
    return Status(StatusCode::kUnavailable,
                  "cannot open " + path + " for writing: " + std::strerror(errno), path);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  out.close();
  if (!out)
    return Status(StatusCode::kUnavailable, "cannot write " + path + ": " + std::strerror(errno),
                  path);
  return Status::ok();
}

StatusOr<TriangleMesh> readPly(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in)
    return Status(StatusCode::kNotFound, "cannot open " + path + ": " + std::strerror(errno), path);
  std::string data((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (in.bad()) return dataLoss(path, "read error");

  // Header: lines up to "end_header".
  std::size_t pos = 0;
  auto nextLine = [&](std::string_view& line) {
    if (pos >= data.size()) return false;
    std::size_t eol = data.find('\n', pos);
    if (eol == std::string::npos) return false;
    line = std::string_view(data).substr(pos, eol - pos);
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    pos = eol + 1;
    return true;
  };
  auto split = [](std::string_view line) {
    std::vector<std::string_view> words;
    std::size_t i = 0;
    while (i < line.size()) {
      while (i < line.size() && (line[i] == ' ' || line[i] == '\t')) ++i;
      const std::size_t b = i;
      while (i < line.size() && line[i] != ' ' && line[i] != '\t') ++i;
      if (i > b) words.push_back(line.substr(b, i - b));
    }
    return words;
  };
  std::string_view line;
  if (!nextLine(line) || line != "ply")
    return dataLoss(path, "not a PLY file (missing 'ply' magic)");
  PlyEncoding encoding = PlyEncoding::kAscii;
  bool have_format = false;
  std::vector<PlyElement> elements;
  while (true) {
    if (!nextLine(line)) return dataLoss(path, "header ends before end_header");
    const auto w = split(line);
    if (w.empty()) continue;
    if (w[0] == "end_header") break;
    if (w[0] == "comment" || w[0] == "obj_info") continue;
    if (w[0] == "format") {
      if (w.size() < 2) return dataLoss(path, "bad format line");
      if (w[1] == "ascii")
        encoding = PlyEncoding::kAscii;
      else if (w[1] == "binary_little_endian")
        encoding = PlyEncoding::kLittle;
      else if (w[1] == "binary_big_endian")
        encoding = PlyEncoding::kBig;
      else
        return dataLoss(path, "unknown format '" + std::string(w[1]) + "'");
      have_format = true;
    } else if (w[0] == "element") {
      if (w.size() != 3) return dataLoss(path, "bad element line");
      PlyElement e;
      e.name = std::string(w[1]);
      const auto r = std::from_chars(w[2].data(), w[2].data() + w[2].size(), e.count);
      if (r.ec != std::errc()) return dataLoss(path, "bad element count");
      elements.push_back(std::move(e));
    } else if (w[0] == "property") {
      if (elements.empty()) return dataLoss(path, "property before any element");
      PlyProperty p;
      if (w.size() == 5 && w[1] == "list") {
        p.list = true;
        if (!parsePlyType(w[2], p.count_type) || !parsePlyType(w[3], p.type))
          return dataLoss(path, "bad list property types");
        p.name = std::string(w[4]);
      } else if (w.size() == 3) {
        if (!parsePlyType(w[1], p.type))
          return dataLoss(path, "unknown property type '" + std::string(w[1]) + "'");
        p.name = std::string(w[2]);
      } else {
        return dataLoss(path, "bad property line");
      }
      elements.back().properties.push_back(std::move(p));
    } else {
      return dataLoss(path, "unknown header keyword '" + std::string(w[0]) + "'");
    }
  }
  if (!have_format) return dataLoss(path, "no format line");

  TriangleMesh mesh;
  bool have_vertices = false;
  PlyBody body(data.data() + pos, data.data() + data.size(), encoding);
  PlyValue v;
  for (const PlyElement& e : elements) {
    int ix[6] = {-1, -1, -1, -1, -1, -1};  // x y z nx ny nz
    int face_list = -1;
    const bool is_vertex = e.name == "vertex", is_face = e.name == "face";
    for (std::size_t k = 0; k < e.properties.size(); ++k) {
      const PlyProperty& p = e.properties[k];
      static const char* kNames[6] = {"x", "y", "z", "nx", "ny", "nz"};
      if (is_vertex && !p.list)
        for (int a = 0; a < 6; ++a)
          if (p.name == kNames[a]) ix[a] = static_cast<int>(k);
      if (is_face && p.list && (p.name == "vertex_indices" || p.name == "vertex_index"))
        face_list = static_cast<int>(k);
    }
    const bool with_normals = ix[3] >= 0 && ix[4] >= 0 && ix[5] >= 0;
    if (is_vertex) {
      if (ix[0] < 0 || ix[1] < 0 || ix[2] < 0)
        return Status(StatusCode::kInvalidArgument, path + ": vertex element without x, y, z",
                      path);
      have_vertices = true;
      // Guard the allocation against a corrupt count: every vertex takes at least one byte.
      if (e.count > data.size()) return dataLoss(path, "vertex count exceeds the file size");
      mesh.vertices_W.reserve(static_cast<std::size_t>(e.count));
      if (with_normals) mesh.normals_W.reserve(static_cast<std::size_t>(e.count));
    }
    std::vector<std::uint32_t> polygon;
    for (std::uint64_t item = 0; item < e.count; ++item) {
      double values[6] = {0, 0, 0, 0, 0, 0};
      for (std::size_t k = 0; k < e.properties.size(); ++k) {
        const PlyProperty& p = e.properties[k];
        if (!p.list) {
          if (!body.read(p.type, v)) return dataLoss(path, "truncated " + e.name + " data");
          for (int a = 0; a < 6; ++a)
            if (ix[a] == static_cast<int>(k)) values[a] = v.real;
          continue;
        }
        if (!body.read(p.count_type, v) || !v.is_integer || v.integer < 0)
          return dataLoss(path, "bad list count in " + e.name);
        const auto count = static_cast<std::size_t>(v.integer);
        const bool keep = static_cast<int>(k) == face_list;
        polygon.clear();
        for (std::size_t j = 0; j < count; ++j) {
          if (!body.read(p.type, v)) return dataLoss(path, "truncated " + e.name + " data");
          if (keep) {
            if (!v.is_integer || v.integer < 0 ||
                v.integer > std::numeric_limits<std::uint32_t>::max())
              return Status(StatusCode::kInvalidArgument, path + ": bad face index", path);
            polygon.push_back(static_cast<std::uint32_t>(v.integer));
          }
        }
        if (keep)
          for (std::size_t j = 1; j + 1 < polygon.size(); ++j)
            mesh.triangles.push_back({polygon[0], polygon[j], polygon[j + 1]});
      }
      if (is_vertex) {
        mesh.vertices_W.emplace_back(static_cast<float>(values[0]), static_cast<float>(values[1]),
                                     static_cast<float>(values[2]));
        if (with_normals)
          mesh.normals_W.emplace_back(static_cast<float>(values[3]), static_cast<float>(values[4]),
                                      static_cast<float>(values[5]));
      }
    }
  }
  if (!have_vertices)
    return Status(StatusCode::kInvalidArgument, path + ": no vertex element", path);
  for (const auto& t : mesh.triangles)
    for (std::uint32_t i : t)
      if (i >= mesh.vertices_W.size())
        return Status(StatusCode::kInvalidArgument,
                      path + ": face index " + std::to_string(i) + " out of range", path);
  return mesh;
}

}  // namespace adit::mapping
