// Trains SAC on the pendulum: from its state (Pendulum-v1, rl-baselines3-zoo's or rl-tools' settings) or seen
// only as a 3-D point cloud plus its angular velocity, with a small PPRL encoder (masked or reference padding),
// the PPRL+Aux encoder or the PointNet baseline. Progress display, CSV logs, checkpoints, resume, and a final
// evaluation with a 95 % bootstrap confidence interval.
//
//   train_pendulum [--encoder state|state-rltools|pprl|pprl-ref|aux|pointnet] [--steps N] [--seed S]
//                  [--out DIR] [--resume] [--eval-episodes N] [--eval-every N] [--envs N] [--quiet]
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <string>

#include "pprl/rl/envs/pendulum.hpp"
#include "pprl/rl/trainer.hpp"

using namespace pprl;
using namespace pprl::rl;
using namespace pprl::encoder;

namespace {

struct Args {
  std::string encoder = "pprl";
  std::int64_t steps = -1;
  std::uint64_t seed = 0;
  std::string out = "runs/pendulum";
  bool resume = false, quiet = false;
  int eval_episodes = 10;
  std::int64_t eval_every = -1;
  int envs = 1;
};

Args parse(int argc, char** argv) {
  Args a;
  for (int i = 1; i < argc; ++i) {
    const std::string k = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "train_pendulum: %s needs a value\n", k.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (k == "--encoder") a.encoder = value();
    else if (k == "--steps") a.steps = std::stoll(value());
    else if (k == "--seed") a.seed = std::stoull(value());
    else if (k == "--out") a.out = value();
    else if (k == "--resume") a.resume = true;
    else if (k == "--quiet") a.quiet = true;
    else if (k == "--eval-episodes") a.eval_episodes = std::stoi(value());
    else if (k == "--eval-every") a.eval_every = std::stoll(value());
    else if (k == "--envs") a.envs = std::stoi(value());
    else if (k == "--precision") nn::set_matmul_precision(nn::parse_matmul_precision(value()));
    else {
      std::fprintf(stderr,
                   "usage: train_pendulum [--encoder state|state-rltools|pprl|pprl-ref|aux|pointnet] [--steps N] "
                   "[--seed S] [--out DIR] [--resume] [--eval-episodes N] [--eval-every N] [--envs N] "
                   "[--precision fp32|bf16] [--quiet]\n");
      std::exit(k == "--help" || k == "-h" ? 0 : 2);
    }
  }
  return a;
}

// The small point-cloud configuration: 40-56 points, ceil(N/8) patches of 8 points, a narrow tokenizer,
// 2 blocks of width 64 with 4 heads, and the angular velocity as the state.
template <class Padding>
using SmallPatchNet = PointPatchEncoder<FarthestPointSampler<Ratio<1, 8>, RandomStart>, KnnGrouper<8>,
                                        MiniPointNet<6, 64, float, 32, 64, 128>, Transformer<64, 2, 4, 2>,
                                        nn::SequencePooling<64>, 1, Padding>;
using SmallHead = MlpHead<nn::ELU, 256, 256>;

template <class SacT, class Env>
int train(SacT& sac, const std::function<Env()>& make_env, TrainerConfig tc, const Args& a, std::int64_t capacity) {
  std::filesystem::create_directories(a.out);
  tc.seed = a.seed;
  tc.eval_csv = a.out + "/eval.csv";
  tc.loss_csv = a.out + "/losses.csv";
  tc.checkpoint_dir = a.out;
  tc.eval_episodes = a.eval_episodes;
  tc.eval_deterministic = true;
  tc.progress = !a.quiet;
  if (a.steps >= 0) tc.total_steps = a.steps;
  if (a.eval_every >= 0) tc.eval_every = a.eval_every;
  std::vector<Env> envs;
  for (int i = 0; i < a.envs; ++i) envs.push_back(make_env());
  VectorEnv<Env> venv(std::move(envs));
  using Replay = ReplayBuffer<Env::Obs::cloud_width, Env::Obs::state_dim, Env::action_dim>;
  Replay replay(capacity, a.envs, std::size_t(2) << 30, a.seed + 7);
  Trainer<SacT, Env, Replay> trainer(tc, sac, venv, replay, make_env);
  const auto state = std::filesystem::path(a.out) / "training_state.safetensors";
  if (a.resume) {
    if (!std::filesystem::exists(state)) {
      std::fprintf(stderr, "train_pendulum: --resume but %s does not exist\n", state.c_str());
      return 1;
    }
    trainer.load_state(state);
    std::printf("resumed from %s at %lld steps, %lld updates\n", state.c_str(),
                static_cast<long long>(trainer.env_steps), static_cast<long long>(sac.updates));
  }
  const auto t0 = std::chrono::steady_clock::now();
  const std::int64_t steps0 = trainer.env_steps, updates0 = sac.updates;  // nonzero after --resume
  trainer.run();
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const auto& e = *trainer.last_eval;
  std::printf("final: %lld steps, %lld updates, %.1f s (%.0f steps/s, %.0f updates/s); mean return %.1f, 95%% CI "
              "[%.1f, %.1f] over %zu deterministic episodes; replay %.1f MiB\n",
              static_cast<long long>(trainer.env_steps), static_cast<long long>(sac.updates), secs,
              static_cast<double>(trainer.env_steps - steps0) / secs, static_cast<double>(sac.updates - updates0) / secs,
              e.ret.mean,
              e.ret.low, e.ret.high, e.returns.size(), static_cast<double>(replay.memory_bytes()) / (1 << 20));
  return 0;
}

}  // namespace

int main(int argc, char** argv) try {
  const Args a = parse(argc, argv);
  Rng init(a.seed * 7919 + 1);
  if (a.encoder == "state" || a.encoder == "state-rltools") {
    // rl-baselines3-zoo's Pendulum-v1 SAC: lr 1e-3, batch 256, 2 x 256 ReLU, tau 0.005, gamma 0.99, 100 warm-up
    // steps (uniform actions), one update per step, auto entropy from alpha 1 toward -1.
    // rl-tools: 2 x 64 ReLU, batch 100, buffer 20,000, Adam eps 1e-7, alpha from 0.5.
    const bool rltools = a.encoder == "state-rltools";
    SacConfig sc;
    sc.gamma = 0.99;
    sc.tau = 0.005;
    sc.actor_lr = sc.critic_lr = sc.alpha_lr = 1e-3;
    sc.initial_alpha = rltools ? 0.5 : 1.0;
    sc.adam_eps = rltools ? 1e-7 : 1e-8;
    sc.max_grad_norm = 0;
    TrainerConfig tc;
    tc.total_steps = 20000;
    tc.warmup_steps = 100;
    tc.warmup_mode = ActMode::uniform;
    tc.batch_size = rltools ? 100 : 256;
    tc.updates_per_step = 1.0;
    tc.eval_every = 5000;
    tc.checkpoint_every = 0;
    std::function<Pendulum()> make = [] { return Pendulum(); };
    if (rltools) {
      using S = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 64, 64>, MlpHead<nn::ReLU, 64, 64>>;
      S sac(sc, StateEncoder<3>{}, init, a.seed);
      return train(sac, make, tc, a, 20000);
    }
    using S = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 256, 256>, MlpHead<nn::ReLU, 256, 256>>;
    S sac(sc, StateEncoder<3>{}, init, a.seed);
    return train(sac, make, tc, a, 1000000);
  }
  // The point-cloud pendulum: the zoo's SAC settings with the small encoder.
  SacConfig sc;
  sc.gamma = 0.99;
  sc.tau = 0.005;
  sc.actor_lr = sc.critic_lr = sc.alpha_lr = 1e-3;
  sc.initial_alpha = 1.0;
  TrainerConfig tc;
  tc.total_steps = 20000;
  tc.warmup_steps = 1000;
  tc.warmup_mode = ActMode::uniform;
  tc.batch_size = 128;
  tc.updates_per_step = 0.5;
  tc.eval_every = 5000;
  std::function<PointCloudPendulum()> make = [] { return PointCloudPendulum(); };
  if (a.encoder == "pprl") {
    using Enc = CloudEncoder<SmallPatchNet<MaskedPadding>, 6>;
    Sac<Enc, 1, SmallHead, SmallHead> sac(sc, Enc(init, a.seed + 1), init, a.seed);
    return train(sac, make, tc, a, 100000);
  }
  if (a.encoder == "pprl-ref") {
    using Enc = CloudEncoder<SmallPatchNet<ReferencePadding<0>>, 6>;
    Sac<Enc, 1, SmallHead, SmallHead> sac(sc, Enc(init, a.seed + 1), init, a.seed);
    return train(sac, make, tc, a, 100000);
  }
  if (a.encoder == "aux") {
    using Enc = AuxCloudEncoder<aux::AuxPointPatchEncoder<SmallPatchNet<ReferencePadding<-1>>, 1>, 6>;
    Sac<Enc, 1, SmallHead, SmallHead> sac(sc, Enc(init, a.seed + 1, 0.1), init, a.seed);
    return train(sac, make, tc, a, 100000);
  }
  if (a.encoder == "pointnet") {
    using Enc = CloudEncoder<PointNetEncoder<6, 1, nn::NoNorm, 64, 128, 64>, 6>;
    Sac<Enc, 1, SmallHead, SmallHead> sac(sc, Enc(init, a.seed + 1), init, a.seed);
    return train(sac, make, tc, a, 100000);
  }
  std::fprintf(stderr, "train_pendulum: unknown encoder '%s'\n", a.encoder.c_str());
  return 2;
} catch (const std::exception& e) {
  std::fprintf(stderr, "train_pendulum: %s\n", e.what());
  return 1;
}
