// Push: push a box (size, mass and colour vary per variation) into a goal region on the floor: success with the
// box's centre within 5 cm of the goal (horizontal distance); the goal is shown as a disc of target points.
// Reward -0.5 |tip - box| / 0.1 - |box - goal|_xy / 0.1; 100 steps; discount 0.97.
// push_behind: the same task with the fingertip's term measured to the point behind the box on the line from the
// goal through it (where the solver pushes from), -0.5 |tip - behind| / 0.1 - |box - goal|_xy / 0.1, so that the
// shaping leads the hand round to the far side instead of onto the box from wherever it comes.
// push_over: the same task with the fingertip's term the length of a path to that point that does not go through
// the box: straight to it when the fingertip is already on the push side of the box's footprint, otherwise up to
// the clearance height above it and down, -0.5 path / 0.1 - |box - goal|_xy / 0.1.
// Solver: lift, go behind the box on the line from the goal through the box, come down to the box's mid-height
// with the hand pointing down, then push along that line, steering back onto it; when the box has slid off the
// line (or the fingertip got in front of it) start again from the lift.
#include <algorithm>
#include <cmath>

#include <dart/dynamics/FreeJoint.hpp>

#include "task_api.hpp"

namespace pprl::dart_env {

namespace {
// The parameters of one procedurally generated box, drawn from its id.
struct PushGeometry {
  Eigen::Vector3d size;
  double mass;
  Eigen::Vector3d rgb;
  explicit PushGeometry(std::uint64_t id) {
    Rng g(0x9E3779B97F4A7C15ull ^ (id * 0xD1B54A32D192ED03ull + 1));
    size = {g.uniform(0.04, 0.08), g.uniform(0.04, 0.08), g.uniform(0.04, 0.07)};
    mass = g.uniform(0.2, 1.0);
    rgb = {g.uniform(0.75, 0.95), g.uniform(0.1, 0.25), g.uniform(0.1, 0.25)};
  }
};
}  // namespace

/// What the fingertip's reward term measures to: the box's centre (push), the push's start (push_behind), or the
/// push's start along a path over the box (push_over).
enum class PushShaping { centre, behind, over };

template <PushShaping Shaping>
struct PushTaskT {
  static constexpr TaskSpec kSpec{100, 0.97, 0.05};  // 100 steps, discount 0.97, success within 5 cm
  dart::dynamics::BodyNode* body = nullptr;
  Eigen::Vector3d size = Eigen::Vector3d::Zero();
  Eigen::Vector3d goal = Eigen::Vector3d::Zero();  // on the floor (z = 0)
  enum class Phase { lift, above, down, push } phase = Phase::lift;

  static TaskInfo info() {
    if constexpr (Shaping == PushShaping::behind)
      return {"push_behind", {}, kSpec, 128,
              "push, the fingertip's reward term measured to the point behind the box (the push's start)"};
    else if constexpr (Shaping == PushShaping::over)
      return {"push_over", {}, kSpec, 128,
              "push, the fingertip's reward term the length of a path over the box to the push's start"};
    else
      return {"push", {}, kSpec, 128, "push a box into a goal region on the floor"};
  }
  static std::uint64_t variation(Geometry set, std::uint64_t pick) { return disjoint_variation(set, pick); }

  void build(Stage& s, const Variation& v) {
    const PushGeometry g(v.id);
    size = g.size;
    body = add_free_box(s.world, "box", g.size, g.mass, g.rgb);
  }
  std::vector<CameraSpec> cameras() const { return {{{1.15, 0.45, 0.85}, {0.3, 0.0, 0.15}, 55.0, ""}}; }

  void reset(Stage&, const Variation&, Rng& rng) {
    const Eigen::Vector3d start(rng.uniform(0.3, 0.42), rng.uniform(-0.12, 0.12), 0.5 * size.z() + 0.001);
    auto* joint = static_cast<dart::dynamics::FreeJoint*>(body->getParentJoint());
    Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();
    pose.linear() = Eigen::AngleAxisd(rng.uniform(-0.5, 0.5), Eigen::Vector3d::UnitZ()).toRotationMatrix();
    pose.translation() = start;
    joint->setTransform(pose);
    const double angle = rng.uniform(-M_PI, M_PI), dist = rng.uniform(0.1, 0.18);
    goal = {std::clamp(start.x() + dist * std::cos(angle), 0.25, 0.55),
            std::clamp(start.y() + dist * std::sin(angle), -0.25, 0.25), 0.0};
    phase = Phase::lift;
  }

  Eigen::Vector3d box_centre() const { return body->getWorldTransform().translation(); }
  double progress(const Stage&) const {
    const Eigen::Vector3d b = box_centre();
    return std::hypot(b.x() - goal.x(), b.y() - goal.y());
  }
  bool success(const Stage& s) const { return progress(s) <= kSpec.success_threshold; }
  double reward(const Stage& s) const {
    if constexpr (Shaping == PushShaping::over) return -0.5 * path_to_push(s.arm.tip()) / 0.1 - progress(s) / 0.1;
    const Eigen::Vector3d aim = Shaping == PushShaping::behind ? behind_point() : box_centre();
    return -0.5 * (s.arm.tip() - aim).norm() / 0.1 - progress(s) / 0.1;
  }
  // the unit direction of the push in the floor plane: from the box's centre b toward the goal (+x when they meet)
  Eigen::Vector2d push_direction(const Eigen::Vector3d& b) const {
    const Eigen::Vector2d d(goal.x() - b.x(), goal.y() - b.y());
    return d.norm() > 1e-9 ? Eigen::Vector2d(d.normalized()) : Eigen::Vector2d(1, 0);
  }
  // how far the box's footprint reaches from its centre at most (half its diagonal), and the heights of the
  // solver's push (the box's mid-height, above the floor) and of its passage over the box
  double footprint_reach() const { return 0.5 * std::hypot(size.x(), size.y()); }
  double push_height() const { return std::max(kTipRadius + 0.004, 0.5 * size.z()); }
  double clearance_height() const { return size.z() + kTipRadius + 0.05; }
  // the length of a path from the fingertip to the push's start that does not cross the box: straight when the
  // fingertip is on the push side of the box's footprint (behind its far edge, seen from the goal), else to the
  // point above the push's start at the solver's clearance height, then down
  double path_to_push(const Eigen::Vector3d& tip) const {
    const Eigen::Vector3d b = box_centre(), q = behind_point();
    const Eigen::Vector2d d = push_direction(b);
    const double along = Eigen::Vector2d(tip.x() - b.x(), tip.y() - b.y()).dot(d);
    const double reach = footprint_reach();
    if (along <= -(reach + kTipRadius)) return (tip - q).norm();
    const double high = clearance_height();
    const Eigen::Vector3d over(q.x(), q.y(), std::max(high, q.z()));
    return (tip - over).norm() + (over.z() - q.z());
  }
  // where a push toward the goal starts: behind the box on the line from the goal through its centre, clear of its
  // footprint by the fingertip's radius and 1.5 cm, at the box's mid-height (the solver's push point)
  Eigen::Vector3d behind_point() const {
    const Eigen::Vector3d b = box_centre();
    const Eigen::Vector2d d = push_direction(b);
    const double standoff = footprint_reach() + kTipRadius + 0.015;
    return {b.x() - standoff * d.x(), b.y() - standoff * d.y(), push_height()};
  }
  void target_points(const Stage&, std::vector<Eigen::Vector3d>& out, int n) const {
    disc_points(out, {goal.x(), goal.y(), 0.005}, 0.05, n);
  }

  Action solve(const Stage& s) {
    const Eigen::Vector3d tip = s.arm.tip(), b = box_centre();
    const Eigen::Vector2d d = push_direction(b);
    const Eigen::Vector2d rel(tip.x() - b.x(), tip.y() - b.y());
    const double along = rel.dot(d), across = d.x() * rel.y() - d.y() * rel.x();
    const double reach = footprint_reach();
    const double standoff = reach + kTipRadius + 0.015;
    const double low = push_height(), high = clearance_height();
    const Eigen::Vector2d behind = Eigen::Vector2d(b.x(), b.y()) - standoff * d;
    TipGoal g;
    g.pitch = M_PI;  // the hand pointing down
    g.max_speed = 0.4;
    // off the line behind the box while low: lift and come round again
    if (phase == Phase::push && (along > -0.5 * reach || std::abs(across) > 0.6 * reach + 0.01)) phase = Phase::lift;
    if (phase == Phase::lift) {
      g.goal = {tip.x(), tip.y(), high};
      if (tip.z() > high - 0.02) phase = Phase::above;
    }
    if (phase == Phase::above) {
      g.goal = {behind.x(), behind.y(), high};
      if (std::hypot(tip.x() - behind.x(), tip.y() - behind.y()) < 0.015) phase = Phase::down;
    }
    if (phase == Phase::down) {
      g.goal = {behind.x(), behind.y(), low};
      if (std::abs(tip.z() - low) < 0.012) phase = Phase::push;
    }
    if (phase == Phase::push) {
      // along the line through the box towards the goal, the lateral error steered out
      const Eigen::Vector2d perp(-d.y(), d.x());
      const Eigen::Vector2d aim = Eigen::Vector2d(tip.x(), tip.y()) + 0.04 * d - 0.8 * across * perp;
      g.goal = {aim.x(), aim.y(), low};
      g.max_speed = 0.25;
    }
    return tip_action(s, g);
  }

  Eigen::Vector3d target() const { return goal; }
  void set_target(const Eigen::Vector3d& p) { goal = p; }
  dart::dynamics::BodyNode* box() const { return body; }
};
using PushTask = PushTaskT<PushShaping::centre>;
using PushBehindTask = PushTaskT<PushShaping::behind>;
using PushOverTask = PushTaskT<PushShaping::over>;
static_assert(DartTask<PushTask> && DartTask<PushBehindTask> && DartTask<PushOverTask>);

PPRL_DART_TASK(push, PushTask)
PPRL_DART_TASK(push_behind, PushBehindTask)
PPRL_DART_TASK(push_over, PushOverTask)

}  // namespace pprl::dart_env
