#pragma once
// Virtual depth cameras over a DART world: pinhole cameras (resolution, vertical field of view, range) fixed in
// the world or mounted on a body, whose rays are cast against the shapes of a SensingScene, split over threads;
// the result is the hit points with the colour of the hit shape's VisualAspect. A frame synchronises the shapes'
// transforms once (SensingScene::sync), then casts every ray (SensingScene::cast, const and thread-safe).
//
// - DART's primitives (box, sphere, cylinder, capsule) are intersected in closed form in double precision, after
//   a ray-box test against each one's bounding box (Debian's Bullet is single precision: its convex cast is off by
//   up to 4 mm on a sphere).
// - Triangle meshes (dart::dynamics::MeshShape: every mesh of its assimp scene, at the shape's scale) go to
//   Embree 3: each shape's triangles are built once into an Embree scene of their own, instanced into one top
//   scene whose instance transforms sync() updates (one commit per frame); a camera's rays go to Embree a row at
//   a time, as one coherent stream (packets). Embree works in float; the depth of its hit is recomputed in double
//   from the hit triangle's plane (see camera.cpp), so that a box given as a mesh and the same box as a BoxShape
//   give the same depths to well below 1e-5 m.
// - Any other shape (SoftMeshShape, ellipsoid, cone, plane, ...) and, on request (MeshBackend::bullet), the
//   meshes too, go through Bullet's btCollisionWorld::rayTestSingle (about 70 us per ray on a mesh).
//
// Camera frame convention (OpenCV): x right, y down, z forward; depth is the z coordinate in that frame.
#include <Eigen/Geometry>
#include <cstdint>
#include <memory>
#include <vector>

#include <dart/collision/bullet/BulletCollisionDetector.hpp>
#include <dart/collision/bullet/BulletCollisionGroup.hpp>
#include <dart/dynamics/BodyNode.hpp>
#include <dart/dynamics/ShapeFrame.hpp>
#include <dart/dynamics/Skeleton.hpp>

struct RTCRayHit;  // Embree's (embree3/rtcore_ray.h), used by camera.cpp only

namespace pprl::dart_env {

/// The shapes a camera can see. Primitives and Bullet-path shapes are kept in a Bullet world of their own (not the
/// physics one), meshes in Embree scenes. Neither copyable nor movable (hold it where it stays).
class SensingScene : public dart::collision::BulletCollisionGroup {
 public:
  /// Where triangle meshes are intersected: Embree (the default), or Bullet's narrow phase (slow; kept for
  /// comparison).
  enum class MeshBackend { embree, bullet };
  /// Which shapes of a skeleton add() takes: those with a collision aspect (what the physics sees: for a URDF
  /// robot, its <collision> geometry), or those with a visual aspect that is not hidden (its <visual> geometry).
  enum class Geometry { collision, visual };

  explicit SensingScene(MeshBackend meshes = MeshBackend::embree);
  ~SensingScene() override;
  SensingScene(const SensingScene&) = delete;
  SensingScene& operator=(const SensingScene&) = delete;

  /// Adds every shape of the skeleton that has a collision aspect (or, with Geometry::visual, a visible visual
  /// aspect).
  void add(const dart::dynamics::SkeletonPtr& skeleton, Geometry which = Geometry::collision);
  /// Removes every shape.
  void clear();
  /// Copies the current transforms of every shape into the Bullet objects and the Embree instances (building the
  /// Embree geometry of a mesh shape the first time it is seen, or again when its scale or version changed), and
  /// their bounding boxes and colours into flat arrays: call once per frame (after the physics steps), before
  /// casting. Throws InvalidArgument for a MeshShape without a mesh (a file that did not load).
  void sync();

  /// The nearest hit of the segment from -> to (after sync): the point and the hit shape's colour.
  struct Hit {
    Eigen::Vector3d point;
    Eigen::Vector3f rgb;
    double fraction;  ///< along the segment, in [0, 1]
    const dart::dynamics::ShapeFrame* frame = nullptr;  ///< the shape frame hit
  };
  bool cast(const Eigen::Vector3d& from, const Eigen::Vector3d& to, Hit& hit) const;
  /// The same for n segments from one point (a camera's rays): ok[i] says whether hits[i] is a hit. The meshes
  /// are traced as coherent streams (Embree packets), the primitives one by one.
  void cast(const Eigen::Vector3d& from, const Eigen::Vector3d* to, std::size_t n, Hit* hits, bool* ok) const;
  /// Shapes seen by the last sync (primitives, meshes and others).
  std::size_t objects() const { return objects_.size(); }
  /// Triangles in Embree after the last sync (each instance counted once per shape instanced).
  std::size_t mesh_triangles() const;

 private:
  enum class Kind { box, sphere, cylinder, capsule, mesh, other };
  struct Object {
    btCollisionObject* bt;
    Eigen::Vector3d lo, hi;  // world bounding box (Bullet's, with its margin)
    Eigen::Vector3f rgb;
    Kind kind;
    Eigen::Vector3d param;  // box: half extents; sphere: radius; cylinder, capsule: radius, half height
    Eigen::Isometry3d pose, inv;  // world_T_shape and its inverse
    const dart::dynamics::ShapeFrame* frame;
  };
  struct Embree;  // the Embree device, scenes and the per-instance data (camera.cpp)
  void cast_direct(const Eigen::Vector3d& from, const Eigen::Vector3d& d, int& best, double& best_t) const;
  void merge_mesh_hit(const Eigen::Vector3d& from, const Eigen::Vector3d& d, const ::RTCRayHit& rh, int& best,
                      double& best_t) const;
  bool finish(const Eigen::Vector3d& from, const Eigen::Vector3d& d, int best, double best_t, Hit& hit) const;
  MeshBackend mesh_backend_;
  std::vector<Object> objects_;
  std::vector<std::uint32_t> direct_;  // the objects cast one by one (primitives, Bullet path), indices
  std::unique_ptr<Embree> embree_;
};

/// Resolution, vertical field of view and range of a pinhole camera.
struct Intrinsics {
  int width = 64, height = 64;
  double fov_y = 1.0;      ///< vertical field of view, radians
  double max_depth = 3.0;  ///< rays end at this depth (z in the camera frame); nothing farther is seen
  void validate() const;
  /// The focal length in pixels.
  double focal() const;
};

/// world_T_camera for a camera at eye looking at target, with `up` roughly up in the image (y down = -up).
Eigen::Isometry3d look_at(const Eigen::Vector3d& eye, const Eigen::Vector3d& target,
                          const Eigen::Vector3d& up = Eigen::Vector3d::UnitZ());

/// One camera: its intrinsics and its pose, fixed in the world or mounted on a body (the pose is then
/// body_T_camera and moves with the body).
class RayCastCamera {
 public:
  RayCastCamera(Intrinsics k, const Eigen::Isometry3d& pose, const dart::dynamics::BodyNode* mount = nullptr);
  const Intrinsics& intrinsics() const { return k_; }
  /// world_T_camera now (with the jitter applied).
  Eigen::Isometry3d world_pose() const;
  /// Sets a perturbation applied to the pose (camera_T_perturbed): the per-episode jitter.
  void set_jitter(const Eigen::Isometry3d& jitter) { jitter_ = jitter; }
  void set_pose(const Eigen::Isometry3d& pose) { pose_ = pose; }

  /// Casts every ray of a frame against the scene (synchronised by the caller) and appends the hits as
  /// x, y, z, r, g, b floats to `out`, in the world frame, in row-major pixel order. `threads` splits the
  /// rows (0: the default thread count). Returns the number of points appended.
  std::size_t capture(const SensingScene& scene, std::vector<float>& out, int threads = 1) const;
  /// The depth image (z in the camera frame; 0 where nothing is hit), row-major.
  std::vector<double> depth(const SensingScene& scene, int threads = 1) const;

 private:
  template <class F>
  void cast_all(const SensingScene& scene, int threads, F&& on_pixel) const;
  Intrinsics k_;
  Eigen::Isometry3d pose_;
  Eigen::Isometry3d jitter_ = Eigen::Isometry3d::Identity();
  const dart::dynamics::BodyNode* mount_;
};

/// A random rigid perturbation: translation uniform in +-translation on each axis, rotation uniform in
/// +-angle rad about each axis (the paper's camera jitter), from three uniform draws in [0, 1) per part.
Eigen::Isometry3d jitter_pose(const double (&u)[6], double translation, double angle);

}  // namespace pprl::dart_env
