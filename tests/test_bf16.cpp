// bf16 mixed precision (set_matmul_precision(MatmulPrecision::bf16)): each layer with products, and the paper's
// whole encoder, forward and backward, agree with FP32 within the tolerance that 8-bit significands allow, and
// differ from it (so the bf16 path really ran). Finite differences are checked in double elsewhere: double
// products never change precision (tests/test_gemm.cpp). Also here: results that must not depend on the
// number of threads (a block, the tokenizer, the blocked column reductions), in FP32 and bf16.
//
// Tolerances (largest error relative to the largest FP32 value of the tensor): bf16 rounds each operand with a
// relative error of at most 2^-9 = 0.2 %; a product's error is a random-walk sum of those, so a single layer
// stays near 0.3 % and 1 %, and the 3-block encoder's output within 3 % (its gradients within 6 %, since
// backward multiplies rounded activations and rounded gradients again).
#include <doctest/doctest.h>

#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
#include <omp.h>
#endif

#include "cloud_gen.hpp"
#include "nn_testing.hpp"
#include "pprl/encoder/encoder.hpp"
#include "pprl/nn/frozen.hpp"
#include "pprl/nn/gemm.hpp"
#include "pprl/nn/linear.hpp"
#include "pprl/nn/activation.hpp"
#include "pprl/nn/transformer.hpp"

#include <algorithm>
#include <cmath>
#include <vector>

using namespace pprl;
using nn::Mat;
using nn::MatmulPrecision;
using nn::Mode;

namespace {
template <class F>
auto in_precision(MatmulPrecision p, F&& f) {
  nn::MatmulPrecisionScope scope(p);
  return f();
}
// With bf16 in force, the products go through bf16 only where the built-in kernel or oneDNN takes them
// (AVX-512 builds); elsewhere both runs are FP32 and equal.
bool bf16_effective() {
#if defined(__AVX512F__)
  return true;
#else
  return nn::gemm_backend() == nn::GemmBackend::onednn;
#endif
}
// Fills each matrix in turn with standard normal values from rng.
template <class... M>
void fill_normal(Rng& rng, M&... ms) {
  auto fill = [&](Mat<float>& m) {
    for (Eigen::Index i = 0; i < m.size(); ++i) m.data()[i] = static_cast<float>(rng.normal());
  };
  (fill(ms), ...);
}
void check_bf16_close(double err, double tol) {
  CHECK(err <= tol);
  if (bf16_effective()) CHECK(err > 1e-5);  // not FP32 in disguise
}
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
// f() run on `threads` OpenMP threads, the previous count restored after.
template <class F>
auto with_threads(int threads, F&& f) {
  const int saved = omp_get_max_threads();
  omp_set_num_threads(threads);
  auto r = f();
  omp_set_num_threads(saved);
  return r;
}
// run() returns tensors that must be finite and the same bits on 1 and 3 threads, in FP32 and in bf16;
// check_one(tensors) adds the checks that show they were really computed.
template <class F, class G>
void check_same_bits_on_1_and_3_threads(F&& run, G&& check_one) {
  for (const MatmulPrecision p : {MatmulPrecision::fp32, MatmulPrecision::bf16}) {
    nn::MatmulPrecisionScope scope(p);
    const auto one = with_threads(1, run), three = with_threads(3, run);
    REQUIRE(one.size() == three.size());
    for (std::size_t i = 0; i < one.size(); ++i) {
      CAPTURE(i);
      CHECK(one[i].allFinite());
      CHECK(one[i] == three[i]);
    }
    check_one(one);
  }
}
#endif
}  // namespace

TEST_CASE("bf16: Linear forward, input gradient and weight gradient agree with FP32") {
  Rng rng(1);
  nn::Linear<512, 384> lin(rng);
  Mat<float> x(1000, 512), dy(1000, 384);
  fill_normal(rng, x, dy);
  struct Result {
    Mat<float> y, dx, dw;
  };
  auto run = [&] {
    Result r{Mat<float>(1000, 384), Mat<float>(1000, 512), Mat<float>()};
    lin.forward(x, r.y);
    nn::zero_grad(lin);
    nn::Out<float> dx(r.dx);
    lin.backward(x, dy, &dx);
    r.dw = lin.weight.grad;
    return r;
  };
  const Result fp32 = in_precision(MatmulPrecision::fp32, run), bf16 = in_precision(MatmulPrecision::bf16, run);
  const double ey = test::rel_error(bf16.y, fp32.y), edx = test::rel_error(bf16.dx, fp32.dx),
               edw = test::rel_error(bf16.dw, fp32.dw);
  INFO("y ", ey, " dx ", edx, " dW ", edw);
  check_bf16_close(ey, 1e-2);
  check_bf16_close(edx, 1e-2);
  check_bf16_close(edw, 1e-2);
}

TEST_CASE("bf16: a transformer block (d 384, 6 heads) forward and backward agree with FP32") {
  Rng rng(2);
  nn::TransformerBlock<384, 6, 3> block(rng);
  const Eigen::Index B = 4, L = 50, N = B * L;
  Mat<float> x(N, 384), dout(N, 384);
  fill_normal(rng, x, dout);
  struct Result {
    Mat<float> y, dx, dqkv;
  };
  auto run = [&] {
    Result r{Mat<float>(N, 384), Mat<float>(N, 384), Mat<float>()};
    decltype(block)::Cache cache;
    block.forward(x, r.y, B, L, nn::AttentionMask{}, Mode::eval, &cache);
    nn::zero_grad(block);
    nn::Out<float> dx(r.dx);
    block.backward(x, dout, cache, &dx);
    r.dqkv = block.attn.in_proj_weight.grad;
    return r;
  };
  const Result fp32 = in_precision(MatmulPrecision::fp32, run), bf16 = in_precision(MatmulPrecision::bf16, run);
  const double ey = test::rel_error(bf16.y, fp32.y), edx = test::rel_error(bf16.dx, fp32.dx),
               edq = test::rel_error(bf16.dqkv, fp32.dqkv);
  INFO("y ", ey, " dx ", edx, " dWqkv ", edq);
  check_bf16_close(ey, 2e-2);
  check_bf16_close(edx, 3e-2);
  check_bf16_close(edq, 3e-2);
}

TEST_CASE("a transformer block (d 384) gives the same bits on 1 and 3 threads, FP32 and bf16") {
  // the products cut C among the threads (each element from one thread, K in the same order) and the
  // element-wise passes (bias adds, LayerNorm, GELU, residuals) cut rows at multiples of the SIMD width: no
  // result may depend on the thread count. 400 rows make every one of those passes large enough to be cut.
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  Rng rng(4);
  nn::TransformerBlock<384, 6, 3> block(rng);
  const Eigen::Index B = 8, L = 50, N = B * L;
  Mat<float> x(N, 384), dout(N, 384);
  fill_normal(rng, x, dout);
  auto run = [&] {
    std::vector<Mat<float>> r{Mat<float>(N, 384), Mat<float>(N, 384)};
    decltype(block)::Cache cache;
    block.forward(x, r[0], B, L, nn::AttentionMask{}, Mode::train, &cache);
    nn::zero_grad(block);
    nn::Out<float> dx(r[1]);
    block.backward(x, dout, cache, &dx);
    block.for_each_param([&](const std::string&, nn::Param<float>& p) { r.push_back(p.grad); });
    return r;
  };
  check_same_bits_on_1_and_3_threads(run, [](const std::vector<Mat<float>>& one) {
    CHECK(one[0].cwiseAbs().maxCoeff() > 0.1f);  // a real output
  });
#else
  MESSAGE("built without OpenMP: one thread only");
#endif
}

TEST_CASE("reduce_row_blocks: every row once, block sums in block order, the same bits on 1 and 3 threads") {
  // rows that are not a whole number of blocks, fewer rows than a block, and none
  for (const Eigen::Index rows : {Eigen::Index(0), Eigen::Index(7), 5 * nn::kReduceBlockRows + 37}) {
    CAPTURE(rows);
    constexpr Eigen::Index W = 300;  // 5 blocks of 512 x 300 values: enough to be cut among the threads
    // doubles with full significands: their sums round at every step, so the order of the additions shows
    // (sums of floats in double are mostly exact, whatever the order)
    Mat<double> x(rows, W);
    Rng rng(11);
    for (Eigen::Index i = 0; i < x.size(); ++i) x.data()[i] = rng.normal();
    auto run = [&](int threads) {
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
      const int saved = omp_get_max_threads();
      omp_set_num_threads(threads);
#else
      (void)threads;
#endif
      nn::Workspace<double> partials;
      std::vector<double> out(W, -1.0);
      std::vector<int> seen(static_cast<std::size_t>(rows), 0);
      nn::reduce_row_blocks<double>(rows, W, partials, out.data(), [&](Eigen::Index r0, Eigen::Index r1, double* acc) {
        CHECK(r0 % nn::kReduceBlockRows == 0);
        CHECK(r1 - r0 <= nn::kReduceBlockRows);
        for (Eigen::Index r = r0; r < r1; ++r) {
          ++seen[static_cast<std::size_t>(r)];  // each row in exactly one block: no two threads touch it
          for (Eigen::Index c = 0; c < W; ++c) acc[c] += x(r, c);
        }
      });
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
      omp_set_num_threads(saved);
#endif
      CHECK(std::all_of(seen.begin(), seen.end(), [](int n) { return n == 1; }));
      return out;
    };
    const auto one = run(1), three = run(3);
    CHECK(one == three);
    // against the plain sum: the blocks, each summed from zero, added in order
    for (Eigen::Index c = 0; c < W; ++c) {
      double expect = 0;
      for (Eigen::Index b0 = 0; b0 < rows; b0 += nn::kReduceBlockRows) {
        double block = 0;
        for (Eigen::Index r = b0; r < std::min(rows, b0 + nn::kReduceBlockRows); ++r) block += x(r, c);
        expect += block;
      }
      CHECK(one[static_cast<std::size_t>(c)] == expect);
    }
  }
}

TEST_CASE("dropout draws the same mask on 1 and 3 threads, at its rate") {
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  const std::size_t n = (std::size_t(1) << 18) + 123;  // enough to be cut, and not a whole number of runs
  std::vector<float> x(n, 1.0f);
  auto run = [&] {
    nn::Dropout<float> d(0.25, 17);
    nn::Dropout<float>::Cache c;
    std::vector<float> y(n), again(n), dx(n);
    d.forward(x.data(), y.data(), n, Mode::train, &c);
    d.forward(x.data(), again.data(), n, Mode::train);  // the next call draws a new mask
    d.backward(x.data(), dx.data(), n, c);
    return std::vector<std::vector<float>>{y, again, dx};
  };
  const auto one = with_threads(1, run), three = with_threads(3, run);
  CHECK(one == three);
  CHECK(one[0] != one[1]);
  CHECK(one[2] == one[0]);  // backward applies the forward's mask
  const auto dropped = std::count(one[0].begin(), one[0].end(), 0.0f);
  CHECK(std::abs(static_cast<double>(dropped) / n - 0.25) < 0.005);
  CHECK(std::count(one[0].begin(), one[0].end(), 1.0f / 0.75f) == static_cast<std::ptrdiff_t>(n) - dropped);
#else
  MESSAGE("built without OpenMP: one thread only");
#endif
}

TEST_CASE("the tokenizer in training mode gives the same bits on 1 and 3 threads") {
  // BatchNorm's statistics and gradients, the bias gradients and the weight gradients' reductions are cut
  // among the threads by fixed blocks of rows, the patch max and its scatter by patches: no result may depend
  // on the thread count. 64 patches of 32 make every one of those passes large enough to be cut.
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  Rng rng(5);
  encoder::MiniPointNet<6, 384> net(rng);
  const Eigen::Index G = 64, K = 32, R = G * K;
  Mat<float> points(R, 6), dtokens(G, 384);
  fill_normal(rng, points, dtokens);
  const auto saved_net = net;
  auto run = [&] {
    net = saved_net;  // the running statistics start from the same values
    std::vector<Mat<float>> r{Mat<float>(G, 384)};
    decltype(net)::Cache cache;
    net.forward(points, r[0], K, Mode::train, &cache);
    nn::zero_grad(net);
    net.backward(points, dtokens, cache);
    net.for_each_param([&](const std::string&, nn::Param<float>& p) { r.push_back(p.grad); });
    net.for_each_buffer([&](const std::string&, nn::Buffer<float>& b) { r.push_back(b.value); });
    return r;
  };
  check_same_bits_on_1_and_3_threads(run, [](const std::vector<Mat<float>>& one) {
    for (const auto& m : one) CHECK(m.cwiseAbs().maxCoeff() > 0.0f);  // every gradient and statistic computed
  });
#else
  MESSAGE("built without OpenMP: one thread only");
#endif
}

namespace {
using PaperEnc = encoder::PointPatchEncoder<encoder::FarthestPointSampler<encoder::Ratio<1, 16>>, encoder::KnnGrouper<32>,
                                            encoder::MiniPointNet<6, 384>, encoder::Transformer<384, 3, 6, 3>,
                                            nn::SequencePooling<384>, 47, encoder::ReferencePadding<0>>;
}  // namespace

TEST_CASE("bf16: the paper's encoder (d 384, 3 blocks) forward and parameter gradients agree with FP32") {
  using Enc = PaperEnc;
  Rng rng(3);
  Enc enc(rng);
  const auto batch = test::make_uniform_batch<6>({800, 640, 720, 800}, 5);
  Mat<float> state = Mat<float>::Random(4, 47), R = Mat<float>::Random(4, 768);
  struct Result {
    Mat<float> out;
    std::vector<Mat<float>> grads;
    std::vector<std::string> names;
  };
  auto run = [&] {
    Result r{Mat<float>(4, 768), {}, {}};
    Enc::Cache cache;
    enc.forward(batch.view(), state, r.out, Mode::eval, &cache);
    nn::zero_grad(enc);
    enc.backward(R, cache);
    enc.for_each_param([&](const std::string& name, nn::Param<float>& p) {
      r.grads.push_back(p.grad);
      r.names.push_back(name);
    });
    return r;
  };
  const Result fp32 = in_precision(MatmulPrecision::fp32, run), bf16 = in_precision(MatmulPrecision::bf16, run);
  const double eout = test::rel_error(bf16.out, fp32.out);
  INFO("output: relative error ", eout);
  check_bf16_close(eout, 3e-2);
  REQUIRE(bf16.grads.size() == fp32.grads.size());
  // relative to each gradient's own scale, floored at 1e-3 of the largest gradient: a gradient that is zero in
  // exact arithmetic (the pooling logit's bias: softmax ignores a constant) is round-off in both runs
  double global = 0;
  for (const auto& g : fp32.grads) global = std::max(global, static_cast<double>(g.cwiseAbs().maxCoeff()));
  double worst = 0;
  std::size_t worst_at = 0;
  for (std::size_t i = 0; i < fp32.grads.size(); ++i) {
    const double scale = std::max(static_cast<double>(fp32.grads[i].cwiseAbs().maxCoeff()), 1e-3 * global);
    const double e = (bf16.grads[i] - fp32.grads[i]).cwiseAbs().maxCoeff() / scale;
    if (e > worst) worst = e, worst_at = i;
  }
  INFO("worst parameter gradient ", fp32.names[worst_at], ": relative error ", worst);
  check_bf16_close(worst, 6e-2);
}

TEST_CASE("nn::Frozen: the paper's encoder acts with the same bits as the model, and is a snapshot") {
  Rng rng(9);
  PaperEnc enc(rng);
  nn::Frozen<PaperEnc> frozen(enc);
  const auto one = test::make_uniform_batch<6>({800}, 7);
  const auto four = test::make_uniform_batch<6>({800, 640, 720, 800}, 5);
  const Mat<float> s1 = Mat<float>::Constant(1, 47, 0.3f), s4 = Mat<float>::Constant(4, 47, -0.2f);
  auto act = [&](auto& model, const CloudBatch<6>& b, const Mat<float>& s) {
    Mat<float> out(s.rows(), 768);
    model.forward(b.view(), s, out, Mode::eval);
    return out;
  };
  auto check_same = [&] {
    for (int round = 0; round < 2; ++round) {  // the first forward packs the weights, the second uses the packs
      CAPTURE(round);
      const Mat<float> m1 = act(enc, one, s1), f1 = act(frozen, one, s1);
      CHECK(m1.allFinite());
      CHECK(f1 == m1);
      CHECK(act(frozen, four, s4) == act(enc, four, s4));
    }
  };
  for (const MatmulPrecision p : {MatmulPrecision::fp32, MatmulPrecision::bf16}) {
    nn::MatmulPrecisionScope scope(p);
    CAPTURE(nn::to_string(p));
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
    for (const int threads : {1, 3}) {
      CAPTURE(threads);
      with_threads(threads, [&] {
        check_same();
        return 0;
      });
    }
#else
    check_same();
#endif
  }
  // a snapshot: training the model afterwards changes the model's actions, not the frozen copy's; a copy of the
  // frozen model acts as it does
  const Mat<float> before = act(frozen, one, s1);
  enc.for_each_param([](const std::string&, nn::Param<float>& p) { p.value *= 1.01f; });
  CHECK(act(enc, one, s1) != before);
  CHECK(act(frozen, one, s1) == before);
  nn::Frozen<PaperEnc> copy = frozen;
  CHECK(act(copy, one, s1) == before);
  copy = nn::Frozen<PaperEnc>(enc);
  CHECK(act(copy, one, s1) == act(enc, one, s1));
}
