// OpenDrawer: pull the drawer of a procedurally generated cabinet (position, width, drawer height and height
// above the floor, travel, handle length, gap, thickness, height on the front, round or square bar, colours)
// open by half its travel. The goal is in the scene, so no target points. Two cameras: one from the side, so that
// the drawer's front and handle are in view, and one riding on the arm's turret. Reward
// -0.5 |tip - grip point| / 0.1 - 5 (1 - min(1, opening)), the grip point lying behind the handle bar; 100 steps;
// discount 0.97.
// Solver: the hand pointing down, the fingertip above the gap between the bar and the drawer's front, down into
// it, then pulled out along the drawer's axis (the bar in front of the fingertip), back to the start when the
// fingertip has left the gap.
#include <algorithm>
#include <cmath>

#include <dart/dynamics/BoxShape.hpp>
#include <dart/dynamics/CylinderShape.hpp>
#include <dart/dynamics/PrismaticJoint.hpp>
#include <dart/dynamics/WeldJoint.hpp>

#include "task_api.hpp"

namespace pprl::dart_env {

namespace {
struct CabinetGeometry {
  double front_x, centre_y, width, drawer_height, drawer_z, travel, handle_length, handle_gap, handle_thickness,
      handle_dz;
  bool round_handle;
  Eigen::Vector3d wood, front, metal;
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

struct OpenDrawerTask {
  static constexpr TaskSpec kSpec{100, 0.97, 0.5};  // 100 steps, discount 0.97, success at half the travel
  dart::dynamics::PrismaticJoint* joint = nullptr;
  dart::dynamics::BodyNode* body = nullptr;
  Eigen::Vector3d grip_local = Eigen::Vector3d::Zero();  // the point behind the handle bar, drawer frame
  double travel = 1.0, gap = 0.05, bar_half = 0.01;
  enum class Phase { above, down, pull } phase = Phase::above;

  static TaskInfo info() {
    // 192 scene points: the thin handle must survive the subsampling
    return {"open_drawer", {"drawer"}, kSpec, 192, "pull a cabinet's drawer open by half its travel"};
  }
  static std::uint64_t variation(Geometry set, std::uint64_t pick) { return disjoint_variation(set, pick); }

  void build(Stage& s, const Variation& v) {
    const CabinetGeometry g(v.id);
    travel = g.travel;
    gap = g.handle_gap;
    bar_half = 0.5 * g.handle_thickness;
    const double depth = 0.32, top = g.drawer_z + 0.5 * g.drawer_height + 0.05;
    auto skel = dart::dynamics::Skeleton::create("cabinet");
    dart::dynamics::WeldJoint::Properties wp;
    wp.mName = "cabinet_joint";
    wp.mT_ParentBodyToJoint = translation(g.front_x + 0.5 * depth, g.centre_y, 0.002 + 0.5 * top);
    auto* carcass = skel->createJointAndBodyNodePair<dart::dynamics::WeldJoint>(
                            nullptr, wp, dart::dynamics::BodyNode::AspectProperties("carcass")).second;
    add_shape(carcass, std::make_shared<dart::dynamics::BoxShape>(Eigen::Vector3d(depth, g.width, top)),
              Eigen::Isometry3d::Identity(), g.wood);
    // the drawer slides out along -x; its frame sits at the middle of its front panel when closed
    dart::dynamics::PrismaticJoint::Properties pp;
    pp.mName = "drawer_joint";
    pp.mAxis = -Eigen::Vector3d::UnitX();
    pp.mT_ParentBodyToJoint = translation(-0.5 * depth - 0.01, 0.0, g.drawer_z + 0.002 - (0.002 + 0.5 * top));
    auto [pj, drawer_body] = skel->createJointAndBodyNodePair<dart::dynamics::PrismaticJoint>(
        carcass, pp, dart::dynamics::BodyNode::AspectProperties("drawer"));
    joint = pj;
    body = drawer_body;
    const double dd = depth - 0.04;
    auto drawer_shape = std::make_shared<dart::dynamics::BoxShape>(Eigen::Vector3d(dd, g.width - 0.04, g.drawer_height));
    add_shape(body, drawer_shape, translation(0.5 * dd, 0, 0), g.front);
    set_mass(body, 1.5, *drawer_shape, Eigen::Vector3d(0.5 * dd, 0, 0));
    // the handle: a bar (box or cylinder along y) held off the front by two posts
    const double bar_x = -(g.handle_gap + 0.5 * g.handle_thickness);
    if (g.round_handle) {
      Eigen::Isometry3d along_y = translation(bar_x, 0, g.handle_dz);
      along_y.linear() = Eigen::AngleAxisd(M_PI / 2, Eigen::Vector3d::UnitX()).toRotationMatrix();
      add_shape(body, std::make_shared<dart::dynamics::CylinderShape>(0.5 * g.handle_thickness, g.handle_length),
                along_y, g.metal);
    } else {
      add_shape(body,
                std::make_shared<dart::dynamics::BoxShape>(
                    Eigen::Vector3d(g.handle_thickness, g.handle_length, g.handle_thickness)),
                translation(bar_x, 0, g.handle_dz), g.metal);
    }
    for (double side : {-1.0, 1.0})
      add_shape(body, std::make_shared<dart::dynamics::BoxShape>(Eigen::Vector3d(g.handle_gap, 0.012, 0.012)),
                translation(-0.5 * g.handle_gap, side * (0.5 * g.handle_length - 0.006), g.handle_dz), g.metal);
    grip_local = Eigen::Vector3d(-0.5 * g.handle_gap, 0, g.handle_dz);
    pj->setPositionLowerLimit(0, 0.0);
    pj->setPositionUpperLimit(0, g.travel);
    pj->setLimitEnforcement(true);
    pj->setDampingCoefficient(0, 2.0);
    s.world.addSkeleton(skel);
  }
  std::vector<CameraSpec> cameras() const {
    return {{{0.15, 0.95, 0.8}, {0.4, 0.0, 0.15}, 55.0, ""},  // from the side: the drawer's front and handle
            {{-0.12, 0.0, 0.62}, {0.5, 0.0, 0.1}, 70.0, "turret"}};
  }
  void reset(Stage&, const Variation&, Rng&) { phase = Phase::above; }  // the cabinet is where build put it

  Eigen::Vector3d grip_point() const { return body->getWorldTransform() * grip_local; }
  double opening() const { return joint->getPosition(0) / travel; }
  double progress(const Stage&) const { return opening(); }
  bool success(const Stage& s) const { return progress(s) >= kSpec.success_threshold; }
  double reward(const Stage& s) const {
    return -0.5 * (s.arm.tip() - grip_point()).norm() / 0.1 - 5.0 * (1.0 - std::min(1.0, opening()));
  }
  void target_points(const Stage&, std::vector<Eigen::Vector3d>&, int) const {}

  Action solve(const Stage& s) {
    const Eigen::Vector3d tip = s.arm.tip(), h = grip_point();
    TipGoal g;
    // the hand pointing down, tilted back towards the arm (so that the far, high handles stay in reach; only the
    // fingertip's sphere goes into the gap, the hand stays above the bar)
    g.pitch = M_PI - 0.4;
    g.max_speed = 0.4;
    // out of the gap (above the bar, or in front of it, or off its middle) while pulling: again from above
    const bool in_gap = std::abs(tip.x() - h.x()) < 0.5 * gap && std::abs(tip.y() - h.y()) < 0.03 &&
                        tip.z() < h.z() + 0.03;
    if (phase == Phase::pull && !in_gap) phase = Phase::above;
    if (phase == Phase::above) {
      g.goal = {h.x(), h.y(), h.z() + 0.05};
      if ((tip - g.goal).norm() < 0.004) phase = Phase::down;
    }
    if (phase == Phase::down) {
      g.goal = {h.x(), h.y(), h.z() - 0.005};
      g.max_speed = 0.15;
      // stopped on the bar or the drawer's edge instead of going into the gap: up and again
      if (std::abs(tip.x() - h.x()) > 0.5 * gap - kTipRadius + 0.003 && tip.z() > h.z() + 0.01) phase = Phase::above;
      else if (std::abs(tip.z() - g.goal.z()) < 0.01) phase = Phase::pull;
    }
    if (phase == Phase::pull) {
      // the bar is in front of the fingertip (towards -x): pull towards the arm, staying at its height
      g.goal = {h.x() - 0.06, h.y(), h.z() - 0.005};
      g.max_speed = 0.2;
    }
    return tip_action(s, g);
  }

  dart::dynamics::PrismaticJoint* drawer() const { return joint; }
  double drawer_travel() const { return travel; }
  Eigen::Vector3d handle_point() const { return grip_point(); }
};
static_assert(DartTask<OpenDrawerTask>);

PPRL_DART_TASK(open_drawer, OpenDrawerTask)

}  // namespace pprl::dart_env
