#include "camera.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <mutex>
#include <stdexcept>
#include <unordered_map>

#include <assimp/scene.h>
#include <embree3/rtcore.h>

#include <dart/collision/bullet/BulletCollisionObject.hpp>
#include <dart/dynamics/BoxShape.hpp>
#include <dart/dynamics/CapsuleShape.hpp>
#include <dart/dynamics/CylinderShape.hpp>
#include <dart/dynamics/MeshShape.hpp>
#include <dart/dynamics/ShapeFrame.hpp>
#include <dart/dynamics/SphereShape.hpp>

#include "pprl/core/error.hpp"
#include "pprl/core/parallel.hpp"

namespace pprl::dart_env {

namespace {
constexpr double kInf = std::numeric_limits<double>::infinity();
Eigen::Vector3d to_eigen(const btVector3& v) { return {v.x(), v.y(), v.z()}; }
btVector3 to_bt(const Eigen::Vector3d& v) {
  return {static_cast<btScalar>(v.x()), static_cast<btScalar>(v.y()), static_cast<btScalar>(v.z())};
}

// The segment from + t (to - from), t in [0, 1], against the box [lo, hi]: whether some t in [0, t_max] is inside.
bool segment_hits_box(const Eigen::Vector3d& from, const Eigen::Vector3d& d, const Eigen::Vector3d& lo,
                      const Eigen::Vector3d& hi, double t_max) {
  double t0 = 0.0, t1 = t_max;
  for (int a = 0; a < 3; ++a) {
    if (std::abs(d[a]) < 1e-300) {
      if (from[a] < lo[a] || from[a] > hi[a]) return false;
      continue;
    }
    const double inv = 1.0 / d[a];
    double ta = (lo[a] - from[a]) * inv, tb = (hi[a] - from[a]) * inv;
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
    if (t0 > t1) return false;
  }
  return true;
}
// Smallest root t > eps of a t^2 + 2 b t + c = 0 (the ray's entry), or +inf.
double entry_root(double a, double b, double c) {
  const double disc = b * b - a * c;
  if (disc < 0 || a <= 0) return kInf;
  const double sq = std::sqrt(disc);
  const double t0 = (-b - sq) / a, t1 = (-b + sq) / a;
  if (t0 >= 0) return t0;
  return t1 >= 0 ? t1 : kInf;
}

// Segment parameter of the first hit of o + t d (local frame, t in [0, 1]) with each primitive, or +inf.
double hit_box(const Eigen::Vector3d& o, const Eigen::Vector3d& d, const Eigen::Vector3d& half) {
  double t0 = 0.0, t1 = 1.0;
  for (int a = 0; a < 3; ++a) {
    if (std::abs(d[a]) < 1e-300) {
      if (std::abs(o[a]) > half[a]) return kInf;
      continue;
    }
    double ta = (-half[a] - o[a]) / d[a], tb = (half[a] - o[a]) / d[a];
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
    if (t0 > t1) return kInf;
  }
  return t0;
}
double hit_sphere(const Eigen::Vector3d& o, const Eigen::Vector3d& d, double r) {
  return entry_root(d.squaredNorm(), o.dot(d), o.squaredNorm() - r * r);
}
// a cylinder about z of radius r and half height h; with_caps false leaves its ends open (a capsule's middle)
double hit_cylinder(const Eigen::Vector3d& o, const Eigen::Vector3d& d, double r, double h, bool with_caps) {
  double best = kInf;
  const double a = d.x() * d.x() + d.y() * d.y();
  if (a > 0) {
    const double b = o.x() * d.x() + o.y() * d.y(), c = o.x() * o.x() + o.y() * o.y() - r * r;
    const double disc = b * b - a * c;
    if (disc >= 0) {
      const double t = (-b - std::sqrt(disc)) / a;
      if (t >= 0 && std::abs(o.z() + t * d.z()) <= h) best = t;
    }
  }
  if (with_caps && std::abs(d.z()) > 1e-300)
    for (double zc : {-h, h}) {
      const double t = (zc - o.z()) / d.z();
      if (t < 0 || t >= best) continue;
      const double x = o.x() + t * d.x(), y = o.y() + t * d.y();
      if (x * x + y * y <= r * r) best = t;
    }
  return best;
}

// ---- Embree: triangle meshes ----------------------------------------------------------------------------------
//
// Each MeshShape's triangles (every mesh of its assimp scene, through the node hierarchy's transforms, times the
// shape's scale) are built once into an Embree scene of their own, in the shape's frame; every shape frame that
// shows it is one instance of that scene in the top-level scene, with world_T_shape as its transform. sync()
// sets the instance transforms and commits the top scene once per frame. A single cast() traces its ray with
// rtcIntersect1; a camera casts a row at a time, its rays one stream through rtcIntersect1M with the coherent
// flag, which Embree traces in packets: about 2x faster than ray by ray on the bench's WAM and 40k-triangle
// sphere frames (bench/results/camera-embree). Both are thread-safe on a committed scene, so the rows of a frame
// are cast on several threads. Each mesh ray's far end is the nearest primitive hit found first, so Embree stops
// at it.
//
// Precision. Embree stores the vertices and the instance transforms in float and intersects in float: the ray
// enters the instance's frame through a float matrix, and the hit distance comes from float arithmetic. Measured
// on the test boxes (0.55-1 m, about 1 m away, 64 x 64), Embree's float depth differs from the exact BoxShape
// depth by up to 7.7e-6 m, on faces seen at grazing angles (the error grows as 1 / cos(incidence)) - too close to
// the 1e-5 m the camera promises. So Embree only decides *which* triangle a ray hits (and whether a ray grazing
// an edge hits at all); the depth is then recomputed in double: the ray is taken into the shape's frame with the
// double world_T_shape^-1 and intersected with the plane of the hit triangle, kept in double (its normal n and
// n . v0, computed in double from the vertices before they were rounded to float for Embree). What remains is
// the rounding of the mesh's own vertices: assimp (and so DART's MeshShape) stores them in float, about 1e-8 m
// for coordinates below 1 m, which grazing faces magnify to at most 6.9e-7 m on the same boxes (test "camera: a
// box as a mesh (12 triangles) and as a BoxShape give the same depths", which checks < 2e-6 m, a bound the float
// depth alone fails). Where the double plane intersection disagrees with Embree's by more than float error could
// explain (a ray almost in the triangle's plane), Embree's distance is kept.
struct MeshGeometry {
  std::shared_ptr<const dart::dynamics::Shape> shape;  // keeps the shape (and its aiScene) alive while cached
  const aiScene* ai = nullptr;
  std::size_t version = 0;
  Eigen::Vector3d scale = Eigen::Vector3d::Ones();
  RTCScene scene = nullptr;  // null for a mesh without triangles
  std::vector<Eigen::Vector4d> planes;  // per triangle: n (unnormalised) and n . v0, in the shape's frame
  MeshGeometry() = default;
  MeshGeometry(const MeshGeometry&) = delete;
  MeshGeometry& operator=(const MeshGeometry&) = delete;
  ~MeshGeometry() {
    if (scene) rtcReleaseScene(scene);
  }
};

// Embree's error callback keeps the last message of the thread, for the exception check() throws.
thread_local std::string embree_message;
void on_embree_error(void*, RTCError, const char* str) { embree_message = str ? str : ""; }

const char* embree_error_name(RTCError e) {
  switch (e) {
    case RTC_ERROR_NONE: return "none";
    case RTC_ERROR_UNKNOWN: return "unknown";
    case RTC_ERROR_INVALID_ARGUMENT: return "invalid argument";
    case RTC_ERROR_INVALID_OPERATION: return "invalid operation";
    case RTC_ERROR_OUT_OF_MEMORY: return "out of memory";
    case RTC_ERROR_UNSUPPORTED_CPU: return "unsupported CPU";
    case RTC_ERROR_CANCELLED: return "cancelled";
  }
  return "?";
}

void check(RTCDevice device, const char* what) {
  const RTCError e = rtcGetDeviceError(device);
  if (e != RTC_ERROR_NONE)
    throw std::runtime_error(pprl::detail::cat("SensingScene: Embree failed in ", what, ": ", embree_error_name(e), " (",
                                         embree_message, ")"));
}

// One Embree device for the process, shared by every SensingScene (a device is heavy: its own thread pool). Its
// builds run on one thread ("threads=1"): each mesh is built once, the per-frame top-level build is a handful of
// instances, and the cameras' rays are cast on the callers' threads, so Embree keeps no worker threads of its
// own competing with the program's.
std::shared_ptr<RTCDeviceTy> shared_device() {
  static std::mutex mutex;
  static std::weak_ptr<RTCDeviceTy> weak;
  std::lock_guard<std::mutex> lock(mutex);
  if (auto d = weak.lock()) return d;
  RTCDevice device = rtcNewDevice("threads=1");
  if (!device)
    throw std::runtime_error(pprl::detail::cat("SensingScene: Embree could not create a device: ",
                                         embree_error_name(rtcGetDeviceError(nullptr))));
  rtcSetDeviceErrorFunction(device, on_embree_error, nullptr);
  std::shared_ptr<RTCDeviceTy> d(device, rtcReleaseDevice);
  weak = d;
  return d;
}

Eigen::Matrix4d to_eigen(const aiMatrix4x4& m) {
  Eigen::Matrix4d e;
  for (unsigned r = 0; r < 4; ++r)
    for (unsigned c = 0; c < 4; ++c) e(r, c) = m[r][c];
  return e;
}

// The triangles of the assimp scene in the shape's frame: each node's meshes through the product of the node
// transforms from the root (identity for what DART loads from STL and Collada), then scaled. Faces of more than
// three vertices are split into fans; points and lines are skipped.
void collect(const aiScene* ai, const aiNode* node, const Eigen::Matrix4d& parent, const Eigen::Vector3d& scale,
             std::vector<Eigen::Vector3d>& vertices, std::vector<std::array<std::uint32_t, 3>>& triangles) {
  const Eigen::Matrix4d m = parent * to_eigen(node->mTransformation);
  for (unsigned k = 0; k < node->mNumMeshes; ++k) {
    const aiMesh* mesh = ai->mMeshes[node->mMeshes[k]];
    const auto base = static_cast<std::uint32_t>(vertices.size());
    for (unsigned i = 0; i < mesh->mNumVertices; ++i) {
      const aiVector3D& v = mesh->mVertices[i];
      const Eigen::Vector4d p = m * Eigen::Vector4d(v.x, v.y, v.z, 1.0);
      vertices.push_back(p.head<3>().cwiseProduct(scale));
    }
    for (unsigned f = 0; f < mesh->mNumFaces; ++f) {
      const aiFace& face = mesh->mFaces[f];
      for (unsigned j = 2; j < face.mNumIndices; ++j)
        triangles.push_back({base + face.mIndices[0], base + face.mIndices[j - 1], base + face.mIndices[j]});
    }
  }
  for (unsigned c = 0; c < node->mNumChildren; ++c) collect(ai, node->mChildren[c], m, scale, vertices, triangles);
}

void build(RTCDevice device, MeshGeometry& g) {
  std::vector<Eigen::Vector3d> v;
  std::vector<std::array<std::uint32_t, 3>> t;
  if (g.ai->mRootNode) {
    collect(g.ai, g.ai->mRootNode, Eigen::Matrix4d::Identity(), g.scale, v, t);
  } else {  // no hierarchy: every mesh as it is
    aiNode root;
    std::vector<unsigned> all(g.ai->mNumMeshes);
    for (unsigned i = 0; i < g.ai->mNumMeshes; ++i) all[i] = i;
    root.mNumMeshes = g.ai->mNumMeshes;
    root.mMeshes = all.data();
    collect(g.ai, &root, Eigen::Matrix4d::Identity(), g.scale, v, t);
    root.mNumMeshes = 0;
    root.mMeshes = nullptr;  // not aiNode's to free
  }
  g.planes.resize(t.size());
  for (std::size_t i = 0; i < t.size(); ++i) {
    const Eigen::Vector3d &a = v[t[i][0]], &b = v[t[i][1]], &c = v[t[i][2]];
    const Eigen::Vector3d n = (b - a).cross(c - a);
    g.planes[i] << n, n.dot(a);
  }
  if (t.empty()) return;
  RTCGeometry geom = rtcNewGeometry(device, RTC_GEOMETRY_TYPE_TRIANGLE);
  auto* vb = static_cast<float*>(
      rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), v.size()));
  auto* ib = static_cast<std::uint32_t*>(
      rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(std::uint32_t), t.size()));
  check(device, "rtcSetNewGeometryBuffer");
  for (std::size_t i = 0; i < v.size(); ++i)
    for (int c = 0; c < 3; ++c) vb[3 * i + static_cast<std::size_t>(c)] = static_cast<float>(v[i][c]);
  for (std::size_t i = 0; i < t.size(); ++i)
    for (int c = 0; c < 3; ++c) ib[3 * i + static_cast<std::size_t>(c)] = t[i][static_cast<std::size_t>(c)];
  rtcSetGeometryBuildQuality(geom, RTC_BUILD_QUALITY_HIGH);  // built once, traced every frame
  rtcCommitGeometry(geom);
  g.scene = rtcNewScene(device);
  rtcSetSceneFlags(g.scene, RTC_SCENE_FLAG_ROBUST);  // no shortcuts that could let a ray slip between triangles
  rtcSetSceneBuildQuality(g.scene, RTC_BUILD_QUALITY_HIGH);
  rtcAttachGeometryByID(g.scene, geom, 0);
  rtcReleaseGeometry(geom);
  rtcCommitScene(g.scene);
  check(device, "building a mesh");
}
}  // namespace

struct SensingScene::Embree {
  struct Instance {
    RTCGeometry geom;
    const MeshGeometry* mesh;
    std::uint32_t object;  // index into objects_
  };
  std::shared_ptr<RTCDeviceTy> device = shared_device();
  std::unordered_map<const dart::dynamics::Shape*, std::unique_ptr<MeshGeometry>> meshes;
  RTCScene top = nullptr;
  std::vector<Instance> instances;  // by instance ID

  void release_top() {
    for (auto& i : instances) rtcReleaseGeometry(i.geom);
    instances.clear();
    if (top) rtcReleaseScene(top);
    top = nullptr;
  }
  ~Embree() {
    release_top();
    meshes.clear();
  }
  static bool current(const MeshGeometry& g, const dart::dynamics::MeshShape& shape) {
    return g.ai == shape.getMesh() && g.version == shape.getVersion() && g.scale == shape.getScale();
  }
  // The instances for the mesh objects (kind mesh) of `objects`, rebuilt when they are not those of the last
  // frame; then every instance's transform, and one commit of the top scene.
  void sync(const std::vector<Object>& objects) {
    using dart::dynamics::MeshShape;
    auto mesh_of = [](const Object& o) { return static_cast<const MeshShape*>(o.frame->getShape().get()); };
    if (std::none_of(objects.begin(), objects.end(), [](const Object& o) { return o.kind == Kind::mesh; })) {
      release_top();  // no meshes (the tasks' scenes of primitives): nothing for Embree to do each frame
      meshes.clear();
      return;
    }
    bool rebuild = top == nullptr;
    std::size_t wanted = 0;
    for (std::uint32_t i = 0; i < objects.size(); ++i) {
      if (objects[i].kind != Kind::mesh) continue;
      const MeshShape* shape = mesh_of(objects[i]);
      const auto it = meshes.find(shape);
      if (it == meshes.end() || !current(*it->second, *shape)) {
        rebuild = true;
        continue;
      }
      if (!it->second->scene) continue;  // no triangles: no instance
      if (wanted >= instances.size() || instances[wanted].object != i || instances[wanted].mesh != it->second.get())
        rebuild = true;
      ++wanted;
    }
    if (wanted != instances.size()) rebuild = true;
    if (rebuild) {
      release_top();  // before any mesh scene it instances goes
      std::unordered_map<const dart::dynamics::Shape*, std::unique_ptr<MeshGeometry>> kept;
      for (std::uint32_t i = 0; i < objects.size(); ++i) {
        if (objects[i].kind != Kind::mesh) continue;
        const MeshShape* shape = mesh_of(objects[i]);
        if (kept.count(shape)) continue;
        auto it = meshes.find(shape);
        if (it != meshes.end() && current(*it->second, *shape)) {
          kept.emplace(shape, std::move(it->second));
          continue;
        }
        auto g = std::make_unique<MeshGeometry>();
        g->shape = objects[i].frame->getShape();
        g->ai = shape->getMesh();
        g->version = shape->getVersion();
        g->scale = shape->getScale();
        build(device.get(), *g);
        kept.emplace(shape, std::move(g));
      }
      meshes = std::move(kept);  // the meshes no longer shown go
      top = rtcNewScene(device.get());
      rtcSetSceneFlags(top, static_cast<RTCSceneFlags>(RTC_SCENE_FLAG_DYNAMIC | RTC_SCENE_FLAG_ROBUST));
      rtcSetSceneBuildQuality(top, RTC_BUILD_QUALITY_LOW);
      for (std::uint32_t i = 0; i < objects.size(); ++i) {
        if (objects[i].kind != Kind::mesh) continue;
        const MeshGeometry* g = meshes.at(mesh_of(objects[i])).get();
        if (!g->scene) continue;
        RTCGeometry inst = rtcNewGeometry(device.get(), RTC_GEOMETRY_TYPE_INSTANCE);
        rtcSetGeometryInstancedScene(inst, g->scene);
        rtcAttachGeometryByID(top, inst, static_cast<unsigned>(instances.size()));
        instances.push_back({inst, g, i});
      }
      check(device.get(), "creating the instances");
    }
    for (auto& inst : instances) {
      const Eigen::Matrix4d m = objects[inst.object].pose.matrix();
      float xfm[12];  // 3 x 4, column-major
      for (int c = 0; c < 4; ++c)
        for (int r = 0; r < 3; ++r) xfm[3 * c + r] = static_cast<float>(m(r, c));
      rtcSetGeometryTransform(inst.geom, 0, RTC_FORMAT_FLOAT3X4_COLUMN_MAJOR, xfm);
      rtcCommitGeometry(inst.geom);
    }
    rtcCommitScene(top);
    check(device.get(), "committing the frame");
  }
  std::size_t triangles() const {
    std::size_t n = 0;
    for (const auto& i : instances) n += i.mesh->planes.size();
    return n;
  }
};

SensingScene::SensingScene(MeshBackend meshes)
    : BulletCollisionGroup(dart::collision::BulletCollisionDetector::create()), mesh_backend_(meshes) {
  if (mesh_backend_ == MeshBackend::embree) embree_ = std::make_unique<Embree>();
}

SensingScene::~SensingScene() = default;

void SensingScene::add(const dart::dynamics::SkeletonPtr& skeleton, Geometry which) {
  require(skeleton != nullptr, "SensingScene::add: null skeleton");
  if (which == Geometry::collision) {
    addShapeFramesOf(skeleton.get());
    return;
  }
  for (std::size_t b = 0; b < skeleton->getNumBodyNodes(); ++b)
    for (auto* node : skeleton->getBodyNode(b)->getShapeNodesWith<dart::dynamics::VisualAspect>())
      if (!node->getVisualAspect()->isHidden()) addShapeFrame(node);
}

void SensingScene::clear() {
  removeAllShapeFrames();
  objects_.clear();
  direct_.clear();
  if (embree_) {
    embree_->release_top();
    embree_->meshes.clear();
  }
}

std::size_t SensingScene::mesh_triangles() const { return embree_ ? embree_->triangles() : 0; }

void SensingScene::sync() {
  updateEngineData();
  objects_.clear();
  direct_.clear();
  objects_.reserve(mObjectInfoList.size());
  for (const auto& info : mObjectInfoList) {
    auto* object = static_cast<dart::collision::BulletCollisionObject*>(info->mObject.get());
    btCollisionObject* bt = object->getBulletCollisionObject();
    btVector3 lo, hi;
    bt->getCollisionShape()->getAabb(bt->getWorldTransform(), lo, hi);
    Eigen::Vector3f rgb(0.5f, 0.5f, 0.5f);
    if (const auto* visual = info->mFrame->getVisualAspect()) rgb = visual->getRGB().cast<float>();
    const Eigen::Isometry3d pose = info->mFrame->getWorldTransform();
    Object o{bt, to_eigen(lo), to_eigen(hi), rgb, Kind::other, Eigen::Vector3d::Zero(), pose, pose.inverse(Eigen::Isometry),
             info->mFrame};
    const auto* shape = info->mFrame->getShape().get();
    using namespace dart::dynamics;
    if (shape->is<BoxShape>()) {
      o.kind = Kind::box;
      o.param = 0.5 * static_cast<const BoxShape*>(shape)->getSize();
    } else if (shape->is<SphereShape>()) {
      o.kind = Kind::sphere;
      o.param.x() = static_cast<const SphereShape*>(shape)->getRadius();
    } else if (shape->is<CylinderShape>()) {
      o.kind = Kind::cylinder;
      o.param = {static_cast<const CylinderShape*>(shape)->getRadius(),
                 0.5 * static_cast<const CylinderShape*>(shape)->getHeight(), 0.0};
    } else if (shape->is<CapsuleShape>()) {
      o.kind = Kind::capsule;
      o.param = {static_cast<const CapsuleShape*>(shape)->getRadius(),
                 0.5 * static_cast<const CapsuleShape*>(shape)->getHeight(), 0.0};
    } else if (shape->is<MeshShape>() && embree_) {  // exactly MeshShape (SoftMeshShape and others: Bullet)
      require(static_cast<const MeshShape*>(shape)->getMesh() != nullptr, "SensingScene: the MeshShape of '",
              info->mFrame->getName(), "' has no mesh (did '", static_cast<const MeshShape*>(shape)->getMeshPath(),
              "' load?)");
      o.kind = Kind::mesh;
    }
    if (o.kind != Kind::mesh) direct_.push_back(static_cast<std::uint32_t>(objects_.size()));
    objects_.push_back(o);
  }
  if (embree_) embree_->sync(objects_);
}

// The primitives and Bullet-path shapes along the segment from + t d, t in [0, 1]: the nearest (best, best_t), or
// best = -1 and best_t = 1.
void SensingScene::cast_direct(const Eigen::Vector3d& from, const Eigen::Vector3d& d, int& best, double& best_t) const {
  best = -1;
  best_t = 1.0;
  for (const std::uint32_t i : direct_) {
    const auto& o = objects_[i];
    if (!segment_hits_box(from, d, o.lo, o.hi, best_t)) continue;
    double t = kInf;
    if (o.kind == Kind::other) {  // Bullet's narrow phase (single precision in Debian's build)
      const btVector3 bfrom = to_bt(from), bto = to_bt(from + d);
      btTransform tf_from, tf_to;
      tf_from.setIdentity();
      tf_to.setIdentity();
      tf_from.setOrigin(bfrom);
      tf_to.setOrigin(bto);
      btCollisionWorld::ClosestRayResultCallback cb(bfrom, bto);
      cb.m_closestHitFraction = static_cast<btScalar>(best_t);
      cb.m_collisionObject = nullptr;
      btCollisionWorld::rayTestSingle(tf_from, tf_to, o.bt, o.bt->getCollisionShape(), o.bt->getWorldTransform(), cb);
      if (cb.m_collisionObject) t = cb.m_closestHitFraction;
    } else {  // primitives exactly, in double, in the shape's frame
      const Eigen::Vector3d lo = o.inv * from, ld = o.inv.linear() * d;
      switch (o.kind) {
        case Kind::box: t = hit_box(lo, ld, o.param); break;
        case Kind::sphere: t = hit_sphere(lo, ld, o.param.x()); break;
        case Kind::cylinder: t = hit_cylinder(lo, ld, o.param.x(), o.param.y(), true); break;
        case Kind::capsule:
          t = std::min({hit_cylinder(lo, ld, o.param.x(), o.param.y(), false),
                        hit_sphere(lo - Eigen::Vector3d(0, 0, o.param.y()), ld, o.param.x()),
                        hit_sphere(lo + Eigen::Vector3d(0, 0, o.param.y()), ld, o.param.x())});
          break;
        case Kind::mesh:
        case Kind::other: break;
      }
    }
    if (t <= best_t && (t < best_t || best < 0)) {  // best_t <= 1: a hit within the segment
      best_t = t;
      best = static_cast<int>(i);
    }
  }
}

namespace {
// An Embree ray for the segment from + t d, t in [0, t_max (1 + 1e-5)]: a little past the nearest primitive (or the
// segment's end), since the double depth computed after decides.
void embree_ray(const Eigen::Vector3d& from, const Eigen::Vector3d& d, double t_max, RTCRayHit& rh) {
  rh.ray.org_x = static_cast<float>(from.x());
  rh.ray.org_y = static_cast<float>(from.y());
  rh.ray.org_z = static_cast<float>(from.z());
  rh.ray.dir_x = static_cast<float>(d.x());
  rh.ray.dir_y = static_cast<float>(d.y());
  rh.ray.dir_z = static_cast<float>(d.z());
  rh.ray.tnear = 0.0f;
  rh.ray.tfar = static_cast<float>(t_max) * (1.0f + 1e-5f);
  rh.ray.time = 0.0f;
  rh.ray.mask = 0xFFFFFFFFu;
  rh.ray.id = 0;
  rh.ray.flags = 0;
  rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
}
}  // namespace

// Embree's hit (if any) against the nearest direct one: the depth of the hit triangle recomputed in double.
void SensingScene::merge_mesh_hit(const Eigen::Vector3d& from, const Eigen::Vector3d& d, const RTCRayHit& rh,
                                  int& best, double& best_t) const {
  if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) return;
  const auto& inst = embree_->instances[rh.hit.instID[0]];
  const Object& o = objects_[inst.object];
  double t = rh.ray.tfar;
  // the exact intersection with the hit triangle's plane, in double, in the shape's frame
  const Eigen::Vector4d& plane = inst.mesh->planes[rh.hit.primID];
  const Eigen::Vector3d n = plane.head<3>(), lo = o.inv * from, ld = o.inv.linear() * d;
  const double den = n.dot(ld);
  if (den != 0.0) {
    const double exact = (plane[3] - n.dot(lo)) / den;
    if (std::abs(exact - t) <= 1e-4 * std::max(1.0, t)) t = exact;  // else a ray along the triangle: keep Embree's
  }
  if (t >= 0.0 && t <= best_t && (t < best_t || best < 0)) {
    best_t = t;
    best = static_cast<int>(inst.object);
  }
}

bool SensingScene::finish(const Eigen::Vector3d& from, const Eigen::Vector3d& d, int best, double best_t,
                          Hit& hit) const {
  if (best < 0) return false;
  const Object& o = objects_[static_cast<std::size_t>(best)];
  hit.fraction = best_t;
  hit.point = from + hit.fraction * d;
  hit.rgb = o.rgb;
  hit.frame = o.frame;
  return true;
}

bool SensingScene::cast(const Eigen::Vector3d& from, const Eigen::Vector3d& to, Hit& hit) const {
  const Eigen::Vector3d d = to - from;
  int best;
  double best_t;
  cast_direct(from, d, best, best_t);
  if (embree_ && !embree_->instances.empty()) {  // the meshes: nearest triangle by Embree, depth in double
    RTCRayHit rh;
    embree_ray(from, d, best_t, rh);
    RTCIntersectContext context;
    rtcInitIntersectContext(&context);
    rtcIntersect1(embree_->top, &context, &rh);
    merge_mesh_hit(from, d, rh, best, best_t);
  }
  return finish(from, d, best, best_t, hit);
}

void SensingScene::cast(const Eigen::Vector3d& from, const Eigen::Vector3d* to, std::size_t n, Hit* hits,
                        bool* ok) const {
  constexpr std::size_t kChunk = 64;
  int best[kChunk];
  double best_t[kChunk];
  alignas(16) RTCRayHit rh[kChunk];
  const bool meshes = embree_ && !embree_->instances.empty();
  for (std::size_t start = 0; start < n; start += kChunk) {
    const std::size_t m = std::min(kChunk, n - start);
    for (std::size_t j = 0; j < m; ++j) {
      const Eigen::Vector3d d = to[start + j] - from;
      cast_direct(from, d, best[j], best_t[j]);
      if (meshes) embree_ray(from, d, best_t[j], rh[j]);
    }
    if (meshes) {  // one stream: Embree traces the coherent rays of a camera row in packets
      RTCIntersectContext context;
      rtcInitIntersectContext(&context);
      context.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
      rtcIntersect1M(embree_->top, &context, rh, static_cast<unsigned>(m), sizeof(RTCRayHit));
    }
    for (std::size_t j = 0; j < m; ++j) {
      const Eigen::Vector3d d = to[start + j] - from;
      if (meshes) merge_mesh_hit(from, d, rh[j], best[j], best_t[j]);
      ok[start + j] = finish(from, d, best[j], best_t[j], hits[start + j]);
    }
  }
}

void Intrinsics::validate() const {
  require(width > 0 && height > 0, "Intrinsics: the resolution must be positive, got ", width, " x ", height);
  require(std::isfinite(fov_y) && fov_y > 0.0 && fov_y < 3.1, "Intrinsics: fov_y must be in (0, 3.1) rad, got ",
          fov_y);
  require(std::isfinite(max_depth) && max_depth > 0.0, "Intrinsics: max_depth must be positive, got ", max_depth);
}

double Intrinsics::focal() const { return 0.5 * height / std::tan(0.5 * fov_y); }

Eigen::Isometry3d look_at(const Eigen::Vector3d& eye, const Eigen::Vector3d& target, const Eigen::Vector3d& up) {
  const Eigen::Vector3d z = target - eye;
  require(z.norm() > 1e-12, "look_at: eye and target coincide");
  const Eigen::Vector3d zf = z.normalized();
  Eigen::Vector3d x = zf.cross(up);  // right = forward x up (up maps to -y)
  require(x.norm() > 1e-9, "look_at: the view direction is parallel to up");
  x.normalize();
  const Eigen::Vector3d y = zf.cross(x);
  Eigen::Isometry3d t = Eigen::Isometry3d::Identity();
  t.linear().col(0) = x;
  t.linear().col(1) = y;
  t.linear().col(2) = zf;
  t.translation() = eye;
  return t;
}

Eigen::Isometry3d jitter_pose(const double (&u)[6], double translation, double angle) {
  Eigen::Isometry3d t = Eigen::Isometry3d::Identity();
  t.translation() = Eigen::Vector3d(2 * u[0] - 1, 2 * u[1] - 1, 2 * u[2] - 1) * translation;
  t.linear() = (Eigen::AngleAxisd((2 * u[5] - 1) * angle, Eigen::Vector3d::UnitZ()) *
                Eigen::AngleAxisd((2 * u[4] - 1) * angle, Eigen::Vector3d::UnitY()) *
                Eigen::AngleAxisd((2 * u[3] - 1) * angle, Eigen::Vector3d::UnitX()))
                   .toRotationMatrix();
  return t;
}

RayCastCamera::RayCastCamera(Intrinsics k, const Eigen::Isometry3d& pose, const dart::dynamics::BodyNode* mount)
    : k_(k), pose_(pose), mount_(mount) {
  k_.validate();
}

Eigen::Isometry3d RayCastCamera::world_pose() const {
  const Eigen::Isometry3d base = mount_ ? mount_->getWorldTransform() * pose_ : pose_;
  return base * jitter_;
}

template <class F>
void RayCastCamera::cast_all(const SensingScene& scene, int threads, F&& on_pixel) const {
  const Eigen::Isometry3d t = world_pose();
  const Eigen::Vector3d eye = t.translation();
  const Eigen::Matrix3d r = t.linear();
  const double f = k_.focal(), cx = 0.5 * k_.width, cy = 0.5 * k_.height;
  parallel_for(k_.height, threads, [&](std::int64_t v) {
    // a row at a time (per thread, reused): the rays through the pixels' centres, ending at depth max_depth
    thread_local std::vector<Eigen::Vector3d> to_storage;
    thread_local std::vector<SensingScene::Hit> hit_storage;
    thread_local std::vector<char> ok_storage;
    std::vector<Eigen::Vector3d>& to = to_storage;
    std::vector<SensingScene::Hit>& hits = hit_storage;
    std::vector<char>& ok = ok_storage;
    const auto w = static_cast<std::size_t>(k_.width);
    to.resize(w);
    hits.resize(w);
    ok.resize(w);
    for (int u = 0; u < k_.width; ++u) {
      const Eigen::Vector3d dir_cam((u + 0.5 - cx) / f, (static_cast<double>(v) + 0.5 - cy) / f, 1.0);
      to[static_cast<std::size_t>(u)] = eye + r * (dir_cam * k_.max_depth);
    }
    scene.cast(eye, to.data(), w, hits.data(), reinterpret_cast<bool*>(ok.data()));
    for (int u = 0; u < k_.width; ++u)
      on_pixel(static_cast<int>(v), u, ok[static_cast<std::size_t>(u)] != 0, hits[static_cast<std::size_t>(u)]);
  });
}

std::size_t RayCastCamera::capture(const SensingScene& scene, std::vector<float>& out, int threads) const {
  const std::size_t n = static_cast<std::size_t>(k_.width) * static_cast<std::size_t>(k_.height);
  // per calling thread, reused across frames; bound to references, since inside the parallel lambda the names
  // of thread_local variables would denote each worker's own instance
  thread_local std::vector<float> frame_storage;
  thread_local std::vector<char> valid_storage;
  std::vector<float>& frame = frame_storage;
  std::vector<char>& valid = valid_storage;
  frame.resize(6 * n);
  valid.assign(n, 0);
  cast_all(scene, threads, [&](int v, int u, bool ok, const SensingScene::Hit& hit) {
    const std::size_t i = static_cast<std::size_t>(v) * static_cast<std::size_t>(k_.width) + static_cast<std::size_t>(u);
    if (!ok) return;
    valid[i] = 1;
    float* p = frame.data() + 6 * i;
    for (int c = 0; c < 3; ++c) p[c] = static_cast<float>(hit.point[c]);
    for (int c = 0; c < 3; ++c) p[3 + c] = hit.rgb[c];
  });
  std::size_t count = 0;
  for (std::size_t i = 0; i < n; ++i) {
    if (!valid[i]) continue;
    out.insert(out.end(), frame.begin() + static_cast<std::ptrdiff_t>(6 * i),
               frame.begin() + static_cast<std::ptrdiff_t>(6 * i + 6));
    ++count;
  }
  return count;
}

std::vector<double> RayCastCamera::depth(const SensingScene& scene, int threads) const {
  std::vector<double> d(static_cast<std::size_t>(k_.width) * static_cast<std::size_t>(k_.height), 0.0);
  cast_all(scene, threads, [&](int v, int u, bool ok, const SensingScene::Hit& hit) {
    if (ok) d[static_cast<std::size_t>(v) * static_cast<std::size_t>(k_.width) + static_cast<std::size_t>(u)] =
        hit.fraction * k_.max_depth;
  });
  return d;
}

}  // namespace pprl::dart_env
