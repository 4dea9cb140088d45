// Trains a SAC agent on a DART manipulation task seen as point clouds (examples/dart): Reach, Push or
// OpenDrawer, with the PPRL, PPRL+Aux or PointNet encoder. Progress display, CSV logs (eval.csv, losses.csv),
// checkpoints (policy.safetensors for deployment and evaluate, training_state.safetensors for --resume), a
// learning-curve plot (curve.svg), and a final evaluation: success rate and mean return with 95 % bootstrap
// confidence intervals over deterministic episodes.
//
//   train [--task reach|push|open_drawer] [--encoder pprl|aux|pointnet] [--steps N] [--seed S] [--out DIR]
//         [--resume] [--envs N] [--camera PIXELS] [--max-points N] [--frame world|base|camera] [--warmup N]
//         [--eval-episodes N] [--eval-every N] [--checkpoint-every N] [--quiet]
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>

#include "agents.hpp"
#include "pictures.hpp"

using namespace pprl;
using namespace pprl::rl;
using namespace pprl::dart_env;

namespace {

struct Args {
  std::string task = "reach", encoder = "pprl", frame = "base", out;
  std::int64_t steps = -1, eval_every = -1, checkpoint_every = 10000;
  std::uint64_t seed = 0;
  bool resume = false, quiet = false;
  int envs = 1, camera = 48, max_points = 0, eval_episodes = 20;
  std::int64_t warmup = -1;
};

[[noreturn]] void usage(int code) {
  std::fprintf(code ? stderr : stdout,
               "usage: train [--task reach|push|open_drawer] [--encoder pprl|aux|pointnet] [--steps N] [--seed S]\n"
               "             [--out DIR] [--resume] [--envs N] [--camera PIXELS] [--max-points N] [--frame world|base|camera]\n"
               "             [--warmup N] [--eval-episodes N] [--eval-every N] [--checkpoint-every N] [--precision fp32|bf16]\n"
               "             [--quiet]\n");
  std::exit(code);
}

Args parse(int argc, char** argv) {
  Args a;
  for (int i = 1; i < argc; ++i) {
    const std::string k = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "train: %s needs a value\n", k.c_str());
        usage(2);
      }
      return argv[++i];
    };
    if (k == "--task") a.task = value();
    else if (k == "--encoder") a.encoder = value();
    else if (k == "--steps") a.steps = std::stoll(value());
    else if (k == "--seed") a.seed = std::stoull(value());
    else if (k == "--out") a.out = value();
    else if (k == "--resume") a.resume = true;
    else if (k == "--quiet") a.quiet = true;
    else if (k == "--envs") a.envs = std::stoi(value());
    else if (k == "--camera") a.camera = std::stoi(value());
    else if (k == "--max-points") a.max_points = std::stoi(value());
    else if (k == "--frame") a.frame = value();
    else if (k == "--warmup") a.warmup = std::stoll(value());
    else if (k == "--eval-episodes") a.eval_episodes = std::stoi(value());
    else if (k == "--eval-every") a.eval_every = std::stoll(value());
    else if (k == "--checkpoint-every") a.checkpoint_every = std::stoll(value());
    else if (k == "--precision") pprl::nn::set_matmul_precision(pprl::nn::parse_matmul_precision(value()));
    else if (k == "--help" || k == "-h") usage(0);
    else {
      std::fprintf(stderr, "train: unknown option '%s'\n", k.c_str());
      usage(2);
    }
  }
  if (a.out.empty()) a.out = "runs/" + a.task + "-" + a.encoder + "-s" + std::to_string(a.seed);
  require(a.envs >= 1, "--envs must be >= 1");
  return a;
}

// What evaluate needs to rebuild the agent and the environment: key=value lines.
void write_run_conf(const Args& a, const EnvOptions& o) {
  const auto path = std::filesystem::path(a.out) / "run.conf";
  std::ofstream f(path);
  require<IoError>(f.good(), "cannot write ", path.string());
  f << "task=" << task_name(o.task) << "\nencoder=" << a.encoder << "\ncamera=" << o.camera_width
    << "\nmax_points=" << o.max_points << "\nframe=" << frame_name(o.frame) << "\nseed=" << a.seed << "\n";
}

template <class Enc, class MakeEnc>
int run(const Args& a, const EnvOptions& opt, MakeEnc&& make_encoder) {
  std::filesystem::create_directories(a.out);
  write_run_conf(a, opt);
  TrainerConfig tc = trainer_config(opt.task);
  tc.seed = a.seed;
  tc.eval_csv = a.out + "/eval.csv";
  tc.loss_csv = a.out + "/losses.csv";
  tc.checkpoint_dir = a.out;
  tc.checkpoint_every = a.checkpoint_every;
  tc.eval_episodes = a.eval_episodes;
  tc.progress = !a.quiet;
  if (a.steps >= 0) tc.total_steps = a.steps;
  if (a.eval_every >= 0) tc.eval_every = a.eval_every;
  if (a.warmup >= 0) tc.warmup_steps = a.warmup;
  std::function<DartEnv()> make_env = [opt] { return DartEnv(opt); };
  std::vector<DartEnv> envs;
  for (int i = 0; i < a.envs; ++i) envs.push_back(make_env());
  VectorEnv<DartEnv> venv(std::move(envs));
  using Replay = ReplayBuffer<6, kStateDim, kJoints>;
  Replay replay(200000, a.envs, std::size_t(3) << 30, a.seed + 7);
  Rng init(a.seed * 7919 + 1);
  Agent<Enc> sac(sac_config(opt.task), make_encoder(init, a.seed + 1), init, a.seed);
  Trainer<Agent<Enc>, DartEnv, Replay> trainer(tc, sac, venv, replay, make_env);
  const auto state = std::filesystem::path(a.out) / "training_state.safetensors";
  if (a.resume) {
    require<IoError>(std::filesystem::exists(state), "--resume but ", state.string(), " does not exist");
    trainer.load_state(state);
    std::printf("resumed from %s at %lld steps, %lld updates\n", state.c_str(),
                static_cast<long long>(trainer.env_steps), static_cast<long long>(sac.updates));
  }
  std::printf("task %s, encoder %s, seed %llu: %lld steps, camera %dx%d, at most %d scene points -> %s\n",
              task_name(opt.task), a.encoder.c_str(), static_cast<unsigned long long>(a.seed),
              static_cast<long long>(tc.total_steps), opt.camera_width, opt.camera_height, opt.max_points,
              a.out.c_str());
  std::fflush(stdout);
  const auto t0 = std::chrono::steady_clock::now();
  const std::int64_t steps0 = trainer.env_steps;
  trainer.run();
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const auto svg = std::filesystem::path(a.out) / "curve.svg";
  write_learning_curve(tc.eval_csv, svg,
                       std::string(task_name(opt.task)) + ", " + a.encoder + ", seed " + std::to_string(a.seed),
                       tc.loss_csv);
  const auto& e = *trainer.last_eval;
  std::printf("final: %lld steps, %lld updates in %.0f s (%.1f steps/s); success rate %.0f%% [95%% Wilson %.0f, %.0f], "
              "mean return %.1f [95%% bootstrap %.1f, %.1f] over %zu deterministic episodes; curve %s\n",
              static_cast<long long>(trainer.env_steps), static_cast<long long>(sac.updates), secs,
              static_cast<double>(trainer.env_steps - steps0) / secs, 100 * e.success.mean, 100 * e.success.low,
              100 * e.success.high, e.ret.mean, e.ret.low, e.ret.high, e.returns.size(), svg.c_str());
  return 0;
}

}  // namespace

int main(int argc, char** argv) try {
  const Args a = parse(argc, argv);
  EnvOptions opt;
  opt.task = parse_task(a.task);
  opt.camera_width = opt.camera_height = a.camera;
  opt.frame = parse_frame(a.frame);
  opt.max_points = a.max_points > 0 ? a.max_points : default_max_points(opt.task);
  opt.validate();
  return with_encoder(a.encoder, [&](auto type, auto make) { return run<typename decltype(type)::type>(a, opt, make); });
} catch (const std::exception& e) {
  std::fprintf(stderr, "train: %s\n", e.what());
  return 1;
}
