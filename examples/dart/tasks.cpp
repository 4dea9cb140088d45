#include "tasks.hpp"

#include <algorithm>
#include <cmath>

#include <dart/collision/bullet/BulletCollisionDetector.hpp>
#include <dart/constraint/ConstraintSolver.hpp>
#include <dart/dynamics/BodyNode.hpp>
#include <dart/dynamics/BoxShape.hpp>
#include <dart/dynamics/CylinderShape.hpp>
#include <dart/dynamics/FreeJoint.hpp>
#include <dart/dynamics/PrismaticJoint.hpp>
#include <dart/dynamics/RevoluteJoint.hpp>
#include <dart/dynamics/ShapeNode.hpp>
#include <dart/dynamics/Skeleton.hpp>
#include <dart/dynamics/SphereShape.hpp>
#include <dart/dynamics/WeldJoint.hpp>
#include <dart/simulation/World.hpp>

#include "camera.hpp"
#include "pprl/cloud/preprocess.hpp"
#include "pprl/core/random.hpp"

namespace pprl::dart_env {

using dart::dynamics::BodyNode;
using dart::dynamics::BoxShape;
using dart::dynamics::CylinderShape;
using dart::dynamics::SkeletonPtr;
using dart::dynamics::SphereShape;
using Eigen::Isometry3d;
using Eigen::Vector3d;

Task parse_task(std::string_view name) {
  if (name == "reach") return Task::reach;
  if (name == "push") return Task::push;
  if (name == "open_drawer" || name == "drawer") return Task::open_drawer;
  throw InvalidArgument(detail::cat("unknown task '", name, "' (known: reach, push, open_drawer)"));
}

const char* task_name(Task t) {
  switch (t) {
    case Task::reach: return "reach";
    case Task::push: return "push";
    case Task::open_drawer: return "open_drawer";
  }
  return "?";
}

Geometry parse_geometry(std::string_view name) {
  if (name == "train") return Geometry::train;
  if (name == "held_out" || name == "held-out" || name == "heldout") return Geometry::held_out;
  throw InvalidArgument(detail::cat("unknown geometry set '", name, "' (known: train, held_out)"));
}

Frame parse_frame(std::string_view name) {
  if (name == "world") return Frame::world;
  if (name == "base") return Frame::base;
  if (name == "camera") return Frame::camera;
  throw InvalidArgument(detail::cat("unknown frame '", name, "' (known: world, base, camera)"));
}

const char* frame_name(Frame f) {
  switch (f) {
    case Frame::world: return "world";
    case Frame::base: return "base";
    case Frame::camera: return "camera";
  }
  return "?";
}

TaskSpec task_spec(Task t) {
  switch (t) {
    case Task::reach: return {50, 0.95, 0.03};
    case Task::push: return {100, 0.97, 0.05};
    case Task::open_drawer: return {100, 0.97, 0.5};
  }
  return {50, 0.95, 0.0};
}

void EnvOptions::validate() const {
  require(camera_width > 0 && camera_height > 0 && camera_width <= 1024 && camera_height <= 1024,
          "EnvOptions: camera resolution must be in 1..1024, got ", camera_width, " x ", camera_height);
  require(camera_jitter >= 0 && camera_jitter_angle >= 0, "EnvOptions: camera jitter must be >= 0");
  require(voxel >= 0 && std::isfinite(voxel), "EnvOptions: voxel must be >= 0, got ", voxel);
  require(max_points >= 8, "EnvOptions: max_points must be >= 8, got ", max_points);
  require(target_points >= 0 && target_points <= 256, "EnvOptions: target_points must be in 0..256, got ",
          target_points);
  require(time_limit >= 0, "EnvOptions: time_limit must be >= 0 (0: the task's), got ", time_limit);
  require(physics_dt > 0 && control_dt >= physics_dt, "EnvOptions: need 0 < physics_dt <= control_dt, got ",
          physics_dt, ", ", control_dt);
  require(geometries >= 1, "EnvOptions: geometries must be >= 1, got ", geometries);
}

namespace {

constexpr double kMaxSpeed = 1.5;    // rad/s at |action| = 1
constexpr double kTipOffset = 0.08;  // fingertip centre in the hand's frame (z)
constexpr double kTipRadius = 0.02;
const Vector3d kNormCentre(0.35, 0.0, 0.25);
constexpr double kReachLo[3] = {0.25, -0.25, 0.05}, kReachHi[3] = {0.5, 0.25, 0.4};  // reach's target region
constexpr int kReachCells[3] = {4, 4, 3};
constexpr double kNormScale = 0.5;

Isometry3d translation(double x, double y, double z) {
  Isometry3d t = Isometry3d::Identity();
  t.translation() = Vector3d(x, y, z);
  return t;
}

// A shape with visual, collision and dynamics aspects at `where` in the body's frame.
void add_shape(BodyNode* body, const dart::dynamics::ShapePtr& shape, const Isometry3d& where, const Vector3d& rgb) {
  auto* node = body->createShapeNodeWith<dart::dynamics::VisualAspect, dart::dynamics::CollisionAspect,
                                         dart::dynamics::DynamicsAspect>(shape);
  node->setRelativeTransform(where);
  node->getVisualAspect()->setColor(rgb);
}

void set_mass(BodyNode* body, double mass, const dart::dynamics::Shape& shape, const Vector3d& com) {
  dart::dynamics::Inertia inertia;
  inertia.setMass(mass);
  inertia.setMoment(shape.computeInertia(mass));
  inertia.setLocalCOM(com);
  body->setInertia(inertia);
}

template <class J>
std::pair<J*, BodyNode*> add_link(const SkeletonPtr& skel, BodyNode* parent, const std::string& name,
                                  const Isometry3d& parent_to_joint, const Vector3d& axis) {
  typename J::Properties p;
  p.mName = name + "_joint";
  p.mT_ParentBodyToJoint = parent_to_joint;
  p.mAxis = axis;
  return skel->createJointAndBodyNodePair<J>(parent, p, BodyNode::AspectProperties(name));
}

// The 4-joint arm: a fixed base, a turret about z, then shoulder, elbow and wrist pitch joints (about y), links
// of boxes and cylinders, a spherical fingertip. Joint-velocity servos with torque limits.
struct Arm {
  SkeletonPtr skel;
  BodyNode* turret = nullptr;
  BodyNode* hand = nullptr;
  std::array<double, kJoints> lo{-1.57, -0.5, -0.2, -2.0}, hi{1.57, 1.8, 2.6, 2.0};

  Arm() {
    skel = dart::dynamics::Skeleton::create("arm");
    dart::dynamics::WeldJoint::Properties wp;
    wp.mName = "base_joint";
    wp.mT_ParentBodyToJoint = translation(0, 0, 0.002);
    BodyNode* base = skel->createJointAndBodyNodePair<dart::dynamics::WeldJoint>(nullptr, wp,
                                                                                BodyNode::AspectProperties("base"))
                         .second;
    auto base_shape = std::make_shared<CylinderShape>(0.06, 0.098);
    add_shape(base, base_shape, translation(0, 0, 0.049), {0.25, 0.25, 0.3});
    set_mass(base, 5.0, *base_shape, {0, 0, 0.049});

    auto [j0, t] = add_link<dart::dynamics::RevoluteJoint>(skel, base, "turret", translation(0, 0, 0.098),
                                                          Vector3d::UnitZ());
    turret = t;
    auto turret_shape = std::make_shared<CylinderShape>(0.05, 0.08);
    add_shape(turret, turret_shape, translation(0, 0, 0.04), {0.9, 0.45, 0.1});
    set_mass(turret, 1.0, *turret_shape, {0, 0, 0.04});

    auto [j1, upper] = add_link<dart::dynamics::RevoluteJoint>(skel, turret, "upper_arm", translation(0, 0, 0.08),
                                                              Vector3d::UnitY());
    auto upper_shape = std::make_shared<BoxShape>(Vector3d(0.05, 0.05, 0.30));
    add_shape(upper, upper_shape, translation(0, 0, 0.15), {0.9, 0.45, 0.1});
    set_mass(upper, 1.0, *upper_shape, {0, 0, 0.15});

    auto [j2, fore] = add_link<dart::dynamics::RevoluteJoint>(skel, upper, "forearm", translation(0, 0, 0.30),
                                                             Vector3d::UnitY());
    auto fore_shape = std::make_shared<BoxShape>(Vector3d(0.04, 0.04, 0.25));
    add_shape(fore, fore_shape, translation(0, 0, 0.125), {0.2, 0.4, 0.85});
    set_mass(fore, 0.6, *fore_shape, {0, 0, 0.125});

    auto [j3, h] = add_link<dart::dynamics::RevoluteJoint>(skel, fore, "hand", translation(0, 0, 0.25),
                                                          Vector3d::UnitY());
    hand = h;
    auto hand_shape = std::make_shared<BoxShape>(Vector3d(0.03, 0.03, 0.06));
    add_shape(hand, hand_shape, translation(0, 0, 0.03), {0.2, 0.4, 0.85});
    add_shape(hand, std::make_shared<SphereShape>(kTipRadius), translation(0, 0, kTipOffset), {0.95, 0.85, 0.1});
    set_mass(hand, 0.3, *hand_shape, {0, 0, 0.05});

    dart::dynamics::Joint* joints[kJoints] = {j0, j1, j2, j3};
    for (int k = 0; k < kJoints; ++k) {
      auto* j = joints[k];
      // SERVO: the constraint solver tracks the commanded velocity within the torque limits, with contacts and
      // joint limits in force (VELOCITY would be kinematic: it ignores both and drives links through the floor)
      j->setActuatorType(dart::dynamics::Joint::SERVO);
      j->setPositionLowerLimit(0, lo[static_cast<std::size_t>(k)]);
      j->setPositionUpperLimit(0, hi[static_cast<std::size_t>(k)]);
      j->setLimitEnforcement(true);
      j->setForceLowerLimit(0, -60.0);
      j->setForceUpperLimit(0, 60.0);
    }
  }
  Vector3d tip() const { return hand->getWorldTransform() * Vector3d(0, 0, kTipOffset); }
};

// A box with visual and collision aspects welded to the world (floor, cabinet parts).
SkeletonPtr static_box(const std::string& name, const Vector3d& size, const Vector3d& centre, const Vector3d& rgb) {
  auto skel = dart::dynamics::Skeleton::create(name);
  dart::dynamics::WeldJoint::Properties wp;
  wp.mName = name + "_joint";
  wp.mT_ParentBodyToJoint = translation(centre.x(), centre.y(), centre.z());
  BodyNode* body =
      skel->createJointAndBodyNodePair<dart::dynamics::WeldJoint>(nullptr, wp, BodyNode::AspectProperties(name)).second;
  add_shape(body, std::make_shared<BoxShape>(size), Isometry3d::Identity(), rgb);
  return skel;
}

// Evenly spread points: a Fibonacci sphere (radius r about c) or a sunflower disc (radius r at c, in z = c.z).
void sphere_points(std::vector<Vector3d>& out, const Vector3d& c, double r, int n) {
  const double golden = M_PI * (3.0 - std::sqrt(5.0));
  for (int i = 0; i < n; ++i) {
    const double z = 1.0 - 2.0 * (i + 0.5) / n, rho = std::sqrt(std::max(0.0, 1.0 - z * z)), phi = golden * i;
    out.push_back(c + r * Vector3d(rho * std::cos(phi), rho * std::sin(phi), z));
  }
}
void disc_points(std::vector<Vector3d>& out, const Vector3d& c, double r, int n) {
  const double golden = M_PI * (3.0 - std::sqrt(5.0));
  for (int i = 0; i < n; ++i) {
    const double rho = r * std::sqrt((i + 0.5) / n), phi = golden * i;
    out.push_back(c + Vector3d(rho * std::cos(phi), rho * std::sin(phi), 0.0));
  }
}

// The parameters of one procedurally generated object, drawn from its id.
struct PushGeometry {
  Vector3d size;
  double mass;
  Vector3d rgb;
  explicit PushGeometry(std::uint64_t id) {
    Rng g(0x9E3779B97F4A7C15ull ^ (id * 0xD1B54A32D192ED03ull + 1));
    size = {g.uniform(0.04, 0.08), g.uniform(0.04, 0.08), g.uniform(0.04, 0.07)};
    mass = g.uniform(0.2, 1.0);
    rgb = {g.uniform(0.75, 0.95), g.uniform(0.1, 0.25), g.uniform(0.1, 0.25)};
  }
};

struct CabinetGeometry {
  double front_x, centre_y, width, drawer_height, drawer_z, travel, handle_length, handle_gap, handle_thickness,
      handle_dz;
  bool round_handle;
  Vector3d wood, front, metal;
  explicit CabinetGeometry(std::uint64_t id) {
    Rng g(0xC2B2AE3D27D4EB4Full ^ (id * 0x9E3779B97F4A7C15ull + 7));
    front_x = g.uniform(0.42, 0.52);
    centre_y = g.uniform(-0.1, 0.1);
    width = g.uniform(0.30, 0.45);
    drawer_height = g.uniform(0.10, 0.16);
    drawer_z = g.uniform(0.14, 0.30);
    travel = g.uniform(0.18, 0.24);
    handle_length = g.uniform(0.08, 0.16);
    handle_gap = g.uniform(0.045, 0.06);
    handle_thickness = g.uniform(0.012, 0.02);
    handle_dz = g.uniform(-0.25, 0.25) * drawer_height;
    round_handle = g.uniform() < 0.5;
    const double w = g.uniform(-0.08, 0.08);
    wood = {0.55 + w, 0.35 + w, 0.2 + w};
    front = {0.8 + w, 0.6 + w, 0.4 + w};
    metal = {0.15, 0.15, 0.2};
  }
};

}  // namespace

std::array<int, 3> reach_target_cell(const std::array<double, 3>& p) {
  std::array<int, 3> c{};
  for (int a = 0; a < 3; ++a) {
    if (!(p[a] >= kReachLo[a] && p[a] <= kReachHi[a])) return {-1, -1, -1};
    c[a] = std::min(kReachCells[a] - 1,
                    static_cast<int>((p[a] - kReachLo[a]) / (kReachHi[a] - kReachLo[a]) * kReachCells[a]));
  }
  return c;
}

struct DartEnv::Impl {
  EnvOptions opt;
  TaskSpec spec;
  int time_limit = 0;
  dart::simulation::WorldPtr world;
  Arm arm;
  SensingScene scene;
  std::vector<RayCastCamera> cameras;
  Rng rng{0};
  int steps = 0;
  // task state
  Vector3d target = Vector3d::Zero();  // reach: the target; push: the goal
  BodyNode* box = nullptr;
  dart::dynamics::PrismaticJoint* drawer = nullptr;
  BodyNode* drawer_body = nullptr;
  Vector3d grip_local = Vector3d::Zero();  // open_drawer: the point behind the handle bar, drawer frame
  double travel = 1.0;
  std::vector<float> raw;
  std::vector<Vector3d> target_pts;

  explicit Impl(EnvOptions o) : opt(o), spec(task_spec(o.task)) {
    opt.validate();
    time_limit = opt.time_limit > 0 ? opt.time_limit : spec.time_limit;
  }

  void build(std::uint64_t geometry_id) {
    scene.clear();  // before the shapes it refers to go away with the old world
    cameras.clear();
    world = dart::simulation::World::create("pprl");
    world->setGravity(Vector3d(0, 0, -9.81));
    world->setTimeStep(opt.physics_dt);
    world->getConstraintSolver()->setCollisionDetector(dart::collision::BulletCollisionDetector::create());
    arm = Arm();
    world->addSkeleton(arm.skel);
    world->addSkeleton(static_box("floor", {2.0, 2.0, 0.02}, {0.3, 0.0, -0.01}, {0.6, 0.6, 0.6}));
    box = nullptr;
    drawer = nullptr;
    if (opt.task == Task::push) {
      const PushGeometry g(geometry_id);
      auto skel = dart::dynamics::Skeleton::create("box");
      BodyNode* b = skel->createJointAndBodyNodePair<dart::dynamics::FreeJoint>(nullptr).second;
      auto shape = std::make_shared<BoxShape>(g.size);
      add_shape(b, shape, Isometry3d::Identity(), g.rgb);
      set_mass(b, g.mass, *shape, Vector3d::Zero());
      box = b;
      world->addSkeleton(skel);
    } else if (opt.task == Task::open_drawer) {
      const CabinetGeometry g(geometry_id);
      travel = g.travel;
      const double depth = 0.32, top = g.drawer_z + 0.5 * g.drawer_height + 0.05;
      auto skel = dart::dynamics::Skeleton::create("cabinet");
      dart::dynamics::WeldJoint::Properties wp;
      wp.mName = "cabinet_joint";
      wp.mT_ParentBodyToJoint = translation(g.front_x + 0.5 * depth, g.centre_y, 0.002 + 0.5 * top);
      BodyNode* carcass = skel->createJointAndBodyNodePair<dart::dynamics::WeldJoint>(
                                   nullptr, wp, BodyNode::AspectProperties("carcass")).second;
      add_shape(carcass, std::make_shared<BoxShape>(Vector3d(depth, g.width, top)), Isometry3d::Identity(), g.wood);
      // the drawer slides out along -x; its frame sits at the middle of its front panel when closed
      dart::dynamics::PrismaticJoint::Properties pp;
      pp.mName = "drawer_joint";
      pp.mAxis = -Vector3d::UnitX();
      pp.mT_ParentBodyToJoint = translation(-0.5 * depth - 0.01, 0.0, g.drawer_z + 0.002 - (0.002 + 0.5 * top));
      auto [pj, body] = skel->createJointAndBodyNodePair<dart::dynamics::PrismaticJoint>(
          carcass, pp, BodyNode::AspectProperties("drawer"));
      drawer = pj;
      drawer_body = body;
      const double dd = depth - 0.04;
      auto drawer_shape = std::make_shared<BoxShape>(Vector3d(dd, g.width - 0.04, g.drawer_height));
      add_shape(body, drawer_shape, translation(0.5 * dd, 0, 0), g.front);
      set_mass(body, 1.5, *drawer_shape, Vector3d(0.5 * dd, 0, 0));
      // the handle: a bar (box or cylinder along y) held off the front by two posts
      const double bar_x = -(g.handle_gap + 0.5 * g.handle_thickness);
      if (g.round_handle) {
        Isometry3d along_y = translation(bar_x, 0, g.handle_dz);
        along_y.linear() = Eigen::AngleAxisd(M_PI / 2, Vector3d::UnitX()).toRotationMatrix();
        add_shape(body, std::make_shared<CylinderShape>(0.5 * g.handle_thickness, g.handle_length), along_y, g.metal);
      } else {
        add_shape(body, std::make_shared<BoxShape>(Vector3d(g.handle_thickness, g.handle_length, g.handle_thickness)),
                  translation(bar_x, 0, g.handle_dz), g.metal);
      }
      for (double side : {-1.0, 1.0})
        add_shape(body, std::make_shared<BoxShape>(Vector3d(g.handle_gap, 0.012, 0.012)),
                  translation(-0.5 * g.handle_gap, side * (0.5 * g.handle_length - 0.006), g.handle_dz), g.metal);
      grip_local = Vector3d(-0.5 * g.handle_gap, 0, g.handle_dz);
      pj->setPositionLowerLimit(0, 0.0);
      pj->setPositionUpperLimit(0, g.travel);
      pj->setLimitEnforcement(true);
      pj->setDampingCoefficient(0, 2.0);
      world->addSkeleton(skel);
    }
    for (std::size_t i = 0; i < world->getNumSkeletons(); ++i) scene.add(world->getSkeleton(i));
    // cameras: one fixed in the world in front of the arm, and for open_drawer one on the turret
    Intrinsics k;
    k.width = opt.camera_width;
    k.height = opt.camera_height;
    k.fov_y = 55.0 * M_PI / 180.0;
    k.max_depth = 2.5;
    if (opt.task == Task::open_drawer)  // from the side, so that the drawer's front and handle are in view
      cameras.emplace_back(k, look_at({0.15, 0.95, 0.8}, {0.4, 0.0, 0.15}));
    else
      cameras.emplace_back(k, look_at({1.15, 0.45, 0.85}, {0.3, 0.0, 0.15}));
    if (opt.task == Task::open_drawer) {
      Intrinsics km = k;
      km.fov_y = 70.0 * M_PI / 180.0;
      cameras.emplace_back(km, look_at({-0.12, 0.0, 0.62}, {0.5, 0.0, 0.1}), arm.turret);
    }
  }

  void jitter_cameras() {
    for (auto& c : cameras) {
      double u[6];
      for (auto& x : u) x = rng.uniform();
      c.set_jitter(jitter_pose(u, opt.camera_jitter, opt.camera_jitter_angle));
    }
  }

  Vector3d grip_point() const { return drawer_body->getWorldTransform() * grip_local; }
  double opening() const { return drawer->getPosition(0) / travel; }

  double progress() const {
    switch (opt.task) {
      case Task::reach: return (arm.tip() - target).norm();
      case Task::push: {
        const Vector3d b = box->getWorldTransform().translation();
        return std::hypot(b.x() - target.x(), b.y() - target.y());
      }
      case Task::open_drawer: return opening();
    }
    return 0.0;
  }
  bool success() const {
    return opt.task == Task::open_drawer ? progress() >= spec.success_threshold : progress() <= spec.success_threshold;
  }
  double reward() const {
    const Vector3d tip = arm.tip();
    switch (opt.task) {
      case Task::reach: return -(tip - target).norm() / 0.1;
      case Task::push: {
        const Vector3d b = box->getWorldTransform().translation();
        return -0.5 * (tip - b).norm() / 0.1 - progress() / 0.1;
      }
      case Task::open_drawer: return -0.5 * (tip - grip_point()).norm() / 0.1 - 5.0 * (1.0 - std::min(1.0, opening()));
    }
    return 0.0;
  }

  Obs observe() {
    scene.sync();
    raw.clear();
    for (const auto& c : cameras) c.capture(scene, raw, opt.ray_threads);
    PointCloud<6> cloud{std::vector<float>(raw)};
    cloud = crop_box(cloud, Vec3d{-0.2, -0.65, 0.008}, Vec3d{0.95, 0.65, 1.0});
    if (opt.voxel > 0 && cloud.size() > 0) cloud = voxel_downsample(cloud, opt.voxel);
    if (cloud.size() > opt.max_points) cloud = random_subsample(cloud, opt.max_points, rng);
    target_pts.clear();
    if (opt.target_points > 0) {
      if (opt.task == Task::reach) sphere_points(target_pts, target, 0.015, opt.target_points);
      if (opt.task == Task::push) disc_points(target_pts, {target.x(), target.y(), 0.005}, 0.05, opt.target_points);
    }
    for (const auto& p : target_pts) {
      const float q[6] = {static_cast<float>(p.x()), static_cast<float>(p.y()), static_cast<float>(p.z()), 0.1f, 1.0f,
                          0.1f};
      cloud.push_back(q);
    }
    // into the chosen frame, then the static normalisation (the workspace centre mapped into that frame)
    Isometry3d to_frame = Isometry3d::Identity();
    if (opt.frame == Frame::base) to_frame = arm.skel->getRootBodyNode()->getWorldTransform().inverse();
    if (opt.frame == Frame::camera) to_frame = cameras.front().world_pose().inverse();
    const Vector3d centre = to_frame * kNormCentre;
    Obs o;
    o.cloud.reserve(cloud.size());
    for (Index i = 0; i < cloud.size(); ++i) {
      const float* p = cloud.point(i);
      const Vector3d x = (to_frame * Vector3d(p[0], p[1], p[2]) - centre) / kNormScale;
      const float q[6] = {static_cast<float>(x.x()), static_cast<float>(x.y()), static_cast<float>(x.z()), p[3], p[4],
                          p[5]};
      o.cloud.push_back(q);
    }
    const Eigen::VectorXd q = arm.skel->getPositions(), dq = arm.skel->getVelocities();
    const Vector3d tip = arm.skel->getRootBodyNode()->getWorldTransform().inverse() * arm.tip();
    for (int k = 0; k < kJoints; ++k) {
      require<SimulationError>(std::isfinite(q[k]) && std::isfinite(dq[k]), "DartEnv: joint ", k,
                              " of the arm is not finite (the simulation diverged)");
      o.state[static_cast<std::size_t>(k)] = static_cast<float>(q[k] / M_PI);
      o.state[static_cast<std::size_t>(kJoints + k)] = static_cast<float>(dq[k] / kMaxSpeed);
    }
    for (int c = 0; c < 3; ++c) o.state[static_cast<std::size_t>(2 * kJoints + c)] = static_cast<float>(tip[c]);
    return o;
  }

  Obs reset(std::uint64_t seed) {
    rng.reseed(seed);
    const std::uint64_t pick = rng.below(static_cast<std::uint64_t>(opt.geometries));
    const std::uint64_t id = opt.geometry == Geometry::train ? pick : 1000003 + pick;
    build(id);
    steps = 0;
    Eigen::VectorXd q(kJoints);
    q << rng.uniform(-0.3, 0.3), rng.uniform(0.1, 0.5), rng.uniform(1.0, 1.5), rng.uniform(0.4, 0.9);
    arm.skel->setPositions(q);
    arm.skel->setVelocities(Eigen::VectorXd::Zero(kJoints));
    if (opt.task == Task::reach) {
      // one of the 24 cells of this geometry set's colour, then a point uniformly in it
      const auto pick_cell = static_cast<int>(rng.below(24));
      const int want = opt.geometry == Geometry::train ? 0 : 1;
      int n = 0, ci = 0, cj = 0, ck = 0;
      for (int i = 0; i < kReachCells[0]; ++i)
        for (int j = 0; j < kReachCells[1]; ++j)
          for (int k = 0; k < kReachCells[2]; ++k)
            if ((i + j + k) % 2 == want && n++ == pick_cell) ci = i, cj = j, ck = k;
      const int cell[3] = {ci, cj, ck};
      for (int a = 0; a < 3; ++a)
        target[a] = kReachLo[a] + (cell[a] + rng.uniform()) * (kReachHi[a] - kReachLo[a]) / kReachCells[a];
    } else if (opt.task == Task::push) {
      const PushGeometry g(id);
      const Vector3d start(rng.uniform(0.3, 0.42), rng.uniform(-0.12, 0.12), 0.5 * g.size.z() + 0.001);
      auto* joint = static_cast<dart::dynamics::FreeJoint*>(box->getParentJoint());
      Isometry3d pose = Isometry3d::Identity();
      pose.linear() = Eigen::AngleAxisd(rng.uniform(-0.5, 0.5), Vector3d::UnitZ()).toRotationMatrix();
      pose.translation() = start;
      joint->setTransform(pose);
      const double angle = rng.uniform(-M_PI, M_PI), dist = rng.uniform(0.1, 0.18);
      target = {std::clamp(start.x() + dist * std::cos(angle), 0.25, 0.55),
                std::clamp(start.y() + dist * std::sin(angle), -0.25, 0.25), 0.0};
    }
    jitter_cameras();
    return observe();
  }

  rl::StepResult<Obs> step(std::span<const float> action) {
    require<ShapeError>(action.size() == static_cast<std::size_t>(kJoints), "DartEnv::step: expected ", kJoints,
                        " action values, got ", action.size());
    Eigen::VectorXd cmd(kJoints);
    for (int k = 0; k < kJoints; ++k) {
      require(std::isfinite(action[static_cast<std::size_t>(k)]), "DartEnv::step: action ", k, " is not finite");
      cmd[k] = std::clamp(static_cast<double>(action[static_cast<std::size_t>(k)]), -1.0, 1.0) * kMaxSpeed;
    }
    const int n = std::max(1, static_cast<int>(std::lround(opt.control_dt / opt.physics_dt)));
    for (int i = 0; i < n; ++i) {
      const Eigen::VectorXd q = arm.skel->getPositions();
      Eigen::VectorXd c = cmd;
      for (int k = 0; k < kJoints; ++k)  // stop at the joint limits instead of pushing into them
        if ((q[k] <= arm.lo[static_cast<std::size_t>(k)] && c[k] < 0) ||
            (q[k] >= arm.hi[static_cast<std::size_t>(k)] && c[k] > 0))
          c[k] = 0;
      arm.skel->setCommands(c);
      world->step(false);
    }
    ++steps;
    rl::StepResult<Obs> r;
    r.observation = observe();
    r.reward = reward();
    r.success = success();
    r.terminated = r.success;
    r.truncated = !r.terminated && steps >= time_limit;
    return r;
  }
};

DartEnv::DartEnv(EnvOptions options) : impl_(std::make_unique<Impl>(options)) {}
DartEnv::DartEnv(DartEnv&&) noexcept = default;
DartEnv& DartEnv::operator=(DartEnv&&) noexcept = default;
DartEnv::~DartEnv() = default;
DartEnv::Obs DartEnv::reset(std::uint64_t seed) { return impl_->reset(seed); }
rl::StepResult<DartEnv::Obs> DartEnv::step(std::span<const float> action) { return impl_->step(action); }
const EnvOptions& DartEnv::options() const { return impl_->opt; }
const std::vector<float>& DartEnv::raw_points() const { return impl_->raw; }
double DartEnv::progress() const { return impl_->progress(); }
bool DartEnv::success() const { return impl_->success(); }
double DartEnv::reward() const { return impl_->reward(); }

namespace {
DartEnv::Vec3 to_array(const Vector3d& v) { return {v.x(), v.y(), v.z()}; }
Vector3d to_vector(const DartEnv::Vec3& v) {
  require(std::isfinite(v[0]) && std::isfinite(v[1]) && std::isfinite(v[2]), "DartEnv: a position is not finite");
  return {v[0], v[1], v[2]};
}
}  // namespace

DartEnv::Vec3 DartEnv::fingertip() const { return to_array(impl_->arm.tip()); }
DartEnv::Vec3 DartEnv::target() const { return to_array(impl_->target); }
void DartEnv::set_target(const Vec3& p) { impl_->target = to_vector(p); }
std::array<double, kJoints> DartEnv::joint_positions() const {
  const Eigen::VectorXd q = impl_->arm.skel->getPositions();
  std::array<double, kJoints> out{};
  for (int k = 0; k < kJoints; ++k) out[static_cast<std::size_t>(k)] = q[k];
  return out;
}
void DartEnv::set_joint_positions(const std::array<double, kJoints>& q) {
  Eigen::VectorXd v(kJoints);
  for (int k = 0; k < kJoints; ++k) {
    require(std::isfinite(q[static_cast<std::size_t>(k)]), "DartEnv::set_joint_positions: joint ", k, " is not finite");
    v[k] = q[static_cast<std::size_t>(k)];
  }
  impl_->arm.skel->setPositions(v);
  impl_->arm.skel->setVelocities(Eigen::VectorXd::Zero(kJoints));
}
DartEnv::Vec3 DartEnv::box_position() const {
  require(impl_->box, "DartEnv::box_position: the task ", task_name(impl_->opt.task), " has no box");
  return to_array(impl_->box->getWorldTransform().translation());
}
void DartEnv::set_box_position(const Vec3& p) {
  require(impl_->box, "DartEnv::set_box_position: the task ", task_name(impl_->opt.task), " has no box");
  auto* joint = static_cast<dart::dynamics::FreeJoint*>(impl_->box->getParentJoint());
  Isometry3d pose = impl_->box->getWorldTransform();
  pose.translation() = to_vector(p);
  joint->setTransform(pose);
  joint->setVelocities(Eigen::Vector6d::Zero());
}
void DartEnv::set_drawer_opening(double fraction) {
  require(impl_->drawer, "DartEnv::set_drawer_opening: the task ", task_name(impl_->opt.task), " has no drawer");
  require(fraction >= 0.0 && fraction <= 1.0, "DartEnv::set_drawer_opening: the fraction must be in [0, 1], got ",
          fraction);
  impl_->drawer->setPosition(0, fraction * impl_->travel);
  impl_->drawer->setVelocity(0, 0.0);
}
double DartEnv::drawer_travel() const {
  require(impl_->drawer, "DartEnv::drawer_travel: the task ", task_name(impl_->opt.task), " has no drawer");
  return impl_->travel;
}
DartEnv::Vec3 DartEnv::handle_point() const {
  require(impl_->drawer, "DartEnv::handle_point: the task ", task_name(impl_->opt.task), " has no drawer");
  return to_array(impl_->grip_point());
}
int DartEnv::steps() const { return impl_->steps; }

}  // namespace pprl::dart_env
