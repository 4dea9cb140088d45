// The encoder against a PyTorch model of the reference (tools/gen_encoder_fixtures.py: torch.nn modules as
// docs/reference.md sections 1-4 describe them, FPS started at index 0, reference padding 0 without masks). Both
// sides fill the parameters with the same closed-form values (deterministic_value below, as in the script), so the
// fixtures need not store 5 M weights. Checked: the patch indices, the tokens, the train-mode embedding, the
// BatchNorm running statistics, the eval-mode embedding, and the gradient of every parameter (in full for small
// ones; a strided sample of 512 entries plus the Frobenius norm for large ones).
//
// Tolerances (relative to each tensor's largest value): 1e-4 for embeddings, tokens, statistics and the
// transformer, pooling and state gradients; 5e-3 (1e-2 without AVX-512) for tokenizer gradients, which float32 cannot pin down
// tighter: they are sums over all ~4k points of terms that a train-mode BatchNorm makes cancel (the weight
// columns of mlp_2.lins.0 that see the patch max sum dz3 over each patch, and sum_g dz3 is 0 in exact
// arithmetic), so both float32 sides carry rounding noise of a few 1e-3 of the largest entry; the script
// measured up to 6e-4 between float32 and float64 PyTorch, and we see 3e-3 against float32 PyTorch with the
// AVX-512 kernel, 5.5e-3 on an AVX2-only CPU (Eigen's products, another summation order). Gradients that are zero in exact arithmetic (biases before BatchNorm or softmax) are checked to be
// below 2e-4 in absolute value on both sides.
#include <doctest/doctest.h>

#include <cmath>
#include <numbers>

#include "torch_fixture.hpp"
#include "temp_path.hpp"
#include "pprl/encoder/encoder.hpp"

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

io::SafeTensors load(const std::string& name) {
  return io::SafeTensors::load(std::string(PPRL_TEST_DATA_DIR) + "/encoder/" + name + ".safetensors");
}

template <class Enc>
void check_case(const std::string& name) {
  INFO("case ", name);
  const auto st = load(name);
  constexpr int W = Enc::P;
  const auto pts = st.get<float>("points");
  const auto off = st.get<std::int64_t>("offsets");
  CloudBatch<W> batch(std::vector<float>(pts.begin(), pts.end()), std::vector<Index>(off.begin(), off.end()));
  const Index B = batch.size();
  Rng rng(0);
  Enc enc(rng);
  pprl::test::fill_deterministic(enc);
  Mat<float> state(B, std::max(Enc::state_dim, 0));
  if constexpr (Enc::state_dim > 0) state = pprl::test::tensor(st, "state", B, Enc::state_dim);
  Mat<float> out(B, Enc::output_width);
  typename Enc::Cache cache;
  enc.forward(batch.view(), state, out, Mode::train, &cache);

  // the same patches
  const auto centres = st.get<std::int64_t>("centres");
  const auto groups = st.get<std::int64_t>("groups");
  CHECK(std::vector<Index>(centres.begin(), centres.end()) == cache.centres.values);
  CHECK(std::vector<Index>(groups.begin(), groups.end()) == cache.groups);

  const Eigen::Index G = cache.patches;
  PPRL_CHECK_CLOSE(cache.tokens.view(G, 384), pprl::test::tensor(st, "tokens", G, 384), 1e-4);
  PPRL_CHECK_CLOSE(out, pprl::test::tensor(st, "output", B, Enc::output_width), 1e-4);
  enc.for_each_buffer([&](const std::string& n, nn::Buffer<float>& b) {
    INFO("buffer ", n);
    PPRL_CHECK_CLOSE(b.value, pprl::test::row_tensor(st, n + "_after"), 1e-4);
  });

  nn::zero_grad(enc);
  enc.backward(pprl::test::tensor(st, "grad_output", B, Enc::output_width), cache);
  const int checked = pprl::test::check_gradients(
      st, enc, [](const std::string& n) { return n.starts_with("tokenizer.") ? kTokenizerGradTol : 1e-4; });
  CHECK(checked > 40);

  Mat<float> out_eval(B, Enc::output_width);
  enc.forward(batch.view(), state, out_eval, Mode::eval);
  PPRL_CHECK_CLOSE(out_eval, pprl::test::tensor(st, "output_eval", B, Enc::output_width), 1e-4);
}

}  // namespace

TEST_CASE("PPRL encoder with colour and state matches the PyTorch reference model") {
  using Enc = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>>, KnnGrouper<32>, MiniPointNet<6, 384>,
                                Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 47, ReferencePadding<0>>;
  check_case<Enc>("colour");
}

TEST_CASE("PPRL encoder without colour and without state matches the PyTorch reference model") {
  using Enc = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>>, KnnGrouper<32>, MiniPointNet<3, 384>,
                                Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 0, ReferencePadding<0>>;
  check_case<Enc>("nocolour");
}

#include "pprl/io/state_dict.hpp"

TEST_CASE("a PyTorch state_dict exported to safetensors loads by name and gives PyTorch's embedding") {
  using Enc = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>>, KnnGrouper<32>, MiniPointNet<6, 384>,
                                Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 47, ReferencePadding<0>>;
  const auto st = load("colour");
  const auto sd = io::SafeTensors::load(std::string(PPRL_TEST_DATA_DIR) + "/encoder/colour_state_dict.safetensors");
  const auto pts = st.get<float>("points");
  const auto off = st.get<std::int64_t>("offsets");
  CloudBatch<6> batch(std::vector<float>(pts.begin(), pts.end()), std::vector<Index>(off.begin(), off.end()));
  Rng rng(5);
  Enc enc(rng);  // random weights, overwritten by the checkpoint
  io::load_state_dict(enc, sd);
  const Mat<float> state = pprl::test::tensor(st, "state", 3, 47);
  Mat<float> out(3, 768);
  enc.forward(batch.view(), state, out, Mode::eval);
  PPRL_CHECK_CLOSE(out, pprl::test::tensor(st, "output_eval", 3, 768), 1e-4);

  SUBCASE("save, then load into another encoder: the same embedding") {
    const auto path = test::unique_temp_path("enc_ckpt.safetensors");
    io::save_state_dict(enc, path);
    Rng rng2(9);
    Enc other(rng2);
    io::load_state_dict(other, path);
    Mat<float> out2(3, 768);
    other.forward(batch.view(), state, out2, Mode::eval);
    CHECK(out2 == out);  // bit-identical: results do not depend on where buffers live
    std::filesystem::remove(path);
  }
  SUBCASE("a checkpoint of the wrong configuration names the parameter and both shapes, and changes nothing") {
    using Narrow = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>>, KnnGrouper<32>, MiniPointNet<6, 384>,
                                     Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 40, ReferencePadding<0>>;
    Rng rng3(1);
    Narrow narrow(rng3);
    const Mat<float> before = narrow.tokenizer.lin1.weight.value;
    CHECK_THROWS_WITH_AS(io::load_state_dict(narrow, sd),
                         doctest::Contains("parameter 'state_embedder.weight' has shape [384, 47] in the checkpoint, "
                                           "the model expects [384, 40]"),
                         ShapeError);
    CHECK(narrow.tokenizer.lin1.weight.value == before);
  }
  SUBCASE("missing and unexpected tensors") {
    using NoState = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>>, KnnGrouper<32>, MiniPointNet<6, 384>,
                                      Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 0, ReferencePadding<0>>;
    Rng rng4(1);
    NoState ns(rng4);
    CHECK_THROWS_WITH_AS(io::load_state_dict(ns, sd), doctest::Contains("'state_embedder.bias' is not part of the model"),
                         IoError);
    CHECK_NOTHROW(io::load_state_dict(ns, sd, /*strict=*/false));
    Enc full(rng4);
    std::vector<io::TensorRef> refs;
    std::vector<std::vector<float>> keep;
    keep.reserve(sd.names().size());
    for (const auto& n : sd.names()) {
      if (n == "pooling.norm.bias" || n.ends_with("num_batches_tracked")) continue;
      keep.push_back(sd.get<float>(n));
      refs.push_back(io::TensorRef::of<float>(n, sd.info(n).shape, keep.back().data()));
    }
    const auto partial = io::SafeTensors::parse(io::serialize_safetensors(refs), "partial");
    CHECK_THROWS_WITH_AS(io::load_state_dict(full, partial), doctest::Contains("has no tensor 'pooling.norm.bias'"),
                         IoError);
  }
}
