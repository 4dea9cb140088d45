// The PointPatchRL encoder: parameter counts of the paper's setting, shapes, bad input, the padding policies,
// and a finite-difference check of the whole encoder's backward in double precision.
#include <doctest/doctest.h>

#include "cloud_gen.hpp"
#include "nn_testing.hpp"
#include "pprl/encoder/encoder.hpp"

using namespace pprl;
using namespace pprl::encoder;
using nn::Mat;
using nn::Mode;

namespace {
// The paper's OpenCabinetDrawer setting: colour (P = 6), state 47, d 384, 3 blocks, 6 heads, MLP ratio 3.
using PaperEncoder = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>>, KnnGrouper<32>, MiniPointNet<6, 384>,
                                       Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 47, ReferencePadding<0>>;

// A small double-precision encoder for gradient checks: 8 points per patch, width 12, 2 blocks.
template <class Pad>
using SmallEncoder = PointPatchEncoder<FarthestPointSampler<Ratio<1, 8>>, KnnGrouper<8>, MiniPointNet<6, 12, double>,
                                       Transformer<12, 2, 3, 2, nn::NormalisedResidual, nn::GELU, double>,
                                       nn::SequencePooling<12, double>, 5, Pad>;

CloudBatch<6> make_batch(std::initializer_list<Index> sizes, std::uint64_t seed) {
  return pprl::test::make_uniform_batch<6>(sizes, seed);
}
}  // namespace

TEST_CASE("the paper's encoder has 4,951,937 trainable parameters and a 768-d output") {
  Rng rng(0);
  PaperEncoder enc(rng);
  CHECK(nn::count_parameters(enc) == 4951937);
  std::int64_t tokenizer = nn::count_parameters(enc.tokenizer);
  CHECK(tokenizer == 494848);
  CHECK(PaperEncoder::output_width == 768);
  std::vector<std::string> names;
  enc.for_each_param([&](const std::string& n, auto&) { names.push_back(n); });
  CHECK(names.front() == "tokenizer.mlp_1.lins.0.weight");
  CHECK(std::find(names.begin(), names.end(), "transformer_encoder.blocks.2.attn.in_proj_weight") != names.end());
  CHECK(names.back() == "state_embedder.bias");
}

TEST_CASE("encoder forward on a ragged batch: shapes, 50 patches for 800 points, finite output") {
  Rng rng(1);
  PaperEncoder enc(rng);
  const auto batch = make_batch({800, 640, 700}, 3);
  Mat<float> state = Mat<float>::Random(3, 47), out(3, 768);
  PaperEncoder::Cache cache;
  enc.forward(batch.view(), state, out, Mode::eval, &cache);
  CHECK(cache.centres.count(0) == 50);
  CHECK(cache.centres.count(1) == 40);
  CHECK(cache.length == 50);
  CHECK(out.allFinite());
  // the state half is exactly Linear(state)
  Mat<float> proj(3, 384);
  enc.state_embedder.forward(state, proj);
  CHECK((out.rightCols(384) - proj).cwiseAbs().maxCoeff() == 0.0f);
}

TEST_CASE("encoder bad input: small clouds, NaN, wrong state length, too-narrow clouds are errors") {
  Rng rng(2);
  PaperEncoder enc(rng);
  Mat<float> out(2, 768), state = Mat<float>::Zero(2, 47);
  SUBCASE("fewer than 32 points") {
    const auto batch = make_batch({800, 31}, 1);
    CHECK_THROWS_WITH_AS(enc.forward(batch.view(), state, out, Mode::eval),
                         "PointPatchEncoder: cloud 1 has 31 points, fewer than the patch size 32", InvalidArgument);
  }
  SUBCASE("NaN coordinate") {
    auto c = pprl::test::make_cloud<6>(100, pprl::test::Shape::uniform, 1);
    c(17, 1) = std::numeric_limits<float>::quiet_NaN();
    CloudBatch<6> batch;
    batch.push_back(pprl::test::make_cloud<6>(100, pprl::test::Shape::uniform, 2).view());
    batch.push_back(c.view());
    CHECK_THROWS_WITH_AS(enc.forward(batch.view(), state, out, Mode::eval),
                         "cloud 1: point 17 has a NaN coordinate (y)", InvalidArgument);
  }
  SUBCASE("state of the wrong length") {
    const auto batch = make_batch({100, 100}, 1);
    Mat<float> bad = Mat<float>::Zero(2, 46);
    CHECK_THROWS_WITH_AS(enc.forward(batch.view(), bad, out, Mode::eval),
                         doctest::Contains("state must be [2 x 47]"), ShapeError);
  }
  SUBCASE("output of the wrong shape") {
    const auto batch = make_batch({100, 100}, 1);
    Mat<float> small(2, 384);
    CHECK_THROWS_AS(enc.forward(batch.view(), state, small, Mode::eval), ShapeError);
  }
}

TEST_CASE("masked padding: a cloud's embedding does not depend on the other clouds of its batch") {
  Rng rng(3);
  SmallEncoder<MaskedPadding> masked(rng);
  Rng rng2(3);
  SmallEncoder<ReferencePadding<0>> reference(rng2);
  const auto alone = make_batch({40}, 10);
  const auto together = make_batch({40, 96}, 10);  // the second cloud has more patches: the first gets padding
  Mat<double> s1 = Mat<double>::Random(1, 5), s2(2, 5), o1(1, 24), o2(2, 24);
  s2.row(0) = s1.row(0);
  s2.row(1).setRandom();
  masked.forward(alone.view(), s1, o1, Mode::eval);
  masked.forward(together.view(), s2, o2, Mode::eval);
  CHECK((o1.row(0) - o2.row(0)).cwiseAbs().maxCoeff() < 1e-12);
  // the reference lets padding take part in attention and pooling, so the embedding changes
  reference.forward(alone.view(), s1, o1, Mode::eval);
  reference.forward(together.view(), s2, o2, Mode::eval);
  CHECK((o1.row(0) - o2.row(0)).cwiseAbs().maxCoeff() > 1e-6);
}

template <class Pad>
void check_encoder_gradients() {
  Rng rng(4);
  SmallEncoder<Pad> enc(rng);
  enc.for_each_param([&](const std::string&, nn::Param<double>& p) {
    for (Eigen::Index i = 0; i < p.size(); ++i) p.value.data()[i] += 0.05 * rng.normal();
  });
  const auto batch = make_batch({40, 56}, 20);  // 5 and 7 patches: the first cloud is padded
  Mat<double> state = Mat<double>::Random(2, 5), out(2, 24), R = Mat<double>::Random(2, 24);
  typename SmallEncoder<Pad>::Cache cache;
  auto loss = [&] {
    enc.forward(batch.view(), state, out, Mode::train, &cache);
    return (out.array() * R.array()).sum();
  };
  loss();
  nn::zero_grad(enc);
  enc.backward(R, cache);
  enc.for_each_param([&](const std::string& name, nn::Param<double>& p) {
    const Mat<double> g = p.grad;
    INFO("parameter ", name);
    CHECK(pprl::test::fd_error(p.value, g, loss, 6) < 1e-6);
  });
}

TEST_CASE("encoder backward matches finite differences (double), both padding policies") {
  check_encoder_gradients<MaskedPadding>();
  check_encoder_gradients<ReferencePadding<0>>();
}
