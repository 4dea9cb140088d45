// The adapter: DartEnv over any registered task (task_api.hpp), and what every task shares: the arm, the floor,
// the cameras, the observation pipeline, joint-velocity control, the episode's random stream, time limits, and
// the building blocks of tasks' scenes and solvers. The tasks themselves live in tasks/*.cpp.
#include "tasks.hpp"

#include <algorithm>
#include <cmath>
#include <mutex>

#include <Eigen/Dense>
#include <dart/collision/bullet/BulletCollisionDetector.hpp>
#include <dart/constraint/ConstraintSolver.hpp>
#include <dart/dynamics/BodyNode.hpp>
#include <dart/dynamics/BoxShape.hpp>
#include <dart/dynamics/CylinderShape.hpp>
#include <dart/dynamics/FreeJoint.hpp>
#include <dart/dynamics/RevoluteJoint.hpp>
#include <dart/dynamics/ShapeNode.hpp>
#include <dart/dynamics/Skeleton.hpp>
#include <dart/dynamics/SphereShape.hpp>
#include <dart/dynamics/WeldJoint.hpp>
#include <dart/simulation/World.hpp>

#include "camera.hpp"
#include "pprl/cloud/preprocess.hpp"
#include "pprl/core/random.hpp"
#include "robot.hpp"
#include "task_api.hpp"

namespace pprl::dart_env {

using dart::dynamics::BodyNode;
using dart::dynamics::BoxShape;
using dart::dynamics::CylinderShape;
using dart::dynamics::SkeletonPtr;
using dart::dynamics::SphereShape;
using Eigen::Isometry3d;
using Eigen::Vector3d;

// ---- the registry's queries --------------------------------------------------------------------------------------

const std::vector<TaskInfo>& task_infos() {
  static const std::vector<TaskInfo> infos = [] {
    std::vector<TaskInfo> v;
    for (const auto& e : task_entries()) v.push_back(e.info);
    return v;
  }();
  return infos;
}

namespace {
const TaskEntry* find_entry(Task t) {
  const auto i = static_cast<std::size_t>(static_cast<int>(t));
  const auto& all = task_entries();
  return static_cast<int>(t) >= 0 && i < all.size() ? &all[i] : nullptr;
}
const TaskEntry& entry_of(Task t) {
  const TaskEntry* e = find_entry(t);
  require(e != nullptr, "unknown task id ", static_cast<int>(t), " (", task_entries().size(), " tasks registered)");
  return *e;
}
}  // namespace

const TaskInfo& task_info(Task t) {
  (void)entry_of(t);
  return task_infos()[static_cast<std::size_t>(static_cast<int>(t))];
}

std::vector<std::string> task_names(bool with_aliases) {
  std::vector<std::string> out;
  for (const auto& info : task_infos()) {
    out.push_back(info.name);
    if (with_aliases) out.insert(out.end(), info.aliases.begin(), info.aliases.end());
  }
  return out;
}

Task parse_task(std::string_view name) {
  const auto& all = task_infos();
  for (std::size_t i = 0; i < all.size(); ++i) {
    if (all[i].name == name) return static_cast<Task>(static_cast<int>(i));
    for (const auto& a : all[i].aliases)
      if (a == name) return static_cast<Task>(static_cast<int>(i));
  }
  std::string known;
  for (const auto& info : all) known += (known.empty() ? "" : ", ") + info.name;
  throw InvalidArgument(detail::cat("unknown task '", name, "' (known: ", known, ")"));
}

const char* task_name(Task t) {
  const TaskEntry* e = find_entry(t);
  return e ? task_infos()[static_cast<std::size_t>(static_cast<int>(t))].name.c_str() : "?";
}

TaskSpec task_spec(Task t) { return task_info(t).spec; }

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

Control parse_control(std::string_view name) {
  if (name == "joint_velocity" || name == "joint") return Control::joint_velocity;
  if (name == "tip_velocity" || name == "tip") return Control::tip_velocity;
  if (name == "joint_position" || name == "position") return Control::joint_position;
  throw InvalidArgument(
      detail::cat("unknown control '", name, "' (known: joint_velocity, tip_velocity, joint_position)"));
}

const char* control_name(Control c) {
  switch (c) {
    case Control::joint_velocity: return "joint_velocity";
    case Control::tip_velocity: return "tip_velocity";
    case Control::joint_position: return "joint_position";
  }
  return "?";
}

void EnvOptions::validate() const {
  require(find_entry(task) != nullptr, "EnvOptions: unknown task id ", static_cast<int>(task));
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

// ---- building blocks -------------------------------------------------------------------------------------------

Isometry3d translation(double x, double y, double z) {
  Isometry3d t = Isometry3d::Identity();
  t.translation() = Vector3d(x, y, z);
  return t;
}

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

BodyNode* add_free_box(dart::simulation::World& world, const std::string& name, const Vector3d& size, double mass,
                       const Vector3d& rgb) {
  auto skel = dart::dynamics::Skeleton::create(name);
  BodyNode* b = skel->createJointAndBodyNodePair<dart::dynamics::FreeJoint>(nullptr).second;
  auto shape = std::make_shared<BoxShape>(size);
  add_shape(b, shape, Isometry3d::Identity(), rgb);
  set_mass(b, mass, *shape, Vector3d::Zero());
  world.addSkeleton(skel);
  return b;
}

void place_free_body(BodyNode* body, const Isometry3d& pose) {
  auto* joint = static_cast<dart::dynamics::FreeJoint*>(body->getParentJoint());
  joint->setTransform(pose);
  joint->setVelocities(Eigen::Vector6d::Zero());
}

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

// ---- the arm -----------------------------------------------------------------------------------------------------

namespace {
template <class J>
std::pair<J*, BodyNode*> add_link(const SkeletonPtr& skel, BodyNode* parent, const std::string& name,
                                  const Isometry3d& parent_to_joint, const Vector3d& axis) {
  typename J::Properties p;
  p.mName = name + "_joint";
  p.mT_ParentBodyToJoint = parent_to_joint;
  p.mAxis = axis;
  return skel->createJointAndBodyNodePair<J>(parent, p, BodyNode::AspectProperties(name));
}
}  // namespace

Arm::Arm() {
  home = Eigen::VectorXd::Zero(kJoints);
  skel = dart::dynamics::Skeleton::create("arm");
  dart::dynamics::WeldJoint::Properties wp;
  wp.mName = "base_joint";
  wp.mT_ParentBodyToJoint = translation(0, 0, 0.002);
  BodyNode* base =
      skel->createJointAndBodyNodePair<dart::dynamics::WeldJoint>(nullptr, wp, BodyNode::AspectProperties("base"))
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

Vector3d Arm::tip() const { return hand->getWorldTransform() * tip_offset; }

Eigen::Matrix<double, 3, kJoints> Arm::tip_jacobian() const {
  const dart::math::LinearJacobian full = skel->getLinearJacobian(hand, tip_offset);
  Eigen::Matrix<double, 3, kJoints> j;
  for (int k = 0; k < kJoints; ++k) j.col(k) = full.col(static_cast<Eigen::Index>(dofs[static_cast<std::size_t>(k)]));
  return j;
}

Arm wam_arm() {
  static std::mutex mutex;
  static SkeletonPtr prototype;  // the URDF and its meshes, loaded once
  Arm a{Arm::Empty{}};
  {
    std::lock_guard<std::mutex> lock(mutex);
    if (!prototype) {
      const auto wam = find_wam();
      require<IoError>(wam.has_value(), "wam_arm: the Barrett WAM's URDF is not installed (Debian's dart-doc: "
                                        "/usr/share/doc/dart/data/urdf/wam, or $PPRL_DART_DATA/urdf/wam)");
      prototype = load_urdf(wam->urdf, wam->packages);
      // the clones share the mesh shapes, whose bounding box and volume DART computes lazily (mutable caches):
      // compute them here, once, so that environments on several threads only read them
      for (std::size_t i = 0; i < prototype->getNumBodyNodes(); ++i) {
        BodyNode* body = prototype->getBodyNode(i);
        for (std::size_t j = 0; j < body->getNumShapeNodes(); ++j) {
          (void)body->getShapeNode(j)->getShape()->getBoundingBox();
          (void)body->getShapeNode(j)->getShape()->getVolume();
        }
      }
    }
    a.skel = prototype->cloneSkeleton();  // shares the mesh shapes
  }
  a.skel->getRootJoint()->setTransformFromParentBodyNode(translation(-0.22, -0.14, 0.0));  // joint 1 at x = y = 0
  a.hand = a.skel->getBodyNode("/wam7");
  require<IoError>(a.hand != nullptr && a.skel->getNumDofs() == 7, "wam_arm: the WAM's URDF has no /wam7 or not 7 DoFs");
  a.dofs = {0, 1, 3, 5};  // joints 1, 2, 4, 6
  for (std::size_t i = 0; i < a.skel->getNumJoints(); ++i) {
    auto* j = a.skel->getJoint(i);
    if (j->getNumDofs() != 1) continue;
    j->setActuatorType(dart::dynamics::Joint::SERVO);
    j->setLimitEnforcement(true);
    j->setForceLowerLimit(0, -200.0);
    j->setForceUpperLimit(0, 200.0);
    // an action is a fraction of kMaxSpeed on every robot (the URDF caps joints 1 and 2 at 0.75 rad/s)
    j->setVelocityLowerLimit(0, -kMaxSpeed);
    j->setVelocityUpperLimit(0, kMaxSpeed);
  }
  for (int k = 0; k < kJoints; ++k) {
    const auto* dof = a.skel->getDof(a.dofs[static_cast<std::size_t>(k)]);
    a.lo[static_cast<std::size_t>(k)] = dof->getPositionLowerLimit();
    a.hi[static_cast<std::size_t>(k)] = dof->getPositionUpperLimit();
  }
  a.start_lo = {-0.3, 0.3, 1.2, 0.2};
  a.start_hi = {0.3, 0.7, 1.8, 0.8};
  a.home = Eigen::VectorXd::Zero(7);
  a.tip_offset = Vector3d(0, 0, 0.06);
  a.visual_geometry = true;
  return a;
}

double Arm::hand_pitch() const {
  const Eigen::VectorXd q = skel->getPositions();
  return q[1] + q[2] + q[3];
}

// ---- the solvers' inverse kinematics -----------------------------------------------------------------------------

namespace {
using JointVector = Eigen::Matrix<double, kJoints, 1>;

// Joint velocities dq with A dq = b in the damped least-squares sense: A^T (A A^T + lambda^2 I)^-1 b, lambda 2 cm.
// Both the solvers and the tip_velocity control go through it.
template <int Rows>
JointVector damped_least_squares(const Eigen::Matrix<double, Rows, kJoints>& a, const Eigen::Matrix<double, Rows, 1>& b) {
  constexpr double damping = 0.02;
  const Eigen::Matrix<double, Rows, Rows> aat =
      a * a.transpose() + damping * damping * Eigen::Matrix<double, Rows, Rows>::Identity();
  return a.transpose() * aat.ldlt().solve(b);
}

// dq scaled down as a whole (its direction kept) so that no joint exceeds kMaxSpeed.
JointVector cap_joint_speed(JointVector dq) {
  const double biggest = dq.cwiseAbs().maxCoeff();
  if (biggest > kMaxSpeed) dq *= kMaxSpeed / biggest;
  return dq;
}
}  // namespace

Action tip_action(const Stage& stage, const TipGoal& g) {
  const double dt = stage.options.control_dt;
  Vector3d v = g.gain * (g.goal - stage.arm.tip()) / dt;
  if (v.norm() > g.max_speed) v *= g.max_speed / v.norm();
  const Eigen::Matrix<double, 3, kJoints> jp = stage.arm.tip_jacobian();
  JointVector dq;
  if (g.pitch) {
    Eigen::Matrix<double, 4, kJoints> a;
    a.topRows<3>() = jp;
    a.row(3) << 0, g.pitch_weight, g.pitch_weight, g.pitch_weight;
    Eigen::Vector4d b;
    b.head<3>() = v;
    b[3] = g.pitch_weight * g.gain * (*g.pitch - stage.arm.hand_pitch()) / dt;
    dq = damped_least_squares<4>(a, b);
  } else {
    dq = damped_least_squares<3>(jp, v);
  }
  dq = cap_joint_speed(dq);
  Action out{};
  for (int k = 0; k < kJoints; ++k)
    out[static_cast<std::size_t>(k)] = static_cast<float>(std::clamp(dq[k] / kMaxSpeed, -1.0, 1.0));
  return out;
}

// ---- Control::tip_velocity ---------------------------------------------------------------------------------------

namespace {
using TipJacobian = Eigen::Matrix<double, 3, kJoints>;
static_assert(kJoints == 4, "the tip's null space is one direction for 4 joints and a 3-D fingertip");

// The unit direction of the joint motions that leave the fingertip where it is: the generalised cross product
// of the Jacobian's rows (n_i = (-1)^i det(J without column i)), so that it varies continuously with the pose
// and never flips sign on its own; zero where the Jacobian loses rank.
JointVector tip_null_direction(const TipJacobian& j) {
  JointVector n;
  for (int i = 0; i < kJoints; ++i) {
    Eigen::Matrix3d m;
    for (int c = 0, k = 0; c < kJoints; ++c)
      if (c != i) m.col(k++) = j.col(c);
    n[i] = (i % 2 == 0 ? 1.0 : -1.0) * m.determinant();
  }
  const double norm = n.norm();
  return norm > 1e-9 ? JointVector(n / norm) : JointVector::Zero();
}

// Joint velocities (rad/s) for a tip_velocity action: the fingertip's velocity through the damped
// least-squares inverse, plus the null-space motion, scaled down together so that no joint exceeds kMaxSpeed.
JointVector tip_command(const TipJacobian& j, std::span<const double> action) {
  const Vector3d v = Vector3d(action[0], action[1], action[2]) * kMaxTipSpeed;
  return cap_joint_speed(damped_least_squares<3>(j, v) + tip_null_direction(j) * (action[3] * kMaxSpeed));
}

// The tip_velocity action that asks for joint velocities dq (rad/s): the fingertip's velocity J dq and the
// null-space part of dq, clipped to [-1, 1].
Action tip_action_of(const TipJacobian& j, const JointVector& dq) {
  const Vector3d v = j * dq / kMaxTipSpeed;
  const double null = tip_null_direction(j).dot(dq) / kMaxSpeed;
  Action a{};
  for (int k = 0; k < 3; ++k) a[static_cast<std::size_t>(k)] = static_cast<float>(std::clamp(v[k], -1.0, 1.0));
  a[3] = static_cast<float>(std::clamp(null, -1.0, 1.0));
  return a;
}
}  // namespace

// ---- Control::joint_position -------------------------------------------------------------------------------------

namespace {
// The joint_position action that moves the joints as the joint-velocity action a would over one control step: the
// target is where a would take them, pushed out by the servo's approach (it covers 1 - exp(-gain dt) of the
// error in a step), inside the limits.
Action position_action_of(const Arm& arm, const Action& a, double dt) {
  const Eigen::VectorXd q = arm.skel->getPositions();
  const double covered = 1.0 - std::exp(-kPositionGain * dt);
  Action out{};
  for (std::size_t k = 0; k < static_cast<std::size_t>(kJoints); ++k) {
    const double lo = arm.lo[k], hi = arm.hi[k];
    const double here = q[static_cast<Eigen::Index>(arm.dofs[k])];
    const double target = std::clamp(here + static_cast<double>(a[k]) * kMaxSpeed * dt / covered, lo, hi);
    out[k] = static_cast<float>(std::clamp(2.0 * (target - lo) / (hi - lo) - 1.0, -1.0, 1.0));
  }
  return out;
}
}  // namespace

// ---- the environment ---------------------------------------------------------------------------------------------

namespace {
const Vector3d kNormCentre(0.35, 0.0, 0.25);
constexpr double kNormScale = 0.5;
}  // namespace

struct DartEnv::Impl {
  EnvOptions opt;
  std::unique_ptr<AnyTask> task;
  TaskSpec spec;
  int time_limit = 0;
  dart::simulation::WorldPtr world;
  Arm arm;
  SensingScene scene;
  std::vector<RayCastCamera> cameras;
  Rng rng{0};
  int steps = 0;
  Variation variation{Geometry::train, 0, 0};
  Vector3d stray_target = Vector3d::Zero();  // target()/set_target() of a task without a target
  std::vector<float> raw;
  std::vector<Vector3d> target_pts;

  std::string task_label;

  explicit Impl(EnvOptions o) : opt(o) {
    opt.validate();
    init(entry_of(opt.task).make());
  }
  Impl(EnvOptions o, std::unique_ptr<AnyTask> t) : opt(o) {
    require(t != nullptr, "DartEnv: no task");
    opt.task = Task::reach;  // not used: validate() checks the rest
    opt.validate();
    init(std::move(t));
  }
  void init(std::unique_ptr<AnyTask> t) {
    task = std::move(t);
    const TaskInfo info = task->info();
    task_label = info.name;
    spec = info.spec;
    require(spec.time_limit > 0, "DartEnv: the task ", task_label, " has no time limit");
    time_limit = opt.time_limit > 0 ? opt.time_limit : spec.time_limit;
  }

  Stage stage() { return Stage{opt, *world, arm}; }
  Stage stage() const { return Stage{opt, *world, const_cast<Arm&>(arm)}; }

  void build() {
    scene.clear();  // before the shapes it refers to go away with the old world
    cameras.clear();
    world = dart::simulation::World::create("pprl");
    world->setGravity(Vector3d(0, 0, -9.81));
    world->setTimeStep(opt.physics_dt);
    world->getConstraintSolver()->setCollisionDetector(dart::collision::BulletCollisionDetector::create());
    arm = task->make_arm();
    world->addSkeleton(arm.skel);
    world->addSkeleton(static_box("floor", {2.0, 2.0, 0.02}, {0.3, 0.0, -0.01}, {0.6, 0.6, 0.6}));
    Stage s = stage();
    task->build(s, variation);
    for (std::size_t i = 0; i < world->getNumSkeletons(); ++i) {
      const auto& skel = world->getSkeleton(i);
      scene.add(skel, skel == arm.skel && arm.visual_geometry ? SensingScene::Geometry::visual
                                                              : SensingScene::Geometry::collision);
    }
    Intrinsics k;
    k.width = opt.camera_width;
    k.height = opt.camera_height;
    k.max_depth = 2.5;
    for (const auto& c : task->cameras()) {
      k.fov_y = c.fov_y_deg * M_PI / 180.0;
      const BodyNode* mount = nullptr;
      if (!c.mount.empty()) {
        mount = arm.skel->getBodyNode(c.mount);
        require(mount != nullptr, "DartEnv: the task ", task_label, " mounts a camera on '", c.mount,
                "', which is not a body of the arm");
      }
      cameras.emplace_back(k, look_at(c.eye, c.at), mount);
    }
    require(!cameras.empty(), "DartEnv: the task ", task_label, " places no camera");
  }

  void jitter_cameras() {
    for (auto& c : cameras) {
      double u[6];
      for (auto& x : u) x = rng.uniform();
      c.set_jitter(jitter_pose(u, opt.camera_jitter, opt.camera_jitter_angle));
    }
  }

  double progress() const { return task->progress(stage()); }
  bool success() const { return task->success(stage()); }
  double reward() const { return task->reward(stage()); }

  Obs observe() {
    scene.sync();
    raw.clear();
    for (const auto& c : cameras) c.capture(scene, raw, opt.ray_threads);
    PointCloud<6> cloud{std::vector<float>(raw)};
    cloud = crop_box(cloud, Vec3d{-0.2, -0.65, 0.008}, Vec3d{0.95, 0.65, 1.0});
    if (opt.voxel > 0 && cloud.size() > 0) cloud = voxel_downsample(cloud, opt.voxel);
    if (cloud.size() > opt.max_points) cloud = random_subsample(cloud, opt.max_points, rng);
    target_pts.clear();
    if (opt.target_points > 0) task->target_points(stage(), target_pts, opt.target_points);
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
      const auto d = static_cast<Eigen::Index>(arm.dofs[static_cast<std::size_t>(k)]);
      require<SimulationError>(std::isfinite(q[d]) && std::isfinite(dq[d]), "DartEnv: joint ", k,
                              " of the arm is not finite (the simulation diverged)");
      o.state[static_cast<std::size_t>(k)] = static_cast<float>(q[d] / M_PI);
      o.state[static_cast<std::size_t>(kJoints + k)] = static_cast<float>(dq[d] / kMaxSpeed);
    }
    for (int c = 0; c < 3; ++c) o.state[static_cast<std::size_t>(2 * kJoints + c)] = static_cast<float>(tip[c]);
    return o;
  }

  Obs reset(std::uint64_t seed) {
    // the episode's draws, in this order: the variation, the arm's start, the task's own, the cameras' jitter,
    // then the observations' subsampling
    rng.reseed(seed);
    const std::uint64_t pick = rng.below(static_cast<std::uint64_t>(opt.geometries));
    variation = Variation{opt.geometry, pick, task->variation(opt.geometry, pick)};
    build();
    steps = 0;
    Eigen::VectorXd q = arm.home;  // the driven joints drawn in order, the others at home
    for (std::size_t k = 0; k < kJoints; ++k)
      q[static_cast<Eigen::Index>(arm.dofs[k])] = rng.uniform(arm.start_lo[k], arm.start_hi[k]);
    arm.skel->setPositions(q);
    arm.skel->setVelocities(Eigen::VectorXd::Zero(q.size()));
    Stage s = stage();
    task->reset(s, variation, rng);
    jitter_cameras();
    return observe();
  }

  rl::StepResult<Obs> step(std::span<const float> action) {
    require<ShapeError>(action.size() == static_cast<std::size_t>(kJoints), "DartEnv::step: expected ", kJoints,
                        " action values, got ", action.size());
    std::array<double, kJoints> act{};
    Eigen::VectorXd cmd(kJoints);
    for (int k = 0; k < kJoints; ++k) {
      require(std::isfinite(action[static_cast<std::size_t>(k)]), "DartEnv::step: action ", k, " is not finite");
      act[static_cast<std::size_t>(k)] = std::clamp(static_cast<double>(action[static_cast<std::size_t>(k)]), -1.0, 1.0);
      cmd[k] = act[static_cast<std::size_t>(k)] * kMaxSpeed;
    }
    const int n = std::max(1, static_cast<int>(std::lround(opt.control_dt / opt.physics_dt)));
    const auto dofs = static_cast<Eigen::Index>(arm.skel->getNumDofs());
    for (int i = 0; i < n; ++i) {
      if (opt.control == Control::tip_velocity) cmd = tip_command(arm.tip_jacobian(), act);  // at this step's pose
      const Eigen::VectorXd q = arm.skel->getPositions();
      Eigen::VectorXd c = Eigen::VectorXd::Zero(dofs);  // the joints not driven: held still
      for (int k = 0; k < kJoints; ++k) {  // stop at the joint limits instead of pushing into them
        const auto kk = static_cast<std::size_t>(k);
        const auto d = static_cast<Eigen::Index>(arm.dofs[kk]);
        if (opt.control == Control::joint_position)  // a servo toward the target, at this step's position
          cmd[k] = std::clamp(kPositionGain * (position_target(act[kk], arm.lo[kk], arm.hi[kk]) - q[d]), -kMaxSpeed,
                              kMaxSpeed);
        c[d] = cmd[k];
        if ((q[d] <= arm.lo[kk] && c[d] < 0) || (q[d] >= arm.hi[kk] && c[d] > 0))
          c[d] = 0;
      }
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

  const char* name() const { return task_label.c_str(); }
};

DartEnv::DartEnv(EnvOptions options) : impl_(std::make_unique<Impl>(options)) {}
DartEnv::DartEnv(EnvOptions options, std::unique_ptr<AnyTask> task)
    : impl_(std::make_unique<Impl>(options, std::move(task))) {}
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
std::array<float, kJoints> DartEnv::scripted_action() {
  require(impl_->world != nullptr, "DartEnv::scripted_action: reset the environment first");
  const Action a = impl_->task->solve(impl_->stage());
  if (impl_->opt.control == Control::joint_velocity) return a;
  if (impl_->opt.control == Control::joint_position) return position_action_of(impl_->arm, a, impl_->opt.control_dt);
  JointVector dq;
  for (int k = 0; k < kJoints; ++k) dq[k] = static_cast<double>(a[static_cast<std::size_t>(k)]) * kMaxSpeed;
  return tip_action_of(impl_->arm.tip_jacobian(), dq);
}

namespace {
DartEnv::Vec3 to_array(const Vector3d& v) { return {v.x(), v.y(), v.z()}; }
Vector3d to_vector(const DartEnv::Vec3& v) {
  require(std::isfinite(v[0]) && std::isfinite(v[1]) && std::isfinite(v[2]), "DartEnv: a position is not finite");
  return {v[0], v[1], v[2]};
}
}  // namespace

DartEnv::Vec3 DartEnv::fingertip() const { return to_array(impl_->arm.tip()); }
DartEnv::Vec3 DartEnv::target() const { return to_array(impl_->task->target().value_or(impl_->stray_target)); }
void DartEnv::set_target(const Vec3& p) {
  const Vector3d v = to_vector(p);
  if (!impl_->task->set_target(v)) impl_->stray_target = v;
}
std::array<double, kJoints> DartEnv::joint_positions() const {
  const Eigen::VectorXd q = impl_->arm.skel->getPositions();
  std::array<double, kJoints> out{};
  for (std::size_t k = 0; k < kJoints; ++k) out[k] = q[static_cast<Eigen::Index>(impl_->arm.dofs[k])];
  return out;
}
void DartEnv::set_joint_positions(const std::array<double, kJoints>& q) {
  Eigen::VectorXd v = impl_->arm.skel->getPositions();
  for (std::size_t k = 0; k < kJoints; ++k) {
    require(std::isfinite(q[k]), "DartEnv::set_joint_positions: joint ", k, " is not finite");
    v[static_cast<Eigen::Index>(impl_->arm.dofs[k])] = q[k];
  }
  impl_->arm.skel->setPositions(v);
  impl_->arm.skel->setVelocities(Eigen::VectorXd::Zero(v.size()));
}
DartEnv::Vec3 DartEnv::box_position() const {
  BodyNode* box = impl_->world ? impl_->task->box() : nullptr;
  require(box, "DartEnv::box_position: the task ", impl_->name(), " has no box");
  return to_array(box->getWorldTransform().translation());
}
void DartEnv::set_box_position(const Vec3& p) {
  BodyNode* box = impl_->world ? impl_->task->box() : nullptr;
  require(box, "DartEnv::set_box_position: the task ", impl_->name(), " has no box");
  Isometry3d pose = box->getWorldTransform();
  pose.translation() = to_vector(p);
  place_free_body(box, pose);
}
void DartEnv::set_drawer_opening(double fraction) {
  auto* drawer = impl_->world ? impl_->task->drawer() : nullptr;
  require(drawer, "DartEnv::set_drawer_opening: the task ", impl_->name(), " has no drawer");
  require(fraction >= 0.0 && fraction <= 1.0, "DartEnv::set_drawer_opening: the fraction must be in [0, 1], got ",
          fraction);
  drawer->setPosition(0, fraction * impl_->task->drawer_travel());
  drawer->setVelocity(0, 0.0);
}
double DartEnv::drawer_travel() const {
  require(impl_->world && impl_->task->drawer(), "DartEnv::drawer_travel: the task ", impl_->name(), " has no drawer");
  return impl_->task->drawer_travel();
}
DartEnv::Vec3 DartEnv::handle_point() const {
  const auto h = impl_->world ? impl_->task->handle_point() : std::nullopt;
  require(h.has_value(), "DartEnv::handle_point: the task ", impl_->name(), " has no drawer");
  return to_array(*h);
}
int DartEnv::steps() const { return impl_->steps; }

}  // namespace pprl::dart_env
