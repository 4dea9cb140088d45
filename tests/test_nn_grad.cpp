// Finite-difference checks in double precision of every backward pass: the input gradient and the gradient of
// every parameter, for each layer and for whole blocks, with masked attention, padding rows and dropout (its
// generator re-seeded before each forward, so every evaluation draws the same mask).
#include <doctest/doctest.h>

#include "nn_testing.hpp"
#include "pprl/nn.hpp"

using namespace pprl;
using namespace pprl::nn;
using pprl::test::fd_error;
using M = Mat<double>;

namespace {
constexpr double fd_tol = 1e-6;

M random(Eigen::Index r, Eigen::Index c, Rng& rng, double scale = 1.0) {
  M m(r, c);
  for (Eigen::Index i = 0; i < m.size(); ++i) m.data()[i] = scale * rng.normal();
  return m;
}

// Checks d loss / d x against dx and d loss / d p against every parameter's accumulated gradient.
template <class Module>
void check_all(Module& m, M& x, const M& dx, const std::function<double()>& loss) {
  {
    INFO("input gradient");
    CHECK(fd_error(x, dx, loss) < fd_tol);
  }
  m.for_each_param([&](const std::string& name, Param<double>& p) {
    const M g = p.grad;
    INFO("parameter ", name);
    CHECK(fd_error(p.value, g, loss) < fd_tol);
  });
}

// Randomises all parameters (so LayerNorm/BatchNorm affine terms are not the identity).
template <class Module>
void randomise(Module& m, Rng& rng) {
  m.for_each_param([&](const std::string&, Param<double>& p) {
    for (Eigen::Index i = 0; i < p.size(); ++i) p.value.data()[i] = 0.3 * rng.normal() + (p.value.data()[i] == 1.0);
  });
}
}  // namespace

TEST_CASE("Linear backward, with and without bias") {
  Rng rng(1);
  Linear<5, 4, double> lin(rng);
  Linear<5, 4, double, false> nobias(rng);
  M x = random(6, 5, rng), R = random(6, 4, rng), y(6, 4), dx(6, 5);
  auto loss = [&] {
    lin.forward(x, y);
    return (y.array() * R.array()).sum();
  };
  loss();
  zero_grad(lin);
  Out<double> dxo(dx);
  lin.backward(x, R, &dxo);
  check_all(lin, x, dx, loss);
  auto loss2 = [&] {
    nobias.forward(x, y);
    return (y.array() * R.array()).sum();
  };
  loss2();
  Out<double> dxo2(dx);
  nobias.backward(x, R, &dxo2);
  check_all(nobias, x, dx, loss2);
}

TEST_CASE("LayerNorm and BatchNorm backward (training and evaluation)") {
  Rng rng(2);
  M x = random(7, 6, rng), R = random(7, 6, rng), y(7, 6), dx(7, 6);
  LayerNorm<6, double> ln;
  randomise(ln, rng);
  LayerNorm<6, double>::Cache lc;
  auto loss = [&] {
    ln.forward(x, y, &lc);
    return (y.array() * R.array()).sum();
  };
  loss();
  Out<double> dxo(dx);
  ln.backward(x, R, lc, &dxo);
  check_all(ln, x, dx, loss);

  for (Mode mode : {Mode::train, Mode::eval}) {
    INFO((mode == Mode::train ? "train" : "eval"));
    BatchNorm<6, double> bn;
    randomise(bn, rng);
    bn.running_mean.value = random(1, 6, rng, 0.2);
    bn.running_var.value = (random(1, 6, rng, 0.2).array().abs() + 0.5).matrix();
    BatchNorm<6, double>::Cache bc;
    auto bloss = [&] {
      bn.forward(x, y, mode, &bc);
      return (y.array() * R.array()).sum();
    };
    bloss();
    zero_grad(bn);
    Out<double> dxb(dx);
    bn.backward(x, R, bc, &dxb);
    check_all(bn, x, dx, bloss);
  }
}

template <class Act>
void check_act(Rng& rng) {
  INFO(Act::name);
  M x = random(1, 50, rng, 2.0), R = random(1, 50, rng), y(1, 50), dx(1, 50);
  for (Eigen::Index i = 0; i < x.size(); ++i)
    if (std::abs(x(0, i)) < 1e-3) x(0, i) = 0.5;  // away from ReLU's / ELU's kink
  auto loss = [&] {
    activation_forward<Act, double>(x, y);
    return (y.array() * R.array()).sum();
  };
  loss();
  activation_backward<Act, double>(x, y, R, dx);
  CHECK(fd_error(x, dx, loss, 50) < fd_tol);
}

TEST_CASE("activation backward") {
  Rng rng(3);
  check_act<ReLU>(rng);
  check_act<GELU>(rng);
  check_act<ELU>(rng);
  check_act<Tanh>(rng);
}

namespace {
// Two samples of 5 tokens; sample 1 has its last two tokens padded; causal mask on sample 0.
struct Masks {
  bool kp[10] = {false, false, false, false, false, false, false, false, true, true};
  bool am[50] = {};
  Masks() {
    for (int i = 0; i < 5; ++i)
      for (int j = 0; j < 5; ++j) am[i * 5 + j] = j > i;
  }
  AttentionMask mask() const { return {kp, am}; }
};
}  // namespace

TEST_CASE("multi-head attention backward with key padding, attention mask and dropout") {
  Rng rng(4);
  Masks masks;
  for (double p : {0.0, 0.3}) {
    INFO("dropout ", p);
    MultiheadAttention<8, 2, double> mha(rng);
    randomise(mha, rng);
    mha.dropout = p;
    M x = random(10, 8, rng), R = random(10, 8, rng), y(10, 8), dx(10, 8);
    MultiheadAttention<8, 2, double>::Cache c;
    auto loss = [&] {
      mha.rng.reseed(77);
      mha.forward(x, y, 2, 5, masks.mask(), Mode::train, &c);
      return (y.array() * R.array()).sum();
    };
    loss();
    Out<double> dxo(dx);
    mha.backward(x, R, c, &dxo);
    check_all(mha, x, dx, loss);
  }
}

TEST_CASE("a fully masked query row is an error") {
  MultiheadAttention<8, 2, double> mha;
  bool kp[3] = {true, true, true};
  M x = M::Ones(3, 8), y(3, 8);
  CHECK_THROWS_WITH_AS(mha.forward(x, y, 1, 3, AttentionMask{kp, nullptr}, Mode::eval),
                       doctest::Contains("query 0 of sample 0 may attend to no key"), InvalidArgument);
}

template <class Style>
void check_block(Rng& rng, double p) {
  Masks masks;
  TransformerBlock<8, 2, 3, Style, GELU, double> block(rng);
  randomise(block, rng);
  block.set_dropout(p, p, 5);
  M x = random(10, 8, rng), R = random(10, 8, rng), y(10, 8), dx(10, 8);
  typename decltype(block)::Cache c;
  auto loss = [&] {
    block.set_dropout(p, p, 5);
    block.forward(x, y, 2, 5, masks.mask(), Mode::train, &c);
    return (y.array() * R.array()).sum();
  };
  loss();
  Out<double> dxo(dx);
  block.backward(x, R, c, &dxo);
  check_all(block, x, dx, loss);
}

TEST_CASE("transformer block backward in both styles, masked, with and without dropout") {
  Rng rng(5);
  for (double p : {0.0, 0.2}) {
    INFO("dropout ", p);
    check_block<NormalisedResidual>(rng, p);
    check_block<PreNorm>(rng, p);
  }
}

TEST_CASE("sequence pooling backward, with all tokens and with padding excluded") {
  Rng rng(6);
  Masks masks;
  for (bool use_mask : {false, true}) {
    INFO("masked ", use_mask);
    SequencePooling<8, double> pool(rng);
    randomise(pool, rng);
    M x = random(10, 8, rng), R = random(2, 8, rng), e(2, 8), dx(10, 8);
    SequencePooling<8, double>::Cache c;
    auto loss = [&] {
      pool.forward(x, e, 2, 5, use_mask ? masks.kp : nullptr, &c);
      return (e.array() * R.array()).sum();
    };
    loss();
    Out<double> dxo(dx);
    pool.backward(x, R, c, &dxo);
    check_all(pool, x, dx, loss);
    if (use_mask) {  // padding tokens get no weight and no gradient
      CHECK(dx.row(8).cwiseAbs().maxCoeff() == 0.0);
      CHECK(dx.row(9).cwiseAbs().maxCoeff() == 0.0);
    }
  }
}

TEST_CASE("max-pool over groups backward") {
  Rng rng(7);
  M x = random(12, 5, rng), R = random(3, 5, rng), y(3, 5), dx(12, 5);
  MaxPoolGroups<double>::Cache c;
  auto loss = [&] {
    MaxPoolGroups<double>::forward(x, y, 4, &c);
    return (y.array() * R.array()).sum();
  };
  loss();
  MaxPoolGroups<double>::backward(R, c, dx);
  CHECK(fd_error(x, dx, loss, 60) < fd_tol);
}

// An MLP's input and parameter gradients of sum(MLP(x) * R) (train mode) against finite differences, on random
// parameters, x and R of `rows` rows.
template <class Net>
void check_mlp_backward(Net& mlp, Eigen::Index rows, Rng& rng) {
  randomise(mlp, rng);
  M x = random(rows, Net::in_features, rng), R = random(rows, Net::out_features, rng), y(rows, Net::out_features),
    dx(rows, Net::in_features);
  typename Net::Cache c;
  auto loss = [&] {
    mlp.forward(x, y, Mode::train, &c);
    return (y.array() * R.array()).sum();
  };
  loss();
  Out<double> dxo(dx);
  mlp.backward(x, R, c, &dxo);
  check_all(mlp, x, dx, loss);
}

TEST_CASE("MLP backward without norm layers: ReLU (its activation in place) and ELU") {
  Rng rng(18);
  Mlp<double, NoNorm, ReLU, 3, 7, 6, 2> relu(rng);
  check_mlp_backward(relu, 11, rng);
  Mlp<double, NoNorm, ELU, 3, 7, 6, 2> elu(rng);
  check_mlp_backward(elu, 11, rng);
}

TEST_CASE("MLP backward with BatchNorm (train) and with LayerNorm") {
  Rng rng(8);
  Mlp<double, WithBatchNorm, ReLU, 3, 7, 6, 4> batch_norm(rng);
  check_mlp_backward(batch_norm, 9, rng);
  Mlp<double, WithLayerNorm, GELU, 3, 7, 4> layer_norm(rng);
  check_mlp_backward(layer_norm, 5, rng);
}

TEST_CASE("dropout: identity in evaluation, inverted scaling and the requested rate in training") {
  Dropout<double> d(0.25, 9);
  std::vector<double> x(20000, 1.0), y(20000);
  Dropout<double>::Cache c;
  d.forward(x.data(), y.data(), x.size(), Mode::eval, &c);
  CHECK(y == x);
  d.forward(x.data(), y.data(), x.size(), Mode::train, &c);
  std::size_t zeros = 0;
  for (double v : y) {
    CHECK((v == 0.0 || std::abs(v - 1.0 / 0.75) < 1e-12));
    zeros += v == 0.0;
  }
  CHECK(static_cast<double>(zeros) / 20000.0 == doctest::Approx(0.25).epsilon(0.05));
  CHECK_THROWS_AS(Dropout<double>(1.0), InvalidArgument);
}

TEST_CASE("Polyak averaging blends parameters and buffers; init schemes have the right ranges") {
  Rng rng(10);
  Mlp<double, WithBatchNorm, ReLU, 3, 4, 2> a(rng), b(rng);
  boost::hana::at_c<0>(b.norms).running_mean.value.setConstant(1.0);
  boost::hana::at_c<0>(a.norms).running_mean.value.setConstant(0.0);
  const M wa = boost::hana::at_c<0>(a.lins).weight.value, wb = boost::hana::at_c<0>(b.lins).weight.value;
  polyak_update(a, b, 0.01);
  CHECK((boost::hana::at_c<0>(a.lins).weight.value - (0.99 * wa + 0.01 * wb)).cwiseAbs().maxCoeff() < 1e-15);
  CHECK(boost::hana::at_c<0>(a.norms).running_mean.value(0, 0) == doctest::Approx(0.01));

  Linear<100, 50, double> l;
  l.reset(rng, Init::torch_default);
  CHECK(l.weight.value.cwiseAbs().maxCoeff() <= 0.1);
  CHECK(l.weight.value.cwiseAbs().maxCoeff() > 0.09);
  l.reset(rng, Init::trunc_normal);
  CHECK(l.bias.value.cwiseAbs().maxCoeff() == 0.0);
  const double sd = std::sqrt(l.weight.value.array().square().mean());
  CHECK(sd == doctest::Approx(0.02).epsilon(0.05));
  l.reset(rng, Init::xavier_uniform);
  CHECK(l.weight.value.cwiseAbs().maxCoeff() <= std::sqrt(6.0 / 150.0));
}
