#pragma once
// Virtual depth cameras over a DART world: pinhole cameras (resolution, vertical field of view, range) fixed in
// the world or mounted on a body, whose rays are cast against the primitive collision shapes of the scene with
// Bullet. A frame synchronises the shapes' transforms once, then casts every ray directly (Bullet's narrow
// phase per candidate object, after a ray-box test against each object's bounding box), split over threads;
// the result is the hit points with the colour of the hit shape's VisualAspect. DART's primitives (box, sphere,
// cylinder, capsule) are intersected in closed form in double precision: Debian's Bullet is built in single
// precision and its convex cast is off by up to 4 mm on a sphere; other shapes (meshes) go through Bullet's
// btCollisionWorld::rayTestSingle.
//
// Camera frame convention (OpenCV): x right, y down, z forward; depth is the z coordinate in that frame.
#include <Eigen/Geometry>
#include <memory>
#include <vector>

#include <dart/collision/bullet/BulletCollisionDetector.hpp>
#include <dart/collision/bullet/BulletCollisionGroup.hpp>
#include <dart/dynamics/BodyNode.hpp>
#include <dart/dynamics/Skeleton.hpp>

namespace pprl::dart_env {

/// The collision shapes a camera can see, kept in a Bullet world of their own (not the physics one).
class SensingScene : public dart::collision::BulletCollisionGroup {
 public:
  SensingScene();
  /// Adds every shape of the skeleton that has a collision aspect.
  void add(const dart::dynamics::SkeletonPtr& skeleton);
  /// Removes every shape.
  void clear();
  /// Copies the current transforms of every shape into the Bullet objects, and their bounding boxes and colours
  /// into flat arrays: call once per frame (after the physics steps), before casting.
  void sync();

  /// The nearest hit of the segment from -> to (after sync): the point and the hit shape's colour.
  struct Hit {
    Eigen::Vector3d point;
    Eigen::Vector3f rgb;
    double fraction;  ///< along the segment, in [0, 1]
  };
  bool cast(const Eigen::Vector3d& from, const Eigen::Vector3d& to, Hit& hit) const;
  std::size_t objects() const { return objects_.size(); }

 private:
  enum class Kind { box, sphere, cylinder, capsule, other };
  struct Object {
    btCollisionObject* bt;
    Eigen::Vector3d lo, hi;  // world bounding box (Bullet's, with its margin)
    Eigen::Vector3f rgb;
    Kind kind;
    Eigen::Vector3d param;  // box: half extents; sphere: radius; cylinder, capsule: radius, half height
    Eigen::Isometry3d pose, inv;  // world_T_shape and its inverse
  };
  std::vector<Object> objects_;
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
