#pragma once
// Manipulation tasks in DART seen as point clouds: a pprl Environment over a DART world with a 4-joint arm
// under joint-velocity control, virtual depth cameras (ray cast, per-episode jitter), and the paper's
// post-processing (crop, voxel grid, subsample to a maximum, static normalisation, target points appended with
// their own colour). This header does not include DART (the adapter lives in tasks.cpp, the tasks in tasks/*.cpp),
// so programs that only train agents compile quickly.
//
// Tasks are plug-ins (task_api.hpp, docs/dart-tasks.md): a type satisfying the DartTask concept in a file of its
// own, registered by name in task_registry.cpp. The registered tasks (see the README for their observation,
// action, reward, success, time limit and discount):
//   reach        move the fingertip to a target shown only by the appended target points; success within 3 cm;
//                the target region is a checkerboard of cells: training episodes draw targets from one colour,
//                held-out episodes from the other (target regions never trained on)       (tasks/reach.cpp)
//   push         push a box (size and mass vary per episode) into a goal region on the floor (tasks/push.cpp)
//   open_drawer  pull a drawer of a procedurally generated cabinet open by half its travel; a camera rides on
//                the arm's turret                                                          (tasks/open_drawer.cpp)
//   reach_wam    Reach on the 7-DoF Barrett WAM of DART's data, seen through its visual meshes; 4 of its joints
//                take the actions (task_api.hpp wam_arm)                                    (tasks/reach_wam.cpp)
// Each has a scripted solver (DartEnv::scripted_action) that reads the simulator's true state.
#include <array>
#include <cstdint>
#include <memory>
#include <span>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

#include "pprl/rl/environment.hpp"

namespace pprl::dart_env {

/// The physics diverged (a non-finite joint state).
class SimulationError : public std::runtime_error, public Error {
 public:
  using std::runtime_error::runtime_error;
  const char* what() const noexcept override { return std::runtime_error::what(); }
};

/// A registered task, by its id: the registry's order (task_registry.cpp). The first three have names here; a
/// task registered after them has the next id (static_cast<Task>(3), ...; parse_task finds it by name).
enum class Task : int { reach, push, open_drawer };
/// A registered task's name or alias ("reach", "push", "open_drawer" or "drawer", ...); throws InvalidArgument
/// naming the known tasks.
Task parse_task(std::string_view name);
/// The task's registered name; "?" for an id that is not registered.
const char* task_name(Task t);

/// Which procedurally generated variations episodes draw: the training set, or instances never trained on (push:
/// boxes, open_drawer: cabinets, reach: target cells; see reach_target_cell).
enum class Geometry { train, held_out };
Geometry parse_geometry(std::string_view name);
/// The frame the points are given in: the world, the robot base, or the first camera.
enum class Frame { world, base, camera };
/// "world", "base", "camera"; throws InvalidArgument naming the known frames.
Frame parse_frame(std::string_view name);
const char* frame_name(Frame f);
/// What an action commands (each: kJoints values in [-1, 1]):
///   joint_velocity  each driven joint's velocity as a fraction of the maximum joint speed (the paper's kind);
///   tip_velocity    the fingertip's velocity in the world frame, the first three values times kMaxTipSpeed, and
///                   the fourth a motion that leaves the fingertip where it is (along the null space of the tip's
///                   Jacobian, as a fraction of the maximum joint speed): the joint velocities follow by the damped
///                   least-squares inverse of the Jacobian at every physics step, scaled down together so that
///                   none exceeds the maximum;
///   joint_position  each driven joint's position target, -1 and 1 its lower and upper limit: the velocity servo
///                   is commanded kPositionGain times the error at every physics step, at most the maximum joint
///                   speed, so that the joint settles on the target (within about a control step when it is
///                   near) and stays there while the action is held.
enum class Control { joint_velocity, tip_velocity, joint_position };
/// "joint_velocity" (or "joint"), "tip_velocity" (or "tip"), "joint_position" (or "position"); throws
/// InvalidArgument naming the known kinds.
Control parse_control(std::string_view name);
const char* control_name(Control c);
/// The fingertip's speed at |action| = 1 under Control::tip_velocity (m/s, per axis).
inline constexpr double kMaxTipSpeed = 0.5;
/// The gain of Control::joint_position (1/s): the commanded joint velocity per radian of error.
inline constexpr double kPositionGain = 20.0;
/// The position target (rad) of a joint_position action value a in [-1, 1], for a joint with limits [lo, hi].
inline double position_target(double a, double lo, double hi) { return lo + (a + 1.0) * 0.5 * (hi - lo); }

inline constexpr int kJoints = 4;
/// joint positions / pi, joint velocities / max speed, fingertip position in the base frame (m)
inline constexpr int kStateDim = 2 * kJoints + 3;

struct EnvOptions {
  Task task = Task::reach;
  Geometry geometry = Geometry::train;
  int camera_width = 48, camera_height = 48;  ///< per camera
  double camera_jitter = 0.02;                ///< per-episode camera translation, uniform +-m per axis
  double camera_jitter_angle = 0.0;           ///< per-episode camera rotation, uniform +-rad per axis
  double voxel = 0.02;                        ///< voxel grid size (m); 0 disables
  int max_points = 128;                       ///< subsample the scene points to at most this many
  int target_points = 16;                     ///< appended target points (reach, push); 0 disables
  Frame frame = Frame::base;
  Control control = Control::joint_velocity;
  int ray_threads = 1;                        ///< threads that cast a frame's rays (0: default)
  int time_limit = 0;                         ///< control steps per episode; 0: the task's own
  double control_dt = 0.1;                    ///< seconds per action
  double physics_dt = 0.002;
  int geometries = 50;                        ///< distinct objects in the training set (push, open_drawer)
  void validate() const;
};

/// Reach's target region, x in [0.25, 0.5], y in [-0.25, 0.25], z in [0.05, 0.4] (m, world frame), is cut into
/// 4 x 4 x 3 cells; a cell (i, j, k) belongs to the training set when i + j + k is even and to the held-out set
/// when it is odd. Returns the cell's index triple of a point of the region, or {-1, -1, -1} outside it.
std::array<int, 3> reach_target_cell(const std::array<double, 3>& p);
inline bool reach_cell_is_training(const std::array<int, 3>& c) { return (c[0] + c[1] + c[2]) % 2 == 0; }

/// The task's own constants.
struct TaskSpec {
  int time_limit;
  double discount;
  double success_threshold;  ///< reach: m; push: m; open_drawer: fraction of the drawer's travel
};
/// Throws InvalidArgument for an id that is not registered.
TaskSpec task_spec(Task t);

/// What the registry knows of a task: its name and aliases (for parse_task and the programs' --task), its
/// constants, the scene points an agent keeps by default, and a line of description.
struct TaskInfo {
  std::string name;
  std::vector<std::string> aliases;
  TaskSpec spec{50, 0.95, 0.0};
  int max_points = 128;
  std::string summary;
};
/// The registered tasks in the order of their ids.
const std::vector<TaskInfo>& task_infos();
/// Throws InvalidArgument for an id that is not registered.
const TaskInfo& task_info(Task t);
/// The registered names (with aliases: also every alias), e.g. for a command line's choices.
std::vector<std::string> task_names(bool with_aliases = false);

class AnyTask;  // task_api.hpp

class DartEnv {
 public:
  using Obs = rl::Observation<6, kStateDim>;
  static constexpr int action_dim = kJoints;

  /// The registered task options.task.
  explicit DartEnv(EnvOptions options = {});
  /// A task that is not (yet) in the registry, e.g. one being written or a test's (TaskModel<T>, task_api.hpp);
  /// options.task is not used.
  DartEnv(EnvOptions options, std::unique_ptr<AnyTask> task);
  DartEnv(DartEnv&&) noexcept;
  DartEnv& operator=(DartEnv&&) noexcept;
  ~DartEnv();

  Obs reset(std::uint64_t seed);
  /// Actions in [-1, 1], held for control_dt: joint velocities as a fraction of the maximum speed, or with
  /// Control::tip_velocity the fingertip's velocity and a motion about it, or with Control::joint_position the
  /// joints' position targets (see Control).
  rl::StepResult<Obs> step(std::span<const float> action);

  const EnvOptions& options() const;

  // The simulator's true state, for tests, scripted policies and baselines (a learning agent sees only Obs).
  using Vec3 = std::array<double, 3>;
  /// The task's success test and reward on the current state (what step() reports after its physics).
  bool success() const;
  double reward() const;
  /// The fingertip's centre in the world frame (m).
  Vec3 fingertip() const;
  /// reach: the target; push: the goal (z = 0). Setting it moves the target points of the next observation.
  Vec3 target() const;
  void set_target(const Vec3& p);
  /// The arm's joint positions (rad), kJoints of them; setting them zeroes the joint velocities.
  std::array<double, kJoints> joint_positions() const;
  void set_joint_positions(const std::array<double, kJoints>& q);
  /// push: the box's centre; setting it keeps the box's orientation and stops it. InvalidArgument on other tasks.
  Vec3 box_position() const;
  void set_box_position(const Vec3& p);
  /// open_drawer: the drawer's opening as a fraction of its travel (0 closed, 1 fully out), the drawer's travel
  /// (m), and the grip point behind the handle bar (world frame). InvalidArgument on other tasks.
  void set_drawer_opening(double fraction);
  double drawer_travel() const;
  Vec3 handle_point() const;
  /// The merged camera points of the last observation before post-processing (world frame, xyz rgb).
  const std::vector<float>& raw_points() const;
  /// The task's progress measure now: reach, the fingertip-target distance; push, the box-goal distance;
  /// open_drawer, the drawer's opening as a fraction of its travel.
  double progress() const;
  int steps() const;
  /// The task's scripted solver: the action for the current state, computed from the simulator's true state
  /// (inverse kinematics through the arm's Jacobian and a hand-written sequence of phases); the upper baseline
  /// beside the random policy. It keeps its phase across the steps of an episode (reset() starts it afresh), so
  /// call it once per step. Its action is in the options' control: with Control::tip_velocity its joint
  /// velocities are turned into the fingertip's velocity and the null-space motion that give them back.
  std::array<float, kJoints> scripted_action();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace pprl::dart_env
