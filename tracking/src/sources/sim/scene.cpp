#include "adit/tracking/sources/sim/scene.hpp"

#include <assimp/postprocess.h>
#include <assimp/scene.h>

#include <algorithm>
#include <assimp/Importer.hpp>
#include <cctype>
#include <cmath>
#include <fstream>
#include <limits>
#include <regex>
#include <sstream>

#include "scene_internal.hpp"

namespace adit::tracking::sim {

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

bool insideChecker(const AnalyticPrimitive& prim, const Eigen::Vector3d& p_P, bool* dark) {
  const double s = prim.checker_size_m;
  const double hx = 0.5 * s * prim.checker_squares_x, hy = 0.5 * s * prim.checker_squares_y;
  if (std::abs(p_P.x()) > hx || std::abs(p_P.y()) > hy) return false;
  const auto ix = static_cast<long>(std::floor((p_P.x() + hx) / s));
  const auto iy = static_cast<long>(std::floor((p_P.y() + hy) / s));
  *dark = ((ix + iy) % 2) == 0;
  return true;
}

}  // namespace

float fbmNoise(const Eigen::Vector3f& p, int octaves, std::uint32_t seed, float gain) {
  return internal::fbm(p.x(), p.y(), p.z(), octaves, seed, gain);
}

Eigen::AlignedBox3d TriangleMesh::bounds() const {
  Eigen::AlignedBox3d box;
  for (const auto& v : vertices_W) box.extend(v.cast<double>());
  return box;
}

std::size_t SceneDescription::triangleCount() const {
  std::size_t n = 0;
  for (const auto& m : meshes) n += m.triangles.size();
  return n;
}

namespace {

Eigen::AlignedBox3d primitiveBounds(const AnalyticPrimitive& p) {
  Eigen::AlignedBox3d local;
  switch (p.kind) {
    case AnalyticPrimitive::Kind::kRectangle:
      local = Eigen::AlignedBox3d(Eigen::Vector3d(-p.half_x, -p.half_y, 0),
                                  Eigen::Vector3d(p.half_x, p.half_y, 0));
      break;
    case AnalyticPrimitive::Kind::kDisc:
      local = Eigen::AlignedBox3d(Eigen::Vector3d(-p.radius, -p.radius, 0),
                                  Eigen::Vector3d(p.radius, p.radius, 0));
      break;
    case AnalyticPrimitive::Kind::kSphere:
      local = Eigen::AlignedBox3d(Eigen::Vector3d::Constant(-p.radius),
                                  Eigen::Vector3d::Constant(p.radius));
      break;
    case AnalyticPrimitive::Kind::kCylinderPatch: {
      const double a = std::min(p.half_angle_rad, M_PI);
      const double sx = a >= M_PI / 2 ? p.radius : p.radius * std::sin(a);
      local = Eigen::AlignedBox3d(Eigen::Vector3d(-sx, -p.half_y, 0),
                                  Eigen::Vector3d(sx, p.half_y, p.radius * (1 - std::cos(a))));
      break;
    }
  }
  Eigen::AlignedBox3d box;
  for (int c = 0; c < 8; ++c) {
    box.extend(p.T_W_P * local.corner(static_cast<Eigen::AlignedBox3d::CornerType>(c)));
  }
  const double pad = 1e-6 * (1 + box.sizes().norm());
  box.min().array() -= pad;
  box.max().array() += pad;
  return box;
}

}  // namespace

Eigen::AlignedBox3d SceneDescription::bounds() const {
  Eigen::AlignedBox3d box;
  for (const auto& m : meshes) box.extend(m.bounds());
  for (const auto& p : primitives) box.extend(primitiveBounds(p));
  return box;
}

bool intersectPrimitive(const AnalyticPrimitive& prim, const Eigen::Vector3d& origin_W,
                        const Eigen::Vector3d& dir_W, double t_min, double t_max, double* t_out,
                        Eigen::Vector3d* normal_W) {
  // Work in P: o, d.
  const Eigen::Matrix3d R_P_W = prim.T_W_P.linear().transpose();
  const Eigen::Vector3d o = R_P_W * (origin_W - prim.T_W_P.translation());
  const Eigen::Vector3d d = R_P_W * dir_W;
  double t = kInf;
  Eigen::Vector3d n_P = Eigen::Vector3d::UnitZ();
  switch (prim.kind) {
    case AnalyticPrimitive::Kind::kRectangle:
    case AnalyticPrimitive::Kind::kDisc: {
      if (d.z() == 0) return false;
      const double tt = -o.z() / d.z();
      if (!(tt > t_min && tt < t_max)) return false;
      const double x = o.x() + tt * d.x(), y = o.y() + tt * d.y();
      if (prim.kind == AnalyticPrimitive::Kind::kRectangle) {
        if (std::abs(x) > prim.half_x || std::abs(y) > prim.half_y) return false;
      } else if (x * x + y * y > prim.radius * prim.radius) {
        return false;
      }
      t = tt;
      n_P = Eigen::Vector3d(0, 0, d.z() > 0 ? -1 : 1);
      break;
    }
    case AnalyticPrimitive::Kind::kSphere: {
      // |o + t d|^2 = r^2; the numerically stable form of the roots.
      const double a = d.squaredNorm();
      const double b = o.dot(d);
      const double c = o.squaredNorm() - prim.radius * prim.radius;
      const double disc = b * b - a * c;
      if (disc < 0 || a == 0) return false;
      const double q = -(b + std::copysign(std::sqrt(disc), b));
      double t0 = q / a, t1 = q != 0 ? c / q : t0;
      if (t0 > t1) std::swap(t0, t1);
      if (t0 > t_min && t0 < t_max) {
        t = t0;
      } else if (t1 > t_min && t1 < t_max) {
        t = t1;
      } else {
        return false;
      }
      n_P = (o + t * d).normalized();
      if (n_P.dot(d) > 0) n_P = -n_P;
      break;
    }
    case AnalyticPrimitive::Kind::kCylinderPatch: {
      // (x)^2 + (z - R)^2 = R^2 with |y| <= half_y, and the angle from the lowest line.
      const double R = prim.radius;
      const double ox = o.x(), oz = o.z() - R;
      const double a = d.x() * d.x() + d.z() * d.z();
      if (a == 0) return false;
      const double b = ox * d.x() + oz * d.z();
      const double c = ox * ox + oz * oz - R * R;
      const double disc = b * b - a * c;
      if (disc < 0) return false;
      const double q = -(b + std::copysign(std::sqrt(disc), b));
      double roots[2] = {q / a, q != 0 ? c / q : q / a};
      if (roots[0] > roots[1]) std::swap(roots[0], roots[1]);
      for (double tt : roots) {
        if (!(tt > t_min && tt < t_max)) continue;
        const Eigen::Vector3d p = o + tt * d;
        if (std::abs(p.y()) > prim.half_y) continue;
        const double angle = std::atan2(std::abs(p.x()), R - p.z());  // 0 at the lowest line
        if (angle > prim.half_angle_rad) continue;
        t = tt;
        n_P = Eigen::Vector3d(-p.x(), 0, R - p.z()) / R;  // towards the axis (inside, up)
        if (n_P.dot(d) > 0) n_P = -n_P;
        break;
      }
      if (!std::isfinite(t)) return false;
      break;
    }
  }
  *t_out = t;
  if (normal_W) *normal_W = prim.T_W_P.linear() * n_P;
  return true;
}

// --- Embree -------------------------------------------------------------------------------------

Scene::Impl::~Impl() {
  if (scene) rtcReleaseScene(scene);
  if (device) rtcReleaseDevice(device);
}

namespace {

void primitiveBoundsFn(const RTCBoundsFunctionArguments* args) {
  const auto* prims = static_cast<const std::vector<AnalyticPrimitive>*>(args->geometryUserPtr);
  const Eigen::AlignedBox3d b = primitiveBounds((*prims)[args->primID]);
  args->bounds_o->lower_x = static_cast<float>(b.min().x());
  args->bounds_o->lower_y = static_cast<float>(b.min().y());
  args->bounds_o->lower_z = static_cast<float>(b.min().z());
  args->bounds_o->upper_x = static_cast<float>(b.max().x());
  args->bounds_o->upper_y = static_cast<float>(b.max().y());
  args->bounds_o->upper_z = static_cast<float>(b.max().z());
  // Float rounding of the box: widen by one ulp-ish step so no hit is culled.
  args->bounds_o->lower_x = std::nextafter(args->bounds_o->lower_x, -1e30f);
  args->bounds_o->lower_y = std::nextafter(args->bounds_o->lower_y, -1e30f);
  args->bounds_o->lower_z = std::nextafter(args->bounds_o->lower_z, -1e30f);
  args->bounds_o->upper_x = std::nextafter(args->bounds_o->upper_x, 1e30f);
  args->bounds_o->upper_y = std::nextafter(args->bounds_o->upper_y, 1e30f);
  args->bounds_o->upper_z = std::nextafter(args->bounds_o->upper_z, 1e30f);
}

void primitiveIntersectFn(const RTCIntersectFunctionNArguments* args) {
  const auto* prims = static_cast<const std::vector<AnalyticPrimitive>*>(args->geometryUserPtr);
  const AnalyticPrimitive& prim = (*prims)[args->primID];
  RTCRayN* ray = RTCRayHitN_RayN(args->rayhit, args->N);
  RTCHitN* hit = RTCRayHitN_HitN(args->rayhit, args->N);
  for (unsigned i = 0; i < args->N; ++i) {
    if (args->valid[i] == 0) continue;
    const Eigen::Vector3d o(RTCRayN_org_x(ray, args->N, i), RTCRayN_org_y(ray, args->N, i),
                            RTCRayN_org_z(ray, args->N, i));
    const Eigen::Vector3d d(RTCRayN_dir_x(ray, args->N, i), RTCRayN_dir_y(ray, args->N, i),
                            RTCRayN_dir_z(ray, args->N, i));
    double t;
    Eigen::Vector3d n;
    if (!intersectPrimitive(prim, o, d, RTCRayN_tnear(ray, args->N, i),
                            RTCRayN_tfar(ray, args->N, i), &t, &n)) {
      continue;
    }
    RTCRayN_tfar(ray, args->N, i) = static_cast<float>(t);
    RTCHitN_Ng_x(hit, args->N, i) = static_cast<float>(n.x());
    RTCHitN_Ng_y(hit, args->N, i) = static_cast<float>(n.y());
    RTCHitN_Ng_z(hit, args->N, i) = static_cast<float>(n.z());
    RTCHitN_u(hit, args->N, i) = 0;
    RTCHitN_v(hit, args->N, i) = 0;
    RTCHitN_primID(hit, args->N, i) = args->primID;
    RTCHitN_geomID(hit, args->N, i) = args->geomID;
    RTCHitN_instID(hit, args->N, i, 0) = args->context->instID[0];
  }
}

void primitiveOccludedFn(const RTCOccludedFunctionNArguments* args) {
  const auto* prims = static_cast<const std::vector<AnalyticPrimitive>*>(args->geometryUserPtr);
  const AnalyticPrimitive& prim = (*prims)[args->primID];
  for (unsigned i = 0; i < args->N; ++i) {
    if (args->valid[i] == 0) continue;
    RTCRayN* ray = args->ray;
    const Eigen::Vector3d o(RTCRayN_org_x(ray, args->N, i), RTCRayN_org_y(ray, args->N, i),
                            RTCRayN_org_z(ray, args->N, i));
    const Eigen::Vector3d d(RTCRayN_dir_x(ray, args->N, i), RTCRayN_dir_y(ray, args->N, i),
                            RTCRayN_dir_z(ray, args->N, i));
    double t;
    if (intersectPrimitive(prim, o, d, RTCRayN_tnear(ray, args->N, i),
                           RTCRayN_tfar(ray, args->N, i), &t, nullptr)) {
      RTCRayN_tfar(ray, args->N, i) = -std::numeric_limits<float>::infinity();
    }
  }
}

}  // namespace

Scene::Scene(SceneDescription description)
    : desc_(std::move(description)), impl_(std::make_unique<Impl>()) {}

Scene::~Scene() = default;

StatusOr<std::shared_ptr<const Scene>> Scene::create(SceneDescription description) {
  for (std::size_t m = 0; m < description.meshes.size(); ++m) {
    const TriangleMesh& mesh = description.meshes[m];
    const std::string field = "meshes[" + std::to_string(m) + "] (" + mesh.name + ")";
    for (const auto& v : mesh.vertices_W) {
      if (!v.allFinite()) return Status::invalidArgument(field, "vertex is not finite");
    }
    const auto n = static_cast<int>(mesh.vertices_W.size());
    for (const auto& t : mesh.triangles) {
      if ((t.array() < 0).any() || (t.array() >= n).any()) {
        return Status::invalidArgument(field, "triangle index out of range");
      }
    }
  }
  std::shared_ptr<Scene> scene(new Scene(std::move(description)));
  Impl& impl = *scene->impl_;
  impl.device = rtcNewDevice(nullptr);
  if (!impl.device) return Status(StatusCode::kInternal, "rtcNewDevice failed");
  impl.scene = rtcNewScene(impl.device);
  rtcSetSceneBuildQuality(impl.scene, RTC_BUILD_QUALITY_HIGH);
  const SceneDescription& d = scene->desc_;
  for (std::size_t m = 0; m < d.meshes.size(); ++m) {
    const TriangleMesh& mesh = d.meshes[m];
    if (mesh.triangles.empty()) continue;
    RTCGeometry geom = rtcNewGeometry(impl.device, RTC_GEOMETRY_TYPE_TRIANGLE);
    auto* vb = static_cast<float*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0,
                                                           RTC_FORMAT_FLOAT3, 3 * sizeof(float),
                                                           mesh.vertices_W.size()));
    for (std::size_t i = 0; i < mesh.vertices_W.size(); ++i) {
      vb[3 * i + 0] = mesh.vertices_W[i].x();
      vb[3 * i + 1] = mesh.vertices_W[i].y();
      vb[3 * i + 2] = mesh.vertices_W[i].z();
    }
    auto* ib = static_cast<unsigned*>(
        rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3,
                                3 * sizeof(unsigned), mesh.triangles.size()));
    for (std::size_t i = 0; i < mesh.triangles.size(); ++i) {
      for (int k = 0; k < 3; ++k) ib[3 * i + k] = static_cast<unsigned>(mesh.triangles[i][k]);
    }
    rtcCommitGeometry(geom);
    rtcAttachGeometryByID(impl.scene, geom, static_cast<unsigned>(m));
    rtcReleaseGeometry(geom);
  }
  if (!d.primitives.empty()) {
    RTCGeometry geom = rtcNewGeometry(impl.device, RTC_GEOMETRY_TYPE_USER);
    rtcSetGeometryUserPrimitiveCount(geom, static_cast<unsigned>(d.primitives.size()));
    rtcSetGeometryUserData(geom, const_cast<std::vector<AnalyticPrimitive>*>(&d.primitives));
    rtcSetGeometryBoundsFunction(geom, primitiveBoundsFn, nullptr);
    rtcSetGeometryIntersectFunction(geom, primitiveIntersectFn);
    rtcSetGeometryOccludedFunction(geom, primitiveOccludedFn);
    rtcCommitGeometry(geom);
    impl.primitive_geom_id = static_cast<unsigned>(d.meshes.size());
    rtcAttachGeometryByID(impl.scene, geom, impl.primitive_geom_id);
    rtcReleaseGeometry(geom);
  }
  rtcCommitScene(impl.scene);
  if (rtcGetDeviceError(impl.device) != RTC_ERROR_NONE) {
    return Status(StatusCode::kInternal, "Embree failed to build scene " + d.name);
  }
  return std::shared_ptr<const Scene>(std::move(scene));
}

double Scene::albedoAt(int geometry, const Eigen::Vector3d& p_W) const {
  if (geometry < 0) return 0;
  const auto g = static_cast<std::size_t>(geometry);
  const Material* mat;
  const AnalyticPrimitive* prim = nullptr;
  if (g < desc_.meshes.size()) {
    mat = &desc_.meshes[g].material;
  } else {
    prim = &desc_.primitives[g - desc_.meshes.size()];
    mat = &prim->material;
  }
  switch (mat->kind) {
    case Material::Kind::kUniform:
      return mat->albedo;
    case Material::Kind::kNoise: {
      const Eigen::Vector3f q = (p_W / mat->wavelength_m).cast<float>();
      const float n =
          fbmNoise(q, mat->octaves, mat->texture_seed, static_cast<float>(mat->roughness));
      return std::clamp(mat->albedo * (1 + mat->contrast * n), 0.0, 1.0);
    }
    case Material::Kind::kChessboard: {
      if (!prim) return mat->albedo;
      bool dark = false;
      const Eigen::Vector3d p_P = prim->T_W_P.inverse() * p_W;
      if (insideChecker(*prim, p_P, &dark) && dark) return mat->dark_albedo;
      return mat->albedo;
    }
  }
  return mat->albedo;
}

SceneHit Scene::intersect(const Eigen::Vector3d& origin_W, const Eigen::Vector3d& dir_W,
                          double t_max) const {
  RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  RTCRayHit rh{};
  rh.ray.org_x = static_cast<float>(origin_W.x());
  rh.ray.org_y = static_cast<float>(origin_W.y());
  rh.ray.org_z = static_cast<float>(origin_W.z());
  rh.ray.dir_x = static_cast<float>(dir_W.x());
  rh.ray.dir_y = static_cast<float>(dir_W.y());
  rh.ray.dir_z = static_cast<float>(dir_W.z());
  rh.ray.tnear = 0;
  rh.ray.tfar = static_cast<float>(std::min(t_max, 1e30));
  rh.ray.mask = 0xFFFFFFFFu;
  rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
  rtcIntersect1(impl_->scene, &ctx, &rh);
  SceneHit hit;
  if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) return hit;
  hit.t = rh.ray.tfar;
  Eigen::Vector3d n(rh.hit.Ng_x, rh.hit.Ng_y, rh.hit.Ng_z);
  n.normalize();
  if (n.dot(dir_W) > 0) n = -n;
  hit.normal_W = n;
  hit.geometry = rh.hit.geomID == impl_->primitive_geom_id
                     ? static_cast<int>(desc_.meshes.size() + rh.hit.primID)
                     : static_cast<int>(rh.hit.geomID);
  return hit;
}

// --- Mesh files ---------------------------------------------------------------------------------

namespace {

std::string lower(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return s;
}

// COLLADA's <asset> block: <unit meter="..."/> and <up_axis>..</up_axis>. Read from the head of
// the file (the asset block comes first by the schema).
void readColladaAsset(const std::filesystem::path& path, double* metres_per_unit, UpAxis* up,
                      bool* x_up) {
  std::ifstream in(path, std::ios::binary);
  std::string head(1 << 16, '\0');
  in.read(head.data(), static_cast<std::streamsize>(head.size()));
  head.resize(static_cast<std::size_t>(in.gcount()));
  const auto asset_end = head.find("</asset>");
  if (asset_end != std::string::npos) head.resize(asset_end);
  std::smatch m;
  static const std::regex unit_re(R"re(<unit\b[^>]*\bmeter\s*=\s*"([^"]+)")re");
  if (std::regex_search(head, m, unit_re)) {
    char* end = nullptr;
    const double v = std::strtod(m[1].str().c_str(), &end);
    if (end && *end == '\0' && std::isfinite(v) && v > 0) *metres_per_unit = v;
  }
  static const std::regex up_re(R"re(<up_axis>\s*([XYZ])_UP\s*</up_axis>)re");
  if (std::regex_search(head, m, up_re)) {
    const char a = m[1].str()[0];
    *up = a == 'Y' ? UpAxis::kY : UpAxis::kZ;
    *x_up = a == 'X';
  }
}

void collect(const aiScene* s, const aiNode* node, const aiMatrix4x4& parent,
             const Eigen::Matrix4d& T_W_file, const Material& material,
             std::vector<TriangleMesh>* out) {
  const aiMatrix4x4 T = parent * node->mTransformation;
  Eigen::Matrix4d Tn;
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) Tn(r, c) = T[static_cast<unsigned>(r)][static_cast<unsigned>(c)];
  }
  const Eigen::Matrix4d M = T_W_file * Tn;
  for (unsigned i = 0; i < node->mNumMeshes; ++i) {
    const aiMesh* mesh = s->mMeshes[node->mMeshes[i]];
    if (!(mesh->mPrimitiveTypes & aiPrimitiveType_TRIANGLE)) continue;
    TriangleMesh tm;
    tm.name = std::string(node->mName.C_Str()) + "/" + mesh->mName.C_Str();
    tm.material = material;
    tm.vertices_W.reserve(mesh->mNumVertices);
    for (unsigned v = 0; v < mesh->mNumVertices; ++v) {
      const aiVector3D& p = mesh->mVertices[v];
      const Eigen::Vector4d q = M * Eigen::Vector4d(p.x, p.y, p.z, 1.0);
      tm.vertices_W.emplace_back(q.head<3>().cast<float>());
    }
    for (unsigned f = 0; f < mesh->mNumFaces; ++f) {
      const aiFace& face = mesh->mFaces[f];
      if (face.mNumIndices != 3) continue;
      tm.triangles.emplace_back(static_cast<int>(face.mIndices[0]),
                                static_cast<int>(face.mIndices[1]),
                                static_cast<int>(face.mIndices[2]));
    }
    if (!tm.triangles.empty()) out->push_back(std::move(tm));
  }
  for (unsigned c = 0; c < node->mNumChildren; ++c) {
    collect(s, node->mChildren[c], T, T_W_file, material, out);
  }
}

}  // namespace

StatusOr<LoadedMeshFile> loadMeshFile(const std::filesystem::path& path,
                                      const MeshLoadOptions& options) {
  const std::string file = path.string();
  if (!std::isfinite(options.metres_per_unit) || options.metres_per_unit < 0) {
    return Status::invalidArgument("metres_per_unit", "must be finite and >= 0");
  }
  std::error_code ec;
  if (!std::filesystem::is_regular_file(path, ec)) {
    return Status(StatusCode::kNotFound, "no such mesh file", file);
  }
  const bool collada = lower(path.extension().string()) == ".dae";
  double file_mpu = 1.0;
  UpAxis file_up = UpAxis::kZ;
  bool x_up = false;
  if (collada) {
    file_up = UpAxis::kY;  // the COLLADA default
    readColladaAsset(path, &file_mpu, &file_up, &x_up);
  }
  Assimp::Importer importer;
  // We apply the up axis ourselves; assimp still scales the root node by <unit meter>.
  importer.SetPropertyBool(AI_CONFIG_IMPORT_COLLADA_IGNORE_UP_DIRECTION, true);
  importer.SetPropertyInteger(AI_CONFIG_PP_SBP_REMOVE,
                              aiPrimitiveType_POINT | aiPrimitiveType_LINE);
  const aiScene* s = importer.ReadFile(
      file, aiProcess_Triangulate | aiProcess_JoinIdenticalVertices | aiProcess_SortByPType);
  if (!s || !s->mRootNode) {
    return Status(StatusCode::kDataLoss,
                  std::string("cannot read mesh: ") + importer.GetErrorString(), file);
  }
  const double assimp_applied = collada ? file_mpu : 1.0;
  const double mpu = options.metres_per_unit > 0 ? options.metres_per_unit : file_mpu;
  const UpAxis up = options.up_axis == UpAxis::kFromFile ? file_up : options.up_axis;
  Eigen::Matrix3d R_W_file = Eigen::Matrix3d::Identity();
  if (x_up && options.up_axis == UpAxis::kFromFile) {
    R_W_file << 0, 1, 0, 0, 0, 1, 1, 0, 0;  // x up -> z up (cyclic)
  } else if (up == UpAxis::kY) {
    R_W_file << 1, 0, 0, 0, 0, -1, 0, 1, 0;  // y up -> z up: +90 deg about x
  }
  Eigen::Matrix4d T_W_file = Eigen::Matrix4d::Identity();
  T_W_file.topLeftCorner<3, 3>() = R_W_file * (mpu / assimp_applied);

  LoadedMeshFile out;
  out.file_metres_per_unit = file_mpu;
  out.file_up_axis = x_up ? UpAxis::kFromFile : file_up;
  SceneDescription& d = out.scene;
  d.name = path.stem().string();
  d.mesh_path = std::filesystem::absolute(path).string();
  d.mesh_metres_per_unit = mpu;
  d.T_W_M = Eigen::Isometry3d::Identity();
  d.T_W_M.linear() = R_W_file;
  collect(s, s->mRootNode, aiMatrix4x4(), T_W_file, options.material, &d.meshes);
  if (d.meshes.empty()) return Status(StatusCode::kDataLoss, "mesh has no triangles", file);
  return out;
}

}  // namespace adit::tracking::sim
