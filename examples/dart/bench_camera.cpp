// The virtual depth camera's cost: one 64 x 64 frame (4,096 rays) over a scene of primitive shapes like the
// tasks' (a floor, a 4-joint arm of boxes, cylinders and a sphere, a cabinet with a drawer and a handle, a box),
// synchronising the transforms once and casting every ray, on 1 and 2 threads; the same over triangle meshes
// (BM_MeshFrame64, one thread): the Barrett WAM arm of DART's data with its visual meshes (9,433 triangles) over
// a table and an object box, and a single 40,032-triangle sphere filling the frame, through Embree (the default,
// and one ray at a time for comparison) and through the old Bullet path for the ratio; the one-time cost of
// building those scenes (BM_MeshSceneBuild); and a whole environment step of each task (physics, two cameras
// for open_drawer, post-processing). Prints the CPU model.
#include <benchmark/benchmark.h>

#include <fstream>
#include <stdexcept>
#include <string>

#include <dart/dynamics/BoxShape.hpp>
#include <dart/dynamics/CylinderShape.hpp>
#include <dart/dynamics/FreeJoint.hpp>
#include <dart/dynamics/ShapeNode.hpp>
#include <dart/dynamics/SphereShape.hpp>

#include "camera.hpp"
#include "meshes.hpp"
#include "robot.hpp"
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

// The mesh scenes: the WAM arm (visual meshes, a bent pose reaching over the table) with a table and an object box
// as primitives, or one finely tessellated sphere (140 stacks x 144 slices: 40,032 triangles) filling the view.
struct MeshScene {
  std::vector<dart::dynamics::SkeletonPtr> skeletons;
  const dart::dynamics::Skeleton* arm = nullptr;
  const dart::dynamics::Skeleton* object = nullptr;
  Isometry3d camera;
  SensingScene::Geometry geometry = SensingScene::Geometry::visual;
};
MeshScene mesh_scene(int which) {
  MeshScene s;
  auto body = [&](const dart::dynamics::ShapePtr& shape, const Vector3d& at, const Vector3d& rgb) {
    auto skel = dart::dynamics::Skeleton::create("thing");
    auto* b = skel->createJointAndBodyNodePair<dart::dynamics::FreeJoint>(nullptr).second;
    auto* node = b->createShapeNodeWith<dart::dynamics::VisualAspect, dart::dynamics::CollisionAspect>(shape);
    node->getVisualAspect()->setColor(rgb);
    Isometry3d t = Isometry3d::Identity();
    t.translation() = at;
    static_cast<dart::dynamics::FreeJoint*>(b->getParentJoint())->setTransform(t);
    s.skeletons.push_back(skel);
  };
  if (which == 0) {
    const auto wam = find_wam();
    if (!wam) throw std::runtime_error("bench_camera: the WAM URDF of DART's data (dart-doc) is not installed");
    auto arm = load_urdf(wam->urdf, wam->packages);
    Eigen::VectorXd q(7);
    q << 0.2, 0.7, 0.0, 1.3, 0.0, 0.6, 0.0;
    arm->setPositions(q);
    s.arm = arm.get();
    s.skeletons.push_back(arm);
    body(std::make_shared<dart::dynamics::BoxShape>(Vector3d(1.0, 1.0, 0.05)), {0.6, 0.14, -0.025}, {0.6, 0.5, 0.4});
    body(std::make_shared<dart::dynamics::BoxShape>(Vector3d(0.1, 0.1, 0.15)), {0.45, 0.0, 0.075}, {0.9, 0.15, 0.15});
    s.object = s.skeletons.back().get();
    s.camera = look_at({1.1, 0.3, 0.8}, {0.3, 0.15, 0.45});
  } else {
    body(mesh_shape(sphere_mesh(0.5, 140, 144)), {0, 0, 0}, {0.3, 0.6, 0.9});
    s.camera = look_at({0.9, 0.05, 0.1}, {0, 0, 0});
  }
  return s;
}

// One frame of a mesh scene on one thread: sync, then every ray. range(0): 0 the WAM, 1 the sphere; range(1): 0
// Embree (the camera: a row of rays at a time, one coherent stream), 1 Bullet (the old path), 2 Embree one ray at
// a time (SensingScene::cast per pixel, rtcIntersect1).
void BM_MeshFrame64(benchmark::State& state) {
  const auto s = mesh_scene(static_cast<int>(state.range(0)));
  SensingScene scene(state.range(1) == 1 ? SensingScene::MeshBackend::bullet : SensingScene::MeshBackend::embree);
  for (const auto& skel : s.skeletons) scene.add(skel, s.skeletons.size() > 1 && skel.get() != s.arm
                                                          ? SensingScene::Geometry::collision
                                                          : s.geometry);
  Intrinsics k;
  k.width = k.height = 64;
  k.fov_y = 1.0;
  k.max_depth = 3.0;
  RayCastCamera cam(k, s.camera);
  std::vector<float> cloud;
  std::size_t points = 0;
  scene.sync();  // the first sync builds the meshes' Embree scenes (once)
  const bool one_by_one = state.range(1) == 2;
  for (auto _ : state) {
    scene.sync();
    cloud.clear();
    if (!one_by_one) {
      points = cam.capture(scene, cloud, 1);
    } else {  // what capture did before the row streams: one SensingScene::cast (rtcIntersect1) per pixel
      const Isometry3d t = cam.world_pose();
      points = 0;
      for (int v = 0; v < 64; ++v)
        for (int u = 0; u < 64; ++u) {
          const Vector3d dir((u + 0.5 - 32) / k.focal(), (v + 0.5 - 32) / k.focal(), 1.0);
          SensingScene::Hit hit;
          if (!scene.cast(t.translation(), t.translation() + t.linear() * (dir * k.max_depth), hit)) continue;
          for (int c = 0; c < 3; ++c) cloud.push_back(static_cast<float>(hit.point[c]));
          for (int c = 0; c < 3; ++c) cloud.push_back(hit.rgb[c]);
          ++points;
        }
    }
    benchmark::DoNotOptimize(cloud.data());
  }
  // the pixels that see the arm and the object (the WAM scene), by casting the frame once more
  if (s.arm) {
    const Isometry3d t = cam.world_pose();
    int arm = 0, object = 0;
    for (int v = 0; v < 64; ++v)
      for (int u = 0; u < 64; ++u) {
        const Vector3d dir = t.linear() * Vector3d((u + 0.5 - 32) / k.focal(), (v + 0.5 - 32) / k.focal(), 1.0);
        SensingScene::Hit hit;
        if (!scene.cast(t.translation(), t.translation() + k.max_depth * dir, hit)) continue;
        const auto* skel = static_cast<const dart::dynamics::ShapeNode*>(hit.frame)->getSkeleton().get();
        arm += skel == s.arm;
        object += skel == s.object;
      }
    state.counters["arm_pixels"] = arm;
    state.counters["object_pixels"] = object;
  }
  state.counters["points"] = static_cast<double>(points);
  state.counters["triangles"] = static_cast<double>(scene.mesh_triangles());
  state.counters["us_per_ray"] =
      benchmark::Counter(static_cast<double>(state.iterations()) * 4096, benchmark::Counter::kIsRate | benchmark::Counter::kInvert);
  static const char* backends[] = {"/embree", "/bullet", "/embree-ray-by-ray"};
  state.SetLabel(std::string(state.range(0) == 0 ? "wam" : "sphere40k") + backends[state.range(1)]);
}
BENCHMARK(BM_MeshFrame64)->ArgsProduct({{0, 1}, {0, 1, 2}})->Unit(benchmark::kMillisecond)->UseRealTime();

// The one-time cost of a mesh scene: a SensingScene, the shapes added (DART makes their Bullet objects) and the
// first sync (Embree builds each mesh's BVH, on one thread). range(0): 0 the WAM, 1 the sphere.
void BM_MeshSceneBuild(benchmark::State& state) {
  const auto s = mesh_scene(static_cast<int>(state.range(0)));
  for (auto _ : state) {
    SensingScene scene;
    for (const auto& skel : s.skeletons)
      scene.add(skel, s.skeletons.size() > 1 && skel.get() != s.arm ? SensingScene::Geometry::collision : s.geometry);
    scene.sync();
    benchmark::DoNotOptimize(scene.mesh_triangles());
  }
  state.SetLabel(state.range(0) == 0 ? "wam" : "sphere40k");
}
BENCHMARK(BM_MeshSceneBuild)->DenseRange(0, 1)->Unit(benchmark::kMillisecond)->UseRealTime();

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
