#pragma once
// The agents of the DART examples: a small PPRL configuration (masked padding), PPRL+Aux (the reference's -1
// padding, dropout 0.1, one decoder block) and the PointNet baseline, each with 2 x 256 ELU heads, and the SAC
// and training-loop settings they share. train and evaluate pick one by name with with_encoder().
#include <stdexcept>
#include <string>
#include <type_traits>

#include "pprl/aux/reconstruction.hpp"
#include "pprl/encoder/encoder.hpp"
#include "pprl/encoder/pointnet.hpp"
#include "pprl/rl/trainer.hpp"
#include "tasks.hpp"

namespace pprl::dart_env {

/// Up to max_points scene points plus the target points; ceil(N / 8) patch centres by farthest point sampling
/// (random start), 16 neighbours each (a short cloud repeats its nearest points), a narrow tokenizer, 2 blocks of
/// width 64 with 4 heads, and the arm's state appended to the pooled embedding.
template <class Padding>
using TaskPatchNet = encoder::PointPatchEncoder<
    encoder::FarthestPointSampler<encoder::Ratio<1, 8>, encoder::RandomStart>,
    encoder::KnnGrouper<16, kernels::ShortCloud::repeat_nearest>, encoder::MiniPointNet<6, 64, float, 32, 64, 128>,
    encoder::Transformer<64, 2, 4, 2>, nn::SequencePooling<64>, kStateDim, Padding>;

using PprlEncoder = rl::CloudEncoder<TaskPatchNet<encoder::MaskedPadding>, 6>;
using AuxEncoder = rl::AuxCloudEncoder<aux::AuxPointPatchEncoder<TaskPatchNet<encoder::ReferencePadding<-1>>, 1>, 6>;
using PointNetBaseline = rl::CloudEncoder<encoder::PointNetEncoder<6, kStateDim, nn::NoNorm, 64, 128, 64>, 6>;
using Head = rl::MlpHead<nn::ELU, 256, 256>;
template <class Enc>
using Agent = rl::Sac<Enc, kJoints, Head, Head>;

/// Builds the named encoder's type and calls f(std::type_identity<Encoder>{}, make) where make(init, seed)
/// constructs one. Names: pprl, aux, pointnet (cli::encoder_names(), the programs' --encoder choices).
template <class F>
decltype(auto) with_encoder(const std::string& name, F&& f) {
  if (name == "pprl")
    return f(std::type_identity<PprlEncoder>{}, [](Rng& init, std::uint64_t seed) { return PprlEncoder(init, seed); });
  if (name == "aux")
    return f(std::type_identity<AuxEncoder>{}, [](Rng& init, std::uint64_t seed) { return AuxEncoder(init, seed, 0.1); });
  if (name == "pointnet")
    return f(std::type_identity<PointNetBaseline>{},
             [](Rng& init, std::uint64_t seed) { return PointNetBaseline(init, seed); });
  throw InvalidArgument(detail::cat("unknown encoder '", name, "' (known: pprl, aux, pointnet)"));
}

/// Scene points kept per observation: 128, or 192 for open_drawer (its thin handle must survive subsampling).
inline int default_max_points(Task t) { return task_info(t).max_points; }

/// SAC settings for the tasks: learning rates 1e-3 (actor, critics, alpha), tau 0.005, the task's discount,
/// alpha from 1 toward -|A|, and each update's batch in 8 shards (whole clouds per thread; the same numbers on
/// any number of threads; SacConfig::shards).
inline rl::SacConfig sac_config(Task t) {
  rl::SacConfig sc;
  sc.shards = 8;
  sc.gamma = task_spec(t).discount;
  sc.tau = 0.005;
  sc.actor_lr = sc.critic_lr = sc.alpha_lr = 1e-3;
  sc.initial_alpha = 1.0;
  return sc;
}

/// The learning-rate schedule of the tasks' runs (train --lr-final, --lr-decay-start): the rates hold for the
/// first half of the run's updates, then fall linearly to a tenth at the last update. With constant rates the
/// policy still moves at the end of a short run: on Reach at 10,000 steps one seed in three lost 1-3 % of its
/// episodes between 9,000 and 10,000 steps; with the fall every seed ends at 100 %. kLrFinal 1: constant.
inline constexpr double kLrFinal = 0.1, kLrDecayStart = 0.5;

/// How train prints a schedule: nothing for constant rates.
inline std::string schedule_text(const rl::LrSchedule& s) {
  if (s.constant()) return "";
  return pprl::detail::cat(", rates x", s.final_factor, " linearly from update ", s.begin, " to ", s.end);
}

/// The loop's settings: 15,000 steps; 1,000 uniform warm-up steps, batch 128, 0.5 updates per step, 20 deterministic evaluation
/// episodes every 5,000 steps.
inline rl::TrainerConfig trainer_config(Task) {  // the same loop for every task
  rl::TrainerConfig tc;
  tc.total_steps = 15000;
  tc.warmup_steps = 1000;
  tc.warmup_mode = rl::ActMode::uniform;
  tc.batch_size = 128;
  tc.updates_per_step = 0.5;
  tc.eval_every = 5000;
  tc.eval_episodes = 20;
  tc.eval_deterministic = true;
  return tc;
}

}  // namespace pprl::dart_env
