// The PointPatchRL encoder at the paper's setting (800 points with colour, 50 patches of 32, d 384, 3 blocks,
// state 47): batch-1 forward latency in evaluation mode (FPS and kNN included; the model itself, and an
// nn::Frozen copy with its weights packed once), and forward+backward of the RL
// embedding at batch 128 and 512 in training mode. GFLOP/s counts the matrix products our algorithm performs
// (1.62 GFLOP per sample forward with the patch-max split; the reference's 2.0 GFLOP without it is the "floor"
// figure of docs/performance.md section 3), backward twice the forward. The PyTorch peer is bench/torch_encoder.py.
// PPRL+Aux at batch 128: the RL embedding and the masked reconstruction (its own patching and tokenizer pass,
// the 3 shared blocks masked, 3 decoder blocks, head, Chamfer + colour loss), dropout 0.1, both backwards; its
// peer is bench/torch_aux.py.
#include <benchmark/benchmark.h>

#include "pprl/aux/reconstruction.hpp"
#include "pprl/nn/frozen.hpp"
#include "cpu_info.hpp"  // the CPU model and ISA extensions in the run's context
#include "gemm_mode.hpp"   // the "gemm" argument: backend and matmul precision

#if defined(_OPENMP)
#include <omp.h>
#endif

using namespace pprl;
using namespace pprl::encoder;
using nn::Mat;
using nn::Mode;

namespace {

using Encoder = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>, RandomStart>, KnnGrouper<32>,
                                  MiniPointNet<6, 384>, Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 47,
                                  MaskedPadding>;

using AuxEncoder = aux::AuxPointPatchEncoder<
    PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>, RandomStart>, KnnGrouper<32>, MiniPointNet<6, 384>,
                      Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 47, ReferencePadding<-1>>>;

void set_threads(int t) {
#if defined(_OPENMP)
  omp_set_num_threads(t);
#endif
  Eigen::setNbThreads(t);
}

constexpr double tokenizer_macs = 1600.0 * MiniPointNet<6, 384>::macs_per_point(32);
constexpr double blocks_macs = 50.0 * 3 * Transformer<384, 3, 6, 3>::Block::linear_macs_per_token() +
                               3 * 2.0 * 50 * 50 * 384;
double forward_flops_per_sample() { return 2.0 * (tokenizer_macs + blocks_macs + 384.0 * 47); }
// the reconstruction: a tokenizer pass, the blocks twice (masked encoder, decoder), the head; with the embedding
// also its tokenizer pass, the blocks once more and the state projection
double aux_forward_flops_per_sample(bool with_embedding) {
  const double aux = tokenizer_macs + 2 * blocks_macs + 50.0 * 384 * 192;
  return 2.0 * (with_embedding ? aux + tokenizer_macs + blocks_macs + 384.0 * 47 : aux);
}

CloudBatch<6> make_batch(Index B, std::uint64_t seed) {
  Rng rng(seed);
  CloudBatch<6> batch;
  std::vector<float> v(800 * 6);
  for (Index b = 0; b < B; ++b) {
    for (Index i = 0; i < 800; ++i) {
      for (int c = 0; c < 3; ++c) v[i * 6 + c] = static_cast<float>(rng.uniform(-1, 1));
      for (int c = 3; c < 6; ++c) v[i * 6 + c] = static_cast<float>(rng.uniform());
    }
    batch.push_back({v.data(), 800});
  }
  return batch;
}

// frozen = 1: through nn::Frozen, whose weights are packed once for the GEMM (the way to deploy a policy)
void BM_encoder_forward_batch1(benchmark::State& state) {
  set_threads(static_cast<int>(state.range(0)));
  const bench::GemmMode mode(state, state.range(1));
  Rng rng(1);
  Encoder enc(rng, 2);
  const auto batch = make_batch(1, 3);
  Mat<float> st = Mat<float>::Random(1, 47), out(1, 768);
  auto run = [&](auto& model) {
    model.forward(batch.view(), st, out, Mode::eval);  // warm-up: sizes the workspaces (and packs the weights)
    for (auto _ : state) {
      model.forward(batch.view(), st, out, Mode::eval);
      benchmark::DoNotOptimize(out.data());
    }
  };
  if (state.range(2)) {
    nn::Frozen<Encoder> frozen(enc);
    run(frozen);
  } else {
    run(enc);
  }
  state.counters["GFLOP/s"] =
      benchmark::Counter(forward_flops_per_sample() * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}

void BM_encoder_forward_backward(benchmark::State& state) {
  const Index B = state.range(0);
  set_threads(static_cast<int>(state.range(1)));
  const bench::GemmMode mode(state, state.range(2));
  Rng rng(1);
  Encoder enc(rng, 2);
  const auto batch = make_batch(B, 3);
  Mat<float> st = Mat<float>::Random(B, 47), out(B, 768), dout = Mat<float>::Random(B, 768);
  Encoder::Cache cache;
  enc.forward(batch.view(), st, out, Mode::train, &cache);  // warm-up
  enc.backward(dout, cache);
  for (auto _ : state) {
    enc.forward(batch.view(), st, out, Mode::train, &cache);
    enc.backward(dout, cache);
    benchmark::DoNotOptimize(out.data());
  }
  state.counters["GFLOP/s"] =
      benchmark::Counter(3.0 * B * forward_flops_per_sample() * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}

// One PPRL+Aux training step at batch B: the reconstruction and its backward, and with_embedding also the RL
// embedding and its backward (as a critic update computes them).
void run_aux_step(benchmark::State& state, bool with_embedding) {
  const Index B = state.range(0);
  set_threads(static_cast<int>(state.range(1)));
  const bench::GemmMode mode(state, state.range(2));
  Rng rng(1);
  AuxEncoder model(rng, 2);  // the reference's dropout 0.1
  const auto batch = make_batch(B, 3);
  Mat<float> st = Mat<float>::Random(B, 47), out(B, 768), dout = Mat<float>::Random(B, 768);
  AuxEncoder::Encoder::Cache cache;
  AuxEncoder::Reconstruction::Cache aux_cache;
  auto step = [&] {
    if (with_embedding) model.encoder.forward(batch.view(), st, out, Mode::train, &cache);
    const auto loss = model.aux.forward(model.encoder, batch.view(), Mode::train, aux_cache);
    if (with_embedding) model.encoder.backward(dout, cache);
    model.aux.backward(model.encoder, aux_cache);
    benchmark::DoNotOptimize(loss.total);
  };
  step();  // warm-up
  for (auto _ : state) step();
  state.counters["GFLOP/s"] = benchmark::Counter(3.0 * B * aux_forward_flops_per_sample(with_embedding) * 1e-9,
                                                 benchmark::Counter::kIsIterationInvariantRate);
}

void BM_aux_forward_backward(benchmark::State& state) { run_aux_step(state, true); }
// The reconstruction alone: its patching and tokenizer pass, masked encoder, decoder, head, loss, backward.
void BM_aux_loss_forward_backward(benchmark::State& state) { run_aux_step(state, false); }

}  // namespace

BENCHMARK(BM_encoder_forward_batch1)->ArgsProduct({{1, 2}, bench::gemm_modes(), {0, 1}})
    ->ArgNames({"threads", "gemm", "frozen"})
    ->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_encoder_forward_backward)->ArgsProduct({{128, 512}, {1, 2}, bench::gemm_modes()})
    ->ArgNames({"B", "threads", "gemm"})->UseRealTime()->Unit(benchmark::kMillisecond);

BENCHMARK(BM_aux_forward_backward)->ArgsProduct({{128}, {1, 2}, bench::gemm_modes()})
    ->ArgNames({"B", "threads", "gemm"})->UseRealTime()->Unit(benchmark::kMillisecond);

BENCHMARK(BM_aux_loss_forward_backward)->ArgsProduct({{128}, {1, 2}, bench::gemm_modes()})
    ->ArgNames({"B", "threads", "gemm"})->UseRealTime()->Unit(benchmark::kMillisecond);

BENCHMARK_MAIN();
