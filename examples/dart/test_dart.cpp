// The DART adapter: ray-cast cameras against geometry known in closed form, and the tasks' environments.
#define DOCTEST_CONFIG_IMPLEMENT_WITH_MAIN
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>

#include <assimp/scene.h>
#include <dart/dynamics/BoxShape.hpp>
#include <dart/dynamics/FreeJoint.hpp>
#include <dart/dynamics/MeshShape.hpp>
#include <dart/dynamics/ShapeNode.hpp>
#include <dart/dynamics/SphereShape.hpp>
#include <dart/dynamics/WeldJoint.hpp>

#include <filesystem>
#include <fstream>
#include <iterator>
#include <map>
#include <set>
#include <utility>

#if defined(_OPENMP)
#include <omp.h>
#else
inline int omp_get_max_threads() { return 1; }  // without OpenMP everything runs on one thread
inline void omp_set_num_threads(int) {}
#endif
#include <unistd.h>

#include "camera.hpp"
#include "example_task.hpp"
#include "meshes.hpp"
#include "pictures.hpp"
#include "pprl/core/random.hpp"
#include "pprl/rl/evaluation.hpp"
#include "robot.hpp"
#include "task_api.hpp"
#include "tasks.hpp"

using namespace pprl::dart_env;
using dart::dynamics::BodyNode;
using Eigen::Isometry3d;
using Eigen::Vector3d;

namespace {

// A skeleton of one body on a free joint (so tests can move it) carrying one shape with a colour.
struct Thing {
  dart::dynamics::SkeletonPtr skel;
  BodyNode* body;
  Thing(const dart::dynamics::ShapePtr& shape, const Isometry3d& pose, const Vector3d& rgb) {
    skel = dart::dynamics::Skeleton::create("thing");
    body = skel->createJointAndBodyNodePair<dart::dynamics::FreeJoint>(nullptr).second;
    auto* node = body->createShapeNodeWith<dart::dynamics::VisualAspect, dart::dynamics::CollisionAspect>(shape);
    node->getVisualAspect()->setColor(rgb);
    move(pose);
  }
  void move(const Isometry3d& pose) { static_cast<dart::dynamics::FreeJoint*>(body->getParentJoint())->setTransform(pose); }
};

Isometry3d at(double x, double y, double z) {
  Isometry3d t = Isometry3d::Identity();
  t.translation() = Vector3d(x, y, z);
  return t;
}

Intrinsics small(int w = 32, int h = 24, double fov = 0.9) {
  Intrinsics k;
  k.width = w;
  k.height = h;
  k.fov_y = fov;
  k.max_depth = 5.0;
  return k;
}

std::vector<Vector3d> points_of(const std::vector<float>& cloud) {
  std::vector<Vector3d> out;
  for (std::size_t i = 0; i + 5 < cloud.size(); i += 6) out.emplace_back(cloud[i], cloud[i + 1], cloud[i + 2]);
  return out;
}

}  // namespace

TEST_CASE("a plane at a known distance gives its depth in every pixel") {
  for (const double d : {0.4, 1.0, 2.7}) {
    CAPTURE(d);
    // a wall whose face toward the camera is the plane x = d; the camera at the origin looks along +x
    Thing wall(std::make_shared<dart::dynamics::BoxShape>(Vector3d(0.2, 40, 40)), at(d + 0.1, 0, 0), {1, 1, 1});
    SensingScene scene;
    scene.add(wall.skel);
    scene.sync();
    RayCastCamera cam(small(), look_at({0, 0, 0}, {1, 0, 0}));
    const auto depth = cam.depth(scene);
    REQUIRE(depth.size() == 32u * 24u);
    double worst = 0;
    for (double z : depth) worst = std::max(worst, std::abs(z - d));
    CHECK(worst < 1e-6);
    std::vector<float> cloud;
    CHECK(cam.capture(scene, cloud) == 32u * 24u);
    for (const auto& p : points_of(cloud)) CHECK(std::abs(p.x() - d) < 1e-6);
  }
}

TEST_CASE("beyond max_depth nothing is seen") {
  Thing wall(std::make_shared<dart::dynamics::BoxShape>(Vector3d(0.2, 40, 40)), at(6.1, 0, 0), {1, 1, 1});
  SensingScene scene;
  scene.add(wall.skel);
  scene.sync();
  RayCastCamera cam(small(), look_at({0, 0, 0}, {1, 0, 0}));
  std::vector<float> cloud;
  CHECK(cam.capture(scene, cloud) == 0u);
}

TEST_CASE("a sphere gives points on its surface, in exactly the pixels whose rays meet it") {
  const Vector3d c(1.5, 0.1, -0.05);
  const double r = 0.3;
  Thing ball(std::make_shared<dart::dynamics::SphereShape>(r), at(c.x(), c.y(), c.z()), {0.9, 0.1, 0.1});
  SensingScene scene;
  scene.add(ball.skel);
  scene.sync();
  const Intrinsics k = small(40, 40, 0.8);
  const Isometry3d pose = look_at({0, 0, 0}, {1, 0, 0});
  RayCastCamera cam(k, pose);
  std::vector<float> cloud;
  const auto n = cam.capture(scene, cloud);
  double worst = 0;
  for (const auto& p : points_of(cloud)) worst = std::max(worst, std::abs((p - c).norm() - r));
  CHECK(worst < 1e-5);
  // the pixels whose ray passes within r of the centre (away from grazing rays) must all be hit
  const auto depth = cam.depth(scene);
  int expected = 0, mismatched = 0;
  for (int v = 0; v < k.height; ++v)
    for (int u = 0; u < k.width; ++u) {
      const Vector3d dir =
          (pose.linear() * Vector3d((u + 0.5 - 0.5 * k.width) / k.focal(), (v + 0.5 - 0.5 * k.height) / k.focal(), 1))
              .normalized();
      const double miss = (c - c.dot(dir) * dir).norm();  // distance of the ray's line from the centre
      const bool hit = depth[static_cast<std::size_t>(v * k.width + u)] > 0;
      if (miss < r) ++expected;
      if (std::abs(miss - r) > 1e-3 && hit != (miss < r)) ++mismatched;
    }
  CHECK(expected > 50);
  CHECK(mismatched == 0);
  CHECK(std::abs(static_cast<int>(n) - expected) <= 2);
}

TEST_CASE("each point carries the colour of the shape it hit") {
  const Vector3d blue(0.2, 0.6, 0.9), red(0.9, 0.1, 0.1);
  // a blue box face at x = 1 on the left half of the view, a red one at x = 1.5 on the right half
  Thing left(std::make_shared<dart::dynamics::BoxShape>(Vector3d(0.2, 2, 4)), at(1.1, 1.0, 0), blue);
  Thing right(std::make_shared<dart::dynamics::BoxShape>(Vector3d(0.2, 2, 4)), at(1.6, -1.0, 0), red);
  SensingScene scene;
  scene.add(left.skel);
  scene.add(right.skel);
  scene.sync();
  RayCastCamera cam(small(), look_at({0, 0, 0}, {1, 0, 0}));
  std::vector<float> cloud;
  const auto n = cam.capture(scene, cloud);
  REQUIRE(n == 32u * 24u);
  int blues = 0, reds = 0;
  for (std::size_t i = 0; i < n; ++i) {
    const float* p = cloud.data() + 6 * i;
    const Eigen::Vector3f rgb(p[3], p[4], p[5]);
    if (p[1] > 0) {  // world y > 0: the left box, its face at x = 1
      CHECK(std::abs(p[0] - 1.0f) < 1e-5f);
      CHECK((rgb - blue.cast<float>()).norm() < 1e-6f);
      ++blues;
    } else {
      CHECK(std::abs(p[0] - 1.5f) < 1e-5f);
      CHECK((rgb - red.cast<float>()).norm() < 1e-6f);
      ++reds;
    }
  }
  CHECK(blues == reds);  // the split is the image's middle column
}

TEST_CASE("moving the camera and the scene together transforms the cloud") {
  Thing ball(std::make_shared<dart::dynamics::SphereShape>(0.25), at(1.2, 0.1, 0.0), {0.5, 0.5, 0.5});
  Thing slab(std::make_shared<dart::dynamics::BoxShape>(Vector3d(0.3, 0.6, 0.1)), at(1.6, -0.2, 0.1), {0.1, 0.7, 0.2});
  SensingScene scene;
  scene.add(ball.skel);
  scene.add(slab.skel);
  scene.sync();
  const Isometry3d pose = look_at({0, 0, 0.05}, {1, 0, 0});
  RayCastCamera cam(small(), pose);
  std::vector<float> a, b;
  cam.capture(scene, a);
  Isometry3d g = Isometry3d::Identity();
  g.linear() = Eigen::AngleAxisd(0.7, Vector3d(0.2, 0.3, 1).normalized()).toRotationMatrix();
  g.translation() = Vector3d(0.4, -1.1, 0.3);
  ball.move(g * at(1.2, 0.1, 0.0));
  slab.move(g * at(1.6, -0.2, 0.1));
  scene.sync();
  cam.set_pose(g * pose);
  cam.capture(scene, b);
  REQUIRE(a.size() == b.size());
  REQUIRE(a.size() > 6 * 50);
  const auto pa = points_of(a), pb = points_of(b);
  double worst = 0;
  for (std::size_t i = 0; i < pa.size(); ++i) worst = std::max(worst, (g * pa[i] - pb[i]).norm());
  CHECK(worst < 1e-5);
}

TEST_CASE("a camera mounted on a body moves with it; threads do not change the frame") {
  Thing wall(std::make_shared<dart::dynamics::BoxShape>(Vector3d(0.2, 40, 40)), at(2.1, 0, 0), {1, 1, 1});
  Thing carrier(std::make_shared<dart::dynamics::SphereShape>(0.01), at(0, 0, 0), {0, 0, 0});
  SensingScene scene;
  scene.add(wall.skel);
  scene.sync();
  RayCastCamera cam(small(), look_at({0, 0, 0}, {1, 0, 0}), carrier.body);
  carrier.move(at(0.5, 0.2, -0.1));
  CHECK((cam.world_pose().translation() - Vector3d(0.5, 0.2, -0.1)).norm() < 1e-12);
  const auto depth = cam.depth(scene);
  for (double z : depth) CHECK(std::abs(z - 1.5) < 1e-6);
  std::vector<float> one, two;
  cam.capture(scene, one, 1);
  cam.capture(scene, two, 2);
  CHECK(one == two);
}

TEST_CASE("bad camera settings are refused") {
  Intrinsics k = small();
  k.width = 0;
  CHECK_THROWS_AS(RayCastCamera(k, Isometry3d::Identity()), pprl::InvalidArgument);
  k = small();
  k.fov_y = 3.5;
  CHECK_THROWS_AS(RayCastCamera(k, Isometry3d::Identity()), pprl::InvalidArgument);
  CHECK_THROWS_AS(look_at({0, 0, 0}, {0, 0, 1}), pprl::InvalidArgument);  // looking along up
}

TEST_CASE("the tasks: observations, determinism, time limits and bad input") {
  for (Task t : {Task::reach, Task::push, Task::open_drawer}) {
    CAPTURE(task_name(t));
    EnvOptions o;
    o.task = t;
    o.camera_width = o.camera_height = 32;
    DartEnv env(o), twin(o);
    const auto a = env.reset(11), b = twin.reset(11);
    CHECK(a.cloud.values() == b.cloud.values());
    CHECK(a.state == b.state);
    const auto n = a.cloud.size();
    CHECK(n > 8);
    CHECK(n <= o.max_points + (t == Task::open_drawer ? 0 : o.target_points));
    for (float v : a.cloud.values()) CHECK(std::isfinite(v));
    for (float v : a.state) CHECK(std::isfinite(v));
    if (t != Task::open_drawer) {  // the target points come last, in their own green
      for (int i = 0; i < o.target_points; ++i) {
        const float* p = a.cloud.point(n - 1 - i);
        CHECK(p[3] == doctest::Approx(0.1f));
        CHECK(p[4] == doctest::Approx(1.0f));
      }
    }
    const std::array<float, kJoints> act{0.5f, -0.3f, 0.2f, 0.8f};
    const int limit = task_spec(t).time_limit;
    pprl::rl::StepResult<DartEnv::Obs> r, s;
    for (int i = 0; i < limit; ++i) {
      r = env.step(act);
      s = twin.step(act);
      CHECK(r.reward == s.reward);
      if (r.terminated) break;
      CHECK(r.truncated == (i + 1 == limit));
    }
    CHECK(r.observation.cloud.values() == s.observation.cloud.values());
    CHECK(env.steps() > 0);
    CHECK(r.success == env.success());  // what step reports is the state's own test (the values: see below)
    CHECK(r.terminated == r.success);
    // a second episode in the same environment rebuilds the world (the old shapes leave the sensing scene first)
    const auto again = env.reset(11);
    CHECK(again.cloud.values() == a.cloud.values());
    CHECK(env.step(act).observation.cloud.size() > 8);
    const std::array<float, 2> bad{0, 0};
    CHECK_THROWS_AS(env.step(bad), pprl::ShapeError);
    const std::array<float, kJoints> nan{0, std::nanf(""), 0, 0};
    CHECK_THROWS_AS(env.step(nan), pprl::InvalidArgument);
  }
  EnvOptions o;
  o.max_points = 2;
  CHECK_THROWS_AS(DartEnv{o}, pprl::InvalidArgument);
  CHECK_THROWS_AS(parse_task("fly"), pprl::InvalidArgument);
}

// The success tests and rewards on states placed by hand, against values worked out here from the task's
// definition (README, "Robot tasks in DART"): reach succeeds within 3 cm of the target, reward -distance / 0.1;
// push succeeds with the box's centre within 5 cm of the goal on the floor (horizontal distance), reward
// -0.5 |tip - box| / 0.1 - |box - goal|_xy / 0.1; open_drawer succeeds once the drawer is out by half its travel,
// reward -0.5 |tip - handle| / 0.1 - 5 (1 - opening).
namespace {
DartEnv::Vec3 plus(const DartEnv::Vec3& a, const DartEnv::Vec3& b, double s = 1.0) {
  return {a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2]};
}
double dist(const DartEnv::Vec3& a, const DartEnv::Vec3& b) {
  return std::sqrt((a[0] - b[0]) * (a[0] - b[0]) + (a[1] - b[1]) * (a[1] - b[1]) + (a[2] - b[2]) * (a[2] - b[2]));
}
EnvOptions small(Task t) {
  EnvOptions o;
  o.task = t;
  o.camera_width = o.camera_height = 16;
  return o;
}
}  // namespace

TEST_CASE("reach: success within 3 cm of the target, and the reward is -distance / 0.1") {
  DartEnv env(small(Task::reach));
  env.reset(21);
  const auto tip = env.fingertip();
  const DartEnv::Vec3 u{1.0 / 3, -2.0 / 3, 2.0 / 3};  // a unit direction
  env.set_target(plus(tip, u, 0.029));
  CHECK(env.success());
  CHECK(env.reward() == doctest::Approx(-0.29).epsilon(1e-9));
  env.set_target(plus(tip, u, 0.031));
  CHECK_FALSE(env.success());
  CHECK(env.reward() == doctest::Approx(-0.31).epsilon(1e-9));
  env.set_target(plus(tip, {0, 0, 1}, 0.25));
  CHECK_FALSE(env.success());
  CHECK(env.reward() == doctest::Approx(-2.5).epsilon(1e-9));
  // the arm, not the target, moved: joint positions set by hand move the fingertip the reward sees
  auto q = env.joint_positions();
  q[0] += 0.3;
  env.set_joint_positions(q);
  CHECK(dist(env.fingertip(), tip) > 0.05);
  CHECK(env.reward() == doctest::Approx(-dist(env.fingertip(), env.target()) / 0.1).epsilon(1e-9));
  CHECK_THROWS_AS(env.set_box_position({0.3, 0, 0.1}), pprl::InvalidArgument);
  CHECK_THROWS_AS(env.set_drawer_opening(0.5), pprl::InvalidArgument);
  CHECK_THROWS_AS(env.set_target({0.3, std::nan(""), 0.1}), pprl::InvalidArgument);
}

TEST_CASE("push: success with the box within 5 cm of the goal (on the floor), and the shaped reward") {
  DartEnv env(small(Task::push));
  env.reset(22);
  const auto goal = env.target();
  CHECK(goal[2] == 0.0);
  const double z = env.box_position()[2];
  const double c = 0.6, s = 0.8;  // a horizontal unit direction
  for (const auto& [r, succeeds] : {std::pair{0.049, true}, std::pair{0.051, false}, std::pair{0.0, true},
                                    std::pair{0.2, false}}) {
    CAPTURE(r);
    const DartEnv::Vec3 box{goal[0] + r * c, goal[1] + r * s, z};
    env.set_box_position(box);
    const auto at = env.box_position();
    CHECK(dist(at, box) < 1e-12);
    CHECK(env.success() == succeeds);
    const double expected = -0.5 * dist(env.fingertip(), box) / 0.1 - r / 0.1;
    CHECK(env.reward() == doctest::Approx(expected).epsilon(1e-9));
  }
  CHECK_THROWS_AS(env.set_drawer_opening(0.5), pprl::InvalidArgument);
}

TEST_CASE("open_drawer: success once the drawer is out by half its travel, and the shaped reward") {
  DartEnv env(small(Task::open_drawer));
  env.reset(23);
  const double travel = env.drawer_travel();
  CHECK(travel >= 0.18);
  CHECK(travel <= 0.24);
  CHECK_FALSE(env.success());  // closed at the start
  env.set_drawer_opening(0.49);
  const auto h49 = env.handle_point();
  CHECK_FALSE(env.success());
  CHECK(env.reward() == doctest::Approx(-0.5 * dist(env.fingertip(), h49) / 0.1 - 5.0 * 0.51).epsilon(1e-9));
  env.set_drawer_opening(0.51);
  const auto h51 = env.handle_point();
  CHECK(env.success());
  CHECK(env.reward() == doctest::Approx(-0.5 * dist(env.fingertip(), h51) / 0.1 - 5.0 * 0.49).epsilon(1e-9));
  // the drawer slides out along -x (towards the arm) by 2 % of its travel between the two
  CHECK(h51[0] - h49[0] == doctest::Approx(-0.02 * travel).epsilon(1e-6));
  CHECK(std::abs(h51[1] - h49[1]) < 1e-9);
  CHECK(std::abs(h51[2] - h49[2]) < 1e-9);
  env.set_drawer_opening(1.0);
  CHECK(env.reward() == doctest::Approx(-0.5 * dist(env.fingertip(), env.handle_point()) / 0.1).epsilon(1e-9));
  CHECK_THROWS_AS(env.set_drawer_opening(1.01), pprl::InvalidArgument);
  CHECK_THROWS_AS(env.set_box_position({0.3, 0, 0.1}), pprl::InvalidArgument);
}

TEST_CASE("reach: held-out targets come from cells never trained on") {
  // the cells by hand: x [0.25, 0.5] in 4, y [-0.25, 0.25] in 4, z [0.05, 0.4] in 3
  CHECK(reach_target_cell({0.26, -0.24, 0.06}) == std::array<int, 3>{0, 0, 0});
  CHECK(reach_target_cell({0.49, 0.24, 0.39}) == std::array<int, 3>{3, 3, 2});
  CHECK(reach_target_cell({0.32, 0.01, 0.17}) == std::array<int, 3>{1, 2, 1});
  CHECK(reach_target_cell({0.2, 0.0, 0.2}) == std::array<int, 3>{-1, -1, -1});
  CHECK(reach_cell_is_training({0, 0, 0}));
  CHECK_FALSE(reach_cell_is_training({1, 0, 0}));
  for (Geometry g : {Geometry::train, Geometry::held_out}) {
    CAPTURE(g == Geometry::train);
    EnvOptions o = small(Task::reach);
    o.geometry = g;
    DartEnv env(o);
    std::set<std::array<int, 3>> cells;
    for (std::uint64_t seed = 0; seed < 400; ++seed) {
      env.reset(seed);
      const auto c = reach_target_cell(env.target());
      REQUIRE(c[0] >= 0);
      CHECK(reach_cell_is_training(c) == (g == Geometry::train));
      cells.insert(c);
    }
    CHECK(cells.size() == 24);  // every cell of its colour is drawn
  }
}

TEST_CASE("learning-curve axes: 1-2-5 ticks whose labels all differ, covering the data") {
  for (const auto& [lo, hi] : {std::pair{-5.2, -3.9}, std::pair{-4.04, -4.01}, std::pair{0.0, 10000.0},
                               std::pair{-613.0, -2.5}, std::pair{3.0, 3.0}, std::pair{0.001, 0.0013}}) {
    CAPTURE(lo);
    CAPTURE(hi);
    const auto t = detail::nice_ticks(lo, hi, 6);
    REQUIRE(t.values.size() >= 2);
    CHECK(t.lo <= lo + 1e-12);
    CHECK(t.hi >= hi - 1e-12);
    std::set<std::string> labels;
    for (double v : t.values) labels.insert(t.label(v));
    CHECK(labels.size() == t.values.size());
  }
  const auto t = detail::nice_ticks(-5.2, -3.9, 6);  // what the main job's return axis once read as -4 -4 -4 -5 -5
  // (hi - lo) / 5 = 0.26 rounds up to a step of 0.5: -5.5, -5.0, -4.5, -4.0, -3.5
  CHECK(t.values.size() == 5);
  CHECK(t.label(t.values.front()) == "-5.5");
  CHECK(t.label(t.values[1]) == "-5.0");
  CHECK(t.label(t.values.back()) == "-3.5");
}

TEST_CASE("the learning curve: every evaluation drawn, with its bands and the training returns") {
  const auto dir = std::filesystem::temp_directory_path() / ("pprl_curve_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  {
    // written as the trainer writes them (the columns' table of pprl/rl/logs.hpp)
    std::ofstream e(dir / "eval.csv");
    e << pprl::rl::csv_header<pprl::rl::EvalRow>();
    for (int i = 1; i <= 10; ++i)
      e << pprl::rl::csv_line(pprl::rl::EvalRow{i * 1000, 0, 0, -5.0 + 0.1 * i, -5.5 + 0.1 * i, -4.5 + 0.1 * i, 0.1 * i, 20, 0.05 * i,
                                    std::min(1.0, 0.15 * i)});
    std::ofstream l(dir / "losses.csv");
    l << pprl::rl::csv_header<pprl::rl::LossRow>();
    for (int i = 1; i <= 10; ++i) {
      pprl::rl::LossRow row;
      row.env_steps = i * 1000;
      row.recent_return = -6.0 + 0.2 * i;
      row.steps_per_second = 30;
      l << pprl::rl::csv_line(row);
    }
  }
  REQUIRE(write_learning_curve(dir / "eval.csv", dir / "curve.svg", "test", dir / "losses.csv"));
  std::ifstream f(dir / "curve.svg");
  const std::string svg((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  auto count = [&](const std::string& what) {
    std::size_t n = 0;
    for (auto p = svg.find(what); p != std::string::npos; p = svg.find(what, p + 1)) ++n;
    return n;
  };
  CHECK(count("<circle") == 20);   // ten evaluations, success and return
  CHECK(count("<polygon") == 2);   // the two bands
  CHECK(count("stroke-dasharray") == 1);  // the training returns
  CHECK(svg.find("training episodes") != std::string::npos);
  std::filesystem::remove_all(dir);
  CHECK_FALSE(write_learning_curve(dir / "missing.csv", dir / "curve.svg", "none"));
}

TEST_CASE("the arm moves as commanded and held-out geometry differs from training geometry") {
  EnvOptions o;
  o.task = Task::open_drawer;
  o.camera_width = o.camera_height = 24;
  DartEnv env(o);
  auto first = env.reset(3);
  const std::array<float, kJoints> turn{1, 0, 0, 0};
  const auto r = env.step(turn);
  // one control step of 0.1 s at full speed turns the turret by 0.15 rad (state is q / pi)
  CHECK(r.observation.state[0] - first.state[0] == doctest::Approx(0.15 / M_PI).epsilon(0.02));
  CHECK(env.progress() == doctest::Approx(0.0).epsilon(1e-6));  // the drawer starts closed
  o.geometry = Geometry::held_out;
  DartEnv other(o);
  const auto h = other.reset(3);
  CHECK(h.cloud.values() != first.cloud.values());
}

TEST_CASE("contacts and joint limits hold: the fingertip stays above the floor, the drawer within its travel") {
  for (Task t : {Task::push, Task::open_drawer}) {
    CAPTURE(task_name(t));
    EnvOptions o;
    o.task = t;
    o.geometry = Geometry::held_out;
    o.camera_width = o.camera_height = 16;
    DartEnv env(o);
    pprl::Rng rng(5);
    for (int episode = 0; episode < 3; ++episode) {
      env.reset(5000000 + static_cast<std::uint64_t>(episode));
      for (int i = 0; i < 100; ++i) {
        std::array<float, kJoints> a{};
        for (auto& x : a) x = static_cast<float>(rng.uniform(-1, 1));
        // pressing down and forward half the time drives the arm into the floor and the cabinet
        if (i % 2) a = {static_cast<float>(rng.uniform(-1, 1)), 1.0f, 1.0f, 1.0f};
        const auto r = env.step(a);
        CHECK(r.observation.state[2 * kJoints + 2] > -0.01f);  // fingertip centre height above the base (m)
        CHECK(std::isfinite(r.reward));
        if (t == Task::open_drawer) {
          CHECK(env.progress() >= -1e-3);
          CHECK(env.progress() <= 1.0 + 1e-3);
        } else {
          CHECK(env.progress() < 2.0);  // the box stays on the floor near the arm
        }
        if (r.terminated || r.truncated) break;
      }
    }
  }
}

TEST_CASE("the PNG writer: a file libpng reads back to the same pixels; PLY: header and vertices") {
  using namespace pprl::dart_env;
  const int w = 300, h = 250;
  std::vector<unsigned char> rgb(static_cast<std::size_t>(w) * h * 3);
  for (std::size_t i = 0; i < rgb.size(); ++i) rgb[i] = static_cast<unsigned char>((i * 7 + i / 3) & 0xFF);
  const auto path = std::filesystem::temp_directory_path() / ("pprl_test_picture_" + std::to_string(::getpid()) + ".png");
  write_png(path, w, h, rgb);
  {
    std::ifstream f(path, std::ios::binary);
    const std::vector<unsigned char> png((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
    const unsigned char signature[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
    REQUIRE(png.size() > 8);
    CHECK(std::equal(png.begin(), png.begin() + 8, signature));
  }
  png_image image{};
  image.version = PNG_IMAGE_VERSION;
  REQUIRE(png_image_begin_read_from_file(&image, path.c_str()) != 0);
  CHECK(image.width == std::uint32_t(w));
  CHECK(image.height == std::uint32_t(h));
  image.format = PNG_FORMAT_RGB;
  std::vector<unsigned char> back(PNG_IMAGE_SIZE(image));
  REQUIRE(png_image_finish_read(&image, nullptr, back.data(), 0, nullptr) != 0);
  CHECK(back == rgb);
  std::filesystem::remove(path);
  CHECK_THROWS_AS(write_png(path, w, h, std::vector<unsigned char>(5)), pprl::InvalidArgument);
  CHECK_THROWS_AS(write_png("/nonexistent-dir/x.png", w, h, rgb), pprl::IoError);

  const float pts[12] = {0.5f, -1.0f, 2.0f, 1.0f, 0.0f, 0.5f, 0, 0, 0, 0.2f, 0.4f, 0.6f};
  const auto ply = std::filesystem::temp_directory_path() / "pprl_test_cloud.ply";
  write_ply(ply, pts, 2);
  std::ifstream in(ply);
  std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  CHECK(text.find("element vertex 2\n") != std::string::npos);
  CHECK(text.find("end_header\n0.5 -1 2 255 0 128\n0 0 0 51 102 153\n") != std::string::npos);
}

TEST_CASE("the output frame: the camera frame's cloud is the base frame's, rotated about the workspace centre") {
  EnvOptions o;
  o.camera_width = o.camera_height = 24;
  o.camera_jitter_angle = 0.05;
  DartEnv base(o);
  o.frame = Frame::camera;
  DartEnv cam(o);
  const auto a = base.reset(7), b = cam.reset(7);
  REQUIRE(a.cloud.size() == b.cloud.size());
  double worst = 0;
  bool moved = false;
  for (pprl::Index i = 0; i < a.cloud.size(); ++i) {
    const Eigen::Map<const Eigen::Vector3f> pa(a.cloud.point(i)), pb(b.cloud.point(i));
    worst = std::max(worst, static_cast<double>(std::abs(pa.norm() - pb.norm())));  // rigid about the centre
    moved = moved || (pa - pb).norm() > 1e-2f;
    CHECK(a.cloud(i, 3) == b.cloud(i, 3));
  }
  CHECK(worst < 1e-5);
  CHECK(moved);
  CHECK(a.state == b.state);
  CHECK_THROWS_AS(parse_frame("table"), pprl::InvalidArgument);
}

TEST_CASE("evaluation steps its episodes on threads with the same results as on one thread") {
  // every task, a fixed action sequence per observation (a function of the state, so that the episodes differ)
  for (const Task task : {Task::reach, Task::push, Task::open_drawer}) {
    CAPTURE(task_name(task));
    EnvOptions opt;
    opt.task = task;
    opt.camera_width = opt.camera_height = 16;
    opt.time_limit = 12;
    const std::function<DartEnv()> make = [opt] { return DartEnv(opt); };
    auto policy = [](const auto& obs, pprl::nn::Out<float> a) {
      for (Eigen::Index b = 0; b < obs.size(); ++b)
        for (int k = 0; k < kJoints; ++k) a(b, k) = std::sin(3.0f * obs.states(b, k) + static_cast<float>(k));
    };
    const int saved = omp_get_max_threads();
    omp_set_num_threads(1);
    const auto one = pprl::rl::evaluate<DartEnv>(make, 6, 11, policy);
    omp_set_num_threads(2);
    const auto two = pprl::rl::evaluate<DartEnv>(make, 6, 11, policy);
    omp_set_num_threads(saved);
    CHECK(one.returns == two.returns);
    CHECK(one.successes == two.successes);
    std::set<double> distinct(one.returns.begin(), one.returns.end());
    CHECK(distinct.size() > 1);  // the episodes differ, so a mix-up between them would show
  }
}

// ---- triangle meshes (Embree) and URDF robots ------------------------------------------------------------------
namespace {

// A pose with a generic rotation (no face or edge parallel to a pixel grid line) and a translation.
Isometry3d posed(const Vector3d& axis, double angle, const Vector3d& where) {
  Isometry3d t = Isometry3d::Identity();
  t.linear() = Eigen::AngleAxisd(angle, axis.normalized()).toRotationMatrix();
  t.translation() = where;
  return t;
}

Intrinsics frame64() {
  Intrinsics k;
  k.width = k.height = 64;
  k.fov_y = 1.0;
  k.max_depth = 3.0;
  return k;
}

// Distance from p to the triangle abc.
double point_triangle(const Vector3d& p, const Vector3d& a, const Vector3d& b, const Vector3d& c) {
  const Vector3d n = (b - a).cross(c - a);
  if (n.squaredNorm() == 0) return std::min({(p - a).norm(), (p - b).norm(), (p - c).norm()});
  // inside the prism over the triangle: the distance to its plane
  const Vector3d q = p - n.dot(p - a) / n.squaredNorm() * n;
  const bool inside = n.dot((b - a).cross(q - a)) >= 0 && n.dot((c - b).cross(q - b)) >= 0 &&
                      n.dot((a - c).cross(q - c)) >= 0;
  if (inside) return (p - q).norm();
  auto seg = [&](const Vector3d& u, const Vector3d& v) {
    const double s = std::clamp((p - u).dot(v - u) / (v - u).squaredNorm(), 0.0, 1.0);
    return (p - (u + s * (v - u))).norm();
  };
  return std::min({seg(a, b), seg(b, c), seg(c, a)});
}

// Distance from p (world) to the triangles of a MeshShape's assimp scene (root node's transform: identity) on
// a shape frame.
double distance_to_mesh(const Vector3d& p, const dart::dynamics::ShapeFrame& frame) {
  const auto* mesh = dynamic_cast<const dart::dynamics::MeshShape*>(frame.getShape().get());
  REQUIRE(mesh != nullptr);
  const Vector3d local = frame.getWorldTransform().inverse() * p;
  const aiScene* ai = mesh->getMesh();
  double best = 1e300;
  for (unsigned m = 0; m < ai->mNumMeshes; ++m) {
    const aiMesh* am = ai->mMeshes[m];
    auto vertex = [&](unsigned i) -> Vector3d {
      const aiVector3D& v = am->mVertices[i];
      return Vector3d(v.x, v.y, v.z).cwiseProduct(mesh->getScale());
    };
    for (unsigned f = 0; f < am->mNumFaces; ++f) {
      const aiFace& face = am->mFaces[f];
      if (face.mNumIndices != 3) continue;
      best = std::min(best, point_triangle(local, vertex(face.mIndices[0]), vertex(face.mIndices[1]),
                                           vertex(face.mIndices[2])));
    }
  }
  return best;
}

// Compares the depth images of two scenes: the pixels hit in both, and the largest depth difference over them.
struct DepthComparison {
  int hit_a = 0, hit_b = 0, mismatched = 0;
  double worst = 0;
};
DepthComparison compare_depths(const std::vector<double>& a, const std::vector<double>& b) {
  REQUIRE(a.size() == b.size());
  DepthComparison c;
  for (std::size_t i = 0; i < a.size(); ++i) {
    c.hit_a += a[i] > 0;
    c.hit_b += b[i] > 0;
    if ((a[i] > 0) != (b[i] > 0)) ++c.mismatched;
    if (a[i] > 0 && b[i] > 0) c.worst = std::max(c.worst, std::abs(a[i] - b[i]));
  }
  return c;
}

}  // namespace

TEST_CASE("camera: a box as a mesh (12 triangles) and as a BoxShape give the same depths over a 64x64 frame") {
  const Intrinsics k = frame64();
  const Isometry3d cam_pose = look_at({0, 0, 0.4}, {1, 0, 0});
  const RayCastCamera cam(k, cam_pose);
  struct Case {
    Vector3d size;
    Isometry3d pose;
  };
  // table-like boxes of 0.5 - 1 m about 1 m away, at generic orientations
  const Case cases[] = {
      {{0.8, 0.6, 0.5}, posed({0.3, -0.5, 1.0}, 0.7, {1.1, 0.05, 0.3})},
      {{1.0, 0.5, 0.05}, posed({0.1, 1.0, 0.2}, 0.6, {0.8, -0.1, 0.2})},
      {{0.55, 0.9, 0.7}, posed({-0.6, 0.2, 0.4}, 2.1, {1.3, 0.2, 0.45})},
  };
  for (const auto& c : cases) {
    CAPTURE(c.size.transpose());
    const Vector3d rgb(0.2, 0.5, 0.8);
    Thing prim(std::make_shared<dart::dynamics::BoxShape>(c.size), c.pose, rgb);
    Thing mesh(mesh_shape(box_mesh(c.size)), c.pose, rgb);
    SensingScene a, b;
    a.add(prim.skel);
    b.add(mesh.skel);
    a.sync();
    b.sync();
    CHECK(b.mesh_triangles() == 12u);
    CHECK(a.mesh_triangles() == 0u);
    const auto da = cam.depth(a), db = cam.depth(b);
    const auto cmp = compare_depths(da, db);
    MESSAGE("box " << c.size.transpose() << ": " << cmp.hit_a << " pixels hit, depths differ by at most "
                   << cmp.worst << " m");
    CHECK(cmp.hit_a > 400);
    CHECK(cmp.hit_a < 64 * 64);  // the silhouette is in the frame
    CHECK(cmp.mismatched == 0);  // the same pixels
    CHECK(cmp.worst < 1e-5);     // the requirement
    // Tighter: with the depth recomputed in double from the hit triangle's plane, what is left is assimp's float
    // rounding of the vertices (at most 7e-7 m here, on faces seen at grazing angles); Embree's float depth alone
    // is off by up to 8e-6 m on the third box.
    CHECK(cmp.worst < 2e-6);
    // the cloud: the same points and colours; and threads give the same frame
    std::vector<float> ca, cb, cb2;
    cam.capture(a, ca);
    cam.capture(b, cb);
    cam.capture(b, cb2, 2);
    REQUIRE(ca.size() == cb.size());
    double worst = 0;
    for (std::size_t i = 0; i < ca.size(); ++i) worst = std::max(worst, static_cast<double>(std::abs(ca[i] - cb[i])));
    CHECK(worst < 1e-5);
    CHECK(cb == cb2);
  }
}

TEST_CASE("camera: a scaled mesh moved between frames is seen where it is now") {
  const RayCastCamera cam(frame64(), look_at({0, 0, 0}, {1, 0, 0}));
  // a box mesh of unit size drawn at a non-uniform scale, against the BoxShape of the scaled size
  const Vector3d size(0.3, 0.5, 0.2);
  Thing mesh(mesh_shape(box_mesh(Vector3d::Ones()), size), Isometry3d::Identity(), {0.9, 0.9, 0.1});
  Thing prim(std::make_shared<dart::dynamics::BoxShape>(size), Isometry3d::Identity(), {0.9, 0.9, 0.1});
  // and a sphere mesh (unit radius, 40 x 80) scaled to r = 0.15
  const double r = 0.15;
  const int stacks = 40, slices = 80;
  Thing ball(mesh_shape(sphere_mesh(1.0, stacks, slices), Vector3d::Constant(r)), Isometry3d::Identity(),
             {0.1, 0.9, 0.1});
  SensingScene meshes, prims;
  meshes.add(mesh.skel);
  meshes.add(ball.skel);
  prims.add(prim.skel);
  const Isometry3d box_at[] = {posed({1, 1, 0}, 0.4, {1.2, 0.25, 0.05}), posed({0.2, 0.1, 1}, 1.3, {1.0, -0.1, -0.2}),
                               posed({1, 0, 0.3}, -0.8, {1.6, 0.3, 0.2})};
  const Vector3d ball_at[] = {{1.1, -0.3, 0.0}, {1.3, 0.3, 0.25}, {0.9, -0.2, -0.25}};
  // the flat triangles lie between the sphere and the sphere of radius r cos(the largest half-angle of an edge)
  const double inner = r * std::cos(M_PI / std::min(stacks, slices / 2));
  std::vector<double> previous;
  for (int f = 0; f < 3; ++f) {
    CAPTURE(f);
    mesh.move(box_at[f]);
    prim.move(box_at[f]);
    ball.move(at(ball_at[f].x(), ball_at[f].y(), ball_at[f].z()));
    meshes.sync();
    prims.sync();
    // the box: where the primitive is, to 1e-5, in every pixel the ball does not cover
    const auto dm = cam.depth(meshes), dp = cam.depth(prims);
    int box_pixels = 0, ball_points = 0, off = 0, bad_box = 0;
    double worst = 0;
    for (int v = 0; v < 64; ++v)
      for (int u = 0; u < 64; ++u) {
        const std::size_t i = static_cast<std::size_t>(v * 64 + u);
        // the ray of this pixel, to find out what the mesh scene hit
        const Isometry3d t = cam.world_pose();
        const Vector3d dir = t.linear() * Vector3d((u + 0.5 - 32) / cam.intrinsics().focal(),
                                                   (v + 0.5 - 32) / cam.intrinsics().focal(), 1.0);
        SensingScene::Hit hit;
        const bool ok = meshes.cast(t.translation(), t.translation() + 3.0 * dir, hit);
        CHECK(ok == (dm[i] > 0));  // one ray (rtcIntersect1) as in the frame (streams of a row)
        if (ok) CHECK(std::abs(hit.fraction * 3.0 - dm[i]) < 1e-9);
        if (!ok) {
          if (dp[i] > 0) ++bad_box;  // the box was there and nothing was seen
          continue;
        }
        if (hit.frame == ball.body->getShapeNode(0)) {
          ++ball_points;
          const double d = (hit.point - ball_at[f]).norm();
          if (d > r + 1e-9 || d < inner - 1e-9) ++off;
          if (dp[i] > 0 && dp[i] < dm[i] - 1e-9) ++bad_box;  // the box in front, but the ball was seen
        } else {
          ++box_pixels;
          CHECK(hit.frame == mesh.body->getShapeNode(0));
          if (dp[i] == 0) ++bad_box;
          else worst = std::max(worst, std::abs(dm[i] - dp[i]));
        }
      }
    CHECK(box_pixels > 100);
    CHECK(ball_points > 50);
    CHECK(off == 0);
    CHECK(bad_box == 0);
    CHECK(worst < 1e-5);
    CHECK(dm != previous);
    previous = dm;
  }
}

TEST_CASE("camera: a mesh and a primitive overlapping: the nearer surface is seen, with its colour") {
  const Intrinsics k = frame64();
  const RayCastCamera cam(k, look_at({0, 0, 0.1}, {1, 0, 0}));
  const Vector3d wall_rgb(0.8, 0.8, 0.8), ball_rgb(0.9, 0.1, 0.1);
  const Vector3d size(0.1, 1.2, 1.2);
  const Isometry3d wall_pose = posed({0, 0, 1}, 0.3, {1.2, 0, 0});
  const double r = 0.35;
  // a ball half sunk into a wall, both ways round: mesh wall + primitive ball, primitive wall + mesh box ball
  for (const bool mesh_wall : {true, false}) {
    CAPTURE(mesh_wall);
    Thing wall(mesh_wall ? dart::dynamics::ShapePtr(mesh_shape(box_mesh(size)))
                         : dart::dynamics::ShapePtr(std::make_shared<dart::dynamics::BoxShape>(size)),
               wall_pose, wall_rgb);
    // the ball's stand-in when it is the mesh: a cube of side 2r, the reference a BoxShape of the same
    const Vector3d cube = Vector3d::Constant(2 * r);
    Thing ball(mesh_wall ? dart::dynamics::ShapePtr(std::make_shared<dart::dynamics::SphereShape>(r))
                         : dart::dynamics::ShapePtr(mesh_shape(box_mesh(cube))),
               posed({1, 2, 3}, 0.5, {1.15, 0.1, 0.05}), ball_rgb);
    Thing wall_ref(std::make_shared<dart::dynamics::BoxShape>(size), wall_pose, wall_rgb);
    Thing ball_ref(mesh_wall ? dart::dynamics::ShapePtr(std::make_shared<dart::dynamics::SphereShape>(r))
                             : dart::dynamics::ShapePtr(std::make_shared<dart::dynamics::BoxShape>(cube)),
                   posed({1, 2, 3}, 0.5, {1.15, 0.1, 0.05}), ball_rgb);
    SensingScene mixed, ref;
    mixed.add(wall.skel);
    mixed.add(ball.skel);
    ref.add(wall_ref.skel);
    ref.add(ball_ref.skel);
    mixed.sync();
    ref.sync();
    CHECK(mixed.mesh_triangles() == 12u);
    std::vector<float> a, b;
    REQUIRE(cam.capture(mixed, a) == cam.capture(ref, b));
    REQUIRE(a.size() == b.size());
    int walls = 0, balls = 0, colour_mismatch = 0;
    double worst = 0;
    for (std::size_t i = 0; i < a.size(); i += 6) {
      for (int c = 0; c < 3; ++c) worst = std::max(worst, static_cast<double>(std::abs(a[i + c] - b[i + c])));
      const Eigen::Vector3f ca(a[i + 3], a[i + 4], a[i + 5]), cb(b[i + 3], b[i + 4], b[i + 5]);
      if (ca != cb) ++colour_mismatch;
      if ((ca - ball_rgb.cast<float>()).norm() < 1e-6f) ++balls;
      else if ((ca - wall_rgb.cast<float>()).norm() < 1e-6f) ++walls;
    }
    CHECK(walls > 500);
    CHECK(balls > 200);
    CHECK(colour_mismatch == 0);
    CHECK(worst < 1e-5);
  }
}

TEST_CASE("camera: meshes through Bullet (the old path) and through Embree agree to Bullet's precision") {
  const RayCastCamera cam(small(32, 24, 0.9), look_at({0, 0, 0}, {1, 0, 0}));
  Thing box(mesh_shape(box_mesh({0.6, 0.5, 0.4})), posed({0.3, -0.5, 1.0}, 0.7, {1.1, 0.05, 0.0}), {1, 1, 1});
  SensingScene embree, bullet(SensingScene::MeshBackend::bullet);
  embree.add(box.skel);
  bullet.add(box.skel);
  embree.sync();
  bullet.sync();
  CHECK(embree.mesh_triangles() == 12u);
  CHECK(bullet.mesh_triangles() == 0u);
  const auto cmp = compare_depths(cam.depth(embree), cam.depth(bullet));
  CHECK(cmp.hit_a > 100);
  CHECK(cmp.mismatched <= 2);  // grazing rays at the silhouette
  CHECK(cmp.worst < 5e-3);     // Bullet in single precision
}

TEST_CASE("camera: a URDF robot (Barrett WAM) loads with its root fixed, and the camera sees its mesh links") {
  const auto wam = find_wam();
  REQUIRE_MESSAGE(wam.has_value(), "the WAM URDF of DART's data (Debian dart-doc) is not installed");
  const auto skel = load_urdf(wam->urdf, wam->packages);
  REQUIRE(skel != nullptr);
  CHECK(skel->getNumDofs() == 7u);
  CHECK(skel->getRootJoint()->getType() == dart::dynamics::WeldJoint::getStaticType());
  // a table below it and a box beside it, as primitives
  Thing table(std::make_shared<dart::dynamics::BoxShape>(Vector3d(1.2, 1.0, 0.05)), at(0.4, 0.1, -0.025),
              {0.6, 0.5, 0.4});
  SensingScene scene;
  scene.add(skel, SensingScene::Geometry::visual);
  scene.add(table.skel);
  scene.sync();
  CHECK(scene.mesh_triangles() > 5000u);  // the Collada visual meshes
  const RayCastCamera cam(frame64(), look_at({1.1, 0.85, 0.85}, {0.22, 0.14, 0.6}));
  for (int pose = 0; pose < 2; ++pose) {
    CAPTURE(pose);
    if (pose == 1) {  // bend the arm: sync must see the links' new transforms
      Eigen::VectorXd q = Eigen::VectorXd::Zero(7);
      q << 0.6, -0.8, 0.3, 1.4, -0.5, 0.7, 0.2;
      skel->setPositions(q);
      scene.sync();
    }
    std::map<std::string, int> seen;
    int off = 0, table_hits = 0;
    const Isometry3d t = cam.world_pose();
    for (int v = 0; v < 64; v += 2)
      for (int u = 0; u < 64; u += 2) {
        const Vector3d dir = t.linear() * Vector3d((u + 0.5 - 32) / cam.intrinsics().focal(),
                                                   (v + 0.5 - 32) / cam.intrinsics().focal(), 1.0);
        SensingScene::Hit hit;
        if (!scene.cast(t.translation(), t.translation() + 3.0 * dir, hit)) continue;
        const auto* node = dynamic_cast<const dart::dynamics::ShapeNode*>(hit.frame);
        REQUIRE(node != nullptr);
        if (node->getSkeleton() != skel) {
          ++table_hits;
          continue;
        }
        ++seen[node->getBodyNodePtr()->getName()];
        const double dist_to_link = distance_to_mesh(hit.point, *hit.frame);
        if (dist_to_link > 1e-6) ++off;  // the point lies on the link's surface
        CHECK((hit.rgb - Eigen::Vector3f(0.792157f, 0.819608f, 0.933333f)).norm() < 1e-5f);  // the URDF material
      }
    int arm = 0;
    for (const auto& [name, n] : seen) arm += n;
    MESSAGE("pose " << pose << ": " << arm << " of 1024 sampled rays on " << seen.size() << " links, " << table_hits
                    << " on the table");
    CHECK(seen.size() >= 5);
    CHECK(arm > 100);
    CHECK(table_hits > 50);
    CHECK(off == 0);
  }
  // the collision geometry instead: the URDF's coarse hulls
  SensingScene coarse;
  coarse.add(skel);
  coarse.sync();
  CHECK(coarse.mesh_triangles() > 100u);
  CHECK(coarse.mesh_triangles() < 1000u);
  // failures name the file
  const auto missing = std::filesystem::temp_directory_path() / "pprl_no_such_robot.urdf";
  CHECK_THROWS_WITH_AS(load_urdf(missing), doctest::Contains("pprl_no_such_robot.urdf"), pprl::IoError);
  const auto broken = std::filesystem::temp_directory_path() / ("pprl_broken_" + std::to_string(::getpid()) + ".urdf");
  std::ofstream(broken) << "<robot name=\"x\"><link name=\"a\"><visual><geometry><mesh "
                           "filename=\"package://nowhere/a.stl\"/></geometry></visual></link></robot>\n";
  const std::string broken_name = broken.filename().string();
  CHECK_THROWS_WITH_AS(load_urdf(broken), doctest::Contains(broken_name.c_str()), pprl::IoError);
  std::filesystem::remove(broken);
}

// ---- the task plug-ins: the registry, and each task's scripted solver ----------------------------------------------

TEST_CASE("tasks: the registry names the tasks, in the Task enum's order, with their constants") {
  const auto& infos = task_infos();
  REQUIRE(infos.size() >= 3);
  CHECK(infos[0].name == "reach");
  CHECK(infos[1].name == "push");
  CHECK(infos[2].name == "open_drawer");
  CHECK(parse_task("reach") == Task::reach);
  CHECK(parse_task("push") == Task::push);
  CHECK(parse_task("open_drawer") == Task::open_drawer);
  CHECK(parse_task("drawer") == Task::open_drawer);
  for (std::size_t i = 0; i < infos.size(); ++i) {
    const auto t = static_cast<Task>(static_cast<int>(i));
    CHECK(parse_task(infos[i].name) == t);
    CHECK(std::string(task_name(t)) == infos[i].name);
    CHECK(task_info(t).spec.time_limit > 0);
  }
  // the constants the tasks had before they were plug-ins
  CHECK(task_spec(Task::reach).time_limit == 50);
  CHECK(task_spec(Task::reach).discount == 0.95);
  CHECK(task_spec(Task::reach).success_threshold == 0.03);
  CHECK(task_spec(Task::push).time_limit == 100);
  CHECK(task_spec(Task::push).discount == 0.97);
  CHECK(task_spec(Task::push).success_threshold == 0.05);
  CHECK(task_spec(Task::open_drawer).time_limit == 100);
  CHECK(task_spec(Task::open_drawer).discount == 0.97);
  CHECK(task_spec(Task::open_drawer).success_threshold == 0.5);
  CHECK(task_info(Task::open_drawer).max_points == 192);
  CHECK(task_info(Task::reach).max_points == 128);
  const auto names = task_names(true);
  CHECK(std::count(names.begin(), names.end(), "drawer") == 1);
  CHECK(std::string(task_name(static_cast<Task>(1000))) == "?");
  CHECK_THROWS_AS(task_spec(static_cast<Task>(1000)), pprl::InvalidArgument);
  EnvOptions o;
  o.task = static_cast<Task>(1000);
  CHECK_THROWS_AS(o.validate(), pprl::InvalidArgument);
  CHECK_THROWS_WITH_AS(parse_task("fly"), doctest::Contains("known: reach, push, open_drawer"), pprl::InvalidArgument);
}

namespace {

struct SolverRun {
  int episodes = 0, successes = 0, steps = 0;
};

// The scripted solver on held-out episodes (seeds first, first + 1, ...), its actions passed through `change`;
// every success is checked against the true state by the task's own definition.
template <class Change>
SolverRun run_solver(EnvOptions o, int episodes, std::uint64_t first, Change&& change) {
  o.geometry = Geometry::held_out;
  o.camera_width = o.camera_height = 16;
  DartEnv env(o);
  SolverRun run;
  for (int e = 0; e < episodes; ++e) {
    env.reset(first + static_cast<std::uint64_t>(e));
    bool succeeded = false;
    for (;;) {
      auto a = env.scripted_action();
      for (float x : a) REQUIRE((std::isfinite(x) && x >= -1.0f && x <= 1.0f));
      change(a);
      const auto r = env.step(a);
      if (r.success) {
        succeeded = true;
        // the success is the task's, end to end
        switch (o.task) {
          case Task::reach: CHECK(dist(env.fingertip(), env.target()) <= 0.03); break;
          case Task::push: {
            const auto b = env.box_position(), g = env.target();
            CHECK(std::hypot(b[0] - g[0], b[1] - g[1]) <= 0.05);
            break;
          }
          case Task::open_drawer: CHECK(env.progress() >= 0.5); break;
          default:  // reach_wam
            CHECK(std::string(task_name(o.task)) == "reach_wam");
            CHECK(dist(env.fingertip(), env.target()) <= 0.03);
            break;
        }
        CHECK(r.terminated);
      }
      if (r.terminated || r.truncated) break;
    }
    run.steps += env.steps();
    CHECK(env.steps() <= task_spec(o.task).time_limit);
    ++run.episodes;
    run.successes += succeeded ? 1 : 0;
  }
  return run;
}

void solver_case(Task t) {
  EnvOptions o;
  o.task = t;
  o.max_points = task_info(t).max_points;
  const int n = 50;
  const auto run = run_solver(o, n, 7000000, [](auto&) {});
  MESSAGE(std::string(task_name(t)) << ": the scripted solver succeeded in " << run.successes << " of " << run.episodes
                       << " held-out episodes (" << run.steps << " steps)");
  CHECK(run.successes >= (9 * n + 9) / 10);  // >= 90 %
  // the same solver with its actions negated, or held at zero, fails: the test can fail
  const auto negated = run_solver(o, 6, 7000000, [](auto& a) {
    for (auto& x : a) x = -x;
  });
  const auto zero = run_solver(o, 3, 7000000, [](auto& a) { a.fill(0.0f); });
  MESSAGE(std::string(task_name(t)) << ": negated " << negated.successes << " of " << negated.episodes << ", zero "
                       << zero.successes << " of " << zero.episodes);
  CHECK(negated.successes <= 1);
  CHECK(zero.successes == 0);
}

}  // namespace

TEST_CASE("solver: reach, the scripted solver succeeds in >= 90 % of held-out episodes") { solver_case(Task::reach); }
TEST_CASE("solver: push, the scripted solver succeeds in >= 90 % of held-out episodes") { solver_case(Task::push); }
TEST_CASE("solver: open_drawer, the scripted solver succeeds in >= 90 % of held-out episodes") {
  solver_case(Task::open_drawer);
}

TEST_CASE("solver: the solver's actions go through step() like an agent's, and reset restarts its phase") {
  EnvOptions o = small(Task::push);
  DartEnv a(o), b(o);
  a.reset(31);
  b.reset(31);
  for (int i = 0; i < 30; ++i) {
    const auto act = a.scripted_action();
    const auto ra = a.step(act), rb = b.step(act);  // b never asks its solver: the same episode
    CHECK(ra.observation.cloud.values() == rb.observation.cloud.values());
    CHECK(ra.reward == rb.reward);
  }
  // a fresh episode in a used environment: the same actions as in a new one
  DartEnv c(o);
  a.reset(32);
  c.reset(32);
  for (int i = 0; i < 5; ++i) {
    const auto x = a.scripted_action(), y = c.scripted_action();
    CHECK(x == y);
    a.step(x);
    c.step(y);
  }
  DartEnv fresh(o);
  CHECK_THROWS_AS(fresh.scripted_action(), pprl::InvalidArgument);  // before the first reset
}

TEST_CASE("tasks: a task type of one's own runs through DartEnv (the example of docs/dart-tasks.md)") {
  EnvOptions o;
  o.camera_width = o.camera_height = 32;
  o.geometry = Geometry::held_out;
  DartEnv env(o, std::make_unique<TaskModel<TouchPostTask>>());
  int successes = 0;
  for (std::uint64_t e = 0; e < 10; ++e) {
    const auto obs = env.reset(100 + e);
    CHECK(obs.cloud.size() > 8);
    for (;;) {
      const auto r = env.step(env.scripted_action());
      if (r.success) ++successes;
      if (r.terminated || r.truncated) break;
    }
    CHECK(env.steps() <= 40);  // its own time limit
  }
  CHECK(successes >= 9);
  CHECK_THROWS_WITH_AS(env.box_position(), doctest::Contains("touch_post has no box"), pprl::InvalidArgument);
  // the same task and seed: the same episode
  DartEnv a(o, std::make_unique<TaskModel<TouchPostTask>>()), b(o, std::make_unique<TaskModel<TouchPostTask>>());
  CHECK(a.reset(5).cloud.values() == b.reset(5).cloud.values());
}

TEST_CASE("solver: reach_wam, the scripted solver succeeds in >= 90 % of held-out episodes") {
  REQUIRE_MESSAGE(find_wam().has_value(), "the WAM URDF of DART's data (Debian dart-doc) is not installed");
  solver_case(parse_task("reach_wam"));
}

TEST_CASE("reach_wam: the WAM's joints 1, 2, 4 and 6 take the actions, and the camera sees its visual meshes") {
  REQUIRE_MESSAGE(find_wam().has_value(), "the WAM URDF of DART's data (Debian dart-doc) is not installed");
  CHECK(parse_task("wam") == parse_task("reach_wam"));
  CHECK(static_cast<int>(parse_task("reach_wam")) >= 3);  // registered after the Task enum's three
  EnvOptions o;
  o.task = parse_task("reach_wam");
  o.camera_width = o.camera_height = 32;
  DartEnv env(o), twin(o);
  const auto a = env.reset(4), b = twin.reset(4);
  CHECK(a.cloud.values() == b.cloud.values());
  // the raw points on the arm carry the URDF's material colour (its visual meshes; the collision hulls are grey)
  int on_arm = 0;
  const auto& raw = env.raw_points();
  for (std::size_t i = 0; i + 5 < raw.size(); i += 6)
    if ((Eigen::Vector3f(raw[i + 3], raw[i + 4], raw[i + 5]) - Eigen::Vector3f(0.792157f, 0.819608f, 0.933333f))
            .norm() < 1e-5f)
      ++on_arm;
  MESSAGE(on_arm << " of " << raw.size() / 6 << " camera points on the WAM");
  CHECK(on_arm > 50);
  // one step of 0.1 s at full speed on each driven joint in turn moves that joint by 0.15 rad and no other
  for (int k = 0; k < kJoints; ++k) {
    CAPTURE(k);
    env.reset(4);
    const auto q0 = env.joint_positions();
    std::array<float, kJoints> act{};
    act[static_cast<std::size_t>(k)] = 1.0f;
    const auto r = env.step(act);
    const auto q1 = env.joint_positions();
    for (int j = 0; j < kJoints; ++j)
      CHECK(q1[static_cast<std::size_t>(j)] - q0[static_cast<std::size_t>(j)] ==
            doctest::Approx(j == k ? 0.15 : 0.0).epsilon(0.02).scale(1.0));
    CHECK(r.observation.state[static_cast<std::size_t>(k)] == doctest::Approx(q1[static_cast<std::size_t>(k)] / M_PI));
  }
}

TEST_CASE("push_over: push_behind's episodes, the fingertip's term a path over the box, never shorter") {
  // the solver plays the same episode on push_behind and push_over. The fingertip term t = -(r + progress / 0.1) / 5
  // is on push_over the length of a path to push_behind's aim, so it is never below push_behind's straight distance
  // (the triangle inequality), it equals it while the fingertip is on the push side (the solver's push), and it is
  // longer where the fingertip starts on the goal's side of the box
  const Task behind = parse_task("push_behind"), over = parse_task("push_over");
  EnvOptions a = small(behind), b = small(over);
  a.task = behind;
  b.task = over;
  CHECK(task_spec(over).time_limit == task_spec(behind).time_limit);
  CHECK(task_spec(over).discount == task_spec(behind).discount);
  DartEnv pb(a), po(b);
  int equal_steps = 0, longer_steps = 0, successes = 0;
  for (std::uint64_t seed : {11u, 12u, 13u, 14u, 15u, 16u}) {
    pb.reset(seed);
    po.reset(seed);
    for (;;) {
      const auto act = pb.scripted_action();
      REQUIRE(act == po.scripted_action());
      const auto r1 = pb.step(act), r2 = po.step(act);
      REQUIRE(pb.progress() == po.progress());
      REQUIRE(r1.success == r2.success);
      const double t1 = -(r1.reward + pb.progress() / 0.1) * 0.2, t2 = -(r2.reward + po.progress() / 0.1) * 0.2;
      INFO("seed " << seed << ": straight " << t1 << " m, over the box " << t2 << " m");
      CHECK(t2 >= t1 - 1e-9);
      if (std::abs(t2 - t1) < 1e-9) ++equal_steps;
      if (t2 > t1 + 0.01) ++longer_steps;
      if (r1.terminated || r1.truncated) {
        successes += r1.success ? 1 : 0;
        break;
      }
    }
  }
  CHECK(equal_steps > 20);
  CHECK(longer_steps > 5);
  CHECK(successes >= 5);
}

TEST_CASE("push_behind: push's scenes, physics and success, the fingertip's reward term measured behind the box") {
  // the scripted solver plays the same episode on both (the reward does not act on the physics): the box's progress
  // is the same at every step, and the fingertip term -(r + progress / 0.1) / 5 = |tip - aim| is near zero on
  // push_behind when the solver stands behind the box to push, while on push the tip never reaches the box's centre
  const Task behind = parse_task("push_behind");
  EnvOptions a = small(Task::push), b = small(behind);
  b.task = behind;
  CHECK(task_spec(behind).time_limit == task_spec(Task::push).time_limit);
  DartEnv push(a), pb(b);
  int successes = 0;
  for (std::uint64_t seed : {11u, 12u, 13u}) {
    push.reset(seed);
    pb.reset(seed);
    double nearest_push = 1e9, nearest_behind = 1e9;
    for (;;) {
      const auto act = push.scripted_action();
      const auto act_b = pb.scripted_action();
      REQUIRE(act == act_b);
      const auto r1 = push.step(act), r2 = pb.step(act_b);
      REQUIRE(push.progress() == pb.progress());
      CHECK(r1.success == r2.success);
      nearest_push = std::min(nearest_push, -(r1.reward + push.progress() / 0.1) * 0.2);
      nearest_behind = std::min(nearest_behind, -(r2.reward + pb.progress() / 0.1) * 0.2);
      if (r1.terminated || r1.truncated) {
        successes += r1.success ? 1 : 0;
        break;
      }
    }
    INFO("seed " << seed << ": nearest the aim, push " << nearest_push << " m, push_behind " << nearest_behind << " m");
    CHECK(nearest_behind < 0.02);  // the solver's push point is the shaping's aim
    CHECK(nearest_push > 0.035);   // the box's centre is a half-width and the fingertip's radius away at least
  }
  CHECK(successes >= 2);
}

namespace {
// Reach's and Push's solvers, their joint velocities turned into the control's actions, succeed in >= 18 of 20
// held-out episodes (seeds from first on).
void check_solvers_under(Control control, std::uint64_t first) {
  for (Task t : {Task::reach, Task::push}) {
    EnvOptions s;
    s.task = t;
    s.control = control;
    const auto run = run_solver(s, 20, first, [](auto&) {});
    MESSAGE(std::string(task_name(t)) << " with " << std::string(control_name(control)) << " control: the solver succeeded in "
                                      << run.successes << " of 20");
    CHECK(run.successes >= 18);
  }
}
}  // namespace

TEST_CASE("tip_velocity control: the fingertip moves as asked, the fourth action leaves it in place, the solvers succeed") {
  EnvOptions o;
  o.task = Task::reach;
  o.control = Control::tip_velocity;
  o.camera_width = o.camera_height = 12;
  auto moved = [&](std::uint64_t seed, const std::array<float, kJoints>& a, int steps) {
    DartEnv env(o);
    env.reset(seed);
    const auto p0 = env.fingertip();
    const auto q0 = env.joint_positions();
    for (int i = 0; i < steps; ++i) env.step(a);
    const auto p1 = env.fingertip();
    const auto q1 = env.joint_positions();
    double dq = 0;
    for (int k = 0; k < kJoints; ++k) dq += (q1[k] - q0[k]) * (q1[k] - q0[k]);
    return std::make_pair(std::array<double, 3>{p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]}, std::sqrt(dq));
  };
  for (std::uint64_t seed = 1; seed <= 4; ++seed) {
    CAPTURE(seed);
    // each axis in turn at 0.4 of kMaxTipSpeed for 3 steps of 0.1 s: 6 cm along it (the servos' lag aside)
    for (int axis = 0; axis < 3; ++axis) {
      CAPTURE(axis);
      std::array<float, kJoints> a{};
      a[static_cast<std::size_t>(axis)] = (axis == 2 ? -0.4f : 0.4f);  // down, not up, to stay in the workspace
      const auto [d, joints] = moved(seed, a, 3);
      const double want = 0.4 * kMaxTipSpeed * 0.3;
      CHECK(std::abs(d[static_cast<std::size_t>(axis)]) == doctest::Approx(want).epsilon(0.15));
      CHECK(d[static_cast<std::size_t>(axis)] * a[static_cast<std::size_t>(axis)] > 0);
      for (int other = 0; other < 3; ++other)
        if (other != axis) CHECK(std::abs(d[static_cast<std::size_t>(other)]) < 0.006);
    }
    // the fourth value turns the arm about its fingertip: the joints move, the fingertip barely
    const auto [d, joints] = moved(seed, {0, 0, 0, 0.5f}, 3);
    CHECK(joints > 0.2);
    CHECK(std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) < 0.006);
  }
  // the same action under joint control means joint velocities: the turret alone turns, moving the tip sideways
  o.control = Control::joint_velocity;
  const auto [d, joints] = moved(1, {0.4f, 0, 0, 0}, 3);
  CHECK(std::abs(d[1]) > 0.03);
  // the solvers, their joint velocities turned into tip actions, still succeed in >= 90 % of held-out episodes
  check_solvers_under(Control::tip_velocity, 7100000);
  CHECK(parse_control("tip") == Control::tip_velocity);
  CHECK(std::string(control_name(Control::joint_velocity)) == "joint_velocity");
  CHECK_THROWS_WITH_AS(parse_control("torque"), doctest::Contains("known: joint_velocity, tip_velocity"), pprl::InvalidArgument);
}

TEST_CASE("joint_position control: the joints settle on their targets and stay, -1 and 1 are the limits, the solvers succeed") {
  EnvOptions o;
  o.task = Task::reach;
  o.control = Control::joint_position;
  o.camera_width = o.camera_height = 12;
  const Arm arm;  // the limits of the adapter's arm
  auto action_for = [&](const std::array<double, kJoints>& q) {
    std::array<float, kJoints> a{};
    for (std::size_t k = 0; k < a.size(); ++k)
      a[k] = static_cast<float>(2.0 * (q[k] - arm.lo[k]) / (arm.hi[k] - arm.lo[k]) - 1.0);
    return a;
  };
  auto worst_error = [](const std::array<double, kJoints>& q, const std::array<double, kJoints>& want) {
    double e = 0;
    for (std::size_t k = 0; k < q.size(); ++k) e = std::max(e, std::abs(q[k] - want[k]));
    return e;
  };
  for (std::uint64_t seed = 1; seed <= 3; ++seed) {
    CAPTURE(seed);
    DartEnv env(o);
    env.reset(seed);
    // each joint 0.1 rad from where it starts, inside the limits (the start poses are well inside them)
    auto want = env.joint_positions();
    const double offset[kJoints] = {0.1, -0.1, -0.1, 0.1};
    for (std::size_t k = 0; k < want.size(); ++k) want[k] += offset[k];
    const auto start_error = worst_error(env.joint_positions(), want);
    CHECK(start_error == doctest::Approx(0.1).epsilon(0.01));
    env.step(action_for(want));
    CHECK(worst_error(env.joint_positions(), want) < 0.03);  // exp(-2) of the error left after one step, and lag
    for (int i = 0; i < 3; ++i) env.step(action_for(want));
    const auto settled = env.joint_positions();
    CHECK(worst_error(settled, want) < 2e-3);
    for (int i = 0; i < 3; ++i) env.step(action_for(want));  // held: the joints stay
    CHECK(worst_error(env.joint_positions(), settled) < 1e-3);
  }
  {  // 1 for the turret is its upper limit, -1 its lower: reached at the speed limit (about 2 s for 3.14 rad)
    DartEnv env(o);
    env.reset(5);
    auto q = env.joint_positions();
    auto a = action_for(q);
    a[0] = 1.0f;
    for (int i = 0; i < 16; ++i) env.step(a);
    CHECK(env.joint_positions()[0] == doctest::Approx(arm.hi[0]).epsilon(0.005));
    a[0] = -1.0f;
    env.step(a);  // one step of 0.1 s at 1.5 rad/s at most
    CHECK(env.joint_positions()[0] > arm.hi[0] - 0.16);
    CHECK(env.joint_positions()[0] < arm.hi[0] - 0.1);
    for (int i = 0; i < 30; ++i) env.step(a);
    CHECK(env.joint_positions()[0] == doctest::Approx(arm.lo[0]).epsilon(0.005));
  }
  // the solvers, their joint velocities turned into position targets, succeed in >= 90 % of held-out episodes
  check_solvers_under(Control::joint_position, 7200000);
  CHECK(parse_control("position") == Control::joint_position);
  CHECK(parse_control("joint_position") == Control::joint_position);
  CHECK(std::string(control_name(Control::joint_position)) == "joint_position");
  CHECK_THROWS_WITH_AS(parse_control("torque"), doctest::Contains("joint_position"), pprl::InvalidArgument);
}
