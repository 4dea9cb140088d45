#pragma once
// The plug-in interface of the DART tasks (this header includes DART; tasks.hpp, which programs that only train
// include, does not). A task is a type that satisfies the DartTask concept, in a file of its own under tasks/,
// registered by name in task_registry.cpp (one line). The adapter (tasks.cpp: DartEnv) owns what every task
// shares: the world, the floor, the 4-joint arm and its joint-velocity control, the cameras' set-up from the
// task's placements, the observation pipeline (crop, voxel grid, subsampling, target points, frame,
// normalisation), the episode's random stream and its order of draws, time limits and termination. A task builds
// its objects into the world, places its objects and goal at reset, defines progress, success, reward and its
// target points, names its cameras, and brings a scripted solver that reads the true state. docs/dart-tasks.md
// shows a complete task to copy.
#include <Eigen/Geometry>
#include <array>
#include <concepts>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <dart/dynamics/BodyNode.hpp>
#include <dart/dynamics/PrismaticJoint.hpp>
#include <dart/dynamics/Shape.hpp>
#include <dart/dynamics/Skeleton.hpp>
#include <dart/simulation/World.hpp>

#include "pprl/core/random.hpp"
#include "tasks.hpp"

namespace pprl::dart_env {

/// Joint speed at |action| = 1 (rad/s).
inline constexpr double kMaxSpeed = 1.5;
/// The fingertip sphere: its centre in the hand's frame (z) and its radius (m).
inline constexpr double kTipOffset = 0.08;
inline constexpr double kTipRadius = 0.02;

/// One action: a joint velocity per joint as a fraction of kMaxSpeed, in [-1, 1].
using Action = std::array<float, kJoints>;

/// The arm a task's episodes use: by default the 4-joint arm every task shares (Arm()): a fixed base, a turret
/// about z, then shoulder, elbow and wrist pitch joints (about y; all zero points the arm straight up, positive
/// pitch leans it towards +x), links of boxes and cylinders, a spherical fingertip, joint-velocity servos with
/// torque limits of 60 N m. A task may bring another robot (T::make_arm(), e.g. wam_arm()): a skeleton of which
/// kJoints degrees of freedom are driven by the actions (`dofs`; the others are held where `home` puts them), a
/// fingertip on a body.
struct Arm {
  dart::dynamics::SkeletonPtr skel;
  dart::dynamics::BodyNode* turret = nullptr;  ///< the 4-joint arm's turret (nullptr on other robots)
  dart::dynamics::BodyNode* hand = nullptr;    ///< the body carrying the fingertip
  std::array<double, kJoints> lo{-1.57, -0.5, -0.2, -2.0}, hi{1.57, 1.8, 2.6, 2.0};  ///< the driven joints' limits
  std::array<std::size_t, kJoints> dofs{0, 1, 2, 3};  ///< the driven degrees of freedom (skeleton indices)
  /// The start pose: each driven joint uniform in [start_lo, start_hi] (drawn in order), the others at home.
  std::array<double, kJoints> start_lo{-0.3, 0.1, 1.0, 0.4}, start_hi{0.3, 0.5, 1.5, 0.9};
  Eigen::VectorXd home;                         ///< every degree of freedom's start (size: skel's DoFs)
  Eigen::Vector3d tip_offset{0, 0, kTipOffset};  ///< the fingertip's centre in the hand's frame
  bool visual_geometry = false;  ///< the cameras see the robot's visual shapes (a URDF's meshes), not its collision ones

  Arm();  ///< builds the 4-joint arm
  struct Empty {};
  explicit Arm(Empty) {}  ///< nothing built (for other robots' builders)
  /// The fingertip's centre in the world frame.
  Eigen::Vector3d tip() const;
  /// d tip / d q of the driven joints, in the world frame (3 x kJoints).
  Eigen::Matrix<double, 3, kJoints> tip_jacobian() const;
  /// The 4-joint arm's hand pitch in its vertical plane, q1 + q2 + q3 (0: pointing up, pi: pointing down).
  double hand_pitch() const;
};

/// The 7-DoF Barrett WAM of DART's data (robot.hpp, find_wam; its URDF loaded once per process, then cloned), its
/// base on the floor with the first joint's axis at x = y = 0 (the shoulder 0.346 m up). Driven: joints 1 (base
/// yaw), 2 (shoulder), 4 (elbow) and 6 (wrist); 3, 5 and 7 held at 0. The fingertip is a point 0.06 m beyond the
/// last link's frame. Velocity servos of 200 N m (the URDF's efforts, 0.17-1.8 N m, cannot hold the arm up), every
/// joint's speed limit kMaxSpeed (the URDF's are 0.75-2.5 rad/s), so that an action means what it means on the
/// 4-joint arm. The cameras see its visual meshes. Throws IoError when the WAM's files are not installed (Debian's dart-doc).
Arm wam_arm();

/// What a task builds into and reads from: the episode's options, its world and the arm (already in the world,
/// with the floor: a 2 x 2 m slab whose top is z = 0).
struct Stage {
  const EnvOptions& options;
  dart::simulation::World& world;
  Arm& arm;
};

/// The variation an episode draws: the set (training or held-out), the index drawn in [0, options.geometries),
/// and the task's id for it (T::variation), from which the task derives its object's parameters.
struct Variation {
  Geometry set;
  std::uint64_t pick;
  std::uint64_t id;
};
/// The usual split: training variations are ids 0 .. geometries - 1, held-out ones 1000003 + the same indices
/// (disjoint for any geometries up to a million).
inline std::uint64_t disjoint_variation(Geometry set, std::uint64_t pick) {
  return set == Geometry::train ? pick : 1000003 + pick;
}

/// A camera's placement: a pinhole at `eye` looking at `at` (up: +z) with a vertical field of view, fixed in the
/// world, or, when `mount` names a body of the arm ("turret", "hand", ...), given in that body's frame and moving
/// with it. The resolution comes from the options, the range is 2.5 m.
struct CameraSpec {
  Eigen::Vector3d eye, at;
  double fov_y_deg = 55.0;
  std::string mount;
};

/// A task. `T::info()` gives its name, aliases, time limit, discount, success threshold and default scene points;
/// `T::variation(set, pick)` the id of a drawn variation (training and held-out variations must be disjoint, e.g.
/// disjoint_variation). Per episode the adapter builds a fresh world with the arm and the floor, then calls
/// build(stage, variation) (add the task's skeletons; draw nothing from the episode's stream), then cameras(),
/// draws the arm's start pose, then reset(stage, variation, rng) (place objects and goals: every draw from rng),
/// then after every control step progress / success / reward. target_points appends the points of the goal that
/// the observation shows (in the target colour; none for a task whose goal is in the scene). solve(stage) is the
/// scripted solver: the action for the current state, from the simulator's true state (it may keep a phase in
/// the task object; reset() starts it afresh).
template <class T>
concept DartTask = std::default_initializable<T> &&
    requires(T& task, const T& ct, Stage& stage, const Stage& cstage, const Variation& v, Rng& rng,
             std::vector<Eigen::Vector3d>& points, int n, Geometry set, std::uint64_t pick) {
      { T::info() } -> std::convertible_to<TaskInfo>;
      { T::variation(set, pick) } -> std::same_as<std::uint64_t>;
      { task.build(stage, v) } -> std::same_as<void>;
      { ct.cameras() } -> std::same_as<std::vector<CameraSpec>>;
      { task.reset(stage, v, rng) } -> std::same_as<void>;
      { ct.progress(cstage) } -> std::same_as<double>;
      { ct.success(cstage) } -> std::same_as<bool>;
      { ct.reward(cstage) } -> std::same_as<double>;
      { ct.target_points(cstage, points, n) } -> std::same_as<void>;
      { task.solve(cstage) } -> std::same_as<Action>;
    };

/// A task behind a virtual interface (what the adapter holds). The optional parts of a task, found by
/// TaskModel when the type has them: a robot other than the 4-joint arm (static Arm make_arm()), a target
/// (target(), set_target(p): DartEnv::target / set_target), a box on a free joint (box(): DartEnv::box_position
/// / set_box_position), a drawer (drawer(), drawer_travel(), handle_point(): DartEnv's drawer accessors).
class AnyTask {
 public:
  virtual ~AnyTask() = default;
  virtual TaskInfo info() const = 0;
  virtual std::uint64_t variation(Geometry set, std::uint64_t pick) const = 0;
  virtual void build(Stage& stage, const Variation& v) = 0;
  virtual std::vector<CameraSpec> cameras() const = 0;
  virtual void reset(Stage& stage, const Variation& v, Rng& rng) = 0;
  virtual double progress(const Stage& stage) const = 0;
  virtual bool success(const Stage& stage) const = 0;
  virtual double reward(const Stage& stage) const = 0;
  virtual void target_points(const Stage& stage, std::vector<Eigen::Vector3d>& out, int n) const = 0;
  virtual Action solve(const Stage& stage) = 0;
  /// The robot of an episode (optional T::make_arm(); the 4-joint arm otherwise).
  virtual Arm make_arm() const { return Arm(); }
  // optional parts (nullopt / nullptr / false when the task has none)
  virtual std::optional<Eigen::Vector3d> target() const { return std::nullopt; }
  virtual bool set_target(const Eigen::Vector3d&) { return false; }
  virtual dart::dynamics::BodyNode* box() const { return nullptr; }
  virtual dart::dynamics::PrismaticJoint* drawer() const { return nullptr; }
  virtual double drawer_travel() const { return 0.0; }
  virtual std::optional<Eigen::Vector3d> handle_point() const { return std::nullopt; }
};

template <DartTask T>
class TaskModel final : public AnyTask {
 public:
  TaskInfo info() const override { return T::info(); }
  std::uint64_t variation(Geometry set, std::uint64_t pick) const override { return T::variation(set, pick); }
  void build(Stage& stage, const Variation& v) override { task_.build(stage, v); }
  std::vector<CameraSpec> cameras() const override { return task_.cameras(); }
  void reset(Stage& stage, const Variation& v, Rng& rng) override { task_.reset(stage, v, rng); }
  double progress(const Stage& stage) const override { return task_.progress(stage); }
  bool success(const Stage& stage) const override { return task_.success(stage); }
  double reward(const Stage& stage) const override { return task_.reward(stage); }
  void target_points(const Stage& stage, std::vector<Eigen::Vector3d>& out, int n) const override {
    task_.target_points(stage, out, n);
  }
  Action solve(const Stage& stage) override { return task_.solve(stage); }
  Arm make_arm() const override {
    if constexpr (requires { { T::make_arm() } -> std::same_as<Arm>; }) return T::make_arm();
    else return Arm();
  }
  std::optional<Eigen::Vector3d> target() const override {
    if constexpr (requires { { task_.target() } -> std::convertible_to<Eigen::Vector3d>; }) return task_.target();
    else return std::nullopt;
  }
  bool set_target(const Eigen::Vector3d& p) override {
    if constexpr (requires { task_.set_target(p); }) {
      task_.set_target(p);
      return true;
    } else {
      return false;
    }
  }
  dart::dynamics::BodyNode* box() const override {
    if constexpr (requires { { task_.box() } -> std::convertible_to<dart::dynamics::BodyNode*>; }) return task_.box();
    else return nullptr;
  }
  dart::dynamics::PrismaticJoint* drawer() const override {
    if constexpr (requires { { task_.drawer() } -> std::convertible_to<dart::dynamics::PrismaticJoint*>; })
      return task_.drawer();
    else return nullptr;
  }
  double drawer_travel() const override {
    if constexpr (requires { { task_.drawer_travel() } -> std::convertible_to<double>; }) return task_.drawer_travel();
    else return 0.0;
  }
  std::optional<Eigen::Vector3d> handle_point() const override {
    if constexpr (requires { { task_.handle_point() } -> std::convertible_to<Eigen::Vector3d>; })
      return task_.handle_point();
    else return std::nullopt;
  }
  T& task() { return task_; }

 private:
  T task_;
};

/// One entry of the registry: the task's description and a factory.
struct TaskEntry {
  TaskInfo info;
  std::unique_ptr<AnyTask> (*make)();
};
template <DartTask T>
TaskEntry task_entry() {
  return {TaskInfo(T::info()), [] { return std::unique_ptr<AnyTask>(std::make_unique<TaskModel<T>>()); }};
}
/// The registry (task_registry.cpp): the tasks in the order of their ids (the Task enum's first).
const std::vector<TaskEntry>& task_entries();

/// Defines the registry's factory function for a task type; a task's file ends with it, and task_registry.cpp
/// lists the same ID once: PPRL_DART_TASK(reach, ReachTask) defines registered_task_reach().
#define PPRL_DART_TASK(ID, TYPE) \
  ::pprl::dart_env::TaskEntry registered_task_##ID() { return ::pprl::dart_env::task_entry<TYPE>(); }

// ---- building blocks for tasks' scenes (tasks.cpp) -------------------------------------------------------------

/// A pure translation.
Eigen::Isometry3d translation(double x, double y, double z);
/// A shape with visual, collision and dynamics aspects at `where` in the body's frame, in colour rgb.
void add_shape(dart::dynamics::BodyNode* body, const dart::dynamics::ShapePtr& shape, const Eigen::Isometry3d& where,
               const Eigen::Vector3d& rgb);
/// Sets the body's mass, the shape's inertia for that mass, and the centre of mass (body frame).
void set_mass(dart::dynamics::BodyNode* body, double mass, const dart::dynamics::Shape& shape,
              const Eigen::Vector3d& com);
/// A box with visual and collision aspects welded to the world.
dart::dynamics::SkeletonPtr static_box(const std::string& name, const Eigen::Vector3d& size,
                                       const Eigen::Vector3d& centre, const Eigen::Vector3d& rgb);
/// A body of one box on a free joint (placed at the origin; move it with place_free_body).
dart::dynamics::BodyNode* add_free_box(dart::simulation::World& world, const std::string& name,
                                       const Eigen::Vector3d& size, double mass, const Eigen::Vector3d& rgb);
/// Sets the pose of a body on a free joint and stops it.
void place_free_body(dart::dynamics::BodyNode* body, const Eigen::Isometry3d& pose);
/// Evenly spread points: a Fibonacci sphere (radius r about c) or a sunflower disc (radius r at c, in z = c.z).
void sphere_points(std::vector<Eigen::Vector3d>& out, const Eigen::Vector3d& c, double r, int n);
void disc_points(std::vector<Eigen::Vector3d>& out, const Eigen::Vector3d& c, double r, int n);

// ---- building blocks for scripted solvers (tasks.cpp) ----------------------------------------------------------

/// A fingertip motion for tip_action: toward `goal` (world), closing `gain` of the error per control step at most
/// `max_speed` m/s, optionally with the hand's pitch (Arm::hand_pitch) driven to `pitch`.
struct TipGoal {
  Eigen::Vector3d goal = Eigen::Vector3d::Zero();
  double gain = 0.6;
  double max_speed = 0.5;
  std::optional<double> pitch;
  double pitch_weight = 0.3;  ///< m per rad: how much a radian of pitch error counts against a metre of position
};
/// The action that moves the fingertip as asked: Cartesian velocity through the damped least-squares inverse of
/// the arm's Jacobian (with the pitch row when a pitch is asked), scaled so that no joint exceeds kMaxSpeed.
Action tip_action(const Stage& stage, const TipGoal& goal);

}  // namespace pprl::dart_env
