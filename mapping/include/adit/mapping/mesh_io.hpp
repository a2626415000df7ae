// Mesh export (binary PLY, OBJ, glTF binary) and a small PLY reader.
//
// Formats (vertex positions in the world frame W, metres; no axis conversion, so a glTF
// viewer that assumes +y up shows a z-up map lying on its side unless it is told otherwise):
//   * kPly: binary little-endian PLY; vertex: float x y z [float nx ny nz]; face: uchar count,
//     uint (32-bit) indices.
//   * kObj: Wavefront OBJ text: "v x y z", "vn nx ny nz", "f a//a b//b c//c" (1-based); floats
//     printed in the shortest form that reads back to the same float.
//   * kGlb: glTF 2.0 binary container (tinygltf): one mesh, one triangle primitive with POSITION
//     (with min/max), NORMAL when present and uint32 indices, one node, one scene. An empty
//     mesh gives a valid file with an empty scene (glTF accessors cannot be empty).
// Triangles keep their orientation (counter-clockwise seen from outside, as glTF expects).
//
// Thread safety: all functions are reentrant.
#pragma once

#include <string>
#include <string_view>

#include "adit/mapping/mesh.hpp"
#include "adit/mapping/status.hpp"

namespace adit::mapping {

enum class MeshFormat { kPly, kObj, kGlb };

// "ply", "obj" or "glb" (ASCII case-insensitive); else kInvalidArgument naming field "format".
StatusOr<MeshFormat> parseMeshFormat(std::string_view name);
const char* meshFormatName(MeshFormat format);      // "ply", "obj", "glb"
const char* meshFormatMimeType(MeshFormat format);  // for HTTP bodies

// OK when every triangle index is in range and normals are empty or one per vertex; else
// kInvalidArgument naming "mesh.triangles" or "mesh.normals_W".
Status validateMesh(const TriangleMesh& mesh);

// The file's bytes. Precondition: validateMesh(mesh) is OK (throws std::invalid_argument
// otherwise; a mesh from the mesher always is). Throws std::length_error for a GLB over 4 GiB.
std::string encodeMesh(const TriangleMesh& mesh, MeshFormat format);

// Writes encodeMesh(mesh, format) to `path` (replaced if it exists). Errors: an invalid mesh
// (kInvalidArgument), a GLB over 4 GiB (kResourceExhausted), a path that cannot be written
// (kUnavailable; the status's field and message name the path).
Status writeMesh(const TriangleMesh& mesh, const std::string& path, MeshFormat format);

// Reads a PLY file: binary little-/big-endian or ASCII; vertex x y z of any numeric type,
// nx ny nz when present (all three); faces as a list property named vertex_indices or
// vertex_index, polygons fan-triangulated; other elements and properties are skipped.
// Errors name the path: kNotFound (missing file), kDataLoss (truncated or malformed),
// kInvalidArgument (valid PLY without x y z vertices, or with out-of-range face indices).
StatusOr<TriangleMesh> readPly(const std::string& path);

}  // namespace adit::mapping
