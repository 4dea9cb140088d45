// SAC where a wrong sign hides: the squashed Gaussian's log-probability against a Monte-Carlo density, its
// reparameterised gradient by finite differences in double, the TD target on a hand-made batch, the critic
// and actor gradients by finite differences (the encoder learns from the critic loss only; the actor step
// leaves the critics and the encoder untouched), the direction of the temperature update, Polyak averaging of
// parameters and BatchNorm buffers, the policy file, bootstrap intervals, and that a short run learns.
#include <doctest/doctest.h>

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <limits>
#include <set>
#include "temp_path.hpp"

#include "nn_testing.hpp"
#include "pprl/nn/frozen.hpp"
#include "pprl/rl/checkpoint.hpp"
#include "pprl/rl/envs/pendulum.hpp"
#include "pprl/rl/evaluation.hpp"
#include "pprl/rl/sac.hpp"
#include "pprl/rl/trainer.hpp"

using namespace pprl;
using namespace pprl::rl;
using pprl::nn::Mat;

namespace {

using DHead = MlpHead<nn::Tanh, 5>;
// State-only SAC in double with 2 state values and 2 actions.
using DSac = Sac<StateEncoder<2, double>, 2, DHead, DHead>;
// A small PointNet encoder in double with BatchNorm (buffers) and a state, over xyz clouds.
using DPointNet = CloudEncoder<encoder::PointNetEncoder<3, 1, nn::WithBatchNorm, 6, 4>, 3>;

// A double-precision cloud encoder for finite differences: the mean over each cloud of a per-point MLP, plus
// the state added to the first feature.
struct MeanCloudEncoder {
  using T = double;
  static constexpr int cloud_width = 3, state_dim = 1, output_width = 4;
  static constexpr bool has_aux = false;
  nn::Mlp<double, nn::NoNorm, nn::Tanh, 3, 5, 4> mlp;
  struct Cache {
    typename nn::Mlp<double, nn::NoNorm, nn::Tanh, 3, 5, 4>::Cache m;
    Mat<double> pts;
    std::vector<Index> offsets;
  };
  MeanCloudEncoder() = default;
  explicit MeanCloudEncoder(Rng& r, std::uint64_t = 0) : mlp(r) {}
  // mean over each cloud's points of the per-point MLP, plus the state added to the first feature
  void forward(const ObsBatch<3, 1>& obs, nn::Out<double> out, nn::Mode mode, Cache* c) {
    Cache local;
    Cache& cc = c ? *c : local;
    const auto& cl = obs.clouds;
    cc.pts = Mat<double>(cl.total_points(), 3);
    for (Index i = 0; i < cl.total_points(); ++i)
      for (int k = 0; k < 3; ++k) cc.pts(i, k) = cl.data()[i * 3 + k];
    Mat<double> f(cl.total_points(), 4);
    mlp.forward(cc.pts, f, mode, &cc.m);
    cc.offsets = cl.offsets();
    for (Index b = 0; b < cl.size(); ++b) {
      out.row(b) = f.middleRows(cl.offsets()[b], cl.cloud_size(b)).colwise().mean();
      out(b, 0) += obs.states(b, 0);
    }
  }
  void backward(nn::In<double> dout, Cache& c) {
    Mat<double> df(c.pts.rows(), 4);
    for (std::size_t b = 0; b + 1 < c.offsets.size(); ++b)
      for (Index i = c.offsets[b]; i < c.offsets[b + 1]; ++i)
        df.row(i) = dout.row(static_cast<Eigen::Index>(b)) / static_cast<double>(c.offsets[b + 1] - c.offsets[b]);
    mlp.backward(c.pts, df, c.m, nullptr);
  }
  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    mlp.for_each_param(f, prefix + "mlp.");
  }
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}
  template <class F>
  void for_each_rng(F&&, const std::string& = "") {}
};

// The critic loss's gradient in one module's parameters (q1, or the encoder) against central differences, the
// TD target held fixed as under torch.no_grad.
template <class S, class BatchT, class Module>
void check_critic_gradient(S& sac, const BatchT& b, Module& module) {
  const Mat<double> y = sac.td_target(b);
  sac.critic_gradients(b, y);
  auto critic_loss = [&]() { return sac.critic_loss(b, y); };
  module.for_each_param([&](const std::string& name, auto& p) {
    INFO(name);
    const Mat<double> g = p.grad;
    CHECK(g.norm() > 0);
    CHECK(test::fd_error(p.value, g, critic_loss) < 1e-6);
  });
}

SacConfig test_config() {
  SacConfig c;
  c.gamma = 0.9;
  c.tau = 0.1;
  c.initial_alpha = 0.3;
  c.actor_lr = c.critic_lr = c.alpha_lr = 1e-2;
  return c;
}

TransitionBatch<0, 2, 2> state_batch(Rng& rng, Eigen::Index B) {
  TransitionBatch<0, 2, 2> b;
  b.obs.states = Mat<float>(B, 2);
  b.next_obs.states = Mat<float>(B, 2);
  b.obs.batch = b.next_obs.batch = B;
  b.actions.resize(B, 2);
  b.rewards.resize(B, 1);
  b.terminated = Mat<float>::Zero(B, 1);
  b.truncated = Mat<float>::Zero(B, 1);
  for (Eigen::Index i = 0; i < B; ++i) {
    for (int k = 0; k < 2; ++k) {
      b.obs.states(i, k) = static_cast<float>(rng.normal());
      b.next_obs.states(i, k) = static_cast<float>(rng.normal());
      b.actions(i, k) = static_cast<float>(rng.uniform(-0.9, 0.9));
    }
    b.rewards(i, 0) = static_cast<float>(rng.normal());
  }
  return b;
}

template <class M>
std::vector<Mat<double>> snapshot(M& m) {
  std::vector<Mat<double>> out;
  m.for_each_param([&](const std::string&, auto& p) { out.push_back(p.value.template cast<double>()); });
  m.for_each_buffer([&](const std::string&, auto& p) { out.push_back(p.value.template cast<double>()); });
  return out;
}

}  // namespace

TEST_CASE("tanh-Gaussian: log-probability matches a Monte-Carlo density of the squashed samples") {
  // one action dimension, several means and stds (one near the clamp): histogram density vs exp(log pi)
  const double cases[][2] = {{0.0, 0.0}, {0.8, -0.7}, {-1.5, 0.5}, {0.3, 1.2}};
  for (const auto& c : cases) {
    const int n = 200000, bins = 40;
    Mat<double> params(n, 2);
    params.col(0).setConstant(c[0]);
    params.col(1).setConstant(c[1]);
    Mat<double> a(n, 1), lp(n, 1);
    Rng rng(11);
    TanhGaussian<1, double>::sample(params, rng, a, lp);
    std::vector<int> count(bins, 0);
    std::vector<double> lp_sum(bins, 0.0);
    for (int i = 0; i < n; ++i) {
      const int bin = std::min(bins - 1, static_cast<int>((a(i, 0) + 1.0) / 2.0 * bins));
      ++count[static_cast<std::size_t>(bin)];
      lp_sum[static_cast<std::size_t>(bin)] += std::exp(lp(i, 0));
    }
    int compared = 0;
    // interior bins only: at |a| -> 1 the density changes too fast within one bin for a bin average
    for (int b = 1; b < bins - 1; ++b) {
      if (count[static_cast<std::size_t>(b)] < 2000) continue;  // enough samples for a 5 % comparison
      const double density_mc = count[static_cast<std::size_t>(b)] / (n * (2.0 / bins));
      const double density_formula = lp_sum[static_cast<std::size_t>(b)] / count[static_cast<std::size_t>(b)];
      INFO("mean ", c[0], " log_std ", c[1], " bin ", b);
      CHECK(density_formula == doctest::Approx(density_mc).epsilon(0.06));
      ++compared;
    }
    CHECK(compared >= 3);
  }
  // two dimensions: the log-probability is the sum over dimensions
  Mat<double> p2(1, 4);
  p2 << 0.2, -0.4, -1.0, 0.3;
  Mat<double> a2(1, 2), l2(1, 1);
  Rng r2(5);
  TanhGaussian<2, double>::sample(p2, r2, a2, l2);
  Rng r1(5);
  double sum = 0;
  for (int k = 0; k < 2; ++k) {
    Mat<double> p1(1, 2), a1(1, 1), l1(1, 1);
    p1 << p2(0, k), p2(0, 2 + k);
    TanhGaussian<1, double>::sample(p1, r1, a1, l1);
    CHECK(a1(0, 0) == doctest::Approx(a2(0, k)));
    sum += l1(0, 0);
  }
  CHECK(l2(0, 0) == doctest::Approx(sum));
  // the log-std is clamped to [-20, 2]: a raw 5 samples as 2
  Mat<double> pc(1, 2), pc2(1, 2);
  pc << 0.1, 5.0;
  pc2 << 0.1, 2.0;
  Mat<double> ac(1, 1), lc(1, 1), ac2(1, 1), lc2(1, 1);
  Rng q1(3), q2(3);
  TanhGaussian<1, double>::sample(pc, q1, ac, lc);
  TanhGaussian<1, double>::sample(pc2, q2, ac2, lc2);
  CHECK(ac(0, 0) == ac2(0, 0));
  CHECK(lc(0, 0) == lc2(0, 0));
}

TEST_CASE("tanh-Gaussian: reparameterised gradient by finite differences (double)") {
  const int B = 4;
  Rng init(1);
  Mat<double> params(B, 4);
  for (Eigen::Index i = 0; i < params.size(); ++i) params.data()[i] = init.uniform(-1.2, 1.2);
  params(0, 2) = -25.0;  // below the clamp: no gradient to that log-std
  Mat<double> wa(B, 2), wl(B, 1);
  for (Eigen::Index i = 0; i < wa.size(); ++i) wa.data()[i] = init.normal();
  for (Eigen::Index i = 0; i < wl.size(); ++i) wl.data()[i] = init.normal();
  auto loss = [&]() {
    Rng noise(9);
    Mat<double> a(B, 2), lp(B, 1);
    TanhGaussian<2, double>::sample(params, noise, a, lp);
    return (a.array() * wa.array()).sum() + (lp.array() * wl.array()).sum();
  };
  Rng noise(9);
  Mat<double> a(B, 2), lp(B, 1), dp(B, 4);
  TanhGaussian<2, double>::Cache c;
  TanhGaussian<2, double>::sample(params, noise, a, lp, &c);
  TanhGaussian<2, double>::backward(c, wa, wl, dp);
  CHECK(dp(0, 2) == 0.0);
  CHECK(test::fd_error(params, dp, loss) < 1e-6);
}

TEST_CASE("SAC: the TD target on a hand-made batch") {
  Rng init(2);
  SacConfig cfg = test_config();
  cfg.initial_alpha = 0.5;
  DSac sac(cfg, StateEncoder<2, double>{}, init, 4);
  // target critics that output constants: Q1' = 3, Q2' = 5 (min 3)
  for (auto* q : {&sac.q1_target, &sac.q2_target}) {
    auto& last = boost::hana::at_c<1>(q->lins);
    last.weight.value.setZero();
    last.bias.value(0, 0) = q == &sac.q1_target ? 3.0 : 5.0;
  }
  Rng data(3);
  auto b = state_batch(data, 3);
  b.rewards << 1.0f, -2.0f, 0.5f;
  b.terminated << 0, 1, 0;
  b.truncated << 0, 0, 1;  // a time limit still bootstraps
  // the log-probabilities of a' come from the actor on s' with the agent's generator: recompute them
  Rng copy = sac.rng;
  Mat<double> emb_next = b.next_obs.states.cast<double>(), params(3, 4), a_next(3, 2), lp_next(3, 1);
  sac.actor.forward(emb_next, params, nn::Mode::train);
  TanhGaussian<2, double>::sample(params, copy, a_next, lp_next);
  const Mat<double> y = sac.td_target(b);
  CHECK(y(0, 0) == doctest::Approx(1.0 + 0.9 * (3.0 - 0.5 * lp_next(0, 0))));
  CHECK(y(1, 0) == doctest::Approx(-2.0));  // terminal: the reward alone
  CHECK(y(2, 0) == doctest::Approx(0.5 + 0.9 * (3.0 - 0.5 * lp_next(2, 0))));
  // a reward scale multiplies the rewards alone (the same draws: the generator put back)
  sac.rng = Rng(0);
  const Mat<double> y1 = sac.td_target(b);
  sac.config.reward_scale = 4.0;
  sac.rng = Rng(0);
  const Mat<double> y4 = sac.td_target(b);
  for (Eigen::Index i = 0; i < 3; ++i) CHECK(y4(i, 0) - y1(i, 0) == doctest::Approx(3.0 * b.rewards(i, 0)));
  SacConfig bad = test_config();
  bad.reward_scale = 0.0;
  CHECK_THROWS_WITH_AS(bad.validate(), doctest::Contains("reward_scale must be positive"), InvalidArgument);
}

TEST_CASE("SAC: critic and actor gradients by finite differences; the actor step freezes the critics") {
  Rng init(5);
  DSac sac(test_config(), StateEncoder<2, double>{}, init, 6);
  Rng data(7);
  const auto b = state_batch(data, 5);
  check_critic_gradient(sac, b, sac.q1);
  const Mat<double> y = sac.td_target(b);
  // the critics' gradients of this target, which the actor's backward must keep
  const auto pass = sac.critic_gradients(b, y);
  CHECK(pass.loss == doctest::Approx(sac.critic_loss(b, y)).epsilon(1e-12));
  // the actor loss in the actor's parameters, the noise replayed from a copy of the generator
  const Mat<double> emb = pass.embedding;
  const Rng start = sac.rng;
  const auto q_before = snapshot(sac.q1);
  sac.actor_loss(emb, true);
  // the critics' gradients are the critic step's, untouched by the actor's backward
  std::vector<Mat<double>> critic_grads;
  sac.q1.for_each_param([&](const std::string&, auto& p) { critic_grads.push_back(p.grad); });
  sac.critic_gradients(b, y);
  std::size_t i = 0;
  sac.q1.for_each_param([&](const std::string&, auto& p) { CHECK((p.grad - critic_grads[i++]).norm() == 0.0); });
  sac.rng = start;
  sac.actor_loss(emb, true);
  auto actor_loss = [&]() {
    sac.rng = start;
    return sac.actor_loss(emb, false);
  };
  sac.actor.for_each_param([&](const std::string& name, auto& p) {
    INFO(name);
    const Mat<double> g = p.grad;
    CHECK(test::fd_error(p.value, g, actor_loss) < 1e-6);
  });
  // an actor step moves the actor and nothing else
  const auto actor_before = snapshot(sac.actor);
  const auto q2_before = snapshot(sac.q2);
  sac.rng = start;
  sac.actor_step(emb);
  CHECK(snapshot(sac.q1) == q_before);
  CHECK(snapshot(sac.q2) == q2_before);
  CHECK(snapshot(sac.actor) != actor_before);
}

TEST_CASE("SAC: the encoder learns from the critic loss only, by finite differences (double encoder)") {
  // A double-precision cloud encoder with BatchNorm-free layers and a state: the critic loss's gradient in the
  // encoder's parameters by finite differences; the actor step leaves the encoder untouched.
  Rng init(8);
  using S = Sac<MeanCloudEncoder, 2, DHead, DHead>;
  S sac(test_config(), MeanCloudEncoder(init), init, 9);
  Rng data(10);
  TransitionBatch<3, 1, 2> b;
  for (auto* ob : {&b.obs, &b.next_obs}) {
    ob->states.resize(3, 1);
    for (int i = 0; i < 3; ++i) {
      PointCloud<3> c;
      for (int p = 0; p < 4 + i; ++p) {
        float q[3] = {static_cast<float>(data.normal()), static_cast<float>(data.normal()), static_cast<float>(data.normal())};
        c.push_back(q);
      }
      ob->clouds.push_back(c.view());
      ob->states(i, 0) = static_cast<float>(data.normal());
    }
    ob->batch = 3;
  }
  b.actions = Mat<float>::Random(3, 2) * 0.8f;
  b.rewards = Mat<float>::Random(3, 1);
  b.terminated = Mat<float>::Zero(3, 1);
  b.truncated = Mat<float>::Zero(3, 1);
  check_critic_gradient(sac, b, sac.encoder);
  const auto enc_before = snapshot(sac.encoder);
  sac.actor_step(sac.critic_gradients(b, sac.td_target(b)).embedding);
  CHECK(snapshot(sac.encoder) == enc_before);
}

TEST_CASE("SAC: the temperature moves toward the target entropy") {
  Rng data(12);
  const auto b = state_batch(data, 16);
  for (const double target : {+20.0, -20.0}) {
    Rng init(11);
    SacConfig cfg = test_config();
    cfg.target_entropy = target;
    DSac sac(cfg, StateEncoder<2, double>{}, init, 1);
    const double before = sac.alpha();
    sac.update(b);
    // the policy's entropy (a few nats at most for 2 squashed dimensions) is below +20: alpha must grow to
    // push it up; it is far above -20: alpha must shrink
    if (target > 0)
      CHECK(sac.alpha() > before);
    else
      CHECK(sac.alpha() < before);
    cfg.learn_alpha = false;
    Rng init2(11);
    DSac fixed(cfg, StateEncoder<2, double>{}, init2, 1);
    fixed.update(b);
    CHECK(fixed.alpha() == doctest::Approx(0.3));
  }
}

TEST_CASE("learning-rate schedule: constant, then linear to the final factor; bad settings are refused") {
  const LrSchedule constant;
  CHECK(constant.constant());
  for (const std::int64_t u : {0, 1, 1000000}) CHECK(constant.factor(u) == 1.0);
  const auto s = LrSchedule::linear_decay(100, 0.5, 0.1);
  CHECK(s.begin == 50);
  CHECK(s.end == 100);
  CHECK_FALSE(s.constant());
  CHECK(s.factor(0) == 1.0);
  CHECK(s.factor(50) == 1.0);
  CHECK(s.factor(75) == doctest::Approx(0.55).epsilon(1e-15));
  CHECK(s.factor(99) == doctest::Approx(1.0 - 0.9 * 49.0 / 50.0).epsilon(1e-15));
  CHECK(s.factor(100) == doctest::Approx(0.1).epsilon(1e-15));
  CHECK(s.factor(5000) == doctest::Approx(0.1).epsilon(1e-15));
  // begin == end: a step to the final factor there
  const LrSchedule step{3, 3, 0.25};
  CHECK(step.factor(2) == 1.0);
  CHECK(step.factor(3) == 0.25);
  CHECK_THROWS_WITH_AS((LrSchedule{5, 4, 0.5}.validate()), doctest::Contains("begin 5, end 4"), InvalidArgument);
  CHECK_THROWS_WITH_AS((LrSchedule{0, 4, -0.5}.validate()), doctest::Contains("final_factor"), InvalidArgument);
  CHECK_THROWS_WITH_AS(LrSchedule::linear_decay(10, 1.5, 0.1), doctest::Contains("start_fraction"), InvalidArgument);
  CHECK_THROWS_WITH_AS(LrSchedule::linear_decay(-1, 0.5, 0.1), doctest::Contains("total_updates"), InvalidArgument);
  SacConfig bad = test_config();
  bad.lr_schedule.final_factor = std::numeric_limits<double>::infinity();
  CHECK_THROWS_AS(bad.validate(), InvalidArgument);
  // the length of a run's schedule: the updates after the warm-up
  TrainerConfig tc;
  tc.total_steps = 10000;
  tc.warmup_steps = 1000;
  tc.updates_per_step = 0.5;
  CHECK(tc.planned_updates() == 4500);
  tc.warmup_steps = 20000;
  CHECK(tc.planned_updates() == 0);
}

TEST_CASE("SAC: every optimiser steps at its rate times the schedule's factor; at factor 0 nothing learns") {
  Rng data(21);
  const auto b = state_batch(data, 16);
  for (const int shards : {1, 2}) {
    CAPTURE(shards);
    SacConfig cfg = test_config();
    cfg.shards = shards;
    cfg.critic_lr = 2e-2;
    cfg.alpha_lr = 3e-2;
    cfg.lr_schedule = LrSchedule::linear_decay(4, 0.0, 0.5);  // factors 1, 0.875, 0.75, 0.625, then 0.5
    Rng init(5);
    DSac sac(cfg, StateEncoder<2, double>{}, init, 3);
    for (int u = 0; u < 3; ++u) sac.update(b);
    CHECK(sac.actor_opt.lr == doctest::Approx(1e-2 * 0.75).epsilon(1e-15));  // the rate of the third update
    CHECK(sac.critic_opt.lr == doctest::Approx(2e-2 * 0.75).epsilon(1e-15));
    CHECK(sac.alpha_opt.lr == doctest::Approx(3e-2 * 0.75).epsilon(1e-15));
    for (int u = 0; u < 3; ++u) sac.update(b);
    CHECK(sac.actor_opt.lr == doctest::Approx(1e-2 * 0.5).epsilon(1e-15));
    // a step to 0 after two updates: the online networks and the temperature move twice, then stay
    cfg.lr_schedule = LrSchedule{2, 2, 0.0};
    Rng init2(5);
    DSac frozen(cfg, StateEncoder<2, double>{}, init2, 3);
    auto online = [](DSac& a) {
      std::vector<double> v;
      auto add = [&](const std::string&, auto& p) { v.insert(v.end(), p.value.data(), p.value.data() + p.value.size()); };
      a.actor.for_each_param(add);
      a.q1.for_each_param(add);
      a.q2.for_each_param(add);
      a.log_alpha.for_each_param(add);
      return v;
    };
    const auto start = online(frozen);
    frozen.update(b);
    frozen.update(b);
    const auto moved = online(frozen);
    CHECK(moved != start);
    for (int u = 0; u < 3; ++u) frozen.update(b);
    CHECK(online(frozen) == moved);
    CHECK(frozen.updates == 5);
  }
}

TEST_CASE("SAC: Polyak averaging of the target encoder's parameters and BatchNorm buffers, and the critics'") {
  Rng init(13);
  using S = Sac<DPointNet, 1, MlpHead<nn::ELU, 8>, MlpHead<nn::ELU, 8>>;
  SacConfig cfg;
  cfg.tau = 0.25;
  S sac(cfg, DPointNet(init), init, 2);
  // make the target differ from the online networks
  sac.target_encoder.for_each_param([](const std::string&, auto& p) { p.value.setConstant(0.5f); });
  sac.target_encoder.for_each_buffer([](const std::string&, auto& p) { p.value.setConstant(2.0f); });
  sac.q1_target.for_each_param([](const std::string&, auto& p) { p.value.setConstant(-1.0f); });
  Rng data(14);
  TransitionBatch<3, 1, 1> b;
  for (auto* ob : {&b.obs, &b.next_obs}) {
    ob->states.resize(4, 1);
    for (int i = 0; i < 4; ++i) {
      PointCloud<3> c;
      for (int p = 0; p < 10; ++p) {
        float q[3] = {static_cast<float>(data.normal()), static_cast<float>(data.normal()), static_cast<float>(data.normal())};
        c.push_back(q);
      }
      ob->clouds.push_back(c.view());
      ob->states(i, 0) = 0.1f * static_cast<float>(i);
    }
    ob->batch = 4;
  }
  b.actions = Mat<float>::Zero(4, 1);
  b.rewards = Mat<float>::Ones(4, 1);
  b.terminated = b.truncated = Mat<float>::Zero(4, 1);
  // the target encoder runs in train mode on s' (as the reference), so its BatchNorm statistics move first
  auto target_after_forward = sac.target_encoder;
  Mat<float> scratch(4, DPointNet::output_width);
  target_after_forward.forward(b.next_obs, scratch, nn::Mode::train, nullptr);
  std::vector<Mat<double>> target_buf;
  target_after_forward.for_each_buffer([&](const std::string&, auto& p) { target_buf.push_back(p.value.template cast<double>()); });
  sac.update(b);
  std::vector<Mat<double>> online;
  sac.encoder.for_each_param([&](const std::string&, auto& p) { online.push_back(p.value.template cast<double>()); });
  std::size_t i = 0;
  sac.target_encoder.for_each_param([&](const std::string& name, auto& p) {
    INFO(name);
    const Mat<double> expect = (0.75 * Mat<double>::Constant(p.value.rows(), p.value.cols(), 0.5) + 0.25 * online[i++]);
    CHECK((p.value.template cast<double>() - expect).cwiseAbs().maxCoeff() < 1e-6);
  });
  std::vector<Mat<double>> online_buf;
  sac.encoder.for_each_buffer([&](const std::string&, auto& p) { online_buf.push_back(p.value.template cast<double>()); });
  REQUIRE(online_buf.size() == 2);  // the BatchNorm running mean and variance
  i = 0;
  sac.target_encoder.for_each_buffer([&](const std::string& name, auto& p) {
    INFO(name);
    const Mat<double> expect = 0.75 * target_buf[i] + 0.25 * online_buf[i];
    ++i;
    CHECK((p.value.template cast<double>() - expect).cwiseAbs().maxCoeff() < 1e-6);
  });
  std::vector<Mat<double>> q1v;
  sac.q1.for_each_param([&](const std::string&, auto& p) { q1v.push_back(p.value.template cast<double>()); });
  i = 0;
  sac.q1_target.for_each_param([&](const std::string&, auto& p) {
    const Mat<double> expect = 0.75 * Mat<double>::Constant(p.value.rows(), p.value.cols(), -1.0) + 0.25 * q1v[i++];
    CHECK((p.value.template cast<double>() - expect).cwiseAbs().maxCoeff() < 1e-6);
  });
}

TEST_CASE("PointNet encoder: each cloud's max-pool takes the first maximum of its points' features") {
  // against the plain loop over features then points, with ties (repeated points), one-point clouds and
  // clouds of several lengths; the gradient of a pooled feature goes to the point it was taken from
  using Enc = encoder::PointNetEncoder<3, 1, nn::NoNorm, 6, 4>;
  Rng init(21), data(22);
  Enc enc(init);
  CloudBatch<3> clouds;
  for (int n : {1, 7, 3, 12}) {
    PointCloud<3> c;
    for (int p = 0; p < n; ++p) {
      float q[3] = {static_cast<float>(data.normal()), static_cast<float>(data.normal()), static_cast<float>(data.normal())};
      c.push_back(q);
      if (p % 3 == 1) c.push_back(q);  // a repeated point: equal features, the first must win
    }
    clouds.push_back(c.view());
  }
  const Index B = clouds.size(), N = clouds.total_points();
  Mat<float> state(B, 1);
  for (Index b = 0; b < B; ++b) state(b, 0) = 0.3f * static_cast<float>(b);
  Mat<float> out(B, Enc::output_width);
  Enc::Cache c;
  enc.forward(clouds.view(), state, out, nn::Mode::train, &c);
  Mat<float> pts(N, 3), feat(N, Enc::D);
  for (Index i = 0; i < N; ++i)
    for (int k = 0; k < 3; ++k) pts(i, k) = clouds.view().data[i * 3 + k];
  auto mlp = enc.mlp;
  mlp.forward(pts, feat, nn::Mode::train);
  int ties = 0;  // maxima that a later point equals (where taking the last maximum would differ)
  for (Index b = 0; b < B; ++b)
    for (int d = 0; d < Enc::D; ++d) {
      Index best = clouds.offsets()[b];
      for (Index i = best + 1; i < clouds.offsets()[b + 1]; ++i)
        if (feat(i, d) > feat(best, d)) best = i;
      for (Index i = best + 1; i < clouds.offsets()[b + 1]; ++i) ties += feat(i, d) == feat(best, d);
      INFO("cloud " << b << ", feature " << d);
      CHECK(c.argmax[static_cast<std::size_t>(b * Enc::D + d)] == best);
      CHECK(out(b, d) == feat(best, d));
    }
  CHECK(ties > 0);
  // d out(1, 2) / d (the last layer's bias, feature 2) is 1 through the chosen point, and no other bias moves;
  // the last layer's weight gradient in feature 2 is the chosen point's hidden activations
  Mat<float> dout = Mat<float>::Zero(B, Enc::output_width);
  dout(1, 2) = 1.0f;
  nn::zero_grad(enc);
  enc.backward(dout, c);
  const auto& last = boost::hana::back(enc.mlp.lins);
  for (int d = 0; d < Enc::D; ++d) CHECK(last.bias.grad(0, d) == (d == 2 ? 1.0f : 0.0f));
  const Index chosen = c.argmax[static_cast<std::size_t>(1 * Enc::D + 2)];
  const nn::CMatMap<float> hidden(c.mlp.a[0].data(), N, 6);
  CHECK(last.weight.grad.row(2) == hidden.row(chosen));
  CHECK(last.weight.grad.row(1).isZero());
}

TEST_CASE("SAC: the policy file reproduces the agent's deterministic actions; a wrong file is refused") {
  Rng init(15);
  using S = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 16>, MlpHead<nn::ReLU, 16>>;
  S sac(SacConfig{}, StateEncoder<3>{}, init, 1);
  const auto path = test::unique_temp_path("policy.safetensors");
  save_policy(sac, path);
  InferencePolicy<StateEncoder<3>, 1, MlpHead<nn::ReLU, 16>> policy;
  policy.load(path);
  ObsBatch<0, 3> obs;
  Rng r(1);
  for (int i = 0; i < 5; ++i) obs.push_back({{}, {float(r.normal()), float(r.normal()), float(r.normal())}});
  Mat<float> a1(5, 1), a2(5, 1);
  Rng n1(0), n2(0);
  sac.act(obs, a1, ActMode::deterministic, n1);
  policy.act(obs, a2);
  CHECK(a1 == a2);
  CHECK((a1.array().abs() < 1.0f).all());
  // deployed frozen (weights packed once; 40 rows, so the hidden layer's product takes the packed path)
  ObsBatch<0, 3> many;
  for (int i = 0; i < 40; ++i) many.push_back({{}, {float(r.normal()), float(r.normal()), float(r.normal())}});
  nn::Frozen<decltype(policy)> frozen(policy);
  Mat<float> b1(40, 1), b2(40, 1);
  for (int round = 0; round < 2; ++round) {
    policy.act(many, b1);
    frozen.act(many, b2);
    CHECK(b1 == b2);
  }
  InferencePolicy<StateEncoder<3>, 1, MlpHead<nn::ReLU, 32>> wider;
  CHECK_THROWS_WITH_AS(wider.load(path), doctest::Contains("actor.lins.0.weight"), ShapeError);
  std::filesystem::remove(path);
}

TEST_CASE("bootstrap confidence interval of a mean") {
  std::vector<double> v;
  Rng r(3);
  for (int i = 0; i < 400; ++i) v.push_back(r.normal(5.0, 2.0));
  const auto e = bootstrap_mean(v);
  // the normal-theory interval is mean +- 1.96 * 2 / sqrt(400) = +- 0.196
  CHECK(e.low < e.mean);
  CHECK(e.high > e.mean);
  CHECK(e.high - e.low == doctest::Approx(2 * 0.196).epsilon(0.15));
  CHECK(std::abs(e.mean - 5.0) < 0.4);
  CHECK_THROWS_AS(bootstrap_mean({}), InvalidArgument);
}

TEST_CASE("SAC learns Pendulum-v1 from its state in a short run") {
  // 4,000 steps with the zoo's settings at reduced widths: far from the -1,200 of a random policy
  Rng init(1);
  SacConfig sc;
  sc.tau = 0.005;
  sc.actor_lr = sc.critic_lr = sc.alpha_lr = 1e-3;
  sc.initial_alpha = 1.0;
  using S = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 64, 64>, MlpHead<nn::ReLU, 64, 64>>;
  S sac(sc, StateEncoder<3>{}, init, 1);
  std::vector<Pendulum> envs(1);
  VectorEnv<Pendulum> venv(std::move(envs));
  ReplayBuffer<0, 3, 1> replay(10000, 1, 1 << 24, 3);
  TrainerConfig tc;
  tc.total_steps = 4000;
  tc.warmup_steps = 100;
  tc.warmup_mode = ActMode::uniform;
  tc.updates_per_step = 1.0;
  tc.eval_every = 0;
  tc.eval_deterministic = true;
  tc.batch_size = 100;
  tc.eval_episodes = 10;
  tc.progress = false;
  Trainer<S, Pendulum, ReplayBuffer<0, 3, 1>> trainer(tc, sac, venv, replay, [] { return Pendulum(); });
  Rng noise(0);
  auto random_policy = [&](const auto&, nn::Out<float> a) {
    for (Eigen::Index i = 0; i < a.rows(); ++i) a(i, 0) = static_cast<float>(noise.uniform(-1, 1));
  };
  const auto random = evaluate<Pendulum>([] { return Pendulum(); }, 10, evaluation_seed(tc.seed, 0), random_policy);
  trainer.run();
  MESSAGE("random policy ", random.ret.mean, ", after 4,000 steps ", trainer.last_eval->ret.mean);
  CHECK(random.ret.mean < -900);
  CHECK(trainer.last_eval->ret.mean > -600);
}

TEST_CASE("evaluation seeds: apart from training seeds, different per run and per stream") {
  std::set<std::uint64_t> seen;
  for (std::uint64_t run = 0; run < 50; ++run)
    for (std::uint64_t stream = 0; stream < 4; ++stream) {
      const std::uint64_t s = evaluation_seed(run, stream);
      CHECK(s >= (std::uint64_t(1) << 63));  // a run's training episodes are seeded run + i, far below 2^63
      CHECK((s & 0xFFFFFFFFull) == 0);        // room for 2^32 episodes before the next hash could be reached
      CHECK(s == evaluation_seed(run, stream));
      seen.insert(s);
    }
  CHECK(seen.size() == 200);
  TrainerConfig tc;
  CHECK(tc.eval_seed == 0);  // 0: derived from the run's seed
}

TEST_CASE("a damaged pendulum state is refused before anything changes") {
  Pendulum p;
  p.reset(3);
  const auto good = p.save_state();
  auto steps = [&](std::int64_t n) {
    auto s = good;
    s.dynamics.steps = n;
    return s;
  };
  CHECK_THROWS_WITH_AS(p.load_state(steps(std::int64_t(1) << 40)), doctest::Contains("step count"), IoError);
  CHECK_THROWS_AS(p.load_state(steps(-1)), IoError);
  auto bad = good;
  bad.dynamics.theta = std::nan("");
  CHECK_THROWS_WITH_AS(p.load_state(bad), doctest::Contains("angle or angular velocity is not finite"), IoError);
  bad = good;
  bad.rng = Rng::State{};  // the all-zero xoshiro state (stuck at zero)
  CHECK_THROWS_WITH_AS(p.load_state(bad), doctest::Contains("generator state is not valid"), IoError);
  CHECK(p.save_state() == good);  // unchanged by the refusals
  p.load_state(good);
  CHECK(p.save_state() == good);
  PointCloudPendulum c;
  c.reset(4);
  auto cs = c.save_state();
  const auto before = cs;
  cs.camera_offset[1] = std::numeric_limits<double>::infinity();
  CHECK_THROWS_AS(c.load_state(cs), IoError);
  CHECK(c.save_state() == before);
}

namespace {
// counts what the loop tells its observers
template <class TrainerT>
struct CountingObserver : TrainingObserver<TrainerT> {
  int starts = 0, ends = 0;
  std::int64_t updates = 0, steps = 0, last_step = -1;
  std::vector<std::int64_t> evaluated;
  void on_start(TrainerT&) override { ++starts; }
  void on_update(TrainerT&, const UpdateInfo&) override { ++updates; }
  void on_step(TrainerT& t, std::int64_t before) override {
    CHECK(t.env_steps > before);
    ++steps;
    last_step = t.env_steps;
  }
  void on_evaluation(TrainerT& t, const EvalResult& r) override {
    CHECK(r.returns.size() == 2);
    evaluated.push_back(t.env_steps);
  }
  void on_end(TrainerT&) override { ++ends; }
};
}  // namespace

TEST_CASE("Trainer: an added observer sees every update, step and evaluation; the CSV files follow the columns' table") {
  Rng init(2);
  using S = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 16>, MlpHead<nn::ReLU, 16>>;
  S sac(SacConfig{}, StateEncoder<3>{}, init, 1);
  VectorEnv<Pendulum> venv(std::vector<Pendulum>(2));
  ReplayBuffer<0, 3, 1> replay(1000, 2, 1 << 20, 3);
  TrainerConfig tc;
  tc.total_steps = 300;
  tc.warmup_steps = 100;
  tc.updates_per_step = 0.5;
  tc.batch_size = 16;
  tc.eval_every = 100;
  tc.eval_episodes = 2;
  tc.log_every = 50;
  tc.progress = false;
  const auto dir = test::unique_temp_path("observers");
  std::filesystem::create_directories(dir);
  tc.eval_csv = (dir / "eval.csv").string();
  tc.loss_csv = (dir / "losses.csv").string();
  using T = Trainer<S, Pendulum, ReplayBuffer<0, 3, 1>>;
  T trainer(tc, sac, venv, replay, [] { return Pendulum(); });
  CountingObserver<T> seen;
  trainer.add_observer(seen);
  trainer.run();
  CHECK(seen.starts == 1);
  CHECK(seen.ends == 1);
  CHECK(seen.steps == 150);  // two environments: two steps per loop step
  CHECK(seen.last_step == 300);
  CHECK(seen.updates == sac.updates);
  CHECK(sac.updates == 100);  // 0.5 per step after the 100 warm-up steps
  CHECK(seen.evaluated == std::vector<std::int64_t>{100, 200, 300});  // none more at the end: 300 was evaluated
  // the files: the table's header, a row per evaluation and per log_every steps, read back by column name
  const auto ev = read_csv_columns<EvalRow>(dir / "eval.csv", {"env_steps", "episodes", "updates"});
  CHECK(ev[0] == std::vector<double>{100, 200, 300});
  CHECK(ev[1] == std::vector<double>{2, 2, 2});
  CHECK(ev[2] == std::vector<double>{0, 50, 100});
  const auto loss = read_csv_columns<LossRow>(dir / "losses.csv", {"env_steps", "critic_loss"});
  CHECK(loss[0] == std::vector<double>{50, 100, 150, 200, 250, 300});
  CHECK(loss[1][0] == 0.0);  // no update yet in the warm-up
  CHECK(loss[1][5] > 0.0);
  std::ifstream f(dir / "losses.csv");
  std::string header;
  std::getline(f, header);
  CHECK(header + "\n" == csv_header<LossRow>());
  CHECK(header.rfind("env_steps,updates,critic_loss,", 0) == 0);
  // a reader asks only for what the table has, and a file of the other table is refused naming its header
  CHECK_THROWS_WITH_AS(read_csv_columns<EvalRow>(dir / "eval.csv", {"no_such_column"}), doctest::Contains("no_such_column"),
                       InvalidArgument);
  CHECK_THROWS_WITH_AS(read_csv_columns<EvalRow>(dir / "losses.csv", {"env_steps"}), doctest::Contains("the header is"),
                       IoError);
  // a resumed run appends to its logs (the header once), but not to a file of other columns
  trainer.save_state(dir / "state.safetensors");
  // the state keeps the run's seconds of training: the resumed run's rows count on from them
  const double saved_seconds = io::SafeTensors::load(dir / "state.safetensors").get<double>("trainer.wall_seconds")[0];
  CHECK(saved_seconds >= read_csv_columns<EvalRow>(dir / "eval.csv", {"wall_seconds"})[0][2]);
  TrainerConfig more = tc;
  more.total_steps = 400;
  {
    T resumed(more, sac, venv, replay, [] { return Pendulum(); });
    resumed.load_state(dir / "state.safetensors");
    resumed.run();
    const auto again = read_csv_columns<EvalRow>(dir / "eval.csv", {"env_steps", "wall_seconds"});
    CHECK(again[0] == std::vector<double>{100, 200, 300, 400});
    CHECK(again[1][3] >= saved_seconds);
  }
  {
    // a piece that went on past its checkpoint (to 400) and was stopped: resumed from the checkpoint (300), the
    // run drops the logs' rows past 300 before it writes those steps again, so that each step has one row
    T resumed(more, sac, venv, replay, [] { return Pendulum(); });
    resumed.load_state(dir / "state.safetensors");
    resumed.run();
    CHECK(read_csv_columns<EvalRow>(dir / "eval.csv", {"env_steps"})[0] == std::vector<double>{100, 200, 300, 400});
    CHECK(read_csv_columns<LossRow>(dir / "losses.csv", {"env_steps"})[0] ==
          std::vector<double>{50, 100, 150, 200, 250, 300, 350, 400});
  }
  {
    // a row whose step cannot be read is refused, naming the file's line, and the file stays as it was
    std::ofstream bad(dir / "losses.csv", std::ios::app);
    bad << "x50,1,2\n";
  }
  const auto size_before = std::filesystem::file_size(dir / "losses.csv");
  {
    T resumed(more, sac, venv, replay, [] { return Pendulum(); });
    resumed.load_state(dir / "state.safetensors");
    CHECK_THROWS_WITH_AS(resumed.run(), doctest::Contains("losses.csv line 10 starts with 'x50'"), IoError);
    CHECK(std::filesystem::file_size(dir / "losses.csv") == size_before);
  }
  {
    std::ofstream other(dir / "eval.csv");
    other << "run,policy,seed\n";
  }
  T again(tc, sac, venv, replay, [] { return Pendulum(); });
  again.load_state(dir / "state.safetensors");
  CHECK_THROWS_WITH_AS(again.run(), doctest::Contains("has the header 'run,policy,seed'"), IoError);
  std::filesystem::remove_all(dir);
}

// what the loop needs of its parts, as concepts: the library's agents and modules model them, a type without a
// part does not
static_assert(TrainableAgent<DSac> && TrainableAgent<Sac<DPointNet, 2, DHead, DHead, nn::Sgd<float>>>);
static_assert(nn::CachedModule<DHead::Net<double, 3, 2>> && nn::StochasticModule<DPointNet> && RlEncoder<DPointNet>);
static_assert(nn::Optimizer<nn::Adam<double>> && !nn::Optimizer<int>);
static_assert(!nn::Module<Rng> && !TrainableAgent<DHead::Net<double, 3, 2>>);

TEST_CASE("Trainer: a demonstrator acts the first demo_steps steps, in both loops; its bad actions are refused") {
  using S = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 16>, MlpHead<nn::ReLU, 16>>;
  using R = ReplayBuffer<0, 3, 1>;
  using T = Trainer<S, Pendulum, R>;
  TrainerConfig tc;
  tc.total_steps = 160;
  tc.warmup_steps = 100;
  tc.demo_steps = 50;
  tc.warmup_mode = ActMode::uniform;
  tc.updates_per_step = 0.5;
  tc.batch_size = 16;
  tc.eval_every = 0;
  tc.eval_episodes = 1;
  tc.progress = false;
  // the demonstrator's action: the pendulum's state seen through the environment it is handed, with noise
  // from the trainer's generator (a spread of actions, not one constant)
  auto stored_actions = [&](bool overlap, std::vector<std::size_t>* calls) {
    Rng init(2);
    S sac(SacConfig{}, StateEncoder<3>{}, init, 1);
    VectorEnv<Pendulum> venv(std::vector<Pendulum>(2));
    R replay(1000, 2, 1 << 20, 3);
    TrainerConfig c = tc;
    c.overlap_acting = overlap;
    T trainer(c, sac, venv, replay, [] { return Pendulum(); });
    trainer.set_demonstrator([&, calls](std::size_t i, Pendulum& env, std::span<float> a, Rng& rng) {
      CHECK(&env == &venv.env(i));
      if (calls) calls->push_back(i);
      a[0] = static_cast<float>(std::clamp(0.5 + 0.1 * rng.normal(), 0.0, 1.0));
    });
    trainer.run();
    CHECK(sac.updates == 30);  // the warm-up still holds the updates back: 0.5 per step after step 100
    std::vector<std::int64_t> all(160);
    for (std::int64_t k = 0; k < 160; ++k) all[static_cast<std::size_t>(k)] = k;
    R::Batch b;
    replay.gather(all, b);
    return std::vector<float>(b.actions.data(), b.actions.data() + b.actions.size());
  };
  std::vector<std::size_t> calls;
  const auto sync = stored_actions(false, &calls);
  CHECK(calls.size() == 50);  // 25 loop steps of 2 environments, each asked once per step, in order
  for (std::size_t k = 0; k < calls.size(); ++k) CHECK(calls[k] == k % 2);
  std::set<float> demo;
  int uniform_below_zero = 0;
  for (std::size_t k = 0; k < 160; ++k) {
    if (k < 50) {  // transitions k = time * 2 + env: the first 50 are the demonstrator's
      CHECK(sync[k] >= 0.0f);
      CHECK(sync[k] <= 1.0f);
      demo.insert(sync[k]);
    } else if (k < 100 && sync[k] < 0.0f) {
      ++uniform_below_zero;  // then the uniform warm-up's, half of them below 0
    }
  }
  CHECK(demo.size() > 40);
  CHECK(uniform_below_zero > 10);
  // the loop beside the updates acts with the same demonstrator on the same steps: the same demonstrations
  const auto overlapped = stored_actions(true, nullptr);
  CHECK(std::equal(sync.begin(), sync.begin() + 50, overlapped.begin()));

  // where the demonstrations lie in the replay travels in the checkpoint; with demo_share the updates draw on
  // them (a resumed run too)
  {
    Rng init(2);
    S sac(SacConfig{}, StateEncoder<3>{}, init, 1);
    VectorEnv<Pendulum> venv(std::vector<Pendulum>(2));
    R replay(1000, 2, 1 << 20, 3);
    TrainerConfig c = tc;
    c.demo_share = 0.5;
    T trainer(c, sac, venv, replay, [] { return Pendulum(); });
    trainer.set_demonstrator([](std::size_t, Pendulum&, std::span<float> a, Rng&) { a[0] = 0.25f; });
    trainer.run();
    CHECK(sac.updates == 30);
    const auto dir = test::unique_temp_path("demos");
    std::filesystem::create_directories(dir);
    trainer.save_state(dir / "a.safetensors");
    const auto d = io::SafeTensors::load(dir / "a.safetensors").get<std::int64_t>("trainer.demo_transitions");
    CHECK(std::vector<std::int64_t>(d.begin(), d.end()) == std::vector<std::int64_t>{0, 50});
    c.total_steps = 200;
    T resumed(c, sac, venv, replay, [] { return Pendulum(); });  // past demo_steps: no demonstrator needed
    resumed.load_state(dir / "a.safetensors");
    resumed.run();
    CHECK(sac.updates == 50);
    resumed.save_state(dir / "b.safetensors");
    const auto e = io::SafeTensors::load(dir / "b.safetensors").get<std::int64_t>("trainer.demo_transitions");
    CHECK(std::vector<std::int64_t>(e.begin(), e.end()) == std::vector<std::int64_t>{0, 50});
    std::filesystem::remove_all(dir);
    TrainerConfig over = tc;
    over.demo_share = 1.5;
    CHECK_THROWS_WITH_AS(over.validate(), doctest::Contains("demo_share must be in [0, 1]"), InvalidArgument);
  }

  // demo_steps with no demonstrator, and a demonstrator's action outside [-1, 1], are refused naming them
  Rng init(2);
  S sac(SacConfig{}, StateEncoder<3>{}, init, 1);
  VectorEnv<Pendulum> venv(std::vector<Pendulum>(2));
  R replay(1000, 2, 1 << 20, 3);
  T none(tc, sac, venv, replay, [] { return Pendulum(); });
  CHECK_THROWS_WITH_AS(none.run(), doctest::Contains("no demonstrator is set"), InvalidArgument);
  T bad(tc, sac, venv, replay, [] { return Pendulum(); });
  bad.set_demonstrator([](std::size_t, Pendulum&, std::span<float> a, Rng&) { a[0] = 1.5f; });
  CHECK_THROWS_WITH_AS(bad.run(), doctest::Contains("demonstrator's action 0 for environment 0 at step 0 is 1.5"),
                       InvalidArgument);
  TrainerConfig negative = tc;
  negative.demo_steps = -1;
  CHECK_THROWS_AS(negative.validate(), InvalidArgument);
}
