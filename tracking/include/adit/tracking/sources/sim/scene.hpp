// Simulator scenes: triangle meshes loaded from files (COLLADA, OBJ, PLY via assimp) and analytic
// primitives (rectangles, discs, spheres, cylinder patches) whose ray intersections are computed
// exactly in double precision, so artefacts like the ball bar have exact ground truth. A Scene
// is the Embree (version 3) acceleration structure over a SceneDescription; Embree and assimp stay
// inside the .cpp files.
//
// World frame W: metres, z up. Mesh files are brought into W by their unit (COLLADA
// <unit meter=...>, or an explicit override) and up axis (COLLADA <up_axis>, or an override).
#pragma once

#include <Eigen/Geometry>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <string>
#include <vector>

#include "adit/mapping/status.hpp"

namespace adit::tracking::sim {

// How a surface looks under the camera light. Albedo is the Lambertian reflectance in [0, 1].
struct Material {
  enum class Kind {
    kUniform,     // albedo everywhere
    kNoise,       // albedo * (1 + contrast * fbm(p_W / wavelength)), fbm in [-1, 1]
    kChessboard,  // rectangles only: chessboard squares of the primitive (see AnalyticPrimitive)
  };
  Kind kind = Kind::kNoise;
  double albedo = 0.5;
  double contrast = 0.9;           // kNoise: relative modulation
  double wavelength_m = 0.35;      // kNoise: longest octave's wavelength
  int octaves = 6;                 // kNoise: each octave halves the wavelength
  double roughness = 0.7;          // kNoise: amplitude ratio of successive octaves (rock: high)
  std::uint32_t texture_seed = 1;  // kNoise: different seeds give unrelated patterns
  double dark_albedo = 0.05;       // kChessboard: black squares (white squares use albedo)
};

struct TriangleMesh {
  std::string name;
  std::vector<Eigen::Vector3f> vertices_W;
  std::vector<Eigen::Vector3i> triangles;  // indices into vertices_W
  Material material;

  Eigen::AlignedBox3d bounds() const;
};

// Analytic primitives, each in its own frame P (T_W_P):
//   kRectangle: |x| <= half_x, |y| <= half_y, z = 0 (two-sided). With a kChessboard material the
//     squares are checker_size_m wide, (0, 0) is a corner between squares, and
//     checker_squares_x by checker_squares_y squares are centred on the origin; outside them the
//     rectangle is white (a border).
//   kDisc: x^2 + y^2 <= radius^2, z = 0 (two-sided).
//   kSphere: |p| = radius.
//   kCylinderPatch: the cylinder of radius `radius` whose axis is the line x = 0, z = radius
//     (parallel to y), the part with |y| <= half_y and z <= radius whose angle from the lowest
//     line (x = 0, z = 0) is at most half_angle_rad: a trough touching the origin, normal +z there.
struct AnalyticPrimitive {
  enum class Kind { kRectangle, kDisc, kSphere, kCylinderPatch };
  Kind kind = Kind::kRectangle;
  std::string name;
  Eigen::Isometry3d T_W_P = Eigen::Isometry3d::Identity();
  double half_x = 0.5, half_y = 0.5;  // kRectangle; half_y also kCylinderPatch
  double radius = 0.5;                // kDisc, kSphere, kCylinderPatch
  double half_angle_rad = 0.5;        // kCylinderPatch
  int checker_squares_x = 10, checker_squares_y = 7;
  double checker_size_m = 0.03;
  Material material{Material::Kind::kUniform, 0.8};
};

// Exact ray-primitive intersection in double precision: the smallest t in (t_min, t_max) with
// origin + t * dir on the primitive, and the unit normal there facing the ray. For tests and
// for the renderer's Embree user geometry.
bool intersectPrimitive(const AnalyticPrimitive& prim, const Eigen::Vector3d& origin_W,
                        const Eigen::Vector3d& dir_W, double t_min, double t_max, double* t,
                        Eigen::Vector3d* normal_W);

// --- What an artefact knows to be true --------------------------------------------------------

struct SphereTruth {
  std::string name;
  Eigen::Vector3d centre_W;
  double radius_m = 0;
};

struct GroundTruth {
  std::vector<SphereTruth> spheres;
  std::vector<Eigen::Vector3d> marker_centres_W;  // marker discs (ball bar plate)
  double sphere_centre_distance_m = 0;            // ball bar: |c1 - c2|
  // Chessboard inner corners in W, row-major (x fastest), the order of cv::findChessboardCorners
  // for a board seen upright.
  std::vector<Eigen::Vector3d> chessboard_corners_W;
  // Bent plate: the cylinder's axis (a point and a unit direction) and radius.
  Eigen::Vector3d cylinder_axis_point_W = Eigen::Vector3d::Zero();
  Eigen::Vector3d cylinder_axis_dir_W = Eigen::Vector3d::Zero();
  double cylinder_radius_m = 0;
  // Tunnels: drivable centrelines (floor level, z = 0 plus the floor), one polyline per drive.
  std::vector<std::vector<Eigen::Vector3d>> centrelines_W;
};

// Everything a Scene is built from. mesh_path / mesh_metres_per_unit / T_W_M name the mesh file
// the meshes came from (for dataset ground truth); empty for generated scenes.
struct SceneDescription {
  std::string name;
  std::vector<TriangleMesh> meshes;
  std::vector<AnalyticPrimitive> primitives;
  GroundTruth truth;
  std::string mesh_path;
  double mesh_metres_per_unit = 1.0;
  Eigen::Isometry3d T_W_M = Eigen::Isometry3d::Identity();

  Eigen::AlignedBox3d bounds() const;
  std::size_t triangleCount() const;
};

// --- Mesh files -------------------------------------------------------------------------------

enum class UpAxis { kFromFile, kY, kZ };

struct MeshLoadOptions {
  // Metres per file unit. 0: from the file (COLLADA <unit meter=...>; 1 for OBJ / PLY, which
  // carry no unit).
  double metres_per_unit = 0;
  // kFromFile: COLLADA <up_axis> (Y_UP is rotated to z up, Z_UP kept); OBJ / PLY are taken as
  // z up. kY / kZ override what the file says (edgar_mine.dae declares Z_UP but its vertices
  // are y up).
  UpAxis up_axis = UpAxis::kFromFile;
  Material material;  // given to every mesh of the file
};

struct LoadedMeshFile {
  SceneDescription scene;       // meshes in W; mesh_path, metres_per_unit and T_W_M filled in
  double file_metres_per_unit;  // what the file declares (1 when it says nothing)
  UpAxis file_up_axis;          // what the file declares (kZ when it says nothing)
};

// Loads every triangle of every mesh node (node transforms applied; points and lines dropped).
// assimp 5.2 applies COLLADA's unit as a scale on the root node and rotates Z_UP files to y up;
// this function reads <unit> and <up_axis> itself, undoes what assimp did and applies the
// options instead, so the result does not depend on assimp's conventions.
// Errors: kNotFound (no file), kDataLoss (assimp cannot read it or it has no triangles),
// kInvalidArgument (options.metres_per_unit negative or not finite).
StatusOr<LoadedMeshFile> loadMeshFile(const std::filesystem::path& path,
                                      const MeshLoadOptions& options = {});

// --- The Embree scene -------------------------------------------------------------------------

struct SceneHit {
  double t = 0;  // along the ray as given (unnormalised direction: t is in its units)
  Eigen::Vector3d normal_W = Eigen::Vector3d::Zero();  // unit, facing the ray
  int geometry = -1;  // -1: no hit; index into meshes, or meshes.size() + primitive index
};

class Scene {
 public:
  // Builds the acceleration structure (kInternal if Embree fails; kInvalidArgument for a mesh
  // index out of range or a non-finite vertex, naming the mesh).
  static StatusOr<std::shared_ptr<const Scene>> create(SceneDescription description);
  ~Scene();
  Scene(const Scene&) = delete;
  Scene& operator=(const Scene&) = delete;

  const SceneDescription& description() const { return desc_; }
  // The material of a hit's geometry and, for chessboards, its albedo at p_W.
  double albedoAt(int geometry, const Eigen::Vector3d& p_W) const;

  // One ray (slow path, for tests and tools; thread-safe).
  SceneHit intersect(const Eigen::Vector3d& origin_W, const Eigen::Vector3d& dir_W,
                     double t_max = 1e30) const;

  struct Impl;
  const Impl& impl() const { return *impl_; }

 private:
  explicit Scene(SceneDescription description);
  SceneDescription desc_;
  std::unique_ptr<Impl> impl_;
};

// Deterministic 3-D value noise, fractal sum of `octaves` octaves (amplitude ratio `gain`), in
// [-1, 1]; p in units of the longest wavelength. Exposed for tests.
float fbmNoise(const Eigen::Vector3f& p, int octaves, std::uint32_t seed, float gain = 0.5f);

}  // namespace adit::tracking::sim
