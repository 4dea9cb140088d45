// The neural layers against PyTorch: fixtures written by tools/gen_nn_fixtures.py (torch.nn, float32) hold the
// inputs, weights, outputs and gradients; the C++ float layers must agree within 1e-5 relative to each
// tensor's largest value (rel_error in nn_testing.hpp).
#include <doctest/doctest.h>

#include "nn_testing.hpp"
#include "pprl/nn.hpp"

using namespace pprl;
using namespace pprl::nn;
using pprl::test::fixture;
using pprl::test::row_tensor;
using pprl::test::tensor;

namespace {
constexpr double tol = 1e-5;

// Loads every parameter of m from the fixture (names mapped by rename), and checks the gradients afterwards.
template <class M, class Rename>
void load_params(M& m, const io::SafeTensors& st, Rename rename) {
  m.for_each_param([&](const std::string& name, Param<float>& p) {
    const auto v = st.get<float>(rename(name));
    REQUIRE_MESSAGE(static_cast<Eigen::Index>(v.size()) == p.size(), name);
    std::copy(v.begin(), v.end(), p.value.data());
    p.zero_grad();
  });
}
template <class M, class Rename>
void check_param_grads(M& m, const io::SafeTensors& st, Rename rename) {
  m.for_each_param([&](const std::string& name, Param<float>& p) {
    const auto g = tensor(st, "grad." + rename(name), p.value.rows(), p.value.cols());
    INFO("parameter ", name);
    if (g.cwiseAbs().maxCoeff() < 1e-5f) {
      // Zero in exact arithmetic (the bias of a layer followed by BatchNorm or by a softmax): both sides hold
      // float rounding noise of sums of O(1) terms, so only their smallness can be compared.
      CHECK(p.grad.cwiseAbs().maxCoeff() < 1e-5f);
    } else {
      PPRL_CHECK_CLOSE(p.grad, g, tol);
    }
  });
}
const auto same = [](const std::string& s) { return s; };

// Per-sample [B, L, L] mask from PyTorch's [B*H, L, L] (the fixtures repeat it over heads).
std::vector<char> per_sample_mask(const io::SafeTensors& st, int B, int H, int L) {
  const auto m = st.get<std::uint8_t>("attn_mask");
  std::vector<char> out(static_cast<std::size_t>(B * L * L));
  for (int b = 0; b < B; ++b)
    for (int e = 0; e < L * L; ++e) out[b * L * L + e] = static_cast<char>(m[(b * H) * L * L + e]);
  return out;
}
}  // namespace

TEST_CASE("Linear matches torch.nn.Linear, with and without bias") {
  {
    const auto st = fixture("linear");
    Linear<7, 5> lin;
    load_params(lin, st, same);
    const auto x = tensor(st, "input", 4, 7);
    Mat<float> y(4, 5), dx(4, 7);
    lin.forward(x, y);
    PPRL_CHECK_CLOSE(y, tensor(st, "output", 4, 5), tol);
    Out<float> dxo(dx);
    lin.backward(x, tensor(st, "grad_output", 4, 5), &dxo);
    PPRL_CHECK_CLOSE(dx, tensor(st, "grad_input", 4, 7), tol);
    check_param_grads(lin, st, same);
  }
  {
    const auto st = fixture("linear_nobias");
    Linear<7, 5, float, false> lin;
    load_params(lin, st, same);
    const auto x = tensor(st, "input", 4, 7);
    Mat<float> y(4, 5), dx(4, 7);
    lin.forward(x, y);
    PPRL_CHECK_CLOSE(y, tensor(st, "output", 4, 5), tol);
    Out<float> dxo(dx);
    lin.backward(x, tensor(st, "grad_output", 4, 5), &dxo);
    PPRL_CHECK_CLOSE(dx, tensor(st, "grad_input", 4, 7), tol);
    check_param_grads(lin, st, same);
  }
}

TEST_CASE("LayerNorm matches torch.nn.LayerNorm") {
  const auto st = fixture("layernorm");
  LayerNorm<6> ln;
  load_params(ln, st, same);
  const auto x = tensor(st, "input", 5, 6);
  Mat<float> y(5, 6), dx(5, 6);
  LayerNorm<6>::Cache c;
  ln.forward(x, y, &c);
  PPRL_CHECK_CLOSE(y, tensor(st, "output", 5, 6), tol);
  Out<float> dxo(dx);
  ln.backward(x, tensor(st, "grad_output", 5, 6), c, &dxo);
  PPRL_CHECK_CLOSE(dx, tensor(st, "grad_input", 5, 6), tol);
  check_param_grads(ln, st, same);
}

TEST_CASE("BatchNorm matches torch.nn.BatchNorm1d in training and evaluation") {
  SUBCASE("train: batch statistics, running statistics updated with momentum 0.1 and unbiased variance") {
    const auto st = fixture("batchnorm_train");
    BatchNorm<4> bn;
    load_params(bn, st, same);
    bn.running_mean.value = row_tensor(st, "running_mean_before");
    bn.running_var.value = row_tensor(st, "running_var_before");
    const auto x = tensor(st, "input", 10, 4);
    Mat<float> y(10, 4), dx(10, 4);
    BatchNorm<4>::Cache c;
    bn.forward(x, y, Mode::train, &c);
    PPRL_CHECK_CLOSE(y, tensor(st, "output", 10, 4), tol);
    PPRL_CHECK_CLOSE(bn.running_mean.value, row_tensor(st, "running_mean_after"), tol);
    PPRL_CHECK_CLOSE(bn.running_var.value, row_tensor(st, "running_var_after"), tol);
    Out<float> dxo(dx);
    bn.backward(x, tensor(st, "grad_output", 10, 4), c, &dxo);
    PPRL_CHECK_CLOSE(dx, tensor(st, "grad_input", 10, 4), tol);
    check_param_grads(bn, st, same);
  }
  SUBCASE("eval: running statistics, unchanged") {
    const auto st = fixture("batchnorm_eval");
    BatchNorm<4> bn;
    load_params(bn, st, same);
    bn.running_mean.value = row_tensor(st, "running_mean");
    bn.running_var.value = row_tensor(st, "running_var");
    const Mat<float> rm = bn.running_mean.value;
    const auto x = tensor(st, "input", 10, 4);
    Mat<float> y(10, 4), dx(10, 4);
    BatchNorm<4>::Cache c;
    bn.forward(x, y, Mode::eval, &c);
    PPRL_CHECK_CLOSE(y, tensor(st, "output", 10, 4), tol);
    CHECK(bn.running_mean.value == rm);
    Out<float> dxo(dx);
    bn.backward(x, tensor(st, "grad_output", 10, 4), c, &dxo);
    PPRL_CHECK_CLOSE(dx, tensor(st, "grad_input", 10, 4), tol);
    check_param_grads(bn, st, same);
  }
}

template <class Act>
void check_activation(const char* name) {
  const auto st = fixture(name);
  const auto x = row_tensor(st, "input");
  Mat<float> y(1, x.cols()), dx(1, x.cols());
  activation_forward<Act, float>(x, y);
  INFO(name);
  PPRL_CHECK_CLOSE(y, row_tensor(st, "output"), tol);
  activation_backward<Act, float>(x, y, row_tensor(st, "grad_output"), dx);
  PPRL_CHECK_CLOSE(dx, row_tensor(st, "grad_input"), tol);
}

TEST_CASE("ReLU, GELU (erf), ELU and tanh match torch") {
  check_activation<ReLU>("relu");
  check_activation<GELU>("gelu");
  check_activation<ELU>("elu");
  check_activation<Tanh>("tanh");
}

TEST_CASE("MultiheadAttention matches nn.MultiheadAttention with and without masks") {
  SUBCASE("key padding + per-sample attention mask") {
    const auto st = fixture("mha_masked");
    MultiheadAttention<12, 3> mha;
    load_params(mha, st, same);
    const auto x = tensor(st, "input", 10, 12);
    const auto kpm = st.get<std::uint8_t>("key_padding_mask");
    const auto am = per_sample_mask(st, 2, 3, 5);
    std::vector<char> kp(kpm.begin(), kpm.end());
    AttentionMask mask{reinterpret_cast<const bool*>(kp.data()), reinterpret_cast<const bool*>(am.data())};
    Mat<float> y(10, 12), dx(10, 12);
    MultiheadAttention<12, 3>::Cache c;
    mha.forward(x, y, 2, 5, mask, Mode::train, &c);
    PPRL_CHECK_CLOSE(y, tensor(st, "output", 10, 12), tol);
    Out<float> dxo(dx);
    mha.backward(x, tensor(st, "grad_output", 10, 12), c, &dxo);
    PPRL_CHECK_CLOSE(dx, tensor(st, "grad_input", 10, 12), tol);
    check_param_grads(mha, st, same);
  }
  SUBCASE("plain") {
    const auto st = fixture("mha_plain");
    MultiheadAttention<12, 3> mha;
    load_params(mha, st, same);
    const auto x = tensor(st, "input", 12, 12);
    Mat<float> y(12, 12), dx(12, 12);
    MultiheadAttention<12, 3>::Cache c;
    mha.forward(x, y, 3, 4, {}, Mode::eval, &c);
    PPRL_CHECK_CLOSE(y, tensor(st, "output", 12, 12), tol);
    Out<float> dxo(dx);
    mha.backward(x, tensor(st, "grad_output", 12, 12), c, &dxo);
    PPRL_CHECK_CLOSE(dx, tensor(st, "grad_input", 12, 12), tol);
    check_param_grads(mha, st, same);
  }
}

template <class Style>
void check_block(const char* name) {
  INFO(name);
  const auto st = fixture(name);
  TransformerBlock<12, 3, 3, Style> block;
  auto rename = [](std::string s) {
    if (s.rfind("mlp.lins.0.", 0) == 0) return "mlp.fc1." + s.substr(11);
    if (s.rfind("mlp.lins.1.", 0) == 0) return "mlp.fc2." + s.substr(11);
    return s;
  };
  load_params(block, st, rename);
  const auto x = tensor(st, "input", 10, 12);
  const auto kpm = st.get<std::uint8_t>("key_padding_mask");
  const auto am = per_sample_mask(st, 2, 3, 5);
  std::vector<char> kp(kpm.begin(), kpm.end());
  AttentionMask mask{reinterpret_cast<const bool*>(kp.data()), reinterpret_cast<const bool*>(am.data())};
  Mat<float> y(10, 12), dx(10, 12);
  typename TransformerBlock<12, 3, 3, Style>::Cache c;
  block.forward(x, y, 2, 5, mask, Mode::train, &c);
  PPRL_CHECK_CLOSE(y, tensor(st, "output", 10, 12), tol);
  Out<float> dxo(dx);
  block.backward(x, tensor(st, "grad_output", 10, 12), c, &dxo);
  PPRL_CHECK_CLOSE(dx, tensor(st, "grad_input", 10, 12), tol);
  check_param_grads(block, st, rename);
}

TEST_CASE("transformer blocks match PyTorch in both styles") {
  check_block<NormalisedResidual>("block_ref");
  check_block<PreNorm>("block_prenorm");
}

TEST_CASE("sequence pooling matches LN + Linear + softmax over tokens + weighted sum") {
  const auto st = fixture("seqpool");
  SequencePooling<12> pool;
  load_params(pool, st, same);
  const auto x = tensor(st, "input", 15, 12);
  Mat<float> e(3, 12), dx(15, 12);
  SequencePooling<12>::Cache c;
  pool.forward(x, e, 3, 5, nullptr, &c);
  PPRL_CHECK_CLOSE(e, tensor(st, "output", 3, 12), tol);
  Out<float> dxo(dx);
  pool.backward(x, tensor(st, "grad_output", 3, 12), c, &dxo);
  PPRL_CHECK_CLOSE(dx, tensor(st, "grad_input", 15, 12), tol);
  check_param_grads(pool, st, same);
}

TEST_CASE("max over groups of rows, forward and gradient") {
  const auto st = fixture("maxpool_groups");
  const auto x = tensor(st, "input", 12, 6);
  Mat<float> y(3, 6), dx(12, 6);
  MaxPoolGroups<float>::Cache c;
  MaxPoolGroups<float>::forward(x, y, 4, &c);
  CHECK(y == tensor(st, "output", 3, 6));
  MaxPoolGroups<float>::backward(tensor(st, "grad_output", 3, 6), c, dx);
  CHECK(dx == tensor(st, "grad_input", 12, 6));
  CHECK_THROWS_AS(MaxPoolGroups<float>::forward(x, y, 5), InvalidArgument);
}

TEST_CASE("sinusoidal embedding of 3-D points matches the reference formula") {
  const auto st = fixture("sincos_pe");
  const auto p = tensor(st, "input", 14, 3);
  Mat<float> out(14, 384);
  SinusoidalEmbedding<384>{}.forward(p, out);
  PPRL_CHECK_CLOSE(out, tensor(st, "output", 14, 384), tol);
}

TEST_CASE("PyG-style MLP (Linear, BatchNorm, ReLU, plain Linear) matches, running statistics included") {
  const auto st = fixture("mlp_tokenizer1");
  Mlp<float, WithBatchNorm, ReLU, 6, 16, 8> mlp;
  load_params(mlp, st, same);
  const auto x = tensor(st, "input", 20, 6);
  Mat<float> y(20, 8), dx(20, 6);
  decltype(mlp)::Cache c;
  mlp.forward(x, y, Mode::train, &c);
  PPRL_CHECK_CLOSE(y, tensor(st, "output", 20, 8), tol);
  Out<float> dxo(dx);
  mlp.backward(x, tensor(st, "grad_output", 20, 8), c, &dxo);
  PPRL_CHECK_CLOSE(dx, tensor(st, "grad_input", 20, 6), tol);
  check_param_grads(mlp, st, same);
  std::map<std::string, Mat<float>> buffers;
  mlp.for_each_buffer([&](const std::string& n, Buffer<float>& b) { buffers[n] = b.value; });
  PPRL_CHECK_CLOSE(buffers.at("norms.0.running_mean"), row_tensor(st, "norms.0.running_mean_after"), tol);
  PPRL_CHECK_CLOSE(buffers.at("norms.0.running_var"), row_tensor(st, "norms.0.running_var_after"), tol);
  CHECK(count_parameters(mlp) == 6 * 16 + 16 + 32 + 16 * 8 + 8);
}

// A module holding one parameter, for the optimiser tests.
struct OneParam {
  Param<float> p;
  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    f(prefix + "param", p);
  }
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}
};

TEST_CASE("Adam matches torch.optim.Adam for three steps, with and without weight decay") {
  for (const char* name : {"adam", "adam_wd"}) {
    INFO(name);
    const auto st = fixture(name);
    OneParam m;
    m.p = Param<float>::vector(10);
    m.p.value = row_tensor(st, "param");
    Adam<float> adam(std::stod(st.metadata().at("lr")), 0.9, 0.999, 1e-8, std::stod(st.metadata().at("weight_decay")));
    for (int s = 1; s <= 3; ++s) {
      m.p.grad = row_tensor(st, "grad_step" + std::to_string(s));
      adam.step(m);
      PPRL_CHECK_CLOSE(m.p.value, row_tensor(st, "param_step" + std::to_string(s)), 1e-6);
    }
    PPRL_CHECK_CLOSE(adam.first_moments()[0], row_tensor(st, "exp_avg_step3"), tol);
    PPRL_CHECK_CLOSE(adam.second_moments()[0], row_tensor(st, "exp_avg_sq_step3"), tol);
  }
}

TEST_CASE("Sgd matches torch.optim.SGD with momentum and weight decay for three steps") {
  const auto st = fixture("sgd_momentum");
  OneParam m;
  m.p = Param<float>::vector(10);
  m.p.value = row_tensor(st, "param");
  Sgd<float> sgd(std::stod(st.metadata().at("lr")), std::stod(st.metadata().at("momentum")),
                 std::stod(st.metadata().at("weight_decay")));
  for (int s = 1; s <= 3; ++s) {
    m.p.grad = row_tensor(st, "grad_step" + std::to_string(s));
    sgd.step(m);
    PPRL_CHECK_CLOSE(m.p.value, row_tensor(st, "param_step" + std::to_string(s)), 1e-6);
  }
  CHECK(sgd.steps() == 3);
  PPRL_CHECK_CLOSE(sgd.slot(0)[0], row_tensor(st, "momentum_buffer_step3"), tol);
}

struct ThreeParams {
  Param<float> a = Param<float>::vector(5), b = Param<float>::matrix(3, 4), c = Param<float>::vector(7);
  template <class F>
  void for_each_param(F&& f, const std::string& = "") {
    f("g0", a);
    f("g1", b);
    f("g2", c);
  }
};

TEST_CASE("gradient-norm clipping matches torch.nn.utils.clip_grad_norm_") {
  const auto st = fixture("clip_grad");
  ThreeParams m;
  m.a.grad = row_tensor(st, "g0");
  m.b.grad = tensor(st, "g1", 3, 4);
  m.c.grad = row_tensor(st, "g2");
  const double norm = clip_grad_norm(std::stod(st.metadata().at("max_norm")), m);
  CHECK(norm == doctest::Approx(st.get<double>("total_norm")[0]).epsilon(1e-6));
  PPRL_CHECK_CLOSE(m.a.grad, row_tensor(st, "g0_clipped"), tol);
  PPRL_CHECK_CLOSE(m.b.grad, tensor(st, "g1_clipped", 3, 4), tol);
  PPRL_CHECK_CLOSE(m.c.grad, row_tensor(st, "g2_clipped"), tol);
}
