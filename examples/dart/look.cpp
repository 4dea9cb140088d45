// Writes what an agent sees: the observation cloud of a DART task (after cropping, the voxel grid, subsampling,
// normalisation and the target points) and the cameras' raw points (world frame), each as a PLY file and as a
// PNG picture, after a given number of random steps (or, with --scripted, of the task's scripted solver).
//
//   look [--task reach|push|open_drawer|...] [--seed S] [--steps N] [--scripted] [--camera PIXELS]
//        [--geometry train|held_out] [--frame world|base|camera] [--out PREFIX]
//   writes PREFIX_obs.ply, PREFIX_obs.png, PREFIX_raw.ply, PREFIX_raw.png
#include <cstdio>
#include <string>

#include <CLI/CLI.hpp>

#include "cli.hpp"
#include "pictures.hpp"
#include "pprl/core/random.hpp"
#include "tasks.hpp"

using namespace pprl;
using namespace pprl::dart_env;

int main(int argc, char** argv) try {
  std::uint64_t seed = 0;
  int steps = 0;
  bool scripted = false;
  std::string out = "look";
  cli::EnvArgs scene;
  CLI::App app{"Writes what an agent sees in a DART task: the observation cloud and the cameras' raw points, as PLY "
               "and PNG.", "look"};
  scene.add_task(app);
  app.add_option("--seed", seed, "the episode's seed");
  app.add_option("--steps", steps, "random steps before the picture")->check(CLI::Range(0, 1000000000));
  app.add_flag("--scripted", scripted, "the steps are the task's scripted solver's, not random");
  scene.add_camera(app);
  scene.add_max_points(app);  // by default the task's, as train and evaluate: the cloud the agent sees
  scene.add_geometry(app);
  scene.add_frame(app);
  scene.add_control(app);
  app.add_option("--out", out, "the files' prefix: PREFIX_obs.ply, PREFIX_obs.png, PREFIX_raw.ply, PREFIX_raw.png");
  if (const auto code = cli::parse(app, argc, argv)) return *code;
  const EnvOptions opt = scene.options();
  DartEnv env(opt);
  auto obs = env.reset(seed);
  Rng rng(seed + 99);
  for (int s = 0; s < steps; ++s) {
    std::array<float, kJoints> a{};
    for (auto& x : a) x = static_cast<float>(rng.uniform(-1, 1));
    if (scripted) a = env.scripted_action();
    auto r = env.step(a);
    obs = std::move(r.observation);
    if (r.terminated || r.truncated) break;
  }
  const auto& raw = env.raw_points();
  write_ply(out + "_obs.ply", obs.cloud.data(), static_cast<std::size_t>(obs.cloud.size()));
  write_png(out + "_obs.png", 320, 320, render_cloud(obs.cloud.data(), static_cast<std::size_t>(obs.cloud.size()), 320));
  write_ply(out + "_raw.ply", raw.data(), raw.size() / 6);
  write_png(out + "_raw.png", 320, 320, render_cloud(raw.data(), raw.size() / 6, 320));
  std::printf("%s, seed %llu, after %d %s steps: %zu camera points -> %lld observed points (progress %.3f%s); state:",
              task_name(opt.task), static_cast<unsigned long long>(seed), env.steps(), scripted ? "scripted" : "random",
              raw.size() / 6,
              static_cast<long long>(obs.cloud.size()), env.progress(), env.success() ? ", success" : "");
  for (float s : obs.state) std::printf(" %.3f", s);
  std::printf("\nwrote %s_obs.ply, %s_obs.png, %s_raw.ply, %s_raw.png\n", out.c_str(), out.c_str(), out.c_str(),
              out.c_str());
  return 0;
} catch (const std::exception& e) {
  return cli::fail("look", e);
}
