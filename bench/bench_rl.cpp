// SAC updates per second and environment steps per second:
//   state-only SAC on Pendulum-v1 with rl-baselines3-zoo's widths (2 x 256, batch 256) and rl-tools' (2 x 64,
//   batch 100);
//   the paper's PPRL agent (800-point xyz+rgb clouds, state 47, 12 actions, encoder d 384 x 3 blocks, heads
//   3 x 1024 ELU) at batch 512 and 128, and PPRL+Aux at batch 128 (the update includes the online encoder on s
//   with its backward, the online and target encoders on s', both critics, the actor, alpha, Polyak);
//   acting: one environment step's policy evaluation at batch 1 (the encoder in eval mode and the actor), and
//   the point-cloud pendulum's own step.
// The paper-size updates with the batch whole and in 8 shards (SacConfig::shards), FP32 and bf16. One thread unless
// OMP_NUM_THREADS says otherwise (real time is reported: with threads, CPU time sums them).
#include <benchmark/benchmark.h>

#include "agent_batches.hpp"
#include "cpu_info.hpp"  // the CPU model and ISA extensions in the run's context
#include "gemm_mode.hpp"  // FP32 or bf16 matmuls
#include "pprl/rl/envs/pendulum.hpp"
#include "pprl/rl/sac.hpp"

using namespace pprl;
using namespace pprl::rl;
using namespace pprl::encoder;
using namespace pprl::bench;

namespace {

template <class SacT>
void run_updates(benchmark::State& state, SacT& sac, const typename SacT::Batch& batch) {
  sac.update(batch);  // warm the workspaces
  for (auto _ : state) {
    auto info = sac.update(batch);
    benchmark::DoNotOptimize(info);
  }
  state.counters["updates/s"] = benchmark::Counter(static_cast<double>(state.iterations()), benchmark::Counter::kIsRate);
  state.counters["batch"] = static_cast<double>(batch.size());
}

using ZooSac = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 256, 256>, MlpHead<nn::ReLU, 256, 256>>;
using RlToolsSac = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 64, 64>, MlpHead<nn::ReLU, 64, 64>>;

void BM_SacUpdate_State_Zoo(benchmark::State& state) {
  Rng init(1);
  ZooSac sac(SacConfig{}, StateEncoder<3>{}, init, 1);
  run_updates(state, sac, state_batch<ZooSac>(256, 2));
}
BENCHMARK(BM_SacUpdate_State_Zoo)->Unit(benchmark::kMicrosecond);

void BM_SacUpdate_State_RlTools(benchmark::State& state) {
  Rng init(1);
  RlToolsSac sac(SacConfig{}, StateEncoder<3>{}, init, 1);
  run_updates(state, sac, state_batch<RlToolsSac>(100, 2));
}
BENCHMARK(BM_SacUpdate_State_RlTools)->Unit(benchmark::kMicrosecond);

// range(0): batch; range(1): SacConfig::shards (1: the whole batch, each product cut among the threads);
// range(2): gemm mode (0 built-in FP32, 1 built-in bf16; bench/gemm_mode.hpp)
SacConfig with_shards(std::int64_t shards) {
  SacConfig c;
  c.shards = static_cast<int>(shards);
  return c;
}
void BM_SacUpdate_PPRL(benchmark::State& state) {
  GemmMode mode(state, state.range(2));
  Rng init(1);
  PprlSac sac(with_shards(state.range(1)), CloudEncoder<PaperNet, 6>(init, 2), init, 1);
  run_updates(state, sac, cloud_batch<PprlSac>(state.range(0), 3));
}
BENCHMARK(BM_SacUpdate_PPRL)->Args({128, 1, 0})->Args({128, 8, 0})->Args({128, 1, 1})->Args({128, 8, 1})
    ->Args({512, 1, 0})->ArgNames({"B", "shards", "gemm"})->Iterations(2)->Unit(benchmark::kSecond)->UseRealTime();

void BM_SacUpdate_PPRLAux(benchmark::State& state) {
  GemmMode mode(state, state.range(2));
  Rng init(1);
  AuxSac sac(with_shards(state.range(1)), AuxCloudEncoder<PaperAuxNet, 6>(init, 2, 0.1), init, 1);
  run_updates(state, sac, cloud_batch<AuxSac>(state.range(0), 3));
}
BENCHMARK(BM_SacUpdate_PPRLAux)->Args({128, 1, 0})->Args({128, 8, 0})->Args({128, 1, 1})->Args({128, 8, 1})
    ->ArgNames({"B", "shards", "gemm"})->Iterations(2)
    ->Unit(benchmark::kSecond)->UseRealTime();

template <class SacT>
void run_acting(benchmark::State& state, SacT& sac, const typename SacT::Batch& b) {
  nn::Mat<float> a(1, SacT::A);
  Rng noise(0);
  for (auto _ : state) {
    sac.act(b.obs, a, ActMode::stochastic, noise);
    benchmark::DoNotOptimize(a.data());
  }
  state.counters["steps/s"] = benchmark::Counter(static_cast<double>(state.iterations()), benchmark::Counter::kIsRate);
}

// Acting: the policy on one observation (what each environment step costs the agent).
void BM_Act_PPRL_Batch1(benchmark::State& state) {
  Rng init(1);
  PprlSac sac(SacConfig{}, CloudEncoder<PaperNet, 6>(init, 2), init, 1);
  run_acting(state, sac, cloud_batch<PprlSac>(1, 4));
}
BENCHMARK(BM_Act_PPRL_Batch1)->Unit(benchmark::kMillisecond);

void BM_Act_State_Zoo(benchmark::State& state) {
  Rng init(1);
  ZooSac sac(SacConfig{}, StateEncoder<3>{}, init, 1);
  run_acting(state, sac, state_batch<ZooSac>(1, 4));
}
BENCHMARK(BM_Act_State_Zoo)->Unit(benchmark::kMicrosecond);

template <class Env>
void run_env(benchmark::State& state) {
  Env env;
  env.reset(0);
  float a = 0.3f;
  for (auto _ : state) {
    auto r = env.step(std::span<const float>(&a, 1));
    if (r.truncated) env.reset(1);
    benchmark::DoNotOptimize(r);
  }
  state.counters["steps/s"] = benchmark::Counter(static_cast<double>(state.iterations()), benchmark::Counter::kIsRate);
}
void BM_EnvStep_Pendulum(benchmark::State& state) { run_env<Pendulum>(state); }
BENCHMARK(BM_EnvStep_Pendulum);
void BM_EnvStep_PointCloudPendulum(benchmark::State& state) { run_env<PointCloudPendulum>(state); }
BENCHMARK(BM_EnvStep_PointCloudPendulum)->Unit(benchmark::kMicrosecond);

}  // namespace

BENCHMARK_MAIN();
