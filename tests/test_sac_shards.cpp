// The sharded SAC update (SacConfig::shards): BatchNorm over a batch cut into parts against BatchNorm over the
// whole batch (forward, running statistics, backward); a sharded update against the whole-batch update on the
// same agent and batch (losses, parameter changes, BatchNorm buffers) for a PointPatch encoder, PPRL+Aux and a
// PointNet encoder, with the update's noise made negligible so that the two draw-order schemes compute the same thing;
// the same bits on 1, 2 and 3 threads (PPRL and PPRL+Aux); and a clear error for an encoder that cannot be cut.
#include <doctest/doctest.h>

#include <cstring>
#include <vector>

#if defined(_OPENMP)
#include <omp.h>
#endif

#include "pprl/aux/reconstruction.hpp"
#include "pprl/encoder/encoder.hpp"
#include "pprl/encoder/pointnet.hpp"
#include "pprl/rl/sac.hpp"
#include "tiny_batch.hpp"

using namespace pprl;
using namespace pprl::rl;
using pprl::nn::Mat;
using pprl::test::make_batch;

namespace {

template <class Padding, class Start>
using SmallNet = encoder::PointPatchEncoder<encoder::FarthestPointSampler<encoder::Ratio<1, 8>, Start>,
                                            encoder::KnnGrouper<8, kernels::ShortCloud::repeat_nearest>,
                                            encoder::MiniPointNet<6, 16, float, 8, 16, 32>, encoder::Transformer<16, 1, 2, 2>,
                                            nn::SequencePooling<16>, 3, Padding>;
using Head = MlpHead<nn::ELU, 16>;
using PatchSac = Sac<CloudEncoder<SmallNet<encoder::MaskedPadding, encoder::FixedStart<>>, 6>, 2, Head, Head>;
using AuxSac = Sac<AuxCloudEncoder<aux::AuxPointPatchEncoder<SmallNet<encoder::ReferencePadding<-1>, encoder::RandomStart>, 1>, 6>,
                   2, Head, Head>;
// PPRL+Aux with nothing random in its reconstruction pass (a fixed FPS start, no dropout, no random masks; set
// in quiet_agent), so that a sharded update and a whole-batch update draw the same
using QuietAuxSac = Sac<AuxCloudEncoder<aux::AuxPointPatchEncoder<SmallNet<encoder::ReferencePadding<-1>, encoder::FixedStart<>>, 1>, 6>,
                        2, Head, Head>;
using PointNetSac = Sac<CloudEncoder<encoder::PointNetEncoder<6, 3, nn::NoNorm, 16, 16>, 6>, 2, Head, Head>;
using BnPointNetSac = Sac<CloudEncoder<encoder::PointNetEncoder<6, 3, nn::WithBatchNorm, 8>, 6>, 2, Head, Head>;

// Every parameter and buffer value of the agent, in visiting order.
template <class SacT>
std::vector<float> state_of(SacT& sac) {
  std::vector<float> out;
  sac.for_each_param([&](const std::string&, nn::Param<float>& p) {
    out.insert(out.end(), p.value.data(), p.value.data() + p.value.size());
  });
  sac.for_each_buffer([&](const std::string&, nn::Buffer<float>& b) {
    out.insert(out.end(), b.value.data(), b.value.data() + b.value.size());
  });
  out.push_back(static_cast<float>(sac.log_alpha.value.value(0, 0)));
  return out;
}

// The update's noise made negligible: the actor's log-std outputs at the clamp's floor (std 2e-9), a fixed alpha
// of 1e-9 (so the log-probabilities, which carry the noise, weigh nothing), and Adam with eps 1 (each step then
// moves a parameter by about lr * 0.1 * its gradient, so that parameter changes compare gradients).
template <class SacT>
SacT quiet_agent(int shards) {
  SacConfig cfg;
  cfg.initial_alpha = 1e-9;
  cfg.learn_alpha = false;
  cfg.adam_eps = 1.0;
  cfg.actor_lr = cfg.critic_lr = 1e-2;
  cfg.shards = shards;
  Rng init(5);
  auto make_encoder = [&] {
    if constexpr (SacT::Encoder::has_aux)
      return typename SacT::Encoder(init, 7, /*dropout=*/0.0);
    else
      return typename SacT::Encoder(init, 7);
  };
  SacT sac(cfg, make_encoder(), init, 9);
  if constexpr (SacT::Encoder::has_aux) sac.encoder.net.aux.masking.mask_ratio = 0.0f;
  auto& last = boost::hana::at_c<SacT::Actor::depth - 1>(sac.actor.lins);
  last.weight.value.bottomRows(SacT::A).setZero();
  last.bias.value.rightCols(SacT::A).setConstant(-30.0f);
  return sac;
}

// Sharded and whole-batch updates from the same agent on the same batches: the same losses, parameter changes
// and buffers up to the order of the sums.
template <class SacT>
void check_against_whole(int shards) {
  SacT whole = quiet_agent<SacT>(1), cut = quiet_agent<SacT>(shards);
  const std::vector<float> start = state_of(whole);
  REQUIRE(start == state_of(cut));
  for (int u = 0; u < 3; ++u) {
    const auto batch = make_batch<SacT>(37, 100 + static_cast<std::uint64_t>(u));
    const UpdateInfo a = whole.update(batch), b = cut.update(batch);
    CHECK(b.critic_loss == doctest::Approx(a.critic_loss).epsilon(1e-4));
    CHECK(b.q_mean == doctest::Approx(a.q_mean).epsilon(1e-4));
    CHECK(b.actor_loss == doctest::Approx(a.actor_loss).epsilon(1e-4));
    CHECK(b.aux_loss == doctest::Approx(a.aux_loss).epsilon(1e-4));
    if constexpr (SacT::Encoder::has_aux) CHECK(a.aux_loss > 0.0);
  }
  const std::vector<float> pw = state_of(whole), pc = state_of(cut);
  REQUIRE(pw.size() == pc.size());
  double change = 0, diff = 0;
  for (std::size_t i = 0; i < pw.size(); ++i) {
    change += (static_cast<double>(pw[i]) - start[i]) * (static_cast<double>(pw[i]) - start[i]);
    diff += (static_cast<double>(pw[i]) - pc[i]) * (static_cast<double>(pw[i]) - pc[i]);
  }
  INFO("|change| " << std::sqrt(change) << ", |sharded - whole| " << std::sqrt(diff));
  CHECK(change > 1e-6);  // the updates moved the agent
  CHECK(std::sqrt(diff) < 1e-3 * std::sqrt(change));
}

// Sets the OpenMP team size (a no-op without OpenMP, where everything runs on one thread).
void set_threads(int n) {
#if defined(_OPENMP)
  omp_set_num_threads(n);
#else
  (void)n;
#endif
}

// The same agent and batches on 1, 2 and 3 threads: the same bits.
template <class SacT, class Make>
void check_threads(Make make) {
  std::vector<std::vector<float>> results;
  std::vector<double> losses;
  const int saved = default_threads();
  for (int threads : {1, 2, 3}) {
    set_threads(threads);
    SacT sac = make();
    double l = 0;
    for (int u = 0; u < 3; ++u) l += sac.update(make_batch<SacT>(29, 200 + static_cast<std::uint64_t>(u))).critic_loss;
    results.push_back(state_of(sac));
    losses.push_back(l);
  }
  set_threads(saved);
  CHECK(results[0] == results[1]);
  CHECK(results[0] == results[2]);
  CHECK(losses[0] == losses[1]);
  CHECK(losses[0] == losses[2]);
}

}  // namespace

TEST_CASE("BatchNorm over a batch cut into parts equals BatchNorm over the whole batch") {
  Rng rng(3);
  const Eigen::Index n = 101;
  Mat<double> x(n, 5), dy(n, 5);
  for (Eigen::Index i = 0; i < x.size(); ++i) {
    x.data()[i] = rng.normal() * 3.0 + 2.0;
    dy.data()[i] = rng.normal();
  }
  nn::BatchNorm<5, double> whole;
  for (int c = 0; c < 5; ++c) {
    whole.weight.value(0, c) = 0.5 + 0.1 * c;
    whole.bias.value(0, c) = -0.2 * c;
  }
  nn::BatchNorm<5, double> keeper = whole;
  const std::vector<Eigen::Index> cuts = {0, 30, 31, 80, 101};  // parts of 30, 1, 49 and 21 rows
  const std::size_t parts = cuts.size() - 1;
  std::vector<nn::BatchNorm<5, double>> layers(parts, whole);
  std::vector<nn::BatchNorm<5, double>::Cache> caches(parts);
  std::vector<nn::ChannelMoments> m(parts);
  Mat<double> y(n, 5), y_parts(n, 5), dx(n, 5), dx_parts(n, 5);
  nn::BatchNorm<5, double>::Cache wc;
  whole.forward(x, y, nn::Mode::train, &wc);
  for (std::size_t p = 0; p < parts; ++p) layers[p].moments(x.middleRows(cuts[p], cuts[p + 1] - cuts[p]), m[p]);
  nn::ChannelMoments batch;
  nn::ChannelMoments::combine(m.data(), parts, batch);
  CHECK(batch.n == n);
  for (int c = 0; c < 5; ++c) {
    CHECK(batch.mean[c] == doctest::Approx(x.col(c).mean()).epsilon(1e-12));
    const double var = (x.col(c).array() - x.col(c).mean()).square().sum();
    CHECK(batch.m2[c] == doctest::Approx(var).epsilon(1e-12));
  }
  for (std::size_t p = 0; p < parts; ++p) {
    Mat<double> out(cuts[p + 1] - cuts[p], 5);
    layers[p].forward_with(x.middleRows(cuts[p], out.rows()), out, batch, &caches[p]);
    y_parts.middleRows(cuts[p], out.rows()) = out;
  }
  keeper.track(batch);
  CHECK((y - y_parts).cwiseAbs().maxCoeff() < 1e-12);
  CHECK((whole.running_mean.value - keeper.running_mean.value).cwiseAbs().maxCoeff() < 1e-12);
  CHECK((whole.running_var.value - keeper.running_var.value).cwiseAbs().maxCoeff() < 1e-12);
  CHECK(keeper.num_batches_tracked == 1);

  whole.weight.grad.setZero();
  whole.bias.grad.setZero();
  nn::Out<double> dxo(dx);
  whole.backward(x, dy, wc, &dxo);
  std::vector<nn::ChannelGradSums> g(parts);
  for (std::size_t p = 0; p < parts; ++p) {
    layers[p].weight.grad.setZero();
    layers[p].bias.grad.setZero();
    layers[p].grad_sums(x.middleRows(cuts[p], cuts[p + 1] - cuts[p]), dy.middleRows(cuts[p], cuts[p + 1] - cuts[p]),
                        caches[p], g[p]);
  }
  nn::ChannelGradSums sums;
  nn::ChannelGradSums::combine(g.data(), parts, sums);
  Mat<double> wg = Mat<double>::Zero(1, 5), bg = Mat<double>::Zero(1, 5);
  for (std::size_t p = 0; p < parts; ++p) {
    Mat<double> out(cuts[p + 1] - cuts[p], 5);
    layers[p].backward_with(x.middleRows(cuts[p], out.rows()), dy.middleRows(cuts[p], out.rows()), caches[p], sums, out);
    dx_parts.middleRows(cuts[p], out.rows()) = out;
    wg += layers[p].weight.grad;
    bg += layers[p].bias.grad;
  }
  CHECK((dx - dx_parts).cwiseAbs().maxCoeff() < 1e-12);
  CHECK((wg - whole.weight.grad).cwiseAbs().maxCoeff() < 1e-10);
  CHECK((bg - whole.bias.grad).cwiseAbs().maxCoeff() < 1e-10);
  // the input gradient of a training BatchNorm sums to zero over the batch in every channel (it removes the mean)
  CHECK(dx_parts.colwise().sum().cwiseAbs().maxCoeff() < 1e-10);
  // statistics of another width are refused with the layer's name
  nn::ChannelMoments wrong;
  wrong.n = 10;
  wrong.mean = Eigen::ArrayXd::Zero(4);
  wrong.m2 = Eigen::ArrayXd::Ones(4);
  CHECK_THROWS_WITH_AS(keeper.track(wrong), doctest::Contains("BatchNorm::track"), InvalidArgument);
}

TEST_CASE("a sharded update computes the whole-batch update (PointPatch encoder with BatchNorm; PointNet)") {
  SUBCASE("PointPatch, 4 shards") { check_against_whole<PatchSac>(4); }
  SUBCASE("PointPatch, 37 shards of one cloud") { check_against_whole<PatchSac>(37); }
  SUBCASE("PointNet, 3 shards") { check_against_whole<PointNetSac>(3); }
  // the reconstruction loss in the parts, its sequences padded to the batch's longest (the clouds of make_batch
  // differ in size, so the parts' longest differ), weighted by the parts' rows
  SUBCASE("PPRL+Aux, 4 shards") { check_against_whole<QuietAuxSac>(4); }
  SUBCASE("PPRL+Aux, 37 shards of one cloud") { check_against_whole<QuietAuxSac>(37); }
}

TEST_CASE("a sharded update gives the same bits on 1, 2 and 3 threads") {
  SUBCASE("PointPatch, 5 shards") {
    check_threads<PatchSac>([] {
      SacConfig cfg;
      cfg.shards = 5;
      Rng init(1);
      return PatchSac(cfg, PatchSac::Encoder(init, 2), init, 3);
    });
  }
  SUBCASE("PPRL+Aux (random FPS starts, masks, dropout), 4 shards") {
    check_threads<AuxSac>([] {
      SacConfig cfg;
      cfg.shards = 4;
      Rng init(1);
      return AuxSac(cfg, AuxSac::Encoder(init, 2, 0.1), init, 3);
    });
  }
}

TEST_CASE("an encoder whose normalisation needs the whole batch refuses shards") {
  SacConfig cfg;
  cfg.shards = 2;
  Rng init(1);
  BnPointNetSac sac(cfg, BnPointNetSac::Encoder(init, 2), init, 3);
  const auto batch = make_batch<BnPointNetSac>(8, 1);
  CHECK_THROWS_WITH_AS(sac.update(batch), doctest::Contains("cannot run in shards"), InvalidArgument);
  sac.config.shards = 1;
  CHECK_NOTHROW(sac.update(batch));
  SacConfig bad;
  bad.shards = 0;
  CHECK_THROWS_WITH_AS(bad.validate(), doctest::Contains("shards must be >= 1"), InvalidArgument);
}
