#include "camera.hpp"

#include <cmath>
#include <limits>

#include <dart/collision/bullet/BulletCollisionObject.hpp>
#include <dart/dynamics/BoxShape.hpp>
#include <dart/dynamics/CapsuleShape.hpp>
#include <dart/dynamics/CylinderShape.hpp>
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
}  // namespace

SensingScene::SensingScene() : BulletCollisionGroup(dart::collision::BulletCollisionDetector::create()) {}

void SensingScene::add(const dart::dynamics::SkeletonPtr& skeleton) {
  require(skeleton != nullptr, "SensingScene::add: null skeleton");
  addShapeFramesOf(skeleton.get());
}

void SensingScene::clear() {
  removeAllShapeFrames();
  objects_.clear();
}

void SensingScene::sync() {
  updateEngineData();
  objects_.clear();
  objects_.reserve(mObjectInfoList.size());
  for (const auto& info : mObjectInfoList) {
    auto* object = static_cast<dart::collision::BulletCollisionObject*>(info->mObject.get());
    btCollisionObject* bt = object->getBulletCollisionObject();
    btVector3 lo, hi;
    bt->getCollisionShape()->getAabb(bt->getWorldTransform(), lo, hi);
    Eigen::Vector3f rgb(0.5f, 0.5f, 0.5f);
    if (const auto* visual = info->mFrame->getVisualAspect()) rgb = visual->getRGB().cast<float>();
    const Eigen::Isometry3d pose = info->mFrame->getWorldTransform();
    Object o{bt, to_eigen(lo), to_eigen(hi), rgb, Kind::other, Eigen::Vector3d::Zero(), pose, pose.inverse(Eigen::Isometry)};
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
    }
    objects_.push_back(o);
  }
}

bool SensingScene::cast(const Eigen::Vector3d& from, const Eigen::Vector3d& to, Hit& hit) const {
  const Eigen::Vector3d d = to - from;
  const btVector3 bfrom = to_bt(from), bto = to_bt(to);
  btTransform tf_from, tf_to;
  tf_from.setIdentity();
  tf_to.setIdentity();
  tf_from.setOrigin(bfrom);
  tf_to.setOrigin(bto);
  btCollisionWorld::ClosestRayResultCallback cb(bfrom, bto);
  int best = -1;
  double best_t = 1.0;
  for (std::size_t i = 0; i < objects_.size(); ++i) {
    const auto& o = objects_[i];
    if (!segment_hits_box(from, d, o.lo, o.hi, best_t)) continue;
    double t = kInf;
    if (o.kind == Kind::other) {  // Bullet's narrow phase (single precision in Debian's build)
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
        case Kind::other: break;
      }
    }
    if (t <= best_t && (t < best_t || best < 0)) {  // best_t <= 1: a hit within the segment
      best_t = t;
      best = static_cast<int>(i);
    }
  }
  if (best < 0) return false;
  hit.fraction = best_t;
  hit.point = from + hit.fraction * d;
  hit.rgb = objects_[static_cast<std::size_t>(best)].rgb;
  return true;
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
    SensingScene::Hit hit;
    for (int u = 0; u < k_.width; ++u) {
      // a ray through the pixel's centre, ending at depth max_depth
      const Eigen::Vector3d dir_cam((u + 0.5 - cx) / f, (static_cast<double>(v) + 0.5 - cy) / f, 1.0);
      const Eigen::Vector3d to = eye + r * (dir_cam * k_.max_depth);
      const bool ok = scene.cast(eye, to, hit);
      on_pixel(static_cast<int>(v), u, ok, hit);
    }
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
