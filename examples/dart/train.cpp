// Trains a SAC agent on a DART manipulation task seen as point clouds (examples/dart): Reach, Push or
// OpenDrawer, with the PPRL, PPRL+Aux or PointNet encoder. Progress display, CSV logs (eval.csv, losses.csv),
// checkpoints (policy.safetensors for deployment and evaluate, training_state.safetensors for --resume), a
// learning-curve plot (curve.svg), and a final evaluation: success rate and mean return with 95 % bootstrap
// confidence intervals over deterministic episodes.
//
//   train [--task reach|push|open_drawer|reach_wam|...] [--encoder pprl|aux|pointnet] [--steps N] [--seed S] [--out DIR]
//         [--control joint_velocity|tip_velocity|joint_position]
//         [--resume] [--envs N] [--camera PIXELS] [--max-points N] [--frame world|base|camera] [--warmup N]
//         [--eval-episodes N] [--eval-every N] [--checkpoint-every N] [--threads N] [--shards N] [--quiet]
//         [--batch N] [--overlap] [--precision fp32|bf16] [--lr X] [--alpha-lr X] [--tau X] [--initial-alpha X]
//         [--updates-per-step X] [--reward-scale X] [--discount G] [--lr-final F] [--lr-decay-start F]
//         [--demos N] [--demo-noise S] [--demo-share F]
// --demos N: the first N steps are acted by the task's scripted solver (DartEnv::scripted_action, which reads the
// simulator's true state; with --demo-noise S, Gaussian noise of std S added to its actions, then clipped), its
// transitions kept in the replay with the agent's own (--demo-share F: that share of each update's batch drawn from
// them, RLPD's symmetric sampling at 0.5): SAC from demonstrations, not the paper's setting.
// Prints, at the end, where the time went (acting, environment, replay, updates, evaluation, checkpoints) and
// writes it to OUT/timing.txt.
//
// Built with PPRL_WITH_MPI, `mpirun -np R train ...` (or srun) trains one agent over R ranks: every rank steps its
// own environments (seeded by rank) into its own replay buffer and takes batch / R rows of each update's batch;
// the steps, --batch and the evaluation are the whole job's (each rank runs its part of the evaluation episodes).
// Rank 0 logs, prints and writes the policy;
// every rank writes its part of the checkpoint into OUT (training_state.rank<r>.safetensors beside rank 0's), and
// --resume needs the same number of ranks. A rank that fails ends the job with a message naming it.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>

#if defined(_OPENMP)
#include <omp.h>
#endif

#include <CLI/CLI.hpp>

#include "agents.hpp"
#include "cli.hpp"
#include "pictures.hpp"

#if defined(PPRL_HAVE_MPI)
#include "pprl/mpi/mpi.hpp"
#endif

using namespace pprl;
using namespace pprl::rl;
using namespace pprl::dart_env;
using pprl::dart_env::cli::EnvArgs;

namespace {

struct Args {
  EnvArgs env;
  std::string encoder = "pprl", out, precision;
  std::int64_t steps = -1, eval_every = -1, checkpoint_every = 10000;
  std::uint64_t seed = 0;
  bool resume = false, quiet = false, overlap = false;
  int envs = 1, eval_episodes = 20, threads = 0, shards = -1;
  std::int64_t warmup = -1, batch = -1, demos = 0;
  double demo_noise = 0, demo_share = 0;
  // SAC's settings (0 or below: the task's, examples/dart/agents.hpp)
  double lr = 0, alpha_lr = 0, tau = 0, initial_alpha = 0, updates_per_step = 0, reward_scale = 0, discount = 0;
  double lr_final = -1, lr_decay_start = -1;  // below 0: the task's
};

// The job's ranks (null without MPI or on one rank) and this process's rank.
Collective* g_world = nullptr;
bool leader() { return world_rank(g_world) == 0; }

void add_options(CLI::App& app, Args& a) {
  a.env.add_task(app);
  cli::add_encoder(app, a.encoder);
  app.add_option("--steps", a.steps, "environment steps (default: the task's budget)")->check(CLI::Range(0, 1000000000));
  app.add_option("--seed", a.seed, "the run's seed");
  app.add_option("--out", a.out, "the run's folder (default runs/TASK-ENCODER-sSEED)");
  app.add_flag("--resume", a.resume, "continue from OUT/training_state.safetensors");
  app.add_flag("--quiet", a.quiet, "no progress display");
  app.add_option("--envs", a.envs, "environments stepped together")->check(CLI::Range(1, 1000000000));
  a.env.add_camera(app);
  a.env.add_max_points(app);
  a.env.add_frame(app);
  a.env.add_control(app);
  app.add_option("--warmup", a.warmup, "uniform-action steps before the first update")->check(CLI::Range(0, 1000000000));
  app.add_option("--demos", a.demos,
                 "steps at the start acted by the task's scripted solver, from the true state (TrainerConfig::demo_steps)")
      ->check(CLI::Range(0, 1000000000));
  app.add_option("--demo-noise", a.demo_noise, "std of Gaussian noise added to the solver's actions (then clipped)")
      ->check(CLI::Range(0.0, 10.0));
  app.add_option("--demo-share", a.demo_share,
                 "share of each update's batch drawn from the solver's transitions (TrainerConfig::demo_share)")
      ->check(CLI::Range(0.0, 1.0));
  app.add_option("--eval-episodes", a.eval_episodes, "episodes per evaluation")->check(CLI::Range(1, 1000000000));
  app.add_option("--eval-every", a.eval_every, "steps between evaluations (0: only at the end)")
      ->check(CLI::Range(0, 1000000000));
  app.add_option("--checkpoint-every", a.checkpoint_every, "steps between checkpoints (0: only at the end)")
      ->check(CLI::Range(0, 1000000000));
  app.add_option("--threads", a.threads, "threads of the updates (0: OMP_NUM_THREADS, else every core)")
      ->check(CLI::Range(0, 4096));
  app.add_option("--shards", a.shards,
                 "parts each update's batch is cut into, one thread each (default: the agent's; 1: the whole batch "
                 "with each product cut among the threads; the numbers depend on it, not on --threads)")
      ->check(CLI::Range(1, 1 << 20));
  app.add_flag("--overlap", a.overlap,
               "act and step the environments on a thread of their own beside the updates (TrainerConfig::overlap_acting)");
  app.add_option("--batch", a.batch, "rows of each update's batch, over every rank (default: the task's)")
      ->check(CLI::Range(1, 1 << 24));
  cli::add_precision(app, a.precision);
  app.add_option("--lr", a.lr, "learning rate of the actor and of the critics with the encoder (default: the task's)")
      ->check(CLI::PositiveNumber);
  app.add_option("--alpha-lr", a.alpha_lr, "learning rate of the entropy coefficient (default: the task's)")
      ->check(CLI::PositiveNumber);
  app.add_option("--tau", a.tau, "Polyak rate of the target networks, in (0, 1] (default: the task's)")
      ->check(CLI::Range(1e-9, 1.0));
  app.add_option("--initial-alpha", a.initial_alpha, "the entropy coefficient at the start (default: the task's)")
      ->check(CLI::PositiveNumber);
  app.add_option("--updates-per-step", a.updates_per_step, "updates per environment step (default: the task's)")
      ->check(CLI::PositiveNumber);
  app.add_option("--lr-final", a.lr_final,
                 "the learning rates' factor at the run's last update, reached linearly (1: constant rates; default: "
                 "the task's; SacConfig::lr_schedule)")
      ->check(CLI::Range(0.0, 1e6));
  app.add_option("--lr-decay-start", a.lr_decay_start,
                 "the share of the run's updates before the rates start to fall toward --lr-final (default: the "
                 "task's)")
      ->check(CLI::Range(0.0, 1.0));
  app.add_option("--reward-scale", a.reward_scale,
                 "multiplies the rewards in the TD target (SacConfig::reward_scale; default: the task's)")
      ->check(CLI::PositiveNumber);
  app.add_option("--discount", a.discount, "SAC's discount gamma, in (0, 1) (default: the task's)")
      ->check(CLI::Range(1e-9, 1.0 - 1e-9));
}

// What the options set beyond the Args themselves: the matmul precision, the threads, the default run folder.
void apply(Args& a) {
  if (!a.precision.empty()) pprl::nn::set_matmul_precision(pprl::nn::parse_matmul_precision(a.precision));
#if defined(_OPENMP)
  if (a.threads > 0) omp_set_num_threads(a.threads);
#endif
  if (a.out.empty()) a.out = cli::default_run_folder(a.env.task, a.encoder, a.seed);
}

template <class Enc, class MakeEnc>
int run(const Args& a, const EnvOptions& opt, MakeEnc&& make_encoder) {
  std::filesystem::create_directories(a.out);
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
  if (a.batch > 0) tc.batch_size = a.batch;
  tc.demo_steps = a.demos;
  tc.demo_share = a.demo_share;
  if (a.updates_per_step > 0) tc.updates_per_step = a.updates_per_step;
  tc.overlap_acting = a.overlap;
  tc.policy_metadata = cli::RunSettings::of(opt, a.encoder, a.seed).metadata();  // what evaluate reads back
  const int rank = world_rank(g_world), ranks = world_size(g_world);
  tc.progress = tc.progress && leader();
  std::function<DartEnv()> make_env = [opt] { return DartEnv(opt); };
  std::vector<DartEnv> envs;
  for (int i = 0; i < a.envs; ++i) envs.push_back(make_env());
  VectorEnv<DartEnv> venv(std::move(envs));
  using Replay = ReplayBuffer<6, kStateDim, kJoints>;
  Replay replay(200000, a.envs, std::size_t(3) << 30, rank_seed(a.seed + 7, rank));
  Rng init(a.seed * 7919 + 1);
  SacConfig sc = sac_config(opt.task);
  if (a.shards > 0) sc.shards = a.shards;
  if (a.lr > 0) sc.actor_lr = sc.critic_lr = a.lr;
  if (a.alpha_lr > 0) sc.alpha_lr = a.alpha_lr;
  if (a.tau > 0) sc.tau = a.tau;
  if (a.initial_alpha > 0) sc.initial_alpha = a.initial_alpha;
  if (a.reward_scale > 0) sc.reward_scale = a.reward_scale;
  if (a.discount > 0) sc.gamma = a.discount;
  // the schedule spans this run's budget of updates (from step 0: resuming with more --steps stretches it)
  sc.lr_schedule = LrSchedule::linear_decay(tc.planned_updates(), a.lr_decay_start >= 0 ? a.lr_decay_start : kLrDecayStart,
                                            a.lr_final >= 0 ? a.lr_final : kLrFinal);
  Agent<Enc> sac(sc, make_encoder(init, a.seed + 1), init, a.seed);
  sac.set_collective(g_world);  // before the trainer: it seeds this rank's acting from it
  Trainer<Agent<Enc>, DartEnv, Replay> trainer(tc, sac, venv, replay, make_env);
  if (a.demos > 0)
    trainer.set_demonstrator([noise = a.demo_noise](std::size_t, DartEnv& env, std::span<float> act, Rng& rng) {
      const auto s = env.scripted_action();
      for (std::size_t k = 0; k < s.size(); ++k)
        act[k] = static_cast<float>(std::clamp(static_cast<double>(s[k]) + (noise > 0 ? noise * rng.normal() : 0.0), -1.0, 1.0));
    });
  const auto state = cli::training_state_file(a.out);
  if (a.resume) {
    require<IoError>(std::filesystem::exists(state), "--resume but ", state.string(), " does not exist");
    trainer.load_state(state);
    if (leader())
      std::printf("resumed from %s at %lld steps, %lld updates\n", state.c_str(),
                  static_cast<long long>(trainer.env_steps), static_cast<long long>(sac.updates));
  }
  if (leader()) {
    std::printf("task %s (%s control), encoder %s, seed %llu: %lld steps, camera %dx%d, at most %d scene points, %d threads, %d "
                "shards, batch %lld, lr %g, alpha lr %g%s, tau %g, discount %g, alpha %g at the start, reward scale %g, %g updates per step, "
                "%lld solver steps (noise %g, share %g), %d rank%s -> %s\n",
                task_name(opt.task), control_name(opt.control), a.encoder.c_str(), static_cast<unsigned long long>(a.seed),
                static_cast<long long>(tc.total_steps), opt.camera_width, opt.camera_height, opt.max_points,
                pprl::default_threads(), sc.shards, static_cast<long long>(tc.batch_size), sc.critic_lr, sc.alpha_lr,
                schedule_text(sc.lr_schedule).c_str(), sc.tau, sc.gamma, sc.initial_alpha, sc.reward_scale, tc.updates_per_step,
                static_cast<long long>(tc.demo_steps), a.demo_noise, tc.demo_share, ranks, ranks > 1 ? "s" : "", a.out.c_str());
    std::fflush(stdout);
  }
  const auto t0 = std::chrono::steady_clock::now();
  const std::int64_t steps0 = trainer.env_steps, updates0 = sac.updates;
  trainer.run();
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (!leader()) return 0;
  const auto svg = std::filesystem::path(a.out) / "curve.svg";
  write_learning_curve(tc.eval_csv, svg,
                       std::string(task_name(opt.task)) + ", " + a.encoder + ", seed " + std::to_string(a.seed),
                       tc.loss_csv);
  const auto& e = *trainer.last_eval;
  // a resumed run: the seconds over all its pieces (as eval.csv's wall_seconds), and this piece's own
  const double rate = static_cast<double>(trainer.env_steps - steps0) / secs;
  char took[160];
  if (steps0 > 0)
    std::snprintf(took, sizeof took, "%.0f s over its pieces (this one: %lld steps in %.0f s, %.1f steps/s)",
                  trainer.training_seconds(), static_cast<long long>(trainer.env_steps - steps0), secs, rate);
  else
    std::snprintf(took, sizeof took, "%.0f s (%.1f steps/s)", secs, rate);
  std::printf("final: %lld steps, %lld updates in %s; success rate %.0f%% [95%% Wilson %.0f, %.0f], "
              "mean return %.1f [95%% bootstrap %.1f, %.1f] over %zu deterministic episodes; curve %s\n",
              static_cast<long long>(trainer.env_steps), static_cast<long long>(sac.updates), took,
              100 * e.success.mean, 100 * e.success.low,
              100 * e.success.high, e.ret.mean, e.ret.low, e.ret.high, e.returns.size(), svg.c_str());
  std::string timing = trainer.timing().table();
#if defined(PPRL_HAVE_MPI)
  if (auto* w = dynamic_cast<mpi::World*>(g_world)) {
    const auto& st = w->stats();
    const double n = static_cast<double>(std::max<std::int64_t>(1, sac.updates - updates0));
    char buf[256];
    std::snprintf(buf, sizeof buf, "MPI: %d ranks, %.0f updates/s, %.3f MB all-reduced per update in %.1f calls, "
                  "%.1f s in MPI_Allreduce (%.2f ms per update), %.1f s in MPI_Allgather\n",
                  ranks, n / secs, static_cast<double>(st.bytes) / n / 1e6, static_cast<double>(st.allreduces) / n,
                  st.allreduce_seconds, 1e3 * st.allreduce_seconds / n, st.gather_seconds);
    timing += buf;
  }
#endif
  (void)updates0;
  std::printf("where the time went:\n%s", timing.c_str());
  const auto timing_path = std::filesystem::path(a.out) / "timing.txt";
  std::ofstream tf(timing_path, std::ios::app);
  tf << "run to " << trainer.env_steps << " steps (" << steps0 << " at the start), " << pprl::default_threads()
     << " threads, " << sac.config.shards << " shards, " << ranks << " rank(s):\n" << timing;
  require<IoError>(tf.good(), "cannot write ", timing_path.string());
  return 0;
}

}  // namespace

int main(int argc, char** argv) try {
#if defined(PPRL_HAVE_MPI)
  static mpi::Session session(argc, argv);
  static mpi::World world;
  if (world.size() > 1) g_world = &world;
#endif
  Args a;
  CLI::App app{"Trains SAC with a point-cloud encoder on a DART task (examples/dart).", "train"};
  add_options(app, a);
  if (const auto code = cli::parse(app, argc, argv)) return *code;
  apply(a);
  const EnvOptions opt = a.env.options();
  return with_encoder(a.encoder, [&](auto type, auto make) { return run<typename decltype(type)::type>(a, opt, make); });
} catch (const std::exception& e) {
#if defined(PPRL_HAVE_MPI)
  if (g_world) pprl::mpi::abort_job("train", e.what());  // the other ranks wait in a collective: end them all
#endif
  return cli::fail("train", e);
}
