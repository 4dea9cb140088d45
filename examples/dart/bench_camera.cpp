// The virtual depth camera's cost: one 64 x 64 frame (4,096 rays) over a scene of primitive shapes like the
// tasks' (a floor, a 4-joint arm of boxes, cylinders and a sphere, a cabinet with a drawer and a handle, a box),
// synchronising the transforms once and casting every ray, on 1 and 2 threads; and a whole environment step of
// each task (physics, two cameras for open_drawer, post-processing). Prints the CPU model.
#include <benchmark/benchmark.h>

#include <fstream>
#include <string>

#include <dart/dynamics/BoxShape.hpp>
#include <dart/dynamics/CylinderShape.hpp>
#include <dart/dynamics/FreeJoint.hpp>
#include <dart/dynamics/ShapeNode.hpp>
#include <dart/dynamics/SphereShape.hpp>

#include "camera.hpp"
#include "tasks.hpp"

using namespace pprl::dart_env;
using Eigen::Isometry3d;
using Eigen::Vector3d;

namespace {

dart::dynamics::SkeletonPtr scene_of_primitives() {
  auto skel = dart::dynamics::Skeleton::create("primitives");
  auto add = [&](const dart::dynamics::ShapePtr& shape, const Vector3d& at, const Vector3d& rgb) {
    auto* body = skel->createJointAndBodyNodePair<dart::dynamics::FreeJoint>(nullptr).second;
    auto* node = body->createShapeNodeWith<dart::dynamics::VisualAspect, dart::dynamics::CollisionAspect>(shape);
    node->getVisualAspect()->setColor(rgb);
    Isometry3d t = Isometry3d::Identity();
    t.translation() = at;
    static_cast<dart::dynamics::FreeJoint*>(body->getParentJoint())->setTransform(t);
  };
  using dart::dynamics::BoxShape;
  add(std::make_shared<BoxShape>(Vector3d(2, 2, 0.02)), {0.3, 0, -0.01}, {0.6, 0.6, 0.6});                 // floor
  add(std::make_shared<dart::dynamics::CylinderShape>(0.06, 0.1), {0, 0, 0.05}, {0.3, 0.3, 0.3});         // base
  add(std::make_shared<dart::dynamics::CylinderShape>(0.05, 0.08), {0, 0, 0.14}, {0.9, 0.4, 0.1});        // turret
  add(std::make_shared<BoxShape>(Vector3d(0.05, 0.05, 0.3)), {0.05, 0, 0.33}, {0.9, 0.4, 0.1});           // upper arm
  add(std::make_shared<BoxShape>(Vector3d(0.25, 0.04, 0.04)), {0.2, 0, 0.47}, {0.2, 0.4, 0.85});          // forearm
  add(std::make_shared<BoxShape>(Vector3d(0.03, 0.03, 0.06)), {0.33, 0, 0.43}, {0.2, 0.4, 0.85});         // hand
  add(std::make_shared<dart::dynamics::SphereShape>(0.02), {0.33, 0, 0.39}, {0.95, 0.85, 0.1});           // tip
  add(std::make_shared<BoxShape>(Vector3d(0.32, 0.4, 0.4)), {0.66, 0.05, 0.2}, {0.55, 0.35, 0.2});        // cabinet
  add(std::make_shared<BoxShape>(Vector3d(0.28, 0.36, 0.14)), {0.6, 0.05, 0.22}, {0.8, 0.6, 0.4});        // drawer
  add(std::make_shared<BoxShape>(Vector3d(0.015, 0.12, 0.015)), {0.43, 0.05, 0.22}, {0.15, 0.15, 0.2});   // handle
  add(std::make_shared<BoxShape>(Vector3d(0.06, 0.05, 0.05)), {0.35, -0.2, 0.025}, {0.9, 0.15, 0.15});    // box
  return skel;
}

void BM_Frame64(benchmark::State& state) {
  const int threads = static_cast<int>(state.range(0));
  auto skel = scene_of_primitives();
  SensingScene scene;
  scene.add(skel);
  Intrinsics k;
  k.width = k.height = 64;
  k.fov_y = 55.0 * M_PI / 180.0;
  k.max_depth = 2.5;
  RayCastCamera cam(k, look_at({1.15, 0.45, 0.85}, {0.3, 0.0, 0.15}));
  std::vector<float> cloud;
  std::size_t points = 0;
  for (auto _ : state) {
    scene.sync();
    cloud.clear();
    points = cam.capture(scene, cloud, threads);
    benchmark::DoNotOptimize(cloud.data());
  }
  state.counters["points"] = static_cast<double>(points);
  state.counters["objects"] = static_cast<double>(scene.objects());
  state.counters["us_per_ray"] =
      benchmark::Counter(static_cast<double>(state.iterations()) * 4096, benchmark::Counter::kIsRate | benchmark::Counter::kInvert);
}
BENCHMARK(BM_Frame64)->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond)->UseRealTime();

void BM_EnvStep(benchmark::State& state) {
  EnvOptions o;
  o.task = static_cast<Task>(state.range(0));
  DartEnv env(o);
  env.reset(1);
  const std::array<float, kJoints> a{0.3f, -0.2f, 0.1f, 0.2f};
  std::uint64_t episode = 2;
  for (auto _ : state) {
    auto r = env.step(a);
    if (r.terminated || r.truncated) env.reset(episode++);
    benchmark::DoNotOptimize(r.reward);
  }
  state.SetLabel(task_name(o.task));
}
BENCHMARK(BM_EnvStep)->DenseRange(0, 2)->Unit(benchmark::kMillisecond);

}  // namespace

int main(int argc, char** argv) {
  std::ifstream cpu("/proc/cpuinfo");
  std::string line;
  while (std::getline(cpu, line))
    if (line.rfind("model name", 0) == 0) {
      std::printf("CPU:%s\n", line.substr(line.find(':') + 1).c_str());
      break;
    }
  benchmark::Initialize(&argc, argv);
  benchmark::RunSpecifiedBenchmarks();
  return 0;
}
