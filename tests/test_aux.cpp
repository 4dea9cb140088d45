// PPRL+Aux: parameter counts of the paper's setting, the masks' properties, the loss against a plain
// double-precision evaluation and finite differences, the whole branch's backward against finite differences
// (double), and bad input.
#include <doctest/doctest.h>

#include <algorithm>
#include <filesystem>
#include <limits>
#include <memory>
#include <span>
#include <set>

#include "cloud_gen.hpp"
#include "nn_testing.hpp"
#include "temp_path.hpp"
#include "pprl/aux/reconstruction.hpp"
#include "pprl/io/state_dict.hpp"

using namespace pprl;
using namespace pprl::encoder;
using namespace pprl::aux;
using nn::Mat;
using nn::Mode;

namespace {
using PaperEncoder = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>>, KnnGrouper<32>, MiniPointNet<6, 384>,
                                       Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 47, ReferencePadding<-1>>;
using PaperAux = AuxPointPatchEncoder<PaperEncoder>;

// Small double-precision models for gradient checks: 8 points per patch, width 12, 2 encoder blocks, 1 decoder
// block; with and without colour.
template <int P>
using SmallEncoder = PointPatchEncoder<FarthestPointSampler<Ratio<1, 8>>, KnnGrouper<8>, MiniPointNet<P, 12, double>,
                                       Transformer<12, 2, 3, 2, nn::NormalisedResidual, nn::GELU, double>,
                                       nn::SequencePooling<12, double>, 0, ReferencePadding<-1>>;

// A recorded mask as an owned bool array.
std::unique_ptr<bool[]> copy_bools(const bool* src, std::size_t n) {
  std::unique_ptr<bool[]> out(new bool[n]);
  std::copy(src, src + n, out.get());
  return out;
}

CloudBatch<6> make_batch(std::initializer_list<Index> sizes, std::uint64_t seed) {
  return pprl::test::make_uniform_batch<6>(sizes, seed);
}
}  // namespace

TEST_CASE("the paper's PPRL+Aux encoder has 9,465,665 trainable parameters") {
  Rng rng(0);
  PaperAux model(rng);
  CHECK(nn::count_parameters(model) == 9465665);
  CHECK(nn::count_parameters(model.encoder) == 4951937);
  CHECK(nn::count_parameters(model.aux.decoder) == 4437504);
  CHECK(nn::count_parameters(model.aux.head) == 73920);
  std::vector<std::string> names;
  model.for_each_param([&](const std::string& n, auto&) { names.push_back(n); });
  CHECK(std::find(names.begin(), names.end(), "gpt_encoder.norm.weight") != names.end());
  CHECK(std::find(names.begin(), names.end(), "gpt_decoder.transformer_decoder.blocks.2.mlp.lins.1.bias") !=
        names.end());
  CHECK(names.back() == "prediction_head.bias");
  CHECK(std::set<std::string>(names.begin(), names.end()).size() == names.size());
  // the reference's dropout in every block
  CHECK(model.encoder.transformer.blocks[0].attn.dropout == doctest::Approx(0.1));
  CHECK(model.aux.decoder.blocks[2].attn.dropout == doctest::Approx(0.1));
}

TEST_CASE("mask counts follow the reference's float32 arithmetic") {
  CHECK(mask_counts(50).keep == 7);
  CHECK(mask_counts(50).masked == 30);
  CHECK(mask_counts(20).keep == 3);   // 20 * 0.15f = 3.0000001
  CHECK(mask_counts(20).masked == 11);  // 17 * 0.7f = 11.9
  CHECK(mask_counts(6).keep == 0);
  CHECK(mask_counts(6).masked == 4);
  CHECK(mask_counts(1).keep == 0);
  CHECK(mask_counts(1).masked == 0);
  CHECK(mask_counts(100).keep == 15);
  CHECK(mask_counts(100).masked == 59);  // 85 * 0.7f = 59.499999
}

TEST_CASE("masks: kept prefix, the masked fraction, causality, self-attention, padding") {
  const std::vector<Index> counts{50, 40, 44, 6};
  const Index L = 50;
  Rng rng(7);
  GptMasks m;
  m.build(counts, L, rng);
  const Index m_max = mask_counts(50).masked;
  for (Index b = 0; b < 4; ++b) {
    const auto [k, mm] = mask_counts(counts[b]);
    INFO("sample ", b);
    const bool* r = m.random() + b * L;
    CHECK(std::count(r, r + k, true) == 0);
    CHECK(std::count(r + k, r + counts[b], true) == mm);
    CHECK(std::count(r + counts[b], r + L, true) == std::min(L - counts[b], m_max - mm));
    for (Index t = 0; t < L; ++t) CHECK(m.key_padding()[b * L + t] == (t >= counts[b]));
    for (Index i = 0; i < L; ++i)
      for (Index j = 0; j < L; ++j) {
        const bool a = m.attn()[(b * L + i) * L + j];
        if (j > i) CHECK(a);                   // causal
        if (j == i) CHECK_FALSE(a);            // a token always sees itself
        if (j < i) CHECK(a == r[j]);           // a masked key is hidden from every later query
      }
    // every query sees at least one real key
    for (Index i = 0; i < L; ++i) {
      bool any = false;
      for (Index j = 0; j < L; ++j) any |= !m.view().masked(b, L, i, j);
      CHECK(any);
    }
  }
  // seeded: the same generator state draws the same masks, another draws others
  Rng same(7), other(8);
  GptMasks m2, m3;
  m2.build(counts, L, same);
  m3.build(counts, L, other);
  CHECK(std::equal(m.random(), m.random() + 4 * L, m2.random()));
  CHECK_FALSE(std::equal(m.random(), m.random() + 4 * L, m3.random()));
  // replaying a recorded mask reproduces it; an inconsistent one is an error that names the sample
  GptMasks replay;
  replay.build_from(counts, L, m.random());
  CHECK(std::equal(m.attn(), m.attn() + 4 * L * L, replay.attn()));
  auto bad = copy_bools(m.random(), static_cast<std::size_t>(4 * L));
  bad[1 * L + 2] = true;  // a kept-first position of sample 1
  CHECK_THROWS_WITH_AS(replay.build_from(counts, L, bad.get()), doctest::Contains("sample 1 hides position 2"),
                       InvalidArgument);
  bad[1 * L + 2] = false;
  bool* it = std::find(bad.get() + 3 * L, bad.get() + 3 * L + 6, true);
  REQUIRE(it != bad.get() + 3 * L + 6);
  *it = false;
  CHECK_THROWS_WITH_AS(replay.build_from(counts, L, bad.get()),
                       doctest::Contains("sample 3 hides 3 of its 6 real tokens"), InvalidArgument);
  CHECK_THROWS_AS(m.build({0}, 4, rng), InvalidArgument);
  // ratios outside [0, 1) would overrun the rows: refused, naming the setting
  CHECK_THROWS_WITH_AS(m.build(counts, L, rng, MaskOptions{1.0f, 0.15f}),
                       doctest::Contains("mask_ratio must be in [0, 1), got 1"), InvalidArgument);
  CHECK_THROWS_WITH_AS(m.build(counts, L, rng, MaskOptions{0.7f, -0.1f}),
                       doctest::Contains("keep_first_ratio must be in [0, 1)"), InvalidArgument);
}

namespace {
// The loss written out plainly in double: all pairs, first minimum on ties.
double plain_loss(const Mat<double>& pred, const Mat<double>& target, const std::vector<char>& pad, int K, int P) {
  double cd = 0, rgb = 0;
  const auto R = pred.rows();
  for (Eigen::Index g = 0; g < R; ++g) {
    if (pad[g]) continue;
    auto d = [&](const Mat<double>& a, int i, const Mat<double>& b, int j) {
      double s = 0;
      for (int k = 0; k < 3; ++k) s += (a(g, i * P + k) - b(g, j * P + k)) * (a(g, i * P + k) - b(g, j * P + k));
      return s;
    };
    for (int i = 0; i < K; ++i) {
      int best = 0;
      for (int j = 1; j < K; ++j)
        if (d(pred, i, target, j) < d(pred, i, target, best)) best = j;
      cd += d(pred, i, target, best) / K;
      for (int k = 3; k < P; ++k) rgb += std::pow(pred(g, i * P + k) - target(g, best * P + k), 2);
      int back = 0;
      for (int j = 1; j < K; ++j)
        if (d(target, i, pred, j) < d(target, i, pred, back)) back = j;
      cd += d(target, i, pred, back) / K;
    }
  }
  return 0.5 * cd / R + (P == 6 ? 0.1 * rgb / (R * K * 3.0) : 0.0);
}
}  // namespace

TEST_CASE("the Chamfer + colour loss equals its plain evaluation, and its gradient finite differences") {
  constexpr int K = 8, P = 6;
  Rng rng(11);
  const Eigen::Index R = 5;
  Mat<double> pred(R, K * P), target(R, K * P), dpred(R, K * P);
  for (Eigen::Index i = 0; i < pred.size(); ++i) {
    pred.data()[i] = rng.normal();
    target.data()[i] = rng.normal();
  }
  std::vector<char> pad{0, 0, 1, 0, 0};
  target.row(2).setZero();
  pred.row(2).setZero();
  ChamferColourLoss<K, P, double> loss;
  const LossValue v = loss.forward_backward(pred, target, reinterpret_cast<const bool*>(pad.data()), dpred);
  CHECK(v.total == doctest::Approx(plain_loss(pred, target, pad, K, P)).epsilon(1e-12));
  CHECK(v.total == doctest::Approx(0.5 * v.chamfer + 0.1 * v.colour).epsilon(1e-12));
  CHECK(dpred.row(2).cwiseAbs().maxCoeff() == 0.0);
  auto f = [&] { return plain_loss(pred, target, pad, K, P); };
  CHECK(pprl::test::fd_error(pred, dpred, f, 200) < 1e-6);
  // without colour: Chamfer only
  ChamferColourLoss<K, 3, double> xyz;
  Mat<double> p3(R, K * 3), t3(R, K * 3), d3(R, K * 3);
  for (Eigen::Index i = 0; i < p3.size(); ++i) {
    p3.data()[i] = rng.normal();
    t3.data()[i] = rng.normal();
  }
  const LossValue v3 = xyz.forward_backward(p3, t3, nullptr, d3);
  std::vector<char> none(R, 0);
  CHECK(v3.total == doctest::Approx(plain_loss(p3, t3, none, K, 3)).epsilon(1e-12));
  CHECK(v3.colour == 0.0);
  auto f3 = [&] { return plain_loss(p3, t3, none, K, 3); };
  CHECK(pprl::test::fd_error(p3, d3, f3, 120) < 1e-6);
}

template <int P>
void check_aux_gradients() {
  using Enc = SmallEncoder<P>;
  using Aux = MaskedReconstruction<Enc, 1>;
  Rng rng(5);
  Enc enc(rng);
  Aux aux(rng, 3);
  auto jitter = [&](const std::string&, nn::Param<double>& p) {
    for (Eigen::Index i = 0; i < p.size(); ++i) p.value.data()[i] += 0.05 * rng.normal();
  };
  enc.for_each_param(jitter);
  aux.for_each_param(jitter);
  const auto batch = make_batch({40, 56, 48}, 30);  // 5, 7 and 6 patches: padded, varied mask counts
  typename Aux::Cache cache;
  aux.forward(enc, batch.view(), Mode::train, cache);
  const auto recorded = copy_bools(cache.masks.random(), 3 * 7);
  const std::span<const bool> rm(recorded.get(), 3 * 7);
  auto loss = [&] { return aux.forward(enc, batch.view(), Mode::train, cache, rm).total; };
  const double l0 = loss();
  CHECK(std::isfinite(l0));
  CHECK(l0 > 0);
  nn::zero_grad(enc);
  nn::zero_grad(aux);
  aux.backward(enc, cache);
  auto check = [&](const std::string& name, nn::Param<double>& p) {
    if (name.rfind("pooling.", 0) == 0) {  // the RL pooling is not on the reconstruction path
      CHECK(p.grad.cwiseAbs().maxCoeff() == 0.0);
      return;
    }
    const Mat<double> g = p.grad;
    INFO("parameter ", name);
    CHECK(pprl::test::fd_error(p.value, g, loss, 6) < 1e-6);
  };
  enc.for_each_param(check);
  aux.for_each_param(check);
  // scaled backward accumulates
  nn::zero_grad(aux);
  aux.backward(enc, cache, 0.5);
  const Mat<double> half = aux.head.weight.grad;
  nn::zero_grad(aux);
  aux.backward(enc, cache);
  CHECK((aux.head.weight.grad * 0.5 - half).cwiseAbs().maxCoeff() < 1e-15);
}

TEST_CASE("PPRL+Aux backward matches finite differences (double), with and without colour") {
  SUBCASE("colour") { check_aux_gradients<6>(); }
  SUBCASE("xyz only") { check_aux_gradients<3>(); }
}

TEST_CASE("PPRL+Aux: Morton order, shifted input, and bad input") {
  using Enc = SmallEncoder<6>;
  using Aux = MaskedReconstruction<Enc, 1>;
  Rng rng(9);
  Enc enc(rng);
  Aux aux(rng);
  const auto batch = make_batch({40, 56}, 40);
  Aux::Cache c;
  aux.forward(enc, batch.view(), Mode::eval, c);
  REQUIRE(c.length == 7);
  // the sequence slots are each cloud's patches by descending Morton code, padding last
  for (Index b = 0; b < 2; ++b) {
    std::uint64_t prev = std::numeric_limits<std::uint64_t>::max();
    for (Index t = 0; t < c.length; ++t) {
      const Index g = c.slot[b * c.length + t];
      if (t >= c.counts[b]) {
        CHECK(g == -1);
        continue;
      }
      const float* p = batch.view().data + c.centres.values[g] * 6;
      const std::uint64_t code = kernels::morton_code(p[0], p[1], p[2]);
      CHECK(code <= prev);
      prev = code;
    }
  }
  // input position 0 is the start token with the start position; position t holds slot t - 1's token
  const auto x = c.x.view(2 * 7, 12), pos = c.pos.view(2 * 7, 12), tok = c.tokens.view(c.patches, 12);
  CHECK((x.row(0).array() == 1.0).all());
  CHECK((pos.row(7).array() == 1.0).all());
  CHECK((x.row(3) - tok.row(c.slot[2])).cwiseAbs().maxCoeff() == 0.0);
  CHECK((x.row(6).array() == -1.0).all());  // cloud 0 has 5 patches: position 6 is padding
  // padding positions have zero loss gradient
  const auto dpred = c.dpred.view(14, 8 * 6);
  CHECK(dpred.row(5).cwiseAbs().maxCoeff() == 0.0);
  CHECK(dpred.row(4).cwiseAbs().maxCoeff() > 0.0);

  SUBCASE("a cloud under the patch size") {
    const auto small = make_batch({40, 7}, 1);
    CHECK_THROWS_WITH_AS(aux.forward(enc, small.view(), Mode::train, c),
                         "PointPatchEncoder: cloud 1 has 7 points, fewer than the patch size 8", InvalidArgument);
  }
  SUBCASE("a recorded mask that does not fit the batch changes nothing") {
    const Rng fps_before = enc.rng;
    const auto mean_before = enc.tokenizer.bn1.running_mean.value;
    std::unique_ptr<bool[]> wrong(new bool[13]());
    CHECK_THROWS_WITH_AS(aux.forward(enc, batch.view(), Mode::train, c, std::span<const bool>(wrong.get(), 13)),
                         "MaskedReconstruction: the random mask has 13 values; this batch needs 2 x 7 = 14",
                         ShapeError);
    std::unique_ptr<bool[]> kept(new bool[14]());
    kept[0] = true;  // one masked token where sample 0 (5 patches) needs int(5 * 0.7) = 3
    CHECK_THROWS_WITH_AS(aux.forward(enc, batch.view(), Mode::train, c, std::span<const bool>(kept.get(), 14)),
                         doctest::Contains("sample 0 hides 1 of its 5 real tokens"), InvalidArgument);
    CHECK(enc.tokenizer.bn1.running_mean.value == mean_before);
    Rng a = enc.rng, b2 = fps_before;
    CHECK(a() == b2());
  }
  SUBCASE("an empty batch") {
    CloudBatch<6> empty;
    CHECK_THROWS_WITH_AS(aux.forward(enc, empty.view(), Mode::train, c), "MaskedReconstruction: the batch has no clouds",
                         InvalidArgument);
  }
  SUBCASE("NaN coordinates") {
    auto cloud = pprl::test::make_cloud<6>(40, pprl::test::Shape::uniform, 1);
    cloud(3, 2) = std::numeric_limits<float>::quiet_NaN();
    CloudBatch<6> bad;
    bad.push_back(cloud.view());
    CHECK_THROWS_WITH_AS(aux.forward(enc, bad.view(), Mode::train, c), "cloud 0: point 3 has a NaN coordinate (z)",
                         InvalidArgument);
  }
}

TEST_CASE("PPRL+Aux checkpoints: save, load into a fresh model, same loss; another configuration is refused") {
  using Enc = SmallEncoder<6>;
  using Model = AuxPointPatchEncoder<Enc, 1>;
  Rng a(21), b(22);
  Model trained(a, 1, 0.0), fresh(b, 1, 0.0);
  const auto batch = make_batch({40, 56}, 50);
  Model::Reconstruction::Cache c1, c2;
  const double l1 = trained.aux.forward(trained.encoder, batch.view(), Mode::eval, c1).total;
  const auto recorded = copy_bools(c1.masks.random(), 2 * 7);
  const std::span<const bool> mask(recorded.get(), 2 * 7);
  const auto path = test::unique_temp_path("aux_checkpoint.safetensors");
  io::save_state_dict(trained, path);
  CHECK(fresh.aux.forward(fresh.encoder, batch.view(), Mode::eval, c2, mask).total != doctest::Approx(l1));
  io::load_state_dict(fresh, path);
  CHECK(fresh.aux.forward(fresh.encoder, batch.view(), Mode::eval, c2, mask).total == l1);
  // a checkpoint of another configuration (a second decoder block) names the tensor the model lacks
  using Other = AuxPointPatchEncoder<Enc, 2>;
  Rng d(23);
  Other other(d, 1, 0.0);
  const auto other_path = test::unique_temp_path("aux_other.safetensors");
  io::save_state_dict(other, other_path);
  CHECK_THROWS_WITH_AS(io::load_state_dict(fresh, other_path),
                       doctest::Contains("gpt_decoder.transformer_decoder.blocks.1"), Error);
  std::filesystem::remove(path);
  std::filesystem::remove(other_path);
}

TEST_CASE("a training step's order (RL forward, aux forward, RL backward, aux backward) adds the two gradients") {
  using Enc = PointPatchEncoder<FarthestPointSampler<Ratio<1, 8>>, KnnGrouper<8>, MiniPointNet<6, 12, double>,
                                Transformer<12, 2, 3, 2, nn::NormalisedResidual, nn::GELU, double>,
                                nn::SequencePooling<12, double>, 5, ReferencePadding<-1>>;
  using Model = AuxPointPatchEncoder<Enc, 1>;
  Rng init(31);
  Model model(init, 1, 0.0);
  const auto batch = make_batch({40, 56}, 60);
  Mat<double> state = Mat<double>::Random(2, 5), out(2, 24), dout = Mat<double>::Random(2, 24);
  Model::Encoder::Cache ec;
  Model::Reconstruction::Cache ac;
  model.aux.forward(model.encoder, batch.view(), Mode::train, ac);
  const auto recorded = copy_bools(ac.masks.random(), 2 * 7);
  const std::span<const bool> mask(recorded.get(), 2 * 7);
  auto grads = [&] {
    std::vector<Mat<double>> g;
    model.for_each_param([&](const std::string&, nn::Param<double>& p) { g.push_back(p.grad); });
    return g;
  };
  // separately
  nn::zero_grad(model);
  model.encoder.forward(batch.view(), state, out, Mode::train, &ec);
  model.encoder.backward(dout, ec);
  const auto rl = grads();
  nn::zero_grad(model);
  model.aux.forward(model.encoder, batch.view(), Mode::train, ac, mask);
  model.aux.backward(model.encoder, ac);
  const auto ax = grads();
  // interleaved, sharing the tokenizer and blocks between the two passes
  nn::zero_grad(model);
  model.encoder.forward(batch.view(), state, out, Mode::train, &ec);
  model.aux.forward(model.encoder, batch.view(), Mode::train, ac, mask);
  model.encoder.backward(dout, ec);
  model.aux.backward(model.encoder, ac);
  const auto both = grads();
  REQUIRE(both.size() == rl.size());
  int touched_by_both = 0;
  for (std::size_t i = 0; i < both.size(); ++i) {
    const Mat<double> sum = rl[i] + ax[i];
    CHECK((both[i] - sum).cwiseAbs().maxCoeff() <= 1e-12 * std::max(1.0, sum.cwiseAbs().maxCoeff()));
    touched_by_both += rl[i].cwiseAbs().maxCoeff() > 0 && ax[i].cwiseAbs().maxCoeff() > 0;
  }
  CHECK(touched_by_both > 20);  // the tokenizer and the shared blocks
}

TEST_CASE("PPRL+Aux in parts (a sharded update): the parts' weighted losses and gradients are the whole batch's") {
  // random FPS starts and random masks: each part's generators continue where the previous part's stopped, so
  // that the parts draw what the whole batch draws; no dropout
  using Enc = PointPatchEncoder<FarthestPointSampler<Ratio<1, 8>, RandomStart>, KnnGrouper<8>, MiniPointNet<6, 12, double>,
                                Transformer<12, 2, 3, 2, nn::NormalisedResidual, nn::GELU, double>,
                                nn::SequencePooling<12, double>, 0, ReferencePadding<-1>>;
  using Model = AuxPointPatchEncoder<Enc, 1>;
  constexpr int sync = Model::Reconstruction::sync_points;
  static_assert(sync == 2);
  Rng init(17);
  Model whole(init, 4, 0.0);
  Model a = whole, b = whole;
  const auto all = make_batch({40, 64, 33, 48, 41}, 11);
  const auto first = make_batch({40, 64}, 11), second = make_batch({33, 48, 41}, 13);  // the same clouds
  const double scale = 0.7;
  Model::Reconstruction::Cache cw, ca, cb;
  nn::zero_grad(whole);
  const double lw = whole.aux.forward(whole.encoder, all.view(), Mode::train, cw).total;
  whole.aux.backward(whole.encoder, cw, scale);

  nn::zero_grad(a);
  nn::zero_grad(b);
  const Eigen::Index la = a.aux.prepare_part(a.encoder, first.view(), ca);
  b.encoder.rng = a.encoder.rng;
  const Eigen::Index lb = b.aux.prepare_part(b.encoder, second.view(), cb);
  const Eigen::Index L = std::max(la, lb);
  REQUIRE(L == cw.length);
  REQUIRE(la != lb);  // one part is padded beyond its own longest sequence
  std::array<std::array<nn::ChannelMoments, 2>, sync> parts;
  std::array<nn::ChannelMoments, sync> batch_stats;
  double loss_a = 0, loss_b = 0;
  for (int k = 0; k <= sync; ++k) {
    const nn::ChannelMoments* in = k > 0 ? &batch_stats[static_cast<std::size_t>(k - 1)] : nullptr;
    loss_a = a.aux.forward_stage(k, a.encoder, first.view(), ca, in, k < sync ? &parts[k][0] : nullptr, L).total;
    if (k == sync) b.aux.rng = a.aux.rng;
    loss_b = b.aux.forward_stage(k, b.encoder, second.view(), cb, in, k < sync ? &parts[k][1] : nullptr, L).total;
    if (k < sync) {
      nn::ChannelMoments::combine(parts[k].data(), 2, batch_stats[k]);
      a.encoder.track_stage(k, batch_stats[k]);
    }
  }
  // the parts' losses, each a mean over its own positions, weighted by their rows
  CHECK((2 * loss_a + 3 * loss_b) / 5 == doctest::Approx(lw).epsilon(1e-12));
  CHECK(loss_a != doctest::Approx(loss_b).epsilon(1e-3));
  std::array<std::array<nn::ChannelGradSums, 2>, sync> gparts;
  std::array<nn::ChannelGradSums, sync> gbatch;
  for (int k = 0; k <= sync; ++k) {
    const nn::ChannelGradSums* in = k > 0 ? &gbatch[static_cast<std::size_t>(k - 1)] : nullptr;
    a.aux.backward_stage(k, a.encoder, ca, scale * 2 / 5, in, k < sync ? &gparts[k][0] : nullptr);
    b.aux.backward_stage(k, b.encoder, cb, scale * 3 / 5, in, k < sync ? &gparts[k][1] : nullptr);
    if (k < sync) nn::ChannelGradSums::combine(gparts[k].data(), 2, gbatch[k]);
  }
  std::vector<const Mat<double>*> gw, g1, g2;
  whole.for_each_param([&](const std::string&, nn::Param<double>& p) { gw.push_back(&p.grad); });
  a.for_each_param([&](const std::string&, nn::Param<double>& p) { g1.push_back(&p.grad); });
  b.for_each_param([&](const std::string&, nn::Param<double>& p) { g2.push_back(&p.grad); });
  REQUIRE(gw.size() == g1.size());
  int nonzero = 0;
  for (std::size_t i = 0; i < gw.size(); ++i) {
    const Mat<double> sum = *g1[i] + *g2[i];
    const double m = gw[i]->cwiseAbs().maxCoeff();
    CHECK((*gw[i] - sum).cwiseAbs().maxCoeff() <= 1e-10 * std::max(1e-3, m));
    nonzero += m > 0;
  }
  CHECK(nonzero > 30);  // the tokenizer, the shared blocks, the decoder and the head
  // the running statistics: the whole batch's
  std::vector<const Mat<double>*> bw, b1;
  whole.for_each_buffer([&](const std::string&, nn::Buffer<double>& x) { bw.push_back(&x.value); });
  a.for_each_buffer([&](const std::string&, nn::Buffer<double>& x) { b1.push_back(&x.value); });
  REQUIRE(bw.size() == b1.size());
  for (std::size_t i = 0; i < bw.size(); ++i) CHECK((*bw[i] - *b1[i]).cwiseAbs().maxCoeff() <= 1e-12);
  // a length shorter than the part's longest sequence is refused
  Model c = whole;
  Model::Reconstruction::Cache cc;
  const Eigen::Index lc = c.aux.prepare_part(c.encoder, first.view(), cc);
  std::array<nn::ChannelMoments, sync> own;
  c.aux.forward_stage(0, c.encoder, first.view(), cc, nullptr, &own[0], lc);
  c.aux.forward_stage(1, c.encoder, first.view(), cc, &own[0], &own[1], lc);
  CHECK_THROWS_WITH_AS(c.aux.forward_stage(2, c.encoder, first.view(), cc, &own[1], nullptr, lc - 1),
                       doctest::Contains("shorter than this part's longest"), InvalidArgument);
}
