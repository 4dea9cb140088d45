#pragma once
// The example task of docs/dart-tasks.md, complete (test_dart runs it through DartEnv and its solver): touch the
// top of a post. A post (a static box) of a height that varies per variation stands somewhere in front of the
// arm; success when the fingertip's centre is within 3 cm of the point just above the post's top. To make it a
// registered task, put it in tasks/touch_post.cpp, end the file with PPRL_DART_TASK(touch_post, TouchPostTask)
// and add X(touch_post) to task_registry.cpp.
#include <cmath>

#include <dart/dynamics/BoxShape.hpp>

#include "task_api.hpp"

namespace pprl::dart_env {

struct TouchPostTask {
  static constexpr TaskSpec kSpec{40, 0.95, 0.03};  // 40 steps, discount 0.95, success within 3 cm
  double height = 0.1;                              // the post's height (m), from the variation
  Eigen::Vector3d top = Eigen::Vector3d::Zero();    // the point to touch: just above the post's top
  dart::dynamics::SkeletonPtr post;

  static TaskInfo info() { return {"touch_post", {"post"}, kSpec, 128, "touch the top of a post"}; }
  // training posts are variations 0 .. geometries - 1, held-out ones never trained on
  static std::uint64_t variation(Geometry set, std::uint64_t pick) { return disjoint_variation(set, pick); }

  void build(Stage& stage, const Variation& v) {
    Rng g(v.id * 0x9E3779B97F4A7C15ull + 3);  // the variation's parameters, from its id only
    height = g.uniform(0.05, 0.25);
    post = static_box("post", {0.04, 0.04, height}, {0.0, 0.0, 0.5 * height}, {0.2, 0.7, 0.3});
    stage.world.addSkeleton(post);
  }
  std::vector<CameraSpec> cameras() const { return {{{1.15, 0.45, 0.85}, {0.3, 0.0, 0.15}, 55.0, ""}}; }
  void reset(Stage&, const Variation&, Rng& rng) {  // every draw of the episode from rng
    const double x = rng.uniform(0.3, 0.45), y = rng.uniform(-0.2, 0.2);
    post->getRootJoint()->setTransformFromParentBodyNode(translation(x, y, 0.5 * height));
    top = {x, y, height + kTipRadius + 0.005};
  }

  double progress(const Stage& s) const { return (s.arm.tip() - top).norm(); }
  bool success(const Stage& s) const { return progress(s) <= kSpec.success_threshold; }
  double reward(const Stage& s) const { return -progress(s) / 0.1; }
  void target_points(const Stage&, std::vector<Eigen::Vector3d>&, int) const {}  // the post is in the scene

  Action solve(const Stage& s) {  // above the post, then down onto it
    TipGoal g;
    const Eigen::Vector3d tip = s.arm.tip();
    const bool over = std::hypot(tip.x() - top.x(), tip.y() - top.y()) < 0.02;
    g.goal = over ? top : Eigen::Vector3d(top + Eigen::Vector3d(0, 0, 0.08));
    return tip_action(s, g);
  }
};
static_assert(DartTask<TouchPostTask>);

}  // namespace pprl::dart_env
