// Neural building blocks: one transformer block (d 384, 6 heads, MLP ratio 3, the reference style) forward and
// forward+backward on B x 50 tokens, and Linear(512 -> 512) on 256 x 1600 rows, in GFLOP/s (the FLOP counts are
// those of the layer's matrix products: 2 per multiply-accumulate, backward twice the forward). The PyTorch peer
// is bench/torch_nn.py, run in the same session. Threads: the benchmark's "threads" argument (OpenMP / Eigen);
// "gemm": the backend and matmul precision (bench/gemm_mode.hpp).
#include <benchmark/benchmark.h>

#include <vector>

#include "pprl/nn.hpp"
#include "cpu_info.hpp"  // the CPU model and ISA extensions in the run's context
#include "gemm_mode.hpp"

#if defined(_OPENMP)
#include <omp.h>
#endif

using namespace pprl;
using namespace pprl::nn;

namespace {

void set_threads(int t) {
#if defined(_OPENMP)
  omp_set_num_threads(t);
#endif
  Eigen::setNbThreads(t);
}

constexpr int D = 384, H = 6, R = 3, L = 50;
using Block = TransformerBlock<D, H, R, NormalisedResidual, GELU, float>;

double block_forward_flops(Eigen::Index tokens) {
  const double linear = 2.0 * tokens * Block::linear_macs_per_token();
  const double attention = 2.0 * 2.0 * tokens * L * D;  // QK^T and PV over all heads
  return linear + attention;
}

Mat<float> random_mat(Eigen::Index r, Eigen::Index c, std::uint64_t seed) {
  Rng rng(seed);
  Mat<float> m(r, c);
  for (Eigen::Index i = 0; i < m.size(); ++i) m.data()[i] = static_cast<float>(rng.normal());
  return m;
}

void BM_block_forward(benchmark::State& state) {
  const Eigen::Index B = state.range(0);
  const bench::GemmMode mode(state, state.range(2));
  set_threads(static_cast<int>(state.range(1)));
  Rng rng(1);
  Block block(rng);
  const Mat<float> x = random_mat(B * L, D, 2);
  Mat<float> y(B * L, D);
  block.forward(x, y, B, L, {}, Mode::eval);  // warm-up: sizes the workspaces
  for (auto _ : state) {
    block.forward(x, y, B, L, {}, Mode::eval);
    benchmark::DoNotOptimize(y.data());
  }
  state.counters["GFLOP/s"] = benchmark::Counter(block_forward_flops(B * L) * 1e-9,
                                                 benchmark::Counter::kIsIterationInvariantRate);
}

void BM_block_forward_backward(benchmark::State& state) {
  const Eigen::Index B = state.range(0);
  const bench::GemmMode mode(state, state.range(2));
  set_threads(static_cast<int>(state.range(1)));
  Rng rng(1);
  Block block(rng);
  const Mat<float> x = random_mat(B * L, D, 2), dy = random_mat(B * L, D, 3);
  Mat<float> y(B * L, D), dx(B * L, D);
  Block::Cache cache;
  {
    block.forward(x, y, B, L, {}, Mode::train, &cache);  // warm-up: sizes the caches and workspaces
    Out<float> dxo(dx);
    block.backward(x, dy, cache, &dxo);
  }
  for (auto _ : state) {
    block.forward(x, y, B, L, {}, Mode::train, &cache);
    Out<float> dxo(dx);
    block.backward(x, dy, cache, &dxo);
    benchmark::DoNotOptimize(dx.data());
  }
  state.counters["GFLOP/s"] = benchmark::Counter(3.0 * block_forward_flops(B * L) * 1e-9,
                                                 benchmark::Counter::kIsIterationInvariantRate);
}

// The block's large products alone (q/k/v, output projection, MLP up and down: forward, input gradient and
// weight gradient of each, the shapes BM_block_forward_backward runs): its time against the whole block's is the
// share of the non-GEMM work (norms, GELU, softmax and the per-head attention products, dropout, copies).
void BM_block_gemms_only(benchmark::State& state) {
  const Eigen::Index N = state.range(0) * L;
  set_threads(static_cast<int>(state.range(1)));
  const bench::GemmMode mode(state, state.range(2));
  constexpr int Hd = R * D;
  struct Layer {
    int in, out;
  };
  const Layer layers[] = {{D, 3 * D}, {D, D}, {D, Hd}, {Hd, D}};
  std::vector<Mat<float>> x, w, y, dw;
  for (const Layer& l : layers) {
    x.push_back(random_mat(N, l.in, 2));
    w.push_back(random_mat(l.out, l.in, 3));
    y.push_back(random_mat(N, l.out, 4));
    dw.push_back(Mat<float>::Zero(l.out, l.in));
  }
  Mat<float> dx(N, Hd);
  auto run = [&] {
    for (std::size_t i = 0; i < x.size(); ++i) {
      matmul_nt<float>(x[i], w[i], y[i]);                    // forward
      matmul_tn<float>(y[i], x[i], dw[i], true);             // weight gradient (y stands in for dy)
      auto dxi = dx.leftCols(layers[i].in);
      matmul_nn<float>(y[i], w[i], dxi);                     // input gradient
    }
  };
  run();
  for (auto _ : state) {
    run();
    benchmark::DoNotOptimize(dx.data());
  }
  state.counters["GFLOP/s"] = benchmark::Counter(3.0 * 2.0 * N * Block::linear_macs_per_token() * 1e-9,
                                                 benchmark::Counter::kIsIterationInvariantRate);
}

void BM_linear_forward(benchmark::State& state) {
  const Eigen::Index rows = 256 * 1600;
  set_threads(static_cast<int>(state.range(0)));
  const bench::GemmMode mode(state, state.range(1));
  Rng rng(1);
  Linear<512, 512, float> lin(rng);
  const Mat<float> x = random_mat(rows, 512, 2);
  Mat<float> y(rows, 512);
  lin.forward(x, y);  // warm-up: first touch of the output pages
  for (auto _ : state) {
    lin.forward(x, y);
    benchmark::DoNotOptimize(y.data());
  }
  state.counters["GFLOP/s"] =
      benchmark::Counter(2.0 * rows * 512.0 * 512.0 * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}

void BM_linear_forward_backward(benchmark::State& state) {
  const Eigen::Index rows = 256 * 1600;
  set_threads(static_cast<int>(state.range(0)));
  const bench::GemmMode mode(state, state.range(1));
  Rng rng(1);
  Linear<512, 512, float> lin(rng);
  const Mat<float> x = random_mat(rows, 512, 2), dy = random_mat(rows, 512, 3);
  Mat<float> y(rows, 512), dx(rows, 512);
  {
    lin.forward(x, y);  // warm-up: first touch of the output pages
    Out<float> dxo(dx);
    lin.backward(x, dy, &dxo);
  }
  for (auto _ : state) {
    lin.forward(x, y);
    Out<float> dxo(dx);
    lin.backward(x, dy, &dxo);
    benchmark::DoNotOptimize(dx.data());
  }
  state.counters["GFLOP/s"] =
      benchmark::Counter(6.0 * rows * 512.0 * 512.0 * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}

}  // namespace

BENCHMARK(BM_block_forward)->ArgsProduct({{128, 512}, {1, 2}, bench::gemm_modes()})
    ->ArgNames({"B", "threads", "gemm"})->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_block_forward_backward)->ArgsProduct({{128, 512}, {1, 2}, bench::gemm_modes()})
    ->ArgNames({"B", "threads", "gemm"})->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_block_gemms_only)->ArgsProduct({{128}, {1, 2}, bench::gemm_modes()})
    ->ArgNames({"B", "threads", "gemm"})->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_linear_forward)->ArgsProduct({{1, 2}, bench::gemm_modes()})->ArgNames({"threads", "gemm"})
    ->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_linear_forward_backward)->ArgsProduct({{1, 2}, bench::gemm_modes()})->ArgNames({"threads", "gemm"})
    ->UseRealTime()->Unit(benchmark::kMillisecond);

BENCHMARK_MAIN();
