// PPRL+Aux against a PyTorch model of the reference (tools/gen_aux_fixtures.py: torch.nn modules as
// docs/reference.md section 5 describes them, FPS started at index 0, dropout 0, train mode). Both sides fill the
// parameters with the same closed-form values. The fixture records the random masks it drew; the C++ side replays
// them. Checked: the patches, the Morton order, the tokens, the encoder output (after gpt_encoder.norm), the
// head's prediction, the loss and its parts, the BatchNorm statistics, and the gradient of every parameter on the
// reconstruction path. Tolerances as in test_encoder_torch.cpp (1e-4 relative; 5e-3, 1e-2 without AVX-512, for the tokenizer, whose
// BatchNorm-cancelled gradients float32 cannot pin down tighter).
#include <doctest/doctest.h>

#include <memory>
#include <span>

#include "pprl/aux/reconstruction.hpp"
#include "torch_fixture.hpp"

// tokenizer gradients against float32 PyTorch (see the header): 5e-3 with the AVX-512 kernel, 1e-2 where the
// products go to Eigen (another summation order; 5.5e-3 measured on an AVX2-only CPU)
#if defined(__AVX512F__)
constexpr double kTokenizerGradTol = 5e-3;
#else
constexpr double kTokenizerGradTol = 1e-2;
#endif

using namespace pprl;
using namespace pprl::encoder;
using nn::Mat;
using nn::Mode;

namespace {

template <int P, int S>
using RefEncoder = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>>, KnnGrouper<32>, MiniPointNet<P, 384>,
                                     Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, S, ReferencePadding<-1>>;

io::SafeTensors load(const std::string& name) {
  return io::SafeTensors::load(std::string(PPRL_TEST_DATA_DIR) + "/aux/" + name + ".safetensors");
}

template <class Enc>
void check_case(const std::string& name) {
  INFO("case ", name);
  using Aux = aux::MaskedReconstruction<Enc>;
  constexpr int P = Enc::P;
  const auto st = load(name);
  const auto pts = st.get<float>("points");
  const auto off = st.get<std::int64_t>("offsets");
  CloudBatch<P> batch(std::vector<float>(pts.begin(), pts.end()), std::vector<Index>(off.begin(), off.end()));
  const Index B = batch.size();
  Rng rng(0);
  Enc enc(rng);
  Aux aux(rng);
  pprl::test::fill_deterministic(enc);
  pprl::test::fill_deterministic(aux);
  const auto mask = st.get<std::uint8_t>("random_mask");  // BOOL: one byte per element
  typename Aux::Cache c;
  REQUIRE(mask.size() % static_cast<std::size_t>(B) == 0);
  const Eigen::Index L = static_cast<Eigen::Index>(mask.size()) / B, N = B * L;
  std::unique_ptr<bool[]> m(new bool[mask.size()]);
  for (std::size_t i = 0; i < mask.size(); ++i) m[i] = mask[i] != 0;
  const aux::LossValue value = aux.forward(enc, batch.view(), Mode::train, c, std::span<const bool>(m.get(), mask.size()));
  REQUIRE(c.length == L);

  const auto centres = st.get<std::int64_t>("centres");
  const auto groups = st.get<std::int64_t>("groups");
  CHECK(std::vector<Index>(centres.begin(), centres.end()) == c.centres.values);
  CHECK(std::vector<Index>(groups.begin(), groups.end()) == c.groups);
  const auto order = st.get<std::int64_t>("morton_order");
  for (Index b = 0; b < B; ++b)
    for (Index t = 0; t < c.counts[b]; ++t) {
      INFO("cloud ", b, " slot ", t);
      CHECK(c.slot[b * L + t] - c.centres.offsets[b] == order[c.centres.offsets[b] + t]);
    }
  const Eigen::Index G = c.patches;
  PPRL_CHECK_CLOSE(c.tokens.view(G, 384), pprl::test::tensor(st, "tokens", G, 384), 1e-4);
  PPRL_CHECK_CLOSE(c.normed.view(N, 384), pprl::test::tensor(st, "encoder_out", N, 384), 1e-4);
  PPRL_CHECK_CLOSE(c.pred.view(N, 32 * P), pprl::test::tensor(st, "prediction", N, 32 * P), 1e-4);
  CHECK(value.total == doctest::Approx(st.get<double>("loss")[0]).epsilon(1e-4));
  CHECK(value.chamfer == doctest::Approx(st.get<double>("chamfer")[0]).epsilon(1e-4));
  if constexpr (P == 6) CHECK(value.colour == doctest::Approx(st.get<double>("colour")[0]).epsilon(1e-4));
  enc.for_each_buffer([&](const std::string& n, nn::Buffer<float>& b) {
    INFO("buffer ", n);
    PPRL_CHECK_CLOSE(b.value, pprl::test::row_tensor(st, n + "_after"), 1e-4);
  });

  aux.backward(enc, c);
  auto tol = [](const std::string& n) { return n.starts_with("tokenizer.") ? kTokenizerGradTol : 1e-4; };
  auto off_path = [](const std::string& n) { return n.starts_with("pooling.") || n.starts_with("state_embedder."); };
  const int checked = pprl::test::check_gradients(st, enc, tol, off_path) + pprl::test::check_gradients(st, aux, tol);
  CHECK(checked == 12 + 3 * 12 + 2 + 3 * 12 + 2 + 2 + 2);  // tokenizer, shared blocks, aux
  // the RL pooling and the state projection are not on the reconstruction path
  enc.pooling.for_each_param([](const std::string&, nn::Param<float>& p) { CHECK(p.grad.isZero(0)); });
  enc.state_embedder.for_each_param([](const std::string&, nn::Param<float>& p) { CHECK(p.grad.isZero(0)); });
}

}  // namespace

TEST_CASE("PPRL+Aux with colour matches the PyTorch reference model") { check_case<RefEncoder<6, 47>>("colour"); }

TEST_CASE("PPRL+Aux without colour matches the PyTorch reference model") { check_case<RefEncoder<3, 0>>("nocolour"); }
