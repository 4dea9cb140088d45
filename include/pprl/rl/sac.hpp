#pragma once
// Soft Actor-Critic (Haarnoja et al. 2018) as the PointPatchRL reference runs it (parllel's SAC,
// docs/reference.md section 6), composed by policies: the observation encoder (RlEncoder), the actor head and the
// critic head (MLPs with compile-time hidden widths). One update on a sampled batch:
//   critic step   no gradient: a', log pi(a'|s') from the actor on enc(s') (the online encoder), Q1', Q2' on
//                 [enc'(s') ; a'] (the target encoder and target critics, train mode as the reference);
//                 y = r + gamma (1 - terminated) (min(Q1', Q2') - alpha log pi(a'|s'));
//                 then e = enc(s) (train mode, with gradient); Q1, Q2 on [e ; a];
//                 L_Q = 0.5 mean((y - Q1)^2 + (y - Q2)^2) (+ the reconstruction loss with PPRL+Aux), one Adam
//                 over {Q1, Q2, encoder}; gradient norms clipped per module (q1, q2, encoder).
//   actor step    on the detached e: a~, log pi(a~|s) reparameterised; L_pi = mean(alpha log pi - min(Q1, Q2))
//                 with the critics frozen (their parameters do not move); Adam over the actor.
//   alpha step    L_alpha = -log alpha (mean log pi + target entropy), Adam over log alpha.
//   targets       Polyak averaging of the target encoder and target critics (parameters and BatchNorm
//                 buffers) with tau, every target_update_interval updates.
#include <cmath>
#include <cstdint>
#include <algorithm>
#include <array>
#include <initializer_list>
#include <limits>
#include <memory>
#include <span>
#include <string>
#include <utility>
#include <vector>

#include "pprl/core/parallel.hpp"
#include "pprl/nn/mlp.hpp"
#include "pprl/nn/optim.hpp"
#include "pprl/rl/distributions.hpp"
#include "pprl/rl/encoders.hpp"
#include "pprl/rl/replay.hpp"

namespace pprl::rl {

/// An MLP head with compile-time hidden widths and activation (no normalisation), the reference's MlpModel.
template <class Act, int... Hidden>
struct MlpHead {
  template <class T, int In, int Out>
  using Net = nn::Mlp<T, nn::NoNorm, Act, In, Hidden..., Out>;
};
/// The paper's heads: three hidden layers of 1024 with ELU.
using PaperHead = MlpHead<nn::ELU, 1024, 1024, 1024>;

/// A learning-rate schedule over the updates: every optimiser of Sac steps with its configured rate times
/// factor(u) at update u (counted from 0, before the update): 1 up to update `begin`, then linear to
/// `final_factor` at update `end`, and final_factor from there on (PyTorch's LinearLR after a constant stretch;
/// Stable-Baselines3's linear schedules). The default, final_factor 1, keeps the rates constant. The factor
/// depends only on the update count, which checkpoints keep, so a resumed run follows the same schedule.
struct LrSchedule {
  std::int64_t begin = 0, end = 0;
  double final_factor = 1.0;

  /// Constant for the first start_fraction of total_updates, then linear to final_factor at the last update.
  static LrSchedule linear_decay(std::int64_t total_updates, double start_fraction, double final_factor) {
    require(total_updates >= 0, "LrSchedule::linear_decay: total_updates must be >= 0, got ", total_updates);
    require(start_fraction >= 0.0 && start_fraction <= 1.0,
            "LrSchedule::linear_decay: start_fraction must be in [0, 1], got ", start_fraction);
    LrSchedule s;
    s.begin = static_cast<std::int64_t>(std::llround(start_fraction * static_cast<double>(total_updates)));
    s.end = total_updates;
    s.final_factor = final_factor;
    s.validate();
    return s;
  }
  double factor(std::int64_t u) const {
    if (u < begin) return 1.0;
    if (u >= end) return final_factor;  // with end == begin: a step to final_factor at begin
    const double t = static_cast<double>(u - begin) / static_cast<double>(end - begin);
    return 1.0 + t * (final_factor - 1.0);
  }
  bool constant() const { return final_factor == 1.0; }
  void validate() const {
    require(begin >= 0 && end >= begin, "LrSchedule: need 0 <= begin <= end, got begin ", begin, ", end ", end);
    require(final_factor >= 0.0 && std::isfinite(final_factor),
            "LrSchedule: final_factor must be finite and >= 0, got ", final_factor);
  }
};

/// The SAC hyperparameters; the defaults are the reference's (docs/reference.md section 6).
struct SacConfig {
  double gamma = 0.99;
  double tau = 0.01;
  int target_update_interval = 1;
  double actor_lr = 1e-4, critic_lr = 1e-4, alpha_lr = 1e-4;
  double adam_beta1 = 0.9, adam_beta2 = 0.999, adam_eps = 1e-8;
  double initial_alpha = 0.1;
  bool learn_alpha = true;
  double target_entropy = std::numeric_limits<double>::quiet_NaN();  ///< NaN: -action_dim
  double max_grad_norm = 1e8;  ///< per module; 0 or infinity: no clipping
  double momentum = 0.0;       ///< for optimisers with momentum (nn::Sgd); Adam has its betas
  double aux_coeff = 1.0;      ///< scales the reconstruction loss (its 0.5 / 0.1 weights are in the loss policy)
  /// Multiplies the rewards in the TD target (SAC's reward scale): the critics learn the values of scale * r, the
  /// entropy temperature is tuned against them. Tasks with large returns learn faster with Adam's fixed step size
  /// when it brings the values to a few units. Logged returns stay the environment's.
  double reward_scale = 1.0;
  /// Parts the batch of an update is cut into (the last ones a row shorter when it does not divide), each run
  /// whole through the networks on one thread of the default team with the gradients summed over the parts in
  /// a fixed order (BatchNorm statistics stay over the whole batch; PPRL+Aux's reconstruction loss runs in the
  /// same parts, its sequences padded to the batch's longest, as on the whole batch). 1: the whole batch at once, with each
  /// product and pass cut among the threads instead (nn::gemm: the built-in AVX-512 kernel by regions of C,
  /// Eigen's GEMM and oneDNN's AVX2 sgemm by bands of rows or columns). The result depends on the number of
  /// parts (the order of the sums) but not on the number of threads; more parts than rows run as many parts as
  /// rows.
  int shards = 1;
  /// Scales the three learning rates over the updates (constant by default; LrSchedule).
  LrSchedule lr_schedule;

  /// The settings of an optimiser with this learning rate.
  nn::OptimizerSettings optimizer(double lr) const {
    return nn::OptimizerSettings{lr, adam_beta1, adam_beta2, adam_eps, momentum, 0.0};
  }

  void validate() const {
    require(gamma >= 0.0 && gamma <= 1.0, "SacConfig: gamma must be in [0, 1], got ", gamma);
    require(tau > 0.0 && tau <= 1.0, "SacConfig: tau must be in (0, 1], got ", tau);
    require(target_update_interval >= 1, "SacConfig: target_update_interval must be >= 1");
    require(actor_lr > 0 && critic_lr > 0 && alpha_lr > 0, "SacConfig: learning rates must be positive");
    require(initial_alpha > 0.0, "SacConfig: initial_alpha must be positive, got ", initial_alpha);
    require(max_grad_norm >= 0.0, "SacConfig: max_grad_norm must be >= 0");
    require(shards >= 1, "SacConfig: shards must be >= 1, got ", shards);
    lr_schedule.validate();
    require(momentum >= 0.0 && momentum < 1.0, "SacConfig: momentum must be in [0, 1), got ", momentum);
    require(reward_scale > 0.0 && std::isfinite(reward_scale), "SacConfig: reward_scale must be positive and finite, got ",
            reward_scale);
  }
};

/// What one update measured.
struct UpdateInfo {
  double critic_loss = 0, actor_loss = 0, alpha_loss = 0, alpha = 0, aux_loss = 0, q_mean = 0, log_prob_mean = 0;
};

/// The learned temperature as a one-parameter module (so that Adam and the checkpoints treat it like the rest).
template <class T>
struct LogAlpha {
  nn::Param<T> value = nn::Param<T>::vector(1);
  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    f(prefix + "log_alpha", value);
  }
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}
};

/// SAC over observations embedded by EncoderT, with ActionDim actions in [-1, 1], its three optimisers of type
/// Optim (nn::Adam, as the reference; nn::Sgd, or any type that satisfies nn::Optimizer).
template <RlEncoder EncoderT, int ActionDim, class ActorHead = PaperHead, class CriticHead = PaperHead,
          nn::Optimizer Optim = nn::Adam<typename EncoderT::T>>
class Sac {
 public:
  using Optimizer = Optim;
  using Encoder = EncoderT;
  using T = typename EncoderT::T;
  static constexpr int A = ActionDim;
  static constexpr int E = EncoderT::output_width;
  static constexpr int cloud_width = EncoderT::cloud_width, state_dim = EncoderT::state_dim;
  using Actor = typename ActorHead::template Net<T, E, 2 * A>;
  using Critic = typename CriticHead::template Net<T, E + A, 1>;
  using Policy = TanhGaussian<A, T>;
  using Obs = ObsBatch<cloud_width, state_dim>;
  using Batch = TransitionBatch<cloud_width, state_dim, A>;
  using CMatMap = nn::CMatMap<T>;
  static_assert(ActionDim > 0, "Sac: ActionDim must be positive");
  static_assert(std::is_same_v<typename Optim::Scalar, T>, "Sac: the optimiser's scalar differs from the encoder's");
  static_assert(nn::CachedModule<Actor> && nn::CachedModule<Critic>, "Sac: the heads must be modules with a Cache");
  /// The encoder's BatchNorm synchronisation points in a sharded update; shardable: it can run in shards.
  static constexpr int sync_points = sync_points_v<EncoderT>;
  /// Whether the embedding of a cloud depends on its batch's longest sequence (padding not masked): a sharded
  /// update then pads every part to the global batch's longest, between the first two stages.
  static constexpr bool pads_to_batch = pads_to_batch_v<EncoderT>;
  static constexpr bool shardable = sync_points >= 0 && (!pads_to_batch || sync_points > 0);
  static constexpr const char* not_shardable_because =
      sync_points < 0 ? "its normalisation needs the whole batch between layers"
                      : "its padding needs the batch's longest sequence, which a part learns only between stages";

  SacConfig config;
  EncoderT encoder, target_encoder;
  Actor actor;
  Critic q1, q2, q1_target, q2_target;
  LogAlpha<T> log_alpha;
  Optim critic_opt, actor_opt, alpha_opt;
  Rng rng;                    ///< the noise of the updates' policy samples
  std::int64_t updates = 0;   ///< updates done

  /// Takes the (initialised) encoder; the heads are initialised from init (PyTorch's Linear default), the targets
  /// are copies. seed starts the update noise.
  Sac(const SacConfig& cfg, EncoderT enc, Rng& init, std::uint64_t seed = 0)
      : config(cfg), encoder(std::move(enc)), rng(seed) {
    config.validate();
    target_encoder = encoder;
    actor.reset(init);
    q1.reset(init);
    q2.reset(init);
    q1_target = q1;
    q2_target = q2;
    log_alpha.value.value(0, 0) = static_cast<T>(std::log(config.initial_alpha));
    critic_opt = Optim(config.optimizer(config.critic_lr));
    actor_opt = Optim(config.optimizer(config.actor_lr));
    alpha_opt = Optim(config.optimizer(config.alpha_lr));
  }

  /// Data-parallel training over the ranks of `world` (null or one rank: this process alone). Every rank holds
  /// a replica of the agent, built the same way, and calls update() together on its share of the global batch
  /// (the same number of rows on every rank): each rank's rows run in config.shards parts as in a sharded
  /// update, numbered globally (rank r holds parts r * shards, ...), so that R ranks compute what one process
  /// with R * shards parts computes on the whole batch, up to the order of the sums. The encoders' BatchNorm
  /// statistics and gradient sums, the losses and every parameter gradient are summed over the ranks before
  /// the (identical) optimiser steps, so that the replicas stay identical. The collective must outlive the
  /// agent's updates; it is not saved in checkpoints.
  void set_collective(Collective* world) {
    if (world_size(world) > 1)
      require(shardable, "Sac: this encoder cannot train over ", world->size(), " ranks: ", not_shardable_because);
    world_ = world_size(world) > 1 ? world : nullptr;
    if constexpr (requires { encoder.set_batch_sync(world_); }) encoder.set_batch_sync(world_);
  }
  /// The collective of set_collective (null: this process alone).
  Collective* collective() const { return world_; }

  double alpha() const { return std::exp(static_cast<double>(log_alpha.value.value(0, 0))); }
  double target_entropy() const { return std::isnan(config.target_entropy) ? -double(A) : config.target_entropy; }

  /// Actions [B, A] for a batch of observations (encoder in eval mode: running BatchNorm statistics, no dropout).
  void act(const Obs& obs, nn::Out<T> actions, ActMode mode, Rng& noise, double fixed_std = 0.75) {
    const Eigen::Index B = obs.size();
    nn::check_shape(actions, B, A, "Sac::act actions");
    if (mode == ActMode::uniform) {
      nn::Mat<T> none(B, 2 * A);
      none.setZero();
      Policy::act(none, noise, mode, fixed_std, actions);
      return;
    }
    nn::MatMap<T> emb = acting_.emb.view(B, E), params = acting_.params.view(B, 2 * A);
    encoder.forward(obs, emb, nn::Mode::eval, nullptr);
    actor.forward(emb, params, nn::Mode::eval);
    Policy::act(params, noise, mode, fixed_std, actions);
  }

  /// One SAC update on a batch (see the header comment for the order and the gradient flow); in
  /// config.shards parts when that is above 1 (update_sharded).
  UpdateInfo update(const Batch& batch) {
    const Eigen::Index B = batch.size();
    require(B > 0, "Sac::update: empty batch");
    if (config.shards > 1 || world_) {
      if constexpr (shardable)
        return update_sharded(batch);
      else
        throw InvalidArgument(pprl::detail::cat("Sac: this encoder cannot run in shards (SacConfig::shards ", config.shards,
                                          "): ", not_shardable_because));
    }
    schedule_rates();
    UpdateInfo info;
    info.alpha = alpha();
    Scratch& w = ws_;
    nn::MatMap<T> y = w.target.y.view(B, 1);
    // the target first: its two forwards on s' use the cache that the critic pass then fills (one set of
    // encoder activations instead of three: at the paper's batch of 512 three do not fit in 24 GB)
    td_target_into(batch, w.target, y);
    critic_forward(batch, w.critic, &info.q_mean);
    info.critic_loss = critic_loss_of(w.critic, B, y);
    info.aux_loss = critic_backward(batch, w.critic, B, y);
    clip(q1);
    clip(q2);
    clip(encoder);
    critic_opt.step(q1, q2, encoder);
    info.actor_loss = actor_step(CMatMap(w.critic.emb.data(), B, E), &info.log_prob_mean);
    info.alpha_loss = alpha_step(info.log_prob_mean);
    update_targets();
    return info;
  }

  /// One SAC update on a batch cut into config.shards parts (see SacConfig::shards), the parts on the threads of
  /// the default team, each on its own copy of the networks (refreshed from the agent's before each use); the
  /// BatchNorm statistics of the encoders, the losses and the parameter gradients are combined over the parts
  /// in a fixed order, and the optimiser steps once, on the agent's networks.
  UpdateInfo update_sharded(const Batch& batch) {
    const Eigen::Index B = batch.size();
    schedule_rates();
    const int R = world_size(world_);
    if (world_) check_shares(B);
    const int S = static_cast<int>(std::min<Eigen::Index>(config.shards, B));
    prepare_shards(batch, S);
    UpdateInfo info;
    info.alpha = alpha();
    const T alpha_now = static_cast<T>(info.alpha), gamma = static_cast<T>(config.gamma);
    const double rows = static_cast<double>(B) * R;  // the global batch
    const T inv_b = T(1) / static_cast<T>(rows);
    // the TD target: the online encoder and the actor on s', the target encoder and target critics on s'
    staged_forward(&Shard::encoder, encoder, /*next=*/true, [&](Shard& sh) {
      const Eigen::Index n = sh.rows;
      nn::MatMap<T> emb_next = sh.ws.target.emb_next.view(n, E), params = sh.ws.target.params.view(n, 2 * A);
      sh.actor.forward(emb_next, params, nn::Mode::train);
      Policy::sample(params, sh.rng, sh.ws.target.a_next.view(n, A), sh.ws.target.lp_next.view(n, 1), nullptr);
    });
    staged_forward(&Shard::target_encoder, target_encoder, true, [&](Shard& sh) {
      const Eigen::Index n = sh.rows;
      nn::MatMap<T> xt = sh.ws.target.xt.view(n, E + A), t1 = sh.ws.target.t1.view(n, 1), t2 = sh.ws.target.t2.view(n, 1);
      xt.leftCols(E) = sh.ws.target.temb_next.view(n, E);
      xt.rightCols(A) = sh.ws.target.a_next.view(n, A);
      sh.q1_target.forward(xt, t1, nn::Mode::train);
      sh.q2_target.forward(xt, t2, nn::Mode::train);
      soft_target(sh.batch, t1, t2, sh.ws.target.lp_next.view(n, 1), alpha_now, gamma, static_cast<T>(config.reward_scale),
                  sh.ws.target.y.view(n, 1));
    });
    // the critic pass on s, its loss and the gradient of the loss in the critics' outputs
    staged_forward(&Shard::encoder, encoder, false, [&](Shard& sh) {
      const Eigen::Index n = sh.rows;
      nn::MatMap<T> xq = sh.ws.critic.xq.view(n, E + A), v1 = sh.ws.critic.q1.view(n, 1), v2 = sh.ws.critic.q2.view(n, 1);
      xq.leftCols(E) = sh.ws.critic.emb.view(n, E);
      xq.rightCols(A) = sh.batch.actions.template cast<T>();
      sh.q1.forward(xq, v1, nn::Mode::train, &sh.ws.critic.q1_cache);
      sh.q2.forward(xq, v2, nn::Mode::train, &sh.ws.critic.q2_cache);
      const nn::MatMap<T> y = sh.ws.target.y.view(n, 1);
      sh.q_sum = static_cast<double>((v1 + v2).sum());
      sh.loss_sum = squared_errors(v1, v2, y);
    });
    std::array<double, 2> sums{};  // Q1 + Q2, squared errors
    for (auto& sh : shards_.v) {
      sums[0] += sh->q_sum;
      sums[1] += sh->loss_sum;
    }
    if (world_) world_->allreduce_sum(sums);
    info.q_mean = 0.5 * sums[0] / rows;
    info.critic_loss = 0.5 * sums[1] / rows;
    // the critic step's gradients: each part's reconstruction loss first (PPRL+Aux), then each part's critic loss
    nn::zero_grad(encoder);
    nn::zero_grad(q1);
    nn::zero_grad(q2);
    if constexpr (EncoderT::has_aux) info.aux_loss = sharded_aux(rows);
    for (int k = 0; k <= sync_points; ++k) {
      nn::parallel_shards(S, [&](std::int64_t s) {
        Shard& sh = *shards_.v[static_cast<std::size_t>(s)];
        const Eigen::Index n = sh.rows;
        nn::MatMap<T> demb = sh.ws.critic.demb.view(n, E);
        if (k == 0) {
          if constexpr (!EncoderT::has_aux) nn::zero_grad(sh.encoder);  // else zeroed before the reconstruction's
          nn::zero_grad(sh.q1);
          nn::zero_grad(sh.q2);
          nn::MatMap<T> d1 = sh.ws.critic.d1.view(n, 1), d2 = sh.ws.critic.d2.view(n, 1);
          const nn::MatMap<T> y = sh.ws.target.y.view(n, 1);
          d1 = (sh.ws.critic.q1.view(n, 1) - y) * inv_b;  // d/dQ1 of 0.5 mean (y - Q1)^2 over the whole batch
          d2 = (sh.ws.critic.q2.view(n, 1) - y) * inv_b;
          const nn::MatMap<T> xq = sh.ws.critic.xq.view(n, E + A);
          nn::MatMap<T> dx1 = sh.ws.critic.dx1.view(n, E + A), dx2 = sh.ws.critic.dx2.view(n, E + A);
          nn::Out<T> dx1o(dx1), dx2o(dx2);
          sh.q1.backward(xq, d1, sh.ws.critic.q1_cache, &dx1o);
          sh.q2.backward(xq, d2, sh.ws.critic.q2_cache, &dx2o);
          demb = dx1.leftCols(E) + dx2.leftCols(E);
        }
        sh.encoder.backward_stage(k, demb, sh.enc_cache, k > 0 ? &grad_batch_[stage_slot(k - 1)] : nullptr,
                                  k < sync_points ? &grad_parts_[stage_slot(k)][static_cast<std::size_t>(s)] : nullptr);
      });
      if (k < sync_points) {
        nn::ChannelGradSums::combine(grad_parts_[stage_slot(k)].data(), static_cast<std::size_t>(S),
                                     grad_batch_[stage_slot(k)]);
        if (world_) grad_batch_[stage_slot(k)].allreduce(*world_);
      }
    }
    sum_grads(kQ1);
    sum_grads(kQ2);
    sum_grads(kEncoder);
    allreduce_grads({kQ1, kQ2, kEncoder});
    clip(q1);
    clip(q2);
    clip(encoder);
    critic_opt.step(q1, q2, encoder);
    // the actor step on the detached embeddings, through the critics as they are now
    copy_values(kQ1);
    copy_values(kQ2);
    nn::zero_grad(actor);
    nn::parallel_shards(S, [&](std::int64_t s) {
      Shard& sh = *shards_.v[static_cast<std::size_t>(s)];
      const Eigen::Index n = sh.rows;
      const nn::MatMap<T> emb = sh.ws.critic.emb.view(n, E);
      nn::MatMap<T> params = sh.ws.actor.params.view(n, 2 * A), a = sh.ws.actor.a.view(n, A), lp = sh.ws.actor.lp.view(n, 1);
      nn::zero_grad(sh.actor);
      sh.actor.forward(emb, params, nn::Mode::train, &sh.ws.actor.actor_cache);
      Policy::sample(params, sh.rng, a, lp, &sh.ws.actor.policy_cache);
      nn::MatMap<T> xa = sh.ws.actor.xa.view(n, E + A), v1 = sh.ws.actor.qa1.view(n, 1), v2 = sh.ws.actor.qa2.view(n, 1);
      xa.leftCols(E) = emb;
      xa.rightCols(A) = a;
      sh.q1.forward(xa, v1, nn::Mode::train, &sh.ws.actor.qa1_cache);
      sh.q2.forward(xa, v2, nn::Mode::train, &sh.ws.actor.qa2_cache);
      nn::MatMap<T> d1 = sh.ws.actor.d1.view(n, 1), d2 = sh.ws.actor.d2.view(n, 1);
      actor_objective(v1, v2, lp, alpha_now, inv_b, d1, d2, sh.loss_sum, sh.q_sum);
      nn::MatMap<T> dx1 = sh.ws.actor.dx1.view(n, E + A), dx2 = sh.ws.actor.dx2.view(n, E + A);
      nn::Out<T> dx1o(dx1), dx2o(dx2);
      sh.q1.backward(xa, d1, sh.ws.actor.qa1_cache, &dx1o, /*param_grads=*/false);
      sh.q2.backward(xa, d2, sh.ws.actor.qa2_cache, &dx2o, /*param_grads=*/false);
      nn::MatMap<T> da = sh.ws.actor.da.view(n, A), dlp = sh.ws.actor.dlp.view(n, 1), dparams = sh.ws.actor.dparams.view(n, 2 * A);
      da = dx1.rightCols(A) + dx2.rightCols(A);
      dlp.setConstant(alpha_now * inv_b);
      Policy::backward(sh.ws.actor.policy_cache, da, dlp, dparams);
      sh.actor.backward(emb, dparams, sh.ws.actor.actor_cache, nullptr);
    });
    std::array<double, 2> actor_sums{};  // the loss, log pi
    for (auto& sh : shards_.v) {
      actor_sums[0] += sh->loss_sum;
      actor_sums[1] += sh->q_sum;
    }
    if (world_) world_->allreduce_sum(actor_sums);
    info.actor_loss = actor_sums[0] / rows;
    info.log_prob_mean = actor_sums[1] / rows;
    sum_grads(kActor);
    allreduce_grads({kActor});
    clip(actor);
    actor_opt.step(actor);
    info.alpha_loss = alpha_step(info.log_prob_mean);
    update_targets();
    return info;
  }

  // ---- The update's steps, one by one (tests use them: finite differences of each loss). Each call runs
  // whole: its forward passes and the backward that uses them, so that no order of calls can mix one pass's
  // caches with another's.

  /// The TD target y = r + gamma (1 - terminated) (min(Q1', Q2')(enc'(s'), a') - alpha log pi(a'|s')), with
  /// a' drawn from the actor on the online encoder's embedding of s' (no gradient; train mode as the reference).
  nn::Mat<T> td_target(const Batch& batch) {
    nn::Mat<T> y(batch.size(), 1);
    td_target_into(batch, ws_.target, y);
    return y;
  }
  /// L_Q = 0.5 mean((y - Q1)^2 + (y - Q2)^2) of the critics on [enc(s) ; a] (train mode) for a target y.
  double critic_loss(const Batch& batch, nn::In<T> y) {
    critic_forward(batch, ws_.critic);
    return critic_loss_of(ws_.critic, batch.size(), y);
  }
  /// What critic_gradients measured, and the embedding enc(s) that the actor step takes detached.
  struct CriticPass {
    double loss = 0, q_mean = 0, aux_loss = 0;
    nn::Mat<T> embedding;
  };
  /// The critic step's gradients for a target y (set, not accumulated): of L_Q into Q1, Q2 and the encoder,
  /// plus, with PPRL+Aux, of aux_coeff times the reconstruction loss. No parameter moves (the encoder's BatchNorm
  /// running statistics and generators advance, as in any train-mode pass).
  CriticPass critic_gradients(const Batch& batch, nn::In<T> y) {
    CriticPass out;
    const Eigen::Index B = batch.size();
    critic_forward(batch, ws_.critic, &out.q_mean);
    out.loss = critic_loss_of(ws_.critic, B, y);
    out.aux_loss = critic_backward(batch, ws_.critic, B, y);
    out.embedding = CMatMap(ws_.critic.emb.data(), B, E);
    return out;
  }

  /// The actor's loss L_pi = mean(alpha log pi(a~|s) - min(Q1, Q2)(s, a~)) on a detached embedding, with a~ drawn
  /// from rng; with backward, sets the actor's gradients (the critics are frozen: their parameters and
  /// gradients are left as they were). log_prob_mean receives mean log pi.
  double actor_loss(nn::In<T> emb, bool backward, double* log_prob_mean = nullptr) {
    const Eigen::Index B = emb.rows();
    ActorScratch& w = ws_.actor;
    const T alpha_now = static_cast<T>(alpha());
    nn::MatMap<T> params = w.params.view(B, 2 * A), a = w.a.view(B, A), lp = w.lp.view(B, 1);
    actor.forward(emb, params, nn::Mode::train, &w.actor_cache);
    Policy::sample(params, rng, a, lp, &w.policy_cache);
    nn::MatMap<T> xa = w.xa.view(B, E + A);
    xa.leftCols(E) = emb;
    xa.rightCols(A) = a;
    nn::MatMap<T> v1 = w.qa1.view(B, 1), v2 = w.qa2.view(B, 1);
    q1.forward(xa, v1, nn::Mode::train, &w.qa1_cache);
    q2.forward(xa, v2, nn::Mode::train, &w.qa2_cache);
    double la = 0.0, lpm = 0.0;
    nn::MatMap<T> d1 = w.d1.view(B, 1), d2 = w.d2.view(B, 1);
    actor_objective(v1, v2, lp, alpha_now, T(1) / static_cast<T>(B), d1, d2, la, lpm);
    if (log_prob_mean) *log_prob_mean = lpm / static_cast<double>(B);
    if (backward) {
      nn::zero_grad(actor);
      // dQ/da through the frozen critics: input gradients only, their parameter gradients are left as they were
      nn::MatMap<T> dx1 = w.dx1.view(B, E + A), dx2 = w.dx2.view(B, E + A);
      nn::Out<T> dx1o(dx1), dx2o(dx2);
      q1.backward(xa, d1, w.qa1_cache, &dx1o, /*param_grads=*/false);
      q2.backward(xa, d2, w.qa2_cache, &dx2o, /*param_grads=*/false);
      nn::MatMap<T> da = w.da.view(B, A), dlp = w.dlp.view(B, 1), dparams = w.dparams.view(B, 2 * A);
      da = dx1.rightCols(A) + dx2.rightCols(A);
      dlp.setConstant(alpha_now / static_cast<T>(B));
      Policy::backward(w.policy_cache, da, dlp, dparams);
      actor.backward(emb, dparams, w.actor_cache, nullptr);
    }
    return la / static_cast<double>(B);
  }
  /// The actor step: actor_loss with backward, clipping, one optimiser step of the actor. Returns the loss.
  double actor_step(nn::In<T> emb, double* log_prob_mean = nullptr) {
    const double l = actor_loss(emb, true, log_prob_mean);
    clip(actor);
    actor_opt.step(actor);
    return l;
  }

 private:
  // The update's scratch, by step (a sharded update's parts have one each): the TD target's, the critic
  // pass's, the actor step's; and acting's.
  struct TargetScratch {
    nn::Workspace<T> emb_next, params, a_next, lp_next, temb_next, xt, t1, t2, y;
  };
  struct CriticScratch {
    nn::Workspace<T> emb, xq, q1, q2, d1, d2, dx1, dx2, demb;
    typename Critic::Cache q1_cache, q2_cache;
  };
  struct ActorScratch {
    nn::Workspace<T> params, a, lp, xa, qa1, qa2, d1, d2, dx1, dx2, da, dlp, dparams;
    typename Critic::Cache qa1_cache, qa2_cache;
    typename Actor::Cache actor_cache;
    typename Policy::Cache policy_cache;
  };
  struct Scratch {
    TargetScratch target;
    CriticScratch critic;
    ActorScratch actor;
  };
  struct ActingScratch {
    nn::Workspace<T> emb, params;
  };

  // td_target into y, on the whole batch (its forwards on s' keep nothing for a backward: they borrow the
  // critic pass's encoder cache, as an encoder's activations take several GB at the paper's batch of 512; the
  // critic pass that follows fills it anew)
  void td_target_into(const Batch& batch, TargetScratch& w, nn::Out<T> y) {
    const Eigen::Index B = batch.size();
    nn::check_shape(y, B, 1, "Sac::td_target output");
    const T alpha_now = static_cast<T>(alpha());
    nn::MatMap<T> emb_next = w.emb_next.view(B, E), params = w.params.view(B, 2 * A);
    nn::MatMap<T> a_next = w.a_next.view(B, A), lp_next = w.lp_next.view(B, 1);
    encoder.forward(batch.next_obs, emb_next, nn::Mode::train, &enc_cache_);
    actor.forward(emb_next, params, nn::Mode::train);
    Policy::sample(params, rng, a_next, lp_next, nullptr);
    nn::MatMap<T> temb_next = w.temb_next.view(B, E);
    target_encoder.forward(batch.next_obs, temb_next, nn::Mode::train, &enc_cache_);
    nn::MatMap<T> xt = w.xt.view(B, E + A);
    xt.leftCols(E) = temb_next;
    xt.rightCols(A) = a_next;
    nn::MatMap<T> t1 = w.t1.view(B, 1), t2 = w.t2.view(B, 1);
    q1_target.forward(xt, t1, nn::Mode::train);
    q2_target.forward(xt, t2, nn::Mode::train);
    soft_target(batch, t1, t2, lp_next, alpha_now, static_cast<T>(config.gamma), static_cast<T>(config.reward_scale), y);
  }
  // the critic pass: e = enc(s) in train mode, Q1 and Q2 on [e ; a]; q_mean receives mean (Q1 + Q2) / 2
  void critic_forward(const Batch& batch, CriticScratch& w, double* q_mean = nullptr) {
    const Eigen::Index B = batch.size();
    nn::MatMap<T> emb = w.emb.view(B, E);
    encoder.forward(batch.obs, emb, nn::Mode::train, &enc_cache_);
    nn::MatMap<T> xq = w.xq.view(B, E + A);
    xq.leftCols(E) = emb;
    xq.rightCols(A) = batch.actions.template cast<T>();
    nn::MatMap<T> v1 = w.q1.view(B, 1), v2 = w.q2.view(B, 1);
    q1.forward(xq, v1, nn::Mode::train, &w.q1_cache);
    q2.forward(xq, v2, nn::Mode::train, &w.q2_cache);
    if (q_mean) *q_mean = 0.5 * static_cast<double>((v1 + v2).sum()) / static_cast<double>(B);
  }
  // L_Q of the critic pass in w
  static double critic_loss_of(const CriticScratch& w, Eigen::Index B, nn::In<T> y) {
    const CMatMap v1(w.q1.data(), B, 1), v2(w.q2.data(), B, 1);
    return 0.5 * squared_errors(v1, v2, y) / static_cast<double>(B);
  }
  // the gradients of the critic pass in w (see critic_gradients); returns the reconstruction loss (0 without)
  double critic_backward(const Batch& batch, CriticScratch& w, Eigen::Index B, nn::In<T> y) {
    nn::zero_grad(encoder);
    nn::zero_grad(q1);
    nn::zero_grad(q2);
    const CMatMap v1(w.q1.data(), B, 1), v2(w.q2.data(), B, 1);
    nn::MatMap<T> d1 = w.d1.view(B, 1), d2 = w.d2.view(B, 1);
    d1 = (v1 - y) / static_cast<T>(B);  // d/dQ1 of 0.5 mean (y - Q1)^2
    d2 = (v2 - y) / static_cast<T>(B);
    const CMatMap xq(w.xq.data(), B, E + A);
    nn::MatMap<T> dx1 = w.dx1.view(B, E + A), dx2 = w.dx2.view(B, E + A);
    nn::Out<T> dx1o(dx1), dx2o(dx2);
    q1.backward(xq, d1, w.q1_cache, &dx1o);
    q2.backward(xq, d2, w.q2_cache, &dx2o);
    nn::MatMap<T> demb = w.demb.view(B, E);
    demb = dx1.leftCols(E) + dx2.leftCols(E);
    double aux_loss = 0.0;
    if constexpr (EncoderT::has_aux) aux_loss = encoder.aux_forward(batch.obs, nn::Mode::train, aux_cache_);
    encoder.backward(demb, enc_cache_);
    if constexpr (EncoderT::has_aux) encoder.aux_backward(aux_cache_, static_cast<T>(config.aux_coeff));
    return aux_loss;
  }
  // the temperature step on the actor step's mean log pi: L = -log alpha (mean log pi + target entropy), whose
  // gradient in log alpha is -(mean log pi + target entropy); returns the loss (no step when alpha is not learned)
  double alpha_step(double log_prob_mean) {
    const double gap = log_prob_mean + target_entropy();
    const double loss = -static_cast<double>(log_alpha.value.value(0, 0)) * gap;
    if (config.learn_alpha) {
      log_alpha.value.grad(0, 0) = static_cast<T>(-gap);
      alpha_opt.step(log_alpha);
    }
    return loss;
  }
  // the optimisers' rates for this update (config.lr_schedule at the updates done so far)
  void schedule_rates() {
    const double f = config.lr_schedule.factor(updates);
    critic_opt.lr = config.critic_lr * f;
    actor_opt.lr = config.actor_lr * f;
    alpha_opt.lr = config.alpha_lr * f;
  }
  // counts the update and blends the targets every target_update_interval updates
  void update_targets() {
    ++updates;
    if (updates % config.target_update_interval == 0) {
      nn::polyak_update(target_encoder, encoder, config.tau);
      nn::polyak_update(q1_target, q1, config.tau);
      nn::polyak_update(q2_target, q2, config.tau);
    }
  }

 public:

  /// The inference policy (encoder + actor) under the names encoder.* and actor.*.
  template <class F>
  void for_each_policy_param(F&& f) {
    encoder.for_each_param(f, "encoder.");
    actor.for_each_param(f, "actor.");
  }
  template <class F>
  void for_each_policy_buffer(F&& f) {
    encoder.for_each_buffer(f, "encoder.");
  }
  /// Every network of the training state: online and target encoders, actor, critics and target critics,
  /// log alpha.
  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    encoder.for_each_param(f, prefix + "encoder.");
    target_encoder.for_each_param(f, prefix + "target_encoder.");
    actor.for_each_param(f, prefix + "actor.");
    q1.for_each_param(f, prefix + "q1.");
    q2.for_each_param(f, prefix + "q2.");
    q1_target.for_each_param(f, prefix + "q1_target.");
    q2_target.for_each_param(f, prefix + "q2_target.");
    log_alpha.for_each_param(f, prefix);
  }
  template <class F>
  void for_each_buffer(F&& f, const std::string& prefix = "") {
    encoder.for_each_buffer(f, prefix + "encoder.");
    target_encoder.for_each_buffer(f, prefix + "target_encoder.");
  }
  /// Every generator (the update noise and the encoders' sampling, dropout and mask generators).
  template <class F>
  void for_each_rng(F&& f, const std::string& prefix = "") {
    f(prefix + "update_rng", rng);
    encoder.for_each_rng(f, prefix + "encoder.");
    target_encoder.for_each_rng(f, prefix + "target_encoder.");
  }
  /// The three optimisers with their names (for checkpoints).
  template <class F>
  void for_each_optimizer(F&& f) {
    f("critic_opt", critic_opt, [&](auto&& g) {
      q1.for_each_param(g, "q1.");
      q2.for_each_param(g, "q2.");
      encoder.for_each_param(g, "encoder.");
    });
    f("actor_opt", actor_opt, [&](auto&& g) { actor.for_each_param(g, "actor."); });
    f("alpha_opt", alpha_opt, [&](auto&& g) { log_alpha.for_each_param(g, ""); });
  }

 private:
  // y = reward_scale r + gamma (1 - terminated) (min(t1, t2) - alpha lp_next)
  template <class BatchT, class Y>
  static void soft_target(const BatchT& b, const nn::MatMap<T>& t1, const nn::MatMap<T>& t2, const nn::MatMap<T>& lp_next,
                          T alpha_now, T gamma, T reward_scale, Y&& y) {
    for (Eigen::Index i = 0; i < y.rows(); ++i) {
      const T soft = std::min(t1(i, 0), t2(i, 0)) - alpha_now * lp_next(i, 0);
      y(i, 0) = reward_scale * static_cast<T>(b.rewards(i, 0)) + gamma * (T(1) - static_cast<T>(b.terminated(i, 0))) * soft;
    }
  }
  // sum over rows of (Q1 - y)^2 + (Q2 - y)^2
  template <class V, class Y>
  static double squared_errors(const V& v1, const V& v2, const Y& y) {
    double l = 0.0;
    for (Eigen::Index b = 0; b < v1.rows(); ++b) {
      const double e1 = static_cast<double>(v1(b, 0) - y(b, 0)), e2 = static_cast<double>(v2(b, 0) - y(b, 0));
      l += e1 * e1 + e2 * e2;
    }
    return l;
  }
  // the actor's objective on these rows: loss_sum = sum (alpha lp - min(Q1, Q2)), lp_sum = sum lp, and the
  // gradients in Q1 and Q2 of the loss's mean over `scale` = 1 / (the whole batch's rows)
  template <class V>
  static void actor_objective(const V& v1, const V& v2, const V& lp, T alpha_now, T scale, nn::MatMap<T>& d1,
                              nn::MatMap<T>& d2, double& loss_sum, double& lp_sum) {
    loss_sum = lp_sum = 0.0;
    for (Eigen::Index b = 0; b < v1.rows(); ++b) {
      const bool first = v1(b, 0) <= v2(b, 0);
      loss_sum += static_cast<double>(alpha_now * lp(b, 0) - (first ? v1(b, 0) : v2(b, 0)));
      lp_sum += static_cast<double>(lp(b, 0));
      d1(b, 0) = first ? -scale : T(0);
      d2(b, 0) = first ? T(0) : -scale;
    }
  }

  // One part of a sharded update: copies of the networks (their values refreshed from the agent's), its rows of
  // the batch, its generator of policy samples, and its caches and workspaces.
  struct Shard {
    EncoderT encoder, target_encoder;
    Actor actor;
    Critic q1, q2, q1_target, q2_target;
    Rng rng{0};
    Batch batch;
    Eigen::Index rows = 0;
    double q_sum = 0, loss_sum = 0;
    typename EncoderT::Cache enc_cache;
    Scratch ws;
    [[no_unique_address]] typename AuxCacheOf<EncoderT>::type aux_cache{};  // PPRL+Aux: the reconstruction's
    Eigen::Index aux_longest = 0;  // the part's longest patch sequence
    double aux_sum = 0;            // the part's reconstruction loss times its rows
    // where each encoder pass writes its embedding
    nn::MatMap<T> out_of(EncoderT Shard::*which, bool next) {
      if (which == &Shard::target_encoder) return ws.target.temb_next.view(rows, E);
      return next ? ws.target.emb_next.view(rows, E) : ws.critic.emb.view(rows, E);
    }
  };

  // The networks of a shard, by number: 0 encoder, 1 target encoder, 2 actor, 3, 4 critics, 5, 6 target critics.
  template <class F>
  static void for_each_net(Sac& sac, Shard& sh, F&& f) {
    f(0, sac.encoder, sh.encoder);
    f(1, sac.target_encoder, sh.target_encoder);
    f(2, sac.actor, sh.actor);
    f(3, sac.q1, sh.q1);
    f(4, sac.q2, sh.q2);
    f(5, sac.q1_target, sh.q1_target);
    f(6, sac.q2_target, sh.q2_target);
  }
  static constexpr int kEncoder = 0, kTargetEncoder = 1, kActor = 2, kQ1 = 3, kQ2 = 4;
  // (the agent's parameter, a shard's copy of it) for every shard in order, per network; and the generators
  void pair_up() {
    for (auto& p : param_pairs_) p.clear();
    rng_pairs_.clear();
    for (auto& sh : shards_.v) {
      for_each_net(*this, *sh, [&](int i, auto& master, auto& copy) {
        std::vector<nn::Param<T>*> ms, cs;
        master.for_each_param([&](const std::string&, nn::Param<T>& p) { ms.push_back(&p); });
        copy.for_each_param([&](const std::string&, nn::Param<T>& p) { cs.push_back(&p); });
        for (std::size_t k = 0; k < ms.size(); ++k) param_pairs_[static_cast<std::size_t>(i)].emplace_back(ms[k], cs[k]);
      });
      for (auto [master, copy] : {std::pair<EncoderT*, EncoderT*>{&encoder, &sh->encoder},
                                  std::pair<EncoderT*, EncoderT*>{&target_encoder, &sh->target_encoder}}) {
        std::vector<Rng*> ms, cs;
        master->for_each_rng([&](const std::string&, Rng& r) { ms.push_back(&r); });
        copy->for_each_rng([&](const std::string&, Rng& r) { cs.push_back(&r); });
        for (std::size_t k = 0; k < ms.size(); ++k) rng_pairs_.emplace_back(ms[k], cs[k]);
      }
    }
    paired_for_ = this;
  }
  // every shard's copy of the network takes the agent's values (the copies on the team's threads)
  void copy_values(int net) {
    const auto& pairs = param_pairs_[static_cast<std::size_t>(net)];
    parallel_for(static_cast<std::int64_t>(pairs.size()), 0, [&](std::int64_t i) {
      const auto [m, c] = pairs[static_cast<std::size_t>(i)];
      c->value = m->value;
    });
  }
  // the agent's gradients += the shards' in shard order (the parameters on the team's threads)
  void sum_grads(int net) {
    const auto& pairs = param_pairs_[static_cast<std::size_t>(net)];
    const std::size_t S = shards_.v.size(), P = S > 0 ? pairs.size() / S : 0;  // pairs: shard-major
    parallel_for(static_cast<std::int64_t>(P), 0, [&](std::int64_t k) {
      nn::Param<T>& m = *pairs[static_cast<std::size_t>(k)].first;
      for (std::size_t sh = 0; sh < S; ++sh) m.grad += pairs[sh * P + static_cast<std::size_t>(k)].second->grad;
    });
  }

  // over ranks: every gradient of these networks summed over the ranks (one all-reduce)
  void allreduce_grads(std::initializer_list<int> nets) {
    if (!world_) return;
    const std::size_t S = shards_.v.size();
    std::size_t n = 0;
    for (int net : nets) {
      const auto& pairs = param_pairs_[static_cast<std::size_t>(net)];
      for (std::size_t k = 0; k < pairs.size() / S; ++k) n += static_cast<std::size_t>(pairs[k].first->grad.size());
    }
    flat_.resize(n);
    auto each = [&](auto&& f) {
      std::size_t at = 0;
      for (int net : nets) {
        const auto& pairs = param_pairs_[static_cast<std::size_t>(net)];
        for (std::size_t k = 0; k < pairs.size() / S; ++k) {  // shard 0's pairs: every master parameter once
          auto& g = pairs[k].first->grad;
          f(g.data(), static_cast<std::size_t>(g.size()), flat_.data() + at);
          at += static_cast<std::size_t>(g.size());
        }
      }
    };
    each([](const T* g, std::size_t m, T* to) { std::copy(g, g + m, to); });
    world_->allreduce_sum(std::span<T>(flat_.data(), n));
    each([](T* g, std::size_t m, const T* from) { std::copy(from, from + m, g); });
  }
  // over ranks: every rank must bring the same number of rows (its generators' draws depend on it)
  void check_shares(Eigen::Index B) {
    shares_.resize(static_cast<std::size_t>(world_->size()));
    world_->allgather(static_cast<std::uint64_t>(B), shares_);
    for (std::size_t r = 0; r < shares_.size(); ++r)
      require(shares_[r] == shares_[0], "Sac::update over ", shares_.size(), " ranks: rank ", r, " brings ", shares_[r],
              " rows, rank 0 brings ", shares_[0], "; every rank must take the same share of the global batch");
  }

  // the shards' networks, rows and generators for this update
  void prepare_shards(const Batch& batch, int S) {
    if (static_cast<int>(shards_.v.size()) != S) {
      shards_.v.clear();
      for (int s = 0; s < S; ++s) {
        auto sh = std::make_unique<Shard>();
        for_each_net(*this, *sh, [](int, auto& master, auto& copy) { copy = master; });
        shards_.v.push_back(std::move(sh));
      }
      for (auto& p : moment_parts_) p.resize(static_cast<std::size_t>(S));
      for (auto& p : grad_parts_) p.resize(static_cast<std::size_t>(S));
      paired_for_ = nullptr;
    }
    if (paired_for_ != this) pair_up();  // new shards, or this agent was copied or moved
    for (int net = 0; net < 7; ++net) copy_values(net);
    // every generator of a shard's copies starts from a draw of the agent's (so that the agent's generators, which
    // the checkpoints keep, decide everything), in shard order; over R ranks the draws are those of R * S parts,
    // this rank's taking theirs (parts rank * S, ..., rank * S + S - 1)
    const std::size_t R = static_cast<std::size_t>(world_size(world_)), me = static_cast<std::size_t>(world_rank(world_));
    const std::size_t K = rng_pairs_.size() / static_cast<std::size_t>(S);  // the generators of one part
    for (std::size_t g = 0; g < R * static_cast<std::size_t>(S); ++g) {
      const bool mine = g / static_cast<std::size_t>(S) == me;
      for (std::size_t k = 0; k < K; ++k) {
        const auto [m, c] = rng_pairs_[(g % static_cast<std::size_t>(S)) * K + k];
        const auto v = (*m)();
        if (mine) c->reseed(v);
      }
    }
    for (std::size_t g = 0; g < R * static_cast<std::size_t>(S); ++g) {
      const auto v = rng();
      if (g / static_cast<std::size_t>(S) == me) shards_.v[g % static_cast<std::size_t>(S)]->rng.reseed(v);
    }
    const Eigen::Index B = batch.size();
    nn::parallel_shards(S, [&](std::int64_t s) {
      Shard& sh = *shards_.v[static_cast<std::size_t>(s)];
      const Eigen::Index b0 = B * s / S, b1 = B * (s + 1) / S;
      sh.rows = b1 - b0;
      copy_rows(batch.obs, b0, b1, sh.batch.obs);
      copy_rows(batch.next_obs, b0, b1, sh.batch.next_obs);
      sh.batch.actions = batch.actions.middleRows(b0, sh.rows);
      sh.batch.rewards = batch.rewards.middleRows(b0, sh.rows);
      sh.batch.terminated = batch.terminated.middleRows(b0, sh.rows);
    });
  }
  static void copy_rows(const Obs& from, Eigen::Index b0, Eigen::Index b1, Obs& to) {
    to.clear();
    if constexpr (cloud_width > 0) {
      const auto v = from.clouds.view();
      for (Eigen::Index b = b0; b < b1; ++b) to.clouds.push_back(v.cloud(b));
    }
    to.states = from.state_rows().middleRows(b0, b1 - b0);
    to.batch = b1 - b0;
  }

  // one encoder pass (train mode) over every shard's obs (or next_obs) in the encoder's stages, the BatchNorm
  // statistics combined between them and tracked on `master`; then after(shard) on each shard
  template <class After>
  void staged_forward(EncoderT Shard::*which, EncoderT& master, bool next, After&& after) {
    const int S = static_cast<int>(shards_.v.size());
    Eigen::Index length = 0;  // with pads_to_batch: the global batch's longest sequence, known after stage 0
    for (int k = 0; k <= sync_points; ++k) {
      nn::parallel_shards(S, [&](std::int64_t s) {
        Shard& sh = *shards_.v[static_cast<std::size_t>(s)];
        const nn::ChannelMoments* in = k > 0 ? &moment_batch_[stage_slot(k - 1)] : nullptr;
        nn::ChannelMoments* out = k < sync_points ? &moment_parts_[stage_slot(k)][static_cast<std::size_t>(s)] : nullptr;
        if constexpr (pads_to_batch)
          ((sh).*which).forward_stage(k, next ? sh.batch.next_obs : sh.batch.obs, sh.out_of(which, next), sh.enc_cache,
                                      in, out, length);
        else
          ((sh).*which).forward_stage(k, next ? sh.batch.next_obs : sh.batch.obs, sh.out_of(which, next), sh.enc_cache,
                                      in, out);
        if (k == sync_points) after(sh);
      });
      if (k < sync_points) {
        nn::ChannelMoments::combine(moment_parts_[stage_slot(k)].data(), static_cast<std::size_t>(S),
                                    moment_batch_[stage_slot(k)]);
        if (world_) moment_batch_[stage_slot(k)].allreduce(*world_);
        master.track_stage(k, moment_batch_[stage_slot(k)]);
        if constexpr (pads_to_batch)
          if (k == 0) length = global_longest([](Shard& sh) { return EncoderT::longest(sh.enc_cache); });
      }
    }
  }
  // the largest of longest(shard) over the shards and the ranks
  template <class F>
  Eigen::Index global_longest(F&& longest) {
    std::uint64_t L = 0;
    for (auto& sh : shards_.v) L = std::max(L, static_cast<std::uint64_t>(longest(*sh)));
    if (world_) {
      shares_.resize(static_cast<std::size_t>(world_->size()));
      world_->allgather(L, shares_);
      for (const std::uint64_t v : shares_) L = std::max(L, v);
    }
    return static_cast<Eigen::Index>(L);
  }

  // PPRL+Aux in a sharded update: each part's reconstruction loss in its tokenizer's stages, the BatchNorm
  // statistics and gradient sums combined between them as in the embedding's passes (and tracked on the agent's
  // encoder), every sequence padded to the longest of the global batch, each part's loss weighted by its share of
  // the global rows, so that the parts compute the whole batch's loss up to the order of the sums (and the
  // generators' draws). The gradients, times aux_coeff, go into each shard's encoder, which this zeroes first.
  // Returns the loss of the global batch.
  double sharded_aux(double rows) {
    const int S = static_cast<int>(shards_.v.size());
    nn::parallel_shards(S, [&](std::int64_t s) {
      Shard& sh = *shards_.v[static_cast<std::size_t>(s)];
      sh.aux_longest = sh.encoder.aux_prepare_part(sh.batch.obs, sh.aux_cache);
    });
    const Eigen::Index L = global_longest([](Shard& sh) { return sh.aux_longest; });
    for (int k = 0; k <= sync_points; ++k) {
      nn::parallel_shards(S, [&](std::int64_t s) {
        Shard& sh = *shards_.v[static_cast<std::size_t>(s)];
        const double l = sh.encoder.aux_forward_stage(
            k, sh.batch.obs, sh.aux_cache, k > 0 ? &moment_batch_[stage_slot(k - 1)] : nullptr,
            k < sync_points ? &moment_parts_[stage_slot(k)][static_cast<std::size_t>(s)] : nullptr, L);
        if (k == sync_points) sh.aux_sum = l * static_cast<double>(sh.rows);
      });
      if (k < sync_points) {
        nn::ChannelMoments::combine(moment_parts_[stage_slot(k)].data(), static_cast<std::size_t>(S),
                                    moment_batch_[stage_slot(k)]);
        if (world_) moment_batch_[stage_slot(k)].allreduce(*world_);
        encoder.track_stage(k, moment_batch_[stage_slot(k)]);
      }
    }
    std::array<double, 1> sum{};
    for (auto& sh : shards_.v) sum[0] += sh->aux_sum;
    if (world_) world_->allreduce_sum(sum);
    for (int k = 0; k <= sync_points; ++k) {
      nn::parallel_shards(S, [&](std::int64_t s) {
        Shard& sh = *shards_.v[static_cast<std::size_t>(s)];
        if (k == 0) nn::zero_grad(sh.encoder);
        sh.encoder.aux_backward_stage(k, sh.aux_cache, static_cast<T>(config.aux_coeff * static_cast<double>(sh.rows) / rows),
                                      k > 0 ? &grad_batch_[stage_slot(k - 1)] : nullptr,
                                      k < sync_points ? &grad_parts_[stage_slot(k)][static_cast<std::size_t>(s)] : nullptr);
      });
      if (k < sync_points) {
        nn::ChannelGradSums::combine(grad_parts_[stage_slot(k)].data(), static_cast<std::size_t>(S),
                                     grad_batch_[stage_slot(k)]);
        if (world_) grad_batch_[stage_slot(k)].allreduce(*world_);
      }
    }
    return sum[0] / rows;
  }

  // the shards (a copy of the agent starts without them: they are made again on its first sharded update)
  struct Shards {
    std::vector<std::unique_ptr<Shard>> v;
    Shards() = default;
    Shards(const Shards&) {}
    Shards& operator=(const Shards&) {
      v.clear();
      return *this;
    }
    Shards(Shards&&) = default;
    Shards& operator=(Shards&&) = default;
  } shards_;
  std::array<std::vector<std::pair<nn::Param<T>*, nn::Param<T>*>>, 7> param_pairs_;
  std::vector<std::pair<Rng*, Rng*>> rng_pairs_;
  const Sac* paired_for_ = nullptr;
  // the shards' and the batch's statistics, one slot per synchronisation point (the BatchNorms differ in width)
  static constexpr std::size_t kSlots = sync_points > 0 ? static_cast<std::size_t>(sync_points) : 1;
  static constexpr std::size_t stage_slot(int k) { return k > 0 && static_cast<std::size_t>(k) < kSlots ? static_cast<std::size_t>(k) : 0; }
  std::array<std::vector<nn::ChannelMoments>, kSlots> moment_parts_;
  std::array<std::vector<nn::ChannelGradSums>, kSlots> grad_parts_;
  std::array<nn::ChannelMoments, kSlots> moment_batch_;
  std::array<nn::ChannelGradSums, kSlots> grad_batch_;

  Collective* world_ = nullptr;
  std::vector<T> flat_;                 // the gradients of an all-reduce
  std::vector<std::uint64_t> shares_;   // every rank's rows

  template <class M>
  void clip(M& m) {
    if (config.max_grad_norm > 0.0 && std::isfinite(config.max_grad_norm)) nn::clip_grad_norm(config.max_grad_norm, m);
  }

  typename EncoderT::Cache enc_cache_;
  [[no_unique_address]] typename AuxCacheOf<EncoderT>::type aux_cache_{};
  Scratch ws_;
  ActingScratch acting_;
};

/// What the training loop (Trainer) needs of an agent: it acts on a batch of observations, updates on a batch of
/// transitions (over the ranks of its collective, if any), counts its updates, and is a module whose
/// parameters, buffers, generators and optimisers are named, so that the loop can checkpoint, fingerprint and
/// copy it. Sac models it.
template <class Ag>
concept TrainableAgent = nn::StochasticModule<Ag> &&
    requires(Ag& a, const Ag& ca, const typename Ag::Obs& obs, nn::Mat<typename Ag::T>& actions, Rng& rng,
             const typename Ag::Batch& batch) {
      typename Ag::Encoder;
      { Ag::A } -> std::convertible_to<int>;
      a.act(obs, actions, ActMode::stochastic, rng);
      { a.update(batch) } -> std::same_as<UpdateInfo>;
      { ca.collective() } -> std::same_as<Collective*>;
      { a.updates } -> std::convertible_to<std::int64_t>;
      a.for_each_optimizer([](const std::string&, auto&, auto&&) {});
      a.for_each_policy_param([](const std::string&, auto&) {});
    };

}  // namespace pprl::rl
