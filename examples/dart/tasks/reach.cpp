// Reach: bring the fingertip within 3 cm of a target that the agent sees only as the appended target points (a
// small green sphere). Targets lie in x [0.25, 0.5], y [-0.25, 0.25], z [0.05, 0.4] (m, world frame), cut into
// 4 x 4 x 3 cells coloured like a checkerboard: training episodes draw from one colour, held-out episodes from
// the other (reach_target_cell). Reward -|tip - target| / 0.1; 50 steps; discount 0.95.
// Solver: the fingertip straight to the target by damped least-squares inverse kinematics.
#include <algorithm>

#include "task_api.hpp"

namespace pprl::dart_env {

namespace {
constexpr double kReachLo[3] = {0.25, -0.25, 0.05}, kReachHi[3] = {0.5, 0.25, 0.4};  // the target region
constexpr int kReachCells[3] = {4, 4, 3};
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

struct ReachTask {
  static constexpr TaskSpec kSpec{50, 0.95, 0.03};  // 50 steps, discount 0.95, success within 3 cm
  Eigen::Vector3d goal = Eigen::Vector3d::Zero();

  static TaskInfo info() {
    return {"reach", {}, kSpec, 128, "bring the fingertip within 3 cm of a target shown as points"};
  }
  // the variation ids are those of the other tasks; what the held-out set changes is the target's cell (reset)
  static std::uint64_t variation(Geometry set, std::uint64_t pick) { return disjoint_variation(set, pick); }
  void build(Stage&, const Variation&) {}  // the arm and the floor only
  std::vector<CameraSpec> cameras() const { return {{{1.15, 0.45, 0.85}, {0.3, 0.0, 0.15}, 55.0, ""}}; }

  void reset(Stage&, const Variation& v, Rng& rng) {
    // one of the 24 cells of this geometry set's colour, then a point uniformly in it
    const auto pick_cell = static_cast<int>(rng.below(24));
    const int want = v.set == Geometry::train ? 0 : 1;
    int n = 0, ci = 0, cj = 0, ck = 0;
    for (int i = 0; i < kReachCells[0]; ++i)
      for (int j = 0; j < kReachCells[1]; ++j)
        for (int k = 0; k < kReachCells[2]; ++k)
          if ((i + j + k) % 2 == want && n++ == pick_cell) ci = i, cj = j, ck = k;
    const int cell[3] = {ci, cj, ck};
    for (int a = 0; a < 3; ++a)
      goal[a] = kReachLo[a] + (cell[a] + rng.uniform()) * (kReachHi[a] - kReachLo[a]) / kReachCells[a];
  }

  double progress(const Stage& s) const { return (s.arm.tip() - goal).norm(); }
  bool success(const Stage& s) const { return progress(s) <= kSpec.success_threshold; }
  double reward(const Stage& s) const { return -(s.arm.tip() - goal).norm() / 0.1; }
  void target_points(const Stage&, std::vector<Eigen::Vector3d>& out, int n) const {
    sphere_points(out, goal, 0.015, n);
  }

  Action solve(const Stage& s) {
    TipGoal g;
    g.goal = goal;
    g.gain = 0.7;
    g.max_speed = 0.6;
    return tip_action(s, g);
  }

  Eigen::Vector3d target() const { return goal; }
  void set_target(const Eigen::Vector3d& p) { goal = p; }
};
static_assert(DartTask<ReachTask>);

PPRL_DART_TASK(reach, ReachTask)

}  // namespace pprl::dart_env
