// ReachWam: Reach on the 7-DoF Barrett WAM (wam_arm(): joints 1, 2, 4 and 6 driven by the 4 actions, 3, 5 and 7
// held at 0), seen by the camera through its visual meshes (Embree). Bring the fingertip (a point 6 cm beyond the
// last link's frame) within 3 cm of a target shown only by the appended target points. Targets lie in
// x [0.35, 0.65], y [-0.3, 0.3], z [0.15, 0.55] (m, world frame; the shoulder is 0.346 m up at x = y = 0), cut
// into 4 x 4 x 3 cells coloured like a checkerboard: training episodes draw from one colour, held-out episodes
// from the other. Reward -|tip - target| / 0.1; 50 steps; discount 0.95. Needs the WAM's files (Debian's
// dart-doc; robot.hpp find_wam): building an episode throws IoError without them.
// Solver: the fingertip straight to the target by damped least-squares inverse kinematics on the driven joints.
#include <algorithm>

#include "task_api.hpp"

namespace pprl::dart_env {

struct ReachWamTask {
  static constexpr TaskSpec kSpec{50, 0.95, 0.03};  // 50 steps, discount 0.95, success within 3 cm
  static constexpr double kLo[3] = {0.35, -0.3, 0.15}, kHi[3] = {0.65, 0.3, 0.55};
  static constexpr int kCells[3] = {4, 4, 3};
  Eigen::Vector3d goal = Eigen::Vector3d::Zero();

  static TaskInfo info() {
    return {"reach_wam", {"wam"}, kSpec, 128, "Reach on the 7-DoF Barrett WAM seen through its meshes"};
  }
  static Arm make_arm() { return wam_arm(); }
  static std::uint64_t variation(Geometry set, std::uint64_t pick) { return disjoint_variation(set, pick); }
  void build(Stage&, const Variation&) {}  // the robot and the floor only
  // further back and higher than the small arm's camera: the WAM is about 1.2 m tall
  std::vector<CameraSpec> cameras() const { return {{{1.6, 0.7, 1.15}, {0.35, 0.0, 0.4}, 55.0, ""}}; }

  void reset(Stage&, const Variation& v, Rng& rng) {
    // one of the 24 cells of this set's colour, then a point uniformly in it
    const auto pick_cell = static_cast<int>(rng.below(24));
    const int want = v.set == Geometry::train ? 0 : 1;
    int n = 0, ci = 0, cj = 0, ck = 0;
    for (int i = 0; i < kCells[0]; ++i)
      for (int j = 0; j < kCells[1]; ++j)
        for (int k = 0; k < kCells[2]; ++k)
          if ((i + j + k) % 2 == want && n++ == pick_cell) ci = i, cj = j, ck = k;
    const int cell[3] = {ci, cj, ck};
    for (int a = 0; a < 3; ++a) goal[a] = kLo[a] + (cell[a] + rng.uniform()) * (kHi[a] - kLo[a]) / kCells[a];
  }

  double progress(const Stage& s) const { return (s.arm.tip() - goal).norm(); }
  bool success(const Stage& s) const { return progress(s) <= kSpec.success_threshold; }
  double reward(const Stage& s) const { return -progress(s) / 0.1; }
  void target_points(const Stage&, std::vector<Eigen::Vector3d>& out, int n) const {
    sphere_points(out, goal, 0.015, n);
  }

  Action solve(const Stage& s) {
    TipGoal g;
    g.goal = goal;
    g.gain = 0.6;
    g.max_speed = 0.6;
    return tip_action(s, g);
  }

  Eigen::Vector3d target() const { return goal; }
  void set_target(const Eigen::Vector3d& p) { goal = p; }
};
static_assert(DartTask<ReachWamTask>);

PPRL_DART_TASK(reach_wam, ReachWamTask)

}  // namespace pprl::dart_env
